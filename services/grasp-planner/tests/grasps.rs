//! Grasps on stones from the twin's own generator, lying on flat ground among others, with the
//! map as a LiDAR would give it (ground and every stone's surface).

// Test code: an unwrap that fails is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;
use common::to_move;

use cairn_geometry::MachineModel;
use cairn_geometry::grip::{self, HeldStone, MIN_PATCH_RADIUS, Pads};
use cairn_geometry::kinematics::{Joints, check_limits};
use cairn_grasp_planner::flip::plan_flip;
use cairn_grasp_planner::grasp::{GraspError, GraspProblem, MachineNow, gripper_hits, plan_grasps};
use cairn_grasp_planner::scene::{LocalizedStone, Scene};
use cairn_sim::stones::lying_on_flat;
use cairn_site_config::grasp_planner::GraspPlannerParams;
use cairn_site_config::{SiteConfig, StonePreset};
use nalgebra::{Isometry3, Point3, Vector3};

fn stones(count: u32, seed: u64) -> Vec<cairn_sim::stones::StoneShape> {
    cairn_sim::stones::generate(
        StonePreset::Boulders,
        count,
        seed,
        cairn_sim::stones::Rock {
            density: 2700.0,
            density_std_dev: 100.0,
        },
    )
    .unwrap()
}

/// The map: ground every 0.1 m over the area, and each stone's surface every 0.05 m.
fn map(stones: &[LocalizedStone], centre: [f64; 2], half: f64) -> Vec<Point3<f64>> {
    let mut points = Vec::new();
    let n = (2.0 * half / 0.1) as i64;
    for i in 0..=n {
        for j in 0..=n {
            points.push(Point3::new(
                centre[0] - half + i as f64 * 0.1,
                centre[1] - half + j as f64 * 0.1,
                0.0,
            ));
        }
    }
    for s in stones {
        for sample in s.mesh.sample_surface(0.05).unwrap() {
            points.push(s.world_from_stone * sample.0);
        }
    }
    points
}

/// `shape` alone on flat ground at `pick`, as a localized stone, and the map: 3 m round it and
/// round `place_at`, where it is to go.
fn alone_at(
    shape: &cairn_sim::stones::StoneShape,
    pick: Isometry3<f64>,
    place_at: [f64; 2],
) -> (LocalizedStone, Vec<Point3<f64>>) {
    let target = LocalizedStone {
        id: shape.id.clone(),
        world_from_stone: pick,
        mesh: shape.mesh.clone(),
    };
    let mut cloud = map(
        std::slice::from_ref(&target),
        [pick.translation.x, pick.translation.y],
        3.0,
    );
    cloud.extend(map(&[], place_at, 3.0));
    (target, cloud)
}

struct Setup {
    site: SiteConfig,
    model: MachineModel,
    params: GraspPlannerParams,
}

fn setup() -> Setup {
    let site = SiteConfig::embedded_default().unwrap();
    let model = MachineModel::new(site.machine.clone());
    Setup {
        site,
        model,
        params: GraspPlannerParams::default(),
    }
}

fn machine<'a>(s: &'a Setup) -> MachineNow<'a> {
    MachineNow {
        model: &s.model,
        limits: &s.site.limits,
        jaw_friction: s.site.sim.jaw_friction,
        world_from_chassis: Isometry3::identity(),
        joints: Joints {
            boom: 0.5,
            stick: -1.5,
            wrist_tilt: -0.6,
            ..Joints::default()
        },
        terrain_size: s.site.sim.terrain_size,
    }
}

/// The pick of `stone` (to `place`, or to scan with none) by the machine as `machine` puts it,
/// nothing kept out, no stations known.
fn pick_of<'a>(
    s: &'a Setup,
    stone: &'a cairn_grasp_planner::grasp::StoneToMove,
    place: Option<Isometry3<f64>>,
) -> GraspProblem<'a> {
    GraspProblem {
        stone,
        world_from_stone_place: place,
        machine: machine(s),
        keep_out: &[],
        held: false,
        stations: &[],
        params: &s.params,
    }
}

