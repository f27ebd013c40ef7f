//! The entry points of `plan_grasp`, `plan_flip` and `plan_motion`, shared by the node, the tests and the
//! benchmark: the request off the wire, checked and turned into the library's types, planned,
//! and the reply.

use cairn_geometry::MachineModel;
use cairn_geometry::convert::{isometry_from_pose, pose_from_isometry};
use cairn_geometry::kinematics::Joints;
use cairn_geometry::machine_limits::ARM;
use cairn_geometry::mesh::Mesh;
use cairn_protocol::grasp_plan::{
    ChassisStation, GraspEndpoint, GraspScoreParts, GraspSubject, MotionStep, PlanFlipReply, PlanGraspReply,
    PlanGraspRequest, PlanMotionReply, PlanMotionRequest, PlanTimings, PlannedGrasp, RequestProblem,
};
use cairn_protocol::messages::{
    ChassisCommand, GripperAction, GripperCommand, JointState, JointTrajectory, PointCloud, StoneModel, TrajectoryPoint,
};
use cairn_site_config::SiteConfig;
use nalgebra::{Isometry3, Matrix3, Point3, Vector3};

use crate::grasp::{Grasp, GraspEnd, GraspError, GraspProblem, GraspScore, MachineNow, StoneToMove, plan_grasps};
use crate::scene::{LocalizedStone, Scene, hull_of};
use crate::station::{KeepOut, MAX_STOPS, Station, Stops, Via};
use crate::trajectory::{MotionError, MotionStone, Step, knots, plan_motion as plan_steps};

