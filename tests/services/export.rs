//! `cairn export-sweep`: the scans and the true trajectory in KITTI layout, consistent with each
//! other (each scan, placed by its pose, lies on the site's terrain and stones).

// Test code: an unwrap that fails is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use crate::harness::TestSite;
use anyhow::{Context, Result};

fn poses(path: &std::path::Path) -> Result<Vec<[f64; 12]>> {
    std::fs::read_to_string(path)?
        .lines()
        .map(|l| {
            let v: Vec<f64> = l.split_whitespace().map(str::parse).collect::<Result<_, _>>()?;
            v.try_into()
                .map_err(|v: Vec<f64>| anyhow::anyhow!("{} numbers on a pose line", v.len()))
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_exported_sweep_is_kitti_shaped_and_matches_the_truth() -> Result<()> {
    let site = TestSite::new("export", |_| {})?;
    let out = site.path("sweep");
    let out_arg = out.to_string_lossy().to_string();
    site.cairn(&["export-sweep", "--out", &out_arg, "--sweep-deg", "20"])
        .await?;
    for side in ["left", "right"] {
        let dir = out.join(side);
        let relative = poses(&dir.join("poses.txt"))?;
        let world = poses(&dir.join("poses_world.txt"))?;
        let times = std::fs::read_to_string(dir.join("times.txt"))?.lines().count();
        let scans = std::fs::read_dir(dir.join("velodyne"))?.count();
        assert!(scans >= 5, "{side}: {scans} scans");
        assert_eq!((relative.len(), world.len(), times), (scans, scans, scans));
        // KITTI poses start at the identity.
        let identity = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0];
        assert!(
            relative[0].iter().zip(identity).all(|(a, b)| (a - b).abs() < 1e-9),
            "{:?}",
            relative[0]
        );
        // The sensor turns with the cabin: later poses differ from the first.
        assert!(
            relative
                .last()
                .context("no poses")?
                .iter()
                .zip(identity)
                .any(|(a, b)| (a - b).abs() > 0.05)
        );
        // Scan 0 placed in the world sits on and above the ground around the machine (relief
        // ±0.3 m), none of it metres under, as a wrong pose or layout would put it.
        let bytes = std::fs::read(dir.join("velodyne").join("000000.bin"))?;
        assert_eq!(bytes.len() % 16, 0);
        let f = |i: usize| f32::from_le_bytes([bytes[i], bytes[i + 1], bytes[i + 2], bytes[i + 3]]) as f64;
        let m = world[0];
        let (mut low, mut underground) = (0, 0);
        let n = bytes.len() / 16;
        for k in 0..n {
            let (x, y, z) = (f(16 * k), f(16 * k + 4), f(16 * k + 8));
            let wz = m[8] * x + m[9] * y + m[10] * z + m[11];
            if wz.abs() < 1.0 {
                low += 1;
            }
            if wz < -1.0 {
                underground += 1;
            }
        }
        // Most returns are ground; the rest are stones and the machine, all above it.
        assert!(
            low * 2 > n && underground * 100 < n,
            "{side}: {low} of {n} points near the ground, {underground} under it"
        );
    }
    Ok(())
}
