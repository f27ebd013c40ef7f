//! The simulator behind the machine's wire interface, seen from a separate process: sensor
//! streams and the clock arrive and decode, refused commands come back with a reason, and an
//! e-stop is obeyed.

// Test code: an unwrap that fails is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod harness;

use anyhow::Result;
use cairn_protocol::ServiceName;
use cairn_protocol::keys::LidarSide;
use cairn_protocol::messages::{
    Alert, Clock, JointState, JointTrajectory, OperatorAction, OperatorCommand, PointCloud, TrajectoryPoint,
};
use harness::{Sub, TestSite, next, put, subscribe};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sensor_streams_and_the_clock_arrive_and_decode() -> Result<()> {
    let mut site = TestSite::new("sim-streams", |_| {})?;
    site.start(&[ServiceName::Sim]).await?;
    let session = site.session().await?;
    let k = site.keys.clone();
    let left = subscribe(&session, k.lidar(LidarSide::Left)).await?;
    let right = subscribe(&session, k.lidar(LidarSide::Right)).await?;
    let joints = subscribe(&session, k.joint_states()).await?;
    let clock = subscribe(&session, k.clock()).await?;

    for sub in [&left, &right] {
        let scan = next::<PointCloud>(sub).await?;
        let n = scan.body.checked_len()?;
        assert!(n > 5_000, "a scan of {n} points");
        assert_eq!(scan.body.rings.as_ref().map(|r| r.0.len()), Some(n));
        assert!(scan.frame.starts_with("lidar_"));
    }
    let state = next::<JointState>(&joints).await?;
    assert_eq!(state.body.names.len(), 6);
    assert_eq!(state.body.positions.len(), 6);
    let a = next::<Clock>(&clock).await?;
    let b = next::<Clock>(&clock).await?;
    assert!(b.body.time_ns > a.body.time_ns, "the clock does not advance");
    // Everything is stamped on the site clock.
    let later = next::<JointState>(&joints).await?;
    assert!(later.stamp_ns >= a.body.time_ns);
    Ok(())
}

/// A trajectory moving one joint to `position` in 5 s.
fn one_joint(id: u64, joint: &str, position: f64) -> JointTrajectory {
    JointTrajectory {
        trajectory_id: id,
        joint_names: vec![joint.into()],
        points: vec![TrajectoryPoint {
            time_from_start: 5.0,
            positions: vec![position],
            velocities: vec![],
        }],
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn refused_commands_come_back_with_a_reason_and_estop_is_obeyed() -> Result<()> {
    let mut site = TestSite::new("sim-refusal", |_| {})?;
    site.start(&[ServiceName::Sim]).await?;
    let session = site.session().await?;
    let k = site.keys.clone();
    let alerts = subscribe(&session, k.machine_alert()).await?;
    put(&session, k.cmd_trajectory(), one_joint(41, "boom", 3.0)).await?;
    let alert = next::<Alert>(&alerts).await?;
    assert_eq!(alert.body.code, "joint_limit");
    assert_eq!(alert.body.subject.as_deref(), Some("trajectory 41"));
    assert!(alert.body.message.contains("boom"), "{}", alert.body.message);

    let stop = OperatorCommand {
        action: OperatorAction::EStop,
        operator: "test".into(),
        reason: "drill".into(),
    };
    put(&session, k.operator_command(), stop).await?;
    let alert = next::<Alert>(&alerts).await?;
    assert_eq!(alert.body.code, "estop");
    put(&session, k.cmd_trajectory(), one_joint(42, "cabin_yaw", 0.5)).await?;
    let alert = next::<Alert>(&alerts).await?;
    assert_eq!(alert.body.code, "estopped", "{alert:?}");
    Ok(())
}

/// Site time over wall time, from clock messages about a second apart.
async fn clock_rate(clock: &Sub) -> Result<(f64, cairn_protocol::messages::ClockMode)> {
    let first = next::<Clock>(clock).await?;
    let wall = std::time::Instant::now();
    let mut last = first.clone();
    while wall.elapsed() < std::time::Duration::from_secs(1) {
        last = next::<Clock>(clock).await?;
    }
    let site = (last.body.time_ns - first.body.time_ns) as f64 / 1e9;
    Ok((site / wall.elapsed().as_secs_f64(), last.body.mode))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_clock_runs_in_real_time_or_as_fast_as_it_can() -> Result<()> {
    use cairn_protocol::messages::ClockMode;
    let mut paced = TestSite::new("sim-clock-paced", |s| s.sim.speed = 1.0)?;
    paced.start(&[ServiceName::Sim]).await?;
    let session = paced.session().await?;
    let clock = subscribe(&session, paced.keys.clock()).await?;
    let (rate, mode) = clock_rate(&clock).await?;
    assert_eq!(mode, ClockMode::RealTime);
    // Paced: never ahead of the wall (it may fall behind on a loaded machine).
    assert!(rate < 1.1, "real time ran at {rate:.2}×");

    let mut free = TestSite::new("sim-clock-free", |s| s.sim.speed = 0.0)?;
    free.start(&[ServiceName::Sim]).await?;
    let session = free.session().await?;
    let clock = subscribe(&session, free.keys.clock()).await?;
    let (rate, mode) = clock_rate(&clock).await?;
    assert_eq!(mode, ClockMode::AsFastAsPossible);
    assert!(rate > 1.0, "as fast as possible ran at {rate:.2}×");
    Ok(())
}
