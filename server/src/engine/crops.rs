//! Object-centred square crops seen through a *virtual camera* that looks straight at the object
//! centre, optionally rolled about its optical axis.
//!
//! A crop is the perspective-correct image a camera at the real camera's centre would see if it
//! were turned to look at the object (rotation `virtual_from_camera`), with a focal length chosen
//! so that `scale · d̂` at the object's distance spans the crop. Two crops showing the same object
//! in the same way therefore mean the same `virtual_from_object` rotation, whatever the object's
//! place in the image: that is what lets crop retrieval turn a reference pose into a query pose.
//!
//! Units: the distance and diameter only enter as a ratio, so any one unit works (metres here).

use image::{Rgb, RgbImage};
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::math::{Intrinsics, Iso3, Mat3, Point3, Real, Vec3};

/// Grey written where a crop sees outside the image or outside the mask.
pub const CROP_FILL: [u8; 3] = [127, 127, 127];

/// How a crop maps to its source image: a virtual pinhole camera sharing the real camera's centre.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CropWindow {
    /// Rotation taking camera-frame directions to the virtual camera frame.
    pub virtual_from_camera: Mat3,
    /// Focal length of the virtual camera, crop pixels.
    pub focal_px: f64,
    /// Side of the square crop, pixels.
    pub side_px: u32,
    /// Real camera intrinsics (to project back into the source image).
    pub intrinsics: Intrinsics,
}

/// The rotation that turns the direction of `point_in_camera` into the optical axis (+z) by the
/// smallest turn, then rolls by `roll_rad` about that axis.
pub fn virtual_from_camera(point_in_camera: &Point3, roll_rad: Real) -> Result<Mat3> {
    let dir = point_in_camera.coords;
    let norm = dir.norm();
    if !(norm.is_finite() && norm > 0.0) || dir.z <= 0.0 {
        return Err(Error::invalid(
            "crop.center",
            "the object centre must be finite and in front of the camera",
        ));
    }
    let z = Vec3::z();
    let to_axis = nalgebra::UnitQuaternion::rotation_between(&(dir / norm), &z)
        .unwrap_or_else(nalgebra::UnitQuaternion::identity);
    let roll = nalgebra::UnitQuaternion::from_axis_angle(&Vec3::z_axis(), roll_rad);
    Ok((roll * to_axis).to_rotation_matrix().into_inner())
}

impl CropWindow {
    /// A crop centred on `center_in_camera`, rolled by `roll_rad`, where `extent` (same unit as the
    /// point, e.g. `scale · d̂`) spans `side_px` pixels at the centre's distance.
    pub fn looking_at(
        intrinsics: &Intrinsics,
        center_in_camera: &Point3,
        extent: Real,
        roll_rad: Real,
        side_px: u32,
    ) -> Result<Self> {
        if !(extent.is_finite() && extent > 0.0) {
            return Err(Error::invalid(
                "crop.extent",
                format!("must be finite and > 0, got {extent}"),
            ));
        }
        if side_px < 8 {
            return Err(Error::invalid("crop.side_px", "must be at least 8"));
        }
        let rot = virtual_from_camera(center_in_camera, roll_rad)?;
        let distance = center_in_camera.coords.norm() as f64;
        Ok(Self {
            virtual_from_camera: rot,
            focal_px: side_px as f64 * distance / extent as f64,
            side_px,
            intrinsics: *intrinsics,
        })
    }

    /// A crop around an object at `camera_from_object` (its translation is the centre).
    pub fn for_pose(
        intrinsics: &Intrinsics,
        camera_from_object: &Iso3,
        extent: Real,
        roll_rad: Real,
        side_px: u32,
    ) -> Result<Self> {
        let center = Point3::from(camera_from_object.translation.vector);
        Self::looking_at(intrinsics, &center, extent, roll_rad, side_px)
    }

    /// Principal point of the virtual camera (the crop centre), crop pixels.
    pub fn center_px(&self) -> f64 {
        self.side_px as f64 / 2.0 - 0.5
    }

