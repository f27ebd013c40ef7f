//! The scanning service between the simulator and a sequencer, each its own process: an empty
//! gripper is refused; a stone put into the gripper (sim scenario, never the machine interface)
//! is scanned by executing the planned motion, and its model comes back, is published on its
//! key and matches the twin's true stone. Refusals are judged by their code, and every wait has
//! a deadline.

// Test code: an unwrap that fails is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::Duration;

use crate::harness::{EVENT_TIMEOUT, Sub, TestSite, next, put, rpc, subscribe};
use anyhow::{Context, Result};
use cairn_protocol::keys::RpcMethod;
use cairn_protocol::messages::{
    BuildModelRequest, JointState, ModelProvenance, RpcCode, ScanMotionPlan, ScanMotionRequest, SimScenario,
    StoneModel, StoneTruth,
};
use cairn_protocol::{Id, ServiceName};
use tokio::time::Instant;

async fn joints(session: &zenoh::Session, key: String) -> Result<JointState> {
    let sub = subscribe(session, key).await?;
    Ok(next::<JointState>(&sub).await?.body)
}

/// The next joint state that satisfies `done`, before `deadline`.
async fn joints_until(sub: &Sub, deadline: Instant, done: impl Fn(&JointState) -> bool) -> Result<JointState> {
    loop {
        let state = tokio::time::timeout_at(deadline, next::<JointState>(sub))
            .await
            .context("the awaited joint state did not come before the deadline")??
            .body;
        if done(&state) {
            return Ok(state);
        }
    }
}

