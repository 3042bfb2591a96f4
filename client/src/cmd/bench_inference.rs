//! `sa6d bench inference`: XFeat and EfficientNet-Lite0 latency through the ONNX Runtime
//! backend on its own thread, as the rest of the service calls it.

use std::time::Instant;

use anyhow::Context;
use image::{Rgb, RgbImage};
use sa6d::infer::{self, InferConfig, Inference};

/// Options of `sa6d bench inference`.
#[derive(clap::Args)]
pub struct Args {
    /// ONNX Runtime intra-op threads (default: the number of cores).
    #[arg(long, default_value_t = infer::default_intra_threads())]
    threads: usize,
    /// Timed runs per case, after the warm-up runs.
    #[arg(long, default_value_t = 30)]
    iters: usize,
    /// Untimed runs per case before timing.
    #[arg(long, default_value_t = 3)]
    warmup: usize,
    /// Let ONNX Runtime's threads spin between runs.
    #[arg(long)]
    spin: bool,
}

/// Median, 90th percentile and mean of a set of durations, in milliseconds.
struct Summary {
    median_ms: f64,
    p90_ms: f64,
    mean_ms: f64,
}

fn summarise(mut ms: Vec<f64>) -> Summary {
    ms.sort_by(f64::total_cmp);
    let at = |q: f64| ms[((ms.len() - 1) as f64 * q).round() as usize];
    Summary {
        median_ms: at(0.5),
        p90_ms: at(0.9),
        mean_ms: ms.iter().sum::<f64>() / ms.len() as f64,
    }
}

fn time(
    warmup: usize,
    iters: usize,
    mut f: impl FnMut() -> sa6d::Result<()>,
) -> anyhow::Result<Summary> {
    for _ in 0..warmup {
        f()?;
    }
    let mut ms = Vec::with_capacity(iters);
    for _ in 0..iters {
        let t0 = Instant::now();
        f()?;
        ms.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    Ok(summarise(ms))
}

/// A deterministic textured test image (no files needed).
fn test_image(width: u32, height: u32) -> RgbImage {
    RgbImage::from_fn(width, height, |x, y| {
        let checker = if (x / 24 + y / 24) % 2 == 0 { 60 } else { 190 };
        Rgb([
            ((7 * x + 13 * y) % 256) as u8,
            checker,
            ((x * y / 17 + 3 * x) % 256) as u8,
        ])
    })
}

fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "n/a".into())
}

/// Runs the benchmark.
pub fn run(args: Args) -> anyhow::Result<()> {
    anyhow::ensure!(args.iters > 0, "--iters must be at least 1");
    let config = InferConfig {
        intra_threads: args.threads,
        intra_op_spinning: args.spin,
        ..InferConfig::default()
    };
    let t0 = Instant::now();
    let inference = Inference::start(&config).context("starting the inference backend")?;
    println!(
        "backend: {} (spinning {}), start-up incl. manifest check and warm-up {:.0} ms",
        inference.description(),
        if args.spin { "on" } else { "off" },
        t0.elapsed().as_secs_f64() * 1e3
    );
    println!(
        "cores {}, load average before {}; {} timed runs per case after {} warm-up",
        infer::default_intra_threads(),
        load_average(),
        args.iters,
        args.warmup
    );
    println!(
        "{:<34} {:>9} {:>9} {:>9}",
        "case", "median ms", "p90 ms", "mean ms"
    );
    let row = |name: &str, s: &Summary| {
        println!(
            "{name:<34} {:>9.2} {:>9.2} {:>9.2}",
            s.median_ms, s.p90_ms, s.mean_ms
        )
    };

    for (w, h) in [(640, 480), (320, 240)] {
        let img = test_image(w, h);
        let tensor = infer::xfeat_input(&img)?.tensor;
        let net = time(args.warmup, args.iters, || {
            inference.run_xfeat(tensor.clone()).map(drop)
        })?;
        row(&format!("xfeat {w}x{h} network"), &net);
        let full = time(args.warmup, args.iters, || {
            inference.dense_features(&img).map(drop)
        })?;
        row(&format!("xfeat {w}x{h} dense_features"), &full);
    }

    let side = infer::EMBED_INPUT_SIDE as u32;
    for batch in [1usize, 8, 32] {
        let crops: Vec<RgbImage> = (0..batch)
            .map(|i| test_image(side + i as u32, side))
            .collect();
        let tensor = infer::embed_input(&crops)?;
        let s = time(args.warmup, args.iters, || {
            inference.run_embed(tensor.clone()).map(drop)
        })?;
        row(&format!("efficientnet batch {batch:>2} (per batch)"), &s);
        let per_crop = Summary {
            median_ms: s.median_ms / batch as f64,
            p90_ms: s.p90_ms / batch as f64,
            mean_ms: s.mean_ms / batch as f64,
        };
        row(
            &format!("efficientnet batch {batch:>2} (per crop)"),
            &per_crop,
        );
    }
    let crops: Vec<RgbImage> = (0..32).map(|i| test_image(160 + 4 * i, 200)).collect();
    let s = time(args.warmup, args.iters, || {
        inference.embed_crops(&crops).map(drop)
    })?;
    row("embed_crops 32 resized (per call)", &s);
    println!("load average after {}", load_average());
    Ok(())
}
