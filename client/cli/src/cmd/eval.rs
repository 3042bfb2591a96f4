//! `sa6d eval`: pose accuracy against BOP ground truth.
//!
//! Modes (one per run):
//! - `--predictions CSV`: score a BOP result CSV;
//! - the evaluation protocol in process (`eval_pipeline.rs`): register each object from its
//!   drawn references, query its test frames;
//! - the same plan through a running server (`--server URL`, `eval_remote.rs`).
//!
//! `--out DIR` keeps the run's `results.csv`, `answers.csv` (confidence cues) and overlay
//! pictures. The last line printed is
//! always `mean ADD-0.1d = <x> (<n> targets)`.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use sa6d::dataset::{csv::read_results, Dataset, PoseEstimate};
use sa6d::engine::confidence::{ConfidenceCues, CUE_COLUMNS};
use sa6d::engine::Ablation;
use sa6d::eval::confidence::confidence_report;
use sa6d::eval::overlay::{box_corners, overlay, OverlaySpec};
use sa6d::eval::presence::presence_report;
use sa6d::eval::protocol::ProtocolRun;
use sa6d::eval::report::{markdown_table, mean_line, object_kinds, per_object};
use sa6d::eval::stability::flip_report;
use sa6d::eval::tracking::tracking_report;
use sa6d::eval::{evaluate, EvalOptions, TargetResult};

use crate::cmd::engine_config::EngineConfigArgs;
use crate::cmd::eval_pipeline::{self, ProtocolArgs};

/// Overlay pictures written into `--out` (the first targets in dataset order).
const MAX_OVERLAYS: usize = 12;

/// Options of `sa6d eval`.
#[derive(clap::Args)]
pub struct Args {
    /// BOP dataset root (holds models/ and the split folders).
    #[arg(long)]
    dataset: PathBuf,
    /// Split holding the queries and the ground truth.
    #[arg(long, default_value = "test")]
    split: String,
    /// Score this BOP result CSV (scene_id,im_id,obj_id,score,R,t,time) instead of running the
    /// pipeline.
    #[arg(long)]
    predictions: Option<PathBuf>,
    /// The protocol: references, objects, queries.
    #[command(flatten)]
    protocol: ProtocolArgs,
    /// Pipeline ablation: full, icp-only, no-rpm, no-rfm, geometry-only (default: the engine
    /// settings', full; overrides `--engine-config`'s).
    #[arg(long)]
    ablation: Option<Ablation>,
    /// Engine settings for the in-process run.
    #[command(flatten)]
    engine: EngineConfigArgs,
    /// Run the protocol through this server's gRPC API (e.g. `http://127.0.0.1:50051`) instead
    /// of in process; the API key and CA certificate come from `SA6D_API_KEY` and
    /// `SA6D_CA_CERT`. Engine settings are then the server's.
    #[arg(long)]
    server: Option<String>,
    /// Write `results.csv` and `answers.csv` (pipeline modes) and overlay pictures (ground truth
    /// green, estimate red) into this folder.
    #[arg(long)]
    out: Option<PathBuf>,
}

