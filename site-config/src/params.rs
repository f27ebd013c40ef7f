//! The tunable parameters of every pipeline stage, one struct per stage, filled from the site
//! file's `[mapping]` and `[scanning]` tables (every field may be left out: it then takes the
//! default in its doc) and checked by `validate()`, which names the field.
//!
//! They live here, below the services, so that a site file is checked whole when it is loaded;
//! the service crates re-export the structs they use, and their algorithms take them as they are.
//!
//! Comparisons are written `!(x <= limit)` on purpose: NaN fails them and is reported.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use serde::{Deserialize, Serialize};

pub use crate::problems::ParamsError;
use crate::problems::Problems;

/// Checks one stage's parameters; `at` is the field path of the struct (`mapping.mapper`).
pub trait Check {
    fn check(&self, at: &str, p: &mut Problems);

    /// Every problem of these parameters, fields named from the struct itself.
    fn validate(&self) -> Result<(), ParamsError> {
        let mut p = Problems::default();
        self.check("", &mut p);
        p.into_result()
    }
}

fn field(at: &str, name: &str) -> String {
    if at.is_empty() {
        name.to_string()
    } else {
        format!("{at}.{name}")
    }
}

impl Problems {
    fn length(&mut self, at: &str, name: &str, value: f64, lo: f64, hi: f64) {
        if !(value >= lo && value <= hi) {
            self.add(field(at, name), format!("must lie in [{lo}, {hi}], found {value}"));
        }
    }

    fn count(&mut self, at: &str, name: &str, value: usize, lo: usize, hi: usize) {
        if !(lo..=hi).contains(&value) {
            self.add(field(at, name), format!("must lie in {lo}..={hi}, found {value}"));
        }
    }

    fn less(&mut self, at: &str, low_name: &str, low: f64, high_name: &str, high: f64) {
        if !(low < high) {
            self.add(
                field(at, high_name),
                format!("must exceed {low_name} ({low}), found {high}"),
            );
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Geometry stages that mapping composes.

/// RANSAC ground segmentation, tile by tile.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GroundParams {
    /// Edge of a square tile, m (default 4).
    pub tile_size: f64,
    /// Points this close to their tile's plane are ground, m (default 0.08).
    pub distance_threshold: f64,
    /// RANSAC draws per tile (default 120).
    pub iterations: usize,
    /// Planes steeper than this are not ground, degrees from horizontal (default 25).
    pub max_slope_deg: f64,
    /// Tiles with fewer points keep the plane of the nearest fitted tile (default 30).
    pub min_tile_points: usize,
    /// Seeds the draws: the same map gives the same ground (default 1).
    pub seed: u64,
}

impl Default for GroundParams {
    fn default() -> Self {
        Self {
            tile_size: 4.0,
            distance_threshold: 0.08,
            iterations: 120,
            max_slope_deg: 25.0,
            min_tile_points: 30,
            seed: 1,
        }
    }
}

impl Check for GroundParams {
    fn check(&self, at: &str, p: &mut Problems) {
        p.length(at, "tile_size", self.tile_size, 0.25, 100.0);
        p.length(at, "distance_threshold", self.distance_threshold, 0.001, 1.0);
        p.count(at, "iterations", self.iterations, 1, 100_000);
        p.length(at, "max_slope_deg", self.max_slope_deg, 0.0, 89.0);
        p.count(at, "min_tile_points", self.min_tile_points, 3, 1_000_000);
    }
}

/// Euclidean clustering.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ClusterParams {
    /// Points closer than this join one cluster, m (default 0.15; mapping's detection uses 0.12).
    pub tolerance: f64,
    /// Smaller clusters are dropped, points (default 20; detection 25).
    pub min_points: usize,
    /// Larger clusters are dropped, points (default 200 000; detection 100 000).
    pub max_points: usize,
}

impl Default for ClusterParams {
    fn default() -> Self {
        Self {
            tolerance: 0.15,
            min_points: 20,
            max_points: 200_000,
        }
    }
}

impl Check for ClusterParams {
    fn check(&self, at: &str, p: &mut Problems) {
        p.length(at, "tolerance", self.tolerance, 0.005, 5.0);
        p.count(at, "min_points", self.min_points, 1, 10_000_000);
        if self.max_points < self.min_points {
            p.add(
                field(at, "max_points"),
                format!(
                    "must be at least min_points ({}), found {}",
                    self.min_points, self.max_points
                ),
            );
        }
    }
}

/// The KISS-style bounded voxel map that scans register against.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VoxelMapParams {
    /// Edge of a voxel, m (default 0.25; mapping's registration map uses 0.5).
    pub voxel_size: f64,
    /// Points kept per voxel at most (default 27; registration map 20).
    pub max_points_per_voxel: usize,
    /// A new point closer than this to one already in its voxel is not added, m (default 0.06; 0.1).
    pub min_spacing: f64,
    /// Voxels farther than this from the machine are dropped, m (default 60).
    pub max_distance: f64,
}

impl Default for VoxelMapParams {
    fn default() -> Self {
        Self {
            voxel_size: 0.25,
            max_points_per_voxel: 27,
            min_spacing: 0.06,
            max_distance: 60.0,
        }
    }
}

impl Check for VoxelMapParams {
    fn check(&self, at: &str, p: &mut Problems) {
        p.length(at, "voxel_size", self.voxel_size, 0.01, 10.0);
        p.count(at, "max_points_per_voxel", self.max_points_per_voxel, 1, 10_000);
        p.length(at, "min_spacing", self.min_spacing, 0.0, 10.0);
        p.length(at, "max_distance", self.max_distance, 1.0, 10_000.0);
    }
}

// ---------------------------------------------------------------------------------------------
// Mapping.

/// `[mapping]`: the state estimate, registration, detection, refinement and what the node
/// publishes.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MappingConfig {
    pub estimator: EstimatorParams,
    pub mapper: MapperParams,
    pub detect: DetectParams,
    pub refine: RefineParams,
    pub outputs: MappingOutputParams,
}

