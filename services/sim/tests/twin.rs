//! The twin's physics, grasping, LiDAR and control, as a user of the machine interface relies on
//! them. Pure library tests: no network.

// Test code: an unwrap that fails is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use cairn_geometry::Joints;
use cairn_protocol::messages::{
    ChassisCommand, GripperAction, GripperCommand, JointTrajectory, OperatorAction, OperatorCommand, TrajectoryPoint,
};
use cairn_sim::lidar::{HitTag, LidarModel, scan, to_world};
use cairn_sim::machine::Controller;
use cairn_sim::twin::{Command, Twin};
use cairn_sim::world::{GraspCheck, SimWorld};
use cairn_site_config::{InventoryConfig, SiteConfig, StonePreset};
use nalgebra::{Point3, Vector3};
use parry3d::query::PointQuery;
use rand::SeedableRng;

fn site(count: u32, seed: u64) -> SiteConfig {
    let mut site = SiteConfig::embedded_default().unwrap();
    site.inventory = InventoryConfig::Simulated {
        preset: StonePreset::Boulders,
        seed,
        count,
        density: 2700.0,
        density_std_dev: 100.0,
    };
    site
}

/// Stone `i`'s lowest vertex in the world, where it lies now.
fn lowest_point(world: &SimWorld, i: usize) -> Point3<f64> {
    let pose = world.stone_pose(i).unwrap();
    world.stones[i]
        .shape
        .mesh
        .vertices
        .iter()
        .map(|v| pose * v)
        .min_by(|a, b| a.z.total_cmp(&b.z))
        .unwrap()
}

#[test]
fn dropped_stones_come_to_rest_on_the_terrain() {
    let mut world = SimWorld::new(&site(4, 11)).unwrap();
    assert!(world.settle(30.0), "stones still moving after 30 s");
    for i in 0..world.stones.len() {
        // Resting on the ground: its lowest vertex is at the terrain, neither floating nor sunk.
        let lowest = lowest_point(&world, i);
        let ground = world.terrain.height_at(lowest.x, lowest.y);
        assert!(
            (lowest.z - ground).abs() < 0.05,
            "stone {i}: lowest point {:.3} vs ground {ground:.3}",
            lowest.z
        );
        assert!(world.stone_speed(i) < 0.02);
    }
}

