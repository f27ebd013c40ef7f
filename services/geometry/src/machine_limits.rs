//! The machine's refusals as pure rules: a trajectory's joint, speed, workspace and
//! acceleration limits, and a chassis walk blocked by a stone. The twin refuses a command that
//! breaks them; the grasp planner checks its plans with the same functions, so that an executed
//! plan is never refused.

use cairn_site_config::{JointLimit, LimitsConfig, MachineGeometry};
use nalgebra::{Isometry3, Point3};

use crate::kinematics::{Joints, LEG_PAD_HALF, LimitError, MachineModel, check_limits};

/// Arm joints a trajectory may drive (the first five of `Joints::NAMES`); the gripper has its
/// own command.
pub const ARM: [&str; 5] = ["cabin_yaw", "boom", "stick", "wrist_tilt", "wrist_rotate"];

/// Why a trajectory is refused by the machine's limits (`code` is the twin's refusal code).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TrajectoryProblem {
    #[error("point {point}: {source}")]
    JointLimit {
        point: usize,
        #[source]
        source: LimitError,
    },
    #[error("point {point}: {joint} would move at {speed:.3}/s, above its limit of {max}/s")]
    SpeedLimit {
        point: usize,
        joint: &'static str,
        speed: f64,
        max: f64,
    },
    #[error("point {point}: {problem}")]
    Workspace { point: usize, problem: WorkspaceProblem },
    /// `knot` 0 is the start, knot k the trajectory's point k − 1.
    #[error("{}: {joint} would change speed by {change:.3}/s within {window:.2} s, {:.2}/s², above its limit of {max}/s²", knot_name(*knot), change / window)]
    AccelLimit {
        knot: usize,
        joint: &'static str,
        change: f64,
        window: f64,
        max: f64,
    },
}

fn knot_name(knot: usize) -> String {
    if knot == 0 {
        "at the start".to_string()
    } else {
        format!("at point {}", knot - 1)
    }
}

impl TrajectoryProblem {
    /// The twin's refusal code for this problem.
    pub fn code(&self) -> &'static str {
        match self {
            TrajectoryProblem::JointLimit { .. } => "joint_limit",
            TrajectoryProblem::SpeedLimit { .. } => "speed_limit",
            TrajectoryProblem::Workspace { .. } => "workspace",
            TrajectoryProblem::AccelLimit { .. } => "accel_limit",
        }
    }
}

/// Why a configuration is outside the workspace.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WorkspaceProblem {
    #[error("the tool would be {reach:.2} m from the cabin axis, beyond the {max_reach} m limit")]
    BeyondReach { reach: f64, max_reach: f64 },
    #[error("the jaws would reach {depth:.2} m below the ground")]
    BelowGround { depth: f64 },
}

/// How far below the ground, m, the jaws' lowest point may go before the twin refuses: the
/// jaws dig into loose soil as a bucket does.
pub const GROUND_ALLOWANCE: f64 = 0.3;

/// Whether `joints` would put the tool beyond the reach limit or the jaws into the ground;
/// `ground(x, y)` is the ground's height in the world.
pub fn workspace_problem(
    model: &MachineModel,
    world_from_chassis: &Isometry3<f64>,
    joints: &Joints,
    max_reach: f64,
    ground: impl Fn(f64, f64) -> f64,
) -> Option<WorkspaceProblem> {
    let poses = model.forward(world_from_chassis, joints);
    let tool = Point3::from(poses.world_from_gripper.translation.vector);
    let axis = poses.world_from_cabin.translation.vector;
    let reach = ((tool.x - axis.x).powi(2) + (tool.y - axis.y).powi(2)).sqrt();
    if reach > max_reach {
        return Some(WorkspaceProblem::BeyondReach { reach, max_reach });
    }
    // The jaws reach half their length below the tool point.
    let lowest = tool.z - model.geometry.jaw_size[0] / 2.0;
    let ground = ground(tool.x, tool.y);
    if lowest < ground - GROUND_ALLOWANCE {
        return Some(WorkspaceProblem::BelowGround { depth: ground - lowest });
    }
    None
}

fn limit(limits: &[JointLimit], joint: usize) -> Option<&JointLimit> {
    let name = Joints::NAMES.get(joint)?;
    limits.iter().find(|l| l.name == *name)
}

/// A joint's `max_speed` (0 if the site gives it none).
pub fn max_speed(limits: &[JointLimit], joint: usize) -> f64 {
    limit(limits, joint).map(|l| l.max_speed).unwrap_or(0.0)
}

