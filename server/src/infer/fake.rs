//! A deterministic, cheap stand-in for ONNX Runtime, for unit tests of the queue, padding and
//! batching logic only (never built outside `cfg(test)`).

use std::sync::mpsc::{Receiver, SyncSender};
use std::sync::{Arc, Mutex};

use super::backend::{
    Backend, Tensor, XfeatOutput, DESCRIPTOR_DIM, EMBEDDING_DIM, KEYPOINT_CHANNELS,
};
use crate::Result;

/// Makes outputs from cell means of the input so tests can tell inputs apart; optionally
/// blocks on a gate so tests can hold the thread busy.
#[derive(Default)]
pub struct FakeBackend {
    /// When set: each run first announces itself on `.0`, then waits for a token on `.1`.
    pub gate: Option<(SyncSender<()>, Receiver<()>)>,
    /// Batch sizes the EfficientNet stand-in saw, in order.
    pub embed_batches: Arc<Mutex<Vec<usize>>>,
}

impl FakeBackend {
    fn pass_gate(&self) {
        if let Some((started, release)) = &self.gate {
            let _ = started.send(());
            let _ = release.recv();
        }
    }
}

impl Backend for FakeBackend {
    fn xfeat(&mut self, image: &Tensor) -> Result<XfeatOutput> {
        self.pass_gate();
        let [n, _, h, w] = image.nchw("image")?;
        let (h8, w8) = (h / 8, w / 8);
        let plane = h * w;
        let mut desc = vec![0.0f32; n * DESCRIPTOR_DIM * h8 * w8];
        let mut logits = vec![0.0f32; n * KEYPOINT_CHANNELS * h8 * w8];
        let mut rel = vec![0.0f32; n * h8 * w8];
        for b in 0..n {
            let red = &image.data()[b * 3 * plane..][..plane];
            for y in 0..h8 {
                for x in 0..w8 {
                    let mut mean = 0.0;
                    for dy in 0..8 {
                        for dx in 0..8 {
                            mean += red[(y * 8 + dy) * w + x * 8 + dx];
                        }
                    }
                    mean /= 64.0;
                    let cell = y * w8 + x;
                    for c in 0..DESCRIPTOR_DIM {
                        desc[(b * DESCRIPTOR_DIM + c) * h8 * w8 + cell] =
                            (c as f32 + 1.0) * (1.0 + mean);
                    }
                    // Favour sub-pixel (0, 0) of every cell, more strongly where the cell is bright.
                    logits[(b * KEYPOINT_CHANNELS) * h8 * w8 + cell] = 4.0 * mean;
                    rel[b * h8 * w8 + cell] = mean;
                }
            }
        }
        Ok(XfeatOutput {
            descriptors: Tensor::new(vec![n, DESCRIPTOR_DIM, h8, w8], desc)?,
            keypoint_logits: Tensor::new(vec![n, KEYPOINT_CHANNELS, h8, w8], logits)?,
            reliability: Tensor::new(vec![n, 1, h8, w8], rel)?,
        })
    }

    fn efficientnet(&mut self, batch: &Tensor) -> Result<Tensor> {
        self.pass_gate();
        let [n, c, h, w] = batch.nchw("batch")?;
        self.embed_batches.lock().unwrap().push(n);
        let plane = h * w;
        let mut out = vec![0.0f32; n * EMBEDDING_DIM];
        for i in 0..n {
            let means: Vec<f32> = (0..c)
                .map(|ch| {
                    batch.data()[(i * c + ch) * plane..][..plane]
                        .iter()
                        .sum::<f32>()
                        / plane as f32
                })
                .collect();
            for k in 0..EMBEDDING_DIM {
                out[i * EMBEDDING_DIM + k] = means[k % c] + 1.0 + k as f32 * 1e-3;
            }
        }
        Tensor::new(vec![n, EMBEDDING_DIM], out)
    }

    fn describe(&self) -> String {
        "fake".into()
    }
}
