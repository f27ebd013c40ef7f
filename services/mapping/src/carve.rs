//! Free-space carving, the test half: one scan as a range image of its multi-beam LiDAR, and
//! the question whether the scan saw past a point of the map.
//!
//! A VLP-16's rays are dense in azimuth (0.2°) and sparse in elevation (2° between rings), so
//! most map cells lie between two rings and no ray passes through them. A cell counts as seen
//! past when every pixel of the two rings either side of it, over the cell's azimuth extent and
//! `column_reach` pixels more either way, returned from beyond the cell's range by the margin.
//! Taking the minimum over that neighbourhood is what keeps real surfaces: at an object's
//! silhouette some neighbouring pixel returns from the object itself, and on ground seen at a
//! grazing angle the ring below returns from nearer ground. A pixel without a return (sky, out
//! of range, the machine's own links, a held stone) says nothing, so a neighbourhood with one
//! never carves.
//!
//! The test runs for every map cell in view on every scan, so it is written for speed: `f32`,
//! the ring below found from a table of sines, a polynomial arctangent (its error is far below
//! a pixel, which the window's reach covers), and the minimum over any window of columns from
//! two lookups in tables of power-of-two windows.

use nalgebra::Point3;

/// From the site file (`cairn_site_config::params`): one definition, validated when it loads.
pub use cairn_site_config::params::CarveParams;

/// Windows of up to `2^(LEVELS + 1)` columns are answered by two lookups; wider ones (cells
/// nearer than about a metre) are not tested.
const LEVELS: usize = 5;
/// Bins of the table from the sine of an elevation to the ring below it.
const SINE_BINS: usize = 4096;
/// Columns per tile of the coarse image that rules out whole blocks of the map.
const TILE: usize = 32;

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
    /// Sine of each ring's elevation, ascending.
    ring_sines: Vec<f32>,
    /// For sines in `[ring_sines[0], ring_sines[rows - 1])` in `SINE_BINS` equal bins: the ring
    /// at or below the bin's start.
    ring_below: Vec<u8>,
    sine_bin: f32,
    columns_per_radian: f32,
    /// The smallest cosine of a ring's elevation: a cell's azimuth extent is at most its angular
    /// radius over it.
    min_ring_cosine: f32,
    column_reach: f32,
    max_depth: f32,
    /// `pair_min[level][pair * columns + c]`: the nearest return over rings `pair` and
    /// `pair + 1` and columns `c .. c + 2^level` (wrapping), m; 0 where any pixel has none.
    pair_min: Vec<Vec<f32>>,
    /// `tile_max[pair * tiles + t]`: the farthest of `pair_min[0]` over tile `t`'s columns.
    tile_max: Vec<f32>,
    tiles: usize,
}

/// atan2 in f32, by the f64 polynomial: its error (at most 1e-5 rad) is far below a pixel.
#[inline]
fn fast_atan2(y: f32, x: f32) -> f32 {
    cairn_geometry::angle::fast_atan2(y as f64, x as f64) as f32
}

