//! Free-space carving on the twin, measured against its ground truth, in-process: a stone lifted
//! out of the site leaves the dense map and the detections within 2 s of the next scans while
//! the stones around it and the ground stay; over a whole cabin sweep of a static site, carving
//! removes nothing that is really there.

// Test code: an unwrap that fails is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use cairn_mapping::slam::ScanReport;
use cairn_mapping::{MachineStep, Pipeline};
use cairn_protocol::messages::SimScenario;
use cairn_sim::scripted::{TruthSurfaces, cabin_sweep};
use cairn_sim::twin::{Command, Emitted, Twin};
use cairn_site_config::SiteConfig;
use nalgebra::Point3;

/// Hands one step of the twin to the pipeline; the scans it registered.
fn feed(pipeline: &mut Pipeline, t: u64, out: &Emitted) -> Vec<ScanReport> {
    let [left, right] = &out.lidar;
    let step = MachineStep {
        imu: out.imu.as_ref(),
        gnss: out.gnss.as_ref(),
        joints: out.joint_states.as_ref(),
        lidar: [left.as_ref(), right.as_ref()],
    };
    step.inputs(t)
        .into_iter()
        .flat_map(|input| pipeline.feed(input).scans)
        .filter_map(|s| s.result.ok())
        .collect()
}

/// Cells of a stone's surface, well clear of the ground (which takes its place once it is gone).
const ON_STONE: f64 = 0.05;
const ABOVE_GROUND: f64 = 0.15;
/// Below this over the ground a 16-beam LiDAR's rings are too far apart to tell a cell from
/// the ground seen at a grazing angle, so carving there keeps a cell until enough scans agree:
/// a lifted stone may leave its lowest cells a while longer (at most 1 % of them).
const NEAR_GROUND: f64 = 0.25;

fn on_stone(truth: &TruthSurfaces, stone: usize, p: &Point3<f64>) -> bool {
    truth.stone_distance(stone, p, ON_STONE).is_some() && truth.above_terrain(p) > ABOVE_GROUND
}

#[test]
fn a_stone_lifted_away_leaves_the_map_and_the_detections_and_its_neighbours_stay() {
    let site = SiteConfig::embedded_default().unwrap();
    let (mut twin, _) = Twin::new(&site, 10.0).unwrap();
    let mut pipeline = Pipeline::new(&site);
    // Map the stock pile (ahead of the machine) from a sweep across it.
    twin.world.joints.cabin_yaw = -1.0;
    let mut removed = Vec::new();
    cabin_sweep(&mut twin, 1.0, 0.5, |_, t, out| {
        for report in feed(&mut pipeline, t, out) {
            removed.extend(report.carve.removed);
        }
    })
    .unwrap();
    let truth = TruthSurfaces::new(&twin, 0.01);
    let map = pipeline.map_points();
    let detections = pipeline.detect();
    let cells_on = |map: &[Point3<f64>], stone: usize| map.iter().filter(|p| on_stone(&truth, stone, p)).count();
    let centre = |i: usize| truth.stones[i].1.translation.vector;
    let covers = |d: &cairn_mapping::detect::Detection, stone: usize| {
        let on = d
            .points
            .iter()
            .filter(|p| truth.stone_distance(stone, p, 0.1).is_some())
            .count();
        on * 2 > d.points.len()
    };
    // The stone to lift: the best seen of those that are one detection and have a neighbour
    // within 2.5 m that is one too.
    let detected = |stone: usize| detections.iter().filter(|d| covers(d, stone)).count() == 1;
    let n = truth.stones.len();
    let neighbours = |i: usize| -> Vec<usize> {
        (0..n)
            .filter(|&j| j != i && (centre(j) - centre(i)).xy().norm() < 2.5 && cells_on(&map, j) >= 30)
            .collect()
    };
    let stone = (0..n)
        .filter(|&i| detected(i) && neighbours(i).iter().any(|&j| detected(j)))
        .max_by_key(|&i| cells_on(&map, i))
        .expect("no stone well seen with a neighbour");
    let around = neighbours(stone);
    let seen_before: Vec<usize> = around.iter().map(|&j| cells_on(&map, j)).collect();
    let (id, _, _) = &truth.stones[stone];
    println!(
        "lifting {id}: {} cells; neighbours {:?} with {seen_before:?} cells; {} cells removed while mapping",
        cells_on(&map, stone),
        around.iter().map(|&j| &truth.stones[j].0).collect::<Vec<_>>(),
        removed.len()
    );

    let alert = twin
        .command(Command::Scenario(SimScenario::LiftStoneAway { stone_id: id.clone() }))
        .unwrap();
    assert_eq!(alert.code, "scenario", "{}", alert.message);
    let lifted_at = twin.elapsed_ns();
    let lifted_cells = cells_on(&map, stone);
    // Sweep back across the pile, checking every 0.2 s of machine time from the first scan
    // whose field of view holds where the stone lay.
    let lay_at = Point3::from(centre(stone));
    let mut seen_at = None;
    let mut gone_after = None;
    let mut next_check = lifted_at;
    let mut last = (usize::MAX, usize::MAX);
    cabin_sweep(&mut twin, -1.0, 0.5, |twin, t, out| {
        let w = &twin.world;
        let poses = w.model.forward(&w.world_from_chassis, &w.joints);
        for (sensor, cloud) in [poses.world_from_lidar_left, poses.world_from_lidar_right]
            .iter()
            .zip(&out.lidar)
        {
            let local = sensor.inverse_transform_point(&lay_at);
            let elevation = (local.z / local.coords.norm()).asin().to_degrees();
            if cloud.is_some() && seen_at.is_none() && elevation.abs() < 15.0 {
                seen_at = Some(t);
            }
        }
        let reports = feed(&mut pipeline, t, out);
        let Some(seen_at) = seen_at else { return };
        if reports.is_empty() || t < next_check || gone_after.is_some_and(|_| t < next_check + 1_000_000_000) {
            return;
        }
        next_check = t + 200_000_000;
        let map = pipeline.map_points();
        let cells = cells_on(&map, stone);
        let high = map
            .iter()
            .filter(|p| on_stone(&truth, stone, p) && truth.above_terrain(p) > NEAR_GROUND)
            .count();
        let detections = pipeline.detect();
        let detected = detections.iter().filter(|d| covers(d, stone)).count();
        if (cells, detected) != last {
            println!(
                "{:.1} s after the lift, {:.1} s after its place came into view: {cells} cells ({high} above {NEAR_GROUND} m), {detected} detections",
                (t - lifted_at) as f64 / 1e9,
                (t - seen_at) as f64 / 1e9
            );
            last = (cells, detected);
        }
        let gone = high == 0 && cells * 100 <= lifted_cells && detected == 0;
        match (gone, gone_after) {
            (true, None) => gone_after = Some((t - seen_at) as f64 / 1e9),
            (false, Some(after)) => panic!("{id} came back after it had gone at {after:.1} s"),
            _ => {}
        }
    })
    .unwrap();
    let after = gone_after.unwrap_or_else(|| panic!("{id} is still in the map: {last:?} (cells, detections)"));
    assert!(after <= 2.0, "{id} took {after:.1} s to leave the map");

    // The neighbours stay, each one detection still; the ground where the stone lay shows.
    let map = pipeline.map_points();
    let detections = pipeline.detect();
    for (&j, &before) in around.iter().zip(&seen_before) {
        let now = cells_on(&map, j);
        println!("{}: {before} → {now} cells", truth.stones[j].0);
        assert!(
            now * 10 >= before * 9,
            "{} lost cells: {before} → {now}",
            truth.stones[j].0
        );
        if detected(j) {
            assert_eq!(
                detections.iter().filter(|d| covers(d, j)).count(),
                1,
                "{} is no longer one detection",
                truth.stones[j].0
            );
        }
    }
    let radius = twin.world.stones[stone].shape.mesh.radius();
    let ground_under = map
        .iter()
        .filter(|p| (p.coords - centre(stone)).xy().norm() < 0.5 * radius && truth.above_terrain(p).abs() < 0.05)
        .count();
    println!("ground where it lay: {ground_under} cells");
    assert!(ground_under > 0, "the ground under {id} never showed");
}

