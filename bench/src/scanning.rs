//! In-gripper scanning on the twin, against the true stones: each of 20 stones is put into the
//! gripper, the planned scan motion runs through the twin's controller, and the model built
//! from the accumulated returns is compared with the stone the twin simulates.

use std::time::Instant;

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

use crate::Report;

const STONES: usize = 20;

struct Run {
    accuracy: Accuracy,
    scanned: ScannedStone,
    processing_s: f64,
    motion_s: f64,
    returns: u64,
}

fn scan(site: &SiteConfig, stone: &str) -> anyhow::Result<Run> {
    let (mut twin, _) = Twin::new(site, 5.0)?;
    let alert = twin.command(Command::Scenario(SimScenario::PutStoneInGripper {
        stone_id: stone.into(),
    }));
    anyhow::ensure!(
        alert.as_ref().is_some_and(|a| a.code == "scenario"),
        "{stone}: {alert:?}"
    );
    let mut scanner = Scanner::new(
        MachineModel::new(site.machine.clone()),
        &site.limits.joints,
        &site.scanning,
    );
    let waypoints = scanner.plan(&to_joint_state(&twin.world.joints))?;
    let trajectory = to_trajectory(1, &waypoints);
    execute_trajectory(&mut twin, &trajectory, |_, t, out| {
        // The twin's streams are well formed: a refusal here would show in the counters.
        if let Some(j) = &out.joint_states {
            let _ = scanner.joint_state(t, j);
        }
        for (side, cloud) in LidarSide::BOTH.iter().zip(&out.lidar) {
            if let Some(cloud) = cloud {
                let _ = scanner.scan(*side, t, cloud);
            }
        }
    })
    .map_err(|a| anyhow::anyhow!("{stone}: the scan motion was refused: {}", a.message))?;
    let c = scanner.counters();
    anyhow::ensure!(
        c.scans_refused == 0 && c.joint_states_refused == 0,
        "{stone}: the twin's input was refused: {c:?}"
    );
    let started = Instant::now();
    let scanned = scanner.finish(&RockDensity::of_inventory(&site.inventory))?;
    let processing_s = started.elapsed().as_secs_f64();
    let (index, gripper_from_stone) =
        held_stone(&twin).ok_or_else(|| anyhow::anyhow!("{stone} fell out of the gripper"))?;
    let truth = &twin.world.stones[index].shape;
    let accuracy = compare(&scanned, &truth.mesh, &truth.mass, &gripper_from_stone)?;
    Ok(Run {
        accuracy,
        scanned,
        processing_s,
        motion_s: waypoints.last().map(|w| w.0).unwrap_or(0.0),
        returns: scanner.counters().kept,
    })
}

fn percentile(values: &mut [f64], q: f64) -> f64 {
    values.sort_by(f64::total_cmp);
    values
        .get(((values.len() as f64 * q) as usize).min(values.len().saturating_sub(1)))
        .copied()
        .unwrap_or(f64::NAN)
}

