//! Feature correspondences: each model feature with its nearest scene features.

use nalgebra::Point3;

use super::fpfh::feature_distance;
use super::prepare::Prepared;

/// A model keypoint matched to a scene keypoint by feature.
#[derive(Debug, Clone, Copy)]
pub(super) struct FeatureMatch {
    /// Point indices into the prepared clouds, to keep a group one-to-one.
    pub(super) model: usize,
    pub(super) scene: usize,
    /// The model keypoint, in the model's frame.
    pub(super) m: Point3<f64>,
    /// The scene keypoint, in the scene's frame.
    pub(super) s: Point3<f64>,
    /// Squared feature distance.
    pub(super) distance: f32,
}

/// Each model feature with its `k` nearest scene features; a (model point, scene point) pair
/// found through several views once, at its best distance. Best matches first.
pub(super) fn match_features(model: &Prepared, scene: &Prepared, k: usize) -> Vec<FeatureMatch> {
    let mut out: Vec<FeatureMatch> = Vec::with_capacity(model.features.len() * k);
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
            out.push(FeatureMatch {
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
