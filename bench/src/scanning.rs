//! In-gripper scanning on the twin, against the true stones: each of 20 stones is put into the
//! gripper, the planned scan motion runs through the twin's controller, and the model built
//! from the accumulated returns is compared with the stone the twin simulates.

use std::collections::BTreeMap;
use std::time::Instant;

use cairn_fabric::RpcRefusal;
use cairn_geometry::MachineModel;
use cairn_geometry::convert::{isometry_from_pose, pose_from_isometry};
use cairn_protocol::F32x3Blob;
use cairn_protocol::keys::LidarSide;
use cairn_protocol::messages::SimScenario;
use cairn_protocol::messages::{Plane, StoneDetection, StoneModel};
use cairn_scanning::accumulate::to_joint_state;
use cairn_scanning::evaluate::{Accuracy, compare};
use cairn_scanning::motion::to_trajectory;
use cairn_scanning::{HalfSpace, RockDensity, ScanError, ScannedStone, Scanner};
use cairn_sim::scripted::execute_motion;
use cairn_sim::scripted::{execute_trajectory, held_stone};
use cairn_sim::twin::{Command, Twin};
use cairn_site_config::SiteConfig;
use nalgebra::{Point3, Vector3};

use crate::grasp_planner::plan_detection_pick;
use crate::pick_place::{Inventory, inventory, joints_now, map_now, set_aside, world_from_model};
use crate::{Report, percentile};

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
    let (mut scanner, motion_s) = run_scan_motion(site, &mut twin, stone)?;
    Ok(judge(site, &twin, &mut scanner, stone, None, motion_s)?)
}

