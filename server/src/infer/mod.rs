//! The inference `Backend` trait and the ONNX Runtime backend on its own thread.
//!
//! Other modules call [`Inference::start`] once with an [`InferConfig`], keep the (cloneable)
//! handle, and use [`Inference::dense_features`] and [`Inference::embed_crops`]; both block the
//! calling thread until the inference thread answers, and fail fast with `Overloaded` when its
//! queue is full.

mod affinity;
mod backend;
mod config;
mod embed;
mod features;
mod manifest;
mod ort_backend;
mod service;

#[cfg(test)]
mod fake;
#[cfg(test)]
mod tests;

pub use affinity::{OrtPairScorer, SEGMENT_AFFINITY_ONNX};
pub use backend::{
    Backend, Tensor, XfeatOutput, DESCRIPTOR_DIM, EMBEDDING_DIM, EMBED_INPUT_SIDE,
    KEYPOINT_CHANNELS, XFEAT_MULTIPLE, XFEAT_STRIDE,
};
pub use config::{
    default_cache_dir, default_intra_threads, models_dir, workspace_root, InferConfig,
    MAX_EMBED_BATCH, SETUP_COMMAND,
};
pub use embed::{embed_input, embeddings_from, Embedding};
pub use features::{keypoints, xfeat_input, FeatureMap, Keypoint, XfeatInput, HEATMAP_THRESHOLD};
pub use manifest::{current_platform, sha256_file, ManifestEntry, ModelManifest};
pub use ort_backend::{warm_up, OrtBackend};
pub use service::{Inference, Pending, WarmUp};
