//! A short ICP from each pose hypothesis, through the crate's one Gauss-Newton step
//! ([`crate::icp::accumulate`] and [`crate::icp::solve_step`]).

use nalgebra::{Isometry3, Matrix6, Point3, Translation3, Vector3, Vector6};

use super::prepare::Prepared;
use super::{GlobalParams, NORMAL_AGREEMENT};
use crate::icp::{IcpTarget, MIN_MATCHES, accumulate, exp_se3, solve_step};
use crate::voxel_map::Correspondence;

/// Damping added to the normal equations, relative to their trace, so that a weakly constrained
/// motion stays put instead of running off.
const DAMPING: f64 = 1e-6;
/// A step that turns farther than this (rad) is no refinement.
const MAX_TURN: f64 = 0.5;
/// Each iteration shrinks the pairing distance by this factor, down to its floor.
const REACH_SHRINK: f64 = 0.8;

/// The model's points and normals as an ICP target, in the model's frame moved to put its centre
/// at the origin: ICP linearises about the target frame's origin, and about a far origin
/// rotation and translation would be tangled.
struct CentredModel<'a> {
    model: &'a Prepared,
}

impl IcpTarget for CentredModel<'_> {
    fn correspond(&self, q: &Point3<f64>, max_distance: f64) -> Option<Correspondence> {
        let centre = self.model.centre.coords;
        let (i, distance) = self.model.near.nearest(&(q + centre), max_distance)?;
        Some(Correspondence {
            point: self.model.point(i) - centre,
            normal: Some(self.model.normals[i]?),
            distance,
        })
    }

    /// Pairs whose normals disagree are refused: the ground beside the stone, the far side of a
    /// thin stone.
    fn correspond_oriented(&self, q: &Point3<f64>, normal: &Vector3<f64>, max_distance: f64) -> Option<Correspondence> {
        self.correspond(q, max_distance)
            .filter(|c| c.normal.is_some_and(|n| n.dot(normal) > NORMAL_AGREEMENT))
    }

    /// The model's points are exact, the scene's noisy.
    fn linearise_at_match(&self) -> bool {
        true
    }
}

/// ICP from `start` (scene_from_model): point-to-plane steps, pairing each scene point near the
/// placed model with the nearest model point, the pairing distance shrinking from two keypoint
/// spacings to twice the inlier distance. Pairing from the scene's side matters: the scene sees
/// one side, and model points paired toward it would drag the hidden rim onto the visible one.
/// `None` if it runs into one of the `done` poses.
pub(super) fn refine(
    model: &Prepared,
    scene: &Prepared,
    start: Isometry3<f64>,
    done: &[Isometry3<f64>],
    params: &GlobalParams,
) -> Option<Isometry3<f64>> {
    let mut scene_from_model = start;
    let floor = 2.0 * params.inlier_distance;
    let mut reach = (2.0 * params.keypoint_voxel).max(floor);
    // The scene points that could pair, from the start pose: ICP moves it little.
    let start_centre = scene_from_model * model.centre;
    let wide = model.radius + 2.0 * reach;
    let candidates: Vec<usize> = (0..scene.grid.len())
        .filter(|&j| (scene.point(j) - start_centre).norm_squared() <= wide * wide)
        .collect();
    let target = CentredModel { model };
    let centred_from_model = Isometry3::from(Translation3::from(-model.centre.coords));
    let mut source: Vec<(Point3<f64>, Vector3<f64>)> = Vec::new();
    for iteration in 0..params.icp_iterations {
        // Hypotheses often converge to one pose: once this one meets a pose already refined,
        // the rest of the work would repeat that one's.
        if iteration >= 3
            && done.iter().any(|d| {
                (d * model.centre - scene_from_model * model.centre).norm() < 0.5 * params.inlier_distance
                    && d.rotation.angle_to(&scene_from_model.rotation) < 0.01
            })
        {
            return None;
        }
        let centre = scene_from_model * model.centre;
        let bound = model.radius + reach;
        source.clear();
        source.extend(candidates.iter().filter_map(|&j| {
            let q = scene.point(j);
            let n = scene.normals[j]?;
            ((q - centre).norm_squared() <= bound * bound).then_some((q, n))
        }));
        let centred_from_scene = centred_from_model * scene_from_model.inverse();
        let (mut h, mut g) = (Matrix6::zeros(), Vector6::zeros());
        let matched = accumulate(
            &source,
            &target,
            &centred_from_scene,
            reach,
            // Plain least squares: the pairing distance already bounds the residuals, and
            // down-weighting the noisy scene's larger ones loses accuracy here.
            f64::INFINITY,
            &mut h,
            &mut g,
        );
        if matched < MIN_MATCHES {
            break;
        }
        h += Matrix6::identity() * (DAMPING * h.trace().max(f64::MIN_POSITIVE));
        let Some(step) = solve_step(&h, &g) else {
            break;
        };
        // The step moves the scene in the centred model frame, by about its translation where
        // the model's centre is.
        let (turn, shift) = (
            Vector3::new(step[0], step[1], step[2]).norm(),
            Vector3::new(step[3], step[4], step[5]).norm(),
        );
        if !(turn < MAX_TURN && shift < 2.0 * reach) {
            break;
        }
        let next = (centred_from_model.inverse() * exp_se3(&step) * centred_from_scene).inverse();
        let (moved, turned) = (
            (next * model.centre - scene_from_model * model.centre).norm(),
            next.rotation.angle_to(&scene_from_model.rotation),
        );
        scene_from_model = next;
        // Converged (a tenth of a millimetre, a hundredth of a degree) once the reach is down.
        if reach <= floor && moved < 1e-4 && turned < 2e-4 {
            break;
        }
        reach = (reach * REACH_SHRINK).max(floor);
    }
    Some(scene_from_model)
}
