//! `sa6d eval-seg`: segmentation best-IoU, target identification with and without adaptation
//! (and with deliberately wrong positives), adaptation cost and segmentation latency, on any BOP
//! dataset with visible masks.

pub(crate) mod load;
mod report;

use super::engine_config::EngineConfigArgs;
use anyhow::{bail, Context, Result};
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use sa6d::engine::register::{FEATURE_CELL_PX, POSITIVE_RADIUS_PX};
use sa6d::engine::sa6d::{segmentor_for, SegmentorKind};
use sa6d::engine::select::{select_references, RefSelect};
use sa6d::vision::adapt::{AdaptConfig, AdaptedState, Reference};
use sa6d::vision::features::{colour_geometry_features, FeatureGrid};
use sa6d::vision::identify::{identify_with, IdentifyOptions};
use sa6d::vision::segment::Segmentation;
use std::path::PathBuf;
use std::time::Instant;

/// Options of `sa6d eval-seg`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// BOP dataset folder (with `<split>/<scene>/{rgb,depth,mask_visib}` and `scene_*.json`).
    #[arg(long)]
    pub dataset: PathBuf,
    /// Split the references come from; when missing (or equal to the test split), references
    /// come from the first half of each test scene's frames and queries from the second half.
    #[arg(long, default_value = "ref")]
    pub ref_split: String,
    /// Split of the evaluated frames (segmentation) and the queries (identification).
    #[arg(long, default_value = "test")]
    pub test_split: String,
    /// References per object.
    #[arg(long, default_value_t = 20)]
    pub refs: usize,
    /// How references are drawn: `random`, or `fps` (farthest-point sampling of the viewing
    /// directions, seeded as `sa6d eval` seeds it, so both commands see the same references).
    #[arg(long, default_value = "random")]
    pub ref_select: String,
    /// Share of reference positives replaced by a wrong segment in the robustness run.
    #[arg(long, default_value_t = 0.2)]
    pub wrong_positives: f64,
    /// GT instances below this visible fraction are not scored (segmentation and queries).
    #[arg(long, default_value_t = 0.3)]
    pub min_visib: f64,
    /// Use at most this many test frames (evenly spread); 0 = all.
    #[arg(long, default_value_t = 0)]
    pub max_frames: usize,
    /// Only these test scenes (comma-separated ids); default all.
    #[arg(long, value_delimiter = ',')]
    pub scenes: Vec<u32>,
    /// Seed of reference sampling, wrong positives and the head.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Only measure segmentation.
    #[arg(long)]
    pub seg_only: bool,
    /// Write colour-coded label images here (for looking at the segments).
    #[arg(long)]
    pub dump: Option<PathBuf>,
    /// Print one line per failed adapted query (chosen vs best segment: object, area, cosine).
    #[arg(long)]
    pub explain: bool,
    /// Segmentor, adaptation and identification settings (`segment`, `adapt`,
    /// `query.identify`); the adaptation's seed is `--seed`.
    #[command(flatten)]
    pub engine: EngineConfigArgs,
}

/// What is kept per frame after segmentation.
pub(crate) struct Processed {
    pub scene_id: u32,
    pub seg: Segmentation,
    /// The other segmentor's segmentation (learned beside geometric, or the reverse).
    pub baseline_seg: Option<Segmentation>,
    pub features: FeatureGrid,
    pub gt: Vec<load::GtInstance>,
    pub intrinsics: sa6d::math::Intrinsics,
    /// Depth, mm (the cross-view target selection of the references needs it).
    pub depth_mm: sa6d::frame::DepthMm,
}

impl Processed {
    fn visible(&self, k: usize, min_visib: f64) -> bool {
        let g = &self.gt[k];
        // Datasets without visib_fract (ycbv-real-dev): every instance with a visible mask.
        g.visib_fract.is_none_or(|v| v >= min_visib) && g.mask_visib.iter().any(|&m| m)
    }
}

fn spread(v: Vec<(u32, u32)>, max: usize) -> Vec<(u32, u32)> {
    if max == 0 || v.len() <= max {
        return v;
    }
    (0..max).map(|i| v[i * v.len() / max]).collect()
}

