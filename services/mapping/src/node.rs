//! The `mapping` node: the machine's sensor streams in; the state estimate (cabin and gripper,
//! at IMU rate), the map, the elevation grid and stone detections out; `refine_pose` served.
//!
//! Subscriptions only check and queue; one worker thread owns the `Pipeline` (registration is
//! CPU work that must not stall the network tasks).

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, mpsc};
use std::time::{Duration, Instant};

use cairn_fabric::{Node, NodeError, Publisher, Refusal, RpcRefusal, ShutdownReason, StopFlag};
use cairn_geometry::Mesh;
use cairn_geometry::convert::{isometry_from_pose, pose_from_isometry};
use cairn_geometry::grid::voxel_downsample;
use cairn_geometry::segment::elevation_grid;
use cairn_protocol::keys::{LidarSide, RpcMethod};
use cairn_protocol::messages::{
    ElevationGrid, GnssFix, GraspHint, ImuSample, JointState, PointCloud, PoseEstimate, RefineMode as WireMode,
    RefinePoseRequest, RefinedPose, StoneDetection, StoneDetections,
};
use cairn_protocol::{F32Blob, F32x3Blob, Stamped};
use nalgebra::Point3;

use cairn_site_config::params::MappingOutputParams;

use crate::detect::{DetectParams, DetectionTracker, detect_stones};
use crate::estimator::{check_gnss, check_imu, check_joint_state};
use crate::pipeline::Pipeline;
use crate::refine::{RefineError, RefineMode, RefineParams, refine_pose};
use cairn_protocol::messages::RpcCode;

enum Input {
    Imu(u64, ImuSample),
    Gnss(u64, GnssFix),
    Joints(u64, JointState),
    Scan(LidarSide, u64, PointCloud),
}

struct Outputs {
    cabin: Publisher<PoseEstimate>,
    gripper: Publisher<PoseEstimate>,
}

struct MapOutputs {
    map: Publisher<PointCloud>,
    elevation: Publisher<ElevationGrid>,
    stones: Publisher<StoneDetections>,
}

struct Metrics {
    scans: Arc<AtomicU64>,
    scans_dropped: Arc<AtomicU64>,
    points_invalid: Arc<AtomicU64>,
    points_out_of_range: Arc<AtomicU64>,
    points_self: Arc<AtomicU64>,
    inputs_refused: Arc<AtomicU64>,
    registration_us: Arc<AtomicU64>,
    map_points: Arc<AtomicU64>,
}

fn queue<T>(
    tx: mpsc::SyncSender<Input>,
    what: &'static str,
    check: impl Fn(&T) -> Result<(), String>,
    wrap: fn(u64, T) -> Input,
) -> impl FnMut(Stamped<T>) -> Result<(), String> {
    move |m: Stamped<T>| {
        check(&m.body)?;
        tx.try_send(wrap(m.stamp_ns, m.body))
            .map_err(|_| format!("{what}: mapping is behind, the input queue is full"))
    }
}

