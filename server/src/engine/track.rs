//! Tracking: a prior pose (a stream's previous answer, or the caller's) refined against the
//! depth around the object's projection, without segmentation, retrieval or global
//! registration. The fit of the refined pose decides whether the prior is still followed;
//! the query falls back to the full pipeline when it is not.
//!
//! Metres inside, like the rest of the query stage.

use crate::engine::finish::{finish, Polish, SCORE_MAX_STRIDE};
use crate::engine::model::ObjectModel;
use crate::engine::refine::{icp_fine, icp_refine, Refined, ScoringContext, Source};
use crate::engine::rpm::{local_cloud, prepare_local};
use crate::engine::score::{depth_tolerance_m, PoseScore};
use crate::error::{Error, Result};
use crate::frame::RgbdFrame;
use crate::geometry::cloud::PointCloud;
use crate::geometry::kdtree::KdTree;
use crate::geometry::pipeline::{PipelineParams, PreparedCloud};
use crate::math::{Iso3, Point3, Real};
use crate::units::m_from_mm;

/// How far the object may have moved since the prior, as a share of d̂: observed points this
/// far outside its bounding sphere under the prior are left out.
const MOTION_SHARE: Real = 0.2;

/// Smallest silhouette IoU of the refined pose with the pixels it explains: a look-alike
/// neighbour fits the depth but not the outline.
const MIN_TRACK_SILHOUETTE_IOU: f32 = 0.8;

/// Smallest depth agreement of the refined pose: below it the camera sees through the posed
/// surface (the object was taken away or moved off its prior).
const MIN_TRACK_DEPTH_AGREEMENT: f32 = 0.8;

/// Smallest share of the posed model's rendered pixels that the observed depth confirms: below
/// it too little of the object is seen (occluded, or out of view) to vouch for the pose.
const MIN_CONFIRMED_SHARE: f32 = 0.4;

/// Largest move of the refined pose from the prior (share of d̂): ICP that slid farther has
/// locked on to something else.
const MAX_TRACK_STEP_SHARE: Real = 0.25;

/// The observed points are downsampled this many times coarser than the registration voxel
/// (about half as many points): enough to hold a pose that is already close, at half the ICP
/// cost.
const TRACK_VOXEL_FACTOR: Real = 1.5;

/// A prior that still fits the frame.
#[derive(Debug, Clone)]
pub struct Tracked {
    /// The refined pose with its score (source [`Source::Prior`]).
    pub refined: Refined,
    /// The frame pixels the posed canonical cloud explains (full resolution).
    pub mask: Vec<bool>,
}

/// The canonical cloud's bounding sphere in the object frame: the box centre and the largest
/// distance from it.
fn bounding_sphere(points: &[Point3]) -> (Point3, Real) {
    let mut lo = Point3::new(Real::MAX, Real::MAX, Real::MAX);
    let mut hi = Point3::new(Real::MIN, Real::MIN, Real::MIN);
    for p in points {
        lo = lo.inf(p);
        hi = hi.sup(p);
    }
    let centre = nalgebra::center(&lo, &hi);
    let radius = points
        .iter()
        .map(|p| (p - centre).norm())
        .fold(0.0, Real::max);
    (centre, radius)
}

/// Pixels whose observed point lies within `radius_m` of `centre` (camera frame): the window
/// the object can be in, found from its projected box.
fn pixels_near(frame: &RgbdFrame, centre: &Point3, radius_m: Real) -> Option<Vec<bool>> {
    let k = &frame.intrinsics;
    let (u, v) = k.project(centre)?;
    let near_z = (centre.z - radius_m).max(0.05) as f64;
    let half_px = k.fx.max(k.fy) * radius_m as f64 / near_z;
    let (w, h) = (frame.width(), frame.height());
    let clamp = |x: f64, n: u32| x.clamp(0.0, n as f64) as u32;
    let (x0, x1) = (clamp(u - half_px, w), clamp(u + half_px + 1.0, w));
    let (y0, y1) = (clamp(v - half_px, h), clamp(v + half_px + 1.0, h));
    if x0 >= x1 || y0 >= y1 {
        return None;
    }
    let mut mask = vec![false; w as usize * h as usize];
    let r2 = radius_m * radius_m;
    for y in y0..y1 {
        for x in x0..x1 {
            let z = m_from_mm(frame.depth_mm.at(x, y));
            if z <= 0.0 {
                continue;
            }
            let p = k.back_project(x as f64, y as f64, z as f64);
            if (p - centre).norm_squared() <= r2 {
                mask[(y * w + x) as usize] = true;
            }
        }
    }
    Some(mask)
}

