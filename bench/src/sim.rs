//! The simulator on the embedded site. LiDAR raycasting against the full scene (terrain, every
//! stone, the machine): target ≥ 5 M rays/s per core, so that both sensors at full rate
//! (2 × 28.8k rays at 10 Hz) take well under one core. And the whole twin — physics, control,
//! every sensor — as a multiple of real time on one core.

use std::time::Duration;

use cairn_sim::lidar::{LidarModel, scan};
use cairn_sim::twin::Twin;
use cairn_sim::world::SimWorld;
use cairn_site_config::SiteConfig;
use rand::SeedableRng;

use crate::{Report, measure};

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
