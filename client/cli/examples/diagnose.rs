//! Developer tool: where does each query go wrong? For every target of the chosen objects it
//! prints the chosen segment's IoU with the ground-truth visible mask, the ground-truth pose's own
//! render-and-compare score, and every refined hypothesis (source, ADD(-S)/d error, score), so a
//! wrong answer can be blamed on identification, on hypothesis generation or on the scorer.
//!
//! `cargo run --release -p sa6d-client --example diagnose -- DATASET [OBJ,..] [REFS] [QUERIES] [--gt-masks]`
//!
//! Environment: `REF_SELECT=fps` draws the references as `sa6d eval --ref-select fps` does;
//! `MODEL_CACHE=DIR` saves each registered model there and reuses it on the next run;
//! `POLISH_TOP`, `RETRIEVAL_SEP`, `RESCORE_POOL`, `RESCORE_SHARE`, `RESCORE_HITS`, `RETRIEVAL_HYPS` override the query configuration; `DUMP_PLY=DIR` writes the
//! canonical clouds.
//!
//! `--gt-masks` hands the ground-truth visible mask to the engine in place of segmentation and
//! identification (as `sa6d eval --gt-masks` does), so only the pose stages are examined.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;
use sa6d::dataset::Dataset;
use sa6d::engine::contract::{CancelFlag, EstimateOptions, PoseEngine, ReferenceFrame};
use sa6d::engine::refine::ScoringContext;
use sa6d::engine::rpm::canonical_index;
use sa6d::engine::sa6d::{pose_m_to_mm, pose_mm_to_m};
use sa6d::engine::{EngineConfig, RefSelect, Sa6dEngine};
use sa6d::eval::metrics::{add_mm, adds_mm};
use sa6d::infer::{InferConfig, Inference};