    /// Source-image pixel seen by crop pixel (x, y); `None` when it looks behind the camera.
    pub fn to_image(&self, x: f64, y: f64) -> Option<(f64, f64)> {
        let c = self.center_px();
        let ray_virtual = Vec3::new(
            ((x - c) / self.focal_px) as Real,
            ((y - c) / self.focal_px) as Real,
            1.0,
        );
        let ray_camera = self.virtual_from_camera.transpose() * ray_virtual;
        self.intrinsics.project(&Point3::from(ray_camera))
    }

    /// Crop pixel where a camera-frame point appears; `None` behind the virtual camera.
    pub fn project_camera_point(&self, point_in_camera: &Point3) -> Option<(f64, f64)> {
        let p = self.virtual_from_camera * point_in_camera.coords;
        if p.z <= 0.0 {
            return None;
        }
        let c = self.center_px();
        Some((
            self.focal_px * p.x as f64 / p.z as f64 + c,
            self.focal_px * p.y as f64 / p.z as f64 + c,
        ))
    }

    /// The pose seen by the virtual camera: `virtual_from_object` rotation of a camera-frame pose.
    pub fn virtual_rotation(&self, camera_from_object: &Iso3) -> Mat3 {
        self.virtual_from_camera
            * camera_from_object
                .rotation
                .to_rotation_matrix()
                .into_inner()
    }

    /// Cuts the crop out of `rgb` with bilinear sampling; pixels that see outside the image, or
    /// outside `mask` (row-major, one flag per source pixel) when given, become [`CROP_FILL`].
    pub fn cut(&self, rgb: &RgbImage, mask: Option<&[bool]>) -> Result<RgbImage> {
        let (w, h) = (rgb.width(), rgb.height());
        if let Some(m) = mask {
            if m.len() != w as usize * h as usize {
                return Err(Error::invalid(
                    "crop.mask",
                    format!("has {} values, expected {w}×{h}", m.len()),
                ));
            }
        }
        let side = self.side_px;
        let mut out = RgbImage::from_pixel(side, side, Rgb(CROP_FILL));
        let raw = rgb.as_raw();
        // What `to_image` computes per pixel, with its per-column and per-row parts and the
        // transposed rotation hoisted out of the loops (the same operations, so the same bits).
        let c = self.center_px();
        let ray = |i: u32| ((i as f64 - c) / self.focal_px) as Real;
        let ray_x: Vec<Real> = (0..side).map(ray).collect();
        let camera_from_virtual = self.virtual_from_camera.transpose();
        // Rows are independent: cut them on all cores (the same pixels as one at a time).
        out.par_chunks_mut(3 * side as usize)
            .enumerate()
            .for_each(|(y, row)| {
                let ray_y = ray(y as u32);
                for (px, &rx) in row.chunks_exact_mut(3).zip(&ray_x) {
                    let ray_camera = camera_from_virtual * Vec3::new(rx, ray_y, 1.0);
                    let Some((u, v)) = self.intrinsics.project(&Point3::from(ray_camera)) else {
                        continue;
                    };
                    if !(u >= 0.0 && v >= 0.0 && u <= (w - 1) as f64 && v <= (h - 1) as f64) {
                        continue;
                    }
                    if let Some(m) = mask {
                        let (ui, vi) = (
                            round_non_negative(u) as usize,
                            round_non_negative(v) as usize,
                        );
                        if !m[vi * w as usize + ui] {
                            continue;
                        }
                    }
                    px.copy_from_slice(&bilinear(raw, w, h, u, v));
                }
            });
        Ok(out)
    }
}

/// `x.round()` (halves away from zero) for `0 ≤ x < 2³²`, exactly, without a call: the
/// baseline x86-64 target has no rounding instruction, so `f64::round`/`floor` are libm calls,
/// and the crops make several per pixel (registration cuts 240 crops of 224² pixels).
/// `x − trunc(x)` is exact in that range, so the comparison decides as `round` does.
#[inline]
fn round_non_negative(x: f64) -> f64 {
    let t = x as u32 as f64;
    if x - t >= 0.5 {
        t + 1.0
    } else {
        t
    }
}

