//! Mapping on the twin: scan-to-map registration speed on one core, and the errors along a
//! full cabin sweep against truth, with the GNSS/IMU prior and without it (LiDAR-only
//! odometry with a constant-velocity guess, for comparison); stone pose refinement.

use std::time::{Duration, Instant};

use cairn_mapping::Pipeline;
use cairn_mapping::refine::{RefineMode, RefineParams, refine_pose};
use cairn_protocol::keys::LidarSide;
use cairn_sim::scripted::{TruthSurfaces, cabin_sweep};
use cairn_sim::twin::Twin;
use cairn_site_config::SiteConfig;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use crate::Report;

struct SweepRun {
    twin: Twin,
    pipeline: Pipeline,
    /// Per registered scan: wall time, returns, |registered − truth| (m), sensor.
    scans: Vec<(Duration, usize, f64, usize)>,
    /// Per sensor: true and estimated path length (m).
    paths: [(f64, f64); 2],
    end_position_error: f64,
    end_heading_error_deg: f64,
}

fn sweep(site: &SiteConfig, use_prior: bool) -> anyhow::Result<SweepRun> {
    let (mut twin, _) = Twin::new(site, 10.0)?;
    twin.world.joints.cabin_yaw = -3.05;
    let mut site = site.clone();
    site.mapping.mapper.use_prior = use_prior;
    let mut pipeline = Pipeline::new(&site);
    let mut scans = Vec::new();
    let mut truth_history = std::collections::VecDeque::new();
    let mut last: [Option<(Isometry3<f64>, Isometry3<f64>)>; 2] = [None, None];
    let mut paths = [(0.0, 0.0); 2];
    cabin_sweep(&mut twin, 3.05, 0.5, |twin, t, out| {
        let _ = out.imu.as_ref().map(|m| pipeline.imu(t, m));
        let _ = out.gnss.as_ref().map(|m| pipeline.gnss(t, m));
        let _ = out.joint_states.as_ref().map(|m| pipeline.joint_states(t, m));
        for (i, cloud) in out.lidar.iter().enumerate() {
            if let Some(cloud) = cloud {
                pipeline.queue_scan(LidarSide::BOTH[i], t, cloud.clone());
            }
        }
        let w = &twin.world;
        let poses = w.model.forward(&w.world_from_chassis, &w.joints);
        truth_history.push_back((t, [poses.world_from_lidar_left, poses.world_from_lidar_right]));
        if truth_history.len() > 100 {
            truth_history.pop_front();
        }
        let started = Instant::now();
        let done = pipeline.process_scans();
        let each = started.elapsed() / done.len().max(1) as u32;
        for (side, stamp, result) in done {
            let (Ok(report), Some((_, truth))) = (result, truth_history.iter().find(|(at, _)| *at == stamp)) else {
                continue;
            };
            let sensor = if side == LidarSide::Left { 0 } else { 1 };
            let truth = truth[sensor];
            let error = (report.world_from_sensor.translation.vector - truth.translation.vector).norm();
            scans.push((each, report.input_points - report.dropped_invalid, error, sensor));
            // Paths over the first 2 s of each sensor, before a lost odometry drifts away.
            if let Some((prev_truth, prev_estimate)) =
                last[sensor].filter(|_| scans.iter().filter(|s| s.3 == sensor).count() <= 20)
            {
                paths[sensor].0 += (truth.translation.vector - prev_truth.translation.vector).norm();
                paths[sensor].1 +=
                    (report.world_from_sensor.translation.vector - prev_estimate.translation.vector).norm();
            }
            last[sensor] = Some((truth, report.world_from_sensor));
        }
    })
    .map_err(|a| anyhow::anyhow!("the twin refused the sweep: {}", a.message))?;
    let w = &twin.world;
    let truth = w.model.forward(&w.world_from_chassis, &w.joints);
    let state = pipeline
        .estimator
        .latest()
        .ok_or_else(|| anyhow::anyhow!("no state estimate after the sweep"))?;
    let chassis = pipeline.estimator.world_from_chassis(&state);
    let yaw = |r: &UnitQuaternion<f64>| {
        let x = r * Vector3::x();
        x.y.atan2(x.x).to_degrees()
    };
    let heading = (yaw(&state.world_from_cabin.rotation) - yaw(&truth.world_from_cabin.rotation) + 180.0)
        .rem_euclid(360.0)
        - 180.0;
    Ok(SweepRun {
        end_position_error: (chassis.translation.vector - truth.world_from_chassis.translation.vector).norm(),
        end_heading_error_deg: heading.abs(),
        twin,
        pipeline,
        scans,
        paths,
    })
}

