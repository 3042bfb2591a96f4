//! Growing a candidate target by its pose: once a candidate has a pose, the other segments that
//! the posed canonical cloud explains (their depth lies on the rendered surface) are the rest of
//! the object. An occluder in front of the target splits its visible surface into pieces that
//! do not touch, so identification's unions of touching segments cannot join them; the pose can.

use crate::frame::RgbdFrame;
use crate::geometry::pipeline::PreparedCloud;
use crate::geometry::render::render_depth;
use crate::math::Iso3;
use crate::units::m_from_mm;
use crate::vision::segment::{Segmentation, NO_SEGMENT};

/// Frame pixels per sample of the explained-share test.
const SAMPLE_STRIDE_PX: u32 = 2;
/// Share of a segment's samples with depth that must lie on the rendered surface for it to join.
const MIN_EXPLAINED_SHARE: f32 = 0.7;
/// Fewest explained samples for a segment to join (specks prove nothing).
const MIN_EXPLAINED_SAMPLES: u32 = 25;

/// Ids of the segments outside `members` whose depth the canonical cloud under
/// `camera_from_object` explains: at least [`MIN_EXPLAINED_SHARE`] of their sampled pixels with
/// depth lie within `tolerance_m` of the rendered surface. Ascending ids.
pub fn explained_segments(
    seg: &Segmentation,
    frame: &RgbdFrame,
    canonical: &PreparedCloud,
    spacing_m: f32,
    camera_from_object: &Iso3,
    tolerance_m: f32,
    members: &[u32],
) -> Vec<u32> {
    let c = &canonical.cloud;
    let (w, h) = (frame.width(), frame.height());
    let rendered = render_depth(
        &c.points,
        c.normals.as_deref(),
        camera_from_object,
        &frame.intrinsics,
        (w, h),
        SAMPLE_STRIDE_PX,
        spacing_m,
    );
    let n = seg.segments.len();
    let (mut with_depth, mut explained) = (vec![0u32; n], vec![0u32; n]);
    let s = rendered.stride;
    for cy in 0..rendered.height {
        for cx in 0..rendered.width {
            let (u, v) = (cx * s, cy * s);
            if u >= w || v >= h {
                continue;
            }
            let i = (v * w + u) as usize;
            let l = seg.labels[i];
            let observed_m = m_from_mm(frame.depth_mm.data[i]);
            if l == NO_SEGMENT || members.contains(&l) || observed_m <= 0.0 {
                continue;
            }
            with_depth[l as usize - 1] += 1;
            let r = rendered.depth_m[(cy * rendered.width + cx) as usize];
            if r > 0.0 && (observed_m - r).abs() <= tolerance_m {
                explained[l as usize - 1] += 1;
            }
        }
    }
    (0..n)
        .filter(|&k| {
            explained[k] >= MIN_EXPLAINED_SAMPLES
                && explained[k] as f32 >= MIN_EXPLAINED_SHARE * with_depth[k] as f32
        })
        .map(|k| k as u32 + 1)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::rpm::{canonical_index, registration_params};
    use crate::engine::score::depth_tolerance_m;
    use crate::engine::testutil::{canonical, pose, scene};

    #[test]
    fn the_pose_joins_the_other_half_of_the_object_and_not_the_wall() {
        let truth = pose(0.4, 0.3, 0.2);
        let (frame, mask) = scene(&truth);
        let (w, h) = (frame.width(), frame.height());
        // The object split at its middle column into a left and a right segment (an
        // occluder's cut), the wall behind a third.
        let columns: Vec<u32> = (0..mask.len())
            .filter(|&i| mask[i])
            .map(|i| i as u32 % w)
            .collect();
        let middle = (columns.iter().min().unwrap() + columns.iter().max().unwrap()) / 2;
        let labels: Vec<u32> = (0..mask.len())
            .map(|i| match (mask[i], (i as u32 % w) < middle) {
                (true, true) => 1,
                (true, false) => 2,
                (false, _) => 3,
            })
            .collect();
        let seg = Segmentation::from_labels(w, h, labels.clone(), Some(&frame.depth_mm.data), None)
            .unwrap();
        // Ids are renumbered in scan order: find each part's.
        let id_of = |part: u32| seg.labels[labels.iter().position(|&l| l == part).unwrap()];
        let (left, right) = (id_of(1), id_of(2));
        let diameter = 0.15;
        let voxel = registration_params(diameter, 0).voxel_m;
        let index = canonical_index(&canonical(voxel)).unwrap();
        let tol = depth_tolerance_m(diameter);
        let explained = |p: &Iso3| explained_segments(&seg, &frame, &index, voxel, p, tol, &[left]);
        assert_eq!(explained(&truth), vec![right]);
        // A pose a diameter to the side explains neither half.
        let aside = Iso3::translation(0.15, 0.0, 0.0) * truth;
        assert!(explained(&aside).is_empty());
    }
}
