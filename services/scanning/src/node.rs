//! The `scanning` node: `scan_motion` plans the wrist motion and starts recording, `build_model`
//! turns what the LiDARs saw into a stone model, publishes it on `scanning/models/<id>` and
//! returns it. The mission keeps the inventory (in its journal), so a model is published once.
//!
//! The node holds only the wire: the scan itself, with every check on it, is a `Scanner`. The
//! LiDAR, joint and gripper streams are subscribed only while a scan records: an idle node
//! loads nothing, and a fast stream left unread cannot stall the session.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use cairn_fabric::{Node, NodeError, Refusal, RpcRefusal, ShutdownReason, StreamConsumer, Subscription};
use cairn_geometry::MachineModel;
use cairn_geometry::convert::{isometry_from_pose, pose_from_isometry};
use cairn_protocol::Id;
use cairn_protocol::keys::{LidarSide, RpcMethod};
use cairn_protocol::messages::{
    BuildModelRequest, JointState, ModelProvenance, PointCloud, PoseEstimate, RpcCode, ScanMotionPlan,
    ScanMotionRequest, StoneModel,
};
use nalgebra::{Isometry3, Vector3};

use crate::accumulate::AccumulateCounters;
use crate::model::RockDensity;
use crate::motion::{MotionError, to_trajectory};
use crate::reconstruct::{HalfSpace, ReconstructError};
use crate::{ScanError, Scanner};

/// A bed farther than this from the tool point is not the ground the jaws picked from, m.
const MAX_BED_OFFSET: f64 = 5.0;

struct Recording {
    scan_id: u64,
    stone_id: String,
    scanner: Scanner,
    /// The scanner's counters as last added to the node's metrics.
    reported: AccumulateCounters,
    world_from_gripper: Option<Isometry3<f64>>,
    started: Instant,
}

#[derive(Default)]
struct State {
    recording: Option<Recording>,
    /// Dropping these ends the recording's subscriptions.
    subscriptions: Vec<Subscription>,
    /// Held while recording: a simulator running flat out waits for the scans to be taken in.
    consumer: Option<StreamConsumer>,
    next_scan_id: u64,
}

/// Reads one of the scanner's counters.
type Counter = fn(&AccumulateCounters) -> u64;

/// A metric that mirrors one of the scanner's counters, summed over recordings.
type Mirrored = (Arc<AtomicU64>, Counter);

struct Metrics {
    mirrored: Vec<Mirrored>,
    models_built: Arc<AtomicU64>,
    models_refused: Arc<AtomicU64>,
    processing_ms: Arc<AtomicU64>,
}

impl Metrics {
    fn new(node: &Node) -> Self {
        let counters: [(&str, Counter); 11] = [
            ("scans", |c| c.scans),
            ("scans_refused", |c| c.scans_refused),
            ("scans_dropped", |c| c.scans_dropped),
            ("scans_without_joints", |c| c.scans_without_joints),
            ("joint_states_refused", |c| c.joint_states_refused),
            ("joint_restarts", |c| c.joint_restarts),
            ("returns_kept", |c| c.kept),
            ("returns_machine", |c| c.machine),
            ("returns_invalid", |c| c.invalid),
            ("returns_over_limit", |c| c.over_limit),
            ("scans_placed", |c| c.placed),
        ];
        Self {
            mirrored: counters.iter().map(|(name, get)| (node.metric(name), *get)).collect(),
            models_built: node.metric("models_built"),
            models_refused: node.metric("models_refused"),
            processing_ms: node.metric("last_processing_ms"),
        }
    }

    /// Adds what the recording's counters gained since they were last reported.
    fn report(&self, recording: &mut Recording) {
        let now = recording.scanner.counters();
        for (metric, get) in &self.mirrored {
            metric.fetch_add(get(now).saturating_sub(get(&recording.reported)), Ordering::Relaxed);
        }
        recording.reported = now.clone();
    }
}

