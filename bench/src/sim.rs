//! The simulator on the embedded site. LiDAR raycasting against the full scene (terrain, every
//! stone, the machine): target ≥ 5 M rays/s per core, so that both sensors at full rate
//! (2 × 28.8k rays at 10 Hz) take well under one core. And the whole twin — physics, control,
//! every sensor — as a multiple of real time on one core.

use std::time::Duration;

use cairn_geometry::MachineModel;
use cairn_protocol::messages::{JointTrajectory, TrajectoryPoint};
use cairn_scanning::Scanner;
use cairn_scanning::accumulate::to_joint_state;
use cairn_scanning::motion::to_trajectory;
use cairn_sim::lidar::{LidarModel, scan};
use cairn_sim::scripted::{execute_trajectory, tracking_error};
use cairn_sim::twin::Twin;
use cairn_sim::world::SimWorld;
use cairn_site_config::SiteConfig;
use rand::SeedableRng;

use crate::{Report, measure};

/// The actuator lag the tracking figures are measured with, s (the site's own may be 0).
const LAG_S: f64 = 0.15;

/// Runs `trajectory` on a fresh twin with every arm joint lagging by `LAG_S`: the largest joint
/// error, rad, and tool-point deviation, m, from the commanded path.
fn tracked(
    site: &SiteConfig,
    trajectory: impl FnOnce(&Twin) -> anyhow::Result<JointTrajectory>,
) -> anyhow::Result<(f64, f64, f64)> {
    let mut lagging = site.clone();
    for joint in &mut lagging.limits.joints {
        joint.lag_s = LAG_S;
    }
    let (mut twin, _) = Twin::new(&lagging, 5.0)?;
    let trajectory = trajectory(&twin)?;
    let (mut joint, mut tool) = (0.0_f64, 0.0_f64);
    execute_trajectory(&mut twin, &trajectory, |twin, _, _| {
        if let Some((j, t)) = tracking_error(twin) {
            joint = joint.max(j);
            tool = tool.max(t);
        }
    })
    .map_err(|a| anyhow::anyhow!("the twin refused the motion: {}", a.message))?;
    let duration = trajectory.points.last().map(|p| p.time_from_start).unwrap_or(0.0);
    Ok((joint, tool, duration))
}

/// Tracking error of a lagging arm on the scan motion and on a long transfer.
fn actuators(site: &SiteConfig, report: &mut Report) -> anyhow::Result<()> {
    let scan = tracked(site, |twin| {
        let scanner = Scanner::new(
            MachineModel::new(site.machine.clone()),
            &site.limits.joints,
            &site.scanning,
        );
        let waypoints = scanner.plan(&to_joint_state(&twin.world.joints))?;
        Ok(to_trajectory(1, &waypoints))
    })?;
    // Swing a third of a turn while lifting and reaching out, then back, as a pick-to-place
    // transfer does: every joint at 80 % of its top speed.
    let transfer = tracked(site, |twin| {
        let from = twin.world.joints;
        let to = [
            from.cabin_yaw + 2.0,
            from.boom + 0.25,
            from.stick + 0.3,
            from.wrist_tilt - 0.3,
            from.wrist_rotate + 1.0,
        ];
        let names = ["cabin_yaw", "boom", "stick", "wrist_tilt", "wrist_rotate"];
        let start = from.to_array();
        let leg = names
            .iter()
            .enumerate()
            .map(|(i, name)| {
                let speed = site
                    .limits
                    .joints
                    .iter()
                    .find(|l| l.name == *name)
                    .map(|l| l.max_speed)
                    .unwrap_or(0.1);
                (to[i] - start[i]).abs() / (0.8 * speed)
            })
            .fold(0.0, f64::max);
        let point = |t: f64, p: Vec<f64>| TrajectoryPoint {
            time_from_start: t,
            positions: p,
            velocities: vec![],
        };
        Ok(JointTrajectory {
            trajectory_id: 2,
            joint_names: names.iter().map(|n| n.to_string()).collect(),
            points: vec![point(leg, to.to_vec()), point(2.0 * leg, start[..5].to_vec())],
        })
    })?;
    for (what, (joint, tool, duration)) in [("scan_motion", scan), ("transfer", transfer)] {
        let note =
            format!("lag_s {LAG_S} on every arm joint, {duration:.1} s of commanded motion, largest over the motion");
        report.add(
            format!("sim/actuators/{what}_joint_error_max"),
            joint,
            "rad",
            note.clone(),
        );
        report.add(format!("sim/actuators/{what}_tool_deviation_max"), tool, "m", note);
    }
    Ok(())
}

pub fn run(site: &SiteConfig, report: &mut Report) -> anyhow::Result<()> {
    let mut world = SimWorld::new(site)?;
    world.settle(60.0);
    let poses = world.model.forward(&world.world_from_chassis, &world.joints);
    let scene = world.scene();
    let model = LidarModel::vlp16(site.sim.lidar_range_std_dev);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let mut returns = 0;
    let t = measure(Duration::from_secs(2), || {
        let s = scan(&scene, &model, &poses.world_from_lidar_left, &mut rng);
        returns = s.points.len();
        std::hint::black_box(&s);
    });
    let rays = model.rays_per_scan() as f64;
    let seconds = t.median.as_secs_f64();
    let note = format!(
        "median of {} scans; {} stones, {} returns of {} rays; target ≥ 5 M rays/s",
        t.samples,
        world.stones.len(),
        returns,
        rays
    );
    report.add("sim/lidar/scan", seconds * 1e3, "ms", note.clone());
    report.add("sim/lidar/rays_per_second", rays / seconds / 1e6, "M rays/s", note);
    let load = 2.0 * model.rate_hz * seconds;
    report.add(
        "sim/lidar/both_sensors_full_rate",
        load * 100.0,
        "% core",
        "2 sensors × 10 Hz × one scan; target < 100 %",
    );

    let t0 = std::time::Instant::now();
    let (mut twin, settled) = Twin::new(site, 60.0)?;
    report.add(
        "sim/twin/build_and_settle",
        t0.elapsed().as_secs_f64(),
        "s",
        format!("{} stones, settled: {settled}", twin.world.stones.len()),
    );
    actuators(site, report)?;

    let simulated = 10.0;
    let t0 = std::time::Instant::now();
    while (twin.elapsed_ns() as f64) < simulated * 1e9 {
        std::hint::black_box(twin.step());
    }
    let wall = t0.elapsed().as_secs_f64();
    report.add(
        "sim/twin/realtime_factor",
        simulated / wall,
        "x",
        format!(
            "{simulated} s simulated in {wall:.2} s: physics at {} Hz, both LiDARs, IMU, GNSS, truth",
            site.sim.physics_hz
        ),
    );
    Ok(())
}