/// Bilinear RGB sample at (u, v), which must lie inside the image.
fn bilinear(raw: &[u8], w: u32, h: u32, u: f64, v: f64) -> [u8; 3] {
    // For 0 ≤ u, v the truncating conversion is the floor (and needs no libm call).
    let (u0, v0) = (u as u32, v as u32);
    let (u1, v1) = ((u0 + 1).min(w - 1), (v0 + 1).min(h - 1));
    let (fu, fv) = (u - u0 as f64, v - v0 as f64);
    let at =
        |uu: u32, vv: u32, c: usize| raw[3 * (vv as usize * w as usize + uu as usize) + c] as f64;
    let mut px = [0u8; 3];
    for (c, p) in px.iter_mut().enumerate() {
        let top = at(u0, v0, c) * (1.0 - fu) + at(u1, v0, c) * fu;
        let bottom = at(u0, v1, c) * (1.0 - fu) + at(u1, v1, c) * fu;
        // Every term is ≥ 0, so the sum is too.
        *p = round_non_negative(top * (1.0 - fv) + bottom * fv).clamp(0.0, 255.0) as u8;
    }
    px
}

/// The contract's ROI for an object at `camera_from_object` (metres): centre = projection of the
/// translation, side = d̂·f / z (f the mean focal length).
pub fn roi_for_pose(
    intrinsics: &Intrinsics,
    camera_from_object: &Iso3,
    diameter: Real,
) -> Option<crate::engine::contract::Roi> {
    let t = Point3::from(camera_from_object.translation.vector);
    let (u, v) = intrinsics.project(&t)?;
    let f = 0.5 * (intrinsics.fx + intrinsics.fy);
    Some(crate::engine::contract::Roi {
        center_u_px: u as f32,
        center_v_px: v as f32,
        size_px: (diameter as f64 * f / t.z as f64) as f32,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn intrinsics() -> Intrinsics {
        Intrinsics {
            fx: 500.0,
            fy: 500.0,
            cx: 160.0,
            cy: 120.0,
        }
    }

    /// An image whose colour encodes the pixel position, so crops can be checked pixel by pixel.
    fn gradient_image() -> RgbImage {
        RgbImage::from_fn(320, 240, |u, v| Rgb([(u % 256) as u8, v as u8, 40]))
    }

    #[test]
    fn centred_crop_maps_its_centre_to_the_object_centre() {
        let k = intrinsics();
        let centre = Point3::new(0.05, -0.02, 0.5);
        let win = CropWindow::looking_at(&k, &centre, 0.2, 0.0, 64).unwrap();
        let (u, v) = win.to_image(win.center_px(), win.center_px()).unwrap();
        let (eu, ev) = k.project(&centre).unwrap();
        assert!(
            (u - eu).abs() < 1e-3 && (v - ev).abs() < 1e-3,
            "{u},{v} vs {eu},{ev}"
        );
        // A point at the centre projects back to the crop centre, and the extent spans the crop.
        let (x, y) = win.project_camera_point(&centre).unwrap();
        assert!((x - win.center_px()).abs() < 1e-3 && (y - win.center_px()).abs() < 1e-3);
        assert!((win.focal_px - 64.0 * centre.coords.norm() as f64 / 0.2).abs() < 1e-3);
    }

    #[test]
    fn roll_rotates_the_crop_content() {
        let k = intrinsics();
        let centre = Point3::new(0.0, 0.0, 0.5);
        let straight = CropWindow::looking_at(&k, &centre, 0.2, 0.0, 64).unwrap();
        let rolled =
            CropWindow::looking_at(&k, &centre, 0.2, std::f32::consts::FRAC_PI_2, 64).unwrap();
        // A point right of the centre appears right in the straight crop and on the vertical
        // through the centre in the rolled one.
        let p = Point3::new(0.05, 0.0, 0.5);
        let (x0, y0) = straight.project_camera_point(&p).unwrap();
        let (x1, y1) = rolled.project_camera_point(&p).unwrap();
        let c = straight.center_px();
        assert!(x0 > c + 5.0 && (y0 - c).abs() < 1e-3);
        assert!((x1 - c).abs() < 1e-3 && (y1 - c).abs() > 5.0);
    }

    #[test]
    fn cut_samples_the_source_and_masks() {
        let img = gradient_image();
        let k = intrinsics();
        let centre = Point3::new(0.0, 0.0, 0.5);
        let win = CropWindow::looking_at(&k, &centre, 0.064, 0.0, 32).unwrap();
        let crop = win.cut(&img, None).unwrap();
        // Crop pixel (x, y) sees image pixel (to_image(x, y)); the gradient tells which.
        let (u, v) = win.to_image(3.0, 20.0).unwrap();
        let px = crop.get_pixel(3, 20).0;
        assert!((px[0] as f64 - u).abs() <= 1.0 && (px[1] as f64 - v).abs() <= 1.0);
        let mask = vec![false; 320 * 240];
        let masked = win.cut(&img, Some(&mask)).unwrap();
        assert!(masked.pixels().all(|p| p.0 == CROP_FILL));
        assert!(win.cut(&img, Some(&mask[1..])).is_err());
    }

    /// The hoisted, row-parallel cut is pixel for pixel the plain per-pixel definition.
    #[test]
    fn cut_equals_the_per_pixel_definition() {
        let img = gradient_image();
        let k = intrinsics();
        let mask: Vec<bool> = (0..320 * 240).map(|i| (i / 7) % 3 != 0).collect();
        for (centre, roll) in [
            (Point3::new(0.01, -0.02, 0.4), 0.7),
            (Point3::new(-0.15, 0.1, 0.3), -2.0),
        ] {
            let win = CropWindow::looking_at(&k, &centre, 0.1, roll, 48).unwrap();
            for m in [None, Some(mask.as_slice())] {
                let crop = win.cut(&img, m).unwrap();
                for y in 0..48 {
                    for x in 0..48 {
                        let mut want = CROP_FILL;
                        if let Some((u, v)) = win.to_image(x as f64, y as f64) {
                            let inside = u >= 0.0 && v >= 0.0 && u <= 319.0 && v <= 239.0;
                            let kept = inside
                                && m.is_none_or(|m| {
                                    m[v.round() as usize * 320 + u.round() as usize]
                                });
                            if kept {
                                want = bilinear(img.as_raw(), 320, 240, u, v);
                            }
                        }
                        assert_eq!(crop.get_pixel(x, y).0, want, "pixel ({x}, {y})");
                    }
                }
            }
        }
    }

    /// The call-free rounding is `f64::round` and the truncation `f64::floor` on the values
    /// the crops meet (halves, near-halves, integers, the image edge, pixel values).
    #[test]
    fn call_free_rounding_equals_libm() {
        let mut xs = vec![0.0, 0.5, 1.5, 2.5, 254.5, 255.0, 639.0, 639.5, 4e9];
        for k in 0..2000u32 {
            let base = k as f64 * 0.3217;
            let half = k as f64 + 0.5;
            let (up, down) = (
                |x: f64| f64::from_bits(x.to_bits() + 1),
                |x: f64| f64::from_bits(x.to_bits().saturating_sub(1)),
            );
            xs.extend([base, up(base), down(base), half, up(half), down(half)]);
        }
        for x in xs {
            assert_eq!(round_non_negative(x).to_bits(), x.round().to_bits(), "{x}");
            assert_eq!(x as u32, x.floor() as u32, "{x}");
        }
    }

    #[test]
    fn bad_windows_are_rejected() {
        let k = intrinsics();
        let behind = Point3::new(0.0, 0.0, -1.0);
        assert!(CropWindow::looking_at(&k, &behind, 0.1, 0.0, 64).is_err());
        let p = Point3::new(0.0, 0.0, 1.0);
        assert!(CropWindow::looking_at(&k, &p, 0.0, 0.0, 64).is_err());
        assert!(CropWindow::looking_at(&k, &p, f32::NAN, 0.0, 64).is_err());
        assert!(CropWindow::looking_at(&k, &p, 0.1, 0.0, 2).is_err());
    }

    #[test]
    fn roi_follows_the_pose() {
        let k = intrinsics();
        let pose = Iso3::translation(0.0, 0.0, 0.5);
        let roi = roi_for_pose(&k, &pose, 0.2).unwrap();
        assert_eq!((roi.center_u_px, roi.center_v_px), (160.0, 120.0));
        assert!((roi.size_px - 200.0).abs() < 1e-3);
    }
}
