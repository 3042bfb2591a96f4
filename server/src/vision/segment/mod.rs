//! Class-agnostic RGB-D segmentation (the base segmentor φ of SA6D), behind a trait so a trained
//! model can replace the geometric default later.
//!
//! The default [`GeometricSegmentor`] needs no training. At half resolution it smooths depth,
//! estimates normals, removes the support plane (seeded RANSAC), grows regions that stop
//! at depth steps (relative to z) and at concave creases between surfaces, lets colour edges
//! lower those thresholds to split touching objects, merges or drops small and flying
//! segments, fills depth holes from their neighbours, joins the parts of compound objects (a
//! part resting on another above the support plane) and the inside of a hollow object seen
//! through its opening, gives support-band pixels that do not face along the plane normal
//! back to the segment they continue (flagged in
//! [`Segmentation::band_px`], kept out of [`Segmentation::geometry_mask`]), and upsamples the
//! labels to full resolution with a depth-guided choice at boundaries.

pub mod affinity;
mod band;
mod border;
mod grow;
mod join;
pub mod learned;
mod merge;
mod plane;

pub use learned::{LearnedSegmentor, PairScorer};
pub use plane::Plane;

use crate::error::{Error, Result};
use crate::frame::RgbdFrame;
use serde::{Deserialize, Serialize};

/// Label of pixels that belong to no segment (support plane, background behind it, holes).
pub const NO_SEGMENT: u32 = 0;

/// Summary of one segment, so callers can filter and rank segments without scanning the labels.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SegmentStats {
    /// Segment id, the value used in [`Segmentation::labels`] (1-based).
    pub id: u32,
    /// Number of full-resolution pixels.
    pub pixel_count: u32,
    /// Bounding box `[x, y, width, height]` in full-resolution pixels.
    pub bbox: [u32; 4],
    /// Centroid in pixels `(u, v)`.
    pub centroid_px: [f32; 2],
    /// Median-free mean depth of the segment's valid pixels, mm (0 when it has none).
    pub mean_depth_mm: f32,
    /// Visible surface area seen face-on, mm² (pixel count × (z/f)² at the mean depth): how big
    /// the segment is in the world, whatever its distance; 0 when unknown (no depth or camera).
    #[serde(default)]
    pub area_mm2: f32,
}

/// The output of a segmentor: one label per full-resolution pixel plus per-segment statistics.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Segmentation {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Row-major labels, `width * height`; [`NO_SEGMENT`] or a segment id `1..=segments.len()`.
    pub labels: Vec<u32>,
    /// Segment `id` is at index `id - 1`.
    pub segments: Vec<SegmentStats>,
    /// The removed support plane in camera coordinates (mm), when one was found.
    pub support_plane: Option<Plane>,
    /// One flag per full-resolution pixel (row-major): the pixel was given back to its segment
    /// from the support plane's band (`SegmentorConfig::band_reclaim_cos`). Such pixels belong
    /// to the segment's mask but may be table, so clouds are built from
    /// [`Segmentation::geometry_mask`] without them. Empty: no pixel came from the band.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub band_px: Vec<bool>,
}

impl Segmentation {
    /// Builds a segmentation from a label image, computing the statistics and renumbering ids
    /// densely (first appearance in scan order) so that `segments[id - 1]` always holds.
    pub fn from_labels(
        width: u32,
        height: u32,
        labels: Vec<u32>,
        depth_mm: Option<&[f32]>,
        support_plane: Option<Plane>,
    ) -> Result<Self> {
        let n = width as usize * height as usize;
        if labels.len() != n {
            return Err(Error::invalid(
                "labels",
                format!(
                    "has {} values, expected {width}×{height} = {n}",
                    labels.len()
                ),
            ));
        }
        if let Some(d) = depth_mm {
            if d.len() != n {
                return Err(Error::invalid(
                    "depth_mm",
                    format!("has {} values, expected {n}", d.len()),
                ));
            }
        }
        let mut labels = labels;
        let mut remap = std::collections::HashMap::new();
        for l in labels.iter_mut() {
            if *l != NO_SEGMENT {
                let next = remap.len() as u32 + 1;
                *l = *remap.entry(*l).or_insert(next);
            }
        }
        struct Acc {
            count: u32,
            min: [u32; 2],
            max: [u32; 2],
            sum_px: [f64; 2],
            sum_z: f64,
            n_z: u32,
        }
        let mut acc: Vec<Acc> = (0..remap.len())
            .map(|_| Acc {
                count: 0,
                min: [u32::MAX; 2],
                max: [0; 2],
                sum_px: [0.0; 2],
                sum_z: 0.0,
                n_z: 0,
            })
            .collect();
        for (i, &l) in labels.iter().enumerate() {
            if l == NO_SEGMENT {
                continue;
            }
            let (u, v) = ((i % width as usize) as u32, (i / width as usize) as u32);
            let a = &mut acc[l as usize - 1];
            a.count += 1;
            a.min = [a.min[0].min(u), a.min[1].min(v)];
            a.max = [a.max[0].max(u), a.max[1].max(v)];
            a.sum_px[0] += u as f64;
            a.sum_px[1] += v as f64;
            if let Some(d) = depth_mm {
                if d[i] > 0.0 {
                    a.sum_z += d[i] as f64;
                    a.n_z += 1;
                }
            }
        }
        let segments = acc
            .iter()
            .enumerate()
            .map(|(k, a)| SegmentStats {
                id: k as u32 + 1,
                pixel_count: a.count,
                bbox: [
                    a.min[0],
                    a.min[1],
                    a.max[0] - a.min[0] + 1,
                    a.max[1] - a.min[1] + 1,
                ],
                centroid_px: [
                    (a.sum_px[0] / a.count as f64) as f32,
                    (a.sum_px[1] / a.count as f64) as f32,
                ],
                mean_depth_mm: if a.n_z > 0 {
                    (a.sum_z / a.n_z as f64) as f32
                } else {
                    0.0
                },
                area_mm2: 0.0,
            })
            .collect();
        Ok(Self {
            width,
            height,
            labels,
            segments,
            support_plane,
            band_px: Vec::new(),
        })
    }

