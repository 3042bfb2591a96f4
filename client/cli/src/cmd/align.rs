//! `sa6d align`: registers any two PLY point clouds with the geometry pipeline (FPFH + RANSAC and
//! FGR, then robust point-to-plane ICP) and prints `target_from_source`.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use sa6d::geometry::cloud::PointCloud;
use sa6d::geometry::pipeline::{register, NormalHint, PipelineParams};
use sa6d::geometry::ply::read_ply;
use sa6d::math::{Iso3, Point3};

/// Options of `sa6d align`.
///
/// Units: the pipeline works in metres. With `--unit auto` (the default) a cloud whose bounding
/// box diagonal exceeds 20 is taken to be in millimetres (and otherwise in metres); both clouds
/// must share one unit. The printed translation and RMSE are in the clouds' own unit (and the
/// JSON RMSE in mm). Normals: a cloud's own normals orient the estimated ones; a cloud without
/// normals that lies in front of the origin (z > 0) is treated as a camera-frame scan (normals
/// toward the origin), anything else gets normals away from its centroid.
#[derive(clap::Args)]
pub struct Args {
    /// Cloud to move (PLY, ascii or binary).
    #[arg(long)]
    source: PathBuf,
    /// Cloud to align to (PLY).
    #[arg(long)]
    target: PathBuf,
    /// Voxel size in millimetres; other radii scale with it (normals 2×, FPFH 5×, RANSAC 1.5×, ICP 1×).
    #[arg(long, default_value_t = 5.0)]
    voxel_mm: f64,
    /// Unit of the clouds: auto, m or mm.
    #[arg(long, default_value = "auto")]
    unit: String,
    /// RANSAC seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

fn diagonal(c: &PointCloud) -> f32 {
    let mut lo = Point3::new(f32::INFINITY, f32::INFINITY, f32::INFINITY);
    let mut hi = -lo;
    for p in &c.points {
        lo = lo.inf(p);
        hi = hi.sup(p);
    }
    (hi - lo).norm()
}

fn scaled(c: &PointCloud, s: f32) -> PointCloud {
    PointCloud {
        points: c
            .points
            .iter()
            .map(|p| Point3::from(p.coords * s))
            .collect(),
        normals: c.normals.clone(),
        colors: c.colors.clone(),
    }
}

fn hint_for(c: &PointCloud) -> NormalHint {
    if c.normals.is_some() {
        return NormalHint::Existing;
    }
    let n = c.points.len().max(1) as f32;
    let mean_z = c.points.iter().map(|p| p.z).sum::<f32>() / n;
    let min_z = c.points.iter().map(|p| p.z).fold(f32::INFINITY, f32::min);
    if min_z > 0.0 && mean_z > diagonal(c) {
        NormalHint::Viewpoint(Point3::origin())
    } else {
        NormalHint::AwayFromCentroid
    }
}

/// Runs the subcommand.
pub fn run(args: Args) -> anyhow::Result<()> {
    let source =
        read_ply(&args.source).with_context(|| format!("reading {}", args.source.display()))?;
    let target =
        read_ply(&args.target).with_context(|| format!("reading {}", args.target.display()))?;
    if !(args.voxel_mm.is_finite() && args.voxel_mm > 0.0) {
        anyhow::bail!("--voxel-mm must be > 0");
    }
    let to_m: f32 = match args.unit.as_str() {
        "m" => 1.0,
        "mm" => 1e-3,
        "auto" => {
            let d = diagonal(&source).max(diagonal(&target));
            if d > 20.0 {
                1e-3
            } else {
                1.0
            }
        }
        other => anyhow::bail!("--unit must be auto, m or mm, got {other}"),
    };
    let unit = if to_m == 1.0 { "m" } else { "mm" };
    tracing::info!(unit, "cloud unit");
    let (src_m, tgt_m) = (scaled(&source, to_m), scaled(&target, to_m));
    let mut params = PipelineParams::for_voxel((args.voxel_mm * 1e-3) as f32);
    params.ransac.seed = args.seed;
    params.fgr.seed = args.seed;
    let started = Instant::now();
    let reg = register(&src_m, hint_for(&src_m), &tgt_m, hint_for(&tgt_m), &params)?;
    let time_ms = started.elapsed().as_secs_f64() * 1e3;
    // Back to the clouds' unit: only the translation scales.
    let mut t: Iso3 = reg.target_from_source;
    t.translation.vector /= to_m;
    let m = t.to_homogeneous();
    let rows: Vec<Vec<f64>> = (0..4)
        .map(|r| (0..4).map(|c| m[(r, c)] as f64).collect())
        .collect();
    let rmse_mm = reg.inlier_rmse_m * 1e3;
    if args.json {
        println!(
            "{}",
            serde_json::json!({
                "target_from_source": rows,
                "fitness": reg.fitness,
                "inlier_rmse_mm": rmse_mm,
                "time_ms": time_ms,
            })
        );
    } else {
        println!("target_from_source (translation in {unit}):");
        for r in &rows {
            println!(
                "  {:>12.6} {:>12.6} {:>12.6} {:>12.6}",
                r[0], r[1], r[2], r[3]
            );
        }
        println!("fitness {:.4}", reg.fitness);
        println!(
            "inlier_rmse {:.6} {unit} ({rmse_mm:.3} mm)",
            reg.inlier_rmse_m / to_m as f64
        );
        println!(
            "time {time_ms:.1} ms (global estimate from {}, {} ICP iterations)",
            reg.global_method, reg.icp_iterations
        );
    }
    Ok(())
}
