//! A known stone's pose in the map: robust point-to-plane ICP of the map's points onto the
//! stone's model surface, coarse to fine; several starting orientations when the orientation is
//! unknown; and global registration (FPFH keypoints, consistent correspondence groups, then
//! ICP) when neither is known, as the ICRA 2017 stone-stacking system did.
//!
//! The model comes from a caller (over the wire, from anyone): it is bounded before any work is
//! done on it (vertex and triangle counts, coordinates, the samples its surface would give),
//! so that no request can exhaust the service.

use cairn_geometry::Mesh;
use cairn_geometry::convert::GeometryError;
use cairn_geometry::grid::{PointGrid, estimate_normals};
use cairn_geometry::icp::{IcpParams, SurfaceTarget, accumulate, evaluate, exp_se3, icp};
use cairn_geometry::mesh::MeshError;
use cairn_geometry::registration::{GlobalError, register_global};
use cairn_geometry::segment::{GroundParams, Plane, ground_plane};
use cairn_protocol::BlobError;
use cairn_protocol::messages::TriangleMesh;
use nalgebra::{Isometry3, Matrix6, Point3, UnitQuaternion, Vector3, Vector6};

/// How much of the pose is known: the wire's definition, the only one.
pub use cairn_protocol::messages::RefineMode;
/// From the site file (`cairn_site_config::params`): one definition, validated when it loads.
pub use cairn_site_config::params::RefineParams;

