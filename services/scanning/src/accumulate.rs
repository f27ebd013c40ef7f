//! LiDAR returns moved into the gripper frame and freed of the machine's own points.
//!
//! The LiDARs sit on the cabin and the gripper at the end of the arm, so the gripper from a
//! sensor is the arm's forward kinematics alone: joint states, interpolated at each scan's
//! stamp, give it exactly, whatever the chassis does meanwhile. A scan waits until a joint
//! state after its stamp has arrived, so a spinning wrist is never extrapolated. A return is
//! the machine's when its own ray meets a link of the machine model no farther than the range
//! noise's reach behind it.
//!
//! Everything here comes from the network, so every input is checked and everything it can
//! grow is bounded: points per scan, scans waiting, scans and returns per recording, and the
//! joint history (stamps strictly increasing, at most one state per `min_joint_interval_ns`).
//! A joint state that jumps in time is refused, but two that agree with each other restart the
//! history, so that a stream that really moved on (or a single bad stamp) never freezes it.

use std::collections::VecDeque;

use cairn_geometry::joint_history::{JointHistory, JointStateError, check_joint_state};
use cairn_geometry::{Joints, MachineModel};
use cairn_protocol::BlobError;
use cairn_protocol::keys::LidarSide;
use cairn_protocol::messages::{JointState, PointCloud};
use cairn_site_config::JointLimit;
use nalgebra::{Isometry3, Point3, Vector3};

use crate::reconstruct::HalfSpace;

/// From the site file (`cairn_site_config::params`): one definition, validated when it loads.
pub use cairn_site_config::params::AccumulateParams;

