//! Object sessions, registration and query: the only place that knows the pipeline order.

pub mod contract;
pub mod crops;
pub mod initial_pose;
pub mod model;
pub mod nets;
pub mod refine;
pub mod rpm;
pub mod score;
pub mod select;

#[cfg(test)]
pub(crate) mod testutil;
