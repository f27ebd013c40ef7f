//! FPFH descriptors (Rusu, Blodow & Beetz, ICRA 2009) and coarse global registration of a known
//! model (a scanned stone) in a cluttered scene, with no initial guess: features matched model
//! to scene, pose hypotheses from geometrically consistent correspondences (the pairwise test of
//! PCL's `GeometricConsistencyGrouping`), each refined by a short ICP, and the best checked
//! against both the scene's surface and its features. It is the coarse stage only: a fine ICP
//! is expected to follow.

use nalgebra::{Isometry3, Matrix3, Matrix6, Point3, Rotation3, Translation3, UnitQuaternion, Vector3, Vector6};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::grid::{PointGrid, VoxelHashMap, covariance, plane_normal, voxel_downsample, voxel_key};

/// Fast Point Feature Histogram: 11 bins each of theta, alpha and phi (in that order), each
/// block normalised to sum to 100.
pub type Fpfh = [f32; 33];

const BINS: usize = 11;
/// Fewest neighbours with normals for a point's histogram to mean anything.
const MIN_NEIGHBOURS: usize = 5;
/// Cosine of the largest angle between a model normal and the scene normal under it for the two
/// to count as the same surface (≈37°: noisy scene normals, faceted model normals).
const NORMAL_AGREEMENT: f64 = 0.8;
/// Coordinates beyond this (metres) are refused: with lengths of at least `MIN_LENGTH`, the hash
/// grid's integer voxel keys stay far from overflow, and no site is 100 km across.
const MAX_COORDINATE: f64 = 1.0e5;
const MIN_LENGTH: f64 = 1.0e-3;
/// Fewest input points worth registering.
const MIN_POINTS: usize = 32;
/// Fewest point pairs for a step of ICP.
const MIN_ICP_PAIRS: usize = 6;
/// The model's features are taken as seen from the 42 directions of a once-subdivided
/// icosahedron (about 30° apart).
const VIEW_SUBDIVISIONS: u32 = 1;
/// Squared feature distance below which a keypoint's view feature repeats one already kept.
const VIEW_FEATURE_SPREAD: f32 = 100.0;
/// Most pose hypotheses given the quick check before ICP.
const MAX_PRESCORED: usize = 64;
/// Registration's histograms use at most about this many of a point's neighbours, every k-th
/// as the grid lists them: a noisy scan averaged into voxels keeps several layers of them, and
/// hundreds of neighbours cost much and say no more about the distribution of pair angles.
const MAX_NEIGHBOURS: usize = 128;

/// The PFH pair features of (p1, n1) and (p2, n2) as PCL's `computePairFeatures`: the source is
/// the point whose normal makes the smaller angle with the line between them (which makes the
/// features independent of the pair's order), and (theta, alpha, phi) are the Darboux-frame
/// angles. `None` when the pair defines no frame.
fn pair_features(p1: &Point3<f64>, n1: &Vector3<f64>, p2: &Point3<f64>, n2: &Vector3<f64>) -> Option<(f64, f64, f64)> {
    let dp = p2 - p1;
    let d = dp.norm();
    // NaN-safe: coincident or non-finite points make no pair.
    if d.is_nan() || d <= 0.0 {
        return None;
    }
    let a1 = n1.dot(&dp) / d;
    let a2 = n2.dot(&dp) / d;
    // acos(|a1|) > acos(|a2|)  <=>  |a1| < |a2|.
    let (ns, nt, dp, phi) = if a1.abs() < a2.abs() {
        (n2, n1, -dp, -a2)
    } else {
        (n1, n2, dp, a1)
    };
    let v = dp.cross(ns);
    let vn = v.norm();
    if vn.is_nan() || vn <= 0.0 {
        return None;
    }
    let v = v / vn;
    let w = ns.cross(&v);
    let alpha = v.dot(nt);
    let theta = fast_atan2(w.dot(nt), ns.dot(nt));
    [theta, alpha, phi]
        .iter()
        .all(|f| f.is_finite())
        .then_some((theta, alpha, phi))
}

/// atan2 to within 2e-6 rad and a few times cheaper than libm's: the features only need its
/// bin, 33° wide, and it is the hot spot of every histogram.
fn fast_atan2(y: f64, x: f64) -> f64 {
    let (ax, ay) = (x.abs(), y.abs());
    // (0, 0), and NaN, as libm's 0.
    if !(ax > 0.0 || ay > 0.0) {
        return 0.0;
    }
    // A minimax polynomial for atan on [0, 1], then the octant.
    let (r, steep) = if ay > ax { (ax / ay, true) } else { (ay / ax, false) };
    let r2 = r * r;
    let mut a = r
        * (0.999_977_26
            + r2 * (-0.332_623_47
                + r2 * (0.193_543_46 + r2 * (-0.116_432_87 + r2 * (0.052_653_32 + r2 * -0.011_721_20)))));
    if steep {
        a = std::f64::consts::FRAC_PI_2 - a;
    }
    if x < 0.0 {
        a = std::f64::consts::PI - a;
    }
    if y < 0.0 { -a } else { a }
}

/// The bin of `value` in `[lo, hi]`, clamped (rounding can step just outside).
fn bin(value: f64, lo: f64, hi: f64) -> u8 {
    let b = ((value - lo) / (hi - lo) * BINS as f64).floor();
    (b.max(0.0) as usize).min(BINS - 1) as u8
}

/// A neighbour of a point: its index, distance, and the bins of the pair's (theta, alpha, phi),
/// `None` when the pair defines no frame or was not asked for.
#[derive(Debug, Clone, Copy)]
struct Neighbour {
    index: u32,
    distance: f64,
    bins: Option<[u8; 3]>,
}

/// The neighbours of point `j` within `radius` that have normals, into `out`, with their pair
/// bins if `bins` (else only the distances are wanted); every k-th of them, so as to keep about
/// `cap`. With `facing`, only those whose normal is within 90° of `j`'s: the far side of a thin
/// stone is no part of the surface a one-sided scan sees around `j`.
#[allow(clippy::too_many_arguments)]
fn neighbours(
    grid: &PointGrid,
    normals: &[Option<Vector3<f64>>],
    j: usize,
    radius: f64,
    facing: bool,
    bins: bool,
    cap: usize,
    near: &mut Vec<usize>,
    out: &mut Vec<Neighbour>,
) {
    out.clear();
    let points = grid.points();
    let (Some(p), Some(Some(n))) = (points.get(j), normals.get(j)) else {
        return;
    };
    grid.within(p, radius, near);
    let stride = near.len().div_ceil(cap.max(1)).max(1);
    for &i in near.iter().step_by(stride) {
        let Some(Some(ni)) = normals.get(i) else { continue };
        if i == j || (facing && ni.dot(n) <= 0.0) {
            continue;
        }
        let pair = if bins {
            pair_features(p, n, &points[i], ni)
        } else {
            None
        };
        let bins = pair.map(|(theta, alpha, phi)| {
            [
                bin(theta, -std::f64::consts::PI, std::f64::consts::PI),
                bin(alpha, -1.0, 1.0),
                bin(phi, -1.0, 1.0),
            ]
        });
        out.push(Neighbour {
            index: i as u32,
            distance: (points[i] - p).norm(),
            bins,
        });
    }
}

/// The simplified point feature histogram from a point's neighbours, each block summing to 1.
/// `None` with fewer than `MIN_NEIGHBOURS` usable pairs.
fn spfh<'a>(neighbours: impl Iterator<Item = &'a Neighbour>) -> Option<Fpfh> {
    let mut hist = [0f32; 33];
    let mut pairs = 0usize;
    for [theta, alpha, phi] in neighbours.filter_map(|n| n.bins) {
        hist[theta as usize] += 1.0;
        hist[BINS + alpha as usize] += 1.0;
        hist[2 * BINS + phi as usize] += 1.0;
        pairs += 1;
    }
    if pairs < MIN_NEIGHBOURS {
        return None;
    }
    let scale = 1.0 / pairs as f32;
    hist.iter_mut().for_each(|h| *h *= scale);
    Some(hist)
}