#[test]
fn every_boulder_of_the_generators_range_gets_a_grasp_that_the_twins_rule_holds() {
    let s = setup();
    let shapes = stones(12, 21);
    // A ring of stones round the machine, 5.5 to 6.5 m out and about 3 m apart, each turned
    // its own way: each the target in turn, its neighbours obstacles.
    let placed: Vec<LocalizedStone> = shapes
        .iter()
        .enumerate()
        .map(|(i, shape)| {
            let bearing = i as f64 * std::f64::consts::TAU / shapes.len() as f64;
            let distance = 5.5 + (i % 3) as f64 * 0.5;
            LocalizedStone {
                id: shape.id.clone(),
                world_from_stone: lying_on_flat(
                    &shape.mesh,
                    distance * bearing.cos(),
                    distance * bearing.sin(),
                    i as f64 * 0.7,
                ),
                mesh: shape.mesh.clone(),
            }
        })
        .collect();
    let cloud: Vec<Point3<f64>> = map(&placed, [0.0, 0.0], 8.0)
        .into_iter()
        .filter(|p| p.coords.xy().norm() > 3.0)
        .collect();
    let mut refused = Vec::new();
    for (shape, target) in shapes.iter().zip(&placed) {
        let stone = to_move(shape, target.world_from_stone);
        let mut scene = Scene::new(&cloud, &placed, Some(target), s.params.own_points_margin);
        let problem = pick_of(&s, &stone, None);
        let (grasps, counts) = match plan_grasps(&problem, &mut scene) {
            Ok(found) => found,
            Err(e) => {
                refused.push(format!("{} ({:.0} kg): {e}", shape.id, shape.mass.mass));
                continue;
            }
        };
        let best = &grasps[0];
        assert!(counts.valid >= grasps.len());
        // The pose is the one the joints give, within every limit.
        let poses = s.model.forward(&best.pick.world_from_chassis, &best.pick.joints);
        let error =
            (poses.world_from_gripper.translation.vector - best.pick.world_from_gripper.translation.vector).norm();
        assert!(error < 1e-6, "{error}");
        assert!(
            poses
                .world_from_gripper
                .rotation
                .angle_to(&best.pick.world_from_gripper.rotation)
                < 1e-6
        );
        check_limits(&best.pick.joints, &s.site.limits.joints).unwrap();
        let stroke = s.site.limits.joint("gripper").unwrap();
        assert!(best.approach_opening <= stroke.max && best.contact_width > 0.0);
        // The twin's rule at rest with the planned force, the mass's 2σ included, holds.
        let held = HeldStone {
            mass: stone.mass + 2.0 * stone.mass_std_dev,
            inertia: stone.inertia,
            world_from_stone: stone.world_from_stone,
            contact_centre: best.pick.world_from_gripper * best.gripper_contact_centre,
            jaw_axis: best.pick.world_from_gripper.rotation * Vector3::y(),
        };
        let pads = Pads {
            grip_force: best.grip_force,
            friction: s.site.sim.jaw_friction,
            patch_radius: MIN_PATCH_RADIUS,
        };
        let load = grip::grip_load(&held, &Vector3::zeros(), &Vector3::zeros(), &pads);
        assert!(load.utilisation() <= s.params.max_grip_utilisation + 1e-9, "{load:?}");
        assert!(best.grip_force <= s.site.limits.max_grip_force);
        // The gripper at the pick, jaws open, is clear of the map and of every other stone.
        let mut open = best.pick.joints;
        open.gripper = best.approach_opening;
        let mut check = Scene::new(&cloud, &placed, Some(target), s.params.own_points_margin);
        assert_eq!(
            gripper_hits(&s.model, &mut check, &best.pick.world_from_chassis, &open, 0.0, &[]),
            None
        );
        // Ranked.
        assert!(grasps.windows(2).all(|w| w[0].score.total >= w[1].score.total));
    }
    assert!(refused.is_empty(), "{refused:#?}");
}

#[test]
fn a_stone_boxed_in_by_others_is_refused_as_having_no_collision_free_grasp() {
    let s = setup();
    let shapes = stones(9, 5);
    let target_shape = &shapes[0];
    let centre = [6.5, 0.0];
    let target = LocalizedStone {
        id: target_shape.id.clone(),
        world_from_stone: lying_on_flat(&target_shape.mesh, centre[0], centre[1], 0.0),
        mesh: target_shape.mesh.clone(),
    };
    // Neighbours pressed against it on every side, nearer than a jaw's thickness.
    let r = target_shape.mesh.radius();
    let mut placed = vec![target.clone()];
    for (k, shape) in shapes.iter().enumerate().skip(1) {
        let angle = k as f64 * std::f64::consts::TAU / 8.0;
        let d = r + shape.mesh.radius() * 0.6;
        placed.push(LocalizedStone {
            id: shape.id.clone(),
            world_from_stone: lying_on_flat(
                &shape.mesh,
                centre[0] + d * angle.cos(),
                centre[1] + d * angle.sin(),
                angle,
            ),
            mesh: shape.mesh.clone(),
        });
    }
    let cloud = map(&placed, centre, 5.0);
    let mut scene = Scene::new(&cloud, &placed, Some(&target), s.params.own_points_margin);
    let stone = to_move(target_shape, target.world_from_stone);
    let problem = pick_of(&s, &stone, None);
    let err = plan_grasps(&problem, &mut scene).unwrap_err();
    assert!(matches!(err, GraspError::NoCollisionFreeGrasp { .. }), "{err}");
    // Alone, the same stone is grasped.
    let alone = [target.clone()];
    let cloud = map(&alone, centre, 5.0);
    let mut scene = Scene::new(&cloud, &alone, Some(&target), s.params.own_points_margin);
    assert!(plan_grasps(&problem, &mut scene).is_ok());
}