impl RangeImage {
    /// The range image of `points` (one scan, sensor frame) for the beam pattern in `params`.
    pub fn new(points: &[Point3<f64>], params: &CarveParams) -> Self {
        let rows = params.rings.clamp(2, 256);
        let columns = params.azimuth_bins.max(8);
        let step = (params.max_elevation_deg - params.min_elevation_deg).to_radians() / (rows - 1) as f64;
        let ring_sines: Vec<f32> = (0..rows)
            .map(|k| (params.min_elevation_deg.to_radians() + k as f64 * step).sin() as f32)
            .collect();
        let sine_bin = (ring_sines[rows - 1] - ring_sines[0]) / SINE_BINS as f32;
        let mut ring_below = Vec::with_capacity(SINE_BINS);
        let mut ring = 0usize;
        for bin in 0..SINE_BINS {
            let start = ring_sines[0] + bin as f32 * sine_bin;
            while ring + 2 < rows && ring_sines[ring + 1] <= start {
                ring += 1;
            }
            ring_below.push(ring as u8);
        }
        let mut image = Self {
            rows,
            columns,
            ring_sines,
            ring_below,
            sine_bin,
            columns_per_radian: columns as f32 / std::f32::consts::TAU,
            min_ring_cosine: params
                .min_elevation_deg
                .to_radians()
                .cos()
                .min(params.max_elevation_deg.to_radians().cos()) as f32,
            column_reach: params.column_reach as f32,
            max_depth: 0.0,
            pair_min: Vec::with_capacity(LEVELS + 1),
            tile_max: Vec::new(),
            tiles: columns.div_ceil(TILE),
        };
        let mut depth = vec![0f32; rows * columns];
        // A return lies on its ring to within rounding: the nearer of the rings around it.
        let half_gap = 0.5 * (image.ring_sines[1] - image.ring_sines[0]);
        for p in points {
            let (x, y, z) = (p.x as f32, p.y as f32, p.z as f32);
            let range = (x * x + y * y + z * z).sqrt();
            if range.is_nan() || range <= 0.0 {
                continue;
            }
            let sine = z / range;
            let row = if sine < image.ring_sines[0] {
                if image.ring_sines[0] - sine > half_gap {
                    continue;
                }
                0
            } else if sine >= image.ring_sines[rows - 1] {
                if sine - image.ring_sines[rows - 1] > half_gap {
                    continue;
                }
                rows - 1
            } else {
                let below = image.ring_below_sine(sine);
                if sine - image.ring_sines[below] <= image.ring_sines[below + 1] - sine {
                    below
                } else {
                    below + 1
                }
            };
            let column =
                ((fast_atan2(y, x) * image.columns_per_radian).round() as i64).rem_euclid(columns as i64) as usize;
            let pixel = &mut depth[row * columns + column];
            if *pixel == 0.0 || range < *pixel {
                *pixel = range;
            }
            image.max_depth = image.max_depth.max(range);
        }
        let pairs = rows - 1;
        image
            .pair_min
            .push((0..pairs * columns).map(|i| depth[i].min(depth[i + columns])).collect());
        for level in 1..=LEVELS {
            let half = 1usize << (level - 1);
            let previous = &image.pair_min[level - 1];
            let mut next = Vec::with_capacity(pairs * columns);
            for pair in previous.chunks_exact(columns) {
                next.extend((0..columns).map(|c| pair[c].min(pair[(c + half) % columns])));
            }
            image.pair_min.push(next);
        }
        image.tile_max = image.pair_min[0]
            .chunks_exact(columns)
            .flat_map(|pair| pair.chunks(TILE).map(|tile| tile.iter().copied().fold(0.0, f32::max)))
            .collect();
        image
    }

    /// Whether any point within `ball_radius` of `centre` (sensor frame) may be seen past
    /// (`sight` with `radius` and `margin`): false rules out a whole block of the map at once.
    pub fn may_see_past(&self, centre: &Point3<f64>, ball_radius: f64, radius: f64, margin: f64) -> bool {
        let distance = centre.coords.norm();
        if distance - ball_radius + margin >= self.max_depth as f64 {
            return false;
        }
        // Too near to bound its angles: its points are tested one by one.
        if distance < 2.0 * ball_radius + radius {
            return true;
        }
        let elevation = (centre.z / distance).asin();
        let spread = (ball_radius / distance).asin();
        let (low, high) = (((elevation - spread).sin()) as f32, ((elevation + spread).sin()) as f32);
        let last = self.rows - 1;
        if high < self.ring_sines[0] || low >= self.ring_sines[last] {
            return false;
        }
        let pair = |sine: f32| {
            if sine < self.ring_sines[0] {
                0
            } else if sine >= self.ring_sines[last] {
                last - 1
            } else {
                self.ring_below_sine(sine)
            }
        };
        // The columns of every point's own window: the ball's azimuth spread and a point's reach.
        let cosine = self.min_ring_cosine as f64;
        let reach = ((spread + radius / (distance - ball_radius)) / cosine) * self.columns_per_radian as f64
            + self.column_reach as f64
            + 1.0;
        if reach * 2.0 >= self.columns as f64 {
            return true;
        }
        let column = fast_atan2(centre.y as f32, centre.x as f32) as f64 * self.columns_per_radian as f64;
        let columns = self.columns as i64;
        let first = ((column - reach).floor() as i64).rem_euclid(columns) as usize / TILE;
        let last_tile = ((column + reach).ceil() as i64).rem_euclid(columns) as usize / TILE;
        let span = (last_tile + self.tiles - first) % self.tiles;
        let nearest_point = (distance - ball_radius + margin) as f32;
        (pair(low)..=pair(high))
            .any(|p| (0..=span).any(|k| self.tile_max[p * self.tiles + (first + k) % self.tiles] > nearest_point))
    }

    /// The farthest return, m.
    pub fn max_depth(&self) -> f64 {
        self.max_depth as f64
    }

    /// The ring at or below `sine`, which must lie in `[ring_sines[0], ring_sines[rows - 1])`;
    /// at most `rows - 2`.
    #[inline]
    fn ring_below_sine(&self, sine: f32) -> usize {
        let bin = (((sine - self.ring_sines[0]) / self.sine_bin) as usize).min(SINE_BINS - 1);
        let mut ring = self.ring_below[bin] as usize;
        while ring + 2 < self.rows && self.ring_sines[ring + 1] <= sine {
            ring += 1;
        }
        ring
    }

