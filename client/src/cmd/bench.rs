//! `sa6d bench` (not built yet).

/// Options of `sa6d bench`.
#[derive(clap::Args)]
pub struct Args {}

/// Runs the subcommand.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`sa6d bench` is not built yet")
}
