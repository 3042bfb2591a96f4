//! `sa6d eval`: pose accuracy against BOP ground truth.
//!
//! Modes (one per run):
//! - `--predictions CSV`: score a BOP result CSV (this file).
//! - the in-process pipeline mode (`--refs/--ref-select/--ablation`, `eval_pipeline.rs`);
//! - the same protocol through a running server (`--server URL`, `eval_remote.rs`).
//!
//! `--baseline` adds the geometry-only reference rows (`eval_baseline.rs`).
//! `--curve N=CSV` (repeatable) adds an accuracy-versus-references table and plot from one CSV
//! per reference count. The last line printed is always `mean ADD-0.1d = <x> (<n> targets)`.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use anyhow::Context;
use sa6d::dataset::{csv::read_results, Dataset, PoseEstimate};
use sa6d::eval::confidence::confidence_report;
use sa6d::eval::overlay::{box_corners, overlay, OverlaySpec};
use sa6d::eval::plot::{write_accuracy_vs_refs, Series};
use sa6d::eval::report::{
    accuracy_vs_refs_table, markdown_table, mean_add_01d, mean_line, object_kinds, per_object,
};
use sa6d::eval::{evaluate, EvalOptions, TargetResult};

/// Options of `sa6d eval`.
#[derive(clap::Args)]
pub struct Args {
    /// BOP dataset root (holds models/ and the split folders).
    #[arg(long)]
    dataset: PathBuf,
    /// Split to evaluate on.
    #[arg(long, default_value = "test")]
    split: String,
    /// A BOP result CSV (scene_id,im_id,obj_id,score,R,t,time) to score.
    #[arg(long)]
    predictions: Option<PathBuf>,
    /// Estimates before refinement (same CSV format), drawn blue in overlays.
    #[arg(long)]
    predictions_init: Option<PathBuf>,
    /// Accuracy against the number of references: `N=CSV`, once per reference count.
    #[arg(long = "curve", value_name = "N=CSV")]
    curves: Vec<String>,
    /// Where to write the accuracy-versus-references plot (PNG).
    #[arg(long, default_value = "accuracy_vs_refs.png")]
    plot: PathBuf,
    /// Score these object ids with ADD-S as well as those symmetric in models_info.json.
    #[arg(long = "symmetric", value_delimiter = ',')]
    symmetric: Vec<u32>,
    /// Smallest visib_fract of a counted target.
    #[arg(long, default_value_t = 0.1)]
    min_visib: f64,
    /// Ignore test_targets_bop19.json: every visible-enough instance is a target.
    #[arg(long)]
    all_instances: bool,
    /// Write overlay PNGs (GT green, before refinement blue, after red) into this folder.
    #[arg(long)]
    overlays: Option<PathBuf>,
    /// At most this many overlays.
    #[arg(long, default_value_t = 12)]
    max_overlays: usize,
    /// Write the split's ground truth as a result CSV (score 1) to this path, then evaluate it
    /// when no --predictions is given (a self-check: it must score 1.0).
    #[arg(long)]
    export_gt: Option<PathBuf>,
    /// The in-process pipeline mode's options (used without `--predictions`).
    #[command(flatten)]
    pipeline: crate::cmd::eval_pipeline::PipelineArgs,
    /// The server mode's options (`--server URL` runs the pipeline through the wire).
    #[command(flatten)]
    remote: crate::cmd::eval_remote::RemoteArgs,
}

impl Args {
    fn options(&self) -> EvalOptions {
        EvalOptions {
            split: self.split.clone(),
            min_visib_fract: self.min_visib,
            use_targets_file: !self.all_instances,
            force_symmetric: self.symmetric.iter().copied().collect::<BTreeSet<u32>>(),
            ..Default::default()
        }
    }
}

