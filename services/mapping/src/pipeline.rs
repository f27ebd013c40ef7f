//! The whole of mapping as one pure object: sensor messages in (`Pipeline::feed`), the state
//! estimate, registered scans and map products out. The node feeds it from the wire; tests and
//! benchmarks feed it from the twin. Every check on the input is inside.

use std::time::{Duration, Instant};

use cairn_geometry::grid::voxel_downsample;
use cairn_geometry::segment::{ElevationGrid, elevation_grid};
use cairn_geometry::{Joints, MachineModel};
use cairn_protocol::keys::LidarSide;
use cairn_protocol::messages::{GnssFix, ImuSample, JointState, PointCloud};
use cairn_site_config::SiteConfig;
use cairn_site_config::params::{MappingConfig, MappingOutputParams};
use nalgebra::{Isometry3, Point3};

use crate::detect::{DetectParams, Detection, DetectionTracker, detect_stones};
use crate::estimator::{InputError, StateAt, StateEstimator};
use crate::slam::{Mapper, ScanContext, ScanError, ScanReport};

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PipelineError {
    #[error(transparent)]
    Input(#[from] InputError),
    #[error("{side} scan: {source}")]
    Scan {
        side: &'static str,
        #[source]
        source: ScanError,
    },
    #[error("{side} scan: malformed cloud: {source}")]
    Cloud {
        side: &'static str,
        #[source]
        source: cairn_protocol::BlobError,
    },
    #[error("{side} scan is empty")]
    EmptyScan { side: &'static str },
    #[error("{side} scan at {stamp_ns} ns: no state estimate for that time yet")]
    NoState { side: &'static str, stamp_ns: u64 },
    #[error("{side} scan at {stamp_ns} ns: dropped, {waiting} newer scans wait for the state estimate")]
    Overflow {
        side: &'static str,
        stamp_ns: u64,
        waiting: usize,
    },
    #[error("{side} scan at {stamp_ns} ns: dropped, the readings' clock restarted")]
    ClockRestarted { side: &'static str, stamp_ns: u64 },
}

/// What mapping has seen go wrong, for the service's counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counters {
    pub scans: u64,
    pub scans_dropped: u64,
    /// Scans left out of the map while the state estimate settled (`max_prior_position_sd`).
    pub scans_settling: u64,
    pub points_invalid: u64,
    pub points_out_of_range: u64,
    pub points_self: u64,
    /// Dense-map cells forgotten where the jaws took a stone from.
    pub cells_taken: u64,
    /// Readings refused whole (not finite, out of range, a jump in time, out of order).
    pub inputs_refused: u64,
    /// Jumps in time that held and restarted the estimate's timeline.
    pub clock_restarts: u64,
}

/// One sensor message, as the node receives it.
#[derive(Debug, Clone, PartialEq)]
pub enum Input {
    Imu {
        stamp_ns: u64,
        sample: ImuSample,
    },
    Gnss {
        stamp_ns: u64,
        fix: GnssFix,
    },
    Joints {
        stamp_ns: u64,
        state: JointState,
    },
    Scan {
        side: LidarSide,
        stamp_ns: u64,
        cloud: PointCloud,
    },
}

/// What a machine emitted at one instant: the messages that arrived together.
#[derive(Debug, Clone, Copy, Default)]
pub struct MachineStep<'a> {
    pub imu: Option<&'a ImuSample>,
    pub gnss: Option<&'a GnssFix>,
    pub joints: Option<&'a JointState>,
    /// Left and right.
    pub lidar: [Option<&'a PointCloud>; 2],
}

impl MachineStep<'_> {
    /// The pipeline's inputs, in the order the node would get them (the estimate before the
    /// scans it places), for callers that drive the pipeline from a twin or a log.
    pub fn inputs(&self, stamp_ns: u64) -> Vec<Input> {
        let mut inputs = Vec::new();
        if let Some(sample) = self.imu {
            inputs.push(Input::Imu {
                stamp_ns,
                sample: sample.clone(),
            });
        }
        if let Some(fix) = self.gnss {
            inputs.push(Input::Gnss {
                stamp_ns,
                fix: fix.clone(),
            });
        }
        if let Some(state) = self.joints {
            inputs.push(Input::Joints {
                stamp_ns,
                state: state.clone(),
            });
        }
        for (side, cloud) in LidarSide::BOTH.into_iter().zip(self.lidar) {
            if let Some(cloud) = cloud {
                inputs.push(Input::Scan {
                    side,
                    stamp_ns,
                    cloud: cloud.clone(),
                });
            }
        }
        inputs
    }
}

/// The state estimate at one IMU sample: what the node publishes at IMU rate.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseUpdate {
    pub stamp_ns: u64,
    pub world_from_cabin: Isometry3<f64>,
    pub world_from_gripper: Isometry3<f64>,
    /// 1-σ of the cabin's x, y, z (m) and roll, pitch, yaw (rad).
    pub std_dev: [f64; 6],
}

/// One scan's registration, or why it was dropped, and how long its registration took.
#[derive(Debug, Clone, PartialEq)]
pub struct ScanOutcome {
    pub side: LidarSide,
    pub stamp_ns: u64,
    pub result: Result<ScanReport, PipelineError>,
    /// Wall time of this scan's registration alone (zero for a scan dropped unregistered).
    pub elapsed: Duration,
}

/// What one input did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Fed {
    /// Why the input was refused, if it was (counted in `Counters::inputs_refused`).
    pub refused: Option<PipelineError>,
    /// The state estimate at the input's stamp, when the input moved it (an IMU sample).
    pub pose: Option<PoseUpdate>,
    /// The scans that this input let through: registered, or dropped and why.
    pub scans: Vec<ScanOutcome>,
}

