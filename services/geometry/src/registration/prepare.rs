//! A cloud prepared for matching: averaged into voxels, with PCA normals, keypoints where the
//! surface curves, and their FPFH features (the model's as seen from many directions).

use nalgebra::{Point3, Vector3};

use super::GlobalError;
use super::GlobalParams;
use super::fpfh::{
    Fpfh, MIN_NEIGHBOURS, Neighbour, Neighbourhood, combine, feature_distance, features_at, neighbours, spfh,
};
use crate::grid::{PointGrid, VoxelHashMap, covariance, plane_normal, voxel_downsample, voxel_key};

/// The model's features are taken as seen from the 42 directions of a once-subdivided
/// icosahedron (about 30° apart).
const VIEW_SUBDIVISIONS: u32 = 1;
/// Squared feature distance below which a keypoint's view feature repeats one already kept.
const VIEW_FEATURE_SPREAD: f32 = 100.0;
/// Registration's histograms use at most about this many of a point's neighbours, every k-th
/// as the grid lists them: a noisy scan averaged into voxels keeps several layers of them, and
/// hundreds of neighbours cost much and say no more about the distribution of pair angles.
const MAX_NEIGHBOURS: usize = 128;

/// How much the unit normals of `grid` within `radius` of `p` disagree: one less the length of
/// their mean, about half their mean squared angle off the mean (0 on a plane, 0.02 for 11° rms,
/// 0.07 for 21°). Unlike the PCA surface variation it hardly sees sensor noise, whose thickness
/// voxel averaging keeps (a noisy plane's points land in several layers of voxels).
fn normal_spread(
    grid: &PointGrid,
    normals: &[Option<Vector3<f64>>],
    p: &Point3<f64>,
    radius: f64,
    near: &mut Vec<usize>,
) -> f64 {
    grid.within(p, radius, near);
    let (sum, count) = near
        .iter()
        .filter_map(|&j| normals[j])
        .fold((Vector3::zeros(), 0usize), |(s, c), n| (s + n, c + 1));
    if count == 0 {
        0.0
    } else {
        1.0 - sum.norm() / count as f64
    }
}

/// The normal of each averaged point of `grid` by PCA over `normal_radius`, its sign that of the
/// given normals (`orient`, per input point) summed over the neighbourhood; `None` with too few
/// neighbours or no given normal to pick the sign.
fn pca_normals(
    grid: &PointGrid,
    points: &[Point3<f64>],
    orient: &[Option<Vector3<f64>>],
    params: &GlobalParams,
) -> Vec<Option<Vector3<f64>>> {
    let voxel = params.feature_voxel;
    let mut votes: VoxelHashMap<Vector3<f64>> = VoxelHashMap::default();
    for (p, n) in points.iter().zip(orient) {
        if let Some(n) = n {
            *votes.entry(voxel_key(p, voxel)).or_insert_with(Vector3::zeros) += n;
        }
    }
    // The given normals summed per voxel (an averaged point lies in its own voxel, so it finds
    // them by its key).
    let vote: Vec<Vector3<f64>> = grid
        .points()
        .iter()
        .map(|p| votes.get(&voxel_key(p, voxel)).copied().unwrap_or_else(Vector3::zeros))
        .collect();
    let mut near = Vec::new();
    grid.points()
        .iter()
        .map(|p| {
            grid.within(p, params.normal_radius, &mut near);
            if near.len() < MIN_NEIGHBOURS {
                return None;
            }
            let (_, cov) = covariance(near.iter().map(|&i| &grid.points()[i]))?;
            let (n, _) = plane_normal(&cov)?;
            // The sign by the given normals of the whole neighbourhood: one voxel's few (noisy,
            // perhaps grazing) normals can point the wrong way.
            let side = near.iter().map(|&i| vote[i]).sum::<Vector3<f64>>().dot(&n);
            if side > 0.0 {
                Some(n)
            } else if side < 0.0 {
                Some(-n)
            } else {
                None
            }
        })
        .collect()
}

