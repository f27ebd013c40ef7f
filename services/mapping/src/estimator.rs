//! The machine's state estimate from its own sensors: the cabin's attitude from the IMU (gyro
//! integrated, tilt corrected by gravity, heading by the dual-antenna GNSS, gyro bias learned
//! from both), its position from RTK fixes through a constant-velocity Kalman filter, and every
//! other frame (chassis, gripper, LiDARs) through the machine model and the joint states.

use std::collections::VecDeque;

use cairn_geometry::joint_history::JointHistory;
use cairn_geometry::{Joints, MachineModel, MachinePoses};
use cairn_protocol::messages::{GnssFix, GnssFixQuality, ImuSample, JointState};
use nalgebra::{Isometry3, Matrix2, Translation3, UnitQuaternion, Vector2, Vector3};

/// From the site file (`cairn_site_config::params`): one definition, validated when it loads.
pub use cairn_site_config::params::EstimatorParams;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InputError {
    #[error("{what}: {detail}")]
    Invalid { what: &'static str, detail: String },
}

fn invalid(what: &'static str, detail: impl Into<String>) -> InputError {
    InputError::Invalid {
        what,
        detail: detail.into(),
    }
}

/// One axis of a constant-velocity Kalman filter.
#[derive(Debug, Clone)]
struct Axis {
    x: Vector2<f64>,
    p: Matrix2<f64>,
}

impl Axis {
    fn new(position: f64, variance: f64) -> Self {
        Self {
            x: Vector2::new(position, 0.0),
            p: Matrix2::new(variance, 0.0, 0.0, 1.0),
        }
    }

    fn predict(&mut self, dt: f64, q: f64) {
        let f = Matrix2::new(1.0, dt, 0.0, 1.0);
        let (dt2, dt3, dt4) = (dt * dt, dt * dt * dt, dt * dt * dt * dt);
        let qm = Matrix2::new(dt4 / 4.0, dt3 / 2.0, dt3 / 2.0, dt2) * q;
        self.x = f * self.x;
        self.p = f * self.p * f.transpose() + qm;
    }

    /// Updates with a measurement; returns its normalised innovation squared.
    fn update(&mut self, z: f64, r: f64) -> f64 {
        let s = self.p[(0, 0)] + r;
        let k = Vector2::new(self.p[(0, 0)], self.p[(1, 0)]) / s;
        let innovation = z - self.x[0];
        self.x += k * innovation;
        let p = self.p;
        self.p = p - k * Vector2::new(p[(0, 0)], p[(0, 1)]).transpose();
        innovation * innovation / s
    }
}

/// A full state at one instant.
#[derive(Debug, Clone, PartialEq)]
pub struct StateAt {
    pub stamp_ns: u64,
    pub world_from_cabin: Isometry3<f64>,
    pub joints: Joints,
    /// 1-σ of x, y, z (m) and roll, pitch, yaw (rad) of the cabin.
    pub std_dev: [f64; 6],
}

#[derive(Debug, Clone)]
pub struct StateEstimator {
    model: MachineModel,
    params: EstimatorParams,
    world_from_imu: Option<UnitQuaternion<f64>>,
    imu_from_cabin: UnitQuaternion<f64>,
    gyro_bias: Vector3<f64>,
    last_imu_ns: Option<u64>,
    /// A heading waiting for the first tilt, before the attitude exists.
    first_heading: Option<f64>,
    position: Option<([Axis; 3], u64)>,
    /// Mean square of heading innovations, for the heading's σ.
    heading_innovation2: f64,
    /// A running mean of the position fixes' normalised innovations: about 1 while the model
    /// holds, large once the chassis moves.
    position_nis: f64,
    joints: JointHistory,
    history: VecDeque<(u64, Isometry3<f64>)>,
}

fn wrap(a: f64) -> f64 {
    (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
}

fn finite(v: &[f64]) -> bool {
    v.iter().all(|x| x.is_finite())
}

/// Whether an IMU reading can be used at all (before it is queued).
pub fn check_imu(sample: &ImuSample) -> Result<(), InputError> {
    if !finite(&sample.angular_velocity) || !finite(&sample.linear_acceleration) {
        return Err(invalid("imu", "a reading is not a finite number"));
    }
    Ok(())
}

pub fn check_gnss(fix: &GnssFix) -> Result<(), InputError> {
    if !finite(&fix.position_enu) || !finite(&fix.std_dev) || fix.heading_deg.is_some_and(|h| !h.is_finite()) {
        return Err(invalid("gnss", "a field is not a finite number"));
    }
    Ok(())
}

pub fn check_joint_state(state: &JointState) -> Result<(), InputError> {
    cairn_geometry::joint_history::check_joint_state(state).map_err(|e| invalid("joint_states", e.to_string()))
}

impl StateEstimator {
    pub fn new(model: MachineModel, params: EstimatorParams) -> Self {
        let history_seconds = params.history_seconds;
        let imu_from_cabin = cairn_geometry::kinematics::mount_pose(&model.geometry.imu)
            .rotation
            .inverse();
        Self {
            model,
            params,
            world_from_imu: None,
            imu_from_cabin,
            gyro_bias: Vector3::zeros(),
            last_imu_ns: None,
            first_heading: None,
            position: None,
            heading_innovation2: 0.0,
            position_nis: 1.0,
            joints: JointHistory::new(history_seconds),
            history: VecDeque::new(),
        }
    }

    pub fn model(&self) -> &MachineModel {
        &self.model
    }

    fn cabin_rotation(&self) -> Option<UnitQuaternion<f64>> {
        self.world_from_imu.map(|q| q * self.imu_from_cabin)
    }

    /// Whether every part of the state has been measured at least once.
    pub fn ready(&self) -> bool {
        self.world_from_imu.is_some() && self.position.is_some() && !self.joints.is_empty()
    }

    pub fn imu(&mut self, stamp_ns: u64, sample: &ImuSample) -> Result<(), InputError> {
        check_imu(sample)?;
        let accel = Vector3::from(sample.linear_acceleration);
        let omega = Vector3::from(sample.angular_velocity);
        let Some(q) = self.world_from_imu else {
            // Start level to gravity, facing the first GNSS heading.
            let Some(heading) = self.first_heading else {
                return Ok(());
            };
            if accel.norm() < 1.0 {
                return Err(invalid("imu", "no gravity in the accelerometer reading"));
            }
            let up = accel.normalize();
            let tilt = UnitQuaternion::rotation_between(&up, &Vector3::z()).unwrap_or_else(UnitQuaternion::identity);
            let q = tilt;
            let cabin_x = q * self.imu_from_cabin * Vector3::x();
            let yaw_now = cabin_x.y.atan2(cabin_x.x);
            self.world_from_imu =
                Some(UnitQuaternion::from_axis_angle(&Vector3::z_axis(), wrap(heading - yaw_now)) * q);
            self.last_imu_ns = Some(stamp_ns);
            self.record(stamp_ns);
            return Ok(());
        };
        let dt = match self.last_imu_ns {
            Some(last) if stamp_ns > last => (stamp_ns - last) as f64 / 1e9,
            Some(_) => {
                return Err(invalid(
                    "imu",
                    format!("stamp {stamp_ns} is not after the previous one"),
                ));
            }
            None => 0.0,
        };
        self.last_imu_ns = Some(stamp_ns);
        if dt > 1.0 {
            // A gap this long: integrate nothing across it, let the corrections catch up.
            self.record(stamp_ns);
            return Ok(());
        }
        // Mahony: the error between measured and predicted up, in the IMU frame.
        let mut correction = Vector3::zeros();
        let g = accel.norm();
        if (g - 9.81).abs() < 1.5 {
            let predicted_up = q.inverse() * Vector3::z();
            let error = (accel / g).cross(&predicted_up);
            correction += self.params.tilt_gain * error;
            self.gyro_bias -= self.params.tilt_bias_gain * error * dt;
        }
        let rate = omega - self.gyro_bias + correction;
        self.world_from_imu = Some(q * UnitQuaternion::from_scaled_axis(rate * dt));
        self.record(stamp_ns);
        Ok(())
    }

    pub fn gnss(&mut self, stamp_ns: u64, fix: &GnssFix) -> Result<(), InputError> {
        check_gnss(fix)?;
        if matches!(fix.quality, GnssFixQuality::NoFix) {
            return Ok(());
        }
        if let Some(heading) = fix.heading_deg.map(f64::to_radians) {
            match self.world_from_imu {
                None => self.first_heading = Some(heading),
                Some(q) => {
                    let cabin_x = q * self.imu_from_cabin * Vector3::x();
                    let error = wrap(heading - cabin_x.y.atan2(cabin_x.x));
                    self.heading_innovation2 = 0.95 * self.heading_innovation2 + 0.05 * error * error;
                    let turn = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.params.heading_gain * error);
                    self.world_from_imu = Some(turn * q);
                    // A heading that keeps lagging means the gyro reads low about world up.
                    let up_in_imu = q.inverse() * Vector3::z();
                    self.gyro_bias -= self.params.heading_bias_gain * error * up_in_imu;
                }
            }
        }
        let Some(rotation) = self.cabin_rotation() else {
            return Ok(());
        };
        let antenna = Vector3::from(self.model.geometry.gnss_primary);
        let origin = Vector3::from(fix.position_enu) - rotation * antenna;
        let var = fix.std_dev.map(|s| (s * s).max(1e-6));
        match &mut self.position {
            None => {
                self.position = Some((
                    [
                        Axis::new(origin.x, var[0]),
                        Axis::new(origin.y, var[1]),
                        Axis::new(origin.z, var[2]),
                    ],
                    stamp_ns,
                ));
            }
            Some((axes, last)) => {
                let dt = stamp_ns.saturating_sub(*last) as f64 / 1e9;
                // A standing machine is averaged hard; one that walks is followed.
                let moving = self.position_nis > 4.0;
                let a = if moving {
                    self.params.acceleration_noise_moving
                } else {
                    self.params.acceleration_noise
                };
                let mut nis = 0.0;
                for (i, axis) in axes.iter_mut().enumerate() {
                    axis.predict(dt, a * a);
                    nis += axis.update(origin[i], var[i]) / 3.0;
                }
                self.position_nis = 0.7 * self.position_nis + 0.3 * nis.min(100.0);
                *last = stamp_ns.max(*last);
            }
        }
        Ok(())
    }

    pub fn joint_states(&mut self, stamp_ns: u64, state: &JointState) -> Result<(), InputError> {
        self.joints
            .push(stamp_ns, state)
            .map_err(|e| invalid("joint_states", e.to_string()))
    }

    fn record(&mut self, stamp_ns: u64) {
        if let Some(pose) = self.cabin_now(stamp_ns) {
            self.history.push_back((stamp_ns, pose));
            self.trim(stamp_ns);
        }
    }

    fn trim(&mut self, now_ns: u64) {
        let keep_ns = (self.params.history_seconds * 1e9) as u64;
        while self
            .history
            .front()
            .is_some_and(|(t, _)| now_ns.saturating_sub(*t) > keep_ns)
            && self.history.len() > 1
        {
            self.history.pop_front();
        }
    }

    /// The cabin's pose predicted to `stamp_ns` from the current filter state.
    fn cabin_now(&self, stamp_ns: u64) -> Option<Isometry3<f64>> {
        let rotation = self.cabin_rotation()?;
        let (axes, last) = self.position.as_ref()?;
        let dt = (stamp_ns as f64 - *last as f64) / 1e9;
        let p = Vector3::new(
            axes[0].x[0] + axes[0].x[1] * dt,
            axes[1].x[0] + axes[1].x[1] * dt,
            axes[2].x[0] + axes[2].x[1] * dt,
        );
        Some(Isometry3::from_parts(Translation3::from(p), rotation))
    }

    /// The latest state.
    pub fn latest(&self) -> Option<StateAt> {
        let (t, _) = *self.history.back()?;
        self.at(t)
    }

    /// The state at `stamp_ns`, interpolated in the recent history.
    pub fn at(&self, stamp_ns: u64) -> Option<StateAt> {
        let world_from_cabin = interpolate(&self.history, stamp_ns, |a, b, s| a.lerp_slerp(b, s))?;
        let joints = self.joints.at_or_held(stamp_ns, HOLD_NS)?;
        let position_sd = self
            .position
            .as_ref()
            .map(|(axes, _)| axes.each_ref().map(|a| a.p[(0, 0)].max(0.0).sqrt()))
            .unwrap_or([f64::INFINITY; 3]);
        // The filter averages about 2/gain headings; tilt comes from gravity at ~1e-4 rad.
        let heading_sd =
            (self.heading_innovation2 * self.params.heading_gain / (2.0 - self.params.heading_gain)).sqrt();
        Some(StateAt {
            stamp_ns,
            world_from_cabin,
            joints,
            std_dev: [position_sd[0], position_sd[1], position_sd[2], 2e-4, 2e-4, heading_sd],
        })
    }

    /// The chassis under a cabin pose: undo the cabin's yaw about its axis.
    pub fn world_from_chassis(&self, state: &StateAt) -> Isometry3<f64> {
        let g = &self.model.geometry;
        let c = g.chassis_from_cabin;
        state.world_from_cabin
            * Isometry3::rotation(Vector3::z() * -state.joints.cabin_yaw)
            * Isometry3::translation(-c[0], -c[1], -c[2])
    }

    /// Every frame of the machine at `state`.
    pub fn poses(&self, state: &StateAt) -> MachinePoses {
        self.model.forward(&self.world_from_chassis(state), &state.joints)
    }
}

/// How far beyond its ends a history is held.
const HOLD_NS: u64 = 500_000_000;

/// Linear interpolation in a time-ordered history; the ends are held (up to `HOLD_NS` beyond).
fn interpolate<T: Clone>(history: &VecDeque<(u64, T)>, t: u64, blend: impl Fn(&T, &T, f64) -> T) -> Option<T> {
    let (first, last) = (history.front()?, history.back()?);
    if t <= first.0 {
        return (first.0 - t <= HOLD_NS).then(|| first.1.clone());
    }
    if t >= last.0 {
        return (t - last.0 <= HOLD_NS).then(|| last.1.clone());
    }
    let i = history.partition_point(|(s, _)| *s <= t);
    let (a, b) = (&history[i - 1], &history[i]);
    let s = (t - a.0) as f64 / (b.0 - a.0).max(1) as f64;
    Some(blend(&a.1, &b.1, s))
}
