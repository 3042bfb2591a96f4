//! Cues that tell a right pose from a wrong one, read off a finished query: how well the target
//! segment matched r*, how well the winning pose explains the depth, the silhouette and the
//! colours, and whether a clearly different pose explains them almost as well (an ambiguity:
//! a printed can turned about its axis fits the geometry just as well).
//!
//! [`pose_confidence`] turns them into the reported confidence.

use crate::engine::query::QueryOutcome;
use crate::math::{Iso3, Point3};

/// Canonical points used to compare two poses (evenly strided).
const COMPARE_POINTS: usize = 200;
/// Two poses whose mean point distance is below this share of d̂ are "the same" answer.
const SAME_POSE_DIAMETERS: f32 = 0.1;

/// The cues of one answered query.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ConfidenceCues {
    /// The target segment's score against r*.
    pub segment_cosine: f32,
    /// Best over second-best segment score (capped by the identification).
    pub conf_seg: f32,
    /// Render-and-compare score of the winner.
    pub pose_score: f32,
    /// The winner's depth agreement.
    pub depth_agreement: f32,
    /// The winner's silhouette IoU with the target segment.
    pub silhouette_iou: f32,
    /// The winner's colour agreement.
    pub appearance: f32,
    /// Best score among hypotheses that ended at a different pose (0 when none did).
    pub rival_score: f32,
    /// Share of the refined hypotheses that ended at the winner's pose.
    pub support: f32,
    /// Share of the winner's rendered pixels that the observed depth confirms.
    pub confirmed_share: f32,
    /// Share of the winner's rendered pixels hidden by something in front.
    pub occluded_share: f32,
    /// The polish's best clearly turned basin over the winner's score
    /// ([`QueryOutcome::turn_rival`]): near 1 when a wrong roll or flip fits almost as well.
    pub turn_rival: f32,
    /// The segment's score above the object's own presence threshold (set at registration
    /// from its references): the segment cue on a scale shared by every object.
    pub segment_margin: f32,
}

/// Names of [`ConfidenceCues::row`]'s columns, in order: the header of the evaluation's
/// `answers.csv`, from which the confidence model is trained.
pub const CUE_COLUMNS: [&str; 12] = [
    "segment_cosine",
    "conf_seg",
    "pose_score",
    "depth_agreement",
    "silhouette_iou",
    "appearance",
    "rival_score",
    "support",
    "confirmed_share",
    "occluded_share",
    "turn_rival",
    "segment_margin",
];

impl ConfidenceCues {
    /// The cues as one row, in [`CUE_COLUMNS`] order.
    pub fn row(&self) -> [f32; 12] {
        [
            self.segment_cosine,
            self.conf_seg,
            self.pose_score,
            self.depth_agreement,
            self.silhouette_iou,
            self.appearance,
            self.rival_score,
            self.support,
            self.confirmed_share,
            self.occluded_share,
            self.turn_rival,
            self.segment_margin,
        ]
    }
}

/// Mean distance (m) between `points` moved by `a` and by `b`.
fn mean_point_distance_m(points: &[Point3], a: &Iso3, b: &Iso3) -> f32 {
    if points.is_empty() {
        return 0.0;
    }
    let sum: f32 = points.iter().map(|p| (a * p - b * p).norm()).sum();
    sum / points.len() as f32
}

