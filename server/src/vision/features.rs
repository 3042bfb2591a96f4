//! Per-cell pixel features: the frozen input of the adaptation head and an appearance cue for the
//! segmentor. A [`FeatureGrid`] is a dense descriptor map on a regular grid of square cells
//! (channel-last); [`colour_geometry_features`] fills one with colour/geometry statistics.

use crate::error::{Error, Result};
use crate::frame::RgbdFrame;
use rayon::prelude::*;
use std::sync::OnceLock;

/// Dense descriptors on a grid of `cell_px`×`cell_px` pixel cells, row-major, channel-last.
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureGrid {
    /// Cells per row.
    pub width: u32,
    /// Cell rows.
    pub height: u32,
    /// Side of one cell in full-resolution pixels (8 for XFeat).
    pub cell_px: u32,
    /// Channels per cell.
    pub dim: usize,
    /// `width * height * dim` values.
    pub data: Vec<f32>,
}

impl FeatureGrid {
    /// Wraps channel-last data, checking its length and that every value is finite.
    pub fn new(width: u32, height: u32, cell_px: u32, dim: usize, data: Vec<f32>) -> Result<Self> {
        if width == 0 || height == 0 || cell_px == 0 || dim == 0 {
            return Err(Error::invalid(
                "features",
                format!(
                    "sizes must be > 0 (width {width}, height {height}, cell {cell_px}, dim {dim})"
                ),
            ));
        }
        let n = width as usize * height as usize * dim;
        if data.len() != n {
            return Err(Error::invalid(
                "features.data",
                format!(
                    "has {} values, expected {width}×{height}×{dim} = {n}",
                    data.len()
                ),
            ));
        }
        if data.iter().any(|v| !v.is_finite()) {
            return Err(Error::invalid(
                "features.data",
                "contains NaN or infinite values",
            ));
        }
        Ok(Self {
            width,
            height,
            cell_px,
            dim,
            data,
        })
    }

    /// Errors unless the grid covers an image of `w`×`h` pixels (last cells may overhang).
    pub fn check_covers(&self, w: u32, h: u32) -> Result<()> {
        if self.width != w.div_ceil(self.cell_px) || self.height != h.div_ceil(self.cell_px) {
            return Err(Error::invalid(
                "features",
                format!(
                    "grid {}×{} of {} px cells does not cover a {w}×{h} image",
                    self.width, self.height, self.cell_px
                ),
            ));
        }
        Ok(())
    }

    /// Number of cells.
    pub fn cells(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// Cell index of full-resolution pixel (u, v), clamped to the grid.
    #[inline]
    pub fn cell_of_full_px(&self, u: usize, v: usize) -> usize {
        let cx = (u / self.cell_px as usize).min(self.width as usize - 1);
        let cy = (v / self.cell_px as usize).min(self.height as usize - 1);
        cy * self.width as usize + cx
    }

    /// The descriptor of one cell.
    #[inline]
    pub fn descriptor(&self, cell: usize) -> &[f32] {
        &self.data[cell * self.dim..(cell + 1) * self.dim]
    }

    /// Cosine similarity of two cells' descriptors (0 when either is zero).
    pub fn cosine(&self, a: usize, b: usize) -> f32 {
        let (da, db) = (self.descriptor(a), self.descriptor(b));
        let (mut ab, mut aa, mut bb) = (0f32, 0f32, 0f32);
        for (x, y) in da.iter().zip(db) {
            ab += x * y;
            aa += x * x;
            bb += y * y;
        }
        if aa <= 0.0 || bb <= 0.0 {
            0.0
        } else {
            ab / (aa * bb).sqrt()
        }
    }
}

fn srgb_lut() -> &'static [f32; 256] {
    static LUT: OnceLock<[f32; 256]> = OnceLock::new();
    LUT.get_or_init(|| {
        let mut t = [0f32; 256];
        for (i, v) in t.iter_mut().enumerate() {
            let c = i as f32 / 255.0;
            *v = if c <= 0.04045 {
                c / 12.92
            } else {
                ((c + 0.055) / 1.055).powf(2.4)
            };
        }
        t
    })
}

/// Cube root for positive `x` from an exponent-bits guess and two Newton steps (relative error
/// below 1e-6; `f32::cbrt` was a tenth of the per-frame time).
#[inline]
fn fast_cbrt(x: f32) -> f32 {
    let mut y = f32::from_bits(x.to_bits() / 3 + 709_921_077);
    for _ in 0..2 {
        y -= (y * y * y - x) / (3.0 * y * y);
    }
    y
}

