//! LiDAR returns moved into the gripper frame and freed of the machine's own points.
//!
//! The LiDARs sit on the cabin and the gripper at the end of the arm, so the gripper from a
//! sensor is the arm's forward kinematics alone: joint states, interpolated at each scan's
//! stamp, give it exactly, whatever the chassis does meanwhile. A scan waits until a joint
//! state after its stamp has arrived, so a spinning wrist is never extrapolated.

use std::collections::VecDeque;

use cairn_geometry::{Joints, MachineModel};
use cairn_geometry::joint_history::{JointHistory, JointStateError};
use cairn_protocol::keys::LidarSide;
use cairn_protocol::messages::{JointState, PointCloud};
use cairn_site_config::JointLimit;
use nalgebra::{Isometry3, Point3, Vector3};

use crate::reconstruct::HalfSpace;

#[derive(Debug, Clone, PartialEq)]
pub struct AccumulateParams {
    /// Returns farther than this from the tool point are not the stone, m.
    pub reach: f64,
    /// The machine's link boxes grow by this before they cut returns (the range noise's 3σ), m.
    pub link_margin: f64,
    /// Within the jaw plates' outline, returns this close to their inner faces are the jaws', m.
    /// (A narrower cut lets the plates' own returns, spread by the range noise, into the fit.)
    pub jaw_margin: f64,
    /// Scans waiting longer than this for a joint state after them are dropped, ns.
    pub max_wait_ns: u64,
}

impl Default for AccumulateParams {
    fn default() -> Self {
        Self { reach: 1.0, link_margin: 0.09, jaw_margin: 0.05, max_wait_ns: 2_000_000_000 }
    }
}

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
        let points = cloud.points.to_vec("points").map_err(|e| AccumulateError::Cloud { side: side.as_str(), detail: e.to_string() })?;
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
                None if stamp > latest && stamp - latest <= self.params.max_wait_ns => waiting.push_back((stamp, side, points)),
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
        // Boxes in the gripper frame: (box_from_gripper, grown half extents).
        let boxes: Vec<(Isometry3<f64>, Vector3<f64>)> = model
            .link_boxes(&poses)
            .into_iter()
            .map(|(_, world_from_box, half)| ((gripper_from_world * world_from_box).inverse(), half.add_scalar(self.params.link_margin)))
            .collect();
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
            let on_link = boxes.iter().any(|(box_from_gripper, half)| {
                let local = box_from_gripper * q;
                local.x.abs() <= half.x && local.y.abs() <= half.y && local.z.abs() <= half.z
            });
            let on_jaw_face = jaws.covers(&q) && q.y.abs() >= jaws.inner - self.params.jaw_margin;
            if on_link || on_jaw_face {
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
        self.opening().map(|w| jaw_bounds(w)).unwrap_or_default()
    }
}

/// The jaws' inner faces at ±opening/2 across y: the stone lies between them.
pub fn jaw_bounds(opening: f64) -> Vec<HalfSpace> {
    vec![HalfSpace { normal: Vector3::y(), offset: opening / 2.0 }, HalfSpace { normal: -Vector3::y(), offset: opening / 2.0 }]
}

/// Whether the gripper can hold anything at `opening`: not shut, not wide open.
pub fn holds_something(opening: f64, limits: &[JointLimit]) -> bool {
    let Some(limit) = limits.iter().find(|l| l.name == "gripper") else { return opening > 0.02 };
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
    JawOutline { half_length: size[0] / 2.0, half_height: size[1] / 2.0, inner: opening / 2.0 }
}
