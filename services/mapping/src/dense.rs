//! The dense map: cells (5 cm by default) each holding the mean of every return in it, which is
//! what is published, segmented and used to refine stone poses (averaging beats the range noise
//! down). It is bounded by dropping cells far from the machine, and it forgets what has gone:
//! a cell that new scans see past (`carve`) several times with no return in between is removed,
//! so that a stone picked up leaves no ghost.
//!
//! Cells are kept in blocks of 8³, each block's cells contiguous with their means in `f32` from
//! the block's corner: carving tests every cell in view on every scan, and this way it skips the
//! blocks outside the sensor's field of view whole and reads little memory for the rest.

use cairn_geometry::grid::{VoxelHashMap, VoxelKey, voxel_key};
use nalgebra::{Isometry3, Matrix3, Point3, Vector3};

use crate::carve::{CarveParams, CarveReport, RangeImage, Sight};

/// Cells along a block's edge (a power of two).
const EDGE_SHIFT: i32 = 3;
const EDGE: i32 = 1 << EDGE_SHIFT;
const CELLS_PER_BLOCK: usize = (EDGE * EDGE * EDGE) as usize;

#[derive(Debug, Clone, Copy)]
struct Cell {
    /// The mean of its returns, from the block's corner, m.
    mean: [f32; 3],
    hits: u32,
    /// Scans that saw past the cell since its last return.
    misses: u16,
    /// Its place in the block (x fastest).
    local: u16,
    /// The insertion that last hit it.
    last_insert: u32,
}

#[derive(Debug, Clone)]
struct Block {
    /// For each place in the block, 1 + its cell's index in `cells`; 0 where there is none.
    index: Box<[u16; CELLS_PER_BLOCK]>,
    cells: Vec<Cell>,
    /// The sums of the cells' returns from the block's corner, m (the means' exact source).
    sums: Vec<Vector3<f64>>,
}

impl Block {
    fn new() -> Self {
        Self {
            index: Box::new([0; CELLS_PER_BLOCK]),
            cells: Vec::new(),
            sums: Vec::new(),
        }
    }

    fn remove(&mut self, i: usize) {
        let gone = self.cells.swap_remove(i);
        self.sums.swap_remove(i);
        self.index[gone.local as usize] = 0;
        if let Some(moved) = self.cells.get(i) {
            self.index[moved.local as usize] = i as u16 + 1;
        }
    }
}

/// A cell-averaged dense map.
#[derive(Debug, Clone, Default)]
pub struct DenseMap {
    voxel: f64,
    blocks: VoxelHashMap<Block>,
    len: usize,
    /// Insertions so far.
    inserts: u32,
}

fn block_of(key: &VoxelKey) -> (VoxelKey, u16) {
    let block = [key[0] >> EDGE_SHIFT, key[1] >> EDGE_SHIFT, key[2] >> EDGE_SHIFT];
    let mask = EDGE - 1;
    let local = (key[0] & mask) | (key[1] & mask) << EDGE_SHIFT | (key[2] & mask) << (2 * EDGE_SHIFT);
    (block, local as u16)
}

impl DenseMap {
    pub fn new(voxel: f64) -> Self {
        Self {
            voxel,
            ..Self::default()
        }
    }

    /// The cell edge, m.
    pub fn voxel(&self) -> f64 {
        self.voxel
    }

    fn corner(&self, block: &VoxelKey) -> Vector3<f64> {
        let edge = self.voxel * EDGE as f64;
        Vector3::new(block[0] as f64, block[1] as f64, block[2] as f64) * edge
    }

    /// Adds one scan's returns (world frame).
    pub fn insert(&mut self, points: &[Point3<f64>]) {
        self.inserts = self.inserts.wrapping_add(1);
        for p in points {
            let (key, local) = block_of(&voxel_key(p, self.voxel));
            let corner = self.corner(&key);
            let block = self.blocks.entry(key).or_insert_with(Block::new);
            let i = match block.index[local as usize] {
                0 => {
                    block.cells.push(Cell {
                        mean: [0.0; 3],
                        hits: 0,
                        misses: 0,
                        local,
                        last_insert: 0,
                    });
                    block.sums.push(Vector3::zeros());
                    block.index[local as usize] = block.cells.len() as u16;
                    self.len += 1;
                    block.cells.len() - 1
                }
                n => n as usize - 1,
            };
            let (cell, sum) = (&mut block.cells[i], &mut block.sums[i]);
            *sum += p.coords - corner;
            cell.hits += 1;
            let mean = sum.unscale(cell.hits as f64);
            cell.mean = [mean.x as f32, mean.y as f32, mean.z as f32];
            cell.misses = 0;
            cell.last_insert = self.inserts;
        }
    }

