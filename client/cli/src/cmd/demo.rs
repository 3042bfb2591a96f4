//! `sa6d demo`: the main job on a built-in default — generate a small set of cluttered scenes,
//! register one object from its posed references, estimate its pose in every test frame, and
//! report accuracy (ADD-0.1d), latency and overlay pictures.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;
use sa6d::dataset::{csv::write_results, Dataset};
use sa6d::engine::{EngineConfig, RefSelect, Sa6dEngine};
use sa6d::eval::confidence::confidence_report;
use sa6d::eval::overlay::{box_corners, overlay, OverlaySpec};
use sa6d::eval::protocol::{plan, ProtocolConfig, RefSource, ReferenceDraw};
use sa6d::eval::report::{markdown_table, mean_line, object_kinds, per_object};
use sa6d::eval::runner::run_in_process;
use sa6d::eval::{evaluate, EvalOptions};
use sa6d::infer::{InferConfig, Inference};
use sa6d::synth::{generate, SynthConfig};

/// Options of `sa6d demo`.
#[derive(clap::Args)]
pub struct Args {
    /// Output folder (scenes, results CSV, overlays).
    #[arg(long, default_value = "demo-out")]
    out: PathBuf,
    /// Seed of the generated scenes.
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Test frames of the object.
    #[arg(long, default_value_t = 12)]
    tests: usize,
    /// References used for registration.
    #[arg(long, default_value_t = 20)]
    refs: usize,
    /// Model and runtime locations.
    #[command(flatten)]
    infer: InferConfig,
}

/// Runs the subcommand.
pub fn run(args: Args) -> anyhow::Result<()> {
    let data = args.out.join("scenes");
    let synth = SynthConfig {
        seed: args.seed,
        objects: 1,
        refs: args.refs.max(1),
        tests: args.tests.max(1),
        distractors: 5,
        ..Default::default()
    };
    println!(
        "generating 1 object × ({} refs + {} tests) into {}",
        synth.refs,
        synth.tests,
        data.display()
    );
    let summary = generate(&synth, &data, &|_, _| {}).context("generating the demo scenes")?;
    let ds = Dataset::open(&data)?;
    let nets = Inference::start(&args.infer).context("starting the inference thread")?;
    let engine = Sa6dEngine::new(Arc::new(nets), EngineConfig::default());
    // The generated targets only (ids 1..=targets); the distractors have no references.
    let cfg = ProtocolConfig {
        draw: ReferenceDraw {
            refs_from: RefSource::Split("ref".into()),
            test_split: "test".into(),
            count: args.refs,
            select: RefSelect::Random,
            seed: args.seed,
        },
        objects: (1..=summary.targets as u32).collect(),
        max_queries_per_object: None,
        gt_masks: false,
        detect_presence: false,
        stream: false,
    };
    let plan = plan(&ds, &cfg)?;
    let run = run_in_process(&ds, &engine, &plan, &mut |o| {
        println!(
            "registered object {} from {} references in {:.0} ms ({:.1} MB, d̂ = {:.0} mm)",
            o.obj_id,
            o.references.len(),
            o.register_ms,
            o.model_bytes as f64 / 1e6,
            o.diameter_mm
        );
    })?;
    super::eval_pipeline::print_figures(&run);
    let csv = args.out.join("results.csv");
    write_results(&csv, &run.estimates)?;
    let results = evaluate(&ds, &run.estimates, &EvalOptions::default())?;
    let overlays = args.out.join("overlays");
    std::fs::create_dir_all(&overlays)?;
    for r in results.iter().take(8) {
        let scene = ds.scene("test", r.scene_id)?;
        let frame = scene.load_frame(r.im_id)?;
        let info = ds.model_info(r.obj_id)?;
        let (Some(min), Some(size)) = (info.min_mm, info.size_mm) else {
            continue;
        };
        let after = run
            .estimates
            .iter()
            .find(|e| (e.scene_id, e.im_id, e.obj_id) == (r.scene_id, r.im_id, r.obj_id))
            .map(|e| e.camera_from_object);
        let mask = scene.load_mask_visib(r.im_id, r.gt_index)?;
        let img = overlay(
            &frame.rgb,
            &frame.intrinsics,
            &OverlaySpec {
                corners: box_corners(min, size),
                gt: Some(scene.gt_of(r.im_id)[r.gt_index].camera_from_object),
                before: None,
                after,
                mask: mask.as_ref(),
            },
        );
        img.save(overlays.join(format!("{:06}_{:06}.png", r.scene_id, r.im_id)))?;
    }
    println!(
        "results: {}, overlays (GT green, estimate red): {}\n",
        csv.display(),
        overlays.display()
    );
    for line in confidence_report(&results).lines() {
        println!("{line}");
    }
    let rows = per_object(&ds, &results);
    println!("\n{}", markdown_table(&rows, &object_kinds(ds.root())));
    println!("{}", mean_line(&rows));
    Ok(())
}
