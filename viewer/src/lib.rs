//! The rerun bridge: the only crate that depends on rerun. It subscribes to everything of the
//! site and logs what a person would rather look at than read.
//!
//! Entity paths: `world/map/...`, `world/excavator/...`, `world/inventory/<stone>`,
//! `world/wall/design`, `world/wall/placed/<stone>`, `world/plan/...`, `mission/log`,
//! `metrics/<service>/<name>`. The services' issues extend `Bridge::log` as their data appears.

pub mod bridge;
pub mod node;
pub mod recording;
