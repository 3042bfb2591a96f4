//! Hypothesis scoring by rendering: the canonical cloud is splatted into a (coarse) z-buffer
//! under a candidate pose and compared with the observed depth and the target's segment.
//!
//! Per rendered pixel with a depth reading, the observation is *consistent* (within a tolerance
//! that grows with the object's size), *in front* (an occluder: neutral) or *behind* (the camera
//! sees through where the object should be: a free-space violation). The score rewards consistent
//! pixels and the overlap of the visible rendered silhouette with the target segment.
//!
//! Scoring runs hundreds of times per query, so the hot path ([`render_and_score`]) renders only
//! the box the object covers into per-thread buffers reused from call to call, and sums the
//! colour statistics on the fly instead of collecting pixel pairs.

use std::cell::RefCell;

use crate::frame::DepthMm;
use crate::geometry::render::{render_box, RenderScratch, RenderView};
pub use crate::geometry::render::{render_depth, RenderInput, RenderedDepth, NO_POINT};
use crate::math::{Intrinsics, Iso3, Real};

use crate::engine::appearance::ColourSums;
pub use crate::engine::appearance::{combined_score, Appearance, APPEARANCE_WEIGHT};
use crate::units::m_from_mm;

/// A target segment with its bounding box, computed once per query so that scoring only visits
/// the pixels a pose can touch.
#[derive(Clone, Copy)]
pub struct TargetMask<'a> {
    /// One flag per frame pixel.
    pub mask: &'a [bool],
    /// Full-resolution box of the set pixels, `[x0, y0, x1, y1)`.
    pub bounds_px: [u32; 4],
}

impl<'a> TargetMask<'a> {
    /// Wraps `mask` (row-major, `width` pixels per row) and finds its box.
    pub fn new(mask: &'a [bool], width: u32) -> Self {
        let mut b = [u32::MAX, u32::MAX, 0, 0];
        let w = width.max(1) as usize;
        for (i, _) in mask.iter().enumerate().filter(|(_, &m)| m) {
            let (x, y) = ((i % w) as u32, (i / w) as u32);
            b = [b[0].min(x), b[1].min(y), b[2].max(x + 1), b[3].max(y + 1)];
        }
        if b[0] == u32::MAX {
            b = [0, 0, 0, 0];
        }
        Self { mask, bounds_px: b }
    }
}

/// Consistency figures of one pose against one frame.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PoseScore {
    /// Rendered pixels whose observed depth agrees within the tolerance.
    pub consistent: u32,
    /// Rendered pixels where the camera sees farther than the object surface (free space).
    pub violations: u32,
    /// Rendered pixels hidden by something in front (neutral).
    pub occluded: u32,
    /// consistent / (consistent + violations).
    pub depth_agreement: f32,
    /// IoU of the visible rendered silhouette (consistent or violating) with the target segment.
    pub silhouette_iou: f32,
    /// Normalised cross-correlation of the points' colours with the observed colours over the
    /// consistent pixels, raw and in chromaticity averaged, in [-1, 1] (0 without colours or
    /// with too few pixels): separates poses that geometry alone cannot (a box turned by 180°,
    /// a printed can turned about its axis).
    pub appearance: f32,
    /// Combined score in [0, 1], see [`combined_score`] (geometry alone without colours).
    pub score: f32,
}

/// Compares a rendering with the observed depth and the target segment (`target_mask`, one flag
/// per frame pixel, or `None` to skip the silhouette term). `tolerance_m` separates consistent
/// from in-front/behind.
pub fn score_rendering(
    rendered: &RenderedDepth,
    observed: &DepthMm,
    target: Option<&TargetMask<'_>>,
    tolerance_m: Real,
    appearance: Option<Appearance<'_>>,
) -> PoseScore {
    score_view(&rendered.view(), observed, target, tolerance_m, appearance)
}

thread_local! {
    /// Render buffers reused by every [`render_and_score`] call on this thread.
    static SCRATCH: RefCell<RenderScratch> = RefCell::new(RenderScratch::default());
}

