//! One query (design: query steps 1–4): identify the target segment → RPM (global registration
//! of its local cloud, T_init, ROI) → initial pose hypotheses (crop retrieval, keypoints, T_init)
//! → RFM (ICP from each, render-and-compare score) → one pose with a confidence.
//!
//! Metres inside; [`QueryOutcome`] is converted to the contract's mm by the engine.

use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::engine::confidence::MIN_FOUND_CONFIDENCE;
use crate::engine::contract::{CancelFlag, StageTiming, Track};
use crate::engine::crops::virtual_from_camera;
use crate::engine::finish::{finish, Polish, SCORE_MAX_STRIDE};
use crate::engine::initial_pose::{
    keypoint_pose, pose_from_retrieval, query_window, retrieve, Retrieved,
};
use crate::engine::model::ObjectModel;
use crate::engine::nets::Networks;
use crate::engine::refine::{refine_all, Hypothesis, Refined, ScoringContext, Source};
use crate::engine::register::FEATURE_CELL_PX;
use crate::engine::rpm::{
    canonical_index, local_cloud, prepare_local, propose, registration_params,
};
use crate::engine::score::depth_tolerance_m;
use crate::engine::track::track;
use crate::engine::verify::explained_segments;
use crate::error::{Error, Result};
use crate::frame::RgbdFrame;
use crate::geometry::pipeline::{PipelineParams, PreparedCloud};
use crate::math::{Iso3, Point3};
use crate::vision::features::{colour_geometry_features, FeatureGrid};
use crate::vision::identify::{identify_with, Candidate, IdentifyOptions};
use crate::vision::segment::{Segmentation, Segmentor};

/// Which parts of the pipeline run: the paper's ablations.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Ablation {
    /// Everything.
    #[default]
    Full,
    /// No RPM and no initial-pose estimator: ICP from a fixed start (the first reference's view).
    IcpOnly,
    /// No region proposal: the crop is centred on the segment, no T_init hypothesis.
    NoRpm,
    /// No refinement: the best initial hypothesis by score, without ICP.
    NoRfm,
    /// The geometry-only reference: global registration (FPFH + RANSAC/FGR) and ICP against the
    /// canonical cloud, scored by depth and silhouette alone; no appearance, no polish.
    GeometryOnly,
    /// Everything but the colour-aware refinement: no turn sweep and rotation climbs of the
    /// colour-weighted score ([`polish_top`]), so the pose is geometric ICP's.
    NoColourRefine,
}

impl Ablation {
    /// Whether candidates are verified by pose (the shortlist and the growth): the full method
    /// and its colour ablation, not the stage ablations.
    pub fn verifies(self) -> bool {
        matches!(self, Ablation::Full | Ablation::NoColourRefine)
    }
}

impl std::str::FromStr for Ablation {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "full" | "none" => Ok(Self::Full),
            "icp-only" => Ok(Self::IcpOnly),
            "no-rpm" => Ok(Self::NoRpm),
            "no-rfm" => Ok(Self::NoRfm),
            "geometry-only" => Ok(Self::GeometryOnly),
            "no-colour-refine" => Ok(Self::NoColourRefine),
            other => Err(Error::invalid(
                "ablation",
                format!(
                    "unknown `{other}`, expected full, icp-only, no-rpm, no-rfm, geometry-only or no-colour-refine"
                ),
            )),
        }
    }
}

/// Knobs of the query stage.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
#[non_exhaustive]
pub struct QueryConfig {
    /// Ablation switch.
    pub ablation: Ablation,
    /// Retrieved references turned into rotation hypotheses.
    pub(crate) retrieval_hypotheses: usize,
    /// Retrieved references matched by keypoints.
    pub(crate) keypoint_references: usize,
    /// Segment threshold; `None`: no segment threshold, the answer's confidence floor decides.
    pub min_confidence: Option<f32>,
    /// Refined poses whose score is climbed by [`crate::engine::polish`] (0 turns it off).
    pub(crate) polish_top: usize,
    /// Smallest rotation between the poses of two retrieval hits, degrees (0: plain top-k);
    /// see `diverse_hits`.
    pub(crate) retrieval_separation_deg: f32,
    /// Most similar retrieved references whose implied poses are rendered and scored, so that
    /// the best-scoring one joins the hypotheses beside the most similar ones (0: off); see
    /// `rescored_hits`.
    pub(crate) retrieval_rescore_pool: usize,
    /// Share of the model's references (0..=1) that the rescored pool covers at least, so the
    /// pool grows with the number of references instead of covering ever less of them.
    pub(crate) retrieval_rescore_share: f32,
    /// Rescored retrieval hits that join the hypotheses (see `rescored_hits`).
    pub(crate) retrieval_rescore_hits: usize,
    /// How the target segment is picked (its threshold is `min_confidence`).
    pub identify: IdentifyOptions,
    /// Candidates scoring within this of identification's choice are judged by pose too.
    pub(crate) verify_margin: f32,
    /// Most candidates judged by pose per query (1: identification's choice alone).
    pub(crate) verify_max_candidates: usize,
    /// Weight of the segment's score beside the pose score in a candidate's fit.
    pub(crate) verify_segment_weight: f32,
    /// Under the engine's own presence test, a found answer below this confidence is not
    /// present (0: off, as `models/train_confidence.py` collects its rows).
    pub(crate) min_found_confidence: f32,
}

