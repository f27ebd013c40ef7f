//! The machine interface's control side: it takes joint trajectories and gripper commands,
//! refuses what breaks the limits or the workspace with a reason, follows what it accepts
//! within the joint speed limits, and stops on e-stop or when commands stop arriving.

use cairn_geometry::Joints;
use cairn_geometry::kinematics::check_limits;
use cairn_protocol::messages::{
    ChassisCommand, GripperAction, GripperCommand, JointTrajectory, OperatorAction, OperatorCommand,
};
use cairn_site_config::{JointLimit, LimitsConfig};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};

use crate::world::{GraspCheck, SimWorld};

/// Why a command was refused, for the machine's alert key.
#[derive(Debug, Clone, PartialEq)]
pub struct Refusal {
    /// Stable code: `malformed_trajectory`, `joint_limit`, `speed_limit`, `workspace`,
    /// `estopped`, `payload`, `malformed_gripper`, `grip_force_limit`, `malformed_chassis`,
    /// `path_blocked`.
    pub code: &'static str,
    pub message: String,
    pub subject: String,
}

/// Something the machine reports without being asked: a halt, a grasp outcome.
#[derive(Debug, Clone, PartialEq)]
pub struct Event {
    pub code: &'static str,
    pub message: String,
}

#[derive(Debug, Clone)]
struct Active {
    id: u64,
    /// Joint index for each trajectory column.
    columns: Vec<usize>,
    /// (seconds from start, positions).
    points: Vec<(f64, Vec<f64>)>,
    start: Joints,
    started_ns: u64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Gripper {
    Idle,
    Opening,
    /// Closing until both jaws touch.
    Closing,
    /// Stopped on contact.
    Gripping,
}

/// How fast the chassis walks between stations.
pub const CHASSIS_SPEED: f64 = 0.5;
pub const CHASSIS_YAW_RATE: f64 = 0.2;

/// Where the chassis is walking to: (x, y, yaw).
#[derive(Debug, Clone, Copy)]
struct Station {
    id: u64,
    target: [f64; 3],
}

pub struct Controller {
    limits: LimitsConfig,
    active: Option<Active>,
    station: Option<Station>,
    gripper: Gripper,
    last_command_ns: Option<u64>,
    estopped: bool,
    /// Whether the watchdog has already reported the current silence.
    watchdog_reported: bool,
}

/// Arm joints a trajectory may drive; the gripper has its own command.
const ARM: [&str; 5] = ["cabin_yaw", "boom", "stick", "wrist_tilt", "wrist_rotate"];

impl Controller {
    pub fn new(limits: LimitsConfig) -> Self {
        Self {
            limits,
            active: None,
            station: None,
            gripper: Gripper::Idle,
            last_command_ns: None,
            estopped: false,
            watchdog_reported: false,
        }
    }

    /// After a scenario put a stone into the gripper: the jaws are closed on it.
    pub fn set_gripping(&mut self) {
        self.gripper = Gripper::Gripping;
    }

    /// The force the jaws press with: the commanded one once they stopped on contact, else 0.
    pub fn jaw_force(&self, world: &SimWorld) -> f64 {
        match self.gripper {
            Gripper::Gripping => world.grip_force,
            Gripper::Idle | Gripper::Opening | Gripper::Closing => 0.0,
        }
    }

    pub fn is_estopped(&self) -> bool {
        self.estopped
    }

    pub fn is_moving(&self) -> bool {
        self.active.is_some() || self.station.is_some() || matches!(self.gripper, Gripper::Opening | Gripper::Closing)
    }

    /// Walks the chassis to another station on the terrain. Re-sending the running command
    /// (same id) only feeds the watchdog.
    pub fn command_chassis(&mut self, world: &SimWorld, c: &ChassisCommand, now_ns: u64) -> Result<(), Refusal> {
        let subject = format!("chassis command {}", c.command_id);
        self.refuse_if_estopped(&subject)?;
        if self.station.is_some_and(|s| s.id == c.command_id) {
            self.feed(now_ns);
            return Ok(());
        }
        let [x, y] = c.position;
        if !(x.is_finite() && y.is_finite() && c.yaw_deg.is_finite()) {
            return Self::refuse("malformed_chassis", subject, "position and yaw must be finite".into());
        }
        // The legs must stay on the terrain.
        let margin = world.model.geometry.leg_spread[0].max(world.model.geometry.leg_spread[1]);
        let half = [
            world.terrain.size[0] / 2.0 - margin,
            world.terrain.size[1] / 2.0 - margin,
        ];
        if x.abs() > half[0] || y.abs() > half[1] {
            return Self::refuse(
                "workspace",
                subject,
                format!(
                    "station ({x:.2}, {y:.2}) is off the terrain (±{:.1} × ±{:.1} m usable)",
                    half[0], half[1]
                ),
            );
        }
        let here = world.world_from_chassis.translation.vector;
        if let Some((stone, edge)) = world.walk_blocked([here.x, here.y], [x, y]) {
            return Self::refuse(
                "path_blocked",
                subject,
                format!(
                    "the walk from ({:.2}, {:.2}) to ({x:.2}, {y:.2}) would run into {stone}: its edge comes within {edge:.2} m of the chassis' centre, inside the legs' reach",
                    here.x, here.y
                ),
            );
        }
        self.station = Some(Station {
            id: c.command_id,
            target: [x, y, c.yaw_deg.to_radians()],
        });
        self.feed(now_ns);
        Ok(())
    }

