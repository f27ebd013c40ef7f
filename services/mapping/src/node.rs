//! The `mapping` node: the machine's sensor streams in; the state estimate (cabin and gripper,
//! at IMU rate), the map, the elevation grid and stone detections out; `refine_pose` served.
//!
//! The node is only the wire: subscriptions check and queue; one worker thread owns the
//! `Pipeline` (registration is CPU work that must not stall the network tasks) and feeds it;
//! another builds and publishes the map products.

use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, mpsc};
use std::time::{Duration, Instant};

use cairn_fabric::{Node, NodeError, ProgressReporter, Publisher, Refusal, RpcRefusal, ShutdownReason, StopFlag};
use cairn_geometry::convert::{isometry_from_pose, pose_from_isometry};
use cairn_geometry::registration::GlobalError;
use cairn_protocol::keys::{LidarSide, RpcMethod};
use cairn_protocol::messages::{
    ElevationGrid, GnssFix, ImuSample, JointState, PointCloud, PoseEstimate, RefinePoseRequest, RefinedPose, RpcCode,
    StoneDetections,
};
use cairn_protocol::{F32Blob, Stamped};
use nalgebra::Point3;

use crate::estimator::{InputError, check_gnss, check_imu, check_joint_state};
use crate::pipeline::{Counters, Input, MapProducer, MapProducts, MapSnapshot, Pipeline, PipelineError, check_scan};
use crate::refine::{RefineError, RefineParams, model_from_wire, refine_pose};

