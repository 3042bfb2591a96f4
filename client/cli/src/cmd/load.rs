//! `sa6d load`: closed-loop load test of a running server's Estimate call (or, with `--stream`,
//! one EstimateStream per client) — N concurrent clients for a fixed time — reporting the latency
//! of served calls, throughput, refusals (overload, waited on as the server asks) and errors by
//! code. The last line is machine-readable: `throughput=<x>/s p50=<ms>ms p99=<ms>ms errors=<n>
//! refused=<share>`, with `--stream` `fps=<total>/s per_stream=<x>/s p50=… p99=… errors=…
//! refused=…` (see `sa6d_cli::load::Report::summary_line`).

use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use sa6d::dataset::Dataset;
use sa6d::math::Intrinsics;
use sa6d_cli::load::{self, Plan, Progress};
use sa6d_cli::{wire, ServerArgs};
use sa6d_client::pb;

/// Options of `sa6d load`.
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    server: ServerArgs,
    /// Registered object ids to estimate in every frame.
    #[arg(long = "object", required = true)]
    objects: Vec<String>,
    /// Concurrent clients, each sending its next request when the previous answer arrives.
    #[arg(long, default_value_t = 1)]
    concurrency: usize,
    /// Each client sends its frames over one EstimateStream instead of unary Estimate calls.
    #[arg(long)]
    stream: bool,
    /// Seconds to run.
    #[arg(long, default_value_t = 10.0)]
    duration: f64,
    /// BOP dataset root to take frames from (default: one generated frame).
    #[arg(long)]
    dataset: Option<PathBuf>,
    /// Split of `--dataset`.
    #[arg(long, default_value = "test")]
    split: String,
    /// Scene of `--dataset` (default: its first).
    #[arg(long)]
    scene: Option<u32>,
    /// Frames taken from the scene and cycled through.
    #[arg(long, default_value_t = 10)]
    frames: usize,
    /// Size of the generated frame, `WxH`.
    #[arg(long, default_value = "640x480")]
    synthetic_size: String,
    /// Hide the progress bar.
    #[arg(long)]
    quiet: bool,
}

fn dataset_frames(root: &std::path::Path, args: &Args) -> anyhow::Result<Vec<pb::Frame>> {
    let ds = Dataset::open(root)?;
    let scene_id = match args.scene {
        Some(s) => s,
        None => *ds
            .scene_ids(&args.split)?
            .first()
            .context("split has no scenes")?,
    };
    let scene = ds.scene(&args.split, scene_id)?;
    let mut out = Vec::new();
    for im_id in scene.image_ids().into_iter().take(args.frames.max(1)) {
        let cam = scene.camera(im_id)?;
        let rgb = ["png", "jpg", "jpeg"]
            .iter()
            .map(|e| scene.dir.join(format!("rgb/{im_id:06}.{e}")))
            .find(|p| p.is_file())
            .with_context(|| format!("no rgb/{im_id:06}.png|jpg"))?;
        out.push(wire::frame_from_files(
            &rgb,
            &scene.dir.join(format!("depth/{im_id:06}.png")),
            cam.depth_scale_mm,
            &cam.intrinsics,
        )?);
    }
    Ok(out)
}

/// A deterministic frame: a colour gradient over a tilted plane.
fn synthetic_frame(size: &str) -> anyhow::Result<pb::Frame> {
    let (w, h) = size.split_once('x').context("--synthetic-size is WxH")?;
    let (w, h): (u32, u32) = (w.parse()?, h.parse()?);
    let rgb = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([(x * 255 / w) as u8, (y * 255 / h) as u8, 128])
    });
    let depth: Vec<f32> = (0..w * h).map(|i| 800.0 + (i % w) as f32 * 0.2).collect();
    let depth_mm = sa6d::frame::DepthMm {
        width: w,
        height: h,
        data: depth,
    };
    let k = Intrinsics {
        fx: w as f64,
        fy: w as f64,
        cx: w as f64 / 2.0,
        cy: h as f64 / 2.0,
    };
    let frame = sa6d::frame::RgbdFrame::new(rgb, depth_mm, k)?;
    Ok(wire::frame_from_rgbd(&frame))
}

/// Runs the subcommand.
pub fn run(args: Args) -> anyhow::Result<()> {
    let frames = Arc::new(match &args.dataset {
        Some(root) => dataset_frames(root, &args)?,
        None => vec![synthetic_frame(&args.synthetic_size)?],
    });
    let plan = Plan {
        objects: args.objects.clone(),
        frames,
        concurrency: args.concurrency.max(1),
        duration: Duration::from_secs_f64(args.duration.max(0.1)),
        stream: args.stream,
    };
    println!(
        "frames={} objects={}",
        plan.frames.len(),
        plan.objects.len()
    );
    sa6d_cli::runtime()?.block_on(async move {
        let client = args.server.connect().await?;
        let progress = Arc::new(Progress::default());
        let bar = progress_bar(plan.duration, args.quiet);
        let started = Instant::now();
        let until = started + plan.duration;
        let load = tokio::spawn({
            let progress = progress.clone();
            async move { load::run(&client, plan, progress).await }
        });
        while Instant::now() < until {
            tokio::time::sleep(Duration::from_millis(250)).await;
            show(&bar, &progress, started.elapsed());
        }
        let report = load.await.context("load task")??;
        bar.finish_and_clear();
        for line in report.lines() {
            println!("{line}");
        }
        Ok(())
    })
}

fn progress_bar(duration: Duration, quiet: bool) -> indicatif::ProgressBar {
    let bar = if quiet {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(duration.as_millis() as u64)
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {msg}")
            .expect("static template")
            .progress_chars("=> "),
    );
    bar
}

fn show(bar: &indicatif::ProgressBar, progress: &Progress, elapsed: Duration) {
    let n = progress.served.load(Ordering::Relaxed);
    bar.set_position(elapsed.as_millis() as u64);
    bar.set_message(format!(
        "ok={n} refused={} errors={} {:.1}/s",
        progress.refused.load(Ordering::Relaxed),
        progress.failed.load(Ordering::Relaxed),
        n as f64 / elapsed.as_secs_f64()
    ));
}
