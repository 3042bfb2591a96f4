//! Query step 1: score every segment of a query frame against r* and pick the target.
//!
//! Candidates are the segments and, optionally, unions of touching segments at a similar depth:
//! the segmentor sometimes splits one object into parts (a drill's body and battery), and the
//! union of the parts is then the object. From each of the best few segments a union is grown
//! greedily (the neighbour that scores best joins while the score, plus a margin, rises and the
//! area stays plausible); a union wins only when its score, plus the margin, beats every single
//! segment. This pays off when r* describes whole objects (positives made whole at registration).

use crate::error::Result;
use crate::vision::adapt::AdaptedState;
use crate::vision::features::{segment_cells, union_cells, FeatureGrid, SegmentCells};
use crate::vision::segment::{Segmentation, NO_SEGMENT};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

/// `conf_seg` when the runner-up's cosine is not positive (the ratio would be meaningless).
pub const CONF_SEG_CAP: f32 = 100.0;

/// Query-time knobs of [`identify_with`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
#[non_exhaustive]
pub struct IdentifyOptions {
    /// Presence threshold; `None` = the state's own. Set per query (the engine's
    /// `min_confidence`), so a settings file does not carry it.
    #[serde(skip)]
    pub threshold: Option<f32>,
    /// Added to a union's score when growing it and when ranking it against single segments;
    /// negative = unions are not considered (nor are they without a size prior).
    pub(crate) union_margin: f32,
    /// Touching segments whose mean depths differ by more than this share of the nearer one
    /// are not joined (one in front of the other is occlusion, not parts).
    pub(crate) union_max_depth_rel: f32,
    /// Shared border (full-resolution pixel pairs) below which two segments do not touch.
    pub(crate) union_min_border_px: u32,
    /// Segments at most in one union (the best single segment and the touching ones added to
    /// it one by one while the score rises).
    pub(crate) union_max_segments: usize,
    /// Unions are grown from this many of the best single segments.
    pub(crate) union_starts: usize,
    /// A touching segment also joins when its own score is within this of the starting
    /// segment's (it looks like the object itself), even if the union scores a little lower;
    /// negative = only a rising union score admits a segment.
    pub(crate) union_close: f32,
    /// Score lost per unit of |ln(area / typical area)|, the typical area being the geometric
    /// centre of the size prior's plausible range: among near-equal cosines, the candidate
    /// of the object's usual size (the whole animal) beats a fragment (one leg) that the
    /// range alone allows. 0 = off.
    pub(crate) size_pull: f32,
    /// A candidate with at least this many pixels on the frame's outermost rows and columns is
    /// cut by the frame: its visible area is only a lower bound of what an uncut view would
    /// show, so falling below the size prior's range costs it nothing (the pull towards the
    /// typical area stays), so a target cut by the frame is not lost to a look-alike of
    /// plausible size. 0 = off.
    pub(crate) frame_cut_min_px: u32,
}

impl Default for IdentifyOptions {
    fn default() -> Self {
        Self {
            threshold: None,
            union_margin: 0.0,
            union_max_depth_rel: 0.25,
            union_min_border_px: 8,
            union_max_segments: 4,
            union_starts: 3,
            union_close: 0.05,
            size_pull: 0.04,
            frame_cut_min_px: 64,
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
    /// Every candidate considered (single segments and the unions grown from the best few),
    /// the chosen one first, then by score: what verification by pose picks from.
    #[serde(default)]
    pub candidates: Vec<Candidate>,
}

/// One possible target: a segment or a union of touching segments, with its score.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Candidate {
    /// Member segment ids (the union's start first).
    pub members: Vec<u32>,
    /// Cosine to r* minus the size penalty, as `Identification::conf`.
    pub score: f32,
}

impl Candidate {
    /// The candidate's full-resolution mask.
    pub fn mask(&self, seg: &Segmentation) -> Vec<bool> {
        seg.labels
            .iter()
            .map(|&l| l != NO_SEGMENT && self.members.contains(&l))
            .collect()
    }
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

