//! `sa6d demo` (not built yet).

/// Options of `sa6d demo`.
#[derive(clap::Args)]
pub struct Args {}

/// Runs the subcommand.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`sa6d demo` is not built yet")
}
