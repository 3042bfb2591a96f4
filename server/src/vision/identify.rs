//! Query step 1: score every segment of a query frame against r* and pick the target.

use crate::error::Result;
use crate::vision::adapt::AdaptedState;
use crate::vision::features::{segment_cells, FeatureGrid};
use crate::vision::segment::Segmentation;
use serde::{Deserialize, Serialize};

/// `conf_seg` when the runner-up's cosine is not positive (the ratio would be meaningless).
pub const CONF_SEG_CAP: f32 = 100.0;

/// Which segment of a query is the object, and how sure that is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Identification {
    /// Best-scoring segment id (present or not); `None` when the frame has no segment.
    pub segment_id: Option<u32>,
    /// Score of the best segment: its cosine to r* minus the state's size penalty.
    pub conf: f32,
    /// Best over second-best cosine (capped at [`CONF_SEG_CAP`]; 1 with a single segment).
    pub conf_seg: f32,
    /// `conf` reached the state's threshold: the object is in the frame.
    pub present: bool,
    /// `(segment id, score)` of every segment, best first.
    pub scores: Vec<(u32, f32)>,
}

impl Identification {
    /// The target's full-resolution mask when present.
    pub fn mask(&self, seg: &Segmentation) -> Option<Vec<bool>> {
        match (self.present, self.segment_id) {
            (true, Some(id)) => Some(seg.mask(id)),
            _ => None,
        }
    }
}

/// Scores the segments of a segmented query with `state` (threshold: the state's own unless
/// `threshold` overrides it). Not finding the object is an answer (`present = false`), not an error.
pub fn identify(
    state: &AdaptedState,
    seg: &Segmentation,
    features: &FeatureGrid,
    threshold: Option<f32>,
) -> Result<Identification> {
    let cells = segment_cells(seg, features)?;
    let reps = state.represent(features, &cells)?;
    let mut scores: Vec<(u32, f32)> = reps
        .iter()
        .zip(&cells)
        .filter(|(_, c)| !c.cells.is_empty())
        .map(|(r, c)| {
            let cos = r.iter().zip(&state.target).map(|(a, b)| a * b).sum::<f32>();
            (c.segment_id, cos - state.size_prior.penalty(c.area_mm2))
        })
        .collect();
    scores.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    let thr = threshold.unwrap_or(state.present_threshold);
    let Some(&(best_id, best)) = scores.first() else {
        return Ok(Identification {
            segment_id: None,
            conf: 0.0,
            conf_seg: 0.0,
            present: false,
            scores,
        });
    };
    let conf_seg = match scores.get(1) {
        None => 1.0,
        Some(&(_, second)) if second > 0.0 => (best / second).min(CONF_SEG_CAP),
        Some(_) => CONF_SEG_CAP,
    };
    tracing::trace!(best_id, best, conf_seg, "identified target");
    Ok(Identification {
        segment_id: Some(best_id),
        conf: best,
        conf_seg,
        present: best >= thr,
        scores,
    })
}
