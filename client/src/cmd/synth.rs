//! `sa6d synth` (not built yet).

/// Options of `sa6d synth`.
#[derive(clap::Args)]
pub struct Args {}

/// Runs the subcommand.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`sa6d synth` is not built yet")
}