impl Check for MappingConfig {
    fn check(&self, at: &str, p: &mut Problems) {
        self.estimator.check(&field(at, "estimator"), p);
        self.mapper.check(&field(at, "mapper"), p);
        self.detect.check(&field(at, "detect"), p);
        self.refine.check(&field(at, "refine"), p);
        self.outputs.check(&field(at, "outputs"), p);
    }
}

/// The GNSS/IMU/joint state estimator.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EstimatorParams {
    /// Tilt correction from gravity, proportional gain, 1/s (default 1).
    pub tilt_gain: f64,
    /// Tilt correction from gravity, integral (gyro bias) gain, 1/s² (default 0.02).
    pub tilt_bias_gain: f64,
    /// Heading correction per GNSS heading, proportional gain (default 0.05).
    pub heading_gain: f64,
    /// Heading correction per GNSS heading, integral (bias) gain, 1/s (default 0.01).
    pub heading_bias_gain: f64,
    /// Acceleration noise of the constant-velocity position model while the chassis stands
    /// (the fixes agree with the prediction), m/s² (default 0.01).
    pub acceleration_noise: f64,
    /// The same while it walks (the fixes stop agreeing), m/s² (default 0.5).
    pub acceleration_noise_moving: f64,
    /// How long a history of poses to keep for looking up a scan's pose, s (default 5).
    pub history_seconds: f64,
    /// Readings stamped further than this past the latest one are refused as a jump in
    /// time (a clock fault), s (default 10).
    pub max_time_jump_s: f64,
    /// Angular rates beyond this are refused as not physical, rad/s (default 35, the range of
    /// common MEMS gyros).
    pub max_angular_rate: f64,
    /// Accelerations beyond this are refused as not physical, m/s² (default 160, 16 g).
    pub max_acceleration: f64,
    /// A jump in time that the readings keep up for this long (by their own stamps) is a new
    /// clock, a restarted machine: the estimate restarts on it, s (default 1).
    pub clock_reset_after_s: f64,
    /// Poses and joint states kept at most, whatever their stamps, so that a flood of closely
    /// stamped readings cannot grow the history (default 10 000).
    pub max_history_entries: usize,
    /// GNSS fixes farther than this from the site's origin are refused, m (default 100 000).
    pub max_fix_distance: f64,
}

impl Default for EstimatorParams {
    fn default() -> Self {
        Self {
            tilt_gain: 1.0,
            tilt_bias_gain: 0.02,
            heading_gain: 0.05,
            heading_bias_gain: 0.01,
            acceleration_noise: 0.01,
            acceleration_noise_moving: 0.5,
            history_seconds: 5.0,
            max_time_jump_s: 10.0,
            max_angular_rate: 35.0,
            max_acceleration: 160.0,
            clock_reset_after_s: 1.0,
            max_history_entries: 10_000,
            max_fix_distance: 100_000.0,
        }
    }
}

impl Check for EstimatorParams {
    fn check(&self, at: &str, p: &mut Problems) {
        p.length(at, "tilt_gain", self.tilt_gain, 0.0, 100.0);
        p.length(at, "tilt_bias_gain", self.tilt_bias_gain, 0.0, 100.0);
        p.length(at, "heading_gain", self.heading_gain, 0.0, 1.0);
        p.length(at, "heading_bias_gain", self.heading_bias_gain, 0.0, 100.0);
        p.length(at, "acceleration_noise", self.acceleration_noise, 1e-6, 100.0);
        p.length(
            at,
            "acceleration_noise_moving",
            self.acceleration_noise_moving,
            1e-6,
            100.0,
        );
        p.length(at, "history_seconds", self.history_seconds, 0.1, 600.0);
        p.length(at, "max_time_jump_s", self.max_time_jump_s, 0.01, 3600.0);
        p.length(at, "max_angular_rate", self.max_angular_rate, 0.1, 1000.0);
        p.length(at, "max_acceleration", self.max_acceleration, 10.0, 10_000.0);
        p.length(at, "clock_reset_after_s", self.clock_reset_after_s, 0.01, 3600.0);
        p.count(at, "max_history_entries", self.max_history_entries, 16, 10_000_000);
        p.length(at, "max_fix_distance", self.max_fix_distance, 1.0, 1.0e7);
    }
}

/// Scan-to-map registration and the dense map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MapperParams {
    /// The registration map (default 0.5 m voxels, 20 points each, 0.1 m apart, 60 m around).
    pub map: VoxelMapParams,
    /// Scans are downsampled to this voxel before insertion, and to 1.5× it to register, m
    /// (default 0.25).
    pub frame_voxel: f64,
    /// Returns nearer than this (the sensor's own housing) are dropped, m (default 1).
    pub min_range: f64,
    /// Returns farther than this are dropped, m (default 80).
    pub max_range: f64,
    /// Points within this of a machine link are its own, m (default 0.15).
    pub self_filter_margin: f64,
    /// Everything within this of the tool point while a stone is held is the stone, m
    /// (default 1).
    pub held_stone_radius: f64,
    /// Adaptive threshold: the start of σ, m (default 0.5).
    pub initial_sigma: f64,
    /// Adaptive threshold: the floor of σ, m (default 0.07).
    pub min_sigma: f64,
    /// Use the state estimate as a prior in ICP; off gives plain LiDAR odometry with a
    /// constant-velocity guess, for comparison (default true).
    pub use_prior: bool,
    /// The prior's position is never trusted beyond this σ, m: scans stay free to agree with
    /// each other by a little more than the estimate's own noise (default 0.03).
    pub prior_position_floor: f64,
    /// The same for its rotation, rad (default 0.003).
    pub prior_rotation_floor: f64,
    /// Scans whose prior's position σ (at the sensor) is above this neither enter the map nor
    /// carve it, m (default 0.05): the estimate has not settled (no RTK fix yet, or a long
    /// outage), and a map built from it would keep its error, which later, better scans would
    /// carve as free space. Ignored without `use_prior`.
    pub max_prior_position_sd: f64,
    /// Cell of the dense map (the mean of every return in it), m (default 0.05).
    pub dense_voxel: f64,
    /// Scans waiting for the state estimate to pass their stamp; beyond this many the oldest
    /// is dropped and counted (default 8).
    pub max_pending_scans: usize,
    /// Free-space carving of the dense map (default as `CarveParams`).
    pub carve: CarveParams,
}