/// Runs the subcommand.
pub fn run(args: Args) -> anyhow::Result<()> {
    if args.server.is_some() && (args.ablation.is_some() || args.engine.engine_config.is_some()) {
        bail!(
            "--ablation and --engine-config set the in-process engine; with --server the \
             server's own engine settings apply"
        );
    }
    let ds = Dataset::open(&args.dataset)
        .with_context(|| format!("opening {}", args.dataset.display()))?;
    let opts = EvalOptions {
        split: args.split.clone(),
        ..Default::default()
    };
    let (estimates, title, run) = match &args.predictions {
        Some(p) => (read_results(p)?, p.display().to_string(), None),
        None => {
            let plan = args.protocol.plan(&ds, &args.split)?;
            let (run, title) = match &args.server {
                Some(url) => (
                    crate::cmd::eval_remote::run(&ds, &plan, url)?,
                    format!("pipeline through {url}"),
                ),
                None => {
                    let mut config = args.engine.load()?;
                    if let Some(ablation) = args.ablation {
                        config.query.ablation = ablation;
                    }
                    (
                        eval_pipeline::run(&ds, &plan, &args.protocol, config)?,
                        "in-process pipeline".to_string(),
                    )
                }
            };
            if let Some(dir) = &args.out {
                eval_pipeline::write_csv(&run, dir)?;
            }
            (run.estimates.clone(), title, Some(run))
        }
    };
    let mut results = evaluate(&ds, &estimates, &opts)?;
    if let Some(run) = &run {
        // A capped run (--max-queries) is scored on the targets it queried, not on all of them.
        results = run.scored_on(results);
    }
    if let Some(dir) = &args.out {
        write_overlays(
            &ds,
            &args.split,
            &results,
            &estimates,
            &dir.join("overlays"),
        )?;
    }
    if let (Some(dir), Some(run)) = (&args.out, &run) {
        write_answers(&results, run, &dir.join("answers.csv"))?;
    }
    print_report(&ds, &results, &format!("{title} ({})", args.split));
    if let Some(run) = run.as_ref().filter(|r| !r.absent.is_empty()) {
        println!();
        for line in presence_report(&results, &run.absent).lines() {
            println!("{line}");
        }
    }
    if let Some(run) = run.as_ref().filter(|r| !r.stream.is_empty()) {
        println!();
        let unstreamed = run.scored_on(evaluate(&ds, &run.unstreamed, &opts)?);
        println!("{}", tracking_report(&results, &unstreamed, &run.stream));
    }
    Ok(())
}

/// Writes one row per found answer: the frame and object, whether the frame shows it (absent
/// queries are rows with `present` 0, scene and image 0), whether the answer is right at ADD-0.1d, and its
/// confidence cues ([`CUE_COLUMNS`]). `models/train_confidence.py` trains the confidence on it.
fn write_answers(results: &[TargetResult], run: &ProtocolRun, path: &Path) -> anyhow::Result<()> {
    use std::fmt::Write as _;
    let mut csv = format!(
        "scene_id,im_id,obj_id,present,correct,{}\n",
        CUE_COLUMNS.join(",")
    );
    let cues: HashMap<(u32, u32, u32), &ConfidenceCues> =
        run.cues.iter().map(|(k, c)| (*k, c)).collect();
    let mut row = |key: (u32, u32, u32), present: bool, correct: bool, c: &ConfidenceCues| {
        let values: Vec<String> = c.row().iter().map(|v| format!("{v:.6}")).collect();
        let _ = writeln!(
            csv,
            "{},{},{},{},{},{}",
            key.0,
            key.1,
            key.2,
            present as u8,
            correct as u8,
            values.join(",")
        );
    };
    for r in results {
        if let Some(c) = cues.get(&(r.scene_id, r.im_id, r.obj_id)) {
            row((r.scene_id, r.im_id, r.obj_id), true, r.correct(0.1), c);
        }
    }
    for a in &run.absent {
        if let Some(c) = &a.cues {
            row((0, 0, a.obj_id), false, false, c);
        }
    }
    std::fs::write(path, csv).with_context(|| format!("writing {}", path.display()))?;
    println!("answers: {}", path.display());
    Ok(())
}

/// Prints the per-object table and, last, the `mean ADD-0.1d = …` line.
pub fn print_report(ds: &Dataset, results: &[TargetResult], title: &str) {
    let rows = per_object(ds, results);
    println!("## {title}\n");
    for line in confidence_report(results).lines() {
        println!("{line}");
    }
    println!("{}", flip_report(results).line());
    println!();
    println!("{}", markdown_table(&rows, &object_kinds(ds.root())));
    println!("{}", mean_line(&rows));
}

/// Draws the first [`MAX_OVERLAYS`] targets into `dir`.
fn write_overlays(
    ds: &Dataset,
    split: &str,
    results: &[TargetResult],
    after: &[PoseEstimate],
    dir: &Path,
) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir)?;
    let find = |set: &[PoseEstimate], r: &TargetResult| {
        set.iter()
            .filter(|e| (e.scene_id, e.im_id, e.obj_id) == (r.scene_id, r.im_id, r.obj_id))
            .max_by(|a, b| a.score.total_cmp(&b.score))
            .map(|e| e.camera_from_object)
    };
    for r in results.iter().take(MAX_OVERLAYS) {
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
                before: None,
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