#[test]
fn a_stone_too_heavy_for_the_pads_is_refused_as_no_force_closure() {
    let s = setup();
    let shape = &stones(1, 9)[0];
    let target = LocalizedStone {
        id: shape.id.clone(),
        world_from_stone: lying_on_flat(&shape.mesh, 6.5, 0.0, 0.0),
        mesh: shape.mesh.clone(),
    };
    let cloud = map(std::slice::from_ref(&target), [6.5, 0.0], 4.0);
    let mut scene = Scene::new(
        &cloud,
        std::slice::from_ref(&target),
        Some(&target),
        s.params.own_points_margin,
    );
    let mut stone = to_move(shape, target.world_from_stone);
    // 2 μ F at the jaws' limit carries 112 kN; ten tonnes do not fit within the margin.
    stone.mass = 10_000.0;
    let problem = pick_of(&s, &stone, None);
    let err = plan_grasps(&problem, &mut scene).unwrap_err();
    assert!(matches!(err, GraspError::NoForceClosure { .. }), "{err}");
}

#[test]
fn a_grasp_for_a_placement_reaches_both_ends_with_the_same_hold() {
    let s = setup();
    let shapes = stones(6, 33);
    let mut placed_ok = 0;
    for shape in &shapes {
        let pick = lying_on_flat(&shape.mesh, 7.0, 2.0, 0.3);
        let place = lying_on_flat(&shape.mesh, -5.0, 5.0, 1.2);
        let (target, cloud) = alone_at(shape, pick, [-5.0, 5.0]);
        let mut scene = Scene::new(
            &cloud,
            std::slice::from_ref(&target),
            Some(&target),
            s.params.own_points_margin,
        );
        let stone = to_move(shape, pick);
        let problem = pick_of(&s, &stone, Some(place));
        let Ok((grasps, _)) = plan_grasps(&problem, &mut scene) else {
            continue;
        };
        let best = &grasps[0];
        let end = best.place.as_ref().unwrap();
        let poses = s.model.forward(&end.world_from_chassis, &end.joints);
        // The stone sits at its target with the hold made at the pick.
        let world_from_stone = poses.world_from_gripper * best.stone_from_gripper.inverse();
        assert!((world_from_stone.translation.vector - place.translation.vector).norm() < 1e-6);
        assert!(world_from_stone.rotation.angle_to(&place.rotation) < 1e-6);
        let at_pick = best.pick.world_from_gripper * best.stone_from_gripper.inverse();
        assert!((at_pick.translation.vector - pick.translation.vector).norm() < 1e-6);
        placed_ok += 1;
    }
    assert!(placed_ok >= 5, "{placed_ok} of {}", shapes.len());
}

