//! Point clouds in metres: back-projection of depth images (organised and unorganised), input
//! validation shared by every algorithm, and voxel-grid downsampling.

use crate::error::{Error, Result};
use crate::frame::{DepthMm, RgbdFrame};
use crate::math::{Intrinsics, Iso3, Point3, Vec3};
use crate::units::m_from_mm_f64;

/// An unorganised cloud; `normals` and `colors`, when present, have one entry per point.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PointCloud {
    /// Positions in metres, in the frame the owner's variable name says.
    pub points: Vec<Point3>,
    /// Unit normals, if estimated or read.
    pub normals: Option<Vec<Vec3>>,
    /// 8-bit RGB colours, if known.
    pub colors: Option<Vec<[u8; 3]>>,
}

impl PointCloud {
    /// A cloud of bare positions.
    pub fn from_points(points: Vec<Point3>) -> Self {
        Self {
            points,
            normals: None,
            colors: None,
        }
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// True when there are no points.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Checks attribute lengths and finiteness, so algorithms can index without further checks.
    pub fn validate(&self, field: &str) -> Result<()> {
        check_points(&self.points, field)?;
        if let Some(n) = &self.normals {
            if n.len() != self.points.len() {
                return Err(Error::invalid(
                    format!("{field}.normals"),
                    format!("{} normals for {} points", n.len(), self.points.len()),
                ));
            }
            if n.iter()
                .any(|v| !(v.x.is_finite() && v.y.is_finite() && v.z.is_finite()))
            {
                return Err(Error::invalid(
                    format!("{field}.normals"),
                    "contains NaN or infinite values",
                ));
            }
        }
        if let Some(c) = &self.colors {
            if c.len() != self.points.len() {
                return Err(Error::invalid(
                    format!("{field}.colors"),
                    format!("{} colours for {} points", c.len(), self.points.len()),
                ));
            }
        }
        Ok(())
    }

    /// The same cloud moved by `to_from_this` (points and normals), e.g. `object_from_camera`.
    pub fn transformed(&self, to_from_this: &Iso3) -> Self {
        Self {
            points: self.points.iter().map(|p| to_from_this * p).collect(),
            normals: self
                .normals
                .as_ref()
                .map(|n| n.iter().map(|v| to_from_this.rotation * v).collect()),
            colors: self.colors.clone(),
        }
    }
}

/// Rejects clouds no registration can use: empty, fewer than 3 points, NaN/inf, or all points
/// (nearly) collinear.
pub fn check_registrable(points: &[Point3], field: &str) -> Result<()> {
    check_points(points, field)?;
    if points.len() < 3 {
        return Err(Error::invalid(
            field,
            format!("needs at least 3 points, got {}", points.len()),
        ));
    }
    let (_, cov) = mean_and_covariance(points.iter());
    let eig = cov.symmetric_eigen();
    let mut ev: Vec<f64> = eig.eigenvalues.iter().copied().collect();
    ev.sort_by(|a, b| b.total_cmp(a));
    // Collinear (or coincident) points leave the rotation about their line undetermined.
    if ev[0] <= 0.0 || ev[1] <= ev[0] * 1e-8 {
        return Err(Error::invalid(
            field,
            "points are collinear or coincident; rotation is undetermined",
        ));
    }
    Ok(())
}

/// Non-empty and finite.
pub fn check_points(points: &[Point3], field: &str) -> Result<()> {
    if points.is_empty() {
        return Err(Error::invalid(field, "cloud is empty"));
    }
    if let Some(i) = points
        .iter()
        .position(|p| !(p.x.is_finite() && p.y.is_finite() && p.z.is_finite()))
    {
        return Err(Error::invalid(
            field,
            format!("point {i} has NaN or infinite coordinates"),
        ));
    }
    Ok(())
}

/// Mean and covariance accumulated in f64 (float sums over thousands of points drift in f32).
pub fn mean_and_covariance<'a>(
    points: impl Iterator<Item = &'a Point3> + Clone,
) -> (nalgebra::Vector3<f64>, nalgebra::Matrix3<f64>) {
    let mut n = 0usize;
    let mut sum = nalgebra::Vector3::<f64>::zeros();
    let mut outer = nalgebra::Matrix3::<f64>::zeros();
    for p in points {
        let v = nalgebra::Vector3::new(p.x as f64, p.y as f64, p.z as f64);
        sum += v;
        outer += v * v.transpose();
        n += 1;
    }
    if n == 0 {
        return (sum, outer);
    }
    let mean = sum / n as f64;
    (mean, outer / n as f64 - mean * mean.transpose())
}

