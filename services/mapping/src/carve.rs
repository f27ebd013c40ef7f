//! Free-space carving, the test half: one scan as a range image of its multi-beam LiDAR, and
//! the question whether the scan saw past a point of the map.
//!
//! A VLP-16's rays are dense in azimuth (0.2°) and sparse in elevation (2° between rings), so
//! most map cells lie between two rings and no ray passes through them. A cell counts as seen
//! past when every pixel of both rings around it, over its own angular extent and `column_reach`
//! pixels more either way, returned from beyond the cell's range by the margin. Taking the
//! minimum over that neighbourhood is what keeps real surfaces: at an object's silhouette some
//! neighbouring pixel returns from the object itself, and on ground seen at a grazing angle the
//! ring below returns from nearer ground. A pixel without a return (sky, out of range, the
//! machine's own links, a held stone) says nothing, so a neighbourhood with one never carves.

use nalgebra::{Isometry3, Point3};

/// From the site file (`cairn_site_config::params`): one definition, validated when it loads.
pub use cairn_site_config::params::CarveParams;

/// Windows of up to `2^LEVELS` columns are answered by two lookups.
const LEVELS: usize = 7;

/// What one scan says about a point.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sight {
    /// Not between two rings, beyond every return, or too close to tell.
    Outside,
    /// Some pixel around it returned from no farther than it (plus the margin), or not at all.
    Blocked,
    /// Every pixel around it saw past it.
    Past,
}

/// The nearest return of one scan per (ring, azimuth bin), in the sensor frame, with tables for
/// the minimum over any window of columns across each pair of neighbouring rings.
#[derive(Debug, Clone)]
pub struct RangeImage {
    rows: usize,
    columns: usize,
    min_elevation: f64,
    row_step: f64,
    column_step: f64,
    column_reach: f64,
    max_depth: f64,
    /// `pair_min[level][pair * columns + c]`: the nearest return over rings `pair` and
    /// `pair + 1` and columns `c .. c + 2^level` (wrapping), m; 0 where any pixel has none.
    pair_min: Vec<Vec<f32>>,
}

impl RangeImage {
    /// The range image of `points` (one scan, sensor frame) for the beam pattern in `params`.
    pub fn new(points: &[Point3<f64>], params: &CarveParams) -> Self {
        let rows = params.rings.max(2);
        let columns = params.azimuth_bins.max(8);
        let min_elevation = params.min_elevation_deg.to_radians();
        let row_step = (params.max_elevation_deg - params.min_elevation_deg).to_radians() / (rows - 1) as f64;
        let column_step = std::f64::consts::TAU / columns as f64;
        let mut depth = vec![0f32; rows * columns];
        let mut max_depth: f64 = 0.0;
        for p in points {
            let range = p.coords.norm();
            if !(range > 0.0) {
                continue;
            }
            let row = ((p.z / range).clamp(-1.0, 1.0).asin() - min_elevation) / row_step;
            let row = row.round();
            if !(row >= 0.0 && row < rows as f64) {
                continue;
            }
            let column = (p.y.atan2(p.x) / column_step).round().rem_euclid(columns as f64) as usize % columns;
            let pixel = &mut depth[row as usize * columns + column];
            let range32 = range as f32;
            if *pixel == 0.0 || range32 < *pixel {
                *pixel = range32;
            }
            max_depth = max_depth.max(range);
        }
        let pairs = rows - 1;
        let mut pair_min: Vec<Vec<f32>> = Vec::with_capacity(LEVELS + 1);
        pair_min.push((0..pairs * columns).map(|i| depth[i].min(depth[i + columns])).collect());
        for level in 1..=LEVELS {
            let half = 1usize << (level - 1);
            let previous = &pair_min[level - 1];
            let next = (0..pairs * columns)
                .map(|i| previous[i].min(previous[i - i % columns + (i % columns + half) % columns]))
                .collect();
            pair_min.push(next);
        }
        Self {
            rows,
            columns,
            min_elevation,
            row_step,
            column_step,
            column_reach: params.column_reach as f64,
            max_depth,
            pair_min,
        }
    }

    /// The farthest return, m.
    pub fn max_depth(&self) -> f64 {
        self.max_depth
    }

    /// The nearest return over ring pair `pair` and columns `first..=last` (may wrap; at most
    /// `2^(LEVELS+1)` of them).
    fn window_min(&self, pair: usize, first: i64, last: i64) -> f32 {
        let length = (last - first + 1).max(1) as usize;
        let level = (usize::BITS - 1 - length.leading_zeros()) as usize;
        let table = &self.pair_min[level];
        let columns = self.columns as i64;
        let base = pair * self.columns;
        let a = first.rem_euclid(columns) as usize;
        let b = (last + 1 - (1i64 << level)).rem_euclid(columns) as usize;
        table[base + a].min(table[base + b])
    }