/// The FPFH from a point's own SPFH and its neighbours' (distance, SPFH): own plus the mean of
/// the neighbours' weighted by 1/distance, each block then normalised to sum 100. `None` with
/// fewer than `MIN_NEIGHBOURS` neighbours.
fn combine<'a>(own: &Fpfh, neighbours: impl Iterator<Item = (f64, &'a Fpfh)>, radius: f64) -> Option<Fpfh> {
    let mut sum = [0f64; 33];
    let mut count = 0usize;
    for (d, h) in neighbours {
        // Coincident points would weigh infinitely; a thousandth of the radius is "very near".
        let w = 1.0 / d.max(radius * 1e-3);
        sum.iter_mut().zip(h).for_each(|(s, &v)| *s += w * v as f64);
        count += 1;
    }
    if count < MIN_NEIGHBOURS {
        return None;
    }
    let mut out = [0f32; 33];
    for block in 0..3 {
        let range = block * BINS..(block + 1) * BINS;
        let mut b = [0f64; BINS];
        for (slot, i) in b.iter_mut().zip(range.clone()) {
            *slot = own[i] as f64 + sum[i] / count as f64;
        }
        let total: f64 = b.iter().sum();
        if total.is_nan() || total <= 0.0 {
            return None;
        }
        for (o, v) in out[range].iter_mut().zip(b) {
            *o = (100.0 * v / total) as f32;
        }
    }
    Some(out)
}

/// Unit normals, `None` where missing, zero or non-finite, or where the point is not finite or
/// is beyond `MAX_COORDINATE` (no neighbourhood is ever sought around those: the grid's voxel
/// arithmetic would overflow).
fn clean_normals(points: &[Point3<f64>], normals: &[Option<Vector3<f64>>]) -> Vec<Option<Vector3<f64>>> {
    points
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let n = normals.get(i).copied().flatten()?;
            if in_range(p) && n.iter().all(|c| c.is_finite()) {
                n.try_normalize(1e-12)
            } else {
                None
            }
        })
        .collect()
}

/// FPFH (Rusu 2009) at `keypoints` (indices into `grid.points()`) from the neighbours within
/// `radius`: the keypoint's SPFH plus the mean of its neighbours' SPFHs weighted by 1/distance,
/// each 11-bin block then normalised to sum 100. Invariant to rigid motions of the cloud (given
/// normals that move with it); sensitive to the normals' signs, so orient them consistently.
///
/// `None` for a keypoint out of range, without a normal, or with fewer than 5 neighbours with
/// normals. `normals` shorter than the cloud count as missing. `radius` should be about the
/// grid's cell (a radius of many cells makes every query slow); a non-positive or non-finite
/// radius gives all `None`.
pub fn fpfh_features(
    grid: &PointGrid,
    normals: &[Option<Vector3<f64>>],
    keypoints: &[usize],
    radius: f64,
) -> Vec<Option<Fpfh>> {
    fpfh_impl(
        grid,
        &clean_normals(grid.points(), normals),
        keypoints,
        radius,
        false,
        usize::MAX,
    )
}

/// [`fpfh_features`] over clean unit normals (one per point), `facing` and `cap` as in
/// [`neighbours`].
fn fpfh_impl(
    grid: &PointGrid,
    normals: &[Option<Vector3<f64>>],
    keypoints: &[usize],
    radius: f64,
    facing: bool,
    cap: usize,
) -> Vec<Option<Fpfh>> {
    if !(radius.is_finite() && radius > 0.0) {
        return vec![None; keypoints.len()];
    }
    let n = grid.len();
    // Each point's SPFH is needed by every keypoint near it: computed once, on demand.
    let mut cache: Vec<Option<Option<Fpfh>>> = vec![None; n];
    let mut spfh_of = |j: usize, near: &mut Vec<usize>, list: &mut Vec<Neighbour>| {
        *cache[j].get_or_insert_with(|| {
            neighbours(grid, normals, j, radius, facing, true, cap, near, list);
            spfh(list.iter())
        })
    };
    let (mut near, mut list, mut around) = (Vec::new(), Vec::new(), Vec::new());
    let mut found: Vec<(f64, Fpfh)> = Vec::new();
    keypoints
        .iter()
        .map(|&k| {
            if k >= n {
                return None;
            }
            let own = spfh_of(k, &mut near, &mut list)?;
            neighbours(grid, normals, k, radius, facing, false, cap, &mut near, &mut around);
            found.clear();
            for nb in &around {
                if let Some(h) = spfh_of(nb.index as usize, &mut near, &mut list) {
                    found.push((nb.distance, h));
                }
            }
            combine(&own, found.iter().map(|(d, h)| (*d, h)), radius)
        })
        .collect()
}

/// Tuning of [`register_global`]. Lengths in metres.
#[derive(Debug, Clone, PartialEq)]
pub struct GlobalParams {
    /// Spacing of the model keypoints, where features are computed and matched.
    pub keypoint_voxel: f64,
    /// Spacing of the scene keypoints: finer than the model's, so that some scene keypoint lies
    /// near wherever a model keypoint lands.
    pub scene_keypoint_voxel: f64,
    /// Both clouds are first averaged into voxels of this size: the points that normals,
    /// histograms, ICP and the final check use.
    pub feature_voxel: f64,
    /// Radius of the PCA that gives each point's normal (the same on model and scene, so that
    /// their features compare; the given normals only orient it).
    pub normal_radius: f64,
    /// Radius of the FPFH neighbourhood.
    pub feature_radius: f64,
    /// Keypoints need at least this spread of the normals within `feature_radius` (see
    /// `normal_spread`): flat ground matches every flat patch of a stone and tells nothing.
    pub min_normal_spread: f64,
    /// A model point within this of the scene's surface (the tangent plane of a nearby scene
    /// point whose normal agrees) is confirmed; see [`GlobalMatch::coverage`].
    pub inlier_distance: f64,
    /// The match is refused below this [`GlobalMatch::inlier_ratio`].
    pub min_inlier_ratio: f64,
    /// Two correspondences are consistent when the model and scene distances between their
    /// points differ by less than this; a correspondence agrees with a pose that maps its model
    /// keypoint within this of its scene keypoint.
    pub consistency_tolerance: f64,
    /// Each model feature is matched to this many nearest scene features.
    pub matches_per_feature: usize,
    /// Fewest consistent correspondences that make a pose hypothesis.
    pub min_group_size: usize,
    /// Hypotheses refined by ICP and scored (the best by a quick check of the keypoints).
    pub max_hypotheses: usize,
    /// Consistent triples of correspondences drawn for pose hypotheses.
    pub ransac_iterations: usize,
    /// Most ICP steps per hypothesis.
    pub icp_iterations: usize,
    /// Seeds the triple sampling: the result is the same for the same inputs and seed.
    pub seed: u64,
}

impl Default for GlobalParams {
    /// For stones 0.4–1.5 m scanned with 1–3 cm noise.
    fn default() -> Self {
        Self {
            keypoint_voxel: 0.08,
            scene_keypoint_voxel: 0.06,
            feature_voxel: 0.04,
            normal_radius: 0.15,
            feature_radius: 0.3,
            min_normal_spread: 0.02,
            inlier_distance: 0.03,
            min_inlier_ratio: 0.2,
            consistency_tolerance: 0.06,
            matches_per_feature: 3,
            min_group_size: 5,
            max_hypotheses: 8,
            ransac_iterations: 2000,
            icp_iterations: 30,
            seed: 0x5eed_ca12,
        }
    }
}

impl GlobalParams {
    fn validate(&self) -> Result<(), GlobalError> {
        let lengths = [
            ("keypoint_voxel", self.keypoint_voxel),
            ("scene_keypoint_voxel", self.scene_keypoint_voxel),
            ("feature_voxel", self.feature_voxel),
            ("normal_radius", self.normal_radius),
            ("feature_radius", self.feature_radius),
            ("inlier_distance", self.inlier_distance),
            ("consistency_tolerance", self.consistency_tolerance),
        ];
        for (name, value) in lengths {
            if !(MIN_LENGTH..MAX_COORDINATE).contains(&value) {
                return Err(GlobalError::BadParam {
                    name,
                    value,
                    why: "must be a length between 1 mm and 100 km",
                });
            }
        }
        for (name, value) in [
            ("min_inlier_ratio", self.min_inlier_ratio),
            ("min_normal_spread", self.min_normal_spread),
        ] {
            if !(0.0..=1.0).contains(&value) {
                return Err(GlobalError::BadParam {
                    name,
                    value,
                    why: "must be within [0, 1]",
                });
            }
        }
        // Bounded neighbourhoods bound the cost: each histogram visits every point in its radius.
        if self.feature_radius > 40.0 * self.feature_voxel || self.normal_radius > 40.0 * self.feature_voxel {
            return Err(GlobalError::BadParam {
                name: "feature_voxel",
                value: self.feature_voxel,
                why: "is too fine for the radii (over 40 voxels across)",
            });
        }
        let counts = [
            ("matches_per_feature", self.matches_per_feature, 1),
            ("min_group_size", self.min_group_size, 3),
            ("max_hypotheses", self.max_hypotheses, 1),
        ];
        for (name, value, least) in counts {
            if value < least {
                return Err(GlobalError::BadParam {
                    name,
                    value: value as f64,
                    why: "is too small (a rigid fit needs 3 correspondences)",
                });
            }
        }
        Ok(())
    }
}

