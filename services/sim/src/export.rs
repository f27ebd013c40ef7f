//! Sweep data for other tools: each LiDAR's scans as KITTI velodyne files with the true
//! trajectory, so that any odometry (KISS-ICP, LOAM, ...) can be run on exactly what mapping
//! sees and scored against the truth.
//!
//! Layout, per sensor (`left/`, `right/`):
//! - `velodyne/NNNNNN.bin`: float32 x, y, z, reflectance (0: the twin has none), sensor frame;
//! - `poses.txt`: KITTI poses, the 3×4 row-major transform of scan i into scan 0's frame;
//! - `poses_world.txt`: the same scans' `world_from_sensor`, 3×4 row-major;
//! - `times.txt`: seconds since the first scan.

use std::io::Write;
use std::path::{Path, PathBuf};

use cairn_site_config::SiteConfig;
use nalgebra::Isometry3;

use crate::scripted::cabin_sweep;
use crate::twin::Twin;

#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error("cannot write {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("the simulated site: {0}")]
    Sim(#[from] crate::world::SimError),
    #[error("the twin refused the sweep: {0}")]
    Refused(String),
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> ExportError + '_ {
    move |source| ExportError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn row_major(pose: &Isometry3<f64>) -> String {
    let m = pose.to_homogeneous();
    (0..3)
        .flat_map(|r| (0..4).map(move |c| (r, c)))
        .map(|(r, c)| format!("{:e}", m[(r, c)]))
        .collect::<Vec<_>>()
        .join(" ")
}

/// What was written.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ExportSummary {
    pub scans: [usize; 2],
    pub points: usize,
}

/// Sweeps the cabin from −`sweep_deg`/2 to +`sweep_deg`/2 and writes both sensors' scans
/// under `out`; `progress` hears each scan written.
pub fn export_kitti(
    site: &SiteConfig,
    out: &Path,
    sweep_deg: f64,
    mut progress: impl FnMut(usize),
) -> Result<ExportSummary, ExportError> {
    let (mut twin, _) = Twin::new(site, 10.0)?;
    let half = (sweep_deg.to_radians() / 2.0).clamp(0.0, 3.05);
    twin.world.joints.cabin_yaw = -half;
    let mut summary = ExportSummary::default();
    let mut first: [Option<(Isometry3<f64>, u64)>; 2] = [None, None];
    let mut files = Vec::new();
    for side in ["left", "right"] {
        let dir = out.join(side);
        std::fs::create_dir_all(dir.join("velodyne")).map_err(io(&dir))?;
        let open = |name: &str| {
            let path = dir.join(name);
            std::fs::File::create(&path)
                .map(std::io::BufWriter::new)
                .map_err(io(&path))
        };
        files.push((
            dir.clone(),
            open("poses.txt")?,
            open("poses_world.txt")?,
            open("times.txt")?,
        ));
    }
    let mut failure = None;
    cabin_sweep(&mut twin, half, 0.5, |twin, t, emitted| {
        let w = &twin.world;
        let poses = w.model.forward(&w.world_from_chassis, &w.joints);
        for (i, cloud) in emitted.lidar.iter().enumerate() {
            let (Some(cloud), None) = (cloud, &failure) else {
                continue;
            };
            let world_from_sensor = if i == 0 {
                poses.world_from_lidar_left
            } else {
                poses.world_from_lidar_right
            };
            let (origin, t0) = *first[i].get_or_insert((world_from_sensor, t));
            let (dir, poses_file, world_file, times_file) = &mut files[i];
            let n = summary.scans[i];
            let path = dir.join("velodyne").join(format!("{n:06}.bin"));
            let points = cloud.points.to_vec("points").unwrap_or_default();
            let bytes: Vec<u8> = points
                .iter()
                .flat_map(|p| [p[0], p[1], p[2], 0.0f32])
                .flat_map(f32::to_le_bytes)
                .collect();
            let written = std::fs::write(&path, bytes)
                .map_err(io(&path))
                .and_then(|_| {
                    writeln!(poses_file, "{}", row_major(&(origin.inverse() * world_from_sensor)))
                        .map_err(io(&dir.join("poses.txt")))
                })
                .and_then(|_| {
                    writeln!(world_file, "{}", row_major(&world_from_sensor)).map_err(io(&dir.join("poses_world.txt")))
                })
                .and_then(|_| writeln!(times_file, "{:.6}", (t - t0) as f64 / 1e9).map_err(io(&dir.join("times.txt"))));
            match written {
                Ok(()) => {
                    summary.scans[i] += 1;
                    summary.points += points.len();
                    progress(summary.scans[0] + summary.scans[1]);
                }
                Err(e) => failure = Some(e),
            }
        }
    })
    .map_err(|a| ExportError::Refused(a.message))?;
    if let Some(e) = failure {
        return Err(e);
    }
    for (dir, mut a, mut b, mut c) in files {
        for f in [&mut a, &mut b, &mut c] {
            f.flush().map_err(io(&dir))?;
        }
    }
    Ok(summary)
}
