//! Pure geometry for every service: transforms, the machine model's kinematics, meshes and
//! their mass properties; point clouds, k-d trees, ICP, RANSAC and clustering as the services'
//! issues need them. No zenoh here.

pub mod angle;
pub mod convert;
pub mod fit;
pub mod grid;
pub mod grip;
pub mod icp;
pub mod inverse;
pub mod joint_history;
pub mod kinematics;
pub mod machine_limits;
pub mod mesh;
pub mod mesh_io;
pub mod polygon;
pub mod raster;
pub mod registration;
pub mod segment;
pub mod stats;
pub mod voxel_map;
pub mod wall;

pub use convert::GeometryError;
pub use kinematics::{Joints, MachineModel, MachinePoses};
pub use mesh::{MassProps, Mesh, MeshError};