/// A joint's `max_accel` (0 if the site gives it none).
pub fn max_accel(limits: &[JointLimit], joint: usize) -> f64 {
    limit(limits, joint).map(|l| l.max_accel).unwrap_or(0.0)
}

/// The checks on point `point` of a trajectory, reached at `time` (s from the start) from the
/// point before it (`previous` at `previous_time`): every joint within its range, the driven
/// `columns` (joint indices) within their speed, the tool within the workspace. The twin
/// refuses the trajectory at the first point that fails.
#[allow(clippy::too_many_arguments)]
pub fn check_point(
    model: &MachineModel,
    world_from_chassis: &Isometry3<f64>,
    limits: &LimitsConfig,
    ground: impl Fn(f64, f64) -> f64,
    columns: &[usize],
    point: usize,
    (previous_time, previous): (f64, &Joints),
    (time, joints): (f64, &Joints),
) -> Result<(), TrajectoryProblem> {
    check_limits(joints, &limits.joints).map_err(|source| TrajectoryProblem::JointLimit { point, source })?;
    let dt = time - previous_time;
    for &column in columns {
        let speed = (joints.to_array()[column] - previous.to_array()[column]).abs() / dt.max(1e-9);
        let max = max_speed(&limits.joints, column);
        if speed > max * 1.001 {
            return Err(TrajectoryProblem::SpeedLimit {
                point,
                joint: Joints::NAMES[column],
                speed,
                max,
            });
        }
    }
    match workspace_problem(model, world_from_chassis, joints, limits.max_reach, ground) {
        Some(problem) => Err(TrajectoryProblem::Workspace { point, problem }),
        None => Ok(()),
    }
}

/// The first knot of a trajectory where a joint's velocity would change faster than its
/// `max_accel`. A trajectory is linear between its points (`(seconds from start, positions of
/// the columns)`), starts from `start` moving at `start_velocity` (per arm joint) and ends at
/// rest; the change at a knot must fit within the shorter of the segments either side of it.
pub fn accel_problem(
    limits: &[JointLimit],
    start: &Joints,
    start_velocity: &[f64; ARM.len()],
    columns: &[usize],
    points: &[(f64, Vec<f64>)],
) -> Option<TrajectoryProblem> {
    let start = start.to_array();
    for (k, &column) in columns.iter().enumerate() {
        // (duration, velocity) of each segment, the start's and the end's as instants.
        let mut segments = vec![(f64::INFINITY, start_velocity.get(column).copied().unwrap_or(0.0))];
        let (mut time, mut position) = (0.0, start[column]);
        for (t, p) in points {
            let value = p.get(k).copied().unwrap_or(position);
            segments.push((t - time, (value - position) / (t - time).max(1e-9)));
            (time, position) = (*t, value);
        }
        segments.push((f64::INFINITY, 0.0));
        let max = max_accel(limits, column);
        for (knot, pair) in segments.windows(2).enumerate() {
            let change = (pair[1].1 - pair[0].1).abs();
            let window = pair[0].0.min(pair[1].0);
            if change > max * window * 1.001 + 1e-9 {
                return Some(TrajectoryProblem::AccelLimit {
                    knot,
                    joint: Joints::NAMES[column],
                    change,
                    window,
                    max,
                });
            }
        }
    }
    None
}

/// Every check the twin makes on a well-formed trajectory of the arm joints `columns`, from
/// `start` at rest or moving at `start_velocity`: each point's (`check_point`), then the
/// accelerations (`accel_problem`).
#[allow(clippy::too_many_arguments)]
pub fn check_trajectory(
    model: &MachineModel,
    world_from_chassis: &Isometry3<f64>,
    limits: &LimitsConfig,
    ground: impl Fn(f64, f64) -> f64,
    start: &Joints,
    start_velocity: &[f64; ARM.len()],
    columns: &[usize],
    points: &[(f64, Vec<f64>)],
) -> Result<(), TrajectoryProblem> {
    let (mut previous_time, mut previous) = (0.0, *start);
    for (i, (time, positions)) in points.iter().enumerate() {
        let mut joints = previous.to_array();
        for (&column, &value) in columns.iter().zip(positions) {
            joints[column] = value;
        }
        let joints = Joints::from_array(joints);
        check_point(
            model,
            world_from_chassis,
            limits,
            &ground,
            columns,
            i,
            (previous_time, &previous),
            (*time, &joints),
        )?;
        (previous_time, previous) = (*time, joints);
    }
    match accel_problem(&limits.joints, start, start_velocity, columns, points) {
        Some(problem) => Err(problem),
        None => Ok(()),
    }
}