    /// The candidates worth judging by pose when present, best first: the chosen one, then
    /// those scoring within `margin` of it (at most `max` in all), then those still at least
    /// `threshold` (tried only when every earlier one is unusable, e.g. without depth). Each
    /// comes with whether it is within the margin.
    pub fn shortlist(&self, margin: f32, max: usize, threshold: f32) -> Vec<(&Candidate, bool)> {
        if !self.present {
            return Vec::new();
        }
        let Some(first) = self.candidates.first() else {
            return Vec::new();
        };
        let mut close = 0usize;
        self.candidates
            .iter()
            .enumerate()
            .filter(|(i, c)| *i == 0 || c.score >= threshold)
            .map(|(i, c)| {
                let near = i == 0 || (close < max && c.score >= first.score - margin);
                if near {
                    close += 1;
                }
                (c, near)
            })
            .collect()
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

/// The size penalty of a candidate of `area_mm2`: the prior's out-of-range cost plus the
/// options' pull towards the range's geometric centre. A candidate `cut` by the frame is not
/// penalised for falling below the range (its extent beyond the image is unknown); the pull
/// still prefers the larger of two candidates that look alike (the whole over a cut part).
fn size_cost(state: &AdaptedState, opts: &IdentifyOptions, area_mm2: f32, cut: bool) -> f32 {
    let p = &state.size_prior;
    let mut cost = if cut && area_mm2 < p.max_area_mm2 {
        0.0
    } else {
        p.penalty(area_mm2)
    };
    if opts.size_pull > 0.0 && p.min_area_mm2 > 0.0 && p.max_area_mm2 > 0.0 && area_mm2 > 0.0 {
        let typical = (p.min_area_mm2 * p.max_area_mm2).sqrt();
        cost += opts.size_pull * (area_mm2 / typical).ln().abs();
    }
    cost
}

/// Per segment (index `id − 1`): whether at least `min_px` of its pixels lie on the frame's
/// outermost rows and columns (all false when `min_px` is 0).
fn cut_by_frame(seg: &Segmentation, min_px: u32) -> Vec<bool> {
    if min_px == 0 || seg.width == 0 || seg.height == 0 {
        return vec![false; seg.segments.len()];
    }
    let mut edge_px = vec![0u32; seg.segments.len()];
    let (w, h) = (seg.width as usize, seg.height as usize);
    let mut count = |i: usize| {
        let l = seg.labels[i];
        if l != NO_SEGMENT {
            edge_px[l as usize - 1] += 1;
        }
    };
    for u in 0..w {
        count(u);
        if h > 1 {
            count((h - 1) * w + u);
        }
    }
    for v in 1..h.saturating_sub(1) {
        count(v * w);
        if w > 1 {
            count(v * w + w - 1);
        }
    }
    edge_px.into_iter().map(|n| n >= min_px).collect()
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
    let cut = cut_by_frame(seg, opts.frame_cut_min_px);
    let mut scores: Vec<(u32, f32)> = reps
        .iter()
        .zip(&cells)
        .filter(|(_, c)| !c.cells.is_empty())
        .map(|(r, c)| {
            let cost = size_cost(state, opts, c.area_mm2, cut[c.segment_id as usize - 1]);
            (c.segment_id, state.similarity(r) - cost)
        })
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
            candidates: Vec::new(),
        });
    };
    let conf_seg = match scores.get(1) {
        None => 1.0,
        Some(&(_, second)) if second > 0.0 => (best / second).min(CONF_SEG_CAP),
        Some(_) => CONF_SEG_CAP,
    };
    let (mut chosen, mut joined, mut conf) = (best_id, Vec::new(), best);
    let mut unions: Vec<Candidate> = Vec::new();
    // Unions need a size bound: without one (a frozen state, `size_weight` 0) they would grow
    // over anything similar.
    if opts.union_margin >= 0.0 && state.size_prior.max_area_mm2 > 0.0 {
        let pairs = touching_pairs(seg, opts);
        let mut ranked = best;
        for &(start, start_score) in scores.iter().take(opts.union_starts.max(1)) {
            let (members, s) = grow_union(
                state,
                seg,
                features,
                &cells,
                &pairs,
                &scores,
                &cut,
                opts,
                start,
                start_score,
            )?;
            // A union admitted by closeness may score up to `union_close` below its parts, but
            // only when it contains the best single segment: parts that look like the object
            // extend the best match, they do not displace it.
            let close = if !members.contains(&best_id) {
                0.0
            } else {
                opts.union_close.max(0.0)
            };
            let bonus = opts.union_margin + close;
            if members.len() > 1 && !unions.iter().any(|u| same_members(&u.members, &members)) {
                unions.push(Candidate {
                    members: members.clone(),
                    score: s,
                });
            }
            if members.len() > 1 && s + bonus > ranked {
                ranked = s + bonus;
                (chosen, joined, conf) = (members[0], members[1..].to_vec(), s);
            }
        }
    }
    tracing::trace!(chosen, ?joined, conf, conf_seg, "identified target");
    let mut members = vec![chosen];
    members.extend(&joined);
    let candidates = ranked_candidates(
        Candidate {
            members,
            score: conf,
        },
        &scores,
        unions,
    );
    Ok(Identification {
        segment_id: Some(chosen),
        joined,
        conf,
        conf_seg,
        present: conf >= thr,
        scores,
        candidates,
    })
}

