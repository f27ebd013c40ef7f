//! The `scanning` node: `scan_motion` plans the wrist motion and starts recording, `build_model`
//! turns what the LiDARs saw into a stone model, publishes it on `scanning/models/<id>` and
//! returns it. The mission keeps the inventory (in its journal), so a model is published once.
//!
//! The LiDAR, joint and gripper streams are subscribed only while a scan records: an idle node
//! loads nothing, and a fast stream left unread cannot stall the session.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use cairn_fabric::{Node, NodeError, Refusal, RpcRefusal, ShutdownReason, Subscription};
use cairn_geometry::convert::{isometry_from_pose, pose_from_isometry};
use cairn_geometry::{Joints, MachineModel};
use cairn_protocol::Id;
use cairn_protocol::keys::{LidarSide, RpcMethod};
use cairn_protocol::messages::{
    BuildModelRequest, JointState, ModelProvenance, PointCloud, PoseEstimate, ScanMotionPlan, ScanMotionRequest,
    StoneModel,
};
use nalgebra::Isometry3;

use crate::accumulate::{Accumulator, holds_something};
use crate::motion::MotionError;
use crate::motion::{scan_motion, to_trajectory};
use crate::reconstruct::ReconstructError;
use crate::{ScanError, model_from_points};
use cairn_protocol::messages::RpcCode;
use cairn_site_config::params::ScanningConfig;

struct Recording {
    scan_id: u64,
    stone_id: String,
    accumulator: Accumulator,
    world_from_gripper: Option<Isometry3<f64>>,
    started: Instant,
}

#[derive(Default)]
struct State {
    recording: Option<Recording>,
    /// Dropping these ends the recording's subscriptions.
    subscriptions: Vec<Subscription>,
    next_scan_id: u64,
}

struct Metrics {
    scans: Arc<AtomicU64>,
    returns_kept: Arc<AtomicU64>,
    returns_machine: Arc<AtomicU64>,
    models_built: Arc<AtomicU64>,
    models_refused: Arc<AtomicU64>,
    processing_ms: Arc<AtomicU64>,
}

pub async fn serve(node: Node) -> anyhow::Result<ShutdownReason> {
    let site = node.site().clone();
    let model = MachineModel::new(site.machine.clone());
    let state = Arc::new(Mutex::new(State {
        next_scan_id: 1,
        ..State::default()
    }));
    let metrics = Arc::new(Metrics {
        scans: node.metric("scans"),
        returns_kept: node.metric("returns_kept"),
        returns_machine: node.metric("returns_machine"),
        models_built: node.metric("models_built"),
        models_refused: node.metric("models_refused"),
        processing_ms: node.metric("last_processing_ms"),
    });

    {
        let (state, model, limits) = (state.clone(), model.clone(), site.limits.joints.clone());
        let params = site.scanning.clone();
        node.serve_rpc::<ScanMotionRequest, ScanMotionPlan, _>(RpcMethod::ScanMotion, move |node, request| {
            let start = joints_from_state(&request.body.start).map_err(Refusal::bad_request)?;
            if !holds_something(start.gripper, &limits) {
                return Err(ScanError::ShutOrOpen { opening: start.gripper }.into());
            }
            let waypoints = scan_motion(&model, &limits, &start, &params.motion)?;
            let mut s = state.lock().map_err(|_| Refusal::internal("the scanning state is poisoned"))?;
            let scan_id = s.next_scan_id;
            s.next_scan_id += 1;
            // A new scan replaces one never built: its returns belong to whatever was held then.
            s.subscriptions.clear();
            s.recording = Some(Recording {
                scan_id,
                stone_id: request.body.stone_id.clone(),
                accumulator: Accumulator::new(model.clone(), params.accumulate.clone()),
                world_from_gripper: None,
                started: Instant::now(),
            });
            drop(s);
            let subscriptions = tokio::task::block_in_place(|| tokio::runtime::Handle::current().block_on(record(node, &state)));
            let subscriptions = subscriptions.map_err(|e| Refusal::internal(format!("cannot record: {e}")))?;
            if let Ok(mut s) = state.lock() {
                s.subscriptions = subscriptions;
            }
            tracing::info!(scan_id, stone = %request.body.stone_id, waypoints = waypoints.len(), "scan motion planned; recording");
            Ok(ScanMotionPlan { scan_id, trajectory: to_trajectory(scan_id, &waypoints) })
        })
        .await?;
    }

    {
        let (state, metrics, limits) = (state.clone(), metrics.clone(), site.limits.joints.clone());
        let params = site.scanning.clone();
        let density = site.inventory.density();
        node.serve_rpc::<BuildModelRequest, StoneModel, _>(RpcMethod::BuildModel, move |node, request| {
            let result = build(&state, &request.body, density, &limits, &params, &metrics);
            let model = match result {
                Ok(model) => model,
                Err(e) => {
                    metrics.models_refused.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!(stone = %request.body.stone_id, "no model: {e}");
                    return Err(e);
                }
            };
            metrics.models_built.fetch_add(1, Ordering::Relaxed);
            let key = Id::parse("stone id", &model.stone_id)
                .map(|id| node.keys().stone_model(&id))
                .map_err(Refusal::bad_request)?;
            let published = tokio::task::block_in_place(|| {
                tokio::runtime::Handle::current().block_on(node.put(&key, "stone", model.clone()))
            });
            published.map_err(|e| Refusal::internal(format!("the model was built but not published: {e}")))?;
            Ok(model)
        })
        .await?;
    }

    if let cairn_site_config::InventoryConfig::Meshes { folder, .. } = &site.inventory {
        import_inventory(&node, &site.resolve(folder), site.inventory.density(), &metrics).await?;
    }
    Ok(node.run_until_shutdown().await?)
}

