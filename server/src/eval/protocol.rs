//! The paper's evaluation protocol as a plan: per object, references drawn from a reference
//! split (random or FPS), the images of the test split that show the object as queries. The plan
//! is a value made once by [`plan`]; two runners execute it — [`crate::eval::runner`] in
//! process, and the `sa6d` tool's `eval --server` over the wire — so both register the same
//! references and ask the same queries in the same order.
//!
//! Reference frames come from `<ref_split>/<scene>` images that annotate the object (the
//! generator's layout: `ref/<obj_id>/`). A dataset without a reference split (the real YCB-V
//! dev frames) uses [`RefSource::OtherScenesOrFirstHalf`]: references from the first test scene
//! that shows the object, queries from the other scenes, or — when only one scene shows it — the
//! first half of that scene's frames as references and the second half as queries.

use std::collections::{BTreeMap, HashMap, HashSet};

use crate::dataset::{Dataset, GtInstance, PoseEstimate};
use crate::engine::confidence::ConfidenceCues;
use crate::engine::contract::{EstimateOptions, RegisterOptions, SymmetryKind, Track};
use crate::engine::select::{select_references, RefSelect};
use crate::error::{Error, Result};
use crate::eval::canonical::FusionCheck;
use crate::eval::score::{read_targets, TargetResult};
use crate::math::Iso3;

/// Smallest visible share of a queried instance (BOP's target rule).
pub const MIN_QUERY_VISIB_FRACT: f64 = 0.1;

/// The presence threshold of every query: BOP's localisation setting knows the object is in
/// every query, so the best segment is used however low it scores.
pub const KNOWN_PRESENT_MIN_CONFIDENCE: f32 = crate::engine::contract::PRESENCE_TEST_OFF;

/// Where references come from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RefSource {
    /// A dedicated split (the generator's `ref`).
    Split(String),
    /// No reference split: see the module docs.
    OtherScenesOrFirstHalf,
}

impl RefSource {
    /// `none` means [`RefSource::OtherScenesOrFirstHalf`], anything else names a split.
    pub fn from_flag(split: &str) -> Self {
        if split == "none" {
            Self::OtherScenesOrFirstHalf
        } else {
            Self::Split(split.to_string())
        }
    }
}

/// How references are drawn for one object: shared by the protocol and `sa6d register`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReferenceDraw {
    /// Reference source.
    pub refs_from: RefSource,
    /// Split of the queries (and of the references under [`RefSource::OtherScenesOrFirstHalf`]).
    pub test_split: String,
    /// References per object.
    pub count: usize,
    /// How they are drawn.
    pub select: RefSelect,
    /// Seed of the draw (mixed with the object id) and of registration.
    pub seed: u64,
}

/// Settings of one protocol run.
#[derive(Debug, Clone)]
pub struct ProtocolConfig {
    /// Which references.
    pub draw: ReferenceDraw,
    /// Only these objects (all when empty).
    pub objects: Vec<u32>,
    /// At most this many queries per object (all when `None`), evenly spaced.
    pub max_queries_per_object: Option<usize>,
    /// Give the engine each target's ground-truth visible mask instead of its own segmentation
    /// (the geometry-only reference rows); needs the split's `mask_visib/`.
    pub gt_masks: bool,
    /// Queries run with the engine's own presence test, and each object is also asked for in
    /// as many frames of the test split that do not show it (see [`ObjectPlan::absent`]).
    pub detect_presence: bool,
    /// Each object's scenes are played as streams: every frame in order, the previous answer
    /// the next one's prior, with the engine's own presence test (see
    /// [`ObjectPlan::sequence`]).
    pub stream: bool,
}

/// One frame of a streamed scene.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SequenceFrame {
    /// Scene id.
    pub scene_id: u32,
    /// Image id.
    pub im_id: u32,
    /// Whether the frame shows the object (it is a query) or not (it should be NOT_PRESENT).
    pub present: bool,
}

/// One annotated view of an object: (scene, image) and its ground-truth pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct View {
    /// Scene id.
    pub scene_id: u32,
    /// Image id.
    pub im_id: u32,
    /// Ground-truth pose, translation mm.
    pub camera_from_object: Iso3,
}

