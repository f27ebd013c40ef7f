//! Ground and objects: RANSAC ground planes, Euclidean clustering of the rest, and an elevation
//! grid. A site is not one plane (its relief is tens of centimetres over tens of metres), so
//! the ground is fitted tile by tile; each tile's plane is local enough to be flat.

use nalgebra::{Isometry3, Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::grid::{PointGrid, VoxelHashMap, voxel_key};

/// From the site file (`cairn_site_config::params`): one definition, validated when it loads.
pub use cairn_site_config::params::{ClusterParams, GroundParams};

/// A plane n·p = d with n a unit normal pointing up.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plane {
    pub normal: Vector3<f64>,
    pub offset: f64,
}

impl Plane {
    pub fn through(a: &Point3<f64>, b: &Point3<f64>, c: &Point3<f64>) -> Option<Plane> {
        let n = (b - a).cross(&(c - a));
        let norm = n.norm();
        if norm.is_nan() || norm <= 1e-12 {
            return None;
        }
        let n = if n.z < 0.0 { -n / norm } else { n / norm };
        Some(Plane {
            normal: n,
            offset: n.dot(&a.coords),
        })
    }

    /// Signed distance, positive above.
    pub fn distance(&self, p: &Point3<f64>) -> f64 {
        self.normal.dot(&p.coords) - self.offset
    }

    /// This plane (given in frame a) in frame b; its normal keeps its side.
    pub fn in_frame(&self, b_from_a: &Isometry3<f64>) -> Plane {
        let normal = b_from_a.rotation * self.normal;
        let on_it = b_from_a * Point3::from(self.normal * self.offset);
        Plane {
            normal,
            offset: normal.dot(&on_it.coords),
        }
    }

    /// The same plane, its normal turned to the other side.
    pub fn flipped(&self) -> Plane {
        Plane {
            normal: -self.normal,
            offset: -self.offset,
        }
    }
}

