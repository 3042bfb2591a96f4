//! `sa6d eval` (not built yet).

/// Options of `sa6d eval`.
#[derive(clap::Args)]
pub struct Args {}

/// Runs the subcommand.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`sa6d eval` is not built yet")
}
