//! The paper's evaluation protocol, in process: per object, references drawn from a reference
//! split (random or FPS), every image of the test split that shows the object as a query; the
//! answers are BOP result rows for `eval::evaluate`.
//!
//! Reference frames come from `<ref_split>/<scene>` images that annotate the object (the
//! generator's layout: `ref/<obj_id>/`). A dataset without a reference split (the real YCB-V
//! dev frames) uses [`RefSource::OtherScenesOrFirstHalf`]: references from the first test scene
//! that shows the object, queries from the other scenes, or — when only one scene shows it — the
//! first half of that scene's frames as references and the second half as queries.

use std::collections::BTreeMap;
use std::time::Instant;

use crate::dataset::{Dataset, PoseEstimate};
use crate::engine::contract::{
    CancelFlag, EstimateOptions, PoseEngine, Presence, ReferenceFrame, RegisterOptions,
};
use crate::engine::sa6d::Sa6dEngine;
use crate::engine::select::{select_references, RefSelect};
use crate::error::{Error, Result};
use crate::math::Iso3;

/// Where references come from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RefSource {
    /// A dedicated split (the generator's `ref`).
    Split(String),
    /// No reference split: see the module docs.
    OtherScenesOrFirstHalf,
}

/// Settings of one protocol run.
#[derive(Debug, Clone)]
pub struct ProtocolConfig {
    /// Reference source.
    pub refs_from: RefSource,
    /// Query split.
    pub test_split: String,
    /// References per object.
    pub refs: usize,
    /// How they are drawn.
    pub ref_select: RefSelect,
    /// Seed of the draw and of registration.
    pub seed: u64,
    /// Adaptation iteration cap.
    pub adapt_iterations: u32,
    /// Only these objects (all when empty).
    pub objects: Vec<u32>,
    /// At most this many queries per object (all when `None`).
    pub max_queries_per_object: Option<usize>,
    /// Smallest visible share of a queried instance.
    pub min_visib_fract: f64,
    /// BOP's localisation setting: the object is known to be in every query, so the best
    /// segment is used even below the presence threshold.
    pub known_present: bool,
    /// Give the engine each target's ground-truth visible mask instead of its own segmentation
    /// (the geometry-only reference rows); needs the split's `mask_visib/`.
    pub gt_masks: bool,
    /// Attribution experiment: fuse the canonical cloud and d̂ from another reference draw
    /// (count, selection) and keep the crops, keypoints and adapted state from the main draw,
    /// so a change with the number of references can be pinned on the model or on retrieval.
    pub geometry_refs: Option<(usize, RefSelect)>,
}

/// Per-object figures of a run.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectRun {
    /// Model id.
    pub obj_id: u32,
    /// References used (scene, image).
    pub references: Vec<(u32, u32)>,
    /// Registration wall time, ms.
    pub register_ms: f64,
    /// Model size, bytes.
    pub model_bytes: usize,
    /// Estimated diameter, mm.
    pub diameter_mm: f32,
    /// Queries run.
    pub queries: usize,
    /// Queries answered "not present".
    pub not_present: usize,
}

impl ObjectRun {
    /// The one-line progress report both evaluation modes print per object.
    pub fn summary(&self) -> String {
        format!(
            "obj {:>3}: registered in {:.0} ms ({:.1} MB, d̂ {:.0} mm), {} queries, {} not present",
            self.obj_id,
            self.register_ms,
            self.model_bytes as f64 / 1e6,
            self.diameter_mm,
            self.queries,
            self.not_present
        )
    }
}

/// Everything a run produced.
#[derive(Debug, Clone, Default)]
pub struct ProtocolRun {
    /// BOP result rows (one per answered query), translation mm.
    pub estimates: Vec<PoseEstimate>,
    /// Per-object figures.
    pub objects: Vec<ObjectRun>,
    /// Query wall times, ms.
    pub latencies_ms: Vec<f64>,
    /// Every (scene, image, object) that was queried, answered or not: the targets a capped run
    /// (`max_queries_per_object`) is scored on.
    pub queried: Vec<(u32, u32, u32)>,
    /// Per-stage times over all queries, ms.
    pub stage_ms: BTreeMap<&'static str, Vec<f64>>,
}