#[test]
fn a_stone_its_place_turns_over_is_tipped_beside_where_it_lies_then_regrasped_for_it() {
    let s = setup();
    let shapes = stones(8, 47);
    let (mut needs_flip, mut flipped) = (0, 0);
    for shape in &shapes {
        let pick = lying_on_flat(&shape.mesh, 6.0, 1.0, 0.4);
        // Its place: on the ground over there, upside down.
        let upright = lying_on_flat(&shape.mesh, -4.0, 5.0, 1.0);
        let turned =
            upright.rotation * nalgebra::UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
        let lowest = shape
            .mesh
            .vertices
            .iter()
            .map(|v| (turned * v).z)
            .fold(f64::INFINITY, f64::min);
        let place = Isometry3::from_parts(nalgebra::Translation3::new(-4.0, 5.0, -lowest), turned);
        let (target, cloud) = alone_at(shape, pick, [-4.0, 5.0]);
        let mut scene = Scene::new(
            &cloud,
            std::slice::from_ref(&target),
            Some(&target),
            s.params.own_points_margin,
        );
        let stone = to_move(shape, pick);
        let problem = pick_of(&s, &stone, Some(place));
        match plan_grasps(&problem, &mut scene) {
            Err(GraspError::NeedsFlip { .. }) => needs_flip += 1,
            other => {
                eprintln!("{}: not a flip: {:?}", shape.id, other.map(|g| g.0.len()));
                continue;
            }
        }
        let flip = match plan_flip(&problem, &mut scene) {
            Ok(flip) => flip,
            Err(e) => {
                eprintln!("{}: {e}", shape.id);
                continue;
            }
        };
        let rest = flip.rest.world_from_stone;
        eprintln!(
            "{}: tipped {:.0}°, {:.0}° left, {} tried",
            shape.id,
            flip.rest.tilt.to_degrees(),
            flip.rest.tilt_left.to_degrees(),
            flip.tried
        );
        // Tipped onto another face, on the ground beside where it lay, let go just over it.
        assert!(flip.rest.tilt >= s.params.flip_min_tilt_deg.to_radians());
        assert!(
            (rest.translation.vector.xy() - pick.translation.vector.xy()).norm()
                <= 2.0 * s.params.flip_spot_offset + 1e-9
        );
        let bottom = shape
            .mesh
            .vertices
            .iter()
            .map(|v| (rest * v).z)
            .fold(f64::INFINITY, f64::min);
        assert!((bottom - s.params.flip_drop).abs() < 0.02, "{bottom}");
        // The first leg holds it where it lies and lets it go at the rest pose ...
        let down = &flip.put_down[0];
        let at_pick = down.pick.world_from_gripper * down.stone_from_gripper.inverse();
        assert!((at_pick.translation.vector - pick.translation.vector).norm() < 1e-6);
        let end = down.place.as_ref().unwrap();
        check_limits(&end.joints, &s.site.limits.joints).unwrap();
        let at_rest = end.world_from_gripper * down.stone_from_gripper.inverse();
        assert!((at_rest.translation.vector - rest.translation.vector).norm() < 1e-6);
        assert!(at_rest.rotation.angle_to(&rest.rotation) < 1e-6);
        // ... and the second takes it from there to its place, upside down from how it lay.
        let then = &flip.then[0];
        let from_rest = then.pick.world_from_gripper * then.stone_from_gripper.inverse();
        assert!((from_rest.translation.vector - rest.translation.vector).norm() < 1e-6);
        let end = then.place.as_ref().unwrap();
        check_limits(&end.joints, &s.site.limits.joints).unwrap();
        let at_place = end.world_from_gripper * then.stone_from_gripper.inverse();
        assert!((at_place.translation.vector - place.translation.vector).norm() < 1e-6);
        assert!(at_place.rotation.angle_to(&place.rotation) < 1e-6);
        flipped += 1;
    }
    eprintln!("{flipped} of {needs_flip} that needed a flip were flipped");
    assert!(needs_flip >= 6, "{needs_flip} of {} needed a flip", shapes.len());
    assert!(flipped * 4 >= needs_flip * 3, "{flipped} of {needs_flip} flipped");
}