/// Runs scanning's motion with whatever the gripper holds, feeding the scanner.
fn run_scan_motion(site: &SiteConfig, twin: &mut Twin, stone: &str) -> anyhow::Result<(Scanner, f64)> {
    let mut scanner = Scanner::new(
        MachineModel::new(site.machine.clone()),
        &site.limits.joints,
        &site.scanning,
    );
    let waypoints = scanner.plan(&to_joint_state(&twin.world.joints))?;
    let trajectory = to_trajectory(1, &waypoints);
    execute_trajectory(twin, &trajectory, |_, t, out| {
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
    Ok((scanner, waypoints.last().map(|w| w.0).unwrap_or(0.0)))
}

/// The model from the scan (within the jaws and `bed`), against the stone the twin holds.
fn judge(
    site: &SiteConfig,
    twin: &Twin,
    scanner: &mut Scanner,
    stone: &str,
    bed: Option<HalfSpace>,
    motion_s: f64,
) -> Result<Run, JudgeError> {
    let started = Instant::now();
    let scanned = scanner.finish(&RockDensity::of_inventory(&site.inventory), bed)?;
    let processing_s = started.elapsed().as_secs_f64();
    let (index, gripper_from_stone) =
        held_stone(twin).ok_or_else(|| anyhow::anyhow!("{stone} fell out of the gripper"))?;
    let truth = &twin.world.stones[index].shape;
    let accuracy = compare(&scanned, &truth.mesh, &truth.mass, &gripper_from_stone).map_err(anyhow::Error::from)?;
    Ok(Run {
        accuracy,
        scanned,
        processing_s,
        motion_s,
        returns: scanner.counters().kept,
    })
}

/// Why a scan gave no model: scanning refused it (its code is the figure), or the run broke.
#[derive(Debug, thiserror::Error)]
enum JudgeError {
    #[error(transparent)]
    Refused(#[from] ScanError),
    #[error(transparent)]
    Run(#[from] anyhow::Error),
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

/// A stone scanned after a planned grasp picked it from where it lay, as the inventory does:
/// the model with the ground it lay on as its bed, and without.
pub struct PickedScan {
    pub stone: String,
    /// The stone's longest extent, m.
    pub size: f64,
    /// How the pick went: `held`, or the refusal's or failure's code.
    pub pick: String,
    /// Each model against the truth, or the refusal's code (`scan_not_closed`, ...).
    pub with_bed: Result<Accuracy, String>,
    pub without_bed: Result<Accuracy, String>,
    /// Shares of the directions seen, against a jaw or the bed, and unseen, with the bed.
    pub shares: [f64; 3],
}

/// What mapping would detect of stone `i` as it lies, mapped from where the machine stands:
/// its surface that faces the roof LiDARs (the far side stays unseen, as a survey from one
/// station leaves it) above the band that mapping's ground segmentation takes for ground, and
/// the ground's plane under its centroid.
fn detection_of(site: &SiteConfig, twin: &Twin, i: usize) -> anyhow::Result<StoneDetection> {
    let ground_band = site.mapping.detect.ground.distance_threshold;
    let world = &twin.world;
    let pose = world
        .stone_pose(i)
        .ok_or_else(|| anyhow::anyhow!("stone {i} has no pose"))?;
    let poses = world.model.forward(&world.world_from_chassis, &world.joints);
    let lidars = [poses.world_from_lidar_left, poses.world_from_lidar_right].map(|l| l.translation.vector);
    let faces_a_lidar = |p: &Point3<f64>, n: &Vector3<f64>| lidars.iter().any(|l| n.dot(&(l - p.coords)) > 0.0);
    let points: Vec<[f32; 3]> = world.stones[i]
        .shape
        .mesh
        .sample_surface(0.03)?
        .into_iter()
        .map(|(p, n)| (pose * p, pose.rotation * n))
        .filter(|(p, n)| faces_a_lidar(p, n) && p.z > world.terrain.height_at(p.x, p.y) + ground_band)
        .map(|(p, _)| [p.x as f32, p.y as f32, p.z as f32])
        .collect();
    anyhow::ensure!(!points.is_empty(), "stone {i} shows nothing above the ground");
    let (mut lo, mut hi, mut sum) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3], [0.0; 3]);
    for p in &points {
        for a in 0..3 {
            let v = f64::from(p[a]);
            lo[a] = lo[a].min(v);
            hi[a] = hi[a].max(v);
            sum[a] += v;
        }
    }
    let centroid = sum.map(|v| v / points.len() as f64);
    let ground = world.terrain.tangent_plane(centroid[0], centroid[1]);
    Ok(StoneDetection {
        detection_id: format!("detection-{i}"),
        points: F32x3Blob::from_slice(&points),
        centroid,
        extent: [hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]],
        grasp_hint: None,
        ground: Some(Plane {
            normal: ground.normal.into(),
            offset: ground.offset,
        }),
    })
}

/// Picks stones from the stock one by one, as the inventory does, and judges each model with
/// and without its bed: the nearest stone that a grasp planned on its detection can pick
/// (pre-grasp, grasp and lift run in the twin), then scanning's motion, then the stone is let
/// go and taken off the site (as if laid down in a yard), which frees its neighbours. Until
/// `count` stones were scanned or none left can be picked. The inventory's own entry points
/// (`plan_grasp` on a detection, `plan_motion`, scanning's motion, `Scanner::finish`), in
/// one process.
pub fn scan_picked(site: &SiteConfig, count: usize) -> anyhow::Result<Vec<PickedScan>> {
    let (mut twin, _) = Twin::new(site, 20.0)?;
    let inventory = inventory(&twin, site.inventory.density())?;
    let mut gone: Vec<usize> = Vec::new();
    let mut scans = Vec::new();
    while scans.len() < count {
        let here = twin.world.world_from_chassis.translation.vector;
        let mut order: Vec<(f64, usize)> = (0..inventory.models.len())
            .filter(|i| !gone.contains(i))
            .filter_map(|i| {
                let p = twin.world.stone_pose(i)?.translation.vector;
                Some(((p.x - here.x).hypot(p.y - here.y), i))
            })
            .collect();
        order.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut picked = None;
        let mut refused: Vec<PickedScan> = Vec::new();
        for &(_, i) in &order {
            match pick(site, &mut twin, &inventory, &gone, i)? {
                Ok(done) => {
                    picked = Some((i, done));
                    break;
                }
                Err(code) => refused.push(PickedScan {
                    stone: inventory.models[i].stone_id.clone(),
                    size: size_of(&twin, i),
                    pick: code,
                    with_bed: Err("not picked".into()),
                    without_bed: Err("not picked".into()),
                    shares: [0.0; 3],
                }),
            }
        }
        let Some((i, (bed, held))) = picked else {
            // None left can be picked: those are the campaign's refusals.
            scans.extend(refused);
            break;
        };
        gone.push(i);
        let stone = inventory.models[i].stone_id.clone();
        let mut scan = PickedScan {
            stone: stone.clone(),
            size: size_of(&twin, i),
            pick: held,
            with_bed: Err("not held".into()),
            without_bed: Err("not held".into()),
            shares: [0.0; 3],
        };
        if scan.pick == "held" {
            let (mut scanner, motion_s) = run_scan_motion(site, &mut twin, &stone)?;
            let outcome = |r: Result<Run, JudgeError>| match r {
                Ok(run) => Ok(run),
                Err(JudgeError::Refused(e)) => Err(e.code().as_str().to_string()),
                Err(JudgeError::Run(e)) => Err(e.to_string()),
            };
            let without = outcome(judge(site, &twin, &mut scanner, &stone, None, motion_s));
            let with = outcome(judge(site, &twin, &mut scanner, &stone, Some(bed), motion_s));
            if let Ok(run) = &with {
                let s = &run.scanned.stats;
                scan.shares = [s.seen_fraction, s.jaw_fraction, s.unseen_fraction];
            }
            scan.with_bed = with.map(|r| r.accuracy);
            scan.without_bed = without.map(|r| r.accuracy);
        }
        set_aside(&mut twin, &stone);
        scans.push(scan);
    }
    Ok(scans)
}

fn size_of(twin: &Twin, i: usize) -> f64 {
    let (lo, hi) = twin.world.stones[i].shape.mesh.bounds();
    (hi - lo).max()
}

/// Plans and runs the pick of stone `i` from its detection: `Ok(Ok((bed, outcome)))` once the
/// motion ran (`held`, or the failure's code), `Ok(Err(code))` when no grasp has a motion.
#[allow(clippy::type_complexity)]
fn pick(
    site: &SiteConfig,
    twin: &mut Twin,
    inventory: &Inventory,
    gone: &[usize],
    i: usize,
) -> anyhow::Result<Result<(HalfSpace, String), String>> {
    let detection = detection_of(site, twin, i)?;
    let obstacles: Vec<StoneModel> = (0..inventory.models.len())
        .filter(|&j| j != i && !gone.contains(&j))
        .filter_map(|j| {
            let mut m = inventory.models[j].clone();
            m.world_from_stone = Some(pose_from_isometry(&world_from_model(twin, inventory, j)?));
            Some(m)
        })
        .collect();
    let (here, there) = (twin.world.world_from_chassis.translation.vector, detection.centroid);
    let area = [
        [here.x.min(there[0]) - 7.0, here.x.max(there[0]) + 7.0],
        [here.y.min(there[1]) - 7.0, here.y.max(there[1]) + 7.0],
    ];
    let map = map_now(twin, area)?;
    let (grasp, steps) = match plan_detection_pick(
        site,
        &detection,
        &map,
        &obstacles,
        &[],
        &joints_now(twin),
        pose_from_isometry(&twin.world.world_from_chassis),
    ) {
        Ok(planned) => planned,
        Err(refused) => return Ok(Err(format!("plan_{}_{}", refused.stage, refused.code))),
    };
    let world_from_gripper = isometry_from_pose("grasp", &grasp.pick.world_from_gripper)?;
    // The bed as the inventory sends it: mapping's ground under the detection, in the
    // gripper frame of the planned grasp.
    let ground = twin
        .world
        .terrain
        .tangent_plane(detection.centroid[0], detection.centroid[1]);
    let bed = ground.in_frame(&world_from_gripper.inverse()).flipped();
    let bed = HalfSpace {
        normal: bed.normal,
        offset: bed.offset,
    };
    let outcome = match execute_motion(twin, &steps, |_, _, _| {}) {
        Err(failure) => failure.alert.code,
        Ok(()) if held_stone(twin).map(|h| h.0) == Some(i) => "held".into(),
        Ok(()) => "not_held".into(),
    };
    Ok(Ok((bed, outcome)))
}

/// As many stones as the handover figures, picked from the stock in the order they can be.
pub fn run_picked(site: &SiteConfig, report: &mut Report) -> anyhow::Result<()> {
    let scans = scan_picked(site, STONES)?;
    for picked in &scans {
        let show = |r: &Result<Accuracy, String>| match r {
            Ok(a) => format!(
                "volume {:+.1} %, surface p95 {:.1} cm",
                a.volume_error_signed * 100.0,
                a.surface_p95 * 100.0
            ),
            Err(code) => code.clone(),
        };
        println!(
            "  {}: {:.2} m, {}; with its bed {} (seen {:.0} %, jaw or bed {:.0} %, unseen {:.0} %); without {}",
            picked.stone,
            picked.size,
            picked.pick,
            show(&picked.with_bed),
            // + 0.0: no "-0 %" from a share that rounds to nothing below zero.
            picked.shares[0] * 100.0 + 0.0,
            picked.shares[1] * 100.0 + 0.0,
            picked.shares[2] * 100.0 + 0.0,
            show(&picked.without_bed)
        );
    }
    let held = scans.iter().filter(|p| p.pick == "held").count();
    let mut refusals: BTreeMap<String, usize> = BTreeMap::new();
    for p in scans.iter().filter(|p| p.pick != "held") {
        *refusals.entry(p.pick.clone()).or_default() += 1;
    }
    report.add(
        "scanning_picked/held",
        held as f64,
        "stones",
        format!(
            "scanned of {STONES} sought, each the nearest a grasp planned on its detection could pick from the stock, then taken off the site; not picked: {refusals:?}"
        ),
    );
    for (name, models) in [
        ("with_bed", scans.iter().map(|p| &p.with_bed).collect::<Vec<_>>()),
        ("without_bed", scans.iter().map(|p| &p.without_bed).collect()),
    ] {
        let built: Vec<&Accuracy> = models.iter().filter_map(|m| m.as_ref().ok()).collect();
        report.add(
            format!("scanning_picked/closed_{name}"),
            built.len() as f64,
            "stones",
            format!("of {held} held, a closed model ({name}: the ground the stone lay on as a bound of its underside)"),
        );
        if built.is_empty() {
            continue;
        }
        let mut volume: Vec<f64> = built.iter().map(|a| a.volume_error * 100.0).collect();
        let mut p95: Vec<f64> = built.iter().map(|a| a.surface_p95 * 100.0 / a.size.max(1e-3)).collect();
        report.add(
            format!("scanning_picked/volume_error_median_{name}"),
            percentile(&mut volume, 0.5),
            "%",
            format!(
                "max {:.1} %; {} of {} under 5 % (target < 5 %)",
                percentile(&mut volume, 1.0),
                volume.iter().filter(|v| **v < 5.0).count(),
                built.len()
            ),
        );
        report.add(
            format!("scanning_picked/surface_p95_per_metre_median_{name}"),
            percentile(&mut p95, 0.5),
            "cm",
            format!(
                "max {:.1}; {} of {} under 3 cm (target < 3 cm for a 1 m stone)",
                percentile(&mut p95, 1.0),
                p95.iter().filter(|v| **v < 3.0).count(),
                built.len()
            ),
        );
    }
    Ok(())
}
