//! The mapping service between the simulator and its users, each its own process: the state
//! estimate, map, elevation grid and detections arrive and agree with the twin's truth; bad
//! sensor input is counted and dropped; the refine rpc answers, and refuses a bad request with
//! a reason.

// Test code: an unwrap that fails is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod harness;

use anyhow::{Context, Result};
use cairn_fabric::probe;
use cairn_protocol::keys::{LidarSide, RpcMethod};
use cairn_protocol::messages::{
    ElevationGrid, ImuSample, MachineTruth, PointCloud, Pose, PoseEstimate, RefineMode, RefinePoseRequest, RpcError,
    StoneDetections, TriangleMesh,
};
use cairn_protocol::{ServiceName, Stamped, decode, encode};
use harness::{EVENT_TIMEOUT, TestSite, next, put, subscribe};

fn distance(a: &Pose, b: &Pose) -> f64 {
    a.translation
        .iter()
        .zip(&b.translation)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f64>()
        .sqrt()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mapping_estimates_the_pose_maps_and_detects_and_survives_bad_input() -> Result<()> {
    let mut site = TestSite::new("mapping", |_| {})?;
    site.start(&[ServiceName::Sim, ServiceName::Mapping]).await?;
    let session = site.session().await?;
    let k = site.keys.clone();
    // Subscribers are bounded queues that hold up the whole session when full: a fast
    // stream is only subscribed while it is being read.
    let pose = subscribe(&session, k.machine_pose()).await?;
    let truth = subscribe(&session, k.truth_machine()).await?;
    let map = subscribe(&session, k.map()).await?;
    let elevation = subscribe(&session, k.elevation()).await?;
    let stones = subscribe(&session, k.stone_detections()).await?;

    // The estimate follows the machine (the filter has had a moment: take a later one).
    for _ in 0..400 {
        next::<PoseEstimate>(&pose).await?;
    }
    let estimate = next::<PoseEstimate>(&pose).await?;
    let t = next::<MachineTruth>(&truth).await?;
    assert_eq!(estimate.frame, "cabin");
    let error = distance(&estimate.body.world_from_frame, &t.body.world_from_cabin);
    assert!(error < 0.1, "cabin position off by {error} m");
    drop(pose);
    let gripper = subscribe(&session, k.gripper_pose()).await?;
    let g = next::<PoseEstimate>(&gripper).await?;
    drop(gripper);
    assert!(distance(&g.body.world_from_frame, &t.body.world_from_gripper) < 0.2);
    drop(truth);

    let cloud = next::<PointCloud>(&map).await?;
    assert!(
        cloud.body.checked_len()? > 1000,
        "a map of {} points",
        cloud.body.checked_len()?
    );
    let grid = next::<ElevationGrid>(&elevation).await?;
    let heights = grid.body.heights.to_vec("heights")?;
    assert_eq!(heights.len(), (grid.body.columns * grid.body.rows) as usize);
    assert!(heights.iter().filter(|h| h.is_finite()).count() > 100);
    let detections = next::<StoneDetections>(&stones).await?;
    for d in &detections.body.detections {
        assert!(d.grasp_hint.is_some() && d.points.len("points")? > 0 && !d.detection_id.is_empty());
    }

    // Bad input: a NaN IMU reading and an empty scan are refused; NaN points are dropped from
    // an otherwise good scan. The service goes on.
    let bad_imu = ImuSample {
        angular_velocity: [f64::NAN, 0.0, 0.0],
        linear_acceleration: [0.0, 0.0, 9.81],
        orientation_xyzw: None,
    };
    put(&session, k.imu(), bad_imu).await?;
    put(&session, k.lidar(LidarSide::Left), PointCloud::default()).await?;
    let mut points = vec![[f32::NAN, 1.0, 2.0], [f32::INFINITY, 0.0, 0.0], [1.0, f32::NAN, 1.0]];
    points.extend((0..200).map(|i| [5.0 + i as f32 * 0.01, 0.0, -1.0]));
    let pose = subscribe(&session, k.machine_pose()).await?;
    let stamp = next::<PoseEstimate>(&pose).await?.stamp_ns;
    drop(pose);
    let bytes = encode(&Stamped::new(
        0,
        stamp,
        "lidar_left",
        "test",
        PointCloud::from_points(&points),
    ))?;
    session
        .put(k.lidar(LidarSide::Left), bytes)
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let deadline = tokio::time::Instant::now() + EVENT_TIMEOUT;
    let info = loop {
        let info = probe::ping(&session, &k, ServiceName::Mapping, EVENT_TIMEOUT).await?;
        let rejected = |key: String| {
            info.inputs
                .iter()
                .find(|i| i.key == key)
                .map(|i| i.rejected)
                .unwrap_or(0)
        };
        let invalid = info
            .metrics
            .iter()
            .find(|m| m.name == "points_invalid")
            .map(|m| m.value)
            .unwrap_or(0);
        if rejected(k.imu()) >= 1 && rejected(k.lidar(LidarSide::Left)) >= 1 && invalid >= 3 {
            break info;
        }
        anyhow::ensure!(
            tokio::time::Instant::now() < deadline,
            "bad input not counted: {info:?}"
        );
        tokio::time::sleep(std::time::Duration::from_millis(200)).await;
    };
    assert!(
        info.metrics.iter().any(|m| m.name == "scans_registered" && m.value > 0),
        "{info:?}"
    );
    let pose = subscribe(&session, k.machine_pose()).await?;
    next::<PoseEstimate>(&pose)
        .await
        .context("mapping stopped after bad input")?;
    drop(pose);

    // The refine rpc refuses a broken mesh with a reason.
    let broken = RefinePoseRequest {
        mesh: TriangleMesh::new(&[[0.0, 0.0, 0.0]], &[[0, 1, 2]]),
        initial: Pose::IDENTITY,
        mode: RefineMode::Local,
    };
    let replies = session
        .get(k.rpc(ServiceName::Mapping, RpcMethod::RefinePose))
        .payload(encode(&Stamped::new(0, 0, "", "test", broken))?)
        .timeout(EVENT_TIMEOUT)
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let reply = replies.recv_async().await.map_err(|e| anyhow::anyhow!("{e}"))?;
    let error = match reply.result() {
        Ok(_) => anyhow::bail!("a broken mesh was refined"),
        Err(e) => decode::<RpcError>(&e.payload().to_bytes())?,
    };
    assert!(error.body.message.contains("mesh"), "{error:?}");
    Ok(())
}
