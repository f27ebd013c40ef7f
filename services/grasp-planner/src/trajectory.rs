//! Joint-space trajectories: each segment a quintic (rest to rest, smooth in acceleration)
//! time-scaled so that every joint arrives together within `speed_fraction` of its `max_speed`
//! and `max_accel` (the margin for the actuators' lag), sampled into knots the twin follows,
//! checked with the twin's own limit checks (`machine_limits::check_trajectory`), for
//! collisions along its whole length at a fine step (with a held stone as part of the arm) and
//! for the grip under its accelerations.
//!
//! Comparisons are written `!(x <= limit)` on purpose: NaN fails them.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use cairn_geometry::MachineModel;
use cairn_geometry::grip::{self, HeldStone, Pads};
use cairn_geometry::kinematics::Joints;
use cairn_geometry::machine_limits::{self, ARM, TrajectoryProblem};
use cairn_site_config::LimitsConfig;
use cairn_site_config::grasp_planner::GraspPlannerParams;
use nalgebra::{Isometry3, Translation3, Vector3};

use crate::grasp::{gripper_boxes, gripper_hits, stones_touched};
use crate::scene::{Hull, Scene};
use crate::station::Station;

/// A stone this close to the jaws (beyond the clearance), m, is risen out of before a pick,
/// as one they touch is.
const NEAR_JAWS: f64 = 0.10;

/// The minimum-jerk blend s(τ) = 10τ³ − 15τ⁴ + 6τ⁵ and its first two derivatives' peaks.
fn quintic(tau: f64) -> f64 {
    let t = tau.clamp(0.0, 1.0);
    t * t * t * (10.0 + t * (-15.0 + 6.0 * t))
}
const QUINTIC_PEAK_SPEED: f64 = 1.875;
const QUINTIC_PEAK_ACCEL: f64 = 5.773_502_691_896_258;

/// One segment: from `from` to `to` (arm joints; the gripper's opening is carried along) in
/// `duration` s.
#[derive(Debug, Clone, PartialEq)]
pub struct Segment {
    pub from: Joints,
    pub to: Joints,
    pub duration: f64,
}

impl Segment {
    /// The quickest synchronised quintic within `fraction` of each arm joint's limits, its
    /// duration a whole number of `knot_step`s.
    pub fn new(from: Joints, to: Joints, limits: &LimitsConfig, fraction: f64, knot_step: f64) -> Self {
        let (a, b) = (from.to_array(), to.to_array());
        let mut duration: f64 = 0.0;
        for joint in 0..ARM.len() {
            let distance = (b[joint] - a[joint]).abs();
            let speed = machine_limits::max_speed(&limits.joints, joint) * fraction;
            let accel = machine_limits::max_accel(&limits.joints, joint) * fraction;
            if distance > 0.0 && speed > 0.0 && accel > 0.0 {
                duration = duration
                    .max(QUINTIC_PEAK_SPEED * distance / speed)
                    .max((QUINTIC_PEAK_ACCEL * distance / accel).sqrt());
            }
        }
        // Two knots at least, so the twin's knot-to-knot accelerations stay those of the curve.
        let knots = (duration / knot_step).ceil().max(2.0);
        Self {
            from,
            to,
            duration: knots * knot_step,
        }
    }

    /// The joints `t` s into the segment.
    pub fn at(&self, t: f64) -> Joints {
        let s = if self.duration > 0.0 {
            quintic(t / self.duration)
        } else {
            1.0
        };
        let (a, b) = (self.from.to_array(), self.to.to_array());
        let mut out = [0.0; 6];
        for k in 0..6 {
            out[k] = a[k] + (b[k] - a[k]) * s;
        }
        Joints::from_array(out)
    }
}

/// A segment as the twin takes it: knots every `knot_step` s, (time from start, positions of
/// the arm joints in `ARM` order).
pub fn knots(segment: &Segment, knot_step: f64) -> Vec<(f64, Vec<f64>)> {
    let count = (segment.duration / knot_step).round().max(1.0) as usize;
    (1..=count)
        .map(|k| {
            let t = k as f64 * segment.duration / count as f64;
            let joints = segment.at(t).to_array();
            (t, joints[..ARM.len()].to_vec())
        })
        .collect()
}

/// A held stone, as part of the arm.
pub struct Held<'a> {
    pub hull: &'a Hull,
    pub radius: f64,
    pub gripper_from_stone: Isometry3<f64>,
    pub id: &'a str,
    pub mass: f64,
    pub inertia: nalgebra::Matrix3<f64>,
    /// Contact centre, gripper frame.
    pub contact_centre: nalgebra::Point3<f64>,
    pub pads: Pads,
}

/// Why a segment is not executable.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SegmentProblem {
    #[error("the twin would refuse it ({code}): {0}", code = .0.code())]
    Limits(TrajectoryProblem),
    #[error("at {t:.2} s the {what}")]
    Collision { t: f64, what: String },
    #[error("at {t:.2} s the held stone would slip: the load uses {utilisation:.2} of the pads' friction")]
    Slips { t: f64, utilisation: f64 },
    #[error("the walk would take over {seconds:.0} s: the station is too far to walk to in one go")]
    WalkTooLong { seconds: f64 },
}

/// The longest walk planned in one go, s: stations lie a few metres off (at 0.5 m/s and
/// 0.2 rad/s a walk takes seconds); a longer one is a station chosen wrong, not a plan.
pub const MAX_WALK_S: f64 = 120.0;

