//! Developer tool: the confidence cues (`sa6d::engine::confidence`) of every query of the chosen
//! objects, one tab-separated row each with the answer's ADD(-S)/d error, so that how the cues
//! combine into the reported confidence can be fitted on a tuning set and checked on another.
//!
//! `cargo run --release -p sa6d-client --example confidence_cues -- DATASET [OBJ,..|all] [REFS] [QUERIES] > cues.tsv`

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;
use sa6d::dataset::Dataset;
use sa6d::engine::confidence::{confidence_cues, pose_confidence};
use sa6d::engine::contract::{CancelFlag, EstimateOptions, PoseEngine, ReferenceFrame};
use sa6d::engine::protocol::views_of;
use sa6d::engine::sa6d::pose_m_to_mm;
use sa6d::engine::{EngineConfig, RefSelect, Sa6dEngine};
use sa6d::eval::metrics::{add_mm, adds_mm};
use sa6d::infer::{InferConfig, Inference};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let root = PathBuf::from(
        args.first()
            .context("usage: confidence_cues DATASET [OBJS] [REFS] [Q]")?,
    );
    let ds = Dataset::open(&root)?;
    let objs: Vec<u32> = match args.get(1) {
        Some(s) if s != "all" => s.split(',').map(|x| x.parse()).collect::<Result<_, _>>()?,
        _ => ds.models().keys().copied().collect(),
    };
    let refs: usize = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(20);
    let max_q: usize = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(10);
    let engine = Sa6dEngine::new(
        Arc::new(Inference::start(&InferConfig::default())?),
        EngineConfig::default(),
    );
    let cancel = CancelFlag::new();
    println!("obj\tscene\tim\terr_d\tseg_cos\tconf_seg\tscore\tdepth\tsil\tapp\trival\tsupport\tconfidence");
    for obj in objs {
        let info = ds.model_info(obj)?.clone();
        let mesh = ds.load_model(obj)?;
        let pts: Vec<_> = mesh.vertices_mm.iter().step_by(7).copied().collect();
        // The protocol's own candidates: every reference view, queries at least 10 % visible.
        let cands = views_of(&ds, "ref", obj, 0.0)?;
        let tests = views_of(&ds, "test", obj, 0.1)?;
        if cands.is_empty() || tests.is_empty() {
            continue;
        }
        let poses: Vec<_> = cands.iter().map(|c| c.2).collect();
        let picked =
            sa6d::engine::select::select_references(&poses, refs, RefSelect::Random, obj as u64)?;
        let frames = picked
            .iter()
            .map(|&i| {
                let (s, im, p) = cands[i];
                Ok(ReferenceFrame::new(ds.scene("ref", s)?.load_frame(im)?, p)?)
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        let (model, _) = engine.register(&frames, &Default::default(), &cancel)?;
        eprintln!("obj {obj}: registered, {} queries", tests.len().min(max_q));
        let step = (tests.len() as f64 / max_q as f64).max(1.0);
        for q in 0..tests.len().min(max_q) {
            let (s, im, gt_mm) = tests[(q as f64 * step) as usize];
            let frame = ds.scene("test", s)?.load_frame(im)?;
            let opts = EstimateOptions {
                min_confidence: Some(f32::MIN),
                ..Default::default()
            };
            let out = engine.query_detailed(&model, &frame, &opts, &cancel)?;
            let Some(cues) =
                confidence_cues(&out, &model.canonical.points_in_object, model.diameter_m)
            else {
                continue;
            };
            let est = pose_m_to_mm(&out.candidates[0].camera_from_object);
            let err = if info.is_symmetric() {
                adds_mm(&pts, &gt_mm, &est)
            } else {
                add_mm(&pts, &gt_mm, &est)
            } / info.diameter_mm;
            println!(
                "{obj}\t{s}\t{im}\t{err:.4}\t{:.4}\t{:.4}\t{:.4}\t{:.4}\t{:.4}\t{:.4}\t{:.4}\t{:.4}\t{:.4}",
                cues.segment_cosine,
                cues.conf_seg,
                cues.pose_score,
                cues.depth_agreement,
                cues.silhouette_iou,
                cues.appearance,
                cues.rival_score,
                cues.support,
                pose_confidence(&cues)
            );
        }
    }
    Ok(())
}
