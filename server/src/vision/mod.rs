//! Segmentation, online self-adaptation, crops and embeddings.
