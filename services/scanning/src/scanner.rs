//! One scan from start to model: plan the motion, feed the joint states and scans that arrive
//! while it runs, then finish. Every verdict on what the gripper held is made here, so that the
//! node, the twin test and the benchmark judge a scan the same way.

use cairn_geometry::{Joints, MachineModel};
use cairn_protocol::keys::LidarSide;
use cairn_protocol::messages::{JointState, PointCloud};
use cairn_site_config::JointLimit;

use crate::accumulate::{AccumulateCounters, AccumulateError, Accumulator, holds_something, joints_from_state};
use crate::model::RockDensity;
use crate::motion::scan_motion;
use crate::reconstruct::HalfSpace;
use crate::{ScanError, ScannedStone, ScanningConfig, model_from_points};

/// A scan session: the machine model, its joint limits and the `[scanning]` parameters.
pub struct Scanner {
    model: MachineModel,
    limits: Vec<JointLimit>,
    config: ScanningConfig,
    accumulator: Accumulator,
}

impl Scanner {
    pub fn new(model: MachineModel, limits: &[JointLimit], config: &ScanningConfig) -> Self {
        Self {
            accumulator: Accumulator::new(model.clone(), limits, config.accumulate.clone()),
            model,
            limits: limits.to_vec(),
            config: config.clone(),
        }
    }

    /// The scan motion from `start` (timed waypoints, s from the start), if the gripper there
    /// can hold a stone and the motion is within the arm's reach and limits.
    pub fn plan(&self, start: &JointState) -> Result<Vec<(f64, Joints)>, ScanError> {
        let start = joints_from_state(start, &self.limits, self.config.accumulate.joint_range_margin)
            .map_err(ScanError::Start)?;
        if !holds_something(start.gripper, &self.limits) {
            return Err(ScanError::ShutOrOpen { opening: start.gripper });
        }
        Ok(scan_motion(&self.model, &self.limits, &start, &self.config.motion)?)
    }

    /// A joint state stamped `stamp_ns`; refused (and counted) if malformed, incomplete, out of
    /// range or out of time.
    pub fn joint_state(&mut self, stamp_ns: u64, state: &JointState) -> Result<(), AccumulateError> {
        self.accumulator.joint_state(stamp_ns, state)
    }

    /// A scan of `side`'s LiDAR stamped `stamp_ns`, points in the sensor's frame; refused (and
    /// counted) if malformed, too large or stamped out of the joints' reach.
    pub fn scan(&mut self, side: LidarSide, stamp_ns: u64, cloud: &PointCloud) -> Result<(), AccumulateError> {
        self.accumulator.scan(side, stamp_ns, cloud)
    }

    pub fn counters(&self) -> &AccumulateCounters {
        &self.accumulator.counters
    }

    /// The model of what the scan saw, at the rock's `density`, within the jaws and `bed` (the
    /// ground the stone lay on, in the gripper frame, if known); refused when too few scans
    /// were placed, nothing lies between the jaws, the gripper is shut or wide open, or the
    /// returns do not make a closed stone.
    pub fn finish(&mut self, density: &RockDensity, bed: Option<HalfSpace>) -> Result<ScannedStone, ScanError> {
        self.accumulator.process();
        let limits = &self.config.accumulate;
        let c = &self.accumulator.counters;
        if c.placed < limits.min_scans {
            return Err(ScanError::TooFewScans {
                scans: c.placed,
                needed: limits.min_scans,
            });
        }
        if c.between_jaws < limits.min_returns_between_jaws {
            return Err(ScanError::EmptyGripper {
                returns: c.between_jaws,
                scans: c.placed,
            });
        }
        let opening = self.accumulator.opening().unwrap_or(0.0);
        if !holds_something(opening, &self.limits) {
            return Err(ScanError::ShutOrOpen { opening });
        }
        let mut bounds = self.accumulator.jaw_bounds();
        bounds.extend(bed);
        model_from_points(
            self.accumulator.points(),
            self.accumulator.rays(),
            &bounds,
            density,
            &self.config.reconstruct,
            &self.config.model,
        )
    }
}