#[test]
fn a_stone_in_the_jaws_is_placed_with_the_grasp_that_holds_it() {
    let s = setup();
    let shapes = stones(6, 41);
    let mut placed_ok = 0;
    for shape in &shapes {
        let pick = lying_on_flat(&shape.mesh, 6.5, -1.0, 0.9);
        let target = LocalizedStone {
            id: shape.id.clone(),
            world_from_stone: pick,
            mesh: shape.mesh.clone(),
        };
        let mut cloud = map(std::slice::from_ref(&target), [6.5, -1.0], 3.0);
        cloud.extend(map(&[], [-4.0, 5.0], 3.0));
        // First the pick, as the inventory makes it.
        let stone = to_move(shape, pick);
        let problem = pick_of(&s, &stone, None);
        let mut scene = Scene::new(
            &cloud,
            std::slice::from_ref(&target),
            Some(&target),
            s.params.own_points_margin,
        );
        let Ok((grasps, _)) = plan_grasps(&problem, &mut scene) else {
            continue;
        };
        let hold = &grasps[0];
        // Then, the jaws closed on it at the pick, its place with that hold and no other.
        let place = lying_on_flat(&shape.mesh, -4.0, 5.0, 2.0);
        let mut now = machine(&s);
        now.world_from_chassis = hold.pick.world_from_chassis;
        now.joints = hold.pick.joints;
        now.joints.gripper = hold.contact_width;
        let joints_now = now.joints;
        let in_jaws = GraspProblem {
            stone: &stone,
            world_from_stone_place: Some(place),
            machine: now,
            keep_out: &[],
            held: true,
            stations: &[],
            params: &s.params,
        };
        let mut scene = Scene::new(
            &cloud,
            std::slice::from_ref(&target),
            Some(&target),
            s.params.own_points_margin,
        );
        // A hold may not fit the place (its jaws reach below the stone there): the count says.
        let (held, counts) = match plan_grasps(&in_jaws, &mut scene) {
            Ok(planned) => planned,
            Err(e) => {
                eprintln!("{}: {e}", shape.id);
                continue;
            }
        };
        assert_eq!((held.len(), counts.hypotheses), (1, 1), "{counts:?}");
        let grasp = &held[0];
        let hold_error = grasp.stone_from_gripper.inverse() * hold.stone_from_gripper;
        assert!(hold_error.translation.vector.norm() < 1e-6 && hold_error.rotation.angle() < 1e-6);
        assert!((grasp.contact_width - hold.contact_width).abs() < 1e-6);
        assert_eq!(grasp.pick.joints, joints_now);
        let end = grasp.place.as_ref().unwrap();
        check_limits(&end.joints, &s.site.limits.joints).unwrap();
        let at_place = s.model.forward(&end.world_from_chassis, &end.joints).world_from_gripper
            * grasp.stone_from_gripper.inverse();
        assert!((at_place.translation.vector - place.translation.vector).norm() < 1e-6);
        assert!(at_place.rotation.angle_to(&place.rotation) < 1e-6);
        // Turned upside down on its place, no station reaches it with that hold: refused.
        let flipped = place * Isometry3::rotation(Vector3::x() * std::f64::consts::PI);
        let upside_down = GraspProblem {
            world_from_stone_place: Some(flipped),
            ..in_jaws
        };
        let err = plan_grasps(&upside_down, &mut scene).unwrap_err();
        assert!(matches!(err, GraspError::NeedsFlip { .. }), "{err}");
        // Held, with nowhere to go, there is nothing to plan.
        let nowhere = GraspProblem {
            world_from_stone_place: None,
            ..upside_down
        };
        assert!(matches!(
            plan_grasps(&nowhere, &mut scene).unwrap_err(),
            GraspError::BadRequest(_)
        ));
        placed_ok += 1;
    }
    assert!(placed_ok >= 5, "{placed_ok} of {}", shapes.len());
}

/// A stone never scanned is held only where the LiDARs saw it: a boulder seen all round is
/// grasped, and no hypothesis is refused for an unseen contact; seen from the machine's side
/// alone (the stock's far side hidden), no jaw pair bears on both sides of it where it was
/// seen, and it is refused rather than grasped on the hull's guess, the refusal counting the
/// unseen contacts.
#[test]
fn a_detection_is_held_only_where_it_was_seen() {
    let s = setup();
    let shape = &stones(1, 9)[0];
    let target = LocalizedStone {
        id: shape.id.clone(),
        world_from_stone: lying_on_flat(&shape.mesh, 6.5, 0.0, 0.0),
        mesh: shape.mesh.clone(),
    };
    let cloud = map(std::slice::from_ref(&target), [6.5, 0.0], 4.0);
    let surface = shape.mesh.sample_surface(0.05).unwrap();
    let to_world = target.world_from_stone.rotation;
    // Seen (stone frame): the surface whose outward normal passes `seen`, in the world.
    let detected = |seen: &dyn Fn(&Vector3<f64>) -> bool| {
        let mut stone = to_move(shape, target.world_from_stone);
        stone.from_detection = true;
        stone.seen = surface
            .iter()
            .filter(|(_, n)| seen(&(to_world * n)))
            .map(|(p, _)| *p)
            .collect();
        stone
    };
    let plan = |stone: &cairn_grasp_planner::grasp::StoneToMove| {
        let mut scene = Scene::new(
            &cloud,
            std::slice::from_ref(&target),
            Some(&target),
            s.params.own_points_margin,
        );
        let problem = pick_of(&s, stone, None);
        plan_grasps(&problem, &mut scene)
    };
    let (grasps, counts) = plan(&detected(&|_| true)).unwrap();
    assert!(!grasps.is_empty());
    assert_eq!(counts.unseen_contact, 0, "{counts:?}");
    // The machine stands at the origin: the stone's -x side faces it.
    match plan(&detected(&|n| n.x < -0.5)) {
        Err(ref e @ GraspError::NoForceClosure { ref counts }) => {
            assert!(counts.unseen_contact > 0, "{counts:?}");
            // The refusal says why in words, not only in the counts.
            assert!(e.to_string().contains("would bear where the stone was not seen"), "{e}");
        }
        other => panic!("seen from one side only: {other:?}"),
    }
}