/// Publishes a model for every mesh in the site's inventory folder; a file that cannot be a
/// model is reported by name and reason and skipped.
async fn import_inventory(
    node: &Node,
    folder: &std::path::Path,
    density: f64,
    metrics: &Metrics,
) -> anyhow::Result<()> {
    let results =
        tokio::task::block_in_place(|| crate::import::import_folder(folder, density, &node.site().scanning.model))?;
    for result in results {
        match result {
            Ok(imported) => {
                let provenance = ModelProvenance::Imported {
                    file: imported.file.display().to_string(),
                };
                let model = crate::wire::model_to_wire(&imported.stone_id, &imported.geometry, provenance);
                let key = node.keys().stone_model(&Id::parse("stone id", &imported.stone_id)?);
                node.put(&key, "stone", model).await?;
                metrics.models_built.fetch_add(1, Ordering::Relaxed);
                tracing::info!(stone = %imported.stone_id, file = %imported.file.display(), mass_kg = imported.geometry.mass.mass, "stone model imported");
            }
            Err(e) => {
                metrics.models_refused.fetch_add(1, Ordering::Relaxed);
                tracing::warn!("not imported: {e}");
            }
        }
    }
    Ok(())
}

fn joints_from_state(state: &JointState) -> Result<Joints, String> {
    cairn_geometry::joint_history::check_joint_state(state).map_err(|e| format!("start: {e}"))?;
    let mut joints = [f64::NAN; 6];
    for (name, value) in state.names.iter().zip(&state.positions) {
        if let Some(i) = Joints::index(name) {
            joints[i] = *value;
        }
    }
    if let Some(missing) = Joints::NAMES
        .iter()
        .zip(&joints)
        .find(|(_, v)| v.is_nan())
        .map(|(n, _)| n)
    {
        return Err(format!("start: the joint state lacks {missing}"));
    }
    Ok(Joints::from_array(joints))
}

/// The subscriptions of one recording: both LiDARs, the joint states, and the state estimate's
/// gripper pose (for where the stone is in the world when the model is built).
async fn record(node: &Node, state: &Arc<Mutex<State>>) -> Result<Vec<Subscription>, NodeError> {
    let keys = node.keys().clone();
    let mut subscriptions = Vec::new();
    for side in LidarSide::BOTH {
        let state = state.clone();
        subscriptions.push(
            node.subscribe_checked_while::<PointCloud, _, _>(&keys.lidar(side), move |m| {
                let mut s = state.lock().map_err(|_| "poisoned".to_string())?;
                match s.recording.as_mut() {
                    Some(r) => r.accumulator.scan(side, m.stamp_ns, &m.body).map_err(|e| e.to_string()),
                    None => Ok(()),
                }
            })
            .await?,
        );
    }
    let joints_state = state.clone();
    subscriptions.push(
        node.subscribe_checked_while::<JointState, _, _>(&keys.joint_states(), move |m| {
            let mut s = joints_state.lock().map_err(|_| "poisoned".to_string())?;
            match s.recording.as_mut() {
                Some(r) => r
                    .accumulator
                    .joint_state(m.stamp_ns, &m.body)
                    .map_err(|e| e.to_string()),
                None => Ok(()),
            }
        })
        .await?,
    );
    let gripper_state = state.clone();
    subscriptions.push(
        node.subscribe_checked_while::<PoseEstimate, _, _>(&keys.gripper_pose(), move |m| {
            let pose = isometry_from_pose("world_from_frame", &m.body.world_from_frame)?;
            if let Ok(mut s) = gripper_state.lock()
                && let Some(r) = s.recording.as_mut()
            {
                r.world_from_gripper = Some(pose);
            }
            Ok::<(), cairn_geometry::GeometryError>(())
        })
        .await?,
    );
    Ok(subscriptions)
}