/// Why `plan_grasp` refused.
#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    #[error("bad request: {0}")]
    Request(#[from] RequestProblem),
    #[error("bad request: {what}: {problem}")]
    Decode { what: String, problem: String },
    #[error(transparent)]
    Grasp(#[from] GraspError),
    #[error(transparent)]
    Motion(#[from] MotionError),
}

fn decode_error(what: impl Into<String>, problem: impl ToString) -> PlanError {
    PlanError::Decode {
        what: what.into(),
        problem: problem.to_string(),
    }
}

/// A model's mesh, decoded.
fn mesh_of(what: &str, model: &StoneModel) -> Result<Mesh, PlanError> {
    let (vertices, triangles) = model
        .mesh
        .decode()
        .map_err(|e| decode_error(format!("{what}.mesh"), e))?;
    let vertices = vertices
        .iter()
        .map(|v| Point3::new(v[0] as f64, v[1] as f64, v[2] as f64))
        .collect::<Vec<_>>();
    if !vertices.iter().all(|v| v.coords.iter().all(|c| c.is_finite())) {
        return Err(decode_error(format!("{what}.mesh.vertices"), "must be finite"));
    }
    Ok(Mesh { vertices, triangles })
}

fn inertia_of(six: &[f64; 6]) -> Matrix3<f64> {
    let [xx, yy, zz, xy, xz, yz] = *six;
    Matrix3::new(xx, xy, xz, xy, yy, yz, xz, yz, zz)
}

/// The stone to move from the request's subject.
pub fn stone_of(subject: &GraspSubject) -> Result<StoneToMove, PlanError> {
    match subject {
        GraspSubject::Model {
            model,
            world_from_stone,
        } => {
            let world_from_stone = isometry_from_pose("subject.world_from_stone", world_from_stone)
                .map_err(|e| decode_error("subject.world_from_stone", e))?;
            Ok(StoneToMove {
                id: model.stone_id.clone(),
                mesh: mesh_of("subject.model", model)?,
                mass: model.mass.mass,
                mass_std_dev: model.mass.mass_std_dev,
                inertia: inertia_of(&model.mass.inertia),
                faces: model
                    .faces
                    .iter()
                    .filter_map(|f| {
                        let n = Vector3::from(f.normal).try_normalize(1e-9)?;
                        Some((n, Point3::from(f.centroid)))
                    })
                    .collect(),
                hint_jaw: None,
                from_detection: false,
                seen: Vec::new(),
                world_from_stone,
            })
        }
        GraspSubject::Detection {
            detection,
            density,
            density_std_dev,
        } => {
            // A stone never scanned: the cluster's hull, in its principal frame.
            let points = detection
                .points
                .to_vec("subject.detection.points")
                .map_err(|e| decode_error("subject.detection.points", e))?;
            let mut hull_points: Vec<parry3d::math::Vector> = points
                .iter()
                .map(|p| parry3d::math::Vector::new(p[0], p[1], p[2]))
                .collect();
            // Mapping cuts the ground's band (8 cm) off the cluster, and with it the stone's
            // foot, often its widest part: the hull goes down to the ground it lies on, the
            // seen outline extruded, so that the jaws reach down over the foot.
            if let Some(ground) = &detection.ground {
                let plane = ground
                    .checked(1e6)
                    .map_err(|e| decode_error("subject.detection.ground", e))?;
                let n = Vector3::from(plane.normal);
                if n.z > 0.5 {
                    hull_points.extend(points.iter().map(|p| {
                        let p = Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
                        let foot = p - n * (n.dot(&p) - plane.offset);
                        parry3d::math::Vector::new(foot.x as f32, foot.y as f32, foot.z as f32)
                    }));
                }
            }
            let (vertices, triangles) = parry3d::transformation::try_convex_hull(&hull_points)
                .map_err(|e| decode_error("subject.detection.points", format!("no hull: {e:?}")))?;
            let mesh = Mesh {
                vertices: vertices
                    .iter()
                    .map(|v| Point3::new(v.x as f64, v.y as f64, v.z as f64))
                    .collect(),
                triangles,
            };
            let mass = mesh
                .mass_properties(*density)
                .map_err(|e| decode_error("subject.detection.points", e))?;
            // The stone frame is the hull's principal frame, as a model's is, so that the jaw
            // axes tried without faces (the principal axes) are the stone's, not the world's.
            let world_from_stone = mass.principal_frame();
            let stone_from_world = world_from_stone.inverse();
            let mesh = Mesh {
                vertices: mesh.vertices.iter().map(|v| stone_from_world * v).collect(),
                triangles: mesh.triangles,
            };
            let to_stone = stone_from_world.rotation.to_rotation_matrix();
            let inertia = to_stone.matrix() * mass.inertia * to_stone.matrix().transpose();
            // The hint's jaw axis (the gripper frame's y), in the stone frame.
            let hint_jaw = match &detection.grasp_hint {
                Some(hint) => {
                    let world_from_grasp =
                        isometry_from_pose("subject.detection.grasp_hint", &hint.world_from_grasp)
                            .map_err(|e| decode_error("subject.detection.grasp_hint.world_from_grasp", e))?;
                    Some(stone_from_world.rotation * (world_from_grasp.rotation * Vector3::y()))
                }
                None => None,
            };
            let seen = points
                .iter()
                .map(|p| stone_from_world * Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2])))
                .collect();
            Ok(StoneToMove {
                hint_jaw,
                from_detection: true,
                seen,
                id: detection.detection_id.clone(),
                mass_std_dev: mass.mass * density_std_dev / density,
                mass: mass.mass,
                inertia,
                faces: Vec::new(),
                mesh,
                world_from_stone,
            })
        }
    }
}

/// The localized stones from the request's obstacles.
pub fn obstacles_of(models: &[StoneModel]) -> Result<Vec<LocalizedStone>, PlanError> {
    models
        .iter()
        .enumerate()
        .map(|(i, m)| {
            let what = format!("obstacles[{i}]");
            let pose = m
                .world_from_stone
                .as_ref()
                .ok_or_else(|| decode_error(&what, "no world_from_stone"))?;
            Ok(LocalizedStone {
                id: m.stone_id.clone(),
                world_from_stone: isometry_from_pose("obstacle", pose).map_err(|e| decode_error(&what, e))?,
                mesh: mesh_of(&what, m)?,
            })
        })
        .collect()
}

/// The map's points.
pub fn map_of(map: &PointCloud) -> Result<Vec<Point3<f64>>, PlanError> {
    let points = map.points.to_vec("map").map_err(|e| decode_error("map", e))?;
    Ok(points
        .iter()
        .filter(|p| p.iter().all(|c| c.is_finite()))
        .map(|p| Point3::new(p[0] as f64, p[1] as f64, p[2] as f64))
        .collect())
}

