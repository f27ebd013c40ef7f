//! The entry point: [`register_global`], its parameters, its result and its errors.

use cairn_site_config::params::{Check, ParamsError};
use nalgebra::{Isometry3, Point3, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::consistency::consistency_graph;
use super::hypotheses::{Evidence, evidence, hypotheses, rank_by_support};
use super::matching::match_features;
use super::prepare::Prepared;
use super::refine::refine;
use super::{MAX_COORDINATE, in_range};

/// Fewest input points worth registering.
const MIN_POINTS: usize = 32;

/// Tuning of [`register_global`]: `[mapping.refine.global]` in the site file, checked there (and
/// again by [`register_global`]).
pub use cairn_site_config::params::GlobalParams;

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
    #[error(transparent)]
    BadParams(#[from] ParamsError),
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
                Err(e) => assert!(e.problems.iter().any(|p| p.field == field), "{field}: {e}"),
                Ok(()) => panic!("{field} passed"),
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
                    Err(GlobalError::BadParams(_))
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