/// Whether a scan can be used at all (before it is queued): a well-formed cloud with points.
pub fn check_scan(side: LidarSide, cloud: &PointCloud) -> Result<(), PipelineError> {
    let n = cloud.checked_len().map_err(|source| PipelineError::Cloud {
        side: side.as_str(),
        source,
    })?;
    if n == 0 {
        return Err(PipelineError::EmptyScan { side: side.as_str() });
    }
    Ok(())
}

/// The dense map at one instant: what the map products are built from, off the worker's thread.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MapSnapshot {
    pub stamp_ns: u64,
    /// The dense map's points (cells seen at least twice, so that lone noise stays out).
    pub points: Vec<Point3<f64>>,
    /// The machine's position, which the elevation grid is centred on.
    pub centre: [f64; 2],
}

/// What mapping publishes of its map.
#[derive(Debug, Clone, PartialEq)]
pub struct MapProducts {
    pub stamp_ns: u64,
    /// The dense map's points, in full.
    pub points: Vec<Point3<f64>>,
    /// The map for the wire: `points` downsampled to `outputs.map_voxel`.
    pub coarse: Vec<Point3<f64>>,
    pub elevation: ElevationGrid,
    /// Stones on the ground, with ids kept from one map to the next.
    pub detections: Vec<Detection>,
}

/// Builds the map products from snapshots; keeps the detections' ids across them.
#[derive(Debug, Clone)]
pub struct MapProducer {
    detect: DetectParams,
    outputs: MappingOutputParams,
    tracker: DetectionTracker,
}

impl MapProducer {
    pub fn new(params: &MappingConfig) -> Self {
        Self {
            detect: params.detect.clone(),
            outputs: params.outputs.clone(),
            tracker: DetectionTracker::new(params.detect.track_distance),
        }
    }

    /// Stones among `points`, with stable ids.
    pub fn detect(&mut self, points: &[Point3<f64>]) -> Vec<Detection> {
        let (mut detections, _) = detect_stones(points, &self.detect);
        self.tracker.assign(&mut detections);
        detections
    }