/// The pixels of `near` whose observed point lies within the depth tolerance of the canonical
/// cloud posed at `camera_from_object`.
fn explained_pixels(
    frame: &RgbdFrame,
    near: &[bool],
    canonical: &PreparedCloud,
    camera_from_object: &Iso3,
    tolerance_m: Real,
) -> Vec<bool> {
    let (w, h) = (frame.width(), frame.height());
    let object_from_camera = camera_from_object.inverse();
    let explains = |x: u32, y: u32| {
        let z = m_from_mm(frame.depth_mm.at(x, y));
        let p = frame.intrinsics.back_project(x as f64, y as f64, z as f64);
        let max_d2 = tolerance_m * tolerance_m;
        canonical
            .tree
            .nearest_within(&(object_from_camera * p), max_d2, None)
            .is_some()
    };
    // One lookup per 2×2 block of near pixels, which the whole block shares.
    let mut out = vec![false; near.len()];
    for y0 in (0..h).step_by(2) {
        for x0 in (0..w).step_by(2) {
            let block = [(x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1)];
            let inside = |&(x, y): &(u32, u32)| x < w && y < h && near[(y * w + x) as usize];
            let Some(&(x, y)) = block.iter().find(|p| inside(p)) else {
                continue;
            };
            if explains(x, y) {
                for p in block.iter().filter(|p| inside(p)) {
                    out[(p.1 * w + p.0) as usize] = true;
                }
            }
        }
    }
    out
}

/// The frame pixels the canonical cloud posed at `camera_from_object` explains: observed
/// points within the depth tolerance of its surface. What an answer claims of the frame, so two
/// objects of one request are compared on the pixels their poses explain, not on their segments
/// (a segment can hold a neighbour that the pose does not fit).
pub fn claimed_pixels(
    model: &ObjectModel,
    frame: &RgbdFrame,
    canonical: &PreparedCloud,
    camera_from_object: &Iso3,
) -> Option<Vec<bool>> {
    let (centre_in_object, radius_m) = bounding_sphere(&canonical.cloud.points);
    let tolerance = depth_tolerance_m(model.diameter_m);
    let near = pixels_near(
        frame,
        &(camera_from_object * centre_in_object),
        radius_m + tolerance,
    )?;
    Some(explained_pixels(
        frame,
        &near,
        canonical,
        camera_from_object,
        tolerance,
    ))
}

/// A pose the tracker judged: the pose, its fine ICP fitness, the pixels it explains, its score.
type Judged = (Iso3, f64, Vec<bool>, PoseScore);

/// `judged` after the answer's last step ([`finish`]): the polish and the colour settle turn a
/// prior that the geometry still fits but the print does not (a quarter turn, a drifted roll)
/// back to where the print agrees; the pixels and the score follow a pose that moved.
fn finished(
    model: &ObjectModel,
    frame: &RgbdFrame,
    near: &[bool],
    canonical: &PreparedCloud,
    local: &PreparedCloud,
    params: &PipelineParams,
    judged: Judged,
) -> Result<Judged> {
    let (pose, icp_fitness, mask, score) = judged;
    let d = model.diameter_m;
    let voxel = model.canonical.voxel_m;
    let mut refined = [Refined {
        camera_from_object: pose,
        source: Source::Prior,
        score,
        icp_fitness,
    }];
    let on_object = match points_on(local, canonical, &pose, depth_tolerance_m(d)) {
        Ok(points) => points,
        // Too little of the frame lies on the posed model to finish it: the gates judge the
        // pose as it is (and drop it).
        Err(Error::InvalidInput { .. }) => return Ok((pose, icp_fitness, mask, score)),
        Err(e) => return Err(e),
    };
    let ctx = ScoringContext::new(frame, &mask, canonical, d, voxel, SCORE_MAX_STRIDE);
    finish(
        model,
        &ctx,
        &on_object,
        params.voxel_m,
        &mut refined,
        Polish::Tracked,
    )?;
    let [r] = refined;
    let p = r.camera_from_object;
    if same_pose(&p, &pose, d) {
        return Ok((p, r.icp_fitness, mask, r.score));
    }
    let mask = explained_pixels(frame, near, canonical, &p, depth_tolerance_m(d));
    let score = ScoringContext::new(frame, &mask, canonical, d, voxel, SCORE_MAX_STRIDE).score(&p);
    Ok((p, r.icp_fitness, mask, score))
}

