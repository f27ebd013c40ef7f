//! Wall planner: the next stone and its pose for a double-faced wall, towers and block stacks.
//!
//! The library holds the algorithms, the node (`cairn serve wall-planner`) is a thin shell around it.

pub mod node;
