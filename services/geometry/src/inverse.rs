//! Inverse kinematics for a full gripper pose: every joint, within its limits, that puts the
//! gripper at `world_from_gripper`, or the reason no configuration does.
//!
//! The arm has cabin yaw, boom, stick, wrist tilt and wrist rotate: five joints for a six-
//! dimensional pose. The tool axis (gripper x) can only lie in the vertical plane through the
//! boom (the arm's plane), which the tool point's position already fixes (`MachineModel::reach`
//! turns the cabin towards it); within that plane the boom, stick and tilt give any position
//! and tool pitch the links reach, and the rotator turns the jaws about the tool axis.

use cairn_site_config::JointLimit;
use nalgebra::{Isometry3, Point3, Rotation3, UnitQuaternion, Vector3};

use crate::kinematics::{Joints, LimitError, MachineModel, check_limits};

/// How far, rad, a tool axis may lie out of the arm's plane and still count as in it (0.2°):
/// the joints then put it in the plane, 3.5 mm off at a metre from the jaws, below what a
/// stone's pose is known to. Stations are laid out along a leaning tool's heading on level
/// ground, but the chassis stands on the slope there, which turns its arm's plane by a
/// hundredth of a degree or two: held to the wire's rounding (1e-6 rad), those stations were
/// refused.
pub const IN_PLANE_TOLERANCE: f64 = 0.2 * std::f64::consts::PI / 180.0;

/// Why no configuration puts the gripper at a pose.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Unreachable {
    #[error("the pose is not a finite rigid transform")]
    NotFinite,
    #[error("the tool point is {radius:.2} m from the cabin axis, inside the boom pivot's {lateral:.2} m side offset")]
    InsideOffset { radius: f64, lateral: f64 },
    #[error(
        "the tool axis lies {off_plane_deg:.2}° out of the arm's vertical plane (the arm has no joint that tilts it sideways)"
    )]
    OutOfPlane { off_plane_deg: f64 },
    #[error("the wrist would be {distance:.2} m from the boom pivot, beyond the boom and stick's {reach:.2} m")]
    TooFar { distance: f64, reach: f64 },
    #[error("the wrist would be {distance:.2} m from the boom pivot, closer than the folded arm's {closest:.2} m")]
    TooClose { distance: f64, closest: f64 },
    #[error("{0}")]
    JointLimit(#[from] LimitError),
}

impl Unreachable {
    /// The joint whose limit refuses the pose, if a limit does.
    pub fn joint(&self) -> Option<&'static str> {
        match self {
            Unreachable::JointLimit(LimitError::OutOfRange { joint, .. })
            | Unreachable::JointLimit(LimitError::NotFinite { joint })
            | Unreachable::JointLimit(LimitError::NoLimits { joint }) => Some(joint),
            _ => None,
        }
    }
}

