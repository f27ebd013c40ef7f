//! The state estimate on its own, fed by the simulator's sensor models along scripted motions:
//! it averages a standing machine down below the GNSS noise and follows one that walks.

// Test code: an unwrap that fails is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use cairn_geometry::{Joints, MachineModel};
use cairn_mapping::estimator::{EstimatorParams, StateEstimator};
use cairn_protocol::messages::JointState;
use cairn_sim::sensors::{GnssModel, ImuModel};
use cairn_site_config::MachineGeometry;
use nalgebra::{Isometry3, Vector3};
use rand::SeedableRng;

/// Runs the estimator for `seconds` with the chassis at `chassis(t)` and the cabin at
/// `yaw(t)`; returns (t, position error, heading error in degrees) every 0.1 s.
fn run(seconds: f64, chassis: impl Fn(f64) -> Isometry3<f64>, yaw: impl Fn(f64) -> f64) -> Vec<(f64, f64, f64)> {
    let model = MachineModel::new(MachineGeometry::default());
    let mut estimator = StateEstimator::new(model.clone(), EstimatorParams::default());
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let imu = ImuModel::new(&mut rng);
    let gnss = GnssModel {
        std_dev: 0.01,
        heading_std_dev_deg: 0.1,
    };
    let mut out = Vec::new();
    let dt_ns = 5_000_000u64;
    let poses_at = |t: f64| {
        model.forward(
            &chassis(t),
            &Joints {
                cabin_yaw: yaw(t),
                ..Joints::default()
            },
        )
    };
    let mut last = poses_at(0.0).world_from_imu.rotation;
    for step in 1..=(seconds * 200.0) as u64 {
        let t_ns = step * dt_ns;
        let t = t_ns as f64 / 1e9;
        let poses = poses_at(t);
        estimator
            .imu(
                t_ns,
                &imu.sample(&last, &poses.world_from_imu.rotation, 0.005, &mut rng),
            )
            .unwrap();
        last = poses.world_from_imu.rotation;
        if step % 2 == 0 {
            let joints = Joints {
                cabin_yaw: yaw(t),
                ..Joints::default()
            };
            let state = JointState {
                names: Joints::NAMES.iter().map(|s| s.to_string()).collect(),
                positions: joints.to_array().to_vec(),
                ..JointState::default()
            };
            estimator.joint_states(t_ns, &state).unwrap();
        }
        if step % 20 == 0 {
            estimator.gnss(t_ns, &gnss.fix(&poses, &mut rng)).unwrap();
            if let Some(state) = estimator.at(t_ns) {
                let chassis_error = (estimator.world_from_chassis(&state).translation.vector
                    - poses.world_from_chassis.translation.vector)
                    .norm();
                let heading = state
                    .world_from_cabin
                    .rotation
                    .angle_to(&poses.world_from_cabin.rotation)
                    .to_degrees();
                out.push((t, chassis_error, heading));
            }
        }
    }
    out
}

#[test]
fn a_standing_machine_is_located_well_below_the_gnss_noise() {
    let errors = run(
        20.0,
        |_| Isometry3::translation(3.0, -2.0, 0.4),
        |t| 0.4 * (0.3 * t).sin(),
    );
    let late: Vec<_> = errors.iter().filter(|e| e.0 > 10.0).collect();
    let rms = (late.iter().map(|e| e.1 * e.1).sum::<f64>() / late.len() as f64).sqrt();
    let worst_heading = late.iter().map(|e| e.2).fold(0.0, f64::max);
    // Each fix is off by 2.4 cm in 3-D (σ 1, 1, 2 cm); the filter must do far better.
    assert!(rms < 0.0125, "position rms {rms} m with 1 cm GNSS");
    assert!(worst_heading < 0.1, "heading error {worst_heading}°");
}

#[test]
fn a_walking_machine_is_followed_and_settles_when_it_stops() {
    // Stand 5 s, walk 4 m east at 0.5 m/s, stand again.
    let x = |t: f64| (0.5 * (t - 5.0)).clamp(0.0, 4.0);
    let errors = run(
        25.0,
        |t| Isometry3::new(Vector3::new(x(t), 0.0, 0.2), Vector3::zeros()),
        |_| 0.0,
    );
    let walking = errors
        .iter()
        .filter(|e| (6.0..13.0).contains(&e.0))
        .map(|e| e.1)
        .fold(0.0, f64::max);
    let after = errors.iter().filter(|e| e.0 > 20.0).map(|e| e.1).fold(0.0, f64::max);
    assert!(walking < 0.15, "lags {walking} m behind a walking machine");
    assert!(after < 0.02, "{after} m off once it stands again");
}
