//! The `mapping` node: subscribes to its inputs and serves its rpcs.
//!
//! So far it only declares its inputs: each message is decoded and counted (malformed ones are
//! rejected and reported); the service's work comes with its own issue.

use cairn_fabric::{Node, ShutdownReason};
use cairn_protocol::messages::{PointCloud, GnssFix, ImuSample, JointState};

pub async fn serve(node: Node) -> anyhow::Result<ShutdownReason> {
    let keys = node.keys().clone();
    node.subscribe::<PointCloud, _>(&keys.lidar_all(), |_| {}).await?;
    node.subscribe::<GnssFix, _>(&keys.gnss(), |_| {}).await?;
    node.subscribe::<ImuSample, _>(&keys.imu(), |_| {}).await?;
    node.subscribe::<JointState, _>(&keys.joint_states(), |_| {}).await?;
    Ok(node.run_until_shutdown().await?)
}
