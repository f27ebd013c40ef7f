//! The `wall-planner` node: serves `plan_next` and `check_placement`. It keeps nothing between
//! requests: the request carries the design, the ground, the as-built wall and the inventory,
//! so a restarted planner answers the same request with the same plan.

use std::sync::atomic::Ordering;

use cairn_fabric::{Node, RpcRefusal, ShutdownReason};
use cairn_geometry::MachineModel;
use cairn_protocol::keys::RpcMethod;
use cairn_protocol::messages::RpcCode;
use cairn_protocol::wall_plan::{CheckPlacementReply, CheckPlacementRequest, PlanNextReply, PlanNextRequest};

use crate::check::check_placement;
use crate::plan::{MachineReach, PlanError, plan_next};

impl RpcRefusal for PlanError {
    fn code(&self) -> RpcCode {
        match self {
            PlanError::Input(_) | PlanError::Design(_) => RpcCode::BadRequest,
            PlanError::WallComplete => RpcCode::WallComplete,
            PlanError::NoCandidate { .. } => RpcCode::NoCandidate,
        }
    }
}

pub async fn serve(node: Node) -> anyhow::Result<ShutdownReason> {
    let site = node.site().clone();
    let machine = MachineReach {
        max_payload_kg: site.limits.max_payload,
        model: MachineModel::new(site.machine.clone()),
        limits: site.limits.joints.clone(),
    };
    let params = site.wall_planner.clone();
    let planned = node.metric("plans");
    let refused = node.metric("plans_refused");
    let last_ms = node.metric("last_plan_ms");
    node.serve_rpc::<PlanNextRequest, PlanNextReply, _>(RpcMethod::PlanNext, move |_, request| {
        let started = std::time::Instant::now();
        let reply = tokio::task::block_in_place(|| plan_next(&request.body, &params, &machine));
        last_ms.store(started.elapsed().as_millis() as u64, Ordering::Relaxed);
        match reply {
            Ok(reply) => {
                planned.fetch_add(1, Ordering::Relaxed);
                tracing::info!(stone = %reply.best.stone_id, total = reply.best.score.total, "planned");
                Ok(reply)
            }
            Err(e) => {
                refused.fetch_add(1, Ordering::Relaxed);
                tracing::warn!("no plan: {e}");
                // Why each stone has none, for whoever reads the log after the run.
                if let PlanError::NoCandidate { refused, .. } = &e {
                    for r in refused {
                        tracing::info!(stone = %r.stone_id, reason = %r.reason, "refused: {}", r.message);
                    }
                }
                Err(e.into())
            }
        }
    })
    .await?;
    let params = site.wall_planner.clone();
    let checked = node.metric("checks");
    node.serve_rpc::<CheckPlacementRequest, CheckPlacementReply, _>(RpcMethod::CheckPlacement, move |_, request| {
        let reply = tokio::task::block_in_place(|| check_placement(&request.body, &params));
        checked.fetch_add(1, Ordering::Relaxed);
        match reply {
            Ok(reply) => {
                tracing::info!(stone = %request.body.stone.stone_id, stable = reply.stable, moved_m = reply.candidate_displacement, "checked");
                Ok(reply)
            }
            Err(e) => {
                tracing::warn!("no check: {e}");
                Err(e.into())
            }
        }
    })
    .await?;
    Ok(node.run_until_shutdown().await?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::input::InputError;

    #[test]
    fn every_plan_error_has_its_code() {
        let cases = [
            (
                PlanError::Input(InputError {
                    at: "candidates[0].mesh".into(),
                    message: "x".into(),
                }),
                RpcCode::BadRequest,
            ),
            (
                PlanError::Design(crate::design::DesignError::MeshNotSupported),
                RpcCode::BadRequest,
            ),
            (PlanError::WallComplete, RpcCode::WallComplete),
            (
                PlanError::NoCandidate {
                    summary: "3 too_heavy".into(),
                    refused: Vec::new(),
                },
                RpcCode::NoCandidate,
            ),
        ];
        for (error, code) in cases {
            assert_eq!(error.code(), code, "{error}");
        }
    }
}