    pub fn produce(&mut self, snapshot: MapSnapshot) -> MapProducts {
        let MapSnapshot {
            stamp_ns,
            points,
            centre,
        } = snapshot;
        let coarse = voxel_downsample(&points, self.outputs.map_voxel);
        let elevation = elevation_grid(
            points.iter(),
            centre,
            self.outputs.elevation_half_size,
            self.outputs.elevation_cell,
        );
        let detections = self.detect(&points);
        MapProducts {
            stamp_ns,
            points,
            coarse,
            elevation,
            detections,
        }
    }
}

pub struct Pipeline {
    pending: Vec<(LidarSide, u64, PointCloud)>,
    pub estimator: StateEstimator,
    pub mapper: Mapper,
    producer: MapProducer,
    /// Gripper openings strictly between these may hold a stone.
    gripper_range: (f64, f64),
    /// The jaws' squeeze in the newest joint state that reports efforts, N.
    jaw_force: Option<f64>,
    /// Whether the last scan registered was taken while the jaws held a stone.
    held: bool,
    pub counters: Counters,
}

/// Jaws squeezing harder than this hold something, N: the jaws told to a gap squeeze nothing.
const HOLDING_FORCE: f64 = 100.0;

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
            producer: MapProducer::new(params),
            gripper_range,
            jaw_force: None,
            held: false,
            counters: Counters::default(),
        }
    }

    /// Takes one sensor message: checks it, updates the state estimate or queues the scan,
    /// and registers every queued scan that the estimate has caught up with.
    pub fn feed(&mut self, input: Input) -> Fed {
        let restarts = self.estimator.clock_restarts();
        let mut fed = Fed::default();
        let accepted = match input {
            Input::Imu { stamp_ns, sample } => match self.estimator.imu(stamp_ns, &sample) {
                Ok(()) => {
                    fed.pose = self.pose_at(stamp_ns);
                    Ok(())
                }
                Err(e) => Err(e.into()),
            },
            Input::Gnss { stamp_ns, fix } => self.estimator.gnss(stamp_ns, &fix).map_err(PipelineError::from),
            Input::Joints { stamp_ns, state } => {
                let accepted = self.estimator.joint_states(stamp_ns, &state);
                if accepted.is_ok()
                    && let Some(force) = state
                        .names
                        .iter()
                        .position(|n| n == "gripper")
                        .and_then(|i| state.efforts.get(i))
                        .filter(|f| f.is_finite())
                {
                    self.jaw_force = Some(*force);
                }
                accepted.map_err(PipelineError::from)
            }
            Input::Scan { side, stamp_ns, cloud } => match self.queue_scan(side, stamp_ns, cloud) {
                Ok(dropped) => {
                    fed.scans.extend(dropped);
                    Ok(())
                }
                Err(e) => Err(e),
            },
        };
        if let Err(e) = accepted {
            self.counters.inputs_refused += 1;
            fed.refused = Some(e);
        }
        if self.estimator.clock_restarts() != restarts {
            self.counters.clock_restarts = self.estimator.clock_restarts();
            // Their stamps are on the old clock: they would wait for ever.
            for (side, stamp_ns, _) in std::mem::take(&mut self.pending) {
                self.counters.scans_dropped += 1;
                fed.scans.push(ScanOutcome {
                    side,
                    stamp_ns,
                    result: Err(PipelineError::ClockRestarted {
                        side: side.as_str(),
                        stamp_ns,
                    }),
                    elapsed: Duration::ZERO,
                });
            }
        }
        fed.scans.extend(self.process_scans());
        fed
    }

    /// The estimate at `stamp_ns` if it is the latest, as published.
    fn pose_at(&self, stamp_ns: u64) -> Option<PoseUpdate> {
        let state = self.estimator.latest().filter(|s| s.stamp_ns == stamp_ns)?;
        let poses = self.estimator.poses(&state);
        Some(PoseUpdate {
            stamp_ns,
            world_from_cabin: state.world_from_cabin,
            world_from_gripper: poses.world_from_gripper,
            std_dev: state.std_dev,
        })
    }

    fn holding(&self, joints: &Joints) -> bool {
        // The machine says how hard its jaws squeeze: open to any gap, they hold nothing (a
        // stone just set down and the jaws beside it must be mapped, not dropped as held).
        if let Some(force) = self.jaw_force {
            return force > HOLDING_FORCE;
        }
        // Without efforts, by the gap: closed on nothing the jaws reach their minimum; parked
        // open, their maximum.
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
    fn scan(&mut self, side: LidarSide, stamp_ns: u64, cloud: &PointCloud) -> Result<ScanReport, PipelineError> {
        let label = side.as_str();
        let points = cloud.points.to_vec("points").map_err(|source| {
            self.counters.scans_dropped += 1;
            PipelineError::Cloud { side: label, source }
        })?;
        let Some((context, _)) = self.scan_context(side, stamp_ns) else {
            self.counters.scans_dropped += 1;
            return Err(PipelineError::NoState { side: label, stamp_ns });
        };
        // The jaws have just taken a stone: where the map saw it (and where a nudge left
        // traces of it) is empty now, yet hidden under the arm, which carving cannot see past.
        // Left, those cells stay a ghost stone: detected, in the way of plans, and pulling the
        // stone's refinement back to where it lay before.
        if let Some(tool) = context.held_at
            && !self.held
        {
            let radius = self.mapper.params().held_stone_radius;
            self.counters.cells_taken += self.mapper.forget_around(&tool, radius) as u64;
        }
        self.held = context.held_at.is_some();
        match self.mapper.add_scan(&points, &context) {
            Ok(report) => {
                self.counters.scans += 1;
                self.counters.points_invalid += report.dropped_invalid as u64;
                self.counters.points_out_of_range += report.dropped_range as u64;
                self.counters.points_self += report.dropped_self as u64;
                Ok(report)
            }
            Err(source) => {
                match source {
                    ScanError::Empty {
                        invalid,
                        out_of_range,
                        own,
                        ..
                    } => {
                        self.counters.scans_dropped += 1;
                        self.counters.points_invalid += invalid as u64;
                        self.counters.points_out_of_range += out_of_range as u64;
                        self.counters.points_self += own as u64;
                    }
                    ScanError::Settling { .. } => self.counters.scans_settling += 1,
                }
                Err(PipelineError::Scan { side: label, source })
            }
        }
    }

    /// Queues a scan until the state estimate has passed its stamp, so that its prior is
    /// interpolated rather than extrapolated; `process_scans` registers it then. Beyond
    /// `max_pending_scans` the oldest is dropped (returned).
    fn queue_scan(
        &mut self,
        side: LidarSide,
        stamp_ns: u64,
        cloud: PointCloud,
    ) -> Result<Option<ScanOutcome>, PipelineError> {
        check_scan(side, &cloud)?;
        self.estimator.check_stamp(side.as_str(), stamp_ns)?;
        self.pending.push((side, stamp_ns, cloud));
        if self.pending.len() <= self.mapper.params().max_pending_scans {
            return Ok(None);
        }
        let (side, stamp_ns, _) = self.pending.remove(0);
        self.counters.scans_dropped += 1;
        Ok(Some(ScanOutcome {
            side,
            stamp_ns,
            result: Err(PipelineError::Overflow {
                side: side.as_str(),
                stamp_ns,
                waiting: self.pending.len(),
            }),
            elapsed: Duration::ZERO,
        }))
    }

    /// Registers every queued scan the state estimate has caught up with, each timed alone.
    fn process_scans(&mut self) -> Vec<ScanOutcome> {
        let latest = self.estimator.latest().map(|s| s.stamp_ns).unwrap_or(0);
        let (ready, waiting): (Vec<_>, Vec<_>) = std::mem::take(&mut self.pending)
            .into_iter()
            .partition(|(_, t, _)| *t <= latest);
        self.pending = waiting;
        ready
            .into_iter()
            .map(|(side, stamp_ns, cloud)| {
                let started = Instant::now();
                let result = self.scan(side, stamp_ns, &cloud);
                ScanOutcome {
                    side,
                    stamp_ns,
                    result,
                    elapsed: started.elapsed(),
                }
            })
            .collect()
    }

    /// The dense map's points (cells seen at least twice, so that lone noise stays out).
    pub fn map_points(&self) -> Vec<Point3<f64>> {
        self.mapper.dense().points(2)
    }

    /// The map now, with the stamp of the latest state and the machine's position.
    pub fn snapshot(&self) -> MapSnapshot {
        let centre = self
            .world_from_chassis()
            .map(|c| [c.translation.x, c.translation.y])
            .unwrap_or([0.0, 0.0]);
        MapSnapshot {
            stamp_ns: self.estimator.latest().map(|s| s.stamp_ns).unwrap_or(0),
            points: self.map_points(),
            centre,
        }
    }

    /// The map, elevation grid and detections now (in-process; the node builds them from
    /// `snapshot` on its own thread).
    pub fn products(&mut self) -> MapProducts {
        let snapshot = self.snapshot();
        self.producer.produce(snapshot)
    }

    /// Stones on the ground in the current map, with stable ids.
    pub fn detect(&mut self) -> Vec<Detection> {
        let points = self.map_points();
        self.producer.detect(&points)
    }

    /// The latest chassis pose, for reports.
    pub fn world_from_chassis(&self) -> Option<Isometry3<f64>> {
        self.estimator.latest().map(|s| self.estimator.world_from_chassis(&s))
    }
}

