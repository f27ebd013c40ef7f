//! The `grasp-planner` node: subscribes to its inputs and serves its rpcs.
//!
//! So far it only declares its inputs: each message is decoded and counted (malformed ones are
//! rejected and reported); the service's work comes with its own issue.

use cairn_fabric::{Node, ShutdownReason};
use cairn_protocol::messages::{PointCloud, StoneModel};

pub async fn serve(node: Node) -> anyhow::Result<ShutdownReason> {
    let keys = node.keys().clone();
    node.subscribe::<PointCloud, _>(&keys.map(), |_| {}).await?;
    node.subscribe::<StoneModel, _>(&keys.stone_models_all(), |_| {})
        .await?;
    Ok(node.run_until_shutdown().await?)
}
