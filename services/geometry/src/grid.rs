//! A uniform hash grid over points: nearest-neighbour and radius queries, voxel downsampling,
//! and normals by local PCA. Clouds here are tens of thousands of points and queries are
//! short-range, where a hash grid beats a tree and needs no balancing.

use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};

use nalgebra::{Matrix3, Point3, SymmetricEigen, Vector3};

/// A voxel's integer coordinates.
pub type VoxelKey = [i32; 3];

/// The voxel of `p` for cells of `cell` metres.
pub fn voxel_key(p: &Point3<f64>, cell: f64) -> VoxelKey {
    [
        (p.x / cell).floor() as i32,
        (p.y / cell).floor() as i32,
        (p.z / cell).floor() as i32,
    ]
}

/// A multiply-xor hasher for voxel keys: std's SipHash costs more than the lookups it guards.
#[derive(Default, Clone, Copy)]
pub struct VoxelHasher(u64);

impl Hasher for VoxelHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.write_u8(b);
        }
    }
    fn write_u8(&mut self, i: u8) {
        self.write_u64(i as u64);
    }
    fn write_i32(&mut self, i: i32) {
        self.write_u64(i as u32 as u64);
    }
    fn write_u64(&mut self, i: u64) {
        self.0 = (self.0.rotate_left(5) ^ i).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
    }
    fn write_usize(&mut self, i: usize) {
        self.write_u64(i as u64);
    }
}

pub type VoxelHashMap<V> = HashMap<VoxelKey, V, BuildHasherDefault<VoxelHasher>>;

/// Points bucketed by voxel, for queries around a location.
#[derive(Debug, Clone)]
pub struct PointGrid {
    cell: f64,
    points: Vec<Point3<f64>>,
    cells: VoxelHashMap<Vec<u32>>,
}

impl PointGrid {
    /// A grid over `points`; `cell` should be about the usual query radius.
    pub fn new(points: Vec<Point3<f64>>, cell: f64) -> Self {
        let cell = if cell.is_finite() && cell > 0.0 { cell } else { 1.0 };
        let mut cells: VoxelHashMap<Vec<u32>> = VoxelHashMap::default();
        for (i, p) in points.iter().enumerate() {
            cells.entry(voxel_key(p, cell)).or_default().push(i as u32);
        }
        Self { cell, points, cells }
    }

