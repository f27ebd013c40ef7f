//! Mapping on the twin, measured against its ground truth: a full cabin sweep of the default
//! site through the whole pipeline, in-process (the wire is covered by the node's tests).

// Test code: an unwrap that fails is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use cairn_mapping::Pipeline;
use cairn_protocol::keys::LidarSide;
use cairn_sim::scripted::{TruthSurfaces, cabin_sweep};
use cairn_sim::twin::Twin;
use cairn_site_config::SiteConfig;
use nalgebra::Point3;

struct Swept {
    twin: Twin,
    pipeline: Pipeline,
    /// Per scan: sensor, |prior − truth| and |registered − truth| translation (m).
    scans: Vec<(usize, f64, f64)>,
    position_errors: Vec<f64>,
    heading_errors_deg: Vec<f64>,
}

fn wrap_deg(a: f64) -> f64 {
    (a + 180.0).rem_euclid(360.0) - 180.0
}

/// Sweeps the cabin through 350° with the pipeline listening, comparing against truth as it
/// goes.
fn sweep(site: &SiteConfig) -> Swept {
    let (mut twin, _) = Twin::new(site, 10.0).unwrap();
    twin.world.joints.cabin_yaw = -3.05;
    let mut pipeline = Pipeline::new(site);
    let mut scans = Vec::new();
    let mut position_errors = Vec::new();
    let mut heading_errors_deg = Vec::new();
    let mut failures = Vec::new();
    let mut truth_history = std::collections::VecDeque::new();
    cabin_sweep(&mut twin, 3.05, 0.5, |twin, t, out| {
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
        let w = &twin.world;
        let truth = w.model.forward(&w.world_from_chassis, &w.joints);
        truth_history.push_back((t, [truth.world_from_lidar_left, truth.world_from_lidar_right]));
        if truth_history.len() > 100 {
            truth_history.pop_front();
        }
        for (side, stamp, result) in pipeline.process_scans() {
            match result {
                Ok(report) => {
                    let sensor = if side == LidarSide::Left { 0 } else { 1 };
                    let Some((_, sensors)) = truth_history.iter().find(|(at, _)| *at == stamp) else {
                        continue;
                    };
                    let true_sensor = sensors[sensor];
                    let prior = pipeline
                        .scan_context(side, stamp)
                        .map(|(c, _)| c.world_from_sensor)
                        .unwrap();
                    scans.push((
                        sensor,
                        (prior.translation.vector - true_sensor.translation.vector).norm(),
                        (report.world_from_sensor.translation.vector - true_sensor.translation.vector).norm(),
                    ));
                }
                Err(e) => failures.push(e.to_string()),
            }
        }
        if let (true, Some(chassis), Some(state)) = (
            out.machine_truth.is_some(),
            pipeline.world_from_chassis(),
            pipeline.estimator.latest(),
        ) {
            position_errors.push((chassis.translation.vector - truth.world_from_chassis.translation.vector).norm());
            let yaw = |r: &nalgebra::UnitQuaternion<f64>| {
                let x = r * nalgebra::Vector3::x();
                x.y.atan2(x.x).to_degrees()
            };
            heading_errors_deg
                .push(wrap_deg(yaw(&state.world_from_cabin.rotation) - yaw(&truth.world_from_cabin.rotation)).abs());
        }
    })
    .unwrap();
    // Only the first scans, before the estimate exists, may be refused.
    assert!(failures.len() <= 4, "{failures:?}");
    Swept {
        twin,
        pipeline,
        scans,
        position_errors,
        heading_errors_deg,
    }
}

fn rms(v: impl Iterator<Item = f64>) -> f64 {
    let (sum, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x * x, n + 1));
    (sum / n.max(1) as f64).sqrt()
}

