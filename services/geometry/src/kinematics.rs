//! Forward kinematics of the HEAP-like machine model from the site file. The simulator moves
//! it, mapping filters its self-see points with it, scanning uses its gripper frame and the
//! grasp planner inverts it: all from this one model.

use cairn_site_config::{JointLimit, MachineGeometry, Mount};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};

/// The machine's joints, in chain order. Angles in rad, the gripper's opening in m.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Joints {
    pub cabin_yaw: f64,
    pub boom: f64,
    pub stick: f64,
    pub wrist_tilt: f64,
    pub wrist_rotate: f64,
    pub gripper: f64,
}

impl Joints {
    /// Names as on the wire and in the site file, in the order of `to_array`.
    pub const NAMES: [&'static str; 6] = cairn_site_config::JOINT_NAMES;

    pub fn to_array(&self) -> [f64; 6] {
        [
            self.cabin_yaw,
            self.boom,
            self.stick,
            self.wrist_tilt,
            self.wrist_rotate,
            self.gripper,
        ]
    }

    pub fn from_array(a: [f64; 6]) -> Self {
        Self {
            cabin_yaw: a[0],
            boom: a[1],
            stick: a[2],
            wrist_tilt: a[3],
            wrist_rotate: a[4],
            gripper: a[5],
        }
    }

    /// The index of a joint by name.
    pub fn index(name: &str) -> Option<usize> {
        Self::NAMES.iter().position(|n| *n == name)
    }

    /// The joints from (name, position) pairs, as a joint state carries them; joints not
    /// named stay 0, names not the machine's are passed over.
    pub fn from_named(names: &[String], positions: &[f64]) -> Self {
        let mut a = [0.0; 6];
        for (name, value) in names.iter().zip(positions) {
            if let Some(i) = Self::index(name) {
                a[i] = *value;
            }
        }
        Self::from_array(a)
    }
}

/// Every frame of the machine in the world, for one configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct MachinePoses {
    pub world_from_chassis: Isometry3<f64>,
    pub world_from_cabin: Isometry3<f64>,
    /// At the boom pivot, x along the boom.
    pub world_from_boom: Isometry3<f64>,
    /// At the boom's end, x along the stick.
    pub world_from_stick: Isometry3<f64>,
    /// At the stick's end (tilt axis), x along the wrist.
    pub world_from_wrist: Isometry3<f64>,
    /// At the rotator, x along the tool axis.
    pub world_from_rotator: Isometry3<f64>,
    /// The tool point between the jaws: x along the tool axis, the jaws close along y.
    pub world_from_gripper: Isometry3<f64>,
    /// Each jaw plate's centre; its inner face looks along ∓y of the gripper.
    pub world_from_jaw_left: Isometry3<f64>,
    pub world_from_jaw_right: Isometry3<f64>,
    pub world_from_lidar_left: Isometry3<f64>,
    pub world_from_lidar_right: Isometry3<f64>,
    pub world_from_imu: Isometry3<f64>,
    pub gnss_primary: Point3<f64>,
    pub gnss_secondary: Point3<f64>,
}

fn translation(v: [f64; 3]) -> Isometry3<f64> {
    Isometry3::from_parts(Translation3::new(v[0], v[1], v[2]), UnitQuaternion::identity())
}

/// Half the side of each leg's pad (and its box), m.
pub const LEG_PAD_HALF: f64 = 0.2;

/// Whether `p` lies in the box `half` (half extents) at `world_from_box`, grown by `margin`
/// on every side (as `MachineModel::link_boxes` gives the links).
pub fn in_box(p: &Point3<f64>, world_from_box: &Isometry3<f64>, half: &Vector3<f64>, margin: f64) -> bool {
    let local = world_from_box.inverse_transform_point(p);
    (0..3).all(|i| local[i].abs() <= half[i] + margin)
}

