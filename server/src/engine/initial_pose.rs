//! Initial pose hypotheses from appearance (the paper's Gen6D stage, done here without trained
//! selector/refiner networks):
//!
//! (a) **crop retrieval**: the query's object-centred crop is embedded once and compared with every
//! reference crop embedding stored at several in-plane rolls; the best (reference, roll) pairs give
//! rotations through the virtual cameras of [`crate::engine::crops`];
//! (b) **keypoints**: the query crop, rolled to match a retrieved reference, and that reference's
//! crop share keypoints; both sides are lifted to 3D with their depths (the reference's already at
//! registration, in the object frame), and RANSAC + Kabsch over those 3D–3D matches gives a pose.
//!
//! Metres throughout.

use crate::engine::crops::{virtual_from_camera, CropWindow};
use crate::engine::model::ObjectModel;
use crate::engine::nets::{dot, CropKeypoint, Networks};
use crate::error::Result;
use crate::frame::RgbdFrame;
use crate::geometry::ransac::{ransac, RansacParams, Scoring};
use crate::math::{Iso3, Mat3, Point3, Real};
use crate::units::m_from_mm_f64;

/// Side of every crop (EfficientNet's input; a multiple of 32 for XFeat), pixels.
pub const CROP_SIDE_PX: u32 = 224;
/// Crop extent in diameters: a margin around the object.
pub const CROP_EXTENT_DIAMETERS: Real = 1.25;
/// Keypoints kept per crop.
pub const KEYPOINTS_PER_CROP: usize = 160;

/// The in-plane rolls at which reference crops are embedded: `steps` evenly over a turn.
pub fn roll_angles(steps: usize) -> Vec<Real> {
    (0..steps.max(1))
        .map(|k| k as Real * std::f32::consts::TAU / steps.max(1) as Real)
        .collect()
}

/// The query crop window around an estimated object centre.
pub fn query_window(
    frame: &RgbdFrame,
    center_in_camera: &Point3,
    diameter_m: Real,
    roll_rad: Real,
) -> Result<CropWindow> {
    CropWindow::looking_at(
        &frame.intrinsics,
        center_in_camera,
        CROP_EXTENT_DIAMETERS * diameter_m,
        roll_rad,
        CROP_SIDE_PX,
    )
}

/// One retrieved reference view.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Retrieved {
    /// Index into `model.references`.
    pub reference: usize,
    /// Index into that reference's rolls.
    pub roll: usize,
    /// Cosine of the embeddings.
    pub similarity: f32,
}

/// The best roll of every reference for `query_embedding`, best reference first, at most `top`.
pub fn retrieve(model: &ObjectModel, query_embedding: &[f32], top: usize) -> Vec<Retrieved> {
    let mut best: Vec<Retrieved> = (0..model.references.len())
        .filter_map(|r| {
            (0..model.references[r].crop_rolls_rad.len())
                .map(|k| Retrieved {
                    reference: r,
                    roll: k,
                    similarity: dot(model.embedding(r, k), query_embedding),
                })
                .max_by(|a, b| a.similarity.total_cmp(&b.similarity))
        })
        .collect();
    best.sort_by(|a, b| b.similarity.total_cmp(&a.similarity));
    best.truncate(top);
    best
}

/// The query pose implied by a retrieval: the query crop (roll 0, centred at `center_in_camera`)
/// shows the object as reference `r` shows it at roll `α`, so their virtual rotations agree:
/// `R_q = V_qᵀ · V_{r,α} · R_r`; the translation is the estimated centre.
pub fn pose_from_retrieval(
    model: &ObjectModel,
    hit: &Retrieved,
    center_in_camera: &Point3,
) -> Result<Iso3> {
    let reference = &model.references[hit.reference];
    let alpha = reference.crop_rolls_rad[hit.roll];
    let ref_center = Point3::from(reference.camera_from_object.translation.vector);
    let v_ref = virtual_from_camera(&ref_center, alpha)?;
    let v_query = virtual_from_camera(center_in_camera, 0.0)?;
    let r_ref: Mat3 = reference
        .camera_from_object
        .rotation
        .to_rotation_matrix()
        .into_inner();
    let r_query = v_query.transpose() * v_ref * r_ref;
    let rotation = nalgebra::UnitQuaternion::from_matrix(&r_query);
    Ok(Iso3::from_parts(center_in_camera.coords.into(), rotation))
}