    /// The nearest return over ring pair `pair` and columns `first..=last`, which may wrap
    /// once either way, at most `2^(LEVELS + 1)` of them.
    #[inline]
    fn window_min(&self, pair: usize, first: i32, last: i32) -> f32 {
        let length = (last - first + 1).max(1) as u32;
        let level = ((u32::BITS - 1 - length.leading_zeros()) as usize).min(LEVELS);
        let table = &self.pair_min[level];
        let columns = self.columns as i32;
        let wrap = |c: i32| {
            if c < 0 {
                c + columns
            } else if c >= columns {
                c - columns
            } else {
                c
            }
        };
        let base = pair * self.columns;
        let a = wrap(first) as usize;
        let b = wrap(last + 1 - (1 << level)) as usize;
        table[base + a].min(table[base + b])
    }

    /// Whether this scan saw past `point` (sensor frame), which stands for a surface within
    /// `radius` of it, by at least `margin`.
    pub fn sight(&self, point: &Point3<f64>, radius: f64, margin: f64) -> Sight {
        self.sight32(
            [point.x as f32, point.y as f32, point.z as f32],
            radius as f32,
            margin as f32,
        )
    }

    /// `sight` in `f32`, for the map's cells.
    #[inline]
    pub fn sight32(&self, [x, y, z]: [f32; 3], radius: f32, margin: f32) -> Sight {
        let range2 = x * x + y * y + z * z;
        let far = self.max_depth - margin;
        if range2.is_nan() || range2 >= far * far {
            return Sight::Outside;
        }
        let range = range2.sqrt();
        let sine = z / range;
        // The two rings either side: the one below is what protects ground seen at a grazing
        // angle (it returns from nearer ground), so it is never widened past the cell.
        if !(sine >= self.ring_sines[0] && sine < self.ring_sines[self.rows - 1]) {
            return Sight::Outside;
        }
        let below = self.ring_below_sine(sine);
        let reach = radius / (range * self.min_ring_cosine) * self.columns_per_radian + self.column_reach;
        if reach.is_nan() || reach >= (1usize << LEVELS) as f32 {
            return Sight::Outside;
        }
        // In [-columns / 2, columns / 2]: the window wraps at most once.
        let column = fast_atan2(y, x) * self.columns_per_radian;
        let nearest = self.window_min(below, (column - reach).floor() as i32, (column + reach).ceil() as i32);
        if nearest > range + margin {
            Sight::Past
        } else {
            // Includes a pixel with no return (0).
            Sight::Blocked
        }
    }
}

/// What carving did in one scan.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CarveReport {
    /// Cells tested one by one (in blocks that the scan may have seen past).
    pub tested: usize,
    /// Cells tested that lie between two rings and in front of the farthest return.
    pub in_view: usize,
    /// Cells this scan saw past.
    pub missed: usize,
    /// Cells removed, with their returns: their means in the world.
    pub removed: Vec<(Point3<f64>, u32)>,
    /// Wall time of the pass (the range image and the tests), for the benchmark.
    pub elapsed: std::time::Duration,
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
    fn the_polynomial_arctangent_is_far_within_a_pixel() {
        for i in 0..10_000 {
            let a = i as f64 * 0.000_628_3 - std::f64::consts::PI;
            let (y, x) = (a.sin() * (1.0 + i as f64 * 0.01), a.cos() * (1.0 + i as f64 * 0.01));
            let error = (fast_atan2(y as f32, x as f32) as f64 - y.atan2(x)).abs();
            assert!(error < 0.01 * std::f64::consts::TAU / 1800.0, "{a}: {error}");
        }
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

    #[test]
    fn a_ball_ruled_out_holds_no_point_that_is_seen_past() {
        let params = CarveParams::default();
        let radius = 0.05 * 3f64.sqrt() / 2.0;
        let ball = 0.4 * 3f64.sqrt() / 2.0;
        let mut ruled_out = 0;
        for image in [
            RangeImage::new(&scan(true), &params),
            RangeImage::new(&scan(false), &params),
        ] {
            for i in 0..400 {
                let a = i as f64 * 0.37;
                let d = 1.5 + (i % 37) as f64 * 0.5;
                let centre = Point3::new(d * a.cos(), d * a.sin(), -2.0 + (i % 7) as f64 * 0.2);
                if image.may_see_past(&centre, ball, radius, params.range_margin) {
                    continue;
                }
                ruled_out += 1;
                for j in 0..200 {
                    let u =
                        nalgebra::Vector3::new((j as f64 * 1.3).sin(), (j as f64 * 2.1).cos(), (j as f64 * 0.7).sin());
                    let p = centre + u.normalize() * ball * ((j % 10) as f64 / 10.0);
                    assert_ne!(
                        image.sight(&p, radius, params.range_margin),
                        Sight::Past,
                        "{centre} {p}"
                    );
                }
            }
        }
        assert!(ruled_out > 100, "{ruled_out}");
    }
}
