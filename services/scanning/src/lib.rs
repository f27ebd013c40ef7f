//! Stone scanning in the gripper: the scan motion, returns accumulated in the gripper frame, a
//! closed mesh, and the stone model (mass properties, principal frame, faces, edges,
//! descriptors, convex parts).
//!
//! `Scanner` is the one entry point: the node, the twin test and the benchmark all drive a scan
//! through it, and every check on what the scan saw is inside it. The node
//! (`cairn serve scanning`) is a thin shell around it: subscriptions, rpcs, publication.

pub mod accumulate;
pub mod evaluate;
pub mod import;
pub mod model;
pub mod motion;
pub mod node;
pub mod reconstruct;
pub mod scanner;
pub mod wire;

use cairn_geometry::mesh::Mesh;
use nalgebra::{Point3, Vector3};

pub use accumulate::{AccumulateCounters, AccumulateError, AccumulateParams, Accumulator};
pub use model::{ModelParams, RockDensity, StoneGeometry};
pub use reconstruct::{HalfSpace, ReconstructParams, ReconstructionStats};
pub use scanner::Scanner;

/// From the site file (`cairn_site_config::params`): one definition, validated when it loads.
pub use cairn_site_config::params::ScanningConfig;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ScanError {
    #[error("the start of the scan")]
    Start(#[source] AccumulateError),
    #[error(transparent)]
    Motion(#[from] motion::MotionError),
    #[error("the gripper holds nothing: its opening is {opening:.3} m, at its limit")]
    ShutOrOpen { opening: f64 },
    #[error("the gripper holds nothing: {returns} returns between the jaws in {scans} scans")]
    EmptyGripper { returns: u64, scans: u64 },
    #[error("only {scans} scans arrived with joint states to place them (at least {needed})")]
    TooFewScans { scans: u64, needed: u64 },
    #[error(transparent)]
    Reconstruct(#[from] reconstruct::ReconstructError),
    #[error(transparent)]
    Model(#[from] model::ModelError),
}

/// A stone model from a scan, and how the scan went.
#[derive(Debug, Clone)]
pub struct ScannedStone {
    pub geometry: StoneGeometry,
    pub stats: ReconstructionStats,
    /// The closed mesh as fitted, in the frame of the points (the gripper's).
    pub fitted: Mesh,
}

/// The model from points in the gripper frame (with the ray of each, from its sensor, or none),
/// the jaws' bounds and the rock's density.
pub fn model_from_points(
    points: &[Point3<f64>],
    rays: &[Vector3<f64>],
    bounds: &[HalfSpace],
    density: &RockDensity,
    reconstruct_params: &ReconstructParams,
    model_params: &ModelParams,
) -> Result<ScannedStone, ScanError> {
    let (fitted, stats) = reconstruct::reconstruct(points, rays, bounds, reconstruct_params)?;
    let geometry = model::build(&fitted, density, model_params)?;
    Ok(ScannedStone {
        geometry,
        stats,
        fitted,
    })
}