    /// Whether this scan saw past `point` (sensor frame), which stands for a surface within
    /// `radius` of it, by at least `margin`.
    pub fn sight(&self, point: &Point3<f64>, radius: f64, margin: f64) -> Sight {
        let range = point.coords.norm();
        if !(range > 2.0 * radius) || range + margin >= self.max_depth {
            return Sight::Outside;
        }
        let angular_radius = radius / range;
        let row = ((point.z / range).clamp(-1.0, 1.0).asin() - self.min_elevation) / self.row_step;
        let reach_rows = angular_radius / self.row_step;
        let low = (row - reach_rows).floor();
        let high = (row + reach_rows).ceil().max(low + 1.0);
        if !(low >= 0.0 && high <= (self.rows - 1) as f64) {
            return Sight::Outside;
        }
        let column = point.y.atan2(point.x) / self.column_step;
        let reach_columns = angular_radius / (point.x.hypot(point.y) / range).max(1e-3) / self.column_step;
        let reach_columns = reach_columns + self.column_reach;
        if reach_columns > (1usize << LEVELS) as f64 {
            return Sight::Outside;
        }
        let first = (column - reach_columns).floor() as i64;
        let last = (column + reach_columns).ceil() as i64;
        let mut nearest = f32::INFINITY;
        for pair in low as usize..high as usize {
            nearest = nearest.min(self.window_min(pair, first, last));
        }
        if nearest <= 0.0 {
            Sight::Blocked
        } else if range + margin < nearest as f64 {
            Sight::Past
        } else {
            Sight::Blocked
        }
    }
}

/// What carving did in one scan.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CarveReport {
    /// Cells between two rings and in front of the farthest return.
    pub in_view: usize,
    /// Cells this scan saw past.
    pub missed: usize,
    /// Cells removed, with their returns: their means in the world.
    pub removed: Vec<(Point3<f64>, u32)>,
}

/// The world point as the sensor sees it, for `sight`.
pub fn in_sensor(world_from_sensor: &Isometry3<f64>, world: &Point3<f64>) -> Point3<f64> {
    world_from_sensor.inverse_transform_point(world)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A flat floor 2 m under the sensor and a 0.6 m block on it, sampled as a VLP-16 would.
    fn scan(with_block: bool) -> Vec<Point3<f64>> {
        let params = CarveParams::default();
        let mut points = Vec::new();
        for ring in 0..params.rings {
            let el = (params.min_elevation_deg + ring as f64 * 2.0).to_radians();
            for column in 0..params.azimuth_bins {
                let az = column as f64 * std::f64::consts::TAU / params.azimuth_bins as f64;
                let d = nalgebra::Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
                let mut best = f64::INFINITY;
                if d.z < 0.0 {
                    best = 2.0 / -d.z;
                }
                // The block: x in [8, 8.6], y in [-0.3, 0.3], z in [-2, -1.4].
                if with_block && d.x > 0.0 {
                    let t = 8.0 / d.x;
                    let hit = d * t;
                    if hit.y.abs() <= 0.3 && hit.z <= -1.4 && hit.z >= -2.0 && t < best {
                        best = t;
                    }
                    if d.z < 0.0 {
                        let t = 0.6 / -d.z;
                        let hit = d * t;
                        if (8.0..=8.6).contains(&hit.x) && hit.y.abs() <= 0.3 && t < best {
                            best = t;
                        }
                    }
                }
                if best < 80.0 {
                    points.push(Point3::from(d * best));
                }
            }
        }
        points
    }

    #[test]
    fn a_block_that_has_gone_is_seen_past_and_the_floor_and_a_present_block_are_not() {
        let params = CarveParams::default();
        let (with, without) = (
            RangeImage::new(&scan(true), &params),
            RangeImage::new(&scan(false), &params),
        );
        let radius = 0.05 * 3f64.sqrt() / 2.0;
        // The block's faces, as the map would hold them: the front face and the top.
        let mut block = Vec::new();
        for i in 0..12 {
            for j in 0..12 {
                let (u, v) = (i as f64 * 0.05 + 0.025, j as f64 * 0.05 + 0.025);
                block.push(Point3::new(8.0, u - 0.3, -2.0 + v));
                block.push(Point3::new(8.0 + u, v - 0.3, -1.4));
            }
        }
        let count = |image: &RangeImage, points: &[Point3<f64>], sight: Sight| {
            points
                .iter()
                .filter(|p| image.sight(p, radius, params.range_margin) == sight)
                .count()
        };
        // Present, nothing of it is seen past (least of all its silhouette).
        assert_eq!(count(&with, &block, Sight::Past), 0);
        // Gone, most of what lies between rings is (the lowest cells sit too close to the
        // floor the ring below them returns from).
        let in_view = block.len() - count(&without, &block, Sight::Outside);
        let past = count(&without, &block, Sight::Past);
        assert!(in_view > 100 && past * 2 > in_view, "{past} of {in_view}");
        // The floor is never seen past, with or without the block.
        let floor: Vec<Point3<f64>> = (0..2000)
            .map(|i| {
                let a = i as f64 * 0.0137;
                let d = 3.0 + (i % 97) as f64 * 0.4;
                Point3::new(d * a.cos(), d * a.sin(), -2.0)
            })
            .collect();
        assert_eq!(count(&without, &floor, Sight::Past), 0);
        assert_eq!(count(&with, &floor, Sight::Past), 0);
    }
}