impl Default for QueryConfig {
    fn default() -> Self {
        Self {
            ablation: Ablation::Full,
            retrieval_hypotheses: 3,
            keypoint_references: 2,
            min_confidence: None,
            polish_top: 3,
            retrieval_separation_deg: 20.0,
            retrieval_rescore_pool: RESCORE_POOL,
            retrieval_rescore_share: RESCORE_SHARE,
            retrieval_rescore_hits: RESCORED_EXTRA_HITS,
            identify: IdentifyOptions::default(),
            verify_margin: VERIFY_MARGIN,
            verify_max_candidates: VERIFY_MAX_CANDIDATES,
            verify_segment_weight: VERIFY_SEGMENT_WEIGHT,
            min_found_confidence: MIN_FOUND_CONFIDENCE,
        }
    }
}

/// The answer in metres, before the contract's conversion.
#[derive(Debug, Clone)]
pub struct QueryOutcome {
    /// Pose when found.
    pub camera_from_object: Option<Iso3>,
    /// Target segment's cosine to r*.
    pub segment_confidence: f32,
    /// Best over second-best segment.
    pub conf_seg: f32,
    /// Render-and-compare score of the answer (0 when none).
    pub pose_score: f32,
    /// Target mask (full resolution) when found.
    pub mask: Option<Vec<bool>>,
    /// Which hypothesis won.
    pub winner: Option<Source>,
    /// Per-stage wall times.
    pub timings: Vec<StageTiming>,
    /// Every refined hypothesis, best first (the winner is the first): for diagnostics.
    pub candidates: Vec<Refined>,
    /// Whether a prior was followed ([`Track::Unspecified`] without one).
    pub track: Track,
    /// The polish's turn rival of the answer ([`polish_top`]; 0 without a polish, and for an
    /// object whose turns look alike): a confidence cue.
    pub turn_rival: f32,
}

/// Per-frame work that every object of one request shares: the segmentation and the features
/// identification reads (about a quarter of a query), computed once per frame.
pub struct FrameAnalysis {
    features: FeatureGrid,
    segmentation: Segmentation,
}

impl FrameAnalysis {
    /// Segments `frame` and computes its features; the two cores compute them side by side.
    pub fn of(frame: &RgbdFrame, segmentor: &dyn Segmentor) -> Result<Self> {
        let (features, seg) = rayon::join(
            || colour_geometry_features(frame, FEATURE_CELL_PX),
            || segmentor.segment(frame),
        );
        Ok(Self {
            features: features?,
            segmentation: seg?,
        })
    }
}

/// What a query starts from besides the model and the frame.
#[derive(Clone, Copy, Default)]
pub struct QueryInputs<'a> {
    /// A pose expected to be close (metres): tracked first, and a hypothesis of the full
    /// pipeline when the track is lost.
    pub prior: Option<&'a Iso3>,
    /// The target's pixels when the caller knows them (replaces segmentation and
    /// identification).
    pub given_mask: Option<&'a [bool]>,
    /// The frame's segmentation and features when another object of the request computed them.
    pub analysis: Option<&'a FrameAnalysis>,
    /// Pixels another object's answer holds: candidates mostly inside them are not this object.
    pub excluded: Option<&'a [bool]>,
}

/// Wall time per stage; a stage that runs once per candidate adds up over the candidates.
struct Clock {
    last: Instant,
    timings: Vec<StageTiming>,
}

impl Clock {
    fn lap(&mut self, stage: &'static str) {
        let now = Instant::now();
        let ms = (now - self.last).as_secs_f64() * 1e3;
        self.last = now;
        match self.timings.iter_mut().find(|t| t.stage == stage) {
            Some(t) => t.ms += ms,
            None => self.timings.push(StageTiming { stage, ms }),
        }
    }
}

/// Default of [`QueryConfig::verify_margin`] (identification score units: cosine to r*).
const VERIFY_MARGIN: f32 = 0.1;

/// Default of [`QueryConfig::verify_max_candidates`].
const VERIFY_MAX_CANDIDATES: usize = 3;

/// Default of [`QueryConfig::verify_segment_weight`].
const VERIFY_SEGMENT_WEIGHT: f32 = 0.5;

/// Refined poses of a candidate that seed the judgement of its grown version, or of a later
/// candidate that repeats it.
const GROWN_STARTS: usize = 3;

/// A candidate whose geometry pixels overlap a judged one's by at least this IoU repeats it:
/// region proposal and retrieval on nearly the same pixels find the same poses again, so it is
/// judged from the judged one's best poses alone.
const REPEAT_IOU: f32 = 0.8;

/// IoU of two masks of one frame (0 when both are empty).
fn mask_iou(a: &[bool], b: &[bool]) -> f32 {
    let (mut both, mut either) = (0usize, 0usize);
    for (&x, &y) in a.iter().zip(b) {
        both += (x && y) as usize;
        either += (x || y) as usize;
    }
    if either == 0 {
        0.0
    } else {
        both as f32 / either as f32
    }
}

