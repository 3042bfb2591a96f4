//! The synchronous `Backend` seam: what the inference thread needs from a model runtime.
//!
//! Keeping it this small lets the queue, padding and post-processing be unit-tested with a
//! deterministic fake, while the real work runs in [`super::OrtBackend`].

use crate::{Error, Result};

/// Channels of an XFeat descriptor cell.
pub const DESCRIPTOR_DIM: usize = 64;
/// Keypoint logit channels of XFeat: 8×8 sub-pixel positions plus one "no keypoint" dustbin.
pub const KEYPOINT_CHANNELS: usize = 65;
/// XFeat's output stride: every output cell covers 8×8 input pixels.
pub const XFEAT_STRIDE: usize = 8;
/// XFeat inputs must have heights and widths divisible by this.
pub const XFEAT_MULTIPLE: usize = 32;
/// Length of an EfficientNet-Lite0 pooled embedding.
pub const EMBEDDING_DIM: usize = 1280;
/// Side of the square EfficientNet-Lite0 input.
pub const EMBED_INPUT_SIDE: usize = 224;

/// A dense row-major f32 tensor (NCHW for images), the one currency between the typed
/// functions and a backend; it never lets its shape and data length disagree.
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    shape: Vec<usize>,
    data: Vec<f32>,
}

impl Tensor {
    /// Wraps `data` with `shape`, rejecting a length that does not match the shape.
    pub fn new(shape: Vec<usize>, data: Vec<f32>) -> Result<Self> {
        let expected: usize = shape.iter().product();
        if expected != data.len() {
            return Err(Error::invalid(
                "tensor",
                format!(
                    "shape {shape:?} needs {expected} values, got {}",
                    data.len()
                ),
            ));
        }
        Ok(Self { shape, data })
    }

    /// A tensor of zeros, for warm-up inputs and tests.
    pub fn zeros(shape: Vec<usize>) -> Self {
        let n = shape.iter().product();
        Self {
            shape,
            data: vec![0.0; n],
        }
    }

    /// The dimensions, outermost first.
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    /// The values in row-major order.
    pub fn data(&self) -> &[f32] {
        &self.data
    }

    /// Gives the values up without copying.
    pub fn into_data(self) -> Vec<f32> {
        self.data
    }

    /// The shape as `[n, c, h, w]`, or an error naming `field` when the tensor is not 4-D.
    pub fn nchw(&self, field: &str) -> Result<[usize; 4]> {
        match self.shape[..] {
            [n, c, h, w] => Ok([n, c, h, w]),
            _ => Err(Error::invalid(
                field,
                format!("expected a 4-D NCHW tensor, got shape {:?}", self.shape),
            )),
        }
    }
}

/// The three raw XFeat heads for a batch, all at 1/8 of the input resolution.
#[derive(Clone, Debug)]
pub struct XfeatOutput {
    /// `[N, 64, H/8, W/8]`, not normalised.
    pub descriptors: Tensor,
    /// `[N, 65, H/8, W/8]`, pre-softmax; channel 64 is the dustbin.
    pub keypoint_logits: Tensor,
    /// `[N, 1, H/8, W/8]`, in [0, 1].
    pub reliability: Tensor,
}

impl XfeatOutput {
    /// Checks that the heads have the shapes XFeat promises for an input of `input` shape, so a
    /// wrong model file cannot make the post-processing index out of bounds.
    pub fn check_against(&self, input: [usize; 4]) -> Result<()> {
        let [n, _, h, w] = input;
        let (h8, w8) = (h / XFEAT_STRIDE, w / XFEAT_STRIDE);
        let want = [
            ("descriptors", &self.descriptors, DESCRIPTOR_DIM),
            ("keypoint_logits", &self.keypoint_logits, KEYPOINT_CHANNELS),
            ("reliability", &self.reliability, 1),
        ];
        for (name, tensor, c) in want {
            if tensor.shape() != [n, c, h8, w8] {
                return Err(Error::Internal(format!(
                    "xfeat output {name} has shape {:?}, expected {:?}",
                    tensor.shape(),
                    [n, c, h8, w8]
                )));
            }
        }
        Ok(())
    }
}

/// A model runtime owned by one thread: runs XFeat and EfficientNet-Lite0 on prepared batches.
///
/// Synchronous on purpose: the inference thread calls it; nothing async or protocol-shaped
/// crosses this line.
pub trait Backend {
    /// Runs XFeat on `image` (`[N, 3, H, W]`, RGB in [0, 1], H and W multiples of 32).
    fn xfeat(&mut self, image: &Tensor) -> Result<XfeatOutput>;

    /// Runs EfficientNet-Lite0 on `batch` (`[N, 3, 224, 224]`, normalised as (x/255 − 0.5)/0.5)
    /// and returns the pooled `[N, 1280]` embeddings, not normalised.
    fn efficientnet(&mut self, batch: &Tensor) -> Result<Tensor>;

    /// A short description for start-up logs and benchmarks (runtime, thread count).
    fn describe(&self) -> String;
}
