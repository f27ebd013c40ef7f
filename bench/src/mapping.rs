//! Mapping on the twin: scan-to-map registration speed on one core, and the errors along a
//! full cabin sweep against truth, with the GNSS/IMU prior and without it (LiDAR-only
//! odometry with a constant-velocity guess, for comparison); stone pose refinement.

use std::time::Duration;

use cairn_mapping::evaluate::{TrueStone, perturbed_start, pose_error, score_detections};
use cairn_mapping::refine::{RefineMode, refine_pose};
use cairn_mapping::{Input, MachineStep, Pipeline};
use cairn_protocol::keys::LidarSide;
use cairn_sim::scripted::{TruthSurfaces, cabin_sweep};
use cairn_sim::twin::{Emitted, Twin};
use cairn_site_config::SiteConfig;
use nalgebra::{Isometry3, UnitQuaternion, Vector3};

use crate::Report;

/// One registered scan of the sweep.
struct ScanRun {
    /// Wall time of its registration (filter, ICP, insertion), without carving.
    registration: Duration,
    /// Wall time of its carving pass.
    carve: Duration,
    returns: usize,
    /// |registered − true| sensor position, m.
    error: f64,
    /// 0 left, 1 right.
    sensor: usize,
}

pub(crate) struct SweepRun {
    pub(crate) twin: Twin,
    pub(crate) pipeline: Pipeline,
    /// Per registered scan: wall time of its registration, returns, |registered − truth| (m),
    /// sensor.
    scans: Vec<ScanRun>,
    /// Per sensor: true and estimated path length (m).
    paths: [(f64, f64); 2],
    end_position_error: f64,
    end_heading_error_deg: f64,
}

/// The twin's output of one step as the pipeline's inputs, in the order the node gets them.
fn inputs(stamp_ns: u64, out: &Emitted) -> Vec<Input> {
    let [left, right] = &out.lidar;
    MachineStep {
        imu: out.imu.as_ref(),
        gnss: out.gnss.as_ref(),
        joints: out.joint_states.as_ref(),
        lidar: [left.as_ref(), right.as_ref()],
    }
    .inputs(stamp_ns)
}