/// `priors` followed by the [`GROWN_STARTS`] best of `refined`, as hypotheses.
fn top_poses(refined: &[Refined], priors: &[Hypothesis]) -> Vec<Hypothesis> {
    let mut hypotheses = priors.to_vec();
    hypotheses.extend(refined.iter().take(GROWN_STARTS).map(|r| Hypothesis {
        camera_from_object: r.camera_from_object,
        source: r.source,
    }));
    hypotheses
}

/// Smallest share of a candidate's depth pixels within one diameter of their median: below it
/// the candidate is larger than the object can be.
const MIN_KEPT_SHARE: f32 = 0.5;

/// Retrieved references considered per kept hit by [`diverse_hits`] when they are ranked by
/// similarity alone.
const RETRIEVAL_POOL_FACTOR: usize = 4;

/// Default of [`QueryConfig::retrieval_rescore_pool`]: this many implied poses are rendered
/// and scored once per query, before any ICP.
const RESCORE_POOL: usize = 16;

/// Default of [`QueryConfig::retrieval_rescore_share`]: every reference's implied pose is
/// scored, so the cost grows with the number of references. A pool fixed
/// at 16 covers 80 % of 20 references but a quarter of 64, so the more references there were,
/// the likelier the right view fell outside it.
const RESCORE_SHARE: f32 = 1.0;

/// Default of [`QueryConfig::retrieval_rescore_hits`]: extra retrieval hits kept for their
/// render-and-compare score (see [`rescored_hits`]).
const RESCORED_EXTRA_HITS: usize = 2;

/// The `top` best retrieval hits whose implied rotations differ pairwise by at least
/// `separation_deg` (best first, greedily), topped up with the best of the rest. With
/// many references the best few are often neighbouring views implying the same rotation, so
/// plain top-k spends every hypothesis on one (possibly wrong) answer; 64 references scored
/// below 20 largely for that reason.
fn diverse_hits(
    model: &ObjectModel,
    embedding: &[f32],
    top: usize,
    center: &Point3,
    separation_deg: f32,
) -> Result<Vec<Retrieved>> {
    if separation_deg <= 0.0 {
        return Ok(retrieve(model, embedding, top));
    }
    let pool = retrieve(model, embedding, top * RETRIEVAL_POOL_FACTOR);
    let rotations: Vec<_> = pool
        .iter()
        .map(|h| pose_from_retrieval(model, h, center).map(|p| p.rotation))
        .collect::<Result<_>>()?;
    let min_sep = separation_deg.to_radians();
    let mut kept: Vec<usize> = Vec::with_capacity(top);
    for i in 0..pool.len() {
        if kept.len() == top {
            break;
        }
        if kept
            .iter()
            .all(|&k| rotations[k].angle_to(&rotations[i]) >= min_sep)
        {
            kept.push(i);
        }
    }
    for i in 0..pool.len() {
        if kept.len() == top {
            break;
        }
        if !kept.contains(&i) {
            kept.push(i);
        }
    }
    Ok(kept.into_iter().map(|i| pool[i]).collect())
}

/// References whose implied poses [`rescored_hits`] scores: the configured pool, widened to the
/// configured share of the `references`; 0 when the pool is off.
fn rescore_pool_size(config: &QueryConfig, references: usize) -> usize {
    if config.retrieval_rescore_pool == 0 {
        return 0;
    }
    let share = (config.retrieval_rescore_share.clamp(0.0, 1.0) * references as f32).ceil();
    config.retrieval_rescore_pool.max(share as usize)
}

/// Up to `count` more retrieval hits, chosen by the render-and-compare score of their implied
/// poses (at `center`, before any ICP) among the `pool` most similar references, each at least
/// `separation_deg` from the rotations of `chosen` and of each other. Among 64 references the
/// most similar crops are often views of the far side of a box or another turn of a printed
/// bottle, and the more references there are, the more such look-alikes crowd the top of the
/// similarity ranking and push the right view out of [`diverse_hits`]; the scorer sees depth,
/// silhouette and colour under the implied pose and finds it again.
#[allow(clippy::too_many_arguments)]
fn rescored_hits(
    model: &ObjectModel,
    embedding: &[f32],
    pool: usize,
    center: &Point3,
    ctx: &ScoringContext<'_>,
    chosen: &[Retrieved],
    count: usize,
    separation_deg: f32,
) -> Result<Vec<Retrieved>> {
    if count == 0 || pool == 0 {
        return Ok(Vec::new());
    }
    let candidates = retrieve(model, embedding, pool);
    let poses: Vec<Iso3> = candidates
        .iter()
        .map(|h| pose_from_retrieval(model, h, center))
        .collect::<Result<_>>()?;
    let taken: Vec<nalgebra::UnitQuaternion<f32>> = chosen
        .iter()
        .map(|h| pose_from_retrieval(model, h, center).map(|p| p.rotation))
        .collect::<Result<_>>()?;
    let scores: Vec<f32> = ctx.score_all(&poses).iter().map(|s| s.score).collect();
    let fresh: Vec<bool> = candidates.iter().map(|c| !chosen.contains(c)).collect();
    Ok(
        pick_by_score(&poses, &scores, &fresh, &taken, count, separation_deg)
            .into_iter()
            .map(|i| candidates[i])
            .collect(),
    )
}