/// Checks a segment: the twin's limit checks on its knots from rest; the gripper (and a held
/// stone, at the samples `held_check` of the time says) clear of the scene at every
/// `check_step_s` and at most `check_step_rad` of joint motion; and the grip under the held
/// stone's accelerations.
#[allow(clippy::too_many_arguments)]
pub fn check_segment(
    model: &MachineModel,
    world_from_chassis: &Isometry3<f64>,
    limits: &LimitsConfig,
    params: &GraspPlannerParams,
    scene: &mut Scene,
    segment: &Segment,
    held: Option<&Held>,
    ignore: &[&str],
    // Whether the held stone is checked at this sample (it rests on its supports at the ends
    // of the lift and the place).
    held_check: impl Fn(f64) -> bool,
    ground_fallback: f64,
) -> Result<(), SegmentProblem> {
    let points = knots(segment, params.knot_step_s);
    let columns: Vec<usize> = (0..ARM.len()).collect();
    let ground = |x: f64, y: f64| scene_ground(scene, x, y, ground_fallback);
    machine_limits::check_trajectory(
        model,
        world_from_chassis,
        limits,
        ground,
        &segment.from,
        &[0.0; ARM.len()],
        &columns,
        &points,
    )
    .map_err(SegmentProblem::Limits)?;
    let (a, b) = (segment.from.to_array(), segment.to.to_array());
    let travel = (0..ARM.len()).map(|k| (b[k] - a[k]).abs()).fold(0.0, f64::max);
    let by_time = (segment.duration / params.check_step_s).ceil();
    // The quintic's steepest part moves 1.875 × the mean: the step in rad holds there too.
    let by_angle = (QUINTIC_PEAK_SPEED * travel / params.check_step_rad).ceil();
    let samples = by_time.max(by_angle).max(1.0) as usize;
    let dt = segment.duration / samples as f64;
    let stone_pose = |t: f64, held: &Held| -> Isometry3<f64> {
        model.forward(world_from_chassis, &segment.at(t)).world_from_gripper * held.gripper_from_stone
    };
    for k in 0..=samples {
        let t = k as f64 * dt;
        let joints = segment.at(t);
        if let Some(hit) = gripper_hits(model, scene, world_from_chassis, &joints, params.clearance, ignore) {
            return Err(SegmentProblem::Collision { t, what: hit });
        }
        if let Some(h) = held {
            let pose = stone_pose(t, h);
            if held_check(t)
                && let Some(hit) = scene.hull_hits(h.hull, h.radius, &pose, params.clearance, ignore)
            {
                return Err(SegmentProblem::Collision {
                    t,
                    what: format!("held stone: {hit}"),
                });
            }
            // The centre of mass's acceleration and the stone's angular acceleration by central
            // differences of the planned motion.
            if k > 0 && k < samples {
                let (before, after) = (stone_pose(t - dt, h), stone_pose(t + dt, h));
                let centre = |p: &Isometry3<f64>| p.translation.vector;
                let acceleration = (centre(&after) - 2.0 * centre(&pose) + centre(&before)) / (dt * dt);
                let spin = |to: &Isometry3<f64>, from: &Isometry3<f64>| {
                    (to.rotation * from.rotation.inverse()).scaled_axis() / dt
                };
                let angular: Vector3<f64> = (spin(&after, &pose) - spin(&pose, &before)) / dt;
                let gripper = pose * h.gripper_from_stone.inverse();
                let stone = HeldStone {
                    mass: h.mass,
                    inertia: h.inertia,
                    world_from_stone: pose,
                    contact_centre: gripper * h.contact_centre,
                    jaw_axis: gripper.rotation * Vector3::y(),
                };
                let load = grip::grip_load(&stone, &acceleration, &angular, &h.pads);
                if !(load.utilisation() <= params.max_grip_utilisation) {
                    return Err(SegmentProblem::Slips {
                        t,
                        utilisation: load.utilisation(),
                    });
                }
            }
        }
    }
    Ok(())
}

/// Checks a walk from `from` to `station` with the arm still at `joints`: the chassis moves
/// as the twin walks it (`machine_limits::walk_step`), and the gripper's links and a held stone
/// are checked clear of the scene every `check_step_s` of it. The station search checks the
/// chassis alone; the arm held out 4–6 m sweeps its own path beside it, and turns with it.
#[allow(clippy::too_many_arguments)]
pub fn check_walk(
    model: &MachineModel,
    params: &GraspPlannerParams,
    scene: &mut Scene,
    from: &Isometry3<f64>,
    station: &Station,
    joints: &Joints,
    held: Option<&Held>,
    ignore: &[&str],
    ground_fallback: f64,
) -> Result<(), SegmentProblem> {
    let target = [station.position[0], station.position[1], station.yaw];
    let dt = params.check_step_s;
    let most = (MAX_WALK_S / dt).ceil() as usize;
    let mut pose = *from;
    for k in 0..=most {
        let t = k as f64 * dt;
        if let Some(hit) = gripper_hits(model, scene, &pose, joints, params.clearance, ignore) {
            return Err(SegmentProblem::Collision {
                t,
                what: format!("{hit} (walking)"),
            });
        }
        if let Some(h) = held {
            let stone = model.forward(&pose, joints).world_from_gripper * h.gripper_from_stone;
            if let Some(hit) = scene.hull_hits(h.hull, h.radius, &stone, params.clearance, ignore) {
                return Err(SegmentProblem::Collision {
                    t,
                    what: format!("held stone: {hit} (walking)"),
                });
            }
        }
        let (next, arrived) =
            machine_limits::walk_step(&pose, target, dt, |x, y| scene_ground(scene, x, y, ground_fallback));
        if arrived {
            return Ok(());
        }
        pose = next;
    }
    Err(SegmentProblem::WalkTooLong { seconds: MAX_WALK_S })
}

/// The walk to `station`, through its stops on the way, each leg checked as
/// `check_walk` checks it: its steps, in order.
#[allow(clippy::too_many_arguments)]
fn walk_to(
    model: &MachineModel,
    params: &GraspPlannerParams,
    scene: &mut Scene,
    from: &Isometry3<f64>,
    station: &Station,
    joints: &Joints,
    held: Option<&Held>,
    ignore: &[&str],
    ground_fallback: f64,
) -> Result<Vec<Step>, SegmentProblem> {
    let mut steps = Vec::new();
    let mut at = *from;
    for via in station.via.stations() {
        check_walk(model, params, scene, &at, &via, joints, held, ignore, ground_fallback)?;
        steps.push(Step::Walk { station: via });
        let ground = scene_ground(scene, via.position[0], via.position[1], ground_fallback);
        at = via.world_from_chassis(ground);
    }
    let last = Station::at(station.position, station.yaw);
    check_walk(model, params, scene, &at, &last, joints, held, ignore, ground_fallback)?;
    steps.push(Step::Walk { station: last });
    Ok(steps)
}

