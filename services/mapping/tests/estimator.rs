//! The state estimate on its own, fed by the simulator's sensor models along scripted motions:
//! it averages a standing machine down below the GNSS noise and follows one that walks.

// Test code: an unwrap that fails is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use cairn_geometry::joint_history::JointStateError;
use cairn_geometry::{Joints, MachineModel};
use cairn_mapping::estimator::{EstimatorParams, InputError, StateEstimator, check_imu};
use cairn_protocol::messages::{ImuSample, JointState};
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

/// A machine standing at a fixed pose, its sensors read every 5 ms (IMU), 10 ms (joints) and
/// 100 ms (GNSS), with stamps from a clock that a test may move.
struct Standing {
    model: MachineModel,
    imu: ImuModel,
    gnss: GnssModel,
    rng: rand_chacha::ChaCha8Rng,
    step: u64,
}

const STEP_NS: u64 = 5_000_000;

impl Standing {
    fn new() -> Self {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        Self {
            model: MachineModel::new(MachineGeometry::default()),
            imu: ImuModel::new(&mut rng),
            gnss: GnssModel {
                std_dev: 0.01,
                heading_std_dev_deg: 0.1,
            },
            rng,
            step: 0,
        }
    }

    fn poses(&self) -> cairn_geometry::MachinePoses {
        self.model
            .forward(&Isometry3::translation(3.0, -2.0, 0.4), &Joints::default())
    }

    fn joint_state() -> JointState {
        JointState {
            names: Joints::NAMES.iter().map(|s| s.to_string()).collect(),
            positions: Joints::default().to_array().to_vec(),
            ..JointState::default()
        }
    }

    /// Feeds one step's readings stamped `t_ns`; returns the refusals.
    fn step(&mut self, estimator: &mut StateEstimator, t_ns: u64) -> Vec<InputError> {
        self.step += 1;
        let poses = self.poses();
        let rotation = poses.world_from_imu.rotation;
        let mut refused = Vec::new();
        let sample = self.imu.sample(&rotation, &rotation, 0.005, &mut self.rng);
        refused.extend(estimator.imu(t_ns, &sample).err());
        if self.step.is_multiple_of(2) {
            refused.extend(estimator.joint_states(t_ns, &Self::joint_state()).err());
        }
        if self.step.is_multiple_of(20) {
            let fix = self.gnss.fix(&poses, &mut self.rng);
            refused.extend(estimator.gnss(t_ns, &fix).err());
        }
        refused
    }

    /// `seconds` of readings from `from_ns`; returns the refusals.
    fn run(&mut self, estimator: &mut StateEstimator, from_ns: u64, seconds: f64) -> Vec<InputError> {
        (0..(seconds * 200.0) as u64)
            .flat_map(|k| self.step(estimator, from_ns + k * STEP_NS))
            .collect()
    }

    /// How far the estimate's chassis is from the truth, m.
    fn position_error(&self, estimator: &StateEstimator) -> f64 {
        let state = estimator.latest().expect("an estimate");
        (estimator.world_from_chassis(&state).translation.vector - self.poses().world_from_chassis.translation.vector)
            .norm()
    }
}

fn estimator() -> StateEstimator {
    StateEstimator::new(
        MachineModel::new(MachineGeometry::default()),
        EstimatorParams::default(),
    )
}

#[test]
fn a_reading_stamped_far_in_the_future_is_refused_and_the_estimate_goes_on() {
    let mut estimator = estimator();
    let mut machine = Standing::new();
    assert!(machine.run(&mut estimator, 1_000_000_000_000, 2.0).is_empty());
    let now_ns = estimator.latest().unwrap().stamp_ns;
    let future_ns = now_ns + 1_000_000 * 1_000_000_000;
    let rotation = machine.poses().world_from_imu.rotation;
    let sample = machine.imu.sample(&rotation, &rotation, 0.005, &mut machine.rng);
    let fix = machine.gnss.fix(&machine.poses(), &mut machine.rng);
    for refused in [
        estimator.imu(future_ns, &sample),
        estimator.imu(u64::MAX, &sample),
        estimator.joint_states(future_ns, &Standing::joint_state()),
        estimator.gnss(future_ns, &fix),
        // Far in the past, too.
        estimator.imu(0, &sample),
    ] {
        assert!(matches!(refused, Err(InputError::TimeJump { .. })), "{refused:?}");
    }
    assert!(estimator.check_stamp("scan", future_ns).is_err());
    // The next readings are taken, and the estimate follows them.
    let refusals = machine.run(&mut estimator, now_ns + STEP_NS, 1.0);
    assert!(refusals.is_empty(), "{refusals:?}");
    let latest = estimator.latest().unwrap().stamp_ns;
    assert_eq!(latest, now_ns + 200 * STEP_NS);
    assert!(machine.position_error(&estimator) < 0.05);
    assert_eq!(estimator.clock_restarts(), 0);
}

