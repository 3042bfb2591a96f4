//! Least-squares rigid transforms from paired points (Kabsch / Umeyama without scale), in f64,
//! and the fitness measures every registration stage reports.

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use rayon::prelude::*;

use super::kdtree::KdTree;
use crate::error::{Error, Result};
use crate::math::{Iso3, Point3};

/// The rigid `target_from_source` minimising Σ w‖target − T·source‖²; `None` when the pairs do not
/// fix a rotation (fewer than 3 non-collinear pairs) or the weights vanish.
pub fn kabsch_weighted(pairs: impl Iterator<Item = (Point3, Point3, f64)> + Clone) -> Option<Iso3> {
    let mut wsum = 0f64;
    let mut cs = Vector3::<f64>::zeros();
    let mut ct = Vector3::<f64>::zeros();
    for (s, t, w) in pairs.clone() {
        wsum += w;
        cs += w * s.coords.cast::<f64>();
        ct += w * t.coords.cast::<f64>();
    }
    if wsum.is_nan() || wsum <= 0.0 {
        return None;
    }
    cs /= wsum;
    ct /= wsum;
    let mut h = Matrix3::<f64>::zeros();
    for (s, t, w) in pairs {
        let a = s.coords.cast::<f64>() - cs;
        let b = t.coords.cast::<f64>() - ct;
        h += w * a * b.transpose();
    }
    rotation_from_cross_covariance(&h).map(|r| {
        let t = ct - r * cs;
        Iso3::from_parts(
            nalgebra::Translation3::new(t.x as f32, t.y as f32, t.z as f32),
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(
                r.cast::<f32>(),
            )),
        )
    })
}

/// Unweighted Kabsch over index pairs into two clouds.
pub fn kabsch(source: &[Point3], target: &[Point3], pairs: &[(u32, u32)]) -> Option<Iso3> {
    kabsch_weighted(
        pairs
            .iter()
            .map(|&(i, j)| (source[i as usize], target[j as usize], 1.0)),
    )
}

/// R = V·diag(1,1,det)·Uᵀ from H = Σ a bᵀ; rejects rank < 2 (collinear input).
fn rotation_from_cross_covariance(h: &Matrix3<f64>) -> Option<Matrix3<f64>> {
    if !h.iter().all(|v| v.is_finite()) {
        return None;
    }
    let svd = h.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let mut sv: Vec<f64> = svd.singular_values.iter().copied().collect();
    sv.sort_by(|a, b| b.total_cmp(a));
    if sv[0] <= 0.0 || sv[1] <= sv[0] * 1e-9 {
        return None;
    }
    let v = vt.transpose();
    let d = (v * u.transpose()).determinant().signum();
    let fix = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d));
    Some(v * fix * u.transpose())
}

/// How well `target_from_source` explains the source: Open3D's `fitness` (share of source points
/// with a target point within `max_distance_m`) and the RMSE of those inliers, in metres.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Fitness {
    /// Inlier share of the source, 0..=1.
    pub fitness: f64,
    /// Root-mean-square distance of inliers, metres.
    pub inlier_rmse_m: f64,
    /// Number of inliers.
    pub inliers: usize,
}

/// Evaluates a transform by nearest neighbours; deterministic (fixed chunking of the reduction).
pub fn evaluate(
    source: &[Point3],
    target_tree: &KdTree,
    target_from_source: &Iso3,
    max_distance_m: f32,
) -> Fitness {
    evaluate_with_guesses(
        source,
        None,
        target_tree,
        target_from_source,
        max_distance_m,
    )
}

/// [`evaluate`] with a guessed neighbour per source point (`u32::MAX`: none), e.g. ICP's last
/// correspondences: the same figures, found faster.
pub fn evaluate_with_guesses(
    source: &[Point3],
    guesses: Option<&[u32]>,
    target_tree: &KdTree,
    target_from_source: &Iso3,
    max_distance_m: f32,
) -> Fitness {
    const CHUNK: usize = 512;
    let max2 = max_distance_m * max_distance_m;
    let partial: Vec<(usize, f64)> = source
        .par_chunks(CHUNK)
        .enumerate()
        .map(|(c, chunk)| {
            let mut n = 0usize;
            let mut s = 0f64;
            for (k, p) in chunk.iter().enumerate() {
                let guess = guesses
                    .and_then(|g| g.get(c * CHUNK + k))
                    .and_then(|&g| (g != u32::MAX).then_some(g as usize));
                if let Some((_, d2)) =
                    target_tree.nearest_within(&(target_from_source * p), max2, guess)
                {
                    n += 1;
                    s += d2 as f64;
                }
            }
            (n, s)
        })
        .collect();
    let (n, s) = partial
        .iter()
        .fold((0usize, 0f64), |a, b| (a.0 + b.0, a.1 + b.1));
    Fitness {
        fitness: if source.is_empty() {
            0.0
        } else {
            n as f64 / source.len() as f64
        },
        inlier_rmse_m: if n > 0 { (s / n as f64).sqrt() } else { 0.0 },
        inliers: n,
    }
}

/// Rejects a transform whose rotation is not orthonormal or that holds NaN (user-supplied inits).
pub fn check_transform(t: &Iso3, field: &str) -> Result<()> {
    let m = t.to_homogeneous();
    if !m.iter().all(|v| v.is_finite()) {
        return Err(Error::invalid(field, "contains NaN or infinite values"));
    }
    let r = t.rotation.to_rotation_matrix().into_inner();
    let err = (r.transpose() * r - Matrix3::identity()).norm();
    if err > 1e-3 {
        return Err(Error::invalid(field, "rotation is not orthonormal"));
    }
    Ok(())
}

/// Rotation angle between two transforms in degrees and translation difference in metres.
pub fn pose_error(a: &Iso3, b: &Iso3) -> (f64, f64) {
    let d = a.rotation.inverse() * b.rotation;
    let angle = d.angle() as f64;
    let dt = (a.translation.vector - b.translation.vector).norm() as f64;
    (angle.to_degrees(), dt)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::Vec3;

    #[test]
    fn kabsch_recovers_exact_transform() {
        let t_from_s = Iso3::new(Vec3::new(0.1, 0.2, -0.3), Vec3::new(-1.0, 2.0, 0.5));
        let src: Vec<Point3> = (0..20)
            .map(|i| {
                let f = i as f32;
                Point3::new(f.sin(), (2.0 * f).cos(), f * 0.1)
            })
            .collect();
        let tgt: Vec<Point3> = src.iter().map(|p| t_from_s * p).collect();
        let pairs: Vec<(u32, u32)> = (0..20).map(|i| (i, i)).collect();
        let est = kabsch(&src, &tgt, &pairs).unwrap();
        let (deg, m) = pose_error(&est, &t_from_s);
        assert!(deg < 1e-3 && m < 1e-5, "{deg} {m}");
        let collinear: Vec<Point3> = (0..5).map(|i| Point3::new(i as f32, 0.0, 0.0)).collect();
        let pairs: Vec<(u32, u32)> = (0..5).map(|i| (i, i)).collect();
        assert!(kabsch(&collinear, &collinear, &pairs).is_none());
    }

    #[test]
    fn non_orthonormal_transform_is_rejected() {
        let mut t = Iso3::identity();
        t.rotation = nalgebra::Unit::new_unchecked(nalgebra::Quaternion::new(2.0, 0.0, 0.0, 0.0));
        assert!(check_transform(&t, "init").is_err());
        assert!(check_transform(&Iso3::identity(), "init").is_ok());
    }
}
