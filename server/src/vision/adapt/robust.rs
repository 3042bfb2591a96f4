//! Robustness during adaptation: occlusion augmentation of the cell weights and the checks that
//! set wrong positives aside (centre depth, consensus of the other references).

use super::{percentile, Batch, Reference};
use nalgebra::{DMatrix, DVector};
use rand_chacha::ChaCha8Rng;

/// Cell weights of one augmented step: with probability `p`, a segment loses the cells on one
/// side of a random line through it (keeping 40–100 % of its extent), as an occluder would
/// hide them; kept weights are renormalised.
pub(super) fn occluded_weights(batch: &Batch, p: f32, rng: &mut ChaCha8Rng) -> Vec<f32> {
    use rand::Rng;
    let mut w = batch.weight.clone();
    if p <= 0.0 {
        return w;
    }
    for &(_, _, a, b) in &batch.segments {
        if b - a < 4 || rng.gen::<f32>() >= p {
            continue;
        }
        let ang = rng.gen_range(0.0..std::f32::consts::TAU);
        let (dx, dy) = (ang.cos(), ang.sin());
        let proj: Vec<f32> = (a..b)
            .map(|c| batch.cell_xy[c][0] * dx + batch.cell_xy[c][1] * dy)
            .collect();
        let (lo, hi) = proj
            .iter()
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(l, h), &v| {
                (l.min(v), h.max(v))
            });
        let cut = lo + (hi - lo) * rng.gen_range(0.4..1.0);
        let mut total = 0.0;
        for (k, c) in (a..b).enumerate() {
            if proj[k] > cut {
                w[c] = 0.0;
            }
            total += w[c];
        }
        if total <= 0.0 {
            w[a..b].copy_from_slice(&batch.weight[a..b]);
            continue;
        }
        for v in &mut w[a..b] {
            *v /= total;
        }
    }
    w
}

/// References whose positive lies much further in front of the object centre (or behind it)
/// than in the others: the projected centre hit an occluder or the background. Robust: median
/// and median absolute deviation; never more than a third of the positives.
pub(super) fn depth_suspects(refs: &[Reference], min_mm: f32) -> Vec<usize> {
    if min_mm <= 0.0 {
        return Vec::new();
    }
    let gaps: Vec<(usize, f32)> = refs
        .iter()
        .enumerate()
        .filter(|(_, r)| r.positive.is_some())
        .filter_map(|(i, r)| r.centre_gap_mm.map(|g| (i, g)))
        .collect();
    if gaps.len() < 4 {
        return Vec::new();
    }
    let med = percentile(gaps.iter().map(|g| g.1).collect(), 0.5);
    let mad = percentile(gaps.iter().map(|g| (g.1 - med).abs()).collect(), 0.5);
    let limit = min_mm.max(3.0 * 1.4826 * mad);
    let mut out: Vec<(f32, usize)> = gaps
        .iter()
        .filter(|g| (g.1 - med).abs() > limit)
        .map(|g| ((g.1 - med).abs(), g.0))
        .collect();
    out.sort_by(|a, b| b.0.total_cmp(&a.0));
    out.truncate(gaps.len() / 3);
    out.into_iter().map(|o| o.1).collect()
}

/// References (indices) whose positive looks wrong under representations `r`: with t the
/// normalised mean of the *other* positives, another segment of the same frame scores higher
/// against t, or the positive's score is `margin` below the median positive score.
pub(super) fn suspects(r: &DMatrix<f32>, batch: &Batch, pos: &[usize], margin: f32) -> Vec<usize> {
    // Centred first: early in training all segments share one dominant direction.
    let mut centre = DVector::<f32>::zeros(r.nrows());
    for c in r.column_iter() {
        centre += c;
    }
    centre /= r.ncols().max(1) as f32;
    let mut rc = r.clone();
    for mut c in rc.column_iter_mut() {
        c -= &centre;
        let n = c.norm().max(1e-12);
        c /= n;
    }
    let r = &rc;
    let mut sum = DVector::<f32>::zeros(r.nrows());
    for &p in pos {
        sum += r.column(p);
    }
    let scored: Vec<(usize, f32, f32)> = pos
        .iter()
        .map(|&p| {
            let others = &sum - r.column(p);
            let t = &others / others.norm().max(1e-12);
            let own = r.column(p).dot(&t);
            let frame = batch.segments[p].0;
            let rival = batch
                .segments
                .iter()
                .enumerate()
                .filter(|(k, s)| s.0 == frame && *k != p)
                .map(|(k, _)| r.column(k).dot(&t))
                .fold(f32::NEG_INFINITY, f32::max);
            (frame, own, rival)
        })
        .collect();
    let med = percentile(scored.iter().map(|s| s.1).collect(), 0.5);
    scored
        .iter()
        .filter(|(_, own, rival)| rival > own || *own < med - margin)
        .map(|(frame, _, _)| *frame)
        .collect()
}