/// A depth image lifted to 3D, pixel layout kept: `points[v * width + u]`, NaN where invalid.
#[derive(Debug, Clone)]
pub struct OrganizedCloud {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// `point_in_camera` per pixel in metres; all-NaN marks "no measurement or masked out".
    pub points: Vec<Point3>,
}

impl OrganizedCloud {
    /// True when the pixel holds a measurement.
    pub fn is_valid(&self, u: u32, v: u32) -> bool {
        self.points[(v * self.width + u) as usize].z.is_finite()
    }

    /// The valid points only, in row-major pixel order.
    pub fn to_unorganized(&self) -> PointCloud {
        PointCloud::from_points(
            self.points
                .iter()
                .filter(|p| p.z.is_finite())
                .copied()
                .collect(),
        )
    }
}

fn check_intrinsics(k: &Intrinsics) -> Result<()> {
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
    Ok(())
}

fn check_mask(mask: Option<&[bool]>, n: usize) -> Result<()> {
    if let Some(m) = mask {
        if m.len() != n {
            return Err(Error::invalid(
                "mask",
                format!("has {} values, expected {n} (one per pixel)", m.len()),
            ));
        }
    }
    Ok(())
}

/// Back-projects every pixel with depth > 0 (and inside `mask`, if given) to `point_in_camera`
/// in metres, keeping the image layout.
pub fn organized_from_depth(
    depth: &DepthMm,
    intrinsics: &Intrinsics,
    mask: Option<&[bool]>,
) -> Result<OrganizedCloud> {
    check_intrinsics(intrinsics)?;
    let n = depth.width as usize * depth.height as usize;
    if depth.data.len() != n {
        return Err(Error::invalid(
            "depth",
            format!("buffer has {} values, expected {n}", depth.data.len()),
        ));
    }
    check_mask(mask, n)?;
    let nan = Point3::new(f32::NAN, f32::NAN, f32::NAN);
    let w = depth.width as usize;
    let points = depth
        .data
        .iter()
        .enumerate()
        .map(|(i, &d_mm)| {
            let inside = mask.is_none_or(|m| m[i]);
            if !inside || !d_mm.is_finite() || d_mm <= 0.0 {
                return nan;
            }
            let (u, v) = ((i % w) as f64, (i / w) as f64);
            intrinsics.back_project(u, v, m_from_mm_f64(d_mm))
        })
        .collect();
    Ok(OrganizedCloud {
        width: depth.width,
        height: depth.height,
        points,
    })
}

/// Back-projects valid (and masked-in) pixels to an unorganised cloud of `point_in_camera` in metres.
pub fn from_depth(
    depth: &DepthMm,
    intrinsics: &Intrinsics,
    mask: Option<&[bool]>,
) -> Result<PointCloud> {
    Ok(organized_from_depth(depth, intrinsics, mask)?.to_unorganized())
}

/// Same as [`from_depth`] from raw sensor values (raw × `depth_scale_mm` = mm).
pub fn from_raw_depth(
    width: u32,
    height: u32,
    raw: &[u16],
    depth_scale_mm: f64,
    intrinsics: &Intrinsics,
    mask: Option<&[bool]>,
) -> Result<PointCloud> {
    let depth = DepthMm::from_raw_u16(width, height, raw, depth_scale_mm)?;
    from_depth(&depth, intrinsics, mask)
}

