//! The whole scan in-process against the simulator: a stone put into the gripper, the planned
//! scan motion executed by the twin's controller, its LiDAR and joint streams accumulated, and
//! the model compared with the twin's true stone.

// Test code: an unwrap that fails is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use cairn_geometry::MachineModel;
use cairn_protocol::keys::LidarSide;
use cairn_protocol::messages::SimScenario;
use cairn_scanning::accumulate::{AccumulateParams, Accumulator};
use cairn_scanning::evaluate::compare;
use cairn_scanning::motion::{MotionParams, scan_motion, to_trajectory};
use cairn_scanning::{ModelParams, ReconstructParams, model_from_points};
use cairn_sim::scripted::{execute_trajectory, held_stone};
use cairn_sim::twin::{Command, Twin};
use cairn_site_config::SiteConfig;

fn scan_one(stone: &str) -> (cairn_scanning::evaluate::Accuracy, cairn_scanning::ScannedStone, f64) {
    let site = SiteConfig::embedded_default().unwrap();
    let (mut twin, _) = Twin::new(&site, 5.0).unwrap();
    let alert = twin
        .command(Command::Scenario(SimScenario::PutStoneInGripper {
            stone_id: stone.into(),
        }))
        .unwrap();
    assert_eq!(alert.code, "scenario", "{alert:?}");
    let model = MachineModel::new(site.machine.clone());
    let waypoints = scan_motion(
        &model,
        &site.limits.joints,
        &twin.world.joints,
        &MotionParams::default(),
    )
    .unwrap();
    let trajectory = to_trajectory(1, &waypoints);
    let mut accumulator = Accumulator::new(model, AccumulateParams::default());
    execute_trajectory(&mut twin, &trajectory, |_, t, out| {
        if let Some(j) = &out.joint_states {
            accumulator.joint_state(t, j).unwrap();
        }
        for (side, cloud) in LidarSide::BOTH.iter().zip(&out.lidar) {
            if let Some(cloud) = cloud {
                accumulator.scan(*side, t, cloud).unwrap();
            }
        }
    })
    .unwrap();
    accumulator.process();
    let started = std::time::Instant::now();
    let scanned = model_from_points(
        accumulator.points(),
        &accumulator.jaw_bounds(),
        site.inventory.density(),
        &ReconstructParams::default(),
        &ModelParams::default(),
    )
    .unwrap();
    let seconds = started.elapsed().as_secs_f64();
    let (index, gripper_from_stone) = held_stone(&twin).expect("the stone is still held");
    let truth = &twin.world.stones[index].shape;
    let accuracy = compare(&scanned, &truth.mesh, &truth.mass, &gripper_from_stone).unwrap();
    let st = &scanned.stats;
    println!(
        "{stone}: {accuracy:?}; seen {:.2}, jaw {:.2}, unseen {:.2}; counters {:?}; {seconds:.2} s",
        st.seen_fraction, st.jaw_fraction, st.unseen_fraction, accumulator.counters
    );
    (accuracy, scanned, seconds)
}

/// The figures, on one stone; `cairn bench --filter scanning` measures them over 20.
#[test]
fn a_scanned_stone_matches_the_true_one() {
    let (a, scanned, _) = scan_one("stone-003");
    assert!(a.volume_error < 0.05, "{a:?}");
    assert!(a.center_of_mass_error < 0.02, "{a:?}");
    assert!(a.surface_p95 < 0.03 * a.size.max(1.0), "{a:?}");
    assert!(a.hausdorff < 0.15, "{a:?}");
    let g = &scanned.geometry;
    assert!(
        g.faces.len() >= 4 && g.edges.len() >= 4,
        "{} faces, {} edges",
        g.faces.len(),
        g.edges.len()
    );
    assert!((500..=2000).contains(&g.mesh.triangles.len()));
}
