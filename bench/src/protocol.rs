//! Encode and decode of a 60k-point cloud: the size of one VLP-16 pair's scans.

use std::hint::black_box;
use std::time::Duration;

use cairn_protocol::messages::PointCloud;
use cairn_protocol::{Stamped, U8Blob, decode, encode};

use cairn_site_config::SiteConfig;

use crate::{Report, measure};

const POINTS: usize = 60_000;

pub fn run(_site: &SiteConfig, report: &mut Report) -> anyhow::Result<()> {
    let points: Vec<[f32; 3]> = (0..POINTS)
        .map(|i| {
            let a = i as f32 * 0.001;
            [a.cos() * 10.0, a.sin() * 10.0, (i % 16) as f32 * 0.1]
        })
        .collect();
    let mut cloud = PointCloud::from_points(&points);
    cloud.intensities = Some(U8Blob((0..POINTS).map(|i| i as u8).collect()));
    let msg = Stamped::new(1, 2, "lidar_left", "bench@local", cloud);
    let bytes = encode(&msg)?;
    let mb = bytes.len() as f64 / 1e6;
    let budget = Duration::from_millis(500);

    let enc = measure(budget, || {
        black_box(encode(black_box(&msg)).ok());
    });
    let dec = measure(budget, || {
        black_box(decode::<PointCloud>(black_box(&bytes)).ok());
    });
    let to_points = measure(budget, || {
        black_box(msg.body.points.to_vec("points").ok());
    });
    let note = |t: crate::Timing| format!("median of {} runs, {} bytes", t.samples, bytes.len());
    let us = |t: crate::Timing| t.median.as_secs_f64() * 1e6;
    report.add("protocol/point_cloud_60k/encode", us(enc), "µs", note(enc));
    report.add(
        "protocol/point_cloud_60k/encode_rate",
        mb / enc.median.as_secs_f64(),
        "MB/s",
        note(enc),
    );
    report.add("protocol/point_cloud_60k/decode", us(dec), "µs", note(dec));
    report.add(
        "protocol/point_cloud_60k/decode_rate",
        mb / dec.median.as_secs_f64(),
        "MB/s",
        note(dec),
    );
    report.add(
        "protocol/point_cloud_60k/blob_to_points",
        us(to_points),
        "µs",
        note(to_points),
    );
    Ok(())
}
