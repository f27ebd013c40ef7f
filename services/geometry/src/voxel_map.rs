//! The local map for scan registration, in the style of KISS-ICP: points in a voxel hash map,
//! at most a fixed number per voxel and a minimum spacing between them, voxels beyond a range
//! from the machine dropped. Memory is bounded by the range and the per-voxel cap, however long
//! the machine runs. Each voxel keeps a plane fitted to its points, for point-to-plane ICP.

use nalgebra::{Point3, Vector3};

use crate::grid::{VoxelHashMap, VoxelKey, covariance, plane_normal, voxel_key};

/// From the site file (`cairn_site_config::params`): one definition, validated when it loads.
pub use cairn_site_config::params::VoxelMapParams;

#[derive(Debug, Clone, Default)]
struct Voxel {
    points: Vec<Point3<f64>>,
    /// Unit normal and flatness, refreshed when points are added; `None` if too few points.
    plane: Option<(Vector3<f64>, f64)>,
}

/// Points of a plane fit must be at least this many; fewer fall back to point-to-point.
const MIN_PLANE_POINTS: usize = 6;
/// Flatter than this (smallest eigenvalue share) counts as a plane.
const MAX_FLATNESS: f64 = 0.08;

#[derive(Debug, Clone)]
pub struct VoxelMap {
    params: VoxelMapParams,
    voxels: VoxelHashMap<Voxel>,
    len: usize,
}

/// A map point matched to a query: the point, the normal of its voxel's plane if it has one,
/// and the distance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Correspondence {
    pub point: Point3<f64>,
    pub normal: Option<Vector3<f64>>,
    pub distance: f64,
}

impl VoxelMap {
    pub fn new(params: VoxelMapParams) -> Self {
        Self {
            params,
            voxels: VoxelHashMap::default(),
            len: 0,
        }
    }

    pub fn params(&self) -> &VoxelMapParams {
        &self.params
    }

    /// Points held.
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn voxel_count(&self) -> usize {
        self.voxels.len()
    }

    /// Adds world points, respecting the per-voxel cap and spacing; returns how many were kept.
    pub fn insert(&mut self, points: &[Point3<f64>]) -> usize {
        let (cap, spacing2) = (
            self.params.max_points_per_voxel,
            self.params.min_spacing * self.params.min_spacing,
        );
        let mut touched: Vec<VoxelKey> = Vec::new();
        let mut added = 0;
        for p in points.iter().filter(|p| p.coords.iter().all(|c| c.is_finite())) {
            let key = voxel_key(p, self.params.voxel_size);
            let voxel = self.voxels.entry(key).or_default();
            if voxel.points.len() >= cap || voxel.points.iter().any(|q| (q - p).norm_squared() < spacing2) {
                continue;
            }
            if voxel.points.len() + 1 >= MIN_PLANE_POINTS {
                touched.push(key);
            }
            voxel.points.push(*p);
            added += 1;
        }
        touched.sort_unstable();
        touched.dedup();
        for key in touched {
            if let Some(v) = self.voxels.get_mut(&key) {
                v.plane = covariance(v.points.iter()).and_then(|(_, cov)| plane_normal(&cov));
            }
        }
        self.len += added;
        added
    }

    /// Drops voxels farther than `max_distance` from `centre`.
    pub fn remove_far(&mut self, centre: &Point3<f64>) {
        let max2 = self.params.max_distance * self.params.max_distance;
        let mut removed = 0;
        self.voxels.retain(|_, v| {
            let keep = v.points.first().is_none_or(|p| (p - centre).norm_squared() <= max2);
            if !keep {
                removed += v.points.len();
            }
            keep
        });
        self.len -= removed;
    }