#[derive(Debug, Clone, PartialEq)]
pub struct Refined {
    pub world_from_stone: Isometry3<f64>,
    /// Share of the stone's neighbourhood in the map (off the ground) within the inlier
    /// distance of the placed model.
    pub fitness: f64,
    pub rmse: f64,
    pub scene_points: usize,
    pub starts_tried: usize,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RefineError {
    #[error("the stone model has {count} {what}, more than the {max} allowed")]
    TooLarge {
        what: &'static str,
        count: usize,
        max: usize,
    },
    #[error("the stone model: {0}")]
    Wire(#[from] BlobError),
    #[error("the stone model: {0}")]
    Mesh(#[from] MeshError),
    #[error("the stone model: vertex {vertex} is not a finite number")]
    NonFiniteVertex { vertex: usize },
    #[error("the stone model: vertex {vertex} lies {distance} m from the model's origin, beyond {max} m")]
    VertexOutOfRange { vertex: usize, distance: f64, max: f64 },
    #[error("the stone model: triangle {triangle} names one vertex twice")]
    DegenerateTriangle { triangle: usize },
    #[error(
        "the stone model: its surface ({area:.1} m²) would give {samples:.0} samples {spacing} m apart, more than the {max} allowed"
    )]
    TooManySamples {
        area: f64,
        samples: f64,
        spacing: f64,
        max: usize,
    },
    #[error("the stone model: its surface gives only {samples} samples, fewer than {min}: too small or degenerate")]
    TooFewSamples { samples: usize, min: usize },
    #[error("the initial pose: {0}")]
    Pose(#[from] GeometryError),
    #[error("the initial position {at:?} lies more than {max} m from the site's origin")]
    InitialOutOfRange { at: [f64; 3], max: f64 },
    #[error("no map yet: nothing has been registered")]
    NoMap,
    #[error("only {found} map points off the ground near {at:?}, fewer than {min}: the stone is not in the map there")]
    NoScene { found: usize, min: usize, at: [f64; 3] },
    #[error("global registration: {0}")]
    Global(#[from] GlobalError),
    #[error("the best fit matches {fitness:.0}% of the scene, under the {min:.0}% required", fitness = fitness * 100.0, min = min * 100.0)]
    PoorFit { fitness: f64, min: f64 },
}

/// A caller's model from the wire: its size bounded before it is decoded, then checked as
/// `check_model` does.
pub fn model_from_wire(mesh: &TriangleMesh, params: &RefineParams) -> Result<Mesh, RefineError> {
    let too_large = |what, count: usize, max: usize| {
        if count > max {
            Err(RefineError::TooLarge { what, count, max })
        } else {
            Ok(())
        }
    };
    too_large("vertices", mesh.vertices.len("vertices")?, params.max_vertices)?;
    too_large("triangles", mesh.triangles.len("triangles")?, params.max_triangles)?;
    let (vertices, triangles) = mesh.decode()?;
    let mesh = Mesh {
        vertices: vertices
            .iter()
            .map(|v| Point3::new(v[0] as f64, v[1] as f64, v[2] as f64))
            .collect(),
        triangles,
    };
    check_model(&mesh, params)?;
    Ok(mesh)
}

/// Whether a stone model (in its own frame) can be refined at all, and at a bounded cost:
/// counts, finite coordinates near its origin, no triangle naming a vertex twice, and a
/// surface that gives between `min_model_samples` and `max_surface_samples` samples.
pub fn check_model(mesh: &Mesh, params: &RefineParams) -> Result<(), RefineError> {
    for (what, count, max) in [
        ("vertices", mesh.vertices.len(), params.max_vertices),
        ("triangles", mesh.triangles.len(), params.max_triangles),
    ] {
        if count > max {
            return Err(RefineError::TooLarge { what, count, max });
        }
    }
    for (vertex, v) in mesh.vertices.iter().enumerate() {
        if !v.iter().all(|c| c.is_finite()) {
            return Err(RefineError::NonFiniteVertex { vertex });
        }
        let distance = v.coords.norm();
        if distance > params.max_model_radius {
            return Err(RefineError::VertexOutOfRange {
                vertex,
                distance,
                max: params.max_model_radius,
            });
        }
    }
    for (triangle, t) in mesh.triangles.iter().enumerate() {
        if let Some(&index) = t.iter().find(|&&i| i as usize >= mesh.vertices.len()) {
            return Err(MeshError::BadIndex {
                triangle,
                index,
                vertices: mesh.vertices.len(),
            }
            .into());
        }
        if t[0] == t[1] || t[1] == t[2] || t[0] == t[2] {
            return Err(RefineError::DegenerateTriangle { triangle });
        }
    }
    // Zero-area slivers are legal (exports make them); sampling skips them.
    let area = mesh.surface_area()?;
    let spacing = params.surface_spacing;
    let samples = area / (spacing * spacing);
    if samples > params.max_surface_samples as f64 {
        return Err(RefineError::TooManySamples {
            area,
            samples,
            spacing,
            max: params.max_surface_samples,
        });
    }
    Ok(())
}

/// The 24 rotations of a cube, as starting orientations.
fn cube_rotations() -> Vec<UnitQuaternion<f64>> {
    let faces = [
        Vector3::x(),
        -Vector3::x(),
        Vector3::y(),
        -Vector3::y(),
        Vector3::z(),
        -Vector3::z(),
    ];
    let mut out = Vec::new();
    for up in faces {
        let to_up = UnitQuaternion::rotation_between(&Vector3::z(), &up)
            .unwrap_or_else(|| UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI));
        for k in 0..4 {
            out.push(
                to_up * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), k as f64 * std::f64::consts::FRAC_PI_2),
            );
        }
    }
    out
}

/// The fine stages, which finish the guess alone, reach at most this many inlier distances.
const FINE_STAGE_FACTOR: f64 = 2.0;

