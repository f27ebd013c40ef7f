//! Loose stones on the terrain: ground removed by tiled RANSAC, the rest clustered, and each
//! cluster that is stone-sized becomes a detection with a low-resolution grasp hint. Detections
//! keep their ids across map updates while they stay put.

use cairn_geometry::grid::covariance;
use cairn_geometry::segment::{Plane, euclidean_clusters, segment_ground};
use nalgebra::{Isometry3, Matrix2, Point3, Rotation3, SymmetricEigen, Translation3, UnitQuaternion, Vector3};

/// From the site file (`cairn_site_config::params`): one definition, validated when it loads.
pub use cairn_site_config::params::DetectParams;

#[derive(Debug, Clone, PartialEq)]
pub struct Detection {
    pub id: String,
    pub points: Vec<Point3<f64>>,
    pub centroid: Point3<f64>,
    pub extent: Vector3<f64>,
    /// The tool frame for a top-down grasp: x down, jaws closing along y across the narrow
    /// side, at mid-height.
    pub world_from_grasp: Isometry3<f64>,
    pub jaw_opening: f64,
    /// The ground plane under the centroid (normal up), where the tile's RANSAC found one.
    pub ground: Option<Plane>,
}

impl Detection {
    /// As `mapping/stones` carries it.
    pub fn to_wire(&self) -> cairn_protocol::messages::StoneDetection {
        use cairn_protocol::messages::{GraspHint, Plane as WirePlane, StoneDetection};
        let points: Vec<[f32; 3]> = self
            .points
            .iter()
            .map(|p| [p.x as f32, p.y as f32, p.z as f32])
            .collect();
        StoneDetection {
            detection_id: self.id.clone(),
            points: cairn_protocol::F32x3Blob::from_slice(&points),
            centroid: self.centroid.coords.into(),
            extent: self.extent.into(),
            grasp_hint: Some(GraspHint {
                world_from_grasp: cairn_geometry::convert::pose_from_isometry(&self.world_from_grasp),
                jaw_opening: self.jaw_opening,
            }),
            ground: self.ground.map(|g| WirePlane {
                normal: g.normal.into(),
                offset: g.offset,
            }),
        }
    }
}

/// Stones among `points` (world frame, e.g. the dense map's cells); ground labels too.
pub fn detect_stones(points: &[Point3<f64>], params: &DetectParams) -> (Vec<Detection>, Vec<bool>) {
    let (ground, planes) = segment_ground(points, &params.ground);
    let rest: Vec<Point3<f64>> = points
        .iter()
        .zip(&ground)
        .filter(|(_, g)| !**g)
        .map(|(p, _)| *p)
        .collect();
    let clusters = euclidean_clusters(&rest, &params.cluster);
    let tile = |p: &Point3<f64>| {
        let k = cairn_geometry::grid::voxel_key(p, params.ground.tile_size);
        [k[0], k[1], 0]
    };
    let mut detections = Vec::new();
    for members in clusters {
        let cluster: Vec<Point3<f64>> = members.iter().map(|&i| rest[i]).collect();
        let (min, max) = bounds(&cluster);
        let extent = max - min;
        if extent.x > params.max_extent || extent.y > params.max_extent {
            continue;
        }
        let Some((centroid, _)) = covariance(cluster.iter()) else {
            continue;
        };
        let ground = planes.get(&tile(&centroid)).copied();
        let ground_z = ground
            .map(|pl| (pl.offset - pl.normal.x * centroid.x - pl.normal.y * centroid.y) / pl.normal.z)
            .unwrap_or(min.z);
        if max.z - ground_z < params.min_height {
            continue;
        }
        let (world_from_grasp, width) = grasp_hint(&cluster, &centroid, ground_z, max.z);
        detections.push(Detection {
            id: String::new(),
            points: cluster,
            centroid,
            extent,
            world_from_grasp,
            jaw_opening: width + params.jaw_clearance,
            ground,
        });
    }
    (detections, ground)
}

fn bounds(points: &[Point3<f64>]) -> (Point3<f64>, Point3<f64>) {
    let mut min = Point3::new(f64::INFINITY, f64::INFINITY, f64::INFINITY);
    let mut max = -min;
    for p in points {
        min = min.inf(p);
        max = max.sup(p);
    }
    (min, max)
}