fn opening(state: &JointState) -> f64 {
    state
        .names
        .iter()
        .position(|n| n == "gripper")
        .map(|i| state.positions[i])
        .unwrap_or(f64::NAN)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_held_stone_is_scanned_into_a_model_that_matches_the_truth() -> Result<()> {
    let mut site = TestSite::new("scanning", |s| {
        s.sim.speed = 3.0;
        // The watchdog counts site time: at 3× its 500 ms are 167 ms of wall clock, which a
        // loaded 2-core CI machine (the mission tests' services beside it) stalled the scan's
        // stream for once. 1.5 s of site time keeps the real machine's 500 ms of wall clock.
        s.limits.watchdog_ms = 1500;
    })?;
    site.start(&[ServiceName::Sim, ServiceName::Scanning]).await?;
    let session = site.session().await?;
    let k = site.keys.clone();
    let scan_motion = k.rpc(ServiceName::Scanning, RpcMethod::ScanMotion);
    let build_model = k.rpc(ServiceName::Scanning, RpcMethod::BuildModel);
    let stone = "stone-001";
    let models = subscribe(&session, k.stone_model(&Id::parse("stone", stone)?)).await?;

    // The parked gripper is open and empty: the scan records, sees nothing between the jaws,
    // and says so.
    let start = joints(&session, k.joint_states()).await?;
    let empty = rpc::<_, ScanMotionPlan>(
        &session,
        scan_motion.clone(),
        ScanMotionRequest {
            stone_id: stone.into(),
            start,
        },
        EVENT_TIMEOUT,
    )
    .await?
    .map_err(|e| anyhow::anyhow!("{}: {}", e.method, e.message))?
    .body;
    // Let a second of machine time (ten scans per LiDAR) pass.
    let sub = subscribe(&session, k.joint_states()).await?;
    let deadline = Instant::now() + EVENT_TIMEOUT;
    for _ in 0..100 {
        joints_until(&sub, deadline, |_| true).await?;
    }
    drop(sub);
    let refused = rpc::<_, StoneModel>(
        &session,
        build_model.clone(),
        BuildModelRequest {
            scan_id: empty.scan_id,
            stone_id: stone.into(),
            bed: None,
        },
        EVENT_TIMEOUT,
    )
    .await?;
    let error = refused.err().context("a model of an empty gripper")?;
    assert_eq!(error.code, RpcCode::NoStoneHeld, "{error:?}");

    put(
        &session,
        k.sim_scenario(),
        SimScenario::PutStoneInGripper { stone_id: stone.into() },
    )
    .await?;
    let sub = subscribe(&session, k.joint_states()).await?;
    let held = joints_until(&sub, Instant::now() + EVENT_TIMEOUT, |state| opening(state) < 0.99).await?;
    drop(sub);

    // The scan: the sequencer's part is to execute the motion, feeding the watchdog.
    let plan = rpc::<_, ScanMotionPlan>(
        &session,
        scan_motion.clone(),
        ScanMotionRequest {
            stone_id: stone.into(),
            start: held,
        },
        EVENT_TIMEOUT,
    )
    .await?
    .map_err(|e| anyhow::anyhow!("{}: {}", e.method, e.message))?
    .body;
    let trajectory = plan.trajectory.clone();
    let last = trajectory
        .points
        .last()
        .context("an empty scan motion")?
        .positions
        .clone();
    let sub = subscribe(&session, k.joint_states()).await?;
    let mut feed = tokio::time::interval(Duration::from_millis(100));
    let deadline = Instant::now() + Duration::from_secs(180);
    loop {
        tokio::select! {
            _ = feed.tick() => put(&session, k.cmd_trajectory(), trajectory.clone()).await?,
            _ = tokio::time::sleep_until(deadline) => anyhow::bail!("the scan motion did not finish"),
            state = next::<JointState>(&sub) => {
                let state = state?.body;
                let there = trajectory.joint_names.iter().zip(&last).all(|(name, goal)| {
                    state.names.iter().position(|n| n == name).is_some_and(|i| (state.positions[i] - goal).abs() < 1e-3)
                });
                if there {
                    break;
                }
            }
        }
    }
    drop(sub);
    let model = rpc::<_, StoneModel>(
        &session,
        build_model.clone(),
        BuildModelRequest {
            scan_id: plan.scan_id,
            stone_id: stone.into(),
            bed: None,
        },
        Duration::from_secs(60),
    )
    .await?
    .map_err(|e| anyhow::anyhow!("{}: {}", e.method, e.message))?
    .body;
    let published = next::<StoneModel>(&models).await?.body;
    assert_eq!(published, model, "the published model is the one returned");

    let truth_sub = subscribe(&session, k.truth_stone(&Id::parse("stone", stone)?)).await?;
    let truth = next::<StoneTruth>(&truth_sub).await?.body;
    let volume_error = (model.mass.volume - truth.mass.volume).abs() / truth.mass.volume;
    assert!(
        volume_error < 0.1,
        "volume {} m³ against {} m³",
        model.mass.volume,
        truth.mass.volume
    );
    assert!((model.mass.density - 2700.0).abs() < 1e-6);
    // The inventory's density spread is the mass's uncertainty.
    let spread = site.config.inventory.density_std_dev();
    assert!(
        (model.mass.mass_std_dev - model.mass.volume * spread).abs() < 1e-6 && model.mass.mass_std_dev > 0.0,
        "{:?}",
        model.mass
    );
    assert!(
        matches!(model.provenance, Some(ModelProvenance::Scan { seen_fraction, .. }) if seen_fraction > 0.3),
        "{:?}",
        model.provenance
    );
    assert!(model.gripper_from_stone.is_some());
    assert!(model.faces.len() >= 4 && !model.edges.is_empty() && !model.convex_parts.is_empty());
    assert!(model.edges.iter().any(|e| e.descriptor.len() == 33));
    // The mesh on the wire is closed and is the solid whose mass properties came with it.
    let mesh = cairn_scanning::wire::mesh_from_wire(&model)?;
    mesh.check_closed()?;
    let volume = mesh.mass_properties(1.0)?.volume;
    assert!(
        (volume - model.mass.volume).abs() < 1e-3 * model.mass.volume,
        "{volume} against {}",
        model.mass.volume
    );

    // Once built, the scan is over.
    let again = rpc::<_, StoneModel>(
        &session,
        build_model,
        BuildModelRequest {
            scan_id: plan.scan_id,
            stone_id: stone.into(),
            bed: None,
        },
        EVENT_TIMEOUT,
    )
    .await?;
    let again = again.err().context("a second model of one scan")?;
    assert_eq!(again.code, RpcCode::NotRecording, "{again:?}");
    Ok(())
}
