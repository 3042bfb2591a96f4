//! Query step 1: score every segment of a query frame against r* and pick the target.
//!
//! Candidates are the segments and, optionally, unions of two touching segments at a similar
//! depth: the segmentor sometimes splits one object into parts (a drill's body and battery), and
//! the union of the parts is then the object. A union wins only when its score, plus a margin,
//! beats every single segment.

use crate::error::Result;
use crate::vision::adapt::AdaptedState;
use crate::vision::features::{segment_cells, FeatureGrid, SegmentCells};
use crate::vision::segment::{Segmentation, NO_SEGMENT};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

/// `conf_seg` when the runner-up's cosine is not positive (the ratio would be meaningless).
pub const CONF_SEG_CAP: f32 = 100.0;

/// Query-time knobs of [`identify_with`].
#[derive(Debug, Clone, PartialEq)]
pub struct IdentifyOptions {
    /// Presence threshold; `None` = the state's own.
    pub threshold: Option<f32>,
    /// Added to a two-segment union's score when ranking it against single segments;
    /// negative = unions are not considered.
    pub union_margin: f32,
    /// Touching segments whose mean depths differ by more than this share of the nearer one
    /// are not joined (one in front of the other is occlusion, not parts).
    pub union_max_depth_rel: f32,
    /// Shared border (full-resolution pixel pairs) below which two segments do not touch.
    pub union_min_border_px: u32,
}

impl Default for IdentifyOptions {
    fn default() -> Self {
        Self {
            threshold: None,
            union_margin: -1.0,
            union_max_depth_rel: 0.1,
            union_min_border_px: 20,
        }
    }
}

/// Which segment of a query is the object, and how sure that is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Identification {
    /// Best-scoring segment id (present or not); `None` when the frame has no segment.
    pub segment_id: Option<u32>,
    /// Further segments that form the target together with `segment_id` (a union of parts);
    /// empty for a single segment.
    #[serde(default)]
    pub joined: Vec<u32>,
    /// Score of the best candidate: its cosine to r* minus the state's size penalty.
    pub conf: f32,
    /// Best over second-best single-segment score (capped at [`CONF_SEG_CAP`]; 1 with a single
    /// segment).
    pub conf_seg: f32,
    /// `conf` reached the state's threshold: the object is in the frame.
    pub present: bool,
    /// `(segment id, score)` of every single segment, best first.
    pub scores: Vec<(u32, f32)>,
}

impl Identification {
    /// The target's full-resolution mask when present.
    pub fn mask(&self, seg: &Segmentation) -> Option<Vec<bool>> {
        if self.present {
            self.chosen_mask(seg)
        } else {
            None
        }
    }