/// One keypoint per `keypoint_voxel`, the averaged point nearest its centroid (found in
/// `near_grid`, the same points as `grid`), where the surface is curved enough to say something:
/// a normal spread of at least `min_normal_spread` within `feature_radius`.
fn curved_keypoints(
    grid: &PointGrid,
    near_grid: &PointGrid,
    normals: &[Option<Vector3<f64>>],
    keypoint_voxel: f64,
    params: &GlobalParams,
) -> Vec<usize> {
    // The spread of normals is judged on a coarser cloud (normals summed per coarse voxel): over
    // the feature radius that is as good, and several times cheaper.
    let coarse_voxel = params.keypoint_voxel.max(params.feature_voxel);
    let coarse = PointGrid::new(voxel_downsample(grid.points(), coarse_voxel), params.feature_radius);
    let mut sums: VoxelHashMap<Vector3<f64>> = VoxelHashMap::default();
    for (p, n) in grid.points().iter().zip(normals) {
        if let Some(n) = n {
            *sums.entry(voxel_key(p, coarse_voxel)).or_insert_with(Vector3::zeros) += n;
        }
    }
    let coarse_normals: Vec<Option<Vector3<f64>>> = coarse
        .points()
        .iter()
        .map(|p| {
            sums.get(&voxel_key(p, coarse_voxel))
                .and_then(|s| s.try_normalize(1e-9))
        })
        .collect();
    let mut near = Vec::new();
    let mut taken = vec![false; grid.len()];
    let mut keypoints = Vec::new();
    for c in voxel_downsample(grid.points(), keypoint_voxel) {
        let Some((i, _)) = near_grid.nearest(&c, keypoint_voxel) else {
            continue;
        };
        if !taken[i]
            && normals[i].is_some()
            && normal_spread(
                &coarse,
                &coarse_normals,
                &grid.points()[i],
                params.feature_radius,
                &mut near,
            ) >= params.min_normal_spread
        {
            taken[i] = true;
            keypoints.push(i);
        }
    }
    keypoints
}

/// A cloud prepared for matching: averaged points with PCA normals, keypoints and their features.
pub(super) struct Prepared {
    /// The input averaged at `feature_voxel`, in cells for the feature-radius queries.
    pub(super) grid: PointGrid,
    /// The same points in cells sized for nearest-point queries of up to two keypoint spacings
    /// (`grid`'s cells suit the wider feature queries, and would make these visit 125 cells).
    pub(super) near: PointGrid,
    /// The averaged points' PCA normals, oriented as the input's; `None` where unknown.
    pub(super) normals: Vec<Option<Vector3<f64>>>,
    /// Indices into `grid.points()` with a feature; a model keypoint has one per distinct view.
    pub(super) features: Vec<(usize, Fpfh)>,
    /// The centroid of the points, and the largest distance from it.
    pub(super) centre: Point3<f64>,
    pub(super) radius: f64,
}

impl Prepared {
    /// `orient` gives each input point's normal (or none), only to pick the sign of the PCA
    /// normals. With `views`, features are taken as seen from many directions (the model's).
    /// `NoFeatures` (naming the cloud by `what`) when fewer keypoints than a group has a feature.
    pub(super) fn new(
        what: &'static str,
        points: &[Point3<f64>],
        orient: &[Option<Vector3<f64>>],
        keypoint_voxel: f64,
        views: bool,
        params: &GlobalParams,
    ) -> Result<Self, GlobalError> {
        // Cells of half the feature radius (at least the normal radius) keep every query to a
        // few cells either side.
        let grid = PointGrid::new(
            voxel_downsample(points, params.feature_voxel),
            params.normal_radius.max(params.feature_radius / 2.0),
        );
        let normals = pca_normals(&grid, points, orient, params);
        let near_grid = PointGrid::new(
            grid.points().to_vec(),
            2.0 * params.keypoint_voxel.max(params.inlier_distance),
        );
        let keypoints = curved_keypoints(&grid, &near_grid, &normals, keypoint_voxel, params);
        let centre =
            Point3::from(grid.points().iter().fold(Vector3::zeros(), |s, p| s + p.coords) / grid.len().max(1) as f64);
        let radius = grid.points().iter().map(|p| (p - centre).norm()).fold(0.0, f64::max);
        let hood = Neighbourhood {
            radius: params.feature_radius,
            facing: true,
            cap: MAX_NEIGHBOURS,
        };
        let mut prepared = Self {
            grid,
            near: near_grid,
            normals,
            features: Vec::new(),
            centre,
            radius,
        };
        prepared.features = if views {
            prepared.view_features(&keypoints, &hood)
        } else {
            let features = features_at(&prepared.grid, &prepared.normals, &keypoints, &hood);
            keypoints
                .into_iter()
                .zip(features)
                .filter_map(|(i, f)| Some((i, f?)))
                .collect()
        };
        let distinct = prepared.keypoints().len();
        if distinct < params.min_group_size {
            return Err(GlobalError::NoFeatures {
                what,
                got: distinct,
                need: params.min_group_size,
            });
        }
        Ok(prepared)
    }

