//! Accuracy evaluation as in the paper: ADD / ADD-S, ADD-0.1d, ADD-0.3d, rotation and
//! translation error over targets with visib_fract ≥ 0.1 (missing estimates count as wrong),
//! markdown tables, the accuracy-versus-references plot and overlay pictures.
//!
//! - [`protocol::evaluate`]: estimates (BOP CSV rows) × dataset → per-target results.
//! - [`report`]: per-object table, mean line, family means, accuracy vs references.
//! - [`plot`]: PNG line plots; [`overlay`]: boxes and masks drawn on frames.
//! - [`metrics`]: the distance functions themselves.
//! - [`confidence`]: whether the reported confidence separates right from wrong answers.

pub mod confidence;
pub mod metrics;
pub mod overlay;
pub mod plot;
pub mod protocol;
pub mod report;

pub use protocol::{evaluate, EvalOptions, TargetResult};