/// Refines the pose of `mesh` (in the stone's frame) among `map` points (world frame) from
/// `initial` (world_from_stone).
pub fn refine_pose(
    mesh: &Mesh,
    initial: &Isometry3<f64>,
    map: &[Point3<f64>],
    mode: RefineMode,
    params: &RefineParams,
) -> Result<Refined, RefineError> {
    check_model(mesh, params)?;
    let centre = initial.translation.vector;
    if !centre.iter().all(|c| c.abs() <= params.max_initial_distance) {
        return Err(RefineError::InitialOutOfRange {
            at: centre.into(),
            max: params.max_initial_distance,
        });
    }
    let samples = mesh.sample_surface(params.surface_spacing)?;
    if samples.len() < params.min_model_samples {
        return Err(RefineError::TooFewSamples {
            samples: samples.len(),
            min: params.min_model_samples,
        });
    }
    if map.is_empty() {
        return Err(RefineError::NoMap);
    }
    let radius = samples.iter().map(|(p, _)| p.coords.norm()).fold(0.0, f64::max);
    // The ground is fitted on a ring around the stone, so that the stone cannot pass for it
    // and the plane is local enough to follow the terrain under the stone.
    let reach = radius + params.search_margin;
    let ring: Vec<Point3<f64>> = map
        .iter()
        .filter(|p| (reach..reach + 1.5).contains(&(p.coords - centre).xy().norm()))
        .copied()
        .collect();
    let ground = ground_plane(
        &ring,
        &GroundParams {
            distance_threshold: 0.05,
            ..GroundParams::default()
        },
    );
    let scene: Vec<Point3<f64>> = map
        .iter()
        .filter(|p| {
            (p.coords - centre).norm() < reach && ground.is_none_or(|g| g.distance(p) > params.ground_clearance)
        })
        .copied()
        .collect();
    if scene.len() < params.min_scene_points {
        return Err(RefineError::NoScene {
            found: scene.len(),
            min: params.min_scene_points,
            at: centre.into(),
        });
    }
    let target = SurfaceTarget::new(&samples, params.stages.first().copied().unwrap_or(0.4).max(0.1));
    let run = |start: &Isometry3<f64>, stages: &[f64]| -> Isometry3<f64> {
        // ICP moves the scene onto the model: stone_from_world.
        let mut pose = start.inverse();
        for &d in stages {
            let p = IcpParams {
                max_iterations: 25,
                max_correspondence_distance: d,
                kernel_scale: d / 2.0,
                ..IcpParams::default()
            };
            pose = icp(&scene, &target, &pose, &p).target_from_source;
        }
        pose.inverse()
    };
    let score = |world_from_stone: &Isometry3<f64>| {
        let (fitness, rmse, _) = evaluate(&scene, &target, &world_from_stone.inverse(), params.inlier_distance);
        (fitness, rmse)
    };
    let (starts, coarse): (Vec<Isometry3<f64>>, usize) = match mode {
        RefineMode::Local => (vec![*initial], params.stages.len()),
        RefineMode::MultiStart => {
            let starts = cube_rotations()
                .into_iter()
                .flat_map(|r| {
                    [0.0f64, 45.0].map(|yaw| {
                        Isometry3::from_parts(
                            initial.translation,
                            initial.rotation
                                * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw.to_radians())
                                * r,
                        )
                    })
                })
                .collect();
            (starts, 2)
        }
        RefineMode::Global => {
            let grid = PointGrid::new(scene.clone(), 0.15);
            let normals = estimate_normals(
                &grid,
                0.15,
                6,
                Some(&Point3::from(centre + Vector3::new(0.0, 0.0, 50.0))),
            );
            let found = register_global(&samples, &scene, &normals, &params.global)?;
            (vec![found.scene_from_model], params.stages.len())
        }
    };
    // Every start gets the coarse stages; the best few finish.
    let mut candidates: Vec<(Isometry3<f64>, (f64, f64))> = starts
        .iter()
        .map(|s| run(s, &params.stages[..coarse.min(params.stages.len())]))
        .map(|p| (p, score(&p)))
        .collect();
    candidates.sort_by(|a, b| b.1.0.total_cmp(&a.1.0).then(a.1.1.total_cmp(&b.1.1)));
    candidates.truncate(3);
    let finished = candidates.into_iter().map(|(p, s)| {
        if coarse < params.stages.len() {
            let p = run(&p, &params.stages[coarse..]);
            (p, score(&p))
        } else {
            (p, s)
        }
    });
    // The guess itself, finished by the fine stages alone: a coarse stage reaches far enough to
    // be pulled onto a stone above or below this one (on the wall, or a ghost of it left in
    // the map), which then explains the scene worse than the guess does.
    let fine: Vec<f64> = params
        .stages
        .iter()
        .copied()
        .filter(|d| *d <= FINE_STAGE_FACTOR * params.inlier_distance)
        .collect();
    let guess_finished = (mode != RefineMode::Global && !fine.is_empty()).then(|| {
        let p = run(initial, &fine);
        (p, score(&p))
    });
    let best = finished
        .chain(guess_finished)
        .max_by(|a, b| a.1.0.total_cmp(&b.1.0).then(b.1.1.total_cmp(&a.1.1)));
    let Some((world_from_stone, _)) = best else {
        return Err(RefineError::NoScene {
            found: scene.len(),
            min: params.min_scene_points,
            at: centre.into(),
        });
    };
    let world_from_stone = match &ground {
        Some(plane) if params.rest_on_ground => {
            let points: Vec<Point3<f64>> = samples.iter().map(|s| s.0).collect();
            rest_on_ground(&world_from_stone, &scene, &target, &points, plane, params)
        }
        _ => world_from_stone,
    };
    let (fitness, rmse) = score(&world_from_stone);
    if fitness < params.min_fitness {
        return Err(RefineError::PoorFit {
            fitness,
            min: params.min_fitness,
        });
    }
    Ok(Refined {
        world_from_stone,
        fitness,
        rmse,
        scene_points: scene.len(),
        starts_tried: starts.len(),
    })
}

