//! LiDAR returns moved into the gripper frame and freed of the machine's own points.
//!
//! The LiDARs sit on the cabin and the gripper at the end of the arm, so the gripper from a
//! sensor is the arm's forward kinematics alone: joint states, interpolated at each scan's
//! stamp, give it exactly, whatever the chassis does meanwhile. A scan waits until a joint
//! state after its stamp has arrived, so a spinning wrist is never extrapolated. A return is
//! the machine's when its own ray meets a link of the machine model no farther than the range
//! noise's reach behind it.

use std::collections::VecDeque;

use cairn_geometry::joint_history::{JointHistory, JointStateError};
use cairn_geometry::{Joints, MachineModel};
use cairn_protocol::keys::LidarSide;
use cairn_protocol::messages::{JointState, PointCloud};
use cairn_site_config::JointLimit;
use nalgebra::{Isometry3, Point3, Vector3};

use crate::reconstruct::HalfSpace;

/// From the site file (`cairn_site_config::params`): one definition, validated when it loads.
pub use cairn_site_config::params::AccumulateParams;

/// What happened to the returns, for the service's metrics and the model's quality record.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct AccumulateCounters {
    pub scans: u64,
    pub scans_without_joints: u64,
    pub returns: u64,
    pub invalid: u64,
    pub out_of_reach: u64,
    pub machine: u64,
    pub kept: u64,
    /// Kept returns between the jaws (within the plates' outline): none means nothing is held.
    pub between_jaws: u64,
    /// Scans moved into the gripper frame.
    pub placed: u64,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AccumulateError {
    #[error("{side} scan: {detail}")]
    Cloud { side: &'static str, detail: String },
    #[error("joint_states: {0}")]
    Joints(#[from] JointStateError),
}

/// The accumulation of one scan session.
pub struct Accumulator {
    model: MachineModel,
    joints: JointHistory,
    params: AccumulateParams,
    pending: VecDeque<(u64, LidarSide, Vec<[f32; 3]>)>,
    points: Vec<Point3<f64>>,
    openings: Vec<f64>,
    pub counters: AccumulateCounters,
}

impl Accumulator {
    pub fn new(model: MachineModel, params: AccumulateParams) -> Self {
        Self {
            model,
            joints: JointHistory::new(5.0),
            params,
            pending: VecDeque::new(),
            points: Vec::new(),
            openings: Vec::new(),
            counters: AccumulateCounters::default(),
        }
    }

    pub fn joint_state(&mut self, stamp_ns: u64, state: &JointState) -> Result<(), AccumulateError> {
        self.joints.push(stamp_ns, state)?;
        self.process();
        Ok(())
    }

    /// Queues a scan (points in the sensor's frame) until the joints at its stamp are known.
    pub fn scan(&mut self, side: LidarSide, stamp_ns: u64, cloud: &PointCloud) -> Result<(), AccumulateError> {
        let points = cloud.points.to_vec("points").map_err(|e| AccumulateError::Cloud {
            side: side.as_str(),
            detail: e.to_string(),
        })?;
        self.counters.scans += 1;
        self.pending.push_back((stamp_ns, side, points));
        self.process();
        Ok(())
    }

    /// Moves every scan whose joints are known into the gripper frame.
    pub fn process(&mut self) {
        let Some(latest) = self.joints.latest_ns() else { return };
        let mut waiting = VecDeque::new();
        while let Some((stamp, side, points)) = self.pending.pop_front() {
            match self.joints.at(stamp) {
                Some(joints) => self.add(side, &joints, &points),
                None if stamp > latest && stamp - latest <= self.params.max_wait_ns => {
                    waiting.push_back((stamp, side, points))
                }
                None => self.counters.scans_without_joints += 1,
            }
        }
        self.pending = waiting;
    }

    fn add(&mut self, side: LidarSide, joints: &Joints, points: &[[f32; 3]]) {
        let model = &self.model;
        let poses = model.forward(&Isometry3::identity(), joints);
        let gripper_from_world = poses.world_from_gripper.inverse();
        let gripper_from_sensor = gripper_from_world
            * match side {
                LidarSide::Left => poses.world_from_lidar_left,
                LidarSide::Right => poses.world_from_lidar_right,
            };
        // Boxes in the gripper frame: (box_from_gripper, half extents).
        let boxes: Vec<(Isometry3<f64>, Vector3<f64>)> = model
            .link_boxes(&poses)
            .into_iter()
            .map(|(_, world_from_box, half)| ((gripper_from_world * world_from_box).inverse(), half))
            .collect();
        let sensor = Point3::from(gripper_from_sensor.translation.vector);
        let jaws = jaw_outline(model, joints.gripper);
        self.openings.push(joints.gripper);
        self.counters.placed += 1;
        let reach2 = self.params.reach * self.params.reach;
        for p in points {
            self.counters.returns += 1;
            if !p.iter().all(|c| c.is_finite()) {
                self.counters.invalid += 1;
                continue;
            }
            let q = gripper_from_sensor * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            if q.coords.norm_squared() > reach2 {
                self.counters.out_of_reach += 1;
                continue;
            }
            // Range noise moves a return along its own ray: a return is the machine's when its
            // ray meets a link and it lies no nearer than the noise's reach before the link's
            // face. Stone returns beside the jaws, on rays that miss them, are kept.
            let range = (q - sensor).norm();
            let direction = (q - sensor) / range.max(1e-9);
            let on_link = boxes.iter().any(|(box_from_gripper, half)| {
                ray_box_entry(
                    &(box_from_gripper * sensor),
                    &(box_from_gripper.rotation * direction),
                    half,
                )
                .is_some_and(|t| range >= t - self.params.link_margin)
            });
            if on_link {
                self.counters.machine += 1;
                continue;
            }
            self.counters.kept += 1;
            if jaws.covers(&q) && q.y.abs() < jaws.inner {
                self.counters.between_jaws += 1;
            }
            self.points.push(q);
        }
    }

    /// The stone's returns so far, in the gripper frame.
    pub fn points(&self) -> &[Point3<f64>] {
        &self.points
    }

    /// The gripper's median opening over the processed scans, m.
    pub fn opening(&self) -> Option<f64> {
        let mut o = self.openings.clone();
        o.sort_by(f64::total_cmp);
        o.get(o.len() / 2).copied()
    }

    /// The half-spaces the jaws hold the stone in, in the gripper frame.
    pub fn jaw_bounds(&self) -> Vec<HalfSpace> {
        self.opening().map(jaw_bounds).unwrap_or_default()
    }
}

/// Where a ray (origin and unit direction in the box's frame) enters the box of half extents
/// `half` centred on the origin, if it meets it ahead.
fn ray_box_entry(origin: &Point3<f64>, direction: &Vector3<f64>, half: &Vector3<f64>) -> Option<f64> {
    let (mut near, mut far) = (f64::NEG_INFINITY, f64::INFINITY);
    for k in 0..3 {
        if direction[k].abs() < 1e-12 {
            if origin[k].abs() > half[k] {
                return None;
            }
            continue;
        }
        let (a, b) = (
            (-half[k] - origin[k]) / direction[k],
            (half[k] - origin[k]) / direction[k],
        );
        near = near.max(a.min(b));
        far = far.min(a.max(b));
    }
    (near <= far && far >= 0.0).then_some(near.max(0.0))
}

/// The jaws' inner faces at ±opening/2 across y: the stone lies between them.
pub fn jaw_bounds(opening: f64) -> Vec<HalfSpace> {
    vec![
        HalfSpace {
            normal: Vector3::y(),
            offset: opening / 2.0,
        },
        HalfSpace {
            normal: -Vector3::y(),
            offset: opening / 2.0,
        },
    ]
}

/// Whether the gripper can hold anything at `opening`: not shut, not wide open.
pub fn holds_something(opening: f64, limits: &[JointLimit]) -> bool {
    let Some(limit) = limits.iter().find(|l| l.name == "gripper") else {
        return opening > 0.02;
    };
    opening > limit.min + 0.02 && opening < limit.max - 0.02
}

struct JawOutline {
    half_length: f64,
    half_height: f64,
    inner: f64,
}

impl JawOutline {
    /// Whether `q` (gripper frame) lies within the plates' outline, seen across the jaws.
    fn covers(&self, q: &Point3<f64>) -> bool {
        q.x.abs() <= self.half_length && q.z.abs() <= self.half_height
    }
}

fn jaw_outline(model: &MachineModel, opening: f64) -> JawOutline {
    let size = model.geometry.jaw_size;
    JawOutline {
        half_length: size[0] / 2.0,
        half_height: size[1] / 2.0,
        inner: opening / 2.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_ray_enters_a_box_at_its_face_or_misses_it() {
        let half = Vector3::new(0.5, 0.1, 0.2);
        let t = ray_box_entry(&Point3::new(-3.0, 0.0, 0.0), &Vector3::x(), &half).unwrap();
        assert!((t - 2.5).abs() < 1e-12);
        assert!(
            ray_box_entry(&Point3::new(-3.0, 0.15, 0.0), &Vector3::x(), &half).is_none(),
            "beside the box"
        );
        assert!(
            ray_box_entry(&Point3::new(3.0, 0.0, 0.0), &Vector3::x(), &half).is_none(),
            "behind the ray"
        );
        assert_eq!(
            ray_box_entry(&Point3::origin(), &Vector3::y(), &half),
            Some(0.0),
            "from inside"
        );
    }
}