fn scene_ground(scene: &Scene, x: f64, y: f64, fallback: f64) -> f64 {
    scene.ground_height(x, y, fallback)
}

/// What the machine does at a step of a pick and place.
#[derive(Debug, Clone, PartialEq)]
pub enum Step {
    /// The arm follows a segment, the chassis standing at `world_from_chassis`.
    Arm {
        phase: Phase,
        segment: Segment,
        world_from_chassis: Isometry3<f64>,
    },
    /// The jaws close with `force` N, or open (`force` 0) to `opening` m (fully without one).
    Gripper {
        phase: Phase,
        close: bool,
        force: f64,
        opening: Option<f64>,
    },
    /// The chassis walks to another station.
    Walk { station: crate::station::Station },
}

/// A gap the jaws are at already, m: no command to move them.
const OPENING_TOLERANCE: f64 = 0.01;

/// The phases of a pick and place, in order: the wire's own enum, so that a request's phases
/// and a reply's steps need no translation.
pub use cairn_protocol::grasp_plan::MotionPhase as Phase;

/// Why a motion could not be planned.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MotionError {
    #[error("{phase:?}: the waypoint is unreachable: {reason}")]
    Unreachable { phase: Phase, reason: String },
    #[error("{phase:?}: {problem}")]
    Segment { phase: Phase, problem: SegmentProblem },
    #[error("the grasp has no place end: plan the place phases with a target")]
    NoPlace,
}

/// The stone in the hand for the motion's checks.
pub struct MotionStone<'a> {
    pub id: &'a str,
    pub hull: &'a Hull,
    pub radius: f64,
    pub mass: f64,
    /// 1-σ of `mass`, kg.
    pub mass_std_dev: f64,
    pub inertia: nalgebra::Matrix3<f64>,
}

/// Tilts from the vertical at which the held stone's approach to its place is tried, rad.
const APPROACH_TILTS: [f64; 2] = [0.35, 0.7];
/// Azimuths tried at each tilt.
const APPROACH_AZIMUTHS: usize = 8;
/// Sweep step along an approach, m.
const APPROACH_STEP: f64 = 0.05;

/// The directions (world, unit, pointing away from the place) along which the held stone may
/// come down to its place, clearest first: the chassis' vertical, and tilted ones at every
/// azimuth about it. Each is swept back from the place pose, from one step off (where the
/// stone touches its bed), to the lift height; its clearance is how far the stone's hull stays
/// `clearance` from the map and the stones. Ties keep the vertical first, so an open site gets
/// the paper's approach. A tool axis that leans in the arm's plane stays in it only where the
/// tool point does: then each direction loses its part across the plane (the arm has no joint
/// that would follow it), and those that come to the same are one.
pub fn place_approaches(
    scene: &mut Scene,
    held: &Held,
    world_from_gripper_place: &Isometry3<f64>,
    (model, world_from_chassis): (&MachineModel, &Isometry3<f64>),
    params: &GraspPlannerParams,
    ignore: &[&str],
) -> Vec<Vector3<f64>> {
    let world_from_stone = world_from_gripper_place * held.gripper_from_stone;
    let up = world_from_chassis.rotation * Vector3::z();
    let tool = world_from_gripper_place.rotation * Vector3::x();
    let across = if tool.cross(&up).norm() > 1e-9 {
        let target = nalgebra::Point3::from(world_from_gripper_place.translation.vector);
        cairn_geometry::inverse::arm_plane_at(model, world_from_chassis, &target)
            .ok()
            .map(|(_, normal)| normal)
    } else {
        None
    };
    let mut directions = vec![up];
    for tilt in APPROACH_TILTS {
        for k in 0..APPROACH_AZIMUTHS {
            let azimuth = k as f64 * std::f64::consts::TAU / APPROACH_AZIMUTHS as f64;
            let local = Vector3::new(tilt.sin() * azimuth.cos(), tilt.sin() * azimuth.sin(), tilt.cos());
            let mut direction = world_from_chassis.rotation * local;
            if let Some(normal) = across {
                direction -= normal * normal.dot(&direction);
            }
            let Some(direction) = direction.try_normalize(1e-9) else {
                continue;
            };
            if directions.iter().all(|d| d.dot(&direction) < 1.0 - 1e-9) {
                directions.push(direction);
            }
        }
    }
    let steps = (params.lift_height / APPROACH_STEP).ceil().max(1.0) as usize;
    let mut scored: Vec<(f64, usize, Vector3<f64>)> = directions
        .into_iter()
        .enumerate()
        .map(|(i, direction)| {
            let mut free = 0.0;
            for k in 1..=steps {
                let distance = (k as f64 * APPROACH_STEP).min(params.lift_height);
                let pose = Translation3::from(direction * distance) * world_from_stone;
                if scene
                    .hull_hits(held.hull, held.radius, &pose, params.clearance, ignore)
                    .is_some()
                {
                    break;
                }
                free = distance;
            }
            (free, i, direction)
        })
        .collect();
    // Clearest first; among equals, the order above (the vertical, then the lesser tilts).
    scored.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
    scored.into_iter().map(|(_, _, d)| d).collect()
}

/// Jaws that start touching a stone rise straight up over its top, then by the first of these
/// more that frees them, m.
const FREEING_RISES: [f64; 5] = [0.0, 0.25, 0.5, 1.0, 1.5];

/// Where no straight rise is within reach, the boom is raised by the first of these that
/// frees the jaws, rad (up to its limit), the wrist kept or turned back by as much.
const FREEING_BOOM_RAISES: [f64; 5] = [0.1, 0.2, 0.3, 0.45, 0.6];