/// Renders `input` under `camera_from_object` at `stride` and scores it against the frame
/// (see [`render_depth`] and [`score_rendering`], whose result this equals): the fast path of
/// pose scoring, rendering only the covered box into reused per-thread buffers.
#[allow(clippy::too_many_arguments)]
pub fn render_and_score(
    input: &RenderInput<'_>,
    camera_from_object: &Iso3,
    intrinsics: &Intrinsics,
    stride: u32,
    observed: &DepthMm,
    target: Option<&TargetMask<'_>>,
    tolerance_m: Real,
    appearance: Option<Appearance<'_>>,
) -> PoseScore {
    SCRATCH.with(|cell| {
        let mut scratch = cell.borrow_mut();
        let view = render_box(
            input,
            camera_from_object,
            intrinsics,
            (observed.width, observed.height),
            stride,
            &mut scratch,
        );
        score_view(&view, observed, target, tolerance_m, appearance)
    })
}

/// The scorer behind [`score_rendering`] and [`render_and_score`].
fn score_view(
    rendered: &RenderView<'_>,
    observed: &DepthMm,
    target: Option<&TargetMask<'_>>,
    tolerance_m: Real,
    appearance: Option<Appearance<'_>>,
) -> PoseScore {
    let s = rendered.stride;
    let (fw, fh) = (observed.width, observed.height);
    let target_mask = target.map(|t| t.mask);
    let mut out = PoseScore::default();
    let (mut inter, mut union) = (0u32, 0u32);
    let mut colours = ColourSums::default();
    let rgb = appearance.map(|a| {
        (
            a.observed_rgb.width(),
            a.observed_rgb.height(),
            a.observed_rgb.as_raw(),
        )
    });
    // Only the union of the rendered box and the segment's box (in coarse pixels) can count.
    let mut region = rendered.bounds;
    if let Some(t) = target {
        let [mx0, my0, mx1, my1] = t.bounds_px;
        if mx0 < mx1 && my0 < my1 {
            let coarse = [mx0 / s, my0 / s, mx1.div_ceil(s), my1.div_ceil(s)];
            region = if region[0] < region[2] && region[1] < region[3] {
                [
                    region[0].min(coarse[0]),
                    region[1].min(coarse[1]),
                    region[2].max(coarse[2]),
                    region[3].max(coarse[3]),
                ]
            } else {
                coarse
            };
        }
    }
    let (x_end, y_end) = (
        region[2].min(rendered.width),
        region[3].min(rendered.height),
    );
    for y in region[1]..y_end {
        let v = (y * s + s / 2).min(fh - 1);
        for x in region[0]..x_end {
            let u = (x * s + s / 2).min(fw - 1);
            let idx = (v * fw + u) as usize;
            let in_mask = target_mask.is_some_and(|m| m[idx]);
            let (r, point) = rendered.at(x, y);
            let mut visible = false;
            if r > 0.0 {
                let obs_m = m_from_mm(observed.data[idx]);
                if obs_m > 0.0 {
                    let diff = obs_m - r;
                    if diff.abs() <= tolerance_m {
                        out.consistent += 1;
                        visible = true;
                        if let (Some(a), Some((rw, rh, raw))) = (&appearance, rgb) {
                            if let Some(pc) = a.point_colors.get(point as usize) {
                                if u < rw && v < rh {
                                    let k = (v as usize * rw as usize + u as usize) * 3;
                                    colours.add(*pc, [raw[k], raw[k + 1], raw[k + 2]]);
                                }
                            }
                        }
                    } else if diff > 0.0 || in_mask {
                        // Seeing through the object is free space; the target's own segment in
                        // front of the rendered surface means the pose sits too far back.
                        out.violations += 1;
                        visible = true;
                    } else {
                        out.occluded += 1;
                    }
                }
            }
            if visible && in_mask {
                inter += 1;
            }
            if visible || in_mask {
                union += 1;
            }
        }
    }
    let seen = out.consistent + out.violations;
    out.depth_agreement = if seen > 0 {
        out.consistent as f32 / seen as f32
    } else {
        0.0
    };
    out.silhouette_iou = match target_mask {
        Some(_) if union > 0 => inter as f32 / union as f32,
        Some(_) => 0.0,
        None => 1.0,
    };
    out.score = if appearance.is_some() {
        out.appearance = colours.appearance();
        combined_score(out.depth_agreement, out.silhouette_iou, out.appearance)
    } else {
        out.depth_agreement * out.silhouette_iou
    };
    out
}

