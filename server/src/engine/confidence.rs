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
/// object diameter `diameter_m`; `None` when the query has no pose.
pub fn confidence_cues(
    out: &QueryOutcome,
    points_in_object: &[Point3],
    diameter_m: f32,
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
    Some(ConfidenceCues {
        segment_cosine: out.segment_confidence,
        conf_seg: out.conf_seg,
        pose_score: winner.score.score,
        depth_agreement: winner.score.depth_agreement,
        silhouette_iou: winner.score.silhouette_iou,
        appearance: winner.score.appearance,
        rival_score,
        support: same as f32 / out.candidates.len() as f32,
    })
}

/// The reported confidence: geometric mean of the segment cosine and the pose's
/// render-and-compare score, so a pose is only confident when both agree.
pub fn pose_confidence(cues: &ConfidenceCues) -> f32 {
    (cues.segment_cosine.max(0.0) * cues.pose_score.max(0.0)).sqrt()
}
