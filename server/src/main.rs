//! `sa6d-server`: the long-running gRPC + HTTP/JSON pose service.
//!
//! Everything is in the library (`sa6d::service::run::run(config, engine)`, generic over
//! `sa6d::engine::contract::PoseEngine`); this file only parses flags, sets up logging and picks
//! the engine.

use clap::Parser;
use sa6d::config::Config;

fn main() -> anyhow::Result<()> {
    let config = Config::parse();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("sa6d-io")
        .build()?;
    runtime.block_on(async move {
        // The pose engine plugs in here, e.g.
        //   sa6d::service::run::run(config, sa6d::engine::Sa6dEngine::new(&config.engine)?).await
        let _ = &config;
        anyhow::bail!(
            "sa6d-server: no pose engine is built into this binary yet (the pipeline, issue #6); \
             the service itself is ready: see sa6d::service::run::run(config, engine)"
        )
    })
}
