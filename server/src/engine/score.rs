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

/// Colours of what is compared: the rendered points' colours and the observed image.
#[derive(Clone, Copy)]
pub struct Appearance<'a> {
    /// One colour per rendered point (same order as the points).
    pub point_colors: &'a [[u8; 3]],
    /// The observed frame's colours.
    pub observed_rgb: &'a image::RgbImage,
}

/// Consistent pixels needed before the appearance term counts.
const MIN_APPEARANCE_PIXELS: u64 = 24;

/// Weight of the appearance factor in [`combined_score`]: tuned on generated seeds 2 (0.5
/// before); high enough that a turn about a printed can's axis, which changes the geometry by
/// about a percent, loses to the right one by several.
pub const APPEARANCE_WEIGHT: f32 = 0.7;

/// The combined score: geometry (`depth_agreement · silhouette_iou`) weighted by how well the
/// colours agree, `1 − w + w · max(ncc, 0)` with `w` = [`APPEARANCE_WEIGHT`], so appearance
/// mostly breaks ties between geometrically similar poses and cannot rescue a geometrically
/// wrong one.
pub fn combined_score(depth_agreement: f32, silhouette_iou: f32, appearance: f32) -> f32 {
    let w = APPEARANCE_WEIGHT;
    depth_agreement * silhouette_iou * (1.0 - w + w * appearance.max(0.0))
}

/// Running sums of paired colour samples, from which the normalised cross-correlations follow
/// without keeping the samples: over the three raw channels (exact integers) and over
/// chromaticity (each channel over the pixel's brightness, which divides out shading).
#[derive(Default)]
struct ColourSums {
    n: u64,
    a: [u64; 3],
    b: [u64; 3],
    aa: [u64; 3],
    bb: [u64; 3],
    ab: [u64; 3],
    chroma: ChromaSums,
}

/// Sums of paired chromaticity samples (two channels: red and green shares of the brightness).
#[derive(Default)]
struct ChromaSums {
    n: u64,
    a: [f64; 2],
    b: [f64; 2],
    aa: [f64; 2],
    bb: [f64; 2],
    ab: [f64; 2],
}

/// Brightness (r + g + b) below which a pixel's chromaticity is too noisy to count.
const MIN_CHROMA_BRIGHTNESS: u32 = 60;

/// Red and green shares of a colour's brightness, `None` when too dark to tell.
#[inline]
fn chromaticity(c: [u8; 3]) -> Option<[f64; 2]> {
    let sum = c[0] as u32 + c[1] as u32 + c[2] as u32;
    (sum >= MIN_CHROMA_BRIGHTNESS).then(|| {
        let s = sum as f64;
        [c[0] as f64 / s, c[1] as f64 / s]
    })
}

impl ColourSums {
    #[inline]
    fn add(&mut self, a: [u8; 3], b: [u8; 3]) {
        self.n += 1;
        for c in 0..3 {
            let (x, y) = (a[c] as u64, b[c] as u64);
            self.a[c] += x;
            self.b[c] += y;
            self.aa[c] += x * x;
            self.bb[c] += y * y;
            self.ab[c] += x * y;
        }
        if let (Some(x), Some(y)) = (chromaticity(a), chromaticity(b)) {
            let k = &mut self.chroma;
            k.n += 1;
            for c in 0..2 {
                k.a[c] += x[c];
                k.b[c] += y[c];
                k.aa[c] += x[c] * x[c];
                k.bb[c] += y[c] * y[c];
                k.ab[c] += x[c] * y[c];
            }
        }
    }

    /// The raw-colour correlation, 0 with too few samples or a flat patch on either side.
    fn ncc(&self) -> f32 {
        if self.n < MIN_APPEARANCE_PIXELS {
            return 0.0;
        }
        let n = self.n as f64;
        let (mut ab, mut aa, mut bb) = (0f64, 0f64, 0f64);
        for c in 0..3 {
            let (sa, sb) = (self.a[c] as f64, self.b[c] as f64);
            ab += self.ab[c] as f64 - sa * sb / n;
            aa += self.aa[c] as f64 - sa * sa / n;
            bb += self.bb[c] as f64 - sb * sb / n;
        }
        // A flat patch (no texture, no shading) says nothing either way.
        let floor = n * 3.0 * 4.0;
        if aa < floor || bb < floor {
            return 0.0;
        }
        (ab / (aa * bb).sqrt()) as f32
    }

