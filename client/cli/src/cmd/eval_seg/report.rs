//! The identification experiment of `eval-seg` and its printing, plus label dumps.

use super::{
    build_references, pick_references, query_outcome, whole_object_targets, Args, Processed,
};
use anyhow::{Context, Result};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use sa6d::engine::EngineConfig;
use sa6d::vision::adapt;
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

/// How one object's adaptation ended: (object id, iterations, final loss, positives set aside),
/// each pair as (centre round, whole-object round).
pub type AdaptEnd = (u32, [u32; 2], [f32; 2], [usize; 2]);

/// Everything the identification run measured.
#[derive(Default)]
pub struct IdentReport {
    pub adapted: Tally,
    /// Adapted once on the projected centres' segments (no whole-object round).
    pub centre: Tally,
    pub frozen: Tally,
    /// Frozen features ranked with the adapted state's size prior: what the size prior alone
    /// gives, so the adaptation's own share can be told apart.
    pub frozen_size: Tally,
    pub wrong: Tally,
    pub objects: usize,
    /// How the references were drawn (`random` or `fps`).
    pub ref_select: String,
    pub refs_used: Vec<usize>,
    pub positive_ok: usize,
    pub positive_total: usize,
    /// References whose whole-object target (selected segments) has IoU >= 0.5 with the GT.
    pub whole_ok: usize,
    pub adapt_ms: Vec<f64>,
    pub adapt_iters: Vec<f64>,
    pub dropped_wrong: usize,
    pub planted_wrong: usize,
    pub per_object: Vec<(u32, usize, f64, f64, f64, f64, f64)>,
    /// Per object: iterations and final loss of the centre and the whole-object round, and the
    /// references whose positive was set aside (centre, whole) — how the adaptation ended.
    pub per_object_adapt: Vec<AdaptEnd>,
    pub targets_file: bool,
    /// Why adapted queries failed: no segment reaches IoU 0.5 with the target (segmentation),
    /// the chosen segment lies mostly on the target (a part of it), or on something else.
    pub fail_segmentation: usize,
    pub fail_part: usize,
    pub fail_other: usize,
}

