//! Coarse global registration of a known model (a scanned stone) in a cluttered scene, with no
//! initial guess, one stage per file:
//!
//! - `fpfh`: FPFH descriptors (Rusu, Blodow & Beetz, ICRA 2009);
//! - `prepare`: a cloud averaged into voxels, with PCA normals, keypoints and their features;
//! - `matching`: model features matched to their nearest scene features;
//! - `consistency`: the pairwise-consistency graph of those matches (the test of PCL's
//!   `GeometricConsistencyGrouping`) and groups grown from consistent triples;
//! - `hypotheses`: the groups' poses, told apart, ranked and scored against the scene;
//! - `refine`: a short ICP of each hypothesis (the crate's one ICP step, [`crate::icp`]);
//! - `global`: the entry point [`register_global`], its [`GlobalParams`] and errors.
//!
//! It is the coarse stage only: a fine ICP is expected to follow.

mod consistency;
mod fpfh;
mod global;
mod hypotheses;
mod matching;
mod prepare;
mod refine;
#[cfg(test)]
mod test_scenes;

pub use fpfh::{Fpfh, fpfh_features};
pub use global::{GlobalError, GlobalMatch, GlobalParams, register_global};

use nalgebra::Point3;

/// Coordinates beyond this (metres) are refused: with lengths of at least 1 mm (`GlobalParams`'
/// check), the hash grid's integer voxel keys stay far from overflow, and no site is 100 km across.
const MAX_COORDINATE: f64 = 1.0e5;
/// Cosine of the largest angle between a model normal and the scene normal under it for the two
/// to count as the same surface (about 37°: noisy scene normals, faceted model normals).
const NORMAL_AGREEMENT: f64 = 0.8;

/// Whether every coordinate of `p` is finite and within `MAX_COORDINATE`.
fn in_range(p: &Point3<f64>) -> bool {
    p.iter().all(|c| c.is_finite() && c.abs() < MAX_COORDINATE)
}