/// A top-down grasp across the cluster's narrow horizontal axis; the width along that axis.
fn grasp_hint(cluster: &[Point3<f64>], centroid: &Point3<f64>, ground_z: f64, top_z: f64) -> (Isometry3<f64>, f64) {
    let mut cov = Matrix2::zeros();
    for p in cluster {
        let d = nalgebra::Vector2::new(p.x - centroid.x, p.y - centroid.y);
        cov += d * d.transpose();
    }
    let eig = SymmetricEigen::new(cov);
    let minor = if eig.eigenvalues[0] <= eig.eigenvalues[1] { 0 } else { 1 };
    let axis = eig.eigenvectors.column(minor);
    let across = Vector3::new(axis[0], axis[1], 0.0)
        .try_normalize(1e-9)
        .unwrap_or_else(Vector3::y);
    let width = cluster
        .iter()
        .map(|p| (p - centroid).dot(&across))
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), d| (lo.min(d), hi.max(d)));
    let down = -Vector3::z();
    let rotation = Rotation3::from_basis_unchecked(&[down, across, down.cross(&across)]);
    let at = Point3::new(centroid.x, centroid.y, (ground_z + top_z) / 2.0);
    (
        Isometry3::from_parts(
            Translation3::from(at.coords),
            UnitQuaternion::from_rotation_matrix(&rotation),
        ),
        width.1 - width.0,
    )
}

/// Gives detections stable ids: a detection near one of the last update's keeps its id.
#[derive(Debug, Clone, Default)]
pub struct DetectionTracker {
    previous: Vec<(String, Point3<f64>)>,
    next_id: u64,
    /// How far a stone may seem to move between updates and keep its id, m.
    pub max_shift: f64,
}

impl DetectionTracker {
    pub fn new(max_shift: f64) -> Self {
        Self {
            max_shift,
            ..Self::default()
        }
    }

    pub fn assign(&mut self, detections: &mut [Detection]) {
        let mut free: Vec<Option<(String, Point3<f64>)>> = self.previous.drain(..).map(Some).collect();
        for d in detections.iter_mut() {
            let best = free
                .iter()
                .enumerate()
                .filter_map(|(i, p)| p.as_ref().map(|(_, c)| (i, (c - d.centroid).norm())))
                .filter(|(_, dist)| *dist <= self.max_shift)
                .min_by(|a, b| a.1.total_cmp(&b.1));
            d.id = match best.and_then(|(i, _)| free[i].take()) {
                Some((id, _)) => id,
                None => {
                    self.next_id += 1;
                    format!("stone-{}", self.next_id)
                }
            };
        }
        self.previous = detections.iter().map(|d| (d.id.clone(), d.centroid)).collect();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_stone_on_a_floor_is_one_detection_with_a_grasp_across_it() {
        let mut points = Vec::new();
        for i in -60..60 {
            for j in -60..60 {
                points.push(Point3::new(i as f64 * 0.05, j as f64 * 0.05, 0.0));
            }
        }
        // A 0.8 × 0.4 × 0.5 m block, rotated 30° about z.
        let r = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 30f64.to_radians());
        for i in 0..16 {
            for j in 0..8 {
                for k in 1..10 {
                    if i == 0 || i == 15 || j == 0 || j == 7 || k == 9 {
                        points.push(
                            Point3::new(1.0, 0.5, 0.0)
                                + r * Vector3::new(i as f64 * 0.05 - 0.4, j as f64 * 0.05 - 0.2, k as f64 * 0.05),
                        );
                    }
                }
            }
        }
        let (mut found, _) = detect_stones(&points, &DetectParams::default());
        assert_eq!(found.len(), 1);
        let mut tracker = DetectionTracker::new(0.3);
        tracker.assign(&mut found);
        let d = &found[0];
        assert!((d.centroid.x - 1.0).abs() < 0.05 && (d.centroid.y - 0.5).abs() < 0.05);
        // The jaws close across the narrow side, and open wider than it.
        let across = d.world_from_grasp * Vector3::y();
        assert!(across.dot(&(r * Vector3::y())).abs() > 0.98, "{across:?}");
        assert!(d.jaw_opening > 0.35 && d.jaw_opening < 0.7, "{}", d.jaw_opening);
        assert!((d.world_from_grasp * Vector3::x()).z < -0.999);
        let id = d.id.clone();
        let (mut again, _) = detect_stones(&points, &DetectParams::default());
        tracker.assign(&mut again);
        assert_eq!(again[0].id, id);
    }
}
