//! The `grasp-planner` node: subscribes to its inputs and serves its rpcs.
//!
//! So far it declares its inputs (each message is decoded and counted; malformed ones are
//! rejected and reported) and maps the planner's errors to rpc codes; serving
//! `plan_grasp` and `plan_motion` waits for their two `RpcMethod` variants in
//! `protocol::keys`.

use cairn_fabric::{Node, RpcRefusal, ShutdownReason};
use cairn_protocol::messages::{PointCloud, RpcCode, StoneModel};

use crate::grasp::GraspError;
use crate::plan::PlanError;

impl RpcRefusal for PlanError {
    fn code(&self) -> RpcCode {
        match self {
            PlanError::Request(_) | PlanError::Decode { .. } => RpcCode::BadRequest,
            PlanError::Grasp(e) => e.code(),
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
