//! Mapping: GNSS/IMU state estimate, LiDAR SLAM map, segmentation, stone detection, pose refinement.
//!
//! The library holds the algorithms, the node (`cairn serve mapping`) is a thin shell around it.

pub mod node;
