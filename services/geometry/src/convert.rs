//! The one boundary between the project's algebra (nalgebra, f64) and the wire (`Pose`) and
//! parry/rapier's glam types (f32). Every conversion goes through here.

use cairn_protocol::messages::Pose;
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GeometryError {
    #[error("{what}: the pose has a non-finite component")]
    NonFinitePose { what: &'static str },
    #[error("{what}: the rotation quaternion has norm {norm}, not 1")]
    NotUnitQuaternion { what: &'static str, norm: f64 },
}

/// Quaternions on the wire may carry rounding from f32 or other tools; beyond this they are
/// refused rather than silently normalised.
const UNIT_TOLERANCE: f64 = 1e-3;

/// A wire pose as an isometry; `what` names it in the error.
pub fn isometry_from_pose(what: &'static str, pose: &Pose) -> Result<Isometry3<f64>, GeometryError> {
    let [x, y, z] = pose.translation;
    let [qx, qy, qz, qw] = pose.rotation_xyzw;
    if ![x, y, z, qx, qy, qz, qw].iter().all(|v| v.is_finite()) {
        return Err(GeometryError::NonFinitePose { what });
    }
    let q = Quaternion::new(qw, qx, qy, qz);
    let norm = q.norm();
    if (norm - 1.0).abs() > UNIT_TOLERANCE {
        return Err(GeometryError::NotUnitQuaternion { what, norm });
    }
    Ok(Isometry3::from_parts(
        Translation3::new(x, y, z),
        UnitQuaternion::from_quaternion(q),
    ))
}

pub fn pose_from_isometry(iso: &Isometry3<f64>) -> Pose {
    let t = iso.translation.vector;
    let q = iso.rotation.quaternion();
    Pose {
        translation: [t.x, t.y, t.z],
        rotation_xyzw: [q.i, q.j, q.k, q.w],
    }
}

/// An isometry as parry/rapier's pose (f32).
pub fn parry_from_isometry(iso: &Isometry3<f64>) -> parry3d::math::Pose {
    let t = iso.translation.vector;
    let q = iso.rotation.quaternion();
    parry3d::math::Pose::from_parts(
        parry3d::math::Vec3::new(t.x as f32, t.y as f32, t.z as f32),
        parry3d::math::Rot3::from_xyzw(q.i as f32, q.j as f32, q.k as f32, q.w as f32),
    )
}

pub fn isometry_from_parry(pose: &parry3d::math::Pose) -> Isometry3<f64> {
    let t = pose.translation;
    let q = pose.rotation;
    Isometry3::from_parts(
        Translation3::new(t.x as f64, t.y as f64, t.z as f64),
        UnitQuaternion::from_quaternion(Quaternion::new(q.w as f64, q.x as f64, q.y as f64, q.z as f64)),
    )
}

/// A z-up grid of heights as a parry heightfield, which is y-up, and the pose that stands it in
/// the z-up frame: `heights` row-major with x fastest (`columns` along x, `rows` along y),
/// samples `cell` apart, the grid's middle at `centre` (x, y). Internal edges are fixed: a body
/// resting across two of the grid's triangles otherwise meets the edge between them as a ridge,
/// and rocks on it for ever.
pub fn z_up_heightfield(
    heights: &[f64],
    columns: usize,
    rows: usize,
    cell: f64,
    centre: [f64; 2],
) -> (parry3d::shape::HeightField, parry3d::math::Pose) {
    use parry3d::math::{Pose as ParryPose, Rot3, Vec3};
    use parry3d::shape::{HeightField, HeightFieldFlags};
    // parry: rows advance along its local z, which the rotation about x maps to -y.
    let mut data = Vec::with_capacity(columns * rows);
    for ix in 0..columns {
        for row in 0..rows {
            let iy = rows - 1 - row;
            data.push(heights[iy * columns + ix] as f32);
        }
    }
    let grid = parry3d::utils::Array2::new(rows, columns, data);
    let scale = Vec3::new(
        (columns.saturating_sub(1) as f64 * cell) as f32,
        1.0,
        (rows.saturating_sub(1) as f64 * cell) as f32,
    );
    let pose = ParryPose::from_parts(
        Vec3::new(centre[0] as f32, centre[1] as f32, 0.0),
        Rot3::from_rotation_x(std::f32::consts::FRAC_PI_2),
    );
    (
        HeightField::with_flags(grid, scale, HeightFieldFlags::FIX_INTERNAL_EDGES),
        pose,
    )
}

#[cfg(test)]
mod tests {
    use nalgebra::{Point3, Vector3};

    use super::*;

    fn sample() -> Isometry3<f64> {
        Isometry3::new(Vector3::new(1.0, -2.0, 0.5), Vector3::new(0.3, -0.2, 1.1))
    }

    #[test]
    fn wire_poses_round_trip() {
        let iso = sample();
        let back = isometry_from_pose("test", &pose_from_isometry(&iso)).unwrap();
        assert!((back.to_homogeneous() - iso.to_homogeneous()).norm() < 1e-12);
    }

    #[test]
    fn parry_poses_move_points_the_same_way() {
        let iso = sample();
        let parry = parry_from_isometry(&iso);
        let p = Point3::new(0.4, 0.1, -0.7);
        let ours = iso * p;
        let theirs = parry.transform_point(parry3d::math::Vec3::new(0.4, 0.1, -0.7));
        assert!(
            (ours.x - theirs.x as f64).abs() < 1e-5
                && (ours.y - theirs.y as f64).abs() < 1e-5
                && (ours.z - theirs.z as f64).abs() < 1e-5
        );
        let back = isometry_from_parry(&parry);
        assert!((back.to_homogeneous() - iso.to_homogeneous()).norm() < 1e-5);
    }

    #[test]
    fn bad_poses_are_refused() {
        let mut pose = pose_from_isometry(&sample());
        pose.rotation_xyzw = [0.0, 0.0, 0.0, 2.0];
        assert!(matches!(
            isometry_from_pose("p", &pose),
            Err(GeometryError::NotUnitQuaternion { .. })
        ));
        pose.translation[0] = f64::NAN;
        assert!(matches!(
            isometry_from_pose("p", &pose),
            Err(GeometryError::NonFinitePose { .. })
        ));
    }
}
