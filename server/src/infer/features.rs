//! Dense XFeat features for one image: padding in, cropping and post-processing out, plus the
//! sampling helpers (descriptor at a pixel) and keypoint extraction the vision code builds on.
//!
//! Pixel coordinates have pixel centres at integers; the 1/8 cell `j` covers pixels `8j..8j+8`,
//! so its centre is at `8j + 3.5` and a pixel `x` sits at cell coordinate `(x − 3.5) / 8`.

use image::RgbImage;

use super::backend::{
    Tensor, XfeatOutput, DESCRIPTOR_DIM, KEYPOINT_CHANNELS, XFEAT_MULTIPLE, XFEAT_STRIDE,
};
use super::service::{Inference, Pending};
use crate::{Error, Result};

/// XFeat's detection threshold on the keypoint heatmap.
pub const HEATMAP_THRESHOLD: f32 = 0.05;

/// XFeat's heads for one image, cropped back to the image and made ready to sample.
#[derive(Clone, Debug)]
pub struct FeatureMap {
    /// Image width in pixels.
    pub width: usize,
    /// Image height in pixels.
    pub height: usize,
    /// Cells per row at 1/8 resolution, `ceil(width / 8)`.
    pub width8: usize,
    /// Cell rows at 1/8 resolution, `ceil(height / 8)`.
    pub height8: usize,
    /// `height8 × width8 × 64`, channel-last, each cell L2-normalised.
    pub descriptors: Vec<f32>,
    /// `height × width` keypoint probability per pixel (softmax without the dustbin, unshuffled).
    pub heatmap: Vec<f32>,
    /// `height8 × width8` reliability per cell, in [0, 1].
    pub reliability: Vec<f32>,
}

/// A detected keypoint with its score and sampled descriptor.
#[derive(Clone, Debug, PartialEq)]
pub struct Keypoint {
    /// Column, pixels.
    pub x: f32,
    /// Row, pixels.
    pub y: f32,
    /// Heatmap × reliability, as XFeat ranks its detections.
    pub score: f32,
    /// Unit-length 64-D descriptor at the keypoint.
    pub descriptor: [f32; DESCRIPTOR_DIM],
}

/// A prepared XFeat input: the padded tensor and the size of the image inside it.
pub struct XfeatInput {
    /// `[1, 3, Hp, Wp]`, RGB in [0, 1], Hp and Wp multiples of 32.
    pub tensor: Tensor,
    /// Original width in pixels.
    pub width: usize,
    /// Original height in pixels.
    pub height: usize,
}

/// Turns an image into XFeat's input, replicating the last row and column to reach multiples
/// of 32 (replication keeps XFeat's instance normalisation close to the unpadded statistics).
pub fn xfeat_input(rgb: &RgbImage) -> Result<XfeatInput> {
    let (width, height) = (rgb.width() as usize, rgb.height() as usize);
    if width == 0 || height == 0 {
        return Err(Error::invalid(
            "rgb",
            format!("image is {width}×{height}, needs at least one pixel"),
        ));
    }
    let wp = width.div_ceil(XFEAT_MULTIPLE) * XFEAT_MULTIPLE;
    let hp = height.div_ceil(XFEAT_MULTIPLE) * XFEAT_MULTIPLE;
    let plane = wp * hp;
    let mut data = vec![0.0f32; 3 * plane];
    let raw = rgb.as_raw();
    for y in 0..hp {
        let sy = y.min(height - 1);
        for x in 0..wp {
            let sx = x.min(width - 1);
            let p = &raw[(sy * width + sx) * 3..][..3];
            for c in 0..3 {
                data[c * plane + y * wp + x] = p[c] as f32 / 255.0;
            }
        }
    }
    Ok(XfeatInput {
        tensor: Tensor::new(vec![1, 3, hp, wp], data)?,
        width,
        height,
    })
}