/// Runs the subcommand.
pub fn run(args: Args) -> Result<()> {
    if !(0.0..=1.0).contains(&args.wrong_positives) {
        bail!(
            "--wrong-positives must be within [0, 1], got {}",
            args.wrong_positives
        );
    }
    // Checked before the frames are processed, so a typo fails fast.
    let _: RefSelect = args.ref_select.parse().context("--ref-select")?;
    let ds = sa6d::dataset::Dataset::open(&args.dataset)?;
    let test_split = load::Split::open(&ds, &args.test_split)
        .with_context(|| format!("test split `{}`", args.test_split))?;
    let single_split =
        args.ref_split == args.test_split || !args.dataset.join(&args.ref_split).is_dir();
    let config = args.engine.load()?;
    // The segmentor the settings name, and the other one beside it on the same frames.
    let nets = sa6d::infer::Inference::start(&super::eval_pipeline::infer_from_env()?)
        .context("starting the inference thread")?;
    let segmentor = segmentor_for(&nets, &config);
    let other_kind = match config.segmentor {
        SegmentorKind::Geometric => SegmentorKind::Learned,
        SegmentorKind::Learned => SegmentorKind::Geometric,
    };
    let mut other_config = config.clone();
    other_config.segmentor = other_kind;
    let baseline = nets
        .pair_scorer()
        .map(|_| segmentor_for(&nets, &other_config));
    let mut baseline_ms = Vec::new();
    let mut seg_ms = Vec::new();
    let mut feat_ms = Vec::new();
    let mut seg_cpu_ms = Vec::new();
    // `beside`: also segment with the other segmentor (the test frames only).
    let mut process =
        |split: &load::Split, ids: &[(u32, u32)], beside: bool| -> Result<Vec<Processed>> {
            let mut out = Vec::new();
            for &(scene_id, im_id) in ids {
                let f = split
                    .load(scene_id, im_id)
                    .with_context(|| format!("frame {scene_id}/{im_id}"))?;
                let t0 = Instant::now();
                let features = colour_geometry_features(&f.frame, FEATURE_CELL_PX)?;
                let t1 = Instant::now();
                let c1 = process_cpu_ms();
                let seg = segmentor.segment(&f.frame)?;
                seg_cpu_ms.push(process_cpu_ms() - c1);
                let t2 = Instant::now();
                feat_ms.push((t1 - t0).as_secs_f64() * 1e3);
                seg_ms.push((t2 - t1).as_secs_f64() * 1e3);
                let baseline_seg = match baseline.as_ref().filter(|_| beside) {
                    Some(b) => {
                        let t3 = Instant::now();
                        let s = b.segment(&f.frame)?;
                        baseline_ms.push(t3.elapsed().as_secs_f64() * 1e3);
                        Some(s)
                    }
                    None => None,
                };
                if let Some(d) = &args.dump {
                    report::dump_labels(d, &f, &seg)?;
                }
                out.push(Processed {
                    scene_id,
                    seg,
                    baseline_seg,
                    features,
                    gt: f.gt,
                    intrinsics: f.frame.intrinsics,
                    depth_mm: f.frame.depth_mm,
                });
            }
            Ok(out)
        };
    let mut test_ids = test_split.frames();
    if !args.scenes.is_empty() {
        test_ids.retain(|(s, _)| args.scenes.contains(s));
    }
    let test_ids = spread(test_ids, args.max_frames);
    let test = process(&test_split, &test_ids, true)?;
    let refs_pool_frames = if single_split || args.seg_only {
        Vec::new()
    } else {
        let ref_split = load::Split::open(&ds, &args.ref_split)?;
        let ids = ref_split.frames();
        process(&ref_split, &ids, false)?
    };

    // Segmentation: best IoU of every scored GT instance of the test frames.
    let (ious, per_obj) = best_ious(&test, |p| &p.seg, args.min_visib)?;
    let seg_mean = mean(&ious);
    let share07 = share_at_least(&ious, 0.7);
    println!(
        "dataset: {} (test split `{}`, {} frames)",
        args.dataset.display(),
        args.test_split,
        test.len()
    );
    if test
        .iter()
        .flat_map(|p| &p.gt)
        .any(|g| g.visib_fract.is_none())
    {
        println!("  (no visib_fract in scene_gt_info.json: every instance with a visible mask is scored)");
    }
    println!(
        "segmentation ({}): {} GT instances (visib >= {}), best-IoU mean {:.3}, share >= 0.7: {:.3}",
        kind_name(config.segmentor),
        ious.len(),
        args.min_visib,
        seg_mean,
        share07
    );
    println!("  best-IoU per object id: {}", per_object(&per_obj));
    if baseline.is_some() {
        let (b_ious, b_per) = best_ious(
            &test,
            |p| p.baseline_seg.as_ref().unwrap_or(&p.seg),
            args.min_visib,
        )?;
        println!(
            "segmentation ({}, same frames): best-IoU mean {:.3}, share >= 0.7: {:.3}, p50 {:.1} ms",
            kind_name(other_kind),
            mean(&b_ious),
            share_at_least(&b_ious, 0.7),
            pct(&baseline_ms, 0.5)
        );
        println!("  best-IoU per object id: {}", per_object(&b_per));
    }
    println!(
        "segmentation latency per frame: mean {:.1} ms, p50 {:.1} ms, p95 {:.1} ms (features {:.1} ms mean; {} threads{})",
        mean(&seg_ms),
        pct(&seg_ms, 0.5),
        pct(&seg_ms, 0.95),
        mean(&feat_ms),
        rayon::current_num_threads(),
        if cfg!(debug_assertions) { ", debug build" } else { "" }
    );
    println!(
        "segmentation CPU time per frame (all threads, load-independent): mean {:.1} ms, p50 {:.1} ms",
        mean(&seg_cpu_ms),
        pct(&seg_cpu_ms, 0.5)
    );
    if args.seg_only {
        println!("seg_best_iou_mean={seg_mean:.4} ident_adapted=nan ident_frozen=nan ident_wrong_pos=nan");
        return Ok(());
    }

    // Identification.
    let (ref_pool, query_pool): (Vec<&Processed>, Vec<&Processed>) = if single_split {
        println!(
            "identification: one split only; references = the first half of each scene's frames (by image id), queries = the second half"
        );
        let mut r = Vec::new();
        let mut q = Vec::new();
        let mut scenes: Vec<u32> = test.iter().map(|p| p.scene_id).collect();
        scenes.dedup();
        for s in scenes {
            let frames: Vec<&Processed> = test.iter().filter(|p| p.scene_id == s).collect();
            let half = frames.len() / 2;
            r.extend(&frames[..half]);
            q.extend(&frames[half..]);
        }
        (r, q)
    } else {
        println!(
            "identification: references from split `{}` ({} frames), queries from `{}`",
            args.ref_split,
            refs_pool_frames.len(),
            args.test_split
        );
        (refs_pool_frames.iter().collect(), test.iter().collect())
    };
    let ident = report::identification(&args, &config, &ref_pool, &query_pool)?;
    report::print_identification(&ident);
    println!(
        "seg_best_iou_mean={seg_mean:.4} ident_adapted={:.4} ident_frozen={:.4} ident_wrong_pos={:.4}",
        ident.adapted.rate(),
        ident.frozen.rate(),
        ident.wrong.rate()
    );
    Ok(())
}

