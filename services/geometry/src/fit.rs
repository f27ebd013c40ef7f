//! Least-squares fits shared by the crate's users.

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// The rigid motion taking the first point of each of `pairs` onto the second, least squares
/// (Kabsch/Umeyama without scale: the SVD of the pairs' cross-covariance, with the reflection a
/// degenerate set can give turned back into a rotation). `None` for fewer than 3 pairs or a
/// non-finite result. Collinear points leave the rotation about their line undetermined: the
/// caller rules them out.
pub fn kabsch(pairs: &[(Point3<f64>, Point3<f64>)]) -> Option<Isometry3<f64>> {
    if pairs.len() < 3 {
        return None;
    }
    let n = pairs.len() as f64;
    let ca = pairs.iter().fold(Vector3::zeros(), |s, (a, _)| s + a.coords) / n;
    let cb = pairs.iter().fold(Vector3::zeros(), |s, (_, b)| s + b.coords) / n;
    let h = pairs.iter().fold(Matrix3::zeros(), |h, (a, b)| {
        h + (a.coords - ca) * (b.coords - cb).transpose()
    });
    // The SVD iterates until it converges, which a NaN never does.
    if !h.iter().all(|x| x.is_finite()) {
        return None;
    }
    let svd = h.svd(true, true);
    let (u, v) = (svd.u?, svd.v_t?.transpose());
    // Flip the weakest axis if the best orthogonal fit is a reflection.
    let d = (v * u.transpose()).determinant().signum();
    let r = v * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * u.transpose();
    if !r.iter().all(|x| x.is_finite()) {
        return None;
    }
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    let t = cb - rotation * ca;
    t.iter()
        .all(|x| x.is_finite())
        .then(|| Isometry3::from_parts(Translation3::from(t), rotation))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cloud() -> Vec<Point3<f64>> {
        (0..40)
            .map(|i| {
                let t = i as f64 * 0.37;
                Point3::new(t.sin() * 0.8, (1.7 * t).cos() * 0.5, 0.1 * t - 0.6)
            })
            .collect()
    }

    #[test]
    fn recovers_a_motion_exactly_and_in_least_squares() {
        let truth = Isometry3::new(Vector3::new(3.0, -1.5, 0.4), Vector3::new(0.4, -2.1, 1.2));
        let pairs: Vec<_> = cloud().into_iter().map(|p| (p, truth * p)).collect();
        let found = kabsch(&pairs).unwrap();
        assert!(found.rotation.angle_to(&truth.rotation) < 1e-9);
        assert!((found.translation.vector - truth.translation.vector).norm() < 1e-9);
        // Symmetric noise on the targets moves the fit far less than the noise itself.
        let noisy: Vec<_> = pairs
            .iter()
            .enumerate()
            .map(|(i, (p, q))| {
                let s = if i % 2 == 0 { 0.01 } else { -0.01 };
                (*p, q + Vector3::new(s, -s, s * (i % 3) as f64))
            })
            .collect();
        let found = kabsch(&noisy).unwrap();
        assert!(found.rotation.angle_to(&truth.rotation).to_degrees() < 0.5);
        assert!((found.translation.vector - truth.translation.vector).norm() < 0.01);
    }

    #[test]
    fn a_mirror_image_still_gives_a_rotation() {
        // A planar set matched to its mirror image: the best orthogonal map is the reflection,
        // which the fit must not return.
        let pairs: Vec<_> = cloud()
            .into_iter()
            .map(|p| (Point3::new(p.x, p.y, 0.0), Point3::new(-p.x, p.y, 0.0)))
            .collect();
        let found = kabsch(&pairs).unwrap();
        assert!((found.rotation.to_rotation_matrix().matrix().determinant() - 1.0).abs() < 1e-9);
    }

    #[test]
    fn too_few_or_non_finite_pairs_give_none() {
        let p = Point3::new(1.0, 2.0, 3.0);
        assert!(kabsch(&[]).is_none());
        assert!(kabsch(&[(p, p), (p, p)]).is_none());
        let nan = Point3::new(f64::NAN, 0.0, 0.0);
        assert!(kabsch(&[(p, p), (nan, p), (p, nan), (p, p)]).is_none());
        let huge = Point3::new(1e300, -1e300, 0.0);
        let far = Point3::from(-huge.coords);
        assert!(kabsch(&[(p, huge), (huge, p), (far, p)]).is_none());
    }
}
