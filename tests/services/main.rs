//! The multi-process tests: real `cairn` processes on loopback, observed over zenoh. One test
//! binary rather than one per file, so that the harness and the dependencies are compiled and
//! linked once (each extra binary cost CI a link of zenoh and tokio).

// Test code: an unwrap that fails is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod harness;

mod export;
mod fabric;
mod faults;
mod grasp_planner;
mod mapping;
mod mapping_input;
mod mission;
mod scanning;
mod scanning_input;
mod sim;
mod wall_planner;