    /// Counts a miss on every cell that the scan in `image`, taken from `world_from_sensor`, saw
    /// past, and removes the cells with `params.max_misses` of them. Cells the latest insertion
    /// hit are left alone: call it after inserting the same scan. With `params.interleave` above
    /// one, it tests only the share `turn` (modulo it) of the blocks: each sensor should take
    /// the shares in turn, so that every block is tested from every sensor.
    pub fn carve(
        &mut self,
        image: &RangeImage,
        world_from_sensor: &Isometry3<f64>,
        params: &CarveParams,
        turn: usize,
    ) -> CarveReport {
        let mut report = CarveReport::default();
        let sensor_from_world = world_from_sensor.inverse();
        let rotation: Matrix3<f32> = sensor_from_world.rotation.to_rotation_matrix().matrix().cast();
        // A cell's mean lies on the surface it saw; that surface may reach as far as the
        // cell's corners.
        let radius = (self.voxel * 3f64.sqrt() / 2.0) as f32;
        let margin = params.range_margin as f32;
        let edge = self.voxel * EDGE as f64;
        let block_radius = edge * 3f64.sqrt() / 2.0;
        let latest = self.inserts;
        let interleave = params.interleave.max(1) as u64;
        let turn = turn as u64 % interleave;
        let mut removed = 0;
        self.blocks.retain(|key, block| {
            if interleave > 1 {
                let spread = (key[0] as u64).wrapping_mul(73_856_093)
                    ^ (key[1] as u64).wrapping_mul(19_349_663)
                    ^ (key[2] as u64).wrapping_mul(83_492_791);
                if spread % interleave != turn {
                    return true;
                }
            }
            let corner = Point3::new(key[0] as f64, key[1] as f64, key[2] as f64) * edge;
            let centre = sensor_from_world * (corner + Vector3::repeat(edge / 2.0));
            if centre.coords.norm() - block_radius > params.max_range
                || !image.may_see_past(&centre, block_radius, radius as f64, params.range_margin)
            {
                return true;
            }
            let origin: Vector3<f32> = (sensor_from_world * corner).coords.cast();
            let mut i = 0;
            while i < block.cells.len() {
                let cell = &mut block.cells[i];
                if cell.last_insert != latest {
                    report.tested += 1;
                    let q = origin + rotation * Vector3::from(cell.mean);
                    match image.sight32([q.x, q.y, q.z], radius, margin) {
                        Sight::Outside => {}
                        Sight::Blocked => report.in_view += 1,
                        Sight::Past => {
                            report.in_view += 1;
                            report.missed += 1;
                            cell.misses = cell.misses.saturating_add(1);
                            if u32::from(cell.misses) >= params.max_misses {
                                let mean = corner + block.sums[i].unscale(cell.hits as f64);
                                report.removed.push((mean, cell.hits));
                                block.remove(i);
                                removed += 1;
                                continue;
                            }
                        }
                    }
                }
                i += 1;
            }
            !block.cells.is_empty()
        });
        self.len -= removed;
        report
    }

    /// Drops the cells farther than `max_distance` from `centre`.
    pub fn remove_far(&mut self, centre: &Point3<f64>, max_distance: f64) {
        let max2 = max_distance * max_distance;
        self.remove_where(|mean| (mean - centre.coords).norm_squared() > max2);
    }

    /// Drops the cells within `radius` of `centre`; returns how many.
    pub fn remove_within(&mut self, centre: &Point3<f64>, radius: f64) -> usize {
        let radius2 = radius * radius;
        self.remove_where(|mean| (mean - centre.coords).norm_squared() <= radius2)
    }

    /// Drops the cells whose mean (world frame) `doomed` says so; returns how many.
    fn remove_where(&mut self, doomed: impl Fn(&Vector3<f64>) -> bool) -> usize {
        let edge = self.voxel * EDGE as f64;
        let mut removed = 0;
        self.blocks.retain(|key, block| {
            let corner = Vector3::new(key[0] as f64, key[1] as f64, key[2] as f64) * edge;
            let mut i = 0;
            while i < block.cells.len() {
                let mean = corner + block.sums[i].unscale(block.cells[i].hits as f64);
                if doomed(&mean) {
                    block.remove(i);
                    removed += 1;
                } else {
                    i += 1;
                }
            }
            !block.cells.is_empty()
        });
        self.len -= removed;
        removed
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Each cell's mean, for cells with at least `min_hits` returns.
    pub fn points(&self, min_hits: u32) -> Vec<Point3<f64>> {
        let mask = EDGE - 1;
        let mut keyed = Vec::with_capacity(self.len);
        for (key, block) in &self.blocks {
            let corner = self.corner(key);
            for (cell, sum) in block.cells.iter().zip(&block.sums) {
                if cell.hits < min_hits {
                    continue;
                }
                let local = cell.local as i32;
                let cell_key = [
                    key[0] << EDGE_SHIFT | (local & mask),
                    key[1] << EDGE_SHIFT | (local >> EDGE_SHIFT & mask),
                    key[2] << EDGE_SHIFT | (local >> (2 * EDGE_SHIFT) & mask),
                ];
                keyed.push((cell_key, Point3::from(corner + sum.unscale(cell.hits as f64))));
            }
        }
        // Deterministic order: the hash map's is not.
        keyed.sort_unstable_by_key(|(k, _)| *k);
        keyed.into_iter().map(|(_, p)| p).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cells_average_their_returns_across_block_edges_and_signs() {
        let mut map = DenseMap::new(0.05);
        let mut points = Vec::new();
        for i in -30..30 {
            for j in -3..3 {
                let p = Point3::new(i as f64 * 0.05 + 0.01, j as f64 * 0.05 + 0.02, -0.38);
                points.push(p);
                points.push(p + Vector3::new(0.02, 0.02, 0.02));
            }
        }
        map.insert(&points);
        assert_eq!(map.len(), 360);
        let means = map.points(2);
        assert_eq!(means.len(), 360);
        // Sorted by cell, each the mean of its two returns.
        for (k, p) in means.iter().enumerate() {
            let (i, j) = ((k / 6) as i32 - 30, (k % 6) as i32 - 3);
            let expected = Point3::new(i as f64 * 0.05 + 0.02, j as f64 * 0.05 + 0.03, -0.37);
            assert!((p - expected).norm() < 1e-9, "{k}: {p} vs {expected}");
        }
        assert!(map.points(3).is_empty());
        map.remove_far(&Point3::new(1.0, 0.0, 0.0), 1.0);
        assert!(map.len() < 360 && map.len() == map.points(1).len());
        assert!(map.points(1).iter().all(|p| p.x > -0.05));
    }
}
