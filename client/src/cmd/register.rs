//! `sa6d register` (not built yet).

/// Options of `sa6d register`.
#[derive(clap::Args)]
pub struct Args {}

/// Runs the subcommand.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`sa6d register` is not built yet")
}