pub fn identification(
    args: &Args,
    config: &EngineConfig,
    ref_pool: &[&Processed],
    query_pool: &[&Processed],
) -> Result<IdentReport> {
    let mut rep = IdentReport::default();
    let mut objects: BTreeSet<u32> = query_pool
        .iter()
        .flat_map(|p| p.gt.iter().map(|g| g.obj_id))
        .collect();
    // A dataset that names its targets (BOP `test_targets_bop19.json`) is scored on those only;
    // the rest are clutter.
    let targets_path = args.dataset.join("test_targets_bop19.json");
    if targets_path.is_file() {
        let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&targets_path)?)?;
        let named: BTreeSet<u32> = v
            .as_array()
            .map(|a| {
                a.iter()
                    .filter_map(|t| t.get("obj_id").and_then(|o| o.as_u64()).map(|o| o as u32))
                    .collect()
            })
            .unwrap_or_default();
        if !named.is_empty() {
            objects.retain(|o| named.contains(o));
            rep.targets_file = true;
        }
    }
    let mut cfg = config.adapt.clone();
    cfg.seed = args.seed;
    let opts = config.query.identify;
    let ref_select: sa6d::engine::select::RefSelect = args.ref_select.parse()?;
    rep.ref_select = args.ref_select.clone();
    let rng_of =
        |obj: u32| ChaCha8Rng::seed_from_u64(args.seed ^ (obj as u64).wrapping_mul(0x9E37_79B9));
    for &obj in &objects {
        let mut rng = rng_of(obj);
        let chosen = pick_references(ref_pool, obj, args.refs, ref_select, args.seed, &mut rng)?;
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
        let started = std::time::Instant::now();
        let targets = match whole_object_targets(&chosen, &refs, &cfg) {
            Ok(t) => t,
            Err(e) => {
                eprintln!("object {obj}: adaptation failed: {e}");
                continue;
            }
        };
        for ((p, k), m) in chosen.iter().zip(&targets.selection.masks) {
            let g = &p.gt[*k].mask_visib;
            let (mut i, mut u) = (0u64, 0u64);
            for (&a, &b) in m.iter().zip(g) {
                i += (a && b) as u64;
                u += (a || b) as u64;
            }
            rep.whole_ok += (i as f64 >= 0.5 * u.max(1) as f64) as usize;
        }
        let centre = targets.centre_state.clone();
        // The baseline sees the same positives as the adapted state.
        let frozen = adapt::frozen(&targets.references)?;
        // Both adaptation rounds and the selection between them, as registration runs them.
        let whole_ms = started.elapsed().as_secs_f64() * 1e3;
        let whole_iters = targets.centre_state.stats.iterations + targets.state.stats.iterations;
        rep.per_object_adapt.push((
            obj,
            [
                targets.centre_state.stats.iterations,
                targets.state.stats.iterations,
            ],
            [
                targets.centre_state.stats.final_loss,
                targets.state.stats.final_loss,
            ],
            [
                targets.centre_state.stats.dropped_references.len(),
                targets.state.stats.dropped_references.len(),
            ],
        ));
        let adapted = targets.state;
        let wrong_targets = whole_object_targets(&chosen, &refs_wrong, &cfg)?;
        let wrong = wrong_targets.state;
        let mut frozen_size = frozen.clone();
        frozen_size.size_prior = adapted.size_prior.clone();
        rep.planted_wrong += n_wrong;
        rep.dropped_wrong += wrong_targets
            .centre_state
            .stats
            .dropped_references
            .iter()
            .filter(|r| wrong_idx.contains(r))
            .count();
        rep.adapt_ms.push(whole_ms);
        rep.adapt_iters.push(whole_iters as f64);
        rep.refs_used.push(chosen.len());
        rep.objects += 1;
        let (mut na, mut nc, mut nf, mut nfs, mut nw, mut nq) = (0, 0, 0, 0, 0, 0);
        for p in query_pool {
            let ks: Vec<usize> = (0..p.gt.len()).filter(|&k| p.gt[k].obj_id == obj).collect();
            if ks.is_empty() {
                // The object is absent: a good state says so.
                for (t, s) in [
                    (&mut rep.adapted, &adapted),
                    (&mut rep.centre, &centre),
                    (&mut rep.frozen, &frozen),
                    (&mut rep.frozen_size, &frozen_size),
                    (&mut rep.wrong, &wrong),
                ] {
                    let id = sa6d::vision::identify::identify_with(s, &p.seg, &p.features, &opts)?;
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
                for (v, (t, s, n)) in [
                    (&mut rep.adapted, &adapted, &mut na),
                    (&mut rep.centre, &centre, &mut nc),
                    (&mut rep.frozen, &frozen, &mut nf),
                    (&mut rep.frozen_size, &frozen_size, &mut nfs),
                    (&mut rep.wrong, &wrong, &mut nw),
                ]
                .into_iter()
                .enumerate()
                {
                    let (iou, present, chosen) = query_outcome(s, &opts, p, k)?;
                    t.queries += 1;
                    t.present += present as usize;
                    if iou >= 0.5 {
                        t.correct += 1;
                        *n += 1;
                    } else if v == 0 {
                        let mask = &p.gt[k].mask_visib;
                        if p.seg.best_iou(mask)?.1 < 0.5 {
                            rep.fail_segmentation += 1;
                        } else if chosen.is_some_and(|c| on_mask_share(&p.seg, c, mask) > 0.5) {
                            rep.fail_part += 1;
                        } else {
                            rep.fail_other += 1;
                        }
                        if args.explain {
                            explain(s, &opts, p, k, chosen)?;
                        }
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
        rep.per_object
            .push((obj, nq, r(na), r(nc), r(nf), r(nfs), r(nw)));
    }
    Ok(rep)
}

pub fn print_identification(rep: &IdentReport) {
    let refs = rep.refs_used.iter().sum::<usize>() as f64 / rep.refs_used.len().max(1) as f64;
    println!(
        "identification: {} objects, {:.1} references each on average ({}), {} queries (chosen segment IoU >= 0.5 with the visible mask)",
        rep.objects, refs, rep.ref_select, rep.adapted.queries
    );
    if rep.targets_file {
        println!("  objects: the targets named in test_targets_bop19.json");
    }
    println!(
        "  reference positives (projected centre) with IoU >= 0.5: {}/{}",
        rep.positive_ok, rep.positive_total
    );
    println!(
        "  reference whole-object targets (cross-view selection) with IoU >= 0.5: {}/{}",
        rep.whole_ok, rep.positive_total
    );
    for (name, t) in [
        ("adapted", &rep.adapted),
        ("centre", &rep.centre),
        ("frozen", &rep.frozen),
        ("frozen+sz", &rep.frozen_size),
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
        "  adapted failures: {} no segment with IoU >= 0.5, {} chose a part of the target, {} chose another segment",
        rep.fail_segmentation, rep.fail_part, rep.fail_other
    );
    println!(
        "  wrong positives planted {}, dropped by the outlier check {}",
        rep.planted_wrong, rep.dropped_wrong
    );
    println!(
        "adaptation (both rounds and the target selection): mean {:.0} ms (max {:.0} ms), mean {:.1} iterations, for {:.1} references",
        super::mean(&rep.adapt_ms),
        rep.adapt_ms.iter().copied().fold(0.0, f64::max),
        super::mean(&rep.adapt_iters),
        refs
    );
    println!("  per object (id, queries, adapted, centre, frozen, frozen+size, wrong-pos):");
    for (o, n, a, c, f, fs, w) in &rep.per_object {
        println!("    {o:>3} {n:>4}  {a:.3} {c:.3} {f:.3} {fs:.3} {w:.3}");
    }
    println!("  adaptation per object (id, iterations centre/whole, final loss centre/whole, positives set aside centre/whole):");
    for (o, it, loss, dropped) in &rep.per_object_adapt {
        println!(
            "    {o:>3}  {}/{}  {:.4}/{:.4}  {}/{}",
            it[0], it[1], loss[0], loss[1], dropped[0], dropped[1]
        );
    }
}

/// Share of segment `id`'s pixels that lie on `mask`.
fn on_mask_share(seg: &sa6d::vision::Segmentation, id: u32, mask: &[bool]) -> f64 {
    let (mut on, mut all) = (0u64, 0u64);
    for (&l, &m) in seg.labels.iter().zip(mask) {
        if l == id {
            all += 1;
            on += m as u64;
        }
    }
    on as f64 / all.max(1) as f64
}

/// Writes `<scene>_<im>.png`: segments in distinct colours, unsegmented pixels dimmed; and
/// `<scene>_<im>_labels.png`, the labels as 16-bit grey values.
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
            for (c, k) in px.0.iter_mut().zip(col) {
                *c = ((*c as u16 + k as u16 * 2) / 3) as u8;
            }
        }
    }
    img.save(dir.join(format!("{:06}_{:06}.png", f.scene_id, f.im_id)))?;
    // The raw labels too (16-bit grey, label = value), for scripts that compare with the masks.
    let raw: Vec<u16> = seg
        .labels
        .iter()
        .map(|&l| l.min(u16::MAX as u32) as u16)
        .collect();
    let labels = image::ImageBuffer::<image::Luma<u16>, _>::from_raw(seg.width, seg.height, raw)
        .context("label image size")?;
    labels.save(dir.join(format!("{:06}_{:06}_labels.png", f.scene_id, f.im_id)))?;
    Ok(())
}

/// One diagnostic line for a failed query: the chosen and the best-IoU segment with their
/// metric area, cosine and rank, and which GT object the chosen segment mostly covers.
fn explain(
    state: &sa6d::vision::AdaptedState,
    opts: &sa6d::vision::identify::IdentifyOptions,
    p: &Processed,
    k: usize,
    chosen: Option<u32>,
) -> Result<()> {
    let id = sa6d::vision::identify::identify_with(state, &p.seg, &p.features, opts)?;
    let g = &p.gt[k];
    let (best, best_iou) = p.seg.best_iou(&g.mask_visib)?;
    let area = |s: u32| -> f64 { p.seg.segments[s as usize - 1].area_mm2 as f64 / 100.0 };
    let cos_rank = |s: u32| {
        id.scores
            .iter()
            .position(|x| x.0 == s)
            .map(|r| (id.scores[r].1, r))
            .unwrap_or((f32::NAN, 99))
    };
    let on_obj = |s: u32| -> String {
        let mut best = (0.0, "bg".to_string());
        for h in &p.gt {
            let sh = on_mask_share(&p.seg, s, &h.mask_visib);
            if sh > best.0 {
                best = (sh, format!("{}({:.2})", h.obj_id, sh));
            }
        }
        best.1
    };
    let c = chosen.unwrap_or(0);
    let (cc, _) = if c > 0 { cos_rank(c) } else { (f32::NAN, 0) };
    let (bc, br) = if best > 0 {
        cos_rank(best)
    } else {
        (f32::NAN, 99)
    };
    // Whether the chosen and the best-IoU segment touch (full-resolution border pairs) and
    // how their union scores: why a union was or was not formed.
    let (mut border, w) = (0u32, p.seg.width as usize);
    if c > 0 && best > 0 && c != best {
        for (i, &a) in p.seg.labels.iter().enumerate() {
            let right = (i % w + 1 < w).then(|| p.seg.labels[i + 1]);
            let down = p.seg.labels.get(i + w).copied();
            for b in [right, down].into_iter().flatten() {
                border += ((a == c && b == best) || (a == best && b == c)) as u32;
            }
        }
    }
    let union_score = if c > 0 && best > 0 && c != best {
        let cells = sa6d::vision::features::segment_cells(&p.seg, &p.features)?;
        let u = sa6d::vision::features::union_cells(&p.seg, &cells, &[c, best]);
        let r = state.represent(&p.features, std::slice::from_ref(&u))?;
        state.similarity(&r[0]) - state.size_prior.penalty(u.area_mm2)
    } else {
        f32::NAN
    };
    println!(
        "  fail obj {} scene {} visib {:.2}: chosen {}+{:?} area {:.0} cm2 cos {:.3} on {} | best iou {:.2} area {:.0} cm2 cos {:.3} rank {} | border {border} union {union_score:.3} | prior {:.0}..{:.0} cm2 | segs {}",
        g.obj_id,
        p.scene_id,
        g.visib_fract.unwrap_or(f64::NAN),
        c,
        id.joined,
        if c > 0 { area(c) } else { 0.0 },
        cc,
        if c > 0 { on_obj(c) } else { "-".into() },
        best_iou,
        if best > 0 { area(best) } else { 0.0 },
        bc,
        br,
        state.size_prior.min_area_mm2 / 100.0,
        state.size_prior.max_area_mm2 / 100.0,
        p.seg.segments.len()
    );
    Ok(())
}