#[cfg(test)]
mod tests {
    use cairn_protocol::messages::GnssFixQuality;
    use nalgebra::Vector3;

    use super::*;

    /// A standing machine's level readings for steps `from..to` (5 ms apart) from `epoch_ns`.
    fn readings(epoch_ns: u64, from: u64, to: u64) -> Vec<Input> {
        let mut inputs = Vec::new();
        for k in from..to {
            let stamp_ns = epoch_ns + k * 5_000_000;
            if k.is_multiple_of(20) {
                inputs.push(Input::Gnss {
                    stamp_ns,
                    fix: GnssFix {
                        position_enu: [3.0, -2.0, 1.5],
                        std_dev: [0.01, 0.01, 0.02],
                        quality: GnssFixQuality::RtkFixed,
                        satellites: 20,
                        heading_deg: Some(30.0),
                    },
                });
            }
            if k.is_multiple_of(2) {
                inputs.push(Input::Joints {
                    stamp_ns,
                    state: JointState {
                        names: Joints::NAMES.iter().map(|s| s.to_string()).collect(),
                        positions: vec![0.0, 0.0, -1.0, 0.0, 0.0, 0.5],
                        ..JointState::default()
                    },
                });
            }
            inputs.push(Input::Imu {
                stamp_ns,
                sample: ImuSample {
                    angular_velocity: [0.0; 3],
                    linear_acceleration: [0.0, 0.0, 9.81],
                    orientation_xyzw: None,
                },
            });
        }
        inputs
    }

