//! Appearance agreement of a pose: normalised cross-correlation of the canonical points'
//! colours with the observed colours under the pixels a pose explains, raw and in chromaticity,
//! and the combined score that weights geometry by it. Kept apart from the depth/silhouette
//! scorer in [`crate::engine::score`], which feeds it pixel pairs as it renders.

use crate::geometry::colored_icp::chromaticity;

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

/// Weight of the appearance factor in [`combined_score`]: high enough that a turn about a
/// printed can's axis, which changes the geometry by about a percent, loses to the right one by
/// several.
pub const APPEARANCE_WEIGHT: f32 = 0.85;

/// The combined score: geometry (`depth_agreement · silhouette_iou`) weighted by how well the
/// colours agree, `1 − w + w · max(ncc, 0)` with `w` = [`APPEARANCE_WEIGHT`], so appearance
/// mostly breaks ties between geometrically similar poses and cannot rescue a geometrically
/// wrong one.
pub fn combined_score(depth_agreement: f32, silhouette_iou: f32, appearance: f32) -> f32 {
    let w = APPEARANCE_WEIGHT;
    depth_agreement * silhouette_iou * (1.0 - w + w * appearance.max(0.0))
}

/// Share of the chromaticity correlation in the appearance figure (the rest is raw colour).
/// The shading baked into the canonical colours correlates with the query's shading under a
/// wrong roll of a bottle or can, which raw colour alone rewards; chromaticity divides the
/// shading out, but alone it cannot tell grey print apart, so raw colour keeps a quarter.
pub const CHROMA_SHARE: f32 = 0.75;

/// Running sums of paired colour samples, from which the normalised cross-correlations follow
/// without keeping the samples: over the three raw channels (exact integers) and over
/// chromaticity (each channel over the pixel's brightness, which divides out shading).
#[derive(Default)]
pub(crate) struct ColourSums {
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

impl ColourSums {
    #[inline]
    pub(crate) fn add(&mut self, a: [u8; 3], b: [u8; 3]) {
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

    /// The appearance figure of [`PoseScore::appearance`]: a blend of the raw-colour and the
    /// chromaticity correlations, [`CHROMA_SHARE`] of it chromaticity. Raw colour keeps
    /// achromatic print (black on white) and fine brightness detail; chromaticity is blind to
    /// the query's shading, which differs from the references' and, on a cylinder, varies with
    /// the surface normal rather than the print.
    pub(crate) fn appearance(&self) -> f32 {
        (1.0 - CHROMA_SHARE) * self.ncc() + CHROMA_SHARE * self.chroma_ncc()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::score::tests::{box_surface, intrinsics};
    use crate::engine::score::{
        depth_tolerance_m, render_depth, score_rendering, TargetMask, NO_POINT,
    };
    use crate::frame::DepthMm;
    use crate::math::{Iso3, Point3, Vec3};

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
}