pub async fn serve(node: Node) -> anyhow::Result<ShutdownReason> {
    let site = node.site().clone();
    let model = MachineModel::new(site.machine.clone());
    let state = Arc::new(Mutex::new(State {
        next_scan_id: 1,
        ..State::default()
    }));
    let metrics = Arc::new(Metrics::new(&node));

    {
        let (state, metrics, model, site) = (state.clone(), metrics.clone(), model.clone(), site.clone());
        node.serve_rpc::<ScanMotionRequest, ScanMotionPlan, _>(RpcMethod::ScanMotion, move |node, request| {
            let scanner = Scanner::new(model.clone(), &site.limits.joints, &site.scanning);
            let waypoints = scanner.plan(&request.body.start)?;
            let mut s = state
                .lock()
                .map_err(|_| Refusal::internal("the scanning state is poisoned"))?;
            let scan_id = s.next_scan_id;
            s.next_scan_id += 1;
            // A new scan replaces one never built: its returns belong to whatever was held then.
            s.subscriptions.clear();
            s.consumer = None;
            s.recording = Some(Recording {
                scan_id,
                stone_id: request.body.stone_id.clone(),
                scanner,
                reported: AccumulateCounters::default(),
                world_from_gripper: None,
                started: Instant::now(),
            });
            drop(s);
            let subscriptions = tokio::task::block_in_place(|| {
                tokio::runtime::Handle::current().block_on(record(node, &state, &metrics))
            });
            let (subscriptions, consumer) =
                subscriptions.map_err(|e| Refusal::internal(format!("cannot record: {e}")))?;
            if let Ok(mut s) = state.lock() {
                s.subscriptions = subscriptions;
                s.consumer = Some(consumer);
            }
            tracing::info!(scan_id, stone = %request.body.stone_id, waypoints = waypoints.len(), "scan motion planned; recording");
            Ok(ScanMotionPlan {
                scan_id,
                trajectory: to_trajectory(scan_id, &waypoints),
            })
        })
        .await?;
    }

    {
        let (state, metrics) = (state.clone(), metrics.clone());
        let density = RockDensity::of_inventory(&site.inventory);
        node.serve_rpc::<BuildModelRequest, StoneModel, _>(RpcMethod::BuildModel, move |node, request| {
            let model = match build(&state, &request.body, &density, &metrics) {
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

    if let cairn_site_config::InventoryConfig::Meshes { folder, units, .. } = &site.inventory {
        import_inventory(
            &node,
            &site.resolve(folder),
            *units,
            &RockDensity::of_inventory(&site.inventory),
            &metrics,
        )
        .await?;
    }
    Ok(node.run_until_shutdown().await?)
}

/// Publishes a model for every mesh in the site's inventory folder; a file that cannot be a
/// model is reported by name and reason and skipped.
async fn import_inventory(
    node: &Node,
    folder: &std::path::Path,
    units: cairn_site_config::MeshUnits,
    density: &RockDensity,
    metrics: &Metrics,
) -> anyhow::Result<()> {
    let results = tokio::task::block_in_place(|| {
        crate::import::import_folder(folder, units, density, &node.site().scanning.model)
    })?;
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

/// Hands a message to the recording's scanner (if one records) and reports its counters; the
/// scanner's refusal counts the message as rejected.
fn feed(
    state: &Mutex<State>,
    metrics: &Metrics,
    input: impl FnOnce(&mut Scanner) -> Result<(), crate::AccumulateError>,
) -> Result<(), String> {
    let mut s = state.lock().map_err(|_| "the scanning state is poisoned".to_string())?;
    let Some(r) = s.recording.as_mut() else { return Ok(()) };
    let result = input(&mut r.scanner);
    metrics.report(r);
    result.map_err(|e| error_chain(&e))
}

/// An error with its sources, for the rejection report.
fn error_chain(error: &dyn std::error::Error) -> String {
    let mut message = error.to_string();
    let mut source = error.source();
    while let Some(cause) = source {
        message.push_str(": ");
        message.push_str(&cause.to_string());
        source = cause.source();
    }
    message
}

/// The subscriptions of one recording: both LiDARs, the joint states, and the state estimate's
/// gripper pose (for where the stone is in the world when the model is built).
async fn record(
    node: &Node,
    state: &Arc<Mutex<State>>,
    metrics: &Arc<Metrics>,
) -> Result<(Vec<Subscription>, StreamConsumer), NodeError> {
    let keys = node.keys().clone();
    let consumer = node.stream_consumer().await?;
    let mut subscriptions = Vec::new();
    for side in LidarSide::BOTH {
        let (state, metrics, progress) = (state.clone(), metrics.clone(), consumer.reporter());
        subscriptions.push(
            node.subscribe_checked_while::<PointCloud, _, _>(&keys.lidar(side), move |m| {
                let fed = feed(&state, &metrics, |scanner| scanner.scan(side, m.stamp_ns, &m.body));
                progress.taken_in(m.stamp_ns);
                fed
            })
            .await?,
        );
    }
    let (joints_state, joints_metrics) = (state.clone(), metrics.clone());
    subscriptions.push(
        node.subscribe_checked_while::<JointState, _, _>(&keys.joint_states(), move |m| {
            feed(&joints_state, &joints_metrics, |scanner| {
                scanner.joint_state(m.stamp_ns, &m.body)
            })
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
    Ok((subscriptions, consumer))
}

fn build(
    state: &Arc<Mutex<State>>,
    request: &BuildModelRequest,
    density: &RockDensity,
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
        // The scan of another stone stays recording: the request, not the scan, is wrong.
        if let Some(r) = s.recording.as_ref().filter(|r| r.stone_id != request.stone_id) {
            return Err(Refusal::new(
                RpcCode::WrongStone,
                format!("scan {} is of {}, not {}", r.scan_id, r.stone_id, request.stone_id),
            ));
        }
        s.subscriptions.clear();
        s.consumer = None;
        s.recording.take()
    };
    let Some(mut r) = recording else {
        return Err(Refusal::internal("the recording vanished"));
    };
    let bed = match &request.bed {
        Some(plane) => {
            let plane = plane
                .checked(MAX_BED_OFFSET)
                .map_err(|problem| Refusal::new(RpcCode::BadRequest, format!("bed: {problem}")))?;
            Some(HalfSpace {
                normal: Vector3::from(plane.normal),
                offset: plane.offset,
            })
        }
        None => None,
    };
    let started = Instant::now();
    let scanned = tokio::task::block_in_place(|| r.scanner.finish(density, bed));
    metrics.report(&mut r);
    let scanned = scanned?;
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
        mass_std_dev_kg = scanned.geometry.mass_std_dev,
        recorded_s = r.started.elapsed().as_secs_f64(),
        processing_s,
        "stone model built"
    );
    Ok(model)
}

impl RpcRefusal for ScanError {
    fn code(&self) -> RpcCode {
        match self {
            // The start is the caller's: joints that cannot be read, a station out of reach from
            // them, or a motion breaking a limit from there, are the request's fault.
            ScanError::Start(_) | ScanError::Motion(_) => RpcCode::BadRequest,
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
        RpcCode::BadRequest
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::accumulate::AccumulateError;
    use cairn_geometry::joint_history::JointStateError;

    #[test]
    fn every_scan_error_has_its_code_and_keeps_its_source() {
        let cases = [
            (
                ScanError::Start(AccumulateError::Joints(JointStateError::NotFinite {
                    joint: "boom".into(),
                })),
                RpcCode::BadRequest,
            ),
            (
                ScanError::Motion(MotionError::OutOfReach { pitch_deg: -90.0 }),
                RpcCode::BadRequest,
            ),
            (ScanError::ShutOrOpen { opening: 0.0 }, RpcCode::NoStoneHeld),
            (ScanError::EmptyGripper { returns: 0, scans: 9 }, RpcCode::NoStoneHeld),
            (ScanError::TooFewScans { scans: 1, needed: 5 }, RpcCode::TooFewScans),
            (
                ScanError::Reconstruct(ReconstructError::TooFewPoints { found: 3, needed: 2000 }),
                RpcCode::TooFewPoints,
            ),
            (
                ScanError::Reconstruct(ReconstructError::NotClosed {
                    unseen_percent: 40.0,
                    allowed_percent: 15.0,
                    gap_direction: [0.0, 0.0, 1.0],
                }),
                RpcCode::ScanNotClosed,
            ),
            (
                ScanError::Model(crate::model::ModelError::Mesh(
                    cairn_geometry::mesh::MeshError::NotClosed { a: 0, b: 1, faces: 1 },
                )),
                RpcCode::Internal,
            ),
        ];
        for (error, code) in cases {
            let refusal = Refusal::from(error.clone());
            assert_eq!(refusal.code, code, "{error:?}");
        }
        let refusal = Refusal::from(ScanError::Start(AccumulateError::Joints(JointStateError::NotFinite {
            joint: "boom".into(),
        })));
        assert!(refusal.message.contains("boom"), "the source is kept: {refusal}");
    }
}
