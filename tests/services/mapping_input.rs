//! No input can exhaust or freeze the mapping service: a running `cairn serve mapping`, fed by
//! the test over zenoh (no simulator, so that every stamp is the test's), is sent bad input —
//! refine requests beyond every bound, readings stamped far in the future, out of order, with
//! rates no sensor gives, and a clock that restarts — and must refuse each with its code or
//! count it, answer in bounded time, and keep estimating.

// Test code: an unwrap that fails is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::{Duration, Instant};

use crate::harness::{EVENT_TIMEOUT, Sub, TestSite, next, rpc, subscribe};
use anyhow::{Context, Result};
use cairn_fabric::probe;
use cairn_protocol::keys::RpcMethod;
use cairn_protocol::messages::{
    GnssFix, GnssFixQuality, ImuSample, JointState, Pose, PoseEstimate, RefineMode, RefinePoseRequest, RefinedPose,
    Rejected, RpcCode, TriangleMesh,
};
use cairn_protocol::{ServiceName, SiteKeys, Stamped, encode};

const STEP_NS: u64 = 5_000_000;

async fn put_at<T: cairn_protocol::Message>(
    session: &zenoh::Session,
    key: String,
    stamp_ns: u64,
    body: T,
) -> Result<()> {
    let bytes = encode(&Stamped::new(0, stamp_ns, "", "test", body))?;
    session.put(key, bytes).await.map_err(|e| anyhow::anyhow!("{e}"))
}

fn level_imu() -> ImuSample {
    ImuSample {
        angular_velocity: [0.0; 3],
        linear_acceleration: [0.0, 0.0, 9.81],
        orientation_xyzw: None,
    }
}

fn joint_state() -> JointState {
    JointState {
        names: cairn_site_config::JOINT_NAMES.iter().map(|s| s.to_string()).collect(),
        positions: vec![0.0, 0.0, -1.0, 0.0, 0.0, 0.5],
        ..JointState::default()
    }
}

fn fix() -> GnssFix {
    GnssFix {
        position_enu: [3.0, -2.0, 1.5],
        std_dev: [0.01, 0.01, 0.02],
        quality: GnssFixQuality::RtkFixed,
        satellites: 20,
        heading_deg: Some(30.0),
    }
}

/// A standing machine's readings, as a driver publishes them: IMU every 5 ms, joints every
/// 10 ms, GNSS every 100 ms.
struct Driver {
    session: zenoh::Session,
    keys: SiteKeys,
}

impl Driver {
    /// Publishes steps from `from` until the estimate starts (a pose comes out): each key is
    /// its own stream, and a fix or a joint state may reach the worker after the IMU samples
    /// stamped after it. Returns the next step.
    async fn start(&self, poses: &Sub, epoch_ns: u64, from: u64) -> Result<u64> {
        let deadline = Instant::now() + EVENT_TIMEOUT;
        let mut step = from;
        loop {
            anyhow::ensure!(Instant::now() < deadline, "the estimate did not start");
            self.steps(epoch_ns, step, step + 20).await?;
            step += 20;
            if let Ok(pose) = tokio::time::timeout(Duration::from_millis(500), poses.recv_async()).await {
                pose.map_err(|e| anyhow::anyhow!("{e}"))?;
                return Ok(step);
            }
        }
    }

    /// Publishes steps `from..to` stamped `epoch_ns + k · 5 ms`; returns the last IMU stamp.
    async fn steps(&self, epoch_ns: u64, from: u64, to: u64) -> Result<u64> {
        for k in from..to {
            let t = epoch_ns + k * STEP_NS;
            if k.is_multiple_of(20) {
                put_at(&self.session, self.keys.gnss(), t, fix()).await?;
            }
            if k.is_multiple_of(2) {
                put_at(&self.session, self.keys.joint_states(), t, joint_state()).await?;
            }
            put_at(&self.session, self.keys.imu(), t, level_imu()).await?;
        }
        Ok(epoch_ns + (to - 1) * STEP_NS)
    }
}