/// Cues of `out`, comparing its candidates on `points_in_object` (the canonical cloud) with
/// object diameter `diameter_m`, its segment score against the object's `present_threshold`;
/// `None` when the query has no pose.
pub fn confidence_cues(
    out: &QueryOutcome,
    points_in_object: &[Point3],
    diameter_m: f32,
    present_threshold: f32,
) -> Option<ConfidenceCues> {
    let winner = out.candidates.first()?;
    let stride = (points_in_object.len() / COMPARE_POINTS).max(1);
    let sample: Vec<Point3> = points_in_object.iter().step_by(stride).copied().collect();
    let same_m = SAME_POSE_DIAMETERS * diameter_m;
    let mut rival_score = 0.0f32;
    let mut same = 0usize;
    for c in &out.candidates {
        let d = mean_point_distance_m(&sample, &winner.camera_from_object, &c.camera_from_object);
        if d < same_m {
            same += 1;
        } else {
            rival_score = rival_score.max(c.score.score);
        }
    }
    let w = &winner.score;
    let rendered = (w.consistent + w.violations + w.occluded).max(1) as f32;
    Some(ConfidenceCues {
        segment_cosine: out.segment_confidence,
        conf_seg: out.conf_seg,
        pose_score: winner.score.score,
        depth_agreement: winner.score.depth_agreement,
        silhouette_iou: winner.score.silhouette_iou,
        appearance: winner.score.appearance,
        rival_score,
        support: same as f32 / out.candidates.len() as f32,
        confirmed_share: winner.score.consistent as f32 / rendered,
        occluded_share: winner.score.occluded as f32 / rendered,
        turn_rival: out.turn_rival,
        segment_margin: out.segment_confidence - present_threshold,
    })
}

/// Weights of the cues ([`CUE_COLUMNS`] order) in [`pose_confidence`]'s logistic regression,
/// fitted by `models/train_confidence.py` on generated scenes (`models/answer_confidence.json`).
const CONFIDENCE_WEIGHTS: [f32; 12] = [
    0.585848, 0.00366791, -1.26288, 5.48898, 7.23845, 6.70324, -5.92927, 1.15267, 0.862516,
    1.58451, -2.0862, 2.64754,
];

/// The bias of [`pose_confidence`]'s logistic regression.
const CONFIDENCE_BIAS: f32 = -12.5105;

/// Below this confidence a found answer is reported not present, when the engine's own
/// presence test applies: the level that keeps 95 % of the training scenes' right answers whose
/// segment reached the object's presence threshold (a pose more likely wrong than not is no
/// better for a robot than no pose).
pub const MIN_FOUND_CONFIDENCE: f32 = 0.3047;

/// The floor instead of [`MIN_FOUND_CONFIDENCE`] for an answer whose segment scored below the
/// object's presence threshold: found only when the pose is more likely right than wrong.
const MIN_FOUND_CONFIDENCE_BELOW_THRESHOLD: f32 = 0.5;

/// The found-confidence floor of an answer with `cues` under `floor` (the configured
/// [`MIN_FOUND_CONFIDENCE`]; 0 turns both off): stricter when its segment is below the threshold.
pub fn found_floor(cues: &ConfidenceCues, floor: f32) -> f32 {
    if floor > 0.0 && cues.segment_margin < 0.0 {
        floor.max(MIN_FOUND_CONFIDENCE_BELOW_THRESHOLD)
    } else {
        floor
    }
}

