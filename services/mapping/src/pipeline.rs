//! The whole of mapping as one pure object: sensor messages in, state estimate, maps and
//! detections out. The node feeds it from the wire; tests and benchmarks feed it from the twin.

use cairn_geometry::{Joints, MachineModel};
use cairn_protocol::keys::LidarSide;
use cairn_protocol::messages::{GnssFix, ImuSample, JointState, PointCloud};
use cairn_site_config::SiteConfig;
use cairn_site_config::params::MappingConfig;
use nalgebra::{Isometry3, Point3};

use crate::detect::{DetectParams, Detection, DetectionTracker, detect_stones};
use crate::estimator::{InputError, StateAt, StateEstimator};
use crate::slam::{Mapper, ScanContext, ScanError, ScanReport};

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PipelineError {
    #[error(transparent)]
    Input(#[from] InputError),
    #[error("{side} scan: {source}")]
    Scan { side: &'static str, source: ScanError },
    #[error("{side} scan: malformed cloud: {detail}")]
    Cloud { side: &'static str, detail: String },
    #[error("{side} scan at {stamp_ns} ns: no state estimate for that time yet")]
    NoState { side: &'static str, stamp_ns: u64 },
}

/// What mapping has seen go wrong, for the service's counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counters {
    pub scans: u64,
    pub scans_dropped: u64,
    pub points_invalid: u64,
    pub points_out_of_range: u64,
    pub points_self: u64,
}

pub struct Pipeline {
    pending: Vec<(LidarSide, u64, PointCloud)>,
    pub estimator: StateEstimator,
    pub mapper: Mapper,
    pub detect: DetectParams,
    tracker: DetectionTracker,
    /// Gripper openings strictly between these may hold a stone.
    gripper_range: (f64, f64),
    pub counters: Counters,
}

impl Pipeline {
    /// The site's pipeline: its machine model and its `[mapping]` parameters.
    pub fn new(site: &SiteConfig) -> Self {
        let model = MachineModel::new(site.machine.clone());
        let gripper = site
            .limits
            .joints
            .iter()
            .find(|j| j.name == "gripper")
            .map(|j| (j.min, j.max))
            .unwrap_or((0.0, f64::INFINITY));
        Self::with_params(model, &site.mapping, gripper)
    }

    pub fn with_params(model: MachineModel, params: &MappingConfig, gripper_range: (f64, f64)) -> Self {
        Self {
            pending: Vec::new(),
            estimator: StateEstimator::new(model, params.estimator.clone()),
            mapper: Mapper::new(params.mapper.clone()),
            detect: params.detect.clone(),
            tracker: DetectionTracker::new(params.detect.track_distance),
            gripper_range,
            counters: Counters::default(),
        }
    }

    pub fn imu(&mut self, stamp_ns: u64, sample: &ImuSample) -> Result<(), PipelineError> {
        Ok(self.estimator.imu(stamp_ns, sample)?)
    }

    pub fn gnss(&mut self, stamp_ns: u64, fix: &GnssFix) -> Result<(), PipelineError> {
        Ok(self.estimator.gnss(stamp_ns, fix)?)
    }

    pub fn joint_states(&mut self, stamp_ns: u64, state: &JointState) -> Result<(), PipelineError> {
        Ok(self.estimator.joint_states(stamp_ns, state)?)
    }

    fn holding(&self, joints: &Joints) -> bool {
        // Closed on nothing the jaws reach their minimum; parked open, their maximum.
        let (min, max) = self.gripper_range;
        joints.gripper > min + 0.03 && joints.gripper < max - 0.03
    }

    /// The context of a scan by `side` at `stamp_ns`: the sensor's prior pose and the
    /// machine's links then.
    pub fn scan_context(&self, side: LidarSide, stamp_ns: u64) -> Option<(ScanContext, StateAt)> {
        let state = self.estimator.at(stamp_ns)?;
        let poses = self.estimator.poses(&state);
        let world_from_sensor = match side {
            LidarSide::Left => poses.world_from_lidar_left,
            LidarSide::Right => poses.world_from_lidar_right,
        };
        let lever = (world_from_sensor.translation.vector - state.world_from_cabin.translation.vector).norm();
        let rotation_sd = state.std_dev[3..].iter().copied().fold(0.0, f64::max);
        let position_sd = state.std_dev[..3].iter().copied().fold(0.0, f64::max) + rotation_sd * lever;
        let self_boxes = self
            .estimator
            .model()
            .link_boxes(&poses)
            .into_iter()
            .map(|(_, pose, half)| (pose, half))
            .collect();
        let held_at = self
            .holding(&state.joints)
            .then(|| Point3::from(poses.world_from_gripper.translation.vector));
        let sensor = match side {
            LidarSide::Left => 0,
            LidarSide::Right => 1,
        };
        Some((
            ScanContext {
                sensor,
                world_from_sensor,
                position_sd,
                rotation_sd,
                self_boxes,
                held_at,
            },
            state,
        ))
    }

    /// Registers one LiDAR scan (points in the sensor's frame) into the map.
    pub fn scan(&mut self, side: LidarSide, stamp_ns: u64, cloud: &PointCloud) -> Result<ScanReport, PipelineError> {
        let label = side.as_str();
        let points = cloud.points.to_vec("points").map_err(|e| {
            self.counters.scans_dropped += 1;
            PipelineError::Cloud {
                side: label,
                detail: e.to_string(),
            }
        })?;
        let Some((context, _)) = self.scan_context(side, stamp_ns) else {
            self.counters.scans_dropped += 1;
            return Err(PipelineError::NoState { side: label, stamp_ns });
        };
        match self.mapper.add_scan(&points, &context) {
            Ok(report) => {
                self.counters.scans += 1;
                self.counters.points_invalid += report.dropped_invalid as u64;
                self.counters.points_out_of_range += report.dropped_range as u64;
                self.counters.points_self += report.dropped_self as u64;
                Ok(report)
            }
            Err(source) => {
                self.counters.scans_dropped += 1;
                let ScanError::Empty {
                    invalid,
                    out_of_range,
                    own,
                    ..
                } = source;
                self.counters.points_invalid += invalid as u64;
                self.counters.points_out_of_range += out_of_range as u64;
                self.counters.points_self += own as u64;
                Err(PipelineError::Scan { side: label, source })
            }
        }
    }

    /// Queues a scan until the state estimate has passed its stamp, so that its prior is
    /// interpolated rather than extrapolated; `process_scans` registers it then.
    pub fn queue_scan(&mut self, side: LidarSide, stamp_ns: u64, cloud: PointCloud) {
        self.pending.push((side, stamp_ns, cloud));
        if self.pending.len() > self.mapper.params().max_pending_scans {
            self.pending.remove(0);
            self.counters.scans_dropped += 1;
        }
    }

    /// Registers every queued scan the state estimate has caught up with.
    pub fn process_scans(&mut self) -> Vec<(LidarSide, u64, Result<ScanReport, PipelineError>)> {
        let latest = self.estimator.latest().map(|s| s.stamp_ns).unwrap_or(0);
        let (ready, waiting): (Vec<_>, Vec<_>) = std::mem::take(&mut self.pending)
            .into_iter()
            .partition(|(_, t, _)| *t <= latest);
        self.pending = waiting;
        ready
            .into_iter()
            .map(|(side, t, cloud)| (side, t, self.scan(side, t, &cloud)))
            .collect()
    }

    /// The dense map's points (cells seen at least twice, so that lone noise stays out).
    pub fn map_points(&self) -> Vec<Point3<f64>> {
        self.mapper.dense().points(2)
    }

    /// Stones on the ground in the current map, with stable ids.
    pub fn detect(&mut self) -> Vec<Detection> {
        let (mut detections, _) = detect_stones(&self.map_points(), &self.detect);
        self.tracker.assign(&mut detections);
        detections
    }

    /// The latest chassis pose, for reports.
    pub fn world_from_chassis(&self) -> Option<Isometry3<f64>> {
        self.estimator.latest().map(|s| self.estimator.world_from_chassis(&s))
    }
}
