//! `sa6d-server`: the long-running gRPC + HTTP/JSON pose service.
//!
//! Everything is in the library (`sa6d::api::run::run(config, engine)`, generic over
//! `sa6d::engine::contract::PoseEngine`); this file only parses flags, sets up logging, starts the
//! inference thread and builds the SA6D engine.

use std::sync::Arc;

use anyhow::Context;
use clap::Parser;
use sa6d::config::Config;
use sa6d::engine::{EngineConfig, Sa6dEngine};
use sa6d::infer::{InferConfig, Inference};

fn main() -> anyhow::Result<()> {
    let config = Config::parse();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let threads = config.engine.inference_threads.max(1);
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("sa6d-geom-{i}"))
        .build_global()
        .context("starting the geometry thread pool")?;
    let mut infer = InferConfig {
        intra_threads: threads,
        ..InferConfig::default()
    };
    if let Some(dir) = &config.engine.cache_dir {
        infer.cache_dir = dir.clone();
    }
    // Checks the model manifest, loads ONNX Runtime and warms up (about a second); a missing or
    // altered model stops start-up here with the file's name and the set-up command.
    let nets = Inference::start(&infer).context("starting the inference thread")?;
    let engine = Sa6dEngine::new(Arc::new(nets), EngineConfig::default());
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("sa6d-io")
        .build()?;
    runtime.block_on(sa6d::api::run::run(config, engine))
}
