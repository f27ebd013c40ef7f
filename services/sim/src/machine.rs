//! The machine interface's control side: it takes joint trajectories and gripper commands,
//! refuses what breaks the limits or the workspace with a reason, follows what it accepts
//! within the joint speed limits, and stops on e-stop or when commands stop arriving.

use cairn_geometry::Joints;
use cairn_geometry::machine_limits::{self, ARM};
use cairn_protocol::messages::{
    ChassisCommand, GripperAction, GripperCommand, JointTrajectory, OperatorAction, OperatorCommand,
};
use cairn_site_config::{JointLimit, LimitsConfig};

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
    /// Moving to a gap, m (opening, or narrowing to it while holding nothing).
    Opening {
        to: f64,
    },
    /// Closing until both jaws touch.
    Closing,
    /// Stopped on contact.
    Gripping,
}

/// Where the chassis is walking to: (x, y, yaw).
#[derive(Debug, Clone, Copy)]
struct Station {
    id: u64,
    target: [f64; 3],
}

pub struct Controller {
    limits: LimitsConfig,
    /// The running trajectory; after its time is over, until the arm has settled on its last
    /// point.
    active: Option<Active>,
    /// A halt (e-stop, watchdog) brakes the arm to rest at `halt_braking` × `max_accel`.
    braking: bool,
    /// Each arm joint's actuator velocity now, rad/s.
    velocity: [f64; ARM.len()],
    /// The running trajectory's setpoint minus the joints, after the last step.
    tracking_error: Option<[f64; ARM.len()]>,
    /// The jaws' opening speed now, m/s (negative while closing).
    jaw_speed: f64,
    station: Option<Station>,
    gripper: Gripper,
    last_command_ns: Option<u64>,
    estopped: bool,
    /// Whether the watchdog has already reported the current silence.
    watchdog_reported: bool,
}

/// How close to its last point, rad, an arm joint must be for a finished trajectory to be over.
const ARRIVED: f64 = 1e-4;
/// How slow, rad/s, an arm joint must be for a finished trajectory to be over.
const SETTLED: f64 = 1e-3;

/// One hydraulic joint's position loop: the setpoint's slope fed forward, the error closed at
/// 1/`lag_s`, no faster than the joint can slow to the setpoint's speed at the next knot where
/// the setpoint slows or turns (to rest at the last point), within `max_speed`, and reached
/// from the velocity now within `max_accel`.
struct Servo {
    max_speed: f64,
    max_accel: f64,
    lag_s: f64,
}

impl Servo {
    /// The joint's velocity over the next step of `dt`, given its error to the setpoint, the
    /// setpoint's slope, the next knot (the distance to it and the speed the setpoint goes on
    /// at from there, 0 at the last point) and its velocity now.
    fn velocity(&self, error: f64, slope: f64, knot: (f64, f64), now: f64, dt: f64) -> f64 {
        // The fastest speed v that, moved for this step and then braked down to `then`
        // (v·dt + (v² − then²)/2a), stays within the distance.
        let a = self.max_accel;
        let brake = |distance: f64, then: f64| {
            let d = distance.abs();
            (-a * dt + ((a * dt).powi(2) + then * then + 2.0 * a * d).sqrt()).max(0.0)
        };
        let correction = (error / self.lag_s).clamp(-brake(error, 0.0), brake(error, 0.0));
        let mut wanted = (slope + correction).clamp(-self.max_speed, self.max_speed);
        // Towards a knot where the setpoint slows or turns, no faster than it can slow to the
        // setpoint's speed there: a hydraulic arm blends a corner, it cannot take it.
        let (to_knot, then) = knot;
        if wanted * to_knot > 0.0 {
            let then = if then * to_knot > 0.0 { then.abs() } else { 0.0 };
            let limit = brake(to_knot, then);
            wanted = wanted.clamp(-limit, limit);
        }
        let step = self.max_accel * dt;
        now + (wanted - now).clamp(-step, step)
    }
}