    pub fn points(&self) -> &[Point3<f64>] {
        &self.points
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    pub fn cell(&self) -> f64 {
        self.cell
    }

    fn for_each_candidate(&self, q: &Point3<f64>, radius: f64, mut f: impl FnMut(usize)) {
        let reach = (radius / self.cell).ceil().max(0.0) as i32;
        let [kx, ky, kz] = voxel_key(q, self.cell);
        for dx in -reach..=reach {
            for dy in -reach..=reach {
                for dz in -reach..=reach {
                    if let Some(bucket) = self.cells.get(&[kx + dx, ky + dy, kz + dz]) {
                        bucket.iter().for_each(|&i| f(i as usize));
                    }
                }
            }
        }
    }

    /// The nearest point within `max_distance` of `q`: its index and distance.
    pub fn nearest(&self, q: &Point3<f64>, max_distance: f64) -> Option<(usize, f64)> {
        let mut best: Option<(usize, f64)> = None;
        let limit = max_distance * max_distance;
        self.for_each_candidate(q, max_distance, |i| {
            let d = (self.points[i] - q).norm_squared();
            if d <= limit && best.is_none_or(|(_, b)| d < b) {
                best = Some((i, d));
            }
        });
        best.map(|(i, d)| (i, d.sqrt()))
    }

    /// Indices of every point within `radius` of `q`, into `out` (cleared first).
    pub fn within(&self, q: &Point3<f64>, radius: f64, out: &mut Vec<usize>) {
        out.clear();
        let limit = radius * radius;
        self.for_each_candidate(q, radius, |i| {
            if (self.points[i] - q).norm_squared() <= limit {
                out.push(i);
            }
        });
    }

    /// The points inside the axis-aligned box from `lo` to `hi` (bounds included), in `out`
    /// (cleared first). Only the cells the box overlaps are looked up: for a long thin box
    /// (a jaw plate, a stick) far fewer than a sphere round it spans.
    pub fn within_box(&self, lo: &Point3<f64>, hi: &Point3<f64>, out: &mut Vec<usize>) {
        out.clear();
        // NaN bounds fail every comparison: such a box holds nothing.
        let inside =
            |p: &Point3<f64>| p.x >= lo.x && p.y >= lo.y && p.z >= lo.z && p.x <= hi.x && p.y <= hi.y && p.z <= hi.z;
        let ([x0, y0, z0], [x1, y1, z1]) = (voxel_key(lo, self.cell), voxel_key(hi, self.cell));
        let span = |a: i32, b: i32| (i64::from(b) - i64::from(a) + 1).max(0);
        // A box over more cells than hold points (a huge or infinite one): every point, once.
        if span(x0, x1).saturating_mul(span(y0, y1)).saturating_mul(span(z0, z1)) > self.cells.len() as i64 {
            out.extend((0..self.points.len()).filter(|&i| inside(&self.points[i])));
            return;
        }
        for x in x0..=x1 {
            for y in y0..=y1 {
                for z in z0..=z1 {
                    if let Some(bucket) = self.cells.get(&[x, y, z]) {
                        out.extend(bucket.iter().map(|&i| i as usize).filter(|&i| inside(&self.points[i])));
                    }
                }
            }
        }
    }
}

/// One point per occupied voxel (the centroid of its points), in first-seen voxel order.
pub fn voxel_downsample(points: &[Point3<f64>], voxel: f64) -> Vec<Point3<f64>> {
    voxel_means(points, voxel).into_iter().map(|(p, _)| p).collect()
}

/// Each occupied voxel's centroid and how many points it holds, in first-seen voxel order.
pub fn voxel_means(points: &[Point3<f64>], voxel: f64) -> Vec<(Point3<f64>, u32)> {
    let mut order = Vec::new();
    let mut sums: VoxelHashMap<(Vector3<f64>, u32)> = VoxelHashMap::default();
    for p in points {
        let key = voxel_key(p, voxel);
        let entry = sums.entry(key).or_insert_with(|| {
            order.push(key);
            (Vector3::zeros(), 0)
        });
        entry.0 += p.coords;
        entry.1 += 1;
    }
    order
        .iter()
        .filter_map(|k| sums.get(k))
        .map(|(sum, n)| (Point3::from(sum / *n as f64), *n))
        .collect()
}

/// The covariance of some points about their mean, and the mean.
pub fn covariance<'a>(points: impl Iterator<Item = &'a Point3<f64>>) -> Option<(Point3<f64>, Matrix3<f64>)> {
    let mut n = 0usize;
    let mut sum = Vector3::zeros();
    let mut outer = Matrix3::zeros();
    for p in points {
        n += 1;
        sum += p.coords;
        outer += p.coords * p.coords.transpose();
    }
    if n == 0 {
        return None;
    }
    let mean = sum / n as f64;
    Some((Point3::from(mean), outer / n as f64 - mean * mean.transpose()))
}

/// A plane fitted by PCA: the unit normal (smallest principal axis) and how flat the points are
/// (smallest eigenvalue over the sum, 0 for a perfect plane, 1/3 for an isotropic blob).
pub fn plane_normal(cov: &Matrix3<f64>) -> Option<(Vector3<f64>, f64)> {
    let eig = SymmetricEigen::new(*cov);
    let (i, &smallest) = eig.eigenvalues.iter().enumerate().min_by(|a, b| a.1.total_cmp(b.1))?;
    let total = eig.eigenvalues.sum();
    if total.is_nan() || total <= 0.0 {
        return None;
    }
    let n = eig.eigenvectors.column(i).into_owned();
    let norm = n.norm();
    (norm > 0.0).then(|| (n / norm, smallest.max(0.0) / total))
}