#[test]
fn a_cabin_sweep_localises_the_machine_maps_the_site_and_finds_every_stone() {
    let site = SiteConfig::embedded_default().unwrap();
    let swept = sweep(&site);
    let Swept {
        twin,
        mut pipeline,
        scans,
        position_errors,
        heading_errors_deg,
    } = swept;

    // 1. The state estimate, after the sweep (the first second is the filter starting).
    let settled = position_errors.len() / 10;
    let worst_position = position_errors[settled..].iter().copied().fold(0.0, f64::max);
    let worst_heading = heading_errors_deg[settled..].iter().copied().fold(0.0, f64::max);
    let (end_position, end_heading) = (*position_errors.last().unwrap(), *heading_errors_deg.last().unwrap());
    println!(
        "state: end position error {end_position:.4} m, heading {end_heading:.3}°; worst after start {worst_position:.4} m, {worst_heading:.3}°"
    );
    assert!(
        end_position < 0.05 && worst_position < 0.05,
        "position error {end_position} (worst {worst_position}) m"
    );
    assert!(
        end_heading < 0.5 && worst_heading < 0.5,
        "heading error {end_heading}° (worst {worst_heading}°)"
    );

    // 2. Registration keeps the sensors where they are.
    assert!(scans.len() > 150, "{} scans", scans.len());
    let registered = rms(scans.iter().map(|s| s.2));
    println!(
        "scans: {}, sensor position rms prior {:.4} m, registered {registered:.4} m",
        scans.len(),
        rms(scans.iter().map(|s| s.1))
    );
    assert!(registered < 0.05, "registered sensor position rms {registered}");

    // 3. The map lies on the true surfaces.
    let truth = TruthSurfaces::new(&twin, 0.01);
    let map = pipeline.map_points();
    let near: Vec<&Point3<f64>> = map.iter().filter(|p| p.coords.xy().norm() < 18.0).collect();
    let map_rmse = rms(near.iter().map(|p| truth.distance(p, 1.0)));
    let far_off = near.iter().filter(|p| truth.distance(p, 1.0) > 0.2).count();
    println!(
        "map: {} points within 18 m, rmse {map_rmse:.4} m, {far_off} more than 20 cm off",
        near.len()
    );
    assert!(near.len() > 20_000);
    assert!(map_rmse < 0.05, "map rmse {map_rmse}");
    assert!(pipeline.counters.points_self > 0, "the arm was never filtered out");

    // 4. Every stone 30 cm clear of the others is one detection; no detection is two stones.
    let detections = pipeline.detect();
    let owner = |p: &Point3<f64>| (0..truth.stones.len()).find(|&i| truth.stone_distance(i, p, 0.1).is_some());
    let mut covering = vec![Vec::new(); truth.stones.len()];
    let mut phantom = 0;
    for (d, detection) in detections.iter().enumerate() {
        let mut votes = vec![0usize; truth.stones.len()];
        for p in &detection.points {
            if let Some(i) = owner(p) {
                votes[i] += 1;
            }
        }
        let total: usize = votes.iter().sum();
        match votes.iter().enumerate().max_by_key(|(_, v)| **v) {
            Some((i, &v)) if v * 2 > detection.points.len() => {
                covering[i].push(d);
                assert!(v * 10 >= total * 9, "detection {d} merges stones: {votes:?}");
            }
            _ => phantom += 1,
        }
    }
    let mut isolated = 0;
    for (i, (id, _, grid)) in truth.stones.iter().enumerate() {
        let clearance = truth
            .stones
            .iter()
            .enumerate()
            .filter(|(j, _)| *j != i)
            .map(|(_, (_, _, other))| {
                grid.points()
                    .iter()
                    .step_by(10)
                    .filter_map(|p| other.nearest(p, 0.3))
                    .count()
            })
            .sum::<usize>();
        let seen = map
            .iter()
            .filter(|p| truth.stone_distance(i, p, 0.05).is_some())
            .count();
        if clearance > 0 || seen < 20 {
            continue;
        }
        isolated += 1;
        assert_eq!(
            covering[i].len(),
            1,
            "stone {id} ({seen} map points) is covered by {} detections",
            covering[i].len()
        );
    }
    println!(
        "detections: {} for {} stones ({isolated} isolated and seen), {phantom} not on a stone",
        detections.len(),
        truth.stones.len()
    );
    assert!(
        isolated >= truth.stones.len() / 2,
        "only {isolated} stones were isolated and seen"
    );
    assert!(phantom <= 1, "{phantom} detections are not on a stone");
}

