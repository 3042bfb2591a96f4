//! `sa6d-test-server`: the real server (same flags as `sa6d-server`) over the
//! `CentroidTestEngine` **test double**, for load-testing the service layer with `sa6d load`
//! before the SA6D engine lands (see README, "Service").

use clap::Parser;
use sa6d::config::Config;
use sa6d_tests::engine::CentroidTestEngine;

fn main() -> anyhow::Result<()> {
    let config = Config::parse();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    tracing::warn!("serving the CentroidTestEngine test double, not the SA6D engine");
    let mut engine = CentroidTestEngine::default();
    // Tests of overlapping or interrupted registrations slow registration down.
    if let Ok(ms) = std::env::var("SA6D_TEST_REGISTER_DELAY_MS") {
        engine.register_delay = std::time::Duration::from_millis(ms.parse()?);
    }
    tokio::runtime::Runtime::new()?.block_on(sa6d::api::run::run(config, engine))
}