/// Back-projects an RGB-D frame with colours: the cloud the fusion and the query stage start from.
pub fn from_rgbd(frame: &RgbdFrame, mask: Option<&[bool]>) -> Result<PointCloud> {
    let org = organized_from_depth(&frame.depth_mm, &frame.intrinsics, mask)?;
    let mut points = Vec::new();
    let mut colors = Vec::new();
    for (i, p) in org.points.iter().enumerate() {
        if p.z.is_finite() {
            points.push(*p);
            let (u, v) = (i as u32 % org.width, i as u32 / org.width);
            colors.push(frame.rgb.get_pixel(u, v).0);
        }
    }
    Ok(PointCloud {
        points,
        normals: None,
        colors: Some(colors),
    })
}

/// Integer voxel coordinates packed in one u64 (21 bits per axis, offset to be non-negative).
#[inline]
pub(crate) fn voxel_key(p: &Point3, origin: &Point3, inv_voxel: f32) -> u64 {
    let ix = ((p.x - origin.x) * inv_voxel).floor() as u64 & 0x1F_FFFF;
    let iy = ((p.y - origin.y) * inv_voxel).floor() as u64 & 0x1F_FFFF;
    let iz = ((p.z - origin.z) * inv_voxel).floor() as u64 & 0x1F_FFFF;
    (ix << 42) | (iy << 21) | iz
}

/// Groups point indices by voxel: returns (sorted index order, run boundaries), deterministic.
pub(crate) fn voxel_runs(points: &[Point3], voxel_m: f32) -> Result<(Vec<u32>, Vec<usize>)> {
    if !(voxel_m.is_finite() && voxel_m > 0.0) {
        return Err(Error::invalid(
            "voxel_size",
            format!("must be finite and > 0, got {voxel_m}"),
        ));
    }
    check_points(points, "points")?;
    let mut lo = points[0];
    let mut hi = points[0];
    for p in points {
        lo = lo.inf(p);
        hi = hi.sup(p);
    }
    let inv = 1.0 / voxel_m;
    let span = (hi - lo).max() * inv;
    if span >= (1u64 << 21) as f32 {
        return Err(Error::invalid(
            "voxel_size",
            format!(
                "{voxel_m} m is too small for a cloud spanning {} m",
                span * voxel_m
            ),
        ));
    }
    let mut keyed: Vec<(u64, u32)> = points
        .iter()
        .enumerate()
        .map(|(i, p)| (voxel_key(p, &lo, inv), i as u32))
        .collect();
    keyed.sort_unstable();
    let mut starts = Vec::with_capacity(keyed.len() / 2 + 1);
    for i in 0..keyed.len() {
        if i == 0 || keyed[i].0 != keyed[i - 1].0 {
            starts.push(i);
        }
    }
    starts.push(keyed.len());
    Ok((keyed.into_iter().map(|(_, i)| i).collect(), starts))
}