impl FeatureMap {
    /// Post-processes batch item `index` of `out` for an image of `width × height` that was
    /// padded to the network input: normalises descriptors, unshuffles the heatmap, crops.
    pub fn from_xfeat(
        out: &XfeatOutput,
        index: usize,
        width: usize,
        height: usize,
    ) -> Result<Self> {
        let [n, _, h8p, w8p] = out.descriptors.nchw("descriptors")?;
        let (width8, height8) = (width.div_ceil(XFEAT_STRIDE), height.div_ceil(XFEAT_STRIDE));
        if index >= n || width8 > w8p || height8 > h8p {
            return Err(Error::invalid(
                "xfeat output",
                format!(
                    "item {index} of {width}×{height} does not fit a [{n}, _, {h8p}, {w8p}] output"
                ),
            ));
        }
        out.check_against([n, 3, h8p * XFEAT_STRIDE, w8p * XFEAT_STRIDE])?;
        let cells = h8p * w8p;
        let desc =
            &out.descriptors.data()[index * DESCRIPTOR_DIM * cells..][..DESCRIPTOR_DIM * cells];
        let logits = &out.keypoint_logits.data()[index * KEYPOINT_CHANNELS * cells..]
            [..KEYPOINT_CHANNELS * cells];
        let rel = &out.reliability.data()[index * cells..][..cells];

        let mut descriptors = vec![0.0f32; height8 * width8 * DESCRIPTOR_DIM];
        let mut reliability = vec![0.0f32; height8 * width8];
        let mut heatmap = vec![0.0f32; height * width];
        let mut probs = [0.0f32; KEYPOINT_CHANNELS];
        for y in 0..height8 {
            for x in 0..width8 {
                let cell = y * w8p + x;
                let out_cell = y * width8 + x;
                let d = &mut descriptors[out_cell * DESCRIPTOR_DIM..][..DESCRIPTOR_DIM];
                for (c, v) in d.iter_mut().enumerate() {
                    *v = desc[c * cells + cell];
                }
                normalise(d);
                reliability[out_cell] = rel[cell];

                let mut max = f32::NEG_INFINITY;
                for (c, p) in probs.iter_mut().enumerate() {
                    *p = logits[c * cells + cell];
                    max = max.max(*p);
                }
                let mut sum = 0.0f32;
                for p in probs.iter_mut() {
                    *p = (*p - max).exp();
                    sum += *p;
                }
                // Channel c is the sub-pixel (c / 8, c % 8) of the cell, as XFeat's unshuffle.
                for (c, p) in probs[..KEYPOINT_CHANNELS - 1].iter().enumerate() {
                    let (py, px) = (y * XFEAT_STRIDE + c / 8, x * XFEAT_STRIDE + c % 8);
                    if py < height && px < width {
                        heatmap[py * width + px] = p / sum;
                    }
                }
            }
        }
        Ok(Self {
            width,
            height,
            width8,
            height8,
            descriptors,
            heatmap,
            reliability,
        })
    }

    /// The unit descriptor of cell `(x8, y8)`.
    pub fn cell_descriptor(&self, x8: usize, y8: usize) -> &[f32] {
        &self.descriptors[(y8 * self.width8 + x8) * DESCRIPTOR_DIM..][..DESCRIPTOR_DIM]
    }

    /// The descriptor at a full-resolution pixel position, bilinear in the 1/8 grid and
    /// renormalised; `None` outside the image or for a non-finite position.
    pub fn descriptor_at(&self, x: f32, y: f32) -> Option<[f32; DESCRIPTOR_DIM]> {
        let taps = self.taps(x, y)?;
        let mut out = [0.0f32; DESCRIPTOR_DIM];
        for (x8, y8, w) in taps {
            for (o, d) in out.iter_mut().zip(self.cell_descriptor(x8, y8)) {
                *o += w * d;
            }
        }
        normalise(&mut out);
        Some(out)
    }

    /// The reliability at a full-resolution pixel position, bilinear in the 1/8 grid.
    pub fn reliability_at(&self, x: f32, y: f32) -> Option<f32> {
        let taps = self.taps(x, y)?;
        Some(
            taps.iter()
                .map(|&(x8, y8, w)| w * self.reliability[y8 * self.width8 + x8])
                .sum(),
        )
    }

    /// The heatmap value of pixel `(x, y)`.
    pub fn heatmap_at(&self, x: usize, y: usize) -> f32 {
        self.heatmap[y * self.width + x]
    }

    /// Bilinear taps (cell x, cell y, weight) for a pixel position; clamps at the grid border.
    fn taps(&self, x: f32, y: f32) -> Option<[(usize, usize, f32); 4]> {
        if !(x.is_finite() && y.is_finite())
            || x < -0.5
            || y < -0.5
            || x > self.width as f32 - 0.5
            || y > self.height as f32 - 0.5
        {
            return None;
        }
        let s = XFEAT_STRIDE as f32;
        let gx = ((x - (s - 1.0) / 2.0) / s).clamp(0.0, (self.width8 - 1) as f32);
        let gy = ((y - (s - 1.0) / 2.0) / s).clamp(0.0, (self.height8 - 1) as f32);
        let (x0, y0) = (gx.floor() as usize, gy.floor() as usize);
        let (x1, y1) = (
            (x0 + 1).min(self.width8 - 1),
            (y0 + 1).min(self.height8 - 1),
        );
        let (fx, fy) = (gx - x0 as f32, gy - y0 as f32);
        Some([
            (x0, y0, (1.0 - fx) * (1.0 - fy)),
            (x1, y0, fx * (1.0 - fy)),
            (x0, y1, (1.0 - fx) * fy),
            (x1, y1, fx * fy),
        ])
    }
}

