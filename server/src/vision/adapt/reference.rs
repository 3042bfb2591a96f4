//! A reference frame as the adaptation sees it: its segments' cells and which one is the
//! object (the positive).

use crate::error::{Error, Result};
use crate::math::{Intrinsics, Iso3, Point3};
use crate::vision::features::{segment_cells, union_cells, FeatureGrid, SegmentCells};
use crate::vision::segment::Segmentation;

/// One posed reference frame, prepared for adaptation.
#[derive(Debug, Clone)]
pub struct Reference {
    /// Frozen per-cell features of the frame.
    pub features: FeatureGrid,
    /// Cell weights of each segment of the frame.
    pub segments: Vec<SegmentCells>,
    /// Index into `segments` of the positive; `None` when the centre fell on no segment.
    pub positive: Option<usize>,
    /// Depth of the object centre minus the positive's mean depth, mm (how far the visible
    /// surface lies in front of the centre); an occluder hit by the projected centre lies much
    /// further in front than the object's own surface does in the other references.
    pub centre_gap_mm: Option<f32>,
}

impl Reference {
    /// Builds a reference from its segmentation: the positive is the segment containing the
    /// projection of the object centre (translation of `camera_from_object`, **in mm**, as the
    /// centre-gap check compares it with segment depths in mm), or the nearest segment within
    /// `radius_px` when the centre lands on a hole.
    pub fn from_segmentation(
        seg: &Segmentation,
        features: FeatureGrid,
        camera_from_object: &Iso3,
        intrinsics: &Intrinsics,
        radius_px: u32,
    ) -> Result<Self> {
        let t = camera_from_object.translation.vector;
        if !t.iter().all(|v| v.is_finite()) {
            return Err(Error::invalid(
                "camera_from_object",
                "translation is not finite",
            ));
        }
        let segments = segment_cells(seg, &features)?;
        let positive = intrinsics
            .project(&Point3::from(t))
            .and_then(|(u, v)| seg.segment_near(u, v, radius_px))
            .map(|id| id as usize - 1);
        let centre_gap_mm = positive
            .map(|p| seg.segments[p].mean_depth_mm)
            .filter(|&z| z > 0.0)
            .map(|z| t.z - z);
        Ok(Self {
            features,
            segments,
            positive,
            centre_gap_mm,
        })
    }

    /// The same frame with the union of `segment_ids` as its one positive and every other
    /// segment a negative: the whole object once the references' target segments have been
    /// made consistent (split-off parts added, fused-in neighbours cut), where the centre's
    /// segment was often only a part. `centre_depth_mm` (the object centre's camera z) keeps the
    /// centre-gap check working on the union; an empty `segment_ids` leaves no positive (the
    /// frame then counts neither way).
    pub fn with_positive_segments(
        &self,
        seg: &Segmentation,
        segment_ids: &[u32],
        centre_depth_mm: Option<f32>,
    ) -> Result<Self> {
        if self.segments.len() != seg.segments.len() {
            return Err(Error::invalid(
                "seg",
                format!(
                    "has {} segments, the reference {}",
                    seg.segments.len(),
                    self.segments.len()
                ),
            ));
        }
        if let Some(&bad) = segment_ids
            .iter()
            .find(|&&id| id == 0 || id as usize > seg.segments.len())
        {
            return Err(Error::invalid(
                "segment_ids",
                format!("id {bad} is not a segment of the frame"),
            ));
        }
        let mut segments: Vec<SegmentCells> = self
            .segments
            .iter()
            .filter(|c| !segment_ids.contains(&c.segment_id))
            .cloned()
            .collect();
        if segment_ids.is_empty() {
            return Ok(Self {
                features: self.features.clone(),
                segments,
                positive: None,
                centre_gap_mm: None,
            });
        }
        let union = union_cells(seg, &self.segments, segment_ids);
        let (mut z, mut n) = (0f64, 0f64);
        for &id in segment_ids {
            let s = &seg.segments[id as usize - 1];
            if s.mean_depth_mm > 0.0 {
                z += s.mean_depth_mm as f64 * s.pixel_count as f64;
                n += s.pixel_count as f64;
            }
        }
        let centre_gap_mm = match (centre_depth_mm, n > 0.0) {
            (Some(c), true) => Some(c - (z / n) as f32),
            _ => None,
        };
        segments.push(union);
        Ok(Self {
            features: self.features.clone(),
            positive: Some(segments.len() - 1),
            segments,
            centre_gap_mm,
        })
    }
}
