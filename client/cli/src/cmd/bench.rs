//! `sa6d bench <which>`: benchmarks that print figures (never timed tests).

use super::{bench_inference, bench_registration};

/// Options of `sa6d bench`.
#[derive(clap::Args)]
pub struct Args {
    #[command(subcommand)]
    which: Which,
}

#[derive(clap::Subcommand)]
enum Which {
    /// XFeat and EfficientNet-Lite0 latency through the ONNX Runtime backend.
    Inference(bench_inference::Args),
    /// Global + ICP registration against Open3D on the same clouds, side by side.
    Registration(bench_registration::Args),
}

/// Runs the chosen benchmark.
pub fn run(args: Args) -> anyhow::Result<()> {
    match args.which {
        Which::Inference(a) => bench_inference::run(a),
        Which::Registration(a) => bench_registration::run(a),
    }
}