/// The final fit with the ground as a one-sided constraint: the map's points pull the model's
/// surface (point-to-plane, robust), and model points sunk into the local ground push it out.
/// The map sees a stone from one side and above, which leaves it free to pitch towards the
/// viewer; its underside resting on the ground is what pins that.
fn rest_on_ground(
    world_from_stone: &Isometry3<f64>,
    scene: &[Point3<f64>],
    target: &SurfaceTarget,
    model: &[Point3<f64>],
    ground: &Plane,
    params: &RefineParams,
) -> Isometry3<f64> {
    let d = params.inlier_distance;
    let k2 = (d / 2.0) * (d / 2.0);
    // stone_from_world, perturbed on the left as in ICP.
    let mut pose = world_from_stone.inverse();
    for _ in 0..20 {
        let mut h = Matrix6::zeros();
        let mut g = Vector6::zeros();
        // The model's samples all carry normals: these are point-to-plane terms, as in ICP.
        accumulate(scene, target, &pose, d, k2, &mut h, &mut g);
        // A model point m lies at world_from_stone·m; under the left perturbation its height
        // above the ground changes by −(m × n_s)·ω − n_s·v, n_s the ground normal in the stone.
        let n_s = pose.rotation * ground.normal;
        let world = pose.inverse();
        for m in model {
            let sunk = ground.distance(&(world * m)) + params.ground_tolerance;
            if sunk < 0.0 {
                let a = m.coords.cross(&n_s);
                let j = -Vector6::new(a.x, a.y, a.z, n_s.x, n_s.y, n_s.z);
                h += j * j.transpose();
                g += sunk * j;
            }
        }
        let Some(step) = h.cholesky().map(|c| c.solve(&-g)) else {
            break;
        };
        if !step.iter().all(|v| v.is_finite()) {
            break;
        }
        pose = exp_se3(&step) * pose;
        if step.norm() < 1e-6 {
            break;
        }
    }
    pose.inverse()
}

#[cfg(test)]
mod tests {
    use cairn_fabric::RpcRefusal;
    use cairn_geometry::mesh::icosphere;
    use cairn_protocol::messages::RpcCode;

