//! Surface normals by PCA over each point's neighbourhood, with a consistent sign, because FPFH
//! and point-to-plane ICP both read the normal's direction.

use rayon::prelude::*;

use super::cloud::{check_points, mean_and_covariance};
use super::kdtree::KdTree;
use crate::error::{Error, Result};
use crate::math::{Point3, Vec3};

/// Neighbourhood of the PCA: up to `max_nn` nearest points within `radius_m` (Open3D's hybrid search).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NormalParams {
    /// Search radius in metres; default 0.01 (2 × a 5 mm voxel).
    pub radius_m: f32,
    /// Most neighbours used; default 30.
    pub max_nn: usize,
}

impl Default for NormalParams {
    fn default() -> Self {
        Self {
            radius_m: 0.01,
            max_nn: 30,
        }
    }
}

/// How the sign of each normal is chosen.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Orientation<'a> {
    /// Normals point toward this location (the camera centre in the cloud's frame).
    TowardViewpoint(Point3),
    /// Each normal agrees in sign with the given prior normal (e.g. averaged ones from a mesh).
    LikePrior(&'a [Vec3]),
    /// Away from the cloud's centroid: a fallback for whole-object clouds without a viewpoint.
    AwayFromCentroid,
}

/// Estimates one unit normal per point. Points with fewer than 3 neighbours get the normal of
/// the viewing direction / prior (or +z), so the output always has one finite normal per point.
pub fn estimate_normals(
    points: &[Point3],
    tree: &KdTree,
    params: &NormalParams,
    orientation: Orientation<'_>,
) -> Result<Vec<Vec3>> {
    check_points(points, "points")?;
    if !(params.radius_m.is_finite() && params.radius_m > 0.0) || params.max_nn < 3 {
        return Err(Error::invalid(
            "normal_params",
            "radius must be > 0 and max_nn >= 3",
        ));
    }
    if let Orientation::LikePrior(prior) = orientation {
        if prior.len() != points.len() {
            return Err(Error::invalid(
                "prior_normals",
                format!("{} normals for {} points", prior.len(), points.len()),
            ));
        }
    }
    let centroid = {
        let (m, _) = mean_and_covariance(points.iter());
        Point3::new(m.x as f32, m.y as f32, m.z as f32)
    };
    let normals = points
        .par_iter()
        .enumerate()
        .map_init(
            || Vec::with_capacity(params.max_nn * 4),
            |buf, (i, p)| {
                tree.hybrid_into(p, params.radius_m, params.max_nn, buf);
                let reference = match orientation {
                    Orientation::TowardViewpoint(v) => v - p,
                    Orientation::LikePrior(prior) => prior[i],
                    Orientation::AwayFromCentroid => p - centroid,
                };
                let mut n = if buf.len() >= 3 {
                    pca_normal(buf.iter().map(|&(j, _)| &points[j])).unwrap_or(reference)
                } else {
                    reference
                };
                if n.dot(&reference) < 0.0 {
                    n = -n;
                }
                let len = n.norm();
                if len > 1e-12 && len.is_finite() {
                    n / len
                } else {
                    Vec3::z()
                }
            },
        )
        .collect();
    Ok(normals)
}

/// The eigenvector of the smallest covariance eigenvalue; `None` when the neighbourhood is degenerate.
pub fn pca_normal<'a>(neighbours: impl Iterator<Item = &'a Point3> + Clone) -> Option<Vec3> {
    let (_, cov) = mean_and_covariance(neighbours);
    if !cov.iter().all(|v| v.is_finite()) || cov.norm() <= 0.0 {
        return None;
    }
    let eig = cov.symmetric_eigen();
    let (imin, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))?;
    let v = eig.eigenvectors.column(imin);
    Some(Vec3::new(v.x as f32, v.y as f32, v.z as f32))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plane_normals_face_the_viewpoint() {
        let pts: Vec<Point3> = (0..400)
            .map(|i| Point3::new((i % 20) as f32 * 0.002, (i / 20) as f32 * 0.002, 0.5))
            .collect();
        let tree = KdTree::new(&pts).unwrap();
        let n = estimate_normals(
            &pts,
            &tree,
            &NormalParams::default(),
            Orientation::TowardViewpoint(Point3::origin()),
        )
        .unwrap();
        assert!(n.iter().all(|v| (v.z + 1.0).abs() < 1e-4));
        let prior = vec![Vec3::z(); pts.len()];
        let n = estimate_normals(
            &pts,
            &tree,
            &NormalParams::default(),
            Orientation::LikePrior(&prior),
        )
        .unwrap();
        assert!(n.iter().all(|v| (v.z - 1.0).abs() < 1e-4));
    }

    #[test]
    fn sphere_normals_point_outward() {
        let pts: Vec<Point3> = (0..2000)
            .map(|i| {
                let t = i as f32 * 2.399_963;
                let z = 1.0 - 2.0 * (i as f32 + 0.5) / 2000.0;
                let r = (1.0 - z * z).sqrt();
                Point3::new(r * t.cos() * 0.05, r * t.sin() * 0.05, z * 0.05)
            })
            .collect();
        let tree = KdTree::new(&pts).unwrap();
        let n = estimate_normals(
            &pts,
            &tree,
            &NormalParams::default(),
            Orientation::AwayFromCentroid,
        )
        .unwrap();
        let worst = pts
            .iter()
            .zip(&n)
            .map(|(p, v)| p.coords.normalize().dot(v))
            .fold(1.0f32, f32::min);
        assert!(worst > 0.99, "worst cos {worst}");
    }
}
