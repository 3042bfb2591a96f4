//! Shared helpers of the black-box tests (booting the real server on port 0, fixtures).
//!
//! The tests are generic over `PoseEngine`; until the SA6D engine (issue #6) lands they run on
//! [`engine::CentroidTestEngine`], a deterministic test double that still works on the pixels.

pub mod engine;
pub mod fixtures;
pub mod generated;
pub mod harness;
pub mod postgres;