    use super::*;

    /// A 30 cm ball in its own frame.
    fn ball() -> Mesh {
        let mut mesh = icosphere(3);
        mesh.scale(0.3);
        mesh
    }

    /// A floor 6 m square and the ball's upper part resting on it at `at`, as a map sees them.
    fn scene(at: &Point3<f64>) -> Vec<Point3<f64>> {
        let mut map = Vec::new();
        for i in -60..60 {
            for j in -60..60 {
                map.push(Point3::new(i as f64 * 0.05, j as f64 * 0.05, 0.0));
            }
        }
        let surface = ball().sample_surface(0.02).unwrap();
        map.extend(
            surface
                .iter()
                .map(|(p, _)| at + p.coords)
                .filter(|p| p.z > 0.02 && p.z - at.z > -0.1),
        );
        map
    }

    fn code(e: &RefineError) -> RpcCode {
        e.code()
    }

    #[test]
    fn a_stone_in_the_map_refines_and_every_refusal_has_its_code() {
        let params = RefineParams::default();
        let at = Point3::new(1.0, 0.5, 0.31);
        let map = scene(&at);
        let near = Isometry3::translation(1.08, 0.45, 0.36);
        let refined = refine_pose(&ball(), &near, &map, RefineMode::Local, &params).unwrap();
        assert!((refined.world_from_stone.translation.vector - at.coords).norm() < 0.02);

        let refuse = |mesh: &Mesh, initial: &Isometry3<f64>, map: &[Point3<f64>], params: &RefineParams| {
            refine_pose(mesh, initial, map, RefineMode::Local, params).unwrap_err()
        };
        // Nothing registered yet.
        let e = refuse(&ball(), &near, &[], &params);
        assert_eq!((code(&e), &e), (RpcCode::NotReady, &RefineError::NoMap));
        // Nothing there.
        let e = refuse(&ball(), &Isometry3::translation(-2.0, -2.0, 0.3), &map, &params);
        assert!(
            matches!(e, RefineError::NoScene { .. }) && code(&e) == RpcCode::TooFewPoints,
            "{e}"
        );
        // Something there, but not enough of it explained.
        let strict = RefineParams {
            min_fitness: 1.0,
            ..params.clone()
        };
        let mut cluttered = map.clone();
        cluttered.extend((0..40).map(|k| Point3::new(1.0 + 0.01 * k as f64, 0.9, 0.3)));
        let e = refuse(&ball(), &near, &cluttered, &strict);
        assert!(
            matches!(e, RefineError::PoorFit { .. }) && code(&e) == RpcCode::PoorFit,
            "{e}"
        );
        // Global registration on a few scattered points finds nothing to match.
        let sparse: Vec<Point3<f64>> = (0..40)
            .map(|k| Point3::new(1.0 + 0.013 * k as f64, 0.5 + 0.007 * k as f64, 0.2 + 0.005 * k as f64))
            .collect();
        let e = refine_pose(&ball(), &near, &sparse, RefineMode::Global, &params).unwrap_err();
        assert!(matches!(e, RefineError::Global(_)), "{e}");
        assert!(matches!(code(&e), RpcCode::TooFewPoints | RpcCode::NotFound), "{e}");
        // The initial position off the site.
        let e = refuse(&ball(), &Isometry3::translation(1e9, 0.0, 0.0), &map, &params);
        assert!(matches!(e, RefineError::InitialOutOfRange { .. }) && code(&e) == RpcCode::BadRequest);
    }