    /// Marks the pixels that came from the support band ([`Segmentation::band_px`]); an empty
    /// vector marks none.
    pub fn with_band_px(mut self, band_px: Vec<bool>) -> Result<Self> {
        if !band_px.is_empty() && band_px.len() != self.labels.len() {
            return Err(Error::invalid(
                "band_px",
                format!(
                    "has {} flags, expected {}",
                    band_px.len(),
                    self.labels.len()
                ),
            ));
        }
        self.band_px = band_px;
        Ok(self)
    }

    /// Whether pixel `i` (row-major) came from the support band.
    pub fn is_band_px(&self, i: usize) -> bool {
        self.band_px.get(i).copied().unwrap_or(false)
    }

    /// The pixels of segment `id` whose depth describes the object: its mask without the pixels
    /// given back from the support band (which may be table). Clouds (registration, fusion,
    /// keypoint lifting) use this; IoU and identification use [`Segmentation::mask`].
    pub fn geometry_mask(&self, id: u32) -> Vec<bool> {
        self.without_band(&self.mask(id))
    }

    /// The labels with every band pixel set to [`NO_SEGMENT`]: segment ids by pixel for
    /// geometric consumers (cross-view target selection); borrowed when no pixel is flagged.
    pub fn geometry_labels(&self) -> std::borrow::Cow<'_, [u32]> {
        if self.band_px.len() != self.labels.len() || !self.band_px.iter().any(|&b| b) {
            return std::borrow::Cow::Borrowed(&self.labels);
        }
        std::borrow::Cow::Owned(
            self.labels
                .iter()
                .zip(&self.band_px)
                .map(|(&l, &b)| if b { NO_SEGMENT } else { l })
                .collect(),
        )
    }

    /// Any full-resolution mask (e.g. a union of segments) without the band pixels; a mask of
    /// another size comes back unchanged (it does not describe this segmentation's pixels).
    pub fn without_band(&self, mask: &[bool]) -> Vec<bool> {
        if self.band_px.len() != mask.len() {
            return mask.to_vec();
        }
        mask.iter()
            .zip(&self.band_px)
            .map(|(&m, &b)| m && !b)
            .collect()
    }

    /// Fills [`SegmentStats::area_mm2`] from the camera's focal lengths.
    pub fn set_metric_areas(&mut self, intrinsics: &crate::math::Intrinsics) {
        let f2 = (intrinsics.fx * intrinsics.fy) as f32;
        if f2.is_finite() && f2 > 0.0 {
            for s in &mut self.segments {
                s.area_mm2 = s.pixel_count as f32 * s.mean_depth_mm * s.mean_depth_mm / f2;
            }
        }
    }

    /// The label at pixel (u, v); [`NO_SEGMENT`] outside the image.
    pub fn label_at(&self, u: i64, v: i64) -> u32 {
        if u < 0 || v < 0 || u >= self.width as i64 || v >= self.height as i64 {
            return NO_SEGMENT;
        }
        self.labels[v as usize * self.width as usize + u as usize]
    }

    /// The segment that contains pixel (u, v), or failing that the one nearest to it within
    /// `radius_px` (the projected centre of an object can fall on a depth hole or a thin gap).
    pub fn segment_near(&self, u: f64, v: f64, radius_px: u32) -> Option<u32> {
        if !u.is_finite() || !v.is_finite() {
            return None;
        }
        let (cu, cv) = (u.round() as i64, v.round() as i64);
        let direct = self.label_at(cu, cv);
        if direct != NO_SEGMENT {
            return Some(direct);
        }
        let r = radius_px as i64;
        let mut best: Option<(i64, u32)> = None;
        for dv in -r..=r {
            for du in -r..=r {
                let d2 = du * du + dv * dv;
                if d2 > r * r {
                    continue;
                }
                let l = self.label_at(cu + du, cv + dv);
                if l != NO_SEGMENT && best.is_none_or(|(b, _)| d2 < b) {
                    best = Some((d2, l));
                }
            }
        }
        best.map(|(_, l)| l)
    }

    /// A boolean mask of one segment at full resolution (row-major).
    pub fn mask(&self, id: u32) -> Vec<bool> {
        self.labels
            .iter()
            .map(|&l| l == id && id != NO_SEGMENT)
            .collect()
    }

    /// Intersection-over-union of segment `id` with a full-resolution mask.
    pub fn iou_with(&self, id: u32, mask: &[bool]) -> Result<f64> {
        if mask.len() != self.labels.len() {
            return Err(Error::invalid(
                "mask",
                format!("has {} values, expected {}", mask.len(), self.labels.len()),
            ));
        }
        let (mut inter, mut uni) = (0u64, 0u64);
        for (&l, &m) in self.labels.iter().zip(mask) {
            let s = l == id && id != NO_SEGMENT;
            inter += (s && m) as u64;
            uni += (s || m) as u64;
        }
        Ok(if uni == 0 {
            0.0
        } else {
            inter as f64 / uni as f64
        })
    }

    /// IoU of the best-matching segment for a mask, with that segment's id (0 when none overlaps).
    pub fn best_iou(&self, mask: &[bool]) -> Result<(u32, f64)> {
        if mask.len() != self.labels.len() {
            return Err(Error::invalid(
                "mask",
                format!("has {} values, expected {}", mask.len(), self.labels.len()),
            ));
        }
        let n = self.segments.len() + 1;
        let mut inter = vec![0u64; n];
        let mut mask_px = 0u64;
        for (&l, &m) in self.labels.iter().zip(mask) {
            if m {
                mask_px += 1;
                inter[l as usize] += 1;
            }
        }
        let mut best = (NO_SEGMENT, 0.0);
        for s in &self.segments {
            let i = inter[s.id as usize];
            if i == 0 {
                continue;
            }
            let iou = i as f64 / (mask_px + s.pixel_count as u64 - i) as f64;
            if iou > best.1 {
                best = (s.id, iou);
            }
        }
        Ok(best)
    }
}

