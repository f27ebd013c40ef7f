//! FPFH descriptors and global registration of a model in a cluttered scene (in progress).