/// A mount as an isometry (roll about x, then pitch about y, then yaw about z).
pub fn mount_pose(mount: &Mount) -> Isometry3<f64> {
    let [r, p, y] = mount.rpy_deg.map(f64::to_radians);
    Isometry3::from_parts(
        Translation3::new(mount.position[0], mount.position[1], mount.position[2]),
        UnitQuaternion::from_euler_angles(r, p, y),
    )
}

/// Positive angles about y pitch x downwards; the arm's joints raise with positive angles, so
/// they turn about -y.
fn pitch_up(angle: f64) -> Isometry3<f64> {
    Isometry3::rotation(Vector3::y() * -angle)
}

/// The machine model: its geometry, as the site file gives it.
#[derive(Debug, Clone, PartialEq)]
pub struct MachineModel {
    pub geometry: MachineGeometry,
}

impl MachineModel {
    pub fn new(geometry: MachineGeometry) -> Self {
        Self { geometry }
    }

    /// Forward kinematics: every frame of the machine for `joints`, with the chassis at
    /// `world_from_chassis` (its origin on the ground between the legs).
    pub fn forward(&self, world_from_chassis: &Isometry3<f64>, joints: &Joints) -> MachinePoses {
        let g = &self.geometry;
        let world_from_cabin = world_from_chassis
            * translation(g.chassis_from_cabin)
            * Isometry3::rotation(Vector3::z() * joints.cabin_yaw);
        let world_from_boom = world_from_cabin * translation(g.cabin_from_boom) * pitch_up(joints.boom);
        let world_from_stick = world_from_boom * translation([g.boom_length, 0.0, 0.0]) * pitch_up(joints.stick);
        let world_from_wrist = world_from_stick * translation([g.stick_length, 0.0, 0.0]) * pitch_up(joints.wrist_tilt);
        let world_from_rotator = world_from_wrist
            * translation([g.wrist_length, 0.0, 0.0])
            * Isometry3::rotation(Vector3::x() * joints.wrist_rotate);
        let world_from_gripper = world_from_rotator * translation([g.gripper_length, 0.0, 0.0]);
        // Jaw plates are centred on the tool point along x, their inner faces at ±opening/2.
        let jaw_offset = |side: f64| translation([0.0, side * (joints.gripper / 2.0 + g.jaw_size[2] / 2.0), 0.0]);
        let world_from_jaw_left = world_from_gripper * jaw_offset(1.0);
        let world_from_jaw_right = world_from_gripper * jaw_offset(-1.0);
        MachinePoses {
            world_from_chassis: *world_from_chassis,
            world_from_cabin,
            world_from_boom,
            world_from_stick,
            world_from_wrist,
            world_from_rotator,
            world_from_gripper,
            world_from_jaw_left,
            world_from_jaw_right,
            world_from_lidar_left: world_from_cabin * mount_pose(&g.lidar_left),
            world_from_lidar_right: world_from_cabin * mount_pose(&g.lidar_right),
            world_from_imu: world_from_cabin * mount_pose(&g.imu),
            gnss_primary: world_from_cabin * Point3::from(g.gnss_primary),
            gnss_secondary: world_from_cabin * Point3::from(g.gnss_secondary),
        }
    }

    /// The chassis under a cabin pose: undo the cabin's yaw about its axis and its offset.
    pub fn world_from_chassis(&self, world_from_cabin: &Isometry3<f64>, cabin_yaw: f64) -> Isometry3<f64> {
        let c = self.geometry.chassis_from_cabin;
        world_from_cabin * Isometry3::rotation(Vector3::z() * -cabin_yaw) * Isometry3::translation(-c[0], -c[1], -c[2])
    }

