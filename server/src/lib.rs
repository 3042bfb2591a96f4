//! sa6d: few-shot 6D pose estimation of novel objects in cluttered RGB-D frames (SA6D, CoRL 2023).
//!
//! Layers, bottom up: `math` and `frame` (shared value types), `geometry` (clouds, registration),
//! `infer` (ONNX models on their own thread), `vision` (segmentation, adaptation, crops),
//! `engine` (the pipeline order), `store` (persistence), `service` (sessions, limits, the server),
//! `api` (gRPC and HTTP edges), `config` (the server's flags).
//! `dataset`, `synth` and `eval` serve benchmarking: BOP I/O, the scene renderer and the metrics.

pub mod api;
pub mod config;
pub mod dataset;
pub mod engine;
pub mod error;
pub mod eval;
pub mod frame;
pub mod geometry;
pub mod infer;
pub mod math;
pub mod service;
pub mod store;
pub mod synth;
pub mod units;
pub mod vision;

pub use error::{Error, Result};
