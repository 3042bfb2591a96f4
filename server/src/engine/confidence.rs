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

/// The reported confidence, in [0, 1]: the geometric mean of how well the segment matched r*
/// and how well the pose explains the frame, times how far the winner's score stands above the
/// best clearly different pose (its margin), under a square root to keep the spread.
///
/// The form is chosen to rank answers (a correct pose above a wrong one), not to be a
/// calibrated probability: the margin is what separates a right pose from a look-alike that
/// explains the frame almost as well.
pub fn pose_confidence(cues: &ConfidenceCues) -> f32 {
    let agreement = (cues.segment_cosine.max(0.0) * cues.pose_score.max(0.0)).sqrt();
    let margin = (cues.pose_score - cues.rival_score).clamp(0.0, 1.0);
    (agreement * margin).sqrt()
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
        let cues = confidence_cues(&alone, &points, d).unwrap();
        assert_eq!((cues.rival_score, cues.support), (0.0, 1.0));
        let ambiguous = outcome(vec![
            refined(0.8, 0.0),
            refined(0.7, 0.01),
            refined(0.75, std::f32::consts::PI),
        ]);
        let amb = confidence_cues(&ambiguous, &points, d).unwrap();
        assert_eq!(amb.rival_score, 0.75);
        assert!((amb.support - 2.0 / 3.0).abs() < 1e-6);
        assert!(pose_confidence(&amb) < 0.5 * pose_confidence(&cues));
        assert!(pose_confidence(&cues) <= 1.0);
        assert!(confidence_cues(&outcome(Vec::new()), &points, d).is_none());
    }
}
