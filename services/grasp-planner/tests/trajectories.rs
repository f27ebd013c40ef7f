//! Planned segments go through the twin's own command checks: the planner's limits are the
//! twin's, so that an executed plan is never refused.

// Test code: an unwrap that fails is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use cairn_geometry::inverse::{gripper_rotation, solve};
use cairn_geometry::kinematics::Joints;
use cairn_geometry::machine_limits::ARM;
use cairn_grasp_planner::trajectory::{Segment, knots};
use cairn_protocol::messages::{JointTrajectory, TrajectoryPoint};
use cairn_sim::machine::Controller;
use cairn_sim::world::SimWorld;
use cairn_site_config::SiteConfig;
use cairn_site_config::grasp_planner::GraspPlannerParams;
use nalgebra::{Isometry3, Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn trajectory(id: u64, points: &[(f64, Vec<f64>)]) -> JointTrajectory {
    JointTrajectory {
        trajectory_id: id,
        joint_names: ARM.iter().map(|s| s.to_string()).collect(),
        points: points
            .iter()
            .map(|(t, p)| TrajectoryPoint {
                time_from_start: *t,
                positions: p.clone(),
                velocities: Vec::new(),
            })
            .collect(),
    }
}

#[test]
fn planned_segments_pass_the_twins_checks_and_faster_ones_do_not() {
    let mut site = SiteConfig::embedded_default().unwrap();
    if let cairn_site_config::InventoryConfig::Simulated { count, .. } = &mut site.inventory {
        *count = 2;
    }
    let mut world = SimWorld::new(&site).unwrap();
    let params = GraspPlannerParams::default();
    let limits = site.limits.clone();
    let chassis = world.world_from_chassis;
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    // Gripper poses over the arm's working range, straight down or tipped, jaws any way.
    let mut configurations = Vec::new();
    while configurations.len() < 30 {
        let target = Point3::new(
            rng.random_range(-8.0..8.0),
            rng.random_range(-8.0..8.0),
            rng.random_range(0.8..3.0),
        );
        let ground = world.terrain.height_at(target.x, target.y);
        let target = Point3::new(target.x, target.y, target.z + ground);
        let Ok((heading, normal)) = cairn_geometry::inverse::arm_plane_at(&world.model, &chassis, &target) else {
            continue;
        };
        let tip: f64 = rng.random_range(-0.5..0.5);
        let tool = -Vector3::z() * tip.cos() + heading * tip.sin();
        let pose = Isometry3::from_parts(target.coords.into(), gripper_rotation(&tool, &normal));
        if let Ok(joints) = solve(&world.model, &chassis, &pose, 0.5, &limits.joints, &Joints::default()) {
            configurations.push(joints);
        }
    }
    let mut controller = Controller::new(limits.clone());
    for (k, pair) in configurations.windows(2).enumerate() {
        world.joints = pair[0];
        let segment = Segment::new(pair[0], pair[1], &limits, params.speed_fraction, params.knot_step_s);
        let points = knots(&segment, params.knot_step_s);
        controller
            .command_trajectory(&world, &trajectory(2 * k as u64 + 1, &points), 0)
            .unwrap_or_else(|r| panic!("segment {k}: {} {}", r.code, r.message));
        // Twice as fast breaks the speed or the acceleration limit: the check is not idle.
        let hurried: Vec<(f64, Vec<f64>)> = points.iter().map(|(t, p)| (t * 0.45, p.clone())).collect();
        let refusal = Controller::new(limits.clone())
            .command_trajectory(&world, &trajectory(2 * k as u64 + 2, &hurried), 0)
            .unwrap_err();
        assert!(
            matches!(refusal.code, "speed_limit" | "accel_limit"),
            "{}",
            refusal.code
        );
        // Where the segment ends is where it was asked to.
        let end = segment.at(segment.duration).to_array();
        let goal = pair[1].to_array();
        assert!((0..5).all(|j| (end[j] - goal[j]).abs() < 1e-12));
    }
}
