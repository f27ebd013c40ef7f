//! Robust point-to-plane ICP (Gauss-Newton on SE(3), Geman-McClure weights), against any target
//! that can match a point: the voxel map for scan registration, a model's surface for pose
//! refinement and for global registration's hypotheses. An optional prior ties the result to the
//! initial guess with the guess's information matrix: the GNSS/IMU motion prior for scans, so
//! that a ground-dominated scan cannot slide along the ground.
//!
//! The crate's one Gauss-Newton step is here: [`accumulate`] builds its normal equations and
//! [`solve_step`] solves them, for [`icp`] and for callers that drive their own iterations.

use nalgebra::{Isometry3, Matrix6, Point3, Translation3, UnitQuaternion, Vector3, Vector6};

use crate::grid::PointGrid;
use crate::voxel_map::{Correspondence, VoxelMap};

/// Fewest matched points for a step of ICP: a rigid motion has six degrees of freedom.
pub const MIN_MATCHES: usize = 6;

/// Something ICP can register against.
pub trait IcpTarget {
    /// The target point nearest to `q` within `max_distance`, with its surface normal if known.
    fn correspond(&self, q: &Point3<f64>, max_distance: f64) -> Option<Correspondence>;

    /// The match for a source point `q` whose surface normal, turned into the target's frame, is
    /// `normal`: by default the nearest point whatever its normal; a target may refuse a match
    /// that faces another way.
    fn correspond_oriented(&self, q: &Point3<f64>, normal: &Vector3<f64>, max_distance: f64) -> Option<Correspondence> {
        let _ = normal;
        self.correspond(q, max_distance)
    }

    /// Whether each match's rotation Jacobian is taken at the matched target point instead of at
    /// the placed source point (the exact derivative). An exact, sparsely sampled target under
    /// noisy sources (a model's voxel means under scan points) settles closer with the former:
    /// the lever arm then carries no offset of the source point along the surface.
    fn linearise_at_match(&self) -> bool {
        false
    }
}

/// A point ICP moves onto its target, with its surface normal where it has one (which only
/// serves the target's [`IcpTarget::correspond_oriented`]).
pub trait IcpSource {
    fn point(&self) -> &Point3<f64>;

    fn normal(&self) -> Option<&Vector3<f64>> {
        None
    }
}

impl IcpSource for Point3<f64> {
    fn point(&self) -> &Point3<f64> {
        self
    }
}

impl IcpSource for (Point3<f64>, Vector3<f64>) {
    fn point(&self) -> &Point3<f64> {
        &self.0
    }

    fn normal(&self) -> Option<&Vector3<f64>> {
        Some(&self.1)
    }
}

impl IcpTarget for VoxelMap {
    fn correspond(&self, q: &Point3<f64>, max_distance: f64) -> Option<Correspondence> {
        self.nearest(q, max_distance)
    }
}

/// A surface given by sample points and their normals (a model's mesh, sampled).
#[derive(Debug, Clone)]
pub struct SurfaceTarget {
    grid: PointGrid,
    normals: Vec<Vector3<f64>>,
}

impl SurfaceTarget {
    /// `samples` as from `Mesh::sample_surface`; `cell` about the largest match distance.
    pub fn new(samples: &[(Point3<f64>, Vector3<f64>)], cell: f64) -> Self {
        Self {
            grid: PointGrid::new(samples.iter().map(|s| s.0).collect(), cell),
            normals: samples.iter().map(|s| s.1).collect(),
        }
    }

    pub fn points(&self) -> &[Point3<f64>] {
        self.grid.points()
    }
}