/// `atan2(y, x)` within 0.002 rad (odd polynomial on the octant), for hue bins.
#[inline]
fn fast_atan2(y: f32, x: f32) -> f32 {
    use std::f32::consts::{FRAC_PI_2, PI};
    let (ax, ay) = (x.abs(), y.abs());
    let (num, den) = if ax >= ay { (ay, ax) } else { (ax, ay) };
    if den == 0.0 {
        return 0.0;
    }
    let t = num / den;
    let t2 = t * t;
    let mut a = t
        * (0.999_866
            + t2 * (-0.330_299_5 + t2 * (0.180_141 + t2 * (-0.085_133 + t2 * 0.020_835_1))));
    if ay > ax {
        a = FRAC_PI_2 - a;
    }
    if x < 0.0 {
        a = PI - a;
    }
    if y < 0.0 {
        -a
    } else {
        a
    }
}

/// Linear-light sRGB value of an 8-bit channel.
#[inline]
pub(crate) fn srgb_to_linear(c: u8) -> f32 {
    srgb_lut()[c as usize]
}

/// CIE Lab (D65) of a linear-light RGB colour.
#[inline]
pub(crate) fn linear_rgb_to_lab(rgb: [f32; 3]) -> [f32; 3] {
    linear_to_lab(rgb[0], rgb[1], rgb[2])
}

fn lab_f(t: f32) -> f32 {
    if t > 0.008856 {
        fast_cbrt(t)
    } else {
        7.787 * t + 16.0 / 116.0
    }
}

fn linear_to_lab(r: f32, g: f32, b: f32) -> [f32; 3] {
    let x = (0.412_456_4 * r + 0.357_576_1 * g + 0.180_437_5 * b) / 0.950_47;
    let y = 0.212_672_9 * r + 0.715_152_2 * g + 0.072_175 * b;
    let z = (0.019_333_9 * r + 0.119_192 * g + 0.950_304_1 * b) / 1.088_83;
    let (fx, fy, fz) = (lab_f(x), lab_f(y), lab_f(z));
    [116.0 * fy - 16.0, 500.0 * (fx - fy), 200.0 * (fy - fz)]
}

/// CIE Lab (D65) of an sRGB colour given as 0–255 floats (averages allowed).
pub fn rgb_to_lab(rgb: [f32; 3]) -> [f32; 3] {
    let lin = |c: f32| {
        let c = (c / 255.0).clamp(0.0, 1.0);
        if c <= 0.04045 {
            c / 12.92
        } else {
            ((c + 0.055) / 1.055).powf(2.4)
        }
    };
    linear_to_lab(lin(rgb[0]), lin(rgb[1]), lin(rgb[2]))
}

/// Channels of [`colour_geometry_features`].
pub const COLOUR_GEOMETRY_DIM: usize = 16;
const HUE_BINS: usize = 8;