pub async fn serve(node: Node) -> anyhow::Result<ShutdownReason> {
    let site = node.site().clone();
    let keys = node.keys().clone();
    let pipeline = Pipeline::new(&site);
    let outputs_params = site.mapping.outputs.clone();
    let (tx, rx) = mpsc::sync_channel::<Input>(outputs_params.input_queue);
    node.subscribe_checked::<ImuSample, _, _>(
        &keys.imu(),
        queue(
            tx.clone(),
            "imu",
            |m| check_imu(m).map_err(|e| e.to_string()),
            Input::Imu,
        ),
    )
    .await?;
    node.subscribe_checked::<GnssFix, _, _>(
        &keys.gnss(),
        queue(
            tx.clone(),
            "gnss",
            |m| check_gnss(m).map_err(|e| e.to_string()),
            Input::Gnss,
        ),
    )
    .await?;
    node.subscribe_checked::<JointState, _, _>(
        &keys.joint_states(),
        queue(
            tx.clone(),
            "joint_states",
            |m| check_joint_state(m).map_err(|e| e.to_string()),
            Input::Joints,
        ),
    )
    .await?;
    for side in LidarSide::BOTH {
        let tx = tx.clone();
        node.subscribe_checked::<PointCloud, _, _>(&keys.lidar(side), move |m| {
            let n = m
                .body
                .checked_len()
                .map_err(|e| format!("{} scan: {e}", side.as_str()))?;
            if n == 0 {
                return Err(format!("{} scan is empty", side.as_str()));
            }
            tx.try_send(Input::Scan(side, m.stamp_ns, m.body))
                .map_err(|_| "mapping is behind, the input queue is full".to_string())
        })
        .await?;
    }
    let outputs = Outputs {
        cabin: node.publisher(&keys.machine_pose()).await?,
        gripper: node.publisher(&keys.gripper_pose()).await?,
    };
    let map_outputs = MapOutputs {
        map: node.publisher(&keys.map()).await?,
        elevation: node.publisher(&keys.elevation()).await?,
        stones: node.publisher(&keys.stone_detections()).await?,
    };
    let metrics = Metrics {
        scans: node.metric("scans_registered"),
        scans_dropped: node.metric("scans_dropped"),
        points_invalid: node.metric("points_invalid"),
        points_out_of_range: node.metric("points_out_of_range"),
        points_self: node.metric("points_self_filtered"),
        inputs_refused: node.metric("inputs_refused"),
        registration_us: node.metric("last_registration_us"),
        map_points: node.metric("map_points"),
    };
    // The rpc reads the latest map snapshot; the worker replaces it at each publication.
    let snapshot: Arc<Mutex<Arc<Vec<Point3<f64>>>>> = Arc::new(Mutex::new(Arc::new(Vec::new())));
    let rpc_snapshot = snapshot.clone();
    let refine_params = site.mapping.refine.clone();
    node.serve_rpc::<RefinePoseRequest, RefinedPose, _>(RpcMethod::RefinePose, move |_, request| {
        let map = rpc_snapshot
            .lock()
            .map(|m| m.clone())
            .map_err(|_| Refusal::internal("the map is unavailable"))?;
        tokio::task::block_in_place(|| refine(&request.body, &map, &refine_params))
    })
    .await?;
    drop(tx);
    let rt = tokio::runtime::Handle::current();
    let (maps_tx, maps_rx) = mpsc::sync_channel::<MapJob>(1);
    let publish_rt = rt.clone();
    let publisher = node.spawn_worker("mapping-publish", {
        let (params, publish) = (site.mapping.detect.clone(), outputs_params.clone());
        move |_| {
            publish_maps(maps_rx, map_outputs, snapshot, publish_rt, &params, &publish);
            Ok::<(), std::convert::Infallible>(())
        }
    })?;
    let worker = node.spawn_worker("mapping", move |stop| {
        run(pipeline, rx, outputs, metrics, maps_tx, rt, stop, &outputs_params);
        Ok::<(), std::convert::Infallible>(())
    })?;
    let outcome = node.alive_until_shutdown().await;
    // The worker's last publications need the session: stop it before closing. It holds the
    // map queue's sender: once it ends, so does the publisher.
    publisher.request_stop();
    worker.stop().await;
    publisher.stop().await;
    node.close().await;
    Ok(outcome?)
}

fn refine(request: &RefinePoseRequest, map: &[Point3<f64>], params: &RefineParams) -> Result<RefinedPose, Refusal> {
    if map.is_empty() {
        return Err(Refusal::new(
            RpcCode::NotReady,
            "no map yet: nothing has been registered",
        ));
    }
    let (vertices, triangles) = request
        .mesh
        .decode()
        .map_err(|e| Refusal::bad_request(format!("mesh: {e}")))?;
    let mesh = Mesh {
        vertices: vertices
            .iter()
            .map(|v| Point3::new(v[0] as f64, v[1] as f64, v[2] as f64))
            .collect(),
        triangles,
    };
    let initial = isometry_from_pose("initial", &request.initial).map_err(Refusal::bad_request)?;
    let mode = match request.mode {
        WireMode::Local => RefineMode::Local,
        WireMode::MultiStart => RefineMode::MultiStart,
        WireMode::Global => RefineMode::Global,
    };
    let r = refine_pose(&mesh, &initial, map, mode, params)?;
    Ok(RefinedPose {
        world_from_stone: pose_from_isometry(&r.world_from_stone),
        fitness: r.fitness,
        rmse: r.rmse,
        scene_points: r.scene_points as u32,
    })
}

