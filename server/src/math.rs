//! Numeric aliases and camera intrinsics shared by every layer, so that one nalgebra version and
//! one scalar type are used throughout.

use serde::{Deserialize, Serialize};

/// Scalar of stored geometry: clouds and poses are f32; reductions accumulate in f64.
pub type Real = f32;
/// A point in some frame; the variable name says which (`point_in_camera`).
pub type Point3 = nalgebra::Point3<Real>;
/// A direction or offset.
pub type Vec3 = nalgebra::Vector3<Real>;
/// A 3×3 matrix (rotations, covariances).
pub type Mat3 = nalgebra::Matrix3<Real>;
/// A 4×4 matrix (homogeneous transforms as printed for users).
pub type Mat4 = nalgebra::Matrix4<Real>;
/// A rigid transform; names read right to left: `camera_from_object * point_in_object`.
pub type Iso3 = nalgebra::Isometry3<Real>;

/// Pinhole intrinsics in pixels (BOP `cam_K` = [fx 0 cx; 0 fy cy; 0 0 1]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
}

impl Intrinsics {
    /// Reads BOP's row-major 3×3 `cam_K`.
    pub fn from_cam_k(k: &[f64; 9]) -> Self {
        Self {
            fx: k[0],
            fy: k[4],
            cx: k[2],
            cy: k[5],
        }
    }

    /// BOP's row-major 3×3 `cam_K`.
    pub fn to_cam_k(&self) -> [f64; 9] {
        [self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0]
    }

    /// Projects a camera-frame point (any unit) to pixel coordinates; `None` behind the camera.
    pub fn project(&self, point_in_camera: &Point3) -> Option<(f64, f64)> {
        let z = point_in_camera.z as f64;
        if z <= 0.0 {
            return None;
        }
        Some((
            self.fx * point_in_camera.x as f64 / z + self.cx,
            self.fy * point_in_camera.y as f64 / z + self.cy,
        ))
    }

    /// Back-projects pixel (u, v) at depth z (same unit out as in).
    pub fn back_project(&self, u: f64, v: f64, z: f64) -> Point3 {
        Point3::new(
            ((u - self.cx) * z / self.fx) as Real,
            ((v - self.cy) * z / self.fy) as Real,
            z as Real,
        )
    }
}