/// Whether two member lists name the same segments.
fn same_members(a: &[u32], b: &[u32]) -> bool {
    a.len() == b.len() && a.iter().all(|m| b.contains(m))
}

/// `chosen` first, then every other single segment and union by score (best first).
fn ranked_candidates(
    chosen: Candidate,
    singles: &[(u32, f32)],
    unions: Vec<Candidate>,
) -> Vec<Candidate> {
    let mut rest: Vec<Candidate> = singles
        .iter()
        .map(|&(id, score)| Candidate {
            members: vec![id],
            score,
        })
        .chain(unions)
        .filter(|c| !same_members(&c.members, &chosen.members))
        .collect();
    rest.sort_by(|a, b| b.score.total_cmp(&a.score));
    std::iter::once(chosen).chain(rest).collect()
}

/// Greedy growth from `start`: among the touching segments (at a similar depth) that keep the
/// union within the size prior's largest plausible area and either raise its score (plus
/// `union_margin`) or score within `union_close` of `start` on their own, the one whose union
/// scores best joins; repeated up to `union_max_segments`. Returns the members (start first)
/// and the union's score.
#[allow(clippy::too_many_arguments)]
fn grow_union(
    state: &AdaptedState,
    seg: &Segmentation,
    features: &FeatureGrid,
    cells: &[SegmentCells],
    pairs: &[(u32, u32)],
    singles: &[(u32, f32)],
    cut: &[bool],
    opts: &IdentifyOptions,
    start: u32,
    start_score: f32,
) -> Result<(Vec<u32>, f32)> {
    let mut members = vec![start];
    let mut score = start_score;
    let max_area = state.size_prior.max_area_mm2;
    let area_of = |ids: &[u32]| -> f32 {
        ids.iter()
            .map(|&id| seg.segments[id as usize - 1].area_mm2)
            .sum()
    };
    while members.len() < opts.union_max_segments.max(1) {
        let mut neighbours: Vec<u32> = pairs
            .iter()
            .filter_map(
                |&(a, b)| match (members.contains(&a), members.contains(&b)) {
                    (true, false) => Some(b),
                    (false, true) => Some(a),
                    _ => None,
                },
            )
            .filter(|&n| !cells[n as usize - 1].cells.is_empty())
            .collect();
        neighbours.sort_unstable();
        neighbours.dedup();
        let candidates: Vec<Vec<u32>> = neighbours
            .iter()
            .map(|&n| {
                let mut m = members.clone();
                m.push(n);
                m
            })
            .filter(|m| area_of(m) <= max_area)
            .collect();
        if candidates.is_empty() {
            break;
        }
        let unions: Vec<SegmentCells> = candidates
            .iter()
            .map(|m| union_cells(seg, cells, m))
            .collect();
        let reps = state.represent(features, &unions)?;
        let single = |id: u32| {
            singles
                .iter()
                .find(|x| x.0 == id)
                .map_or(f32::NEG_INFINITY, |x| x.1)
        };
        let best = unions
            .iter()
            .zip(&reps)
            .zip(&candidates)
            .map(|((u, r), m)| {
                let any_cut = m.iter().any(|&id| cut[id as usize - 1]);
                let s = state.similarity(r) - size_cost(state, opts, u.area_mm2, any_cut);
                let added = m[m.len() - 1];
                let rises = s + opts.union_margin > score;
                let close =
                    opts.union_close >= 0.0 && single(added) >= start_score - opts.union_close;
                (s, rises || close)
            })
            .enumerate()
            .filter(|(_, (_, ok))| *ok)
            .max_by(|a, b| a.1 .0.total_cmp(&b.1 .0));
        match best {
            Some((k, (s, _))) => {
                members = candidates[k].clone();
                score = s;
            }
            None => break,
        }
    }
    Ok((members, score))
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
        let mut s = frozen(&[r.clone(), r]).unwrap();
        // Unions need a size bound; the areas here are unknown (0), so any bound passes.
        s.size_prior = crate::vision::adapt::SizePrior {
            min_area_mm2: 0.0,
            max_area_mm2: 1e9,
            weight: 0.3,
        };
        s
    }

    #[test]
    fn the_shortlist_keeps_close_candidates_and_then_the_plausible_ones() {
        let scores = vec![(4, 0.9), (2, 0.8), (7, 0.5), (1, 0.1), (3, -0.4)];
        let chosen = Candidate {
            members: vec![4, 2],
            score: 0.92,
        };
        let unions = vec![
            chosen.clone(),
            Candidate {
                members: vec![7, 1],
                score: 0.45,
            },
        ];
        let mut id = Identification {
            segment_id: Some(4),
            joined: vec![2],
            conf: 0.92,
            conf_seg: 1.2,
            present: true,
            scores: scores.clone(),
            candidates: ranked_candidates(chosen, &scores, unions),
        };
        let members = |list: Vec<(&Candidate, bool)>| -> Vec<(Vec<u32>, bool)> {
            list.into_iter()
                .map(|(c, n)| (c.members.clone(), n))
                .collect()
        };
        // The union is first and not repeated; 4 and 2 are within 0.15, 7 is not.
        assert_eq!(
            members(id.shortlist(0.15, 3, 0.0)),
            vec![
                (vec![4, 2], true),
                (vec![4], true),
                (vec![2], true),
                (vec![7], false),
                (vec![7, 1], false),
                (vec![1], false),
            ]
        );
        // At most `max` close ones; the threshold drops the implausible.
        assert_eq!(
            members(id.shortlist(0.15, 2, 0.3)),
            vec![
                (vec![4, 2], true),
                (vec![4], true),
                (vec![2], false),
                (vec![7], false),
                (vec![7, 1], false)
            ]
        );
        id.present = false;
        assert!(id.shortlist(1.0, 3, f32::MIN).is_empty());
    }

    /// A 32×24 frame of 8-px cells: segment 1 (one cell on the left edge) looks exactly like
    /// the object but is far smaller than the prior allows; segment 2 (one cell in the middle,
    /// of typical size) looks less like it. Elsewhere no segment.
    fn cut_query() -> (Segmentation, FeatureGrid) {
        let (w, h) = (32u32, 24u32);
        let labels: Vec<u32> = (0..w * h)
            .map(|i| match (i % w / 8, i / w / 8) {
                (0, 1) => 1,
                (2, 1) => 2,
                _ => NO_SEGMENT,
            })
            .collect();
        let mut seg = Segmentation::from_labels(w, h, labels, None, None).unwrap();
        seg.segments[0].area_mm2 = 10.0;
        seg.segments[1].area_mm2 = 100.0;
        let mut data = vec![0.0; 12 * 2];
        data[4 * 2..4 * 2 + 2].copy_from_slice(&[0.5, 0.5]);
        data[6 * 2..6 * 2 + 2].copy_from_slice(&[0.5, 0.0]);
        (seg, FeatureGrid::new(4, 3, 8, 2, data).unwrap())
    }

    #[test]
    fn a_segment_cut_by_the_frame_is_not_penalised_for_being_small() {
        let (seg, grid) = cut_query();
        let mut s = state();
        s.size_prior = crate::vision::adapt::SizePrior {
            min_area_mm2: 50.0,
            max_area_mm2: 200.0,
            weight: 0.3,
        };
        let off = IdentifyOptions {
            frame_cut_min_px: 0,
            ..IdentifyOptions::default()
        };
        let id = identify_with(&s, &seg, &grid, &off).unwrap();
        assert_eq!(id.segment_id, Some(2), "{id:?}");
        // Segment 1 has 8 pixels on the frame's left column: cut at 8, not at 9.
        let on = IdentifyOptions {
            frame_cut_min_px: 8,
            ..off
        };
        let id = identify_with(&s, &seg, &grid, &on).unwrap();
        assert_eq!(id.segment_id, Some(1), "{id:?}");
        let pull = on.size_pull * (10.0f32 / 100.0).ln().abs();
        assert!(
            (id.conf - (1.0 - pull)).abs() < 1e-4,
            "only the pull is paid: {id:?}"
        );
        let nine = IdentifyOptions {
            frame_cut_min_px: 9,
            ..off
        };
        assert_eq!(
            identify_with(&s, &seg, &grid, &nine).unwrap().segment_id,
            Some(2)
        );
        // Above the range a cut segment pays as any other.
        let mut big = seg.clone();
        big.segments[0].area_mm2 = 2000.0;
        let id = identify_with(&s, &big, &grid, &on).unwrap();
        assert_eq!(id.segment_id, Some(2), "{id:?}");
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
        let off = IdentifyOptions {
            union_margin: -1.0,
            ..IdentifyOptions::default()
        };
        let single = identify_with(&state(), &seg, &grid, &off).unwrap();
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
    /// A 40×8 frame of five 8-px cells: segments 1, 2, 3 are three parts of one object (each a
    /// third of its appearance), segment 4 (two cells) is background; all at one depth.
    fn three_parts() -> (Segmentation, FeatureGrid) {
        let (w, h) = (40u32, 8u32);
        let labels: Vec<u32> = (0..w * h)
            .map(|i| [1, 2, 3, 4, 4][(i % w / 8) as usize])
            .collect();
        let depth = vec![500.0; (w * h) as usize];
        let mut seg = Segmentation::from_labels(w, h, labels, Some(&depth), None).unwrap();
        for s in &mut seg.segments {
            s.area_mm2 = 100.0 * s.pixel_count as f32 / 64.0;
        }
        #[rustfmt::skip]
        let data = vec![
            1.0, 0.0, 0.0,
            0.0, 1.0, 0.0,
            0.0, 0.0, 1.0,
            -1.0, -1.0, -1.0,
            -1.0, -1.0, -0.9,
        ];
        let grid = FeatureGrid::new(5, 1, 8, 3, data).unwrap();
        (seg, grid)
    }

    /// r* from the whole object (the three parts' union as each reference's positive).
    fn whole_object_state() -> AdaptedState {
        let (seg, grid) = three_parts();
        let cells = segment_cells(&seg, &grid).unwrap();
        let base = Reference {
            features: grid,
            segments: cells,
            positive: Some(0),
            centre_gap_mm: None,
        };
        assert!(base.with_positive_segments(&seg, &[9], None).is_err());
        let none = base.with_positive_segments(&seg, &[], None).unwrap();
        assert_eq!((none.positive, none.segments.len()), (None, 4));
        let whole = base.with_positive_segments(&seg, &[1, 2, 3], None).unwrap();
        assert_eq!(whole.segments.len(), 2, "the union plus the background");
        assert_eq!(whole.positive, Some(1));
        let mut s = frozen(&[whole.clone(), whole]).unwrap();
        s.size_prior = crate::vision::adapt::SizePrior {
            min_area_mm2: 0.0,
            max_area_mm2: 1e4,
            weight: 0.3,
        };
        s
    }

    #[test]
    fn a_union_of_three_parts_is_grown_from_the_best_part() {
        let (seg, grid) = three_parts();
        let state = whole_object_state();
        let opts = IdentifyOptions {
            union_margin: 0.0,
            union_min_border_px: 4,
            ..IdentifyOptions::default()
        };
        let id = identify_with(&state, &seg, &grid, &opts).unwrap();
        let mut members = vec![id.segment_id.unwrap()];
        members.extend(&id.joined);
        members.sort_unstable();
        assert_eq!(members, vec![1, 2, 3], "{id:?}");
        assert!(id.conf > 0.99, "{id:?}");
        assert_eq!(
            id.chosen_mask(&seg).unwrap().iter().filter(|&&m| m).count(),
            24 * 8
        );
        // Unions off: one part, scoring far lower.
        let off = IdentifyOptions {
            union_margin: -1.0,
            ..IdentifyOptions::default()
        };
        let single = identify_with(&state, &seg, &grid, &off).unwrap();
        assert!(single.joined.is_empty() && single.conf < 0.8, "{single:?}");
    }

    #[test]
    fn a_union_never_outgrows_the_size_prior() {
        let (seg, grid) = three_parts();
        let mut state = whole_object_state();
        // Two parts' area at most (100 mm² each).
        state.size_prior = crate::vision::adapt::SizePrior {
            min_area_mm2: 0.0,
            max_area_mm2: 210.0,
            weight: 0.3,
        };
        let opts = IdentifyOptions {
            union_margin: 0.0,
            union_min_border_px: 4,
            ..IdentifyOptions::default()
        };
        let id = identify_with(&state, &seg, &grid, &opts).unwrap();
        assert_eq!(id.joined.len(), 1, "{id:?}");
        // No size prior, no bound: no unions at all.
        state.size_prior = crate::vision::adapt::SizePrior::off();
        let id = identify_with(&state, &seg, &grid, &opts).unwrap();
        assert!(id.joined.is_empty(), "{id:?}");
    }
}