    fn scan(stamp_ns: u64, points: &[[f32; 3]]) -> Input {
        Input::Scan {
            side: LidarSide::Left,
            stamp_ns,
            cloud: PointCloud::from_points(points),
        }
    }

    #[test]
    fn scans_stay_out_of_the_map_until_the_position_has_settled() {
        let site = SiteConfig::embedded_default().unwrap();
        let mut pipeline = Pipeline::new(&site);
        let epoch_ns = 1_000_000_000_000;
        // A float solution, 30 cm: the estimate exists but is far from settled.
        for mut input in readings(epoch_ns, 0, 200) {
            if let Input::Gnss { fix, .. } = &mut input {
                fix.std_dev = [0.3, 0.3, 0.5];
                fix.quality = GnssFixQuality::RtkFloat;
            }
            assert_eq!(pipeline.feed(input).refused, None);
        }
        let points = [[5.0, 0.0, -1.0]; 10];
        let fed = pipeline.feed(scan(epoch_ns + 199 * 5_000_000, &points));
        assert!(
            matches!(
                fed.scans.as_slice(),
                [ScanOutcome {
                    result: Err(PipelineError::Scan {
                        source: ScanError::Settling { .. },
                        ..
                    }),
                    ..
                }]
            ),
            "{fed:?}"
        );
        assert_eq!(
            (pipeline.counters.scans_settling, pipeline.counters.scans_dropped),
            (1, 0)
        );
        assert!(pipeline.mapper.map().is_empty() && pipeline.mapper.dense().is_empty());
        // RTK fixed, 1 cm, for 5 s: the next scan goes in.
        for input in readings(epoch_ns, 200, 1200) {
            assert_eq!(pipeline.feed(input).refused, None);
        }
        let fed = pipeline.feed(scan(epoch_ns + 1199 * 5_000_000, &points));
        assert!(
            matches!(fed.scans.as_slice(), [ScanOutcome { result: Ok(_), .. }]),
            "{fed:?}"
        );
        assert_eq!(pipeline.counters.scans, 1);
        assert!(!pipeline.mapper.map().is_empty() && !pipeline.mapper.dense().is_empty());
    }