/// Reads poses until one is stamped within `stamps_ns`; fails on a pose stamped `never_ns`.
async fn pose_in(poses: &Sub, stamps_ns: std::ops::Range<u64>, never_ns: &[u64]) -> Result<Stamped<PoseEstimate>> {
    let deadline = Instant::now() + EVENT_TIMEOUT;
    loop {
        anyhow::ensure!(Instant::now() < deadline, "no pose stamped in {stamps_ns:?} ns");
        let pose = next::<PoseEstimate>(poses).await?;
        anyhow::ensure!(
            !never_ns.contains(&pose.stamp_ns),
            "a refused reading was used: {pose:?}"
        );
        if stamps_ns.contains(&pose.stamp_ns) {
            return Ok(pose);
        }
    }
}

/// Reads poses until one is stamped `stamp_ns` or later (on the same clock).
async fn pose_at_or_after(poses: &Sub, stamp_ns: u64, never_ns: &[u64]) -> Result<Stamped<PoseEstimate>> {
    pose_in(poses, stamp_ns..stamp_ns + 1_000_000_000_000, never_ns).await
}

async fn metric(session: &zenoh::Session, keys: &SiteKeys, name: &str) -> Result<u64> {
    crate::harness::metric(session, keys, ServiceName::Mapping, name).await
}

/// Waits, pose by pose, until mapping's metric `name` reaches `at_least`.
async fn wait_metric(session: &zenoh::Session, keys: &SiteKeys, poses: &Sub, name: &str, at_least: u64) -> Result<()> {
    let deadline = Instant::now() + EVENT_TIMEOUT;
    loop {
        let value = metric(session, keys, name).await?;
        if value >= at_least {
            return Ok(());
        }
        anyhow::ensure!(Instant::now() < deadline, "{name} stays at {value}, below {at_least}");
        next::<PoseEstimate>(poses).await.context("no pose while waiting")?;
    }
}

