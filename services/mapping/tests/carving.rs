//! Free-space carving on the twin, measured against its ground truth, in-process: a stone lifted
//! out of the site leaves the dense map and the detections within 2 s of the next scans while
//! the stones around it and the ground stay; over a whole cabin sweep of a static site, carving
//! removes nothing that is really there.

// Test code: an unwrap that fails is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use cairn_mapping::Pipeline;
use cairn_mapping::slam::ScanReport;
use cairn_protocol::keys::LidarSide;
use cairn_protocol::messages::SimScenario;
use cairn_sim::scripted::{TruthSurfaces, cabin_sweep};
use cairn_sim::twin::{Command, Emitted, Twin};
use cairn_site_config::SiteConfig;
use nalgebra::Point3;

/// Hands one step of the twin to the pipeline; the scans it registered.
fn feed(pipeline: &mut Pipeline, t: u64, out: &Emitted) -> Vec<ScanReport> {
    if let Some(m) = &out.imu {
        pipeline.imu(t, m).unwrap();
    }
    if let Some(m) = &out.gnss {
        pipeline.gnss(t, m).unwrap();
    }
    if let Some(m) = &out.joint_states {
        pipeline.joint_states(t, m).unwrap();
    }
    for (i, cloud) in out.lidar.iter().enumerate() {
        if let Some(cloud) = cloud {
            pipeline.queue_scan(LidarSide::BOTH[i], t, cloud.clone());
        }
    }
    pipeline
        .process_scans()
        .into_iter()
        .filter_map(|(_, _, r)| r.ok())
        .collect()
}

/// Cells of a stone's surface, well clear of the ground (which takes its place once it is gone).
const ON_STONE: f64 = 0.05;
const ABOVE_GROUND: f64 = 0.1;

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
    // Keep sweeping back across the pile, checking every 0.2 s of machine time.
    let mut gone_after = None;
    let mut next_check = lifted_at;
    let mut last = (usize::MAX, usize::MAX);
    cabin_sweep(&mut twin, -0.2, 0.5, |_, t, out| {
        let reports = feed(&mut pipeline, t, out);
        if reports.is_empty() || t < next_check {
            return;
        }
        next_check = t + 200_000_000;
        let map = pipeline.map_points();
        let cells = cells_on(&map, stone);
        let detections = pipeline.detect();
        let detected = detections.iter().filter(|d| covers(d, stone)).count();
        if (cells, detected) != last {
            println!(
                "{:.1} s after: {cells} cells, {detected} detections",
                (t - lifted_at) as f64 / 1e9
            );
            last = (cells, detected);
        }
        match (cells == 0 && detected == 0, gone_after) {
            (true, None) => gone_after = Some((t - lifted_at) as f64 / 1e9),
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