/// The points of `local` (camera frame) within `tolerance_m` of the canonical cloud posed at
/// `camera_from_object`: the object's own, without the support and neighbours that the
/// tracking window also holds (more than half of its points), which the finish's ICPs would
/// only pay for.
fn points_on(
    local: &PreparedCloud,
    canonical: &PreparedCloud,
    camera_from_object: &Iso3,
    tolerance_m: Real,
) -> Result<PreparedCloud> {
    let object_from_camera = camera_from_object.inverse();
    let max_d2 = tolerance_m * tolerance_m;
    let c = &local.cloud;
    let keep: Vec<usize> = (0..c.points.len())
        .filter(|&i| {
            let p = object_from_camera * c.points[i];
            canonical.tree.nearest_within(&p, max_d2, None).is_some()
        })
        .collect();
    if keep.len() < 10 {
        return Err(Error::invalid(
            "tracked object",
            format!("only {} observed points on the posed model", keep.len()),
        ));
    }
    let cloud = PointCloud {
        points: subset(&c.points, &keep),
        normals: c.normals.as_deref().map(|n| subset(n, &keep)),
        colors: c.colors.as_deref().map(|n| subset(n, &keep)),
    };
    Ok(PreparedCloud {
        tree: KdTree::new(&cloud.points)?,
        cloud,
        features: Vec::new(),
    })
}

/// The items of `v` at the indices `keep`, in order.
fn subset<T: Copy>(v: &[T], keep: &[usize]) -> Vec<T> {
    keep.iter().map(|&i| v[i]).collect()
}

/// Two poses within 1 % of d̂ and 1° of each other: one answer for the tracker.
fn same_pose(a: &Iso3, b: &Iso3, diameter_m: Real) -> bool {
    (a.translation.vector - b.translation.vector).norm() < 0.01 * diameter_m
        && a.rotation.angle_to(&b.rotation) < 1f32.to_radians()
}