/// Indices of up to `count` of `poses`, best `scores` first (ties in input order), skipping
/// those not `fresh` and those within `separation_deg` of a rotation in `taken` or of one
/// picked before: the choice of [`rescored_hits`].
fn pick_by_score(
    poses: &[Iso3],
    scores: &[f32],
    fresh: &[bool],
    taken: &[nalgebra::UnitQuaternion<f32>],
    count: usize,
    separation_deg: f32,
) -> Vec<usize> {
    let mut order: Vec<usize> = (0..poses.len()).collect();
    order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]));
    let min_sep = separation_deg.max(0.0).to_radians();
    let mut taken = taken.to_vec();
    let mut out = Vec::with_capacity(count);
    for i in order {
        if out.len() == count {
            break;
        }
        let r = poses[i].rotation;
        if !fresh[i] || taken.iter().any(|t| t.angle_to(&r) < min_sep) {
            continue;
        }
        taken.push(r);
        out.push(i);
    }
    out
}

/// One candidate target's pixels: the full mask (band pixels included), the geometry one
/// (without them) and the candidate's identification score.
struct CandidatePixels {
    members: Vec<u32>,
    mask: Vec<bool>,
    geometry_mask: Vec<bool>,
    segment_score: f32,
}

impl CandidatePixels {
    /// The pixels of identification's `candidate` in `seg`.
    fn of(candidate: Candidate, seg: &Segmentation) -> Self {
        let mask = candidate.mask(seg);
        let geometry_mask = seg.without_band(&mask);
        Self {
            members: candidate.members,
            mask,
            geometry_mask,
            segment_score: candidate.score,
        }
    }
}

/// A candidate carried through the pose stages up to a first refinement.
struct Judged {
    pixels: CandidatePixels,
    prepared: PreparedCloud,
    refined: Vec<Refined>,
    hypotheses: usize,
    fit: f32,
}

/// The candidate fit that verification ranks by: the best refined pose's render-and-compare
/// score (depth, free space, silhouette, colour) plus the segment's score against r*, weighted
/// by [`QueryConfig::verify_segment_weight`].
fn candidate_fit(config: &QueryConfig, segment_score: f32, pose_score: f32) -> f32 {
    pose_score + config.verify_segment_weight * segment_score
}

/// What every candidate of one query is judged against.
#[derive(Clone, Copy)]
struct Verifier<'a> {
    model: &'a ObjectModel,
    frame: &'a RgbdFrame,
    nets: &'a dyn Networks,
    config: &'a QueryConfig,
    /// Hypotheses every candidate starts from besides its own (the caller's prior).
    priors: &'a [Hypothesis],
    /// When set, the candidate repeats a judged one: it starts from these poses alone, without
    /// region proposal or the appearance routes.
    seeds: Option<&'a [Hypothesis]>,
    canonical: &'a PreparedCloud,
    params: &'a PipelineParams,
}

/// What [`shortlist`] hands to verification.
struct Shortlist<'a> {
    /// Candidates best first, each flagged when close enough to be judged by pose.
    candidates: Vec<(CandidatePixels, bool)>,
    /// The frame's segmentation (none with a given mask).
    segmentation: Option<&'a Segmentation>,
    /// Identification's score of its choice.
    conf: f32,
    /// Best over second-best segment.
    conf_seg: f32,
}

/// The candidate targets of a query, best first, each flagged when it is close enough to the
/// first to be judged by pose (the rest are fallbacks for when no close one has depth).
fn shortlist<'a>(
    model: &ObjectModel,
    frame: &RgbdFrame,
    config: &QueryConfig,
    inputs: &QueryInputs<'_>,
    analysis: Option<&'a FrameAnalysis>,
) -> Result<Shortlist<'a>> {
    if let Some(m) = inputs.given_mask {
        let pixels = frame.width() as usize * frame.height() as usize;
        if m.len() != pixels {
            return Err(Error::invalid(
                "target_mask",
                format!("has {} flags, the frame {pixels} pixels", m.len()),
            ));
        }
        // The caller's mask has no band flags: all of it is geometry.
        let list = if m.iter().any(|&b| b) {
            vec![(
                CandidatePixels {
                    members: Vec::new(),
                    mask: m.to_vec(),
                    geometry_mask: m.to_vec(),
                    segment_score: 1.0,
                },
                true,
            )]
        } else {
            Vec::new()
        };
        return Ok(Shortlist {
            candidates: list,
            segmentation: None,
            conf: 1.0,
            conf_seg: 1.0,
        });
    }
    let Some(analysis) = analysis else {
        return Err(Error::Internal(
            "no frame analysis and no given mask".into(),
        ));
    };
    let seg = &analysis.segmentation;
    // Under the engine's own presence test the segment's score does not decide: the finished
    // answer's confidence does (its floor, `min_found_confidence`), which reads the segment's
    // margin over the object's threshold beside how well the pose explains the frame.
    let thr = config.min_confidence.unwrap_or(f32::MIN);
    let options = IdentifyOptions {
        threshold: Some(thr),
        ..config.identify
    };
    let id = identify_with(&model.adapted, seg, &analysis.features, &options)?;
    let max = if config.ablation.verifies() {
        config.verify_max_candidates
    } else {
        1
    };
    let list = id
        .shortlist(config.verify_margin, max, thr)
        .into_iter()
        .map(|(c, near)| (CandidatePixels::of(c.clone(), seg), near))
        .filter(|(c, _)| !inputs.excluded.is_some_and(|e| mostly_inside(&c.mask, e)))
        .collect();
    Ok(Shortlist {
        candidates: list,
        segmentation: Some(seg),
        conf: id.conf,
        conf_seg: id.conf_seg,
    })
}

