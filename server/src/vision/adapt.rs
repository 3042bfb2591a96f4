//! Online self-adaptation (SA6D registration step 3): a small head over frozen per-cell features,
//! adapted per object with InfoNCE so that the reference positives (the segment containing the
//! reprojected object centre) pull together and away from every other segment.
//!
//! Loss, as in the paper: for every ordered pair (i, j) of positives,
//! `l_ij = −log( exp(s_ij/τ) / Σ_{r' ∈ N ∪ {r_j}} exp(s_ir'/τ) )` with cosine similarity `s` and
//! τ = 0.07; the reported loss is the sum over pairs divided by their number, so that the stop
//! threshold (0.01) does not depend on how many references there are. Segment representations
//! (normalised weighted means of head outputs over the segment's cells) are recomputed each step.
//! Gradients are written by hand (checked against finite differences in the tests); Adam.

use crate::error::{Error, Result};
use crate::geometry::fusion::segments::SelectionParams;
use nalgebra::{DMatrix, DVector};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr_normal::standard_normal;
use serde::{Deserialize, Serialize};

mod head;
mod loss;
mod reference;
mod robust;
mod size;
mod state;

use robust::{depth_suspects, occluded_weights, suspects};

pub use head::Head;
pub use loss::{info_nce, info_nce_loss};
pub use reference::Reference;
pub use size::SizePrior;

/// Version of the serialised [`AdaptedState`]; bump when its meaning changes.
pub const STATE_VERSION: u32 = 3;

/// Knobs of the adaptation; defaults follow the paper where it says (τ, stop loss).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
#[non_exhaustive]
pub struct AdaptConfig {
    /// Hidden width of the head.
    pub(crate) hidden: usize,
    /// Output (representation) width.
    pub(crate) out_dim: usize,
    /// InfoNCE temperature.
    pub(crate) tau: f32,
    /// Adam step size.
    pub(crate) learning_rate: f32,
    /// Iteration cap.
    pub max_iterations: u32,
    /// Stop once the mean pair loss falls below this.
    pub stop_loss: f32,
    /// Cells kept per segment during adaptation (evenly strided), bounding the cost.
    pub(crate) max_cells_per_segment: usize,
    /// Check positives (frozen features before, the adapted head after) and set aside those
    /// another segment of their frame contradicts; adapt again once without them.
    pub(crate) reject_outliers: bool,
    /// A positive is also an outlier when its cosine to the others' mean is this far below the
    /// median.
    pub(crate) outlier_margin: f32,
    /// Iteration whose representations the adapted check uses (before memorisation).
    pub(crate) check_iteration: u32,
    /// A positive whose centre gap ([`Reference::centre_gap_mm`]) is this far (mm) from the
    /// references' median, and beyond 3 robust deviations, is set aside (0 = no depth check).
    pub(crate) gap_outlier_mm: f32,
    /// Probability per segment and step of hiding part of it (a random straight cut) in the
    /// step's gradient, so the head also matches partly occluded views; 0 = off.
    pub(crate) augment_occlusion: f32,
    /// Score lost per unit of log visible-area ratio outside the positives' range
    /// ([`SizePrior`]); 0 = rank by cosine alone.
    pub(crate) size_weight: f32,
    /// Lower end of the plausible area: this × the positives' 10th percentile (occlusion).
    pub(crate) size_lo_slack: f32,
    /// Upper end of the plausible area: this × the positives' 90th percentile.
    pub(crate) size_hi_slack: f32,
    /// How much of a segment's similarity comes from its nearest reference views
    /// ([`PrototypeMix`]) rather than from r* alone; 0 = r* only.
    pub(crate) prototype_weight: f32,
    /// Reference views (best first) averaged in the nearest-view term.
    pub(crate) prototype_top_k: usize,
    /// Seed of the head's initial weights.
    pub seed: u64,
    /// How the target segments are made consistent across the posed references between the
    /// centre round and the whole-object round.
    pub(crate) selection: SelectionParams,
}

impl Default for AdaptConfig {
    fn default() -> Self {
        Self {
            hidden: 64,
            out_dim: 32,
            tau: 0.07,
            learning_rate: 0.01,
            max_iterations: 100,
            stop_loss: 0.01,
            max_cells_per_segment: 48,
            reject_outliers: true,
            outlier_margin: 0.2,
            check_iteration: 5,
            gap_outlier_mm: 25.0,
            augment_occlusion: 0.5,
            size_weight: 0.3,
            size_lo_slack: 0.3,
            size_hi_slack: 1.3,
            prototype_weight: 1.0,
            prototype_top_k: 3,
            seed: 0,
            selection: SelectionParams::default(),
        }
    }
}

