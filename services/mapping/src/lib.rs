//! Mapping: GNSS/IMU state estimate, LiDAR SLAM map, segmentation, stone detection, pose refinement.
//!
//! The library holds the algorithms (the generic ones are in `cairn-geometry`); the node
//! (`cairn serve mapping`) is a thin shell around `Pipeline::feed` and `MapProducer`.

pub mod carve;
pub mod dense;
pub mod detect;
pub mod estimator;
pub mod evaluate;
pub mod node;
pub mod pipeline;
pub mod refine;
pub mod slam;

pub use pipeline::{
    Counters, Fed, Input, MachineStep, MapProducer, MapProducts, MapSnapshot, Pipeline, PipelineError, PoseUpdate,
    ScanOutcome,
};