/// Keypoints of a crop lifted to the camera frame with the frame's depth, kept only inside `mask`.
pub fn lift_keypoints(
    keypoints: &[CropKeypoint],
    window: &CropWindow,
    frame: &RgbdFrame,
    mask: Option<&[bool]>,
) -> Vec<(Point3, usize)> {
    let (w, h) = (frame.width() as i64, frame.height() as i64);
    keypoints
        .iter()
        .enumerate()
        .filter_map(|(i, kp)| {
            let (u, v) = window.to_image(kp.x as f64, kp.y as f64)?;
            let (ui, vi) = (u.round() as i64, v.round() as i64);
            if ui < 0 || vi < 0 || ui >= w || vi >= h {
                return None;
            }
            let idx = (vi * w + ui) as usize;
            if mask.is_some_and(|m| !m[idx]) {
                return None;
            }
            let d_mm = frame.depth_mm.data[idx];
            if d_mm <= 0.0 {
                return None;
            }
            Some((frame.intrinsics.back_project(u, v, m_from_mm_f64(d_mm)), i))
        })
        .collect()
}

/// Mutual nearest neighbours by cosine, above `min_cos`: `(query index, reference index)`.
pub fn mutual_matches(query: &[&[f32]], reference: &[&[f32]], min_cos: f32) -> Vec<(usize, usize)> {
    if query.is_empty() || reference.is_empty() {
        return Vec::new();
    }
    let best = |a: &[f32], set: &[&[f32]]| {
        set.iter()
            .enumerate()
            .map(|(j, b)| (j, dot(a, b)))
            .max_by(|x, y| x.1.total_cmp(&y.1))
            .expect("non-empty")
    };
    let back: Vec<usize> = reference.iter().map(|r| best(r, query).0).collect();
    query
        .iter()
        .enumerate()
        .filter_map(|(i, q)| {
            let (j, c) = best(q, reference);
            (c >= min_cos && back[j] == i).then_some((i, j))
        })
        .collect()
}

/// A keypoint-route pose with its support.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KeypointPose {
    /// camera_from_object, metres.
    pub camera_from_object: Iso3,
    /// Matches agreeing with it.
    pub inliers: usize,
    /// Matches tried.
    pub matches: usize,
}