/// How segment representations are computed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
// Externally tagged (serde's default): the store's postcard encoding cannot read internal tags.
#[serde(rename_all = "snake_case")]
pub enum Representation {
    /// No adaptation: standardised frozen features, averaged (the "without adaptation" baseline).
    Frozen {
        /// Per-channel mean subtracted before averaging.
        mean: Vec<f32>,
        /// Per-channel 1/std.
        inv_std: Vec<f32>,
    },
    /// The adapted head.
    Head(Head),
}

/// Figures of one adaptation run, kept with the state for reporting.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AdaptStats {
    /// Adam steps taken (both rounds together).
    pub iterations: u32,
    /// Loss before the first step.
    pub initial_loss: f32,
    /// Loss after the last step.
    pub final_loss: f32,
    /// Positives used in the final round.
    pub positives: usize,
    /// Negatives used in the final round.
    pub negatives: usize,
    /// Reference indices whose positive was dropped as an outlier.
    pub dropped_references: Vec<usize>,
    /// Wall time of the whole adaptation, ms.
    pub elapsed_ms: f64,
    /// 10th percentile of the kept positives' cosine to the target.
    pub positive_similarity_p10: f32,
    /// 99th percentile of the negatives' cosine to the target.
    pub negative_similarity_p99: f32,
}

/// Everything the query stage needs to find the object again; plain data, serialisable.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AdaptedState {
    /// [`STATE_VERSION`] at creation.
    pub version: u32,
    /// Channels of the frozen features this state expects.
    pub feature_dim: usize,
    /// Frozen or adapted representation.
    pub representation: Representation,
    /// r*: the normalised mean of the positive representations.
    pub target: Vec<f32>,
    /// Score (cosine to `target` minus the size penalty) below which the object is reported
    /// as not present.
    pub present_threshold: f32,
    /// Visible-area plausibility applied at query time ([`SizePrior::off`] for none).
    pub size_prior: SizePrior,
    /// The kept positives' representations (one per reference view): r* averages views from
    /// all sides, so a query seen like one of them also scores by its nearest views.
    pub prototypes: Vec<Vec<f32>>,
    /// How cos(r*) and the nearest views are blended into a segment's similarity.
    pub prototype_mix: PrototypeMix,
    /// Statistics of the run.
    pub stats: AdaptStats,
}

/// Similarity of a segment to the object: `(1 − weight) · cos(r*) + weight · (mean of its
/// top_k cosines to the prototypes)`; weight 0 (or no prototypes) is cos(r*) alone.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PrototypeMix {
    /// Share of the nearest-view term, in [0, 1].
    pub weight: f32,
    /// Prototypes averaged in the nearest-view term (at least 1).
    pub top_k: usize,
}

impl PrototypeMix {
    /// r* alone (the paper's rule).
    pub const OFF: PrototypeMix = PrototypeMix {
        weight: 0.0,
        top_k: 1,
    };

    /// The blend of `cos_target` and the mean of the `top_k` largest of `cos_prototypes`
    /// (all of them when fewer); `cos_target` alone when off or without prototypes.
    pub fn blend(&self, cos_target: f32, cos_prototypes: &mut [f32]) -> f32 {
        if self.weight <= 0.0 || cos_prototypes.is_empty() {
            return cos_target;
        }
        let k = self.top_k.clamp(1, cos_prototypes.len());
        if k < cos_prototypes.len() {
            cos_prototypes.select_nth_unstable_by(k - 1, |a, b| b.total_cmp(a));
        }
        let near = cos_prototypes[..k].iter().sum::<f32>() / k as f32;
        (1.0 - self.weight) * cos_target + self.weight * near
    }
}

/// Milliseconds since `started`, rounded to the microsecond: a short decimal that every JSON
/// reader parses back to the same `f64` (long ones were misread by one ulp, so a persisted
/// state did not re-serialise identically).
fn elapsed_ms(started: std::time::Instant) -> f64 {
    (started.elapsed().as_secs_f64() * 1e6).round() / 1e3
}