/// Splits an RGB-D frame into class-agnostic candidate segments.
pub trait Segmentor: Send + Sync {
    /// Segments `frame`.
    fn segment(&self, frame: &RgbdFrame) -> Result<Segmentation>;
}

/// Thresholds of [`GeometricSegmentor`]. The defaults are the segmentor's; experiments change
/// them through the engine's settings file (`segment`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
#[non_exhaustive]
pub struct SegmentorConfig {
    /// RANSAC iterations for the support plane.
    pub(crate) plane_iterations: u32,
    /// Plane inlier distance: `max(plane_min_dist_mm, plane_rel_dist * z)`.
    pub(crate) plane_min_dist_mm: f32,
    /// Relative part of the plane inlier distance.
    pub(crate) plane_rel_dist: f32,
    /// Smallest share of valid pixels the plane must explain to be removed.
    pub(crate) plane_min_share: f32,
    /// Plane hypotheses lose this many inliers per sample point clearly behind them (more
    /// than three inlier distances on the far side), so a large face near the camera does not
    /// win over the table it stands on (0 = most inliers alone).
    pub(crate) plane_behind_weight: f32,
    /// Depth step between neighbours that separates regions, relative to z.
    pub(crate) depth_step_rel: f32,
    /// Concavity (crease depth over chord length) above which a pixel is a crease.
    pub(crate) concavity: f32,
    /// Colour difference (CIE76 ΔE) marking an appearance edge.
    pub(crate) colour_edge_delta_e: f32,
    /// Factor (< 1) applied to the depth and concavity thresholds across appearance edges.
    pub(crate) appearance_factor: f32,
    /// Segments smaller than this many full-resolution pixels are merged or dropped.
    pub(crate) min_segment_px: u32,
    /// Part joining: a segment whose lowest points are this much higher (mm above the support
    /// plane) than those of a depth-continuous neighbour rests on it and joins it.
    pub(crate) attach_drop_mm: f32,
    /// Part joining: the continuous border must be at least this share of the shorter
    /// perimeter (0 turns part joining off).
    pub(crate) attach_min_share: f32,
    /// Enclosure joining: a segment seen through an opening of another (its border at least
    /// this share behind that one, similar colour, within the front one's size behind it)
    /// joins it, as a mug's inside joins its outside (0 turns it off).
    pub(crate) enclose_min_share: f32,
    /// Enclosure joining: largest difference (ΔE) of the two segments' mean colours.
    pub(crate) enclose_max_colour_de: f32,
    /// Enclosure joining: smallest hollowness (median row sagitta / chord, > 0 = the middle lies
    /// further away than the ends) of the segment behind, as the inside of a cup seen over its
    /// rim; an occluded object shows its convex or flat outside. 0 = no such test.
    pub(crate) enclose_min_hollow: f32,
    /// Support band: a pixel removed with the support plane (within its inlier distance, on
    /// the camera's side) whose normal makes |cos| below this with the plane normal, and that
    /// continues an object segment without a depth step, is given back to that segment (an
    /// object's lowest centimetre, a marker lying on the table), after every merge, and flagged
    /// so that clouds leave it out ([`Segmentation::geometry_mask`]: many of those pixels are
    /// table). 0 turns it off; 0.7 is about 45°.
    pub(crate) band_reclaim_cos: f32,
    /// RNG seed of the plane RANSAC.
    pub(crate) seed: u64,
}