/// XFeat's detector: local maxima of the heatmap within `nms_radius_px` (a square window)
/// above [`HEATMAP_THRESHOLD`], scored by heatmap × reliability, best `max_count` first.
/// Ties on a plateau keep only the best-ranked pixel within the radius.
pub fn keypoints(map: &FeatureMap, max_count: usize, nms_radius_px: usize) -> Vec<Keypoint> {
    let (w, h) = (map.width, map.height);
    if max_count == 0 || w == 0 || h == 0 {
        return Vec::new();
    }
    let local_max = max_filter(&map.heatmap, w, h, nms_radius_px);
    let mut candidates: Vec<(f32, usize)> = Vec::new();
    for (i, (&v, &m)) in map.heatmap.iter().zip(&local_max).enumerate() {
        if v >= HEATMAP_THRESHOLD && v >= m {
            let (x, y) = ((i % w) as f32, (i / w) as f32);
            let rel = map.reliability_at(x, y).unwrap_or(0.0);
            candidates.push((v * rel, i));
        }
    }
    candidates.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
    let mut kept = vec![false; w * h];
    let r = nms_radius_px;
    let mut out = Vec::with_capacity(max_count.min(candidates.len()));
    for (score, i) in candidates {
        let (px, py) = (i % w, i / w);
        let taken = (py.saturating_sub(r)..(py + r + 1).min(h))
            .any(|y| (px.saturating_sub(r)..(px + r + 1).min(w)).any(|x| kept[y * w + x]));
        if taken {
            continue;
        }
        kept[i] = true;
        let (x, y) = (px as f32, py as f32);
        if let Some(descriptor) = map.descriptor_at(x, y) {
            out.push(Keypoint {
                x,
                y,
                score,
                descriptor,
            });
        }
        if out.len() == max_count {
            break;
        }
    }
    out
}

/// Separable square max filter of radius `r` (window `2r + 1`).
fn max_filter(values: &[f32], w: usize, h: usize, r: usize) -> Vec<f32> {
    let mut rows = vec![0.0f32; w * h];
    for y in 0..h {
        let row = &values[y * w..][..w];
        for x in 0..w {
            rows[y * w + x] = row[x.saturating_sub(r)..(x + r + 1).min(w)]
                .iter()
                .copied()
                .fold(f32::NEG_INFINITY, f32::max);
        }
    }
    let mut out = vec![0.0f32; w * h];
    for y in 0..h {
        for x in 0..w {
            out[y * w + x] = (y.saturating_sub(r)..(y + r + 1).min(h))
                .map(|yy| rows[yy * w + x])
                .fold(f32::NEG_INFINITY, f32::max);
        }
    }
    out
}

/// Scales `v` to unit length (left as is when it is all zeros).
pub(crate) fn normalise(v: &mut [f32]) {
    let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if norm > 1e-12 {
        v.iter_mut().for_each(|x| *x /= norm);
    }
}

impl Inference {
    /// Dense XFeat features of one image of any size (padded to multiples of 32, cropped back).
    pub fn dense_features(&self, rgb: &RgbImage) -> Result<FeatureMap> {
        let input = xfeat_input(rgb)?;
        let shape = input.tensor.nchw("image")?;
        let out = self.run_xfeat(input.tensor)?;
        out.check_against(shape)?;
        FeatureMap::from_xfeat(&out, 0, input.width, input.height)
    }

    /// Dense features of several images (any sizes), in order. The next image is prepared
    /// while the previous one runs; at most two are queued at a time.
    pub fn dense_features_all(&self, images: &[RgbImage]) -> Result<Vec<FeatureMap>> {
        let finish = |(pending, shape, w, h): (Pending<XfeatOutput>, [usize; 4], usize, usize)| {
            let out = pending.wait()?;
            out.check_against(shape)?;
            FeatureMap::from_xfeat(&out, 0, w, h)
        };
        let mut out = Vec::with_capacity(images.len());
        let mut in_flight = std::collections::VecDeque::new();
        for rgb in images {
            let input = xfeat_input(rgb)?;
            let shape = input.tensor.nchw("image")?;
            let pending = self.submit_xfeat(input.tensor)?;
            in_flight.push_back((pending, shape, input.width, input.height));
            if in_flight.len() == 2 {
                out.push(finish(in_flight.pop_front().expect("two in flight"))?);
            }
        }
        for item in in_flight {
            out.push(finish(item)?);
        }
        Ok(out)
    }
}
