//! The grip rule: whether two jaw pads pressing a stone hold it. The twin applies it to the
//! stone it holds at every physics step; the grasp planner applies it to a planned grasp under
//! the planned motion's accelerations. One rule, so that a planned grasp is one the twin holds.
//!
//! A grasp holds when both contacts lie within each other's friction cone (closure) and the
//! pads' friction carries the load: the shear across the jaw axis (weight and inertia) and the
//! torque about it (the weight's lever from the contacts' centre and the stone's angular
//! inertia), combined elliptically.

use nalgebra::{Isometry3, Matrix3, Point3, Vector3};

/// The smallest contact patch a pad makes on rock, m (radius): under tens of kilonewtons the
/// pad's serrated wear plate beds into the rock over a hand's width even where the shapes
/// touch at a point.
pub const MIN_PATCH_RADIUS: f64 = 0.1;

/// Gravity in the world frame, m/s².
pub const GRAVITY: Vector3<f64> = Vector3::new(0.0, 0.0, -9.81);

/// What a held stone asks of the grip at one instant, and what the grip can give.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GripLoad {
    /// Force across the jaw axis that friction must carry, N (weight and inertia).
    pub shear: f64,
    /// The most shear both pads' friction carries, N: 2 μ F.
    pub shear_capacity: f64,
    /// Torque about the jaw axis that friction must carry, N·m (weight's lever and the stone's
    /// inertia about the axis).
    pub torque: f64,
    /// The most torque both pads carry, N·m: 2 μ F r.
    pub torque_capacity: f64,
}

impl GripLoad {
    /// The share of the friction the load uses (elliptic limit of shear and torque); above 1
    /// the stone slips.
    pub fn utilisation(&self) -> f64 {
        let share = |load: f64, capacity: f64| if capacity > 0.0 { load / capacity } else { f64::INFINITY };
        share(self.shear, self.shear_capacity).hypot(share(self.torque, self.torque_capacity))
    }
}

/// The pads' squeeze and friction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pads {
    /// The force each jaw presses with, N.
    pub grip_force: f64,
    /// Friction coefficient of a pad on rock.
    pub friction: f64,
    /// Mean radius of a pad's contact patch, m (at least `MIN_PATCH_RADIUS`).
    pub patch_radius: f64,
}

/// A stone in the jaws, in the world, at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeldStone {
    pub mass: f64,
    /// kg·m² about the centre of mass, in the stone frame.
    pub inertia: Matrix3<f64>,
    /// The stone frame's origin is its centre of mass.
    pub world_from_stone: Isometry3<f64>,
    /// Midway between the two jaws' contacts, in the world.
    pub contact_centre: Point3<f64>,
    /// The line between the contacts, unit, in the world.
    pub jaw_axis: Vector3<f64>,
}

/// The load on the pads holding `stone` while its centre of mass accelerates at
/// `acceleration` and it turns faster at `angular_acceleration` (both in the world).
pub fn grip_load(
    stone: &HeldStone,
    acceleration: &Vector3<f64>,
    angular_acceleration: &Vector3<f64>,
    pads: &Pads,
) -> GripLoad {
    // What the jaws must apply to the stone.
    let force = stone.mass * (acceleration - GRAVITY);
    let axis = stone.jaw_axis;
    let shear = (force - axis * force.dot(&axis)).norm();
    let lever = stone.world_from_stone * Point3::origin() - stone.contact_centre;
    let inertia_about_axis = {
        let local = stone.world_from_stone.rotation.inverse() * axis;
        local.dot(&(stone.inertia * local))
    };
    let torque = (lever.cross(&force).dot(&axis) + inertia_about_axis * angular_acceleration.dot(&axis)).abs();
    let friction = 2.0 * pads.friction * pads.grip_force;
    GripLoad {
        shear,
        shear_capacity: friction,
        torque,
        torque_capacity: friction * pads.patch_radius.max(MIN_PATCH_RADIUS),
    }
}

