//! A gently uneven terrain: a heightfield from a seed, a few long waves summed.

use cairn_geometry::segment::Plane;
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Heights on a regular grid centred on the world origin, z up.
#[derive(Debug, Clone, PartialEq)]
pub struct Terrain {
    /// Extent along x and y, metres.
    pub size: [f64; 2],
    /// Grid spacing, metres.
    pub cell: f64,
    /// Samples along x and y (one more than cells).
    pub samples: [usize; 2],
    /// Row-major: `heights[iy * samples[0] + ix]`.
    pub heights: Vec<f64>,
}

const CELL: f64 = 0.25;

impl Terrain {
    /// A terrain of `size` whose height varies by about `relief` peak to valley.
    pub fn generate(seed: u64, size: [f64; 2], relief: f64) -> Terrain {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7e22_a1d0);
        // Waves 6–25 m long in random directions: gently uneven, never steep.
        let waves: Vec<([f64; 2], f64, f64)> = (0..5)
            .map(|_| {
                let angle: f64 = rng.random_range(0.0..std::f64::consts::TAU);
                let length: f64 = rng.random_range(6.0..25.0);
                let k = std::f64::consts::TAU / length;
                (
                    [angle.cos() * k, angle.sin() * k],
                    rng.random_range(0.0..std::f64::consts::TAU),
                    rng.random_range(0.5..1.0),
                )
            })
            .collect();
        let total: f64 = waves.iter().map(|w| w.2).sum();
        let samples = [
            (size[0] / CELL).ceil() as usize + 1,
            (size[1] / CELL).ceil() as usize + 1,
        ];
        // Whole cells, so the grid's samples are exactly where the physics heightfield has them.
        let size = [(samples[0] - 1) as f64 * CELL, (samples[1] - 1) as f64 * CELL];
        let mut heights = Vec::with_capacity(samples[0] * samples[1]);
        for iy in 0..samples[1] {
            for ix in 0..samples[0] {
                let x = -size[0] / 2.0 + ix as f64 * CELL;
                let y = -size[1] / 2.0 + iy as f64 * CELL;
                let h: f64 = waves
                    .iter()
                    .map(|(k, phase, amp)| amp * (k[0] * x + k[1] * y + phase).sin())
                    .sum();
                heights.push(relief / 2.0 * h / total);
            }
        }
        Terrain {
            size,
            cell: CELL,
            samples,
            heights,
        }
    }

    fn sample(&self, ix: usize, iy: usize) -> f64 {
        self.heights[iy.min(self.samples[1] - 1) * self.samples[0] + ix.min(self.samples[0] - 1)]
    }

    /// The ground height at (x, y), bilinear between samples; clamped at the edges.
    pub fn height_at(&self, x: f64, y: f64) -> f64 {
        let fx = ((x + self.size[0] / 2.0) / self.cell).clamp(0.0, (self.samples[0] - 1) as f64);
        let fy = ((y + self.size[1] / 2.0) / self.cell).clamp(0.0, (self.samples[1] - 1) as f64);
        let (ix, iy) = (fx.floor() as usize, fy.floor() as usize);
        let (tx, ty) = (fx - ix as f64, fy - iy as f64);
        let h00 = self.sample(ix, iy);
        let h10 = self.sample(ix + 1, iy);
        let h01 = self.sample(ix, iy + 1);
        let h11 = self.sample(ix + 1, iy + 1);
        (h00 * (1.0 - tx) + h10 * tx) * (1.0 - ty) + (h01 * (1.0 - tx) + h11 * tx) * ty
    }

    /// The ground's plane at (x, y), normal up: the height there, the slope by central
    /// differences over one cell (what a ground fit over a patch of returns would give).
    pub fn tangent_plane(&self, x: f64, y: f64) -> Plane {
        let h = self.cell;
        let dz_dx = (self.height_at(x + h, y) - self.height_at(x - h, y)) / (2.0 * h);
        let dz_dy = (self.height_at(x, y + h) - self.height_at(x, y - h)) / (2.0 * h);
        let normal = Vector3::new(-dz_dx, -dz_dy, 1.0).normalize();
        Plane {
            normal,
            offset: normal.dot(&Vector3::new(x, y, self.height_at(x, y))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_tangent_plane_passes_through_the_ground_and_follows_its_slope() {
        let t = Terrain::generate(3, [40.0, 30.0], 0.4);
        let (x, y) = (2.3, -4.1);
        let plane = t.tangent_plane(x, y);
        assert!(plane.normal.z > 0.9, "{:?}", plane.normal);
        let on = |dx: f64, dy: f64| plane.distance(&nalgebra::Point3::new(x + dx, y + dy, t.height_at(x + dx, y + dy)));
        assert!(on(0.0, 0.0).abs() < 1e-9);
        // A few centimetres away the plane stays within a millimetre of the gentle ground.
        for (dx, dy) in [(0.1, 0.0), (-0.1, 0.05), (0.0, -0.1)] {
            assert!(on(dx, dy).abs() < 1e-3, "{} at ({dx}, {dy})", on(dx, dy));
        }
    }

    #[test]
    fn the_terrain_is_gently_uneven_and_repeatable() {
        let t = Terrain::generate(3, [40.0, 30.0], 0.4);
        let (lo, hi) = t
            .heights
            .iter()
            .fold((f64::MAX, f64::MIN), |(lo, hi), h| (lo.min(*h), hi.max(*h)));
        assert!(hi - lo <= 0.4 + 1e-9 && hi - lo > 0.05, "relief {}", hi - lo);
        // Gentle: no slope steeper than 20 %.
        for iy in 0..t.samples[1] {
            for ix in 0..t.samples[0] - 1 {
                let slope = (t.sample(ix + 1, iy) - t.sample(ix, iy)).abs() / t.cell;
                assert!(slope < 0.2, "slope {slope}");
            }
        }
        assert_eq!(t, Terrain::generate(3, [40.0, 30.0], 0.4));
        assert_ne!(t, Terrain::generate(4, [40.0, 30.0], 0.4));
    }

    #[test]
    fn heights_interpolate_between_samples() {
        let t = Terrain::generate(1, [10.0, 10.0], 0.3);
        let x = -5.0 + 3.0 * t.cell;
        let y = -5.0 + 7.0 * t.cell;
        assert!((t.height_at(x, y) - t.sample(3, 7)).abs() < 1e-12);
        let mid = t.height_at(x + t.cell / 2.0, y);
        assert!((mid - (t.sample(3, 7) + t.sample(4, 7)) / 2.0).abs() < 1e-12);
    }
}