/// The height of the lowest corner of the gripper's links at `joints`.
fn gripper_lowest(model: &MachineModel, world_from_chassis: &Isometry3<f64>, joints: &Joints) -> f64 {
    gripper_boxes(model, world_from_chassis, joints, 0.0)
        .iter()
        .map(|(pose, half)| pose.translation.z - world_half_extents(pose, half).z)
        .fold(f64::INFINITY, f64::min)
}

/// A box's half extents along the world's axes: each of its own half extents times its axis'
/// share of that world axis (the bounds of its corners about its centre).
fn world_half_extents(pose: &Isometry3<f64>, half: &Vector3<f64>) -> Vector3<f64> {
    pose.rotation.to_rotation_matrix().matrix().abs() * half
}

/// Before a walk the arm tries the full rise to `carry_height`, then these shares of it.
const RAISE_SHARES: [f64; 4] = [1.0, 0.75, 0.5, 0.25];

/// Where the held stone cannot swing straight to its pre-place, the route over the top tries
/// the clearest of the pre-place poses, this many.
const OVER_THE_TOP_APPROACHES: usize = 3;

/// The height of the held stone's lowest hull point with the gripper at `world_from_gripper`.
fn held_lowest(held: &Held, world_from_gripper: &Isometry3<f64>) -> f64 {
    let world_from_stone = world_from_gripper * held.gripper_from_stone;
    held.hull
        .points()
        .iter()
        .map(|p| (world_from_stone * nalgebra::Point3::new(f64::from(p.x), f64::from(p.y), f64::from(p.z))).z)
        .fold(f64::INFINITY, f64::min)
}

