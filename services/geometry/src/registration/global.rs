//! The entry point: [`register_global`], its parameters, its result and its errors.

use nalgebra::{Isometry3, Point3, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::consistency::consistency_graph;
use super::hypotheses::{Evidence, evidence, hypotheses, rank_by_support};
use super::matching::match_features;
use super::prepare::Prepared;
use super::refine::refine;
use super::{MAX_COORDINATE, MIN_LENGTH, in_range};

/// Fewest input points worth registering.
const MIN_POINTS: usize = 32;

/// Tuning of [`register_global`], for stones 0.4–1.5 m scanned with 1–3 cm noise by default. A
/// library struct, not a site-file table; [`GlobalParams::validate`] checks it.
///
/// Both clouds are averaged into `feature_voxel` voxels: the points that normals, histograms, ICP
/// and the final check use. Normals are fitted afresh on model and scene alike (the given normals
/// only orient them), so that their features compare. Keypoints are taken only where the normals
/// spread: flat ground matches every flat patch of a stone and tells nothing.
#[derive(Debug, Clone, PartialEq)]
pub struct GlobalParams {
    /// Spacing of the model keypoints, where features are computed and matched, m (default 0.08).
    pub keypoint_voxel: f64,
    /// Spacing of the scene keypoints, finer so that one lies near any model keypoint, m (default 0.06).
    pub scene_keypoint_voxel: f64,
    /// Voxel both clouds are averaged into before normals and features, m (default 0.04).
    pub feature_voxel: f64,
    /// Radius of the PCA that gives each averaged point its normal, m (default 0.15).
    pub normal_radius: f64,
    /// Radius of the FPFH neighbourhood, m (default 0.3).
    pub feature_radius: f64,
    /// Least spread of the normals within `feature_radius` of a keypoint, 1 − |mean normal| (default 0.02).
    pub min_normal_spread: f64,
    /// Distance from the scene's surface within which a placed model point is covered, m (default 0.03).
    pub inlier_distance: f64,
    /// The match is refused below this [`GlobalMatch::inlier_ratio`], 0–1 (default 0.2).
    pub min_inlier_ratio: f64,
    /// Model and scene distances of two consistent matches differ by less, m (default 0.06).
    pub consistency_tolerance: f64,
    /// Nearest scene features each model feature is matched to, count (default 3).
    pub matches_per_feature: usize,
    /// Fewest consistent matches that make a pose hypothesis, count, at least 3 (default 5).
    pub min_group_size: usize,
    /// Hypotheses refined by ICP and scored, the best by a quick check, count (default 8).
    pub max_hypotheses: usize,
    /// Consistent triples of matches drawn for pose hypotheses, count (default 2000).
    pub ransac_iterations: usize,
    /// Most ICP steps per hypothesis, count (default 30).
    pub icp_iterations: usize,
    /// Seeds the triple sampling: the same inputs and seed give the same result (default 0x5eed_ca12).
    pub seed: u64,
}

impl Default for GlobalParams {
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
    /// Checks every length (1 mm to 100 km), ratio (0 to 1) and count, and that the radii span at
    /// most 40 feature voxels (which bounds each histogram's cost); the error names the field.
    pub fn validate(&self) -> Result<(), GlobalError> {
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
            ("matches_per_feature", self.matches_per_feature, 1, "must be at least 1"),
            (
                "min_group_size",
                self.min_group_size,
                3,
                "must be at least 3 (a rigid fit needs 3 matches)",
            ),
            ("max_hypotheses", self.max_hypotheses, 1, "must be at least 1"),
        ];
        for (name, value, least, why) in counts {
            if value < least {
                return Err(GlobalError::BadParam {
                    name,
                    value: value as f64,
                    why,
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
    /// many of its features the scene bears out, both as fractions of the *whole* model, so that
    /// both must be substantial. One viewpoint sees at most about half a stone, so a stone in
    /// plain view scores well below 1, and the best pose in clutter without the stone lower still
    /// (a block about the stone's size comes closest, the more so the noisier the scan);
    /// docs/design-notes.md gives the figures. Either fraction alone is fooled: a stone's broad
    /// face pressed into the side of a block or a boulder (which the scene cannot rule out: the
    /// rest of the stone would be hidden inside it) covers much of the model with hardly a
    /// feature agreeing, and features agree by chance in patches that the surfaces do not bear
    /// out.
    pub inlier_ratio: f64,
    /// `inliers / model_points`: the fraction of the model's points (the model averaged at
    /// `feature_voxel`) that `scene_from_model` puts within `inlier_distance` of the scene's
    /// surface (the tangent plane of a scene point no farther than a voxel and that distance,
    /// whose normal agrees within about 37°).
    pub coverage: f64,
    pub inliers: usize,
    pub model_points: usize,
    /// `agreeing_keypoints / model_keypoints`: the fraction of the model's keypoints with a
    /// feature of which some feature match is borne out by `scene_from_model` (its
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
/// Deterministic for the same inputs and `seed`. Single-threaded; the time grows with the
/// scene's size and noise (the tests print it).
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

    let matches = match_features(&model, &scene, params.matches_per_feature);
    let graph = consistency_graph(&matches, params.consistency_tolerance);
    let mut rng = ChaCha8Rng::seed_from_u64(params.seed);
    let (candidates, largest) = hypotheses(&matches, &graph, &model.centre, params, &mut rng);
    let keypoints = model.keypoints();
    // ICP is the dear part: only the hypotheses whose model keypoints best lie on the scene
    // already (at the grouping's tolerance) are refined.
    let ranked = rank_by_support(&model, &scene, &keypoints, &candidates, params);
    let mut best: Option<(Evidence, Isometry3<f64>, usize)> = None;
    let mut done = Vec::new();
    for group in ranked.iter().take(params.max_hypotheses) {
        let Some(scene_from_model) = refine(&model, &scene, group.scene_from_model, &done, params) else {
            continue;
        };
        done.push(scene_from_model);
        let e = evidence(&model, &scene, &matches, keypoints.len(), &scene_from_model, params);
        if best.as_ref().is_none_or(|b| e.ratio() > b.0.ratio()) {
            best = Some((e, scene_from_model, group.size));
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
        correspondences: matches.len(),
        group_size,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::registration::test_scenes::{gaussian, pose_error, site, stone, thread_cpu, true_pose};
    use rand::Rng;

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

    /// Twenty scenes drawn at random (the stone's pose, noise of 1–3 cm, and every fifth scene
    /// without the stone), held to what registration does today. Its known failure is counted,
    /// not left out: a stone turned over can fit the visible half about as well as the truth,
    /// and score as high.
    #[test]
    fn finds_the_stone_over_random_poses_and_refuses_clutter() {
        let model = stone().sample_surface(0.02).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(4242);
        let (mut right, mut present, mut rotations) = (0, 0, Vec::new());
        for case in 0..20 {
            let axis = Vector3::new(gaussian(&mut rng), gaussian(&mut rng), gaussian(&mut rng)).normalize();
            let angle = rng.random::<f64>() * std::f64::consts::PI;
            let position = Vector3::new(
                rng.random::<f64>() * 20.0 - 10.0,
                rng.random::<f64>() * 20.0 - 10.0,
                rng.random::<f64>(),
            );
            let pose = Isometry3::new(position, axis * angle);
            let sigma = [0.01, 0.02, 0.03][case % 3];
            let with_stone = case % 5 != 4;
            let (scene, normals) = site(
                with_stone.then_some(&pose),
                pose * Point3::origin(),
                sigma,
                1000 + case as u64,
            );
            let found = register_global(&model, &scene, &normals, &GlobalParams::default());
            if !with_stone {
                println!("case {case}, σ {sigma}, clutter only: {found:?}");
                assert!(found.is_err(), "case {case}: a match in a scene without the stone");
                continue;
            }
            present += 1;
            match found {
                Ok(m) => {
                    let (angle, offset) = pose_error(&m.scene_from_model, &pose);
                    println!(
                        "case {case}, σ {sigma}: {angle:.2}°, {:.1} cm, ratio {:.3}",
                        offset * 100.0,
                        m.inlier_ratio
                    );
                    if angle < 5.0 && offset < 0.05 {
                        right += 1;
                        rotations.push(angle);
                    }
                }
                Err(e) => println!("case {case}, σ {sigma}: refused: {e}"),
            }
        }
        let mean = rotations.iter().sum::<f64>() / rotations.len().max(1) as f64;
        println!("within 5° and 5 cm: {right} of {present}, mean rotation error {mean:.2}°");
        assert!(right >= 10, "found {right} of {present}");
        assert!(mean < 2.0, "mean rotation error {mean}°");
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
    fn validate_names_the_bad_field() {
        let base = GlobalParams::default();
        assert_eq!(base.validate(), Ok(()));
        let cases = [
            (
                "keypoint_voxel",
                GlobalParams {
                    keypoint_voxel: 0.0,
                    ..base.clone()
                },
            ),
            (
                "scene_keypoint_voxel",
                GlobalParams {
                    scene_keypoint_voxel: f64::NAN,
                    ..base.clone()
                },
            ),
            (
                "normal_radius",
                GlobalParams {
                    normal_radius: 1e6,
                    ..base.clone()
                },
            ),
            (
                "feature_radius",
                GlobalParams {
                    feature_radius: -0.3,
                    ..base.clone()
                },
            ),
            (
                "inlier_distance",
                GlobalParams {
                    inlier_distance: f64::INFINITY,
                    ..base.clone()
                },
            ),
            (
                "consistency_tolerance",
                GlobalParams {
                    consistency_tolerance: 1e-4,
                    ..base.clone()
                },
            ),
            (
                "min_inlier_ratio",
                GlobalParams {
                    min_inlier_ratio: -0.1,
                    ..base.clone()
                },
            ),
            (
                "min_normal_spread",
                GlobalParams {
                    min_normal_spread: f64::NAN,
                    ..base.clone()
                },
            ),
            (
                "feature_voxel",
                GlobalParams {
                    feature_radius: 2.0,
                    ..base.clone()
                },
            ),
            (
                "matches_per_feature",
                GlobalParams {
                    matches_per_feature: 0,
                    ..base.clone()
                },
            ),
            (
                "min_group_size",
                GlobalParams {
                    min_group_size: 2,
                    ..base.clone()
                },
            ),
            (
                "max_hypotheses",
                GlobalParams {
                    max_hypotheses: 0,
                    ..base.clone()
                },
            ),
        ];
        for (field, bad) in cases {
            match bad.validate() {
                Err(GlobalError::BadParam { name, .. }) => assert_eq!(name, field),
                other => panic!("{field}: {other:?}"),
            }
        }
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
    }
}