/// Refines `prior` against the depth around the object, finishes it like a detected answer
/// when `finish_prior` says so ([`finish`]), and keeps it when the fit holds (see the constants
/// above); `None` when the prior no longer fits the frame.
pub fn track(
    model: &ObjectModel,
    frame: &RgbdFrame,
    canonical: &PreparedCloud,
    params: &PipelineParams,
    prior: &Iso3,
    finish_prior: bool,
) -> Result<Option<Tracked>> {
    let d = model.diameter_m;
    let (centre_in_object, radius_m) = bounding_sphere(&canonical.cloud.points);
    let centre = prior * centre_in_object;
    let Some(near) = pixels_near(frame, &centre, radius_m + MOTION_SHARE * d) else {
        return Ok(None);
    };
    let coarse = PipelineParams::for_voxel(TRACK_VOXEL_FACTOR * params.voxel_m);
    let ready = local_cloud(frame, &near, d).and_then(|(l, _)| prepare_local(&l, &coarse, false));
    let local = match ready {
        Ok(l) => l,
        Err(Error::InvalidInput { .. }) => return Ok(None),
        Err(e) => return Err(e),
    };
    // ICP from the prior slides along the surface of a body of revolution; the fine stages
    // alone cannot follow a large move. Both run, and the better-scoring pose is kept.
    let (wide, fine) = rayon::join(
        || icp_refine(&local, canonical, prior, d, params.voxel_m),
        || icp_fine(&local, canonical, prior, params.voxel_m),
    );
    let tolerance = depth_tolerance_m(d);
    let judge = |(pose, icp_fitness): (Iso3, f64)| {
        let mask = explained_pixels(frame, &near, canonical, &pose, tolerance);
        let ctx = ScoringContext::new(
            frame,
            &mask,
            canonical,
            d,
            model.canonical.voxel_m,
            SCORE_MAX_STRIDE,
        );
        let score = ctx.score(&pose);
        (pose, icp_fitness, mask, score)
    };
    let (wide, fine) = (wide?, fine?);
    let same = same_pose(&wide.0, &fine.0, d);
    let a = judge(wide);
    let (pose, icp_fitness, mask, score) = if same {
        a
    } else {
        let b = judge(fine);
        if b.3.score > a.3.score {
            b
        } else {
            a
        }
    };
    let (pose, icp_fitness, mask, score) = if finish_prior {
        finished(
            model,
            frame,
            &near,
            canonical,
            &local,
            params,
            (pose, icp_fitness, mask, score),
        )?
    } else {
        (pose, icp_fitness, mask, score)
    };
    let step = (pose.translation.vector - prior.translation.vector).norm();
    let rendered = (score.consistent + score.violations + score.occluded).max(1);
    let confirmed_share = score.consistent as f32 / rendered as f32;
    let fits = score.silhouette_iou >= MIN_TRACK_SILHOUETTE_IOU
        && score.depth_agreement >= MIN_TRACK_DEPTH_AGREEMENT
        && confirmed_share >= MIN_CONFIRMED_SHARE
        && step <= MAX_TRACK_STEP_SHARE * d;
    tracing::debug!(
        score = score.score,
        depth_agreement = score.depth_agreement,
        silhouette_iou = score.silhouette_iou,
        appearance = score.appearance,
        step_m = step,
        confirmed_share,
        fits,
        "prior tracked"
    );
    Ok(fits.then_some(Tracked {
        refined: Refined {
            camera_from_object: pose,
            source: Source::Prior,
            score,
            icp_fitness,
        },
        mask,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::model::MODEL_VERSION;
    use crate::engine::rpm::registration_params;
    use crate::engine::testutil::{canonical, frozen_state, pose, scene};
    use crate::math::Vec3;

    fn model() -> ObjectModel {
        let d = 0.15;
        ObjectModel {
            version: MODEL_VERSION,
            diameter_m: d,
            canonical: canonical(registration_params(d, 0).voxel_m),
            references: Vec::new(),
            embedding_dim: 2,
            descriptor_dim: 1,
            adapted: frozen_state(),
            canonical_index: Default::default(),
        }
    }

    fn tracked(model: &ObjectModel, frame: &RgbdFrame, prior: &Iso3) -> Option<Tracked> {
        let canonical = model.canonical_index().unwrap();
        let params = registration_params(model.diameter_m, 0);
        track(model, frame, &canonical, &params, prior, true).unwrap()
    }

    #[test]
    fn a_prior_one_frame_off_is_followed_to_the_true_pose() {
        let m = model();
        let truth = pose(0.3, 0.5, 0.1);
        let (frame, visible) = scene(&truth);
        // The previous frame's pose: 12 mm and 3° away, as a moving camera gives.
        let step = Iso3::new(Vec3::new(0.008, -0.006, 0.007), Vec3::new(0.0, 0.05, 0.02));
        let prior = step * truth;
        let t = tracked(&m, &frame, &prior).expect("the prior still fits");
        let p = t.refined.camera_from_object;
        assert!((p.translation.vector - truth.translation.vector).norm() < 0.003);
        assert!(p.rotation.angle_to(&truth.rotation) < 1.5f32.to_radians());
        let both = t
            .mask
            .iter()
            .zip(&visible)
            .filter(|(a, b)| **a && **b)
            .count();
        let shown = visible.iter().filter(|&&v| v).count();
        assert!(
            both as f32 > 0.8 * shown as f32,
            "mask covers {both} of {shown}"
        );
    }

    #[test]
    fn a_prior_where_the_object_no_longer_is_is_dropped() {
        let m = model();
        let truth = pose(0.3, 0.5, 0.1);
        // The object was taken away: the frame is the wall alone.
        let (empty, _) = scene(&Iso3::translation(0.0, 0.0, -5.0));
        assert!(tracked(&m, &empty, &truth).is_none());
        // The object moved by half its size: the prior's window sees it no more.
        let (moved, _) = scene(&(Iso3::translation(0.2, 0.0, 0.0) * truth));
        assert!(tracked(&m, &moved, &truth).is_none());
        // Behind the camera.
        assert!(tracked(&m, &moved, &Iso3::translation(0.0, 0.0, -1.0)).is_none());
    }

    #[test]
    fn a_pose_claims_the_pixels_it_explains_and_not_its_neighbours() {
        let m = model();
        let canonical = m.canonical_index().unwrap();
        let truth = pose(0.3, 0.5, 0.1);
        let (frame, visible) = scene(&truth);
        let covered = |claim: &[bool]| {
            let both = claim
                .iter()
                .zip(&visible)
                .filter(|(a, b)| **a && **b)
                .count();
            both as f32 / visible.iter().filter(|&&v| v).count() as f32
        };
        let right = claimed_pixels(&m, &frame, &canonical, &truth).unwrap();
        assert!(covered(&right) > 0.8, "{}", covered(&right));
        // The same object posed beside the true one: it sits on the wall, not on the object.
        let beside = Iso3::translation(0.2, 0.0, 0.0) * truth;
        let wrong = claimed_pixels(&m, &frame, &canonical, &beside).unwrap_or_default();
        assert!(covered(&wrong) < 0.05, "{}", covered(&wrong));
    }
}