pub(crate) fn sweep(site: &SiteConfig, use_prior: bool) -> anyhow::Result<SweepRun> {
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
        let w = &twin.world;
        let poses = w.model.forward(&w.world_from_chassis, &w.joints);
        truth_history.push_back((t, [poses.world_from_lidar_left, poses.world_from_lidar_right]));
        if truth_history.len() > 100 {
            truth_history.pop_front();
        }
        for input in inputs(t, out) {
            for scan in pipeline.feed(input).scans {
                let (Ok(report), Some((_, truth))) =
                    (scan.result, truth_history.iter().find(|(at, _)| *at == scan.stamp_ns))
                else {
                    continue;
                };
                let sensor = if scan.side == LidarSide::Left { 0 } else { 1 };
                let truth = truth[sensor];
                let error = (report.world_from_sensor.translation.vector - truth.translation.vector).norm();
                scans.push(ScanRun {
                    registration: scan.elapsed.saturating_sub(report.carve.elapsed),
                    carve: report.carve.elapsed,
                    returns: report.input_points - report.dropped_invalid,
                    error,
                    sensor,
                });
                // Paths over the first 2 s of each sensor, before a lost odometry drifts away.
                if let Some((prev_truth, prev_estimate)) =
                    last[sensor].filter(|_| scans.iter().filter(|s| s.sensor == sensor).count() <= 20)
                {
                    paths[sensor].0 += (truth.translation.vector - prev_truth.translation.vector).norm();
                    paths[sensor].1 +=
                        (report.world_from_sensor.translation.vector - prev_estimate.translation.vector).norm();
                }
                last[sensor] = Some((truth, report.world_from_sensor));
            }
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
    crate::percentile(&mut v, p)
}

pub fn run(site: &SiteConfig, report: &mut Report) -> anyhow::Result<()> {
    let fused = sweep(site, true)?;
    let ms: Vec<f64> = fused.scans.iter().map(|s| s.registration.as_secs_f64() * 1e3).collect();
    let carve_ms: Vec<f64> = fused.scans.iter().map(|s| s.carve.as_secs_f64() * 1e3).collect();
    let total_ms: Vec<f64> = ms.iter().zip(&carve_ms).map(|(a, b)| a + b).collect();
    let returns: usize = fused.scans.iter().map(|s| s.returns).sum();
    let seconds: f64 = fused
        .scans
        .iter()
        .map(|s| (s.registration + s.carve).as_secs_f64())
        .sum();
    let n = fused.scans.len();
    report.add("mapping/registration/per_scan_median", percentile(ms.clone(), 0.5), "ms", format!("{n} scans of 28.8k rays ({} returns on average), filter + downsample + ICP + insert into both maps, one core, per call; target ≤ 5 ms", returns / n.max(1)));
    report.add("mapping/registration/per_scan_p95", percentile(ms, 0.95), "ms", "");
    report.add(
        "mapping/carve/per_scan_median",
        percentile(carve_ms.clone(), 0.5),
        "ms",
        "free-space carving of the dense map by one scan (range image + sight tests), per call",
    );
    report.add("mapping/carve/per_scan_p95", percentile(carve_ms, 0.95), "ms", "");
    report.add(
        "mapping/scan/total_median",
        percentile(total_ms.clone(), 0.5),
        "ms",
        "one scan's whole mapping work: registration and carving",
    );
    report.add("mapping/scan/total_p95", percentile(total_ms, 0.95), "ms", "");
    report.add(
        "mapping/registration/returns_per_second",
        returns as f64 / seconds,
        "points/s",
        "LiDAR returns registered per second of one core",
    );
    let rays_per_second = n as f64 * 28_800.0 / seconds;
    report.add(
        "mapping/registration/rays_per_second",
        rays_per_second,
        "rays/s",
        "full scans (28.8k rays each) per second × 28.8k; real time needs 2 × 10 × 28.8k = 576k",
    );
    report.add(
        "mapping/registration/real_time_factor",
        rays_per_second / 576_000.0,
        "x",
        "both LiDARs' whole mapping work (registration and carving) against real time (10 Hz each), one core; target ≥ 10",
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
    let rms = |v: &[ScanRun]| (v.iter().map(|s| s.error * s.error).sum::<f64>() / v.len().max(1) as f64).sqrt();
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
    let lidar_only = sweep(site, false)?;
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
    let after = |scans: &[ScanRun], k: usize| {
        scans
            .iter()
            .filter(|s| s.sensor == 0)
            .nth(k)
            .map(|s| s.error)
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
        .filter(|s| s.sensor == 0)
        .position(|s| s.error.is_nan() || s.error >= 1.0)
        .map(|k| k as f64 / 10.0)
        .unwrap_or(f64::INFINITY);
    report.add(
        "mapping/lidar_only/lost_after",
        lost,
        "s",
        "until the left sensor is 1 m off, LiDAR only (inf: never)",
    );

    // Map accuracy, detections and stone poses, on the fused run.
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
    let cells = fused.pipeline.mapper.dense().len();
    let mut pipeline = fused.pipeline;
    let started = std::time::Instant::now();
    let found = pipeline.detect();
    report.add(
        "mapping/detection/time",
        started.elapsed().as_secs_f64() * 1e3,
        "ms",
        format!(
            "ground + clustering of {cells} cells: {} detections for {} stones",
            found.len(),
            truth.stones.len()
        ),
    );
    let stones: Vec<TrueStone> = truth
        .stones
        .iter()
        .map(|(id, _, surface)| TrueStone { id, surface })
        .collect();
    let score = score_detections(&found, &map, &stones, 0.3);
    let missed: Vec<String> = score
        .stones
        .iter()
        .filter(|s| s.findable() && s.detections != 1)
        .map(|s| format!("{} ({} detections)", s.id, s.detections))
        .collect();
    report.add(
        "mapping/detection/isolated_found",
        score.found_once() as f64,
        "stones",
        format!(
            "isolated (≥ 30 cm from any other) and seen stones found as exactly one cluster, of {} ({} stones in all); not: [{}]; target all",
            score.findable(),
            stones.len(),
            missed.join(", ")
        ),
    );
    report.add(
        "mapping/detection/isolated",
        score.findable() as f64,
        "stones",
        "isolated (≥ 30 cm) and seen by ≥ 20 map cells",
    );
    report.add(
        "mapping/detection/phantoms",
        score.phantoms as f64,
        "detections",
        "detections mostly on no stone; target 0",
    );
    report.add(
        "mapping/detection/merged",
        score.merged as f64,
        "detections",
        "detections with more than a tenth of their points on other stones",
    );

    // Every stone, from 20 cm / 15° off; the well-seen ones are held to the target.
    let params = &site.mapping.refine;
    let mut position = Vec::new();
    let mut rotation = Vec::new();
    let mut times = Vec::new();
    let mut not_met = Vec::new();
    let mut poorly_seen = Vec::new();
    let mut refused = Vec::new();
    for (k, (id, world_from_stone, _)) in truth.stones.iter().enumerate() {
        let initial = perturbed_start(world_from_stone, k);
        let started = std::time::Instant::now();
        let result = refine_pose(
            &fused.twin.world.stones[k].shape.mesh,
            &initial,
            &map,
            RefineMode::Local,
            params,
        );
        times.push(started.elapsed().as_secs_f64() * 1e3);
        let r = match result {
            Ok(r) => r,
            Err(e) => {
                refused.push(format!("{id}: {e}"));
                continue;
            }
        };
        let (dt, dr) = pose_error(&r.world_from_stone, world_from_stone);
        // Stones the map barely saw (behind others) are counted apart.
        if r.scene_points < 150 {
            poorly_seen.push((
                dt,
                dr,
                format!("{id} {:.1} cm/{dr:.1}° over {} cells", dt * 100.0, r.scene_points),
            ));
            continue;
        }
        if dt > 0.02 || dr > 2.0 {
            not_met.push(format!("{id} {:.1} cm/{dr:.1}°", dt * 100.0));
        }
        position.push(dt);
        rotation.push(dr);
    }
    let tried = truth.stones.len();
    let well_seen = position.len();
    let note = format!(
        "{well_seen} of {tried} stones seen by ≥ 150 map cells, from 20 cm / 15° off; target 0.02 m / 2°; refused: [{}]",
        refused.join("; ")
    );
    report.add(
        "mapping/refine/position_error_median",
        percentile(position.clone(), 0.5),
        "m",
        note,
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
        "mapping/refine/not_met",
        not_met.len() as f64,
        "stones",
        format!(
            "of {well_seen} well-seen stones, beyond 2 cm or 2°: [{}]",
            not_met.join(", ")
        ),
    );
    report.add(
        "mapping/refine/well_seen",
        well_seen as f64,
        "stones",
        format!("of {tried}"),
    );
    report.add(
        "mapping/refine/refused",
        refused.len() as f64,
        "stones",
        format!("of {tried}"),
    );
    report.add(
        "mapping/refine/poorly_seen",
        poorly_seen.len() as f64,
        "stones",
        format!(
            "seen by < 150 map cells: [{}]",
            poorly_seen.iter().map(|p| p.2.as_str()).collect::<Vec<_>>().join(", ")
        ),
    );
    report.add(
        "mapping/refine/poorly_seen_position_error_max",
        poorly_seen.iter().map(|p| p.0).fold(f64::NAN, f64::max),
        "m",
        "",
    );
    report.add(
        "mapping/refine/poorly_seen_rotation_error_max",
        poorly_seen.iter().map(|p| p.1).fold(f64::NAN, f64::max),
        "deg",
        "",
    );
    report.add(
        "mapping/refine/time_median",
        percentile(times, 0.5),
        "ms",
        format!("local mode, one stone per call, {tried} calls"),
    );
    Ok(())
}
