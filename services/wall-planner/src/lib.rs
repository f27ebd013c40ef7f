//! Wall planner: the next stone and its pose for a double-faced dry-stone wall (the excavator
//! wall paper's section 3.3), checked by physics.
//!
//! The library holds the algorithm behind one entry point, [`plan_next`], shared by the node
//! (`cairn serve wall-planner`), the tests and the benchmark.

pub mod as_built;
pub mod check;
pub mod design;
pub mod input;
pub mod node;
pub mod physics;
pub mod plan;
pub mod seats;
pub mod stability;
pub mod surface;

pub use check::check_placement;
pub use design::{Face, Wall, design_from_site};
pub use plan::{MachineReach, PlanError, plan_next};
