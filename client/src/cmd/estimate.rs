//! `sa6d estimate` (not built yet).

/// Options of `sa6d estimate`.
#[derive(clap::Args)]
pub struct Args {}

/// Runs the subcommand.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`sa6d estimate` is not built yet")
}