#[test]
fn over_a_whole_cabin_sweep_of_a_static_site_carving_removes_nothing_that_is_there() {
    let site = SiteConfig::embedded_default().unwrap();
    let (mut twin, _) = Twin::new(&site, 10.0).unwrap();
    let mut pipeline = Pipeline::new(&site);
    twin.world.joints.cabin_yaw = -3.05;
    let mut removed = Vec::new();
    let mut missed = 0;
    cabin_sweep(&mut twin, 3.05, 0.5, |_, t, out| {
        for report in feed(&mut pipeline, t, out) {
            missed += report.carve.missed;
            removed.extend(report.carve.removed);
        }
    })
    .unwrap();
    let truth = TruthSurfaces::new(&twin, 0.01);
    let map = pipeline.map_points();
    // What was removed and what is left, on each true surface: published cells (two returns or
    // more) within 5 cm of it.
    let on_ground = |p: &Point3<f64>| truth.above_terrain(p).abs() < ON_STONE;
    let published: Vec<&Point3<f64>> = removed.iter().filter(|(_, hits)| *hits >= 2).map(|(p, _)| p).collect();
    let ground = (
        published.iter().filter(|p| on_ground(p)).count(),
        map.iter().filter(|p| on_ground(p)).count(),
    );
    println!(
        "{} cells removed ({} published) after {missed} misses; ground: {} of {} removed",
        removed.len(),
        published.len(),
        ground.0,
        ground.0 + ground.1
    );
    assert!(ground.1 > 20_000, "only {} ground cells", ground.1);
    assert!(ground.0 * 1000 <= ground.0 + ground.1, "ground carved: {ground:?}");
    let mut worst: (f64, &str, usize, usize) = (0.0, "", 0, 0);
    for (i, (id, _, _)) in truth.stones.iter().enumerate() {
        let near = |p: &&Point3<f64>| truth.stone_distance(i, p, ON_STONE).is_some();
        let (lost, kept) = (
            published.iter().filter(|p| near(p)).count(),
            map.iter().filter(|p| near(p)).count(),
        );
        if kept + lost == 0 {
            continue;
        }
        let share = lost as f64 / (kept + lost) as f64;
        if share > worst.0 {
            worst = (share, id, lost, kept + lost);
        }
        assert!(share <= 0.02, "{id} carved: {lost} of {} cells", kept + lost);
    }
    println!(
        "the stone that lost most, {}, lost {} of {} cells",
        worst.1, worst.2, worst.3
    );
    // What carving removes is mostly single returns (range noise); of the published cells it
    // takes next to nothing.
    assert!(
        published.len() * 1000 <= map.len(),
        "{} published cells removed of {}",
        published.len(),
        map.len()
    );
}
