//! The scan motion: hold the stone in front of the cabin's LiDARs and spin it about the tool
//! axis at three tool pitches, so that every side, the far end and the underside face a sensor
//! at some point. The sequencer executes it; this only plans it.

use cairn_geometry::kinematics::{LimitError, check_limits};
use cairn_geometry::{Joints, MachineModel};
use cairn_protocol::messages::{JointTrajectory, TrajectoryPoint};
use cairn_site_config::JointLimit;
use nalgebra::{Isometry3, Point3};

/// From the site file (`cairn_site_config::params`): one definition, validated when it loads.
pub use cairn_site_config::params::MotionParams;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MotionError {
    #[error("the scan station is out of the arm's reach at tool pitch {pitch_deg:.0}°")]
    OutOfReach { pitch_deg: f64 },
    #[error("the scan motion would break a joint limit")]
    Limit(#[from] LimitError),
    #[error("joint {joint} has no speed or acceleration limit in the site file")]
    NoSpeedLimit { joint: &'static str },
}

/// The share of a joint's `max_accel` the motion's velocity changes at its points use.
const ACCEL_SHARE: f64 = 0.9;

/// Timed waypoints (s from the start, joints) from `start`, every segment at the pace of its
/// slowest joint, slowed where a velocity change at a point would need more than 90 % of a
/// joint's `max_accel`. The cabin does not slew and the gripper keeps its opening.
pub fn scan_motion(
    model: &MachineModel,
    limits: &[JointLimit],
    start: &Joints,
    params: &MotionParams,
) -> Result<Vec<(f64, Joints)>, MotionError> {
    let limit = |name: &'static str, of: fn(&JointLimit) -> f64| {
        limits
            .iter()
            .find(|l| l.name == name)
            .map(of)
            .filter(|s| s.is_finite() && *s > 0.0)
            .ok_or(MotionError::NoSpeedLimit { joint: name })
    };
    let speeds: Vec<f64> = Joints::NAMES
        .iter()
        .map(|name| limit(name, |l| l.max_speed))
        .collect::<Result<_, _>>()?;
    let accels: Vec<f64> = Joints::NAMES
        .iter()
        .map(|name| limit(name, |l| l.max_accel))
        .collect::<Result<_, _>>()?;
    // The station turns with the cabin: plan in a chassis frame turned to the current yaw.
    let chassis = Isometry3::rotation(nalgebra::Vector3::z() * start.cabin_yaw);
    let cabin = model.geometry.chassis_from_cabin;
    let [x, y, z] = params.cabin_from_stone;
    let target = chassis * Point3::new(cabin[0] + x, cabin[1] + y, cabin[2] + z);
    let pose = |pitch: f64, spin: f64| -> Result<Joints, MotionError> {
        let mut j = model
            .reach(&chassis, &target, pitch, spin, start.gripper)
            .ok_or(MotionError::OutOfReach {
                pitch_deg: pitch.to_degrees(),
            })?;
        j.cabin_yaw = start.cabin_yaw;
        check_limits(&j, limits)?;
        Ok(j)
    };
    let mut waypoints = vec![(0.0, *start)];
    // The previous segment's duration and joint velocities: the machine refuses a velocity
    // change at a point that does not fit within the shorter segment beside it at max_accel.
    let mut previous: (f64, [f64; 6]) = (f64::INFINITY, [0.0; 6]);
    let mut push = |to: Joints| {
        let (t, from) = *waypoints.last().unwrap_or(&(0.0, *start));
        let (from, to_a) = (from.to_array(), to.to_array());
        let mut duration = from
            .iter()
            .zip(to_a)
            .zip(&speeds)
            .map(|((a, b), s)| (b - a).abs() / (s * params.speed_fraction))
            .fold(0.5, f64::max);
        let fits = |duration: f64| {
            (0..6).all(|j| {
                let v = (to_a[j] - from[j]) / duration;
                let room = ACCEL_SHARE * accels[j];
                // Into this segment, and out of it to rest should it be the last.
                (v - previous.1[j]).abs() <= room * duration.min(previous.0) && v.abs() <= room * duration
            })
        };
        for _ in 0..64 {
            if fits(duration) {
                break;
            }
            duration *= 1.1;
        }
        previous = (duration, std::array::from_fn(|j| (to_a[j] - from[j]) / duration));
        waypoints.push((t + duration, to));
    };
    let mut spin = -params.spin_half_range;
    for pitch in &params.pitches {
        push(pose(*pitch, spin)?);
        spin = -spin;
        // The spin in pieces, so a sequencer that resamples between waypoints keeps the tool
        // point in place.
        let steps = 12;
        for k in 1..=steps {
            let s = -spin + (2.0 * spin) * k as f64 / steps as f64;
            push(pose(*pitch, s)?);
        }
    }
    Ok(waypoints)
}

/// The waypoints as the machine interface's trajectory: the arm joints only (the gripper keeps
/// its grip), the start point left out (the arm is there).
pub fn to_trajectory(trajectory_id: u64, waypoints: &[(f64, Joints)]) -> JointTrajectory {
    const ARM: usize = 5;
    JointTrajectory {
        trajectory_id,
        joint_names: Joints::NAMES[..ARM].iter().map(|s| s.to_string()).collect(),
        points: waypoints
            .iter()
            .skip(1)
            .map(|(t, j)| TrajectoryPoint {
                time_from_start: *t,
                positions: j.to_array()[..ARM].to_vec(),
                velocities: Vec::new(),
            })
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cairn_site_config::SiteConfig;

    fn site() -> SiteConfig {
        SiteConfig::embedded_default().unwrap()
    }

    #[test]
    fn the_motion_holds_the_stone_still_in_front_of_the_lidars_and_respects_the_limits() {
        let site = site();
        let model = MachineModel::new(site.machine.clone());
        let start = Joints {
            cabin_yaw: 0.7,
            boom: 0.8,
            stick: -1.8,
            wrist_tilt: -0.57,
            wrist_rotate: 0.0,
            gripper: 0.6,
        };
        let params = MotionParams::default();
        let waypoints = scan_motion(&model, &site.limits.joints, &start, &params).unwrap();
        let chassis = Isometry3::identity();
        let station: Vec<Point3<f64>> = waypoints[1..]
            .iter()
            .map(|(_, j)| model.forward(&chassis, j).world_from_gripper.translation.vector.into())
            .collect();
        for p in &station {
            assert!(
                (p - station[0]).norm() < 1e-6,
                "the tool point moves: {p} against {}",
                station[0]
            );
        }
        let lidar = model.forward(&chassis, &start).world_from_lidar_left.translation.vector;
        let distance = (station[0].coords - lidar).norm();
        assert!(
            (2.0..5.0).contains(&distance),
            "the stone is {distance} m from the LiDAR"
        );
        for pair in waypoints.windows(2) {
            let ((t0, a), (t1, b)) = (pair[0], pair[1]);
            assert!(t1 > t0);
            for ((x, y), name) in a.to_array().iter().zip(b.to_array()).zip(Joints::NAMES) {
                let limit = site
                    .limits
                    .joints
                    .iter()
                    .find(|l| l.name == name)
                    .map(|l| l.max_speed)
                    .unwrap();
                assert!((y - x).abs() / (t1 - t0) <= limit + 1e-9, "{name} too fast");
            }
            assert_eq!(b.cabin_yaw, 0.7);
            assert_eq!(b.gripper, 0.6);
        }
        // Three full spins.
        let turned: f64 = waypoints
            .windows(2)
            .map(|w| (w[1].1.wrist_rotate - w[0].1.wrist_rotate).abs())
            .sum();
        assert!(turned > 3.0 * 2.0 * params.spin_half_range - 1e-6, "{turned}");
        let total = waypoints.last().unwrap().0;
        assert!((15.0..90.0).contains(&total), "{total} s");
    }

    #[test]
    fn an_unreachable_station_is_an_error() {
        let site = site();
        let model = MachineModel::new(site.machine.clone());
        let params = MotionParams {
            cabin_from_stone: [20.0, 0.0, 0.0],
            ..MotionParams::default()
        };
        assert!(matches!(
            scan_motion(&model, &site.limits.joints, &Joints::default(), &params),
            Err(MotionError::OutOfReach { .. })
        ));
    }
}
