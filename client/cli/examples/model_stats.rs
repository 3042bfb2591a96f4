//! Developer tool: what the registered model looks like as the number of references grows. For
//! every object it draws the references the evaluation protocol would (same selection, same seed),
//! runs registration's target selection (segmentation, centre-positive adaptation, segments made
//! consistent across views) and its fusion, then compares with the ground truth: each reference's
//! target mask against its ground-truth visible mask (missing, wrong = most of the mask is not the
//! object, pixels of other things fused in), and the canonical cloud against the mesh (d̂ against
//! the true diameter, point count, share of points farther than a threshold from the surface).
//!
//! `cargo run --release -p sa6d-client --example model_stats -- DATASET [OBJ,..|all] [REFS] [random|fps] [THRESH_MM]`
//!
//! Set `SA6D_CACHE_DIR` as for `sa6d eval`.

use std::path::PathBuf;

use anyhow::Context;
use sa6d::dataset::Dataset;
use sa6d::engine::contract::CancelFlag;
use sa6d::engine::protocol::{gt_visible_mask, views_of};
use sa6d::engine::register::{
    centre_targets, fuse_canonical, FuseOptions, TargetView, FEATURE_CELL_PX,
};
use sa6d::engine::sa6d::pose_mm_to_m;
use sa6d::engine::{EngineConfig, RefSelect};
use sa6d::geometry::kdtree::KdTree;
use sa6d::vision::adapt::Reference;
use sa6d::vision::features::colour_geometry_features;
use sa6d::vision::GeometricSegmentor;

