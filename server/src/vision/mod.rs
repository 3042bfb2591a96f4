//! Segmentation, online self-adaptation, crops and embeddings.
//!
//! `segment` is the class-agnostic base segmentor φ; `features` builds the frozen per-cell
//! features; `adapt` adapts a small head per object with InfoNCE and yields a serialisable
//! [`adapt::AdaptedState`]; `identify` picks the target segment of a query frame.

pub mod adapt;
pub mod features;
pub mod identify;
pub mod segment;

pub use adapt::{AdaptConfig, AdaptedState, Reference};
pub use features::{colour_geometry_features, FeatureGrid, SegmentCells};
pub use identify::{identify, identify_with, Identification, IdentifyOptions};
pub use segment::{GeometricSegmentor, Segmentation, Segmentor, SegmentorConfig};
