//! Scan-to-map registration and the maps it builds, after KISS-ICP: each scan is voxel
//! downsampled twice (once to insert, coarser to register), registered by robust
//! point-to-plane ICP against a bounded voxel map with an adaptive correspondence threshold,
//! and inserted at the registered pose. Unlike LiDAR-only odometry the motion prior is the
//! GNSS/IMU state estimate, tied in with its own uncertainty, so that a ground-dominated sweep
//! cannot slide. The machine's own points (arm, legs, a held stone) are removed first with the
//! machine model.
//!
//! Two maps come out: the registration map (KISS-style, a few points per voxel) and a dense
//! map of 5 cm cells averaging every return, which is what is published, segmented and used
//! to refine stone poses: averaging beats the range noise down. The dense map also forgets what
//! new scans see through (`carve`); the registration map does not need to: its robust kernel
//! and the prior outweigh a ghost's few points, and it is bounded by distance.

use cairn_geometry::grid::voxel_downsample;
use cairn_geometry::icp::{IcpParams, IcpTarget, icp};
use cairn_geometry::kinematics::in_box;
use cairn_geometry::voxel_map::{Correspondence, VoxelMap};
use nalgebra::{Isometry3, Matrix6, Point3, Translation3, Vector3, Vector6};

/// From the site file (`cairn_site_config::params`): one definition, validated when it loads.
pub use cairn_site_config::params::MapperParams;

use crate::carve::{CarveReport, RangeImage};
pub use crate::dense::DenseMap;

/// The machine around a scan, from the state estimate.
#[derive(Debug, Clone)]
pub struct ScanContext {
    /// Which sensor took the scan (for the constant-velocity guess without a prior).
    pub sensor: usize,
    pub world_from_sensor: Isometry3<f64>,
    /// 1-σ of the sensor pose's position (m) and rotation (rad) in the prior.
    pub position_sd: f64,
    pub rotation_sd: f64,
    /// The machine's links: world_from_box and half extents.
    pub self_boxes: Vec<(Isometry3<f64>, Vector3<f64>)>,
    /// The tool point, if a stone may be in the gripper.
    pub held_at: Option<Point3<f64>>,
}

#[derive(Debug, Clone, Default, PartialEq)]
pub struct ScanReport {
    pub world_from_sensor: Isometry3<f64>,
    pub input_points: usize,
    pub dropped_invalid: usize,
    pub dropped_range: usize,
    pub dropped_self: usize,
    pub registered_points: usize,
    pub fitness: f64,
    pub rmse: f64,
    pub iterations: usize,
    /// How far registration moved the prior: m and rad.
    pub correction_translation: f64,
    pub correction_rotation: f64,
    pub sigma: f64,
    /// What free-space carving did to the dense map.
    pub carve: CarveReport,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ScanError {
    #[error(
        "the scan has no usable points ({invalid} invalid, {out_of_range} out of range, {own} on the machine, of {total})"
    )]
    Empty {
        total: usize,
        invalid: usize,
        out_of_range: usize,
        own: usize,
    },
    #[error(
        "the state estimate is still settling: its position σ at the sensor is {position_sd:.3} m, above {max_sd:.3} m"
    )]
    Settling { position_sd: f64, max_sd: f64 },
}

/// A target seen from a shifted origin, so that ICP linearises about the sensor rather than
/// the site's origin (and the prior's rotation and translation stay uncoupled).
struct Shifted<'a, T> {
    target: &'a T,
    origin: Vector3<f64>,
}

impl<T: IcpTarget> IcpTarget for Shifted<'_, T> {
    fn correspond(&self, q: &Point3<f64>, max_distance: f64) -> Option<Correspondence> {
        let mut c = self.target.correspond(&(q + self.origin), max_distance)?;
        c.point -= self.origin;
        Some(c)
    }
}

