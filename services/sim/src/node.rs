//! The `sim` node: the machine interface (what a real driver would serve) plus the twin's
//! truth. Physics runs on its own thread at the site's rate, paced to real time, N× real time
//! or as fast as it can; commands reach it through a queue and every output is stamped with
//! simulated time, which it also publishes as the site clock.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::Context;
use cairn_fabric::{Node, Publisher, ShutdownReason};
use cairn_geometry::convert::pose_from_isometry;
use cairn_geometry::Joints;
use cairn_protocol::keys::LidarSide;
use cairn_protocol::messages::{
    Alert, Clock, ClockMode, GnssFix, GripperCommand, ImuSample, JointState, JointTrajectory, MachineTruth, MassProperties, OperatorCommand, PointCloud, Severity,
    StoneTruth,
};
use cairn_protocol::{Id, Stamped, U8Blob};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::lidar::{scan, LidarModel};
use crate::machine::Controller;
use crate::sensors::{GnssModel, ImuModel};
use crate::world::SimWorld;

enum Command {
    Trajectory(JointTrajectory),
    Gripper(GripperCommand),
    Operator(OperatorCommand),
}

/// Output rates in simulated time.
const JOINT_STATES_HZ: f64 = 100.0;
const IMU_HZ: f64 = 200.0;
const GNSS_HZ: f64 = 10.0;
const CLOCK_HZ: f64 = 50.0;
const MACHINE_TRUTH_HZ: f64 = 10.0;
const STONE_TRUTH_HZ: f64 = 1.0;

struct Outputs {
    joints: Publisher<JointState>,
    imu: Publisher<ImuSample>,
    gnss: Publisher<GnssFix>,
    lidar: [Publisher<PointCloud>; 2],
    clock: Publisher<Clock>,
    alert: Publisher<Alert>,
    machine_truth: Publisher<MachineTruth>,
    stone_truth: Vec<Publisher<StoneTruth>>,
}

/// A schedule in simulated nanoseconds.
struct Every {
    period_ns: u64,
    next_ns: u64,
}

impl Every {
    fn new(hz: f64, offset_ns: u64) -> Self {
        Self { period_ns: (1e9 / hz) as u64, next_ns: offset_ns }
    }
    fn due(&mut self, now_ns: u64) -> bool {
        if now_ns >= self.next_ns {
            self.next_ns += self.period_ns;
            true
        } else {
            false
        }
    }
}

pub async fn serve(node: Node) -> anyhow::Result<ShutdownReason> {
    let site = node.site().clone();
    let keys = node.keys().clone();
    let mut world = SimWorld::new(&site).context("cannot build the simulated site")?;
    tracing::info!(stones = world.stones.len(), "settling the stones on the terrain");
    let settled = world.settle(60.0);
    tracing::info!(settled, sim_seconds = world.time_ns as f64 / 1e9, "stones settled");

    let (tx, rx) = mpsc::channel::<Command>();
    let t = tx.clone();
    node.subscribe::<JointTrajectory, _>(&keys.cmd_trajectory(), move |m: Stamped<JointTrajectory>| {
        let _ = t.send(Command::Trajectory(m.body));
    })
    .await?;
    let t = tx.clone();
    node.subscribe::<GripperCommand, _>(&keys.cmd_gripper(), move |m: Stamped<GripperCommand>| {
        let _ = t.send(Command::Gripper(m.body));
    })
    .await?;
    node.subscribe::<OperatorCommand, _>(&keys.operator_command(), move |m: Stamped<OperatorCommand>| {
        let _ = tx.send(Command::Operator(m.body));
    })
    .await?;

    let mut stone_truth = Vec::with_capacity(world.stones.len());
    for s in &world.stones {
        stone_truth.push(node.publisher(&keys.truth_stone(&Id::parse("stone id", &s.shape.id)?)).await?);
    }
    let outputs = Outputs {
        joints: node.publisher(&keys.joint_states()).await?,
        imu: node.publisher(&keys.imu()).await?,
        gnss: node.publisher(&keys.gnss()).await?,
        lidar: [node.publisher(&keys.lidar(LidarSide::Left)).await?, node.publisher(&keys.lidar(LidarSide::Right)).await?],
        clock: node.publisher(&keys.clock()).await?,
        alert: node.publisher(&keys.machine_alert()).await?,
        machine_truth: node.publisher(&keys.truth_machine()).await?,
        stone_truth,
    };

    let stop = Arc::new(AtomicBool::new(false));
    let handle = tokio::runtime::Handle::current();
    let speed = site.sim.speed;
    let seed = match &site.inventory {
        cairn_site_config::InventoryConfig::Simulated { seed, .. } => *seed,
        cairn_site_config::InventoryConfig::Meshes { .. } => 0,
    };
    let controller = Controller::new(site.limits.clone());
    let lidar_model = LidarModel::vlp16(site.sim.lidar_range_std_dev);
    let gnss_model = GnssModel { std_dev: site.sim.gnss_std_dev, heading_std_dev_deg: 0.1 };
    let thread_stop = stop.clone();
    let sim = std::thread::Builder::new().name("sim-physics".into()).spawn(move || {
        run_loop(world, controller, rx, outputs, handle, thread_stop, speed, seed, lidar_model, gnss_model)
    })?;
    let reason = node.run_until_shutdown().await?;
    stop.store(true, Ordering::Relaxed);
    if sim.join().is_err() {
        tracing::error!("the physics thread panicked");
    }
    Ok(reason)
}