fn main() -> anyhow::Result<()> {
    let all: Vec<String> = std::env::args().skip(1).collect();
    let gt_masks = all.iter().any(|a| a == "--gt-masks");
    let args: Vec<String> = all.into_iter().filter(|a| a != "--gt-masks").collect();
    let root = PathBuf::from(
        args.first()
            .context("usage: diagnose DATASET [OBJS] [REFS] [Q] [--gt-masks]")?,
    );
    let ds = Dataset::open(&root)?;
    let objs: Vec<u32> = match args.get(1) {
        Some(s) if s != "all" => s.split(',').map(|x| x.parse()).collect::<Result<_, _>>()?,
        _ => ds.models().keys().copied().collect(),
    };
    let refs: usize = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(20);
    let max_q: usize = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(10);
    let select: RefSelect = match std::env::var("REF_SELECT") {
        Ok(v) => v.parse()?,
        Err(_) => RefSelect::Random,
    };
    let nets = Inference::start(&InferConfig::default())?;
    let mut config = EngineConfig::default();
    if let Ok(v) = std::env::var("POLISH_TOP") {
        config.query.polish_top = v.parse()?;
    }
    if let Ok(v) = std::env::var("RETRIEVAL_SEP") {
        config.query.retrieval_separation_deg = v.parse()?;
    }
    if let Ok(v) = std::env::var("RESCORE_POOL") {
        config.query.retrieval_rescore_pool = v.parse()?;
    }
    if let Ok(v) = std::env::var("RETRIEVAL_HYPS") {
        config.query.retrieval_hypotheses = v.parse()?;
    }
    if let Ok(v) = std::env::var("RESCORE_SHARE") {
        config.query.retrieval_rescore_share = v.parse()?;
    }
    if let Ok(v) = std::env::var("RESCORE_HITS") {
        config.query.retrieval_rescore_hits = v.parse()?;
    }
    let engine = Sa6dEngine::new(Arc::new(nets), config);
    let cancel = CancelFlag::new();
    let (mut n, mut ok, mut seg_ok, mut cand_ok, mut gt_better) = (0, 0, 0, 0, 0);
    let mut blame: std::collections::BTreeMap<&str, usize> = Default::default();
    for obj in objs {
        let info = ds.model_info(obj)?.clone();
        let d_mm = info.diameter_mm;
        let mesh = ds.load_model(obj)?;
        let pts: Vec<_> = mesh.vertices_mm.iter().step_by(7).copied().collect();
        let err = |gt: &sa6d::math::Iso3, est: &sa6d::math::Iso3| {
            if info.is_symmetric() {
                adds_mm(&pts, gt, est) / d_mm
            } else {
                add_mm(&pts, gt, est) / d_mm
            }
        };
        let views = |split: &str| -> anyhow::Result<Vec<(u32, u32, usize, sa6d::math::Iso3)>> {
            let mut out = Vec::new();
            for s in ds.scene_ids(split)? {
                let sc = ds.scene(split, s)?;
                for im in sc.image_ids() {
                    if let Some((k, g)) = sc
                        .gt_of(im)
                        .iter()
                        .enumerate()
                        .find(|(_, g)| g.obj_id == obj)
                    {
                        let vis = g.info.and_then(|i| i.visib_fract).unwrap_or(1.0);
                        if split == "ref" || vis >= 0.1 {
                            out.push((s, im, k, g.camera_from_object));
                        }
                    }
                }
            }
            Ok(out)
        };
        let cands = views("ref")?;
        if cands.is_empty() {
            // A distractor model: never a target.
            continue;
        }
        let poses: Vec<_> = cands.iter().map(|c| c.3).collect();
        let picked = sa6d::engine::select::select_references(&poses, refs, select, obj as u64)?;
        // MODEL_CACHE=dir keeps registered models between runs (query-side experiments only:
        // delete the folder after changing registration).
        let cached = std::env::var("MODEL_CACHE").ok().map(|dir| {
            PathBuf::from(dir).join(format!(
                "{}_obj{obj}_refs{refs}_{select:?}.json",
                root.file_name().and_then(|n| n.to_str()).unwrap_or("ds")
            ))
        });
        let model: sa6d::engine::ObjectModel = match cached.as_ref().filter(|p| p.is_file()) {
            Some(path) => serde_json::from_slice(&std::fs::read(path)?)?,
            None => {
                let mut frames = Vec::new();
                for &i in &picked {
                    let (s, im, _, p) = cands[i];
                    frames.push(ReferenceFrame::new(ds.scene("ref", s)?.load_frame(im)?, p)?);
                }
                let (model, _) = engine.register(&frames, &Default::default(), &cancel)?;
                if let Some(path) = &cached {
                    std::fs::write(path, serde_json::to_vec(&model)?)?;
                }
                model
            }
        };
        println!(
            "== obj {obj}: d {:.0} mm (true {d_mm:.0}), {} canonical points, symmetric {}",
            model.diameter_m * 1e3,
            model.canonical.points_in_object.len(),
            info.is_symmetric()
        );
        println!(
            "   canonical vs true surface: {}",
            canonical_quality(&model, &mesh)?
        );
        {
            let c = &model.canonical;
            let axis =
                sa6d::engine::polish::revolution_axis(&c.points_in_object, &c.normals_in_object);
            println!("   axis of revolution (object frame, m): {axis:?}");
        }
        if let Ok(dir) = std::env::var("DUMP_PLY") {
            let c = &model.canonical;
            let cloud = sa6d::geometry::cloud::PointCloud {
                points: c.points_in_object.clone(),
                normals: Some(c.normals_in_object.clone()),
                colors: Some(c.colors.clone()),
            };
            let path = PathBuf::from(dir).join(format!("canonical_obj{obj}_refs{refs}.ply"));
            sa6d::geometry::ply::write_ply(&path, &cloud, sa6d::geometry::ply::PlyFormat::Ascii)?;
        }
        let canonical = canonical_index(&model.canonical)?;
        let targets_file = root.join("test_targets_bop19.json");
        let mut tests = views("test")?;
        if targets_file.is_file() {
            // The eval's queries: only the declared targets.
            let wanted = sa6d::eval::protocol::read_targets(&targets_file)?;
            tests.retain(|t| wanted.contains_key(&(t.0, t.1, obj)));
        }
        let step = (tests.len() as f64 / max_q as f64).max(1.0);
        for q in 0..tests.len().min(max_q) {
            let (s, im, k, gt_mm) = tests[(q as f64 * step) as usize];
            let sc = ds.scene("test", s)?;
            let frame = sc.load_frame(im)?;
            let gt_mask: Vec<bool> = sc
                .load_mask_visib(im, k)?
                .context("mask_visib")?
                .pixels()
                .map(|p| p.0[0] > 0)
                .collect();
            let opts = EstimateOptions {
                min_confidence: Some(f32::MIN),
                ..Default::default()
            };
            let out = if gt_masks {
                engine.query_detailed_with_mask(&model, &frame, &gt_mask, &opts, &cancel)?
            } else {
                engine.query_detailed(&model, &frame, &opts, &cancel)?
            };
            n += 1;
            let Some(mask) = out.mask.as_ref() else {
                println!("  s{s} im{im}: no segment");
                continue;
            };
            let inter = mask
                .iter()
                .zip(&gt_mask)
                .filter(|(a, b)| **a && **b)
                .count();
            let uni = mask
                .iter()
                .zip(&gt_mask)
                .filter(|(a, b)| **a || **b)
                .count();
            let iou = inter as f64 / uni.max(1) as f64;
            let ctx = ScoringContext::new(
                &frame,
                mask,
                &canonical,
                model.diameter_m,
                model.canonical.voxel_m,
                8,
            );
            let t0 = std::time::Instant::now();
            let gt_score = ctx.score(&pose_mm_to_m(&gt_mm));
            let score_us = t0.elapsed().as_secs_f64() * 1e6;
            let stages: Vec<String> = out
                .timings
                .iter()
                .map(|t| format!("{}={:.0}", t.stage, t.ms))
                .collect();
            {
                let params = sa6d::engine::rpm::registration_params(model.diameter_m, 0);
                let local = sa6d::engine::rpm::local_cloud(&frame, &gt_mask, model.diameter_m)?;
                let prep = sa6d::engine::rpm::prepare_local(&local, &params, false)?;
                let (p, _) = sa6d::engine::refine::icp_refine(
                    &prep,
                    &canonical,
                    &pose_mm_to_m(&gt_mm),
                    model.diameter_m,
                    params.voxel_m,
                )?;
                let p = pose_m_to_mm(&p);
                let dt = p.translation.vector - gt_mm.translation.vector;
                println!(
                    "    icp from gt (gt mask): rot {:.1} dt [{:.1} {:.1} {:.1}] err {:.3}",
                    p.rotation.angle_to(&gt_mm.rotation).to_degrees(),
                    dt.x,
                    dt.y,
                    dt.z,
                    err(&gt_mm, &p)
                );
            }
            if let Some(w) = out.candidates.first() {
                let est = pose_m_to_mm(&w.camera_from_object);
                let dt = est.translation.vector - gt_mm.translation.vector;
                let gt_r = gt_mm.rotation;
                println!(
                    "    winner: rot {:.1} deg, dt_mm [{:.1} {:.1} {:.1}]; score {score_us:.0} us; stages {}",
                    est.rotation.angle_to(&gt_r).to_degrees(),
                    dt.x, dt.y, dt.z,
                    stages.join(" ")
                );
            }
            let errs: Vec<f64> = out
                .candidates
                .iter()
                .map(|c| err(&gt_mm, &pose_m_to_mm(&c.camera_from_object)))
                .collect();
            let win_ok = errs.first().is_some_and(|e| *e < 0.1);
            let any_ok = errs.iter().any(|e| *e < 0.1);
            ok += win_ok as usize;
            seg_ok += (iou >= 0.5) as usize;
            cand_ok += any_ok as usize;
            let best_score = out.candidates.first().map_or(0.0, |c| c.score.score);
            gt_better += (gt_score.score > best_score) as usize;
            // Where a wrong answer went wrong: the segment, the hypotheses, or the scorer.
            let class = if win_ok {
                "ok"
            } else if iou < 0.5 {
                "identification"
            } else if any_ok {
                "scoring"
            } else {
                "search"
            };
            *blame.entry(class).or_insert(0usize) += 1;
            println!(
                "T obj{obj} s{s} im{im} {class} err {:.3} iou {iou:.2}",
                errs.first().copied().unwrap_or(f64::INFINITY)
            );
            let list: Vec<String> = out
                .candidates
                .iter()
                .zip(&errs)
                .map(|(c, e)| {
                    let rot = pose_m_to_mm(&c.camera_from_object)
                        .rotation
                        .angle_to(&gt_mm.rotation)
                        .to_degrees();
                    format!(
                        "{}:{e:.2}/{rot:.0}deg/{:.2}/{:.2}",
                        c.source.name(),
                        c.score.score,
                        c.score.appearance
                    )
                })
                .collect();
            println!(
                "  s{s} im{im} {} iou {iou:.2} conf {:.2} gt_score {:.2} (da {:.2} sil {:.2} app {:.2}) | {}",
                if win_ok { "OK " } else { "BAD" },
                out.segment_confidence,
                gt_score.score,
                gt_score.depth_agreement,
                gt_score.silhouette_iou,
                gt_score.appearance,
                list.join(" ")
            );
        }
    }
    println!(
        "queries {n}: correct {ok}, segment iou>=0.5 {seg_ok}, some candidate correct {cand_ok}, gt scores above winner {gt_better}"
    );
    println!("blame (ok / identification: iou < 0.5 / search: no hypothesis within 0.1 d / scoring: one was, but lost): {blame:?}");
    Ok(())
}

