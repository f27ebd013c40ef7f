//! Joint-space trajectories: each segment a quintic (rest to rest, smooth in acceleration)
//! time-scaled so that every joint arrives together within `speed_fraction` of its `max_speed`
//! and `max_accel` (the margin for the actuators' lag), sampled into knots the twin follows,
//! checked with the twin's own limit checks (`machine_limits::check_trajectory`), for
//! collisions along its whole length at a fine step (with a held stone as part of the arm) and
//! for the grip under its accelerations.

use cairn_geometry::MachineModel;
use cairn_geometry::grip::{self, HeldStone, Pads};
use cairn_geometry::kinematics::Joints;
use cairn_geometry::machine_limits::{self, ARM, TrajectoryProblem};
use cairn_site_config::LimitsConfig;
use cairn_site_config::grasp_planner::GraspPlannerParams;
use nalgebra::{Isometry3, Vector3};
use parry3d::shape::ConvexPolyhedron;

use crate::grasp::gripper_hits;
use crate::scene::Scene;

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
        let s = if self.duration > 0.0 { quintic(t / self.duration) } else { 1.0 };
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
    pub hull: &'a ConvexPolyhedron,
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
    #[error("the twin would refuse it ({}): {0}", .0.code())]
    Limits(TrajectoryProblem),
    #[error("at {t:.2} s the {what}")]
    Collision { t: f64, what: String },
    #[error("at {t:.2} s the held stone would slip: the load uses {utilisation:.2} of the pads' friction")]
    Slips { t: f64, utilisation: f64 },
}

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
                let spin = |to: &Isometry3<f64>, from: &Isometry3<f64>| (to.rotation * from.rotation.inverse()).scaled_axis() / dt;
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

fn scene_ground(scene: &Scene, x: f64, y: f64, fallback: f64) -> f64 {
    scene.ground_height(x, y, fallback)
}
