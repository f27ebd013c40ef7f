//! The machine's state estimate from its own sensors: the cabin's attitude from the IMU (gyro
//! integrated, tilt corrected by gravity, heading by the dual-antenna GNSS, gyro bias learned
//! from both), its position from RTK fixes through a constant-velocity Kalman filter, and every
//! other frame (chassis, gripper, LiDARs) through the machine model and the joint states.
//!
//! Every reading is checked before it is used: finite, within physical ranges, and on the
//! estimate's timeline (no jump in time, no stream going backwards). A jump that every reading
//! keeps up (a restarted machine clock) restarts the estimate's time instead of freezing it.

use std::collections::VecDeque;

use cairn_geometry::joint_history::{JointHistory, JointStateError};
use cairn_geometry::{Joints, MachineModel, MachinePoses};
use cairn_protocol::messages::{GnssFix, GnssFixQuality, ImuSample, JointState};
use nalgebra::{Isometry3, Matrix2, Translation3, UnitQuaternion, Vector2, Vector3};

/// From the site file (`cairn_site_config::params`): one definition, validated when it loads.
pub use cairn_site_config::params::EstimatorParams;

/// Why a reading was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InputError {
    #[error("{what}: a reading is not a finite number")]
    NotFinite { what: &'static str },
    #[error("{what}: {quantity} of {value} is beyond the physical range (±{max})")]
    OutOfRange {
        what: &'static str,
        quantity: &'static str,
        value: f64,
        max: f64,
    },
    #[error(
        "{what}: stamped {stamp_ns} ns, more than {max_jump_s} s from the estimate's time ({latest_ns} ns): a jump in time"
    )]
    TimeJump {
        what: &'static str,
        stamp_ns: u64,
        latest_ns: u64,
        max_jump_s: f64,
    },
    #[error("{what}: stamped {stamp_ns} ns, not after the previous reading ({previous_ns} ns)")]
    OutOfOrder {
        what: &'static str,
        stamp_ns: u64,
        previous_ns: u64,
    },
    #[error("imu: no gravity in the accelerometer reading ({norm} m/s²)")]
    NoGravity { norm: f64 },
    #[error("imu: the attitude would not be finite after this reading")]
    Diverged,
    #[error("joint_states: {0}")]
    Joints(#[from] JointStateError),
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

/// The position filter and the stamp of its last fix.
#[derive(Debug, Clone)]
struct Position {
    axes: [Axis; 3],
    last_fix_ns: u64,
}

/// The estimate's time: the newest stamp accepted from any reading, and a jump away from it
/// that later readings may confirm as a new clock.
#[derive(Debug, Clone, Default)]
struct Timeline {
    latest_ns: Option<u64>,
    /// The stamps of the readings refused since the jump, while they agree with each other:
    /// the first and the last.
    jump_ns: Option<(u64, u64)>,
}

enum Admit {
    Accept,
    Refuse {
        latest_ns: u64,
    },
    /// The jump has held long enough: the reading starts a new timeline.
    Restart,
}

impl Timeline {
    fn admit(&mut self, stamp_ns: u64, max_jump_ns: u64, restart_after_ns: u64) -> Admit {
        let Some(latest_ns) = self.latest_ns else {
            self.latest_ns = Some(stamp_ns);
            return Admit::Accept;
        };
        if stamp_ns.abs_diff(latest_ns) <= max_jump_ns {
            self.latest_ns = Some(latest_ns.max(stamp_ns));
            // A reading on the old timeline: whatever jumped was not the clock.
            self.jump_ns = None;
            return Admit::Accept;
        }
        let (first, last) = match self.jump_ns {
            Some((first, last)) if stamp_ns.abs_diff(last) <= max_jump_ns => (first.min(stamp_ns), last.max(stamp_ns)),
            _ => (stamp_ns, stamp_ns),
        };
        if last - first >= restart_after_ns {
            self.latest_ns = Some(last);
            self.jump_ns = None;
            return Admit::Restart;
        }
        self.jump_ns = Some((first, last));
        Admit::Refuse { latest_ns }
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
    position: Option<Position>,
    /// Mean square of heading innovations, for the heading's σ.
    heading_innovation2: f64,
    /// A running mean of the position fixes' normalised innovations: about 1 while the model
    /// holds, large once the chassis moves.
    position_nis: f64,
    joints: JointHistory,
    history: VecDeque<(u64, Isometry3<f64>)>,
    timeline: Timeline,
    clock_restarts: u64,
}

fn wrap(a: f64) -> f64 {
    (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
}

fn finite(v: &[f64]) -> bool {
    v.iter().all(|x| x.is_finite())
}

/// The first component of `v` beyond ±`max`, if any.
fn beyond(v: &[f64], max: f64) -> Option<f64> {
    v.iter().copied().find(|x| x.abs() > max)
}

/// Whether an IMU reading can be used at all (before it is queued): finite, and within the
/// ranges a real sensor measures.
pub fn check_imu(sample: &ImuSample, params: &EstimatorParams) -> Result<(), InputError> {
    if !finite(&sample.angular_velocity)
        || !finite(&sample.linear_acceleration)
        || sample.orientation_xyzw.is_some_and(|q| !finite(&q))
    {
        return Err(InputError::NotFinite { what: "imu" });
    }
    let out_of_range = |quantity, value, max| InputError::OutOfRange {
        what: "imu",
        quantity,
        value,
        max,
    };
    if let Some(value) = beyond(&sample.angular_velocity, params.max_angular_rate) {
        return Err(out_of_range("angular rate (rad/s)", value, params.max_angular_rate));
    }
    if let Some(value) = beyond(&sample.linear_acceleration, params.max_acceleration) {
        return Err(out_of_range("acceleration (m/s²)", value, params.max_acceleration));
    }
    Ok(())
}

/// Whether a GNSS fix can be used at all: finite, and on the site.
pub fn check_gnss(fix: &GnssFix, params: &EstimatorParams) -> Result<(), InputError> {
    if !finite(&fix.position_enu) || !finite(&fix.std_dev) || fix.heading_deg.is_some_and(|h| !h.is_finite()) {
        return Err(InputError::NotFinite { what: "gnss" });
    }
    let distance = Vector3::from(fix.position_enu).norm();
    if distance > params.max_fix_distance {
        return Err(InputError::OutOfRange {
            what: "gnss",
            quantity: "distance from the site's origin (m)",
            value: distance,
            max: params.max_fix_distance,
        });
    }
    Ok(())
}

pub fn check_joint_state(state: &JointState) -> Result<(), InputError> {
    Ok(cairn_geometry::joint_history::check_joint_state(state)?)
}

impl StateEstimator {
    pub fn new(model: MachineModel, params: EstimatorParams) -> Self {
        let history_seconds = params.history_seconds;
        let imu_from_cabin = cairn_geometry::kinematics::mount_pose(&model.geometry.imu)
            .rotation
            .inverse();
        Self {
            model,
            world_from_imu: None,
            imu_from_cabin,
            gyro_bias: Vector3::zeros(),
            last_imu_ns: None,
            first_heading: None,
            position: None,
            heading_innovation2: 0.0,
            position_nis: 1.0,
            joints: JointHistory::bounded(history_seconds, params.max_history_entries),
            history: VecDeque::new(),
            timeline: Timeline::default(),
            clock_restarts: 0,
            params,
        }
    }

    pub fn params(&self) -> &EstimatorParams {
        &self.params
    }

    /// How often a persistent jump in time has restarted the estimate's timeline.
    pub fn clock_restarts(&self) -> u64 {
        self.clock_restarts
    }

    /// Checks that a reading's stamp is on the estimate's timeline, and restarts the timeline
    /// once a jump has held for `clock_reset_after_s`.
    fn admit(&mut self, what: &'static str, stamp_ns: u64) -> Result<(), InputError> {
        let max_jump_ns = seconds_to_ns(self.params.max_time_jump_s);
        match self
            .timeline
            .admit(stamp_ns, max_jump_ns, seconds_to_ns(self.params.clock_reset_after_s))
        {
            Admit::Accept => Ok(()),
            Admit::Refuse { latest_ns } => Err(InputError::TimeJump {
                what,
                stamp_ns,
                latest_ns,
                max_jump_s: self.params.max_time_jump_s,
            }),
            Admit::Restart => {
                tracing::warn!("{what}: the readings' clock jumped and stayed; the estimate restarts on it");
                self.restart_time(stamp_ns);
                Ok(())
            }
        }
    }

    /// Forgets every stamp, keeping what the machine is (attitude, position, velocity, bias).
    fn restart_time(&mut self, stamp_ns: u64) {
        self.last_imu_ns = None;
        self.history.clear();
        if let Some(position) = &mut self.position {
            position.last_fix_ns = stamp_ns;
        }
        self.joints.restart();
        self.clock_restarts += 1;
    }

    /// Whether a scan's stamp is on the estimate's timeline (scans never move it).
    pub fn check_stamp(&self, what: &'static str, stamp_ns: u64) -> Result<(), InputError> {
        match self.timeline.latest_ns {
            Some(latest_ns) if stamp_ns.abs_diff(latest_ns) > seconds_to_ns(self.params.max_time_jump_s) => {
                Err(InputError::TimeJump {
                    what,
                    stamp_ns,
                    latest_ns,
                    max_jump_s: self.params.max_time_jump_s,
                })
            }
            _ => Ok(()),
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
        check_imu(sample, &self.params)?;
        self.admit("imu", stamp_ns)?;
        if let Some(previous_ns) = self.last_imu_ns.filter(|last| stamp_ns <= *last) {
            return Err(InputError::OutOfOrder {
                what: "imu",
                stamp_ns,
                previous_ns,
            });
        }
        let accel = Vector3::from(sample.linear_acceleration);
        let omega = Vector3::from(sample.angular_velocity);
        let Some(q) = self.world_from_imu else {
            // Start level to gravity, facing the first GNSS heading.
            let Some(heading) = self.first_heading else {
                return Ok(());
            };
            if accel.norm() < 1.0 {
                return Err(InputError::NoGravity { norm: accel.norm() });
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
        let dt = self
            .last_imu_ns
            .map(|last| stamp_ns.saturating_sub(last) as f64 / 1e9)
            .unwrap_or(0.0);
        self.last_imu_ns = Some(stamp_ns);
        if dt > 1.0 {
            // A gap this long: integrate nothing across it, let the corrections catch up.
            self.record(stamp_ns);
            return Ok(());
        }
        // Mahony: the error between measured and predicted up, in the IMU frame.
        let mut correction = Vector3::zeros();
        let mut gyro_bias = self.gyro_bias;
        let g = accel.norm();
        if (g - 9.81).abs() < 1.5 {
            let predicted_up = q.inverse() * Vector3::z();
            let error = (accel / g).cross(&predicted_up);
            correction += self.params.tilt_gain * error;
            gyro_bias -= self.params.tilt_bias_gain * error * dt;
        }
        let rate = omega - gyro_bias + correction;
        let next = q * UnitQuaternion::from_scaled_axis(rate * dt);
        if !next.coords.iter().chain(gyro_bias.iter()).all(|v| v.is_finite()) {
            return Err(InputError::Diverged);
        }
        self.gyro_bias = gyro_bias;
        self.world_from_imu = Some(next);
        self.record(stamp_ns);
        Ok(())
    }

    pub fn gnss(&mut self, stamp_ns: u64, fix: &GnssFix) -> Result<(), InputError> {
        check_gnss(fix, &self.params)?;
        self.admit("gnss", stamp_ns)?;
        if let Some(previous_ns) = self
            .position
            .as_ref()
            .map(|p| p.last_fix_ns)
            .filter(|last| stamp_ns < *last)
        {
            return Err(InputError::OutOfOrder {
                what: "gnss",
                stamp_ns,
                previous_ns,
            });
        }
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
                self.position = Some(Position {
                    axes: [
                        Axis::new(origin.x, var[0]),
                        Axis::new(origin.y, var[1]),
                        Axis::new(origin.z, var[2]),
                    ],
                    last_fix_ns: stamp_ns,
                });
            }
            Some(Position { axes, last_fix_ns }) => {
                let dt = stamp_ns.saturating_sub(*last_fix_ns) as f64 / 1e9;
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
                *last_fix_ns = stamp_ns;
            }
        }
        Ok(())
    }

    pub fn joint_states(&mut self, stamp_ns: u64, state: &JointState) -> Result<(), InputError> {
        check_joint_state(state)?;
        self.admit("joint_states", stamp_ns)?;
        Ok(self.joints.push(stamp_ns, state)?)
    }

    fn record(&mut self, stamp_ns: u64) {
        if let Some(pose) = self.cabin_now(stamp_ns) {
            self.history.push_back((stamp_ns, pose));
            self.trim(stamp_ns);
        }
    }

    fn trim(&mut self, now_ns: u64) {
        let keep_ns = seconds_to_ns(self.params.history_seconds);
        while self.history.len() > 1
            && (self.history.len() > self.params.max_history_entries
                || self
                    .history
                    .front()
                    .is_some_and(|(t, _)| now_ns.saturating_sub(*t) > keep_ns))
        {
            self.history.pop_front();
        }
    }

    /// The cabin's pose predicted to `stamp_ns` from the current filter state.
    fn cabin_now(&self, stamp_ns: u64) -> Option<Isometry3<f64>> {
        let rotation = self.cabin_rotation()?;
        let Position { axes, last_fix_ns } = self.position.as_ref()?;
        let dt = (stamp_ns as f64 - *last_fix_ns as f64) / 1e9;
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
            .map(|p| p.axes.each_ref().map(|a| a.p[(0, 0)].max(0.0).sqrt()))
            .unwrap_or([f64::INFINITY; 3]);
        // The filter averages about 2/gain headings; tilt, corrected by gravity at every
        // sample, is given a fixed small σ.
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
        self.model
            .world_from_chassis(&state.world_from_cabin, state.joints.cabin_yaw)
    }

    /// Every frame of the machine at `state`.
    pub fn poses(&self, state: &StateAt) -> MachinePoses {
        self.model.forward(&self.world_from_chassis(state), &state.joints)
    }
}

fn seconds_to_ns(seconds: f64) -> u64 {
    (seconds * 1e9) as u64
}

/// How far beyond its ends a history is held.
const HOLD_NS: u64 = 500_000_000;

/// Linear interpolation in a time-ordered history; the ends are held (up to `HOLD_NS` beyond).
fn interpolate<T: Clone>(history: &VecDeque<(u64, T)>, t_ns: u64, blend: impl Fn(&T, &T, f64) -> T) -> Option<T> {
    let (first, last) = (history.front()?, history.back()?);
    if t_ns <= first.0 {
        return (first.0 - t_ns <= HOLD_NS).then(|| first.1.clone());
    }
    if t_ns >= last.0 {
        return (t_ns - last.0 <= HOLD_NS).then(|| last.1.clone());
    }
    let i = history.partition_point(|(s, _)| *s <= t_ns);
    let (a, b) = (&history[i - 1], &history[i]);
    let s = (t_ns - a.0) as f64 / (b.0 - a.0).max(1) as f64;
    Some(blend(&a.1, &b.1, s))
}