#[test]
fn stone_poses_refine_to_truth_from_20_cm_and_15_degrees_off_and_from_no_orientation() {
    use cairn_mapping::refine::{RefineMode, RefineParams, refine_pose};
    use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
    let mut site = SiteConfig::embedded_default().unwrap();
    if let cairn_site_config::InventoryConfig::Simulated { count, .. } = &mut site.inventory {
        *count = 8;
    }
    let Swept { twin, pipeline, .. } = sweep(&site);
    let map = pipeline.map_points();
    let truth = TruthSurfaces::new(&twin, 0.01);
    let mut worst_position: f64 = 0.0;
    let mut multi_ok = 0;
    let mut tried = 0;
    let mut global_ok = 0;
    let mut rotations = Vec::new();
    for (k, (id, world_from_stone, _)) in truth.stones.iter().enumerate() {
        let mesh = &twin.world.stones[k].shape.mesh;
        // 20 cm and 15° off, in a different direction for each stone.
        let a = k as f64 * 2.4;
        let offset = Vector3::new(a.cos(), a.sin(), 0.5).normalize() * 0.2;
        let axis = nalgebra::Unit::new_normalize(Vector3::new((a * 1.7).sin(), (a * 0.9).cos(), 0.6));
        let initial = Isometry3::from_parts(
            Translation3::from(world_from_stone.translation.vector + offset),
            UnitQuaternion::from_axis_angle(&axis, 15f64.to_radians()) * world_from_stone.rotation,
        );
        let error = |p: &Isometry3<f64>| {
            (
                (p.translation.vector - world_from_stone.translation.vector).norm(),
                p.rotation.angle_to(&world_from_stone.rotation).to_degrees(),
            )
        };
        let refined = refine_pose(mesh, &initial, &map, RefineMode::Local, &RefineParams::default())
            .unwrap_or_else(|e| panic!("{id}: {e}"));
        let (dt, dr) = error(&refined.world_from_stone);
        println!(
            "{id}: local from 20 cm/15° → {:.1} cm, {dr:.2}°, fitness {:.2}, rmse {:.3} m over {} points",
            dt * 100.0,
            refined.fitness,
            refined.rmse,
            refined.scene_points
        );
        if refined.scene_points >= 150 {
            worst_position = worst_position.max(dt);
            rotations.push(dr);
        }
        if k % 2 == 1 {
            continue;
        }
        tried += 1;
        // Unknown orientation: only the position guess.
        let blind = Isometry3::from_parts(initial.translation, UnitQuaternion::identity());
        if let Ok(r) = refine_pose(mesh, &blind, &map, RefineMode::MultiStart, &RefineParams::default()) {
            let (dt, dr) = error(&r.world_from_stone);
            println!(
                "{id}: multi-start ({} starts) → {:.1} cm, {dr:.2}°, fitness {:.2}",
                r.starts_tried,
                dt * 100.0,
                r.fitness
            );
            if dt < 0.02 && dr < 2.0 {
                multi_ok += 1;
            }
        }
        match refine_pose(mesh, &blind, &map, RefineMode::Global, &RefineParams::default()) {
            Ok(r) => {
                let (dt, dr) = error(&r.world_from_stone);
                println!(
                    "{id}: global → {:.1} cm, {dr:.2}°, fitness {:.2}",
                    dt * 100.0,
                    r.fitness
                );
                if dt < 0.02 && dr < 2.0 {
                    global_ok += 1;
                }
                // It may refuse; it must not be confidently wrong.
                assert!(
                    dt < 0.05 && dr < 10.0,
                    "{id}: global registration accepted a wrong pose ({dt} m, {dr}°)"
                );
            }
            Err(e) => println!("{id}: global refused: {e}"),
        }
    }
    rotations.sort_by(f64::total_cmp);
    let median = rotations[rotations.len() / 2];
    println!(
        "local refinement, stones seen by ≥150 map cells: worst {:.1} cm, rotation errors {rotations:.2?}°; multi-start within 2 cm/2°: {multi_ok} of {tried}, global: {global_ok} of {tried}",
        worst_position * 100.0
    );
    // The position meets 2 cm on every stone seen well; the rotation of a rounded stone seen
    // from one side is weakly observable (its cost is flat to within the map's noise), so only
    // the typical rotation is held to 2° here. The benchmark reports each.
    assert!(
        rotations.len() >= truth.stones.len() / 2,
        "only {} stones seen well",
        rotations.len()
    );
    assert!(worst_position < 0.02, "worst refined position error {worst_position} m");
    assert!(
        median < 2.0 && rotations.iter().all(|r| *r < 6.0),
        "rotation errors {rotations:?}°"
    );
    assert!(multi_ok * 2 >= tried, "multi-start found only {multi_ok} of {tried}");
    assert!(global_ok >= 1, "global registration found none of {tried}");
}
