//! The identification experiment of `eval-seg` and its printing, plus label dumps.

use super::{build_references, pick_references, query_outcome, states, Args, Processed};
use anyhow::Result;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use sa6d::vision::adapt::{self, AdaptConfig};
use std::collections::BTreeSet;
use std::path::Path;

/// Tally of one variant (adapted, frozen, wrong positives).
#[derive(Default)]
pub struct Tally {
    pub queries: usize,
    pub correct: usize,
    pub present: usize,
    pub absent_queries: usize,
    pub absent_rejected: usize,
}

impl Tally {
    pub fn rate(&self) -> f64 {
        self.correct as f64 / self.queries.max(1) as f64
    }
}

/// Everything the identification run measured.
#[derive(Default)]
pub struct IdentReport {
    pub adapted: Tally,
    pub frozen: Tally,
    pub wrong: Tally,
    pub objects: usize,
    pub refs_used: Vec<usize>,
    pub positive_ok: usize,
    pub positive_total: usize,
    pub adapt_ms: Vec<f64>,
    pub adapt_iters: Vec<f64>,
    pub dropped_wrong: usize,
    pub planted_wrong: usize,
    pub per_object: Vec<(u32, usize, f64, f64, f64)>,
}

pub fn identification(
    args: &Args,
    ref_pool: &[&Processed],
    query_pool: &[&Processed],
) -> Result<IdentReport> {
    let mut rep = IdentReport::default();
    let objects: BTreeSet<u32> = query_pool
        .iter()
        .flat_map(|p| p.gt.iter().map(|g| g.obj_id))
        .collect();
    let cfg = AdaptConfig {
        max_iterations: args.max_iterations,
        seed: args.seed,
        ..AdaptConfig::default()
    };
    for &obj in &objects {
        let mut rng = ChaCha8Rng::seed_from_u64(args.seed ^ (obj as u64).wrapping_mul(0x9E37_79B9));
        let chosen = pick_references(ref_pool, obj, args.refs, &mut rng);
        if chosen.len() < 2 {
            continue;
        }
        let refs = build_references(&chosen, &[])?;
        for (r, (p, k)) in refs.iter().zip(&chosen) {
            rep.positive_total += 1;
            if let Some(s) = r.positive {
                if p.seg.iou_with(s as u32 + 1, &p.gt[*k].mask_visib)? >= 0.5 {
                    rep.positive_ok += 1;
                }
            }
        }
        let n_wrong = (args.wrong_positives * chosen.len() as f64).round() as usize;
        let mut idx: Vec<usize> = (0..chosen.len()).collect();
        idx.shuffle(&mut rng);
        let wrong_idx: Vec<usize> = idx[..n_wrong].to_vec();
        let refs_wrong = build_references(&chosen, &wrong_idx)?;
        let (adapted, frozen) = match states(&refs, &cfg) {
            Ok(s) => s,
            Err(e) => {
                eprintln!("object {obj}: adaptation failed: {e}");
                continue;
            }
        };
        let wrong = adapt::adapt(&refs_wrong, &cfg)?;
        rep.planted_wrong += n_wrong;
        rep.dropped_wrong += wrong
            .stats
            .dropped_references
            .iter()
            .filter(|r| wrong_idx.contains(r))
            .count();
        rep.adapt_ms.push(adapted.stats.elapsed_ms);
        rep.adapt_iters.push(adapted.stats.iterations as f64);
        rep.refs_used.push(chosen.len());
        rep.objects += 1;
        let (mut na, mut nf, mut nw, mut nq) = (0, 0, 0, 0);
        for p in query_pool {
            let ks: Vec<usize> = (0..p.gt.len()).filter(|&k| p.gt[k].obj_id == obj).collect();
            if ks.is_empty() {
                // The object is absent: a good state says so.
                for (t, s) in [
                    (&mut rep.adapted, &adapted),
                    (&mut rep.frozen, &frozen),
                    (&mut rep.wrong, &wrong),
                ] {
                    let id = sa6d::vision::identify::identify(s, &p.seg, &p.features, None)?;
                    t.absent_queries += 1;
                    t.absent_rejected += (!id.present) as usize;
                }
                continue;
            }
            for k in ks {
                if !p.visible(k, args.min_visib) {
                    continue;
                }
                nq += 1;
                for (t, s, n) in [
                    (&mut rep.adapted, &adapted, &mut na),
                    (&mut rep.frozen, &frozen, &mut nf),
                    (&mut rep.wrong, &wrong, &mut nw),
                ] {
                    let (iou, present, _) = query_outcome(s, p, k)?;
                    t.queries += 1;
                    t.present += present as usize;
                    if iou >= 0.5 {
                        t.correct += 1;
                        *n += 1;
                    }
                }
            }
        }
        tracing::debug!(
            obj,
            iters = adapted.stats.iterations,
            loss = adapted.stats.final_loss,
            "object done"
        );
        let r = |n: usize| n as f64 / nq.max(1) as f64;
        rep.per_object.push((obj, nq, r(na), r(nf), r(nw)));
    }
    Ok(rep)
}

pub fn print_identification(rep: &IdentReport) {
    let refs = rep.refs_used.iter().sum::<usize>() as f64 / rep.refs_used.len().max(1) as f64;
    println!(
        "identification: {} objects, {:.1} references each on average, {} queries (chosen segment IoU >= 0.5 with the visible mask)",
        rep.objects, refs, rep.adapted.queries
    );
    println!(
        "  reference positives (projected centre) with IoU >= 0.5: {}/{}",
        rep.positive_ok, rep.positive_total
    );
    for (name, t) in [
        ("adapted", &rep.adapted),
        ("frozen", &rep.frozen),
        ("wrong-pos", &rep.wrong),
    ] {
        println!(
            "  {name:<9} correct {:.3}  flagged present {:.3}  absent frames rejected {}/{}",
            t.rate(),
            t.present as f64 / t.queries.max(1) as f64,
            t.absent_rejected,
            t.absent_queries
        );
    }
    println!(
        "  wrong positives planted {}, dropped by the outlier check {}",
        rep.planted_wrong, rep.dropped_wrong
    );
    println!(
        "adaptation: mean {:.0} ms (max {:.0} ms), mean {:.1} iterations, for {:.1} references",
        super::mean(&rep.adapt_ms),
        rep.adapt_ms.iter().copied().fold(0.0, f64::max),
        super::mean(&rep.adapt_iters),
        refs
    );
    println!("  per object (id, queries, adapted, frozen, wrong-pos):");
    for (o, n, a, f, w) in &rep.per_object {
        println!("    {o:>3} {n:>4}  {a:.3} {f:.3} {w:.3}");
    }
}

/// Writes `<scene>_<im>.png`: segments in distinct colours, unsegmented pixels dimmed.
pub fn dump_labels(
    dir: &Path,
    f: &super::load::GtFrame,
    seg: &sa6d::vision::Segmentation,
) -> Result<()> {
    std::fs::create_dir_all(dir)?;
    let mut img = f.frame.rgb.clone();
    for (i, px) in img.pixels_mut().enumerate() {
        let l = seg.labels[i];
        if l == 0 {
            px.0 = px.0.map(|c| c / 4);
        } else {
            let h = l.wrapping_mul(2_654_435_761);
            let col = [(h >> 24) as u8, (h >> 16) as u8, (h >> 8) as u8];
            for k in 0..3 {
                px.0[k] = ((px.0[k] as u16 + col[k] as u16 * 2) / 3) as u8;
            }
        }
    }
    img.save(dir.join(format!("{:06}_{:06}.png", f.scene_id, f.im_id)))?;
    Ok(())
}