#[allow(clippy::too_many_arguments)]
fn run_loop(
    mut world: SimWorld,
    mut controller: Controller,
    commands: mpsc::Receiver<Command>,
    out: Outputs,
    rt: tokio::runtime::Handle,
    stop: Arc<AtomicBool>,
    speed: f64,
    seed: u64,
    lidar_model: LidarModel,
    gnss_model: GnssModel,
) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5e_5011);
    let imu_model = ImuModel::new(&mut rng);
    // Simulated time runs from the wall time at start, so that stamps read as dates.
    let epoch_ns = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0);
    let sim_start_ns = world.time_ns;
    let wall_start = Instant::now();
    let mode = if speed == 0.0 { ClockMode::AsFastAsPossible } else if speed == 1.0 { ClockMode::RealTime } else { ClockMode::Scaled(speed) };
    let mut joints_every = Every::new(JOINT_STATES_HZ, 0);
    let mut imu_every = Every::new(IMU_HZ, 0);
    let mut gnss_every = Every::new(GNSS_HZ, 0);
    let lidar_period_ns = (1e9 / lidar_model.rate_hz) as u64;
    // The two sensors are half a revolution apart, as two free-running units would be.
    let mut lidar_every = [Every::new(lidar_model.rate_hz, 0), Every::new(lidar_model.rate_hz, lidar_period_ns / 2)];
    let mut clock_every = Every::new(CLOCK_HZ, 0);
    let mut truth_every = Every::new(MACHINE_TRUTH_HZ, 0);
    let mut stones_every = Every::new(STONE_TRUTH_HZ, 0);
    let mut last_imu_attitude = world.model.forward(&world.world_from_chassis, &world.joints).world_from_imu.rotation;
    let mut last_imu_ns = 0u64;

    let publish_alert = |severity: Severity, code: &str, message: String, subject: Option<String>, stamp: u64| {
        let alert = Alert { severity, code: code.to_string(), message, subject };
        if let Err(e) = rt.block_on(out.alert.put_stamped(stamp, "", alert)) {
            tracing::warn!("{e}");
        }
    };
    let report = |r: &crate::machine::Refusal, stamp: u64| {
        tracing::warn!(code = r.code, subject = %r.subject, "refused: {}", r.message);
        publish_alert(Severity::Warning, r.code, r.message.clone(), Some(r.subject.clone()), stamp);
    };

    while !stop.load(Ordering::Relaxed) {
        let t = world.time_ns - sim_start_ns;
        let stamp = epoch_ns + t;
        while let Ok(command) = commands.try_recv() {
            match command {
                Command::Trajectory(tr) => {
                    if let Err(r) = controller.command_trajectory(&world, &tr, t) {
                        report(&r, stamp);
                    }
                }
                Command::Gripper(g) => {
                    if let Err(r) = controller.command_gripper(&mut world, &g, t) {
                        report(&r, stamp);
                    }
                }
                Command::Operator(o) => {
                    if let Some(e) = controller.operator(&o) {
                        tracing::warn!(code = e.code, "{}", e.message);
                        publish_alert(Severity::Critical, e.code, e.message, None, stamp);
                    }
                }
            }
        }
        for e in controller.update(&mut world, t) {
            tracing::info!(code = e.code, "{}", e.message);
            let severity = if e.code == "grasped" { Severity::Info } else { Severity::Warning };
            publish_alert(severity, e.code, e.message, None, stamp);
        }
        world.step();
        let t = world.time_ns - sim_start_ns;
        let stamp = epoch_ns + t;
        let poses = world.model.forward(&world.world_from_chassis, &world.joints);

        let put = |r: Result<(), cairn_fabric::NodeError>| {
            if let Err(e) = r {
                tracing::warn!("{e}");
            }
        };
        if joints_every.due(t) {
            let state = JointState {
                names: Joints::NAMES.iter().map(|s| s.to_string()).collect(),
                positions: world.joints.to_array().to_vec(),
                velocities: Vec::new(),
                efforts: Vec::new(),
            };
            put(rt.block_on(out.joints.put_stamped(stamp, "machine", state)));
        }
        if imu_every.due(t) {
            let attitude = poses.world_from_imu.rotation;
            let dt = (t - last_imu_ns) as f64 / 1e9;
            let sample = imu_model.sample(&last_imu_attitude, &attitude, dt.max(world.dt), &mut rng);
            last_imu_attitude = attitude;
            last_imu_ns = t;
            put(rt.block_on(out.imu.put_stamped(stamp, "imu", sample)));
        }
        if gnss_every.due(t) {
            put(rt.block_on(out.gnss.put_stamped(stamp, "world", gnss_model.fix(&poses, &mut rng))));
        }
        let mut scene = None;
        for (i, (every, sensor)) in lidar_every.iter_mut().zip([poses.world_from_lidar_left, poses.world_from_lidar_right]).enumerate() {
            if every.due(t) {
                let scene = scene.get_or_insert_with(|| world.scene());
                let s = scan(scene, &lidar_model, &sensor, &mut rng);
                let mut cloud = PointCloud::from_points(&s.points);
                cloud.rings = Some(U8Blob(s.rings));
                let frame = if i == 0 { "lidar_left" } else { "lidar_right" };
                put(rt.block_on(out.lidar[i].put_stamped(stamp, frame, cloud)));
            }
        }
        if clock_every.due(t) {
            put(rt.block_on(out.clock.put_stamped(stamp, "", Clock { time_ns: stamp, mode, paused: false })));
        }
        if truth_every.due(t) {
            let held_stone = world.grasp.map(|g| world.stones[g.stone].shape.id.clone());
            let truth = MachineTruth {
                world_from_chassis: pose_from_isometry(&poses.world_from_chassis),
                world_from_cabin: pose_from_isometry(&poses.world_from_cabin),
                world_from_gripper: pose_from_isometry(&poses.world_from_gripper),
                world_from_lidar_left: pose_from_isometry(&poses.world_from_lidar_left),
                world_from_lidar_right: pose_from_isometry(&poses.world_from_lidar_right),
                joints: JointState {
                    names: Joints::NAMES.iter().map(|s| s.to_string()).collect(),
                    positions: world.joints.to_array().to_vec(),
                    velocities: Vec::new(),
                    efforts: Vec::new(),
                },
                held_stone,
            };
            put(rt.block_on(out.machine_truth.put_stamped(stamp, "world", truth)));
        }
        if stones_every.due(t) {
            for (i, publisher) in out.stone_truth.iter().enumerate() {
                let (Some(pose), Some(s)) = (world.stone_pose(i), world.stones.get(i)) else { continue };
                let m = &s.shape.mass;
                let truth = StoneTruth {
                    stone_id: s.shape.id.clone(),
                    world_from_stone: pose_from_isometry(&pose),
                    mesh: s.shape.mesh.to_wire(),
                    mass: MassProperties {
                        volume: m.volume,
                        mass: m.mass,
                        density: m.mass / m.volume,
                        center_of_mass: m.center_of_mass.coords.into(),
                        inertia: [m.inertia[(0, 0)], m.inertia[(1, 1)], m.inertia[(2, 2)], m.inertia[(0, 1)], m.inertia[(0, 2)], m.inertia[(1, 2)]],
                    },
                };
                put(rt.block_on(publisher.put_stamped(stamp, "world", truth)));
            }
        }
        if speed > 0.0 {
            let due = wall_start + Duration::from_secs_f64(t as f64 / 1e9 / speed);
            if let Some(wait) = due.checked_duration_since(Instant::now()) {
                std::thread::sleep(wait);
            }
        }
    }
}