/// Hand-made frozen features per cell, needing no model: Lab mean and spread, a chroma-weighted
/// hue histogram, lightness-gradient energy and relative depth roughness ([`COLOUR_GEOMETRY_DIM`]
/// channels, each of order 1).
pub fn colour_geometry_features(frame: &RgbdFrame, cell_px: u32) -> Result<FeatureGrid> {
    if cell_px == 0 {
        return Err(Error::invalid("cell_px", "must be > 0"));
    }
    let (w, h) = (frame.width() as usize, frame.height() as usize);
    let (gw, gh) = (w.div_ceil(cell_px as usize), h.div_ceil(cell_px as usize));
    let lut = srgb_lut();
    let rgb = frame.rgb.as_raw();
    let depth = &frame.depth_mm.data;
    let c = cell_px as usize;
    let mut data = vec![0f32; gw * gh * COLOUR_GEOMETRY_DIM];
    data.par_chunks_mut(gw * COLOUR_GEOMETRY_DIM)
        .enumerate()
        .for_each(|(cy, row)| {
            // Lightness of the cell's rows, reused for the gradient; one buffer per cell row.
            let mut light = vec![0f32; c * w];
            let mut labs = vec![[0f32; 3]; c * w];
            let rows = (c).min(h - cy * c);
            for dy in 0..rows {
                let v = cy * c + dy;
                for u in 0..w {
                    let j = 3 * (v * w + u);
                    let lab = linear_to_lab(
                        lut[rgb[j] as usize],
                        lut[rgb[j + 1] as usize],
                        lut[rgb[j + 2] as usize],
                    );
                    light[dy * w + u] = lab[0];
                    labs[dy * w + u] = lab;
                }
            }
            for cx in 0..gw {
                let out = &mut row[cx * COLOUR_GEOMETRY_DIM..(cx + 1) * COLOUR_GEOMETRY_DIM];
                let (mut s, mut s2) = ([0f64; 3], [0f64; 3]);
                let mut hist = [0f32; HUE_BINS];
                let (mut grad, mut ng) = (0f32, 0f32);
                let (mut zs, mut zs2, mut nz) = (0f64, 0f64, 0f64);
                let mut n = 0f64;
                for dy in 0..rows {
                    for u in cx * c..((cx + 1) * c).min(w) {
                        let lab = labs[dy * w + u];
                        for k in 0..3 {
                            s[k] += lab[k] as f64;
                            s2[k] += (lab[k] as f64).powi(2);
                        }
                        n += 1.0;
                        let chroma = (lab[1] * lab[1] + lab[2] * lab[2]).sqrt();
                        if chroma > 4.0 {
                            let ang = fast_atan2(lab[2], lab[1]).rem_euclid(std::f32::consts::TAU);
                            let pos = ang / std::f32::consts::TAU * HUE_BINS as f32;
                            let b0 = pos.floor() as usize % HUE_BINS;
                            let f = pos - pos.floor();
                            hist[b0] += chroma * (1.0 - f);
                            hist[(b0 + 1) % HUE_BINS] += chroma * f;
                        }
                        if u + 1 < w && dy + 1 < rows {
                            let l = light[dy * w + u];
                            grad += (light[dy * w + u + 1] - l).abs()
                                + (light[(dy + 1) * w + u] - l).abs();
                            ng += 1.0;
                        }
                        let z = depth[(cy * c + dy) * w + u] as f64;
                        if z > 0.0 {
                            zs += z;
                            zs2 += z * z;
                            nz += 1.0;
                        }
                    }
                }
                let scale = [100.0f64, 60.0, 60.0];
                for k in 0..3 {
                    let m = s[k] / n;
                    out[k] = (m / scale[k]) as f32;
                    out[3 + k] = (((s2[k] / n - m * m).max(0.0)).sqrt() / scale[k] * 3.0) as f32;
                }
                for b in 0..HUE_BINS {
                    out[6 + b] = hist[b] / n as f32 / 40.0;
                }
                out[14] = if ng > 0.0 { grad / ng / 10.0 } else { 0.0 };
                out[15] = if nz > 1.0 {
                    let m = zs / nz;
                    (((zs2 / nz - m * m).max(0.0)).sqrt() / m * 50.0).min(3.0) as f32
                } else {
                    0.0
                };
            }
        });
    FeatureGrid::new(gw as u32, gh as u32, cell_px, COLOUR_GEOMETRY_DIM, data)
}

/// The cells a segment covers with their share of its pixels, so that a segment's
/// representation (the mean of per-pixel head outputs) is a weighted mean over cells.
#[derive(Debug, Clone, PartialEq)]
pub struct SegmentCells {
    /// Segment id in its segmentation.
    pub segment_id: u32,
    /// `(cell index, weight)`; weights sum to 1.
    pub cells: Vec<(u32, f32)>,
    /// The segment's visible area, mm² ([`crate::vision::segment::SegmentStats::area_mm2`];
    /// 0 = unknown).
    pub area_mm2: f32,
}

/// Cell weights of every segment of `seg` on `grid` (index `id - 1`).
pub fn segment_cells(
    seg: &crate::vision::segment::Segmentation,
    grid: &FeatureGrid,
) -> Result<Vec<SegmentCells>> {
    grid.check_covers(seg.width, seg.height)?;
    let n = seg.segments.len();
    let mut counts: Vec<HashMapCounts> = vec![HashMapCounts::default(); n];
    let w = seg.width as usize;
    for (i, &l) in seg.labels.iter().enumerate() {
        if l == 0 {
            continue;
        }
        let cell = grid.cell_of_full_px(i % w, i / w) as u32;
        counts[l as usize - 1].add(cell);
    }
    Ok(counts
        .into_iter()
        .enumerate()
        .map(|(k, c)| {
            let total: u32 = c.items.iter().map(|(_, n)| n).sum();
            SegmentCells {
                segment_id: k as u32 + 1,
                area_mm2: seg.segments[k].area_mm2,
                cells: c
                    .items
                    .into_iter()
                    .map(|(cell, cnt)| (cell, cnt as f32 / total.max(1) as f32))
                    .collect(),
            }
        })
        .collect())
}