pub struct Mapper {
    params: MapperParams,
    map: VoxelMap,
    dense: DenseMap,
    /// A running mean of squared model deviations, for the adaptive threshold (None before
    /// the first).
    deviation_ms: Option<f64>,
    /// Without the prior: each sensor's last two poses, for a constant-velocity guess.
    last_poses: Vec<Vec<Isometry3<f64>>>,
    scans: usize,
    /// Each sensor's scans carved so far: which share of the dense map its next scan tests.
    carve_turns: Vec<usize>,
}

impl Mapper {
    pub fn new(params: MapperParams) -> Self {
        Self {
            map: VoxelMap::new(params.map),
            dense: DenseMap::new(params.dense_voxel),
            params,
            deviation_ms: None,
            last_poses: Vec::new(),
            scans: 0,
            carve_turns: Vec::new(),
        }
    }

    pub fn params(&self) -> &MapperParams {
        &self.params
    }

    pub fn map(&self) -> &VoxelMap {
        &self.map
    }

    pub fn dense(&self) -> &DenseMap {
        &self.dense
    }

    /// Forgets the dense map's cells within `radius` of `centre` (a stone the jaws just took
    /// from there is no longer where the map saw it); returns how many.
    pub fn forget_around(&mut self, centre: &Point3<f64>, radius: f64) -> usize {
        self.dense.remove_within(centre, radius)
    }

    pub fn scans(&self) -> usize {
        self.scans
    }

    fn sigma(&self) -> f64 {
        match self.deviation_ms {
            None => self.params.initial_sigma,
            Some(ms) => ms.sqrt().clamp(self.params.min_sigma, self.params.initial_sigma),
        }
    }

