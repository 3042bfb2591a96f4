//! Accuracy evaluation as in the paper: the protocol that decides what is registered and queried,
//! ADD / ADD-S, ADD-0.1d, ADD-0.3d, rotation and translation error over targets with
//! visib_fract ≥ 0.1 (missing estimates count as wrong), markdown tables, the
//! accuracy-versus-references plot and overlay pictures.
//!
//! - [`protocol::plan`]: dataset × settings → the references and queries of every object, the one
//!   plan that both the in-process runner ([`runner::run_in_process`], generic over the engine
//!   contract) and the `sa6d` tool's `eval --server` execute.
//! - [`score::evaluate`]: estimates (BOP CSV rows) × dataset → per-target results.
//! - [`report`]: per-object table, mean line, family means, accuracy vs references.
//! - [`plot`]: PNG line plots; [`overlay`]: boxes and masks drawn on frames.
//! - [`metrics`]: the distance functions themselves.
//! - [`canonical`]: the registered canonical cloud against the true model (d̂ error, points off
//!   the surface).
//! - [`confidence`]: whether the reported confidence separates right from wrong answers.
//! - [`stability`]: whether consecutive frames of a video get the same answer.
//! - [`presence`]: whether the engine says so when the object is not in the frame.

pub mod canonical;
pub mod confidence;
pub mod metrics;
pub mod overlay;
pub mod plot;
pub mod presence;
pub mod protocol;
pub mod report;
pub mod runner;
pub mod score;
pub mod stability;
pub mod tracking;

pub use score::{evaluate, EvalOptions, TargetResult};
