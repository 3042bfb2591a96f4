//! `sa6d`: the command-line tool — demo, dataset synthesis, evaluation, registration benchmarks,
//! and the service client (register, estimate, objects, load).

use clap::{Parser, Subcommand};

mod cmd;

/// Few-shot 6D pose estimation of novel objects: tools and service client.
#[derive(Parser)]
#[command(name = "sa6d", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

// Parsed once at start-up, so the size spread between variants costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand)]
enum Command {
    /// The main job on a built-in default: generate scenes, register an object, estimate, report.
    Demo(cmd::demo::Args),
    /// Generate a deterministic BOP dataset of cluttered tabletop scenes.
    Synth(cmd::synth::Args),
    /// Evaluate poses (in-process pipeline, a server, or a predictions CSV) against BOP ground truth.
    Eval(cmd::eval::Args),
    /// Accuracy against the number of references, from one result CSV per reference count.
    EvalCurve(cmd::eval_curve::Args),
    /// Evaluate the segmentor and the self-adaptation (target identification).
    EvalSeg(cmd::eval_seg::Args),
    /// Training rows of the learned segmentor's pair model from BOP datasets with masks.
    SegmentPairs(cmd::segment_pairs::Args),
    /// Register two point clouds (global + ICP) and print target_from_source.
    Align(cmd::align::Args),
    /// Micro- and macro-benchmarks (inference, registration vs Open3D).
    Bench(cmd::bench::Args),
    /// Register an object on a running server from a BOP dataset.
    Register(cmd::register::Args),
    /// Estimate poses of registered objects in frames, through a running server.
    Estimate(cmd::estimate::Args),
    /// List or remove objects on a running server.
    Objects(cmd::objects::Args),
    /// Load-test a running server.
    Load(cmd::load::Args),
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::Demo(a) => cmd::demo::run(a),
        Command::Synth(a) => cmd::synth::run(a),
        Command::Eval(a) => cmd::eval::run(a),
        Command::EvalCurve(a) => cmd::eval_curve::run(a),
        Command::EvalSeg(a) => cmd::eval_seg::run(a),
        Command::SegmentPairs(a) => cmd::segment_pairs::run(a),
        Command::Align(a) => cmd::align::run(a),
        Command::Bench(a) => cmd::bench::run(a),
        Command::Register(a) => cmd::register::run(a),
        Command::Estimate(a) => cmd::estimate::run(a),
        Command::Objects(a) => cmd::objects::run(a),
        Command::Load(a) => cmd::load::run(a),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn connection_flags_work_before_and_after_a_subcommand() {
        for argv in [
            &["sa6d", "objects", "ls", "--server", "http://127.0.0.1:1"][..],
            &["sa6d", "objects", "--server", "http://127.0.0.1:1", "ls"][..],
            &[
                "sa6d",
                "objects",
                "rm",
                "a",
                "--api-key",
                "k",
                "--timeout-ms",
                "5",
            ][..],
        ] {
            Cli::try_parse_from(argv).unwrap_or_else(|e| panic!("{argv:?}: {e}"));
        }
    }

    #[test]
    fn intrinsics_parse_as_one_comma_separated_list() {
        let argv = [
            "sa6d",
            "estimate",
            "--object",
            "a",
            "--rgb",
            "c.png",
            "--depth",
            "d.png",
            "--intrinsics",
            "1066.8,1067.5,313.0,241.3",
        ];
        Cli::try_parse_from(argv).unwrap_or_else(|e| panic!("{argv:?}: {e}"));
    }

    #[test]
    fn eval_keeps_a_small_surface() {
        use clap::CommandFactory;
        let mut cli = Cli::command();
        cli.build();
        let eval = cli.find_subcommand("eval").expect("eval");
        let shown: Vec<_> = eval
            .get_arguments()
            .filter(|a| !a.is_hide_set() && a.get_id() != "help")
            .map(|a| a.get_id().to_string())
            .collect();
        assert!(shown.len() <= 16, "{} options: {shown:?}", shown.len());
    }
}
