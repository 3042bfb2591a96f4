//! Fusion of posed partial clouds into one canonical cloud in the object frame (registration step
//! 4 of the design): voxel merge, multi-view support filtering against every view's depth, the
//! object's body kept apart from clusters that leaked in through one view's mask, normals,
//! colours, and a diameter estimate that a few stray points cannot inflate.

use rayon::prelude::*;

use self::body::{object_body, BODY_LINK_VOXELS};
use super::cloud::{check_points, voxel_runs, PointCloud};
use super::kabsch::check_transform;
use super::kdtree::KdTree;
use super::normals::{estimate_normals, NormalParams, Orientation};
use crate::error::{Error, Result};
use crate::frame::DepthMm;
use crate::math::{Intrinsics, Iso3, Point3, Vec3};
use crate::units::m_from_mm;

/// One reference view: its (segmented) points, colours, pose and full depth for visibility checks.
#[derive(Debug, Clone, Copy)]
pub struct PosedView<'a> {
    /// Points of the object segment in this camera's frame, metres.
    pub points_in_camera: &'a [Point3],
    /// One colour per point, if known.
    pub colors: Option<&'a [[u8; 3]]>,
    /// Reference pose: `point_in_object = object_from_camera * point_in_camera`.
    pub object_from_camera: Iso3,
    /// This view's depth image (unmasked), used to test other views' points for free-space violations.
    pub depth_mm: &'a DepthMm,
    /// This view's intrinsics.
    pub intrinsics: Intrinsics,
    /// This view's object mask (row-major over `depth_mm`), if it has one: a view whose depth
    /// agrees with a point that falls outside its mask saw that surface and did not call it
    /// the object, so it does not count as support.
    pub mask: Option<&'a [bool]>,
}

/// Fusion settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FusionParams {
    /// Voxel side of the merge, metres; default 2 mm.
    pub voxel_m: f32,
    /// A point seen or confirmed by at least this many views is always kept; default 2.
    pub min_support: usize,
    /// Depth agreement band, metres: |z − z_observed| within it supports a point, closer than
    /// z_observed − band contradicts it (the view saw through it); default 5 mm.
    pub depth_tolerance_m: f32,
    /// Normal estimation on the fused cloud; default 6 mm / 30.
    pub normals: NormalParams,
}

impl Default for FusionParams {
    fn default() -> Self {
        Self {
            voxel_m: 0.002,
            min_support: 2,
            depth_tolerance_m: 0.005,
            normals: NormalParams {
                radius_m: 0.006,
                max_nn: 30,
            },
        }
    }
}

/// The fused object model.
#[derive(Debug, Clone)]
pub struct CanonicalCloud {
    /// `point_in_object` with normals (facing the cameras that saw them) and colours (if all views had them).
    pub cloud: PointCloud,
    /// Per point: views that observed it or whose depth agrees with it.
    pub support: Vec<u16>,
    /// Points removed by the support filter.
    pub dropped: usize,
    /// Points removed as clusters detached from the object's body ([`object_body`]).
    pub detached: usize,
    /// Robust object diameter, metres.
    pub diameter_m: f32,
}

fn check_view(i: usize, v: &PosedView<'_>) -> Result<()> {
    let field = format!("views[{i}]");
    check_points(v.points_in_camera, &format!("{field}.points_in_camera"))?;
    if let Some(c) = v.colors {
        if c.len() != v.points_in_camera.len() {
            return Err(Error::invalid(
                format!("{field}.colors"),
                format!(
                    "{} colours for {} points",
                    c.len(),
                    v.points_in_camera.len()
                ),
            ));
        }
    }
    check_transform(
        &v.object_from_camera,
        &format!("{field}.object_from_camera"),
    )?;
    let d = v.depth_mm;
    if d.data.len() != d.width as usize * d.height as usize {
        return Err(Error::invalid(
            format!("{field}.depth_mm"),
            "buffer size mismatch",
        ));
    }
    if let Some(m) = v.mask {
        if m.len() != d.data.len() {
            return Err(Error::invalid(
                format!("{field}.mask"),
                format!(
                    "{} values for a {}×{} depth image",
                    m.len(),
                    d.width,
                    d.height
                ),
            ));
        }
    }
    let k = v.intrinsics;
    if !(k.fx > 0.0
        && k.fy > 0.0
        && k.cx.is_finite()
        && k.cy.is_finite()
        && k.fx.is_finite()
        && k.fy.is_finite())
    {
        return Err(Error::invalid(
            format!("{field}.intrinsics"),
            "fx, fy must be finite and > 0",
        ));
    }
    Ok(())
}