/// One object's share of the plan.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectPlan {
    /// Model id.
    pub obj_id: u32,
    /// Split the references are read from.
    pub ref_split: String,
    /// References to register, in order.
    pub references: Vec<View>,
    /// Queries (from the plan's test split), in order.
    pub queries: Vec<View>,
    /// (scene, image) of test frames that do not show the object, asked for it to see whether
    /// the engine says it is not there; empty unless presence detection is evaluated.
    pub absent: Vec<(u32, u32)>,
    /// Streamed runs: every frame of the query scenes from each scene's first query on, in
    /// order (frames that do not show the object included); empty otherwise.
    pub sequence: Vec<SequenceFrame>,
}

/// Everything a runner needs: what to register and query, with which options.
#[derive(Debug, Clone)]
pub struct Plan {
    /// Split of every query.
    pub test_split: String,
    /// Options of every registration.
    pub register: RegisterOptions,
    /// Options of every query.
    pub estimate: EstimateOptions,
    /// Queries are given the ground-truth visible mask (see [`ProtocolConfig::gt_masks`]).
    pub gt_masks: bool,
    /// Presence detection is evaluated (see [`ProtocolConfig::detect_presence`]).
    pub detect_presence: bool,
    /// Scenes are streamed (see [`ProtocolConfig::stream`]).
    pub stream: bool,
    /// Objects in run order.
    pub objects: Vec<ObjectPlan>,
}

/// What `pick` makes of every image of `split` (scene id, image id, its annotations), in scene
/// and image order, keeping the `Some`s; nothing when the split does not exist.
fn scan_images<T>(
    ds: &Dataset,
    split: &str,
    mut pick: impl FnMut(u32, u32, &[GtInstance]) -> Option<T>,
) -> Result<Vec<T>> {
    let mut out = Vec::new();
    let Ok(scenes) = ds.scene_ids(split) else {
        return Ok(out);
    };
    for s in scenes {
        let scene = ds.scene(split, s)?;
        for im in scene.image_ids() {
            out.extend(pick(s, im, scene.gt_of(im)));
        }
    }
    Ok(out)
}

/// (scene, image, pose in mm) of every image in `split` annotating `obj_id` with at least
/// `min_visib` visible (no visib_fract counts as visible): the first such instance per image.
pub fn views_of(ds: &Dataset, split: &str, obj_id: u32, min_visib: f64) -> Result<Vec<View>> {
    scan_images(ds, split, |s, im, gts| {
        gts.iter()
            .find(|g| g.obj_id == obj_id)
            .filter(|g| {
                g.info
                    .and_then(|i| i.visib_fract)
                    .is_none_or(|v| v >= min_visib)
            })
            .map(|g| View {
                scene_id: s,
                im_id: im,
                camera_from_object: g.camera_from_object,
            })
    })
}

/// (scene, image) of every image in `split` that does not annotate `obj_id` at all.
fn frames_without(ds: &Dataset, split: &str, obj_id: u32) -> Result<Vec<(u32, u32)>> {
    scan_images(ds, split, |s, im, gts| {
        gts.iter().all(|g| g.obj_id != obj_id).then_some((s, im))
    })
}

/// The reference candidates and the queries of one object: (reference split, candidates,
/// queries), before the draw and before the targets file.
fn candidates_and_queries(
    ds: &Dataset,
    draw: &ReferenceDraw,
    obj_id: u32,
) -> Result<(String, Vec<View>, Vec<View>)> {
    let tests = views_of(ds, &draw.test_split, obj_id, MIN_QUERY_VISIB_FRACT)?;
    Ok(match &draw.refs_from {
        RefSource::Split(s) => (s.clone(), views_of(ds, s, obj_id, 0.0)?, tests),
        RefSource::OtherScenesOrFirstHalf => {
            let Some(first) = tests.first().map(|t| t.scene_id) else {
                return Ok((draw.test_split.clone(), Vec::new(), Vec::new()));
            };
            let (same, other): (Vec<View>, Vec<View>) =
                tests.iter().copied().partition(|t| t.scene_id == first);
            if other.is_empty() {
                let half = same.len() / 2;
                (
                    draw.test_split.clone(),
                    same[..half].to_vec(),
                    same[half..].to_vec(),
                )
            } else {
                (draw.test_split.clone(), same, other)
            }
        }
    })
}

/// The drawn subset of `candidates` (ascending candidate order), through the engine's
/// [`select_references`] with the seed mixed with the object id.
fn draw_from(candidates: &[View], draw: &ReferenceDraw, obj_id: u32) -> Result<Vec<View>> {
    let poses: Vec<Iso3> = candidates.iter().map(|c| c.camera_from_object).collect();
    let picked = select_references(&poses, draw.count, draw.select, draw.seed ^ obj_id as u64)?;
    Ok(picked.into_iter().map(|i| candidates[i]).collect())
}

