//! The `grasp-planner` node: subscribes to its inputs and serves its rpcs.
//!
//! It serves `plan_grasp` and `plan_motion` (stateless: everything a plan needs is in the
//! request) and maps the planner's errors to rpc codes.

use std::sync::atomic::Ordering;

use cairn_fabric::{Node, RpcRefusal, ShutdownReason};
use cairn_protocol::grasp_plan::{PlanGraspReply, PlanGraspRequest, PlanMotionReply, PlanMotionRequest};
use cairn_protocol::keys::RpcMethod;
use cairn_protocol::messages::{PointCloud, RpcCode, StoneModel};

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
        }
    }
}

pub async fn serve(node: Node) -> anyhow::Result<ShutdownReason> {
    let keys = node.keys().clone();
    node.subscribe::<PointCloud, _>(&keys.map(), |_| {}).await?;
    node.subscribe::<StoneModel, _>(&keys.stone_models_all(), |_| {})
        .await?;
    let site = node.site().clone();
    let (planned, refused) = (node.metric("grasps_planned"), node.metric("grasps_refused"));
    let last_ms = node.metric("last_plan_ms");
    node.serve_rpc::<PlanGraspRequest, PlanGraspReply, _>(RpcMethod::PlanGrasp, move |_, request| {
        let started = std::time::Instant::now();
        // The plan takes a while: let the runtime's other tasks (ping, liveliness) go on.
        let reply = tokio::task::block_in_place(|| crate::plan::plan_grasp(&request.body, &site));
        last_ms.store(started.elapsed().as_millis() as u64, Ordering::Relaxed);
        match &reply {
            Ok(_) => planned.fetch_add(1, Ordering::Relaxed),
            Err(_) => refused.fetch_add(1, Ordering::Relaxed),
        };
        Ok(reply?)
    })
    .await?;
    let site = node.site().clone();
    let (planned, refused) = (node.metric("motions_planned"), node.metric("motions_refused"));
    let last_ms = node.metric("last_motion_ms");
    node.serve_rpc::<PlanMotionRequest, PlanMotionReply, _>(RpcMethod::PlanMotion, move |_, request| {
        let started = std::time::Instant::now();
        let reply = tokio::task::block_in_place(|| crate::plan::plan_motion(&request.body, &site));
        last_ms.store(started.elapsed().as_millis() as u64, Ordering::Relaxed);
        match &reply {
            Ok(_) => planned.fetch_add(1, Ordering::Relaxed),
            Err(_) => refused.fetch_add(1, Ordering::Relaxed),
        };
        Ok(reply?)
    })
    .await?;
    Ok(node.run_until_shutdown().await?)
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
        ];
        assert_eq!(
            codes.iter().map(|c| c.as_str()).collect::<Vec<_>>(),
            [
                "bad_request",
                "unreachable",
                "no_collision_free_grasp",
                "no_force_closure",
                "needs_flip"
            ]
        );
    }
}