/// The pose found by [`register_global`], and the evidence for it.
#[derive(Debug, Clone, PartialEq)]
pub struct GlobalMatch {
    pub scene_from_model: Isometry3<f64>,
    /// √(`coverage` × `agreement`): the geometric mean of how much of the model's surface and how
    /// many of its features the scene bears out, both as fractions of the *whole* model, so
    /// that both must be substantial. One viewpoint sees at most about half a stone, so a stone
    /// in plain view scores about 0.3–0.4 (0.28–0.39 in trials with 1–3 cm noise), while the
    /// best pose found in clutter without the stone scored 0.11–0.17 (a block about the stone's
    /// size comes closest, the more so the noisier the scan). Either fraction alone is fooled:
    /// a stone's broad face pressed into the side of a block or a boulder (which the scene
    /// cannot rule out: the rest of the stone would be hidden inside it) covers a third to a
    /// half of the model with hardly a feature agreeing, and features agree by chance in
    /// patches that the surfaces do not bear out.
    pub inlier_ratio: f64,
    /// `inliers / model_points`: the fraction of the model's points (the model averaged at
    /// `feature_voxel`) that `scene_from_model` puts within `inlier_distance` of the scene's
    /// surface (the tangent plane of a scene point no farther than a voxel and that distance,
    /// whose normal agrees within ~37°).
    pub coverage: f64,
    pub inliers: usize,
    pub model_points: usize,
    /// `agreeing_keypoints / model_keypoints`: the fraction of the model's keypoints with a
    /// feature of which some feature correspondence is borne out by `scene_from_model` (its
    /// model keypoint mapped within `consistency_tolerance` of its scene keypoint).
    pub agreement: f64,
    pub agreeing_keypoints: usize,
    pub model_keypoints: usize,
    /// Feature correspondences (a model feature and one of its nearest scene features).
    pub correspondences: usize,
    /// Correspondences in the consistent group that gave the pose before ICP.
    pub group_size: usize,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GlobalError {
    #[error("{what}: {got} usable points, need at least {need}")]
    TooFewPoints {
        what: &'static str,
        got: usize,
        need: usize,
    },
    #[error("{what}: point {index} or its normal is not finite or is beyond {MAX_COORDINATE} m")]
    NonFinite { what: &'static str, index: usize },
    #[error("the scene has {points} points but {normals} normals")]
    LengthMismatch { points: usize, normals: usize },
    #[error(
        "{what}: only {got} keypoints have an FPFH feature, need {need} (too few curved places with enough neighbours with normals: a sparse or flat cloud, or normals missing)"
    )]
    NoFeatures {
        what: &'static str,
        got: usize,
        need: usize,
    },
    #[error(
        "no {need} feature correspondences agree on one pose (largest group: {largest}): the model is not in the scene, or its features do not match it"
    )]
    NoConsistentGroup { largest: usize, need: usize },
    #[error(
        "the best pose scores an inlier ratio of {ratio:.3} (surface covered and features agreeing), below the {min} required: the model is not (visibly) in the scene"
    )]
    TooFewInliers { ratio: f64, min: f64 },
    #[error("parameter {name} = {value} {why}")]
    BadParam {
        name: &'static str,
        value: f64,
        why: &'static str,
    },
}

fn in_range(p: &Point3<f64>) -> bool {
    p.iter().all(|c| c.is_finite() && c.abs() < MAX_COORDINATE)
}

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

/// A cloud prepared for matching: averaged points with PCA normals, keypoints and their features.
struct Prepared {
    grid: PointGrid,
    /// The same points in cells sized for nearest-point queries of up to two keypoint spacings
    /// (`grid`'s cells suit the wider feature queries, and would make these visit 125 cells).
    near: PointGrid,
    normals: Vec<Option<Vector3<f64>>>,
    /// Indices into `grid.points()` with a feature; a model keypoint has one per distinct view.
    features: Vec<(usize, Fpfh)>,
    /// The centroid of the points, and the largest distance from it.
    centre: Point3<f64>,
    radius: f64,
}