    /// Features of `keypoints` as a one-sided scan would see them, from each direction of a
    /// subdivided icosahedron: only the points facing that viewpoint take part. A feature of
    /// the whole model mixes in the far side and lacks the silhouette, and matches a scan
    /// poorly (true matches ranked no better than random ones). Of a keypoint's view features
    /// only those unlike the ones already kept are kept. Pairs do not change between views, so
    /// every point's neighbours and pair bins are found once.
    fn view_features(&self, keypoints: &[usize], hood: &Neighbourhood) -> Vec<(usize, Fpfh)> {
        let points = self.grid.points();
        let mut near = Vec::new();
        let table: Vec<Vec<Neighbour>> = (0..points.len())
            .map(|j| {
                let mut list = Vec::new();
                neighbours(&self.grid, &self.normals, j, hood, true, &mut near, &mut list);
                list
            })
            .collect();
        let mut per_keypoint: Vec<Vec<Fpfh>> = vec![Vec::new(); keypoints.len()];
        let mut visible = vec![false; points.len()];
        let mut spfhs: Vec<Option<Fpfh>> = vec![None; points.len()];
        let mut found: Vec<(f64, Fpfh)> = Vec::new();
        for d in crate::mesh::icosphere(VIEW_SUBDIVISIONS).vertices {
            // A viewpoint some way off, as a scanner is.
            let view = self.centre + d.coords * (5.0 * self.radius + 1.0);
            for (j, p) in points.iter().enumerate() {
                visible[j] = self.normals[j].is_some_and(|n| n.dot(&(view - p)) > 0.0);
            }
            for (j, s) in spfhs.iter_mut().enumerate() {
                *s = if visible[j] {
                    spfh(table[j].iter().filter(|nb| visible[nb.index as usize]))
                } else {
                    None
                };
            }
            for (k, &i) in keypoints.iter().enumerate() {
                let Some(own) = spfhs[i] else { continue };
                found.clear();
                found.extend(
                    table[i]
                        .iter()
                        .filter_map(|nb| Some((nb.distance, spfhs[nb.index as usize]?))),
                );
                let Some(f) = combine(&own, found.iter().map(|(d, h)| (*d, h)), hood.radius) else {
                    continue;
                };
                if per_keypoint[k]
                    .iter()
                    .all(|g| feature_distance(g, &f) > VIEW_FEATURE_SPREAD)
                {
                    per_keypoint[k].push(f);
                }
            }
        }
        keypoints
            .iter()
            .zip(per_keypoint)
            .flat_map(|(&i, fs)| fs.into_iter().map(move |f| (i, f)))
            .collect()
    }

    /// The distinct keypoints with a feature (a keypoint's features are adjacent).
    pub(super) fn keypoints(&self) -> Vec<usize> {
        let mut ids: Vec<usize> = self.features.iter().map(|f| f.0).collect();
        ids.dedup();
        ids
    }

    pub(super) fn point(&self, i: usize) -> Point3<f64> {
        self.grid.points()[i]
    }
}