impl Default for SegmentorConfig {
    fn default() -> Self {
        Self {
            plane_iterations: 300,
            plane_min_dist_mm: 6.0,
            plane_rel_dist: 0.012,
            plane_min_share: 0.1,
            plane_behind_weight: 4.0,
            depth_step_rel: 0.02,
            concavity: 0.12,
            colour_edge_delta_e: 22.0,
            appearance_factor: 0.4,
            min_segment_px: 400,
            attach_drop_mm: 10.0,
            attach_min_share: 0.05,
            enclose_min_share: 0.05,
            enclose_max_colour_de: 25.0,
            enclose_min_hollow: 0.1,
            band_reclaim_cos: 0.7,
            seed: 7,
        }
    }
}

/// The default training-free RGB-D segmentor (see the module docs).
#[derive(Debug, Clone, Default)]
pub struct GeometricSegmentor {
    /// Thresholds and seed.
    pub config: SegmentorConfig,
}

impl GeometricSegmentor {
    /// A segmentor with the given thresholds.
    pub fn new(config: SegmentorConfig) -> Self {
        Self { config }
    }
}

impl Segmentor for GeometricSegmentor {
    fn segment(&self, frame: &RgbdFrame) -> Result<Segmentation> {
        let (w, h) = (frame.width(), frame.height());
        if w < 8 || h < 8 {
            return Err(Error::invalid(
                "frame",
                format!("{w}×{h} is too small to segment (need at least 8×8)"),
            ));
        }
        let half = grow::HalfRes::from_frame(frame);
        let plane = plane::fit_support_plane(&half, &self.config);
        let (mut labels_half, mut role) = grow::grow_regions(&half, plane.as_ref(), &self.config);
        merge::merge_small(&half, &mut labels_half, &self.config);
        merge::fill_holes(&half, &mut labels_half, &role, &self.config);
        if let Some(p) = &plane {
            merge::merge_attached(&half, &mut labels_half, &p.plane, &self.config);
        }
        join::join_enclosed(&half, &mut labels_half, &self.config);
        // Fragments that only the fill created stay as they are; a second merge drops slivers.
        merge::merge_small(&half, &mut labels_half, &self.config);
        finish(frame, &half, plane, labels_half, &mut role, &self.config)
    }
}

/// The steps after grouping that every segmentor shares: support-band pixels go back to the
/// segment they continue (last, so every grouping decision is the same as with re-claim off),
/// labels go to full resolution, statistics and metric areas are filled in.
fn finish(
    frame: &RgbdFrame,
    half: &grow::HalfRes,
    plane: Option<plane::SupportPlane>,
    mut labels_half: Vec<u32>,
    role: &mut [grow::Role],
    config: &SegmentorConfig,
) -> Result<Segmentation> {
    let band_half = match &plane {
        Some(p) => band::reclaim_band(half, p, &mut labels_half, role, config),
        None => Vec::new(),
    };
    let (labels, band_px) = merge::upsample(frame, half, &labels_half, &band_half);
    let plane_mm = plane.map(|p| p.plane);
    let (w, h) = (frame.width(), frame.height());
    let mut seg = Segmentation::from_labels(w, h, labels, Some(&frame.depth_mm.data), plane_mm)?
        .with_band_px(band_px)?;
    seg.set_metric_areas(&frame.intrinsics);
    tracing::trace!(segments = seg.segments.len(), "segmented frame");
    Ok(seg)
}

#[cfg(test)]
mod tests;
#[cfg(test)]
mod tests_learned;
#[cfg(test)]
mod tests_parts;
