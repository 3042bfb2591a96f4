//! `sa6d load`: closed-loop load test of a running server's Estimate call — N concurrent
//! clients for a fixed time — reporting the latency histogram, throughput and errors by code.
//! The last line is machine-readable: `throughput=<x>/s p50=<ms>ms p99=<ms>ms errors=<n>`.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use hdrhistogram::Histogram;
use sa6d::dataset::Dataset;
use sa6d::math::Intrinsics;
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

/// What one client saw.
struct Tally {
    latency_us: Histogram<u64>,
    errors: BTreeMap<String, u64>,
}

fn ms(us: u64) -> f64 {
    us as f64 / 1000.0
}

/// Runs the subcommand.
pub fn run(args: Args) -> anyhow::Result<()> {
    let frames = Arc::new(match &args.dataset {
        Some(root) => dataset_frames(root, &args)?,
        None => vec![synthetic_frame(&args.synthetic_size)?],
    });
    let duration = Duration::from_secs_f64(args.duration.max(0.1));
    let concurrency = args.concurrency.max(1);
    sa6d_cli::runtime()?.block_on(async move {
        let client = args.server.connect().await?;
        let done = Arc::new(AtomicU64::new(0));
        let failed = Arc::new(AtomicU64::new(0));
        let started = Instant::now();
        let until = started + duration;
        let mut tasks = Vec::new();
        for c in 0..concurrency {
            let (mut client, frames, objects) =
                (client.clone(), frames.clone(), args.objects.clone());
            let (done, failed) = (done.clone(), failed.clone());
            tasks.push(tokio::spawn(async move {
                let mut tally = Tally {
                    latency_us: Histogram::new_with_bounds(1, 600_000_000, 3)
                        .expect("static bounds"),
                    errors: BTreeMap::new(),
                };
                let mut i = c;
                while Instant::now() < until {
                    let req = pb::EstimateRequest {
                        object_ids: objects.clone(),
                        frame: Some(frames[i % frames.len()].clone()),
                        ..Default::default()
                    };
                    i += 1;
                    let t0 = Instant::now();
                    match client.estimate_with(req).await {
                        Ok(_) => {
                            tally
                                .latency_us
                                .saturating_record(t0.elapsed().as_micros() as u64);
                            done.fetch_add(1, Ordering::Relaxed);
                        }
                        Err(s) => {
                            *tally.errors.entry(format!("{:?}", s.code())).or_default() += 1;
                            failed.fetch_add(1, Ordering::Relaxed);
                            // Back off a little on overload so the loop does not spin.
                            if s.code() == tonic::Code::ResourceExhausted {
                                tokio::time::sleep(Duration::from_millis(10)).await;
                            }
                        }
                    }
                }
                tally
            }));
        }
        let bar = if args.quiet {
            indicatif::ProgressBar::hidden()
        } else {
            indicatif::ProgressBar::new(duration.as_millis() as u64)
        };
        bar.set_style(
            indicatif::ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {msg}")
                .expect("static template")
                .progress_chars("=> "),
        );
        while Instant::now() < until {
            tokio::time::sleep(Duration::from_millis(250)).await;
            let elapsed = started.elapsed().as_secs_f64();
            let n = done.load(Ordering::Relaxed);
            bar.set_position((elapsed * 1000.0) as u64);
            bar.set_message(format!(
                "ok={n} errors={} {:.1}/s",
                failed.load(Ordering::Relaxed),
                n as f64 / elapsed
            ));
        }
        let mut latency =
            Histogram::<u64>::new_with_bounds(1, 600_000_000, 3).expect("static bounds");
        let mut errors: BTreeMap<String, u64> = BTreeMap::new();
        for t in tasks {
            let tally = t.await.context("load task")?;
            latency.add(&tally.latency_us).context("merge histograms")?;
            for (code, n) in tally.errors {
                *errors.entry(code).or_default() += n;
            }
        }
        let elapsed = started.elapsed().as_secs_f64();
        bar.finish_and_clear();
        let ok = latency.len();
        let n_errors: u64 = errors.values().sum();
        println!(
            "concurrency={concurrency} duration_s={elapsed:.1} frames={} objects={}",
            frames.len(),
            args.objects.len()
        );
        println!("requests ok={ok} errors={n_errors}");
        for (code, n) in &errors {
            println!("  error {code}: {n}");
        }
        println!(
            "latency_ms p50={:.1} p90={:.1} p99={:.1} max={:.1} mean={:.1}",
            ms(latency.value_at_quantile(0.5)),
            ms(latency.value_at_quantile(0.9)),
            ms(latency.value_at_quantile(0.99)),
            ms(latency.max()),
            latency.mean() / 1000.0
        );
        println!(
            "throughput={:.2}/s p50={:.1}ms p99={:.1}ms errors={n_errors}",
            ok as f64 / elapsed,
            ms(latency.value_at_quantile(0.5)),
            ms(latency.value_at_quantile(0.99))
        );
        Ok(())
    })
}