pub fn run(site: &SiteConfig, report: &mut Report) -> anyhow::Result<()> {
    let export = std::path::Path::new("target/scanned-stones");
    std::fs::create_dir_all(export)?;
    let mut runs = Vec::new();
    for i in 0..STONES {
        let stone = format!("stone-{i:03}");
        let run = scan(site, &stone)?;
        let a = &run.accuracy;
        println!(
            "  {stone}: {:.2} m, volume {:+.1} %, mass {:+.1} % ({:+.1} σ), centre of mass {:.1} cm, surface p95 {:.1} cm, Hausdorff {:.1} cm, seen {:.0} %, jaw {:.0} %, {} returns, {:.2} s",
            a.size,
            a.volume_error_signed * 100.0,
            a.mass_error_signed * 100.0,
            a.mass_error_in_std_devs,
            a.centre_of_mass_error * 100.0,
            a.surface_p95 * 100.0,
            a.hausdorff * 100.0,
            run.scanned.stats.seen_fraction * 100.0,
            run.scanned.stats.jaw_fraction * 100.0,
            run.returns,
            run.processing_s
        );
        cairn_geometry::mesh_io::write_obj(&export.join(format!("{stone}.obj")), &run.scanned.geometry.mesh)?;
        runs.push(run);
    }
    let n = runs.len();
    let mut volume: Vec<f64> = runs.iter().map(|r| r.accuracy.volume_error * 100.0).collect();
    let mut com: Vec<f64> = runs.iter().map(|r| r.accuracy.centre_of_mass_error * 100.0).collect();
    // The surface figure is for a 1 m stone: scaled to each stone's size.
    let mut p95: Vec<f64> = runs
        .iter()
        .map(|r| r.accuracy.surface_p95 * 100.0 / r.accuracy.size.max(1e-3))
        .collect();
    let mut hausdorff: Vec<f64> = runs.iter().map(|r| r.accuracy.hausdorff * 100.0).collect();
    let mut processing: Vec<f64> = runs.iter().map(|r| r.processing_s).collect();
    let faces: Vec<f64> = runs
        .iter()
        .map(|r| r.scanned.geometry.mesh.triangles.len() as f64)
        .collect();
    let within = |v: &[f64], limit: f64| v.iter().filter(|x| **x < limit).count();
    report.add(
        "scanning/volume_error_median",
        percentile(&mut volume, 0.5),
        "%",
        format!(
            "{n} stones; max {:.1} %; {} of {n} under 5 % (target < 5 %)",
            percentile(&mut volume, 1.0),
            within(&volume, 5.0)
        ),
    );
    let mut volume_signed: Vec<f64> = runs.iter().map(|r| r.accuracy.volume_error_signed * 100.0).collect();
    let too_big = volume_signed.iter().filter(|v| **v > 0.0).count();
    report.add(
        "scanning/volume_error_signed_median",
        percentile(&mut volume_signed, 0.5),
        "%",
        format!(
            "(V − V_true) / V_true; min {:+.1} %, max {:+.1} %; {too_big} of {n} too big",
            percentile(&mut volume_signed, 0.0),
            percentile(&mut volume_signed, 1.0)
        ),
    );
    let mut mass: Vec<f64> = runs
        .iter()
        .map(|r| r.accuracy.mass_error_signed.abs() * 100.0)
        .collect();
    let mut mass_signed: Vec<f64> = runs.iter().map(|r| r.accuracy.mass_error_signed * 100.0).collect();
    let within_two_sigma = runs
        .iter()
        .filter(|r| r.accuracy.mass_error_in_std_devs.abs() <= 2.0)
        .count();
    report.add(
        "scanning/mass_error_median",
        percentile(&mut mass, 0.5),
        "%",
        format!(
            "|m − m_true| / m_true against the twin's true mass (each stone its own density); max {:.1} %; {within_two_sigma} of {n} within 2 σ of the model's mass_std_dev",
            percentile(&mut mass, 1.0)
        ),
    );
    let heavy = mass_signed.iter().filter(|v| **v > 0.0).count();
    report.add(
        "scanning/mass_error_signed_median",
        percentile(&mut mass_signed, 0.5),
        "%",
        format!(
            "(m − m_true) / m_true; min {:+.1} %, max {:+.1} %; {heavy} of {n} too heavy",
            percentile(&mut mass_signed, 0.0),
            percentile(&mut mass_signed, 1.0)
        ),
    );
    report.add(
        "scanning/centre_of_mass_error_median",
        percentile(&mut com, 0.5),
        "cm",
        format!(
            "max {:.1} cm; {} of {n} under 2 cm (target < 2 cm)",
            percentile(&mut com, 1.0),
            within(&com, 2.0)
        ),
    );
    report.add("scanning/surface_p95_per_metre_median", percentile(&mut p95, 0.5), "cm", format!("symmetric surface distance, 95th percentile, per metre of stone; max {:.1}; {} of {n} under 3 cm (target < 3 cm for a 1 m stone)", percentile(&mut p95, 1.0), within(&p95, 3.0)));
    report.add(
        "scanning/hausdorff_median",
        percentile(&mut hausdorff, 0.5),
        "cm",
        format!("max {:.1} cm", percentile(&mut hausdorff, 1.0)),
    );
    report.add(
        "scanning/processing_median",
        percentile(&mut processing, 0.5),
        "s",
        format!(
            "returns → closed mesh → model, one core; max {:.2} s (target < 2 s)",
            percentile(&mut processing, 1.0)
        ),
    );
    report.add(
        "scanning/faces",
        faces.iter().sum::<f64>() / n as f64,
        "faces",
        "per model (target 500–2000)",
    );
    report.add(
        "scanning/motion",
        runs.iter().map(|r| r.motion_s).sum::<f64>() / n as f64,
        "s",
        format!("scan motion, machine time; models written to {}", export.display()),
    );
    Ok(())
}
