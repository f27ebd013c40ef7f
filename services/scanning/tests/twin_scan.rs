//! The whole scan in-process against the simulator, through the `Scanner` the node uses: a
//! stone put into the gripper, the planned scan motion executed by the twin's controller, its
//! LiDAR and joint streams fed to the scanner, and the model compared with the twin's true
//! stone.
//!
//! A representative set of the default site's stones, each held to the issue's figures (volume
//! < 5 %, centre of mass < 2 cm, surface p95 < 3 cm per metre of stone): three typical ones and
//! the hardest, the long stone-013 and stone-016, whose far ends are never seen.

// Test code: an unwrap that fails is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use cairn_geometry::MachineModel;
use cairn_protocol::keys::LidarSide;
use cairn_protocol::messages::SimScenario;
use cairn_scanning::accumulate::to_joint_state;
use cairn_scanning::evaluate::{Accuracy, compare};
use cairn_scanning::motion::to_trajectory;
use cairn_scanning::{RockDensity, ScannedStone, Scanner};
use cairn_sim::scripted::{execute_trajectory, held_stone};
use cairn_sim::twin::{Command, Twin};
use cairn_site_config::SiteConfig;

fn scan_one(stone: &str) -> (Accuracy, ScannedStone) {
    let site = SiteConfig::embedded_default().unwrap();
    let (mut twin, _) = Twin::new(&site, 5.0).unwrap();
    let alert = twin
        .command(Command::Scenario(SimScenario::PutStoneInGripper {
            stone_id: stone.into(),
        }))
        .unwrap();
    assert_eq!(alert.code, "scenario", "{alert:?}");
    let mut scanner = Scanner::new(
        MachineModel::new(site.machine.clone()),
        &site.limits.joints,
        &site.scanning,
    );
    let waypoints = scanner.plan(&to_joint_state(&twin.world.joints)).unwrap();
    execute_trajectory(&mut twin, &to_trajectory(1, &waypoints), |_, t, out| {
        if let Some(j) = &out.joint_states {
            scanner.joint_state(t, j).unwrap();
        }
        for (side, cloud) in LidarSide::BOTH.iter().zip(&out.lidar) {
            if let Some(cloud) = cloud {
                scanner.scan(*side, t, cloud).unwrap();
            }
        }
    })
    .unwrap();
    let started = std::time::Instant::now();
    let scanned = scanner
        .finish(&RockDensity::of_inventory(&site.inventory), None)
        .unwrap();
    let seconds = started.elapsed().as_secs_f64();
    let (index, gripper_from_stone) = held_stone(&twin).expect("the stone is still held");
    let truth = &twin.world.stones[index].shape;
    let accuracy = compare(&scanned, &truth.mesh, &truth.mass, &gripper_from_stone).unwrap();
    let st = &scanned.stats;
    println!(
        "{stone}: {accuracy:?}; seen {:.2}, jaw {:.2}, unseen {:.2}; counters {:?}; {seconds:.2} s",
        st.seen_fraction,
        st.jaw_fraction,
        st.unseen_fraction,
        scanner.counters()
    );
    (accuracy, scanned)
}

/// Bounds on one stone: |volume error|, centre-of-mass error (m), surface p95 per metre of
/// stone (m per m).
struct Bounds {
    volume: f64,
    centre_of_mass: f64,
    surface_p95_per_metre: f64,
}

/// The issue's figures.
const ISSUE: Bounds = Bounds {
    volume: 0.05,
    centre_of_mass: 0.02,
    surface_p95_per_metre: 0.03,
};

fn check(stone: &str, bounds: Bounds) {
    let (a, scanned) = scan_one(stone);
    let per_metre = a.surface_p95 / a.size;
    assert!(a.volume_error < bounds.volume, "{stone}: volume {a:?}");
    assert!(
        a.centre_of_mass_error < bounds.centre_of_mass,
        "{stone}: centre of mass {a:?}"
    );
    assert!(
        per_metre < bounds.surface_p95_per_metre,
        "{stone}: surface p95 {per_metre:.4} per metre: {a:?}"
    );
    // The mass follows the volume at the nominal density; the model says how uncertain it is.
    let g = &scanned.geometry;
    assert!(g.mass_std_dev > 0.0 && a.mass_error_in_std_devs.is_finite(), "{a:?}");
    // The model a planner gets: closed, with faces and edges between them.
    g.mesh.check_closed().unwrap();
    assert!(
        g.faces.len() >= 4 && g.edges.len() >= 4,
        "{} faces, {} edges",
        g.faces.len(),
        g.edges.len()
    );
}

#[test]
fn stone_003_typical_meets_the_figures() {
    check("stone-003", ISSUE);
}

#[test]
fn stone_008_typical_meets_the_figures() {
    check("stone-008", ISSUE);
}

#[test]
fn stone_011_typical_meets_the_figures() {
    check("stone-011", ISSUE);
}

#[test]
fn stone_013_the_longest_meets_the_figures() {
    check("stone-013", ISSUE);
}

#[test]
fn stone_016_long_meets_the_figures() {
    check("stone-016", ISSUE);
}
