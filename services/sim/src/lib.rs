//! Site simulator: the digital twin of the excavator, its stones and sensors, behind the machine's wire interface.
//!
//! The library holds the algorithms, the node (`cairn serve sim`) is a thin shell around it.

pub mod node;