impl Default for MapperParams {
    fn default() -> Self {
        Self {
            map: VoxelMapParams {
                voxel_size: 0.5,
                max_points_per_voxel: 20,
                min_spacing: 0.1,
                max_distance: 60.0,
            },
            frame_voxel: 0.25,
            min_range: 1.0,
            max_range: 80.0,
            self_filter_margin: 0.15,
            held_stone_radius: 1.0,
            initial_sigma: 0.5,
            min_sigma: 0.07,
            use_prior: true,
            prior_position_floor: 0.03,
            prior_rotation_floor: 0.003,
            max_prior_position_sd: 0.05,
            dense_voxel: 0.05,
            max_pending_scans: 8,
            carve: CarveParams::default(),
        }
    }
}

impl Check for MapperParams {
    fn check(&self, at: &str, p: &mut Problems) {
        self.map.check(&field(at, "map"), p);
        p.length(at, "frame_voxel", self.frame_voxel, 0.01, 5.0);
        p.length(at, "min_range", self.min_range, 0.0, 100.0);
        p.length(at, "max_range", self.max_range, 1.0, 1000.0);
        p.less(at, "min_range", self.min_range, "max_range", self.max_range);
        p.length(at, "self_filter_margin", self.self_filter_margin, 0.0, 2.0);
        p.length(at, "held_stone_radius", self.held_stone_radius, 0.0, 5.0);
        p.length(at, "initial_sigma", self.initial_sigma, 0.001, 10.0);
        p.length(at, "min_sigma", self.min_sigma, 0.001, 10.0);
        p.length(at, "prior_position_floor", self.prior_position_floor, 1e-4, 10.0);
        p.length(at, "prior_rotation_floor", self.prior_rotation_floor, 1e-5, 1.0);
        p.length(at, "max_prior_position_sd", self.max_prior_position_sd, 1e-4, 10.0);
        p.length(at, "dense_voxel", self.dense_voxel, 0.005, 1.0);
        p.count(at, "max_pending_scans", self.max_pending_scans, 1, 1000);
        self.carve.check(&field(at, "carve"), p);
    }
}

/// Free-space carving: the dense map forgets cells that new rays see through. Each scan becomes
/// a range image (one row per ring, one column per azimuth bin, the nearest return in each
/// pixel); a map cell between two rings whose neighbourhood of pixels all saw past it by the
/// margin counts a miss, and a cell with `max_misses` misses since its last return is removed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CarveParams {
    /// Carve at all; off, the dense map only ever adds (default true).
    pub enabled: bool,
    /// A pixel sees past a cell only beyond the cell's range plus this, m: 3σ of the range
    /// noise (default 0.09).
    pub range_margin: f64,
    /// Misses since the cell's last return that remove it (default 3).
    pub max_misses: u32,
    /// Rings of the sensor, the range image's rows (default 16).
    pub rings: usize,
    /// Elevation of the lowest ring in the sensor frame, degrees (default -15).
    pub min_elevation_deg: f64,
    /// Elevation of the highest ring, degrees (default 15).
    pub max_elevation_deg: f64,
    /// Azimuth bins of the range image over 360° (default 1800: 0.2°).
    pub azimuth_bins: usize,
    /// Pixels either side of a cell's own angular extent whose returns must also see past it,
    /// so that a ray grazing an object's silhouette does not carve its edge (default 1).
    pub column_reach: usize,
    /// The map's blocks are tested in this many interleaved shares, one share per scan, to
    /// bound the time per scan (default 2: each block every other scan of a sensor).
    pub interleave: usize,
    /// Only cells within this of the sensor are carved, m (default 25): the working area (stock
    /// and wall) lies well within it, and farther cells, seen by few grazing rays, would cost
    /// most of the time for little.
    pub max_range: f64,
}

impl Default for CarveParams {
    fn default() -> Self {
        Self {
            enabled: true,
            range_margin: 0.09,
            max_misses: 3,
            rings: 16,
            min_elevation_deg: -15.0,
            max_elevation_deg: 15.0,
            azimuth_bins: 1800,
            column_reach: 1,
            interleave: 2,
            max_range: 25.0,
        }
    }
}

impl Check for CarveParams {
    fn check(&self, at: &str, p: &mut Problems) {
        p.length(at, "range_margin", self.range_margin, 0.0, 5.0);
        p.count(at, "max_misses", self.max_misses as usize, 1, 1000);
        p.count(at, "rings", self.rings, 2, 256);
        p.length(at, "min_elevation_deg", self.min_elevation_deg, -90.0, 90.0);
        p.length(at, "max_elevation_deg", self.max_elevation_deg, -90.0, 90.0);
        p.less(
            at,
            "min_elevation_deg",
            self.min_elevation_deg,
            "max_elevation_deg",
            self.max_elevation_deg,
        );
        p.count(at, "azimuth_bins", self.azimuth_bins, 8, 36_000);
        p.count(at, "column_reach", self.column_reach, 0, 16);
        p.count(at, "interleave", self.interleave, 1, 64);
        p.length(at, "max_range", self.max_range, 1.0, 1000.0);
    }
}

/// Stone detection on the dense map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DetectParams {
    /// Ground segmentation (default as `GroundParams`).
    pub ground: GroundParams,
    /// Clustering of what is not ground (default 0.12 m tolerance, 25 to 100 000 points).
    pub cluster: ClusterParams,
    /// A cluster must rise this far above the ground, m (default 0.12).
    pub min_height: f64,
    /// Clusters larger than this in any horizontal direction are not one stone, m (default 3).
    pub max_extent: f64,
    /// The jaws open this much wider than the stone, m (default 0.15).
    pub jaw_clearance: f64,
    /// A detection keeps its id while its centroid stays within this of the last, m
    /// (default 0.3).
    pub track_distance: f64,
}

