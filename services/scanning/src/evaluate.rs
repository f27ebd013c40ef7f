//! A scanned model against the true stone (tests and benchmarks): the figures the scanning
//! issue names.

use cairn_geometry::mesh::{MassProps, Mesh, MeshError, surface_distances};
use nalgebra::Isometry3;

use crate::ScannedStone;

#[derive(Debug, Clone, PartialEq)]
pub struct Accuracy {
    /// |V − V_true| / V_true
    pub volume_error: f64,
    /// (V − V_true) / V_true: positive when the model is too big.
    pub volume_error_signed: f64,
    /// (m − m_true) / m_true: the volume's error and the density's (the model's mass is at
    /// the inventory's nominal density, the true stone's at its own).
    pub mass_error_signed: f64,
    /// (m − m_true) / σ_m: the mass error in the model's own uncertainty.
    pub mass_error_in_std_devs: f64,
    /// m, in the gripper frame
    pub centre_of_mass_error: f64,
    /// Symmetric surface distance (both ways, pooled): 95th percentile, maximum (Hausdorff)
    /// and mean, m.
    pub surface_p95: f64,
    pub hausdorff: f64,
    pub surface_mean: f64,
    /// The true stone's longest extent, m.
    pub size: f64,
}

/// Compares `scanned` (its fitted mesh, in the gripper frame) with the true `mesh` (in the
/// stone's frame, centred on its centre of mass; `mass` at its true density) at
/// `gripper_from_stone`.
pub fn compare(
    scanned: &ScannedStone,
    mesh: &Mesh,
    mass: &MassProps,
    gripper_from_stone: &Isometry3<f64>,
) -> Result<Accuracy, MeshError> {
    let truth = Mesh {
        vertices: mesh.vertices.iter().map(|v| gripper_from_stone * v).collect(),
        triangles: mesh.triangles.clone(),
    };
    let mut distances = surface_distances(&scanned.fitted, &truth, 0.01)?;
    distances.extend(surface_distances(&truth, &scanned.fitted, 0.01)?);
    distances.sort_by(f64::total_cmp);
    let at = |q: f64| {
        distances
            .get(((distances.len() as f64 * q) as usize).min(distances.len().saturating_sub(1)))
            .copied()
            .unwrap_or(f64::NAN)
    };
    let true_com = gripper_from_stone * mass.centre_of_mass;
    let com = scanned.geometry.input_from_stone * scanned.geometry.mass.centre_of_mass;
    let (lo, hi) = mesh.bounds();
    let volume_error_signed = (scanned.geometry.mass.volume - mass.volume) / mass.volume;
    let mass_error = scanned.geometry.mass.mass - mass.mass;
    Ok(Accuracy {
        volume_error: volume_error_signed.abs(),
        volume_error_signed,
        mass_error_signed: mass_error / mass.mass,
        mass_error_in_std_devs: mass_error / scanned.geometry.mass_std_dev,
        centre_of_mass_error: (com - true_com).norm(),
        surface_p95: at(0.95),
        hausdorff: distances.last().copied().unwrap_or(f64::NAN),
        surface_mean: distances.iter().sum::<f64>() / distances.len().max(1) as f64,
        size: (hi - lo).max(),
    })
}