/// Why a subscription refused a message before queueing it.
#[derive(Debug, thiserror::Error)]
enum Refused {
    #[error(transparent)]
    Input(#[from] InputError),
    #[error(transparent)]
    Scan(#[from] PipelineError),
    #[error("{what}: mapping is behind, the input queue is full")]
    QueueFull { what: &'static str },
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
    scans_settling: Arc<AtomicU64>,
    points_invalid: Arc<AtomicU64>,
    points_out_of_range: Arc<AtomicU64>,
    points_self: Arc<AtomicU64>,
    cells_taken: Arc<AtomicU64>,
    inputs_refused: Arc<AtomicU64>,
    clock_restarts: Arc<AtomicU64>,
    registration_us: Arc<AtomicU64>,
    map_points: Arc<AtomicU64>,
}

impl Metrics {
    fn store(&self, c: &Counters) {
        self.scans.store(c.scans, Ordering::Relaxed);
        self.scans_dropped.store(c.scans_dropped, Ordering::Relaxed);
        self.scans_settling.store(c.scans_settling, Ordering::Relaxed);
        self.points_invalid.store(c.points_invalid, Ordering::Relaxed);
        self.points_out_of_range.store(c.points_out_of_range, Ordering::Relaxed);
        self.points_self.store(c.points_self, Ordering::Relaxed);
        self.cells_taken.store(c.cells_taken, Ordering::Relaxed);
        self.inputs_refused.store(c.inputs_refused, Ordering::Relaxed);
        self.clock_restarts.store(c.clock_restarts, Ordering::Relaxed);
    }
}

/// A subscription handler that checks a message and queues it for the worker.
fn queue<T>(
    tx: mpsc::SyncSender<Input>,
    what: &'static str,
    check: impl Fn(&T) -> Result<(), Refused>,
    wrap: fn(u64, T) -> Input,
) -> impl FnMut(Stamped<T>) -> Result<(), Refused> {
    move |m: Stamped<T>| {
        check(&m.body)?;
        tx.try_send(wrap(m.stamp_ns, m.body))
            .map_err(|_| Refused::QueueFull { what })
    }
}

/// The LiDAR scans in the worker's queue, against their bound: a worker slower than the
/// LiDARs (a twin run faster than real time on a small machine) would otherwise fill the
/// queue with scans, lag the state estimate by seconds and refuse the IMU and GNSS with them.
struct ScanBacklog {
    queued: AtomicUsize,
    at_most: usize,
    skipped: Arc<AtomicU64>,
}

impl ScanBacklog {
    /// Takes a place for one more scan, or counts it skipped.
    fn admit(&self) -> bool {
        let admitted = self
            .queued
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| {
                (n < self.at_most).then_some(n + 1)
            })
            .is_ok();
        if !admitted && self.skipped.fetch_add(1, Ordering::Relaxed).is_multiple_of(1000) {
            tracing::info!(
                skipped = self.skipped.load(Ordering::Relaxed),
                "mapping is behind the LiDARs: scans are skipped (`scans_skipped_behind`)"
            );
        }
        admitted
    }

    /// Gives a scan's place back as the worker takes it.
    fn taken(&self) {
        let _ = self
            .queued
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| n.checked_sub(1));
    }
}

/// A subscription handler that checks a scan and queues it for the worker, unless the worker
/// already has `ScanBacklog::at_most` scans waiting.
fn queue_scan(
    tx: mpsc::SyncSender<Input>,
    side: LidarSide,
    backlog: Arc<ScanBacklog>,
) -> impl FnMut(Stamped<PointCloud>) -> Result<(), Refused> {
    move |m: Stamped<PointCloud>| {
        check_scan(side, &m.body)?;
        if !backlog.admit() {
            return Ok(());
        }
        let input = Input::Scan {
            side,
            stamp_ns: m.stamp_ns,
            cloud: m.body,
        };
        tx.try_send(input).map_err(|_| {
            backlog.taken();
            Refused::QueueFull { what: side.as_str() }
        })
    }
}

pub async fn serve(node: Node) -> anyhow::Result<ShutdownReason> {
    let site = node.site().clone();
    let keys = node.keys().clone();
    let params = site.mapping.clone();
    let pipeline = Pipeline::new(&site);
    let (tx, rx) = mpsc::sync_channel::<Input>(params.outputs.input_queue);
    let estimator = params.estimator.clone();
    node.subscribe_checked::<ImuSample, _, _>(
        &keys.imu(),
        queue(
            tx.clone(),
            "imu",
            move |m| Ok(check_imu(m, &estimator)?),
            |stamp_ns, sample| Input::Imu { stamp_ns, sample },
        ),
    )
    .await?;
    let estimator = params.estimator.clone();
    node.subscribe_checked::<GnssFix, _, _>(
        &keys.gnss(),
        queue(
            tx.clone(),
            "gnss",
            move |m| Ok(check_gnss(m, &estimator)?),
            |stamp_ns, fix| Input::Gnss { stamp_ns, fix },
        ),
    )
    .await?;
    node.subscribe_checked::<JointState, _, _>(
        &keys.joint_states(),
        queue(
            tx.clone(),
            "joint_states",
            |m| Ok(check_joint_state(m)?),
            |stamp_ns, state| Input::Joints { stamp_ns, state },
        ),
    )
    .await?;
    let backlog = Arc::new(ScanBacklog {
        queued: AtomicUsize::new(0),
        at_most: params.outputs.scans_queued_at_most,
        skipped: node.metric("scans_skipped_behind"),
    });
    for side in LidarSide::BOTH {
        node.subscribe_checked::<PointCloud, _, _>(&keys.lidar(side), queue_scan(tx.clone(), side, backlog.clone()))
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
        scans_settling: node.metric("scans_settling"),
        points_invalid: node.metric("points_invalid"),
        points_out_of_range: node.metric("points_out_of_range"),
        points_self: node.metric("points_self_filtered"),
        cells_taken: node.metric("map_cells_taken_with_a_stone"),
        inputs_refused: node.metric("inputs_refused"),
        clock_restarts: node.metric("clock_restarts"),
        registration_us: node.metric("last_registration_us"),
        map_points: node.metric("map_points"),
    };
    // The rpc reads the latest map snapshot; the publisher replaces it at each publication.
    let snapshot: Arc<Mutex<Arc<Vec<Point3<f64>>>>> = Arc::new(Mutex::new(Arc::new(Vec::new())));
    let rpc_snapshot = snapshot.clone();
    let refine_params = params.refine.clone();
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
    let (maps_tx, maps_rx) = mpsc::sync_channel::<MapSnapshot>(1);
    let publish_rt = rt.clone();
    let producer = MapProducer::new(&params);
    let publisher = node.spawn_worker("mapping-publish", move |_| {
        publish_maps(maps_rx, map_outputs, snapshot, publish_rt, producer);
        Ok::<(), std::convert::Infallible>(())
    })?;
    // Taking the streams: a simulator running flat out waits for what this reports.
    let consumer = node.stream_consumer().await?;
    let worker = Worker {
        progress: consumer.reporter(),
        pipeline,
        inputs: rx,
        backlog,
        outputs,
        metrics,
        maps: maps_tx,
        rt,
        publish_period: Duration::from_secs_f64(params.outputs.period_s),
    };
    let worker = node.spawn_worker("mapping", move |stop| {
        worker.run(stop);
        Ok::<(), std::convert::Infallible>(())
    })?;
    let outcome = node.alive_until_shutdown().await;
    // The worker's last publications need the session: stop it before closing. It holds the
    // map queue's sender: once it ends, so does the publisher.
    publisher.request_stop();
    worker.stop().await;
    publisher.stop().await;
    drop(consumer);
    node.close().await;
    Ok(outcome?)
}

/// The rpc: the request's model and pose from the wire, refined against the latest map.
fn refine(request: &RefinePoseRequest, map: &[Point3<f64>], params: &RefineParams) -> Result<RefinedPose, Refusal> {
    let mesh = model_from_wire(&request.mesh, params)?;
    let initial = isometry_from_pose("initial", &request.initial).map_err(RefineError::from)?;
    let r = refine_pose(&mesh, &initial, map, request.mode, params)?;
    Ok(RefinedPose {
        world_from_stone: pose_from_isometry(&r.world_from_stone),
        fitness: r.fitness,
        rmse: r.rmse,
        scene_points: r.scene_points as u32,
    })
}

/// The worker: owns the pipeline, feeds it the queued inputs and publishes what comes out.
struct Worker {
    pipeline: Pipeline,
    progress: ProgressReporter,
    inputs: mpsc::Receiver<Input>,
    backlog: Arc<ScanBacklog>,
    outputs: Outputs,
    metrics: Metrics,
    maps: mpsc::SyncSender<MapSnapshot>,
    rt: tokio::runtime::Handle,
    publish_period: Duration,
}

fn warn_on_error(r: Result<(), NodeError>) {
    if let Err(e) = r {
        tracing::warn!("{e}");
    }
}

impl Worker {
    fn run(mut self, stop: StopFlag) {
        let mut last_publish = Instant::now();
        let mut scans_at_publish = 0;
        while !stop.is_raised() {
            cairn_fabric::fault::point("mapping.worker");
            match self.inputs.recv_timeout(Duration::from_millis(100)) {
                Ok(input) => self.feed(input),
                Err(mpsc::RecvTimeoutError::Timeout) => {}
                Err(mpsc::RecvTimeoutError::Disconnected) => break,
            }
            let scans = self.pipeline.counters.scans;
            if last_publish.elapsed() >= self.publish_period && scans > scans_at_publish {
                last_publish = Instant::now();
                scans_at_publish = scans;
                let snapshot = self.pipeline.snapshot();
                self.metrics
                    .map_points
                    .store(snapshot.points.len() as u64, Ordering::Relaxed);
                // A full queue means the last map is still being published: skip this one.
                let _ = self.maps.try_send(snapshot);
            }
        }
    }

