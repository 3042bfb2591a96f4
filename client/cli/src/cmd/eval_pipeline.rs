//! The in-process mode of `sa6d eval`: runs the whole pipeline (registration per object, every
//! test image showing it as a query) and hands the estimates to the common report.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;
use sa6d::dataset::{csv::write_results, Dataset, PoseEstimate};
use sa6d::engine::protocol::{quantile, run_protocol, ProtocolConfig, ProtocolRun, RefSource};
use sa6d::engine::{Ablation, EngineConfig, RefSelect, Sa6dEngine};
use sa6d::infer::{InferConfig, Inference};
use sa6d::vision::segment::{GeometricSegmentor, SegmentorConfig};

/// One queried target: (scene, image, object).
pub type Target = (u32, u32, u32);

/// Options of the in-process pipeline mode (used when no `--predictions` is given).
#[derive(clap::Args, Debug, Clone)]
pub struct PipelineArgs {
    /// References per object.
    #[arg(long, default_value_t = 20)]
    pub refs: usize,
    /// How references are drawn: random or fps.
    #[arg(long, default_value = "random")]
    pub ref_select: String,
    /// Pipeline ablation: full, icp-only, no-rpm, no-rfm, geometry-only.
    #[arg(long, default_value = "full")]
    pub ablation: String,
    /// Split holding the reference frames; `none` takes them from the test split (other scenes,
    /// or the first half of the only scene).
    #[arg(long, default_value = "ref")]
    pub ref_split: String,
    /// Seed of the reference draw and of registration.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Adaptation iteration cap.
    #[arg(long, default_value_t = 30)]
    pub adapt_iterations: u32,
    /// Adaptation: the whole-object round sets outlier positives aside too (`true`) or keeps
    /// every cross-view target (`false`); default: the library's.
    #[arg(long)]
    pub whole_reject_outliers: Option<bool>,
    /// In-plane rolls of the reference crops (8 = every 45°, the engine's default).
    #[arg(long, default_value_t = sa6d::engine::sa6d::DEFAULT_ROLL_STEPS)]
    pub rolls: usize,
    /// Only these object ids (comma-separated; all when absent).
    #[arg(long = "objects", value_delimiter = ',')]
    pub objects: Vec<u32>,
    /// At most this many queries per object.
    #[arg(long)]
    pub max_queries: Option<usize>,
    /// Answer "not present" below the presence threshold instead of localising the best segment
    /// (BOP's localisation setting, the default, knows the object is in every query).
    #[arg(long)]
    pub detect_presence: bool,
    /// Hand the engine each target's ground-truth visible mask instead of its own segmentation.
    #[arg(long)]
    pub gt_masks: bool,
    /// Also run the geometry-only reference (FPFH + RANSAC/FGR + ICP, geometric score) with and
    /// without ground-truth masks on the same references and queries, and print it beside the
    /// main run.
    #[arg(long)]
    pub baseline: bool,
    /// Attribution experiment: fuse the canonical cloud and d̂ from this many references
    /// (drawn by `--geometry-ref-select`) while the crops and adaptation use `--refs`.
    #[arg(long)]
    pub geometry_refs: Option<usize>,
    /// How the `--geometry-refs` draw is made: random or fps.
    #[arg(long, default_value = "random")]
    pub geometry_ref_select: String,
    /// Smallest rotation between two retrieval hypotheses, degrees (engine default when absent).
    #[arg(long)]
    pub retrieval_sep: Option<f32>,
    /// Retrieval hypotheses per centre estimate (engine default when absent).
    #[arg(long)]
    pub retrieval_hyps: Option<usize>,
    /// Most similar references whose implied poses are scored for an extra hypothesis (the
    /// engine's default when absent; 0 = off).
    #[arg(long)]
    pub rescore_pool: Option<usize>,
    /// Share of the references (0..=1) that the rescored pool covers at least (engine default
    /// when absent).
    #[arg(long)]
    pub rescore_share: Option<f32>,
    /// Rescored retrieval hits that join the hypotheses (engine default when absent).
    #[arg(long)]
    pub rescore_hits: Option<usize>,
    /// Where to write the BOP result CSV of the run.
    #[arg(long, default_value = "sa6d_results.csv")]
    pub results_csv: PathBuf,
    /// Segmentor: give support-band pixels whose normal makes |cos| below this with the plane
    /// normal back to their segment (0 = off; the segmentor's default when absent).
    #[arg(long)]
    pub band_reclaim: Option<f32>,
    /// Registration: fuse the canonical cloud from at most this many targets, spread by viewing
    /// direction (the engine's default when absent).
    #[arg(long)]
    pub fuse_views: Option<usize>,
    /// Registration: the fusion's mask vote, most disowning views per supporting one (the
    /// engine's default when absent; negative = off).
    #[arg(long)]
    pub fuse_vote: Option<f32>,
    /// Model and runtime locations.
    #[command(flatten)]
    pub infer: InferConfig,
}