impl Default for DetectParams {
    fn default() -> Self {
        Self {
            ground: GroundParams::default(),
            cluster: ClusterParams {
                tolerance: 0.12,
                min_points: 25,
                max_points: 100_000,
            },
            min_height: 0.12,
            max_extent: 3.0,
            jaw_clearance: 0.15,
            track_distance: 0.3,
        }
    }
}

impl Check for DetectParams {
    fn check(&self, at: &str, p: &mut Problems) {
        self.ground.check(&field(at, "ground"), p);
        self.cluster.check(&field(at, "cluster"), p);
        p.length(at, "min_height", self.min_height, 0.0, 5.0);
        p.length(at, "max_extent", self.max_extent, 0.05, 50.0);
        p.length(at, "jaw_clearance", self.jaw_clearance, 0.0, 2.0);
        p.length(at, "track_distance", self.track_distance, 0.0, 10.0);
    }
}

/// Global registration (`geometry::registration::register_global`, the `global` mode of
/// `refine_pose`), for stones 0.4–1.5 m scanned with 1–3 cm noise by default.
///
/// Both clouds are averaged into `feature_voxel` voxels: the points that normals, histograms, ICP
/// and the final check use. Normals are fitted afresh on model and scene alike (the given normals
/// only orient them), so that their features compare. Keypoints are taken only where the normals
/// spread: flat ground matches every flat patch of a stone and tells nothing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GlobalParams {
    /// Spacing of the model keypoints, where features are computed and matched, m (default 0.08).
    pub keypoint_voxel: f64,
    /// Spacing of the scene keypoints, finer so that one lies near any model keypoint, m (default 0.06).
    pub scene_keypoint_voxel: f64,
    /// Voxel both clouds are averaged into before normals and features, m (default 0.04).
    pub feature_voxel: f64,
    /// Radius of the PCA that gives each averaged point its normal, m (default 0.15).
    pub normal_radius: f64,
    /// Radius of the FPFH neighbourhood, m (default 0.3).
    pub feature_radius: f64,
    /// Least spread of the normals within `feature_radius` of a keypoint, 1 − |mean normal| (default 0.02).
    pub min_normal_spread: f64,
    /// Distance from the scene's surface within which a placed model point is covered, m (default 0.03).
    pub inlier_distance: f64,
    /// The match is refused below this `GlobalMatch::inlier_ratio`, 0–1 (default 0.2).
    pub min_inlier_ratio: f64,
    /// Model and scene distances of two consistent matches differ by less, m (default 0.06).
    pub consistency_tolerance: f64,
    /// Nearest scene features each model feature is matched to, count (default 3).
    pub matches_per_feature: usize,
    /// Fewest consistent matches that make a pose hypothesis, count, at least 3 (default 5).
    pub min_group_size: usize,
    /// Hypotheses refined by ICP and scored, the best by a quick check, count (default 8).
    pub max_hypotheses: usize,
    /// Consistent triples of matches drawn for pose hypotheses, count (default 2000).
    pub ransac_iterations: usize,
    /// Most ICP steps per hypothesis, count (default 30).
    pub icp_iterations: usize,
    /// Seeds the triple sampling: the same inputs and seed give the same result (default 0x5eed_ca12).
    pub seed: u64,
}

impl Default for GlobalParams {
    fn default() -> Self {
        Self {
            keypoint_voxel: 0.08,
            scene_keypoint_voxel: 0.06,
            feature_voxel: 0.04,
            normal_radius: 0.15,
            feature_radius: 0.3,
            min_normal_spread: 0.02,
            inlier_distance: 0.03,
            min_inlier_ratio: 0.2,
            consistency_tolerance: 0.06,
            matches_per_feature: 3,
            min_group_size: 5,
            max_hypotheses: 8,
            ransac_iterations: 2000,
            icp_iterations: 30,
            seed: 0x5eed_ca12,
        }
    }
}

impl Check for GlobalParams {
    fn check(&self, at: &str, p: &mut Problems) {
        // Lengths from 1 mm (finer would hash the 100 km coordinate range into too many voxels).
        p.length(at, "keypoint_voxel", self.keypoint_voxel, 0.001, 10.0);
        p.length(at, "scene_keypoint_voxel", self.scene_keypoint_voxel, 0.001, 10.0);
        p.length(at, "feature_voxel", self.feature_voxel, 0.001, 10.0);
        p.length(at, "normal_radius", self.normal_radius, 0.001, 100.0);
        p.length(at, "feature_radius", self.feature_radius, 0.001, 100.0);
        p.length(at, "inlier_distance", self.inlier_distance, 0.001, 10.0);
        p.length(at, "consistency_tolerance", self.consistency_tolerance, 0.001, 10.0);
        p.length(at, "min_inlier_ratio", self.min_inlier_ratio, 0.0, 1.0);
        p.length(at, "min_normal_spread", self.min_normal_spread, 0.0, 1.0);
        // Bounded neighbourhoods bound the cost: each histogram visits every point in its radius.
        for (name, radius) in [
            ("feature_radius", self.feature_radius),
            ("normal_radius", self.normal_radius),
        ] {
            if !(radius <= 40.0 * self.feature_voxel) {
                p.add(
                    field(at, "feature_voxel"),
                    format!(
                        "is too fine for {name} ({radius} m): over 40 voxels across, found {}",
                        self.feature_voxel
                    ),
                );
            }
        }
        p.count(at, "matches_per_feature", self.matches_per_feature, 1, 64);
        // A rigid fit needs 3 matches.
        p.count(at, "min_group_size", self.min_group_size, 3, 10_000);
        p.count(at, "max_hypotheses", self.max_hypotheses, 1, 1_000);
        p.count(at, "ransac_iterations", self.ransac_iterations, 1, 1_000_000);
        p.count(at, "icp_iterations", self.icp_iterations, 0, 1_000);
    }
}

