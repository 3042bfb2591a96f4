//! Hypothesis scoring by rendering: the canonical cloud is splatted into a (coarse) z-buffer
//! under a candidate pose and compared with the observed depth and the target's segment.
//!
//! Per rendered pixel with a depth reading, the observation is *consistent* (within a tolerance
//! that grows with the object's size), *in front* (an occluder: neutral) or *behind* (the camera
//! sees through where the object should be: a free-space violation). The score rewards consistent
//! pixels and the overlap of the visible rendered silhouette with the target segment.

use crate::frame::DepthMm;
use crate::math::{Intrinsics, Iso3, Point3, Real, Vec3};

/// A depth image rendered from a cloud, at `1 / stride` of the frame's resolution.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderedDepth {
    /// Coarse width (`ceil(frame width / stride)`).
    pub width: u32,
    /// Coarse height.
    pub height: u32,
    /// Frame pixels per coarse pixel along each axis.
    pub stride: u32,
    /// Nearest rendered depth per coarse pixel, metres; 0 where nothing was rendered.
    pub depth_m: Vec<f32>,
    /// Index of the point that won each coarse pixel ([`NO_POINT`] where nothing was rendered):
    /// lets the scorer compare the point's colour with the observed one.
    pub point_index: Vec<u32>,
}

/// `point_index` value of a pixel nothing was rendered into.
pub const NO_POINT: u32 = u32::MAX;

/// Splats `points_in_object` seen under `camera_from_object` (metres) into a z-buffer of the
/// frame's size divided by `stride`. Points whose normal faces away from the camera are skipped
/// when normals are given; each point covers a disc of `point_spacing_m` across.
pub fn render_depth(
    points_in_object: &[Point3],
    normals_in_object: Option<&[Vec3]>,
    camera_from_object: &Iso3,
    intrinsics: &Intrinsics,
    frame_size: (u32, u32),
    stride: u32,
    point_spacing_m: Real,
) -> RenderedDepth {
    let stride = stride.max(1);
    let (w, h) = (frame_size.0.div_ceil(stride), frame_size.1.div_ceil(stride));
    let mut depth = vec![f32::INFINITY; w as usize * h as usize];
    let mut index = vec![NO_POINT; w as usize * h as usize];
    let s = stride as f64;
    for (i, p) in points_in_object.iter().enumerate() {
        let pc = camera_from_object * p;
        if pc.z <= 1e-4 {
            continue;
        }
        if let Some(n) = normals_in_object {
            let nc = camera_from_object.rotation * n[i];
            if nc.dot(&pc.coords) > 0.0 {
                continue;
            }
        }
        let Some((u, v)) = intrinsics.project(&pc) else {
            continue;
        };
        let (cu, cv) = ((u + 0.5) / s - 0.5, (v + 0.5) / s - 0.5);
        let radius = 0.5 * point_spacing_m as f64 * intrinsics.fx / (pc.z as f64 * s);
        let r = radius.floor().clamp(0.0, 8.0) as i64;
        let (iu, iv) = (cu.round() as i64, cv.round() as i64);
        for dv in -r..=r {
            for du in -r..=r {
                let (x, y) = (iu + du, iv + dv);
                if x < 0 || y < 0 || x >= w as i64 || y >= h as i64 {
                    continue;
                }
                let k = y as usize * w as usize + x as usize;
                if pc.z < depth[k] {
                    depth[k] = pc.z;
                    index[k] = i as u32;
                }
            }
        }
    }
    for d in &mut depth {
        if !d.is_finite() {
            *d = 0.0;
        }
    }
    fill_holes(&mut depth, &mut index, w as usize, h as usize);
    RenderedDepth {
        width: w,
        height: h,
        stride,
        depth_m: depth,
        point_index: index,
    }
}

