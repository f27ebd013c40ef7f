//! What the grasp planner's integration tests share.

use cairn_grasp_planner::grasp::StoneToMove;
use nalgebra::Isometry3;

/// A generated stone to move as a model (its true mesh and mass, a 100 kg/m³ density σ) at
/// `world_from_stone`.
pub fn to_move(shape: &cairn_sim::stones::StoneShape, world_from_stone: Isometry3<f64>) -> StoneToMove {
    StoneToMove {
        id: shape.id.clone(),
        mesh: shape.mesh.clone(),
        mass: shape.mass.mass,
        mass_std_dev: shape.mass.mass * 100.0 / 2700.0,
        inertia: shape.mass.inertia,
        faces: Vec::new(),
        hint_jaw: None,
        from_detection: false,
        seen: Vec::new(),
        world_from_stone,
    }
}