    /// The links as boxes: (name, world_from_box_centre, half extents). Used for collision
    /// shapes, self-filtering and LiDAR returns off the machine.
    pub fn link_boxes(&self, poses: &MachinePoses) -> Vec<(&'static str, Isometry3<f64>, Vector3<f64>)> {
        let g = &self.geometry;
        let along = |pose: &Isometry3<f64>, length: f64, section: [f64; 2]| {
            (
                pose * translation([length / 2.0, 0.0, 0.0]),
                Vector3::new(length / 2.0, section[0] / 2.0, section[1] / 2.0),
            )
        };
        let mut boxes = Vec::new();
        let chassis_centre = translation([0.0, 0.0, g.chassis_clearance + g.chassis_size[2] / 2.0]);
        boxes.push((
            "chassis",
            poses.world_from_chassis * chassis_centre,
            Vector3::from(g.chassis_size) / 2.0,
        ));
        let cabin_centre = translation([0.0, 0.0, g.cabin_size[2] / 2.0]);
        boxes.push((
            "cabin",
            poses.world_from_cabin * cabin_centre,
            Vector3::from(g.cabin_size) / 2.0,
        ));
        let leg_height = g.chassis_clearance;
        for (name, sx, sy) in [
            ("leg_front_left", 1.0, 1.0),
            ("leg_front_right", 1.0, -1.0),
            ("leg_rear_left", -1.0, 1.0),
            ("leg_rear_right", -1.0, -1.0),
        ] {
            let leg = translation([sx * g.leg_spread[0] / 2.0, sy * g.leg_spread[1] / 2.0, leg_height / 2.0]);
            boxes.push((
                name,
                poses.world_from_chassis * leg,
                Vector3::new(LEG_PAD_HALF, LEG_PAD_HALF, leg_height / 2.0),
            ));
        }
        let (pose, half) = along(&poses.world_from_boom, g.boom_length, g.link_section);
        boxes.push(("boom", pose, half));
        let (pose, half) = along(&poses.world_from_stick, g.stick_length, g.link_section);
        boxes.push(("stick", pose, half));
        let (pose, half) = along(&poses.world_from_wrist, g.wrist_length, [0.3, 0.3]);
        boxes.push(("wrist", pose, half));
        // The rotator housing between the rotator and the jaws' roots.
        let housing = g.gripper_length - g.jaw_size[0] / 2.0;
        if housing > 0.0 {
            let (pose, half) = along(&poses.world_from_rotator, housing, [0.4, 0.4]);
            boxes.push(("rotator", pose, half));
        }
        let jaw_half = Vector3::new(g.jaw_size[0] / 2.0, g.jaw_size[2] / 2.0, g.jaw_size[1] / 2.0);
        boxes.push(("jaw_left", poses.world_from_jaw_left, jaw_half));
        boxes.push(("jaw_right", poses.world_from_jaw_right, jaw_half));
        boxes
    }
}

impl MachineModel {
    /// Analytic inverse kinematics for a vertical tool: joints that put the tool point at
    /// `world_target` with the tool axis pointing straight down, the chassis at
    /// `world_from_chassis` (assumed level), the stick folded below the boom. `None` if out of
    /// reach. Joint limits are not checked here; see `check_limits`.
    pub fn reach_down(
        &self,
        world_from_chassis: &Isometry3<f64>,
        world_target: &Point3<f64>,
        wrist_rotate: f64,
        gripper: f64,
    ) -> Option<Joints> {
        self.reach(
            world_from_chassis,
            world_target,
            -std::f64::consts::FRAC_PI_2,
            wrist_rotate,
            gripper,
        )
    }