/// Private normal sampler (Box–Muller), so no extra crate is needed.
mod rand_distr_normal {
    use rand::Rng;
    /// One N(0, 1) sample.
    pub fn standard_normal(rng: &mut impl Rng) -> f32 {
        let u1: f64 = rng.gen_range(f64::EPSILON..1.0);
        let u2: f64 = rng.gen();
        ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
    }
}

/// The cells of every segment of every reference as one batch: a column per kept cell.
struct Batch {
    /// Raw features, `dim × cells`.
    x: DMatrix<f32>,
    /// Per kept cell: weight within its segment (renormalised).
    weight: Vec<f32>,
    /// Per kept cell: its grid position (cell column, cell row), for occlusion augmentation.
    cell_xy: Vec<[f32; 2]>,
    /// Per segment: `(reference, segment index, first column, end column)`.
    segments: Vec<(usize, usize, usize, usize)>,
    /// Per segment: visible area, mm² (0 = unknown).
    area_mm2: Vec<f32>,
}

fn build_batch<'a>(
    refs: impl Iterator<Item = &'a Reference>,
    dim: usize,
    max_cells: usize,
) -> Batch {
    let mut cols: Vec<f32> = Vec::new();
    let mut weight = Vec::new();
    let mut cell_xy = Vec::new();
    let mut segments = Vec::new();
    let mut area_mm2 = Vec::new();
    for (r, re) in refs.enumerate() {
        for (s, sc) in re.segments.iter().enumerate() {
            if sc.cells.is_empty() {
                continue;
            }
            let start = weight.len();
            let stride = sc.cells.len().div_ceil(max_cells.max(1));
            let kept: Vec<(u32, f32)> = sc.cells.iter().step_by(stride).copied().collect();
            let total: f32 = kept.iter().map(|c| c.1).sum();
            let gw = re.features.width;
            for (cell, w) in kept {
                cols.extend_from_slice(re.features.descriptor(cell as usize));
                weight.push(w / total.max(1e-12));
                cell_xy.push([(cell % gw) as f32, (cell / gw) as f32]);
            }
            segments.push((r, s, start, weight.len()));
            area_mm2.push(sc.area_mm2);
        }
    }
    let n = weight.len();
    Batch {
        x: DMatrix::from_vec(dim, n, cols),
        weight,
        cell_xy,
        segments,
        area_mm2,
    }
}

fn standardisation(x: &DMatrix<f32>) -> (Vec<f32>, Vec<f32>) {
    let n = x.ncols().max(1) as f64;
    let mut mean = vec![0f32; x.nrows()];
    let mut inv_std = vec![1f32; x.nrows()];
    for k in 0..x.nrows() {
        let row = x.row(k);
        let m = row.iter().map(|&v| v as f64).sum::<f64>() / n;
        let var = row.iter().map(|&v| (v as f64 - m).powi(2)).sum::<f64>() / n;
        mean[k] = m as f32;
        inv_std[k] = 1.0 / (var.sqrt() as f32).max(1e-3);
    }
    (mean, inv_std)
}

fn standardise(x: &mut DMatrix<f32>, mean: &[f32], inv_std: &[f32]) {
    for mut col in x.column_iter_mut() {
        for k in 0..col.len() {
            col[k] = (col[k] - mean[k]) * inv_std[k];
        }
    }
}

/// Weighted per-segment means of `y` (`out × cells`) → `out × segments`.
fn segment_means(y: &DMatrix<f32>, batch: &Batch, weight: &[f32]) -> DMatrix<f32> {
    let mut m = DMatrix::zeros(y.nrows(), batch.segments.len());
    for (s, &(_, _, a, b)) in batch.segments.iter().enumerate() {
        let mut col = m.column_mut(s);
        for (c, &w) in weight.iter().enumerate().take(b).skip(a) {
            if w != 0.0 {
                col.axpy(w, &y.column(c), 1.0);
            }
        }
    }
    m
}

/// Columns divided by `sqrt(|m|² + ε²)` (ε = 1e-3): unit length in practice, but a segment whose
/// head outputs average to zero gets a bounded gradient instead of an infinite one.
fn normalise_columns(m: &DMatrix<f32>) -> (DMatrix<f32>, Vec<f32>) {
    let mut r = m.clone();
    let mut norms = Vec::with_capacity(m.ncols());
    for mut col in r.column_iter_mut() {
        let n = (col.norm_squared() + 1e-6).sqrt();
        col /= n;
        norms.push(n);
    }
    (r, norms)
}