    fn limit(&self, joint: usize) -> Option<&JointLimit> {
        let name = Joints::NAMES[joint];
        self.limits.joints.iter().find(|l| l.name == name)
    }

    fn max_speed(&self, joint: usize) -> f64 {
        self.limit(joint).map(|l| l.max_speed).unwrap_or(0.0)
    }

    fn refuse(code: &'static str, subject: String, message: String) -> Result<(), Refusal> {
        Err(Refusal { code, message, subject })
    }

    /// Every motion command is refused while the e-stop holds.
    fn refuse_if_estopped(&self, subject: &str) -> Result<(), Refusal> {
        if self.estopped {
            return Self::refuse(
                "estopped",
                subject.to_string(),
                "the machine is e-stopped; clear the e-stop first".into(),
            );
        }
        Ok(())
    }

    /// Checks a trajectory against the limits and the workspace and, if it passes, follows it
    /// from now. Re-sending the running trajectory (same id) only feeds the watchdog.
    pub fn command_trajectory(&mut self, world: &SimWorld, t: &JointTrajectory, now_ns: u64) -> Result<(), Refusal> {
        let subject = format!("trajectory {}", t.trajectory_id);
        self.refuse_if_estopped(&subject)?;
        if self.active.as_ref().is_some_and(|a| a.id == t.trajectory_id) {
            self.feed(now_ns);
            return Ok(());
        }
        let mut columns = Vec::with_capacity(t.joint_names.len());
        for name in &t.joint_names {
            let Some(index) = ARM.iter().position(|n| n == name) else {
                return Self::refuse(
                    "malformed_trajectory",
                    subject,
                    format!("joint {name:?} is not an arm joint; arm joints are {}", ARM.join(", ")),
                );
            };
            if columns.contains(&index) {
                return Self::refuse("malformed_trajectory", subject, format!("joint {name:?} appears twice"));
            }
            columns.push(index);
        }
        if t.points.is_empty() || columns.is_empty() {
            return Self::refuse(
                "malformed_trajectory",
                subject,
                "a trajectory needs joints and at least one point".into(),
            );
        }
        let mut previous_time = 0.0;
        let mut previous = world.joints;
        let mut points = Vec::with_capacity(t.points.len());
        for (i, p) in t.points.iter().enumerate() {
            if p.positions.len() != columns.len() || !p.positions.iter().all(|v| v.is_finite()) {
                return Self::refuse(
                    "malformed_trajectory",
                    subject,
                    format!("point {i} needs {} finite positions", columns.len()),
                );
            }
            if !(p.time_from_start.is_finite() && p.time_from_start > previous_time) {
                return Self::refuse(
                    "malformed_trajectory",
                    subject,
                    format!(
                        "point {i}: times must be after the start and increase, found {} s",
                        p.time_from_start
                    ),
                );
            }
            let mut joints = previous.to_array();
            for (&column, &value) in columns.iter().zip(&p.positions) {
                joints[column] = value;
            }
            let joints = Joints::from_array(joints);
            if let Err(e) = check_limits(&joints, &self.limits.joints) {
                return Self::refuse("joint_limit", subject, format!("point {i}: {e}"));
            }
            let dt = p.time_from_start - previous_time;
            for &column in &columns {
                let speed = (joints.to_array()[column] - previous.to_array()[column]).abs() / dt.max(1e-9);
                let max = self.max_speed(column);
                if speed > max * 1.001 {
                    return Self::refuse(
                        "speed_limit",
                        subject,
                        format!(
                            "point {i}: {} would move at {speed:.3}/s, above its limit of {max}/s",
                            Joints::NAMES[column]
                        ),
                    );
                }
            }
            if let Some(problem) = workspace_problem(world, &joints, self.limits.max_reach) {
                return Self::refuse("workspace", subject, format!("point {i}: {problem}"));
            }
            points.push((p.time_from_start, p.positions.clone()));
            previous = joints;
            previous_time = p.time_from_start;
        }
        self.active = Some(Active {
            id: t.trajectory_id,
            columns,
            points,
            start: world.joints,
            started_ns: now_ns,
        });
        self.feed(now_ns);
        Ok(())
    }