#[test]
fn readings_beyond_physical_ranges_are_refused_and_the_attitude_stays_finite() {
    let mut estimator = estimator();
    let mut machine = Standing::new();
    assert!(machine.run(&mut estimator, 1_000_000_000, 2.0).is_empty());
    let params = EstimatorParams::default();
    let mut t_ns = estimator.latest().unwrap().stamp_ns;
    for (rate, accel) in [
        ([1e30, 0.0, 0.0], [0.0, 0.0, 9.81]),
        ([0.0, f64::MAX, 0.0], [0.0, 0.0, 9.81]),
        ([0.0, 0.0, params.max_angular_rate * 1.01], [0.0, 0.0, 9.81]),
        ([0.0, 0.0, 0.0], [0.0, 0.0, -1e12]),
        ([0.0, 0.0, 0.0], [params.max_acceleration * 1.01, 0.0, 9.81]),
    ] {
        t_ns += STEP_NS;
        let sample = ImuSample {
            angular_velocity: rate,
            linear_acceleration: accel,
            orientation_xyzw: None,
        };
        assert!(check_imu(&sample, &params).is_err());
        let refused = estimator.imu(t_ns, &sample);
        assert!(matches!(refused, Err(InputError::OutOfRange { .. })), "{refused:?}");
    }
    let mut fix = machine.gnss.fix(&machine.poses(), &mut machine.rng);
    fix.position_enu = [1e9, 0.0, 0.0];
    assert!(matches!(
        estimator.gnss(t_ns, &fix),
        Err(InputError::OutOfRange { what: "gnss", .. })
    ));
    assert!(machine.run(&mut estimator, t_ns + STEP_NS, 1.0).is_empty());
    let state = estimator.latest().unwrap();
    let q = state.world_from_cabin.rotation;
    assert!(q.coords.iter().all(|v| v.is_finite()));
    let truth = machine.poses().world_from_cabin.rotation;
    assert!(
        q.angle_to(&truth).to_degrees() < 0.5,
        "{}°",
        q.angle_to(&truth).to_degrees()
    );
    assert!(machine.position_error(&estimator) < 0.05);
}

#[test]
fn readings_out_of_order_are_refused_and_leave_no_trace() {
    let mut estimator = estimator();
    let mut machine = Standing::new();
    assert!(machine.run(&mut estimator, 1_000_000_000, 2.0).is_empty());
    let now_ns = estimator.latest().unwrap().stamp_ns;
    let before = estimator.at(now_ns - 50_000_000).unwrap();
    let rotation = machine.poses().world_from_imu.rotation;
    let sample = machine.imu.sample(&rotation, &rotation, 0.005, &mut machine.rng);
    assert!(matches!(
        estimator.imu(now_ns - 100_000_000, &sample),
        Err(InputError::OutOfOrder { what: "imu", .. })
    ));
    assert!(matches!(
        estimator.imu(now_ns, &sample),
        Err(InputError::OutOfOrder { what: "imu", .. })
    ));
    let mut bent = Standing::joint_state();
    bent.positions[0] = 1.0;
    assert!(matches!(
        estimator.joint_states(now_ns - 100_000_000, &bent),
        Err(InputError::Joints(JointStateError::OutOfOrder { .. }))
    ));
    let fix = machine.gnss.fix(&machine.poses(), &mut machine.rng);
    assert!(matches!(
        estimator.gnss(now_ns - 200_000_000, &fix),
        Err(InputError::OutOfOrder { what: "gnss", .. })
    ));
    assert_eq!(estimator.at(now_ns - 50_000_000).unwrap(), before);
    assert!(machine.run(&mut estimator, now_ns + STEP_NS, 1.0).is_empty());
}

#[test]
fn a_clock_that_jumps_and_stays_restarts_the_estimate_instead_of_freezing_it() {
    let params = EstimatorParams::default();
    for (label, new_epoch_ns) in [("restarted", 5_000_000_000u64), ("jumped ahead", 3_600_000_000_000)] {
        let mut estimator = estimator();
        let mut machine = Standing::new();
        assert!(machine.run(&mut estimator, 1_000_000_000_000, 3.0).is_empty());
        // The machine's clock now reads `new_epoch_ns`: the first readings look like a jump
        // and are refused, until the jump has held for `clock_reset_after_s`.
        let refused = machine.run(&mut estimator, new_epoch_ns, 3.0);
        let held_ns = refused
            .iter()
            .filter_map(|e| match e {
                InputError::TimeJump { stamp_ns, .. } => Some(*stamp_ns - new_epoch_ns),
                _ => None,
            })
            .max()
            .unwrap();
        assert!(
            refused.iter().all(|e| matches!(e, InputError::TimeJump { .. })),
            "{label}: {refused:?}"
        );
        assert!(
            (held_ns as f64 / 1e9 - params.clock_reset_after_s).abs() < 0.02,
            "{label}: refused for {held_ns} ns"
        );
        assert_eq!(estimator.clock_restarts(), 1, "{label}");
        let latest = estimator.latest().unwrap().stamp_ns;
        assert_eq!(
            latest,
            new_epoch_ns + 599 * STEP_NS,
            "{label}: the estimate follows the new clock"
        );
        assert!(machine.position_error(&estimator) < 0.05, "{label}");
        assert!(estimator.at(new_epoch_ns + 500 * STEP_NS).is_some());
    }
}