fn percentile(mut v: Vec<f64>, p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(((v.len() as f64 - 1.0) * p).round() as usize)
        .copied()
        .unwrap_or(f64::NAN)
}

pub fn run(report: &mut Report) -> anyhow::Result<()> {
    let site = SiteConfig::embedded_default()?;
    let fused = sweep(&site, true)?;
    let ms: Vec<f64> = fused.scans.iter().map(|s| s.0.as_secs_f64() * 1e3).collect();
    let returns: usize = fused.scans.iter().map(|s| s.1).sum();
    let seconds: f64 = fused.scans.iter().map(|s| s.0.as_secs_f64()).sum();
    let n = fused.scans.len();
    report.add("mapping/registration/per_scan_median", percentile(ms.clone(), 0.5), "ms", format!("{n} scans of 28.8k rays ({} returns on average), filter + downsample + ICP + insert, one core; target ≤ 5 ms", returns / n.max(1)));
    report.add("mapping/registration/per_scan_p95", percentile(ms, 0.95), "ms", "");
    report.add(
        "mapping/registration/returns_per_second",
        returns as f64 / seconds,
        "points/s",
        "LiDAR returns registered per second of one core",
    );
    report.add(
        "mapping/registration/rays_per_second",
        n as f64 * 28_800.0 / seconds,
        "rays/s",
        "full scans (28.8k rays each) per second × 28.8k; real time needs 2 × 10 × 28.8k = 576k",
    );
    report.add(
        "mapping/sweep/end_position_error",
        fused.end_position_error,
        "m",
        "chassis, after a 350° cabin sweep; target < 0.05",
    );
    report.add(
        "mapping/sweep/end_heading_error",
        fused.end_heading_error_deg,
        "deg",
        "cabin; target < 0.5",
    );
    let rms =
        |v: &[(Duration, usize, f64, usize)]| (v.iter().map(|s| s.2 * s.2).sum::<f64>() / v.len().max(1) as f64).sqrt();
    report.add(
        "mapping/sweep/sensor_position_rms",
        rms(&fused.scans),
        "m",
        "registered LiDAR poses against truth, GNSS/IMU prior",
    );
    for (i, (truth, estimate)) in fused.paths.iter().enumerate() {
        report.add(
            format!("mapping/sweep/path_kept/{}", LidarSide::BOTH[i].as_str()),
            estimate / truth.max(1e-9),
            "ratio",
            format!("estimated over true sensor path ({truth:.1} m), GNSS/IMU prior"),
        );
    }
    let lidar_only = sweep(&site, false)?;
    for (i, (truth, estimate)) in lidar_only.paths.iter().enumerate() {
        report.add(
            format!("mapping/lidar_only/path_kept_2s/{}", LidarSide::BOTH[i].as_str()),
            estimate / truth.max(1e-9),
            "ratio",
            format!(
                "estimated over true path ({truth:.2} m) in the first 2 s; constant-velocity guess, no GNSS/IMU prior"
            ),
        );
    }
    let after = |scans: &[(Duration, usize, f64, usize)], k: usize| {
        scans
            .iter()
            .filter(|s| s.3 == 0)
            .nth(k)
            .map(|s| s.2)
            .unwrap_or(f64::NAN)
    };
    report.add(
        "mapping/lidar_only/sensor_error_2s",
        after(&lidar_only.scans, 20),
        "m",
        "left sensor, LiDAR only, 2 s into the sweep",
    );
    report.add(
        "mapping/sweep/sensor_error_2s",
        after(&fused.scans, 20),
        "m",
        "left sensor, GNSS/IMU prior, 2 s into the sweep",
    );
    let lost = lidar_only
        .scans
        .iter()
        .filter(|s| s.3 == 0)
        .position(|s| s.2.is_nan() || s.2 >= 1.0)
        .map(|k| k as f64 / 10.0)
        .unwrap_or(f64::INFINITY);
    report.add(
        "mapping/lidar_only/lost_after",
        lost,
        "s",
        "until the left sensor is 1 m off, LiDAR only (inf: never)",
    );

    // Map accuracy and stone poses, on the fused run.
    let truth = TruthSurfaces::new(&fused.twin, 0.01);
    let map = fused.pipeline.map_points();
    let near: Vec<_> = map.iter().filter(|p| p.coords.xy().norm() < 18.0).collect();
    let map_rmse = (near.iter().map(|p| truth.distance(p, 1.0).powi(2)).sum::<f64>() / near.len().max(1) as f64).sqrt();
    report.add(
        "mapping/map/rmse_to_truth",
        map_rmse,
        "m",
        format!("{} dense-map cells within 18 m; target < 0.05", near.len()),
    );
    let started = Instant::now();
    let detections = fused.pipeline.mapper.dense().len();
    let mut pipeline = fused.pipeline;
    let found = pipeline.detect();
    report.add(
        "mapping/detection/time",
        started.elapsed().as_secs_f64() * 1e3,
        "ms",
        format!(
            "ground + clustering of {detections} cells: {} detections for {} stones",
            found.len(),
            truth.stones.len()
        ),
    );
    let mut position = Vec::new();
    let mut rotation = Vec::new();
    let mut times = Vec::new();
    let mut poorly_seen = Vec::new();
    for (k, (_, world_from_stone, _)) in truth.stones.iter().enumerate().take(12) {
        let a = k as f64 * 2.4;
        let offset = Vector3::new(a.cos(), a.sin(), 0.5).normalize() * 0.2;
        let axis = nalgebra::Unit::new_normalize(Vector3::new((a * 1.7).sin(), (a * 0.9).cos(), 0.6));
        let initial = Isometry3::from_parts(
            Translation3::from(world_from_stone.translation.vector + offset),
            UnitQuaternion::from_axis_angle(&axis, 15f64.to_radians()) * world_from_stone.rotation,
        );
        let started = Instant::now();
        let Ok(r) = refine_pose(
            &fused.twin.world.stones[k].shape.mesh,
            &initial,
            &map,
            RefineMode::Local,
            &RefineParams::default(),
        ) else {
            continue;
        };
        times.push(started.elapsed().as_secs_f64() * 1e3);
        // Stones the map barely saw (behind others) are counted apart.
        if r.scene_points < 150 {
            poorly_seen.push(format!(
                "{:.1} cm/{:.1}° over {} cells",
                (r.world_from_stone.translation.vector - world_from_stone.translation.vector).norm() * 100.0,
                r.world_from_stone
                    .rotation
                    .angle_to(&world_from_stone.rotation)
                    .to_degrees(),
                r.scene_points
            ));
            continue;
        }
        position.push((r.world_from_stone.translation.vector - world_from_stone.translation.vector).norm());
        rotation.push(
            r.world_from_stone
                .rotation
                .angle_to(&world_from_stone.rotation)
                .to_degrees(),
        );
    }
    let note = format!(
        "{} stones seen by ≥ 150 map cells, from 20 cm / 15° off; target 0.02 m / 2°; poorly seen: [{}]",
        position.len(),
        poorly_seen.join(", ")
    );
    report.add(
        "mapping/refine/position_error_median",
        percentile(position.clone(), 0.5),
        "m",
        note.clone(),
    );
    report.add("mapping/refine/position_error_max", percentile(position, 1.0), "m", "");
    report.add(
        "mapping/refine/rotation_error_median",
        percentile(rotation.clone(), 0.5),
        "deg",
        "",
    );
    report.add(
        "mapping/refine/rotation_error_max",
        percentile(rotation, 1.0),
        "deg",
        "",
    );
    report.add(
        "mapping/refine/time_median",
        percentile(times, 0.5),
        "ms",
        "local mode, one stone",
    );
    Ok(())
}
