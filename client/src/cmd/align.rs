//! `sa6d align` (not built yet).

/// Options of `sa6d align`.
#[derive(clap::Args)]
pub struct Args {}

/// Runs the subcommand.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`sa6d align` is not built yet")
}
