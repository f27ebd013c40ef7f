//! The `sim` node: subscribes to its inputs and serves its rpcs.
//!
//! So far it only declares its inputs: each message is decoded and counted (malformed ones are
//! rejected and reported); the service's work comes with its own issue.

use cairn_fabric::{Node, ShutdownReason};
use cairn_protocol::messages::{JointTrajectory, GripperCommand, OperatorCommand};

pub async fn serve(node: Node) -> anyhow::Result<ShutdownReason> {
    let keys = node.keys().clone();
    node.subscribe::<JointTrajectory, _>(&keys.cmd_trajectory(), |_| {}).await?;
    node.subscribe::<GripperCommand, _>(&keys.cmd_gripper(), |_| {}).await?;
    node.subscribe::<OperatorCommand, _>(&keys.operator_command(), |_| {}).await?;
    Ok(node.run_until_shutdown().await?)
}
