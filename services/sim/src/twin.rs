//! The whole twin as one stepping machine: world, controller and sensor models on their
//! schedules. Each step returns what the machine interface would emit; the node only
//! publishes it. Pure: no network, benchmarkable.

use cairn_geometry::Joints;
use cairn_geometry::convert::pose_from_isometry;
use cairn_protocol::U8Blob;
use cairn_protocol::messages::{
    Alert, ChassisCommand, ContactReport, GnssFix, GripperCommand, ImuSample, JointState, JointTrajectory,
    MachineTruth, OperatorCommand, PointCloud, Severity, SimScenario, StoneTruth,
};
use cairn_site_config::{InventoryConfig, SiteConfig};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::lidar::{LidarModel, scan};
use crate::machine::{Controller, Refusal};
use crate::sensors::{GnssModel, ImuModel};
use crate::world::{SimError, SimWorld};

/// A command for the machine, as it arrives on the wire.
#[derive(Debug, Clone)]
pub enum Command {
    Chassis(ChassisCommand),
    Trajectory(JointTrajectory),
    Gripper(GripperCommand),
    Operator(OperatorCommand),
    /// Sim-only setup, from `sim/scenario`.
    Scenario(SimScenario),
}

/// What one step produced, each with its simulated time (ns since the twin began).
#[derive(Debug, Default)]
pub struct Emitted {
    pub joint_states: Option<JointState>,
    pub imu: Option<ImuSample>,
    pub gnss: Option<GnssFix>,
    /// Left and right.
    pub lidar: [Option<PointCloud>; 2],
    pub clock: bool,
    pub alerts: Vec<Alert>,
    pub machine_truth: Option<MachineTruth>,
    pub stone_truth: Vec<StoneTruth>,
    /// The machine's and the held stone's contacts since the last report, when there were any.
    pub contacts: Option<ContactReport>,
}

/// Output rates in simulated time.
pub const JOINT_STATES_HZ: f64 = 100.0;
pub const IMU_HZ: f64 = 200.0;
pub const GNSS_HZ: f64 = 10.0;
pub const CLOCK_HZ: f64 = 50.0;
pub const MACHINE_TRUTH_HZ: f64 = 10.0;
pub const STONE_TRUTH_HZ: f64 = 1.0;
pub const CONTACTS_HZ: f64 = 50.0;

/// A schedule in simulated nanoseconds.
struct Every {
    period_ns: u64,
    next_ns: u64,
}

