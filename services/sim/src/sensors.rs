//! RTK GNSS and IMU models: what the real receivers report, with their noise and bias.

use cairn_geometry::MachinePoses;
use cairn_protocol::messages::{GnssFix, GnssFixQuality, ImuSample};
use nalgebra::{UnitQuaternion, Vector3};
use rand::Rng;
use rand_distr::{Distribution, Normal};

/// Dual-antenna RTK GNSS: the primary antenna's position in the site's ENU frame and the
/// baseline's heading.
#[derive(Debug, Clone)]
pub struct GnssModel {
    /// Horizontal 1-σ; vertical is twice it, as with RTK.
    pub std_dev: f64,
    pub heading_std_dev_deg: f64,
}

impl GnssModel {
    pub fn fix(&self, poses: &MachinePoses, rng: &mut impl Rng) -> GnssFix {
        let n =
            |s: f64, rng: &mut dyn rand::RngCore| Normal::new(0.0, s.max(0.0)).map(|d| d.sample(rng)).unwrap_or(0.0);
        let p = poses.gnss_primary;
        let baseline = poses.gnss_primary - poses.gnss_secondary;
        // The antennas sit across the cabin (primary on the left), so the cabin's x axis is
        // the baseline turned 90° clockwise.
        let heading = baseline.y.atan2(baseline.x) - std::f64::consts::FRAC_PI_2;
        GnssFix {
            position_enu: [
                p.x + n(self.std_dev, rng),
                p.y + n(self.std_dev, rng),
                p.z + n(2.0 * self.std_dev, rng),
            ],
            std_dev: [self.std_dev, self.std_dev, 2.0 * self.std_dev],
            quality: GnssFixQuality::RtkFixed,
            satellites: 18,
            heading_deg: Some(heading.to_degrees() + n(self.heading_std_dev_deg, rng)),
        }
    }
}

/// A MEMS IMU on the cabin: white noise on both sensors and a constant gyro bias.
#[derive(Debug, Clone)]
pub struct ImuModel {
    pub gyro_std_dev: f64,
    pub accel_std_dev: f64,
    pub gyro_bias: Vector3<f64>,
}

impl ImuModel {
    /// A unit with a bias drawn from `rng` (about 0.05°/s).
    pub fn new(rng: &mut impl Rng) -> Self {
        let b = Normal::new(0.0, 0.001).unwrap_or_else(|_| unreachable!("constant σ"));
        Self {
            gyro_std_dev: 0.002,
            accel_std_dev: 0.02,
            gyro_bias: Vector3::new(b.sample(rng), b.sample(rng), b.sample(rng)),
        }
    }

    /// The reading between two attitudes `dt` apart, the IMU at rest in translation (the
    /// cabin turns on a standing chassis).
    pub fn sample(
        &self,
        world_from_imu_before: &UnitQuaternion<f64>,
        world_from_imu_now: &UnitQuaternion<f64>,
        dt: f64,
        rng: &mut impl Rng,
    ) -> ImuSample {
        let delta = world_from_imu_before.inverse() * world_from_imu_now;
        let omega = delta.scaled_axis() / dt.max(1e-9);
        let specific_force = world_from_imu_now.inverse() * Vector3::new(0.0, 0.0, 9.81);
        let g = Normal::new(0.0, self.gyro_std_dev.max(0.0)).ok();
        let a = Normal::new(0.0, self.accel_std_dev.max(0.0)).ok();
        let mut noise = |d: &Option<Normal<f64>>| d.map(|d| d.sample(rng)).unwrap_or(0.0);
        ImuSample {
            angular_velocity: [0, 1, 2].map(|i| omega[i] + self.gyro_bias[i] + noise(&g)),
            linear_acceleration: [0, 1, 2].map(|i| specific_force[i] + noise(&a)),
            orientation_xyzw: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use cairn_geometry::{Joints, MachineModel};
    use cairn_site_config::MachineGeometry;
    use nalgebra::Isometry3;
    use rand::SeedableRng;

    use super::*;

    #[test]
    fn gnss_heading_follows_the_cabin() {
        let m = MachineModel::new(MachineGeometry::default());
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let model = GnssModel {
            std_dev: 0.0,
            heading_std_dev_deg: 0.0,
        };
        for yaw in [0.0f64, 0.7, -2.0] {
            let poses = m.forward(
                &Isometry3::identity(),
                &Joints {
                    cabin_yaw: yaw,
                    ..Joints::default()
                },
            );
            let fix = model.fix(&poses, &mut rng);
            let h = fix.heading_deg.unwrap().to_radians();
            assert!(
                ((h - yaw + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI).abs()
                    < 1e-9
            );
        }
    }

    #[test]
    fn a_still_imu_feels_gravity_and_its_bias() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let imu = ImuModel::new(&mut rng);
        let q = UnitQuaternion::identity();
        let n = 2000;
        let mut mean = [0.0; 6];
        for _ in 0..n {
            let s = imu.sample(&q, &q, 0.005, &mut rng);
            for i in 0..3 {
                mean[i] += s.angular_velocity[i] / n as f64;
                mean[3 + i] += s.linear_acceleration[i] / n as f64;
            }
        }
        for (m, b) in mean.iter().zip(imu.gyro_bias.iter()) {
            assert!((m - b).abs() < 3e-4);
        }
        assert!((mean[5] - 9.81).abs() < 0.01 && mean[3].abs() < 0.01);
    }
}
