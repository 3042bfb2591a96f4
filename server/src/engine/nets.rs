//! The two things the pipeline asks of the networks, behind a small trait so the pipeline can be
//! tested with a hand-made stand-in and served by the ONNX models (`infer::Inference`).

use image::RgbImage;

use crate::error::Result;

/// A keypoint in crop pixels with its unit descriptor.
#[derive(Debug, Clone, PartialEq)]
pub struct CropKeypoint {
    /// Column, crop pixels.
    pub x: f32,
    /// Row, crop pixels.
    pub y: f32,
    /// Detector score (higher is better).
    pub score: f32,
    /// Unit-length descriptor.
    pub descriptor: Vec<f32>,
}

/// Crop embeddings and keypoints: what registration stores and the query compares.
pub trait Networks: Send + Sync {
    /// Width of [`Networks::embed`]'s vectors.
    fn embedding_dim(&self) -> usize;
    /// Width of keypoint descriptors.
    fn descriptor_dim(&self) -> usize;
    /// One unit-length embedding per crop (crops are square, any size).
    fn embed(&self, crops: &[RgbImage]) -> Result<Vec<Vec<f32>>>;
    /// Up to `max_count` keypoints of one crop, best first.
    fn keypoints(&self, crop: &RgbImage, max_count: usize) -> Result<Vec<CropKeypoint>>;
    /// `Ok` while the networks can answer; readiness probes follow it.
    fn ready(&self) -> Result<()> {
        Ok(())
    }
    /// The learned segmentor's pair model, when these networks carry one; the engine then
    /// segments with [`LearnedSegmentor`](crate::vision::segment::LearnedSegmentor).
    fn pair_scorer(&self) -> Option<std::sync::Arc<dyn crate::vision::segment::PairScorer>> {
        None
    }
}

/// Cosine of two unit vectors.
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// The ONNX models: EfficientNet-Lite0 embeddings and XFeat keypoints.
impl Networks for crate::infer::Inference {
    fn embedding_dim(&self) -> usize {
        crate::infer::EMBEDDING_DIM
    }

    fn descriptor_dim(&self) -> usize {
        crate::infer::DESCRIPTOR_DIM
    }

    fn embed(&self, crops: &[RgbImage]) -> Result<Vec<Vec<f32>>> {
        Ok(self.embed_crops(crops)?.into_iter().map(|e| e.0).collect())
    }

    fn keypoints(&self, crop: &RgbImage, max_count: usize) -> Result<Vec<CropKeypoint>> {
        let map = self.dense_features(crop)?;
        Ok(crate::infer::keypoints(&map, max_count, 4)
            .into_iter()
            .map(|k| CropKeypoint {
                x: k.x,
                y: k.y,
                score: k.score,
                descriptor: k.descriptor.to_vec(),
            })
            .collect())
    }

    fn pair_scorer(&self) -> Option<std::sync::Arc<dyn crate::vision::segment::PairScorer>> {
        crate::infer::Inference::pair_scorer(self)
    }

    fn ready(&self) -> Result<()> {
        if self.is_ready() {
            Ok(())
        } else {
            Err(crate::error::Error::NotReady(
                "the inference thread stopped".into(),
            ))
        }
    }
}
