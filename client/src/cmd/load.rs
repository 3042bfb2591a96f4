//! `sa6d load` (not built yet).

/// Options of `sa6d load`.
#[derive(clap::Args)]
pub struct Args {}

/// Runs the subcommand.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`sa6d load` is not built yet")
}