/// (scene, image, pose in mm) of every image in `split` annotating `obj_id` with at least
/// `min_visib` visible (no visib_fract counts as visible): the protocol's query and reference
/// candidates, shared with the client's `eval --server`.
pub fn views_of(
    ds: &Dataset,
    split: &str,
    obj_id: u32,
    min_visib: f64,
) -> Result<Vec<(u32, u32, Iso3)>> {
    let mut out = Vec::new();
    let Ok(scenes) = ds.scene_ids(split) else {
        return Ok(out);
    };
    for s in scenes {
        let scene = ds.scene(split, s)?;
        for im in scene.image_ids() {
            let gt = scene
                .gt_of(im)
                .iter()
                .find(|g| g.obj_id == obj_id)
                .filter(|g| {
                    g.info
                        .and_then(|i| i.visib_fract)
                        .is_none_or(|v| v >= min_visib)
                });
            if let Some(g) = gt {
                out.push((s, im, g.camera_from_object));
            }
        }
    }
    Ok(out)
}

/// Runs the protocol with `engine` (whose ablation and settings apply); `progress` hears about
/// each object as it finishes.
pub fn run_protocol(
    ds: &Dataset,
    engine: &Sa6dEngine,
    cfg: &ProtocolConfig,
    progress: &mut dyn FnMut(&ObjectRun),
) -> Result<ProtocolRun> {
    let mut run = ProtocolRun::default();
    let ids: Vec<u32> = if cfg.objects.is_empty() {
        ds.models().keys().copied().collect()
    } else {
        cfg.objects.clone()
    };
    let cancel = CancelFlag::new();
    for obj_id in ids {
        let tests = views_of(ds, &cfg.test_split, obj_id, cfg.min_visib_fract)?;
        let (ref_split, candidates, queries) = match &cfg.refs_from {
            RefSource::Split(s) => (s.clone(), views_of(ds, s, obj_id, 0.0)?, tests),
            RefSource::OtherScenesOrFirstHalf => {
                let Some(first) = tests.first().map(|t| t.0) else {
                    continue;
                };
                let (same, other): (Vec<_>, Vec<_>) =
                    tests.iter().copied().partition(|t| t.0 == first);
                if other.is_empty() {
                    let half = same.len() / 2;
                    (
                        cfg.test_split.clone(),
                        same[..half].to_vec(),
                        same[half..].to_vec(),
                    )
                } else {
                    (cfg.test_split.clone(), same, other)
                }
            }
        };
        // Only the dataset's declared targets are queried (and only their objects registered) when it declares them.
        let targets_file = ds.root().join("test_targets_bop19.json");
        let queries: Vec<(u32, u32, Iso3)> = if targets_file.is_file() {
            let wanted = crate::eval::protocol::read_targets(&targets_file)?;
            queries
                .into_iter()
                .filter(|q| wanted.contains_key(&(q.0, q.1, obj_id)))
                .collect()
        } else {
            queries
        };
        if candidates.is_empty() || queries.is_empty() {
            tracing::info!(obj_id, "skipped: no reference or no query frames");
            continue;
        }
        let poses: Vec<Iso3> = candidates.iter().map(|c| c.2).collect();
        let picked = select_references(&poses, cfg.refs, cfg.ref_select, cfg.seed ^ obj_id as u64)?;
        let register_options = RegisterOptions {
            max_adaptation_iterations: cfg.adapt_iterations,
            seed: cfg.seed,
            ..Default::default()
        };
        let load_refs = |picked: &[usize]| -> Result<Vec<ReferenceFrame>> {
            picked
                .iter()
                .map(|&i| {
                    let (s, im, pose) = candidates[i];
                    let frame = ds.scene(&ref_split, s)?.load_frame(im)?;
                    ReferenceFrame::new(frame, pose)
                })
                .collect()
        };
        let refs = load_refs(&picked)?;
        let t0 = Instant::now();
        let (mut model, mut report) = engine.register(&refs, &register_options, &cancel)?;
        let register_ms = t0.elapsed().as_secs_f64() * 1e3;
        drop(refs);
        if let Some((n, select)) = cfg.geometry_refs {
            let geo_picked = select_references(&poses, n, select, cfg.seed ^ obj_id as u64)?;
            let geo_refs = load_refs(&geo_picked)?;
            let (geo, geo_report) = engine.register(&geo_refs, &register_options, &cancel)?;
            tracing::info!(
                obj_id,
                geometry_refs = geo_picked.len(),
                diameter_mm = geo_report.diameter_mm,
                main_diameter_mm = report.diameter_mm,
                "canonical cloud and d̂ taken from the geometry draw"
            );
            model.canonical = geo.canonical;
            model.diameter_m = geo.diameter_m;
            model.canonical_index = Default::default();
            report.diameter_mm = geo_report.diameter_mm;
        }
        let mut obj = ObjectRun {
            obj_id,
            references: picked
                .iter()
                .map(|&i| (candidates[i].0, candidates[i].1))
                .collect(),
            register_ms,
            model_bytes: engine.model_size_bytes(&model),
            diameter_mm: report.diameter_mm,
            queries: 0,
            not_present: 0,
        };
        // An evenly spaced subset when capped, so a cap does not favour the first scene.
        let limit = cfg.max_queries_per_object.unwrap_or(usize::MAX).max(1);
        let step = (queries.len() as f64 / limit as f64).max(1.0);
        let chosen: Vec<(u32, u32, Iso3)> = (0..queries.len().min(limit))
            .map(|k| queries[(k as f64 * step) as usize])
            .collect();
        for &(s, im, _) in &chosen {
            let frame = ds.scene(&cfg.test_split, s)?.load_frame(im)?;
            let t = Instant::now();
            let options = EstimateOptions {
                min_confidence: cfg.known_present.then_some(f32::MIN),
                ..Default::default()
            };
            let est = if cfg.gt_masks {
                let mask = gt_visible_mask(ds, &cfg.test_split, s, im, obj_id)?;
                engine.estimate_with_mask(&model, &frame, &mask, &options, &cancel)?
            } else {
                engine.estimate(&model, &frame, &options, &cancel)?
            };
            let ms = t.elapsed().as_secs_f64() * 1e3;
            run.latencies_ms.push(ms);
            run.queried.push((s, im, obj_id));
            for st in &est.stage_timings {
                run.stage_ms.entry(st.stage).or_default().push(st.ms);
            }
            obj.queries += 1;
            match (est.status, est.camera_from_object) {
                (Presence::Found, Some(pose)) => run.estimates.push(PoseEstimate {
                    scene_id: s,
                    im_id: im,
                    obj_id,
                    score: est.confidence as f64,
                    camera_from_object: pose,
                    time_s: ms / 1e3,
                }),
                _ => obj.not_present += 1,
            }
        }
        progress(&obj);
        run.objects.push(obj);
    }
    if run.objects.is_empty() {
        return Err(Error::FailedPrecondition(
            "no object had both reference and query frames".into(),
        ));
    }
    Ok(run)
}

