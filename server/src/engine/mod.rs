//! Object sessions, registration and query: the only place that knows the pipeline order.
//!
//! [`Sa6dEngine`] implements the service's [`contract::PoseEngine`] with [`ObjectModel`] as its
//! model. Stages: [`register`] (segments → adaptation → fusion → crops), [`query`] (identify →
//! [`rpm`] → [`initial_pose`] → [`refine`] with [`score`]); [`crops`] and [`select`] are shared
//! helpers, [`nets`] the networks' interface.

pub mod appearance;
pub mod confidence;
pub mod contract;
pub mod crops;
pub mod cut;
pub mod finish;
pub mod initial_pose;
pub mod many;
pub mod model;
pub mod nets;
pub mod polish;
pub mod query;
pub mod refine;
pub mod register;
pub mod rpm;
pub mod sa6d;
pub mod score;
pub mod select;
pub mod settings;
pub mod track;
pub mod verify;

#[cfg(test)]
pub(crate) mod testutil;

pub use model::ObjectModel;
pub use query::{Ablation, QueryConfig};
pub use sa6d::{EngineConfig, Sa6dEngine};
pub use select::RefSelect;

#[cfg(test)]
mod tests;