fn kind_name(kind: SegmentorKind) -> &'static str {
    match kind {
        SegmentorKind::Geometric => "geometric rules",
        SegmentorKind::Learned => "learned grouping",
    }
}

type PerObject = std::collections::BTreeMap<u32, Vec<f64>>;

/// Best IoU of every scored GT instance of `frames` under the segmentation `seg_of` gives.
fn best_ious<'a>(
    frames: &'a [Processed],
    seg_of: impl Fn(&'a Processed) -> &'a Segmentation,
    min_visib: f64,
) -> Result<(Vec<f64>, PerObject)> {
    let mut ious = Vec::new();
    let mut per_obj = PerObject::new();
    for p in frames {
        for (k, g) in p.gt.iter().enumerate() {
            if p.visible(k, min_visib) {
                let iou = seg_of(p).best_iou(&g.mask_visib)?.1;
                ious.push(iou);
                per_obj.entry(g.obj_id).or_default().push(iou);
            }
        }
    }
    Ok((ious, per_obj))
}

fn share_at_least(v: &[f64], t: f64) -> f64 {
    v.iter().filter(|&&x| x >= t).count() as f64 / v.len().max(1) as f64
}

fn per_object(per_obj: &PerObject) -> String {
    let per: Vec<String> = per_obj
        .iter()
        .map(|(o, v)| format!("{o}:{:.2}", mean(v)))
        .collect();
    per.join(" ")
}

/// CPU time of the whole process so far, ms: on a shared machine it measures the work done
/// where wall time measures the neighbours too.
fn process_cpu_ms() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; the clock id is a constant the kernel knows.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) };
    if rc != 0 {
        return f64::NAN;
    }
    ts.tv_sec as f64 * 1e3 + ts.tv_nsec as f64 / 1e6
}