/// The visible mask of the first instance of `obj_id` in image `im` (the instance
/// [`views_of`] queries), one flag per pixel.
pub fn gt_visible_mask(
    ds: &Dataset,
    split: &str,
    scene_id: u32,
    im: u32,
    obj_id: u32,
) -> Result<Vec<bool>> {
    let scene = ds.scene(split, scene_id)?;
    let k = scene
        .gt_of(im)
        .iter()
        .position(|g| g.obj_id == obj_id)
        .ok_or_else(|| {
            Error::NotFound(format!("object {obj_id} in scene {scene_id} image {im}"))
        })?;
    let mask = scene.load_mask_visib(im, k)?.ok_or_else(|| {
        Error::FailedPrecondition(format!(
            "--gt-masks needs mask_visib/{im:06}_{k:06}.png in scene {scene_id} of split {split}"
        ))
    })?;
    Ok(mask.pixels().map(|p| p.0[0] > 0).collect())
}

/// The q-quantile (0..=1) of a sample, nearest rank; 0 for an empty one.
pub fn quantile(values: &[f64], q: f64) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    let mut v = values.to_vec();
    v.sort_by(|a, b| a.total_cmp(b));
    let rank = ((q * v.len() as f64).ceil() as usize).clamp(1, v.len());
    v[rank - 1]
}
