//! The `grasp-planner` node: subscribes to its inputs and serves its rpcs.
//!
//! It serves `plan_grasp`, `plan_flip` and `plan_motion` (stateless: everything a plan needs is in the
//! request) and maps the planner's errors to rpc codes.

use std::sync::atomic::Ordering;

use cairn_fabric::{Node, RpcRefusal, ShutdownReason};
use cairn_protocol::codec::Message;
use cairn_protocol::keys::RpcMethod;
use cairn_protocol::messages::{PointCloud, RpcCode, StoneModel};
use cairn_site_config::SiteConfig;

use crate::grasp::GraspError;
use crate::plan::PlanError;
use crate::trajectory::{MotionError, SegmentProblem};

impl RpcRefusal for PlanError {
    fn code(&self) -> RpcCode {
        match self {
            PlanError::Request(_) | PlanError::Decode { .. } => RpcCode::BadRequest,
            PlanError::Grasp(e) => e.code(),
            PlanError::Motion(e) => e.code(),
        }
    }
}

impl RpcRefusal for MotionError {
    fn code(&self) -> RpcCode {
        match self {
            MotionError::Unreachable { .. } => RpcCode::Unreachable,
            MotionError::NoPlace => RpcCode::BadRequest,
            MotionError::Segment { problem, .. } => match problem {
                // The path would leave the machine's limits: as good as out of reach.
                SegmentProblem::Limits(_) => RpcCode::Unreachable,
                SegmentProblem::Collision { .. } => RpcCode::NoCollisionFreePath,
                SegmentProblem::Slips { .. } => RpcCode::NoForceClosure,
                SegmentProblem::WalkTooLong { .. } => RpcCode::Unreachable,
            },
        }
    }
}

impl RpcRefusal for GraspError {
    fn code(&self) -> RpcCode {
        match self {
            GraspError::BadRequest(_) => RpcCode::BadRequest,
            GraspError::Unreachable { .. } => RpcCode::Unreachable,
            GraspError::NoCollisionFreeGrasp { .. } => RpcCode::NoCollisionFreeGrasp,
            GraspError::NoForceClosure { .. } => RpcCode::NoForceClosure,
            GraspError::NeedsFlip { .. } => RpcCode::NeedsFlip,
            GraspError::NoFlip { .. } => RpcCode::NoFlip,
        }
    }
}

pub async fn serve(node: Node) -> anyhow::Result<ShutdownReason> {
    let keys = node.keys().clone();
    node.subscribe::<PointCloud, _>(&keys.map(), |_| {}).await?;
    node.subscribe::<StoneModel, _>(&keys.stone_models_all(), |_| {})
        .await?;
    serve_planner(&node, RpcMethod::PlanGrasp, "grasps", crate::plan::plan_grasp).await?;
    serve_planner(&node, RpcMethod::PlanFlip, "flips", crate::plan::plan_flip).await?;
    serve_planner(&node, RpcMethod::PlanMotion, "motions", crate::plan::plan_motion).await?;
    Ok(node.run_until_shutdown().await?)
}

/// Serves `method` with `plan`, counting `<what>_planned` and `<what>_refused` and timing the
/// last plan (`last_<what>_ms`).
async fn serve_planner<Q, R>(
    node: &Node,
    method: RpcMethod,
    what: &str,
    plan: fn(&Q, &SiteConfig) -> Result<R, PlanError>,
) -> anyhow::Result<()>
where
    Q: Message + Send + 'static,
    R: Message + Send + 'static,
{
    let site = node.site().clone();
    let (planned, refused) = (
        node.metric(&format!("{what}_planned")),
        node.metric(&format!("{what}_refused")),
    );
    let last_ms = node.metric(&format!("last_{what}_ms"));
    node.serve_rpc::<Q, R, _>(method, move |_, request| {
        let started = std::time::Instant::now();
        // The plan takes a while: let the runtime's other tasks (ping, liveliness) go on.
        let reply = tokio::task::block_in_place(|| plan(&request.body, &site));
        last_ms.store(started.elapsed().as_millis() as u64, Ordering::Relaxed);
        match &reply {
            Ok(_) => planned.fetch_add(1, Ordering::Relaxed),
            Err(_) => refused.fetch_add(1, Ordering::Relaxed),
        };
        Ok(reply?)
    })
    .await?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grasp::GraspCounts;

    #[test]
    fn each_refusal_has_its_own_code() {
        let counts = || Box::new(GraspCounts::default());
        let codes = [
            GraspError::BadRequest("x".into()).code(),
            GraspError::Unreachable { counts: counts() }.code(),
            GraspError::NoCollisionFreeGrasp { counts: counts() }.code(),
            GraspError::NoForceClosure { counts: counts() }.code(),
            GraspError::NeedsFlip { counts: counts() }.code(),
            GraspError::NoFlip { detail: "x".into() }.code(),
        ];
        assert_eq!(
            codes.iter().map(|c| c.as_str()).collect::<Vec<_>>(),
            [
                "bad_request",
                "unreachable",
                "no_collision_free_grasp",
                "no_force_closure",
                "needs_flip",
                "no_flip"
            ]
        );
    }
}
