//! Developer tool: how good is each registered object's canonical model? For every object it
//! registers the references the evaluation protocol would draw (same selection and seed), then
//! compares the canonical cloud with the ground-truth mesh: d̂ against the true diameter, the
//! share of canonical points farther than a threshold from the mesh surface (outliers, e.g. a
//! fused-in neighbour) and the share of the mesh surface no canonical point comes near (missing
//! parts), plus registration time per stage.
//!
//! `cargo run --release -p sa6d-client --example model_quality -- DATASET [OBJ,..|all] [REFS] [THRESH_MM]`
//!
//! Set `SA6D_CACHE_DIR` as for `sa6d eval`.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use sa6d::dataset::Dataset;
use sa6d::engine::contract::CancelFlag;
use sa6d::engine::protocol::{gt_visible_mask, views_of};
use sa6d::engine::register::{register, FuseOptions, RefInput};
use sa6d::engine::sa6d::pose_mm_to_m;
use sa6d::engine::{EngineConfig, RefSelect};
use sa6d::geometry::kdtree::KdTree;
use sa6d::infer::{InferConfig, Inference};
use sa6d::math::Point3;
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
            .context("usage: model_quality DATASET [OBJS|all] [REFS] [THRESH_MM]")?,
    );
    let ds = Dataset::open(&root)?;
    let objs: Vec<u32> = match args.get(1) {
        Some(s) if s != "all" => s.split(',').map(|x| x.parse()).collect::<Result<_, _>>()?,
        _ => ds.models().keys().copied().collect(),
    };
    let refs_wanted: usize = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(20);
    let thresh_m: f32 = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(5.0) * 1e-3;
    let nets = Inference::start(&InferConfig::default())?;
    let segmentor = GeometricSegmentor::default();
    let mut adapt = EngineConfig::default().adapt;
    adapt.max_iterations = 30;
    adapt.stop_loss = 0.01;
    adapt.seed = 0;
    let cancel = CancelFlag::new();

    println!(
        "| object | d̂ mm | GT d mm | d̂/d | points | outliers >{:.0} mm | coverage ≤{:.0} mm | GT-mask coverage | register ms | segment | adapt | fuse | crops |",
        thresh_m * 1e3,
        thresh_m * 1e3
    );
    println!("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    let (mut sum_ratio_err, mut sum_out, mut sum_cov, mut sum_ms, mut n) =
        (0.0f64, 0.0f64, 0.0f64, 0.0f64, 0usize);
    for obj in objs {
        let candidates = views_of(&ds, "ref", obj, 0.0)?;
        // Objects without a reference scene of their own are never registered by the protocol.
        if candidates.is_empty() || !candidates.iter().any(|c| c.0 == obj) {
            continue;
        }
        let poses: Vec<_> = candidates.iter().map(|c| c.2).collect();
        // The protocol's draw with its default seed 0: seed ^ obj_id.
        let picked = sa6d::engine::select::select_references(
            &poses,
            refs_wanted,
            RefSelect::Random,
            obj as u64,
        )?;
        let mut frames = Vec::new();
        for &i in &picked {
            let (s, im, pose_mm) = candidates[i];
            frames.push((ds.scene("ref", s)?.load_frame(im)?, pose_mm_to_m(&pose_mm)));
        }
        let inputs: Vec<RefInput<'_>> = frames
            .iter()
            .map(|(f, p)| RefInput {
                frame: f,
                camera_from_object: *p,
            })
            .collect();
        if std::env::var_os("MQ_SEGMENTS").is_some() {
            for (k, &i) in picked.iter().enumerate() {
                let (sc, im, pose_mm) = candidates[i];
                let gt = gt_visible_mask(&ds, "ref", sc, im, obj)?;
                let frame = &frames[k].0;
                let seg = sa6d::vision::Segmentor::segment(&segmentor, frame, None)?;
                let t = pose_mm_to_m(&pose_mm).translation.vector;
                let pos = frame
                    .intrinsics
                    .project(&Point3::from(t))
                    .and_then(|(u, v)| seg.segment_near(u, v, 12));
                let mut overl: Vec<(u32, usize, usize)> = (1..=seg.segments.len() as u32)
                    .map(|id| {
                        let m = seg
                            .labels
                            .iter()
                            .zip(&gt)
                            .filter(|(l, g)| **l == id && **g)
                            .count();
                        let a = seg.labels.iter().filter(|l| **l == id).count();
                        (id, m, a)
                    })
                    .filter(|x| x.1 > 30)
                    .collect();
                overl.sort_by_key(|x| std::cmp::Reverse(x.1));
                let gtn = gt.iter().filter(|g| **g).count();
                let desc: Vec<String> = overl
                    .iter()
                    .map(|(id, m, a)| {
                        format!("{}{id}:{m}/{a}", if Some(*id) == pos { "*" } else { "" })
                    })
                    .collect();
                println!("  obj {obj} ref {k} gt {gtn}px: {}", desc.join(" "));
            }
        }
        // Upper bound on coverage: the union of the references' ground-truth visible masks.
        let mut oracle: Vec<Point3> = Vec::new();
        for (k, &i) in picked.iter().enumerate() {
            let (sc, im, _) = candidates[i];
            let gt = gt_visible_mask(&ds, "ref", sc, im, obj)?;
            let (frame, camera_from_object) = &frames[k];
            let cloud = sa6d::geometry::cloud::from_rgbd(frame, Some(&gt))?;
            let object_from_camera = camera_from_object.inverse();
            oracle.extend(
                cloud
                    .points
                    .iter()
                    .step_by(4)
                    .map(|p| object_from_camera * p),
            );
        }
        let t0 = Instant::now();
        let reg = register(
            &inputs,
            &segmentor,
            &nets,
            &adapt,
            12,
            &FuseOptions::default(),
            &cancel,
        )?;
        let register_ms = t0.elapsed().as_secs_f64() * 1e3;

        let info = ds.model_info(obj)?.clone();
        let mesh = ds.load_model(obj)?;
        let surface = sample_surface(&mesh.vertices_mm, &mesh.faces, obj as u64);
        let canonical = &reg.model.canonical.points_in_object;
        let surface_tree = KdTree::new(&surface)?;
        let canonical_tree = KdTree::new(canonical)?;
        let t2 = thresh_m * thresh_m;
        let outliers = canonical
            .iter()
            .filter(|p| surface_tree.nearest(p).1 > t2)
            .count();
        let covered = surface
            .iter()
            .filter(|p| canonical_tree.nearest(p).1 <= t2)
            .count();
        let oracle_tree = KdTree::new(&oracle)?;
        let oracle_covered = surface
            .iter()
            .filter(|p| oracle_tree.nearest(p).1 <= t2)
            .count();
        let out_share = outliers as f64 / canonical.len() as f64;
        let cov_share = covered as f64 / surface.len() as f64;
        let d_hat_mm = reg.model.diameter_m as f64 * 1e3;
        let name = format!("obj {obj}");
        let t = reg.timings;
        println!(
            "| {name} | {d_hat_mm:.0} | {:.0} | {:.2} | {} | {:.3} | {:.3} | {:.3} | {register_ms:.0} | {:.0} | {:.0} | {:.0} | {:.0} |",
            info.diameter_mm,
            d_hat_mm / info.diameter_mm,
            canonical.len(),
            out_share,
            cov_share,
            oracle_covered as f64 / surface.len() as f64,
            t.segment_ms,
            t.adapt_ms,
            t.fuse_ms,
            t.crops_ms
        );
        sum_ratio_err += (d_hat_mm / info.diameter_mm - 1.0).abs();
        sum_out += out_share;
        sum_cov += cov_share;
        sum_ms += register_ms;
        n += 1;
    }
    let n = n.max(1) as f64;
    println!(
        "mean |d̂/d − 1| = {:.3}, mean outlier share = {:.3}, mean coverage = {:.3}, mean registration = {:.0} ms",
        sum_ratio_err / n,
        sum_out / n,
        sum_cov / n,
        sum_ms / n
    );
    Ok(())
}
