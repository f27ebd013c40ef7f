//! Bad input from the network, sent over zenoh to a running scanning service: ragged, NaN and
//! oversized scans, joint states that are ragged, lack joints, come out of order or jump in
//! time, more scans waiting than the queue holds, and requests the rpcs must refuse. Each is
//! refused (or dropped) and counted, with the refusal's code, never a panic; the service stays
//! up and recovers from a jump. No simulator runs: the test is the machine.

// Test code: an unwrap that fails is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use crate::harness::{EVENT_TIMEOUT, TestSite, rpc};
use anyhow::{Context, Result};
use cairn_fabric::probe;
use cairn_protocol::keys::{LidarSide, RpcMethod};
use cairn_protocol::messages::{
    BuildModelRequest, JointState, PointCloud, RpcCode, RpcError, ScanMotionPlan, ScanMotionRequest, ServiceInfo,
    StoneModel,
};
use cairn_protocol::{F32x3Blob, Message, ServiceName, SiteKeys, Stamped};
use cairn_site_config::JOINT_NAMES;
use tokio::time::Instant;

const MS: u64 = 1_000_000;

/// Publishes `body` stamped `stamp_ns`, blocking rather than dropping under congestion.
async fn put_at<T: Message>(session: &zenoh::Session, key: &str, stamp_ns: u64, body: T) -> Result<()> {
    let bytes = cairn_protocol::encode(&Stamped::new(0, stamp_ns, "", "test", body))?;
    session
        .put(key, bytes)
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))
}

/// Joints where the scan station is in reach, the gripper between its limits.
const START: [f64; 6] = [0.7, 0.8, -1.8, -0.57, 0.0, 0.6];

fn joints(names: &[&str], positions: &[f64]) -> JointState {
    JointState {
        names: names.iter().map(|s| s.to_string()).collect(),
        positions: positions.to_vec(),
        velocities: Vec::new(),
        efforts: Vec::new(),
    }
}

fn start() -> JointState {
    joints(&JOINT_NAMES, &START)
}

/// A scan of `n` returns far beyond the gripper's reach: well formed, nothing of the stone.
fn far_scan(n: usize) -> PointCloud {
    PointCloud::from_points(&vec![[50.0, 0.0, 0.0]; n])
}

struct Scanning {
    session: zenoh::Session,
    keys: SiteKeys,
}

impl Scanning {
    async fn plan(&self, start: JointState) -> Result<std::result::Result<ScanMotionPlan, RpcError>> {
        let key = self.keys.rpc(ServiceName::Scanning, RpcMethod::ScanMotion);
        let request = ScanMotionRequest {
            stone_id: "stone-001".into(),
            start,
        };
        Ok(rpc::<_, ScanMotionPlan>(&self.session, key, request, EVENT_TIMEOUT)
            .await?
            .map(|r| r.body))
    }

    /// The code `build_model` refuses with (a model is a failure here).
    async fn build_refusal(&self, scan_id: u64, stone: &str) -> Result<RpcCode> {
        let key = self.keys.rpc(ServiceName::Scanning, RpcMethod::BuildModel);
        let request = BuildModelRequest {
            scan_id,
            stone_id: stone.into(),
            bed: None,
        };
        let reply = rpc::<_, StoneModel>(&self.session, key, request, EVENT_TIMEOUT).await?;
        Ok(reply.err().context("build_model made a model of nothing")?.code)
    }

    /// Pings until `done` holds of the answer: each answer is an event, and the whole wait has
    /// a deadline.
    async fn wait_until(&self, what: &str, done: impl Fn(&ServiceInfo) -> bool) -> Result<ServiceInfo> {
        let deadline = Instant::now() + EVENT_TIMEOUT;
        loop {
            let info = probe::ping(&self.session, &self.keys, ServiceName::Scanning, EVENT_TIMEOUT).await?;
            if done(&info) {
                return Ok(info);
            }
            anyhow::ensure!(
                Instant::now() < deadline,
                "{what}: not within {EVENT_TIMEOUT:?}: {info:?}"
            );
        }
    }
}

fn metric(info: &ServiceInfo, name: &str) -> u64 {
    info.metrics
        .iter()
        .find(|m| m.name == name)
        .map(|m| m.value)
        .unwrap_or(0)
}