/// How fast the chassis walks, m/s.
pub const CHASSIS_SPEED: f64 = 0.5;
/// How fast it turns as it walks, rad/s.
pub const CHASSIS_YAW_RATE: f64 = 0.2;

/// One step of `dt` s of a walk from `pose` towards `target` (x, y, yaw): straight at
/// `CHASSIS_SPEED` and turning at `CHASSIS_YAW_RATE` at once, level, standing on `height_at`.
/// Returns the pose after it, and whether `pose` was there already. The twin walks by it, and
/// the planner follows a walk by it to check what the arm sweeps.
pub fn walk_step(
    pose: &Isometry3<f64>,
    target: [f64; 3],
    dt: f64,
    height_at: impl Fn(f64, f64) -> f64,
) -> (Isometry3<f64>, bool) {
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
    let next = Isometry3::from_parts(
        nalgebra::Translation3::new(nx, ny, height_at(nx, ny)),
        nalgebra::UnitQuaternion::from_axis_angle(&nalgebra::Vector3::z_axis(), nyaw),
    );
    (next, distance < 1e-6 && dyaw.abs() < 1e-6)
}

/// A stone on the ground as the chassis sees it: its centre in the world's x-y plane and the
/// radius of its bounding sphere.
#[derive(Debug, Clone, PartialEq)]
pub struct GroundObstacle {
    pub id: String,
    pub centre: [f64; 2],
    pub radius: f64,
}

/// The radius of the circle round the chassis, its body and its legs' pads, m: what a walk
/// sweeps (it yaws as it walks). The legs stand at ± half their spread (as `link_boxes` has
/// them); the spread's own diagonal, which this once was, is the circle's diameter.
pub fn chassis_footprint(geometry: &MachineGeometry) -> f64 {
    let [lx, ly] = geometry.leg_spread;
    let legs = (lx / 2.0 + LEG_PAD_HALF).hypot(ly / 2.0 + LEG_PAD_HALF);
    let [bx, by, _] = geometry.chassis_size;
    legs.max((bx / 2.0).hypot(by / 2.0))
}

/// The first obstacle that a straight walk of the chassis from `from` to `to` (x, y in the
/// world) would run into, and how close its edge would come to the chassis' centre, m: the one
/// whose edge comes closest within the footprint. An obstacle it stands beside already may be
/// walked away from, not towards.
pub fn walk_blocked<'a>(
    geometry: &MachineGeometry,
    from: [f64; 2],
    to: [f64; 2],
    obstacles: impl IntoIterator<Item = &'a GroundObstacle>,
) -> Option<(String, f64)> {
    let footprint = chassis_footprint(geometry);
    let (ax, ay) = (from[0], from[1]);
    let (dx, dy) = (to[0] - ax, to[1] - ay);
    let length2 = dx * dx + dy * dy;
    let mut worst: Option<(String, f64)> = None;
    for obstacle in obstacles {
        let [px, py] = obstacle.centre;
        let t = if length2 > 0.0 {
            (((px - ax) * dx + (py - ay) * dy) / length2).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let nearest = (px - (ax + t * dx)).hypot(py - (ay + t * dy));
        let at_start = (px - ax).hypot(py - ay);
        let edge = nearest - obstacle.radius;
        if edge < footprint && nearest < at_start - 1e-6 && worst.as_ref().is_none_or(|w| edge < w.1) {
            worst = Some((obstacle.id.clone(), edge));
        }
    }
    worst
}

/// Whether the chassis' legs stay on a terrain of `terrain_size` (x, y, m, centred on the
/// origin) at station (x, y): the twin refuses a walk off it (`workspace`). Returns the usable
/// half extents when they do not.
pub fn station_off_terrain(geometry: &MachineGeometry, terrain_size: [f64; 2], x: f64, y: f64) -> Option<[f64; 2]> {
    let margin = geometry.leg_spread[0].max(geometry.leg_spread[1]);
    let half = [terrain_size[0] / 2.0 - margin, terrain_size[1] / 2.0 - margin];
    if x.abs() > half[0] || y.abs() > half[1] {
        Some(half)
    } else {
        None
    }
}
