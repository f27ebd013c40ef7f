//! A whole pick and place: the grasp's phases as checked segments, each accepted by the twin's
//! own command checks.

// Test code: an unwrap that fails is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;
use common::to_move;

use cairn_geometry::MachineModel;
use cairn_geometry::kinematics::Joints;
use cairn_geometry::machine_limits::ARM;
use cairn_grasp_planner::grasp::{GraspProblem, MachineNow, StoneToMove, plan_grasps};
use cairn_grasp_planner::scene::{Hull, LocalizedStone, Scene, hull_of};
use cairn_grasp_planner::trajectory::{MotionStone, Phase, Step, knots, plan_motion};
use cairn_protocol::messages::{JointTrajectory, TrajectoryPoint};
use cairn_sim::machine::Controller;
use cairn_sim::stones::lying_on_flat;
use cairn_sim::world::SimWorld;
use cairn_site_config::grasp_planner::GraspPlannerParams;
use cairn_site_config::{SiteConfig, StonePreset};
use nalgebra::{Isometry3, Point3};

/// The arm's pose at the start of each motion: the jaws out ahead, off the ground.
const START: Joints = Joints {
    cabin_yaw: 0.0,
    boom: 0.6,
    stick: -1.6,
    wrist_tilt: -0.5,
    wrist_rotate: 0.0,
    gripper: 0.0,
};

/// The map: flat ground beyond 3 m of the machine, and the stone's surface where it lies.
fn ground_and(shape: &cairn_sim::stones::StoneShape, world_from_stone: &Isometry3<f64>) -> Vec<Point3<f64>> {
    let mut cloud = Vec::new();
    for i in -80..=80 {
        for j in -80..=80 {
            let p = Point3::new(i as f64 * 0.1, j as f64 * 0.1, 0.0);
            if p.coords.xy().norm() > 3.0 {
                cloud.push(p);
            }
        }
    }
    for sample in shape.mesh.sample_surface(0.05).unwrap() {
        cloud.push(world_from_stone * sample.0);
    }
    cloud
}

/// The stone to move as the motion planner sees it, its hull `hull`.
fn motion_stone<'a>(stone: &'a StoneToMove, hull: &'a Hull) -> MotionStone<'a> {
    MotionStone {
        id: &stone.id,
        hull,
        radius: stone.mesh.radius(),
        mass: stone.mass,
        mass_std_dev: stone.mass_std_dev,
        inertia: stone.inertia,
    }
}

/// The grasp problem of moving `stone` (to `place`, or up to scan), the chassis at the origin.
fn problem_from_origin<'a>(
    stone: &'a StoneToMove,
    place: Option<Isometry3<f64>>,
    model: &'a MachineModel,
    site: &'a SiteConfig,
    params: &'a GraspPlannerParams,
    joints: Joints,
) -> GraspProblem<'a> {
    GraspProblem {
        stone,
        world_from_stone_place: place,
        machine: MachineNow {
            model,
            limits: &site.limits,
            jaw_friction: site.sim.jaw_friction,
            world_from_chassis: Isometry3::identity(),
            joints,
            terrain_size: site.sim.terrain_size,
        },
        keep_out: &[],
        held: false,
        stations: &[],
        params,
    }
}