/// What both rpcs decode alike: the stone, the localized stones, the map and the chassis now.
type DecodedScene = (StoneToMove, Vec<LocalizedStone>, Vec<Point3<f64>>, Isometry3<f64>);

fn decode_scene(
    subject: &GraspSubject,
    obstacles: &[StoneModel],
    map: &PointCloud,
    world_from_chassis: &cairn_protocol::messages::Pose,
) -> Result<DecodedScene, PlanError> {
    Ok((
        stone_of(subject)?,
        obstacles_of(obstacles)?,
        map_of(map)?,
        isometry_from_pose("world_from_chassis", world_from_chassis)
            .map_err(|e| decode_error("world_from_chassis", e))?,
    ))
}

/// The machine's joints from a joint state (joints it does not name stay 0).
pub fn joints_of(state: &JointState) -> Joints {
    Joints::from_named(&state.names, &state.positions)
}

fn endpoint(end: &GraspEnd, start: &Isometry3<f64>) -> GraspEndpoint {
    let here = start.translation.vector;
    let there = end.world_from_chassis.translation.vector;
    GraspEndpoint {
        world_from_gripper: pose_from_isometry(&end.world_from_gripper),
        joints: end.joints.to_array().to_vec(),
        station: ChassisStation {
            position: end.station.position,
            yaw_deg: end.station.yaw.to_degrees(),
        },
        vias: end
            .station
            .via
            .as_slice()
            .iter()
            .map(|v| ChassisStation {
                position: v.position,
                yaw_deg: v.yaw.to_degrees(),
            })
            .collect(),
        walk: (there.x - here.x).hypot(there.y - here.y) > 1e-6,
        world_from_chassis: Some(pose_from_isometry(&end.world_from_chassis)),
    }
}

/// A grasp end off the wire; `ground` is the chassis' height where the end has no chassis pose.
fn grasp_end(what: &str, end: &GraspEndpoint, ground: f64) -> Result<GraspEnd, PlanError> {
    let vias: Vec<Via> = end
        .vias
        .iter()
        .map(|v| Via {
            position: v.position,
            yaw: v.yaw_deg.to_radians(),
        })
        .collect();
    let station = Station {
        position: end.station.position,
        yaw: end.station.yaw_deg.to_radians(),
        via: Stops::of(&vias).ok_or_else(|| {
            decode_error(
                format!("{what}.vias"),
                format!("{} stops, more than {MAX_STOPS}", vias.len()),
            )
        })?,
    };
    let world_from_chassis = match &end.world_from_chassis {
        Some(pose) => isometry_from_pose("world_from_chassis", pose)
            .map_err(|e| decode_error(format!("{what}.world_from_chassis"), e))?,
        None => station.world_from_chassis(ground),
    };
    let joints: [f64; 6] = end
        .joints
        .as_slice()
        .try_into()
        .map_err(|_| decode_error(format!("{what}.joints"), "six joints"))?;
    Ok(GraspEnd {
        world_from_gripper: isometry_from_pose("world_from_gripper", &end.world_from_gripper)
            .map_err(|e| decode_error(format!("{what}.world_from_gripper"), e))?,
        joints: Joints::from_array(joints),
        station,
        world_from_chassis,
    })
}

