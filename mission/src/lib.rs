//! Mission sequencer: drives map → scan → plan → grasp → place → refine, with a durable journal.
//! The `cairn` command line that runs every process is the workspace's root package.

pub mod cycle;
pub mod execute;
pub mod intent;
pub mod inventory;
pub mod journal;
pub mod look;
pub mod node;
pub mod operator;
pub mod refining;
pub mod rpc;
pub mod sequencer;
pub mod staging;
pub mod survey;
pub mod wall_check;