#[test]
fn a_pick_and_place_plans_into_segments_the_twin_accepts() {
    let mut site = SiteConfig::embedded_default().unwrap();
    if let cairn_site_config::InventoryConfig::Simulated { count, .. } = &mut site.inventory {
        *count = 1;
    }
    let model = MachineModel::new(site.machine.clone());
    let params = site.grasp_planner.clone();
    let shapes = cairn_sim::stones::generate(
        StonePreset::Boulders,
        6,
        44,
        cairn_sim::stones::Rock {
            density: 2700.0,
            density_std_dev: 100.0,
        },
    )
    .unwrap();
    // Flat ground for the twin's workspace check where the planner's map says flat.
    site.sim.terrain_relief = 0.0;
    let mut planned = 0;
    for shape in &shapes {
        let pick = lying_on_flat(&shape.mesh, 6.0, 1.0, 0.4);
        let place = lying_on_flat(&shape.mesh, 1.0, 6.0, 2.0);
        let target = LocalizedStone {
            id: shape.id.clone(),
            world_from_stone: pick,
            mesh: shape.mesh.clone(),
        };
        let cloud = ground_and(shape, &pick);
        let mut scene = Scene::new(
            &cloud,
            std::slice::from_ref(&target),
            Some(&target),
            params.own_points_margin,
        );
        let stone = to_move(shape, pick);
        let start = START;
        let problem = problem_from_origin(&stone, Some(place), &model, &site, &params, start);
        let (grasps, _) = plan_grasps(&problem, &mut scene).unwrap();
        let hull = hull_of(&shape.mesh).unwrap();
        let held = motion_stone(&stone, &hull);
        let phases = Phase::ALL;
        // The best grasp whose whole motion plans (a grasp may hold and reach at both ends and
        // still have no free path between them).
        let mut why = Vec::new();
        let Some(steps) = grasps.iter().find_map(|g| {
            plan_motion(
                &model,
                &site.limits,
                site.sim.jaw_friction,
                &params,
                &mut scene,
                g,
                &held,
                &start,
                &Isometry3::identity(),
                &phases,
            )
            .map_err(|e| why.push(e.to_string()))
            .ok()
        }) else {
            eprintln!("{}: {why:?}", shape.id);
            continue;
        };
        planned += 1;
        let arms: Vec<_> = steps.iter().filter(|s| matches!(s, Step::Arm { .. })).collect();
        // One segment per arm phase, in order, and one more before each walk that raises the
        // jaws (and the stone) clear to walk.
        let mut phases: Vec<Phase> = arms
            .iter()
            .filter_map(|s| match s {
                Step::Arm { phase, .. } => Some(*phase),
                _ => None,
            })
            .collect();
        phases.dedup();
        let walks = steps.iter().filter(|s| matches!(s, Step::Walk { .. })).count();
        // Six segments, and the retreat's rise past the plates and any raise before a walk besides.
        assert!(arms.len() >= 6 && arms.len() <= 7 + walks, "{steps:?}");
        let wanted = [
            Phase::PreGrasp,
            Phase::Grasp,
            Phase::Lift,
            Phase::PrePlace,
            Phase::Place,
            Phase::Retreat,
        ];
        let found: Vec<Phase> = phases.iter().copied().filter(|p| wanted.contains(p)).collect();
        assert_eq!(found, wanted, "{steps:?}");
        for (k, step) in arms.iter().enumerate() {
            let Step::Arm {
                segment,
                world_from_chassis,
                ..
            } = step
            else {
                unreachable!()
            };
            let mut twin = SimWorld::new(&site).unwrap();
            twin.world_from_chassis = *world_from_chassis;
            twin.joints = segment.from;
            let points = knots(segment, params.knot_step_s);
            let trajectory = JointTrajectory {
                trajectory_id: k as u64 + 1,
                joint_names: ARM.iter().map(|s| s.to_string()).collect(),
                points: points
                    .iter()
                    .map(|(t, p)| TrajectoryPoint {
                        time_from_start: *t,
                        positions: p.clone(),
                        velocities: Vec::new(),
                    })
                    .collect(),
            };
            Controller::new(site.limits.clone())
                .command_trajectory(&twin, &trajectory, 0)
                .unwrap_or_else(|r| panic!("{} step {k}: {} {}", shape.id, r.code, r.message));
        }
    }
    assert!(planned >= 5, "{planned} of {}", shapes.len());
}

/// Jaws left touching a localized stone (one just put back, its model a little off where the
/// jaws let it go) rise out of it before the next pick: straight up where the arm reaches, the
/// boom raised where it does not (a stone put back close to the machine); jaws that no
/// rise frees are refused with the stones named, not planned through.
#[test]
fn jaws_left_touching_a_stone_rise_out_of_it_before_the_next_pick() {
    let site = SiteConfig::embedded_default().unwrap();
    let model = MachineModel::new(site.machine.clone());
    // The jaws swung off to the side, where the last stone was put back.
    let aside = Joints {
        cabin_yaw: -1.2,
        ..START
    };
    assert!(rise_out_of_a_put_back_stone(&site, &model, aside, false, false) >= 3);
    // The same where the stone is only in the map (never scanned: a grasp on its detection
    // did not hold, and the jaws backed out into what the map then held of it).
    assert!(rise_out_of_a_put_back_stone(&site, &model, aside, false, true) >= 3);
    // Close to the machine (3.2 m out, the tool point 0.7 m up, pointing down): a vertical tool
    // cannot rise 0.7 m there.
    let chassis = Isometry3::identity();
    let near = Point3::new(3.2 * (-1.2f64).cos(), 3.2 * (-1.2f64).sin(), 0.7);
    let (_, normal) = cairn_geometry::inverse::arm_plane_at(&model, &chassis, &near).unwrap();
    let pose = Isometry3::from_parts(
        near.coords.into(),
        cairn_geometry::inverse::gripper_rotation(&-nalgebra::Vector3::z(), &normal),
    );
    let close = cairn_geometry::inverse::solve(&model, &chassis, &pose, 0.0, &site.limits.joints, &aside).unwrap();
    assert!(rise_out_of_a_put_back_stone(&site, &model, close, true, false) >= 3);
}