/// A candidate's pixels lie mostly (more than half of them) inside `excluded`.
pub(crate) fn mostly_inside(mask: &[bool], excluded: &[bool]) -> bool {
    let (mut inside, mut all) = (0usize, 0usize);
    for (&m, &e) in mask.iter().zip(excluded) {
        if m {
            all += 1;
            inside += e as usize;
        }
    }
    2 * inside > all
}

/// The tracked answer when `prior` still fits the frame ([`track`]); `None` when it does not,
/// or when the configuration is an ablation (they measure the full pipeline's stages).
pub fn track_prior(
    model: &ObjectModel,
    frame: &RgbdFrame,
    config: &QueryConfig,
    prior: &Iso3,
) -> Result<Option<QueryOutcome>> {
    if !config.ablation.verifies() {
        return Ok(None);
    }
    let mut clock = Clock {
        last: Instant::now(),
        timings: Vec::new(),
    };
    model.validate()?;
    let canonical = model.canonical_index()?;
    let params = registration_params(model.diameter_m, 0);
    // The ablation without the print's refinement tracks on geometry alone, as it detects.
    let finish_prior = config.polish_top > 0 && config.ablation != Ablation::NoColourRefine;
    let tracked = track(model, frame, &canonical, &params, prior, finish_prior)?;
    clock.lap("track");
    Ok(tracked.map(|t| QueryOutcome {
        camera_from_object: Some(t.refined.camera_from_object),
        // No segment was matched: the fit alone vouches for the answer.
        segment_confidence: 1.0,
        conf_seg: 0.0,
        pose_score: t.refined.score.score,
        mask: Some(t.mask),
        winner: Some(Source::Prior),
        timings: clock.timings,
        candidates: vec![t.refined],
        track: Track::Tracking,
        turn_rival: 0.0,
    }))
}

/// `out` of the full pipeline after a prior stopped fitting: found again, or lost.
pub fn redetected(mut out: QueryOutcome) -> QueryOutcome {
    out.track = match out.camera_from_object {
        Some(_) => Track::Redetected,
        None => Track::Lost,
    };
    out
}

/// Runs one query without tracking (see the module docs and [`QueryInputs`]; tracking and
/// several objects are [`crate::engine::many`]'s): identification's close candidates are each
/// taken through the pose stages (global registration, initial poses, ICP; the prior, when
/// given, among every candidate's hypotheses) and the one whose pose best explains the frame
/// wins the polish: the pose stage, not the segment's look alone, decides which pixels are the
/// object.
pub fn detect(
    model: &ObjectModel,
    frame: &RgbdFrame,
    segmentor: &dyn Segmentor,
    nets: &dyn Networks,
    config: &QueryConfig,
    inputs: &QueryInputs<'_>,
    cancel: &CancelFlag,
) -> Result<QueryOutcome> {
    model.validate()?;
    let mut clock = Clock {
        last: Instant::now(),
        timings: Vec::new(),
    };
    let own;
    let analysis = match (inputs.given_mask, inputs.analysis) {
        (Some(_), _) => None,
        (None, Some(a)) => Some(a),
        (None, None) => {
            own = FrameAnalysis::of(frame, segmentor)?;
            Some(&own)
        }
    };
    let Shortlist {
        candidates: shortlist,
        segmentation: seg,
        conf,
        conf_seg,
    } = shortlist(model, frame, config, inputs, analysis)?;
    clock.lap("segment");
    let not_found = |clock: Clock, why: &str| {
        tracing::debug!(segment_confidence = conf, why, "query answered not present");
        QueryOutcome {
            camera_from_object: None,
            segment_confidence: conf,
            conf_seg,
            pose_score: 0.0,
            mask: None,
            winner: None,
            timings: clock.timings,
            candidates: Vec::new(),
            track: Track::Unspecified,
            turn_rival: 0.0,
        }
    };
    if shortlist.is_empty() {
        return Ok(not_found(
            clock,
            "no segment reached the presence threshold, or the frame has none",
        ));
    }
    cancel.check("region proposal")?;

    let d = model.diameter_m;
    let params = registration_params(d, 0);
    let geometry_only = config.ablation == Ablation::GeometryOnly;
    let canonical = if geometry_only {
        // Scored by geometry alone: a colourless copy, outside the model's shared index.
        let mut c = canonical_index(&model.canonical)?;
        c.cloud.colors = None;
        std::sync::Arc::new(c)
    } else {
        model.canonical_index()?
    };
    let priors: Vec<Hypothesis> = inputs
        .prior
        .iter()
        .map(|p| Hypothesis {
            camera_from_object: **p,
            source: Source::Prior,
        })
        .collect();
    let verifier = Verifier {
        model,
        frame,
        nets,
        config,
        priors: &priors,
        seeds: None,
        canonical: &canonical,
        params: &params,
    };
    let mut judged: Vec<Judged> = Vec::new();
    for (pixels, near) in shortlist {
        if !near && !judged.is_empty() {
            break;
        }
        cancel.check("verification")?;
        let repeated = judged
            .iter()
            .find(|j| mask_iou(&j.pixels.geometry_mask, &pixels.geometry_mask) >= REPEAT_IOU);
        let seeds = repeated.map(|j| top_poses(&j.refined, priors.as_slice()));
        let v = Verifier {
            seeds: seeds.as_deref(),
            ..verifier
        };
        if let Some(j) = judge(&v, pixels, &mut clock)? {
            judged.push(j);
        }
    }
    let judged_count = judged.len();
    let best = judged.into_iter().max_by(|a, b| a.fit.total_cmp(&b.fit));
    // Verification (the shortlist and this growth) belongs to the full method, not the ablations.
    let best = match (best, seg) {
        (Some(b), Some(seg)) if config.ablation.verifies() => {
            Some(grow(&verifier, seg, b, &mut clock)?)
        }
        (b, _) => b,
    };
    let Some(mut best) = best else {
        return Ok(not_found(
            clock,
            "no candidate segment has enough depth or a plausible size",
        ));
    };
    cancel.check("refinement")?;
    let icp = config.ablation != Ablation::NoRfm;
    let colour_refine = !geometry_only && config.ablation != Ablation::NoColourRefine;
    let mut turn_rival = 0.0;
    if icp && config.polish_top > 0 && colour_refine {
        let ctx = ScoringContext::new(
            frame,
            &best.pixels.geometry_mask,
            &canonical,
            d,
            model.canonical.voxel_m,
            SCORE_MAX_STRIDE,
        );
        turn_rival = finish(
            model,
            &ctx,
            &best.prepared,
            params.voxel_m,
            &mut best.refined,
            Polish::Detected(config.polish_top),
        )?;
    }
    clock.lap("polish");
    let Some(winner) = best.refined.first() else {
        return Ok(not_found(clock, "every pose hypothesis failed refinement"));
    };
    tracing::debug!(
        winner = winner.source.name(),
        score = winner.score.score,
        hypotheses = best.hypotheses,
        candidates = judged_count,
        segment_score = best.pixels.segment_score,
        "query answered"
    );
    Ok(QueryOutcome {
        camera_from_object: Some(winner.camera_from_object),
        segment_confidence: best.pixels.segment_score,
        conf_seg,
        pose_score: winner.score.score,
        mask: Some(best.pixels.mask),
        winner: Some(winner.source),
        timings: clock.timings,
        candidates: best.refined,
        track: Track::Unspecified,
        turn_rival,
    })
}