    pub fn command_gripper(&mut self, world: &mut SimWorld, c: &GripperCommand, now_ns: u64) -> Result<(), Refusal> {
        let subject = format!("gripper command {}", c.command_id);
        self.refuse_if_estopped(&subject)?;
        if !(c.max_force.is_finite() && c.max_force >= 0.0) {
            return Self::refuse(
                "malformed_gripper",
                subject,
                format!("max_force must be ≥ 0 N, found {}", c.max_force),
            );
        }
        if c.action == GripperAction::Close && c.max_force > self.limits.max_grip_force {
            return Self::refuse(
                "grip_force_limit",
                subject,
                format!(
                    "max_force {} N is above the jaws' limit of {} N",
                    c.max_force, self.limits.max_grip_force
                ),
            );
        }
        match c.action {
            GripperAction::Open => {
                world.release();
                self.gripper = Gripper::Opening;
            }
            GripperAction::Close => {
                world.grip_force = c.max_force;
                self.gripper = Gripper::Closing;
            }
        }
        self.feed(now_ns);
        Ok(())
    }

    /// E-stop stops everything at once; it is obeyed whatever else is going on.
    pub fn operator(&mut self, c: &OperatorCommand) -> Option<Event> {
        match c.action {
            OperatorAction::EStop => {
                self.estopped = true;
                self.active = None;
                self.station = None;
                if matches!(self.gripper, Gripper::Opening | Gripper::Closing) {
                    self.gripper = Gripper::Idle;
                }
                Some(Event {
                    code: "estop",
                    message: format!("e-stop by {}: {}; all motion stopped", c.operator, c.reason),
                })
            }
            OperatorAction::ClearEStop if self.estopped => {
                self.estopped = false;
                Some(Event {
                    code: "estop_cleared",
                    message: format!("e-stop cleared by {}; motion resumes only on new commands", c.operator),
                })
            }
            _ => None,
        }
    }

    fn feed(&mut self, now_ns: u64) {
        self.last_command_ns = Some(now_ns);
        self.watchdog_reported = false;
    }

    /// Advances the machine by one physics step (`world.dt`) at `now_ns`.
    pub fn update(&mut self, world: &mut SimWorld, now_ns: u64) -> Vec<Event> {
        let dt = world.dt;
        let mut events = Vec::new();
        let watchdog_ns = self.limits.watchdog_ms * 1_000_000;
        let silent = self
            .last_command_ns
            .is_some_and(|t| now_ns.saturating_sub(t) > watchdog_ns);
        if silent && self.is_moving() {
            self.active = None;
            self.station = None;
            if matches!(self.gripper, Gripper::Opening | Gripper::Closing) {
                self.gripper = Gripper::Idle;
            }
            if !self.watchdog_reported {
                self.watchdog_reported = true;
                events.push(Event {
                    code: "watchdog",
                    message: format!("no command for more than {} ms; motion halted", self.limits.watchdog_ms),
                });
            }
        }
        if let Some(active) = &self.active {
            let t = now_ns.saturating_sub(active.started_ns) as f64 / 1e9;
            let setpoint = interpolate(active, t);
            let mut joints = world.joints.to_array();
            for (&column, target) in active.columns.iter().zip(setpoint) {
                let step = self.max_speed(column) * dt;
                joints[column] += (target - joints[column]).clamp(-step, step);
            }
            world.joints = Joints::from_array(joints);
            let (end, last) = active.points.last().map(|(t, p)| (*t, p.clone())).unwrap_or_default();
            let arrived = active
                .columns
                .iter()
                .zip(&last)
                .all(|(&c, v)| (world.joints.to_array()[c] - v).abs() < 1e-4);
            if t >= end && arrived {
                self.active = None;
            }
        }
        if let Some(station) = self.station
            && walk(world, station.target, dt)
        {
            self.station = None;
            events.push(Event {
                code: "station_reached",
                message: format!(
                    "chassis at station ({:.2}, {:.2})",
                    station.target[0], station.target[1]
                ),
            });
        }
        self.update_gripper(world, dt, &mut events);
        events
    }