/// For each generated stone whose pick plans from `start`: with a block round the jaws (a
/// localized stone, or map points alone where `in_map`) the motion starts by rising out of it
/// (straight up, or by the boom where `by_the_boom`), and with a column no rise leaves it is
/// refused. How many stones planned.
fn rise_out_of_a_put_back_stone(
    site: &SiteConfig,
    model: &MachineModel,
    start: Joints,
    by_the_boom: bool,
    in_map: bool,
) -> usize {
    let params = site.grasp_planner.clone();
    let rock = cairn_sim::stones::Rock {
        density: 2700.0,
        density_std_dev: 100.0,
    };
    let shapes = cairn_sim::stones::generate(StonePreset::Boulders, 6, 44, rock).unwrap();
    let jaws_at = model
        .forward(&Isometry3::identity(), &start)
        .world_from_gripper
        .translation
        .vector;
    // A block round the jaws' plates as they start, 0.6 m across, its top 0.2 m over the tool
    // point; and a column whose top no rise of the arm reaches.
    let block = |top_over_tool: f64| {
        let bottom = jaws_at.z - 0.8;
        let half_height = (jaws_at.z + top_over_tool - bottom) / 2.0;
        LocalizedStone {
            id: "put-back".into(),
            world_from_stone: Isometry3::translation(jaws_at.x, jaws_at.y, bottom + half_height),
            mesh: cairn_geometry::mesh::cuboid(nalgebra::Vector3::new(0.3, 0.3, half_height)),
        }
    };
    let mut planned = 0;
    for shape in &shapes {
        let pick = lying_on_flat(&shape.mesh, 6.0, 1.0, 0.4);
        let target = LocalizedStone {
            id: shape.id.clone(),
            world_from_stone: pick,
            mesh: shape.mesh.clone(),
        };
        let cloud = ground_and(shape, &pick);
        let stone = to_move(shape, pick);
        let problem = problem_from_origin(&stone, None, model, site, &params, start);
        let mut scene = Scene::new(
            &cloud,
            std::slice::from_ref(&target),
            Some(&target),
            params.own_points_margin,
        );
        let Ok((grasps, _)) = plan_grasps(&problem, &mut scene) else {
            continue;
        };
        let hull = hull_of(&shape.mesh).unwrap();
        let moved = motion_stone(&stone, &hull);
        let phases = [Phase::PreGrasp, Phase::Grasp, Phase::Lift];
        // The block as a localized stone, or as the map's points on its surface.
        let motion = |stones: &[LocalizedStone], grasp| {
            let (mut points, mut known) = (cloud.clone(), Vec::new());
            for s in stones {
                if in_map && s.id == "put-back" {
                    points.extend(
                        s.mesh
                            .sample_surface(0.05)
                            .unwrap()
                            .into_iter()
                            .map(|(p, _)| s.world_from_stone * p),
                    );
                } else {
                    known.push(s.clone());
                }
            }
            let mut scene = Scene::new(&points, &known, Some(&target), params.own_points_margin);
            plan_motion(
                model,
                &site.limits,
                site.sim.jaw_friction,
                &params,
                &mut scene,
                grasp,
                &moved,
                &start,
                &Isometry3::identity(),
                &phases,
            )
        };
        // The best grasp whose motion plans with the jaws free.
        let Some(grasp) = grasps.iter().find(|g| motion(std::slice::from_ref(&target), g).is_ok()) else {
            continue;
        };
        planned += 1;
        let steps = motion(&[target.clone(), block(0.2)], grasp).unwrap_or_else(|e| panic!("{}: {e}", shape.id));
        let Some(Step::Arm { phase, segment, .. }) = steps.first() else {
            panic!("{}: the motion starts with {:?}", shape.id, steps.first());
        };
        assert_eq!(*phase, Phase::PreGrasp);
        let risen = model.forward(&Isometry3::identity(), &segment.to).world_from_gripper;
        let straight_up = (risen.translation.vector - jaws_at).xy().norm() < 0.01;
        let boom_alone = segment.to.boom > start.boom
            && Joints {
                boom: start.boom,
                wrist_tilt: start.wrist_tilt,
                ..segment.to
            } == start;
        assert!(
            risen.translation.z > jaws_at.z + 0.2 && if by_the_boom { boom_alone } else { straight_up },
            "{}: the first segment goes to {:?} ({:?}), from {jaws_at:?} ({start:?})",
            shape.id,
            risen.translation.vector,
            segment.to
        );
        let refused = motion(&[target.clone(), block(8.0)], grasp).unwrap_err().to_string();
        let named = if in_map { "the map" } else { "put-back" };
        assert!(refused.contains(named), "{}: {refused}", shape.id);
    }
    planned
}