/// `mapping/rpc/refine_pose`: a stone model's pose in the map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RefineParams {
    /// Map points within the model's radius plus this of the initial position are searched,
    /// m (default 0.35).
    pub search_margin: f64,
    /// Correspondence distances of the coarse-to-fine ICP stages, m (default 0.4, 0.2, 0.1,
    /// 0.05).
    pub stages: Vec<f64>,
    /// The final match distance: fitness and RMSE are measured with it, m (default 0.05).
    pub inlier_distance: f64,
    /// Results matching less of the scene than this share are refused (default 0.2).
    pub min_fitness: f64,
    /// Spacing of the model's surface samples, m (default 0.015).
    pub surface_spacing: f64,
    /// Map points this close above the local ground are ground, not stone, m (default 0.06).
    pub ground_clearance: f64,
    /// Finish with the ground as a constraint: a stone lying there does not sink into it
    /// (default true).
    pub rest_on_ground: bool,
    /// How far the model may sink below the local ground plane (the terrain under a stone is
    /// not quite the plane around it), m (default 0).
    pub ground_tolerance: f64,
    /// Models with more vertices are refused (default 100 000).
    pub max_vertices: usize,
    /// Models with more triangles are refused (default 200 000).
    pub max_triangles: usize,
    /// Every model vertex lies within this of the model's own origin, m (default 5).
    pub max_model_radius: f64,
    /// Models whose surface would give more samples at `surface_spacing` are refused
    /// (default 250 000).
    pub max_surface_samples: usize,
    /// Models whose surface gives fewer samples are refused as too small or degenerate
    /// (default 50).
    pub min_model_samples: usize,
    /// Fewer map points than this off the ground around the guess: the stone is not in the
    /// map there (default 30).
    pub min_scene_points: usize,
    /// The initial position lies within this of the site's origin on every axis, m
    /// (default 10 000).
    pub max_initial_distance: f64,
    /// The `global` mode's registration (defaults in its fields).
    pub global: GlobalParams,
}

impl Default for RefineParams {
    fn default() -> Self {
        Self {
            search_margin: 0.35,
            stages: vec![0.4, 0.2, 0.1, 0.05],
            inlier_distance: 0.05,
            min_fitness: 0.2,
            surface_spacing: 0.015,
            ground_clearance: 0.06,
            rest_on_ground: true,
            ground_tolerance: 0.0,
            max_vertices: 100_000,
            max_triangles: 200_000,
            max_model_radius: 5.0,
            max_surface_samples: 250_000,
            min_model_samples: 50,
            min_scene_points: 30,
            max_initial_distance: 10_000.0,
            global: GlobalParams::default(),
        }
    }
}

impl Check for RefineParams {
    fn check(&self, at: &str, p: &mut Problems) {
        p.length(at, "search_margin", self.search_margin, 0.0, 10.0);
        if self.stages.is_empty() || self.stages.len() > 16 {
            p.add(
                field(at, "stages"),
                format!("needs 1 to 16 stages, found {}", self.stages.len()),
            );
        }
        for (i, stage) in self.stages.iter().enumerate() {
            p.length(at, &format!("stages[{i}]"), *stage, 0.001, 10.0);
        }
        p.length(at, "inlier_distance", self.inlier_distance, 0.001, 1.0);
        p.length(at, "min_fitness", self.min_fitness, 0.0, 1.0);
        // Finer than 5 mm makes hundreds of thousands of samples of a tonne-class stone.
        p.length(at, "surface_spacing", self.surface_spacing, 0.005, 0.5);
        p.length(at, "ground_clearance", self.ground_clearance, 0.0, 1.0);
        p.length(at, "ground_tolerance", self.ground_tolerance, 0.0, 1.0);
        p.count(at, "max_vertices", self.max_vertices, 3, 10_000_000);
        p.count(at, "max_triangles", self.max_triangles, 1, 10_000_000);
        p.length(at, "max_model_radius", self.max_model_radius, 0.01, 100.0);
        p.count(at, "max_surface_samples", self.max_surface_samples, 100, 10_000_000);
        p.count(
            at,
            "min_model_samples",
            self.min_model_samples,
            3,
            self.max_surface_samples,
        );
        p.count(at, "min_scene_points", self.min_scene_points, 3, 1_000_000);
        p.length(at, "max_initial_distance", self.max_initial_distance, 1.0, 1.0e7);
        self.global.check(&field(at, "global"), p);
    }
}

/// What the mapping node publishes, and how often.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MappingOutputParams {
    /// The map, elevation grid and detections are republished this often, wall time, s
    /// (default 2).
    pub period_s: f64,
    /// Voxel of the published map, m (default 0.1).
    pub map_voxel: f64,
    /// The elevation grid covers this far either way of the machine, m (default 30).
    pub elevation_half_size: f64,
    /// Cell of the elevation grid, m (default 0.25).
    pub elevation_cell: f64,
    /// Sensor messages waiting for the worker; beyond it they are refused and counted
    /// (default 4096, 20 s of IMU).
    pub input_queue: usize,
    /// LiDAR scans waiting for the worker; a scan beyond it is skipped and counted
    /// (`scans_skipped_behind`), so that a worker slower than the LiDARs keeps the state
    /// estimate current and lets the scans go, not the IMU and GNSS (default 8: above the
    /// twin's lockstep lag of 2 scans a LiDAR, so that at `speed = 0` nothing is skipped).
    pub scans_queued_at_most: usize,
}

impl Default for MappingOutputParams {
    fn default() -> Self {
        Self {
            period_s: 2.0,
            map_voxel: 0.1,
            elevation_half_size: 30.0,
            elevation_cell: 0.25,
            input_queue: 4096,
            scans_queued_at_most: 8,
        }
    }
}

