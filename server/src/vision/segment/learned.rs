//! The learned grouping: over-segment with tighter growing thresholds than the geometric
//! segmentor's (more cuts at depth steps, creases and colour edges, so that touching objects come
//! apart), then let a trained pair model decide which adjacent regions are one object, merging
//! in rounds until it sees no more pair worth merging. The model (`models/train_segmentor.py`)
//! is trained on generated scenes with exact instance masks; this module also writes its
//! training rows ([`training_rows`]), from the same over-segmentation and the same features, by
//! following the ground truth through the same rounds.

use super::affinity::{pair_features, PAIR_FEATURES};
use super::grow::{grow_regions, HalfRes, Role, UnionFind};
use super::merge::{compact, fill_holes, merge_small};
use super::plane::{fit_support_plane, SupportPlane};
use super::{finish, Segmentation, Segmentor, SegmentorConfig};
use crate::error::{Error, Result};
use crate::frame::RgbdFrame;
use std::sync::Arc;

/// Scores pairs of adjacent regions: the trained model behind [`LearnedSegmentor`].
pub trait PairScorer: Send + Sync {
    /// For each row of `rows` (`PAIR_FEATURES` numbers per pair), the probability that the two
    /// regions are one object.
    fn same_object(&self, rows: &[f32]) -> Result<Vec<f32>>;
}

/// Growing stops at relative depth steps above this (the geometric segmentor: 0.02).
const OVERSEGMENT_DEPTH_STEP_REL: f32 = 0.015;
/// Growing stops at creases above this concavity (the geometric segmentor: 0.12).
const OVERSEGMENT_CONCAVITY: f32 = 0.08;
/// Across colour edges both thresholds shrink by this factor (the geometric segmentor: 0.4).
const OVERSEGMENT_APPEARANCE_FACTOR: f32 = 0.25;
/// Fragments below this many full-resolution pixels join a neighbour before the model sees them
/// (the geometric segmentor: 400); after the merges the usual minimum applies.
const OVERSEGMENT_MIN_SEGMENT_PX: u32 = 100;
/// Two regions merge when the model gives them at least this probability of being one object.
const MERGE_PROBABILITY: f32 = 0.5;
/// At most this many merge rounds (each region merges at most once per round).
const MAX_ROUNDS: usize = 16;

/// The segmentor with a trained grouping model (see the module docs). Support plane, small
/// fragments, holes and the support band are handled as in [`super::GeometricSegmentor`].
pub struct LearnedSegmentor {
    scorer: Arc<dyn PairScorer>,
    config: SegmentorConfig,
}

impl LearnedSegmentor {
    /// A segmentor over `scorer`; `config` gives the plane, fragment and band settings.
    pub fn new(scorer: Arc<dyn PairScorer>, config: SegmentorConfig) -> Self {
        Self { scorer, config }
    }
}

/// The growing thresholds of the over-segmentation.
fn oversegment_config(base: &SegmentorConfig) -> SegmentorConfig {
    SegmentorConfig {
        depth_step_rel: OVERSEGMENT_DEPTH_STEP_REL,
        concavity: OVERSEGMENT_CONCAVITY,
        appearance_factor: OVERSEGMENT_APPEARANCE_FACTOR,
        min_segment_px: OVERSEGMENT_MIN_SEGMENT_PX,
        ..base.clone()
    }
}

/// Half-resolution images, plane, over-segmented labels (dense) and pixel roles of a frame.
struct Over {
    half: HalfRes,
    plane: Option<SupportPlane>,
    labels: Vec<u32>,
    role: Vec<Role>,
}

fn oversegment(frame: &RgbdFrame, config: &SegmentorConfig) -> Result<Over> {
    let (w, h) = (frame.width(), frame.height());
    if w < 8 || h < 8 {
        return Err(Error::invalid(
            "frame",
            format!("{w}×{h} is too small to segment (need at least 8×8)"),
        ));
    }
    let half = HalfRes::from_frame(frame);
    let plane = fit_support_plane(&half, config);
    let cfg = oversegment_config(config);
    let (mut labels, role) = grow_regions(&half, plane.as_ref(), &cfg);
    merge_small(&half, &mut labels, &cfg);
    fill_holes(&half, &mut labels, &role, &cfg);
    compact(&mut labels);
    Ok(Over {
        half,
        plane,
        labels,
        role,
    })
}

/// One merge round: the pairs at or above the merge probability, best first, each region
/// merging at most once. Returns how many merges were made.
fn merge_round(
    labels: &mut [u32],
    n: usize,
    pairs: &[(u32, u32)],
    same: &[bool],
    p: &[f32],
) -> usize {
    let mut order: Vec<usize> = (0..pairs.len()).filter(|&k| same[k]).collect();
    order.sort_by(|&x, &y| p[y].total_cmp(&p[x]).then(x.cmp(&y)));
    let mut taken = vec![false; n + 1];
    let mut uf = UnionFind::new(n + 1);
    let mut merges = 0;
    for k in order {
        let (a, b) = pairs[k];
        if taken[a as usize] || taken[b as usize] {
            continue;
        }
        taken[a as usize] = true;
        taken[b as usize] = true;
        uf.union(a, b);
        merges += 1;
    }
    for l in labels.iter_mut() {
        if *l != 0 {
            *l = uf.find(*l);
        }
    }
    merges
}

