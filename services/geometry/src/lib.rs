//! Pure geometry for every service: transforms now; point clouds, k-d trees, ICP, RANSAC,
//! clustering, meshes and mass properties as the services' issues need them. No zenoh here.

pub mod convert;

pub use convert::GeometryError;