impl IcpTarget for SurfaceTarget {
    fn correspond(&self, q: &Point3<f64>, max_distance: f64) -> Option<Correspondence> {
        let (i, distance) = self.grid.nearest(q, max_distance)?;
        Some(Correspondence {
            point: self.grid.points()[i],
            normal: self.normals.get(i).copied(),
            distance,
        })
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct IcpParams {
    pub max_iterations: usize,
    /// Matches farther than this are ignored, m.
    pub max_correspondence_distance: f64,
    /// Geman-McClure scale, m: residuals well beyond it barely count (infinite: plain least
    /// squares).
    pub kernel_scale: f64,
    /// Stop when a step moves less than this (m) and turns less than this (rad).
    pub convergence_translation: f64,
    pub convergence_rotation: f64,
    /// Information (inverse covariance) of the initial guess, in the order (rotation about
    /// x, y, z in rad; translation x, y, z in m), for a left perturbation in the target's frame.
    pub prior_information: Option<Matrix6<f64>>,
}

impl Default for IcpParams {
    fn default() -> Self {
        Self {
            max_iterations: 30,
            max_correspondence_distance: 0.3,
            kernel_scale: 0.1,
            convergence_translation: 1e-4,
            convergence_rotation: 1e-5,
            prior_information: None,
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct IcpResult {
    pub target_from_source: Isometry3<f64>,
    /// Source points with a match within the correspondence distance, as a share of all.
    pub fitness: f64,
    /// RMS of the matched points' residuals (to the plane where the target has a normal), m.
    pub rmse: f64,
    pub inliers: usize,
    pub iterations: usize,
    pub converged: bool,
}

/// The rigid motion exp(δ) for δ = (rotation vector, translation).
pub fn exp_se3(delta: &Vector6<f64>) -> Isometry3<f64> {
    let w = Vector3::new(delta[0], delta[1], delta[2]);
    Isometry3::from_parts(
        Translation3::new(delta[3], delta[4], delta[5]),
        UnitQuaternion::from_scaled_axis(w),
    )
}

/// Registers `source` onto `target` from `initial` (target_from_source).
pub fn icp<S: IcpSource>(
    source: &[S],
    target: &impl IcpTarget,
    initial: &Isometry3<f64>,
    params: &IcpParams,
) -> IcpResult {
    let mut pose = *initial;
    // The accumulated correction from the initial guess, for the prior term.
    let mut total = Vector6::zeros();
    let k2 = params.kernel_scale * params.kernel_scale;
    let mut iterations = 0;
    let mut converged = false;
    while iterations < params.max_iterations {
        iterations += 1;
        let mut h = Matrix6::zeros();
        let mut g = Vector6::zeros();
        let matched = accumulate(
            source,
            target,
            &pose,
            params.max_correspondence_distance,
            k2,
            &mut h,
            &mut g,
        );
        if matched < MIN_MATCHES {
            break;
        }
        if let Some(info) = &params.prior_information {
            h += info;
            g += info * total;
        }
        let Some(step) = solve_step(&h, &g) else {
            break;
        };
        pose = exp_se3(&step) * pose;
        total += step;
        let (rot, trans) = (
            Vector3::new(step[0], step[1], step[2]).norm(),
            Vector3::new(step[3], step[4], step[5]).norm(),
        );
        if rot < params.convergence_rotation && trans < params.convergence_translation {
            converged = true;
            break;
        }
    }
    let (fitness, rmse, inliers) = evaluate(source, target, &pose, params.max_correspondence_distance);
    IcpResult {
        target_from_source: pose,
        fitness,
        rmse,
        inliers,
        iterations,
        converged,
    }
}

/// The Gauss-Newton step solving `h δ = −g`, as [`accumulate`] sets them up; `None` when `h` is
/// not positive definite (the matches leave some motion free) or the step is not finite.
pub fn solve_step(h: &Matrix6<f64>, g: &Vector6<f64>) -> Option<Vector6<f64>> {
    let step = h.cholesky()?.solve(&-g);
    step.iter().all(|v| v.is_finite()).then_some(step)
}

/// Source point `s` placed by `pose`, and its match in `target` within `max_distance`.
fn place_and_match<S: IcpSource>(
    s: &S,
    target: &impl IcpTarget,
    pose: &Isometry3<f64>,
    max_distance: f64,
) -> Option<(Point3<f64>, Correspondence)> {
    let q = pose * s.point();
    let c = match s.normal() {
        Some(n) => target.correspond_oriented(&q, &(pose.rotation * n), max_distance),
        None => target.correspond(&q, max_distance),
    }?;
    Some((q, c))
}

/// Adds the robust Gauss-Newton terms of `source` placed by `pose` against `target` (matches
/// within `max_distance`, Geman-McClure scale² `k2`) to `h` and `g`, for a left perturbation
/// (rotation vector, translation) about the target frame's origin; returns how many points
/// matched. Point-to-plane where the target has a normal, point-to-point where it has none; the
/// rotation's lever arm where [`IcpTarget::linearise_at_match`] says.
pub fn accumulate<S: IcpSource>(
    source: &[S],
    target: &impl IcpTarget,
    pose: &Isometry3<f64>,
    max_distance: f64,
    k2: f64,
    h: &mut Matrix6<f64>,
    g: &mut Vector6<f64>,
) -> usize {
    let at_match = target.linearise_at_match();
    let mut matched = 0usize;
    for s in source {
        let Some((q, c)) = place_and_match(s, target, pose, max_distance) else {
            continue;
        };
        matched += 1;
        let lever = if at_match { c.point.coords } else { q.coords };
        match c.normal {
            Some(n) => {
                let r = n.dot(&(q - c.point));
                // d(n·(q + ω×q + v))/d(ω, v) = (q×n, n)
                let a = lever.cross(&n);
                let j = Vector6::new(a.x, a.y, a.z, n.x, n.y, n.z);
                let w = geman_mcclure(r * r, k2);
                *h += w * j * j.transpose();
                *g += w * r * j;
            }
            None => {
                let r = q - c.point;
                let w = geman_mcclure(r.norm_squared(), k2);
                // d(q + ω×q + v)/d(ω, v) = [-[q]×, I]
                for axis in 0..3 {
                    let mut e = Vector3::zeros();
                    e[axis] = 1.0;
                    let a = lever.cross(&e);
                    let j = Vector6::new(a.x, a.y, a.z, e.x, e.y, e.z);
                    *h += w * j * j.transpose();
                    *g += w * r[axis] * j;
                }
            }
        }
    }
    matched
}

/// The Geman-McClure weight of a squared residual, for scale² `k2` (1 for an infinite scale).
fn geman_mcclure(r2: f64, k2: f64) -> f64 {
    if k2.is_infinite() {
        return 1.0;
    }
    let d = k2 + r2;
    k2 * k2 / (d * d)
}

/// Fitness (matched share of the source), RMSE of the matches' residuals, and the match count,
/// for `source` placed by `target_from_source`.
pub fn evaluate<S: IcpSource>(
    source: &[S],
    target: &impl IcpTarget,
    target_from_source: &Isometry3<f64>,
    max_distance: f64,
) -> (f64, f64, usize) {
    let mut sum2 = 0.0;
    let mut inliers = 0usize;
    for s in source {
        if let Some((q, c)) = place_and_match(s, target, target_from_source, max_distance) {
            let r = c.normal.map(|n| n.dot(&(q - c.point))).unwrap_or(c.distance);
            sum2 += r * r;
            inliers += 1;
        }
    }
    let fitness = if source.is_empty() {
        0.0
    } else {
        inliers as f64 / source.len() as f64
    };
    let rmse = if inliers == 0 {
        0.0
    } else {
        (sum2 / inliers as f64).sqrt()
    };
    (fitness, rmse, inliers)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::{cuboid, icosphere};
    use crate::voxel_map::VoxelMapParams;

    /// A blob with no symmetry, sampled.
    fn lumpy_samples() -> Vec<(Point3<f64>, Vector3<f64>)> {
        let mut mesh = icosphere(3);
        for v in &mut mesh.vertices {
            let bump = 1.0 + 0.15 * (3.0 * v.x).sin() * (2.0 * v.y + 0.5).cos() + 0.1 * v.z * v.x;
            *v = Point3::new(0.6 * v.x * bump, 0.4 * v.y * bump, 0.3 * v.z * bump);
        }
        mesh.sample_surface(0.02).unwrap()
    }

    fn angle_deg(a: &Isometry3<f64>, b: &Isometry3<f64>) -> f64 {
        a.rotation.angle_to(&b.rotation).to_degrees()
    }

    #[test]
    fn point_to_plane_recovers_a_pose_on_a_lumpy_surface() {
        let samples = lumpy_samples();
        let target = SurfaceTarget::new(&samples, 0.1);
        let truth = Isometry3::new(Vector3::new(0.05, -0.03, 0.02), Vector3::new(0.05, -0.08, 0.1));
        // The source is the surface seen in the target under `truth⁻¹`, every third point.
        let source: Vec<_> = samples.iter().step_by(3).map(|(p, _)| truth.inverse() * p).collect();
        let result = icp(&source, &target, &Isometry3::identity(), &IcpParams::default());
        assert!(
            (result.target_from_source.translation.vector - truth.translation.vector).norm() < 0.005,
            "{result:?}"
        );
        assert!(angle_deg(&result.target_from_source, &truth) < 0.3);
        assert!(result.fitness > 0.99 && result.rmse < 0.01 && result.converged);
    }

    #[test]
    fn a_strong_prior_holds_a_scan_that_could_slide() {
        // A flat floor only constrains z, roll and pitch: without a prior ICP may wander along
        // it; with one it stays at the guess in the free directions and corrects the rest.
        let mut map = VoxelMap::new(VoxelMapParams::default());
        let floor: Vec<_> = (0..200 * 200)
            .map(|i| Point3::new((i % 200) as f64 * 0.05 - 5.0, (i / 200) as f64 * 0.05 - 5.0, 0.0))
            .collect();
        map.insert(&floor);
        let source: Vec<_> = floor
            .iter()
            .step_by(7)
            .map(|p| p + Vector3::new(0.0, 0.0, 0.04))
            .collect();
        let guess = Isometry3::translation(0.1, 0.0, 0.0);
        // Firm in x and y, loose in z, which the floor measures well.
        let info = Matrix6::from_diagonal(&Vector6::new(1e4, 1e4, 1e4, 1e3, 1e3, 1.0));
        let params = IcpParams {
            prior_information: Some(info),
            ..IcpParams::default()
        };
        let result = icp(&source, &map, &guess, &params);
        let t = result.target_from_source.translation.vector;
        assert!((t.x - 0.1).abs() < 1e-3 && t.y.abs() < 1e-3, "{t:?}");
        assert!((t.z + 0.04).abs() < 0.005, "{t:?}");
    }

    #[test]
    fn a_box_registers_by_point_to_point_where_there_are_no_normals() {
        struct Points(PointGrid);
        impl IcpTarget for Points {
            fn correspond(&self, q: &Point3<f64>, max_distance: f64) -> Option<Correspondence> {
                let (i, distance) = self.0.nearest(q, max_distance)?;
                Some(Correspondence {
                    point: self.0.points()[i],
                    normal: None,
                    distance,
                })
            }
        }
        let samples: Vec<_> = cuboid(Vector3::new(0.5, 0.3, 0.2))
            .sample_surface(0.02)
            .unwrap()
            .into_iter()
            .map(|s| s.0)
            .collect();
        let target = Points(PointGrid::new(samples.clone(), 0.1));
        let truth = Isometry3::new(Vector3::new(0.04, 0.02, -0.03), Vector3::new(0.0, 0.0, 0.06));
        let source: Vec<_> = samples.iter().step_by(2).map(|p| truth.inverse() * p).collect();
        let result = icp(
            &source,
            &target,
            &Isometry3::identity(),
            &IcpParams {
                max_iterations: 60,
                ..IcpParams::default()
            },
        );
        assert!(
            (result.target_from_source.translation.vector - truth.translation.vector).norm() < 0.01,
            "{result:?}"
        );
        assert!(angle_deg(&result.target_from_source, &truth) < 0.5);
    }
}
