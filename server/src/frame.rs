//! An RGB-D frame as every layer sees it: colour, metric depth and intrinsics, already validated.

use crate::error::{Error, Result};
use crate::math::Intrinsics;

/// Depth in millimetres, row-major; 0 means "no measurement".
#[derive(Debug, Clone, PartialEq)]
pub struct DepthMm {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// `width * height` values in mm; 0 where the sensor gave nothing.
    pub data: Vec<f32>,
}

impl DepthMm {
    /// Converts raw sensor values (raw × `depth_scale_mm` = mm), rejecting a bad scale or size.
    pub fn from_raw_u16(width: u32, height: u32, raw: &[u16], depth_scale_mm: f64) -> Result<Self> {
        if !depth_scale_mm.is_finite() || depth_scale_mm <= 0.0 {
            return Err(Error::invalid(
                "depth_scale",
                format!("must be finite and > 0, got {depth_scale_mm}"),
            ));
        }
        let expected = (width as usize).checked_mul(height as usize);
        if expected != Some(raw.len()) {
            return Err(Error::invalid(
                "depth",
                format!("buffer has {} values, expected {width}×{height}", raw.len()),
            ));
        }
        let data = raw
            .iter()
            .map(|&r| (r as f64 * depth_scale_mm) as f32)
            .collect();
        Ok(Self {
            width,
            height,
            data,
        })
    }

    /// Depth at pixel (u, v) in mm; 0 when missing.
    #[inline]
    pub fn at(&self, u: u32, v: u32) -> f32 {
        self.data[(v * self.width + u) as usize]
    }
}

/// A colour image with aligned metric depth and the camera's intrinsics.
#[derive(Debug, Clone)]
pub struct RgbdFrame {
    /// 8-bit RGB, same size as `depth_mm`.
    pub rgb: image::RgbImage,
    /// Metric depth aligned to `rgb`.
    pub depth_mm: DepthMm,
    /// Pinhole intrinsics of both images.
    pub intrinsics: Intrinsics,
}

impl RgbdFrame {
    /// Builds a frame, checking that colour and depth sizes agree and intrinsics are finite and positive.
    pub fn new(rgb: image::RgbImage, depth_mm: DepthMm, intrinsics: Intrinsics) -> Result<Self> {
        if rgb.width() != depth_mm.width || rgb.height() != depth_mm.height {
            return Err(Error::invalid(
                "depth",
                format!(
                    "size {}×{} does not match rgb {}×{}",
                    depth_mm.width,
                    depth_mm.height,
                    rgb.width(),
                    rgb.height()
                ),
            ));
        }
        let k = intrinsics;
        for (name, v) in [("fx", k.fx), ("fy", k.fy), ("cx", k.cx), ("cy", k.cy)] {
            if !v.is_finite() {
                return Err(Error::invalid(
                    format!("intrinsics.{name}"),
                    "must be finite",
                ));
            }
        }
        if k.fx <= 0.0 || k.fy <= 0.0 {
            return Err(Error::invalid("intrinsics", "fx and fy must be > 0"));
        }
        if depth_mm.data.iter().any(|d| !d.is_finite() || *d < 0.0) {
            return Err(Error::invalid("depth", "values must be finite and >= 0"));
        }
        Ok(Self {
            rgb,
            depth_mm,
            intrinsics,
        })
    }

    /// Width in pixels.
    pub fn width(&self) -> u32 {
        self.rgb.width()
    }

    /// Height in pixels.
    pub fn height(&self) -> u32 {
        self.rgb.height()
    }
}