/// The reported confidence, in (0, 1): the probability that the pose is right (ADD-0.1d), from
/// a logistic regression on the cues trained on generated scenes where the object was present
/// and where it was not, so a wrong answer on a look-alike reads low as well as a poor fit.
pub fn pose_confidence(cues: &ConfidenceCues) -> f32 {
    let z = cues
        .row()
        .iter()
        .zip(CONFIDENCE_WEIGHTS)
        .fold(CONFIDENCE_BIAS, |z, (c, w)| z + c * w);
    1.0 / (1.0 + (-z).exp())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::refine::{Refined, Source};
    use crate::engine::score::PoseScore;
    use crate::math::Vec3;
    use nalgebra::{Translation3, UnitQuaternion};

    fn refined(score: f32, yaw_rad: f32) -> Refined {
        Refined {
            camera_from_object: Iso3::from_parts(
                Translation3::new(0.0, 0.0, 0.5),
                UnitQuaternion::from_axis_angle(&Vec3::z_axis(), yaw_rad),
            ),
            source: Source::Rpm,
            score: PoseScore {
                score,
                ..PoseScore::default()
            },
            icp_fitness: 0.0,
        }
    }

    fn outcome(candidates: Vec<Refined>) -> QueryOutcome {
        QueryOutcome {
            camera_from_object: candidates.first().map(|c| c.camera_from_object),
            segment_confidence: 0.9,
            conf_seg: 2.0,
            pose_score: candidates.first().map_or(0.0, |c| c.score.score),
            mask: None,
            winner: None,
            timings: Vec::new(),
            candidates,
            track: crate::engine::contract::Track::Unspecified,
            turn_rival: 0.0,
        }
    }

    #[test]
    fn a_clearly_different_pose_that_scores_almost_as_well_lowers_the_confidence() {
        // An elongated object: turning it half about z moves its points far.
        let points: Vec<Point3> = (0..50)
            .map(|i| Point3::new(i as f32 * 0.004 - 0.1, 0.01, 0.0))
            .collect();
        let d = 0.2;
        let alone = outcome(vec![refined(0.8, 0.0), refined(0.7, 0.01)]);
        let cues = confidence_cues(&alone, &points, d, 0.5).unwrap();
        assert_eq!((cues.rival_score, cues.support), (0.0, 1.0));
        let ambiguous = outcome(vec![
            refined(0.8, 0.0),
            refined(0.7, 0.01),
            refined(0.75, std::f32::consts::PI),
        ]);
        let amb = confidence_cues(&ambiguous, &points, d, 0.5).unwrap();
        assert_eq!(amb.rival_score, 0.75);
        assert!((amb.support - 2.0 / 3.0).abs() < 1e-6);
        assert!(pose_confidence(&amb) < pose_confidence(&cues));
        assert!(pose_confidence(&cues) <= 1.0);
        assert!(confidence_cues(&outcome(Vec::new()), &points, d, 0.5).is_none());
    }

    #[test]
    fn a_segment_below_its_threshold_needs_a_pose_more_likely_right_than_wrong() {
        let above = ConfidenceCues {
            segment_margin: 0.01,
            ..ConfidenceCues::default()
        };
        let below = ConfidenceCues {
            segment_margin: -0.01,
            ..ConfidenceCues::default()
        };
        assert_eq!(
            found_floor(&above, MIN_FOUND_CONFIDENCE),
            MIN_FOUND_CONFIDENCE
        );
        assert_eq!(
            found_floor(&below, MIN_FOUND_CONFIDENCE),
            MIN_FOUND_CONFIDENCE_BELOW_THRESHOLD
        );
        // A floor turned off (as the training rows are collected) stays off.
        assert_eq!(found_floor(&below, 0.0), 0.0);
    }

    /// The constants are the ones `models/train_confidence.py` fitted, and give its outputs.
    #[test]
    fn the_confidence_is_the_trained_regression() {
        let record: serde_json::Value =
            serde_json::from_str(include_str!("../../../models/answer_confidence.json")).unwrap();
        let floats = |v: &serde_json::Value| -> Vec<f32> {
            v.as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap() as f32)
                .collect()
        };
        let close = |a: f32, b: f32, tol: f32| (a - b).abs() <= tol * b.abs().max(1.0);
        for (k, w) in floats(&record["weights"]).iter().enumerate() {
            assert!(close(CONFIDENCE_WEIGHTS[k], *w, 1e-4), "weight {k}");
        }
        assert!(close(
            CONFIDENCE_BIAS,
            record["bias"].as_f64().unwrap() as f32,
            1e-4
        ));
        let floor = record["min_found_confidence"].as_f64().unwrap() as f32;
        assert!(close(MIN_FOUND_CONFIDENCE, floor, 1e-3));
        let below = record["recipe"]["below_threshold_floor"].as_f64().unwrap() as f32;
        assert_eq!(MIN_FOUND_CONFIDENCE_BELOW_THRESHOLD, below);
        let golden = &record["golden"];
        let want = floats(&golden["confidence"]);
        for (row, want) in golden["cues"].as_array().unwrap().iter().zip(want) {
            let c = floats(row);
            let cues = ConfidenceCues {
                segment_cosine: c[0],
                conf_seg: c[1],
                pose_score: c[2],
                depth_agreement: c[3],
                silhouette_iou: c[4],
                appearance: c[5],
                rival_score: c[6],
                support: c[7],
                confirmed_share: c[8],
                occluded_share: c[9],
                turn_rival: c[10],
                segment_margin: c[11],
            };
            assert_eq!(cues.row().to_vec(), c);
            assert!((pose_confidence(&cues) - want).abs() < 1e-3, "{c:?}");
        }
    }
}