    /// Filters, registers and inserts one scan of points in the sensor frame.
    pub fn add_scan(&mut self, points: &[[f32; 3]], context: &ScanContext) -> Result<ScanReport, ScanError> {
        if self.params.use_prior && context.position_sd > self.params.max_prior_position_sd {
            return Err(ScanError::Settling {
                position_sd: context.position_sd,
                max_sd: self.params.max_prior_position_sd,
            });
        }
        let mut report = ScanReport {
            input_points: points.len(),
            ..ScanReport::default()
        };
        let (min2, max2) = (self.params.min_range.powi(2), self.params.max_range.powi(2));
        let mut kept = Vec::with_capacity(points.len());
        for p in points {
            if !p.iter().all(|c| c.is_finite()) {
                report.dropped_invalid += 1;
                continue;
            }
            let p = Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            let r2 = p.coords.norm_squared();
            if r2 < min2 || r2 > max2 {
                report.dropped_range += 1;
                continue;
            }
            let w = context.world_from_sensor * p;
            let own = context
                .self_boxes
                .iter()
                .any(|(pose, half)| in_box(&w, pose, half, self.params.self_filter_margin))
                || context
                    .held_at
                    .is_some_and(|t| (w - t).norm() <= self.params.held_stone_radius);
            if own {
                report.dropped_self += 1;
                continue;
            }
            kept.push(p);
        }
        if kept.is_empty() {
            return Err(ScanError::Empty {
                total: points.len(),
                invalid: report.dropped_invalid,
                out_of_range: report.dropped_range,
                own: report.dropped_self,
            });
        }
        let frame = voxel_downsample(&kept, self.params.frame_voxel);
        let source = voxel_downsample(&frame, 1.5 * self.params.frame_voxel);
        report.registered_points = source.len();
        let guess = if self.params.use_prior {
            context.world_from_sensor
        } else {
            match self
                .last_poses
                .get(context.sensor)
                .map(Vec::as_slice)
                .unwrap_or_default()
            {
                [.., a, b] => b * (a.inverse() * b),
                [b] => *b,
                [] => context.world_from_sensor,
            }
        };
        let finite = |p: &Isometry3<f64>| {
            p.translation
                .vector
                .iter()
                .chain(p.rotation.coords.iter())
                .all(|v| v.is_finite())
        };
        // A lost odometry restarts from the state estimate rather than from nowhere.
        let guess = if finite(&guess) {
            guess
        } else {
            context.world_from_sensor
        };
        let sigma = self.sigma();
        report.sigma = sigma;
        // Without a prior, each sensor's first scan anchors its odometry where it starts.
        let first_of_sensor = self.last_poses.get(context.sensor).is_none_or(Vec::is_empty);
        let pose = if self.map.is_empty() || (!self.params.use_prior && first_of_sensor) {
            guess
        } else {
            let origin = guess.translation.vector;
            let shifted = Shifted {
                target: &self.map,
                origin,
            };
            let prior_information = self.params.use_prior.then(|| {
                let (r, t) = (
                    context.rotation_sd.max(self.params.prior_rotation_floor),
                    context.position_sd.max(self.params.prior_position_floor),
                );
                Matrix6::from_diagonal(&Vector6::new(
                    1.0 / (r * r),
                    1.0 / (r * r),
                    1.0 / (r * r),
                    1.0 / (t * t),
                    1.0 / (t * t),
                    1.0 / (t * t),
                ))
            });
            let params = IcpParams {
                max_iterations: 20,
                max_correspondence_distance: 3.0 * sigma,
                kernel_scale: sigma / 3.0,
                convergence_translation: 1e-4,
                convergence_rotation: 1e-5,
                prior_information,
            };
            let initial = Translation3::from(-origin) * guess;
            let result = icp(&source, &shifted, &initial, &params);
            report.fitness = result.fitness;
            report.rmse = result.rmse;
            report.iterations = result.iterations;
            let pose = Translation3::from(origin) * result.target_from_source;
            // A diverged solve is no registration: keep the guess.
            if finite(&pose) { pose } else { guess }
        };
        // The model deviation, as KISS-ICP measures it: how far the correction moves a point
        // at the sensor's range.
        let deviation = guess.inverse() * pose;
        report.correction_translation = deviation.translation.vector.norm();
        report.correction_rotation = deviation.rotation.angle();
        // KISS-ICP learns the threshold only from scans that moved (0.1 m), lest a stuck
        // odometry shrink its own search; the GNSS/IMU prior does not get stuck, so with it
        // every scan counts. A decaying mean (KISS keeps the whole run's) lets a bad start fade.
        let moved = self
            .last_poses
            .get(context.sensor)
            .and_then(|h| h.last())
            .is_some_and(|last| (last.inverse() * pose).translation.vector.norm() > 0.1);
        let error = report.correction_translation
            + 2.0 * self.params.max_range.min(30.0) * (report.correction_rotation / 2.0).sin();
        if self.scans > 0 && error.is_finite() && (self.params.use_prior || moved) {
            self.deviation_ms = Some(match self.deviation_ms {
                None => error * error,
                Some(ms) => 0.95 * ms + 0.05 * error * error,
            });
        }
        report.world_from_sensor = pose;
        let world_frame: Vec<_> = frame.iter().map(|p| pose * p).collect();
        self.map.insert(&world_frame);
        let world_all: Vec<_> = kept.iter().map(|p| pose * p).collect();
        self.dense.insert(&world_all);
        if self.params.carve.enabled {
            let started = std::time::Instant::now();
            let image = RangeImage::new(&kept, &self.params.carve);
            if self.carve_turns.len() <= context.sensor {
                self.carve_turns.resize(context.sensor + 1, 0);
            }
            let turn = &mut self.carve_turns[context.sensor];
            report.carve = self.dense.carve(&image, &pose, &self.params.carve, *turn);
            report.carve.elapsed = started.elapsed();
            *turn = turn.wrapping_add(1);
        }
        let centre = Point3::from(pose.translation.vector);
        self.map.remove_far(&centre);
        if self.scans.is_multiple_of(50) {
            self.dense.remove_far(&centre, self.params.map.max_distance);
        }
        if self.last_poses.len() <= context.sensor {
            self.last_poses.resize(context.sensor + 1, Vec::new());
        }
        let history = &mut self.last_poses[context.sensor];
        history.push(pose);
        if history.len() > 2 {
            history.remove(0);
        }
        self.scans += 1;
        Ok(report)
    }
}