/// The references the protocol registers for `obj_id`: (their split, the views). `sa6d
/// register` calls this too, so both pick the same views for the same dataset and settings.
pub fn references_of(
    ds: &Dataset,
    draw: &ReferenceDraw,
    obj_id: u32,
) -> Result<(String, Vec<View>)> {
    let (split, candidates, _) = candidates_and_queries(ds, draw, obj_id)?;
    if candidates.is_empty() {
        return Err(Error::NotFound(format!(
            "object {obj_id} has no reference views ({:?}, test split {})",
            draw.refs_from, draw.test_split
        )));
    }
    Ok((split, draw_from(&candidates, draw, obj_id)?))
}

/// The streamed frames of an object: for each scene of `queries` (in order), every image of
/// the scene from its first query on, at most `max_queries_per_object` of them, each marked
/// with whether it is a query.
fn sequence_of(
    ds: &Dataset,
    split: &str,
    queries: &[View],
    cfg: &ProtocolConfig,
) -> Result<Vec<SequenceFrame>> {
    let mut scenes: Vec<u32> = queries.iter().map(|q| q.scene_id).collect();
    scenes.dedup();
    let limit = cfg.max_queries_per_object.unwrap_or(usize::MAX);
    let mut out = Vec::new();
    for scene_id in scenes {
        let shown: Vec<u32> = queries
            .iter()
            .filter(|q| q.scene_id == scene_id)
            .map(|q| q.im_id)
            .collect();
        let first = shown.iter().copied().min().unwrap_or(0);
        let mut images = ds.scene(split, scene_id)?.image_ids();
        images.sort_unstable();
        out.extend(
            images
                .into_iter()
                .filter(|&im| im >= first)
                .take(limit)
                .map(|im_id| SequenceFrame {
                    scene_id,
                    im_id,
                    present: shown.contains(&im_id),
                }),
        );
    }
    Ok(out)
}

/// An evenly spaced subset of at most `limit` queries, so a cap does not favour the first scene.
fn evenly_spaced<T: Copy>(queries: &[T], limit: Option<usize>) -> Vec<T> {
    let limit = limit.unwrap_or(usize::MAX).max(1);
    let step = (queries.len() as f64 / limit as f64).max(1.0);
    (0..queries.len().min(limit))
        .map(|k| queries[(k as f64 * step) as usize])
        .collect()
}

/// Plans a run: for each object (the configured ones, else every model of the dataset) the
/// references and the queries. Only the dataset's declared targets are queried when it has a
/// `test_targets_bop19.json`. An object without references or queries is left out (logged when
/// it was asked for by id); a plan without any object is an error.
pub fn plan(ds: &Dataset, cfg: &ProtocolConfig) -> Result<Plan> {
    let asked = !cfg.objects.is_empty();
    let ids: Vec<u32> = if asked {
        cfg.objects.clone()
    } else {
        ds.models().keys().copied().collect()
    };
    let targets_file = ds.root().join("test_targets_bop19.json");
    let wanted: Option<HashMap<(u32, u32, u32), usize>> = if targets_file.is_file() {
        Some(read_targets(&targets_file)?)
    } else {
        None
    };
    let mut objects = Vec::new();
    for obj_id in ids {
        let (ref_split, candidates, queries) = candidates_and_queries(ds, &cfg.draw, obj_id)?;
        let queries: Vec<View> = match &wanted {
            Some(w) => queries
                .into_iter()
                .filter(|q| w.contains_key(&(q.scene_id, q.im_id, obj_id)))
                .collect(),
            None => queries,
        };
        if candidates.is_empty() || queries.is_empty() {
            if asked {
                tracing::warn!(obj_id, "skipped: no reference or no query frames");
            } else {
                tracing::debug!(
                    obj_id,
                    "not an evaluated object: no reference or query frames"
                );
            }
            continue;
        }
        let (queries, sequence) = if cfg.stream {
            let sequence = sequence_of(ds, &cfg.draw.test_split, &queries, cfg)?;
            let present: Vec<View> = queries
                .into_iter()
                .filter(|q| {
                    sequence
                        .iter()
                        .any(|f| (f.scene_id, f.im_id) == (q.scene_id, q.im_id))
                })
                .collect();
            (present, sequence)
        } else {
            (
                evenly_spaced(&queries, cfg.max_queries_per_object),
                Vec::new(),
            )
        };
        let absent = if cfg.detect_presence {
            let frames = frames_without(ds, &cfg.draw.test_split, obj_id)?;
            evenly_spaced(&frames, Some(queries.len()))
        } else {
            Vec::new()
        };
        objects.push(ObjectPlan {
            obj_id,
            references: draw_from(&candidates, &cfg.draw, obj_id)?,
            ref_split,
            queries,
            absent,
            sequence,
        });
    }
    if objects.is_empty() {
        return Err(Error::FailedPrecondition(
            "no object had both reference and query frames".into(),
        ));
    }
    Ok(Plan {
        test_split: cfg.draw.test_split.clone(),
        register: RegisterOptions {
            seed: cfg.draw.seed,
            ..Default::default()
        },
        estimate: EstimateOptions {
            // The engine's own presence test when it is evaluated, and in streams (the
            // object may leave the view).
            min_confidence: (!cfg.detect_presence && !cfg.stream)
                .then_some(KNOWN_PRESENT_MIN_CONFIDENCE),
            ..Default::default()
        },
        gt_masks: cfg.gt_masks,
        detect_presence: cfg.detect_presence,
        stream: cfg.stream,
        objects,
    })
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
    /// The canonical cloud against the true model; `None` where the runner cannot see the
    /// model (through a server).
    pub fusion: Option<FusionCheck>,
    /// Queries run.
    pub queries: usize,
    /// Queries answered "not present".
    pub not_present: usize,
    /// The symmetry registration reported.
    pub symmetry: SymmetryKind,
    /// Whether `models_info.json` marks the object symmetric (scored with ADD-S).
    pub symmetric_in_dataset: bool,
}

