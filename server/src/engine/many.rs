//! One request for several objects in one frame: priors are tracked first, the frame's
//! segmentation and features are computed once for the objects that need the full pipeline,
//! the objects are handled in parallel, and two answers that claim the same pixels (those their
//! poses explain) are settled: the more confident keeps them and the other object is decided
//! again without them, when its own segment lies mostly inside them.

use std::time::Instant;

use rayon::prelude::*;

use crate::engine::confidence::{confidence_cues, found_floor, pose_confidence, ConfidenceCues};
use crate::engine::contract::{CancelFlag, StageTiming, Track};
use crate::engine::model::ObjectModel;
use crate::engine::nets::Networks;
use crate::engine::query::{
    detect, mostly_inside, redetected, track_prior, FrameAnalysis, QueryConfig, QueryInputs,
    QueryOutcome,
};
use crate::engine::track::claimed_pixels;
use crate::error::Result;
use crate::frame::RgbdFrame;
use crate::math::Iso3;
use crate::vision::segment::Segmentor;

/// Two answers claim the same pixels when more than this share of the smaller mask is in both.
const OVERLAP_SHARE: f32 = 0.5;

/// One object of a request.
#[derive(Clone, Copy)]
pub struct ObjectQuery<'a> {
    /// Its model.
    pub model: &'a ObjectModel,
    /// Its query settings (presence threshold included).
    pub config: QueryConfig,
    /// A pose expected to be close (metres), tracked first.
    pub prior: Option<&'a Iso3>,
}

/// What every object of the request runs against.
#[derive(Clone, Copy)]
struct Shared<'a> {
    frame: &'a RgbdFrame,
    segmentor: &'a dyn Segmentor,
    nets: &'a dyn Networks,
    cancel: &'a CancelFlag,
}

/// The frame's segmentation and features, computed once; its time goes to the `segment` stage
/// of every object that used it.
struct Analysis {
    frame: FrameAnalysis,
    ms: f64,
}

impl Analysis {
    fn of(s: &Shared<'_>) -> Result<Self> {
        let started = Instant::now();
        let frame = FrameAnalysis::of(s.frame, s.segmentor)?;
        Ok(Self {
            frame,
            ms: started.elapsed().as_secs_f64() * 1e3,
        })
    }
}