fn build(
    state: &Arc<Mutex<State>>,
    request: &BuildModelRequest,
    density: f64,
    limits: &[cairn_site_config::JointLimit],
    params: &ScanningConfig,
    metrics: &Metrics,
) -> Result<StoneModel, Refusal> {
    // Take the recording out: its subscriptions end, and the (long) fit runs without the lock.
    let recording = {
        let mut s = state
            .lock()
            .map_err(|_| Refusal::internal("the scanning state is poisoned"))?;
        match &s.recording {
            Some(r) if r.scan_id == request.scan_id => {}
            Some(r) => {
                return Err(Refusal::new(
                    RpcCode::NotRecording,
                    format!("scan {} is not recording (scan {} is)", request.scan_id, r.scan_id),
                ));
            }
            None => {
                return Err(Refusal::new(
                    RpcCode::NotRecording,
                    format!("scan {} is not recording: call scan_motion first", request.scan_id),
                ));
            }
        }
        s.subscriptions.clear();
        s.recording.take()
    };
    let Some(mut r) = recording else {
        return Err(Refusal::internal("the recording vanished"));
    };
    if r.stone_id != request.stone_id {
        return Err(Refusal::new(
            RpcCode::WrongStone,
            format!("scan {} was of {}, not {}", r.scan_id, r.stone_id, request.stone_id),
        ));
    }
    r.accumulator.process();
    let c = &r.accumulator.counters;
    metrics.scans.fetch_add(c.scans, Ordering::Relaxed);
    metrics.returns_kept.fetch_add(c.kept, Ordering::Relaxed);
    metrics.returns_machine.fetch_add(c.machine, Ordering::Relaxed);
    if c.placed < params.accumulate.min_scans {
        return Err(ScanError::TooFewScans {
            scans: c.placed,
            needed: params.accumulate.min_scans,
        }
        .into());
    }
    if c.between_jaws < params.accumulate.min_returns_between_jaws {
        return Err(ScanError::EmptyGripper {
            returns: c.between_jaws,
            scans: c.placed,
        }
        .into());
    }
    let opening = r.accumulator.opening().unwrap_or(0.0);
    if !holds_something(opening, limits) {
        return Err(ScanError::ShutOrOpen { opening }.into());
    }
    let started = Instant::now();
    let bounds = r.accumulator.jaw_bounds();
    let points = r.accumulator.points();
    let scanned = tokio::task::block_in_place(|| {
        model_from_points(points, &bounds, density, &params.reconstruct, &params.model)
    })?;
    let processing_s = started.elapsed().as_secs_f64();
    metrics
        .processing_ms
        .store((processing_s * 1000.0) as u64, Ordering::Relaxed);
    let stats = &scanned.stats;
    let provenance = ModelProvenance::Scan {
        scan_id: r.scan_id,
        points: stats.points_used as u64,
        seen_fraction: stats.seen_fraction,
        jaw_fraction: stats.jaw_fraction,
        unseen_fraction: stats.unseen_fraction,
        rms_residual: stats.rms_residual,
        processing_s,
    };
    let mut model = crate::wire::model_to_wire(&request.stone_id, &scanned.geometry, provenance);
    let gripper_from_stone = scanned.geometry.input_from_stone;
    model.gripper_from_stone = Some(pose_from_isometry(&gripper_from_stone));
    model.world_from_stone = r
        .world_from_gripper
        .map(|w| pose_from_isometry(&(w * gripper_from_stone)));
    tracing::info!(
        stone = %request.stone_id,
        scan_id = r.scan_id,
        returns = stats.points_used,
        seen = stats.seen_fraction,
        mass_kg = scanned.geometry.mass.mass,
        recorded_s = r.started.elapsed().as_secs_f64(),
        processing_s,
        "stone model built"
    );
    Ok(model)
}

impl RpcRefusal for ScanError {
    fn code(&self) -> RpcCode {
        match self {
            ScanError::ShutOrOpen { .. } | ScanError::EmptyGripper { .. } => RpcCode::NoStoneHeld,
            ScanError::TooFewScans { .. } => RpcCode::TooFewScans,
            ScanError::Reconstruct(ReconstructError::TooFewPoints { .. }) => RpcCode::TooFewPoints,
            ScanError::Reconstruct(ReconstructError::NotClosed { .. }) => RpcCode::ScanNotClosed,
            ScanError::Model(_) => RpcCode::Internal,
        }
    }
}

impl RpcRefusal for MotionError {
    fn code(&self) -> RpcCode {
        // The start is the caller's: a station out of reach from it, or a motion breaking a
        // limit from there, is the request's fault.
        RpcCode::BadRequest
    }
}