/// Voxel-grid downsampling: one point per occupied voxel of side `voxel_m`, at the mean of its
/// points; normals (renormalised) and colours are averaged too.
pub fn voxel_downsample(cloud: &PointCloud, voxel_m: f32) -> Result<PointCloud> {
    cloud.validate("cloud")?;
    let (order, starts) = voxel_runs(&cloud.points, voxel_m)?;
    let runs = starts.len() - 1;
    let mut points = Vec::with_capacity(runs);
    let mut normals = cloud.normals.as_ref().map(|_| Vec::with_capacity(runs));
    let mut colors = cloud.colors.as_ref().map(|_| Vec::with_capacity(runs));
    for r in 0..runs {
        let idx = &order[starts[r]..starts[r + 1]];
        let inv_n = 1.0 / idx.len() as f64;
        let mut s = [0f64; 3];
        for &i in idx {
            let p = &cloud.points[i as usize];
            s[0] += p.x as f64;
            s[1] += p.y as f64;
            s[2] += p.z as f64;
        }
        points.push(Point3::new(
            (s[0] * inv_n) as f32,
            (s[1] * inv_n) as f32,
            (s[2] * inv_n) as f32,
        ));
        if let (Some(out), Some(src)) = (normals.as_mut(), cloud.normals.as_ref()) {
            let sum: Vec3 = idx.iter().map(|&i| src[i as usize]).sum();
            let n = sum.norm();
            out.push(if n > 1e-12 {
                sum / n
            } else {
                src[idx[0] as usize]
            });
        }
        if let (Some(out), Some(src)) = (colors.as_mut(), cloud.colors.as_ref()) {
            let mut c = [0u32; 3];
            for &i in idx {
                for k in 0..3 {
                    c[k] += src[i as usize][k] as u32;
                }
            }
            let n = idx.len() as u32;
            out.push([
                ((c[0] + n / 2) / n) as u8,
                ((c[1] + n / 2) / n) as u8,
                ((c[2] + n / 2) / n) as u8,
            ]);
        }
    }
    Ok(PointCloud {
        points,
        normals,
        colors,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn k() -> Intrinsics {
        Intrinsics {
            fx: 500.0,
            fy: 500.0,
            cx: 2.0,
            cy: 1.5,
        }
    }

    #[test]
    fn back_projection_in_metres_with_mask_and_holes() {
        let raw: Vec<u16> = (0..12).map(|i| if i == 5 { 0 } else { 1000 }).collect();
        let mask: Vec<bool> = (0..12).map(|i| i != 0).collect();
        let org = organized_from_depth(
            &DepthMm::from_raw_u16(4, 3, &raw, 1.0).unwrap(),
            &k(),
            Some(&mask),
        )
        .unwrap();
        assert!(!org.is_valid(0, 0) && !org.is_valid(1, 1) && org.is_valid(2, 1));
        let p = org.points[6]; // u=2, v=1
        assert!((p.z - 1.0).abs() < 1e-6 && (p.x).abs() < 1e-6 && (p.y + 0.001).abs() < 1e-6);
        let c = from_raw_depth(4, 3, &raw, 0.5, &k(), None).unwrap();
        assert_eq!(c.len(), 11);
        assert!((c.points[0].z - 0.5).abs() < 1e-6);
    }

    #[test]
    fn degenerate_depth_inputs_are_errors() {
        let raw = vec![1000u16; 12];
        let err = from_raw_depth(4, 3, &raw, 0.0, &k(), None).unwrap_err();
        assert!(err.to_string().contains("depth_scale"));
        assert!(from_raw_depth(4, 3, &raw[..11], 1.0, &k(), None).is_err());
        let bad_mask = vec![true; 3];
        let d = DepthMm::from_raw_u16(4, 3, &raw, 1.0).unwrap();
        assert!(from_depth(&d, &k(), Some(&bad_mask))
            .unwrap_err()
            .to_string()
            .contains("mask"));
        let mut kk = k();
        kk.fx = 0.0;
        assert!(from_depth(&d, &kk, None).is_err());
    }

    #[test]
    fn voxel_downsample_averages() {
        let mut c = PointCloud::from_points(vec![
            Point3::new(0.001, 0.001, 0.001),
            Point3::new(0.003, 0.003, 0.003),
            Point3::new(0.011, 0.0, 0.0),
        ]);
        c.colors = Some(vec![[0, 0, 0], [10, 20, 30], [255, 255, 255]]);
        let d = voxel_downsample(&c, 0.005).unwrap();
        assert_eq!(d.len(), 2);
        assert!((d.points[0] - Point3::new(0.002, 0.002, 0.002)).norm() < 1e-6);
        assert_eq!(d.colors.unwrap()[0], [5, 10, 15]);
        assert!(voxel_downsample(&c, 0.0).is_err());
        assert!(voxel_downsample(&PointCloud::default(), 0.005).is_err());
    }

    #[test]
    fn registrable_checks() {
        let line: Vec<Point3> = (0..10).map(|i| Point3::new(i as f32, 0.0, 0.0)).collect();
        assert!(check_registrable(&line, "source")
            .unwrap_err()
            .to_string()
            .contains("collinear"));
        assert!(check_registrable(&line[..2], "source").is_err());
        let nan = vec![Point3::new(f32::NAN, 0.0, 0.0); 4];
        assert!(check_registrable(&nan, "source").is_err());
        let tri = vec![
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(1.0, 0.0, 0.0),
            Point3::new(0.0, 1.0, 0.0),
        ];
        assert!(check_registrable(&tri, "source").is_ok());
    }
}