/// The half-angle of a pad's friction cone, rad: atan μ.
pub fn friction_cone(friction: f64) -> f64 {
    friction.atan()
}

/// How far, rad, the worse of two contacts' normals (each pointing into the stone) lies from
/// the line between the contacts (`line` from the left contact to the right, unit). Closure
/// holds while it is within `friction_cone`.
pub fn closure_angle(normal_left: &Vector3<f64>, normal_right: &Vector3<f64>, line: &Vector3<f64>) -> f64 {
    let angle_left = normal_left.dot(line).clamp(-1.0, 1.0).acos();
    let angle_right = normal_right.dot(&-line).clamp(-1.0, 1.0).acos();
    angle_left.max(angle_right)
}

/// Whether the pads' friction carries the stone's weight at rest: 2 μ F ≥ m g. The twin refuses
/// a grasp (`grasp_failed`, too heavy) that fails it, before any motion.
pub fn carries_weight(mass: f64, pads: &Pads) -> bool {
    2.0 * pads.friction * pads.grip_force >= mass * GRAVITY.norm()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stone(mass: f64, lever: f64) -> HeldStone {
        HeldStone {
            mass,
            inertia: Matrix3::identity() * mass * 0.05,
            world_from_stone: Isometry3::translation(lever, 0.0, 0.0),
            contact_centre: Point3::origin(),
            jaw_axis: Vector3::y(),
        }
    }

    fn pads(force: f64) -> Pads {
        Pads {
            grip_force: force,
            friction: 0.7,
            patch_radius: MIN_PATCH_RADIUS,
        }
    }

    #[test]
    fn a_stone_held_at_its_centre_of_mass_only_shears() {
        let load = grip_load(
            &stone(1000.0, 0.0),
            &Vector3::zeros(),
            &Vector3::zeros(),
            &pads(10_000.0),
        );
        assert!((load.shear - 9810.0).abs() < 1e-6);
        assert!(load.torque.abs() < 1e-9);
        assert!((load.shear_capacity - 14_000.0).abs() < 1e-9);
        assert!(load.utilisation() < 1.0);
    }

    #[test]
    fn an_off_centre_hold_and_acceleration_add_load() {
        let centred = grip_load(
            &stone(1000.0, 0.0),
            &Vector3::zeros(),
            &Vector3::zeros(),
            &pads(10_000.0),
        );
        let levered = grip_load(
            &stone(1000.0, 0.3),
            &Vector3::zeros(),
            &Vector3::zeros(),
            &pads(10_000.0),
        );
        assert!((levered.torque - 1000.0 * 9.81 * 0.3).abs() < 1e-6, "{levered:?}");
        assert!(levered.utilisation() > centred.utilisation());
        let lifted = grip_load(
            &stone(1000.0, 0.0),
            &Vector3::new(0.0, 0.0, 3.0),
            &Vector3::zeros(),
            &pads(10_000.0),
        );
        assert!(lifted.shear > centred.shear);
        // Along the jaw axis, inertia presses one pad harder and shears nothing.
        let sideways = grip_load(
            &stone(1000.0, 0.0),
            &Vector3::new(0.0, 5.0, 0.0),
            &Vector3::zeros(),
            &pads(10_000.0),
        );
        assert!((sideways.shear - centred.shear).abs() < 1e-6);
    }

    #[test]
    fn closure_fails_outside_the_friction_cone() {
        let line = Vector3::y();
        assert!(closure_angle(&Vector3::y(), &-Vector3::y(), &line) < 1e-9);
        let tilted = Vector3::new(0.8f64.sin(), 0.8f64.cos(), 0.0);
        let angle = closure_angle(&tilted, &-Vector3::y(), &line);
        assert!((angle - 0.8).abs() < 1e-9);
        assert!(angle > friction_cone(0.7));
        assert!(carries_weight(1000.0, &pads(7100.0)) && !carries_weight(1000.0, &pads(7000.0)));
    }
}