impl Controller {
    pub fn new(limits: LimitsConfig) -> Self {
        Self {
            limits,
            active: None,
            braking: false,
            velocity: [0.0; ARM.len()],
            tracking_error: None,
            jaw_speed: 0.0,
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

    /// The held stone slipped out: the jaws press on nothing.
    pub fn grasp_lost(&mut self) {
        self.gripper = Gripper::Idle;
    }

    /// The force the jaws press with: the commanded one once they stopped on contact, else 0.
    pub fn jaw_force(&self, world: &SimWorld) -> f64 {
        match self.gripper {
            Gripper::Gripping => world.grip_force,
            Gripper::Idle | Gripper::Opening { .. } | Gripper::Closing => 0.0,
        }
    }

    pub fn is_estopped(&self) -> bool {
        self.estopped
    }

    pub fn is_moving(&self) -> bool {
        self.active.is_some()
            || self.braking
            || self.station.is_some()
            || matches!(self.gripper, Gripper::Opening { .. } | Gripper::Closing)
    }

    /// Whether something runs that the sequencer must keep feeding: a trajectory before its end,
    /// a walk, the jaws moving. Catching up with a trajectory's last point needs no feeding.
    pub fn needs_feeding(&self, now_ns: u64) -> bool {
        let running = self.active.as_ref().is_some_and(|a| {
            let end = a.points.last().map(|(t, _)| *t).unwrap_or(0.0);
            (now_ns.saturating_sub(a.started_ns) as f64 / 1e9) < end
        });
        running || self.station.is_some() || matches!(self.gripper, Gripper::Opening { .. } | Gripper::Closing)
    }

    /// Each arm joint's actuator velocity now, rad/s, in `ARM` order.
    pub fn arm_velocity(&self) -> [f64; ARM.len()] {
        self.velocity
    }

    /// While a trajectory runs: each arm joint's setpoint minus where the joint is, rad, in
    /// `ARM` order (0 for joints the trajectory does not drive).
    pub fn tracking_error(&self) -> Option<[f64; ARM.len()]> {
        self.tracking_error
    }

    /// Stops every motion: the arm brakes to rest, the walk and the jaws stop.
    fn halt(&mut self) {
        self.active = None;
        self.tracking_error = None;
        self.braking = self.velocity.iter().any(|v| *v != 0.0);
        self.station = None;
        self.jaw_speed = 0.0;
        if matches!(self.gripper, Gripper::Opening { .. } | Gripper::Closing) {
            self.gripper = Gripper::Idle;
        }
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
        if let Some(half) = machine_limits::station_off_terrain(&world.model.geometry, world.terrain.size, x, y) {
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

    fn max_accel(&self, joint: usize) -> f64 {
        self.limit(joint).map(|l| l.max_accel).unwrap_or(0.0)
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
            let ground = |x: f64, y: f64| world.terrain.height_at(x, y);
            if let Err(problem) = machine_limits::check_point(
                &world.model,
                &world.world_from_chassis,
                &self.limits,
                ground,
                &columns,
                i,
                (previous_time, &previous),
                (p.time_from_start, &joints),
            ) {
                return Self::refuse(problem.code(), subject, problem.to_string());
            }
            points.push((p.time_from_start, p.positions.clone()));
            previous = joints;
            previous_time = p.time_from_start;
        }
        if let Some(problem) =
            machine_limits::accel_problem(&self.limits.joints, &world.joints, &self.velocity, &columns, &points)
        {
            return Self::refuse(problem.code(), subject, problem.to_string());
        }
        self.braking = false;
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
        let gripper = Joints::NAMES.len() - 1;
        let (min, max) = self.limit(gripper).map(|l| (l.min, l.max)).unwrap_or((0.0, 1.0));
        let to = match c.opening {
            None => max,
            Some(to) if c.action == GripperAction::Close || (to.is_finite() && (min..=max).contains(&to)) => to,
            Some(to) => {
                return Self::refuse(
                    "malformed_gripper",
                    subject,
                    format!("opening {to} m is outside the jaws' stroke [{min}, {max}] m"),
                );
            }
        };
        match c.action {
            GripperAction::Open => {
                world.release();
                self.gripper = Gripper::Opening { to };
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
                self.halt();
                Some(Event {
                    code: "estop",
                    message: format!("e-stop by {}: {}; all motion stopping", c.operator, c.reason),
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
        if silent && self.needs_feeding(now_ns) {
            self.halt();
            if !self.watchdog_reported {
                self.watchdog_reported = true;
                events.push(Event {
                    code: "watchdog",
                    message: format!("no command for more than {} ms; motion halted", self.limits.watchdog_ms),
                });
            }
        }
        self.update_arm(world, now_ns, dt);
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

    /// The arm for one step: each joint follows the trajectory's setpoint within its speed
    /// limit; a halt brakes it to rest at `halt_braking` × `max_accel`; with nothing to do it
    /// stays where it is.
    fn update_arm(&mut self, world: &mut SimWorld, now_ns: u64, dt: f64) {
        let mut joints = world.joints.to_array();
        if self.braking {
            for (j, position) in joints.iter_mut().enumerate().take(ARM.len()) {
                let step = self.limits.halt_braking * self.max_accel(j) * dt;
                self.velocity[j] -= self.velocity[j].clamp(-step, step);
                *position += self.velocity[j] * dt;
                if let Some(limit) = self.limit(j) {
                    *position = position.clamp(limit.min, limit.max);
                }
            }
            self.braking = self.velocity.iter().any(|v| *v != 0.0);
        } else if let Some(active) = &self.active {
            let t = now_ns.saturating_sub(active.started_ns) as f64 / 1e9;
            let setpoint = interpolate(active, t);
            let slope = setpoint_slope(active, t);
            let knots = next_knots(active, t);
            let (end, last) = active.points.last().map(|(t, p)| (*t, p.clone())).unwrap_or_default();
            let mut velocity = [0.0; ARM.len()];
            let mut error = [0.0; ARM.len()];
            for (k, &column) in active.columns.iter().enumerate() {
                let (max_speed, max_accel) = (self.max_speed(column), self.max_accel(column));
                let lag = self.limit(column).map(|l| l.lag_s).unwrap_or(0.0);
                let v = if lag > 0.0 {
                    let servo = Servo {
                        max_speed,
                        max_accel,
                        lag_s: lag,
                    };
                    let (knot, then) = knots[k];
                    servo.velocity(
                        setpoint[k] - joints[column],
                        slope[k],
                        (knot - joints[column], then),
                        self.velocity[column],
                        dt,
                    )
                } else {
                    let step = max_speed * dt;
                    (setpoint[k] - joints[column]).clamp(-step, step) / dt
                };
                joints[column] += v * dt;
                if let Some(limit) = self.limit(column)
                    && (joints[column] < limit.min || joints[column] > limit.max)
                {
                    // Against its end stop the joint stops.
                    joints[column] = joints[column].clamp(limit.min, limit.max);
                    velocity[column] = 0.0;
                } else {
                    velocity[column] = v;
                }
                error[column] = setpoint[k] - joints[column];
            }
            self.velocity = velocity;
            self.tracking_error = Some(error);
            let arrived = active
                .columns
                .iter()
                .zip(&last)
                .all(|(&c, v)| (joints[c] - v).abs() < ARRIVED && self.velocity[c].abs() < SETTLED);
            if t >= end && arrived {
                self.active = None;
                self.tracking_error = None;
                self.velocity = [0.0; ARM.len()];
            }
        } else {
            return;
        }
        world.joints = Joints::from_array([
            joints[0],
            joints[1],
            joints[2],
            joints[3],
            joints[4],
            world.joints.gripper,
        ]);
    }

    fn update_gripper(&mut self, world: &mut SimWorld, dt: f64, events: &mut Vec<Event>) {
        let gripper = Joints::NAMES.len() - 1;
        // The jaws speed up within their max_accel, towards their max_speed.
        let (max_speed, max_accel) = (self.max_speed(gripper), self.max_accel(gripper));
        let ramp = |jaw_speed: &mut f64, direction: f64| {
            let speed = ((*jaw_speed * direction).max(0.0) + max_accel * dt).min(max_speed);
            *jaw_speed = speed * direction;
            speed * dt
        };
        let (min, max) = self.limit(gripper).map(|l| (l.min, l.max)).unwrap_or((0.0, 1.0));
        match self.gripper {
            Gripper::Opening { to } => {
                let to = to.clamp(min, max);
                // Towards the gap, slowing to land on it: at most the distance left per step.
                let left = to - world.joints.gripper;
                let direction = if left >= 0.0 { 1.0 } else { -1.0 };
                let step = ramp(&mut self.jaw_speed, direction).min(left.abs());
                world.joints.gripper += direction * step;
                if (to - world.joints.gripper).abs() <= 1e-9 {
                    world.joints.gripper = to;
                    self.gripper = Gripper::Idle;
                    self.jaw_speed = 0.0;
                }
            }
            Gripper::Closing => match world.grasp() {
                GraspCheck::Holds { stone } => {
                    self.gripper = Gripper::Gripping;
                    self.jaw_speed = 0.0;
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
                    self.jaw_speed = 0.0;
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
                    self.jaw_speed = 0.0;
                    events.push(Event {
                        code: "grasp_failed",
                        message: format!("{}: its weight of {weight:.0} N needs more than the grip's {friction_capacity:.0} N of friction; it will slip", world.stones[stone].shape.id),
                    });
                }
                GraspCheck::NoOpposingContact => {
                    world.joints.gripper = (world.joints.gripper - ramp(&mut self.jaw_speed, -1.0)).max(min);
                    if world.joints.gripper <= min {
                        self.gripper = Gripper::Idle;
                        self.jaw_speed = 0.0;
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
    let terrain = &world.terrain;
    let (next, arrived) =
        machine_limits::walk_step(&world.world_from_chassis, target, dt, |x, y| terrain.height_at(x, y));
    world.world_from_chassis = next;
    arrived
}

/// Per column, the next knot after `t` where the setpoint's slope slows or turns, and the slope
/// after it (0 after the last point); a knot where it only speeds up is passed over.
fn next_knots(active: &Active, t: f64) -> Vec<(f64, f64)> {
    let start: Vec<f64> = active.columns.iter().map(|&c| active.start.to_array()[c]).collect();
    (0..active.columns.len())
        .map(|k| {
            let mut before = (0.0, start[k]);
            let mut segments = active.points.iter().map(|(time, p)| (*time, p[k])).peekable();
            while let Some((time, position)) = segments.next() {
                let slope = (position - before.1) / (time - before.0).max(1e-9);
                if t < time {
                    let after = segments
                        .peek()
                        .map(|(next, p)| (p - position) / (next - time).max(1e-9))
                        .unwrap_or(0.0);
                    if after * slope <= 0.0 || after.abs() < slope.abs() || segments.peek().is_none() {
                        return (position, after);
                    }
                }
                before = (time, position);
            }
            (before.1, 0.0)
        })
        .collect()
}

/// The setpoint's velocity at `t` (0 before the start and after the end), per column.
fn setpoint_slope(active: &Active, t: f64) -> Vec<f64> {
    let mut before: (f64, Vec<f64>) = (
        0.0,
        active.columns.iter().map(|&c| active.start.to_array()[c]).collect(),
    );
    for (time, positions) in &active.points {
        if t < *time {
            let span = (time - before.0).max(1e-9);
            return before.1.iter().zip(positions).map(|(a, b)| (b - a) / span).collect();
        }
        before = (*time, positions.clone());
    }
    vec![0.0; active.columns.len()]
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