impl Prepared {
    /// `orient` gives each input point's normal (or none), only to pick the sign of the PCA
    /// normals. With `views`, features are taken as seen from many directions (the model's).
    fn new(
        what: &'static str,
        points: &[Point3<f64>],
        orient: &[Option<Vector3<f64>>],
        keypoint_voxel: f64,
        views: bool,
        params: &GlobalParams,
    ) -> Result<Self, GlobalError> {
        let voxel = params.feature_voxel;
        let mut votes: VoxelHashMap<Vector3<f64>> = VoxelHashMap::default();
        for (p, n) in points.iter().zip(orient) {
            if let Some(n) = n {
                *votes.entry(voxel_key(p, voxel)).or_insert_with(Vector3::zeros) += n;
            }
        }
        // Cells of half the feature radius (at least the normal radius) keep every query to a
        // few cells either side.
        let grid = PointGrid::new(
            voxel_downsample(points, voxel),
            params.normal_radius.max(params.feature_radius / 2.0),
        );
        // The given normals summed per voxel (an averaged point lies in its own voxel, so it
        // finds them by its key).
        let vote: Vec<Vector3<f64>> = grid
            .points()
            .iter()
            .map(|p| votes.get(&voxel_key(p, voxel)).copied().unwrap_or_else(Vector3::zeros))
            .collect();
        let mut near = Vec::new();
        let normals: Vec<Option<Vector3<f64>>> = grid
            .points()
            .iter()
            .map(|p| {
                grid.within(p, params.normal_radius, &mut near);
                if near.len() < MIN_NEIGHBOURS {
                    return None;
                }
                let (_, cov) = covariance(near.iter().map(|&i| &grid.points()[i]))?;
                let (n, _) = plane_normal(&cov)?;
                // The sign by the given normals of the whole neighbourhood: one voxel's few
                // (noisy, perhaps grazing) normals can point the wrong way.
                let side = near.iter().map(|&i| vote[i]).sum::<Vector3<f64>>().dot(&n);
                if side > 0.0 {
                    Some(n)
                } else if side < 0.0 {
                    Some(-n)
                } else {
                    None
                }
            })
            .collect();
        let near_grid = PointGrid::new(
            grid.points().to_vec(),
            2.0 * params.keypoint_voxel.max(params.inlier_distance),
        );
        // The spread of normals is judged on a coarser cloud (normals summed per coarse voxel):
        // over the feature radius that is as good, and several times cheaper.
        let coarse_voxel = params.keypoint_voxel.max(voxel);
        let coarse = PointGrid::new(voxel_downsample(grid.points(), coarse_voxel), params.feature_radius);
        let mut sums: VoxelHashMap<Vector3<f64>> = VoxelHashMap::default();
        for (p, n) in grid.points().iter().zip(&normals) {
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
        // One keypoint per keypoint voxel, the averaged point nearest its centroid, where the
        // surface is curved enough to say something.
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
        let centre =
            Point3::from(grid.points().iter().fold(Vector3::zeros(), |s, p| s + p.coords) / grid.len().max(1) as f64);
        let radius = grid.points().iter().map(|p| (p - centre).norm()).fold(0.0, f64::max);
        let mut prepared = Self {
            grid,
            near: near_grid,
            normals,
            features: Vec::new(),
            centre,
            radius,
        };
        prepared.features = if views {
            prepared.view_features(&keypoints, params)
        } else {
            let features = fpfh_impl(
                &prepared.grid,
                &prepared.normals,
                &keypoints,
                params.feature_radius,
                true,
                MAX_NEIGHBOURS,
            );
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
    /// poorly (true matches ranked like random ones in trials). Of a keypoint's view features
    /// only those unlike the ones already kept are kept. Pairs do not change between views, so
    /// every point's neighbours and pair bins are found once.
    fn view_features(&self, keypoints: &[usize], params: &GlobalParams) -> Vec<(usize, Fpfh)> {
        let points = self.grid.points();
        let radius = params.feature_radius;
        let mut near = Vec::new();
        let table: Vec<Vec<Neighbour>> = (0..points.len())
            .map(|j| {
                let mut list = Vec::new();
                neighbours(
                    &self.grid,
                    &self.normals,
                    j,
                    radius,
                    true,
                    true,
                    MAX_NEIGHBOURS,
                    &mut near,
                    &mut list,
                );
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
                let Some(f) = combine(&own, found.iter().map(|(d, h)| (*d, h)), radius) else {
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
    fn keypoints(&self) -> Vec<usize> {
        let mut ids: Vec<usize> = self.features.iter().map(|f| f.0).collect();
        ids.dedup();
        ids
    }

    fn point(&self, i: usize) -> Point3<f64> {
        self.grid.points()[i]
    }
}

/// A model keypoint matched to a scene keypoint by feature.
#[derive(Debug, Clone, Copy)]
struct Correspondence {
    /// Point indices, to keep a group one-to-one.
    model: usize,
    scene: usize,
    m: Point3<f64>,
    s: Point3<f64>,
    distance: f32,
}

/// Squared L2 distance between features.
fn feature_distance(a: &Fpfh, b: &Fpfh) -> f32 {
    // Eight lanes, so that the compiler can vectorise what a serial f32 sum forbids.
    let mut lanes = [0f32; 8];
    for (ca, cb) in a[..32].chunks_exact(8).zip(b[..32].chunks_exact(8)) {
        for ((l, x), y) in lanes.iter_mut().zip(ca).zip(cb) {
            *l += (x - y) * (x - y);
        }
    }
    let last = a[32] - b[32];
    lanes.iter().sum::<f32>() + last * last
}

/// Each model feature with its `k` nearest scene features; a (model point, scene point) pair
/// found through several views once, at its best distance. Best matches first.
fn correspond(model: &Prepared, scene: &Prepared, k: usize) -> Vec<Correspondence> {
    let mut out: Vec<Correspondence> = Vec::with_capacity(model.features.len() * k);
    let mut best: Vec<(f32, usize)> = Vec::with_capacity(k + 1);
    for (mp, mf) in &model.features {
        best.clear();
        for (si, (_, sf)) in scene.features.iter().enumerate() {
            let d = feature_distance(mf, sf);
            if best.len() < k || best.last().is_some_and(|&(w, _)| d < w) {
                let at = best.partition_point(|&(w, _)| w <= d);
                best.insert(at, (d, si));
                best.truncate(k);
            }
        }
        for &(d, si) in &best {
            let sp = scene.features[si].0;
            out.push(Correspondence {
                model: *mp,
                scene: sp,
                m: model.point(*mp),
                s: scene.point(sp),
                distance: d,
            });
        }
    }
    out.sort_by(|a, b| {
        a.model
            .cmp(&b.model)
            .then(a.scene.cmp(&b.scene))
            .then(a.distance.total_cmp(&b.distance))
    });
    out.dedup_by(|later, first| later.model == first.model && later.scene == first.scene);
    out.sort_by(|a, b| {
        a.distance
            .total_cmp(&b.distance)
            .then(a.model.cmp(&b.model))
            .then(a.scene.cmp(&b.scene))
    });
    out
}

/// Pairwise geometric consistency (Chen & Bhanu 2007, the test of PCL's
/// `GeometricConsistencyGrouping`): two correspondences are consistent when they share no point
/// and their model and scene distances agree within `tolerance`. For each correspondence, the
/// others consistent with it, in increasing order.
fn consistency_graph(corr: &[Correspondence], tolerance: f64) -> Vec<Vec<u32>> {
    let mut graph: Vec<Vec<u32>> = vec![Vec::new(); corr.len()];
    for (a, ca) in corr.iter().enumerate() {
        for (b, cb) in corr.iter().enumerate().skip(a + 1) {
            if ca.model != cb.model
                && ca.scene != cb.scene
                && ((ca.m - cb.m).norm() - (ca.s - cb.s).norm()).abs() < tolerance
            {
                graph[a].push(b as u32);
                graph[b].push(a as u32);
            }
        }
    }
    graph
}

/// Pose hypotheses from mutually consistent triples of correspondences (a seed, one of its
/// consistent neighbours and one consistent with both) drawn by `rng`, each grown into the
/// group of the seed's consistent neighbours that its pose maps within twice `tolerance`, and
/// refitted to the group (Kabsch). Greedy grouping as PCL's fails here: with a few percent of
/// the feature matches right, early chance agreements lock the true ones out of a group, while
/// random consistent triples hit the true core within a few hundred draws. Returns the
/// hypotheses as (group size, pose), largest groups first, without near-duplicate poses, at
/// most `MAX_PRESCORED`; and the largest group seen.
fn hypotheses(
    corr: &[Correspondence],
    graph: &[Vec<u32>],
    centre: &Point3<f64>,
    params: &GlobalParams,
    rng: &mut ChaCha8Rng,
) -> (Vec<(usize, Isometry3<f64>)>, usize) {
    let tol = params.consistency_tolerance;
    let seeds: Vec<usize> = (0..corr.len())
        .filter(|&i| graph[i].len() + 1 >= params.min_group_size)
        .collect();
    if seeds.is_empty() {
        // No correspondence has enough consistent others to make a group.
        return (Vec::new(), graph.iter().map(|g| g.len() + 1).max().unwrap_or(0));
    }
    let consistent = |a: usize, b: usize| graph[a].binary_search(&(b as u32)).is_ok();
    let mut found: Vec<(usize, Isometry3<f64>)> = Vec::new();
    let mut largest = 0;
    let mut group: Vec<(Point3<f64>, Point3<f64>)> = Vec::new();
    for _ in 0..params.ransac_iterations {
        let a = seeds[rng.random_range(0..seeds.len())];
        let near = &graph[a];
        let b = near[rng.random_range(0..near.len())] as usize;
        let Some(c) = (0..8)
            .map(|_| near[rng.random_range(0..near.len())] as usize)
            .find(|&c| c != b && consistent(b, c))
        else {
            continue;
        };
        let (ma, mb, mc) = (corr[a].m, corr[b].m, corr[c].m);
        // Near-collinear triples leave the rotation about their line free.
        let area = (mb - ma).cross(&(mc - ma)).norm() / 2.0;
        if area.is_nan() || area <= 4.0 * tol * tol {
            continue;
        }
        let Some(t) = kabsch(&[(ma, corr[a].s), (mb, corr[b].s), (mc, corr[c].s)]) else {
            continue;
        };
        group.clear();
        group.push((ma, corr[a].s));
        group.extend(
            near.iter()
                .map(|&i| &corr[i as usize])
                .filter(|x| (t * x.m - x.s).norm() < 2.0 * tol)
                .map(|x| (x.m, x.s)),
        );
        largest = largest.max(group.len());
        if group.len() < params.min_group_size {
            continue;
        }
        let Some(t) = kabsch(&group) else { continue };
        found.push((group.len(), t));
    }
    // Stable: equal sizes keep the order drawn.
    found.sort_by_key(|x| std::cmp::Reverse(x.0));
    // Many draws find the same pose: one of each (poses compared where they put `centre`, the
    // model's, as its frame's origin may lie far off).
    let mut distinct: Vec<(usize, Isometry3<f64>)> = Vec::new();
    for (n, t) in found {
        let same = |u: &Isometry3<f64>| {
            (u * centre - t * centre).norm() < 2.0 * params.keypoint_voxel && u.rotation.angle_to(&t.rotation) < 0.2
        };
        if !distinct.iter().any(|(_, u)| same(u)) {
            distinct.push((n, t));
            if distinct.len() == MAX_PRESCORED {
                break;
            }
        }
    }
    (distinct, largest)
}

/// The rigid motion taking the first points of `pairs` onto the second, least squares
/// (Kabsch/Umeyama without scale). `None` for fewer than 3 pairs or a non-finite result.
fn kabsch(pairs: &[(Point3<f64>, Point3<f64>)]) -> Option<Isometry3<f64>> {
    if pairs.len() < 3 {
        return None;
    }
    let n = pairs.len() as f64;
    let ca = pairs.iter().fold(Vector3::zeros(), |s, (a, _)| s + a.coords) / n;
    let cb = pairs.iter().fold(Vector3::zeros(), |s, (_, b)| s + b.coords) / n;
    let h = pairs.iter().fold(Matrix3::zeros(), |h, (a, b)| {
        h + (a.coords - ca) * (b.coords - cb).transpose()
    });
    let svd = h.svd(true, true);
    let (u, v) = (svd.u?, svd.v_t?.transpose());
    // Flip the weakest axis if the best orthogonal fit is a reflection.
    let d = (v * u.transpose()).determinant().signum();
    let r = v * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * u.transpose();
    if !r.iter().all(|x| x.is_finite()) {
        return None;
    }
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    let t = cb - rotation * ca;
    t.iter()
        .all(|x| x.is_finite())
        .then(|| Isometry3::from_parts(Translation3::from(t), rotation))
}

/// Model point `i` moved by `t`, and the nearest scene point within `reach` with its normal,
/// if that normal agrees with the moved model normal.
fn nearest_agreeing(
    model: &Prepared,
    scene: &Prepared,
    t: &Isometry3<f64>,
    i: usize,
    reach: f64,
) -> Option<(Point3<f64>, Point3<f64>, Vector3<f64>)> {
    let n = t.rotation * model.normals[i]?;
    let p = t * model.point(i);
    if !in_range(&p) {
        return None;
    }
    let (j, _) = scene.near.nearest(&p, reach)?;
    let ns = scene.normals[j]?;
    (ns.dot(&n) > NORMAL_AGREEMENT).then(|| (p, scene.point(j), ns))
}

/// One Gauss-Newton step of point-to-plane ICP: the small motion minimising Σ (n·(Δp − q))²
/// over `pairs` of (moved model point, scene point, normal), composed onto `t`. The motion is
/// a turn about the pairs' centroid and a shift (about a far origin the two would be tangled).
/// `None` when the pairs leave some motion unconstrained, or the step would shift farther than
/// `longest` or turn more than ~30°: a step that far is not a refinement.
fn point_to_plane_step(
    t: &Isometry3<f64>,
    pairs: &[(Point3<f64>, Point3<f64>, Vector3<f64>)],
    longest: f64,
) -> Option<Isometry3<f64>> {
    let centre = pairs.iter().fold(Vector3::zeros(), |s, (_, q, _)| s + q.coords) / pairs.len().max(1) as f64;
    let mut a = Matrix6::zeros();
    let mut b = Vector6::zeros();
    for (p, q, n) in pairs {
        let c = (p.coords - centre).cross(n);
        let row = Vector6::new(c.x, c.y, c.z, n.x, n.y, n.z);
        a += row * row.transpose();
        b -= row * n.dot(&(p - q));
    }
    // A little damping, relative to the problem's scale, so that a weakly constrained motion
    // stays put instead of running off.
    a += Matrix6::identity() * (1e-6 * a.trace().max(f64::MIN_POSITIVE));
    let x = a.cholesky()?.solve(&b);
    let (turn, shift) = (Vector3::new(x[0], x[1], x[2]), Vector3::new(x[3], x[4], x[5]));
    if !(turn.norm() < 0.5 && shift.norm() < longest) {
        return None;
    }
    // p ↦ R (p − c) + c + shift.
    let rotation = UnitQuaternion::from_scaled_axis(turn);
    let step = Isometry3::from_parts(Translation3::from(centre + shift - rotation * centre), rotation);
    Some(step * t)
}

/// ICP from `start`: point-to-plane steps, pairing each scene point near the moved model with
/// the nearest model point (on the model's normal), the pairing distance shrinking from two
/// keypoint spacings to twice the inlier distance. Pairing from the scene's side matters: the
/// scene sees one side, and model points paired toward it would drag the hidden rim onto the
/// visible one (7° of bias in trials). Pairs whose normals disagree are ignored (the ground
/// beside the stone). `None` if it runs into one of the `done` poses.
fn refine(
    model: &Prepared,
    scene: &Prepared,
    start: Isometry3<f64>,
    done: &[Isometry3<f64>],
    params: &GlobalParams,
) -> Option<Isometry3<f64>> {
    let mut t = start;
    let floor = 2.0 * params.inlier_distance;
    let mut reach = (2.0 * params.keypoint_voxel).max(floor);
    // The scene points that could pair, from the start pose: ICP moves it little.
    let c = t * model.centre;
    let wide = model.radius + 2.0 * reach;
    let candidates: Vec<usize> = (0..scene.grid.len())
        .filter(|&j| (scene.point(j) - c).norm_squared() <= wide * wide)
        .collect();
    let mut pairs = Vec::new();
    for iteration in 0..params.icp_iterations {
        // Hypotheses often converge to one pose: once this one meets a pose already refined,
        // the rest of the work would repeat that one's.
        if iteration >= 3
            && done.iter().any(|d| {
                (d * model.centre - t * model.centre).norm() < 0.5 * params.inlier_distance
                    && d.rotation.angle_to(&t.rotation) < 0.01
            })
        {
            return None;
        }
        let inverse = t.inverse();
        let c = t * model.centre;
        let bound = model.radius + reach;
        pairs.clear();
        for &j in &candidates {
            let q = scene.point(j);
            let Some(nq) = scene.normals[j].filter(|_| (q - c).norm_squared() <= bound * bound) else {
                continue;
            };
            let Some((i, _)) = model.near.nearest(&(inverse * q), reach) else {
                continue;
            };
            let Some(nm) = model.normals[i] else { continue };
            let n = t.rotation * nm;
            if n.dot(&nq) > NORMAL_AGREEMENT {
                pairs.push((t * model.point(i), q, n));
            }
        }
        if pairs.len() < MIN_ICP_PAIRS {
            break;
        }
        let Some(next) = point_to_plane_step(&t, &pairs, 2.0 * reach) else {
            break;
        };
        let (moved, turned) = (
            (next * model.centre - t * model.centre).norm(),
            next.rotation.angle_to(&t.rotation),
        );
        t = next;
        // Converged (a tenth of a millimetre, a hundredth of a degree) once the reach is down.
        if reach <= floor && moved < 1e-4 && turned < 2e-4 {
            break;
        }
        reach = (reach * 0.8).max(floor);
    }
    Some(t)
}

/// How well the scene bears out a pose; see [`GlobalMatch`] for the fields.
#[derive(Debug, Clone, Copy)]
struct Evidence {
    inliers: usize,
    model_points: usize,
    agreeing: usize,
    keypoints: usize,
}

impl Evidence {
    fn coverage(&self) -> f64 {
        if self.model_points > 0 {
            self.inliers as f64 / self.model_points as f64
        } else {
            0.0
        }
    }

    fn agreement(&self) -> f64 {
        if self.keypoints > 0 {
            self.agreeing as f64 / self.keypoints as f64
        } else {
            0.0
        }
    }

    fn ratio(&self) -> f64 {
        (self.coverage() * self.agreement()).sqrt()
    }
}

/// Whether model point `i` moved by `t` lies on the scene's surface: within `tolerance` of the
/// tangent plane of a scene point with an agreeing normal, no farther than a voxel and
/// `tolerance` away.
fn supported(
    model: &Prepared,
    scene: &Prepared,
    t: &Isometry3<f64>,
    i: usize,
    tolerance: f64,
    params: &GlobalParams,
) -> bool {
    nearest_agreeing(model, scene, t, i, tolerance + params.feature_voxel)
        .is_some_and(|(p, q, n)| n.dot(&(p - q)).abs() < tolerance)
}

fn evidence(
    model: &Prepared,
    scene: &Prepared,
    corr: &[Correspondence],
    keypoints: usize,
    t: &Isometry3<f64>,
    params: &GlobalParams,
) -> Evidence {
    let model_points = model.normals.iter().filter(|n| n.is_some()).count();
    let inliers = (0..model.grid.len())
        .filter(|&i| supported(model, scene, t, i, params.inlier_distance, params))
        .count();
    let mut agreeing: Vec<usize> = corr
        .iter()
        .filter(|c| (t * c.m - c.s).norm() < params.consistency_tolerance)
        .map(|c| c.model)
        .collect();
    agreeing.sort_unstable();
    agreeing.dedup();
    Evidence {
        inliers,
        model_points,
        agreeing: agreeing.len(),
        keypoints,
    }
}

/// Finds `model` in `scene` without an initial guess.
///
/// The model is points with outward normals in its own frame (e.g. `Mesh::sample_surface`); the
/// scene is points with normals (`None` where unknown) oriented toward the sensor (as
/// `grid::estimate_normals` with the viewpoint gives them), which on a seen surface is outward
/// too. The given normals only orient normals fitted afresh. Scene points that are not finite
/// (no-returns) are skipped; a non-finite model point is an error.
///
/// Both clouds are averaged at `feature_voxel` and given PCA normals (`normal_radius`).
/// Keypoints are taken every `keypoint_voxel` on the model and `scene_keypoint_voxel` on the
/// scene, where the normals spread (`min_normal_spread`), with FPFH features
/// (`feature_radius`; the model's as seen from many directions, as a one-sided scan would see
/// it). Each model feature is paired with its `matches_per_feature` nearest scene features.
/// Pose hypotheses come from triples of pairwise-consistent correspondences
/// (|d_model(i,j) − d_scene(i,j)| < `consistency_tolerance`), each grown into its consistent
/// group and fitted by Kabsch; those whose keypoints best lie on the scene are refined by ICP
/// and scored by [`GlobalMatch::inlier_ratio`]. The best pose is refused with `TooFewInliers`
/// when its ratio is below `min_inlier_ratio`.
///
/// Deterministic for the same inputs and `seed`. Single-threaded; in trials (release build) a
/// 2.5k-point model took 0.25–0.5 s CPU in a 28k-point scene and 0.4–0.6 s in 57k points, more
/// the noisier the scan.
pub fn register_global(
    model: &[(Point3<f64>, Vector3<f64>)],
    scene: &[Point3<f64>],
    scene_normals: &[Option<Vector3<f64>>],
    params: &GlobalParams,
) -> Result<GlobalMatch, GlobalError> {
    params.validate()?;
    if scene_normals.len() != scene.len() {
        return Err(GlobalError::LengthMismatch {
            points: scene.len(),
            normals: scene_normals.len(),
        });
    }
    if let Some(index) = model
        .iter()
        .position(|(p, n)| !in_range(p) || !n.iter().all(|c| c.is_finite()))
    {
        return Err(GlobalError::NonFinite { what: "model", index });
    }
    if model.len() < MIN_POINTS {
        return Err(GlobalError::TooFewPoints {
            what: "model",
            got: model.len(),
            need: MIN_POINTS,
        });
    }
    let (scene_points, scene_orient): (Vec<Point3<f64>>, Vec<Option<Vector3<f64>>>) = scene
        .iter()
        .zip(scene_normals)
        .filter(|(p, _)| in_range(p))
        .map(|(p, n)| (*p, n.filter(|n| n.iter().all(|c| c.is_finite()))))
        .unzip();
    if scene_points.len() < MIN_POINTS {
        return Err(GlobalError::TooFewPoints {
            what: "scene (finite points)",
            got: scene_points.len(),
            need: MIN_POINTS,
        });
    }
    let (model_points, model_orient): (Vec<Point3<f64>>, Vec<Option<Vector3<f64>>>) =
        model.iter().map(|(p, n)| (*p, Some(*n))).unzip();
    let model = Prepared::new(
        "model",
        &model_points,
        &model_orient,
        params.keypoint_voxel,
        true,
        params,
    )?;
    let scene = Prepared::new(
        "scene",
        &scene_points,
        &scene_orient,
        params.scene_keypoint_voxel,
        false,
        params,
    )?;

    let corr = correspond(&model, &scene, params.matches_per_feature);
    let graph = consistency_graph(&corr, params.consistency_tolerance);
    let mut rng = ChaCha8Rng::seed_from_u64(params.seed);
    let (candidates, largest) = hypotheses(&corr, &graph, &model.centre, params, &mut rng);
    let keypoints = model.keypoints();
    // ICP is the dear part: only the hypotheses whose model keypoints best lie on the scene
    // already (at the grouping's tolerance) are refined.
    let mut ranked: Vec<(usize, usize, Isometry3<f64>)> = candidates
        .iter()
        .map(|&(size, t)| {
            (
                keypoints
                    .iter()
                    .filter(|&&i| supported(&model, &scene, &t, i, params.consistency_tolerance, params))
                    .count(),
                size,
                t,
            )
        })
        .collect();
    ranked.sort_by_key(|r| std::cmp::Reverse(r.0));
    let mut best: Option<(Evidence, Isometry3<f64>, usize)> = None;
    let mut done = Vec::new();
    for &(_, size, start) in ranked.iter().take(params.max_hypotheses) {
        let Some(t) = refine(&model, &scene, start, &done, params) else {
            continue;
        };
        done.push(t);
        let e = evidence(&model, &scene, &corr, keypoints.len(), &t, params);
        if best.as_ref().is_none_or(|b| e.ratio() > b.0.ratio()) {
            best = Some((e, t, size));
        }
    }
    let Some((e, scene_from_model, group_size)) = best else {
        return Err(GlobalError::NoConsistentGroup {
            largest,
            need: params.min_group_size,
        });
    };
    let inlier_ratio = e.ratio();
    if inlier_ratio.is_nan() || inlier_ratio < params.min_inlier_ratio {
        return Err(GlobalError::TooFewInliers {
            ratio: inlier_ratio,
            min: params.min_inlier_ratio,
        });
    }
    Ok(GlobalMatch {
        scene_from_model,
        inlier_ratio,
        coverage: e.coverage(),
        inliers: e.inliers,
        model_points: e.model_points,
        agreement: e.agreement(),
        agreeing_keypoints: e.agreeing,
        model_keypoints: e.keypoints,
        correspondences: corr.len(),
        group_size,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::{Mesh, cuboid, icosphere};

    /// An irregular stone about 0.8 × 0.5 × 0.4 m: an egg-shaped ellipsoid with deterministic
    /// bumps, cut by four flat fracture faces (one the bed), so that no symmetry makes its pose
    /// ambiguous.
    fn stone() -> Mesh {
        let cuts = [
            (Vector3::new(0.0, 0.0, -1.0), 0.15),
            (Vector3::new(0.3, 0.9, 0.1), 0.2),
            (Vector3::new(0.95, -0.2, 0.25), 0.36),
            (Vector3::new(-0.4, 0.1, 0.9), 0.17),
        ];
        let mut m = icosphere(4);
        for v in &mut m.vertices {
            let d = v.coords;
            let bump = 1.0
                + 0.08 * (3.0 * d.x + 1.0).sin() * (2.0 * d.y - 0.5).cos()
                + 0.05 * (5.0 * d.z + 2.0 * d.x).sin()
                + 0.03 * (7.0 * d.y + 3.0 * d.z).cos();
            let egg = 1.0 + 0.3 * d.x;
            let mut p = Vector3::new(0.42 * d.x * bump, 0.27 * d.y * bump * egg, 0.22 * d.z * bump * egg);
            for (n, depth) in &cuts {
                let n = n.normalize();
                let over = n.dot(&p) - depth;
                if over > 0.0 {
                    p -= n * over;
                }
            }
            *v = Point3::from(p);
        }
        m
    }

    /// A rounder lump of another shape, for clutter.
    fn lump(radius: f64) -> Mesh {
        let mut m = icosphere(3);
        for v in &mut m.vertices {
            let d = v.coords;
            let bump = 1.0 + 0.15 * (4.0 * d.y + 0.3).sin() * (3.0 * d.z).sin() + 0.1 * (2.0 * d.x - d.z).cos();
            *v = Point3::from(d * radius * bump);
        }
        m
    }

    fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
        // Box-Muller; 1 - u keeps the logarithm's argument in (0, 1].
        let u1: f64 = 1.0 - rng.random::<f64>();
        let u2: f64 = rng.random::<f64>();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }

    fn jitter(p: Point3<f64>, sigma: f64, rng: &mut ChaCha8Rng) -> Point3<f64> {
        p + Vector3::new(gaussian(rng), gaussian(rng), gaussian(rng)) * sigma
    }

    /// The surface of `mesh` moved by `pose`, only where it faces `view`.
    fn facing(mesh: &Mesh, pose: &Isometry3<f64>, view: &Point3<f64>) -> Vec<Point3<f64>> {
        mesh.sample_surface(0.02)
            .unwrap()
            .into_iter()
            .map(|(p, n)| (pose * p, pose.rotation * n))
            .filter(|(p, n)| n.dot(&(view - p)) > 0.0)
            .map(|(p, _)| p)
            .collect()
    }

    /// What a scanner at `view` sees of `points`: a z-buffer over directions (0.5° cells) keeps
    /// the points within 8 cm of the nearest in their cell, so the ground behind and under
    /// objects is shadowed as a LiDAR's would be.
    fn occlude(points: Vec<Point3<f64>>, view: &Point3<f64>) -> Vec<Point3<f64>> {
        let res = 0.5f64.to_radians();
        let key = |p: &Point3<f64>| {
            let d = p - view;
            (
                (d.y.atan2(d.x) / res).floor() as i64,
                (d.z.atan2(d.xy().norm()) / res).floor() as i64,
            )
        };
        let mut front: std::collections::HashMap<(i64, i64), f64> = std::collections::HashMap::new();
        for p in &points {
            let r = (p - view).norm();
            let e = front.entry(key(p)).or_insert(r);
            *e = e.min(r);
        }
        points
            .into_iter()
            .filter(|p| (p - view).norm() <= front[&key(p)] + 0.08)
            .collect()
    }

    fn lowest(mesh: &Mesh, pose: &Isometry3<f64>) -> f64 {
        mesh.vertices.iter().map(|v| (pose * v).z).fold(f64::INFINITY, f64::min)
    }

    /// A site seen by a scanner 4.5 m off: noisy ground 4 m square around `centre`, a boulder,
    /// a block and a pebble on it, and the stone at `stone_pose` when given. Returns the points
    /// and their normals as a caller would estimate them.
    fn site(
        stone_pose: Option<&Isometry3<f64>>,
        centre: Point3<f64>,
        sigma: f64,
        seed: u64,
    ) -> (Vec<Point3<f64>>, Vec<Option<Vector3<f64>>>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let view = centre + Vector3::new(-3.0, -2.0, 2.5);
        let ground = match stone_pose {
            Some(pose) => lowest(&stone(), pose) - 0.01,
            None => centre.z - 0.3,
        };
        let mut points = Vec::new();
        if let Some(pose) = stone_pose {
            points.extend(facing(&stone(), pose, &view));
        }
        // A boulder twice the stone's size, a block and a pebble.
        let clutter = [
            (
                lump(0.55),
                Isometry3::new(Vector3::new(1.4, 0.9, 0.0), Vector3::new(0.4, 1.0, -0.3)),
            ),
            (
                cuboid(Vector3::new(0.3, 0.25, 0.2)),
                Isometry3::new(Vector3::new(-0.5, 1.3, 0.0), Vector3::new(0.0, 0.0, 0.7)),
            ),
            (
                lump(0.15),
                Isometry3::new(Vector3::new(0.9, -0.8, 0.0), Vector3::new(-1.0, 0.2, 0.5)),
            ),
        ];
        for (mesh, offset) in clutter {
            let mut pose =
                Isometry3::from_parts(Translation3::from(centre.coords), UnitQuaternion::identity()) * offset;
            pose.translation.vector.z += ground - lowest(&mesh, &pose);
            points.extend(facing(&mesh, &pose, &view));
        }
        let step = 0.025;
        for i in 0..160 {
            for j in 0..160 {
                points.push(Point3::new(
                    centre.x - 2.0 + i as f64 * step,
                    centre.y - 2.0 + j as f64 * step,
                    ground,
                ));
            }
        }
        let points: Vec<Point3<f64>> = occlude(points, &view)
            .into_iter()
            .map(|p| jitter(p, sigma, &mut rng))
            .collect();
        let grid = PointGrid::new(points.clone(), 0.1);
        let normals = crate::grid::estimate_normals(&grid, 0.1, 5, Some(&view));
        (points, normals)
    }

    fn true_pose() -> Isometry3<f64> {
        // 2.3 rad about a skew axis, several metres away.
        let axis = Vector3::new(0.3, -0.5, 0.8).normalize();
        Isometry3::new(Vector3::new(4.2, -2.7, 0.9), axis * 2.3)
    }

    #[test]
    fn fpfh_is_invariant_to_rigid_motion() {
        let samples = stone().sample_surface(0.03).unwrap();
        let points: Vec<Point3<f64>> = samples.iter().map(|s| s.0).collect();
        let normals: Vec<Option<Vector3<f64>>> = samples.iter().map(|s| Some(s.1)).collect();
        let keypoints: Vec<usize> = (0..points.len()).step_by(37).collect();
        let before = fpfh_features(&PointGrid::new(points.clone(), 0.25), &normals, &keypoints, 0.25);
        let motion = Isometry3::new(Vector3::new(-3.0, 7.5, 1.2), Vector3::new(1.9, -0.7, 0.4));
        let moved: Vec<Point3<f64>> = points.iter().map(|p| motion * p).collect();
        let moved_normals: Vec<Option<Vector3<f64>>> = normals.iter().map(|n| n.map(|n| motion.rotation * n)).collect();
        let after = fpfh_features(&PointGrid::new(moved, 0.25), &moved_normals, &keypoints, 0.25);
        let l1 = |a: &Fpfh, b: &Fpfh| a.iter().zip(b).map(|(x, y)| (x - y).abs()).sum::<f32>();
        let mut compared = Vec::new();
        for (a, b) in before.iter().zip(&after) {
            match (a, b) {
                (Some(a), Some(b)) => {
                    assert!((a[..11].iter().sum::<f32>() - 100.0).abs() < 1e-3);
                    assert!(l1(a, b) < 0.5, "feature moved by {}", l1(a, b));
                    compared.push(*a);
                }
                (None, None) => {}
                _ => panic!("a feature appeared or vanished under a rigid motion"),
            }
        }
        assert!(compared.len() >= 20, "{} features", compared.len());
        // Not vacuous: different places on the stone have clearly different features.
        let spread = compared.iter().map(|f| l1(f, &compared[0])).fold(0.0, f32::max);
        assert!(spread > 20.0, "features barely differ ({spread})");
        // Flipping the normals changes them: the features see orientation.
        let flipped: Vec<Option<Vector3<f64>>> = normals
            .iter()
            .enumerate()
            .map(|(i, n)| n.map(|n| if i % 2 == 0 { -n } else { n }))
            .collect();
        let other = fpfh_features(&PointGrid::new(points.clone(), 0.25), &flipped, &keypoints, 0.25);
        let changed = before
            .iter()
            .zip(&other)
            .filter(|(a, b)| matches!((a, b), (Some(a), Some(b)) if l1(a, b) > 5.0))
            .count();
        assert!(changed > compared.len() / 2);
    }

    /// This thread's CPU time, where Linux tells it (wall time misleads on a shared machine).
    fn thread_cpu() -> Option<std::time::Duration> {
        let stat = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
        Some(std::time::Duration::from_nanos(
            stat.split_whitespace().next()?.parse().ok()?,
        ))
    }

    fn pose_error(found: &Isometry3<f64>, truth: &Isometry3<f64>) -> (f64, f64) {
        (
            (found.rotation.inverse() * truth.rotation).angle().to_degrees(),
            (found * Point3::origin() - truth * Point3::origin()).norm(),
        )
    }

    #[test]
    fn finds_a_half_seen_stone_in_clutter() {
        let pose = true_pose();
        let model = stone().sample_surface(0.02).unwrap();
        for (sigma, seed) in [(0.02, 7), (0.03, 9)] {
            let (scene, normals) = site(Some(&pose), pose * Point3::origin(), sigma, seed);
            let (start, cpu) = (std::time::Instant::now(), thread_cpu());
            let found = register_global(&model, &scene, &normals, &GlobalParams::default());
            let (elapsed, cpu) = (start.elapsed(), thread_cpu().zip(cpu).map(|(b, a)| b - a));
            println!(
                "σ {sigma}: model {} points, scene {} points: {elapsed:?} wall, {cpu:?} CPU: {found:?}",
                model.len(),
                scene.len()
            );
            let found = found.unwrap();
            let (angle, offset) = pose_error(&found.scene_from_model, &pose);
            println!(
                "σ {sigma}: pose error {angle:.2}°, {:.1} cm; inlier ratio {:.3} (coverage {:.3}, agreement {:.3})",
                offset * 100.0,
                found.inlier_ratio,
                found.coverage,
                found.agreement
            );
            assert!(angle < 5.0, "σ {sigma}: rotation off by {angle}°");
            assert!(offset < 0.05, "σ {sigma}: position off by {offset} m");
            // Well clear of the 0.2 gate.
            assert!(found.inlier_ratio > 0.25, "σ {sigma}: ratio {}", found.inlier_ratio);
        }
    }

    #[test]
    fn clutter_without_the_stone_is_not_a_match() {
        let model = stone().sample_surface(0.02).unwrap();
        for (sigma, seed) in [(0.02, 8), (0.03, 8)] {
            let (scene, normals) = site(None, true_pose() * Point3::origin(), sigma, seed);
            let found = register_global(&model, &scene, &normals, &GlobalParams::default());
            println!("σ {sigma}, clutter only: {found:?}");
            match found {
                Err(GlobalError::TooFewInliers { ratio, min }) => assert!(ratio < min),
                Err(GlobalError::NoConsistentGroup { .. }) => {}
                other => panic!("σ {sigma}: a match in a scene without the stone: {other:?}"),
            }
        }
    }

    #[test]
    fn registration_is_deterministic() {
        let pose = true_pose();
        let model = stone().sample_surface(0.03).unwrap();
        let (scene, normals) = site(Some(&pose), pose * Point3::origin(), 0.02, 11);
        let params = GlobalParams::default();
        let first = register_global(&model, &scene, &normals, &params);
        assert_eq!(first, register_global(&model, &scene, &normals, &params));
        // Another seed draws other triples but finds the same stone.
        let other = register_global(&model, &scene, &normals, &GlobalParams { seed: 99, ..params }).unwrap();
        let (angle, offset) = pose_error(&other.scene_from_model, &pose);
        assert!(angle < 5.0 && offset < 0.05, "{angle}° {offset} m");
        let (angle, offset) = pose_error(&first.unwrap().scene_from_model, &pose);
        assert!(angle < 5.0 && offset < 0.05, "{angle}° {offset} m");
    }

    #[test]
    fn pair_features_ignore_order_and_atan2_is_close() {
        let (p1, n1) = (Point3::new(0.1, -0.2, 0.3), Vector3::new(0.2, 0.1, 1.0).normalize());
        let (p2, n2) = (Point3::new(0.3, 0.05, 0.25), Vector3::new(-0.5, 0.3, 0.8).normalize());
        let (a, b) = (
            pair_features(&p1, &n1, &p2, &n2).unwrap(),
            pair_features(&p2, &n2, &p1, &n1).unwrap(),
        );
        assert!(
            (a.0 - b.0).abs() < 1e-12 && (a.1 - b.1).abs() < 1e-12 && (a.2 - b.2).abs() < 1e-12,
            "{a:?} {b:?}"
        );
        assert!(pair_features(&p1, &n1, &p1, &n1).is_none());
        let mut worst = 0f64;
        for i in 0..20_000 {
            let angle = i as f64 * 0.003_7 - 37.0;
            for r in [1e-3, 0.7, 5.0] {
                let (y, x) = (r * angle.sin(), r * angle.cos());
                worst = worst.max((fast_atan2(y, x) - y.atan2(x)).abs());
            }
        }
        assert!(worst < 1e-5, "{worst}");
        assert_eq!(fast_atan2(0.0, 0.0), 0.0);
    }

    #[test]
    fn bad_input_is_an_error() {
        let model = stone().sample_surface(0.03).unwrap();
        let (scene, normals) = site(Some(&true_pose()), true_pose() * Point3::origin(), 0.02, 9);
        let params = GlobalParams::default();
        assert!(matches!(
            register_global(&[], &scene, &normals, &params),
            Err(GlobalError::TooFewPoints { what: "model", .. })
        ));
        let mut nan_model = model.clone();
        nan_model[5].0.x = f64::NAN;
        assert_eq!(
            register_global(&nan_model, &scene, &normals, &params),
            Err(GlobalError::NonFinite {
                what: "model",
                index: 5
            })
        );
        let mut bad_normal_model = model.clone();
        bad_normal_model[3].1.y = f64::INFINITY;
        assert_eq!(
            register_global(&bad_normal_model, &scene, &normals, &params),
            Err(GlobalError::NonFinite {
                what: "model",
                index: 3
            })
        );
        assert!(matches!(
            register_global(&model, &scene, &normals[1..], &params),
            Err(GlobalError::LengthMismatch { .. })
        ));
        assert!(matches!(
            register_global(&model, &[], &[], &params),
            Err(GlobalError::TooFewPoints { .. })
        ));
        let nan_scene = vec![Point3::new(f64::NAN, 0.0, 0.0); 100];
        assert!(matches!(
            register_global(&model, &nan_scene, &vec![None; 100], &params),
            Err(GlobalError::TooFewPoints { .. })
        ));
        let huge = vec![Point3::new(1e12, 0.0, 0.0); 100];
        assert!(matches!(
            register_global(&model, &huge, &vec![None; 100], &params),
            Err(GlobalError::TooFewPoints { .. })
        ));
        let mut far_model = model.clone();
        far_model[7].0.z = 1e9;
        assert_eq!(
            register_global(&far_model, &scene, &normals, &params),
            Err(GlobalError::NonFinite {
                what: "model",
                index: 7
            })
        );
        // A flat scene has no curved place to take a keypoint.
        let plane: Vec<Point3<f64>> = (0..4000)
            .map(|i| Point3::new((i % 60) as f64 * 0.03, (i / 60) as f64 * 0.03, 0.0))
            .collect();
        assert!(matches!(
            register_global(&model, &plane, &vec![Some(Vector3::z()); plane.len()], &params),
            Err(GlobalError::NoFeatures { what: "scene", .. })
        ));
        // No scene normals: nothing to orient features by.
        assert!(matches!(
            register_global(&model, &scene, &vec![None; scene.len()], &params),
            Err(GlobalError::NoFeatures { what: "scene", .. })
        ));
        for bad in [
            GlobalParams {
                feature_radius: f64::NAN,
                ..params.clone()
            },
            GlobalParams {
                keypoint_voxel: -1.0,
                ..params.clone()
            },
            GlobalParams {
                feature_voxel: 1e-6,
                ..params.clone()
            },
            GlobalParams {
                min_inlier_ratio: 2.0,
                ..params.clone()
            },
            GlobalParams {
                min_group_size: 2,
                ..params.clone()
            },
        ] {
            assert!(
                matches!(
                    register_global(&model, &scene, &normals, &bad),
                    Err(GlobalError::BadParam { .. })
                ),
                "{bad:?}"
            );
        }
        // A few NaN returns in the scene are skipped, not fatal.
        let mut holes = scene.clone();
        holes[10] = Point3::new(f64::NAN, f64::NAN, f64::NAN);
        assert!(register_global(&model, &holes, &normals, &params).is_ok());
        // Features: bad indices, short normals and NaN points give None, not a panic.
        let points: Vec<Point3<f64>> = model.iter().map(|s| s.0).collect();
        let mut with_nan = points.clone();
        with_nan[0] = Point3::new(f64::NAN, 0.0, 0.0);
        let grid = PointGrid::new(with_nan, 0.25);
        let out = fpfh_features(&grid, &[Some(Vector3::z())], &[0, 1, points.len() + 3], 0.25);
        assert_eq!(out, vec![None, None, None]);
        let mut far = points.clone();
        far[2] = Point3::new(1e12, -1e12, 0.0);
        let all: Vec<Option<Vector3<f64>>> = model.iter().map(|s| Some(s.1)).collect();
        let out = fpfh_features(&PointGrid::new(far, 0.25), &all, &[2, 3], 0.25);
        assert!(out[0].is_none() && out[1].is_some());
        assert!(fpfh_features(&grid, &[], &[1], f64::NAN)[0].is_none());
    }
}