/// Whether two stations are the same within a centimetre and a tenth of a degree.
fn same_station(a: &Station, b: &Station) -> bool {
    let turn = (a.yaw - b.yaw + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
    (a.position[0] - b.position[0]).hypot(a.position[1] - b.position[1]) < 0.01 && turn.abs() < 0.1f64.to_radians()
}

/// Plans the `phases` of moving a stone with `grasp` from the joints `start`, the chassis at
/// `world_from_chassis_now`: each arm segment a checked quintic, the gripper's commands and
/// the walks between them (first to the pick's station, when it is another).
#[allow(clippy::too_many_arguments)]
pub fn plan_motion(
    model: &MachineModel,
    limits: &LimitsConfig,
    jaw_friction: f64,
    params: &GraspPlannerParams,
    scene: &mut Scene,
    grasp: &crate::grasp::Grasp,
    stone: &MotionStone,
    start: &Joints,
    world_from_chassis_now: &Isometry3<f64>,
    phases: &[Phase],
) -> Result<Vec<Step>, MotionError> {
    use cairn_geometry::inverse::solve;
    let wants = |p: Phase| phases.contains(&p);
    let pick = &grasp.pick;
    let mut steps = Vec::new();
    let mut joints = *start;
    let mut chassis = pick.world_from_chassis;
    let ground = pick.world_from_chassis.translation.z;
    let back = |pose: &Isometry3<f64>, distance: f64| pose * Isometry3::translation(-distance, 0.0, 0.0);
    // Up is the chassis' up: the arm's plane is vertical in the chassis frame, and a tool
    // point moved along it stays in that plane (on a slope the world's up leaves it, and a
    // leaning tool axis with it).
    let up = |chassis: &Isometry3<f64>, pose: &Isometry3<f64>, height: f64| {
        Translation3::from(chassis.rotation * Vector3::z() * height) * pose
    };
    let held = Held {
        hull: stone.hull,
        radius: stone.radius,
        gripper_from_stone: grasp.stone_from_gripper.inverse(),
        id: stone.id,
        mass: stone.mass + params.mass_sigmas * stone.mass_std_dev.max(0.0),
        inertia: stone.inertia,
        contact_centre: grasp.gripper_contact_centre,
        pads: Pads {
            grip_force: grasp.grip_force,
            friction: jaw_friction,
            patch_radius: grip::MIN_PATCH_RADIUS,
        },
    };
    let moved = [stone.id];
    // Swept before the arm's checks borrow the scene.
    let approaches = match &grasp.place {
        Some(place) if wants(Phase::PrePlace) => place_approaches(
            scene,
            &held,
            &place.world_from_gripper,
            (model, &place.world_from_chassis),
            params,
            &moved,
        ),
        _ => Vec::new(),
    };
    // The arm from `joints` to `goal`, checked, as the next step.
    let go_to = |scene: &mut Scene,
                 phase: Phase,
                 chassis: &Isometry3<f64>,
                 goal: Joints,
                 joints: &mut Joints,
                 holding: bool,
                 held_check: &dyn Fn(f64, f64) -> bool,
                 ignore: &[&str],
                 steps: &mut Vec<Step>|
     -> Result<(), MotionError> {
        let segment = Segment::new(*joints, goal, limits, params.speed_fraction, params.knot_step_s);
        let duration = segment.duration;
        check_segment(
            model,
            chassis,
            limits,
            params,
            scene,
            &segment,
            if holding { Some(&held) } else { None },
            ignore,
            |t| held_check(t, duration),
            ground,
        )
        .map_err(|problem| MotionError::Segment { phase, problem })?;
        *joints = goal;
        steps.push(Step::Arm {
            phase,
            segment,
            world_from_chassis: *chassis,
        });
        Ok(())
    };
    let go = |scene: &mut Scene,
              phase: Phase,
              chassis: &Isometry3<f64>,
              pose: &Isometry3<f64>,
              opening: f64,
              joints: &mut Joints,
              holding: bool,
              held_check: &dyn Fn(f64, f64) -> bool,
              ignore: &[&str],
              steps: &mut Vec<Step>|
     -> Result<(), MotionError> {
        let goal =
            solve(model, chassis, pose, opening, &limits.joints, joints).map_err(|e| MotionError::Unreachable {
                phase,
                reason: e.to_string(),
            })?;
        go_to(scene, phase, chassis, goal, joints, holding, held_check, ignore, steps)
    };
    // The first of `poses` that `go` reaches, gone to; else the last one's error. (`go`
    // changes the joints and the steps only when the segment checks clear.)
    let go_first = |scene: &mut Scene,
                    phase: Phase,
                    chassis: &Isometry3<f64>,
                    poses: &[Isometry3<f64>],
                    opening: f64,
                    joints: &mut Joints,
                    holding: bool,
                    held_check: &dyn Fn(f64, f64) -> bool,
                    ignore: &[&str],
                    steps: &mut Vec<Step>|
     -> Result<Isometry3<f64>, MotionError> {
        let mut reached = Err(MotionError::NoPlace);
        for pose in poses {
            reached = go(
                scene, phase, chassis, pose, opening, joints, holding, held_check, ignore, steps,
            )
            .map(|()| *pose);
            if reached.is_ok() {
                break;
            }
        }
        reached
    };
    let always = |_: f64, _: f64| true;
    // Jaws left touching a localized stone (one just put back, whose model lies a little off
    // where the jaws let it go; a look that could not rise): first straight up until the
    // gripper's lowest corner clears the stones' tops, those stones left out of that rise
    // alone, for the machine is in them already. The pose risen to must be clear of all.
    // Jaws a few centimetres from one count too: the pre-grasp opens them, into it (after a
    // put-down in the yard every later pick was refused on the stone just let go).
    let picking = [Phase::PreGrasp, Phase::Grasp, Phase::Lift].iter().any(|p| wants(*p));
    let stuck = if picking {
        stones_touched(
            model,
            scene,
            world_from_chassis_now,
            &joints,
            params.clearance + NEAR_JAWS,
        )
    } else {
        Vec::new()
    };
    // Or left in map points no localized stone explains (a stone never scanned, whose grasp
    // did not hold and which the back-out left them in): those points are left out of the
    // rise alone, as the stones are.
    let in_map = picking && {
        let stuck_ids: Vec<&str> = stuck.iter().map(String::as_str).collect();
        gripper_hits(
            model,
            scene,
            world_from_chassis_now,
            &joints,
            params.clearance,
            &stuck_ids,
        )
        .is_some()
    };
    if !stuck.is_empty() || in_map {
        let gripper = model.forward(world_from_chassis_now, &joints).world_from_gripper;
        let ignore: Vec<&str> = stuck.iter().map(String::as_str).collect();
        let top = stuck
            .iter()
            .filter_map(|id| scene.stone_top(id))
            .fold(f64::NEG_INFINITY, f64::max);
        let over_tops =
            (top + 2.0 * params.clearance - gripper_lowest(model, world_from_chassis_now, &joints)).max(0.0);
        if in_map {
            // What the gripper's boxes sweep rising straight up as far as the freeing goes: the
            // stone they are in is in that column, as a localized stone's whole hull is left out.
            let reach = over_tops + FREEING_RISES.iter().copied().fold(0.0, f64::max) + 2.0 * params.clearance;
            let columns = gripper_boxes(model, world_from_chassis_now, &joints, params.clearance)
                .iter()
                .map(|(pose, half)| {
                    let e = world_half_extents(pose, half);
                    let centre = pose.translation.vector + Vector3::z() * (reach / 2.0);
                    (
                        Isometry3::translation(centre.x, centre.y, centre.z),
                        e + Vector3::z() * (reach / 2.0),
                    )
                })
                .collect();
            scene.exempt_map_in(columns);
        }
        let mut last_why = String::new();
        // Straight up (the tool's pose kept), then, where that leaves the arm's reach (a stone
        // put back close to the machine), the boom raised, the stick and cabin kept.
        let straight = FREEING_RISES.iter().filter_map(|extra| {
            let pose = up(world_from_chassis_now, &gripper, over_tops + extra);
            solve(
                model,
                world_from_chassis_now,
                &pose,
                joints.gripper,
                &limits.joints,
                &joints,
            )
            .map_err(|e| last_why = format!("risen {:.2} m, out of reach: {e}", over_tops + extra))
            .ok()
        });
        let boom_max = limits.joint("boom").map_or(joints.boom, |l| l.max);
        let (tilt_min, tilt_max) = limits
            .joint("wrist_tilt")
            .map_or((joints.wrist_tilt, joints.wrist_tilt), |l| (l.min, l.max));
        let from = joints;
        // The wrist kept as it is, or turned back by what the boom turns (the jaws' tilt kept).
        let boom_raises = FREEING_BOOM_RAISES.iter().flat_map(move |raise| {
            let boom = (from.boom + raise).min(boom_max);
            [0.0, 1.0, -1.0].map(|sign| Joints {
                boom,
                wrist_tilt: (from.wrist_tilt + sign * (boom - from.boom)).clamp(tilt_min, tilt_max),
                ..from
            })
        });
        let mut goals: Vec<Joints> = straight.collect();
        goals.extend(boom_raises);
        let freed = goals.into_iter().any(|goal| {
            // The pose risen to must be clear of everything, the map points left out included.
            let exempt = scene.take_exempt();
            let hit = gripper_hits(model, scene, world_from_chassis_now, &goal, params.clearance, &[]);
            scene.exempt_map_in(exempt);
            if let Some(hit) = hit {
                last_why = format!("risen, the {hit}");
                return false;
            }
            go_to(
                scene,
                Phase::PreGrasp,
                world_from_chassis_now,
                goal,
                &mut joints,
                false,
                &always,
                &ignore,
                &mut steps,
            )
            .map_err(|e| last_why = format!("on the way up: {e}"))
            .is_ok()
        });
        scene.clear_exempt();
        if !freed {
            let touching = if in_map {
                stuck
                    .iter()
                    .map(String::as_str)
                    .chain(["the map"])
                    .collect::<Vec<_>>()
                    .join(", ")
            } else {
                stuck.join(", ")
            };
            return Err(MotionError::Segment {
                phase: Phase::PreGrasp,
                problem: SegmentProblem::Collision {
                    t: 0.0,
                    what: format!(
                        "gripper starts touching {touching} and no rise of {over_tops:.2} to {:.2} m, nor of the boom by up to {:.2} rad, frees it (last: {last_why})",
                        over_tops + FREEING_RISES.iter().copied().fold(0.0, f64::max),
                        FREEING_BOOM_RAISES.iter().copied().fold(0.0, f64::max)
                    ),
                },
            });
        }
    }
    // The pick may need another station than where the machine stands: walk there first, the
    // jaws' tips raised to `carry_height` (the walk is checked for the chassis alone).
    if picking && !same_station(&Station::of(world_from_chassis_now), &pick.station) {
        let gripper = model.forward(world_from_chassis_now, &joints).world_from_gripper;
        let tips = gripper.translation.z - model.geometry.jaw_size[0];
        let rise = world_from_chassis_now.translation.z + params.carry_height - tips;
        if rise > 0.01 {
            // As high as it goes; the walk's own check says whether that is enough.
            let opening = joints.gripper;
            let raised = RAISE_SHARES.map(|share| up(world_from_chassis_now, &gripper, rise * share));
            let _ = go_first(
                scene,
                Phase::PreGrasp,
                world_from_chassis_now,
                &raised,
                opening,
                &mut joints,
                false,
                &always,
                &[],
                &mut steps,
            );
        }
        let walk = walk_to(
            model,
            params,
            scene,
            world_from_chassis_now,
            &pick.station,
            &joints,
            None,
            &[],
            ground,
        )
        .map_err(|problem| MotionError::Segment {
            phase: Phase::PreGrasp,
            problem,
        })?;
        steps.extend(walk);
    }
    // Resting on its supports in the first half of the lift and the last of the place.
    let after_half = |t: f64, d: f64| t >= d / 2.0;
    let before_half = |t: f64, d: f64| t <= d / 2.0;
    if wants(Phase::PreGrasp) {
        // Above the stone with the jaws as they are, then opened (or narrowed) to the
        // approach's gap there: the machine's jaws keep their gap until told.
        // Back along the tool axis; a tool leaning far (a stone lying tipped over) may have
        // no room for its wrist there: then half as far along it, else from straight above.
        let opening = joints.gripper;
        let d = params.approach_distance;
        go_first(
            scene,
            Phase::PreGrasp,
            &chassis,
            &[
                back(&pick.world_from_gripper, d),
                back(&pick.world_from_gripper, d / 2.0),
                up(&chassis, &pick.world_from_gripper, d),
            ],
            opening,
            &mut joints,
            false,
            &always,
            &[],
            &mut steps,
        )?;
        if (joints.gripper - grasp.approach_opening).abs() > OPENING_TOLERANCE {
            joints.gripper = grasp.approach_opening;
            if let Some(hit) = gripper_hits(model, scene, &chassis, &joints, params.clearance, &[]) {
                return Err(MotionError::Segment {
                    phase: Phase::PreGrasp,
                    problem: SegmentProblem::Collision {
                        t: 0.0,
                        what: format!("opening the jaws: {hit}"),
                    },
                });
            }
            steps.push(Step::Gripper {
                phase: Phase::PreGrasp,
                close: false,
                force: 0.0,
                opening: Some(grasp.approach_opening),
            });
        }
    }
    if wants(Phase::Grasp) {
        go(
            scene,
            Phase::Grasp,
            &chassis,
            &pick.world_from_gripper,
            grasp.approach_opening,
            &mut joints,
            false,
            &always,
            &[],
            &mut steps,
        )?;
        steps.push(Step::Gripper {
            phase: Phase::Grasp,
            close: true,
            force: grasp.grip_force,
            opening: None,
        });
        joints.gripper = grasp.contact_width;
    }
    if wants(Phase::Lift) {
        let pose = up(&chassis, &pick.world_from_gripper, params.lift_height);
        go(
            scene,
            Phase::Lift,
            &chassis,
            &pose,
            grasp.contact_width,
            &mut joints,
            true,
            &after_half,
            &moved,
            &mut steps,
        )?;
    }
    let place_phases = [
        Phase::Transfer,
        Phase::PrePlace,
        Phase::Place,
        Phase::Release,
        Phase::Retreat,
    ];
    if place_phases.iter().any(|p| wants(*p)) {
        let place = grasp.place.as_ref().ok_or(MotionError::NoPlace)?;
        if wants(Phase::Transfer) && !same_station(&place.station, &pick.station) {
            // The walk is checked for the chassis alone: first the stone goes up, clear of
            // the stones it will pass over, as high towards `carry_height` as the arm reaches.
            // From where the gripper is: after the lift, or where a stone held already hangs.
            let lifted = model.forward(&chassis, &joints).world_from_gripper;
            let lowest = held_lowest(&held, &lifted);
            let rise = ground + params.carry_height - lowest;
            if rise > 0.01 {
                let raised = RAISE_SHARES.map(|share| up(&chassis, &lifted, rise * share));
                let carried = go_first(
                    scene,
                    Phase::Transfer,
                    &chassis,
                    &raised,
                    grasp.contact_width,
                    &mut joints,
                    true,
                    &always,
                    &moved,
                    &mut steps,
                );
                if carried.is_err() {
                    return Err(MotionError::Unreachable {
                        phase: Phase::Transfer,
                        reason: format!(
                            "the stone cannot be raised clear to walk ({:.2} m wanted above the ground)",
                            params.carry_height
                        ),
                    });
                }
            }
            let walk = walk_to(
                model,
                params,
                scene,
                &chassis,
                &place.station,
                &joints,
                Some(&held),
                &moved,
                ground,
            )
            .map_err(|problem| MotionError::Segment {
                phase: Phase::Transfer,
                problem,
            })?;
            steps.extend(walk);
            chassis = place.world_from_chassis;
        }
        if wants(Phase::PrePlace) {
            // From the clearest direction that the arm reaches and that checks clear.
            let poses: Vec<Isometry3<f64>> = approaches
                .iter()
                .map(|direction| Translation3::from(direction * params.lift_height) * place.world_from_gripper)
                .collect();
            // None to try: the place is gone to from where the arm is.
            if !poses.is_empty()
                && let Err(direct) = go_first(
                    scene,
                    Phase::PrePlace,
                    &chassis,
                    &poses,
                    grasp.contact_width,
                    &mut joints,
                    true,
                    &always,
                    &moved,
                    &mut steps,
                )
            {
                // Swung across low from where it hangs, the stone may sweep through the stones
                // between: over them instead, up from here towards `carry_height`, across at
                // that height and down onto the pre-place (each leg checked).
                let from = model.forward(&chassis, &joints).world_from_gripper;
                let lowest = held_lowest(&held, &from);
                let rise = ground + params.carry_height - lowest;
                let mut over = Err(direct);
                'over: for share in RAISE_SHARES {
                    let height = lowest + (rise * share).max(0.0);
                    for pose in poses.iter().take(OVER_THE_TOP_APPROACHES) {
                        let (joints_before, steps_before) = (joints, steps.len());
                        let route = [
                            up(&chassis, &from, height - lowest),
                            up(&chassis, pose, height - held_lowest(&held, pose)),
                            *pose,
                        ];
                        let mut made = Ok(());
                        for leg in &route {
                            made = go(
                                scene,
                                Phase::PrePlace,
                                &chassis,
                                leg,
                                grasp.contact_width,
                                &mut joints,
                                true,
                                &always,
                                &moved,
                                &mut steps,
                            );
                            if made.is_err() {
                                break;
                            }
                        }
                        match made {
                            Ok(()) => {
                                over = Ok(());
                                break 'over;
                            }
                            // The direct swing's problem is the one to report.
                            Err(_) => {
                                joints = joints_before;
                                steps.truncate(steps_before);
                            }
                        }
                    }
                }
                over?;
            }
        }
        if wants(Phase::Place) {
            go(
                scene,
                Phase::Place,
                &chassis,
                &place.world_from_gripper,
                grasp.contact_width,
                &mut joints,
                true,
                &before_half,
                &moved,
                &mut steps,
            )?;
        }
        if wants(Phase::Release) {
            // A margin wider than the jaws came in with: the stone, let go, may lean on a jaw
            // as it settles, and the retreat would drag it (at the approach's gap one turned
            // 17° on the wall); fully open, they would reach the stones beside it.
            // A jaw that would open into the ground or a stone beside (the tool leaning, on a
            // stone tipped over) opens only to the approach's gap.
            let max = limits.joint("gripper").map_or(grasp.approach_opening, |l| l.max);
            let wide = (grasp.approach_opening + params.opening_margin)
                .min(max)
                .max(grasp.approach_opening);
            let opened = Joints {
                gripper: wide,
                ..joints
            };
            let release = if gripper_hits(model, scene, &chassis, &opened, 0.0, &moved).is_some() {
                grasp.approach_opening
            } else {
                wide
            };
            steps.push(Step::Gripper {
                phase: Phase::Release,
                close: false,
                force: 0.0,
                opening: Some(release),
            });
            joints.gripper = release;
        }
        if wants(Phase::Retreat) {
            // The jaws start beside the stone they set down: out along the tool axis as they
            // came in (a short segment, near straight in space too), then straight up to
            // `retreat_distance` in all, so that the LiDARs see the stone past the plates. The
            // rise is checked against the stone set down too; where it does not check clear,
            // the jaws stay where the first leg left them. A tool leaning far (a stone tipped
            // over) may have no room for its wrist to back out along its axis: then half or a
            // quarter as far along it, else straight up.
            let opening = joints.gripper;
            let d = params.approach_distance;
            let out = go_first(
                scene,
                Phase::Retreat,
                &chassis,
                &[
                    back(&place.world_from_gripper, d),
                    back(&place.world_from_gripper, d / 2.0),
                    back(&place.world_from_gripper, d / 4.0),
                    up(&chassis, &place.world_from_gripper, d),
                ],
                opening,
                &mut joints,
                false,
                &always,
                &moved,
                &mut steps,
            )?;
            let rise = params.retreat_distance - params.approach_distance;
            if rise > 0.01 {
                // As high as it checks clear; where no rise does, the jaws stay where they are.
                let raised = RAISE_SHARES.map(|share| up(&chassis, &out, rise * share));
                let _ = go_first(
                    scene,
                    Phase::Retreat,
                    &chassis,
                    &raised,
                    opening,
                    &mut joints,
                    false,
                    &always,
                    &[],
                    &mut steps,
                );
            }
        }
    }
    Ok(steps)
}

