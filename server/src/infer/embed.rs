//! Crop embeddings with EfficientNet-Lite0: resize, normalise, batch, L2-normalise.

use image::imageops::FilterType;
use image::RgbImage;

use super::backend::{Tensor, EMBEDDING_DIM, EMBED_INPUT_SIDE};
use super::config::MAX_EMBED_BATCH;
use super::features::normalise;
use super::service::Inference;
use crate::{Error, Result};

/// A unit-length 1280-D crop embedding; cosine similarity is the dot product.
#[derive(Clone, Debug, PartialEq)]
pub struct Embedding(pub Vec<f32>);

impl Embedding {
    /// Cosine similarity with another embedding (both unit length).
    pub fn cosine(&self, other: &Embedding) -> f32 {
        self.0.iter().zip(&other.0).map(|(a, b)| a * b).sum()
    }

    /// The values.
    pub fn as_slice(&self) -> &[f32] {
        &self.0
    }
}

/// Packs crops into EfficientNet's input: each resized to 224×224 (bilinear, skipped when it
/// already is), scaled as (x/255 − 0.5)/0.5 into `[N, 3, 224, 224]`.
pub fn embed_input(crops: &[RgbImage]) -> Result<Tensor> {
    let side = EMBED_INPUT_SIDE;
    let plane = side * side;
    let mut data = vec![0.0f32; crops.len() * 3 * plane];
    for (i, crop) in crops.iter().enumerate() {
        if crop.width() == 0 || crop.height() == 0 {
            return Err(Error::invalid(
                format!("crops[{i}]"),
                format!(
                    "crop is {}×{}, needs at least one pixel",
                    crop.width(),
                    crop.height()
                ),
            ));
        }
        let resized;
        let img = if crop.dimensions() == (side as u32, side as u32) {
            crop
        } else {
            resized = image::imageops::resize(crop, side as u32, side as u32, FilterType::Triangle);
            &resized
        };
        let dst = &mut data[i * 3 * plane..][..3 * plane];
        for (p, px) in img.as_raw().chunks_exact(3).enumerate() {
            for c in 0..3 {
                dst[c * plane + p] = (px[c] as f32 / 255.0 - 0.5) / 0.5;
            }
        }
    }
    Tensor::new(vec![crops.len(), 3, side, side], data)
}

/// Splits `[N, 1280]` backend output into unit-length embeddings.
pub fn embeddings_from(out: &Tensor, expected: usize) -> Result<Vec<Embedding>> {
    if out.shape() != [expected, EMBEDDING_DIM] {
        return Err(Error::Internal(format!(
            "efficientnet output has shape {:?}, expected [{expected}, {EMBEDDING_DIM}]",
            out.shape()
        )));
    }
    Ok(out
        .data()
        .chunks_exact(EMBEDDING_DIM)
        .map(|row| {
            let mut v = row.to_vec();
            normalise(&mut v);
            Embedding(v)
        })
        .collect())
}

impl Inference {
    /// Embeds crops of any size, `batch` at a time (clamped to 1..=32); order is kept. A full
    /// queue fails the whole call with `Overloaded`.
    pub fn embed_crops_batched(&self, crops: &[RgbImage], batch: usize) -> Result<Vec<Embedding>> {
        let batch = batch.clamp(1, MAX_EMBED_BATCH);
        let mut out = Vec::with_capacity(crops.len());
        // Prepare and queue a chunk while the previous one runs; keep at most two in flight so a
        // long list does not take the whole queue.
        let mut pending = std::collections::VecDeque::new();
        for chunk in crops.chunks(batch) {
            let input = embed_input(chunk)?;
            pending.push_back((self.submit_embed(input)?, chunk.len()));
            if pending.len() == 2 {
                let (p, n) = pending.pop_front().expect("two pending");
                out.extend(embeddings_from(&p.wait()?, n)?);
            }
        }
        for (p, n) in pending {
            out.extend(embeddings_from(&p.wait()?, n)?);
        }
        Ok(out)
    }

    /// Embeds crops of any size in batches of the configured size (default 32); order is kept.
    pub fn embed_crops(&self, crops: &[RgbImage]) -> Result<Vec<Embedding>> {
        self.embed_crops_batched(crops, self.embed_batch())
    }
}
