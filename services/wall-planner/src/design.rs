//! The parametric double-faced wall: it lives in `cairn_geometry::wall`, below the services,
//! so that the viewer draws the same wall the planner builds; here under its planner name.

pub use cairn_geometry::wall::*;