/// Cells of the union of segments `ids` (index `id - 1` into `cells`), each weighted by its
/// pixel share, with the summed area: one object the segmentor split into parts is
/// represented as a whole. The union takes the first id; unknown ids are skipped.
pub fn union_cells(
    seg: &crate::vision::segment::Segmentation,
    cells: &[SegmentCells],
    ids: &[u32],
) -> SegmentCells {
    let known: Vec<u32> = ids
        .iter()
        .copied()
        .filter(|&id| id >= 1 && (id as usize) <= seg.segments.len().min(cells.len()))
        .collect();
    let px = |id: u32| seg.segments[id as usize - 1].pixel_count as f32;
    let total: f32 = known.iter().map(|&id| px(id)).sum::<f32>().max(1.0);
    let mut out = Vec::new();
    let mut area_mm2 = 0.0;
    for &id in &known {
        let share = px(id) / total;
        out.extend(
            cells[id as usize - 1]
                .cells
                .iter()
                .map(|&(c, w)| (c, w * share)),
        );
        area_mm2 += seg.segments[id as usize - 1].area_mm2;
    }
    SegmentCells {
        segment_id: known.first().copied().unwrap_or(0),
        cells: out,
        area_mm2,
    }
}

/// Per-segment cell counts; pixels arrive in scan order so the last few cells are checked first.
#[derive(Clone, Default)]
struct HashMapCounts {
    items: Vec<(u32, u32)>,
    index: std::collections::HashMap<u32, usize>,
}

impl HashMapCounts {
    fn add(&mut self, cell: u32) {
        if let Some(last) = self.items.last_mut() {
            if last.0 == cell {
                last.1 += 1;
                return;
            }
        }
        match self.index.get(&cell) {
            Some(&k) => self.items[k].1 += 1,
            None => {
                self.index.insert(cell, self.items.len());
                self.items.push((cell, 1));
            }
        }
    }
}

#[cfg(test)]
mod fast_math_tests {
    use super::{fast_atan2, fast_cbrt};

    #[test]
    fn fast_cbrt_and_atan2_match_the_library() {
        for k in 0..2000 {
            let x = 0.008 + k as f32 * 0.0007;
            let (a, b) = (fast_cbrt(x), x.cbrt());
            assert!((a - b).abs() <= 1e-5 * b, "cbrt({x}) {a} vs {b}");
        }
        for k in 0..720 {
            let ang = (k as f32 * 0.5).to_radians() - std::f32::consts::PI + 1e-3;
            let (y, x) = (3.0 * ang.sin(), 3.0 * ang.cos());
            let d = (fast_atan2(y, x) - y.atan2(x)).abs();
            assert!(d < 2e-3, "atan2 at {ang}: off by {d}");
        }
        assert_eq!(fast_atan2(0.0, 0.0), 0.0);
    }
}

#[cfg(test)]
mod union_tests {
    use super::*;
    use crate::vision::segment::Segmentation;

    #[test]
    fn union_cells_weights_parts_by_pixels_and_sums_areas() {
        // 24×8: segment 1 = first 16 columns (two cells), segment 2 = the last cell.
        let (w, h) = (24u32, 8u32);
        let labels: Vec<u32> = (0..w * h).map(|i| if i % w < 16 { 1 } else { 2 }).collect();
        let mut seg = Segmentation::from_labels(w, h, labels, None, None).unwrap();
        seg.segments[0].area_mm2 = 200.0;
        seg.segments[1].area_mm2 = 50.0;
        let grid = FeatureGrid::new(3, 1, 8, 1, vec![0.0, 1.0, 2.0]).unwrap();
        let cells = segment_cells(&seg, &grid).unwrap();
        let u = union_cells(&seg, &cells, &[2, 1, 7]);
        assert_eq!(u.segment_id, 2, "the first known id names the union");
        assert_eq!(u.area_mm2, 250.0);
        let total: f32 = u.cells.iter().map(|c| c.1).sum();
        assert!((total - 1.0).abs() < 1e-5, "{u:?}");
        let w2 = u.cells.iter().find(|c| c.0 == 2).unwrap().1;
        assert!(
            (w2 - 1.0 / 3.0).abs() < 1e-5,
            "segment 2 holds a third of the pixels: {u:?}"
        );
    }
}