impl Check for MappingOutputParams {
    fn check(&self, at: &str, p: &mut Problems) {
        p.length(at, "period_s", self.period_s, 0.05, 600.0);
        p.length(at, "map_voxel", self.map_voxel, 0.01, 5.0);
        p.length(at, "elevation_half_size", self.elevation_half_size, 1.0, 1000.0);
        p.length(at, "elevation_cell", self.elevation_cell, 0.01, 10.0);
        // Not more than a million cells.
        let cells = (2.0 * self.elevation_half_size / self.elevation_cell).powi(2);
        if !(cells <= 1.0e6) {
            p.add(
                field(at, "elevation_cell"),
                format!("{cells:.0} cells over the grid; at most 1 000 000 (a larger cell or a smaller grid)"),
            );
        }
        p.count(at, "input_queue", self.input_queue, 16, 1_000_000);
        p.count(
            at,
            "scans_queued_at_most",
            self.scans_queued_at_most,
            1,
            self.input_queue,
        );
    }
}

// ---------------------------------------------------------------------------------------------
// Simulator.

/// `[sim.lockstep]`: at `sim.speed = 0` the twin runs as fast as its stream consumers keep up.
/// Before each LiDAR scan it waits until every service holding a `consumers/<service>` token has
/// taken in the scans older than `lag_s`; one that has not within `timeout_s` is reported,
/// counted (`lockstep_timeouts`) and left out until it catches up.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LockstepParams {
    /// How far, in simulated time, the twin may run ahead of its slowest consumer, s
    /// (default 0.2: two scans per LiDAR, so that twin and consumers overlap).
    pub lag_s: f64,
    /// Longest wall-time wait for a consumer before going on without it, s (default 2).
    pub timeout_s: f64,
}

impl Default for LockstepParams {
    fn default() -> Self {
        Self {
            lag_s: 0.2,
            timeout_s: 2.0,
        }
    }
}

impl Check for LockstepParams {
    fn check(&self, at: &str, p: &mut Problems) {
        p.length(at, "lag_s", self.lag_s, 0.0, 10.0);
        p.length(at, "timeout_s", self.timeout_s, 0.01, 60.0);
    }
}

// ---------------------------------------------------------------------------------------------
// Scanning.

/// `[scanning]`: the scan motion, the accumulation of returns, the surface fit and the model.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ScanningConfig {
    pub motion: MotionParams,
    pub accumulate: AccumulateParams,
    pub reconstruct: ReconstructParams,
    pub model: ModelParams,
}

impl Check for ScanningConfig {
    fn check(&self, at: &str, p: &mut Problems) {
        self.motion.check(&field(at, "motion"), p);
        self.accumulate.check(&field(at, "accumulate"), p);
        self.reconstruct.check(&field(at, "reconstruct"), p);
        self.model.check(&field(at, "model"), p);
    }
}

/// The wrist motion that shows a held stone to the LiDARs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MotionParams {
    /// Where the tool point holds the stone, in the cabin frame (x forward, z up), m
    /// (default 5, 0.3, 0.8).
    pub cabin_from_stone: [f64; 3],
    /// Tool pitches of the spins, rad above the horizontal: straight down shows the sides,
    /// tipped towards the cabin the far end, tipped away the end by the jaws' root
    /// (default −π/2, −π/2 − 0.4, −π/2 + 0.4).
    pub pitches: Vec<f64>,
    /// The wrist's spin covers this much either side of zero, rad (default 3).
    pub spin_half_range: f64,
    /// Share of each joint's speed limit the motion uses (default 0.8).
    pub speed_fraction: f64,
}

impl Default for MotionParams {
    fn default() -> Self {
        use std::f64::consts::FRAC_PI_2;
        Self {
            cabin_from_stone: [5.0, 0.3, 0.8],
            pitches: vec![-FRAC_PI_2, -FRAC_PI_2 - 0.4, -FRAC_PI_2 + 0.4],
            spin_half_range: 3.0,
            speed_fraction: 0.8,
        }
    }
}

impl Check for MotionParams {
    fn check(&self, at: &str, p: &mut Problems) {
        for (i, v) in self.cabin_from_stone.iter().enumerate() {
            p.length(at, &format!("cabin_from_stone[{i}]"), *v, -20.0, 20.0);
        }
        if self.pitches.is_empty() || self.pitches.len() > 8 {
            p.add(
                field(at, "pitches"),
                format!("needs 1 to 8 pitches, found {}", self.pitches.len()),
            );
        }
        for (i, v) in self.pitches.iter().enumerate() {
            p.length(
                at,
                &format!("pitches[{i}]"),
                *v,
                -std::f64::consts::PI,
                std::f64::consts::PI,
            );
        }
        p.length(at, "spin_half_range", self.spin_half_range, 0.1, std::f64::consts::PI);
        p.length(at, "speed_fraction", self.speed_fraction, 0.01, 1.0);
    }
}

/// Returns accumulated in the gripper frame, with the self-filter, and the bounds on what the
/// network may make a recording hold.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AccumulateParams {
    /// Returns farther than this from the tool point are not the stone (the largest boulders,
    /// held towards their near end, reach 1.3 m beyond it), m (default 1.6).
    pub reach: f64,
    /// How far before a link's face, along its ray, a return may still be the link's: the
    /// range noise's 3σ, m (default 0.09).
    pub link_margin: f64,
    /// A scan stamped more than this after the latest joint state is refused; one within it
    /// waits for the joint state after it, ns (default 2 000 000 000).
    pub max_wait_ns: u64,
    /// Scans waiting for a joint state at most; beyond it the oldest is dropped and counted
    /// (default 16).
    pub max_pending_scans: usize,
    /// Fewest scans placed in the gripper frame for any verdict on what it holds (default 5).
    pub min_scans: u64,
    /// Fewer returns than this between the jaws over the scan: nothing is held (default 200).
    pub min_returns_between_jaws: u64,
    /// A scan with more points than this is refused (default 500 000).
    pub max_points_per_scan: usize,
    /// Returns a recording keeps at most; later ones are dropped and counted (default 1 000 000).
    pub max_returns: usize,
    /// Scans a recording places at most; later ones are refused (default 12 000: ten minutes of
    /// both LiDARs at 10 Hz).
    pub max_scans: u64,
    /// A joint state stamped more than this after the previous one is a jump: refused, unless
    /// the next one follows it (the stream really moved on), ns (default 1 000 000 000).
    pub max_joint_gap_ns: u64,
    /// A joint state stamped less than this after the previous one is refused: it bounds the
    /// joint history a flood of states can fill, ns (default 100 000).
    pub min_joint_interval_ns: u64,
    /// A joint position farther than this outside its site limits is not a reading, rad or m
    /// (default 0.2).
    pub joint_range_margin: f64,
}