/// Ground labels for `points` (true = ground) and each tile's plane, keyed by tile.
pub fn segment_ground(points: &[Point3<f64>], params: &GroundParams) -> (Vec<bool>, VoxelHashMap<Plane>) {
    let tile = |p: &Point3<f64>| {
        let k = voxel_key(p, params.tile_size);
        [k[0], k[1], 0]
    };
    let mut tiles: VoxelHashMap<Vec<usize>> = VoxelHashMap::default();
    for (i, p) in points.iter().enumerate() {
        tiles.entry(tile(p)).or_default().push(i);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(params.seed);
    let mut planes: VoxelHashMap<Plane> = VoxelHashMap::default();
    let mut keys: Vec<_> = tiles.keys().copied().collect();
    // Deterministic order, so that the seeded RANSAC gives the same planes each time.
    keys.sort_unstable();
    for key in &keys {
        if let Some(plane) = ransac_ground_plane(points, &tiles[key], params, &mut rng) {
            planes.insert(*key, plane);
        }
    }
    let labels = points
        .iter()
        .map(|p| {
            let key = tile(p);
            let plane = planes.get(&key).or_else(|| nearest_plane(&planes, key));
            plane.is_some_and(|pl| pl.distance(p) <= params.distance_threshold)
        })
        .collect();
    (labels, planes)
}

/// The ground plane under `points` taken as one patch (for a small neighbourhood).
pub fn ground_plane(points: &[Point3<f64>], params: &GroundParams) -> Option<Plane> {
    let all: Vec<usize> = (0..points.len()).collect();
    ransac_ground_plane(points, &all, params, &mut ChaCha8Rng::seed_from_u64(params.seed))
}

/// RANSAC for the ground among `members`, refined by least squares on its inliers.
fn ransac_ground_plane(
    points: &[Point3<f64>],
    members: &[usize],
    params: &GroundParams,
    rng: &mut ChaCha8Rng,
) -> Option<Plane> {
    if members.len() < params.min_tile_points.max(3) {
        return None;
    }
    let min_normal_z = params.max_slope_deg.to_radians().cos();
    let mut best: Option<(f64, Plane)> = None;
    for _ in 0..params.iterations {
        let mut pick = || &points[members[rng.random_range(0..members.len())]];
        let Some(plane) = Plane::through(pick(), pick(), pick()) else {
            continue;
        };
        if plane.normal.z < min_normal_z {
            continue;
        }
        let (mut count, mut below) = (0usize, 0.0);
        for &i in members {
            let d = plane.distance(&points[i]);
            if d.abs() <= params.distance_threshold {
                count += 1;
            } else if d < 0.0 {
                below += 1.0;
            }
        }
        // Ground is the plane with the most support, and among equals the lower one: no
        // real point lies under the ground, while a stone's top can be flat too.
        let score = count as f64 - 2.0 * below;
        if best.is_none_or(|(s, _)| score > s) {
            best = Some((score, plane));
        }
    }
    let (_, plane) = best?;
    Some(refine_plane(points, members, &plane, params.distance_threshold).unwrap_or(plane))
}

/// A least-squares plane z = ax + by + c through a tile's inliers.
fn refine_plane(points: &[Point3<f64>], members: &[usize], plane: &Plane, threshold: f64) -> Option<Plane> {
    let inliers: Vec<&Point3<f64>> = members
        .iter()
        .map(|&i| &points[i])
        .filter(|p| plane.distance(p).abs() <= threshold)
        .collect();
    if inliers.len() < 3 {
        return None;
    }
    let mut ata = nalgebra::Matrix3::zeros();
    let mut atb = Vector3::zeros();
    for p in &inliers {
        let row = Vector3::new(p.x, p.y, 1.0);
        ata += row * row.transpose();
        atb += row * p.z;
    }
    let [a, b, c] = ata.cholesky()?.solve(&atb).into();
    let n = Vector3::new(-a, -b, 1.0);
    let norm = n.norm();
    Some(Plane {
        normal: n / norm,
        offset: c / norm,
    })
}

fn nearest_plane(planes: &VoxelHashMap<Plane>, key: [i32; 3]) -> Option<&Plane> {
    planes
        .iter()
        .min_by_key(|(k, _)| (k[0] - key[0]).abs() + (k[1] - key[1]).abs())
        .map(|(_, p)| p)
}

/// Euclidean clusters of `points` (indices into it), largest first; clusters outside the size
/// bounds are left out.
pub fn euclidean_clusters(points: &[Point3<f64>], params: &ClusterParams) -> Vec<Vec<usize>> {
    let grid = PointGrid::new(points.to_vec(), params.tolerance);
    let mut seen = vec![false; points.len()];
    let mut clusters = Vec::new();
    let mut near = Vec::new();
    for start in 0..points.len() {
        if seen[start] {
            continue;
        }
        seen[start] = true;
        let mut cluster = vec![start];
        let mut next = 0;
        while next < cluster.len() {
            grid.within(&points[cluster[next]], params.tolerance, &mut near);
            for &j in &near {
                if !seen[j] {
                    seen[j] = true;
                    cluster.push(j);
                }
            }
            next += 1;
        }
        if (params.min_points..=params.max_points).contains(&cluster.len()) {
            clusters.push(cluster);
        }
    }
    clusters.sort_by_key(|c| std::cmp::Reverse(c.len()));
    clusters
}

/// The highest point per cell of a square grid, row-major from `origin` (x fastest); NaN where
/// no point fell.
#[derive(Debug, Clone, PartialEq)]
pub struct ElevationGrid {
    pub origin: [f64; 2],
    pub cell_size: f64,
    pub columns: usize,
    pub rows: usize,
    pub heights: Vec<f32>,
}

/// An elevation grid of `points` over the square `[centre ± half_size]`.
pub fn elevation_grid<'a>(
    points: impl Iterator<Item = &'a Point3<f64>>,
    centre: [f64; 2],
    half_size: f64,
    cell_size: f64,
) -> ElevationGrid {
    let cell_size = if cell_size > 0.0 && cell_size.is_finite() {
        cell_size
    } else {
        0.25
    };
    let n = ((2.0 * half_size / cell_size).ceil().max(1.0) as usize).min(4096);
    let origin = [centre[0] - half_size, centre[1] - half_size];
    let mut heights = vec![f32::NAN; n * n];
    for p in points {
        let (cx, cy) = ((p.x - origin[0]) / cell_size, (p.y - origin[1]) / cell_size);
        if !(cx >= 0.0 && cy >= 0.0 && (cx as usize) < n && (cy as usize) < n && p.z.is_finite()) {
            continue;
        }
        let h = &mut heights[cy as usize * n + cx as usize];
        if h.is_nan() || (p.z as f32) > *h {
            *h = p.z as f32;
        }
    }
    ElevationGrid {
        origin,
        cell_size,
        columns: n,
        rows: n,
        heights,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A gently rolling floor with two boxes standing on it.
    fn scene() -> (Vec<Point3<f64>>, Vec<u8>) {
        let ground = |x: f64, y: f64| 0.2 * (x / 7.0).sin() + 0.15 * (y / 5.0).cos();
        let mut points = Vec::new();
        let mut labels = Vec::new();
        for i in 0..300 {
            for j in 0..300 {
                let (x, y) = (i as f64 * 0.07 - 10.0, j as f64 * 0.07 - 10.0);
                points.push(Point3::new(
                    x,
                    y,
                    ground(x, y) + 0.01 * ((i * 13 + j * 7) % 5) as f64 - 0.02,
                ));
                labels.push(0);
            }
        }
        for (k, (cx, cy)) in [(2.0, 1.0), (2.0, 1.9)].iter().enumerate() {
            for i in 0..10 {
                for j in 0..10 {
                    for h in 1..8 {
                        let (x, y) = (cx + i as f64 * 0.05, cy + j as f64 * 0.05);
                        if i == 0 || i == 9 || j == 0 || j == 9 || h == 7 {
                            points.push(Point3::new(x, y, ground(x, y) + h as f64 * 0.06));
                            labels.push(k as u8 + 1);
                        }
                    }
                }
            }
        }
        (points, labels)
    }

    #[test]
    fn ground_is_found_on_rolling_terrain_and_objects_cluster_apart() {
        let (points, labels) = scene();
        let (ground, _) = segment_ground(&points, &GroundParams::default());
        let missed_ground = ground.iter().zip(&labels).filter(|(g, l)| **l == 0 && !**g).count();
        assert!(missed_ground < points.len() / 200, "{missed_ground} ground points left");
        let rest: Vec<usize> = (0..points.len()).filter(|&i| !ground[i]).collect();
        let rest_points: Vec<_> = rest.iter().map(|&i| points[i]).collect();
        let clusters = euclidean_clusters(
            &rest_points,
            &ClusterParams {
                tolerance: 0.15,
                min_points: 20,
                max_points: 10_000,
            },
        );
        assert_eq!(
            clusters.len(),
            2,
            "{:?}",
            clusters.iter().map(|c| c.len()).collect::<Vec<_>>()
        );
        for c in &clusters {
            let first = labels[rest[c[0]]];
            assert!(first > 0 && c.iter().all(|&i| labels[rest[i]] == first));
        }
    }

    #[test]
    fn elevation_keeps_the_highest_point_per_cell() {
        let points = [
            Point3::new(0.1, 0.1, 1.0),
            Point3::new(0.2, 0.1, 2.0),
            Point3::new(0.9, 0.9, 0.5),
            Point3::new(9.0, 0.0, 7.0),
        ];
        let grid = elevation_grid(points.iter(), [0.5, 0.5], 0.5, 0.5);
        assert_eq!((grid.columns, grid.rows), (2, 2));
        assert_eq!(grid.heights[0], 2.0);
        assert_eq!(grid.heights[3], 0.5);
        assert!(grid.heights[1].is_nan() && grid.heights[2].is_nan());
    }
}