/// Plans `request` on `site`'s machine: the arm's trajectories, the gripper's commands and the
/// walks from the joints now through the grasp's phases, each arm segment checked as
/// `plan_grasp` checks its ends. Trajectory and command ids count from 1 in the reply's order;
/// the sequencer gives them its own when it sends them.
pub fn plan_motion(request: &PlanMotionRequest, site: &SiteConfig) -> Result<PlanMotionReply, PlanError> {
    let started = std::time::Instant::now();
    request.check()?;
    let (stone, obstacles, map, world_from_chassis) = decode_scene(
        &request.subject,
        &request.obstacles,
        &request.map,
        &request.world_from_chassis,
    )?;
    let ground = world_from_chassis.translation.z;
    let wire = &request.grasp;
    let pick = grasp_end("grasp.pick", &wire.pick, ground)?;
    let place = match &wire.place {
        Some(end) => Some(grasp_end("grasp.place", end, ground)?),
        None => None,
    };
    let gripper_from_stone = isometry_from_pose("grasp.gripper_from_stone", &wire.gripper_from_stone)
        .map_err(|e| decode_error("grasp.gripper_from_stone", e))?;
    let grasp = Grasp {
        stone_from_gripper: gripper_from_stone.inverse(),
        contact_width: wire.contact_width,
        approach_opening: wire.approach_opening,
        grip_force: wire.grip_force,
        utilisation: wire.utilisation,
        gripper_contact_centre: Point3::from(wire.gripper_contact_centre),
        pick,
        place,
        score: GraspScore {
            alignment: wire.score.alignment,
            encompassment: wire.score.encompassment,
            centre: wire.score.centre,
            total: wire.score.total,
        },
    };
    let hull = hull_of(&stone.mesh).ok_or_else(|| decode_error("subject", "the stone's mesh has no convex hull"))?;
    let held = MotionStone {
        id: &stone.id,
        hull: &hull,
        radius: stone.mesh.radius(),
        mass: stone.mass,
        mass_std_dev: stone.mass_std_dev,
        inertia: stone.inertia,
    };
    let moved = LocalizedStone {
        id: stone.id.clone(),
        world_from_stone: stone.world_from_stone,
        mesh: stone.mesh.clone(),
    };
    let params = &site.grasp_planner;
    let mut scene = Scene::new(&map, &obstacles, Some(&moved), params.own_points_margin);
    let model = MachineModel::new(site.machine.clone());
    let steps = plan_steps(
        &model,
        &site.limits,
        site.sim.jaw_friction,
        params,
        &mut scene,
        &grasp,
        &held,
        &joints_of(&request.start),
        &world_from_chassis,
        &request.phases,
    )?;
    let mut id = 0u64;
    let mut next_id = || {
        id += 1;
        id
    };
    let steps = steps
        .iter()
        .map(|step| match step {
            Step::Walk { station } => MotionStep::Walk {
                command: ChassisCommand {
                    command_id: next_id(),
                    position: station.position,
                    yaw_deg: station.yaw.to_degrees(),
                },
            },
            Step::Arm { phase, segment, .. } => MotionStep::Arm {
                phase: *phase,
                trajectory: JointTrajectory {
                    trajectory_id: next_id(),
                    joint_names: ARM.iter().map(|s| s.to_string()).collect(),
                    points: knots(segment, params.knot_step_s)
                        .into_iter()
                        .map(|(t, positions)| TrajectoryPoint {
                            time_from_start: t,
                            positions,
                            velocities: Vec::new(),
                        })
                        .collect(),
                },
            },
            Step::Gripper {
                phase,
                close,
                force,
                opening,
            } => MotionStep::Gripper {
                phase: *phase,
                command: GripperCommand {
                    command_id: next_id(),
                    action: if *close {
                        GripperAction::Close
                    } else {
                        GripperAction::Open
                    },
                    max_force: *force,
                    opening: if *close { None } else { *opening },
                },
            },
        })
        .collect();
    Ok(PlanMotionReply {
        steps,
        timings: PlanTimings {
            total_s: started.elapsed().as_secs_f64(),
            collision_s: scene.collision_time.as_secs_f64(),
        },
    })
}