    #[test]
    fn a_stone_with_another_above_it_is_refined_where_it_lies_and_so_is_the_other() {
        // On a wall a stone rests on another; a ghost of a stone can hang over it in the map.
        // Each is refined from a guess 5 and 10 cm off, never onto the other (a coarse stage
        // reaches both and once took the upper one, 0.5 m off).
        let params = RefineParams::default();
        let lower = Point3::new(1.0, 0.5, 0.31);
        let upper = Point3::new(1.0, 0.5, 0.81);
        let mut map = scene(&lower);
        let surface = ball().sample_surface(0.02).unwrap();
        map.extend(
            surface
                .iter()
                .map(|(p, _)| upper + p.coords)
                .filter(|p| p.z - upper.z > -0.1),
        );
        for at in [lower, upper] {
            for off in [0.05, 0.1] {
                let guess = Isometry3::translation(at.x + off, at.y - off / 2.0, at.z + off / 2.0);
                let refined = refine_pose(&ball(), &guess, &map, RefineMode::Local, &params).unwrap();
                let error = (refined.world_from_stone.translation.vector - at.coords).norm();
                assert!(error < 0.02, "the ball at z {:.2}, {off} m off: {error:.3} m", at.z);
            }
        }
    }

    #[test]
    fn models_beyond_the_bounds_are_refused_before_any_work() {
        let params = RefineParams::default();
        let ball = ball();
        let vertices: Vec<[f32; 3]> = ball
            .vertices
            .iter()
            .map(|v| [v.x as f32, v.y as f32, v.z as f32])
            .collect();
        let wire = |vertices: &[[f32; 3]], triangles: &[[u32; 3]]| {
            model_from_wire(&TriangleMesh::new(vertices, triangles), &params)
        };
        assert!(wire(&vertices, &ball.triangles).is_ok());
        let bad = |e: Result<Mesh, RefineError>| {
            let e = e.unwrap_err();
            assert_eq!(code(&e), RpcCode::BadRequest, "{e}");
            e
        };
        // f32::MAX and NaN coordinates.
        let mut huge = vertices.clone();
        huge[3] = [f32::MAX, 0.0, f32::MAX];
        assert!(matches!(
            bad(wire(&huge, &ball.triangles)),
            RefineError::VertexOutOfRange { vertex: 3, .. }
        ));
        huge[3] = [f32::NAN, 0.0, 0.0];
        assert!(matches!(
            bad(wire(&huge, &ball.triangles)),
            RefineError::NonFiniteVertex { vertex: 3 }
        ));
        // A surface too large to sample at the spacing: a ball of 4.9 m.
        let large: Vec<[f32; 3]> = vertices.iter().map(|v| v.map(|c| c / 0.3 * 4.9)).collect();
        assert!(matches!(
            bad(wire(&large, &ball.triangles)),
            RefineError::TooManySamples { .. }
        ));
        // Too small to refine, degenerate, or naming a vertex that is not there.
        let tiny: Vec<[f32; 3]> = vertices.iter().map(|v| v.map(|c| c / 30.0)).collect();
        let tiny = wire(&tiny, &ball.triangles).unwrap();
        let e = refine_pose(
            &tiny,
            &Isometry3::identity(),
            &[Point3::origin()],
            RefineMode::Local,
            &params,
        );
        assert!(matches!(e, Err(RefineError::TooFewSamples { .. })), "{e:?}");
        let mut triangles = ball.triangles.clone();
        triangles[7] = [4, 9, 4];
        assert!(matches!(
            bad(wire(&vertices, &triangles)),
            RefineError::DegenerateTriangle { triangle: 7 }
        ));
        triangles[7] = [4, 9, 100_000];
        assert!(matches!(bad(wire(&vertices, &triangles)), RefineError::Wire(_)));
        // Counts beyond the bounds are refused on the blob's length, before it is decoded.
        let many = vec![[0.0f32; 3]; params.max_vertices + 1];
        assert!(matches!(
            bad(wire(&many, &ball.triangles)),
            RefineError::TooLarge { what: "vertices", .. }
        ));
        let many = vec![[0, 1, 2]; params.max_triangles + 1];
        assert!(matches!(
            bad(wire(&vertices, &many)),
            RefineError::TooLarge { what: "triangles", .. }
        ));
    }
}
