//! Object sessions, registration and query: the only place that knows the pipeline order.

pub mod contract;
pub mod crops;
pub mod score;
pub mod select;