fn wrap(angle: f64) -> f64 {
    (angle + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
}

/// The arm's geometry seen from the chassis for a tool point: the cabin's yaw, the arm plane's
/// heading (horizontal unit along the boom) and its normal (horizontal, the cabin's y), in the
/// chassis frame. `None` inside the boom pivot's side offset.
fn arm_plane(
    model: &MachineModel,
    chassis_target: &Point3<f64>,
) -> Result<(f64, Vector3<f64>, Vector3<f64>), Unreachable> {
    let g = &model.geometry;
    let (tx, ty) = (target_x(g, chassis_target), target_y(g, chassis_target));
    let radius = tx.hypot(ty);
    let lateral = g.cabin_from_boom[1];
    // Written to refuse NaN too.
    #[allow(clippy::neg_cmp_op_on_partial_ord)]
    let inside = !(radius > lateral.abs());
    if inside {
        return Err(Unreachable::InsideOffset {
            radius,
            lateral: lateral.abs(),
        });
    }
    let yaw = ty.atan2(tx) - (lateral / radius).asin();
    let heading = Vector3::new(yaw.cos(), yaw.sin(), 0.0);
    let normal = Vector3::new(-yaw.sin(), yaw.cos(), 0.0);
    Ok((yaw, heading, normal))
}

fn target_x(g: &cairn_site_config::MachineGeometry, p: &Point3<f64>) -> f64 {
    p.x - g.chassis_from_cabin[0]
}

fn target_y(g: &cairn_site_config::MachineGeometry, p: &Point3<f64>) -> f64 {
    p.y - g.chassis_from_cabin[1]
}

/// The arm's plane for a tool point at `world_target` with the chassis at
/// `world_from_chassis`: (heading, normal), horizontal unit vectors in the world. A gripper pose
/// there is reachable only with its tool axis perpendicular to `normal`.
pub fn arm_plane_at(
    model: &MachineModel,
    world_from_chassis: &Isometry3<f64>,
    world_target: &Point3<f64>,
) -> Result<(Vector3<f64>, Vector3<f64>), Unreachable> {
    let chassis_target = world_from_chassis.inverse() * world_target;
    let (_, heading, normal) = arm_plane(model, &chassis_target)?;
    Ok((
        world_from_chassis.rotation * heading,
        world_from_chassis.rotation * normal,
    ))
}

/// The gripper's rotation for a tool axis and a jaw axis (both unit, perpendicular): x along the
/// tool, y across the jaws.
pub fn gripper_rotation(tool_axis: &Vector3<f64>, jaw_axis: &Vector3<f64>) -> UnitQuaternion<f64> {
    let x = tool_axis.normalize();
    let y = (jaw_axis - x * x.dot(jaw_axis)).normalize();
    let z = x.cross(&y);
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_basis_unchecked(&[x, y, z]))
}

/// Joints that put the gripper at `world_from_gripper` with the jaws `gripper` apart and the
/// chassis at `world_from_chassis`, every joint within `limits`. Of the rotator's turns that
/// give the same pose (±2π), the one nearest `reference`'s. The jaws are symmetric: a caller to
/// whom the pose turned half about the tool axis is the same grasp tries that too
/// (`solve_either_way`).
pub fn solve(
    model: &MachineModel,
    world_from_chassis: &Isometry3<f64>,
    world_from_gripper: &Isometry3<f64>,
    gripper: f64,
    limits: &[JointLimit],
    reference: &Joints,
) -> Result<Joints, Unreachable> {
    let finite = world_from_gripper.translation.vector.iter().all(|v| v.is_finite())
        && world_from_gripper.rotation.coords.iter().all(|v| v.is_finite())
        && world_from_chassis.translation.vector.iter().all(|v| v.is_finite())
        && world_from_chassis.rotation.coords.iter().all(|v| v.is_finite());
    if !finite {
        return Err(Unreachable::NotFinite);
    }
    let chassis_from_gripper = world_from_chassis.inverse() * world_from_gripper;
    let target = Point3::from(chassis_from_gripper.translation.vector);
    let (yaw, heading, normal) = arm_plane(model, &target)?;
    let tool_axis = chassis_from_gripper.rotation * Vector3::x();
    let off_plane = tool_axis.dot(&normal).clamp(-1.0, 1.0).asin();
    if off_plane.abs() > IN_PLANE_TOLERANCE {
        return Err(Unreachable::OutOfPlane {
            off_plane_deg: off_plane.to_degrees(),
        });
    }
    let tool_pitch = tool_axis.z.atan2(tool_axis.dot(&heading));
    // The rotator's angle: what is left of the rotation after yaw and pitch.
    let arm = Rotation3::from_axis_angle(&Vector3::z_axis(), yaw)
        * Rotation3::from_axis_angle(&Vector3::y_axis(), -tool_pitch);
    let rest = arm.inverse() * chassis_from_gripper.rotation.to_rotation_matrix();
    let jaw = rest * Vector3::y();
    let rotate = jaw.z.atan2(jaw.y);
    let joints = model
        .reach(
            world_from_chassis,
            &Point3::from(world_from_gripper.translation.vector),
            tool_pitch,
            rotate,
            gripper,
        )
        .ok_or_else(|| too_far_or_close(model, &target, tool_pitch))?;
    // The cabin and the rotator may each turn by 2π either way: of the turns within the
    // limits, the one that moves them least from the reference.
    let turns = [0.0, std::f64::consts::TAU, -std::f64::consts::TAU];
    let mut best: Option<(f64, Joints)> = None;
    let mut first_error = None;
    for yaw_turn in turns {
        for rotate_turn in turns {
            let candidate = Joints {
                cabin_yaw: wrap(joints.cabin_yaw) + yaw_turn,
                // A pitch is an angle too: the tilt that is left, within a turn.
                wrist_tilt: wrap(joints.wrist_tilt),
                wrist_rotate: wrap(joints.wrist_rotate) + rotate_turn,
                ..joints
            };
            match check_limits(&candidate, limits) {
                Ok(()) => {
                    let moved = (candidate.cabin_yaw - reference.cabin_yaw).abs()
                        + (candidate.wrist_rotate - reference.wrist_rotate).abs();
                    if best.is_none_or(|(b, _)| moved < b) {
                        best = Some((moved, candidate));
                    }
                }
                Err(e) => {
                    if yaw_turn == 0.0 && rotate_turn == 0.0 {
                        first_error = Some(e);
                    }
                }
            }
        }
    }
    match (best, first_error) {
        (Some((_, best)), _) => Ok(best),
        (None, Some(e)) => Err(Unreachable::JointLimit(e)),
        (None, None) => Err(Unreachable::NotFinite),
    }
}

