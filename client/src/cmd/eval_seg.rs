//! `sa6d eval-seg` (not built yet).

/// Options of `sa6d eval-seg`.
#[derive(clap::Args)]
pub struct Args {}

/// Runs the subcommand.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`sa6d eval-seg` is not built yet")
}