/// Runs the subcommand.
pub fn run(args: Args) -> anyhow::Result<()> {
    let ds = Dataset::open(&args.dataset)
        .with_context(|| format!("opening {}", args.dataset.display()))?;
    let opts = args.options();
    let mut curve = Vec::new();
    for spec in &args.curves {
        let (n, path) = spec
            .split_once('=')
            .with_context(|| format!("--curve {spec:?}: expected N=CSV"))?;
        let n: usize = n
            .trim()
            .parse()
            .with_context(|| format!("--curve {spec:?}: N is not a number"))?;
        let est = read_results(Path::new(path))?;
        let rows = per_object(&ds, &evaluate(&ds, &est, &opts)?);
        curve.push((n, mean_add_01d(&rows).0));
    }
    if let Some(path) = &args.export_gt {
        let mut gt = Vec::new();
        for scene_id in ds.scene_ids(&args.split)? {
            let scene = ds.scene(&args.split, scene_id)?;
            for (&im_id, list) in &scene.gt {
                for g in list {
                    gt.push(PoseEstimate {
                        scene_id,
                        im_id,
                        obj_id: g.obj_id,
                        score: 1.0,
                        camera_from_object: g.camera_from_object,
                        time_s: -1.0,
                    });
                }
            }
        }
        sa6d::dataset::csv::write_results(path, &gt)?;
        println!("wrote {} ground-truth rows to {}", gt.len(), path.display());
    }
    let pred_path = args.predictions.as_ref().or(args.export_gt.as_ref());
    let (estimates, title, queried) = match pred_path {
        Some(p) => (read_results(p)?, p.display().to_string(), None),
        None => {
            let ((est, queried), title) = match &args.remote.server {
                Some(url) => (
                    crate::cmd::eval_remote::run(
                        &ds,
                        &args.split,
                        args.min_visib,
                        &args.pipeline,
                        &args.remote,
                    )?,
                    format!("pipeline through {url}"),
                ),
                None => (
                    crate::cmd::eval_pipeline::run(
                        &ds,
                        &args.split,
                        args.min_visib,
                        &args.pipeline,
                    )?,
                    "in-process pipeline".to_string(),
                ),
            };
            (est, title, Some(queried))
        }
    };
    let mut results = evaluate(&ds, &estimates, &opts)?;
    if let Some(queried) = &queried {
        // A capped run (--max-queries) is scored on the targets it queried, not on all of them.
        results = crate::cmd::eval_baseline::scored_on(results, queried);
    }
    let baselines = if args.pipeline.baseline && queried.is_some() && args.remote.server.is_none() {
        crate::cmd::eval_baseline::run(&ds, &args.split, args.min_visib, &args.pipeline, &opts)?
    } else {
        if args.pipeline.baseline {
            eprintln!("note: --baseline runs only in the in-process pipeline mode; skipped");
        }
        Vec::new()
    };
    if let Some(dir) = &args.overlays {
        let init = match &args.predictions_init {
            Some(p) => read_results(p)?,
            None => Vec::new(),
        };
        write_overlays(
            &ds,
            &args.split,
            &results,
            &init,
            &estimates,
            dir,
            args.max_overlays,
        )?;
    }
    if !curve.is_empty() {
        curve.sort_by_key(|c| c.0);
        println!("{}", accuracy_vs_refs_table(&curve));
        let series = Series {
            label: "CSV".into(),
            points: curve.iter().map(|&(n, a)| (n as f64, a)).collect(),
            colour: [210, 40, 40],
        };
        write_accuracy_vs_refs(&args.plot, &[series])?;
        println!("plot: {}\n", args.plot.display());
    }
    if !baselines.is_empty() {
        crate::cmd::eval_baseline::print_table(&ds, &per_object(&ds, &results), &baselines);
    }
    print_report(&ds, &results, &format!("{title} ({})", args.split));
    Ok(())
}

/// Prints the per-object table and, last, the `mean ADD-0.1d = …` line.
pub fn print_report(ds: &Dataset, results: &[TargetResult], title: &str) {
    let rows = per_object(ds, results);
    println!("## {title}\n");
    for line in confidence_report(results).lines() {
        println!("{line}");
    }
    println!();
    println!("{}", markdown_table(&rows, &object_kinds(ds.root())));
    println!("{}", mean_line(&rows));
}

fn write_overlays(
    ds: &Dataset,
    split: &str,
    results: &[TargetResult],
    init: &[PoseEstimate],
    after: &[PoseEstimate],
    dir: &Path,
    max: usize,
) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir)?;
    let find = |set: &[PoseEstimate], r: &TargetResult| {
        set.iter()
            .filter(|e| (e.scene_id, e.im_id, e.obj_id) == (r.scene_id, r.im_id, r.obj_id))
            .max_by(|a, b| a.score.total_cmp(&b.score))
            .map(|e| e.camera_from_object)
    };
    for r in results.iter().take(max) {
        let scene = ds.scene(split, r.scene_id)?;
        let frame = scene.load_frame(r.im_id)?;
        let info = ds.model_info(r.obj_id)?;
        let corners = match (info.min_mm, info.size_mm) {
            (Some(m), Some(s)) => box_corners(m, s),
            _ => {
                let (lo, hi) = ds
                    .load_model(r.obj_id)?
                    .bounds_mm()
                    .context("empty model")?;
                let lo = [lo.x as f64, lo.y as f64, lo.z as f64];
                box_corners(
                    lo,
                    [
                        hi.x as f64 - lo[0],
                        hi.y as f64 - lo[1],
                        hi.z as f64 - lo[2],
                    ],
                )
            }
        };
        let mask = scene.load_mask_visib(r.im_id, r.gt_index)?;
        let img = overlay(
            &frame.rgb,
            &frame.intrinsics,
            &OverlaySpec {
                corners,
                gt: Some(scene.gt_of(r.im_id)[r.gt_index].camera_from_object),
                before: find(init, r),
                after: find(after, r),
                mask: mask.as_ref(),
            },
        );
        let path = dir.join(format!(
            "{:06}_{:06}_obj{:06}.png",
            r.scene_id, r.im_id, r.obj_id
        ));
        img.save(&path)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