/// A stone carried from its pick to a place on the same station, with a stone taller than the
/// lift between them on the arm's swing: the direct swing would sweep the held stone through
/// it, so the pre-place goes over the top (up, across, down: three checked segments), and the
/// whole motion plans. With the way over blocked too (a block taller than the arm lifts), the
/// motion is refused at the pre-place, not planned through.
#[test]
fn a_held_stone_goes_over_a_stone_in_its_way_to_the_place() {
    let site = SiteConfig::embedded_default().unwrap();
    let model = MachineModel::new(site.machine.clone());
    let params = site.grasp_planner.clone();
    let rock = cairn_sim::stones::Rock {
        density: 2700.0,
        density_std_dev: 100.0,
    };
    let shapes = cairn_sim::stones::generate(StonePreset::Boulders, 6, 44, rock).unwrap();
    // Both ends 5.5 m from the cabin, 70° apart; the ridge across the arc between them.
    let at = |bearing_deg: f64| {
        let b = bearing_deg.to_radians();
        (5.5 * b.cos(), 5.5 * b.sin())
    };
    let (pick_x, pick_y) = at(10.0);
    let (place_x, place_y) = at(80.0);
    let (block_x, block_y) = at(45.0);
    let mut over = 0;
    for shape in &shapes {
        let pick = lying_on_flat(&shape.mesh, pick_x, pick_y, 0.4);
        let place = lying_on_flat(&shape.mesh, place_x, place_y, 2.0);
        let plan = |height: f64| {
            let target = LocalizedStone {
                id: shape.id.clone(),
                world_from_stone: pick,
                mesh: shape.mesh.clone(),
            };
            // A ridge across the swing, from 3.5 to 7.5 m out.
            let block = LocalizedStone {
                id: "block".into(),
                world_from_stone: Isometry3::new(
                    nalgebra::Vector3::new(block_x, block_y, height / 2.0),
                    nalgebra::Vector3::z() * 45f64.to_radians(),
                ),
                mesh: cairn_geometry::mesh::cuboid(nalgebra::Vector3::new(2.0, 0.3, height / 2.0)),
            };
            let cloud = ground_and(shape, &pick);
            let stones = [target.clone(), block];
            let mut scene = Scene::new(&cloud, &stones, Some(&target), params.own_points_margin);
            let stone = to_move(shape, pick);
            let problem = problem_from_origin(&stone, Some(place), &model, &site, &params, START);
            let Ok((grasps, _)) = plan_grasps(&problem, &mut scene) else {
                return None;
            };
            let hull = hull_of(&shape.mesh).unwrap();
            let held = motion_stone(&stone, &hull);
            // The best grasp that places from the station it picks at (another would walk
            // round the ridge): its motion's pre-place segments, or why it failed.
            let grasp = grasps
                .iter()
                .find(|g| g.place.as_ref().is_some_and(|place| place.station == g.pick.station))?;
            Some(
                plan_motion(
                    &model,
                    &site.limits,
                    site.sim.jaw_friction,
                    &params,
                    &mut scene,
                    grasp,
                    &held,
                    &START,
                    &Isometry3::identity(),
                    &Phase::ALL,
                )
                .map(|steps| {
                    steps
                        .iter()
                        .filter(|s| {
                            matches!(
                                s,
                                Step::Arm {
                                    phase: Phase::PrePlace,
                                    ..
                                }
                            )
                        })
                        .count()
                })
                .map_err(|e| e.to_string()),
            )
        };
        // 1.2 m tall: over the lift (0.5 m over where the stone lay), under the carry height.
        match plan(1.2) {
            Some(Ok(segments)) => {
                assert_eq!(segments, 3, "{}: up, across and down, found {segments}", shape.id);
                over += 1;
            }
            Some(Err(why)) => eprintln!("{}: {why}", shape.id),
            None => eprintln!("{}: no grasp", shape.id),
        }
        // 6 m tall: nothing goes over it.
        if let Some(result) = plan(6.0) {
            let why = result.expect_err("planned through a 6 m block");
            assert!(
                why.contains("PrePlace") || why.contains("Transfer"),
                "{}: {why}",
                shape.id
            );
        }
    }
    assert!(over >= 3, "{over} of {} went over the block", shapes.len());
}