impl Default for AccumulateParams {
    fn default() -> Self {
        Self {
            reach: 1.6,
            link_margin: 0.09,
            max_wait_ns: 2_000_000_000,
            max_pending_scans: 16,
            min_scans: 5,
            min_returns_between_jaws: 200,
            max_points_per_scan: 500_000,
            max_returns: 1_000_000,
            max_scans: 12_000,
            max_joint_gap_ns: 1_000_000_000,
            min_joint_interval_ns: 100_000,
            joint_range_margin: 0.2,
        }
    }
}

impl Check for AccumulateParams {
    fn check(&self, at: &str, p: &mut Problems) {
        p.length(at, "reach", self.reach, 0.1, 10.0);
        p.length(at, "link_margin", self.link_margin, 0.0, 1.0);
        if !(1_000_000..=60_000_000_000).contains(&self.max_wait_ns) {
            p.add(
                field(at, "max_wait_ns"),
                format!("must lie in 1 ms..60 s, found {} ns", self.max_wait_ns),
            );
        }
        p.count(at, "max_pending_scans", self.max_pending_scans, 1, 1000);
        p.count(at, "min_scans", self.min_scans as usize, 1, 10_000);
        p.count(
            at,
            "min_returns_between_jaws",
            self.min_returns_between_jaws as usize,
            1,
            10_000_000,
        );
        p.count(at, "max_points_per_scan", self.max_points_per_scan, 1000, 10_000_000);
        p.count(at, "max_returns", self.max_returns, 10_000, 100_000_000);
        p.count(at, "max_scans", self.max_scans as usize, 10, 1_000_000);
        if self.max_scans < self.min_scans {
            p.add(
                field(at, "max_scans"),
                format!(
                    "must be at least min_scans ({}), found {}",
                    self.min_scans, self.max_scans
                ),
            );
        }
        if !(1_000_000..=60_000_000_000).contains(&self.max_joint_gap_ns) {
            p.add(
                field(at, "max_joint_gap_ns"),
                format!("must lie in 1 ms..60 s, found {} ns", self.max_joint_gap_ns),
            );
        }
        if !(1..=100_000_000).contains(&self.min_joint_interval_ns)
            || self.min_joint_interval_ns >= self.max_joint_gap_ns
        {
            p.add(
                field(at, "min_joint_interval_ns"),
                format!(
                    "must lie in 1 ns..100 ms and below max_joint_gap_ns, found {} ns",
                    self.min_joint_interval_ns
                ),
            );
        }
        p.length(at, "joint_range_margin", self.joint_range_margin, 0.0, 1.0);
    }
}

/// The star-shaped surface fit that closes the stone.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReconstructParams {
    /// Icosphere subdivisions: 3 gives 642 vertices and 1280 faces (default 3).
    pub subdivisions: u32,
    /// Points within this angle of a direction fit its plane, deg (default 7).
    pub window_deg: f64,
    /// Fewest points for a direction to count as seen (default 12).
    pub min_points_per_direction: usize,
    /// Fewest points in the stone's cluster at all (default 2000).
    pub min_points: usize,
    /// Points closer than this are one cluster (the stone), m (default 0.08).
    pub cluster_tolerance: f64,
    /// Points are thinned to the mean of each voxel this size (weighted by their count), m
    /// (default 0.015).
    pub voxel: f64,
    /// The largest share of the sphere of directions (by solid angle) that may be unseen and
    /// not explained by the jaws before the scan counts as not closed (default 0.15).
    pub max_unseen_fraction: f64,
    /// Passes that move the centre to the fitted mesh's centroid and fit again (default 2).
    pub recentre_passes: usize,
    /// Unseen directions whose ray meets a jaw within this many mean radii are in its shadow,
    /// not a hole in the scan (default 1.6).
    pub bound_shadow: f64,
    /// Passes that move the fitted vertices until the mesh's flat triangles, not only its
    /// vertices, pass through the middle of the returns (default 3; 0 leaves the triangles
    /// inscribed, the model too small).
    pub surface_passes: usize,
    /// How unseen directions are filled (default `thin_plate`; `membrane` spans gaps flat).
    pub fill: UnseenFill,
    /// Weigh each return by 1/r² from the centre in a direction's fit (default false: it pulls
    /// the fit inside the surface; kept to compare).
    pub inverse_square_range_weight: bool,
}

/// How the surface is continued over directions nobody saw.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum UnseenFill {
    /// Biharmonic: keeps the seen rim's slope and curvature.
    #[default]
    ThinPlate,
    /// Harmonic: spans the gap like a soap film.
    Membrane,
}

impl Default for ReconstructParams {
    fn default() -> Self {
        Self {
            subdivisions: 3,
            window_deg: 7.0,
            min_points_per_direction: 12,
            min_points: 2000,
            cluster_tolerance: 0.08,
            voxel: 0.015,
            max_unseen_fraction: 0.15,
            recentre_passes: 2,
            bound_shadow: 1.6,
            surface_passes: 3,
            fill: UnseenFill::ThinPlate,
            inverse_square_range_weight: false,
        }
    }
}

