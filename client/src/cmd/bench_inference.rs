//! `sa6d bench inference` (not built yet).

/// Options of `sa6d bench inference`.
#[derive(clap::Args)]
pub struct Args {}

/// Runs the benchmark.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`sa6d bench inference` is not built yet")
}
