//! Site simulator: the digital twin of the excavator, its stones and sensors, behind the
//! machine's wire interface (`cairn serve sim`). Only the simulator knows the truth of the twin.

pub mod export;
pub mod lidar;
pub mod lockstep;
pub mod machine;
pub mod node;
pub mod scripted;
pub mod sensors;
pub mod stones;
pub mod terrain;
pub mod twin;
pub mod world;
