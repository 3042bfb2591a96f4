//! Overlay pictures as in the paper's figures: the selected mask tinted on the RGB, and the
//! projected 3D bounding box of the ground truth (green), of the estimate before refinement
//! (blue) and after (red).

use image::RgbImage;

use crate::eval::plot::draw_line;
use crate::math::{Intrinsics, Iso3, Point3};

/// Ground-truth box colour.
pub const GREEN: [u8; 3] = [40, 220, 60];
/// Estimate before refinement.
pub const BLUE: [u8; 3] = [40, 90, 255];
/// Estimate after refinement.
pub const RED: [u8; 3] = [235, 30, 30];

/// The 8 corners of an object-frame box given by its minimum corner and size (mm).
pub fn box_corners(min_mm: [f64; 3], size_mm: [f64; 3]) -> [Point3; 8] {
    std::array::from_fn(|i| {
        let pick = |axis: usize| {
            min_mm[axis]
                + if (i >> axis) & 1 == 1 {
                    size_mm[axis]
                } else {
                    0.0
                }
        };
        Point3::new(pick(0) as f32, pick(1) as f32, pick(2) as f32)
    })
}

/// Draws the 12 edges of a posed box (corners in the object frame, mm).
pub fn draw_box(
    img: &mut RgbImage,
    k: &Intrinsics,
    camera_from_object: &Iso3,
    corners: &[Point3; 8],
    colour: [u8; 3],
) {
    let px: Vec<Option<(f64, f64)>> = corners
        .iter()
        .map(|c| k.project(&(camera_from_object * c)))
        .collect();
    for a in 0..8usize {
        for axis in 0..3 {
            let b = a ^ (1 << axis);
            if b > a {
                if let (Some(p), Some(q)) = (px[a], px[b]) {
                    draw_line(img, p, q, 2, colour);
                }
            }
        }
    }
}

/// Blends `colour` into the pixels where `mask` is non-zero (`alpha` in 0..1).
pub fn tint_mask(img: &mut RgbImage, mask: &image::GrayImage, colour: [u8; 3], alpha: f32) {
    if mask.dimensions() != img.dimensions() {
        return;
    }
    for (p, m) in img.pixels_mut().zip(mask.pixels()) {
        if m.0[0] > 0 {
            for c in 0..3 {
                p.0[c] = (p.0[c] as f32 * (1.0 - alpha) + colour[c] as f32 * alpha).round() as u8;
            }
        }
    }
}

/// What to draw on one frame.
pub struct OverlaySpec<'a> {
    /// Object-frame box corners (mm).
    pub corners: [Point3; 8],
    /// Ground truth pose, if known.
    pub gt: Option<Iso3>,
    /// Estimate before refinement.
    pub before: Option<Iso3>,
    /// Estimate after refinement.
    pub after: Option<Iso3>,
    /// The segment chosen as the target.
    pub mask: Option<&'a image::GrayImage>,
}

/// The overlay picture of one frame.
pub fn overlay(rgb: &RgbImage, k: &Intrinsics, spec: &OverlaySpec) -> RgbImage {
    let mut img = rgb.clone();
    if let Some(m) = spec.mask {
        tint_mask(&mut img, m, [255, 210, 0], 0.45);
    }
    for (pose, colour) in [(spec.gt, GREEN), (spec.before, BLUE), (spec.after, RED)] {
        if let Some(p) = pose {
            draw_box(&mut img, k, &p, &spec.corners, colour);
        }
    }
    img
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::Vec3;

    #[test]
    fn box_edges_land_on_projected_corners() {
        let k = Intrinsics {
            fx: 600.0,
            fy: 600.0,
            cx: 320.0,
            cy: 240.0,
        };
        let rgb = RgbImage::new(640, 480);
        let corners = box_corners([-50.0, -50.0, -50.0], [100.0, 100.0, 100.0]);
        let pose = Iso3::new(Vec3::new(0.0, 0.0, 600.0), Vec3::zeros());
        let mut mask = image::GrayImage::new(640, 480);
        mask.put_pixel(320, 240, image::Luma([255]));
        let img = overlay(
            &rgb,
            &k,
            &OverlaySpec {
                corners,
                gt: Some(pose),
                before: None,
                after: None,
                mask: Some(&mask),
            },
        );
        // Front face corner (−50, −50, −50) projects to 320 − 600·50/550 ≈ 265.5.
        let (u, v) = k.project(&(pose * corners[0])).unwrap();
        assert_eq!(img.get_pixel(u.round() as u32, v.round() as u32).0, GREEN);
        assert_ne!(img.get_pixel(320, 240).0, [0, 0, 0]); // tinted
        assert_eq!(img.get_pixel(100, 100).0, [0, 0, 0]);
    }
}
