//! A known stone's pose in the map: robust point-to-plane ICP of the map's points onto the
//! stone's model surface, coarse to fine; several starting orientations when the orientation is
//! unknown; and global registration (FPFH keypoints, consistent correspondence groups, then
//! ICP) when neither is known, as the ICRA 2017 stone-stacking system did.

use cairn_geometry::Mesh;
use cairn_geometry::grid::{PointGrid, estimate_normals};
use cairn_geometry::icp::{IcpParams, SurfaceTarget, accumulate, evaluate, exp_se3, icp};
use cairn_geometry::registration::{GlobalParams, register_global};
use cairn_geometry::segment::{GroundParams, Plane, ground_plane};
use nalgebra::{Isometry3, Matrix6, Point3, UnitQuaternion, Vector3, Vector6};

/// From the site file (`cairn_site_config::params`): one definition, validated when it loads.
pub use cairn_site_config::params::RefineParams;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RefineMode {
    /// Start from the given pose.
    Local,
    /// The position is roughly known, the orientation not: try many orientations.
    MultiStart,
    /// Search the whole neighbourhood by descriptors first.
    Global,
}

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
    #[error("the stone model: {0}")]
    Model(String),
    #[error("only {found} map points off the ground near {at:?}: the stone is not in the map there")]
    NoScene { found: usize, at: [f64; 3] },
    #[error("global registration: {0}")]
    Global(String),
    #[error("the best fit matches {fitness:.0}% of the scene, under the {min:.0}% required", fitness = fitness * 100.0, min = min * 100.0)]
    PoorFit { fitness: f64, min: f64 },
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

/// Refines the pose of `mesh` (in the stone's frame) among `map` points (world frame) from
/// `initial` (world_from_stone).
pub fn refine_pose(
    mesh: &Mesh,
    initial: &Isometry3<f64>,
    map: &[Point3<f64>],
    mode: RefineMode,
    params: &RefineParams,
) -> Result<Refined, RefineError> {
    let samples = mesh
        .sample_surface(params.surface_spacing)
        .map_err(|e| RefineError::Model(e.to_string()))?;
    if samples.len() < 50 {
        return Err(RefineError::Model(format!(
            "its surface gives only {} samples: too small or degenerate",
            samples.len()
        )));
    }
    let radius = samples.iter().map(|(p, _)| p.coords.norm()).fold(0.0, f64::max);
    let center = initial.translation.vector;
    // The ground is fitted on a ring around the stone, so that the stone cannot pass for it
    // and the plane is local enough to follow the terrain under the stone.
    let reach = radius + params.search_margin;
    let ring: Vec<Point3<f64>> = map
        .iter()
        .filter(|p| (reach..reach + 1.5).contains(&(p.coords - center).xy().norm()))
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
            (p.coords - center).norm() < reach && ground.is_none_or(|g| g.distance(p) > params.ground_clearance)
        })
        .copied()
        .collect();
    if scene.len() < 30 {
        return Err(RefineError::NoScene {
            found: scene.len(),
            at: center.into(),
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
                Some(&Point3::from(center + Vector3::new(0.0, 0.0, 50.0))),
            );
            let found = register_global(&samples, &scene, &normals, &GlobalParams::default())
                .map_err(|e| RefineError::Global(e.to_string()))?;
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
    let best = finished.max_by(|a, b| a.1.0.total_cmp(&b.1.0).then(b.1.1.total_cmp(&a.1.1)));
    let Some((world_from_stone, _)) = best else {
        return Err(RefineError::NoScene {
            found: scene.len(),
            at: center.into(),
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