    fn feed(&mut self, input: Input) {
        let scan_ns = match &input {
            Input::Scan { stamp_ns, .. } => Some(*stamp_ns),
            _ => None,
        };
        if scan_ns.is_some() {
            self.backlog.taken();
            cairn_fabric::fault::delay("mapping.scan");
        }
        let fed = self.pipeline.feed(input);
        if let Some(stamp_ns) = scan_ns {
            self.progress.taken_in(stamp_ns);
        }
        if let Some(e) = &fed.refused {
            tracing::debug!("refused: {e}");
        }
        if let Some(pose) = &fed.pose {
            let estimate = |world_from_frame| PoseEstimate {
                world_from_frame: pose_from_isometry(world_from_frame),
                std_dev: pose.std_dev,
            };
            let out = &self.outputs;
            warn_on_error(
                self.rt.block_on(
                    out.cabin
                        .put_stamped(pose.stamp_ns, "cabin", estimate(&pose.world_from_cabin)),
                ),
            );
            warn_on_error(self.rt.block_on(out.gripper.put_stamped(
                pose.stamp_ns,
                "gripper",
                estimate(&pose.world_from_gripper),
            )));
        }
        for scan in &fed.scans {
            match &scan.result {
                Ok(_) => self
                    .metrics
                    .registration_us
                    .store(scan.elapsed.as_micros() as u64, Ordering::Relaxed),
                Err(e) => tracing::debug!("{e}"),
            }
        }
        self.metrics.store(&self.pipeline.counters);
    }
}

/// Builds and publishes the map products on their own thread: segmentation of a large map
/// takes longer than the state estimate may stall.
fn publish_maps(
    jobs: mpsc::Receiver<MapSnapshot>,
    out: MapOutputs,
    rpc_map: Arc<Mutex<Arc<Vec<Point3<f64>>>>>,
    rt: tokio::runtime::Handle,
    mut producer: MapProducer,
) {
    while let Ok(mut job) = jobs.recv() {
        // Only the newest map matters.
        while let Ok(newer) = jobs.try_recv() {
            job = newer;
        }
        let MapProducts {
            stamp_ns,
            points,
            coarse,
            elevation,
            detections,
        } = producer.produce(job);
        let to_f32 = |p: &Point3<f64>| [p.x as f32, p.y as f32, p.z as f32];
        let coarse: Vec<[f32; 3]> = coarse.iter().map(to_f32).collect();
        warn_on_error(rt.block_on(out.map.put_stamped(stamp_ns, "world", PointCloud::from_points(&coarse))));
        warn_on_error(rt.block_on(out.elevation.put_stamped(
            stamp_ns,
            "world",
            ElevationGrid {
                origin: elevation.origin,
                cell_size: elevation.cell_size,
                columns: elevation.columns as u32,
                rows: elevation.rows as u32,
                heights: F32Blob::from_slice(&elevation.heights),
            },
        )));
        let wire = StoneDetections {
            detections: detections.iter().map(|d| d.to_wire()).collect(),
        };
        warn_on_error(rt.block_on(out.stones.put_stamped(stamp_ns, "world", wire)));
        if let Ok(mut map) = rpc_map.lock() {
            *map = Arc::new(points);
        }
    }
}

impl RpcRefusal for RefineError {
    fn code(&self) -> RpcCode {
        match self {
            RefineError::TooLarge { .. }
            | RefineError::Wire(_)
            | RefineError::Mesh(_)
            | RefineError::NonFiniteVertex { .. }
            | RefineError::VertexOutOfRange { .. }
            | RefineError::DegenerateTriangle { .. }
            | RefineError::TooManySamples { .. }
            | RefineError::TooFewSamples { .. }
            | RefineError::Pose(_)
            | RefineError::InitialOutOfRange { .. } => RpcCode::BadRequest,
            RefineError::NoMap => RpcCode::NotReady,
            RefineError::NoScene { .. } => RpcCode::TooFewPoints,
            RefineError::Global(e) => match e {
                GlobalError::TooFewPoints { .. } | GlobalError::NoFeatures { .. } => RpcCode::TooFewPoints,
                GlobalError::NoConsistentGroup { .. } | GlobalError::TooFewInliers { .. } => RpcCode::NotFound,
                // The service's own data or parameters, not the caller's.
                GlobalError::NonFinite { .. } | GlobalError::LengthMismatch { .. } | GlobalError::BadParams(_) => {
                    RpcCode::Internal
                }
            },
            RefineError::PoorFit { .. } => RpcCode::PoorFit,
        }
    }
}