/// Fills empty pixels that are mostly surrounded by rendered ones (gaps between sparse splats)
/// with the nearest neighbouring depth, without growing the silhouette at its edges.
fn fill_holes(depth: &mut [f32], index: &mut [u32], w: usize, h: usize) {
    let src = depth.to_vec();
    let src_index = index.to_vec();
    for y in 1..h.saturating_sub(1) {
        for x in 1..w.saturating_sub(1) {
            if src[y * w + x] > 0.0 {
                continue;
            }
            let mut filled = 0;
            let mut nearest = f32::INFINITY;
            let mut nearest_index = NO_POINT;
            for (dx, dy) in [
                (-1, -1),
                (0, -1),
                (1, -1),
                (-1, 0),
                (1, 0),
                (-1, 1),
                (0, 1),
                (1, 1),
            ] {
                let k = (y as i64 + dy) as usize * w + (x as i64 + dx) as usize;
                let d = src[k];
                if d > 0.0 {
                    filled += 1;
                    if d < nearest {
                        nearest = d;
                        nearest_index = src_index[k];
                    }
                }
            }
            if filled >= 5 {
                depth[y * w + x] = nearest;
                index[y * w + x] = nearest_index;
            }
        }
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
    /// consistent pixels, in [-1, 1] (0 without colours or with too few pixels): separates poses
    /// that geometry alone cannot (a box turned by 180°).
    pub appearance: f32,
    /// Combined score in [0, 1], see [`combined_score`] (geometry alone without colours).
    pub score: f32,
}

/// Colours of what is compared: the rendered points' colours and the observed image.
#[derive(Clone, Copy)]
pub struct Appearance<'a> {
    /// One colour per rendered point (same order as the points).
    pub point_colors: &'a [[u8; 3]],
    /// The observed frame's colours.
    pub observed_rgb: &'a image::RgbImage,
}

/// Consistent pixels needed before the appearance term counts.
const MIN_APPEARANCE_PIXELS: usize = 24;

/// The combined score: geometry (`depth_agreement · silhouette_iou`) weighted by how well the
/// colours agree, `(1 + max(ncc, 0)) / 2`, so appearance can only break ties between
/// geometrically similar poses, never rescue a geometrically wrong one.
pub fn combined_score(depth_agreement: f32, silhouette_iou: f32, appearance: f32) -> f32 {
    depth_agreement * silhouette_iou * (0.5 + 0.5 * appearance.max(0.0))
}

/// Normalised cross-correlation over three channels of paired colour samples.
fn colour_ncc(pairs: &[([u8; 3], [u8; 3])]) -> f32 {
    if pairs.len() < MIN_APPEARANCE_PIXELS {
        return 0.0;
    }
    let n = pairs.len() as f64;
    let mut mean_a = [0f64; 3];
    let mut mean_b = [0f64; 3];
    for (a, b) in pairs {
        for c in 0..3 {
            mean_a[c] += a[c] as f64 / n;
            mean_b[c] += b[c] as f64 / n;
        }
    }
    let (mut ab, mut aa, mut bb) = (0f64, 0f64, 0f64);
    for (a, b) in pairs {
        for c in 0..3 {
            let (x, y) = (a[c] as f64 - mean_a[c], b[c] as f64 - mean_b[c]);
            ab += x * y;
            aa += x * x;
            bb += y * y;
        }
    }
    // A flat patch (no texture, no shading) says nothing either way.
    let floor = n * 3.0 * 4.0;
    if aa < floor || bb < floor {
        return 0.0;
    }
    (ab / (aa * bb).sqrt()) as f32
}

