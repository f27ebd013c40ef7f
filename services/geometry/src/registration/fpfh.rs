//! FPFH descriptors (Rusu, Blodow & Beetz, ICRA 2009): Darboux-frame pair angles binned into a
//! simplified histogram per point, and each point's histogram combined with its neighbours'.

use nalgebra::{Point3, Vector3};

use super::in_range;
use crate::angle::fast_atan2;
use crate::grid::PointGrid;

/// Fast Point Feature Histogram: 11 bins each of theta, alpha and phi (in that order), each
/// block normalised to sum to 100.
pub type Fpfh = [f32; 33];

const BINS: usize = 11;
/// Fewest neighbours with normals for a point's histogram to mean anything.
pub(super) const MIN_NEIGHBOURS: usize = 5;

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

/// The bin of `value` in `[lo, hi]`, clamped (rounding can step just outside).
fn bin(value: f64, lo: f64, hi: f64) -> u8 {
    let b = ((value - lo) / (hi - lo) * BINS as f64).floor();
    (b.max(0.0) as usize).min(BINS - 1) as u8
}

/// A neighbour of a point: its index, distance, and the bins of the pair's (theta, alpha, phi),
/// `None` when the pair defines no frame or was not asked for.
#[derive(Debug, Clone, Copy)]
pub(super) struct Neighbour {
    pub(super) index: u32,
    pub(super) distance: f64,
    bins: Option<[u8; 3]>,
}

/// Where a point's neighbours are sought.
#[derive(Debug, Clone, Copy)]
pub(super) struct Neighbourhood {
    /// Radius, m.
    pub(super) radius: f64,
    /// Only neighbours whose normal is within 90° of the point's: the far side of a thin stone is
    /// no part of the surface a one-sided scan sees around the point.
    pub(super) facing: bool,
    /// About this many neighbours at most, every k-th as the grid lists them.
    pub(super) cap: usize,
}

/// The neighbours of point `j` in `hood` that have normals, into `out`, with their pair bins if
/// `bins` (else only the distances are wanted).
pub(super) fn neighbours(
    grid: &PointGrid,
    normals: &[Option<Vector3<f64>>],
    j: usize,
    hood: &Neighbourhood,
    bins: bool,
    near: &mut Vec<usize>,
    out: &mut Vec<Neighbour>,
) {
    out.clear();
    let points = grid.points();
    let (Some(p), Some(Some(n))) = (points.get(j), normals.get(j)) else {
        return;
    };
    grid.within(p, hood.radius, near);
    let stride = near.len().div_ceil(hood.cap.max(1)).max(1);
    for &i in near.iter().step_by(stride) {
        let Some(Some(ni)) = normals.get(i) else { continue };
        if i == j || (hood.facing && ni.dot(n) <= 0.0) {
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
pub(super) fn spfh<'a>(neighbours: impl Iterator<Item = &'a Neighbour>) -> Option<Fpfh> {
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
pub(super) fn combine<'a>(own: &Fpfh, neighbours: impl Iterator<Item = (f64, &'a Fpfh)>, radius: f64) -> Option<Fpfh> {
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
    let hood = Neighbourhood {
        radius,
        facing: false,
        cap: usize::MAX,
    };
    features_at(grid, &clean_normals(grid.points(), normals), keypoints, &hood)
}

/// [`fpfh_features`] over clean unit normals (one per point) and neighbours in `hood`.
pub(super) fn features_at(
    grid: &PointGrid,
    normals: &[Option<Vector3<f64>>],
    keypoints: &[usize],
    hood: &Neighbourhood,
) -> Vec<Option<Fpfh>> {
    let radius = hood.radius;
    if !(radius.is_finite() && radius > 0.0) {
        return vec![None; keypoints.len()];
    }
    let n = grid.len();
    // Each point's SPFH is needed by every keypoint near it: computed once, on demand.
    let mut cache: Vec<Option<Option<Fpfh>>> = vec![None; n];
    let mut spfh_of = |j: usize, near: &mut Vec<usize>, list: &mut Vec<Neighbour>| {
        *cache[j].get_or_insert_with(|| {
            neighbours(grid, normals, j, hood, true, near, list);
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
            neighbours(grid, normals, k, hood, false, &mut near, &mut around);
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

/// Squared L2 distance between features.
pub(super) fn feature_distance(a: &Fpfh, b: &Fpfh) -> f32 {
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::registration::test_scenes::stone;
    use nalgebra::Isometry3;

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

    #[test]
    fn pair_features_ignore_order() {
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
    }

    #[test]
    fn features_of_bad_input_are_none() {
        let model = stone().sample_surface(0.03).unwrap();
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