/// Runs the protocol, prints registration, size and latency figures, writes the CSV, and returns
/// the estimates for the accuracy report with the (scene, image, object) targets queried.
pub fn run(
    ds: &Dataset,
    split: &str,
    min_visib: f64,
    args: &PipelineArgs,
) -> anyhow::Result<(Vec<PoseEstimate>, Vec<Target>)> {
    let ablation: Ablation = args.ablation.parse()?;
    let ref_select: RefSelect = args.ref_select.parse()?;
    let nets = Inference::start(&args.infer).context("starting the inference thread")?;
    let mut config = EngineConfig::default();
    config.query.ablation = ablation;
    config.roll_steps = args.rolls;
    if let Some(v) = args.whole_reject_outliers {
        config.adapt.whole_object_reject_outliers = v;
    }
    if let Some(v) = args.retrieval_sep {
        config.query.retrieval_separation_deg = v;
    }
    if let Some(v) = args.retrieval_hyps {
        config.query.retrieval_hypotheses = v;
    }
    if let Some(v) = args.rescore_pool {
        config.query.retrieval_rescore_pool = v;
    }
    if let Some(v) = args.rescore_share {
        config.query.retrieval_rescore_share = v;
    }
    if let Some(v) = args.rescore_hits {
        config.query.retrieval_rescore_hits = v;
    }
    if let Some(n) = args.fuse_views {
        config.fuse.max_views = (n > 0).then_some(n);
    }
    if let Some(r) = args.fuse_vote {
        config.fuse.mask_vote = (r >= 0.0).then_some(r);
    }
    let mut engine = Sa6dEngine::new(Arc::new(nets), config);
    if let Some(cos) = args.band_reclaim {
        let seg_cfg = SegmentorConfig {
            band_reclaim_cos: cos,
            ..Default::default()
        };
        engine = engine.with_segmentor(Arc::new(GeometricSegmentor::new(seg_cfg)));
    }
    let cfg = ProtocolConfig {
        refs_from: if args.ref_split == "none" {
            RefSource::OtherScenesOrFirstHalf
        } else {
            RefSource::Split(args.ref_split.clone())
        },
        test_split: split.to_string(),
        refs: args.refs,
        ref_select,
        seed: args.seed,
        adapt_iterations: args.adapt_iterations,
        objects: args.objects.clone(),
        max_queries_per_object: args.max_queries,
        min_visib_fract: min_visib,
        known_present: !args.detect_presence,
        gt_masks: args.gt_masks,
        geometry_refs: match args.geometry_refs {
            Some(n) => Some((n, args.geometry_ref_select.parse()?)),
            None => None,
        },
    };
    if let Some((n, select)) = cfg.geometry_refs {
        println!("## canonical cloud and d̂ from {n} references ({select:?})");
    }
    println!(
        "## in-process pipeline: {} refs ({:?}), ablation {:?}, {} rolls, seed {}{}\n",
        args.refs,
        ref_select,
        ablation,
        args.rolls,
        args.seed,
        if args.gt_masks {
            ", ground-truth masks"
        } else {
            ""
        }
    );
    let run = run_protocol(ds, &engine, &cfg, &mut |o| {
        eprintln!("{}", o.summary());
    })?;
    print_figures(&run);
    write_results(&args.results_csv, &run.estimates)?;
    println!("results: {}\n", args.results_csv.display());
    Ok((run.estimates, run.queried))
}

/// Registration, memory and latency figures of a run (stage by stage).
pub fn print_figures(run: &ProtocolRun) {
    let reg: Vec<f64> = run.objects.iter().map(|o| o.register_ms).collect();
    let mb: Vec<f64> = run
        .objects
        .iter()
        .map(|o| o.model_bytes as f64 / 1e6)
        .collect();
    println!(
        "registration: p50 {:.0} ms, max {:.0} ms over {} objects; model size p50 {:.2} MB, max {:.2} MB",
        quantile(&reg, 0.5),
        quantile(&reg, 1.0),
        reg.len(),
        quantile(&mb, 0.5),
        quantile(&mb, 1.0)
    );
    let l = &run.latencies_ms;
    println!(
        "query latency: p50 {:.0} ms, p90 {:.0} ms, p99 {:.0} ms, max {:.0} ms over {} queries",
        quantile(l, 0.5),
        quantile(l, 0.9),
        quantile(l, 0.99),
        quantile(l, 1.0),
        l.len()
    );
    let stages: Vec<String> = run
        .stage_ms
        .iter()
        .map(|(s, v)| format!("{s} {:.1}", v.iter().sum::<f64>() / v.len().max(1) as f64))
        .collect();
    println!("mean per stage (ms): {}\n", stages.join(", "));
}