/// `best` grown by its pose: when the posed canonical cloud explains other segments too
/// ([`explained_segments`]), the candidate with them is judged again (its poses joining the
/// hypotheses) and kept when it fits better.
fn grow(v: &Verifier<'_>, seg: &Segmentation, best: Judged, clock: &mut Clock) -> Result<Judged> {
    let Verifier {
        model,
        frame,
        canonical,
        priors,
        ..
    } = *v;
    let Some(pose) = best.refined.first().map(|r| r.camera_from_object) else {
        return Ok(best);
    };
    let joined = explained_segments(
        seg,
        frame,
        canonical,
        model.canonical.voxel_m,
        &pose,
        depth_tolerance_m(model.diameter_m),
        &best.pixels.members,
    );
    if joined.is_empty() {
        return Ok(best);
    }
    let mut members = best.pixels.members.clone();
    members.extend(&joined);
    let pixels = CandidatePixels::of(
        Candidate {
            members,
            score: best.pixels.segment_score,
        },
        seg,
    );
    let hypotheses = top_poses(&best.refined, priors);
    let seeded = Verifier {
        priors: &hypotheses,
        ..*v
    };
    let grown = judge(&seeded, pixels, clock)?;
    tracing::debug!(
        joined = ?joined,
        before = best.fit,
        after = grown.as_ref().map(|g| g.fit),
        "candidate grown by its pose"
    );
    Ok(match grown {
        Some(g) if g.fit > best.fit => g,
        _ => best,
    })
}

