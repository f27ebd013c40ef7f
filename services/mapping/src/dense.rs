//! The dense map: cells (5 cm by default) each holding the mean of every return in it, which is
//! what is published, segmented and used to refine stone poses (averaging beats the range noise
//! down). It is bounded by dropping cells far from the machine, and it forgets what has gone:
//! a cell that new scans see past (`carve`) several times with no return in between is removed,
//! so that a stone picked up leaves no ghost.

use cairn_geometry::grid::{VoxelHashMap, voxel_key};
use nalgebra::{Isometry3, Point3, Vector3};

use crate::carve::{CarveParams, CarveReport, RangeImage, Sight};

#[derive(Debug, Clone, Copy)]
struct Cell {
    sum: Vector3<f64>,
    hits: u32,
    /// Scans that saw past the cell since its last return.
    misses: u32,
    /// The insertion that last hit it.
    last_insert: u32,
}

impl Cell {
    fn mean(&self) -> Point3<f64> {
        Point3::from(self.sum.unscale(self.hits as f64))
    }
}

/// A cell-averaged dense map.
#[derive(Debug, Clone, Default)]
pub struct DenseMap {
    voxel: f64,
    cells: VoxelHashMap<Cell>,
    /// Insertions so far.
    inserts: u32,
}

impl DenseMap {
    pub fn new(voxel: f64) -> Self {
        Self {
            voxel,
            cells: VoxelHashMap::default(),
            inserts: 0,
        }
    }

    /// The cell edge, m.
    pub fn voxel(&self) -> f64 {
        self.voxel
    }

    /// Adds one scan's returns (world frame).
    pub fn insert(&mut self, points: &[Point3<f64>]) {
        self.inserts = self.inserts.wrapping_add(1);
        for p in points {
            let cell = self.cells.entry(voxel_key(p, self.voxel)).or_insert(Cell {
                sum: Vector3::zeros(),
                hits: 0,
                misses: 0,
                last_insert: 0,
            });
            cell.sum += p.coords;
            cell.hits += 1;
            cell.misses = 0;
            cell.last_insert = self.inserts;
        }
    }

    /// Counts a miss on every cell that the scan in `image`, taken from `world_from_sensor`, saw
    /// past, and removes the cells with `params.max_misses` of them. Cells the latest insertion
    /// hit are left alone: call it after inserting the same scan.
    pub fn carve(
        &mut self,
        image: &RangeImage,
        world_from_sensor: &Isometry3<f64>,
        params: &CarveParams,
    ) -> CarveReport {
        let mut report = CarveReport::default();
        let sensor_from_world = world_from_sensor.inverse();
        // A cell's mean lies on the surface it saw; that surface may reach as far as the
        // cell's corners.
        let radius = self.voxel * 3f64.sqrt() / 2.0;
        let latest = self.inserts;
        self.cells.retain(|_, cell| {
            if cell.last_insert == latest {
                return true;
            }
            let mean = cell.mean();
            match image.sight(&(sensor_from_world * mean), radius, params.range_margin) {
                Sight::Outside => true,
                Sight::Blocked => {
                    report.in_view += 1;
                    true
                }
                Sight::Past => {
                    report.in_view += 1;
                    report.missed += 1;
                    cell.misses += 1;
                    let keep = cell.misses < params.max_misses;
                    if !keep {
                        report.removed.push((mean, cell.hits));
                    }
                    keep
                }
            }
        });
        report
    }

    pub fn remove_far(&mut self, center: &Point3<f64>, max_distance: f64) {
        let max2 = max_distance * max_distance;
        self.cells
            .retain(|_, cell| (cell.mean() - center).norm_squared() <= max2);
    }

    pub fn len(&self) -> usize {
        self.cells.len()
    }

    pub fn is_empty(&self) -> bool {
        self.cells.is_empty()
    }

    /// Each cell's mean, for cells with at least `min_hits` returns.
    pub fn points(&self, min_hits: u32) -> Vec<Point3<f64>> {
        let mut keyed: Vec<_> = self
            .cells
            .iter()
            .filter(|(_, cell)| cell.hits >= min_hits)
            .map(|(k, cell)| (*k, cell.mean()))
            .collect();
        // Deterministic order: the hash map's is not.
        keyed.sort_unstable_by_key(|(k, _)| *k);
        keyed.into_iter().map(|(_, p)| p).collect()
    }
}