// The worker owns every piece it needs; a struct for them comes with the pipeline entry point.
#[allow(clippy::too_many_arguments)]
fn run(
    mut pipeline: Pipeline,
    rx: mpsc::Receiver<Input>,
    out: Outputs,
    metrics: Metrics,
    maps: mpsc::SyncSender<MapJob>,
    rt: tokio::runtime::Handle,
    stop: StopFlag,
    publish: &MappingOutputParams,
) {
    let put = |r: Result<(), NodeError>| {
        if let Err(e) = r {
            tracing::warn!("{e}");
        }
    };
    let mut last_publish = Instant::now();
    let mut scans_at_publish = 0;
    while !stop.is_raised() {
        cairn_fabric::fault::point("mapping.worker");
        let input = match rx.recv_timeout(Duration::from_millis(100)) {
            Ok(input) => Some(input),
            Err(mpsc::RecvTimeoutError::Timeout) => None,
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
        };
        let refused = match input {
            Some(Input::Imu(t, m)) => {
                let r = pipeline.imu(t, &m);
                if let Some(state) = pipeline.estimator.latest().filter(|s| r.is_ok() && s.stamp_ns == t) {
                    let poses = pipeline.estimator.poses(&state);
                    let estimate = |pose| PoseEstimate {
                        world_from_frame: pose_from_isometry(pose),
                        std_dev: state.std_dev,
                    };
                    put(rt.block_on(out.cabin.put_stamped(t, "cabin", estimate(&state.world_from_cabin))));
                    put(rt.block_on(
                        out.gripper
                            .put_stamped(t, "gripper", estimate(&poses.world_from_gripper)),
                    ));
                }
                r.err()
            }
            Some(Input::Gnss(t, m)) => pipeline.gnss(t, &m).err(),
            Some(Input::Joints(t, m)) => pipeline.joint_states(t, &m).err(),
            Some(Input::Scan(side, t, cloud)) => {
                pipeline.queue_scan(side, t, cloud);
                None
            }
            None => None,
        };
        if let Some(e) = refused {
            metrics.inputs_refused.fetch_add(1, Ordering::Relaxed);
            tracing::debug!("{e}");
        }
        let latest = pipeline.estimator.latest().map(|s| s.stamp_ns).unwrap_or(0);
        let started = Instant::now();
        let done = pipeline.process_scans();
        if !done.is_empty() {
            let per_scan = started.elapsed().as_micros() as u64 / done.len() as u64;
            metrics.registration_us.store(per_scan, Ordering::Relaxed);
            for (_, _, r) in &done {
                if let Err(e) = r {
                    tracing::debug!("{e}");
                }
            }
            let c = pipeline.counters;
            metrics.scans.store(c.scans, Ordering::Relaxed);
            metrics.scans_dropped.store(c.scans_dropped, Ordering::Relaxed);
            metrics.points_invalid.store(c.points_invalid, Ordering::Relaxed);
            metrics
                .points_out_of_range
                .store(c.points_out_of_range, Ordering::Relaxed);
            metrics.points_self.store(c.points_self, Ordering::Relaxed);
        }
        if last_publish.elapsed().as_secs_f64() >= publish.period_s && pipeline.counters.scans > scans_at_publish {
            last_publish = Instant::now();
            scans_at_publish = pipeline.counters.scans;
            let points = pipeline.map_points();
            metrics.map_points.store(points.len() as u64, Ordering::Relaxed);
            let center = pipeline
                .world_from_chassis()
                .map(|c| [c.translation.x, c.translation.y])
                .unwrap_or([0.0, 0.0]);
            // A full queue means the last map is still being published: skip this one.
            let _ = maps.try_send(MapJob {
                stamp: latest,
                points,
                center,
            });
        }
    }
}

/// A map to publish: its stamp, points and the machine's position.
struct MapJob {
    stamp: u64,
    points: Vec<Point3<f64>>,
    center: [f64; 2],
}

/// Publishes maps on their own thread: segmentation of a large map takes longer than the
/// state estimate may stall.
fn publish_maps(
    jobs: mpsc::Receiver<MapJob>,
    out: MapOutputs,
    snapshot: Arc<Mutex<Arc<Vec<Point3<f64>>>>>,
    rt: tokio::runtime::Handle,
    params: &DetectParams,
    publish: &MappingOutputParams,
) {
    let put = |r: Result<(), NodeError>| {
        if let Err(e) = r {
            tracing::warn!("{e}");
        }
    };
    let mut tracker = DetectionTracker::new(params.track_distance);
    while let Ok(mut job) = jobs.recv() {
        // Only the newest map matters.
        while let Ok(newer) = jobs.try_recv() {
            job = newer;
        }
        let MapJob { stamp, points, center } = job;
        let coarse: Vec<[f32; 3]> = voxel_downsample(&points, publish.map_voxel)
            .iter()
            .map(|p| [p.x as f32, p.y as f32, p.z as f32])
            .collect();
        put(rt.block_on(out.map.put_stamped(stamp, "world", PointCloud::from_points(&coarse))));
        let grid = elevation_grid(
            points.iter(),
            center,
            publish.elevation_half_size,
            publish.elevation_cell,
        );
        put(rt.block_on(out.elevation.put_stamped(
            stamp,
            "world",
            ElevationGrid {
                origin: grid.origin,
                cell_size: grid.cell_size,
                columns: grid.columns as u32,
                rows: grid.rows as u32,
                heights: F32Blob::from_slice(&grid.heights),
            },
        )));
        let (mut detections, _) = detect_stones(&points, params);
        tracker.assign(&mut detections);
        let wire = StoneDetections {
            detections: detections
                .iter()
                .map(|d| StoneDetection {
                    detection_id: d.id.clone(),
                    points: F32x3Blob::from_slice(
                        &d.points
                            .iter()
                            .map(|p| [p.x as f32, p.y as f32, p.z as f32])
                            .collect::<Vec<_>>(),
                    ),
                    centroid: d.centroid.coords.into(),
                    extent: d.extent.into(),
                    grasp_hint: Some(GraspHint {
                        world_from_grasp: pose_from_isometry(&d.world_from_grasp),
                        jaw_opening: d.jaw_opening,
                    }),
                })
                .collect(),
        };
        put(rt.block_on(out.stones.put_stamped(stamp, "world", wire)));
        if let Ok(mut s) = snapshot.lock() {
            *s = Arc::new(points);
        }
    }
}

impl RpcRefusal for RefineError {
    fn code(&self) -> RpcCode {
        match self {
            RefineError::Model(_) => RpcCode::BadRequest,
            RefineError::NoScene { .. } | RefineError::Global(_) => RpcCode::NotFound,
            RefineError::PoorFit { .. } => RpcCode::PoorFit,
        }
    }
}
