//! `sa6d segment-pairs`: the training rows of the learned grouping model from BOP datasets with
//! visible masks (what `models/train_segmentor.py` trains on), with the over-segmentation's
//! figures: regions per frame, and the best-IoU the grouping reaches when the ground truth
//! decides every merge (the ceiling of any pair model on this over-segmentation).

mod artefacts;

use crate::cmd::eval_seg::load::Split;
use anyhow::{bail, Context, Result};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use sa6d::vision::segment::affinity::PAIR_FEATURES;
use sa6d::vision::segment::learned::training_rows;
use sa6d::vision::segment::SegmentorConfig;
use std::io::Write;
use std::path::PathBuf;

/// Options of `sa6d segment-pairs`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// BOP datasets (each with `ref` and `test` splits of frames with `mask_visib`).
    #[arg(long, required = true, num_args = 1..)]
    pub dataset: Vec<PathBuf>,
    /// Output folder: `features.f32` (rows × 26, little-endian), `same.u8`, `weight.f32`,
    /// `info.json`.
    #[arg(long)]
    pub out: PathBuf,
    /// Seed of the sensor artefacts drawn for each frame (see `artefacts::randomise`).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// Runs the subcommand.
pub fn run(args: Args) -> Result<()> {
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let mut features =
        std::io::BufWriter::new(std::fs::File::create(args.out.join("features.f32"))?);
    let mut same = Vec::new();
    let mut weight = Vec::new();
    let config = SegmentorConfig::default();
    let mut rng = ChaCha8Rng::seed_from_u64(args.seed);
    let (mut frames, mut ious, mut regions) = (0usize, Vec::new(), 0usize);
    for dataset in &args.dataset {
        let ds = sa6d::dataset::Dataset::open(dataset)?;
        for split_name in ["ref", "test"] {
            if !dataset.join(split_name).is_dir() {
                continue;
            }
            let split = Split::open(&ds, split_name)?;
            for (scene_id, im_id) in split.frames() {
                let f = split.load(scene_id, im_id).with_context(|| {
                    format!("{} {split_name} {scene_id}/{im_id}", dataset.display())
                })?;
                let mut instance = vec![0u32; f.frame.width() as usize * f.frame.height() as usize];
                for (k, g) in f.gt.iter().enumerate() {
                    for (slot, &m) in instance.iter_mut().zip(&g.mask_visib) {
                        if m {
                            *slot = k as u32 + 1;
                        }
                    }
                }
                let frame = artefacts::randomise(&f.frame, &mut rng)?;
                let rows = training_rows(&frame, &instance, &config)?;
                if rows.features.len() != rows.same.len() * PAIR_FEATURES {
                    bail!("internal: feature rows do not match labels");
                }
                for v in &rows.features {
                    features.write_all(&v.to_le_bytes())?;
                }
                same.extend_from_slice(&rows.same);
                weight.extend(rows.weight.iter().flat_map(|w| w.to_le_bytes()));
                for g in &f.gt {
                    if g.mask_visib.iter().any(|&m| m) && g.visib_fract.is_none_or(|v| v >= 0.3) {
                        ious.push(rows.oracle.best_iou(&g.mask_visib)?.1);
                    }
                }
                regions += rows.oracle.segments.len();
                frames += 1;
                if frames % 50 == 0 {
                    eprintln!("segment-pairs: {frames} frames, {} pairs", same.len());
                }
            }
        }
    }
    features.flush()?;
    std::fs::write(args.out.join("same.u8"), &same)?;
    std::fs::write(args.out.join("weight.f32"), &weight)?;
    let mean_iou = ious.iter().sum::<f64>() / ious.len().max(1) as f64;
    let positives = same.iter().filter(|&&s| s == 1).count();
    let info = serde_json::json!({
        "rows": same.len(),
        "features": PAIR_FEATURES,
        "positives": positives,
        "frames": frames,
        "oracle_best_iou_mean": mean_iou,
        "oracle_segments_per_frame": regions as f64 / frames.max(1) as f64,
    });
    std::fs::write(
        args.out.join("info.json"),
        serde_json::to_string_pretty(&info)?,
    )?;
    println!(
        "segment-pairs: {frames} frames, {} pairs ({positives} same-object), oracle grouping best-IoU mean {mean_iou:.3} over {} instances",
        same.len(),
        ious.len()
    );
    Ok(())
}