/// Answers every object of `objects` in `frame`, in order; see the module docs.
pub fn query_many(
    objects: &[ObjectQuery<'_>],
    frame: &RgbdFrame,
    segmentor: &dyn Segmentor,
    nets: &dyn Networks,
    cancel: &CancelFlag,
) -> Result<Vec<QueryOutcome>> {
    let s = Shared {
        frame,
        segmentor,
        nets,
        cancel,
    };
    let tracked: Vec<Option<QueryOutcome>> = objects
        .par_iter()
        .map(|o| match o.prior {
            Some(p) => track_prior(o.model, frame, &o.config, p),
            None => Ok(None),
        })
        .collect::<Result<_>>()?;
    cancel.check("tracking")?;
    let mut analysis = None;
    if tracked.iter().any(Option::is_none) {
        analysis = Some(Analysis::of(&s)?);
    }
    let mut outs: Vec<QueryOutcome> = objects
        .par_iter()
        .zip(tracked)
        .map(|(o, t)| match t {
            Some(t) => Ok(t),
            None => full(&s, o, analysis.as_ref(), None),
        })
        .collect::<Result<_>>()?;
    if outs
        .iter()
        .filter(|o| o.camera_from_object.is_some())
        .count()
        < 2
    {
        return Ok(outs);
    }
    let (fits, claims): (Vec<f32>, Vec<Option<Vec<bool>>>) = objects
        .par_iter()
        .zip(&outs)
        .map(|(o, out)| Ok((answer_confidence(o.model, out), claim(o.model, frame, out)?)))
        .collect::<Result<Vec<_>>>()?
        .into_iter()
        .unzip();
    let losers: Vec<(usize, Vec<bool>)> = overlap_losers(&claims, &fits)
        .into_iter()
        .filter(|(i, excluded)| decided_again_differs(&outs[*i], excluded))
        .collect();
    if losers.is_empty() {
        return Ok(outs);
    }
    if analysis.is_none() {
        analysis = Some(Analysis::of(&s)?);
    }
    let redone: Vec<(usize, QueryOutcome)> = losers
        .par_iter()
        .map(|(i, excluded)| {
            let o = ObjectQuery {
                prior: None,
                ..objects[*i]
            };
            let mut out = full(&s, &o, analysis.as_ref(), Some(excluded))?;
            if objects[*i].prior.is_some() {
                out = redetected(out);
            }
            Ok((*i, out))
        })
        .collect::<Result<_>>()?;
    for (i, out) in redone {
        tracing::debug!(
            object = i,
            "answer re-decided without another object's pixels"
        );
        outs[i] = out;
    }
    Ok(outs)
}

/// Whether deciding `out` again without `excluded` pixels can change it. The full pipeline
/// leaves out only candidates mostly inside them: when its winner is not one of those, the
/// same winner would be judged best again, at the full cost of a query. A tracked answer never
/// went through the pipeline, so it is always decided again.
fn decided_again_differs(out: &QueryOutcome, excluded: &[bool]) -> bool {
    out.track == Track::Tracking
        || out
            .mask
            .as_deref()
            .is_none_or(|m| mostly_inside(m, excluded))
}

/// The full pipeline for one object, on the shared analysis, without `excluded` pixels.
fn full(
    s: &Shared<'_>,
    o: &ObjectQuery<'_>,
    analysis: Option<&Analysis>,
    excluded: Option<&[bool]>,
) -> Result<QueryOutcome> {
    let inputs = QueryInputs {
        prior: o.prior,
        given_mask: None,
        analysis: analysis.map(|a| &a.frame),
        excluded,
    };
    let mut out = detect(
        o.model,
        s.frame,
        s.segmentor,
        s.nets,
        &o.config,
        &inputs,
        s.cancel,
    )?;
    if let Some(a) = analysis {
        add_stage(&mut out.timings, "segment", a.ms);
    }
    if o.config.min_confidence.is_none() {
        let cues = answer_cues(o.model, &out);
        let confidence = cues.as_ref().map_or(0.0, pose_confidence);
        let floor = cues.as_ref().map_or(o.config.min_found_confidence, |c| {
            found_floor(c, o.config.min_found_confidence)
        });
        out = confidence_floor(out, confidence, floor);
    }
    if o.prior.is_some() {
        out = redetected(out);
    }
    Ok(out)
}

/// The engine's own presence test is the pose's: a found answer whose `confidence` is below
/// `floor` ([`found_floor`]) is more often a look-alike or a wrong pose than the object, and
/// becomes "not present" (its pose, pixels and candidates dropped, its timings kept).
fn confidence_floor(out: QueryOutcome, confidence: f32, floor: f32) -> QueryOutcome {
    if out.camera_from_object.is_none() || confidence >= floor {
        return out;
    }
    tracing::debug!(confidence, "answer below the found confidence: not present");
    QueryOutcome {
        camera_from_object: None,
        pose_score: 0.0,
        mask: None,
        winner: None,
        candidates: Vec::new(),
        turn_rival: 0.0,
        ..out
    }
}

/// Adds `ms` to `stage` (first in the list when new: the shared work ran first).
fn add_stage(timings: &mut Vec<StageTiming>, stage: &'static str, ms: f64) {
    match timings.iter_mut().find(|t| t.stage == stage) {
        Some(t) => t.ms += ms,
        None => timings.insert(0, StageTiming { stage, ms }),
    }
}

/// Whether two masks claim the same pixels (see [`OVERLAP_SHARE`]).
fn overlapping(a: &[bool], b: &[bool]) -> bool {
    let (mut both, mut na, mut nb) = (0usize, 0usize, 0usize);
    for (&x, &y) in a.iter().zip(b) {
        na += x as usize;
        nb += y as usize;
        both += (x && y) as usize;
    }
    let smaller = na.min(nb);
    smaller > 0 && both as f32 > OVERLAP_SHARE * smaller as f32
}

/// The confidence the contract will report for `out` ([`pose_confidence`]): the probability
/// that the pose is right, which reads the segment's match and the pose's margin beside the
/// fit, so a wrong answer that happens to fit a neighbour's pixels does not take them from that
/// neighbour's right one.
fn answer_confidence(model: &ObjectModel, out: &QueryOutcome) -> f32 {
    answer_cues(model, out).map_or(0.0, |c| pose_confidence(&c))
}

/// The confidence cues of `out` against `model`; `None` when it found nothing.
fn answer_cues(model: &ObjectModel, out: &QueryOutcome) -> Option<ConfidenceCues> {
    confidence_cues(
        out,
        &model.canonical.points_in_object,
        model.diameter_m,
        model.adapted.present_threshold,
    )
}

/// The pixels `out`'s pose explains ([`claimed_pixels`]); `None` when it found nothing.
fn claim(model: &ObjectModel, frame: &RgbdFrame, out: &QueryOutcome) -> Result<Option<Vec<bool>>> {
    let Some(pose) = &out.camera_from_object else {
        return Ok(None);
    };
    let canonical = model.canonical_index()?;
    Ok(claimed_pixels(model, frame, &canonical, pose))
}

/// The answers that lose a pixel dispute to a more confident one (`claims` and `fits`, one
/// per answer), each with the union of the winners' claims it must avoid.
fn overlap_losers(claims: &[Option<Vec<bool>>], fits: &[f32]) -> Vec<(usize, Vec<bool>)> {
    let mut losers: Vec<(usize, Vec<bool>)> = Vec::new();
    for i in 0..claims.len() {
        for j in i + 1..claims.len() {
            let (Some(a), Some(b)) = (&claims[i], &claims[j]) else {
                continue;
            };
            if !overlapping(a, b) {
                continue;
            }
            let (winner, loser) = if fits[i] >= fits[j] { (i, j) } else { (j, i) };
            tracing::debug!(winner, loser, "two answers claim the same pixels");
            let winner_mask = claims[winner].as_deref().unwrap_or_default();
            match losers.iter_mut().find(|(k, _)| *k == loser) {
                Some((_, excluded)) => {
                    for (e, &w) in excluded.iter_mut().zip(winner_mask) {
                        *e |= w;
                    }
                }
                None => losers.push((loser, winner_mask.to_vec())),
            }
        }
    }
    losers
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::confidence::MIN_FOUND_CONFIDENCE;

    #[test]
    fn the_less_confident_of_two_answers_on_the_same_pixels_is_decided_again() {
        let a = vec![true, true, true, false, false, false];
        let b = vec![false, true, true, true, false, false];
        let c = vec![false, false, false, false, true, true];
        let claims = [Some(a.clone()), Some(b), Some(c)];
        let losers = overlap_losers(&claims, &[0.5, 0.8, 0.1]);
        assert_eq!(
            losers,
            vec![(0, vec![false, true, true, true, false, false])]
        );
        // Touching is not claiming: one shared pixel of three is under half.
        let d = vec![false, false, true, true, true, false];
        assert!(!overlapping(&a, &d));
        assert!(overlap_losers(&[None, Some(a)], &[0.9, 0.1]).is_empty());
    }

    #[test]
    fn an_answer_below_the_found_confidence_is_not_present() {
        let found = QueryOutcome {
            camera_from_object: Some(Iso3::identity()),
            segment_confidence: 0.9,
            conf_seg: 1.2,
            pose_score: 0.4,
            mask: Some(vec![true; 4]),
            winner: None,
            timings: vec![StageTiming {
                stage: "rpm",
                ms: 2.0,
            }],
            candidates: Vec::new(),
            track: Default::default(),
            turn_rival: 0.0,
        };
        let floor = MIN_FOUND_CONFIDENCE;
        let kept = confidence_floor(found.clone(), floor, floor);
        assert!(kept.camera_from_object.is_some() && kept.mask.is_some());
        assert!(confidence_floor(found.clone(), 0.0, 0.0)
            .camera_from_object
            .is_some());
        let dropped = confidence_floor(found, 0.5 * floor, floor);
        assert!(dropped.camera_from_object.is_none() && dropped.mask.is_none());
        assert_eq!(
            (dropped.segment_confidence, dropped.timings.len()),
            (0.9, 1)
        );
    }

    #[test]
    fn a_loser_whose_own_pixels_stay_is_not_decided_again() {
        let answer = |mask: Vec<bool>, track| QueryOutcome {
            camera_from_object: Some(Iso3::identity()),
            segment_confidence: 0.9,
            conf_seg: 1.0,
            pose_score: 0.5,
            mask: Some(mask),
            winner: None,
            timings: Vec::new(),
            candidates: Vec::new(),
            track,
            turn_rival: 0.0,
        };
        let excluded = vec![true, true, false, false];
        let own = answer(vec![false, true, true, true], Track::Unspecified);
        assert!(!decided_again_differs(&own, &excluded));
        let inside = answer(vec![true, true, true, false], Track::Unspecified);
        assert!(decided_again_differs(&inside, &excluded));
        let tracked = answer(vec![false, true, true, true], Track::Tracking);
        assert!(decided_again_differs(&tracked, &excluded));
    }

    #[test]
    fn shared_work_is_booked_before_the_object_stages() {
        let mut t = vec![StageTiming {
            stage: "rpm",
            ms: 2.0,
        }];
        add_stage(&mut t, "segment", 5.0);
        add_stage(&mut t, "segment", 1.0);
        assert_eq!(t[0].stage, "segment");
        assert_eq!(t[0].ms, 6.0);
    }
}