    #[test]
    fn bad_scans_are_refused_waiting_ones_are_bounded_and_a_clock_restart_drops_them() {
        let site = SiteConfig::embedded_default().unwrap();
        let mut pipeline = Pipeline::new(&site);
        let epoch_ns = 1_000_000_000_000;
        let mut poses = 0;
        for input in readings(epoch_ns, 0, 200) {
            let fed = pipeline.feed(input);
            assert_eq!(fed.refused, None);
            poses += usize::from(fed.pose.is_some());
        }
        assert!(poses > 150, "{poses} poses out of 200 IMU samples");
        let now_ns = epoch_ns + 199 * 5_000_000;
        let points = [[5.0, 0.0, -1.0]; 10];
        // Far in the future, and empty: refused whole.
        let fed = pipeline.feed(scan(now_ns + 1_000_000 * 1_000_000_000, &points));
        assert!(
            matches!(fed.refused, Some(PipelineError::Input(InputError::TimeJump { .. }))),
            "{fed:?}"
        );
        let fed = pipeline.feed(scan(now_ns, &[]));
        assert!(matches!(fed.refused, Some(PipelineError::EmptyScan { .. })), "{fed:?}");
        assert_eq!(pipeline.counters.inputs_refused, 2);
        // A second ahead: they wait for the estimate, at most `max_pending_scans` of them.
        let max = site.mapping.mapper.max_pending_scans;
        for k in 0..max as u64 {
            let fed = pipeline.feed(scan(now_ns + 1_000_000_000 + k, &points));
            assert!(fed.refused.is_none() && fed.scans.is_empty(), "{fed:?}");
        }
        let fed = pipeline.feed(scan(now_ns + 2_000_000_000, &points));
        assert!(
            matches!(
                fed.scans.as_slice(),
                [ScanOutcome {
                    result: Err(PipelineError::Overflow { .. }),
                    ..
                }]
            ),
            "{fed:?}"
        );
        assert_eq!(pipeline.counters.scans_dropped, 1);
        // The machine's clock restarts: once the jump has held, the waiting scans (on the old
        // clock) are dropped, and the estimate runs on the new one.
        let restart_after_s = site.mapping.estimator.clock_reset_after_s;
        let steps = (restart_after_s / 0.005) as u64 + 40;
        let mut dropped = 0;
        let mut refused = 0;
        let mut last_pose = None;
        for input in readings(5_000_000_000, 0, steps) {
            let fed = pipeline.feed(input);
            refused += usize::from(fed.refused.is_some());
            dropped += fed
                .scans
                .iter()
                .filter(|s| matches!(s.result, Err(PipelineError::ClockRestarted { .. })))
                .count();
            last_pose = fed.pose.map(|p| p.stamp_ns).or(last_pose);
        }
        assert_eq!(pipeline.counters.clock_restarts, 1);
        assert_eq!(dropped, max);
        assert!(refused > 200, "{refused} readings refused before the restart");
        assert_eq!(last_pose, Some(5_000_000_000 + (steps - 1) * 5_000_000));
    }

