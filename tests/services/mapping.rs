//! The mapping service between the simulator and its users, each its own process: the state
//! estimate arrives at the IMU's rate and agrees with the twin's truth, the map, elevation grid
//! and detections arrive and lie on the twin's stones; bad sensor input is counted and dropped;
//! the refine rpc refines a true stone and refuses a bad request with its code.
//! (Inputs meant to exhaust or freeze the service: `mapping_input.rs`.)

// Test code: an unwrap that fails is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;
use std::time::Instant;

use crate::harness::{EVENT_TIMEOUT, TestSite, next, put, rpc, subscribe};
use anyhow::{Context, Result};
use cairn_protocol::keys::{LidarSide, RpcMethod};
use cairn_protocol::messages::{
    ElevationGrid, ImuSample, MachineTruth, PointCloud, Pose, PoseEstimate, RefineMode, RefinePoseRequest, RefinedPose,
    Rejected, RpcCode, StoneDetections, StoneTruth, TriangleMesh,
};
use cairn_protocol::{ServiceName, Stamped, encode};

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
    let stone_truth = subscribe(&session, k.truth_stones_all()).await?;

    // One pose per IMU sample: measured over 2 s of the site's time (the stamps), so that a
    // slow machine running the twin slower than real time does not count against mapping,
    // while a pipeline that drops or skips samples does.
    let imu_hz = cairn_sim::twin::IMU_HZ;
    let mut stamps = Vec::new();
    for _ in 0..(2.0 * imu_hz) as usize {
        stamps.push(next::<PoseEstimate>(&pose).await?.stamp_ns);
    }
    let span_s = (stamps[stamps.len() - 1] - stamps[0]) as f64 / 1e9;
    let rate = (stamps.len() - 1) as f64 / span_s;
    println!("pose: {rate:.1} Hz over {span_s:.2} s of site time");
    assert!(
        rate > imu_hz / 1.5 && rate < imu_hz * 1.5,
        "pose at {rate} Hz, the IMU at {imu_hz} Hz"
    );
    assert!(stamps.windows(2).all(|w| w[1] > w[0]), "pose stamps go back");

    // The estimate follows the machine (the filter has had a moment).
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
    drop(map);
    drop(elevation);

    // The stones in view are detected: wait for a publication with detections, then hold each
    // detection to a true stone.
    let mut true_stones = BTreeMap::new();
    let deadline = Instant::now() + EVENT_TIMEOUT;
    let detections = loop {
        anyhow::ensure!(Instant::now() < deadline, "no stone detected within {EVENT_TIMEOUT:?}");
        let d = next::<StoneDetections>(&stones).await?;
        if !d.body.detections.is_empty() {
            break d;
        }
    };
    let count = match &site.config.inventory {
        cairn_site_config::InventoryConfig::Simulated { count, .. } => *count as usize,
        other => anyhow::bail!("the test site simulates its stones: {other:?}"),
    };
    while true_stones.len() < count {
        let s = next::<StoneTruth>(&stone_truth).await?;
        true_stones.insert(s.body.stone_id.clone(), s.body);
    }
    drop(stone_truth);
    drop(stones);
    for d in &detections.body.detections {
        assert!(d.grasp_hint.is_some() && d.points.len("points")? >= 25 && !d.detection_id.is_empty());
        let centroid = d.centroid;
        // Outside the stone's bounding sphere by at most the detection's own reach.
        let mut beyond = f64::INFINITY;
        for s in true_stones.values() {
            let (vertices, _) = s.mesh.decode()?;
            let radius = vertices
                .iter()
                .map(|v| v.iter().map(|c| (*c as f64).powi(2)).sum::<f64>().sqrt())
                .fold(0.0, f64::max);
            let from_centre = s
                .world_from_stone
                .translation
                .iter()
                .zip(&centroid)
                .map(|(a, b)| (a - b) * (a - b))
                .sum::<f64>()
                .sqrt();
            beyond = beyond.min(from_centre - radius);
        }
        assert!(
            beyond < 0.1,
            "detection {} at {centroid:?} lies {beyond} m outside every stone",
            d.detection_id
        );
    }

    // Bad input: a NaN IMU reading and an empty scan are refused and reported; NaN points are
    // dropped from an otherwise good scan, which is registered. The service goes on.
    let rejected = subscribe(&session, k.rejected(ServiceName::Mapping)).await?;
    let bad_imu = ImuSample {
        angular_velocity: [f64::NAN, 0.0, 0.0],
        linear_acceleration: [0.0, 0.0, 9.81],
        orientation_xyzw: None,
    };
    put(&session, k.imu(), bad_imu).await?;
    put(&session, k.lidar(LidarSide::Left), PointCloud::default()).await?;
    let mut refused_keys = Vec::new();
    while refused_keys.len() < 2 {
        let report = next::<Rejected>(&rejected).await.context("no rejection report")?;
        refused_keys.push(report.body.key);
    }
    refused_keys.sort();
    let mut expected = vec![k.imu(), k.lidar(LidarSide::Left)];
    expected.sort();
    assert_eq!(refused_keys, expected);
    drop(rejected);

    let invalid_before = metric(&session, &site, "points_invalid").await?;
    let mut points = vec![[f32::NAN, 1.0, 2.0], [f32::INFINITY, 0.0, 0.0], [1.0, f32::NAN, 1.0]];
    points.extend((0..200).map(|i| [5.0 + i as f32 * 0.01, 0.0, -1.0]));
    let pose = subscribe(&session, k.machine_pose()).await?;
    let stamp = next::<PoseEstimate>(&pose).await?.stamp_ns;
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
    // Paced by the poses (the worker's own output), not by sleeps.
    let deadline = Instant::now() + EVENT_TIMEOUT;
    while metric(&session, &site, "points_invalid").await? < invalid_before + 3 {
        anyhow::ensure!(Instant::now() < deadline, "the NaN points were not counted");
        next::<PoseEstimate>(&pose)
            .await
            .context("mapping stopped after bad input")?;
    }
    assert!(metric(&session, &site, "scans_registered").await? > 0);
    next::<PoseEstimate>(&pose)
        .await
        .context("mapping stopped after bad input")?;
    drop(pose);

    // The refine rpc brings a true stone closer than a guess 10 cm off (how close is the sweep
    // test's to measure: this map is young and seen from one place), and refuses a broken mesh
    // as a bad request.
    let refine = |mesh: TriangleMesh, initial: Pose| RefinePoseRequest {
        mesh,
        initial,
        mode: RefineMode::Local,
    };
    let key = k.rpc(ServiceName::Mapping, RpcMethod::RefinePose);
    let mut refined = 0;
    for stone in true_stones.values() {
        let truth = stone.world_from_stone;
        let mut initial = truth;
        initial.translation[0] += 0.1;
        match rpc::<_, RefinedPose>(
            &session,
            key.clone(),
            refine(stone.mesh.clone(), initial),
            EVENT_TIMEOUT,
        )
        .await?
        {
            Ok(r) => {
                let error = distance(&r.body.world_from_stone, &truth);
                println!("{}: refined to {error:.3} m of truth", stone.stone_id);
                assert!(
                    error < 0.1,
                    "{}: refined {error} m off, farther than the guess",
                    stone.stone_id
                );
                refined += 1;
            }
            // A stone out of the LiDARs' view is not in the map, or too little of it.
            Err(e) => {
                println!("{}: {:?} {}", stone.stone_id, e.code, e.message);
                assert!(
                    matches!(e.code, RpcCode::TooFewPoints | RpcCode::PoorFit),
                    "{}: {e:?}",
                    stone.stone_id
                );
            }
        }
    }
    assert!(refined >= 1, "no stone could be refined");
    let broken = refine(TriangleMesh::new(&[[0.0, 0.0, 0.0]], &[[0, 1, 2]]), Pose::IDENTITY);
    match rpc::<_, RefinedPose>(&session, key, broken, EVENT_TIMEOUT).await? {
        Ok(_) => anyhow::bail!("a broken mesh was refined"),
        Err(e) => assert_eq!(e.code, RpcCode::BadRequest, "{e:?}"),
    }
    Ok(())
}

async fn metric(session: &zenoh::Session, site: &TestSite, name: &str) -> Result<u64> {
    crate::harness::metric(session, &site.keys, ServiceName::Mapping, name).await
}
