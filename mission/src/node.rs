//! The `mission` node: subscribes to its inputs and serves its rpcs.
//!
//! So far it only declares its inputs: each message is decoded and counted (malformed ones are
//! rejected and reported); the sequencer's work comes with its own issue.

use cairn_fabric::{Node, ShutdownReason};
use cairn_protocol::messages::{Alert, OperatorCommand, StoneDetections};

pub async fn serve(node: Node) -> anyhow::Result<ShutdownReason> {
    let keys = node.keys().clone();
    node.subscribe::<OperatorCommand, _>(&keys.operator_command(), |_| {})
        .await?;
    node.subscribe::<StoneDetections, _>(&keys.stone_detections(), |_| {})
        .await?;
    node.subscribe::<Alert, _>(&keys.machine_alert(), |_| {}).await?;
    Ok(node.run_until_shutdown().await?)
}