impl Every {
    fn new(hz: f64, offset_ns: u64) -> Self {
        Self {
            period_ns: (1e9 / hz) as u64,
            next_ns: offset_ns,
        }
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

pub struct Twin {
    pub world: SimWorld,
    /// `sim.truth`: whether truth is emitted and scenario setup taken.
    truth: bool,
    pub controller: Controller,
    lidar: LidarModel,
    gnss: GnssModel,
    imu: ImuModel,
    rng: ChaCha8Rng,
    /// Simulated time at which the twin started running (after settling).
    start_ns: u64,
    joints_every: Every,
    imu_every: Every,
    gnss_every: Every,
    lidar_every: [Every; 2],
    clock_every: Every,
    truth_every: Every,
    stones_every: Every,
    contacts_every: Every,
    last_imu: (nalgebra::UnitQuaternion<f64>, u64),
    /// Joint rates over the last physics step, rad/s or m/s.
    velocities: [f64; 6],
}

fn alert(severity: Severity, code: &str, message: String, subject: Option<String>) -> Alert {
    Alert {
        severity,
        code: code.to_string(),
        message,
        subject,
    }
}

fn refusal(r: Refusal) -> Alert {
    alert(Severity::Warning, r.code, r.message, Some(r.subject))
}

impl Twin {
    /// The site's twin, its stones settled for up to `settle_seconds` of simulated time.
    pub fn new(site: &SiteConfig, settle_seconds: f64) -> Result<(Twin, bool), SimError> {
        let mut world = SimWorld::new(site)?;
        let settled = world.settle(settle_seconds);
        let seed = match &site.inventory {
            InventoryConfig::Simulated { seed, .. } | InventoryConfig::SimulatedMeshes { seed, .. } => *seed,
            InventoryConfig::Meshes { .. } => 0,
        };
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5e_5011);
        let imu = ImuModel::new(&mut rng);
        let lidar = LidarModel::vlp16(site.sim.lidar_range_std_dev);
        let lidar_period_ns = (1e9 / lidar.rate_hz) as u64;
        let attitude = world
            .model
            .forward(&world.world_from_chassis, &world.joints)
            .world_from_imu
            .rotation;
        let start_ns = world.time_ns;
        let twin = Twin {
            truth: site.sim.truth,
            controller: Controller::new(site.limits.clone()),
            gnss: GnssModel {
                std_dev: site.sim.gnss_std_dev,
                heading_std_dev_deg: 0.1,
            },
            imu,
            rng,
            start_ns,
            joints_every: Every::new(JOINT_STATES_HZ, 0),
            imu_every: Every::new(IMU_HZ, 0),
            gnss_every: Every::new(GNSS_HZ, 0),
            // The two sensors run half a revolution apart, as two free-running units would.
            lidar_every: [
                Every::new(lidar.rate_hz, 0),
                Every::new(lidar.rate_hz, lidar_period_ns / 2),
            ],
            clock_every: Every::new(CLOCK_HZ, 0),
            truth_every: Every::new(MACHINE_TRUTH_HZ, 0),
            stones_every: Every::new(STONE_TRUTH_HZ, 0),
            contacts_every: Every::new(CONTACTS_HZ, 0),
            last_imu: (attitude, 0),
            velocities: [0.0; 6],
            lidar,
            world,
        };
        Ok((twin, settled))
    }

    /// Simulated ns since the twin started running.
    pub fn elapsed_ns(&self) -> u64 {
        self.world.time_ns - self.start_ns
    }

    /// Takes a command now; a refusal comes back as an alert.
    pub fn command(&mut self, command: Command) -> Option<Alert> {
        let now = self.elapsed_ns();
        let c = &mut self.controller;
        let w = &mut self.world;
        match command {
            Command::Chassis(m) => c.command_chassis(w, &m, now).err().map(refusal),
            Command::Trajectory(m) => c.command_trajectory(w, &m, now).err().map(refusal),
            Command::Gripper(m) => c.command_gripper(w, &m, now).err().map(refusal),
            Command::Operator(m) => c
                .operator(&m)
                .map(|e| alert(Severity::Critical, e.code, e.message, None)),
            Command::Scenario(scenario) if !self.truth => Some(alert(
                Severity::Warning,
                "scenario_disabled",
                format!("scenario setup is off on this site (sim.truth = false); refused {scenario:?}"),
                None,
            )),
            Command::Scenario(SimScenario::PutStoneInGripper { stone_id }) => {
                let outcome = w
                    .stone_index(&stone_id)
                    .ok_or_else(|| format!("no stone {stone_id:?}"))
                    .and_then(|i| w.put_stone_in_gripper(i));
                Some(match outcome {
                    Ok(()) => {
                        c.set_gripping();
                        alert(
                            Severity::Info,
                            "scenario",
                            format!("{stone_id} put into the gripper"),
                            Some(stone_id),
                        )
                    }
                    Err(e) => alert(Severity::Warning, "scenario_refused", e, Some(stone_id)),
                })
            }
            Command::Scenario(SimScenario::LiftStoneAway { stone_id }) => {
                let outcome = w
                    .stone_index(&stone_id)
                    .ok_or_else(|| format!("no stone {stone_id:?}"))
                    .and_then(|i| w.lift_stone_away(i));
                Some(match outcome {
                    Ok(pose) => alert(
                        Severity::Info,
                        "scenario",
                        format!(
                            "{stone_id} lifted away, to ({:.1}, {:.1}, {:.1})",
                            pose.translation.x, pose.translation.y, pose.translation.z
                        ),
                        Some(stone_id),
                    ),
                    Err(e) => alert(Severity::Warning, "scenario_refused", e, Some(stone_id)),
                })
            }
        }
    }

    /// One physics step, and whatever the sensors emit at its time.
    pub fn step(&mut self) -> Emitted {
        let mut out = Emitted::default();
        let now = self.elapsed_ns();
        let before = self.world.joints.to_array();
        for e in self.controller.update(&mut self.world, now) {
            let severity = if matches!(e.code, "grasped" | "station_reached") {
                Severity::Info
            } else {
                Severity::Warning
            };
            out.alerts.push(alert(severity, e.code, e.message, None));
        }
        if let Some(lost) = self.world.step() {
            self.controller.grasp_lost();
            let id = self
                .world
                .stones
                .get(lost.stone)
                .map(|s| s.shape.id.clone())
                .unwrap_or_default();
            let l = lost.load;
            out.alerts.push(alert(
                Severity::Critical,
                "grasp_lost",
                format!(
                    "{id} slipped from the jaws: the load took {:.0}% of the grip's friction ({:.0} N across the jaws against {:.0} N, {:.0} N·m about them against {:.0} N·m)",
                    100.0 * l.utilisation(),
                    l.shear,
                    l.shear_capacity,
                    l.torque,
                    l.torque_capacity
                ),
                Some(id),
            ));
        }
        let after = self.world.joints.to_array();
        for ((v, a), b) in self.velocities.iter_mut().zip(after).zip(before) {
            *v = (a - b) / self.world.dt;
        }
        let t = self.elapsed_ns();
        let w = &self.world;
        let poses = w.model.forward(&w.world_from_chassis, &w.joints);
        let joint_state = || JointState {
            names: Joints::NAMES.iter().map(|s| s.to_string()).collect(),
            positions: after.to_vec(),
            velocities: self.velocities.to_vec(),
            efforts: efforts(w, &poses, self.controller.jaw_force(w)).to_vec(),
        };
        if self.joints_every.due(t) {
            out.joint_states = Some(joint_state());
        }
        if self.imu_every.due(t) {
            let attitude = poses.world_from_imu.rotation;
            let dt = ((t - self.last_imu.1) as f64 / 1e9).max(w.dt);
            out.imu = Some(self.imu.sample(&self.last_imu.0, &attitude, dt, &mut self.rng));
            self.last_imu = (attitude, t);
        }
        if self.gnss_every.due(t) {
            out.gnss = Some(self.gnss.fix(&poses, &mut self.rng));
        }
        let mut scene = None;
        for (i, sensor) in [poses.world_from_lidar_left, poses.world_from_lidar_right]
            .iter()
            .enumerate()
        {
            if self.lidar_every[i].due(t) {
                let scene = scene.get_or_insert_with(|| w.scene());
                let s = scan(scene, &self.lidar, sensor, &mut self.rng);
                let mut cloud = PointCloud::from_points(&s.points);
                cloud.rings = Some(U8Blob(s.rings));
                out.lidar[i] = Some(cloud);
            }
        }
        out.clock = self.clock_every.due(t);
        if self.truth_every.due(t) && self.truth {
            out.machine_truth = Some(MachineTruth {
                world_from_chassis: pose_from_isometry(&poses.world_from_chassis),
                world_from_cabin: pose_from_isometry(&poses.world_from_cabin),
                world_from_gripper: pose_from_isometry(&poses.world_from_gripper),
                world_from_lidar_left: pose_from_isometry(&poses.world_from_lidar_left),
                world_from_lidar_right: pose_from_isometry(&poses.world_from_lidar_right),
                joints: joint_state(),
                held_stone: w.grasp.map(|g| w.stones[g.stone].shape.id.clone()),
            });
        }
        if self.contacts_every.due(t) {
            let report = self.world.take_contacts();
            out.contacts = (self.truth && !report.contacts.is_empty()).then_some(report);
        }
        let w = &self.world;
        if self.stones_every.due(t) && self.truth {
            for (i, s) in w.stones.iter().enumerate() {
                let Some(pose) = w.stone_pose(i) else { continue };
                out.stone_truth.push(StoneTruth {
                    stone_id: s.shape.id.clone(),
                    world_from_stone: pose_from_isometry(&pose),
                    mesh: s.shape.mesh.to_wire(),
                    mass: s.shape.mass.to_wire(),
                });
            }
        }
        out
    }
}

/// What a driver's pressure sensors would report, per joint: for the arm, the torque (N·m) its
/// actuator exerts to hold the payload against gravity, positive in the joint's positive
/// direction (the twin's links are massless, so an empty arm reads zero); for the gripper, the
/// jaw force (N) while the jaws press on something, zero while they are open or moving freely.
fn efforts(world: &crate::world::SimWorld, poses: &cairn_geometry::MachinePoses, jaw_force: f64) -> [f64; 6] {
    let mut out = [0.0; 6];
    out[5] = jaw_force;
    let Some((mass, centre)) = world.held_payload() else {
        return out;
    };
    let weight = nalgebra::Vector3::new(0.0, 0.0, -9.81 * mass);
    // Each joint's axis of positive motion and a point on it; the cabin's yaw axis is vertical,
    // so gravity has no torque about it.
    let pitch = |frame: &nalgebra::Isometry3<f64>| (frame.rotation * -nalgebra::Vector3::y(), frame.translation.vector);
    let joints = [
        (1, pitch(&poses.world_from_boom)),
        (2, pitch(&poses.world_from_stick)),
        (3, pitch(&poses.world_from_wrist)),
        (
            4,
            (
                poses.world_from_rotator.rotation * nalgebra::Vector3::x(),
                poses.world_from_rotator.translation.vector,
            ),
        ),
    ];
    for (index, (axis, origin)) in joints {
        // Gravity's torque about the axis; the actuator holds against it.
        out[index] = -(centre.coords - origin).cross(&weight).dot(&axis);
    }
    out
}