#[test]
fn a_folder_of_stone_meshes_lies_in_the_stock_area_as_the_twins_stones() {
    let dir = std::env::temp_dir().join(format!("cairn-twin-meshes-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    // Three stones of different kinds, in centimetres: a block, a slab and a generated boulder.
    let boulder = cairn_sim::stones::generate(
        StonePreset::Boulders,
        1,
        4,
        cairn_sim::stones::Rock {
            density: 2700.0,
            density_std_dev: 0.0,
        },
    )
    .unwrap()
    .remove(0);
    let mut block = cairn_geometry::mesh::cuboid(Vector3::new(0.45, 0.3, 0.25));
    let mut slab = cairn_geometry::mesh::cuboid(Vector3::new(0.6, 0.4, 0.12));
    let mut boulder_mesh = boulder.mesh.clone();
    for (name, mesh) in [
        ("block", &mut block),
        ("slab", &mut slab),
        ("boulder", &mut boulder_mesh),
    ] {
        mesh.scale(100.0);
        cairn_geometry::mesh_io::write_obj(&dir.join(format!("{name}.obj")), mesh).unwrap();
    }
    let mut site = site(1, 3);
    site.inventory = InventoryConfig::SimulatedMeshes {
        folder: dir.clone(),
        units: cairn_site_config::MeshUnits::Centimetres,
        seed: 3,
        density: 2700.0,
        density_std_dev: 100.0,
    };
    let mut world = SimWorld::new(&site).unwrap();
    let ids: Vec<&str> = world.stones.iter().map(|s| s.shape.id.as_str()).collect();
    assert_eq!(ids, ["block", "boulder", "slab"]);
    assert!((world.stones[0].shape.mass.volume - 0.9 * 0.6 * 0.5).abs() < 1e-6);
    assert!((world.stones[1].shape.mass.volume - boulder.mass.volume).abs() < 1e-6 * boulder.mass.volume);
    assert!(world.settle(30.0), "stones still moving after 30 s");
    let [cx, cy] = site.sim.stock_area_centre;
    for (i, stone) in world.stones.iter().enumerate() {
        let pose = world.stone_pose(i).unwrap();
        let off = ((pose.translation.x - cx).powi(2) + (pose.translation.y - cy).powi(2)).sqrt();
        assert!(
            off <= site.sim.stock_area_radius + stone.shape.mesh.radius(),
            "{} lies {off:.2} m from the stock's centre",
            stone.shape.id
        );
        let lowest = lowest_point(&world, i);
        assert!(
            (lowest.z - world.terrain.height_at(lowest.x, lowest.y)).abs() < 0.05,
            "{}",
            stone.shape.id
        );
    }
    // A file the twin cannot take stops it with the file and the reason.
    let mut open = cairn_geometry::mesh::cuboid(Vector3::new(30.0, 30.0, 30.0));
    open.triangles.pop();
    cairn_geometry::mesh_io::write_obj(&dir.join("open.obj"), &open).unwrap();
    let e = SimWorld::new(&site).err().map(|e| e.to_string()).unwrap_or_default();
    assert!(e.contains("open.obj") && e.contains("not closed"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_same_seed_gives_the_same_physics_outcome() {
    let run = || {
        let mut w = SimWorld::new(&site(3, 5)).unwrap();
        for _ in 0..480 {
            w.step();
        }
        (0..3).map(|i| w.stone_pose(i).unwrap()).collect::<Vec<_>>()
    };
    assert_eq!(run(), run());
}

/// Puts the open gripper around stone 0, closing across its narrowest horizontal width.
fn gripper_around_first_stone(world: &mut SimWorld) -> Joints {
    assert!(world.settle(30.0));
    let pose = world.stone_pose(0).unwrap();
    let centre = Point3::from(pose.translation.vector);
    let vertices: Vec<Point3<f64>> = world.stones[0].shape.mesh.vertices.iter().map(|v| pose * v).collect();
    let width = |angle: f64| {
        let d = Vector3::new(-angle.sin(), angle.cos(), 0.0);
        let (lo, hi) = vertices.iter().fold((f64::MAX, f64::MIN), |(lo, hi), v| {
            let s = (v - centre).dot(&d);
            (lo.min(s), hi.max(s))
        });
        hi - lo
    };
    // The tool's y (closing direction) for wrist_rotate = r with the tool pointing down.
    let chassis = world.world_from_chassis;
    let probe = world.model.reach_down(&chassis, &centre, 0.0, 1.6).unwrap();
    let best = (0..36)
        .map(|k| k as f64 * std::f64::consts::PI / 36.0 - std::f64::consts::FRAC_PI_2)
        .min_by(|a, b| {
            let w = |r: f64| {
                let poses = world.model.forward(
                    &chassis,
                    &Joints {
                        wrist_rotate: r,
                        ..probe
                    },
                );
                let y = poses.world_from_gripper.rotation * Vector3::y();
                width(y.y.atan2(y.x) - std::f64::consts::FRAC_PI_2)
            };
            w(*a).total_cmp(&w(*b))
        })
        .unwrap();
    // Come down from above, open, so that the jaws straddle the stone.
    let above = world
        .model
        .reach_down(&chassis, &(centre + Vector3::z() * 1.0), best, 1.6)
        .unwrap();
    let at = world.model.reach_down(&chassis, &centre, best, 1.6).unwrap();
    for k in 0..=240 {
        let s = k as f64 / 240.0;
        let blend = |a: f64, b: f64| a + (b - a) * s;
        world.joints = Joints::from_array(std::array::from_fn(|j| blend(above.to_array()[j], at.to_array()[j])));
        world.step();
    }
    at
}

fn close(world: &mut SimWorld, controller: &mut Controller, force: f64) {
    let cmd = GripperCommand {
        command_id: 1,
        action: GripperAction::Close,
        max_force: force,
        opening: None,
    };
    run_gripper(world, controller, &cmd, 2400).unwrap();
}

/// Sends `cmd` and feeds it as a sequencer would until the jaws stop (at most `steps`).
fn run_gripper(
    world: &mut SimWorld,
    controller: &mut Controller,
    cmd: &GripperCommand,
    steps: usize,
) -> Result<(), cairn_sim::machine::Refusal> {
    let now = world.time_ns;
    controller.command_gripper(world, cmd, now)?;
    for _ in 0..steps {
        let now = world.time_ns;
        controller.command_gripper(world, cmd, now).ok();
        controller.update(world, now);
        world.step();
        if !controller.is_moving() {
            break;
        }
    }
    Ok(())
}

fn lift(world: &mut SimWorld, from: Joints, by: f64) {
    let chassis = world.world_from_chassis;
    let poses = world.model.forward(&chassis, &from);
    let tool = Point3::from(poses.world_from_gripper.translation.vector);
    let up = world
        .model
        .reach_down(
            &chassis,
            &(tool + Vector3::z() * by),
            from.wrist_rotate,
            world.joints.gripper,
        )
        .unwrap();
    let start = world.joints;
    for k in 0..=480 {
        // Eased in and out, as an arm lifts: a jump in speed would shake the stone loose.
        let s = k as f64 / 480.0;
        let s = s * s * (3.0 - 2.0 * s);
        world.joints = Joints::from_array(std::array::from_fn(|j| {
            start.to_array()[j] + (up.to_array()[j] - start.to_array()[j]) * s
        }));
        world.step();
    }
    for _ in 0..240 {
        world.step();
    }
}

#[test]
fn a_firmly_grasped_stone_moves_with_the_gripper() {
    let mut world = SimWorld::new(&site(1, 21)).unwrap();
    let mut controller = Controller::new(site(1, 21).limits);
    let at = gripper_around_first_stone(&mut world);
    let before = world.stone_pose(0).unwrap().translation.vector;
    close(&mut world, &mut controller, 60_000.0);
    assert!(world.grasp.is_some(), "not held: {:?}", world.check_grasp());
    lift(&mut world, at, 1.0);
    let after = world.stone_pose(0).unwrap().translation.vector;
    assert!(
        (after.z - before.z - 1.0).abs() < 0.1,
        "lifted by {:.3} m",
        after.z - before.z
    );
    // Released, it falls and settles.
    let now = world.time_ns;
    controller
        .command_gripper(
            &mut world,
            &GripperCommand {
                command_id: 2,
                action: GripperAction::Open,
                max_force: 0.0,
                opening: None,
            },
            now,
        )
        .unwrap();
    assert!(world.grasp.is_none());
    for _ in 0..1200 {
        let now = world.time_ns;
        controller.update(&mut world, now);
        world.step();
    }
    assert!(world.stone_pose(0).unwrap().translation.z < after.z - 0.5);
}

#[test]
fn a_weakly_grasped_stone_slips() {
    let mut world = SimWorld::new(&site(1, 21)).unwrap();
    let mut controller = Controller::new(site(1, 21).limits);
    let at = gripper_around_first_stone(&mut world);
    let before = world.stone_pose(0).unwrap().translation.vector;
    // 2·μ·F must carry m·g; 500 N cannot carry any boulder.
    close(&mut world, &mut controller, 500.0);
    assert!(
        matches!(world.check_grasp(), GraspCheck::TooHeavy { .. }),
        "{:?}",
        world.check_grasp()
    );
    assert!(world.grasp.is_none());
    lift(&mut world, at, 1.0);
    let after = world.stone_pose(0).unwrap().translation.vector;
    assert!(
        after.z - before.z < 0.3,
        "a slipping stone rose {:.3} m",
        after.z - before.z
    );
}

#[test]
fn the_gripper_never_holds_what_it_does_not_touch() {
    let mut world = SimWorld::new(&site(1, 21)).unwrap();
    let mut controller = Controller::new(site(1, 21).limits);
    assert!(world.settle(30.0));
    close(&mut world, &mut controller, 60_000.0);
    assert!(world.grasp.is_none());
    assert_eq!(world.check_grasp(), GraspCheck::NoOpposingContact);
}

#[test]
fn lidar_points_lie_on_the_true_surfaces_within_the_noise() {
    let mut world = SimWorld::new(&site(6, 3)).unwrap();
    assert!(world.settle(30.0));
    let poses = world.model.forward(&world.world_from_chassis, &world.joints);
    let scene = world.scene();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    for sensor in [poses.world_from_lidar_left, poses.world_from_lidar_right] {
        let exact = scan(&scene, &LidarModel::vlp16(0.0), &sensor, &mut rng);
        // Half of each tilted sensor's view is sky, and the terrain ends 20 m out.
        assert!(exact.points.len() > 5_000, "{} returns", exact.points.len());
        let mut kinds = std::collections::HashSet::new();
        for (p, tag) in exact.points.iter().zip(&exact.tags) {
            let w = to_world(&sensor, *p);
            let distance = match tag {
                HitTag::Terrain => (w.z - world.terrain.height_at(w.x, w.y)).abs(),
                HitTag::Stone(i) => {
                    let pose = cairn_geometry::convert::parry_from_isometry(&world.stone_pose(*i as usize).unwrap());
                    let q = parry3d::math::Vec3::new(w.x as f32, w.y as f32, w.z as f32);
                    world.stones[*i as usize].trimesh.distance_to_point(&pose, q, false) as f64
                }
                HitTag::Machine(_) => continue,
            };
            kinds.insert(std::mem::discriminant(tag));
            // Terrain: the physics triangulation differs from bilinear by millimetres.
            assert!(distance < 0.01, "{tag:?} point {w} is {distance:.4} m off its surface");
        }
        assert!(kinds.len() == 2, "saw only {kinds:?}");
        // With σ = 3 cm the residuals along the rays have that spread.
        let noisy = scan(&scene, &LidarModel::vlp16(0.03), &sensor, &mut rng);
        let residuals: Vec<f64> = noisy
            .points
            .iter()
            .zip(&noisy.true_ranges)
            .map(|(p, r)| Vector3::from(p.map(f64::from)).norm() - *r as f64)
            .collect();
        let (sum, n): (f64, f64) = (residuals.iter().map(|r| r * r).sum(), residuals.len() as f64);
        let sigma = (sum / n).sqrt();
        assert!((sigma - 0.03).abs() < 0.006, "measured σ {sigma:.4}");
    }
}

#[test]
fn the_lidars_see_the_machine_itself() {
    let mut world = SimWorld::new(&site(2, 3)).unwrap();
    world.joints = Joints {
        boom: 0.3,
        stick: -1.2,
        wrist_tilt: -0.6,
        ..world.joints
    };
    world.step();
    let poses = world.model.forward(&world.world_from_chassis, &world.joints);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
    let s = scan(
        &world.scene(),
        &LidarModel::vlp16(0.0),
        &poses.world_from_lidar_left,
        &mut rng,
    );
    let links: std::collections::HashSet<&str> = s
        .tags
        .iter()
        .filter_map(|t| match t {
            HitTag::Machine(i) => world.machine_link_name(*i),
            _ => None,
        })
        .collect();
    assert!(
        links.contains("boom") || links.contains("stick"),
        "the arm is invisible: {links:?}"
    );
}

fn trajectory(id: u64, names: &[&str], points: &[(f64, Vec<f64>)]) -> JointTrajectory {
    JointTrajectory {
        trajectory_id: id,
        joint_names: names.iter().map(|s| s.to_string()).collect(),
        points: points
            .iter()
            .map(|(t, p)| TrajectoryPoint {
                time_from_start: *t,
                positions: p.clone(),
                velocities: vec![],
            })
            .collect(),
    }
}

#[test]
fn commands_outside_the_limits_are_refused_with_a_reason() {
    let s = site(1, 1);
    let world = SimWorld::new(&s).unwrap();
    let mut c = Controller::new(s.limits.clone());
    let now = 0;
    let r = c
        .command_trajectory(&world, &trajectory(1, &["boom"], &[(10.0, vec![2.0])]), now)
        .unwrap_err();
    assert_eq!(r.code, "joint_limit");
    assert!(
        r.message.contains("boom") && r.message.contains("outside"),
        "{}",
        r.message
    );
    let r = c
        .command_trajectory(&world, &trajectory(2, &["cabin_yaw"], &[(0.5, vec![2.0])]), now)
        .unwrap_err();
    assert_eq!(r.code, "speed_limit", "{}", r.message);
    let r = c
        .command_trajectory(&world, &trajectory(3, &["gripper"], &[(1.0, vec![0.5])]), now)
        .unwrap_err();
    assert_eq!(r.code, "malformed_trajectory");
    let r = c
        .command_trajectory(
            &world,
            &trajectory(4, &["cabin_yaw"], &[(1.0, vec![0.1]), (0.5, vec![0.2])]),
            now,
        )
        .unwrap_err();
    assert_eq!(r.code, "malformed_trajectory");
    // Stretched flat and low: the jaws would dig into the ground far beyond the reach limit.
    let r = c
        .command_trajectory(
            &world,
            &trajectory(5, &["boom", "stick", "wrist_tilt"], &[(20.0, vec![-0.5, -0.5, 0.0])]),
            now,
        )
        .unwrap_err();
    assert!(r.code == "workspace", "{}: {}", r.code, r.message);
    let ok = c.command_trajectory(&world, &trajectory(6, &["cabin_yaw"], &[(5.0, vec![0.5])]), now);
    assert!(ok.is_ok(), "{ok:?}");
}

#[test]
fn the_watchdog_halts_motion_when_commands_stop() {
    let s = site(1, 1);
    let mut world = SimWorld::new(&s).unwrap();
    let mut c = Controller::new(s.limits.clone());
    c.command_trajectory(&world, &trajectory(1, &["cabin_yaw"], &[(10.0, vec![3.0])]), 0)
        .unwrap();
    let (mut halted_at, mut speed_at_halt) = (None, 0.0);
    while world.time_ns < 3_000_000_000 {
        let now = world.time_ns;
        let (yaw, speed) = (world.joints.cabin_yaw, c.arm_velocity()[0]);
        for e in c.update(&mut world, now) {
            if e.code == "watchdog" {
                halted_at = Some((now, yaw));
                speed_at_halt = speed;
            }
        }
        world.step();
    }
    let (at, yaw) = halted_at.expect("the watchdog never fired");
    let watchdog_ns = s.limits.watchdog_ms * 1_000_000;
    assert!(at >= watchdog_ns && at <= watchdog_ns + 10_000_000, "fired at {at} ns");
    assert!(yaw > 0.0, "it had started moving");
    // It brakes at halt_braking × max_accel: from v it stops within v²/2a (and a step).
    let cabin = s.limits.joints.iter().find(|l| l.name == "cabin_yaw").unwrap();
    assert!(speed_at_halt > 0.2, "moving at {speed_at_halt} rad/s");
    let braking = speed_at_halt.powi(2) / (2.0 * s.limits.halt_braking * cabin.max_accel) + speed_at_halt * world.dt;
    let stopped = world.joints.cabin_yaw;
    assert!(
        stopped >= yaw && stopped - yaw <= braking + 1e-3,
        "braked over {:.4} rad, at most {braking:.4}",
        stopped - yaw
    );
    for _ in 0..100 {
        let now = world.time_ns;
        c.update(&mut world, now);
        world.step();
    }
    assert_eq!(world.joints.cabin_yaw, stopped, "it kept moving after the halt");
}

#[test]
fn a_fed_trajectory_runs_to_its_end_and_estop_brakes_it_to_rest() {
    let s = site(1, 1);
    let mut world = SimWorld::new(&s).unwrap();
    let mut c = Controller::new(s.limits.clone());
    let t = trajectory(7, &["cabin_yaw"], &[(2.0, vec![1.0])]);
    c.command_trajectory(&world, &t, 0).unwrap();
    while world.time_ns < 4_000_000_000 {
        let now = world.time_ns;
        c.command_trajectory(&world, &t, now).unwrap();
        c.update(&mut world, now);
        world.step();
    }
    assert!(
        (world.joints.cabin_yaw - 1.0).abs() < 1e-3,
        "{}",
        world.joints.cabin_yaw
    );
    let back = trajectory(8, &["cabin_yaw"], &[(4.0, vec![0.0])]);
    c.command_trajectory(&world, &back, world.time_ns).unwrap();
    for _ in 0..100 {
        let now = world.time_ns;
        c.update(&mut world, now);
        world.step();
    }
    let stop = OperatorCommand {
        action: OperatorAction::EStop,
        operator: "site lead".into(),
        reason: "person in the swing radius".into(),
    };
    assert!(c.operator(&stop).is_some());
    let yaw = world.joints.cabin_yaw;
    let speed = c.arm_velocity()[0].abs();
    for _ in 0..100 {
        let now = world.time_ns;
        c.update(&mut world, now);
        world.step();
    }
    // Braked at halt_braking × max_accel.
    let cabin = s.limits.joints.iter().find(|l| l.name == "cabin_yaw").unwrap();
    assert!(speed > 0.05, "moving at {speed} rad/s when stopped");
    let braking = speed.powi(2) / (2.0 * s.limits.halt_braking * cabin.max_accel) + speed * world.dt;
    assert!(
        (world.joints.cabin_yaw - yaw).abs() <= braking + 1e-3,
        "moved {:.4} rad after the e-stop, braking takes {braking:.4}",
        (world.joints.cabin_yaw - yaw).abs()
    );
    let stopped = world.joints.cabin_yaw;
    for _ in 0..100 {
        let now = world.time_ns;
        c.update(&mut world, now);
        world.step();
    }
    assert_eq!(world.joints.cabin_yaw, stopped, "moved after braking to rest");
    let r = c
        .command_trajectory(
            &world,
            &trajectory(9, &["cabin_yaw"], &[(4.0, vec![0.0])]),
            world.time_ns,
        )
        .unwrap_err();
    assert_eq!(r.code, "estopped");
}

#[test]
fn the_chassis_walks_to_another_station_on_the_ground() {
    let s = site(1, 1);
    let mut world = SimWorld::new(&s).unwrap();
    let mut c = Controller::new(s.limits.clone());
    // Away from the stock area (at +x): nothing in the way.
    let go = ChassisCommand {
        command_id: 1,
        position: [-3.0, -2.0],
        yaw_deg: 45.0,
    };
    c.command_chassis(&world, &go, 0).unwrap();
    let mut arrived = false;
    while world.time_ns < 20_000_000_000 && !arrived {
        let now = world.time_ns;
        c.command_chassis(&world, &go, now).unwrap();
        arrived = c.update(&mut world, now).iter().any(|e| e.code == "station_reached");
        world.step();
    }
    assert!(arrived, "never arrived");
    let p = world.world_from_chassis.translation.vector;
    assert!((p.x + 3.0).abs() < 1e-6 && (p.y + 2.0).abs() < 1e-6);
    assert!(
        (p.z - world.terrain.height_at(-3.0, -2.0)).abs() < 1e-9,
        "not on the ground"
    );
    assert!((world.world_from_chassis.rotation.euler_angles().2 - 45f64.to_radians()).abs() < 1e-6);
    // 3.6 m at 0.5 m/s: about 7.2 s.
    assert!(world.time_ns > 7_000_000_000, "walked too fast");
    let off = ChassisCommand {
        command_id: 2,
        position: [500.0, 0.0],
        yaw_deg: 0.0,
    };
    assert_eq!(
        c.command_chassis(&world, &off, world.time_ns).unwrap_err().code,
        "workspace"
    );
}

#[test]
fn a_scenario_can_put_a_stone_into_the_gripper() {
    let mut world = SimWorld::new(&site(2, 4)).unwrap();
    assert!(world.settle(30.0));
    world.put_stone_in_gripper(1).unwrap();
    assert!(world.put_stone_in_gripper(0).is_err(), "two stones in one gripper");
    for _ in 0..240 {
        world.step();
    }
    let tool = |w: &SimWorld| w.model.forward(&w.world_from_chassis, &w.joints).world_from_gripper;
    let offset = |w: &SimWorld| (tool(w).inverse() * w.stone_pose(1).unwrap()).translation.vector.norm();
    assert!(offset(&world) < 0.3, "held {:.3} m from the tool point", offset(&world));
    let before = offset(&world);
    // It turns with the wrist.
    for _ in 0..480 {
        world.joints.wrist_rotate += 0.002;
        world.step();
    }
    assert!((offset(&world) - before).abs() < 0.02, "it slid in the jaws");
}

#[test]
fn a_scenario_can_lift_a_stone_out_of_the_site() {
    use cairn_protocol::messages::SimScenario;
    let (mut twin, settled) = Twin::new(&site(3, 4), 30.0).unwrap();
    assert!(settled);
    let seen = |twin: &Twin| {
        let w = &twin.world;
        let poses = w.model.forward(&w.world_from_chassis, &w.joints);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut tags = std::collections::HashSet::new();
        for sensor in [poses.world_from_lidar_left, poses.world_from_lidar_right] {
            tags.extend(scan(&w.scene(), &LidarModel::vlp16(0.0), &sensor, &mut rng).tags);
        }
        tags
    };
    // A stone the LiDARs see now.
    let stone = (0..3u32)
        .find(|i| seen(&twin).contains(&HitTag::Stone(*i)))
        .expect("the LiDARs see no stone") as usize;
    let id = twin.world.stones[stone].shape.id.clone();
    let before = twin.world.stone_pose(stone).unwrap();
    let others: Vec<_> = (0..3)
        .filter(|&i| i != stone)
        .map(|i| twin.world.stone_pose(i).unwrap())
        .collect();

    let alert = twin
        .command(Command::Scenario(SimScenario::LiftStoneAway { stone_id: id.clone() }))
        .unwrap();
    assert_eq!(alert.code, "scenario", "{}", alert.message);
    assert!(!seen(&twin).contains(&HitTag::Stone(stone as u32)), "still seen");
    // Frozen where it went, for as long as the twin runs; the truth says where that is.
    let mut truth = None;
    for _ in 0..(1.5 * twin.world.dt.recip()) as usize {
        let out = twin.step();
        if let Some(t) = out.stone_truth.iter().find(|t| t.stone_id == id) {
            truth = Some(t.world_from_stone);
        }
    }
    let after = twin.world.stone_pose(stone).unwrap();
    let lifted = after.translation.vector - before.translation.vector;
    assert!(
        (lifted - Vector3::z() * cairn_sim::world::LIFTED_AWAY_HEIGHT).norm() < 1e-3,
        "moved by {lifted:?}"
    );
    let truth = truth.expect("no stone truth within 1.5 s");
    assert!((truth.translation[2] - after.translation.z).abs() < 1e-3, "{truth:?}");
    // Nothing else moved, and the stone is out of reach of the gripper and of the scenario.
    for (i, pose) in (0..3).filter(|&i| i != stone).zip(others) {
        let moved = (twin.world.stone_pose(i).unwrap().translation.vector - pose.translation.vector).norm();
        assert!(moved < 0.01, "stone {i} moved {moved} m");
    }
    assert!(twin.world.put_stone_in_gripper(stone).is_err());
    for scenario in [
        SimScenario::LiftStoneAway { stone_id: id },
        SimScenario::LiftStoneAway {
            stone_id: "no-such-stone".into(),
        },
    ] {
        let alert = twin.command(Command::Scenario(scenario)).unwrap();
        assert_eq!(alert.code, "scenario_refused", "{}", alert.message);
    }
}

#[test]
fn a_walk_through_the_stock_pile_is_refused_and_one_away_from_it_is_not() {
    let s = SiteConfig::embedded_default().unwrap();
    let mut world = SimWorld::new(&s).unwrap();
    assert!(world.settle(30.0));
    let mut c = Controller::new(s.limits.clone());
    let centre = s.sim.stock_area_centre;
    let far_side = [centre[0] + s.sim.stock_area_radius + 4.0, centre[1]];
    let through = ChassisCommand {
        command_id: 1,
        position: far_side,
        yaw_deg: 0.0,
    };
    let refusal = c.command_chassis(&world, &through, 0).unwrap_err();
    assert_eq!(refusal.code, "path_blocked", "{refusal:?}");
    assert!(refusal.message.contains("stone-"), "{}", refusal.message);
    // Backwards, away from every stone: allowed, and the machine walks.
    let away = ChassisCommand {
        command_id: 2,
        position: [centre[0] - s.sim.stock_area_radius - 6.0, centre[1]],
        yaw_deg: 0.0,
    };
    c.command_chassis(&world, &away, 0).unwrap();
    // A stone taken off the site is no obstacle: with every stone lifted away, the walk through
    // is allowed.
    for i in 0..world.stones.len() {
        world.lift_stone_away(i).unwrap();
    }
    let through = ChassisCommand {
        command_id: 3,
        ..through
    };
    c.command_chassis(&world, &through, 0).unwrap();
}

#[test]
fn the_jaws_pads_friction_decides_what_a_grip_holds() {
    // A force that holds the stone with pads of μ = 0.7 (1.5 times its weight) and not with
    // slippery ones (μ = 0.2: less than half of it).
    let hold = |jaw_friction: f64| {
        let mut s = site(1, 21);
        s.sim.jaw_friction = jaw_friction;
        let mut world = SimWorld::new(&s).unwrap();
        let mut controller = Controller::new(s.limits.clone());
        let weight = world.stones[0].shape.mass.mass * 9.81;
        gripper_around_first_stone(&mut world);
        close(&mut world, &mut controller, 1.1 * weight);
        (world.grasp.is_some(), world.check_grasp())
    };
    let (held, check) = hold(0.7);
    assert!(held, "pads of 0.7: {check:?}");
    let (held, check) = hold(0.2);
    assert!(
        !held && matches!(check, GraspCheck::TooHeavy { .. }),
        "pads of 0.2: {check:?}"
    );
}

#[test]
fn trajectories_that_accelerate_beyond_the_limits_are_refused_and_others_run_within_them() {
    let s = site(1, 1);
    let mut world = SimWorld::new(&s).unwrap();
    let mut c = Controller::new(s.limits.clone());
    let cabin = s.limits.joints.iter().find(|l| l.name == "cabin_yaw").unwrap().clone();
    // Out 0.5 rad in 1 s and straight back: the turn at the far end needs 1 rad/s².
    let t = trajectory(1, &["cabin_yaw"], &[(1.0, vec![0.5]), (2.0, vec![0.0])]);
    let refused = c.command_trajectory(&world, &t, 0).unwrap_err();
    assert_eq!(refused.code, "accel_limit", "{refused:?}");
    assert!(refused.message.contains("at point 0"), "{}", refused.message);
    // From rest, too quick a start is refused too.
    let jump = trajectory(2, &["cabin_yaw"], &[(0.5, vec![0.25])]);
    let refused = c.command_trajectory(&world, &jump, 0).unwrap_err();
    assert_eq!(refused.code, "accel_limit");
    assert!(refused.message.contains("at the start"), "{}", refused.message);
    // 1 rad in 4 s, a pause, and back: accepted, and followed within the speed limit.
    let t = trajectory(
        3,
        &["cabin_yaw"],
        &[(4.0, vec![1.0]), (5.0, vec![1.0]), (9.0, vec![0.0])],
    );
    c.command_trajectory(&world, &t, 0).unwrap();
    let (mut previous, mut fastest) = (world.joints.cabin_yaw, 0.0f64);
    while world.time_ns < 10_000_000_000 {
        let now = world.time_ns;
        if now < 9_000_000_000 {
            c.command_trajectory(&world, &t, now).unwrap();
        }
        c.update(&mut world, now);
        world.step();
        fastest = fastest.max((world.joints.cabin_yaw - previous).abs() / world.dt);
        previous = world.joints.cabin_yaw;
    }
    assert!(fastest <= cabin.max_speed * 1.001, "{fastest} rad/s");
    assert!(
        world.joints.cabin_yaw.abs() < 1e-3,
        "ended at {}",
        world.joints.cabin_yaw
    );
    assert!(!c.is_moving(), "still moving at the end");
}

#[test]
fn a_held_stone_holds_at_rest_and_slips_under_a_hard_stop() {
    let (mut twin, _) = Twin::new(&site(1, 21), 0.0).unwrap();
    let at = gripper_around_first_stone(&mut twin.world);
    close(&mut twin.world, &mut twin.controller, 60_000.0);
    assert!(twin.world.grasp.is_some(), "not held: {:?}", twin.world.check_grasp());
    // Squeeze just hard enough to hold at rest: the load takes 80 % of the friction.
    let rotator = |w: &SimWorld| w.model.forward(&w.world_from_chassis, &w.joints).world_from_rotator;
    let at_rest = twin.world.grip_load(&rotator(&twin.world)).unwrap().utilisation();
    twin.world.grip_force *= at_rest / 0.8;
    lift(&mut twin.world, at, 0.6);
    assert!(twin.world.grasp.is_some(), "lost on a gentle lift");
    let lifted = twin.world.stone_pose(0).unwrap().translation.z;
    // Swing the cabin up to 0.6 rad/s and down again at 0.6 rad/s² (points every 0.1 s), and
    // hit the e-stop at full speed.
    let yaw = twin.world.joints.cabin_yaw;
    let ramp: Vec<(f64, Vec<f64>)> = (1..=30)
        .map(|k| {
            let t = k as f64 * 0.1;
            let turned = if t <= 1.0 {
                0.3 * t * t
            } else if t <= 2.0 {
                0.3 + 0.6 * (t - 1.0)
            } else {
                0.9 + 0.6 * (t - 2.0) - 0.3 * (t - 2.0).powi(2)
            };
            (t, vec![yaw - turned])
        })
        .collect();
    let swing = trajectory(9, &["cabin_yaw"], &ramp);
    let mut alerts = Vec::new();
    let start = twin.elapsed_ns();
    while twin.elapsed_ns() < start + 1_500_000_000 {
        if let Some(refusal) = twin.command(Command::Trajectory(swing.clone())) {
            panic!("{refusal:?}");
        }
        alerts.extend(twin.step().alerts);
    }
    assert!(
        twin.world.grasp.is_some() && alerts.iter().all(|a| a.code != "grasp_lost"),
        "lost while swinging: {alerts:?}"
    );
    twin.command(Command::Operator(OperatorCommand {
        action: OperatorAction::EStop,
        operator: "test".into(),
        reason: "hard stop".into(),
    }));
    for _ in 0..480 {
        alerts.extend(twin.step().alerts);
    }
    let lost = alerts
        .iter()
        .find(|a| a.code == "grasp_lost")
        .expect("it held through a hard stop");
    assert!(lost.message.contains("slipped"), "{}", lost.message);
    assert!(twin.world.grasp.is_none());
    assert!(
        twin.world.stone_pose(0).unwrap().translation.z < lifted - 0.3,
        "the stone did not fall"
    );
}

#[test]
fn the_machines_contacts_are_reported_and_the_grasp_is_marked() {
    let (mut twin, _) = Twin::new(&site(1, 21), 0.0).unwrap();
    let at = gripper_around_first_stone(&mut twin.world);
    close(&mut twin.world, &mut twin.controller, 60_000.0);
    assert!(twin.world.grasp.is_some());
    let mut reports = Vec::new();
    for _ in 0..60 {
        reports.extend(twin.step().contacts);
    }
    let grasp: Vec<_> = reports.iter().flat_map(|r| &r.contacts).filter(|c| c.grasp).collect();
    assert!(
        grasp
            .iter()
            .any(|c| c.body.starts_with("jaw") && c.other == "stone-000"),
        "no grasp contact in {reports:?}"
    );
    assert!(reports.iter().all(|r| r.steps > 0));
    // Held, the stone still touches everything but the jaws: it rests on its bed.
    assert!(
        reports
            .iter()
            .flat_map(|r| &r.contacts)
            .any(|c| c.body == "stone-000" && c.other == "ground" && !c.grasp),
        "the held stone does not touch the ground it lies on: {reports:?}"
    );
    // Open, and push the jaws into the ground beside the stone.
    twin.command(Command::Gripper(GripperCommand {
        command_id: 5,
        action: GripperAction::Open,
        max_force: 0.0,
        opening: None,
    }));
    let chassis = twin.world.world_from_chassis;
    let beside = {
        let poses = twin.world.model.forward(&chassis, &at);
        let p = poses.world_from_gripper.translation.vector;
        // 1.5 m further out from the machine.
        let out = Vector3::new(p.x, p.y, 0.0).normalize() * 1.5;
        let q = Point3::new(p.x + out.x, p.y + out.y, 0.0);
        Point3::new(q.x, q.y, twin.world.terrain.height_at(q.x, q.y))
    };
    let dig = twin
        .world
        .model
        .reach_down(&chassis, &beside, at.wrist_rotate, 1.6)
        .unwrap();
    twin.world.joints = dig;
    let mut reports = Vec::new();
    for _ in 0..30 {
        reports.extend(twin.step().contacts);
    }
    let ground = reports
        .iter()
        .flat_map(|r| &r.contacts)
        .find(|c| c.other == "ground")
        .expect("the jaws in the ground were not reported");
    assert!(!ground.grasp && ground.depth > 0.05, "{ground:?}");
}

#[test]
fn with_truth_off_the_twin_emits_no_truth_and_refuses_scenarios() {
    let mut s = site(2, 3);
    s.sim.truth = false;
    let (mut twin, _) = Twin::new(&s, 5.0).unwrap();
    let refused = twin
        .command(Command::Scenario(
            cairn_protocol::messages::SimScenario::PutStoneInGripper {
                stone_id: "stone-000".into(),
            },
        ))
        .unwrap();
    assert_eq!(refused.code, "scenario_disabled");
    assert!(twin.world.grasp.is_none());
    let (mut joints, mut truth) = (0, 0);
    for _ in 0..480 {
        let out = twin.step();
        joints += usize::from(out.joint_states.is_some());
        truth += usize::from(out.machine_truth.is_some()) + out.stone_truth.len() + usize::from(out.contacts.is_some());
    }
    assert!(joints > 100, "the machine interface stopped too");
    assert_eq!(truth, 0, "truth emitted with sim.truth off");
}

#[test]
fn the_example_sites_stock_areas_hold_their_inventories() {
    // Hand-sized stones keep jittering at the site's 240 Hz physics rate (small stones want a
    // finer step, for the towers' issue): for them only the room is checked, after 10 s.
    for (file, must_settle) in [("boulders-40.toml", true), ("hand-sized-160.toml", false)] {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../site-config/sites")
            .join(file);
        let site = SiteConfig::load(&path).unwrap();
        let mut world = SimWorld::new(&site).unwrap();
        let settled = world.settle(if must_settle { 60.0 } else { 10.0 });
        assert!(settled || !must_settle, "{file}: still moving after 60 s");
        let [cx, cy] = site.sim.stock_area_centre;
        for (i, stone) in world.stones.iter().enumerate() {
            let p = world.stone_pose(i).unwrap().translation.vector;
            let off = (p.x - cx).hypot(p.y - cy);
            assert!(
                off <= site.sim.stock_area_radius + 2.0 * stone.radius as f64,
                "{file}: {} rolled {off:.2} m from the stock area's centre",
                stone.shape.id
            );
        }
    }
}

#[test]
fn with_a_lag_the_arm_trails_its_setpoints_within_its_limits_and_settles_on_the_last_point() {
    let mut s = site(1, 1);
    for joint in &mut s.limits.joints {
        joint.lag_s = 0.15;
    }
    let cabin = s.limits.joints.iter().find(|l| l.name == "cabin_yaw").unwrap().clone();
    let mut world = SimWorld::new(&s).unwrap();
    let mut c = Controller::new(s.limits.clone());
    // 0.5 rad/s from rest: the setpoint jumps to speed, the arm cannot.
    let t = trajectory(7, &["cabin_yaw"], &[(2.0, vec![1.0])]);
    c.command_trajectory(&world, &t, 0).unwrap();
    let (mut worst, mut last_speed, mut highest) = (0.0_f64, 0.0_f64, f64::MIN);
    while world.time_ns < 5_000_000_000 {
        let now = world.time_ns;
        if now < 2_000_000_000 {
            c.command_trajectory(&world, &t, now).unwrap();
        }
        c.update(&mut world, now);
        world.step();
        let speed = c.arm_velocity()[0];
        assert!(speed.abs() <= cabin.max_speed + 1e-9, "{speed} rad/s");
        assert!(
            (speed - last_speed).abs() <= cabin.max_accel * world.dt + 1e-9,
            "speed jumped from {last_speed} to {speed} rad/s in one step"
        );
        last_speed = speed;
        highest = highest.max(world.joints.cabin_yaw);
        if let Some(error) = c.tracking_error() {
            worst = worst.max(error[0].abs());
        }
    }
    // Speeding up at 0.8 rad/s² to 0.5 rad/s leaves it about 0.16 rad behind.
    assert!(worst > 0.1 && worst < 0.3, "largest tracking error {worst} rad");
    assert!(highest <= 1.0 + 1e-3, "overshot the last point to {highest} rad");
    assert!(
        (world.joints.cabin_yaw - 1.0).abs() < 1e-3,
        "settled at {}",
        world.joints.cabin_yaw
    );
    assert!(c.tracking_error().is_none(), "the trajectory never ended");
}

/// Jaws told to open to a gap go to it, wider or narrower, and stop there; a gap outside their
/// stroke is refused with the reason, and the jaws keep theirs.
#[test]
fn the_jaws_open_to_the_gap_asked_for() {
    let site = site(1, 21);
    let mut world = SimWorld::new(&site).unwrap();
    let mut controller = Controller::new(site.limits.clone());
    let mut open_to = |world: &mut SimWorld, id: u64, opening: Option<f64>| {
        let cmd = GripperCommand {
            command_id: id,
            action: GripperAction::Open,
            max_force: 0.0,
            opening,
        };
        run_gripper(world, &mut controller, &cmd, 6000)?;
        Ok::<f64, cairn_sim::machine::Refusal>(world.joints.gripper)
    };
    let start = world.joints.gripper;
    let wider = open_to(&mut world, 1, Some(start + 0.3)).unwrap();
    assert!((wider - (start + 0.3)).abs() < 1e-6, "{wider}");
    let narrower = open_to(&mut world, 2, Some(0.5)).unwrap();
    assert!((narrower - 0.5).abs() < 1e-6, "{narrower}");
    let refused = open_to(&mut world, 3, Some(2.5)).unwrap_err();
    assert_eq!(refused.code, "malformed_gripper", "{refused:?}");
    assert!(refused.message.contains("stroke"), "{}", refused.message);
    assert_eq!(world.joints.gripper, narrower);
    let max = site.limits.joint("gripper").unwrap().max;
    let full = open_to(&mut world, 4, None).unwrap();
    assert!((full - max).abs() < 1e-9, "{full}");
}
