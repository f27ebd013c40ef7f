//! Pairwise geometric consistency of feature matches (Chen & Bhanu 2007, the test of PCL's
//! `GeometricConsistencyGrouping`), and groups of consistent matches grown from random
//! consistent triples, each with the rigid fit that maps its model keypoints onto its scene ones.

use nalgebra::{Isometry3, Point3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::GlobalParams;
use super::matching::FeatureMatch;
use crate::fit::kabsch;

/// Tries at drawing a third match consistent with the first two before giving up on a draw.
const THIRD_MATCH_TRIES: usize = 8;

/// Mutually consistent feature matches, and the pose that fits them.
#[derive(Debug, Clone, Copy)]
pub(super) struct Group {
    /// How many matches agree on the pose.
    pub(super) size: usize,
    pub(super) scene_from_model: Isometry3<f64>,
}

/// For each match, the others consistent with it, in increasing order: two matches are
/// consistent when they share no point and their model and scene distances agree within
/// `tolerance`.
pub(super) fn consistency_graph(matches: &[FeatureMatch], tolerance: f64) -> Vec<Vec<u32>> {
    let mut graph: Vec<Vec<u32>> = vec![Vec::new(); matches.len()];
    for (a, ma) in matches.iter().enumerate() {
        for (b, mb) in matches.iter().enumerate().skip(a + 1) {
            if ma.model != mb.model
                && ma.scene != mb.scene
                && ((ma.m - mb.m).norm() - (ma.s - mb.s).norm()).abs() < tolerance
            {
                graph[a].push(b as u32);
                graph[b].push(a as u32);
            }
        }
    }
    graph
}

/// Groups from `ransac_iterations` mutually consistent triples of matches (a seed, one of its
/// consistent neighbours and one consistent with both) drawn by `rng`, each grown into the
/// seed's consistent neighbours that the triple's pose maps within twice the consistency
/// tolerance and refitted to them. Greedy grouping as PCL's fails here: with few of the matches
/// right, early chance agreements lock the true ones out of a group, while random consistent
/// triples soon hit the true core. Returns the groups of at least `min_group_size` in the order
/// drawn, and the largest group seen.
pub(super) fn grow_groups(
    matches: &[FeatureMatch],
    graph: &[Vec<u32>],
    params: &GlobalParams,
    rng: &mut ChaCha8Rng,
) -> (Vec<Group>, usize) {
    let tolerance = params.consistency_tolerance;
    let seeds: Vec<usize> = (0..matches.len())
        .filter(|&i| graph[i].len() + 1 >= params.min_group_size)
        .collect();
    if seeds.is_empty() {
        // No match has enough consistent others to make a group.
        return (Vec::new(), graph.iter().map(|g| g.len() + 1).max().unwrap_or(0));
    }
    let consistent = |a: usize, b: usize| graph[a].binary_search(&(b as u32)).is_ok();
    let mut found = Vec::new();
    let mut largest = 0;
    let mut pairs: Vec<(Point3<f64>, Point3<f64>)> = Vec::new();
    for _ in 0..params.ransac_iterations {
        let a = seeds[rng.random_range(0..seeds.len())];
        let near = &graph[a];
        let b = near[rng.random_range(0..near.len())] as usize;
        let Some(c) = (0..THIRD_MATCH_TRIES)
            .map(|_| near[rng.random_range(0..near.len())] as usize)
            .find(|&c| c != b && consistent(b, c))
        else {
            continue;
        };
        let (ma, mb, mc) = (matches[a].m, matches[b].m, matches[c].m);
        // Near-collinear triples leave the rotation about their line free.
        let area = (mb - ma).cross(&(mc - ma)).norm() / 2.0;
        if area.is_nan() || area <= 4.0 * tolerance * tolerance {
            continue;
        }
        let Some(triple_pose) = kabsch(&[(ma, matches[a].s), (mb, matches[b].s), (mc, matches[c].s)]) else {
            continue;
        };
        pairs.clear();
        pairs.push((ma, matches[a].s));
        pairs.extend(
            near.iter()
                .map(|&i| &matches[i as usize])
                .filter(|x| (triple_pose * x.m - x.s).norm() < 2.0 * tolerance)
                .map(|x| (x.m, x.s)),
        );
        largest = largest.max(pairs.len());
        if pairs.len() < params.min_group_size {
            continue;
        }
        let Some(scene_from_model) = kabsch(&pairs) else {
            continue;
        };
        found.push(Group {
            size: pairs.len(),
            scene_from_model,
        });
    }
    (found, largest)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;
    use rand::SeedableRng;

    fn matched(model: usize, scene: usize, m: Point3<f64>, s: Point3<f64>) -> FeatureMatch {
        FeatureMatch {
            model,
            scene,
            m,
            s,
            distance: 0.0,
        }
    }

    #[test]
    fn true_matches_form_a_group_with_their_pose_among_false_ones() {
        let truth = Isometry3::new(Vector3::new(2.0, -1.0, 0.5), Vector3::new(0.3, 1.1, -0.4));
        let mut matches = Vec::new();
        // Twelve true matches on a curved patch, and thirty false ones whose scene keypoints lie
        // 0.3–0.6 m from where the true pose puts their model keypoints.
        for i in 0..12 {
            let t = i as f64 * 0.5;
            let m = Point3::new(0.4 * t.cos(), 0.3 * t.sin(), 0.05 * t);
            matches.push(matched(i, i, m, truth * m));
        }
        for i in 0..30 {
            let t = i as f64 * 0.77;
            let m = Point3::new(0.4 * (1.3 * t).sin(), 0.3 * t.cos(), 0.1 * (2.1 * t).sin());
            let off = Vector3::new((2.3 * t).cos(), (1.1 * t).sin(), 0.5).normalize() * (0.3 + 0.01 * i as f64);
            matches.push(matched(100 + i, 100 + i, m, truth * m + off));
        }
        let params = GlobalParams::default();
        let graph = consistency_graph(&matches, params.consistency_tolerance);
        // The graph is symmetric and sorted, and the true matches are all consistent.
        for (a, near) in graph.iter().enumerate() {
            assert!(near.windows(2).all(|w| w[0] < w[1]));
            assert!(near.iter().all(|&b| graph[b as usize].contains(&(a as u32))));
        }
        assert!((0..12).all(|a| (0..12).filter(|&b| b != a).all(|b| graph[a].contains(&(b as u32)))));
        let (groups, largest) = grow_groups(&matches, &graph, &params, &mut ChaCha8Rng::seed_from_u64(3));
        assert_eq!(largest, 12);
        let best = groups.iter().max_by_key(|g| g.size).unwrap();
        assert_eq!(best.size, 12);
        assert!(best.scene_from_model.rotation.angle_to(&truth.rotation) < 1e-6);
        assert!((best.scene_from_model.translation.vector - truth.translation.vector).norm() < 1e-6);
        // A shared point breaks consistency: one model keypoint cannot be in two places.
        let twice = [matches[0], matched(0, 50, matches[1].m, matches[1].s)];
        assert!(consistency_graph(&twice, 1.0)[0].is_empty());
    }
}