pub(crate) fn mean(v: &[f64]) -> f64 {
    if v.is_empty() {
        f64::NAN
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

pub(crate) fn pct(v: &[f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    s[((s.len() - 1) as f64 * q).round() as usize]
}

/// References of one object: up to `n` frames of the pool that show it, drawn at random (from
/// `rng`) or spread over the view sphere by farthest-point sampling (seeded with
/// `seed ^ obj_id`, as the pose protocol does).
pub(crate) fn pick_references<'a>(
    pool: &[&'a Processed],
    obj_id: u32,
    n: usize,
    select: RefSelect,
    seed: u64,
    rng: &mut ChaCha8Rng,
) -> Result<Vec<(&'a Processed, usize)>> {
    let mut cands: Vec<(&Processed, usize)> = pool
        .iter()
        .flat_map(|p| {
            p.gt.iter()
                .enumerate()
                .filter(|(k, g)| g.obj_id == obj_id && p.visible(*k, 0.1))
                .map(move |(k, _)| (*p, k))
        })
        .collect();
    if select == RefSelect::Fps {
        if cands.is_empty() || n == 0 {
            return Ok(Vec::new());
        }
        let poses: Vec<sa6d::math::Iso3> = cands
            .iter()
            .map(|(p, k)| p.gt[*k].camera_from_object)
            .collect();
        let picked = select_references(&poses, n, select, seed ^ obj_id as u64)?;
        return Ok(picked.into_iter().map(|i| cands[i]).collect());
    }
    cands.shuffle(rng);
    cands.truncate(n);
    Ok(cands)
}

/// Builds the adaptation references as registration does; `wrong` lists reference indices whose
/// positive is replaced by the nearest other segment to the projected centre (what an occluded
/// centre does).
pub(crate) fn build_references(
    chosen: &[(&Processed, usize)],
    wrong: &[usize],
) -> Result<Vec<Reference>> {
    let mut out = Vec::new();
    for (i, (p, k)) in chosen.iter().enumerate() {
        let g = &p.gt[*k];
        let mut r = Reference::from_segmentation(
            &p.seg,
            p.features.clone(),
            &g.camera_from_object,
            &p.intrinsics,
            POSITIVE_RADIUS_PX,
        )?;
        if wrong.contains(&i) {
            let t = g.camera_from_object.translation.vector;
            let (u, v) = p
                .intrinsics
                .project(&sa6d::math::Point3::from(t))
                .unwrap_or((0.0, 0.0));
            let other = p
                .seg
                .segments
                .iter()
                .filter(|s| Some(s.id as usize - 1) != r.positive)
                .min_by(|a, b| {
                    let d = |s: &sa6d::vision::segment::SegmentStats| {
                        (s.centroid_px[0] as f64 - u).powi(2)
                            + (s.centroid_px[1] as f64 - v).powi(2)
                    };
                    d(a).total_cmp(&d(b))
                });
            if let Some(o) = other {
                r.positive = Some(o.id as usize - 1);
                r.centre_gap_mm = (o.mean_depth_mm > 0.0).then(|| t.z - o.mean_depth_mm);
            }
        }
        out.push(r);
    }
    Ok(out)
}

/// Outcome of one query under one state: chosen segment's IoU with the target, presence and
/// the chosen segment.
pub(crate) fn query_outcome(
    state: &AdaptedState,
    opts: &IdentifyOptions,
    p: &Processed,
    k: usize,
) -> Result<(f64, bool, Option<u32>)> {
    let id = identify_with(state, &p.seg, &p.features, opts)?;
    let iou = match id.chosen_mask(&p.seg) {
        Some(m) => mask_iou(&m, &p.gt[k].mask_visib),
        None => 0.0,
    };
    Ok((iou, id.present, id.segment_id))
}

/// Intersection over union of two masks of the same size.
fn mask_iou(a: &[bool], b: &[bool]) -> f64 {
    let (mut i, mut u) = (0u64, 0u64);
    for (&x, &y) in a.iter().zip(b) {
        i += (x && y) as u64;
        u += (x || y) as u64;
    }
    i as f64 / u.max(1) as f64
}

/// The registration path's adaptation of one reference set
/// ([`sa6d::engine::register::adapt_to_whole_object`]: centre positives → cross-view target
/// selection → whole-object positives), on the GT poses of the chosen references.
pub(crate) fn whole_object_targets(
    chosen: &[(&Processed, usize)],
    refs: &[Reference],
    cfg: &AdaptConfig,
) -> Result<sa6d::engine::register::WholeObjectTargets> {
    let views: Vec<sa6d::engine::register::TargetView<'_>> = chosen
        .iter()
        .map(|(p, k)| sa6d::engine::register::TargetView {
            seg: &p.seg,
            features: &p.features,
            depth_mm: &p.depth_mm,
            intrinsics: p.intrinsics,
            // BOP poses are in mm; the engine's in metres.
            camera_from_object: sa6d::engine::sa6d::pose_mm_to_m(&p.gt[*k].camera_from_object),
        })
        .collect();
    Ok(sa6d::engine::register::adapt_to_whole_object(
        &views,
        refs,
        cfg,
        &sa6d::engine::contract::CancelFlag::new(),
    )?)
}
