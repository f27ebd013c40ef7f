//! Stone scanning in the gripper: points, closed mesh, mass properties, faces, edges, descriptors.
//!
//! The library holds the algorithms, the node (`cairn serve scanning`) is a thin shell around it.

pub mod node;