/// Positive and negative segment indices (into `batch.segments`), skipping dropped references.
fn split(refs: &[Reference], batch: &Batch, dropped: &[usize]) -> (Vec<usize>, Vec<usize>) {
    let (mut pos, mut neg) = (Vec::new(), Vec::new());
    for (k, &(r, s, _, _)) in batch.segments.iter().enumerate() {
        if refs[r].positive.is_none() || dropped.contains(&r) {
            // The object is somewhere in this frame, unknown where: not a clean negative either.
            continue;
        }
        if refs[r].positive == Some(s) {
            pos.push(k);
        } else {
            neg.push(k);
        }
    }
    (pos, neg)
}

fn check_refs(refs: &[Reference]) -> Result<usize> {
    let Some(first) = refs.first() else {
        return Err(Error::invalid(
            "references",
            "at least one reference is needed",
        ));
    };
    let dim = first.features.dim;
    for (i, r) in refs.iter().enumerate() {
        if r.features.dim != dim {
            return Err(Error::invalid(
                format!("references[{i}].features"),
                format!(
                    "has {} channels, the first reference has {dim}",
                    r.features.dim
                ),
            ));
        }
        if let Some(p) = r.positive {
            if p >= r.segments.len() {
                return Err(Error::invalid(
                    format!("references[{i}].positive"),
                    format!("index {p} but the frame has {} segments", r.segments.len()),
                ));
            }
        }
    }
    if refs.iter().all(|r| r.positive.is_none()) {
        return Err(Error::FailedPrecondition(
            "no reference has a positive segment (object centre projects onto no segment)".into(),
        ));
    }
    Ok(dim)
}

fn mean_direction(r: &DMatrix<f32>, cols: &[usize]) -> Vec<f32> {
    let mut t = DVector::<f32>::zeros(r.nrows());
    for &c in cols {
        t += r.column(c);
    }
    let n = t.norm().max(1e-12);
    (t / n).iter().copied().collect()
}

fn percentile(mut v: Vec<f32>, q: f32) -> f32 {
    if v.is_empty() {
        return -1.0;
    }
    v.sort_by(f32::total_cmp);
    let k = ((v.len() - 1) as f32 * q).round() as usize;
    v[k]
}

/// Threshold between what the references say a present object and an absent one look like:
/// a quarter of the way from the negatives' 95th percentile to the weakest positive, leaning
/// towards "present" because queries come from other viewpoints than the references.
fn threshold_from(pos_sims: &[f32], neg_sims: &[f32]) -> (f32, f32, f32) {
    let lo = percentile(neg_sims.to_vec(), 0.95);
    let hi = pos_sims.iter().copied().fold(f32::INFINITY, f32::min);
    let thr = if hi > lo {
        lo + 0.25 * (hi - lo)
    } else {
        hi - 0.05
    };
    (thr, hi, lo)
}

#[allow(clippy::too_many_arguments)]
fn finish(
    representation: Representation,
    r: &DMatrix<f32>,
    batch: &Batch,
    pos: &[usize],
    neg: &[usize],
    dim: usize,
    size_prior: SizePrior,
    mix: PrototypeMix,
    mut stats: AdaptStats,
) -> AdaptedState {
    let target = mean_direction(r, pos);
    let t = DVector::from_vec(target.clone());
    // The threshold sees the scores the query will see: the blended similarity minus the size
    // penalty. A positive is compared with the other positives' views only (it is one of the
    // prototypes itself), as a query from a new viewpoint would be.
    let sims = |cols: &[usize], leave_out: bool| {
        cols.iter()
            .map(|&c| {
                let rc = r.column(c);
                let mut near: Vec<f32> = pos
                    .iter()
                    .filter(|&&p| !(leave_out && p == c))
                    .map(|&p| rc.dot(&r.column(p)))
                    .collect();
                mix.blend(rc.dot(&t), &mut near) - size_prior.penalty(batch.area_mm2[c])
            })
            .collect::<Vec<_>>()
    };
    let (thr, hi, lo) = threshold_from(&sims(pos, true), &sims(neg, false));
    stats.positives = pos.len();
    stats.negatives = neg.len();
    stats.positive_similarity_p10 = hi;
    stats.negative_similarity_p99 = lo;
    // Kept whatever the mix, so a state can be re-scored under another one (eval-seg's grid).
    let prototypes = pos
        .iter()
        .map(|&p| r.column(p).iter().copied().collect())
        .collect();
    AdaptedState {
        version: STATE_VERSION,
        feature_dim: dim,
        representation,
        target,
        present_threshold: thr,
        size_prior,
        prototypes,
        prototype_mix: mix,
        stats,
    }
}

