//! `--engine-config FILE`: the engine's settings for experiments, from one JSON file.

use std::path::PathBuf;

use anyhow::Context;
use sa6d::engine::EngineConfig;

/// The engine settings file shared by the evaluation commands.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct EngineConfigArgs {
    /// JSON file of engine settings for experiments (partial; unknown keys refused).
    #[arg(long, value_name = "FILE")]
    pub engine_config: Option<PathBuf>,
}

impl EngineConfigArgs {
    /// The settings in the file over the defaults; the defaults when no file is given.
    pub fn load(&self) -> anyhow::Result<EngineConfig> {
        match &self.engine_config {
            Some(path) => EngineConfig::from_json_file(path).context("--engine-config"),
            None => Ok(EngineConfig::default()),
        }
    }
}