    /// Analytic inverse kinematics: joints that put the tool point at `world_target` with the
    /// tool axis at `tool_pitch` (rad, above the horizontal; −π/2 is straight down, below that
    /// it points back towards the cabin) in the arm's vertical plane. As `reach_down` otherwise.
    pub fn reach(
        &self,
        world_from_chassis: &Isometry3<f64>,
        world_target: &Point3<f64>,
        tool_pitch: f64,
        wrist_rotate: f64,
        gripper: f64,
    ) -> Option<Joints> {
        let g = &self.geometry;
        let target = world_from_chassis.inverse() * world_target;
        let axis = Vector3::from(g.chassis_from_cabin);
        let (tx, ty) = (target.x - axis.x, target.y - axis.y);
        let r = (tx * tx + ty * ty).sqrt();
        let lateral = g.cabin_from_boom[1];
        if r <= lateral.abs() {
            return None;
        }
        // The arm's plane is offset sideways by the boom pivot's y.
        let yaw = ty.atan2(tx) - (lateral / r).asin();
        let along = (r * r - lateral * lateral).sqrt();
        // The tilt axis sits back along the tool axis from the tool point.
        let tool = g.wrist_length + g.gripper_length;
        let wrist_along = along - tool * tool_pitch.cos();
        let wrist_z = target.z - tool * tool_pitch.sin();
        let dx = wrist_along - g.cabin_from_boom[0];
        let dz = wrist_z - (axis.z + g.cabin_from_boom[2]);
        let (l1, l2) = (g.boom_length, g.stick_length);
        let c = (dx * dx + dz * dz - l1 * l1 - l2 * l2) / (2.0 * l1 * l2);
        if !(-1.0..=1.0).contains(&c) {
            return None;
        }
        let stick = -c.acos();
        let boom = dz.atan2(dx) - (l2 * stick.sin()).atan2(l1 + l2 * stick.cos());
        let wrist_tilt = tool_pitch - boom - stick;
        let wrap = |a: f64| (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
        Some(Joints {
            cabin_yaw: wrap(yaw),
            boom,
            stick,
            wrist_tilt,
            wrist_rotate,
            gripper,
        })
    }
}

/// Why a configuration is outside the limits.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LimitError {
    #[error("joint {joint} at {value:.3} is outside [{min}, {max}]")]
    OutOfRange {
        joint: &'static str,
        value: f64,
        min: f64,
        max: f64,
    },
    #[error("joint {joint} is not a finite number")]
    NotFinite { joint: &'static str },
    #[error("joint {joint} has no limits in the site file")]
    NoLimits { joint: &'static str },
}

/// Checks every joint of `joints` against the site's limits.
pub fn check_limits(joints: &Joints, limits: &[JointLimit]) -> Result<(), LimitError> {
    for (name, value) in Joints::NAMES.iter().zip(joints.to_array()) {
        if !value.is_finite() {
            return Err(LimitError::NotFinite { joint: name });
        }
        let limit = limits
            .iter()
            .find(|l| l.name == *name)
            .ok_or(LimitError::NoLimits { joint: name })?;
        if value < limit.min || value > limit.max {
            return Err(LimitError::OutOfRange {
                joint: name,
                value,
                min: limit.min,
                max: limit.max,
            });
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model() -> MachineModel {
        MachineModel::new(MachineGeometry::default())
    }

    #[test]
    fn the_chassis_under_a_cabin_pose_is_the_one_that_put_it_there() {
        let m = model();
        let world_from_chassis = Isometry3::from_parts(
            Translation3::new(3.0, -2.0, 0.4),
            UnitQuaternion::from_euler_angles(0.02, -0.01, 1.1),
        );
        let joints = Joints::from_array([0.7, 0.5, -1.2, -0.9, 0.0, 0.3]);
        let cabin = m.forward(&world_from_chassis, &joints).world_from_cabin;
        let back = m.world_from_chassis(&cabin, joints.cabin_yaw);
        assert!((back.translation.vector - world_from_chassis.translation.vector).norm() < 1e-12);
        assert!(back.rotation.angle_to(&world_from_chassis.rotation) < 1e-12);
    }

    #[test]
    fn a_stretched_arm_reaches_forward_by_its_lengths() {
        let m = model();
        let g = &m.geometry;
        let poses = m.forward(&Isometry3::identity(), &Joints::default());
        let reach = g.cabin_from_boom[0] + g.boom_length + g.stick_length + g.wrist_length + g.gripper_length;
        let tool = poses.world_from_gripper.translation.vector;
        assert!((tool.x - reach).abs() < 1e-9, "{tool}");
        assert!((tool.z - (g.chassis_from_cabin[2] + g.cabin_from_boom[2])).abs() < 1e-9);
    }

    #[test]
    fn cabin_yaw_turns_the_arm_about_the_vertical() {
        let m = model();
        let straight = m.forward(&Isometry3::identity(), &Joints::default());
        let turned = m.forward(
            &Isometry3::identity(),
            &Joints {
                cabin_yaw: std::f64::consts::FRAC_PI_2,
                ..Joints::default()
            },
        );
        let a = straight.world_from_gripper.translation.vector;
        let b = turned.world_from_gripper.translation.vector;
        // +90° yaw maps forward (x) to left (y).
        assert!((b.x + a.y).abs() < 1e-9 && (b.y - a.x).abs() < 1e-9 && (a.z - b.z).abs() < 1e-9);
    }

    #[test]
    fn positive_boom_raises_and_folding_points_the_gripper_down() {
        let m = model();
        let raised = m.forward(
            &Isometry3::identity(),
            &Joints {
                boom: 0.5,
                ..Joints::default()
            },
        );
        let flat = m.forward(&Isometry3::identity(), &Joints::default());
        assert!(raised.world_from_stick.translation.z > flat.world_from_stick.translation.z);
        let folded = m.forward(
            &Isometry3::identity(),
            &Joints {
                boom: 0.8,
                stick: -1.8,
                wrist_tilt: -0.5708,
                ..Joints::default()
            },
        );
        let tool_axis = folded.world_from_gripper.rotation * Vector3::x();
        assert!((tool_axis - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-3, "{tool_axis}");
    }

    #[test]
    fn the_jaws_open_symmetrically_about_the_tool_point() {
        let m = model();
        let poses = m.forward(
            &Isometry3::identity(),
            &Joints {
                gripper: 0.8,
                ..Joints::default()
            },
        );
        let gripper_from_left = poses.world_from_gripper.inverse() * poses.world_from_jaw_left;
        let gripper_from_right = poses.world_from_gripper.inverse() * poses.world_from_jaw_right;
        let inner_gap = gripper_from_left.translation.y - gripper_from_right.translation.y - m.geometry.jaw_size[2];
        assert!((inner_gap - 0.8).abs() < 1e-9, "{inner_gap}");
    }

    #[test]
    fn reach_down_puts_the_tool_on_target_pointing_down() {
        let m = model();
        let chassis = Isometry3::translation(1.0, -2.0, 0.3);
        for target in [
            Point3::new(7.0, -2.0, 0.8),
            Point3::new(-3.0, 3.0, 0.2),
            Point3::new(4.0, 4.0, 1.5),
        ] {
            let joints = m.reach_down(&chassis, &target, 0.4, 0.9).unwrap();
            let poses = m.forward(&chassis, &joints);
            let tool = Point3::from(poses.world_from_gripper.translation.vector);
            assert!((tool - target).norm() < 1e-9, "{tool} vs {target}");
            let axis = poses.world_from_gripper.rotation * Vector3::x();
            assert!((axis + Vector3::z()).norm() < 1e-9, "{axis}");
        }
        assert!(m.reach_down(&chassis, &Point3::new(40.0, 0.0, 0.0), 0.0, 0.5).is_none());
    }

    #[test]
    fn limits_are_checked_by_name() {
        let limits = cairn_site_config::SiteConfig::embedded_default().unwrap().limits.joints;
        assert!(
            check_limits(
                &Joints {
                    stick: -1.0,
                    ..Joints::default()
                },
                &limits
            )
            .is_ok()
        );
        let err = check_limits(
            &Joints {
                stick: 0.0,
                ..Joints::default()
            },
            &limits,
        )
        .unwrap_err();
        assert!(matches!(err, LimitError::OutOfRange { joint: "stick", .. }), "{err}");
        assert!(
            check_limits(
                &Joints {
                    boom: f64::NAN,
                    stick: -1.0,
                    ..Joints::default()
                },
                &limits
            )
            .is_err()
        );
    }
}