/// The "without adaptation" state: r* = normalised mean of the standardised frozen features of
/// the positives.
pub fn frozen(refs: &[Reference]) -> Result<AdaptedState> {
    let started = std::time::Instant::now();
    let dim = check_refs(refs)?;
    let mut batch = build_batch(refs.iter(), dim, usize::MAX);
    let (mean, inv_std) = standardisation(&batch.x);
    standardise(&mut batch.x, &mean, &inv_std);
    let (r, _) = normalise_columns(&segment_means(&batch.x, &batch, &batch.weight));
    let (pos, neg) = split(refs, &batch, &[]);
    let stats = AdaptStats {
        iterations: 0,
        initial_loss: f32::NAN,
        final_loss: f32::NAN,
        positives: 0,
        negatives: 0,
        dropped_references: vec![],
        elapsed_ms: elapsed_ms(started),
        positive_similarity_p10: 0.0,
        negative_similarity_p99: 0.0,
    };
    let mut state = finish(
        Representation::Frozen { mean, inv_std },
        &r,
        &batch,
        &pos,
        &neg,
        dim,
        SizePrior::off(),
        PrototypeMix::OFF,
        stats,
    );
    // NaN does not survive JSON; the frozen state has no loss.
    state.stats.initial_loss = 0.0;
    state.stats.final_loss = 0.0;
    Ok(state)
}

