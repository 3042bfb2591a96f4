//! Clouds, kd-tree, normals, FPFH, RANSAC, FGR, ICP and fusion; synchronous, no async or protocol types.

pub mod kdtree;