#[path = "common/mesh.rs"]
mod mesh;
use mesh::sample_surface;

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()),
        )
        .init();
    let args: Vec<String> = std::env::args().skip(1).collect();
    let root = PathBuf::from(
        args.first()
            .context("usage: model_stats DATASET [OBJS|all] [REFS] [random|fps] [THRESH_MM]")?,
    );
    let ds = Dataset::open(&root)?;
    let objs: Vec<u32> = match args.get(1) {
        Some(s) if s != "all" => s.split(',').map(|x| x.parse()).collect::<Result<_, _>>()?,
        _ => ds.models().keys().copied().collect(),
    };
    let refs_wanted: usize = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(20);
    let select: RefSelect = args
        .get(3)
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(RefSelect::Random);
    let thresh_m: f32 = args.get(4).map(|s| s.parse()).transpose()?.unwrap_or(3.0) * 1e-3;
    let segmentor = GeometricSegmentor::default();
    let mut adapt = EngineConfig::default().adapt;
    adapt.max_iterations = 30;
    adapt.stop_loss = 0.01;
    adapt.seed = 0;
    let cancel = CancelFlag::new();

    println!(
        "## {} refs ({select:?}), outlier threshold {:.0} mm",
        refs_wanted,
        thresh_m * 1e3
    );
    println!(
        "| object | d̂ mm | GT d mm | d̂/d | points | outliers | fused-view pts | missing | wrong | partial | foreign px share |"
    );
    println!("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    for obj in objs {
        let candidates = views_of(&ds, "ref", obj, 0.0)?;
        if candidates.is_empty() || !candidates.iter().any(|c| c.0 == obj) {
            continue;
        }
        let poses: Vec<_> = candidates.iter().map(|c| c.2).collect();
        // The protocol's draw with its default seed 0: seed ^ obj_id.
        let picked =
            sa6d::engine::select::select_references(&poses, refs_wanted, select, obj as u64)?;
        let mut frames = Vec::new();
        let mut gts = Vec::new();
        for &i in &picked {
            let (s, im, pose_mm) = candidates[i];
            frames.push((
                ds.scene("ref", s)?.load_frame(im)?,
                pose_mm,
                pose_mm_to_m(&pose_mm),
            ));
            gts.push(gt_visible_mask(&ds, "ref", s, im, obj)?);
        }
        let segmented: Vec<_> = frames
            .iter()
            .map(|(f, _, _)| {
                let features = colour_geometry_features(f, FEATURE_CELL_PX)?;
                let seg = sa6d::vision::Segmentor::segment(&segmentor, f, None)?;
                Ok((seg, features))
            })
            .collect::<sa6d::error::Result<_>>()?;
        let adapt_refs: Vec<Reference> = segmented
            .iter()
            .zip(&frames)
            .map(|((seg, feat), (f, pose_mm, _))| {
                Reference::from_segmentation(seg, feat.clone(), pose_mm, &f.intrinsics, 12)
            })
            .collect::<sa6d::error::Result<_>>()?;
        let views: Vec<TargetView<'_>> = frames
            .iter()
            .zip(&segmented)
            .map(|((f, _, pose_m), (seg, feat))| TargetView {
                seg,
                features: feat,
                depth_mm: &f.depth_mm,
                intrinsics: f.intrinsics,
                camera_from_object: *pose_m,
            })
            .collect();
        let targets = centre_targets(&views, &adapt_refs, &adapt, &cancel)?;
        let (mut missing, mut wrong, mut partial, mut foreign, mut total) =
            (0, 0, 0, 0usize, 0usize);
        let mut bad = Vec::new();
        for (k, (mask, gt)) in targets.selection.masks.iter().zip(&gts).enumerate() {
            let n = mask.iter().filter(|m| **m).count();
            let hit = mask.iter().zip(gt).filter(|(m, g)| **m && **g).count();
            let gtn = gt.iter().filter(|g| **g).count();
            total += n;
            foreign += n - hit;
            if n < 10 {
                missing += 1;
                bad.push(format!("{k}:missing"));
            } else if (hit as f64) < 0.5 * n as f64 {
                wrong += 1;
                bad.push(format!("{k}:wrong({hit}/{n})"));
            } else if (hit as f64) < 0.5 * gtn as f64 {
                partial += 1;
                bad.push(format!("{k}:partial({hit}/{gtn})"));
            }
        }
        let inputs: Vec<_> = frames.iter().map(|(f, _, p)| (f, *p)).collect();
        let masks: Vec<Option<Vec<bool>>> = targets
            .selection
            .masks
            .iter()
            .map(|m| (m.iter().filter(|x| **x).count() >= 10).then(|| m.clone()))
            .collect();
        // MS_FUSE: comma-separated fusion variants to compare: `old` (no rejection, no vote),
        // `reject` (registration's default), `vote<R>` (rejection and a mask vote of R),
        // `views<N>` (rejection, at most N spread targets); `+` joins parts (`vote1+views24`).
        let variants = std::env::var("MS_FUSE").unwrap_or_else(|_| "old,reject".into());
        for v in variants.split(',') {
            let parts: Vec<&str> = v.split('+').collect();
            let options = FuseOptions {
                mask_vote: parts
                    .iter()
                    .find_map(|p| p.strip_prefix("vote").and_then(|r| r.parse().ok())),
                reject_oversized: !parts.contains(&"old"),
                max_views: parts
                    .iter()
                    .find_map(|p| p.strip_prefix("views").and_then(|r| r.parse().ok())),
            };
            let vote_name = format!(" {v}");
            let (diameter_m, canonical, used_views) = fuse_canonical(
                &inputs
                    .iter()
                    .map(|(f, p)| sa6d::engine::register::RefInput {
                        frame: f,
                        camera_from_object: *p,
                    })
                    .collect::<Vec<_>>(),
                &masks,
                &options,
            )?;
            let info = ds.model_info(obj)?.clone();
            let mesh = ds.load_model(obj)?;
            let surface = sample_surface(&mesh.vertices_mm, &mesh.faces, obj as u64);
            let surface_tree = KdTree::new(&surface)?;
            let pts = &canonical.points_in_object;
            let t2 = thresh_m * thresh_m;
            let outliers = pts
                .iter()
                .filter(|p| surface_tree.nearest(p).1 > t2)
                .count();
            let d_hat_mm = diameter_m as f64 * 1e3;
            println!(
                "| obj {obj}{vote_name} | {d_hat_mm:.0} | {:.0} | {:.3} | {} | {:.3} | {used_views} | {missing} | {wrong} | {partial} | {:.3} |",
                info.diameter_mm,
                d_hat_mm / info.diameter_mm,
                pts.len(),
                outliers as f64 / pts.len() as f64,
                foreign as f64 / total.max(1) as f64,
            );
        }
        if !bad.is_empty() {
            println!("  obj {obj} bad references: {}", bad.join(" "));
        }
    }
    Ok(())
}
