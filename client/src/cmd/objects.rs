//! `sa6d objects` (not built yet).

/// Options of `sa6d objects`.
#[derive(clap::Args)]
pub struct Args {}

/// Runs the subcommand.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`sa6d objects` is not built yet")
}
