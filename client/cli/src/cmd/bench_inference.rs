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

/// Median, 90th percentile and mean wall time, and mean CPU time of the whole process (all
/// threads), in milliseconds. CPU time hardly depends on other load on the machine; wall time
/// does.
struct Summary {
    median_ms: f64,
    p90_ms: f64,
    mean_ms: f64,
    cpu_ms: Option<f64>,
}

impl Summary {
    fn per(&self, n: usize) -> Summary {
        let n = n as f64;
        Summary {
            median_ms: self.median_ms / n,
            p90_ms: self.p90_ms / n,
            mean_ms: self.mean_ms / n,
            cpu_ms: self.cpu_ms.map(|c| c / n),
        }
    }
}

fn summarise(mut ms: Vec<f64>, cpu_ms: Option<f64>) -> Summary {
    ms.sort_by(f64::total_cmp);
    let at = |q: f64| ms[((ms.len() - 1) as f64 * q).round() as usize];
    Summary {
        median_ms: at(0.5),
        p90_ms: at(0.9),
        mean_ms: ms.iter().sum::<f64>() / ms.len() as f64,
        cpu_ms,
    }
}

/// Time on CPU of the live threads of this process so far, in nanoseconds (Linux schedstat);
/// the benchmark keeps its threads alive while it measures.
fn process_cpu_ns() -> Option<u64> {
    let mut total = 0u64;
    for task in std::fs::read_dir("/proc/self/task").ok()?.flatten() {
        let stat = std::fs::read_to_string(task.path().join("schedstat")).ok()?;
        total += stat.split_whitespace().next()?.parse::<u64>().ok()?;
    }
    Some(total)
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
    let cpu0 = process_cpu_ns();
    for _ in 0..iters {
        let t0 = Instant::now();
        f()?;
        ms.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    let cpu_ms = cpu0
        .zip(process_cpu_ns())
        .map(|(a, b)| b.saturating_sub(a) as f64 / 1e6 / iters as f64);
    Ok(summarise(ms, cpu_ms))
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
        "{:<34} {:>9} {:>9} {:>9} {:>9}",
        "case", "median ms", "p90 ms", "mean ms", "cpu ms"
    );
    let row = |name: &str, s: &Summary| {
        let cpu = s.cpu_ms.map_or("n/a".to_string(), |c| format!("{c:.2}"));
        println!(
            "{name:<34} {:>9.2} {:>9.2} {:>9.2} {cpu:>9}",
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
        row(
            &format!("efficientnet batch {batch:>2} (per crop)"),
            &s.per(batch),
        );
    }
    let crops: Vec<RgbImage> = (0..32).map(|i| test_image(160 + 4 * i, 200)).collect();
    let s = time(args.warmup, args.iters, || {
        inference.embed_crops(&crops).map(drop)
    })?;
    row("embed_crops 32 resized (per call)", &s);
    println!("load average after {}", load_average());
    println!("(cpu ms: time on CPU of all threads per run; with N threads an idle machine's");
    println!(" wall time is about cpu / N or more, whatever the load was here)");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn summary_takes_median_p90_and_mean() {
        let s = summarise((1..=11).rev().map(f64::from).collect(), Some(22.0));
        assert_eq!((s.median_ms, s.p90_ms, s.mean_ms), (6.0, 10.0, 6.0));
        let per = s.per(2);
        assert_eq!((per.median_ms, per.cpu_ms), (3.0, Some(11.0)));
    }
}