impl ObjectRun {
    /// The one-line progress report both runners print per object.
    pub fn summary(&self) -> String {
        let fusion = self.fusion.map_or(String::new(), |f| {
            format!(
                ", true {:.0} mm, {:+.1} %, {:.1} % of points off the surface",
                f.true_diameter_mm,
                f.diameter_error_pct,
                100.0 * f.off_surface_share
            )
        });
        format!(
            "obj {:>3}: registered in {:.0} ms ({:.1} MB, d̂ {:.0} mm{fusion}, symmetry {}, {} in the dataset), {} queries, {} not present",
            self.obj_id,
            self.register_ms,
            self.model_bytes as f64 / 1e6,
            self.diameter_mm,
            symmetry_name(self.symmetry),
            if self.symmetric_in_dataset { "ADD-S" } else { "ADD" },
            self.queries,
            self.not_present
        )
    }
}

/// How the per-object line names a reported symmetry.
pub fn symmetry_name(kind: SymmetryKind) -> &'static str {
    match kind {
        SymmetryKind::Unknown => "unknown",
        SymmetryKind::None => "none",
        SymmetryKind::TextureFixed => "texture-fixed",
        SymmetryKind::Continuous => "continuous",
        SymmetryKind::Discrete => "discrete",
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
    /// is scored on.
    pub queried: Vec<(u32, u32, u32)>,
    /// Per-stage times over all queries, ms.
    pub stage_ms: BTreeMap<&'static str, Vec<f64>>,
    /// The answers to the queries for absent objects ([`ObjectPlan::absent`]).
    pub absent: Vec<AbsentAnswer>,
    /// The confidence cues of each found answer to a query that shows the object, by
    /// `(scene, image, object)`: with [`Self::absent`]'s, the rows the confidence is trained on.
    pub cues: Vec<((u32, u32, u32), ConfidenceCues)>,
    /// Every answer of a streamed run, in stream order ([`ObjectPlan::sequence`]).
    pub stream: Vec<StreamAnswer>,
    /// Streamed runs in process: the full pipeline's answers to the same frames without a
    /// prior, asked right after each streamed one (the side-by-side baseline).
    pub unstreamed: Vec<PoseEstimate>,
}

/// One answer of a streamed run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StreamAnswer {
    /// The frame and whether it shows the object.
    pub frame: SequenceFrame,
    /// The object asked for.
    pub obj_id: u32,
    /// The engine said it was found.
    pub found: bool,
    /// How the answer was reached.
    pub track: Track,
    /// Engine wall time, ms.
    pub ms: f64,
    /// The same frame's full-pipeline answer without a prior: found, and its wall time (ms);
    /// `None` where no baseline was asked (through a server).
    pub unstreamed: Option<(bool, f64)>,
}

