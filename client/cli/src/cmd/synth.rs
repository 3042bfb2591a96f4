//! `sa6d synth`: generate a deterministic BOP dataset of cluttered tabletop scenes.

use std::path::PathBuf;
use std::time::Instant;

use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use indicatif::{ProgressBar, ProgressStyle};
use sa6d::synth::contact::contact_sheet;
use sa6d::synth::{generate, Sequence, SynthConfig};

/// Options of `sa6d synth`.
#[derive(clap::Args)]
pub struct Args {
    /// Output folder (created; existing files are overwritten).
    #[arg(long)]
    out: PathBuf,
    /// Seed of every random choice: the same seed gives the same bytes.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Procedural target objects (shape and appearance families alternate).
    #[arg(long, default_value_t = 8)]
    objects: usize,
    /// Reference images per target (one static scene the camera circles).
    #[arg(long, default_value_t = 20)]
    refs: usize,
    /// Test images per target (cluttered, often heavily occluded).
    #[arg(long, default_value_t = 30)]
    tests: usize,
    /// Clutter-only objects.
    #[arg(long, default_value_t = 6)]
    distractors: usize,
    /// External meshes (OBJ with MTL/texture, or PLY with vertex colours) added as targets.
    #[arg(long = "mesh")]
    meshes: Vec<PathBuf>,
    /// Factor from the meshes' units to mm (1000 for metres).
    #[arg(long, default_value_t = 1.0)]
    mesh_scale: f32,
    /// raw depth × this = mm.
    #[arg(long, default_value_t = 0.1)]
    depth_scale: f64,
    /// Write noise-free depth and colour.
    #[arg(long)]
    no_noise: bool,
    /// Make each target's test frames one sequence: a static cluttered scene seen by a slowly
    /// moving camera; `removed` also takes the target away for the middle third of the frames.
    #[arg(long, value_enum)]
    sequence: Option<Sequence>,
    /// Share of the clutter objects put on top of a flat-topped object (a box, an upright can)
    /// instead of the table: clutter on clutter (0 to 1).
    #[arg(long, default_value_t = 0.0)]
    stack_share: f64,
    /// Also write a contact sheet PNG (two reference and two test frames: RGB, depth, masks).
    #[arg(long)]
    contact_sheet: Option<PathBuf>,
}

/// Runs the subcommand.
pub fn run(args: Args) -> anyhow::Result<()> {
    if !(0.0..=1.0).contains(&args.stack_share) {
        anyhow::bail!(
            "--stack-share must be within [0, 1], got {}",
            args.stack_share
        );
    }
    let cfg = SynthConfig {
        seed: args.seed,
        objects: args.objects,
        refs: args.refs,
        tests: args.tests,
        distractors: args.distractors,
        meshes: args.meshes,
        mesh_scale: args.mesh_scale,
        depth_scale_mm: args.depth_scale,
        noise: !args.no_noise,
        sequence: args.sequence,
        stack_share: args.stack_share,
    };
    let start = Instant::now();
    let bar = ProgressBar::new(0);
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} frames  {elapsed} (eta {eta})")
            .expect("static template"),
    );
    let progress = |done: usize, total: usize| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    };
    let s = generate(&cfg, &args.out, &progress)?;
    bar.finish_and_clear();
    let secs = start.elapsed().as_secs_f64();
    println!(
        "wrote {} frames ({} targets × ({} ref + {} test)), {} models to {} in {secs:.1} s ({} threads)",
        s.frames,
        s.targets,
        cfg.refs,
        cfg.tests,
        s.models,
        args.out.display(),
        rayon::current_num_threads()
    );
    if let Some(mode) = cfg.sequence {
        println!("{}", sequence_line(mode, cfg.tests));
    }
    for (name, v) in [
        ("test targets", &s.test_target_visib),
        ("ref targets", &s.ref_target_visib),
    ] {
        if v.is_empty() {
            continue;
        }
        println!("{}", histogram(name, v));
    }
    if let Some(path) = &args.contact_sheet {
        let t = s.targets as u32;
        let mut picks = Vec::new();
        if cfg.refs > 0 {
            picks.push(("ref", 1, 0));
            picks.push((
                "ref",
                t.min(2),
                (cfg.refs as u32 / 2).min(cfg.refs as u32 - 1),
            ));
        }
        if cfg.tests > 0 {
            picks.push(("test", t.min(3), 0));
            picks.push(("test", t.min(4), (cfg.tests as u32 - 1).min(1)));
        }
        let sheet = contact_sheet(&args.out, &picks)?;
        let f = std::io::BufWriter::new(std::fs::File::create(path)?);
        let enc = PngEncoder::new_with_quality(f, CompressionType::Best, FilterType::Adaptive);
        sheet.write_with_encoder(enc)?;
        println!("contact sheet: {}", path.display());
    }
    Ok(())
}

/// What the test frames are when they form sequences.
fn sequence_line(mode: Sequence, frames: usize) -> String {
    let mut s = format!(
        "test frames are sequences: {frames} frames per target (im_id 0–{} in time order), one static scene, moving camera",
        frames.saturating_sub(1)
    );
    let absent = mode.absent_frames(frames);
    if !absent.is_empty() {
        s.push_str(&format!(
            "; the target is absent from frames {}–{} (and from their ground truth)",
            absent.start,
            absent.end - 1
        ));
    }
    s
}

/// A text histogram of visib_fract in 0.1 bins, with the shares that matter for the protocol.
pub fn histogram(name: &str, v: &[f64]) -> String {
    let mut bins = [0usize; 10];
    for &x in v {
        bins[((x * 10.0) as usize).min(9)] += 1;
    }
    let n = v.len() as f64;
    let share = |f: &dyn Fn(f64) -> bool| v.iter().filter(|&&x| f(x)).count() as f64 / n;
    let mut sorted = v.to_vec();
    sorted.sort_by(|a, b| a.total_cmp(b));
    let mut s = format!(
        "visib_fract of {name} (n = {}): median {:.2}; < 0.1: {:.0} %; 0.2–0.7 (30–80 % hidden): {:.0} %; ≥ 0.9: {:.0} %\n",
        v.len(),
        sorted[v.len() / 2],
        100.0 * share(&|x| x < 0.1),
        100.0 * share(&|x| (0.2..0.7).contains(&x)),
        100.0 * share(&|x| x >= 0.9),
    );
    let max = *bins.iter().max().unwrap_or(&1).max(&1);
    for (i, b) in bins.iter().enumerate() {
        s.push_str(&format!(
            "  {:.1}–{:.1} {:>4} {}\n",
            i as f64 / 10.0,
            (i + 1) as f64 / 10.0,
            b,
            "#".repeat(b * 40 / max)
        ));
    }
    s.trim_end().to_string()
}