/// How far the canonical cloud lies from the true surface (object frame): the median and 90th
/// percentile distance of its points to a dense sampling of the ground-truth mesh, and the share
/// of points more than 5 and 10 mm off (fused-in neighbours, registration errors, thickness).
fn canonical_quality(
    model: &sa6d::engine::ObjectModel,
    mesh: &sa6d::dataset::ply::ModelMesh,
) -> anyhow::Result<String> {
    use sa6d::math::Point3;
    let v = &mesh.vertices_mm;
    let mut surface: Vec<Point3> = Vec::new();
    for f in &mesh.faces {
        let [a, b, c] = f.map(|i| v[i as usize].coords * 1e-3);
        let edge = (b - a).norm().max((c - a).norm()).max((c - b).norm());
        let n = (edge / 0.001).ceil().max(1.0) as usize;
        for i in 0..=n {
            for j in 0..=(n - i) {
                let (s, t) = (i as f32 / n as f32, j as f32 / n as f32);
                surface.push(Point3::from(a + (b - a) * s + (c - a) * t));
            }
        }
    }
    if surface.is_empty() {
        surface = v.iter().map(|p| Point3::from(p.coords * 1e-3)).collect();
    }
    let tree = sa6d::geometry::kdtree::KdTree::new(&surface)?;
    let mut d: Vec<f32> = model
        .canonical
        .points_in_object
        .iter()
        .map(|p| tree.nearest(p).1.sqrt() * 1e3)
        .collect();
    d.sort_by(|a, b| a.total_cmp(b));
    let q = |f: f64| d[((d.len() - 1) as f64 * f) as usize];
    let share = |mm: f32| d.iter().filter(|x| **x > mm).count() as f64 / d.len() as f64;
    Ok(format!(
        "median {:.1} mm, p90 {:.1} mm, >5 mm {:.1} %, >10 mm {:.1} % ({} points)",
        q(0.5),
        q(0.9),
        100.0 * share(5.0),
        100.0 * share(10.0),
        d.len()
    ))
}
