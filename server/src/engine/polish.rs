//! Score polishing: a short greedy search over rotations that moves a refined pose to where the
//! render-and-compare score (depth, silhouette and colour) is highest, then a fine ICP.
//!
//! ICP only sees geometry, so on shapes with a symmetry the texture breaks (a printed can
//! turned about its axis, a box turned end for end) it stops wherever it started. The score
//! includes colour agreement, so climbing it recovers the turn that geometry cannot. Only the
//! rotation is searched: translation is what ICP measures well, and the score's optimum in
//! depth is biased by mixed pixels at the silhouette.

use rayon::prelude::*;

use crate::engine::refine::{icp_fine, Refined, ScoringContext};
use crate::error::Result;
use crate::geometry::pipeline::PreparedCloud;
use crate::math::{Iso3, Point3, Real, Vec3};

/// Rotation steps of the search, degrees, coarse to fine.
const STEPS_DEG: [Real; 4] = [16.0, 8.0, 4.0, 2.0];
/// Accepted moves per step size before the step shrinks.
const MOVES_PER_STEP: usize = 4;

/// The 6 neighbours of a pose at one step: ± a turn about each object axis through `centre`
/// (the canonical cloud's centroid, object frame), so the silhouette stays put whatever the
/// object frame's origin.
fn neighbours(pose: &Iso3, centre: &Point3, rot_deg: Real) -> [Iso3; 6] {
    let a = rot_deg.to_radians();
    let mut out = [*pose; 6];
    for axis in 0..3 {
        for (k, sign) in [1.0, -1.0].into_iter().enumerate() {
            out[axis * 2 + k] = turned(pose, centre, &Vec3::ith(axis, 1.0), sign * a);
        }
    }
    out
}

/// Climbs the score over rotations about `centre` from `start`; returns the best pose found with its score
/// (never worse than the start's).
pub fn climb_rotation(ctx: &ScoringContext<'_>, start: &Refined, centre: &Point3) -> Refined {
    let mut best = *start;
    for rot_deg in STEPS_DEG {
        for _ in 0..MOVES_PER_STEP {
            let poses = neighbours(&best.camera_from_object, centre, rot_deg);
            let winner = poses
                .into_iter()
                .zip(ctx.score_all(&poses))
                .max_by(|a, b| a.1.score.total_cmp(&b.1.score));
            match winner {
                Some((pose, score)) if score.score > best.score.score => {
                    best.camera_from_object = pose;
                    best.score = score;
                }
                _ => break,
            }
        }
    }
    best
}

/// Principal axes and centroid of a cloud (object frame): the axes about which a shape is
/// most likely to look the same when turned.
pub fn principal_axes(points: &[Point3]) -> Option<(Point3, [Vec3; 3])> {
    if points.len() < 3 {
        return None;
    }
    let n = points.len() as Real;
    let c = points.iter().fold(Vec3::zeros(), |a, p| a + p.coords) / n;
    let mut cov = crate::math::Mat3::zeros();
    for p in points {
        let d = p.coords - c;
        cov += d * d.transpose();
    }
    let eig = (cov / n).symmetric_eigen();
    let axes = [0, 1, 2].map(|i| eig.eigenvectors.column(i).into_owned());
    Some((Point3::from(c), axes))
}

/// The pose turned by `angle_rad` about `axis` through `centre` (both in the object frame).
fn turned(pose: &Iso3, centre: &Point3, axis: &Vec3, angle_rad: Real) -> Iso3 {
    let r = Iso3::rotation(axis.normalize() * angle_rad);
    let to_centre = Iso3::translation(centre.x, centre.y, centre.z);
    pose * to_centre * r * to_centre.inverse()
}

/// The best-scoring of a pose and its quarter/half turns about the cloud's principal axes:
/// catches the end-for-end flips of boxes and cans that no local search reaches.
fn best_turn(ctx: &ScoringContext<'_>, start: &Refined, axes: &(Point3, [Vec3; 3])) -> Refined {
    let poses: Vec<Iso3> = axes
        .1
        .iter()
        .flat_map(|axis| {
            (1..4).map(move |quarter| {
                turned(
                    &start.camera_from_object,
                    &axes.0,
                    axis,
                    quarter as Real * std::f32::consts::FRAC_PI_2,
                )
            })
        })
        .collect();
    let mut best = *start;
    for (pose, score) in poses.iter().zip(ctx.score_all(&poses)) {
        if score.score > best.score.score {
            best.camera_from_object = *pose;
            best.score = score;
        }
    }
    best
}

/// Polishes the first `top` refined poses (best first on input): rotation climb, fine ICP of
/// the local cloud, re-score; keeps whichever of before/after scores higher, then re-sorts.
pub fn polish_top(
    ctx: &ScoringContext<'_>,
    local: &PreparedCloud,
    voxel_m: Real,
    refined: &mut [Refined],
    top: usize,
) -> Result<()> {
    let n = top.min(refined.len());
    let Some(axes) = principal_axes(&ctx.canonical.cloud.points) else {
        refined.sort_by(|a, b| b.score.score.total_cmp(&a.score.score));
        return Ok(());
    };
    // Each of the top poses is polished on its own: all of them at once, over all cores.
    refined[..n]
        .par_iter_mut()
        .try_for_each(|r| -> Result<()> {
            let turned = best_turn(ctx, r, &axes);
            let climbed = climb_rotation(ctx, &turned, &axes.0);
            if climbed.camera_from_object == r.camera_from_object {
                return Ok(());
            }
            let (pose, icp_fitness) =
                icp_fine(local, ctx.canonical, &climbed.camera_from_object, voxel_m)?;
            let score = ctx.score(&pose);
            if score.score > r.score.score {
                *r = Refined {
                    camera_from_object: pose,
                    source: r.source,
                    score,
                    icp_fitness,
                };
            }
            Ok(())
        })?;
    refined.sort_by(|a, b| b.score.score.total_cmp(&a.score.score));
    Ok(())
}