/// A 30 cm ball (an octahedron subdivided twice and pushed out onto the sphere).
fn ball() -> (Vec<[f32; 3]>, Vec<[u32; 3]>) {
    let mut vertices: Vec<[f32; 3]> = vec![
        [1.0, 0.0, 0.0],
        [-1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, -1.0, 0.0],
        [0.0, 0.0, 1.0],
        [0.0, 0.0, -1.0],
    ];
    let mut triangles: Vec<[u32; 3]> = vec![
        [0, 2, 4],
        [2, 1, 4],
        [1, 3, 4],
        [3, 0, 4],
        [2, 0, 5],
        [1, 2, 5],
        [3, 1, 5],
        [0, 3, 5],
    ];
    for _ in 0..2 {
        let mut next = Vec::new();
        for [a, b, c] in triangles {
            let mut mid = |i: u32, j: u32| {
                let (p, q) = (vertices[i as usize], vertices[j as usize]);
                vertices.push([(p[0] + q[0]) / 2.0, (p[1] + q[1]) / 2.0, (p[2] + q[2]) / 2.0]);
                (vertices.len() - 1) as u32
            };
            let (ab, bc, ca) = (mid(a, b), mid(b, c), mid(c, a));
            next.extend([[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]);
        }
        triangles = next;
    }
    for v in &mut vertices {
        let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        *v = v.map(|c| c / n * 0.3);
    }
    (vertices, triangles)
}

async fn refine_code(session: &zenoh::Session, keys: &SiteKeys, request: RefinePoseRequest) -> Result<RpcCode> {
    let started = Instant::now();
    let reply = rpc::<RefinePoseRequest, RefinedPose>(
        session,
        keys.rpc(ServiceName::Mapping, RpcMethod::RefinePose),
        request,
        EVENT_TIMEOUT,
    )
    .await?;
    // Bounded inputs mean bounded work: every refusal comes at once.
    anyhow::ensure!(
        started.elapsed() < Duration::from_secs(5),
        "the refusal took {:?}",
        started.elapsed()
    );
    match reply {
        Ok(r) => anyhow::bail!("refined {r:?}"),
        Err(e) => Ok(e.code),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn refine_requests_beyond_every_bound_are_refused_at_once_with_bad_request() -> Result<()> {
    let mut site = TestSite::new("mapping-refine-bounds", |_| {})?;
    site.start(&[ServiceName::Mapping]).await?;
    let session = site.session().await?;
    let keys = site.keys.clone();
    let params = site.config.mapping.refine.clone();
    let (vertices, triangles) = ball();
    let request = |vertices: &[[f32; 3]], triangles: &[[u32; 3]]| RefinePoseRequest {
        mesh: TriangleMesh::new(vertices, triangles),
        initial: Pose::IDENTITY,
        mode: RefineMode::Local,
    };
    // A good model, but nothing mapped yet.
    assert_eq!(
        refine_code(&session, &keys, request(&vertices, &triangles)).await?,
        RpcCode::NotReady
    );
    let mut cases: Vec<(&str, RefinePoseRequest)> = Vec::new();
    let mut huge = vertices.clone();
    huge[5] = [f32::MAX, f32::MAX, 0.0];
    cases.push(("a vertex at f32::MAX", request(&huge, &triangles)));
    huge[5] = [0.0, f32::NAN, 0.0];
    cases.push(("a NaN vertex", request(&huge, &triangles)));
    huge[5] = [0.0, 0.0, f32::INFINITY];
    cases.push(("an infinite vertex", request(&huge, &triangles)));
    // Within the coordinate bound, but a surface of billions of samples: one large triangle
    // many times over.
    let r = params.max_model_radius as f32 * 0.99;
    let big = [[r, 0.0, 0.0], [-r / 2.0, r * 0.86, 0.0], [-r / 2.0, -r * 0.86, 0.0]];
    cases.push((
        "a surface of billions of samples",
        request(&big, &vec![[0, 1, 2]; params.max_triangles]),
    ));
    cases.push((
        "too many vertices",
        request(&vec![[0.0, 0.0, 0.1]; params.max_vertices + 1], &triangles),
    ));
    cases.push((
        "too many triangles",
        request(&vertices, &vec![[0, 1, 2]; params.max_triangles + 1]),
    ));
    let mut degenerate = triangles.clone();
    degenerate[3] = [1, 1, 2];
    cases.push(("a degenerate triangle", request(&vertices, &degenerate)));
    let mut dangling = triangles.clone();
    dangling[3] = [1, 2, vertices.len() as u32];
    cases.push(("a triangle naming no vertex", request(&vertices, &dangling)));
    let tiny: Vec<[f32; 3]> = vertices.iter().map(|v| v.map(|c| c / 100.0)).collect();
    cases.push(("a model too small to sample", request(&tiny, &triangles)));
    for (what, initial) in [
        (
            "a NaN initial pose",
            Pose {
                translation: [f64::NAN, 0.0, 0.0],
                ..Pose::IDENTITY
            },
        ),
        (
            "a non-unit rotation",
            Pose {
                rotation_xyzw: [0.0, 0.0, 0.0, 3.0],
                ..Pose::IDENTITY
            },
        ),
        (
            "an initial position off the site",
            Pose {
                translation: [1e12, 0.0, 0.0],
                ..Pose::IDENTITY
            },
        ),
    ] {
        cases.push((
            what,
            RefinePoseRequest {
                initial,
                ..request(&vertices, &triangles)
            },
        ));
    }
    for (what, request) in cases {
        let code = refine_code(&session, &keys, request).await.context(what)?;
        assert_eq!(code, RpcCode::BadRequest, "{what}");
    }
    // The service is still there.
    probe::ping(&session, &keys, ServiceName::Mapping, EVENT_TIMEOUT).await?;
    Ok(())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_readings_are_refused_counted_and_do_not_freeze_the_estimate() -> Result<()> {
    let mut site = TestSite::new("mapping-bad-readings", |_| {})?;
    site.start(&[ServiceName::Mapping]).await?;
    let session = site.session().await?;
    let keys = site.keys.clone();
    let driver = Driver {
        session: session.clone(),
        keys: keys.clone(),
    };
    let poses = subscribe(&session, keys.machine_pose()).await?;
    let rejected = subscribe(&session, keys.rejected(ServiceName::Mapping)).await?;
    let epoch_ns = 1_000_000_000_000;
    // A second of good readings: the estimate starts and follows them.
    let mut step = driver.start(&poses, epoch_ns, 0).await?;
    while step < 200 {
        let last = driver.steps(epoch_ns, step, step + 20).await?;
        step += 20;
        pose_at_or_after(&poses, last, &[]).await?;
    }
    let now_ns = epoch_ns + (step - 1) * STEP_NS;

    // A reading stamped far in the future (and the largest stamp there is) would freeze the
    // estimate for good if it were taken; out-of-order joint states would break the
    // interpolation; rates beyond any sensor would make the attitude NaN.
    let future_ns = now_ns + 1_000_000 * 1_000_000_000;
    put_at(&session, keys.imu(), future_ns, level_imu()).await?;
    put_at(&session, keys.imu(), u64::MAX, level_imu()).await?;
    put_at(&session, keys.joint_states(), now_ns - 500_000_000, joint_state()).await?;
    put_at(&session, keys.gnss(), future_ns, fix()).await?;
    let spinning = ImuSample {
        angular_velocity: [1e30, 0.0, 0.0],
        ..level_imu()
    };
    put_at(&session, keys.imu(), now_ns + STEP_NS / 2, spinning).await?;
    let shaken = ImuSample {
        linear_acceleration: [0.0, f64::MAX, 9.81],
        ..level_imu()
    };
    put_at(&session, keys.imu(), now_ns + STEP_NS / 2, shaken).await?;
    // The readings beyond physical ranges are refused on arrival and reported.
    let mut reports = 0;
    while reports < 2 {
        let report = next::<Rejected>(&rejected).await.context("no rejection report")?;
        assert_eq!(report.body.key, keys.imu(), "{report:?}");
        assert!(report.body.error.contains("physical range"), "{report:?}");
        reports += 1;
    }
    // The estimate goes on at the readings' own time, and never takes the refused stamps.
    while step < 400 {
        let last = driver.steps(epoch_ns, step, step + 20).await?;
        step += 20;
        let pose = pose_at_or_after(&poses, last, &[future_ns, u64::MAX]).await?;
        assert!(pose.body.world_from_frame.translation.iter().all(|v| v.is_finite()));
        assert!(pose.body.world_from_frame.rotation_xyzw.iter().all(|v| v.is_finite()));
    }
    // The future IMU samples, the future fix and the late joint state: counted.
    wait_metric(&session, &keys, &poses, "inputs_refused", 4).await?;
    assert_eq!(metric(&session, &keys, "clock_restarts").await?, 0);
    Ok(())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_machine_clock_that_restarts_restarts_the_estimate_instead_of_freezing_it() -> Result<()> {
    let mut site = TestSite::new("mapping-clock-restart", |_| {})?;
    site.start(&[ServiceName::Mapping]).await?;
    let session = site.session().await?;
    let keys = site.keys.clone();
    let reset_after_s = site.config.mapping.estimator.clock_reset_after_s;
    let driver = Driver {
        session: session.clone(),
        keys: keys.clone(),
    };
    let poses = subscribe(&session, keys.machine_pose()).await?;
    let old_epoch_ns = 1_000_000_000_000;
    let mut step = driver.start(&poses, old_epoch_ns, 0).await?;
    while step < 200 {
        let last = driver.steps(old_epoch_ns, step, step + 20).await?;
        step += 20;
        pose_at_or_after(&poses, last, &[]).await?;
    }
    // The machine restarts: its clock counts from 5 s again. For `clock_reset_after_s` the
    // readings look like a jump and are refused; then the estimate restarts on the new clock.
    let new_epoch_ns = 5_000_000_000;
    let steps = ((reset_after_s + 1.0) / 0.005) as u64;
    let mut k = 0;
    while k < steps {
        driver.steps(new_epoch_ns, k, k + 20).await?;
        // Paced by the service's answers, so that the burst stays far below its input queue.
        probe::ping(&session, &keys, ServiceName::Mapping, EVENT_TIMEOUT).await?;
        k += 20;
    }
    let pose = pose_in(&poses, new_epoch_ns..old_epoch_ns, &[]).await?;
    assert!(
        // A reading of another key stamped just before the one that restarted it may follow:
        // each key has its own subscription, and under load (this binary runs two tests at a
        // time) one lagged another by over 100 ms. A restart taken too early would show at
        // the jump's first reading, a whole `clock_reset_after_s` (1 s) before.
        pose.stamp_ns + 300_000_000 >= new_epoch_ns + (reset_after_s * 1e9) as u64,
        "{} ns: the new clock was taken before the jump had held",
        pose.stamp_ns
    );
    assert_eq!(metric(&session, &keys, "clock_restarts").await?, 1);
    // And it follows the new clock from there.
    let last = driver.steps(new_epoch_ns, steps, steps + 40).await?;
    pose_in(&poses, last..old_epoch_ns, &[]).await?;
    Ok(())
}