    /// The chromaticity correlation, 0 with too few samples or no hue variation on either side.
    fn chroma_ncc(&self) -> f32 {
        let k = &self.chroma;
        if k.n < MIN_APPEARANCE_PIXELS {
            return 0.0;
        }
        let n = k.n as f64;
        let (mut ab, mut aa, mut bb) = (0f64, 0f64, 0f64);
        for c in 0..2 {
            ab += k.ab[c] - k.a[c] * k.b[c] / n;
            aa += k.aa[c] - k.a[c] * k.a[c] / n;
            bb += k.bb[c] - k.b[c] * k.b[c] / n;
        }
        // Shares varying by less than ~1 % say nothing about hue.
        let floor = n * 2.0 * 1e-4;
        if aa < floor || bb < floor {
            return 0.0;
        }
        (ab / (aa * bb).sqrt()) as f32
    }

    /// The appearance figure of [`PoseScore::appearance`]: the mean of the raw-colour and the
    /// chromaticity correlations. Raw colour keeps achromatic print (black on white) and fine
    /// brightness detail; chromaticity is blind to the query's shading, which differs from the
    /// references' and, on a cylinder, varies with the surface normal rather than the print.
    fn appearance(&self) -> f32 {
        0.5 * (self.ncc() + self.chroma_ncc())
    }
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
                let obs_m = observed.data[idx] * 1e-3;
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
            score_rendering(
                &r,
                &observed,
                Some(&TargetMask::new(&mask, 320)),
                depth_tolerance_m(0.12),
                a,
            )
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

    /// The appearance term survives shading the references never saw: the observed colours are
    /// the points' colours under a strong left-to-right brightness ramp, and the true pose still
    /// correlates far better than the half turn.
    #[test]
    fn appearance_tolerates_a_shading_ramp() {
        let half = Vec3::new(0.05, 0.03, 0.02);
        let pose = Iso3::new(Vec3::new(0.0, 0.0, 0.5), Vec3::new(0.2, -0.3, 0.0));
        let (pts, nrm) = box_surface(half, 0.002);
        // Stripes of two hues along x, plus a brightness change along y.
        let colors: Vec<[u8; 3]> = pts
            .iter()
            .map(|p| {
                let v = if p.y > 0.0 { 1.0 } else { 0.6 };
                let c = if ((p.x + 0.05) / 0.025) as i32 % 2 == 0 {
                    [200.0, 170.0, 40.0]
                } else {
                    [40.0, 120.0, 200.0]
                };
                c.map(|x: f32| (x * v) as u8)
            })
            .collect();
        let k = intrinsics();
        let truth = render_depth(&pts, Some(&nrm), &pose, &k, (320, 240), 1, 0.003);
        let mut rgb = image::RgbImage::from_pixel(320, 240, image::Rgb([90, 90, 90]));
        let mut depth = vec![1000.0f32; 320 * 240];
        for (i, &idx) in truth.point_index.iter().enumerate() {
            if idx != NO_POINT {
                let u = i as u32 % 320;
                let shade = 0.35 + 0.65 * u as f32 / 320.0;
                depth[i] = truth.depth_m[i] * 1e3;
                let c = colors[idx as usize].map(|x| (x as f32 * shade) as u8);
                rgb.put_pixel(u, i as u32 / 320, image::Rgb(c));
            }
        }
        let observed = DepthMm {
            width: 320,
            height: 240,
            data: depth,
        };
        let mask: Vec<bool> = observed.data.iter().map(|&d| d < 900.0).collect();
        let flipped = pose * Iso3::rotation(Vec3::new(0.0, 0.0, std::f32::consts::PI));
        let score = |p: &Iso3| {
            let r = render_depth(&pts, Some(&nrm), p, &k, (320, 240), 2, 0.004);
            score_rendering(
                &r,
                &observed,
                Some(&TargetMask::new(&mask, 320)),
                depth_tolerance_m(0.12),
                Some(Appearance {
                    point_colors: &colors,
                    observed_rgb: &rgb,
                }),
            )
        };
        let (good, bad) = (score(&pose), score(&flipped));
        assert!(good.appearance > 0.6, "{good:?}");
        assert!(good.score > bad.score + 0.2, "{good:?} vs {bad:?}");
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