/// Adapts a fresh head (seeded) to the references; see the module docs.
pub fn adapt(refs: &[Reference], cfg: &AdaptConfig) -> Result<AdaptedState> {
    let started = std::time::Instant::now();
    let dim = check_refs(refs)?;
    if cfg.hidden == 0 || cfg.out_dim == 0 {
        return Err(Error::invalid("adapt.hidden/out_dim", "must be > 0"));
    }
    if !(cfg.tau > 0.0 && cfg.tau.is_finite()) {
        return Err(Error::invalid("adapt.tau", "must be finite and > 0"));
    }
    if !(cfg.learning_rate > 0.0 && cfg.learning_rate.is_finite()) {
        return Err(Error::invalid(
            "adapt.learning_rate",
            "must be finite and > 0",
        ));
    }
    let mut batch = build_batch(refs.iter(), dim, cfg.max_cells_per_segment);
    let (mean, inv_std) = standardisation(&batch.x);
    standardise(&mut batch.x, &mean, &inv_std);

    // Positives that the frozen features already contradict (another segment of the same frame
    // matches the other references' consensus better) are set aside before adapting.
    let mut dropped: Vec<usize> = Vec::new();
    if cfg.reject_outliers {
        let (r0, _) = normalise_columns(&segment_means(&batch.x, &batch, &batch.weight));
        let (pos0, _) = split(refs, &batch, &[]);
        if pos0.len() >= 3 {
            dropped = suspects(&r0, &batch, &pos0, cfg.outlier_margin);
        }
        // Frozen features that contradict many positives say more about the features than about
        // the positives: trust the check only when it agrees with most of them.
        if pos0.len() - dropped.len() < 2 || dropped.len() as f32 > 0.3 * pos0.len() as f32 {
            dropped.clear();
        }
        for r in depth_suspects(refs, cfg.gap_outlier_mm) {
            if !dropped.contains(&r) {
                dropped.push(r);
            }
        }
    }
    let mut total_iters = 0;
    let mut initial_loss = f32::NAN;
    for round in 0..2 {
        let (pos, neg) = split(refs, &batch, &dropped);
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        let mut head = Head::init(
            dim,
            cfg.hidden,
            cfg.out_dim,
            mean.clone(),
            inv_std.clone(),
            &mut || standard_normal(&mut rng),
        );
        let mut adam = head::Adam::new(&head, cfg.learning_rate);
        let mut aug_rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x05EE_DA06);
        let mut loss_now = f32::NAN;
        let mut early: Option<DMatrix<f32>> = None;
        for it in 0..=cfg.max_iterations {
            let fw = head.forward_standardised(&batch.x);
            // The stop test sees the whole segments; the step may see occluded ones.
            let m = segment_means(&fw.y, &batch, &batch.weight);
            let (r, norms) = normalise_columns(&m);
            if it == cfg.check_iteration {
                early = Some(r.clone());
            }
            // With augmentation the step's gradient comes from the occluded representations
            // below, so the whole segments' gradient is not worked out.
            let (loss, d_r) = if cfg.augment_occlusion > 0.0 {
                (info_nce_loss(&r, &pos, &neg, cfg.tau), None)
            } else {
                let (loss, d_r) = info_nce(&r, &pos, &neg, cfg.tau);
                (loss, Some(d_r))
            };
            if initial_loss.is_nan() {
                initial_loss = loss;
            }
            loss_now = loss;
            tracing::trace!(it, loss, "adaptation step");
            if loss < cfg.stop_loss || it == cfg.max_iterations {
                break;
            }
            let (weight, r, norms, d_r) = if cfg.augment_occlusion > 0.0 {
                let w = occluded_weights(&batch, cfg.augment_occlusion, &mut aug_rng);
                let (r, norms) = normalise_columns(&segment_means(&fw.y, &batch, &w));
                let (_, d_r) = info_nce(&r, &pos, &neg, cfg.tau);
                (w, r, norms, d_r)
            } else {
                let d_r = d_r.expect("the gradient is worked out without augmentation");
                (batch.weight.clone(), r, norms, d_r)
            };
            let d_m = d_m_from_d_r(&r, &norms, &d_r);
            let grads = head.backward(&batch.x, &fw, &d_m, &|c| {
                let s = batch.segments.partition_point(|seg| seg.3 <= c);
                (s, weight[c])
            });
            adam.step(&mut head, &grads);
            total_iters += 1;
        }
        let fw = head.forward_standardised(&batch.x);
        let (r, _) = normalise_columns(&segment_means(&fw.y, &batch, &batch.weight));
        if cfg.reject_outliers && round == 0 && pos.len() >= 3 {
            // Checked on the early representation: a head learns what the positives share before
            // it memorises the odd ones out.
            let more = suspects(
                early.as_ref().unwrap_or(&r),
                &batch,
                &pos,
                cfg.outlier_margin,
            );
            if !more.is_empty() && more.len() as f32 <= 0.3 * pos.len() as f32 {
                tracing::debug!(?more, "re-adapting without outlier positives");
                dropped.extend(more);
                continue;
            }
        }
        let stats = AdaptStats {
            iterations: total_iters,
            initial_loss,
            final_loss: loss_now,
            positives: 0,
            negatives: 0,
            dropped_references: {
                let mut d = dropped.clone();
                d.sort_unstable();
                d
            },
            elapsed_ms: elapsed_ms(started),
            positive_similarity_p10: 0.0,
            negative_similarity_p99: 0.0,
        };
        tracing::debug!(iterations = total_iters, loss = loss_now, "adapted head");
        let areas: Vec<f32> = pos.iter().map(|&k| batch.area_mm2[k]).collect();
        let prior = SizePrior::from_areas(
            &areas,
            cfg.size_weight,
            cfg.size_lo_slack,
            cfg.size_hi_slack,
        );
        return Ok(finish(
            Representation::Head(head),
            &r,
            &batch,
            &pos,
            &neg,
            dim,
            prior,
            PrototypeMix {
                weight: cfg.prototype_weight.clamp(0.0, 1.0),
                top_k: cfg.prototype_top_k.max(1),
            },
            stats,
        ));
    }
    unreachable!("the second round always returns")
}

/// Back through the column normalisation: dm = (I − r rᵀ) dr / |m|.
fn d_m_from_d_r(r: &DMatrix<f32>, norms: &[f32], d_r: &DMatrix<f32>) -> DMatrix<f32> {
    let mut d_m = d_r.clone();
    for (s, mut col) in d_m.column_iter_mut().enumerate() {
        let rc = r.column(s);
        let dot = rc.dot(&col);
        col.axpy(-dot, &rc, 1.0);
        col /= norms[s];
    }
    d_m
}

#[cfg(test)]
mod tests;