/// Takes one candidate through region proposal, the initial poses and ICP, best refined pose
/// first; `None` when the candidate cannot be the object: too few depth pixels to register, or
/// most of them farther than one diameter from its median (a wall, the table, a large
/// neighbour: larger than the fused model allows).
fn judge(v: &Verifier<'_>, pixels: CandidatePixels, clock: &mut Clock) -> Result<Option<Judged>> {
    let Verifier {
        model,
        frame,
        nets,
        config,
        priors,
        seeds,
        canonical,
        params,
    } = *v;
    let d = model.diameter_m;
    let geometry_only = config.ablation == Ablation::GeometryOnly;
    let use_rpm = seeds.is_none()
        && matches!(
            config.ablation,
            Ablation::Full | Ablation::NoColourRefine | Ablation::NoRfm | Ablation::GeometryOnly
        );
    let ready = local_cloud(frame, &pixels.geometry_mask, d)
        .and_then(|(l, share)| prepare_local(&l, params, use_rpm).map(|p| (l, share, p)));
    let (local, kept_share, prepared) = match ready {
        Ok(v) => v,
        Err(Error::InvalidInput { .. }) => return Ok(None),
        Err(e) => return Err(e),
    };
    if kept_share < MIN_KEPT_SHARE {
        tracing::debug!(kept_share, "candidate larger than the object: skipped");
        return Ok(None);
    }
    let mut hypotheses: Vec<Hypothesis> = Vec::new();
    // Centre estimate: T_init's translation, else the local cloud's centroid pushed back by a
    // quarter diameter (the visible surface is in front of the centre).
    let centroid = {
        let n = local.points.len() as f32;
        let s = local
            .points
            .iter()
            .fold(Point3::origin().coords, |a, p| a + p.coords);
        Point3::from(s / n)
    };
    let pushed_back = Point3::from(centroid.coords * (1.0 + 0.25 * d / centroid.coords.norm()));
    let mut center = pushed_back;
    if use_rpm {
        if let Ok(p) = propose(&prepared, canonical, params) {
            center = Point3::from(p.camera_from_object.translation.vector);
            hypotheses.push(Hypothesis {
                camera_from_object: p.camera_from_object,
                source: Source::Rpm,
            });
            hypotheses.extend(p.global_estimates.iter().map(|g| Hypothesis {
                camera_from_object: *g,
                source: Source::Global,
            }));
        }
        // A T_init far from the segment is a failed registration: fall back to the centroid.
        if (center - centroid).norm() > 0.5 * d {
            center = pushed_back;
        }
    }
    // The appearance routes below run from both centre estimates when they disagree, so a
    // wrong T_init cannot drag every hypothesis with it.
    let mut centres = vec![center];
    if (center - pushed_back).norm() > 0.1 * d {
        centres.push(pushed_back);
    }
    clock.lap("rpm");
    // Scores the retrieval hits' implied poses below and every refined hypothesis after.
    // The silhouette term compares the render with the geometry mask too: band pixels that are
    // table would count as object pixels the model does not cover.
    let geometry_mask = &pixels.geometry_mask;
    let ctx = ScoringContext::new(
        frame,
        geometry_mask,
        canonical,
        d,
        model.canonical.voxel_m,
        SCORE_MAX_STRIDE,
    );

    if let Some(seeds) = seeds {
        hypotheses.extend_from_slice(seeds);
    } else if config.ablation == Ablation::IcpOnly {
        let r0 = &model.references[0];
        let v_ref =
            virtual_from_camera(&Point3::from(r0.camera_from_object.translation.vector), 0.0)?;
        let v_q = virtual_from_camera(&center, 0.0)?;
        let r = v_q.transpose()
            * v_ref
            * r0.camera_from_object
                .rotation
                .to_rotation_matrix()
                .into_inner();
        hypotheses.push(Hypothesis {
            camera_from_object: Iso3::from_parts(
                center.coords.into(),
                nalgebra::UnitQuaternion::from_matrix(&r),
            ),
            source: Source::Naive,
        });
    } else if !model.references.is_empty() && !geometry_only {
        let window = query_window(frame, &center, d, 0.0)?;
        // Cut with the geometry mask, as the references' crops are.
        let crop = window.cut(&frame.rgb, Some(geometry_mask))?;
        let embedding = nets.embed(std::slice::from_ref(&crop))?;
        let embedding = embedding
            .first()
            .ok_or_else(|| Error::Internal("no embedding returned".into()))?;
        let top = config.retrieval_hypotheses.max(config.keypoint_references);
        let hits = diverse_hits(
            model,
            embedding,
            top,
            &center,
            config.retrieval_separation_deg,
        )?;
        let extra = rescored_hits(
            model,
            embedding,
            rescore_pool_size(config, model.references.len()),
            &center,
            &ctx,
            &hits[..hits.len().min(config.retrieval_hypotheses)],
            config.retrieval_rescore_hits,
            config.retrieval_separation_deg,
        )?;
        for c in &centres {
            for h in hits.iter().take(config.retrieval_hypotheses).chain(&extra) {
                hypotheses.push(Hypothesis {
                    camera_from_object: pose_from_retrieval(model, h, c)?,
                    source: Source::Retrieval,
                });
            }
        }
        for (k, h) in hits.iter().take(config.keypoint_references).enumerate() {
            // Its crop and the 3D lifting of its keypoints use the geometry mask.
            if let Some(kp) =
                keypoint_pose(model, nets, frame, geometry_mask, h, &center, k as u64)?
            {
                hypotheses.push(Hypothesis {
                    camera_from_object: kp.camera_from_object,
                    source: Source::Keypoints,
                });
            }
        }
    }
    if seeds.is_none() {
        hypotheses.extend_from_slice(priors);
    }
    clock.lap("initial_pose");
    let icp = config.ablation != Ablation::NoRfm;
    let refined = refine_all(&hypotheses, &prepared, &ctx, icp, params.voxel_m)?;
    clock.lap("refine");
    let pose_score = refined.first().map_or(0.0, |r| r.score.score);
    let fit = candidate_fit(config, pixels.segment_score, pose_score);
    tracing::debug!(
        segment_score = pixels.segment_score,
        pose_score,
        fit,
        kept_share,
        t = ?refined.first().map(|r| r.camera_from_object.translation.vector),
        "candidate judged"
    );
    Ok(Some(Judged {
        hypotheses: hypotheses.len(),
        pixels,
        prepared,
        refined,
        fit,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::model::{ReferenceView, MODEL_VERSION};
    use crate::math::Vec3;

    /// References 0 and 1 are neighbouring views (5° apart), reference 2 a quarter turn away;
    /// the query's embedding ranks them 0 > 1 > 2.
    fn three_reference_model() -> ObjectModel {
        let view = |ry: f32, embedding: [f32; 2]| ReferenceView {
            camera_from_object: Iso3::new(Vec3::new(0.0, 0.0, 0.5), Vec3::new(0.0, ry, 0.0)),
            viewing_direction_in_object: Vec3::z(),
            crop_rolls_rad: vec![0.0],
            crop_embeddings: embedding.to_vec(),
            keypoints_in_object: vec![],
            keypoint_descriptors: vec![],
            positive_kept: true,
        };
        ObjectModel {
            version: MODEL_VERSION,
            diameter_m: 0.1,
            canonical: crate::engine::testutil::placeholder_canonical(),
            references: vec![
                view(0.0, [1.0, 0.0]),
                view(5f32.to_radians(), [0.99, 0.141]),
                view(90f32.to_radians(), [0.9, 0.436]),
            ],
            embedding_dim: 2,
            descriptor_dim: 1,
            adapted: crate::engine::testutil::frozen_state(),
            canonical_index: Default::default(),
        }
    }

    #[test]
    fn rescored_hits_take_the_best_score_away_from_the_chosen_rotations() {
        let pose = |deg: f32| {
            Iso3::new(
                Vec3::new(0.0, 0.0, 0.5),
                Vec3::new(0.0, deg.to_radians(), 0.0),
            )
        };
        let poses = [pose(0.0), pose(5.0), pose(90.0), pose(95.0), pose(180.0)];
        let scores = [0.9, 0.8, 0.7, 0.75, 0.2];
        let fresh = [true; 5];
        // Pose 0's rotation is already a hypothesis: 1 is too close to it, 3 scores best of
        // the rest, then 2 is too close to 3, so 4 follows.
        let taken = [pose(0.0).rotation];
        assert_eq!(
            pick_by_score(&poses, &scores, &fresh, &taken, 2, 20.0),
            vec![3, 4]
        );
        // Without a separation the best scores win; a chosen hit never comes back.
        let fresh = [false, true, true, true, true];
        assert_eq!(
            pick_by_score(&poses, &scores, &fresh, &[], 2, 0.0),
            vec![1, 3]
        );
        assert!(pick_by_score(&poses, &scores, &fresh, &[], 0, 20.0).is_empty());
    }

    #[test]
    fn rescored_pool_grows_with_the_references_only_when_asked() {
        let mut config = QueryConfig {
            retrieval_rescore_share: 0.0,
            ..Default::default()
        };
        assert_eq!(rescore_pool_size(&config, 64), RESCORE_POOL);
        config.retrieval_rescore_share = 0.8;
        assert_eq!(rescore_pool_size(&config, 20), RESCORE_POOL);
        assert_eq!(rescore_pool_size(&config, 64), 52);
        config.retrieval_rescore_share = 3.0;
        assert_eq!(rescore_pool_size(&config, 64), 64);
        config.retrieval_rescore_pool = 0;
        assert_eq!(rescore_pool_size(&config, 64), 0);
    }

    #[test]
    fn retrieval_hits_skip_neighbouring_views_of_the_same_rotation() {
        let model = three_reference_model();
        let centre = Point3::new(0.0, 0.0, 0.5);
        let refs = |sep: f32| -> Vec<usize> {
            diverse_hits(&model, &[1.0, 0.0], 2, &centre, sep)
                .unwrap()
                .iter()
                .map(|h| h.reference)
                .collect()
        };
        assert_eq!(refs(0.0), vec![0, 1]);
        assert_eq!(refs(20.0), vec![0, 2]);
        // Too few distinct rotations: topped up with the best of the rest.
        let all: Vec<usize> = diverse_hits(&model, &[1.0, 0.0], 3, &centre, 120.0)
            .unwrap()
            .iter()
            .map(|h| h.reference)
            .collect();
        assert_eq!(all, vec![0, 1, 2]);
    }

    #[test]
    fn a_candidate_that_adds_a_sliver_repeats_the_judged_one() {
        let judged: Vec<bool> = (0..100).map(|i| i < 50).collect();
        let with_sliver: Vec<bool> = (0..100).map(|i| i < 55).collect();
        let neighbour: Vec<bool> = (0..100).map(|i| (40..90).contains(&i)).collect();
        assert!(mask_iou(&judged, &with_sliver) >= REPEAT_IOU);
        assert!(mask_iou(&judged, &neighbour) < REPEAT_IOU);
        assert_eq!(mask_iou(&[false; 4], &[false; 4]), 0.0);
        // The repeat starts from the caller's prior and the judged candidate's best poses.
        let at = |x: f32, source| Refined {
            camera_from_object: Iso3::translation(x, 0.0, 0.5),
            source,
            score: Default::default(),
            icp_fitness: 0.0,
        };
        let refined: Vec<Refined> = (0..5).map(|i| at(i as f32, Source::Rpm)).collect();
        let prior = Hypothesis {
            camera_from_object: Iso3::translation(9.0, 0.0, 0.5),
            source: Source::Prior,
        };
        let seeds = top_poses(&refined, &[prior]);
        let xs: Vec<f32> = seeds
            .iter()
            .map(|h| h.camera_from_object.translation.x)
            .collect();
        assert_eq!(xs, vec![9.0, 0.0, 1.0, 2.0]);
    }
}