    fn update_gripper(&mut self, world: &mut SimWorld, dt: f64, events: &mut Vec<Event>) {
        let gripper = Joints::NAMES.len() - 1;
        let step = self.max_speed(gripper) * dt;
        let (min, max) = self.limit(gripper).map(|l| (l.min, l.max)).unwrap_or((0.0, 1.0));
        match self.gripper {
            Gripper::Opening => {
                world.joints.gripper = (world.joints.gripper + step).min(max);
                if world.joints.gripper >= max {
                    self.gripper = Gripper::Idle;
                }
            }
            Gripper::Closing => match world.check_grasp() {
                GraspCheck::Holds { stone } => {
                    self.gripper = Gripper::Gripping;
                    world.attach(stone);
                    events.push(Event {
                        code: "grasped",
                        message: format!("holding {} with force closure", world.stones[stone].shape.id),
                    });
                }
                GraspCheck::NoForceClosure {
                    stone,
                    angle_deg,
                    cone_deg,
                } => {
                    self.gripper = Gripper::Gripping;
                    events.push(Event {
                        code: "grasp_failed",
                        message: format!("{}: the contacts are {angle_deg:.0}° off the line between the jaws, beyond the {cone_deg:.0}° friction cone; it will slip", world.stones[stone].shape.id),
                    });
                }
                GraspCheck::TooHeavy {
                    stone,
                    weight,
                    friction_capacity,
                } => {
                    self.gripper = Gripper::Gripping;
                    events.push(Event {
                        code: "grasp_failed",
                        message: format!("{}: its weight of {weight:.0} N needs more than the grip's {friction_capacity:.0} N of friction; it will slip", world.stones[stone].shape.id),
                    });
                }
                GraspCheck::NoOpposingContact => {
                    world.joints.gripper = (world.joints.gripper - step).max(min);
                    if world.joints.gripper <= min {
                        self.gripper = Gripper::Idle;
                        events.push(Event {
                            code: "grasp_empty",
                            message: "the gripper closed on nothing".into(),
                        });
                    }
                }
            },
            Gripper::Idle | Gripper::Gripping => {}
        }
    }
}

/// One step of walking towards `target` (x, y, yaw), level on the ground under the chassis;
/// true on arrival.
fn walk(world: &mut SimWorld, target: [f64; 3], dt: f64) -> bool {
    let pose = world.world_from_chassis;
    let (x, y) = (pose.translation.x, pose.translation.y);
    let yaw = pose.rotation.euler_angles().2;
    let (dx, dy) = (target[0] - x, target[1] - y);
    let distance = (dx * dx + dy * dy).sqrt();
    let step = (CHASSIS_SPEED * dt).min(distance);
    let (nx, ny) = if distance > 0.0 {
        (x + dx / distance * step, y + dy / distance * step)
    } else {
        (x, y)
    };
    let dyaw = (target[2] - yaw + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
    let nyaw = yaw + dyaw.clamp(-CHASSIS_YAW_RATE * dt, CHASSIS_YAW_RATE * dt);
    let z = world.terrain.height_at(nx, ny);
    world.world_from_chassis = Isometry3::from_parts(
        Translation3::new(nx, ny, z),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), nyaw),
    );
    distance < 1e-6 && dyaw.abs() < 1e-6
}

/// The setpoint `t` seconds into a trajectory: linear from the start state to the first point,
/// then between points; the last point after the end.
fn interpolate(active: &Active, t: f64) -> Vec<f64> {
    let start: Vec<f64> = active.columns.iter().map(|&c| active.start.to_array()[c]).collect();
    let mut before = (0.0, start);
    for (time, positions) in &active.points {
        if t <= *time {
            let span = time - before.0;
            let s = if span > 0.0 {
                ((t - before.0) / span).clamp(0.0, 1.0)
            } else {
                1.0
            };
            return before.1.iter().zip(positions).map(|(a, b)| a + (b - a) * s).collect();
        }
        before = (*time, positions.clone());
    }
    before.1
}

/// Whether `joints` would put the tool beyond the reach limit or into the ground.
fn workspace_problem(world: &SimWorld, joints: &Joints, max_reach: f64) -> Option<String> {
    let poses = world.model.forward(&world.world_from_chassis, joints);
    let tool = Point3::from(poses.world_from_gripper.translation.vector);
    let axis = poses.world_from_cabin.translation.vector;
    let reach = ((tool.x - axis.x).powi(2) + (tool.y - axis.y).powi(2)).sqrt();
    if reach > max_reach {
        return Some(format!(
            "the tool would be {reach:.2} m from the cabin axis, beyond the {max_reach} m limit"
        ));
    }
    let ground = world.terrain.height_at(tool.x, tool.y);
    // The jaws reach half their length below the tool point.
    let lowest = tool.z - world.model.geometry.jaw_size[0] / 2.0;
    if lowest < ground - 0.3 {
        return Some(format!(
            "the jaws would reach {:.2} m below the ground",
            ground - lowest
        ));
    }
    None
}
