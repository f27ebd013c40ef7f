//! Grasp and motion planner: grasps valid at pick and place, IK, trajectories.
//!
//! The library holds the algorithms, the node (`cairn serve grasp-planner`) is a thin shell around it.

pub mod flip;
pub mod grasp;
pub mod node;
pub mod plan;
pub mod scene;
pub mod station;
pub mod trajectory;