/// Compares a rendering with the observed depth and the target segment (`target_mask`, one flag
/// per frame pixel, or `None` to skip the silhouette term). `tolerance_m` separates consistent
/// from in-front/behind.
pub fn score_rendering(
    rendered: &RenderedDepth,
    observed: &DepthMm,
    target_mask: Option<&[bool]>,
    tolerance_m: Real,
    appearance: Option<Appearance<'_>>,
) -> PoseScore {
    let s = rendered.stride;
    let (fw, fh) = (observed.width, observed.height);
    let mut out = PoseScore::default();
    let (mut inter, mut union) = (0u32, 0u32);
    let mut colour_pairs: Vec<([u8; 3], [u8; 3])> = Vec::new();
    for y in 0..rendered.height {
        for x in 0..rendered.width {
            let (u, v) = ((x * s + s / 2).min(fw - 1), (y * s + s / 2).min(fh - 1));
            let idx = (v * fw + u) as usize;
            let in_mask = target_mask.is_some_and(|m| m[idx]);
            let r = rendered.depth_m[(y * rendered.width + x) as usize];
            let obs_m = observed.data[idx] * 1e-3;
            let mut visible = false;
            if r > 0.0 && obs_m > 0.0 {
                let diff = obs_m - r;
                if diff.abs() <= tolerance_m {
                    out.consistent += 1;
                    visible = true;
                    if let Some(a) = &appearance {
                        let i = rendered.point_index[(y * rendered.width + x) as usize];
                        if let Some(pc) = a.point_colors.get(i as usize) {
                            if u < a.observed_rgb.width() && v < a.observed_rgb.height() {
                                colour_pairs.push((*pc, a.observed_rgb.get_pixel(u, v).0));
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
        out.appearance = colour_ncc(&colour_pairs);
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
            score_rendering(&r, &observed, Some(&mask), depth_tolerance_m(0.12), None)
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

    /// A box whose +x half is red and −x half blue, seen under its true pose and turned by 180°
    /// about its z axis (same silhouette and depth): only the colour term tells them apart.
    #[test]
    fn colour_agreement_separates_a_half_turn_that_geometry_cannot() {
        let half = Vec3::new(0.05, 0.03, 0.02);
        let pose = Iso3::new(Vec3::new(0.0, 0.0, 0.5), Vec3::new(0.2, -0.3, 0.0));
        let (pts, nrm) = box_surface(half, 0.002);
        let colour = |p: &Point3| {
            if p.x > 0.0 {
                [220u8, 30, 30]
            } else {
                [30u8, 40, 210]
            }
        };
        let colors: Vec<[u8; 3]> = pts.iter().map(colour).collect();
        let k = intrinsics();
        let truth = render_depth(&pts, Some(&nrm), &pose, &k, (320, 240), 1, 0.003);
        let mut rgb = image::RgbImage::from_pixel(320, 240, image::Rgb([90, 90, 90]));
        let mut depth = vec![1000.0f32; 320 * 240];
        for (i, &idx) in truth.point_index.iter().enumerate() {
            if idx != NO_POINT {
                depth[i] = truth.depth_m[i] * 1e3;
                rgb.put_pixel(
                    i as u32 % 320,
                    i as u32 / 320,
                    image::Rgb(colors[idx as usize]),
                );
            }
        }
        let observed = DepthMm {
            width: 320,
            height: 240,
            data: depth,
        };
        let mask: Vec<bool> = observed.data.iter().map(|&d| d < 900.0).collect();
        let flipped = pose * Iso3::rotation(Vec3::new(0.0, 0.0, std::f32::consts::PI));
        let score = |p: &Iso3, with_colour: bool| {
            let r = render_depth(&pts, Some(&nrm), p, &k, (320, 240), 2, 0.004);
            let a = with_colour.then_some(Appearance {
                point_colors: &colors,
                observed_rgb: &rgb,
            });
            score_rendering(&r, &observed, Some(&mask), depth_tolerance_m(0.12), a)
        };
        let (good, bad) = (score(&pose, false), score(&flipped, false));
        assert!((good.score - bad.score).abs() < 0.05, "{good:?} vs {bad:?}");
        let (good, bad) = (score(&pose, true), score(&flipped, true));
        assert!(
            good.appearance > 0.8 && bad.appearance < 0.0,
            "{good:?} vs {bad:?}"
        );
        assert!(good.score > bad.score + 0.3, "{good:?} vs {bad:?}");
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