    #[test]
    fn a_stone_the_jaws_take_leaves_the_map_where_it_lay() {
        let site = SiteConfig::embedded_default().unwrap();
        let mut pipeline = Pipeline::new(&site);
        let epoch_ns = 1_000_000_000_000;
        // The jaws, open to a gap, squeeze nothing.
        for mut input in readings(epoch_ns, 0, 1200) {
            if let Input::Joints { state, .. } = &mut input {
                state.efforts = vec![0.0; 6];
            }
            assert_eq!(pipeline.feed(input).refused, None);
        }
        let now_ns = epoch_ns + 1199 * 5_000_000;
        let state = pipeline.estimator.at(now_ns).unwrap();
        let tool = Point3::from(pipeline.estimator.poses(&state).world_from_gripper.translation.vector);
        let (context, _) = pipeline.scan_context(LidarSide::Left, now_ns).unwrap();
        let sensor_from_world = context.world_from_sensor.inverse();
        let in_sensor = |w: Point3<f64>| {
            let p = sensor_from_world * w;
            [p.x as f32, p.y as f32, p.z as f32]
        };
        // A stone's top round the tool point (outside the jaws' boxes), and a patch of ground
        // 3 m off.
        let stone: Vec<[f32; 3]> = (0..36)
            .map(|k| {
                let a = k as f64 * std::f64::consts::TAU / 36.0;
                in_sensor(tool + Vector3::new(0.7 * a.cos(), 0.7 * a.sin(), -0.2))
            })
            .collect();
        let ground: Vec<[f32; 3]> = (0..36)
            .map(|k| in_sensor(tool + Vector3::new(3.0 + 0.1 * (k % 6) as f64, 0.1 * (k / 6) as f64, -0.8)))
            .collect();
        let both: Vec<[f32; 3]> = stone.iter().chain(&ground).copied().collect();
        let fed = pipeline.feed(scan(now_ns, &both));
        assert!(
            matches!(fed.scans.as_slice(), [ScanOutcome { result: Ok(_), .. }]),
            "{fed:?}"
        );
        let near = |p: &Pipeline| {
            p.mapper
                .dense()
                .points(1)
                .iter()
                .filter(|c| (*c - tool).norm() < 1.0)
                .count()
        };
        assert!(near(&pipeline) > 10, "the stone is not in the map: {fed:?}");
        let cells = pipeline.mapper.dense().len();
        // The jaws squeeze (500 N): the next scan, which sees only the ground, finds the stone's
        // cells gone and the ground's kept.
        let squeeze = now_ns + 5_000_000;
        pipeline.feed(Input::Joints {
            stamp_ns: squeeze,
            state: JointState {
                names: Joints::NAMES.iter().map(|s| s.to_string()).collect(),
                positions: vec![0.0, 0.0, -1.0, 0.0, 0.0, 0.5],
                efforts: vec![0.0, 0.0, 0.0, 0.0, 0.0, 500.0],
                ..JointState::default()
            },
        });
        for input in readings(epoch_ns, 1201, 1203) {
            pipeline.feed(input);
        }
        let fed = pipeline.feed(scan(squeeze, &ground));
        assert!(
            matches!(fed.scans.as_slice(), [ScanOutcome { result: Ok(_), .. }]),
            "{fed:?}"
        );
        assert_eq!(near(&pipeline), 0);
        assert!(pipeline.counters.cells_taken > 10);
        assert!(pipeline.mapper.dense().len() >= cells - pipeline.counters.cells_taken as usize);
        // Still holding: nothing more is forgotten.
        let taken = pipeline.counters.cells_taken;
        let fed = pipeline.feed(scan(squeeze + 1, &ground));
        assert!(fed.refused.is_none());
        assert_eq!(pipeline.counters.cells_taken, taken);
    }
}