/// `solve`, and if that fails, the pose turned half about the tool axis (the jaws swapped):
/// the better of the two for the joints (the one nearest the reference's rotator), or the
/// first's reason when neither works.
pub fn solve_either_way(
    model: &MachineModel,
    world_from_chassis: &Isometry3<f64>,
    world_from_gripper: &Isometry3<f64>,
    gripper: f64,
    limits: &[JointLimit],
    reference: &Joints,
) -> Result<(Joints, Isometry3<f64>), Unreachable> {
    let flipped = world_from_gripper * Isometry3::rotation(Vector3::x() * std::f64::consts::PI);
    let first = solve(
        model,
        world_from_chassis,
        world_from_gripper,
        gripper,
        limits,
        reference,
    );
    let second = solve(model, world_from_chassis, &flipped, gripper, limits, reference);
    match (first, second) {
        (Ok(a), Ok(b)) => {
            if (a.wrist_rotate - reference.wrist_rotate).abs() <= (b.wrist_rotate - reference.wrist_rotate).abs() {
                Ok((a, *world_from_gripper))
            } else {
                Ok((b, flipped))
            }
        }
        (Ok(a), Err(_)) => Ok((a, *world_from_gripper)),
        (Err(_), Ok(b)) => Ok((b, flipped)),
        (Err(e), Err(_)) => Err(e),
    }
}

/// Why `reach` found no elbow for a tool point (chassis frame) and pitch: too far or too close.
fn too_far_or_close(model: &MachineModel, target: &Point3<f64>, tool_pitch: f64) -> Unreachable {
    let g = &model.geometry;
    let (tx, ty) = (target_x(g, target), target_y(g, target));
    let lateral = g.cabin_from_boom[1];
    let along = (tx * tx + ty * ty - lateral * lateral).max(0.0).sqrt();
    let tool = g.wrist_length + g.gripper_length;
    let dx = along - tool * tool_pitch.cos() - g.cabin_from_boom[0];
    let dz = target.z - tool * tool_pitch.sin() - (g.chassis_from_cabin[2] + g.cabin_from_boom[2]);
    let distance = dx.hypot(dz);
    let (l1, l2) = (g.boom_length, g.stick_length);
    if distance > l1 + l2 {
        Unreachable::TooFar {
            distance,
            reach: l1 + l2,
        }
    } else {
        Unreachable::TooClose {
            distance,
            closest: (l1 - l2).abs(),
        }
    }
}