impl Check for ReconstructParams {
    fn check(&self, at: &str, p: &mut Problems) {
        p.count(at, "subdivisions", self.subdivisions as usize, 1, 5);
        p.length(at, "window_deg", self.window_deg, 0.5, 45.0);
        p.count(at, "min_points_per_direction", self.min_points_per_direction, 3, 10_000);
        p.count(at, "min_points", self.min_points, 10, 10_000_000);
        p.length(at, "cluster_tolerance", self.cluster_tolerance, 0.005, 1.0);
        p.length(at, "voxel", self.voxel, 0.001, 0.5);
        p.length(at, "max_unseen_fraction", self.max_unseen_fraction, 0.0, 1.0);
        p.count(at, "recentre_passes", self.recentre_passes, 0, 10);
        p.length(at, "bound_shadow", self.bound_shadow, 0.0, 10.0);
        p.count(at, "surface_passes", self.surface_passes, 0, 20);
    }
}

/// The stone model from its closed mesh: faces, edges, descriptors, convex parts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelParams {
    /// A triangle joins a face region while its normal stays within this of the region's
    /// mean, deg (default 22).
    pub face_normal_deviation_deg: f64,
    /// Regions smaller than this share of the surface merge into their most similar
    /// neighbour (default 0.01).
    pub min_face_area_fraction: f64,
    /// Surface samples for the descriptors, this far apart, m (default 0.025).
    pub descriptor_spacing: f64,
    /// The FPFH support radius, m (default 0.12).
    pub descriptor_radius: f64,
    /// V-HACD voxel resolution (default 32).
    pub decomposition_resolution: u32,
    /// Most convex parts of the decomposition (default 8).
    pub max_convex_parts: u32,
}

impl Default for ModelParams {
    fn default() -> Self {
        Self {
            face_normal_deviation_deg: 22.0,
            min_face_area_fraction: 0.01,
            descriptor_spacing: 0.025,
            descriptor_radius: 0.12,
            decomposition_resolution: 32,
            max_convex_parts: 8,
        }
    }
}

impl Check for ModelParams {
    fn check(&self, at: &str, p: &mut Problems) {
        p.length(
            at,
            "face_normal_deviation_deg",
            self.face_normal_deviation_deg,
            1.0,
            90.0,
        );
        p.length(at, "min_face_area_fraction", self.min_face_area_fraction, 0.0, 0.5);
        p.length(at, "descriptor_spacing", self.descriptor_spacing, 0.005, 0.5);
        p.length(at, "descriptor_radius", self.descriptor_radius, 0.01, 2.0);
        p.count(
            at,
            "decomposition_resolution",
            self.decomposition_resolution as usize,
            8,
            256,
        );
        p.count(at, "max_convex_parts", self.max_convex_parts as usize, 1, 64);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid() {
        MappingConfig::default().validate().unwrap();
        ScanningConfig::default().validate().unwrap();
    }

    #[test]
    fn a_bad_field_is_named_with_its_path() {
        let mut config = MappingConfig::default();
        config.mapper.map.voxel_size = f64::NAN;
        config.refine.stages = vec![0.4, -1.0];
        config.detect.cluster.max_points = 3;
        let err = config.validate().unwrap_err();
        let fields: Vec<&str> = err.problems.iter().map(|p| p.field.as_str()).collect();
        assert_eq!(
            fields,
            ["mapper.map.voxel_size", "detect.cluster.max_points", "refine.stages[1]"],
            "{err}"
        );
    }
}

// ---------------------------------------------------------------------------------------------
// Viewer.

/// `[viewer_streams]`: how often the viewer records each stream, in site time. The machine and
/// mapping publish far faster than anyone watches (both LiDARs at 10 Hz, poses at 200 Hz, the map
/// every 2 s): recorded whole, a demo writes about 2 MB/s. Messages between two recorded ones
/// are counted and skipped; alerts, rejections, the mission's state, operator commands, stone
/// models and plans are always recorded.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ViewerStreamParams {
    /// One LiDAR scan per sensor per this period, s (default 10; 0 records every scan).
    pub lidar_period_s: f64,
    /// Every n-th point of a recorded LiDAR scan (default 8; 1 keeps them all).
    pub lidar_point_stride: usize,
    /// One pose per frame (cabin, gripper, the machine's links) per this period, s (default 0.2).
    pub pose_period_s: f64,
    /// One dense map per this period, s (default 60): the map is the largest message.
    pub map_period_s: f64,
    /// The recorded map thinned to one point (the centroid) per cube of this edge, m (default
    /// 0.2; 0 keeps mapping's every point, 5 cm apart).
    pub map_voxel_m: f64,
    /// One set of stone detections per this period, s (default 2).
    pub detections_period_s: f64,
    /// One elevation grid per this period, s (default 120).
    pub elevation_period_s: f64,
}

impl Default for ViewerStreamParams {
    fn default() -> Self {
        Self {
            lidar_period_s: 10.0,
            lidar_point_stride: 8,
            pose_period_s: 0.2,
            map_period_s: 60.0,
            map_voxel_m: 0.2,
            detections_period_s: 2.0,
            elevation_period_s: 120.0,
        }
    }
}

impl Check for ViewerStreamParams {
    fn check(&self, at: &str, p: &mut Problems) {
        p.length(at, "lidar_period_s", self.lidar_period_s, 0.0, 3600.0);
        p.count(at, "lidar_point_stride", self.lidar_point_stride, 1, 1000);
        p.length(at, "pose_period_s", self.pose_period_s, 0.0, 3600.0);
        p.length(at, "map_period_s", self.map_period_s, 0.0, 3600.0);
        p.length(at, "map_voxel_m", self.map_voxel_m, 0.0, 10.0);
        p.length(at, "detections_period_s", self.detections_period_s, 0.0, 3600.0);
        p.length(at, "elevation_period_s", self.elevation_period_s, 0.0, 3600.0);
    }
}