/// Decodes `request` into the planner's problem on `site`'s machine and runs `plan` on it with
/// its scene; returns what `plan` made, the chassis pose now and the time spent.
fn with_problem<T>(
    request: &PlanGraspRequest,
    site: &SiteConfig,
    plan: impl FnOnce(&GraspProblem, &mut Scene) -> Result<T, GraspError>,
) -> Result<(T, Isometry3<f64>, PlanTimings), PlanError> {
    let started = std::time::Instant::now();
    request.check()?;
    let (stone, obstacles, map, world_from_chassis) = decode_scene(
        &request.subject,
        &request.obstacles,
        &request.map,
        &request.world_from_chassis,
    )?;
    let place = match &request.world_from_stone_place {
        Some(p) => Some(
            isometry_from_pose("world_from_stone_place", p).map_err(|e| decode_error("world_from_stone_place", e))?,
        ),
        None => None,
    };
    let keep_out: Vec<KeepOut> = request
        .keep_out
        .iter()
        .map(|k| KeepOut {
            centre: k.centre,
            half_extents: k.half_extents,
            yaw: k.yaw_deg.to_radians(),
        })
        .collect();
    let stations: Vec<Station> = request
        .stations
        .iter()
        .map(|s| Station::at(s.position, s.yaw_deg.to_radians()))
        .collect();
    let model = MachineModel::new(site.machine.clone());
    let moved = LocalizedStone {
        id: stone.id.clone(),
        world_from_stone: stone.world_from_stone,
        mesh: stone.mesh.clone(),
    };
    let params = &site.grasp_planner;
    let mut scene = Scene::new(&map, &obstacles, Some(&moved), params.own_points_margin);
    let problem = GraspProblem {
        stone: &stone,
        world_from_stone_place: place,
        machine: MachineNow {
            model: &model,
            limits: &site.limits,
            jaw_friction: site.sim.jaw_friction,
            world_from_chassis,
            joints: joints_of(&request.start),
            terrain_size: site.sim.terrain_size,
        },
        keep_out: &keep_out,
        held: request.held,
        stations: &stations,
        params,
    };
    let planned = plan(&problem, &mut scene)?;
    let timings = PlanTimings {
        total_s: started.elapsed().as_secs_f64(),
        collision_s: scene.collision_time.as_secs_f64(),
    };
    Ok((planned, world_from_chassis, timings))
}

/// A grasp on the wire; its ends' walks counted from the chassis at `world_from_chassis`.
fn planned_grasp(g: &Grasp, world_from_chassis: &Isometry3<f64>) -> PlannedGrasp {
    PlannedGrasp {
        gripper_from_stone: pose_from_isometry(&g.stone_from_gripper.inverse()),
        contact_width: g.contact_width,
        approach_opening: g.approach_opening,
        grip_force: g.grip_force,
        gripper_contact_centre: g.gripper_contact_centre.coords.into(),
        utilisation: g.utilisation,
        pick: endpoint(&g.pick, world_from_chassis),
        place: g.place.as_ref().map(|p| endpoint(p, &g.pick.world_from_chassis)),
        score: GraspScoreParts {
            alignment: g.score.alignment,
            encompassment: g.score.encompassment,
            centre: g.score.centre,
            total: g.score.total,
        },
    }
}

/// Plans `request` on `site`'s machine: the best grasp and its ranked alternatives, or why
/// there is none.
pub fn plan_grasp(request: &PlanGraspRequest, site: &SiteConfig) -> Result<PlanGraspReply, PlanError> {
    let (grasps, world_from_chassis, timings) =
        with_problem(request, site, |problem, scene| Ok(plan_grasps(problem, scene)?.0))?;
    Ok(PlanGraspReply {
        timings,
        grasps: grasps.iter().map(|g| planned_grasp(g, &world_from_chassis)).collect(),
    })
}

/// Plans a flip for `request` (a stone lying, and its place) on `site`'s machine: where to tip
/// it first, and the grasps of both legs, or why there is none (`no_flip`).
pub fn plan_flip(request: &PlanGraspRequest, site: &SiteConfig) -> Result<PlanFlipReply, PlanError> {
    let (flip, world_from_chassis, timings) = with_problem(request, site, crate::flip::plan_flip)?;
    let then_from = flip
        .put_down
        .first()
        .and_then(|g| g.place.as_ref())
        .map_or(world_from_chassis, |end| end.world_from_chassis);
    Ok(PlanFlipReply {
        world_from_stone_rest: pose_from_isometry(&flip.rest.world_from_stone),
        tilt_deg: flip.rest.tilt.to_degrees(),
        tilt_left_deg: flip.rest.tilt_left.to_degrees(),
        put_down: flip
            .put_down
            .iter()
            .map(|g| planned_grasp(g, &world_from_chassis))
            .collect(),
        then: flip.then.iter().map(|g| planned_grasp(g, &then_from)).collect(),
        tried: u32::try_from(flip.tried).unwrap_or(u32::MAX),
        timings,
    })
}