#[cfg(test)]
mod tests {
    // Test code: an unwrap that fails is a failed test.
    #![allow(clippy::unwrap_used)]

    use super::*;
    use crate::scene::{LocalizedStone, hull_of};
    use cairn_geometry::mesh::cuboid;
    use nalgebra::Point3;

    /// A 100 kg stone of `hull` (radius `radius`) held at `gripper_from_stone`.
    fn held<'a>(hull: &'a Hull, radius: f64, gripper_from_stone: Isometry3<f64>) -> Held<'a> {
        Held {
            hull,
            radius,
            gripper_from_stone,
            id: "held",
            mass: 100.0,
            inertia: nalgebra::Matrix3::identity(),
            contact_centre: Point3::origin(),
            pads: Pads {
                grip_force: 1.0,
                friction: 0.5,
                patch_radius: grip::MIN_PATCH_RADIUS,
            },
        }
    }

    /// A 40 cm cube held at the gripper, set down at the origin (its base on the ground).
    fn approaches_with(obstacles: &[LocalizedStone]) -> Vec<Vector3<f64>> {
        let mesh = cuboid(Vector3::new(0.2, 0.2, 0.2));
        let hull = hull_of(&mesh).unwrap();
        let held = held(&hull, mesh.radius(), Isometry3::identity());
        let ground: Vec<Point3<f64>> = (-20..=20)
            .flat_map(|i| (-20..=20).map(move |j| Point3::new(i as f64 * 0.1, j as f64 * 0.1, 0.0)))
            .collect();
        let mut scene = Scene::new(&ground, obstacles, None, 0.02);
        let params = GraspPlannerParams::default();
        let place = Isometry3::translation(0.0, 0.0, 0.21);
        let site = cairn_site_config::SiteConfig::embedded_default().unwrap();
        let model = MachineModel::new(site.machine.clone());
        place_approaches(
            &mut scene,
            &held,
            &place,
            (&model, &Isometry3::translation(-5.0, 0.0, 0.0)),
            &params,
            &[],
        )
    }

    #[test]
    fn an_open_place_is_approached_from_above() {
        assert_eq!(approaches_with(&[])[0], Vector3::z());
    }

    #[test]
    fn a_place_under_an_overhang_is_approached_from_the_open_side() {
        // A slab 25 cm over the held stone, reaching over its +x edge: straight down is blocked.
        let slab = LocalizedStone {
            id: "slab".into(),
            world_from_stone: Isometry3::translation(0.7, 0.0, 0.75),
            mesh: cuboid(Vector3::new(0.6, 0.6, 0.1)),
        };
        let best = approaches_with(&[slab])[0];
        assert!(best.z < 0.99, "{best:?}");
        assert!(best.x < 0.0, "away from the slab: {best:?}");
    }
    #[test]
    fn on_a_slope_a_leaning_tool_comes_down_to_its_place_along_directions_the_arm_reaches() {
        let site = cairn_site_config::SiteConfig::embedded_default().unwrap();
        let model = MachineModel::new(site.machine.clone());
        let params = GraspPlannerParams::default();
        // The chassis rolled 3° and pitched 2° on the slope; the place 5 m out, the tool axis
        // leaning 25° back towards the cabin in the arm's plane.
        let chassis = Isometry3::from_parts(
            Translation3::new(0.0, 0.0, 0.0),
            nalgebra::UnitQuaternion::from_euler_angles(3f64.to_radians(), 2f64.to_radians(), 0.4),
        );
        let target = chassis * Point3::new(5.0, 0.4, 0.3);
        let (heading, normal) = cairn_geometry::inverse::arm_plane_at(&model, &chassis, &target).unwrap();
        let down = -(chassis.rotation * Vector3::z());
        let lean = 25f64.to_radians();
        let tool = down * lean.cos() - heading * lean.sin();
        let place = Isometry3::from_parts(
            target.coords.into(),
            cairn_geometry::inverse::gripper_rotation(&tool, &normal),
        );
        let mesh = cuboid(Vector3::new(0.2, 0.2, 0.2));
        let hull = hull_of(&mesh).unwrap();
        let held = held(&hull, mesh.radius(), Isometry3::translation(0.5, 0.0, 0.0));
        let ground: Vec<Point3<f64>> = Vec::new();
        let mut scene = Scene::new(&ground, &[], None, 0.02);
        let directions = place_approaches(&mut scene, &held, &place, (&model, &chassis), &params, &[]);
        assert!(directions.len() >= 3, "{directions:?}");
        let start = Joints::default();
        for direction in &directions {
            let pre_place = Translation3::from(direction * params.lift_height) * place;
            let solved = cairn_geometry::inverse::solve(&model, &chassis, &pre_place, 0.3, &site.limits.joints, &start);
            assert!(solved.is_ok(), "{direction:?}: {solved:?}");
        }
    }

    #[test]
    fn a_walk_is_refused_where_the_arm_held_out_would_sweep_into_a_stone() {
        let site = cairn_site_config::SiteConfig::embedded_default().unwrap();
        let model = MachineModel::new(site.machine.clone());
        let params = GraspPlannerParams::default();
        let ground: Vec<Point3<f64>> = (-40..=120)
            .flat_map(|i| (-60..=60).map(move |j| Point3::new(i as f64 * 0.1, j as f64 * 0.1, 0.0)))
            .collect();
        // The arm out ahead, the jaws 1.5 m up, pointing down; the walk 4 m along the world's
        // x, turning 0.4 rad as it goes.
        let from = Isometry3::identity();
        let target = Point3::new(5.0, 0.3, 1.5);
        let (_, normal) = cairn_geometry::inverse::arm_plane_at(&model, &from, &target).unwrap();
        let pose = Isometry3::from_parts(
            target.coords.into(),
            cairn_geometry::inverse::gripper_rotation(&-Vector3::z(), &normal),
        );
        let joints =
            cairn_geometry::inverse::solve(&model, &from, &pose, 0.5, &site.limits.joints, &Joints::default()).unwrap();
        let station = Station::at([4.0, 0.0], 0.4);
        // Where the jaws pass halfway along (the chassis 2 m on, turned 0.2 rad), a block
        // reaching 2 m up.
        let halfway = Isometry3::from_parts(
            nalgebra::Translation3::new(2.0, 0.0, 0.0),
            nalgebra::UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.2),
        );
        let jaws = model.forward(&halfway, &joints).world_from_gripper.translation.vector;
        let block = |at: Vector3<f64>| LocalizedStone {
            id: "block".into(),
            world_from_stone: Isometry3::translation(at.x, at.y, 1.0),
            mesh: cuboid(Vector3::new(0.5, 0.5, 1.0)),
        };
        let walk = |stones: &[LocalizedStone]| {
            let mut scene = Scene::new(&ground, stones, None, 0.02);
            check_walk(&model, &params, &mut scene, &from, &station, &joints, None, &[], 0.0)
        };
        let err = walk(&[block(jaws)]).unwrap_err();
        assert!(
            matches!(&err, SegmentProblem::Collision { what, .. } if what.contains("block") && what.contains("walking")),
            "{err}"
        );
        // The same block 3 m to the side of the jaws' path is passed.
        walk(&[block(jaws + Vector3::new(0.0, -3.0, 0.0))]).unwrap();
        // A station beyond the longest walk is refused, not passed unchecked.
        let far = Station::at([MAX_WALK_S * machine_limits::CHASSIS_SPEED + 10.0, 0.0], 0.0);
        let mut scene = Scene::new(&ground, &[], None, 0.02);
        let err = check_walk(&model, &params, &mut scene, &from, &far, &joints, None, &[], 0.0).unwrap_err();
        assert!(matches!(err, SegmentProblem::WalkTooLong { .. }), "{err}");
    }
}