/// Fuses posed views into the canonical cloud.
pub fn fuse_views(views: &[PosedView<'_>], params: &FusionParams) -> Result<CanonicalCloud> {
    if views.is_empty() {
        return Err(Error::invalid("views", "need at least one view"));
    }
    if views.len() > u16::MAX as usize {
        return Err(Error::invalid("views", "too many views"));
    }
    for (i, v) in views.iter().enumerate() {
        check_view(i, v)?;
    }
    let with_colors = views.iter().all(|v| v.colors.is_some());
    let mut points = Vec::new();
    let mut view_of = Vec::new();
    let mut colors = Vec::new();
    for (vi, v) in views.iter().enumerate() {
        for (k, p) in v.points_in_camera.iter().enumerate() {
            points.push(v.object_from_camera * p);
            view_of.push(vi as u16);
            if with_colors {
                colors.push(v.colors.map(|c| c[k]).unwrap_or([0; 3]));
            }
        }
    }
    let (order, starts) = voxel_runs(&points, params.voxel_m)?;
    let camera_from_object: Vec<Iso3> = views
        .iter()
        .map(|v| v.object_from_camera.inverse())
        .collect();
    let tol = params.depth_tolerance_m;
    // Per voxel: merged point, colour, first observing view, support, kept?
    let merged: Vec<(Point3, [u8; 3], u16, u16, bool)> = (0..starts.len() - 1)
        .into_par_iter()
        .map(|r| {
            let idx = &order[starts[r]..starts[r + 1]];
            let mut s = [0f64; 3];
            let mut c = [0u32; 3];
            let mut seen: Vec<u16> = Vec::with_capacity(4);
            for &i in idx {
                let p = points[i as usize];
                s[0] += p.x as f64;
                s[1] += p.y as f64;
                s[2] += p.z as f64;
                if with_colors {
                    for k in 0..3 {
                        c[k] += colors[i as usize][k] as u32;
                    }
                }
                seen.push(view_of[i as usize]);
            }
            seen.sort_unstable();
            seen.dedup();
            let n = idx.len() as f64;
            let p = Point3::new((s[0] / n) as f32, (s[1] / n) as f32, (s[2] / n) as f32);
            let nn = idx.len() as u32;
            let col = [c[0] / nn, c[1] / nn, c[2] / nn].map(|v| v as u8);
            let mut support = seen.len();
            let mut violations = 0usize;
            for (vi, v) in views.iter().enumerate() {
                if seen.binary_search(&(vi as u16)).is_ok() {
                    continue;
                }
                let pc = camera_from_object[vi] * p;
                let Some((u, vv)) = v.intrinsics.project(&pc) else {
                    continue;
                };
                if u < 0.0
                    || vv < 0.0
                    || u >= v.depth_mm.width as f64
                    || vv >= v.depth_mm.height as f64
                {
                    continue;
                }
                let z_obs = m_from_mm(v.depth_mm.at(u as u32, vv as u32));
                if z_obs.is_nan() || z_obs <= 0.0 {
                    continue;
                }
                if (pc.z - z_obs).abs() <= tol {
                    let w = v.depth_mm.width as usize;
                    let disowned = v.mask.is_some_and(|m| !m[vv as usize * w + u as usize]);
                    support += usize::from(!disowned);
                } else if pc.z < z_obs - tol {
                    violations += 1;
                }
            }
            // Drop what too few views back and more views contradict than support.
            let keep = support >= params.min_support || violations <= support;
            (p, col, seen[0], support.min(u16::MAX as usize) as u16, keep)
        })
        .collect();
    let dropped = merged.iter().filter(|m| !m.4).count();
    let supported: Vec<_> = merged.into_iter().filter(|m| m.4).collect();
    let in_body = object_body(
        &supported.iter().map(|m| m.0).collect::<Vec<_>>(),
        &supported.iter().map(|m| m.3).collect::<Vec<_>>(),
        BODY_LINK_VOXELS * params.voxel_m,
        params.min_support,
    )?;
    let kept: Vec<_> = supported
        .into_iter()
        .zip(&in_body)
        .filter_map(|(m, &b)| b.then_some(m))
        .collect();
    let detached = in_body.len() - kept.len();
    if kept.len() < 3 {
        return Err(Error::invalid(
            "views",
            format!("only {} points survive fusion", kept.len()),
        ));
    }
    let pts: Vec<Point3> = kept.iter().map(|m| m.0).collect();
    let eye: Vec<Point3> = views
        .iter()
        .map(|v| v.object_from_camera * Point3::origin())
        .collect();
    let prior: Vec<Vec3> = kept.iter().map(|m| eye[m.2 as usize] - m.0).collect();
    let tree = KdTree::new(&pts)?;
    let normals = estimate_normals(&pts, &tree, &params.normals, Orientation::LikePrior(&prior))?;
    let diameter_m = robust_diameter(&pts)?;
    Ok(CanonicalCloud {
        support: kept.iter().map(|m| m.3).collect(),
        dropped,
        detached,
        cloud: PointCloud {
            points: pts,
            normals: Some(normals),
            colors: with_colors.then(|| kept.iter().map(|m| m.1).collect()),
        },
        diameter_m,
    })
}

/// [`robust_diameter`] measures on at most this many points (an even subsample): dense enough
/// that a thin extremity keeps the points that mark its end.
const DIAMETER_MAX_POINTS: usize = 6000;

/// Fewer stray points than this cannot inflate [`robust_diameter`].
const DIAMETER_STRAY_POINTS: usize = 3;

/// Largest extent of a cloud, robust to a few outliers: over points, the k-th largest of each
/// point's k-th farthest distance (k = [`DIAMETER_STRAY_POINTS`]), so fewer than k stray points
/// cannot inflate it. Larger groups are for the fusion to remove (support filter, body); a
/// density-based outlier test here would trim the sparse ends of thin parts.
pub fn robust_diameter(points: &[Point3]) -> Result<f32> {
    check_points(points, "points")?;
    if points.len() < 2 {
        return Err(Error::invalid(
            "points",
            "need at least 2 points for a diameter",
        ));
    }
    let step = points.len().div_ceil(DIAMETER_MAX_POINTS);
    let inliers: Vec<Point3> = points.iter().step_by(step).copied().collect();
    let n = inliers.len();
    if n < 2 {
        return Err(Error::invalid(
            "points",
            "need at least 2 points for a diameter",
        ));
    }
    let k = DIAMETER_STRAY_POINTS.min(n - 1);
    let kth_far: Vec<f32> = inliers
        .par_iter()
        .map(|a| {
            let mut top: Vec<f32> = Vec::with_capacity(k + 1);
            for b in &inliers {
                let d = (a - b).norm_squared();
                if top.len() < k {
                    top.push(d);
                    if top.len() == k {
                        top.sort_by(|x, y| y.total_cmp(x));
                    }
                } else if d > top[k - 1] {
                    let pos = top.partition_point(|x| *x >= d);
                    top.insert(pos, d);
                    top.pop();
                }
            }
            if top.len() < k {
                top.sort_by(|x, y| y.total_cmp(x));
            }
            top.last().copied().unwrap_or(0.0)
        })
        .collect();
    let mut sorted = kth_far;
    sorted.sort_by(|x, y| y.total_cmp(x));
    Ok(sorted[(k - 1).min(sorted.len() - 1)].sqrt())
}

/// A view whose target extends this many times farther from the object origin than the
/// median view's is inconsistent with the others (see [`extent_consistent_views`]).
pub const MAX_EXTENT_PER_MEDIAN: f32 = 1.5;

/// Which views' target clouds agree in size: per view (`None` = no target), the 90th percentile
/// of its points' distance from the object origin (the reference pose's centre) in the object
/// frame; a view whose radius exceeds [`MAX_EXTENT_PER_MEDIAN`] × the median over the views is
/// rejected. It exists because a target segment merged with the support or a neighbour is often
/// wrong in a whole run of similar views (a low ring of viewpoints): too many for the per-point
/// support vote to outvote, and enough to inflate d̂. The median holds while fewer than half of
/// the views are wrong. With fewer than three targets every view is kept.
pub fn extent_consistent_views(points_in_object: &[Option<&[Point3]>]) -> Result<Vec<bool>> {
    let mut radii: Vec<Option<f32>> = Vec::with_capacity(points_in_object.len());
    for (i, v) in points_in_object.iter().enumerate() {
        radii.push(match v {
            Some(pts) if !pts.is_empty() => {
                check_points(pts, &format!("views[{i}]"))?;
                let mut d: Vec<f32> = pts.iter().map(|p| p.coords.norm()).collect();
                let k = ((d.len() - 1) as f32 * 0.9) as usize;
                let (_, r, _) = d.select_nth_unstable_by(k, |a, b| a.total_cmp(b));
                Some(*r)
            }
            _ => None,
        });
    }
    let mut known: Vec<f32> = radii.iter().flatten().copied().collect();
    if known.len() < 3 {
        return Ok(radii.iter().map(|r| r.is_some()).collect());
    }
    let mid = known.len() / 2;
    let (_, median, _) = known.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    let limit = *median * MAX_EXTENT_PER_MEDIAN;
    Ok(radii
        .iter()
        .map(|r| r.is_some_and(|r| r <= limit))
        .collect())
}

pub mod body;
pub mod segments;

#[cfg(test)]
mod tests;