/// (accepted, rejected) on `key`, over every recording's subscription to it.
fn input(info: &ServiceInfo, key: &str) -> (u64, u64) {
    info.inputs
        .iter()
        .filter(|i| i.key == key)
        .fold((0, 0), |(a, r), i| (a + i.accepted, r + i.rejected))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_input_is_refused_counted_and_survived() -> Result<()> {
    let mut site = TestSite::new("scanning-input", |s| {
        s.scanning.accumulate.max_points_per_scan = 1000;
        s.scanning.accumulate.max_pending_scans = 4;
    })?;
    site.start(&[ServiceName::Scanning]).await?;
    let scanning = Scanning {
        session: site.session().await?,
        keys: site.keys.clone(),
    };
    let session = &scanning.session;
    let k = site.keys.clone();
    let (joint_key, left, right) = (k.joint_states(), k.lidar(LidarSide::Left), k.lidar(LidarSide::Right));

    // The rpcs refuse bad requests by code.
    let mut lacking = start();
    lacking.names.remove(1);
    lacking.positions.remove(1);
    let mut not_finite = start();
    not_finite.positions[2] = f64::NAN;
    let mut shut = start();
    shut.positions[5] = 0.0;
    for (what, state, code) in [
        ("a start without the boom", lacking, RpcCode::BadRequest),
        ("a NaN start", not_finite, RpcCode::BadRequest),
        ("a shut gripper", shut, RpcCode::NoStoneHeld),
    ] {
        let refused = scanning
            .plan(state)
            .await?
            .err()
            .with_context(|| format!("{what} was planned"))?;
        assert_eq!(refused.code, code, "{what}: {refused:?}");
    }
    assert_eq!(scanning.build_refusal(1, "stone-001").await?, RpcCode::NotRecording);
    let plan = scanning.plan(start()).await?.map_err(|e| anyhow::anyhow!("{e:?}"))?;
    assert_eq!(
        scanning.build_refusal(plan.scan_id, "stone-002").await?,
        RpcCode::WrongStone
    );
    assert_eq!(
        scanning.build_refusal(plan.scan_id + 7, "stone-001").await?,
        RpcCode::NotRecording
    );

    // Joint states: ragged, lacking a joint, out of order and a jump into the future are
    // refused; the good ones around them are taken.
    let ragged = joints(&JOINT_NAMES, &START[..5]);
    let without_boom = joints(
        &[
            JOINT_NAMES[0],
            JOINT_NAMES[2],
            JOINT_NAMES[3],
            JOINT_NAMES[4],
            JOINT_NAMES[5],
        ],
        &[START[0], START[2], START[3], START[4], START[5]],
    );
    put_at(session, &joint_key, 1000 * MS, ragged).await?;
    put_at(session, &joint_key, 1000 * MS, without_boom).await?;
    put_at(session, &joint_key, 1000 * MS, start()).await?;
    put_at(session, &joint_key, 990 * MS, start()).await?;
    put_at(session, &joint_key, 3_600_000 * MS, start()).await?;
    put_at(session, &joint_key, 1010 * MS, start()).await?;
    let info = scanning
        .wait_until("six joint states", |i| {
            let (a, r) = input(i, &joint_key);
            a + r >= 6
        })
        .await?;
    assert_eq!(input(&info, &joint_key), (2, 4), "{info:?}");
    assert_eq!(metric(&info, "joint_states_refused"), 4);

    // Scans: ragged, all NaN, and over the size limit are refused.
    let mut ragged_scan = far_scan(3);
    ragged_scan.points = F32x3Blob(ragged_scan.points.0[..13].to_vec());
    put_at(session, &left, 1005 * MS, ragged_scan).await?;
    put_at(session, &left, 1005 * MS, PointCloud::from_points(&[[f32::NAN; 3]; 10])).await?;
    put_at(session, &left, 1005 * MS, far_scan(1001)).await?;
    // More scans waiting for a joint state after them than the queue holds: the oldest go.
    for i in 0..6 {
        put_at(session, &right, (1500 + i) * MS, far_scan(10)).await?;
    }
    let info = scanning
        .wait_until("the scans", |i| input(i, &left).1 >= 3 && input(i, &right).0 >= 6)
        .await?;
    assert_eq!(input(&info, &left), (0, 3), "{info:?}");
    assert_eq!(metric(&info, "scans_refused"), 3);
    assert_eq!(metric(&info, "scans_dropped"), 2, "{info:?}");

    // A stream that really jumped (a restarted clock): refused once, then the history restarts
    // from the two states that agree; the scans still waiting on the old times are given up,
    // and a scan older than the new history is refused.
    put_at(session, &joint_key, 100_000 * MS, start()).await?;
    put_at(session, &joint_key, 100_010 * MS, start()).await?;
    // Both states counted as well: the restart's metric may be seen before the input's count.
    let info = scanning
        .wait_until("the restart", |i| {
            let (a, r) = input(i, &joint_key);
            metric(i, "joint_restarts") >= 1 && a + r >= 8
        })
        .await?;
    assert_eq!(input(&info, &joint_key), (3, 5), "{info:?}");
    assert_eq!(metric(&info, "scans_without_joints"), 4, "{info:?}");
    put_at(session, &left, 1600 * MS, far_scan(10)).await?;
    scanning.wait_until("the old scan", |i| input(i, &left).1 >= 4).await?;

    // Scans placed, but nothing between the jaws: no stone is held. The joint states go first,
    // and are seen taken, so that the scans never wait on them (two keys are not ordered
    // against each other, and a burst of waiting scans would overflow the bounded queue).
    for i in 0..10u64 {
        put_at(session, &joint_key, (100_020 + 10 * i) * MS, start()).await?;
    }
    scanning
        .wait_until("the joint states around the scans", |i| input(i, &joint_key).0 >= 13)
        .await?;
    for i in 0..6u64 {
        put_at(session, &left, (100_015 + 10 * i) * MS, far_scan(10)).await?;
    }
    scanning
        .wait_until("six scans placed", |i| metric(i, "scans_placed") >= 6)
        .await?;
    assert_eq!(
        scanning.build_refusal(plan.scan_id, "stone-001").await?,
        RpcCode::NoStoneHeld
    );

    // A scan built before any scan arrived has too few.
    let plan = scanning.plan(start()).await?.map_err(|e| anyhow::anyhow!("{e:?}"))?;
    assert_eq!(
        scanning.build_refusal(plan.scan_id, "stone-001").await?,
        RpcCode::TooFewScans
    );
    // Through all of it the service stayed up.
    let info = probe::ping(session, &k, ServiceName::Scanning, EVENT_TIMEOUT).await?;
    assert_eq!(metric(&info, "models_refused"), 5, "{info:?}");
    Ok(())
}
