//! Mapping's outputs scored against a known truth (the twin's surfaces and poses), so that the
//! sweep test and the benchmark compute the same figures with the same code.

use cairn_geometry::grid::PointGrid;
use nalgebra::{Isometry3, Point3, Translation3, Unit, UnitQuaternion, Vector3};

use crate::detect::Detection;

/// A map point within this of a stone's true surface belongs to it, m.
const OWNER_DISTANCE: f64 = 0.1;
/// A map point within this of a stone's true surface sees it, m.
const SEEN_DISTANCE: f64 = 0.05;
/// A stone seen by fewer map points than this cannot be asked to be found.
const MIN_SEEN: usize = 20;
/// A detection whose points are at least this share one stone's does not merge stones.
const MIN_PURITY: f64 = 0.9;

/// One true stone: its id and its surface, densely sampled in the world frame.
#[derive(Debug, Clone, Copy)]
pub struct TrueStone<'a> {
    pub id: &'a str,
    pub surface: &'a PointGrid,
}

/// How the detections cover one true stone.
#[derive(Debug, Clone, PartialEq)]
pub struct StoneCover {
    pub id: String,
    /// No other stone within the clearance of its surface.
    pub isolated: bool,
    /// Map points on its surface.
    pub seen: usize,
    /// Detections whose points are mostly on it.
    pub detections: usize,
}

impl StoneCover {
    /// Isolated and seen well enough to be found.
    pub fn findable(&self) -> bool {
        self.isolated && self.seen >= MIN_SEEN
    }
}

/// The detections against the truth.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct DetectionScore {
    pub stones: Vec<StoneCover>,
    /// Detections mostly on no stone.
    pub phantoms: usize,
    /// Detections mostly on one stone but with more than a tenth of their points on others.
    pub merged: usize,
}

impl DetectionScore {
    /// Stones isolated by the clearance and seen.
    pub fn findable(&self) -> usize {
        self.stones.iter().filter(|s| s.findable()).count()
    }

    /// Of those, the stones found as exactly one detection.
    pub fn found_once(&self) -> usize {
        self.stones.iter().filter(|s| s.findable() && s.detections == 1).count()
    }
}

/// Scores `detections` (from `map`) against `stones`; a stone is isolated when no other's
/// surface comes within `clearance` (m) of its own.
pub fn score_detections(
    detections: &[Detection],
    map: &[Point3<f64>],
    stones: &[TrueStone],
    clearance: f64,
) -> DetectionScore {
    let owner = |p: &Point3<f64>| (0..stones.len()).find(|&i| stones[i].surface.nearest(p, OWNER_DISTANCE).is_some());
    let mut covering = vec![0usize; stones.len()];
    let (mut phantoms, mut merged) = (0, 0);
    for detection in detections {
        let mut votes = vec![0usize; stones.len()];
        for p in &detection.points {
            if let Some(i) = owner(p) {
                votes[i] += 1;
            }
        }
        let on_stones: usize = votes.iter().sum();
        match votes.iter().enumerate().max_by_key(|(_, v)| **v) {
            Some((i, &v)) if v * 2 > detection.points.len() => {
                covering[i] += 1;
                if (v as f64) < MIN_PURITY * on_stones as f64 {
                    merged += 1;
                }
            }
            _ => phantoms += 1,
        }
    }
    let covers = stones
        .iter()
        .enumerate()
        .map(|(i, stone)| {
            let crowded = stones.iter().enumerate().any(|(j, other)| {
                // Every tenth surface sample is dense enough at the sampling the truth uses.
                j != i
                    && stone
                        .surface
                        .points()
                        .iter()
                        .step_by(10)
                        .any(|p| other.surface.nearest(p, clearance).is_some())
            });
            StoneCover {
                id: stone.id.to_string(),
                isolated: !crowded,
                seen: map
                    .iter()
                    .filter(|p| stone.surface.nearest(p, SEEN_DISTANCE).is_some())
                    .count(),
                detections: covering[i],
            }
        })
        .collect();
    DetectionScore {
        stones: covers,
        phantoms,
        merged,
    }
}

/// The benchmark's and the test's starting guess for stone `k`: 20 cm and 15° off its true
/// pose, in a different direction for each stone.
pub fn perturbed_start(world_from_stone: &Isometry3<f64>, k: usize) -> Isometry3<f64> {
    let a = k as f64 * 2.4;
    let offset = Vector3::new(a.cos(), a.sin(), 0.5).normalize() * 0.2;
    let axis = Unit::new_normalize(Vector3::new((a * 1.7).sin(), (a * 0.9).cos(), 0.6));
    Isometry3::from_parts(
        Translation3::from(world_from_stone.translation.vector + offset),
        UnitQuaternion::from_axis_angle(&axis, 15f64.to_radians()) * world_from_stone.rotation,
    )
}

/// Position (m) and rotation (degrees) error of `estimate` against `truth`.
pub fn pose_error(estimate: &Isometry3<f64>, truth: &Isometry3<f64>) -> (f64, f64) {
    (
        (estimate.translation.vector - truth.translation.vector).norm(),
        estimate.rotation.angle_to(&truth.rotation).to_degrees(),
    )
}