/// The tool axis for a grasp whose jaws close along `jaw_axis` with the tool point at
/// `world_target`: the direction in the arm's plane perpendicular to the jaw axis, pointing
/// down (or, level, away from the cabin). `None` where the jaw axis is the plane's normal:
/// then every direction in the plane is (the caller picks the pitch).
pub fn approach_in_plane(
    model: &MachineModel,
    world_from_chassis: &Isometry3<f64>,
    world_target: &Point3<f64>,
    jaw_axis: &Vector3<f64>,
) -> Result<Option<Vector3<f64>>, Unreachable> {
    let (heading, normal) = arm_plane_at(model, world_from_chassis, world_target)?;
    let axis = normal.cross(jaw_axis);
    let length = axis.norm();
    if length < 1e-9 {
        return Ok(None);
    }
    let mut axis = axis / length;
    let down = world_from_chassis.rotation * Vector3::z();
    let leans = axis.dot(&down);
    if leans > 1e-9 || (leans.abs() <= 1e-9 && axis.dot(&heading) < 0.0) {
        axis = -axis;
    }
    Ok(Some(axis))
}

#[cfg(test)]
mod tests {
    use super::*;
    use cairn_site_config::{MachineGeometry, SiteConfig};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn setup() -> (MachineModel, Vec<JointLimit>) {
        let site = SiteConfig::embedded_default().unwrap();
        (MachineModel::new(MachineGeometry::default()), site.limits.joints)
    }

    fn random_joints(rng: &mut impl Rng, limits: &[JointLimit]) -> Joints {
        let mut a = [0.0; 6];
        for (value, name) in a.iter_mut().zip(Joints::NAMES) {
            let l = limits.iter().find(|l| l.name == name).unwrap();
            *value = rng.random_range(l.min..=l.max);
        }
        Joints::from_array(a)
    }

    fn pose_error(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
        (
            (a.translation.vector - b.translation.vector).norm(),
            a.rotation.angle_to(&b.rotation),
        )
    }

