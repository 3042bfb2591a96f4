//! Clouds, kd-tree, normals, FPFH, RANSAC, FGR, ICP and fusion; synchronous, no async or protocol types.
//!
//! Units are metres throughout (f32 storage, f64 reductions). Transforms are named
//! `target_from_source`: `point_in_target = target_from_source * point_in_source`.

pub mod cloud;
pub mod colored_icp;
pub mod fgr;
pub mod fpfh;
pub mod fusion;
pub mod grid;
pub mod icp;
pub mod kabsch;
pub mod kdtree;
pub mod matching;
pub mod normals;
pub mod pipeline;
pub mod ply;
pub mod ransac;
pub mod render;
pub mod symmetry;
pub mod synthetic;
