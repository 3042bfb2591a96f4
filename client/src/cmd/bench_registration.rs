//! `sa6d bench registration` (not built yet).

/// Options of `sa6d bench registration`.
#[derive(clap::Args)]
pub struct Args {}

/// Runs the benchmark.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`sa6d bench registration` is not built yet")
}
