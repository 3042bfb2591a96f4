//! Object sessions, registration and query: the only place that knows the pipeline order.

pub mod contract;