impl Segmentor for LearnedSegmentor {
    fn segment(&self, frame: &RgbdFrame) -> Result<Segmentation> {
        let Over {
            half,
            plane,
            mut labels,
            mut role,
        } = oversegment(frame, &self.config)?;
        let plane_mm = plane.as_ref().map(|p| p.plane);
        for _ in 0..MAX_ROUNDS {
            let n = compact(&mut labels);
            let (pairs, rows) = pair_features(&half, &labels, n, plane_mm.as_ref());
            if pairs.is_empty() {
                break;
            }
            let p = self.scorer.same_object(&rows)?;
            if p.len() != pairs.len() {
                return Err(Error::Internal(format!(
                    "pair model gave {} scores for {} pairs",
                    p.len(),
                    pairs.len()
                )));
            }
            let same: Vec<bool> = p.iter().map(|&v| v >= MERGE_PROBABILITY).collect();
            if merge_round(&mut labels, n, &pairs, &same, &p) == 0 {
                break;
            }
        }
        merge_small(&half, &mut labels, &self.config);
        finish(frame, &half, plane, labels, &mut role, &self.config)
    }
}

/// Training rows of one frame for the pair model (see [`training_rows`]).
#[derive(Debug)]
pub struct TrainingRows {
    /// `PAIR_FEATURES` numbers per pair, row-major.
    pub features: Vec<f32>,
    /// 1 when both regions are mostly the same ground-truth instance, else 0.
    pub same: Vec<u8>,
    /// How sure the label is: the smaller of the two regions' shares of their majority instance.
    pub weight: Vec<f32>,
    /// Full-resolution labels after following the ground truth through every round: the best
    /// the learned grouping can do on this over-segmentation.
    pub oracle: Segmentation,
}

/// The pair rows of a frame whose instance ids (`instance_full`, 0 = none, one per
/// full-resolution pixel) are known: the rows of the over-segmentation, then of every state the
/// merge rounds reach when the ground truth decides.
pub fn training_rows(
    frame: &RgbdFrame,
    instance_full: &[u32],
    config: &SegmentorConfig,
) -> Result<TrainingRows> {
    let (fw, fh) = (frame.width() as usize, frame.height() as usize);
    if instance_full.len() != fw * fh {
        return Err(Error::invalid(
            "instance_full",
            format!("has {} values, expected {fw}×{fh}", instance_full.len()),
        ));
    }
    let Over {
        half,
        plane,
        mut labels,
        mut role,
    } = oversegment(frame, config)?;
    let instance: Vec<u32> = (0..half.w * half.h)
        .map(|i| {
            instance_full[(2 * (i / half.w)).min(fh - 1) * fw + (2 * (i % half.w)).min(fw - 1)]
        })
        .collect();
    let plane_mm = plane.as_ref().map(|p| p.plane);
    let (mut features, mut same_all, mut weight) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..MAX_ROUNDS {
        let n = compact(&mut labels);
        let (pairs, rows) = pair_features(&half, &labels, n, plane_mm.as_ref());
        if pairs.is_empty() {
            break;
        }
        let (major, purity) = majority(&labels, &instance, n);
        let same: Vec<bool> = pairs
            .iter()
            .map(|&(a, b)| major[a as usize] != 0 && major[a as usize] == major[b as usize])
            .collect();
        for (k, &(a, b)) in pairs.iter().enumerate() {
            same_all.push(same[k] as u8);
            weight.push(purity[a as usize].min(purity[b as usize]));
        }
        features.extend_from_slice(&rows);
        let p: Vec<f32> = same.iter().map(|&s| s as u8 as f32).collect();
        if merge_round(&mut labels, n, &pairs, &same, &p) == 0 {
            break;
        }
    }
    debug_assert_eq!(features.len(), same_all.len() * PAIR_FEATURES);
    merge_small(&half, &mut labels, config);
    let oracle = finish(frame, &half, plane, labels, &mut role, config)?;
    Ok(TrainingRows {
        features,
        same: same_all,
        weight,
        oracle,
    })
}

/// Per label `0..=n`: its majority instance id and that instance's share of its pixels.
fn majority(labels: &[u32], instance: &[u32], n: usize) -> (Vec<u32>, Vec<f32>) {
    let mut counts: Vec<std::collections::HashMap<u32, u32>> = vec![Default::default(); n + 1];
    for (&l, &g) in labels.iter().zip(instance) {
        if l != 0 {
            *counts[l as usize].entry(g).or_insert(0) += 1;
        }
    }
    counts
        .iter()
        .map(|c| {
            let total: u32 = c.values().sum();
            let best = c
                .iter()
                .max_by_key(|&(&g, &k)| (k, std::cmp::Reverse(g)))
                .map(|(&g, &k)| (g, k));
            match best {
                Some((g, k)) if total > 0 => (g, k as f32 / total as f32),
                _ => (0, 0.0),
            }
        })
        .unzip()
}