    /// The best candidate's full-resolution mask, present or not (for evaluation).
    pub fn chosen_mask(&self, seg: &Segmentation) -> Option<Vec<bool>> {
        let id = self.segment_id?;
        Some(
            seg.labels
                .iter()
                .map(|&l| l != NO_SEGMENT && (l == id || self.joined.contains(&l)))
                .collect(),
        )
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
    let opts = IdentifyOptions {
        threshold,
        ..IdentifyOptions::default()
    };
    identify_with(state, seg, features, &opts)
}

/// Pairs of touching segments `(a, b)`, a < b, at a similar mean depth.
fn touching_pairs(seg: &Segmentation, opts: &IdentifyOptions) -> Vec<(u32, u32)> {
    let w = seg.width as usize;
    let mut border: HashMap<(u32, u32), u32> = HashMap::new();
    for (i, &a) in seg.labels.iter().enumerate() {
        if a == NO_SEGMENT {
            continue;
        }
        let right = (i % w + 1 < w).then(|| seg.labels[i + 1]);
        let down = seg.labels.get(i + w).copied();
        for b in [right, down].into_iter().flatten() {
            if b != NO_SEGMENT && b != a {
                *border.entry((a.min(b), a.max(b))).or_insert(0) += 1;
            }
        }
    }
    let mut pairs: Vec<(u32, u32)> = border
        .into_iter()
        .filter(|&((a, b), n)| {
            let (za, zb) = (
                seg.segments[a as usize - 1].mean_depth_mm,
                seg.segments[b as usize - 1].mean_depth_mm,
            );
            n >= opts.union_min_border_px
                && za > 0.0
                && zb > 0.0
                && (za - zb).abs() <= opts.union_max_depth_rel * za.min(zb)
        })
        .map(|(k, _)| k)
        .collect();
    pairs.sort_unstable();
    pairs
}

/// [`identify`] with every query-time knob.
pub fn identify_with(
    state: &AdaptedState,
    seg: &Segmentation,
    features: &FeatureGrid,
    opts: &IdentifyOptions,
) -> Result<Identification> {
    let cells = segment_cells(seg, features)?;
    let reps = state.represent(features, &cells)?;
    let score_of = |r: &[f32], area_mm2: f32| {
        let cos = r.iter().zip(&state.target).map(|(a, b)| a * b).sum::<f32>();
        cos - state.size_prior.penalty(area_mm2)
    };
    let mut scores: Vec<(u32, f32)> = reps
        .iter()
        .zip(&cells)
        .filter(|(_, c)| !c.cells.is_empty())
        .map(|(r, c)| (c.segment_id, score_of(r, c.area_mm2)))
        .collect();
    scores.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    let thr = opts.threshold.unwrap_or(state.present_threshold);
    let Some(&(best_id, best)) = scores.first() else {
        return Ok(Identification {
            segment_id: None,
            joined: Vec::new(),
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
    let (mut chosen, mut joined, mut conf) = (best_id, Vec::new(), best);
    if opts.union_margin >= 0.0 {
        let pairs = touching_pairs(seg, opts);
        let unions: Vec<SegmentCells> = pairs
            .iter()
            .map(|&(a, b)| union_cells(seg, &cells, a, b))
            .collect();
        let union_reps = state.represent(features, &unions)?;
        let mut ranked = best;
        for ((&(a, b), u), r) in pairs.iter().zip(&unions).zip(&union_reps) {
            let s = score_of(r, u.area_mm2);
            if s + opts.union_margin > ranked {
                ranked = s + opts.union_margin;
                (chosen, joined, conf) = (a, vec![b], s);
            }
        }
    }
    tracing::trace!(chosen, ?joined, conf, conf_seg, "identified target");
    Ok(Identification {
        segment_id: Some(chosen),
        joined,
        conf,
        conf_seg,
        present: conf >= thr,
        scores,
    })
}

/// Cells of the union of segments `a` and `b`, weighted by their pixel counts.
fn union_cells(seg: &Segmentation, cells: &[SegmentCells], a: u32, b: u32) -> SegmentCells {
    let (sa, sb) = (&seg.segments[a as usize - 1], &seg.segments[b as usize - 1]);
    let total = (sa.pixel_count + sb.pixel_count).max(1) as f32;
    let mut out = Vec::new();
    for (id, px) in [(a, sa.pixel_count), (b, sb.pixel_count)] {
        let share = px as f32 / total;
        out.extend(
            cells[id as usize - 1]
                .cells
                .iter()
                .map(|&(c, w)| (c, w * share)),
        );
    }
    SegmentCells {
        segment_id: a,
        cells: out,
        area_mm2: sa.area_mm2 + sb.area_mm2,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vision::adapt::{frozen, Reference};

    /// A 32×8 frame of four 8-px cells: cells 0–1 segment 1, cell 2 segment 2, cell 3 segment
    /// 3; the object is segments 1 and 2 together (each half of its appearance).
    fn query(depth_of_2_mm: f32) -> (Segmentation, FeatureGrid) {
        let (w, h) = (32u32, 8u32);
        let labels: Vec<u32> = (0..w * h)
            .map(|i| [1, 1, 2, 3][(i % w / 8) as usize])
            .collect();
        let depth: Vec<f32> = (0..w * h)
            .map(|i| if i % w / 8 == 2 { depth_of_2_mm } else { 500.0 })
            .collect();
        let seg = Segmentation::from_labels(w, h, labels, Some(&depth), None).unwrap();
        let grid =
            FeatureGrid::new(4, 1, 8, 2, vec![1.0, 0.0, 1.0, 0.0, 0.0, 1.0, -1.0, -1.0]).unwrap();
        (seg, grid)
    }

    fn state() -> AdaptedState {
        let grid = FeatureGrid::new(3, 1, 8, 2, vec![1.0, 0.0, 0.0, 1.0, -1.0, -1.0]).unwrap();
        let r = Reference {
            features: grid,
            segments: vec![
                SegmentCells {
                    segment_id: 1,
                    cells: vec![(0, 0.5), (1, 0.5)],
                    area_mm2: 0.0,
                },
                SegmentCells {
                    segment_id: 2,
                    cells: vec![(2, 1.0)],
                    area_mm2: 0.0,
                },
            ],
            positive: Some(0),
            centre_gap_mm: None,
        };
        frozen(&[r.clone(), r]).unwrap()
    }

    #[test]
    fn a_split_object_is_found_as_the_union_of_its_parts() {
        let (seg, grid) = query(500.0);
        let opts = IdentifyOptions {
            union_margin: 0.0,
            union_min_border_px: 4,
            ..IdentifyOptions::default()
        };
        let id = identify_with(&state(), &seg, &grid, &opts).unwrap();
        assert_eq!((id.segment_id, id.joined.clone()), (Some(1), vec![2]));
        assert!(id.conf > 0.9, "{id:?}");
        let mask = id.chosen_mask(&seg).unwrap();
        assert_eq!(mask.iter().filter(|&&m| m).count(), 24 * 8);
        // Without unions only a half is found, with a lower score.
        let single = identify(&state(), &seg, &grid, None).unwrap();
        assert!(single.joined.is_empty());
        assert!(matches!(single.segment_id, Some(1) | Some(2)));
        assert!(single.conf < 0.8, "{single:?}");
    }

    #[test]
    fn segments_at_different_depths_are_not_joined() {
        let (seg, grid) = query(800.0);
        let opts = IdentifyOptions {
            union_margin: 0.0,
            union_min_border_px: 4,
            ..IdentifyOptions::default()
        };
        let id = identify_with(&state(), &seg, &grid, &opts).unwrap();
        assert!(id.joined.is_empty(), "{id:?}");
    }
}