/// The answer to a query for an object the frame does not show.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AbsentAnswer {
    /// The object asked for.
    pub obj_id: u32,
    /// The engine said it was found (a false positive).
    pub found: bool,
    /// The answer's confidence (0 when not found).
    pub confidence: f32,
    /// The found answer's confidence cues.
    pub cues: Option<ConfidenceCues>,
    /// Wall time of the query, ms.
    pub ms: f64,
}

impl ProtocolRun {
    /// The canonical clouds over the objects that have a [`FusionCheck`]: the largest |d̂ error|
    /// and the mean share of points off the true surface; `None` where no object has one.
    pub fn fusion_summary(&self) -> Option<String> {
        let checks: Vec<FusionCheck> = self.objects.iter().filter_map(|o| o.fusion).collect();
        if checks.is_empty() {
            return None;
        }
        let max_err = checks
            .iter()
            .map(|c| c.diameter_error_pct.abs())
            .fold(0.0f32, f32::max);
        let mean_off =
            checks.iter().map(|c| c.off_surface_share).sum::<f32>() / checks.len() as f32;
        Some(format!(
            "canonical clouds: max |d̂ error| {max_err:.1} %, mean {:.1} % of points off the surface over {} objects",
            100.0 * mean_off,
            checks.len()
        ))
    }

    /// Keeps the results of the targets this run queried: a capped run is scored on those.
    pub fn scored_on(&self, mut results: Vec<TargetResult>) -> Vec<TargetResult> {
        let queried: HashSet<(u32, u32, u32)> = self.queried.iter().copied().collect();
        results.retain(|r| queried.contains(&(r.scene_id, r.im_id, r.obj_id)));
        results
    }
}

/// The visible mask of the first instance of `obj_id` in image `im` (the instance
/// [`views_of`] lists), one flag per pixel.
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::{generate, SynthConfig};

    fn view(scene_id: u32, im_id: u32) -> View {
        View {
            scene_id,
            im_id,
            camera_from_object: Iso3::translation(0.0, 0.0, 500.0),
        }
    }

    #[test]
    fn a_query_cap_spreads_over_the_frames() {
        let all: Vec<View> = (0..10).map(|i| view(i / 5, i)).collect();
        let ims = |v: Vec<View>| v.iter().map(|q| q.im_id).collect::<Vec<_>>();
        assert_eq!(ims(evenly_spaced(&all, Some(3))), vec![0, 3, 6]);
        assert_eq!(ims(evenly_spaced(&all, None)).len(), 10);
        assert_eq!(ims(evenly_spaced(&all, Some(0))), vec![0]);
        assert_eq!(
            RefSource::from_flag("none"),
            RefSource::OtherScenesOrFirstHalf
        );
        assert_eq!(RefSource::from_flag("ref"), RefSource::Split("ref".into()));
    }

    #[test]
    fn the_plan_draws_from_the_reference_split_and_queries_the_test_split() {
        let dir = std::env::temp_dir().join(format!("sa6d-plan-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let synth = SynthConfig {
            seed: 3,
            objects: 2,
            refs: 6,
            tests: 3,
            distractors: 1,
            ..Default::default()
        };
        generate(&synth, &dir, &|_, _| {}).unwrap();
        let ds = Dataset::open(&dir).unwrap();
        let cfg = ProtocolConfig {
            draw: ReferenceDraw {
                refs_from: RefSource::Split("ref".into()),
                test_split: "test".into(),
                count: 4,
                select: RefSelect::Fps,
                seed: 1,
            },
            objects: Vec::new(),
            max_queries_per_object: Some(2),
            gt_masks: false,
            detect_presence: false,
            stream: false,
        };
        let p = plan(&ds, &cfg).unwrap();
        // The distractor (object 3) has no references and is left out.
        let ids: Vec<u32> = p.objects.iter().map(|o| o.obj_id).collect();
        assert_eq!(ids, vec![1, 2]);
        for o in &p.objects {
            assert_eq!(o.ref_split, "ref");
            assert_eq!(o.references.len(), 4);
            assert!(!o.queries.is_empty() && o.queries.len() <= 2);
            let (split, again) = references_of(&ds, &cfg.draw, o.obj_id).unwrap();
            assert_eq!((split.as_str(), &again), ("ref", &o.references));
        }
        assert_eq!(p.register.seed, 1);
        assert_eq!(
            p.estimate.min_confidence,
            Some(KNOWN_PRESENT_MIN_CONFIDENCE)
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