/// Route (b) for one retrieved reference: crop the query rolled by `−α` (so it looks like the
/// reference's unrolled crop), detect, lift, match against the reference's 3D keypoints, RANSAC.
/// `None` when too few matches agree.
#[allow(clippy::too_many_arguments)]
pub fn keypoint_pose(
    model: &ObjectModel,
    nets: &dyn Networks,
    frame: &RgbdFrame,
    mask: &[bool],
    hit: &Retrieved,
    center_in_camera: &Point3,
    seed: u64,
) -> Result<Option<KeypointPose>> {
    let reference = &model.references[hit.reference];
    if reference.keypoints_in_object.len() < 4 {
        return Ok(None);
    }
    let alpha = reference.crop_rolls_rad[hit.roll];
    let window = query_window(frame, center_in_camera, model.diameter_m, -alpha)?;
    let crop = window.cut(&frame.rgb, Some(mask))?;
    let kps = nets.keypoints(&crop, KEYPOINTS_PER_CROP)?;
    let lifted = lift_keypoints(&kps, &window, frame, Some(mask));
    let q_desc: Vec<&[f32]> = lifted
        .iter()
        .map(|(_, i)| kps[*i].descriptor.as_slice())
        .collect();
    let r_desc: Vec<&[f32]> = (0..reference.keypoints_in_object.len())
        .map(|k| model.descriptor(hit.reference, k))
        .collect();
    let matches = mutual_matches(&q_desc, &r_desc, 0.7);
    if matches.len() < 6 {
        return Ok(None);
    }
    let object_points: Vec<Point3> = matches
        .iter()
        .map(|&(_, j)| reference.keypoints_in_object[j])
        .collect();
    let camera_points: Vec<Point3> = matches.iter().map(|&(i, _)| lifted[i].0).collect();
    let pairs: Vec<(u32, u32)> = (0..matches.len() as u32).map(|i| (i, i)).collect();
    let params = RansacParams {
        max_correspondence_m: 0.04 * model.diameter_m + 0.004,
        max_iterations: 2_000,
        confidence: 0.999,
        edge_length_ratio: 0.85,
        batch_size: 256,
        seed,
        ..RansacParams::default()
    };
    let Ok(found) = ransac(
        &object_points,
        &camera_points,
        &pairs,
        Scoring::Correspondences,
        &params,
    ) else {
        return Ok(None);
    };
    if found.inlier_correspondences < 5 {
        return Ok(None);
    }
    Ok(Some(KeypointPose {
        camera_from_object: found.target_from_source,
        inliers: found.inlier_correspondences,
        matches: matches.len(),
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::model::{ReferenceView, MODEL_VERSION};
    use crate::math::Vec3;

    fn model_with_reference(camera_from_object: Iso3, rolls: &[Real]) -> ObjectModel {
        ObjectModel {
            version: MODEL_VERSION,
            diameter_m: 0.1,
            canonical: crate::engine::testutil::placeholder_canonical(),
            references: vec![ReferenceView {
                camera_from_object,
                viewing_direction_in_object: Vec3::z(),
                crop_rolls_rad: rolls.to_vec(),
                crop_embeddings: rolls.iter().flat_map(|&a| [a.cos(), a.sin()]).collect(),
                keypoints_in_object: vec![],
                keypoint_descriptors: vec![],
                positive_kept: true,
            }],
            embedding_dim: 2,
            descriptor_dim: 1,
            adapted: crate::engine::testutil::frozen_state(),
            canonical_index: Default::default(),
        }
    }

    /// The retrieval pose is exact when the query is the reference seen rolled, from elsewhere
    /// in the image: project the object's points both ways and compare the crops' pixels.
    #[test]
    fn retrieval_pose_reproduces_the_crop_view() {
        let k = crate::engine::testutil::intrinsics();
        let ref_pose = Iso3::new(Vec3::new(0.05, 0.02, 0.5), Vec3::new(0.4, -0.3, 0.2));
        let rolls = roll_angles(12);
        let model = model_with_reference(ref_pose, &rolls);
        let query_centre = Point3::new(-0.08, 0.03, 0.6);
        let hit = Retrieved {
            reference: 0,
            roll: 3,
            similarity: 1.0,
        };
        let q_pose = pose_from_retrieval(&model, &hit, &query_centre).unwrap();
        let ref_win = CropWindow::for_pose(&k, &ref_pose, 0.125, rolls[3], CROP_SIDE_PX).unwrap();
        let q_win = CropWindow::looking_at(&k, &query_centre, 0.125, 0.0, CROP_SIDE_PX).unwrap();
        for p in [
            Point3::new(0.03, 0.0, 0.0),
            Point3::new(0.0, -0.04, 0.01),
            Point3::new(0.02, 0.02, -0.03),
        ] {
            let a = ref_win.project_camera_point(&(ref_pose * p)).unwrap();
            let b = q_win.project_camera_point(&(q_pose * p)).unwrap();
            assert!(
                (a.0 - b.0).abs() < 0.5 && (a.1 - b.1).abs() < 0.5,
                "{a:?} vs {b:?}"
            );
        }
    }

    #[test]
    fn retrieval_picks_the_best_roll_and_mutual_matches_are_mutual() {
        let rolls = roll_angles(8);
        let model = model_with_reference(Iso3::translation(0.0, 0.0, 0.5), &rolls);
        let a = rolls[5];
        let hits = retrieve(&model, &[a.cos(), a.sin()], 3);
        assert_eq!(hits.len(), 1);
        assert_eq!(hits[0].roll, 5);
        let q: Vec<&[f32]> = vec![&[1.0, 0.0], &[0.0, 1.0], &[0.6, 0.8]];
        let r: Vec<&[f32]> = vec![&[0.0, 1.0], &[1.0, 0.0]];
        let m = mutual_matches(&q, &r, 0.5);
        assert_eq!(m, vec![(0, 1), (1, 0)]);
        assert!(mutual_matches(&[], &r, 0.5).is_empty());
    }
}