    #[test]
    fn forward_of_the_solution_is_the_pose_over_the_whole_joint_space() {
        let (model, limits) = setup();
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        let mut solved = 0;
        for _ in 0..2000 {
            let chassis = Isometry3::from_parts(
                nalgebra::Translation3::new(rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0), 0.2),
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), rng.random_range(-3.0..3.0)),
            );
            let joints = random_joints(&mut rng, &limits);
            let pose = model.forward(&chassis, &joints).world_from_gripper;
            let solution = solve(&model, &chassis, &pose, joints.gripper, &limits, &Joints::default())
                .unwrap_or_else(|e| panic!("{joints:?}: {e}"));
            let again = model.forward(&chassis, &solution).world_from_gripper;
            let (position, angle) = pose_error(&pose, &again);
            assert!(
                position < 1e-9 && angle < 1e-9,
                "{joints:?} -> {solution:?}: {position} m, {angle} rad"
            );
            assert!(check_limits(&solution, &limits).is_ok());
            solved += 1;
        }
        assert_eq!(solved, 2000);
    }

    #[test]
    fn a_pose_a_tenth_of_a_degree_out_of_the_plane_is_reached_in_it() {
        let (model, limits) = setup();
        let joints = Joints {
            boom: 0.3,
            stick: -1.5,
            wrist_tilt: -0.3,
            ..Joints::default()
        };
        let pose = model.forward(&Isometry3::identity(), &joints).world_from_gripper;
        let tilted = pose * Isometry3::rotation(Vector3::z() * 0.1f64.to_radians());
        let solved = solve(
            &model,
            &Isometry3::identity(),
            &tilted,
            0.5,
            &limits,
            &Joints::default(),
        )
        .unwrap();
        let reached = model.forward(&Isometry3::identity(), &solved).world_from_gripper;
        assert!((reached.translation.vector - tilted.translation.vector).norm() < 1e-6);
        assert!(reached.rotation.angle_to(&tilted.rotation) <= IN_PLANE_TOLERANCE + 1e-9);
    }

    #[test]
    fn a_pose_tilted_out_of_the_plane_is_refused_as_such() {
        let (model, limits) = setup();
        let joints = Joints {
            boom: 0.3,
            stick: -1.5,
            wrist_tilt: -0.3,
            ..Joints::default()
        };
        let pose = model.forward(&Isometry3::identity(), &joints).world_from_gripper;
        let tilted = pose * Isometry3::rotation(Vector3::z() * 0.05);
        let err = solve(
            &model,
            &Isometry3::identity(),
            &tilted,
            0.5,
            &limits,
            &Joints::default(),
        )
        .unwrap_err();
        assert!(
            matches!(err, Unreachable::OutOfPlane { off_plane_deg } if (off_plane_deg.abs() - 2.86).abs() < 0.05),
            "{err}"
        );
    }

    #[test]
    fn an_unreachable_pose_names_why() {
        let (model, limits) = setup();
        let down = gripper_rotation(&-Vector3::z(), &Vector3::y());
        let far = Isometry3::from_parts(nalgebra::Translation3::new(12.0, 0.3, 0.5), down);
        let err = solve(&model, &Isometry3::identity(), &far, 0.5, &limits, &Joints::default()).unwrap_err();
        assert!(matches!(err, Unreachable::TooFar { .. }), "{err}");
        // Straight down just in front of the cabin: the boom would have to rise beyond its limit.
        let near = Isometry3::from_parts(nalgebra::Translation3::new(2.0, 0.3, 5.5), down);
        let err = solve(&model, &Isometry3::identity(), &near, 0.5, &limits, &Joints::default()).unwrap_err();
        assert!(
            err.joint().is_some() || matches!(err, Unreachable::TooClose { .. }),
            "{err}"
        );
        let inside = Isometry3::from_parts(nalgebra::Translation3::new(0.0, 0.1, 0.5), down);
        let err = solve(
            &model,
            &Isometry3::identity(),
            &inside,
            0.5,
            &limits,
            &Joints::default(),
        )
        .unwrap_err();
        assert!(matches!(err, Unreachable::InsideOffset { .. }), "{err}");
    }

    #[test]
    fn the_approach_in_plane_is_perpendicular_to_the_jaws_and_reachable() {
        let (model, limits) = setup();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let chassis = Isometry3::translation(1.0, 2.0, 0.1);
        let mut reached = 0;
        for _ in 0..200 {
            let target = Point3::new(
                rng.random_range(4.0..8.0),
                rng.random_range(-2.0..6.0),
                rng.random_range(0.2..1.5),
            );
            let jaw = Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-0.4..0.4),
            )
            .normalize();
            let Some(axis) = approach_in_plane(&model, &chassis, &target, &jaw).unwrap() else {
                continue;
            };
            assert!(axis.dot(&jaw).abs() < 1e-9 && axis.z <= 1e-9);
            let pose = Isometry3::from_parts(target.coords.into(), gripper_rotation(&axis, &jaw));
            if let Ok((joints, used)) = solve_either_way(&model, &chassis, &pose, 0.6, &limits, &Joints::default()) {
                let again = model.forward(&chassis, &joints).world_from_gripper;
                let (position, angle) = pose_error(&used, &again);
                assert!(position < 1e-9 && angle < 1e-9);
                // The jaws close along the asked axis, one way or the other.
                assert!(((again.rotation * Vector3::y()).dot(&jaw).abs() - 1.0).abs() < 1e-9);
                reached += 1;
            }
        }
        assert!(reached > 100, "{reached}");
    }
}