/// What happened to the scans, joint states and returns, for the service's metrics and the
/// model's quality record.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct AccumulateCounters {
    /// Scans accepted (queued until their joints are known).
    pub scans: u64,
    /// Scans refused on arrival (malformed, too large, stamped out of reach, over the limit).
    pub scans_refused: u64,
    /// Queued scans whose joints never became known.
    pub scans_without_joints: u64,
    /// Queued scans dropped, oldest first, because too many were waiting.
    pub scans_dropped: u64,
    /// Joint states accepted, and refused.
    pub joint_states: u64,
    pub joint_states_refused: u64,
    /// Times the joint history restarted after a jump in time that the stream confirmed.
    pub joint_restarts: u64,
    pub returns: u64,
    pub invalid: u64,
    pub out_of_reach: u64,
    pub machine: u64,
    pub kept: u64,
    /// Stone returns dropped because the recording held its most.
    pub over_limit: u64,
    /// Kept returns between the jaws (within the plates' outline): none means nothing is held.
    pub between_jaws: u64,
    /// Scans moved into the gripper frame.
    pub placed: u64,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AccumulateError {
    #[error("{side} scan")]
    Cloud {
        side: &'static str,
        #[source]
        source: BlobError,
    },
    #[error("{side} scan: {points} points, at most {limit}")]
    TooManyPoints {
        side: &'static str,
        points: usize,
        limit: usize,
    },
    #[error("{side} scan: none of its {points} points is a finite number")]
    NotFinite { side: &'static str, points: usize },
    #[error("{side} scan: the recording has taken {limit} scans, its most")]
    TooManyScans { side: &'static str, limit: u64 },
    #[error("{side} scan stamped {stamp_ns} ns: {ahead_ns} ns after the latest joint state (at most {limit_ns})")]
    ScanAhead {
        side: &'static str,
        stamp_ns: u64,
        ahead_ns: u64,
        limit_ns: u64,
    },
    #[error("{side} scan stamped {stamp_ns} ns: older than the joint history")]
    ScanTooOld { side: &'static str, stamp_ns: u64 },
    #[error("joint state")]
    Joints(#[from] JointStateError),
    #[error("joint state: lacks {missing:?}")]
    Incomplete { missing: Vec<&'static str> },
    #[error("joint state: names {joint} twice")]
    Duplicate { joint: String },
    #[error("joint state: {joint} at {value}, beyond its limits [{min}, {max}] by more than {margin}")]
    OutOfRange {
        joint: &'static str,
        value: f64,
        min: f64,
        max: f64,
        margin: f64,
    },
    #[error("joint state stamped {stamp_ns} ns, not after the previous one ({previous_ns} ns)")]
    OutOfOrder { stamp_ns: u64, previous_ns: u64 },
    #[error(
        "joint state stamped {stamp_ns} ns: a jump from the previous one ({previous_ns} ns; at most {limit_ns} ns)"
    )]
    Jump {
        stamp_ns: u64,
        previous_ns: u64,
        limit_ns: u64,
    },
    #[error("joint state stamped {stamp_ns} ns, within {limit_ns} ns of the previous one ({previous_ns} ns)")]
    TooSoon {
        stamp_ns: u64,
        previous_ns: u64,
        limit_ns: u64,
    },
}

/// The six joints of a joint state, checked: well formed, every joint named once, each within
/// its site limits widened by `margin` (a joint without limits is not checked).
pub fn joints_from_state(state: &JointState, limits: &[JointLimit], margin: f64) -> Result<Joints, AccumulateError> {
    check_joint_state(state)?;
    let mut joints = [f64::NAN; 6];
    for (k, name) in state.names.iter().enumerate() {
        if state.names[..k].contains(name) {
            return Err(AccumulateError::Duplicate { joint: name.clone() });
        }
        if let Some(i) = Joints::index(name) {
            joints[i] = state.positions[k];
        }
    }
    let missing: Vec<&'static str> = Joints::NAMES
        .iter()
        .zip(&joints)
        .filter(|(_, v)| v.is_nan())
        .map(|(n, _)| *n)
        .collect();
    if !missing.is_empty() {
        return Err(AccumulateError::Incomplete { missing });
    }
    for (name, value) in Joints::NAMES.iter().zip(joints) {
        if let Some(limit) = limits.iter().find(|l| l.name == *name)
            && !(value >= limit.min - margin && value <= limit.max + margin)
        {
            return Err(AccumulateError::OutOfRange {
                joint: name,
                value,
                min: limit.min,
                max: limit.max,
                margin,
            });
        }
    }
    Ok(Joints::from_array(joints))
}

/// `joints` as a joint state (positions only), as a driver would send them.
pub fn to_joint_state(joints: &Joints) -> JointState {
    JointState {
        names: Joints::NAMES.iter().map(|n| n.to_string()).collect(),
        positions: joints.to_array().to_vec(),
        velocities: Vec::new(),
        efforts: Vec::new(),
    }
}

struct PendingScan {
    stamp_ns: u64,
    side: LidarSide,
    points: Vec<[f32; 3]>,
}

/// The accumulation of one scan session.
pub struct Accumulator {
    model: MachineModel,
    limits: Vec<JointLimit>,
    joints: JointHistory,
    params: AccumulateParams,
    pending: VecDeque<PendingScan>,
    /// A joint state refused as a jump: if the next one follows it, the stream has moved on.
    jumped_to: Option<(u64, JointState)>,
    points: Vec<Point3<f64>>,
    /// Each kept return's ray (unit, from its sensor), in the gripper frame.
    rays: Vec<Vector3<f64>>,
    openings: Vec<f64>,
    pub counters: AccumulateCounters,
}

impl Accumulator {
    pub fn new(model: MachineModel, limits: &[JointLimit], params: AccumulateParams) -> Self {
        Self {
            model,
            limits: limits.to_vec(),
            joints: Self::history(&params),
            params,
            pending: VecDeque::new(),
            jumped_to: None,
            points: Vec::new(),
            rays: Vec::new(),
            openings: Vec::new(),
            counters: AccumulateCounters::default(),
        }
    }

    /// The joint history keeps what a scan waiting its longest, or arriving late by as much,
    /// may still need.
    fn history(params: &AccumulateParams) -> JointHistory {
        JointHistory::new(2.5 * params.max_wait_ns as f64 * 1e-9)
    }

    /// Adds a joint state (every joint named), or refuses it and counts it.
    pub fn joint_state(&mut self, stamp_ns: u64, state: &JointState) -> Result<(), AccumulateError> {
        match self.accept_joint_state(stamp_ns, state) {
            Ok(()) => {
                self.counters.joint_states += 1;
                self.process();
                Ok(())
            }
            Err(e) => {
                self.counters.joint_states_refused += 1;
                Err(e)
            }
        }
    }

    fn accept_joint_state(&mut self, stamp_ns: u64, state: &JointState) -> Result<(), AccumulateError> {
        joints_from_state(state, &self.limits, self.params.joint_range_margin)?;
        let Some(previous_ns) = self.joints.latest_ns() else {
            self.joints.push(stamp_ns, state)?;
            return Ok(());
        };
        let step = self.step(previous_ns, stamp_ns);
        if step.is_ok() {
            self.jumped_to = None;
            self.joints.push(stamp_ns, state)?;
            return Ok(());
        }
        // Two states that agree with each other and not with the history: the stream jumped
        // (a restarted clock, a long pause) and the history starts again from them.
        if let Some((jump_ns, jumped)) = self.jumped_to.take()
            && self.step(jump_ns, stamp_ns).is_ok()
        {
            let mut history = Self::history(&self.params);
            history.push(jump_ns, &jumped)?;
            history.push(stamp_ns, state)?;
            self.joints = history;
            self.counters.joint_restarts += 1;
            return Ok(());
        }
        if matches!(step, Err(AccumulateError::Jump { .. })) {
            self.jumped_to = Some((stamp_ns, state.clone()));
        }
        step
    }

    /// Whether `stamp_ns` may follow `previous_ns` in the joint stream.
    fn step(&self, previous_ns: u64, stamp_ns: u64) -> Result<(), AccumulateError> {
        let (gap, soon) = (self.params.max_joint_gap_ns, self.params.min_joint_interval_ns);
        let jump = AccumulateError::Jump {
            stamp_ns,
            previous_ns,
            limit_ns: gap,
        };
        if stamp_ns <= previous_ns {
            return Err(if previous_ns - stamp_ns > gap {
                jump
            } else {
                AccumulateError::OutOfOrder { stamp_ns, previous_ns }
            });
        }
        match stamp_ns - previous_ns {
            ahead if ahead > gap => Err(jump),
            ahead if ahead < soon => Err(AccumulateError::TooSoon {
                stamp_ns,
                previous_ns,
                limit_ns: soon,
            }),
            _ => Ok(()),
        }
    }

    /// Queues a scan (points in the sensor's frame) until the joints at its stamp are known, or
    /// refuses it and counts it.
    pub fn scan(&mut self, side: LidarSide, stamp_ns: u64, cloud: &PointCloud) -> Result<(), AccumulateError> {
        match self.check_scan(side, stamp_ns, cloud) {
            Ok(points) => {
                self.counters.scans += 1;
                self.pending.push_back(PendingScan { stamp_ns, side, points });
                while self.pending.len() > self.params.max_pending_scans {
                    self.pending.pop_front();
                    self.counters.scans_dropped += 1;
                }
                self.process();
                Ok(())
            }
            Err(e) => {
                self.counters.scans_refused += 1;
                Err(e)
            }
        }
    }

    fn check_scan(&self, side: LidarSide, stamp_ns: u64, cloud: &PointCloud) -> Result<Vec<[f32; 3]>, AccumulateError> {
        let side_name = side.as_str();
        let cloud_error = |source| AccumulateError::Cloud {
            side: side_name,
            source,
        };
        let n = cloud.checked_len().map_err(cloud_error)?;
        if n > self.params.max_points_per_scan {
            return Err(AccumulateError::TooManyPoints {
                side: side_name,
                points: n,
                limit: self.params.max_points_per_scan,
            });
        }
        if self.counters.placed + self.pending.len() as u64 >= self.params.max_scans {
            return Err(AccumulateError::TooManyScans {
                side: side_name,
                limit: self.params.max_scans,
            });
        }
        if let Some(latest) = self.joints.latest_ns() {
            if stamp_ns > latest && stamp_ns - latest > self.params.max_wait_ns {
                return Err(AccumulateError::ScanAhead {
                    side: side_name,
                    stamp_ns,
                    ahead_ns: stamp_ns - latest,
                    limit_ns: self.params.max_wait_ns,
                });
            }
            if stamp_ns <= latest && self.joints.at(stamp_ns).is_none() {
                return Err(AccumulateError::ScanTooOld {
                    side: side_name,
                    stamp_ns,
                });
            }
        }
        let points = cloud.points.to_vec("points").map_err(cloud_error)?;
        // A LiDAR may mark a missing return as NaN: such points are dropped one by one and
        // counted, but a scan with nothing else is not a scan.
        if n > 0 && !points.iter().any(|p| p.iter().all(|c| c.is_finite())) {
            return Err(AccumulateError::NotFinite {
                side: side_name,
                points: n,
            });
        }
        Ok(points)
    }

    /// Moves every scan whose joints are known into the gripper frame.
    pub fn process(&mut self) {
        let Some(latest) = self.joints.latest_ns() else { return };
        let mut waiting = VecDeque::new();
        while let Some(scan) = self.pending.pop_front() {
            match self.joints.at(scan.stamp_ns) {
                Some(joints) => self.add(scan.side, &joints, &scan.points),
                None if scan.stamp_ns > latest && scan.stamp_ns - latest <= self.params.max_wait_ns => {
                    waiting.push_back(scan)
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
            if self.points.len() >= self.params.max_returns {
                self.counters.over_limit += 1;
                continue;
            }
            self.counters.kept += 1;
            if jaws.covers(&q) && q.y.abs() < jaws.inner {
                self.counters.between_jaws += 1;
            }
            self.points.push(q);
            self.rays.push(direction);
        }
    }

    /// The stone's returns so far, in the gripper frame.
    pub fn points(&self) -> &[Point3<f64>] {
        &self.points
    }

    /// The ray of each of `points()` (unit, from the sensor that saw it), in the gripper frame.
    pub fn rays(&self) -> &[Vector3<f64>] {
        &self.rays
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
    use cairn_site_config::SiteConfig;

    const MS: u64 = 1_000_000;
    const START: [f64; 6] = [0.7, 0.8, -1.8, -0.57, 0.0, 0.6];

    fn site() -> SiteConfig {
        SiteConfig::embedded_default().unwrap()
    }

    fn accumulator(params: AccumulateParams) -> Accumulator {
        let site = site();
        Accumulator::new(MachineModel::new(site.machine.clone()), &site.limits.joints, params)
    }

    fn start() -> JointState {
        to_joint_state(&Joints::from_array(START))
    }

    /// `n` returns on a ball of 0.3 m around the tool point, as the left LiDAR sees them.
    fn ball_scan(n: usize) -> PointCloud {
        let site = site();
        let model = MachineModel::new(site.machine.clone());
        let poses = model.forward(&Isometry3::identity(), &Joints::from_array(START));
        let sensor_from_gripper = poses.world_from_lidar_left.inverse() * poses.world_from_gripper;
        let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
        let points: Vec<[f32; 3]> = (0..n)
            .map(|i| {
                let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
                let r = (1.0 - z * z).sqrt();
                let a = golden * i as f64;
                let q = sensor_from_gripper * Point3::new(0.3 * r * a.cos(), 0.3 * r * a.sin(), 0.3 * z);
                [q.x as f32, q.y as f32, q.z as f32]
            })
            .collect();
        PointCloud::from_points(&points)
    }

    #[test]
    fn joint_states_are_checked_and_a_confirmed_jump_restarts_the_history() {
        let mut a = accumulator(AccumulateParams::default());
        let mut lacking = start();
        lacking.names.pop();
        lacking.positions.pop();
        assert!(matches!(
            a.joint_state(0, &lacking),
            Err(AccumulateError::Incomplete { missing }) if missing == ["gripper"]
        ));
        let mut twice = start();
        twice.names[1] = "cabin_yaw".into();
        assert!(matches!(
            a.joint_state(0, &twice),
            Err(AccumulateError::Duplicate { .. })
        ));
        let mut wild = start();
        wild.positions[1] = 40.0;
        assert!(matches!(
            a.joint_state(0, &wild),
            Err(AccumulateError::OutOfRange { joint: "boom", .. })
        ));
        a.joint_state(1000 * MS, &start()).unwrap();
        assert!(matches!(
            a.joint_state(990 * MS, &start()),
            Err(AccumulateError::OutOfOrder { .. })
        ));
        assert!(matches!(
            a.joint_state(1000 * MS + 10, &start()),
            Err(AccumulateError::TooSoon { .. })
        ));
        // One state far ahead is refused and the stream goes on.
        assert!(matches!(
            a.joint_state(3_600_000 * MS, &start()),
            Err(AccumulateError::Jump { .. })
        ));
        a.joint_state(1010 * MS, &start()).unwrap();
        assert_eq!(a.counters.joint_restarts, 0);
        // Two that agree with each other restart it, backwards in time too.
        assert!(matches!(
            a.joint_state(5 * MS, &start()),
            Err(AccumulateError::Jump { .. })
        ));
        a.joint_state(15 * MS, &start()).unwrap();
        assert_eq!(a.counters.joint_restarts, 1);
        assert_eq!(a.joints.latest_ns(), Some(15 * MS));
        assert_eq!((a.counters.joint_states, a.counters.joint_states_refused), (3, 7));
    }

    #[test]
    fn scans_are_checked_and_everything_they_fill_is_bounded() {
        let params = AccumulateParams {
            max_pending_scans: 3,
            max_points_per_scan: 2000,
            max_returns: 500,
            max_scans: 8,
            ..AccumulateParams::default()
        };
        let mut a = accumulator(params);
        let side = LidarSide::Left;
        assert!(matches!(
            a.scan(side, 0, &ball_scan(2001)),
            Err(AccumulateError::TooManyPoints { points: 2001, .. })
        ));
        let mut ragged = ball_scan(4);
        ragged.points.0.pop();
        assert!(matches!(a.scan(side, 0, &ragged), Err(AccumulateError::Cloud { .. })));
        let nan = PointCloud::from_points(&[[f32::NAN; 3]; 4]);
        assert!(matches!(a.scan(side, 0, &nan), Err(AccumulateError::NotFinite { .. })));
        // Before any joint state, scans wait; the oldest beyond the queue's bound are dropped.
        for i in 0..5 {
            a.scan(side, (1000 + i) * MS, &ball_scan(400)).unwrap();
        }
        assert_eq!(a.counters.scans_dropped, 2);
        a.joint_state(990 * MS, &start()).unwrap();
        a.joint_state(1010 * MS, &start()).unwrap();
        assert_eq!(a.counters.placed, 3);
        // 1200 stone returns in, at most 500 kept: the rest counted.
        let c = &a.counters;
        assert_eq!(c.kept, 500, "{c:?}");
        assert!(c.over_limit > 0, "{c:?}");
        assert_eq!(
            c.returns,
            c.invalid + c.out_of_reach + c.machine + c.over_limit + c.kept,
            "{c:?}"
        );
        assert_eq!(a.points().len(), 500);
        // Scans stamped beyond the joints' reach either way are refused.
        assert!(matches!(
            a.scan(side, 900 * MS, &ball_scan(10)),
            Err(AccumulateError::ScanTooOld { .. })
        ));
        assert!(matches!(
            a.scan(side, 1010 * MS + 3_000 * MS, &ball_scan(10)),
            Err(AccumulateError::ScanAhead { .. })
        ));
        // The recording takes at most `max_scans`.
        for i in 0..5 {
            a.scan(side, (1001 + i) * MS, &ball_scan(10)).unwrap();
        }
        assert!(matches!(
            a.scan(side, 1006 * MS, &ball_scan(10)),
            Err(AccumulateError::TooManyScans { limit: 8, .. })
        ));
        assert_eq!(a.counters.scans_refused, 6);
    }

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