    /// The nearest map point to `q` within `max_distance` (exact up to two voxels), with its
    /// voxel's plane normal if the voxel is flat.
    pub fn nearest(&self, q: &Point3<f64>, max_distance: f64) -> Option<Correspondence> {
        let size = self.params.voxel_size;
        let key = voxel_key(q, size);
        let mut best: Option<(f64, Point3<f64>, &Voxel)> = None;
        let mut visit = |offset: [i32; 3]| {
            let Some(v) = self
                .voxels
                .get(&[key[0] + offset[0], key[1] + offset[1], key[2] + offset[2]])
            else {
                return;
            };
            for p in &v.points {
                let d = (p - q).norm_squared();
                if best.is_none_or(|(b, _, _)| d < b) {
                    best = Some((d, *p, v));
                }
            }
        };
        if max_distance <= size / 2.0 {
            // Within half a voxel, only the 2×2×2 block on q's side of its voxel can hold a
            // match: an exact search at 8 lookups instead of 27.
            let side = |axis: usize| {
                if q[axis] / size - key[axis] as f64 >= 0.5 {
                    1
                } else {
                    -1
                }
            };
            let (sx, sy, sz) = (side(0), side(1), side(2));
            for dx in [0, sx] {
                for dy in [0, sy] {
                    for dz in [0, sz] {
                        visit([dx, dy, dz]);
                    }
                }
            }
        } else {
            let reach = (max_distance / size).ceil().clamp(1.0, 2.0) as i32;
            for dx in -reach..=reach {
                for dy in -reach..=reach {
                    for dz in -reach..=reach {
                        visit([dx, dy, dz]);
                    }
                }
            }
        }
        let (d2, point, voxel) = best?;
        let distance = d2.sqrt();
        (distance <= max_distance).then(|| Correspondence {
            point,
            normal: voxel.plane.filter(|&(_, flat)| flat < MAX_FLATNESS).map(|(n, _)| n),
            distance,
        })
    }

    /// Every point, for publishing and evaluation.
    pub fn points(&self) -> impl Iterator<Item = &Point3<f64>> {
        self.voxels.values().flat_map(|v| v.points.iter())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plane_points(n: usize, z: f64) -> Vec<Point3<f64>> {
        (0..n * n)
            .map(|i| Point3::new((i % n) as f64 * 0.02, (i / n) as f64 * 0.02, z))
            .collect()
    }

    #[test]
    fn voxels_hold_at_most_their_cap() {
        let params = VoxelMapParams {
            voxel_size: 0.2,
            max_points_per_voxel: 5,
            min_spacing: 0.0,
            max_distance: 100.0,
        };
        let mut map = VoxelMap::new(params);
        let points = plane_points(100, 0.05);
        map.insert(&points);
        map.insert(&points);
        assert_eq!(map.voxel_count(), 100);
        assert_eq!(map.len(), 500);
        assert_eq!(map.points().count(), 500);
    }

    #[test]
    fn nearest_finds_the_plane_and_its_normal() {
        let mut map = VoxelMap::new(VoxelMapParams {
            voxel_size: 0.2,
            max_points_per_voxel: 30,
            min_spacing: 0.03,
            max_distance: 100.0,
        });
        map.insert(&plane_points(50, 0.05));
        let c = map.nearest(&Point3::new(0.5, 0.5, 0.12), 0.3).unwrap();
        assert!((c.point.z - 0.05).abs() < 1e-12 && (c.distance - 0.07).abs() < 0.03);
        assert!(c.normal.unwrap().z.abs() > 0.999);
        assert!(map.nearest(&Point3::new(0.5, 0.5, 0.6), 0.3).is_none());
        // The 8-voxel search agrees with the full one wherever it applies.
        for i in 0..200 {
            let q = Point3::new(
                0.013 * i as f64 % 1.0,
                0.029 * i as f64 % 1.0,
                0.05 + 0.001 * (i % 90) as f64,
            );
            let near = map.nearest(&q, 0.1).map(|c| c.distance);
            let full = map.nearest(&q, 0.25).map(|c| c.distance).filter(|&d| d <= 0.1);
            assert_eq!(near, full, "{q:?}");
        }
    }

    #[test]
    fn far_voxels_are_dropped() {
        let mut map = VoxelMap::new(VoxelMapParams {
            max_distance: 0.5,
            ..VoxelMapParams::default()
        });
        map.insert(&plane_points(50, 0.0));
        let before = map.len();
        map.remove_far(&Point3::origin());
        assert!(map.len() < before && !map.is_empty());
        assert!(map.points().all(|p| p.coords.norm() < 0.5 + 0.25 * 3f64.sqrt()));
        assert_eq!(map.len(), map.points().count());
    }
}