/// The depth tolerance used for an object of diameter `diameter_m`: 4 % of it plus 3 mm of
/// sensor noise.
pub fn depth_tolerance_m(diameter_m: Real) -> Real {
    0.04 * diameter_m + 0.003
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::math::{Point3, Vec3};

    /// Points on the surface of an axis-aligned box centred at the origin, `step_m` apart, with
    /// outward normals: a deterministic stand-in object.
    pub(crate) fn box_surface(half: Vec3, step_m: Real) -> (Vec<Point3>, Vec<Vec3>) {
        let mut pts = Vec::new();
        let mut nrm = Vec::new();
        for axis in 0..3 {
            let (a, b) = ((axis + 1) % 3, (axis + 2) % 3);
            let na = (2.0 * half[a] / step_m).round() as i32;
            let nb = (2.0 * half[b] / step_m).round() as i32;
            for sign in [-1.0, 1.0] {
                for i in 0..=na {
                    for j in 0..=nb {
                        let mut p = Vec3::zeros();
                        p[axis] = sign * half[axis];
                        p[a] = -half[a] + i as Real * step_m;
                        p[b] = -half[b] + j as Real * step_m;
                        let mut n = Vec3::zeros();
                        n[axis] = sign;
                        pts.push(Point3::from(p));
                        nrm.push(n);
                    }
                }
            }
        }
        (pts, nrm)
    }

    pub(crate) fn intrinsics() -> Intrinsics {
        Intrinsics {
            fx: 500.0,
            fy: 500.0,
            cx: 159.5,
            cy: 119.5,
        }
    }

    /// A full-resolution depth frame (mm) of the box at `pose` in front of a wall at 1 m.
    pub(crate) fn depth_of_box(pose: &Iso3, half: Vec3) -> DepthMm {
        let (pts, nrm) = box_surface(half, 0.002);
        let r = render_depth(&pts, Some(&nrm), pose, &intrinsics(), (320, 240), 1, 0.004);
        let data = r
            .depth_m
            .iter()
            .map(|&d| if d > 0.0 { d * 1e3 } else { 1000.0 })
            .collect();
        DepthMm {
            width: 320,
            height: 240,
            data,
        }
    }

    #[test]
    fn the_true_pose_scores_higher_than_wrong_ones() {
        let half = Vec3::new(0.05, 0.03, 0.02);
        let pose = Iso3::new(Vec3::new(0.01, 0.0, 0.5), Vec3::new(0.3, 0.2, 0.1));
        let observed = depth_of_box(&pose, half);
        let (pts, nrm) = box_surface(half, 0.005);
        let mask: Vec<bool> = observed.data.iter().map(|&d| d < 900.0).collect();
        let score = |p: &Iso3| {
            let r = render_depth(&pts, Some(&nrm), p, &intrinsics(), (320, 240), 5, 0.005);
            score_rendering(
                &r,
                &observed,
                Some(&TargetMask::new(&mask, 320)),
                depth_tolerance_m(0.12),
                None,
            )
        };
        let good = score(&pose);
        assert!(good.score > 0.8, "{good:?}");
        let shifted = Iso3::new(Vec3::new(0.04, 0.0, 0.5), Vec3::new(0.3, 0.2, 0.1));
        let turned = Iso3::new(Vec3::new(0.01, 0.0, 0.5), Vec3::new(0.3, 1.4, 0.1));
        let closer = Iso3::new(Vec3::new(0.01, 0.0, 0.45), Vec3::new(0.3, 0.2, 0.1));
        for bad in [shifted, turned, closer] {
            let s = score(&bad);
            assert!(s.score < good.score - 0.2, "{s:?} vs {good:?}");
        }
        // Farther than the observed surface: hidden (occluded) where something else is in
        // front, but a violation where the target's own segment is in front.
        let farther = Iso3::new(Vec3::new(0.01, 0.0, 0.8), Vec3::new(0.3, 0.2, 0.1));
        let s = score(&farther);
        assert!(s.violations > s.consistent, "{s:?}");
        let r = render_depth(
            &pts,
            Some(&nrm),
            &farther,
            &intrinsics(),
            (320, 240),
            5,
            0.005,
        );
        let unmasked = score_rendering(&r, &observed, None, depth_tolerance_m(0.12), None);
        assert!(unmasked.occluded > unmasked.consistent, "{unmasked:?}");
    }

    /// The fast path (box render into reused buffers, running colour sums) gives exactly the
    /// figures of rendering the whole image and scoring it, pose after pose on one thread.
    #[test]
    fn render_and_score_equals_whole_image_scoring() {
        let half = Vec3::new(0.05, 0.03, 0.02);
        let truth = Iso3::new(Vec3::new(0.01, 0.0, 0.5), Vec3::new(0.3, 0.2, 0.1));
        let observed = depth_of_box(&truth, half);
        let mask: Vec<bool> = observed.data.iter().map(|&d| d < 900.0).collect();
        let (pts, nrm) = box_surface(half, 0.004);
        let colors: Vec<[u8; 3]> = pts
            .iter()
            .map(|p| {
                [
                    (p.x * 2000.0 + 128.0) as u8,
                    (p.y * 3000.0 + 100.0) as u8,
                    60,
                ]
            })
            .collect();
        let rgb = image::RgbImage::from_fn(320, 240, |x, y| {
            image::Rgb([(x % 200) as u8 + 20, (y % 150) as u8 + 40, 90])
        });
        let target = TargetMask::new(&mask, 320);
        let input = RenderInput {
            points_in_object: &pts,
            normals_in_object: Some(&nrm),
            point_spacing_m: 0.005,
        };
        for (i, pose) in [
            truth,
            Iso3::new(Vec3::new(0.03, -0.01, 0.52), Vec3::new(0.3, 1.2, 0.1)),
            Iso3::new(Vec3::new(-0.3, 0.0, 0.5), Vec3::new(0.0, 0.0, 0.0)),
            Iso3::new(Vec3::new(0.0, 0.0, -0.5), Vec3::new(0.0, 0.0, 0.0)),
        ]
        .iter()
        .enumerate()
        {
            for stride in [1, 2, 5] {
                let a = Appearance {
                    point_colors: &colors,
                    observed_rgb: &rgb,
                };
                let r = render_depth(
                    &pts,
                    Some(&nrm),
                    pose,
                    &intrinsics(),
                    (320, 240),
                    stride,
                    0.005,
                );
                let whole = score_rendering(&r, &observed, Some(&target), 0.008, Some(a));
                let fast = render_and_score(
                    &input,
                    pose,
                    &intrinsics(),
                    stride,
                    &observed,
                    Some(&target),
                    0.008,
                    Some(a),
                );
                assert_eq!(fast, whole, "pose {i} stride {stride}");
            }
        }
    }

    #[test]
    fn rendering_culls_back_faces_and_keeps_the_nearest() {
        let half = Vec3::new(0.05, 0.05, 0.05);
        let (pts, nrm) = box_surface(half, 0.005);
        let pose = Iso3::translation(0.0, 0.0, 0.5);
        let r = render_depth(&pts, Some(&nrm), &pose, &intrinsics(), (320, 240), 2, 0.005);
        let centre = r.depth_m[(60 * r.width + 80) as usize];
        assert!((centre - 0.45).abs() < 1e-3, "{centre}");
        assert_eq!(r.depth_m[0], 0.0);
    }
}