/// Normals of every point from its neighbours within `radius` (at least `min_neighbours`, else
/// `None`), turned to face `viewpoint` when given.
pub fn estimate_normals(
    grid: &PointGrid,
    radius: f64,
    min_neighbours: usize,
    viewpoint: Option<&Point3<f64>>,
) -> Vec<Option<Vector3<f64>>> {
    let mut near = Vec::new();
    grid.points()
        .iter()
        .map(|p| {
            grid.within(p, radius, &mut near);
            if near.len() < min_neighbours.max(3) {
                return None;
            }
            let (_, cov) = covariance(near.iter().map(|&i| &grid.points()[i]))?;
            let (n, _) = plane_normal(&cov)?;
            Some(match viewpoint {
                Some(v) if n.dot(&(v - p)) < 0.0 => -n,
                _ => n,
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lattice(n: i32, step: f64) -> Vec<Point3<f64>> {
        let mut v = Vec::new();
        for x in 0..n {
            for y in 0..n {
                v.push(Point3::new(
                    x as f64 * step,
                    y as f64 * step,
                    0.01 * ((x * 7 + y * 3) % 5) as f64,
                ));
            }
        }
        v
    }

    #[test]
    fn within_box_matches_brute_force_and_survives_huge_and_nan_boxes() {
        let points = lattice(30, 0.07);
        let grid = PointGrid::new(points.clone(), 0.1);
        let mut out = Vec::new();
        let brute = |lo: &Point3<f64>, hi: &Point3<f64>| -> Vec<usize> {
            (0..points.len())
                .filter(|&i| {
                    let p = &points[i];
                    (0..3).all(|k| p[k] >= lo[k] && p[k] <= hi[k])
                })
                .collect()
        };
        for (lo, hi) in [
            (Point3::new(0.3, 0.2, -0.1), Point3::new(0.9, 0.45, 0.02)),
            (Point3::new(-1.0, -1.0, -1.0), Point3::new(0.05, 3.0, 1.0)),
            (Point3::new(0.5, 0.5, 0.5), Point3::new(0.4, 0.6, 0.6)),
            (
                Point3::new(f64::NEG_INFINITY, 0.5, -1.0),
                Point3::new(f64::INFINITY, 0.8, 1.0),
            ),
        ] {
            grid.within_box(&lo, &hi, &mut out);
            out.sort_unstable();
            assert_eq!(out, brute(&lo, &hi), "{lo:?}..{hi:?}");
        }
        grid.within_box(&Point3::new(f64::NAN, 0.0, 0.0), &Point3::new(1.0, 1.0, 1.0), &mut out);
        assert!(out.is_empty());
    }

    #[test]
    fn nearest_and_within_match_brute_force() {
        let points = lattice(30, 0.07);
        let grid = PointGrid::new(points.clone(), 0.2);
        let mut out = Vec::new();
        for q in [
            Point3::new(0.5, 0.5, 0.1),
            Point3::new(1.9, 0.03, -0.2),
            Point3::new(-0.4, 1.0, 0.0),
        ] {
            let brute = points
                .iter()
                .enumerate()
                .map(|(i, p)| (i, (p - q).norm()))
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .unwrap();
            match grid.nearest(&q, 0.5) {
                Some((i, d)) => assert!((d - brute.1).abs() < 1e-12 && (points[i] - q).norm() == d),
                None => assert!(brute.1 > 0.5),
            }
            grid.within(&q, 0.3, &mut out);
            let mut expect: Vec<usize> = (0..points.len()).filter(|&i| (points[i] - q).norm() <= 0.3).collect();
            out.sort();
            expect.sort();
            assert_eq!(out, expect);
        }
    }

    #[test]
    fn downsampling_keeps_one_point_per_voxel() {
        let points = lattice(20, 0.05);
        let down = voxel_downsample(&points, 0.2);
        assert_eq!(down.len(), 25);
    }

    #[test]
    fn normals_of_a_plane_face_the_viewpoint() {
        let points: Vec<_> = lattice(20, 0.05)
            .into_iter()
            .map(|p| Point3::new(p.x, p.y, 0.3 * p.x))
            .collect();
        let grid = PointGrid::new(points, 0.15);
        let expect = Vector3::new(-0.3, 0.0, 1.0).normalize();
        for n in estimate_normals(&grid, 0.15, 5, Some(&Point3::new(0.5, 0.5, 10.0))) {
            let n = n.unwrap();
            assert!(n.dot(&expect) > 0.999, "{n:?}");
        }
    }
}
