//! The pipeline modes of `sa6d eval`: the protocol's flags, the plan they make
//! (`sa6d::eval::protocol::plan`), and the in-process runner; `eval_remote.rs` runs the same plan
//! through a server. Both print the same figures and return the run for the common report.

use std::path::Path;
use std::sync::Arc;

use anyhow::Context;
use sa6d::dataset::{csv::write_results, Dataset};
use sa6d::engine::{EngineConfig, RefSelect, Sa6dEngine};
use sa6d::eval::protocol::{
    plan, quantile, Plan, ProtocolConfig, ProtocolRun, RefSource, ReferenceDraw,
};
use sa6d::eval::runner::run_in_process;
use sa6d::infer::{InferConfig, Inference};

/// How references are drawn: the flags `sa6d eval` and `sa6d register` share, so that both pick
/// the same views.
#[derive(clap::Args, Debug, Clone)]
pub struct ReferenceArgs {
    /// References per object.
    #[arg(long, default_value_t = 20)]
    pub refs: usize,
    /// How references are drawn: `random` (seeded) or `fps` (spread over viewing directions).
    #[arg(long, default_value = "random")]
    pub ref_select: RefSelect,
    /// Split holding the reference frames; `none` takes them from the test split (the first
    /// scene showing the object, or the first half of the only scene).
    #[arg(long, default_value = "ref")]
    pub ref_split: String,
    /// Seed of the reference draw and of registration.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

impl ReferenceArgs {
    /// The draw these flags describe, with queries from `test_split`.
    pub fn draw(&self, test_split: &str) -> ReferenceDraw {
        ReferenceDraw {
            refs_from: RefSource::from_flag(&self.ref_split),
            test_split: test_split.to_string(),
            count: self.refs,
            select: self.ref_select,
            seed: self.seed,
        }
    }
}

/// The protocol's flags (used when no `--predictions` is given).
#[derive(clap::Args, Debug, Clone)]
pub struct ProtocolArgs {
    #[command(flatten)]
    pub references: ReferenceArgs,
    /// Only these object ids (comma-separated; default: every object with references).
    #[arg(long = "objects", value_delimiter = ',')]
    pub objects: Vec<u32>,
    /// At most this many queries per object (evenly spaced over its test frames).
    #[arg(long)]
    pub max_queries: Option<usize>,
    /// Hand the engine each target's ground-truth visible mask instead of its own segmentation
    /// (pose stages alone; in process only).
    #[arg(long)]
    pub gt_masks: bool,
    /// Use the engine's own presence test, and also ask for each object in as many test frames
    /// that do not show it; reports FOUND / NOT_PRESENT shares (in process only).
    #[arg(long)]
    pub detect_presence: bool,
    /// Play each object's query scenes as streams: every frame in order, the previous answer
    /// the next one's prior, the engine's own presence test; reports tracking figures
    /// (`--max-queries` then caps the frames per scene).
    #[arg(long)]
    pub stream: bool,
}

impl ProtocolArgs {
    /// The plan of a run on `split`.
    pub fn plan(&self, ds: &Dataset, split: &str) -> anyhow::Result<Plan> {
        let cfg = ProtocolConfig {
            draw: self.references.draw(split),
            objects: self.objects.clone(),
            max_queries_per_object: self.max_queries,
            gt_masks: self.gt_masks,
            detect_presence: self.detect_presence,
            stream: self.stream,
        };
        Ok(plan(ds, &cfg)?)
    }
}

/// Runs `plan` in process with `config`, prints the figures and returns the run.
pub fn run(
    ds: &Dataset,
    plan: &Plan,
    protocol: &ProtocolArgs,
    config: EngineConfig,
) -> anyhow::Result<ProtocolRun> {
    let nets = Inference::start(&infer_from_env()?).context("starting the inference thread")?;
    let refs = &protocol.references;
    println!(
        "## in-process pipeline: {} refs ({:?}), ablation {:?}, {} rolls, seed {}{}\n",
        refs.refs,
        refs.ref_select,
        config.query.ablation,
        config.roll_steps,
        refs.seed,
        if plan.gt_masks {
            ", ground-truth masks"
        } else {
            ""
        }
    );
    let engine = Sa6dEngine::new(Arc::new(nets), config);
    let run = run_in_process(ds, &engine, plan, &mut |o| eprintln!("{}", o.summary()))?;
    print_figures(&run);
    Ok(run)
}

/// The inference set-up from the environment (`SA6D_CACHE_DIR`, `SA6D_INFER_THREADS`, …), so
/// that `sa6d eval` keeps its flags to the protocol.
pub(crate) fn infer_from_env() -> anyhow::Result<InferConfig> {
    #[derive(clap::Parser)]
    struct FromEnv {
        #[command(flatten)]
        infer: InferConfig,
    }
    use clap::Parser;
    Ok(FromEnv::try_parse_from(["sa6d"])?.infer)
}

/// Writes the run's BOP result CSV into `dir` and says where.
pub fn write_csv(run: &ProtocolRun, dir: &Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let path = dir.join("results.csv");
    write_results(&path, &run.estimates)?;
    println!("results: {}\n", path.display());
    Ok(())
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
    println!("mean per stage (ms): {}", stages.join(", "));
    if let Some(line) = run.fusion_summary() {
        println!("{line}");
    }
    println!();
}
