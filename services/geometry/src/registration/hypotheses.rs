//! Pose hypotheses from the consistent groups: near-duplicates merged, ranked by how many model
//! keypoints already lie on the scene, and scored by how much of the model the scene bears out.

use nalgebra::{Isometry3, Point3};
use rand_chacha::ChaCha8Rng;

use super::consistency::{Group, grow_groups};
use super::matching::FeatureMatch;
use super::prepare::Prepared;
use super::{GlobalParams, NORMAL_AGREEMENT, in_range};

/// Most pose hypotheses given the quick check before ICP.
const MAX_PRESCORED: usize = 64;
/// Two hypotheses whose rotations differ by less than this (rad), and that put the model's
/// centre within two keypoint spacings, are the same pose.
const SAME_POSE_ANGLE: f64 = 0.2;

/// Pose hypotheses from the consistent groups of `matches` (see `grow_groups`): largest groups
/// first, without near-duplicate poses, at most `MAX_PRESCORED`; and the largest group seen.
/// `centre` is the model's: poses are compared where they put it, as the model frame's origin
/// may lie far off.
pub(super) fn hypotheses(
    matches: &[FeatureMatch],
    graph: &[Vec<u32>],
    centre: &Point3<f64>,
    params: &GlobalParams,
    rng: &mut ChaCha8Rng,
) -> (Vec<Group>, usize) {
    let (mut found, largest) = grow_groups(matches, graph, params, rng);
    // Stable: equal sizes keep the order drawn.
    found.sort_by_key(|g| std::cmp::Reverse(g.size));
    // Many draws find the same pose: one of each.
    let mut distinct: Vec<Group> = Vec::new();
    for group in found {
        let t = group.scene_from_model;
        let same = |u: &Isometry3<f64>| {
            (u * centre - t * centre).norm() < 2.0 * params.keypoint_voxel
                && u.rotation.angle_to(&t.rotation) < SAME_POSE_ANGLE
        };
        if !distinct.iter().any(|g| same(&g.scene_from_model)) {
            distinct.push(group);
            if distinct.len() == MAX_PRESCORED {
                break;
            }
        }
    }
    (distinct, largest)
}

/// `candidates` ordered by how many of the model's `keypoints` each puts on the scene's surface
/// at the grouping's tolerance, most first (stable): a cheap check before the dear ICP.
pub(super) fn rank_by_support(
    model: &Prepared,
    scene: &Prepared,
    keypoints: &[usize],
    candidates: &[Group],
    params: &GlobalParams,
) -> Vec<Group> {
    let mut ranked: Vec<(usize, Group)> = candidates
        .iter()
        .map(|group| {
            let on_surface = keypoints
                .iter()
                .filter(|&&i| {
                    supported(
                        model,
                        scene,
                        &group.scene_from_model,
                        i,
                        params.consistency_tolerance,
                        params,
                    )
                })
                .count();
            (on_surface, *group)
        })
        .collect();
    ranked.sort_by_key(|r| std::cmp::Reverse(r.0));
    ranked.into_iter().map(|r| r.1).collect()
}

/// How well the scene bears out a pose; see `GlobalMatch` for the fields.
#[derive(Debug, Clone, Copy)]
pub(super) struct Evidence {
    pub(super) inliers: usize,
    pub(super) model_points: usize,
    pub(super) agreeing: usize,
    pub(super) keypoints: usize,
}

impl Evidence {
    pub(super) fn coverage(&self) -> f64 {
        if self.model_points > 0 {
            self.inliers as f64 / self.model_points as f64
        } else {
            0.0
        }
    }

    pub(super) fn agreement(&self) -> f64 {
        if self.keypoints > 0 {
            self.agreeing as f64 / self.keypoints as f64
        } else {
            0.0
        }
    }

    /// The geometric mean of coverage and agreement: both must be substantial.
    pub(super) fn ratio(&self) -> f64 {
        (self.coverage() * self.agreement()).sqrt()
    }
}

/// Whether model point `i` placed by `scene_from_model` lies on the scene's surface: within
/// `tolerance` of the tangent plane of the nearest scene point (no farther than a voxel and
/// `tolerance`), whose normal agrees with the placed model normal.
fn supported(
    model: &Prepared,
    scene: &Prepared,
    scene_from_model: &Isometry3<f64>,
    i: usize,
    tolerance: f64,
    params: &GlobalParams,
) -> bool {
    let Some(model_normal) = model.normals[i] else {
        return false;
    };
    let normal = scene_from_model.rotation * model_normal;
    let p = scene_from_model * model.point(i);
    if !in_range(&p) {
        return false;
    }
    let Some((j, _)) = scene.near.nearest(&p, tolerance + params.feature_voxel) else {
        return false;
    };
    scene.normals[j]
        .is_some_and(|ns| ns.dot(&normal) > NORMAL_AGREEMENT && ns.dot(&(p - scene.point(j))).abs() < tolerance)
}

/// The evidence for `scene_from_model`: model points on the scene's surface, and model keypoints
/// (of `keypoints` with a feature) with a feature match that the pose bears out.
pub(super) fn evidence(
    model: &Prepared,
    scene: &Prepared,
    matches: &[FeatureMatch],
    keypoints: usize,
    scene_from_model: &Isometry3<f64>,
    params: &GlobalParams,
) -> Evidence {
    let model_points = model.normals.iter().filter(|n| n.is_some()).count();
    let inliers = (0..model.grid.len())
        .filter(|&i| supported(model, scene, scene_from_model, i, params.inlier_distance, params))
        .count();
    let mut agreeing: Vec<usize> = matches
        .iter()
        .filter(|c| (scene_from_model * c.m - c.s).norm() < params.consistency_tolerance)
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
