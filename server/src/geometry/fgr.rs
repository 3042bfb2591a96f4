//! Fast Global Registration (Zhou, Park, Koltun, ECCV 2016): mutual and tuple tests prune the
//! descriptor matches, then a Geman–McClure objective is minimised by Gauss–Newton with line
//! processes, under graduated non-convexity (μ shrinks from D² toward δ²).

use nalgebra::{Matrix6, Rotation3, Translation3, UnitQuaternion, Vector3, Vector6};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::kabsch::Fitness;
use super::matching::FeatureMatches;
use super::ransac::GlobalResult;
use crate::error::{Error, Result};
use crate::math::{Iso3, Point3};

/// FGR settings (names as in the paper and Open3D's options), metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FgrParams {
    /// μ is divided by this every 4 iterations; default 1.4.
    pub division_factor: f64,
    /// Shrink μ (graduated non-convexity); default true.
    pub decrease_mu: bool,
    /// δ: μ stops shrinking at δ², and inliers are counted within δ; default 7.5 mm.
    pub maximum_correspondence_m: f64,
    /// Gauss–Newton iterations; default 64.
    pub iterations: usize,
    /// Tuple test: edge ratios must lie in (τ, 1/τ); default 0.95.
    pub tuple_scale: f32,
    /// Stop the tuple test after this many accepted tuples; default 1000.
    pub maximum_tuple_count: usize,
    /// Run the tuple test; default true.
    pub tuple_test: bool,
    /// Keep only mutual matches when there are enough of them; default true.
    pub mutual_filter: bool,
    /// Seed of the tuple sampler; default 0.
    pub seed: u64,
}

impl Default for FgrParams {
    fn default() -> Self {
        Self {
            division_factor: 1.4,
            decrease_mu: true,
            maximum_correspondence_m: 0.0075,
            iterations: 64,
            tuple_scale: 0.95,
            maximum_tuple_count: 1000,
            tuple_test: true,
            mutual_filter: true,
            seed: 0,
        }
    }
}

/// The correspondence set FGR optimises over: mutual (or union) matches passing the tuple test.
pub fn fgr_correspondences(
    source: &[Point3],
    target: &[Point3],
    matches: &FeatureMatches,
    params: &FgrParams,
) -> Vec<(u32, u32)> {
    let mut corr = if params.mutual_filter {
        matches.mutual()
    } else {
        matches.union()
    };
    if corr.len() < 10 {
        corr = matches.union();
    }
    if !params.tuple_test || corr.len() < 3 {
        return corr;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(params.seed);
    let tau = params.tuple_scale;
    let n = corr.len();
    let mut out = Vec::with_capacity(params.maximum_tuple_count * 3);
    let mut accepted = 0usize;
    for _ in 0..n * 100 {
        let (a, b, c) = (
            rng.gen_range(0..n),
            rng.gen_range(0..n),
            rng.gen_range(0..n),
        );
        if a == b || b == c || a == c {
            continue;
        }
        let ok = [(a, b), (b, c), (c, a)].iter().all(|&(i, j)| {
            let ls = (source[corr[i].0 as usize] - source[corr[j].0 as usize]).norm();
            let lt = (target[corr[i].1 as usize] - target[corr[j].1 as usize]).norm();
            ls * tau < lt && lt < ls / tau
        });
        if ok {
            out.extend([corr[a], corr[b], corr[c]]);
            accepted += 1;
            if accepted >= params.maximum_tuple_count {
                break;
            }
        }
    }
    out
}

/// Runs FGR on descriptor matches and returns `target_from_source`.
pub fn fgr(
    source: &[Point3],
    target: &[Point3],
    matches: &FeatureMatches,
    params: &FgrParams,
) -> Result<GlobalResult> {
    if matches.source_to_target.len() != source.len()
        || matches.target_to_source.len() != target.len()
    {
        return Err(Error::invalid("matches", "do not belong to these clouds"));
    }
    if !(params.division_factor > 1.0 && params.maximum_correspondence_m > 0.0) {
        return Err(Error::invalid(
            "fgr_params",
            "division_factor must be > 1 and maximum_correspondence_m > 0",
        ));
    }
    let corr = fgr_correspondences(source, target, matches, params);
    fgr_on_correspondences(source, target, &corr, params)
}

/// The optimisation alone, for callers that bring their own correspondences.
pub fn fgr_on_correspondences(
    source: &[Point3],
    target: &[Point3],
    corr: &[(u32, u32)],
    params: &FgrParams,
) -> Result<GlobalResult> {
    if corr.len() < 3 {
        return Err(Error::invalid(
            "correspondences",
            format!("FGR needs at least 3, got {}", corr.len()),
        ));
    }
    if corr
        .iter()
        .any(|&(i, j)| i as usize >= source.len() || j as usize >= target.len())
    {
        return Err(Error::invalid("correspondences", "index out of range"));
    }
    let f64p = |p: &Point3| Vector3::new(p.x as f64, p.y as f64, p.z as f64);
    // Centre both sides for conditioning; solve for T' on centred points.
    let mut cs = Vector3::zeros();
    let mut ct = Vector3::zeros();
    for &(i, j) in corr {
        cs += f64p(&source[i as usize]);
        ct += f64p(&target[j as usize]);
    }
    cs /= corr.len() as f64;
    ct /= corr.len() as f64;
    let q: Vec<Vector3<f64>> = corr
        .iter()
        .map(|&(i, _)| f64p(&source[i as usize]) - cs)
        .collect();
    let p: Vec<Vector3<f64>> = corr
        .iter()
        .map(|&(_, j)| f64p(&target[j as usize]) - ct)
        .collect();
    let diameter = p.iter().chain(&q).map(|v| v.norm()).fold(0.0, f64::max) * 2.0;
    let delta2 = params.maximum_correspondence_m.powi(2);
    let mut mu = (diameter * diameter).max(delta2);
    let mut rot = nalgebra::Matrix3::<f64>::identity();
    let mut tr = Vector3::<f64>::zeros();
    for it in 0..params.iterations {
        if params.decrease_mu && it % 4 == 0 && it > 0 && mu > delta2 {
            mu = (mu / params.division_factor).max(delta2);
        }
        let mut jtj = Matrix6::<f64>::zeros();
        let mut jtr = Vector6::<f64>::zeros();
        for (pi, qi) in p.iter().zip(&q) {
            let qt = rot * qi + tr;
            let r = pi - qt;
            let l = {
                let s = mu / (mu + r.norm_squared());
                s * s
            };
            // d(qt + ω×qt + v)/d(ω, v) = [-[qt]× | I]
            let jrows = [
                Vector6::new(0.0, qt.z, -qt.y, 1.0, 0.0, 0.0),
                Vector6::new(-qt.z, 0.0, qt.x, 0.0, 1.0, 0.0),
                Vector6::new(qt.y, -qt.x, 0.0, 0.0, 0.0, 1.0),
            ];
            for (k, jr) in jrows.iter().enumerate() {
                jtj += l * jr * jr.transpose();
                jtr += l * jr * r[k];
            }
        }
        let Some(xi) = jtj.cholesky().map(|c| c.solve(&jtr)) else {
            break;
        };
        let omega = Vector3::new(xi[0], xi[1], xi[2]);
        let dr = Rotation3::new(omega).into_inner();
        rot = dr * rot;
        tr = dr * tr + Vector3::new(xi[3], xi[4], xi[5]);
        if xi.norm() < 1e-10 && (!params.decrease_mu || mu <= delta2) {
            break;
        }
    }
    // Undo the centring: T = Tr(ct) · T' · Tr(−cs).
    let t_full = ct + tr - rot * cs;
    let iso = Iso3::from_parts(
        Translation3::new(t_full.x as f32, t_full.y as f32, t_full.z as f32),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(rot.cast::<f32>())),
    );
    if !iso.to_homogeneous().iter().all(|v| v.is_finite()) {
        return Err(Error::Internal("FGR diverged".into()));
    }
    let inliers = p
        .iter()
        .zip(&q)
        .filter(|(pi, qi)| (*pi - (rot * *qi + tr)).norm_squared() <= delta2)
        .count();
    Ok(GlobalResult {
        target_from_source: iso,
        inlier_correspondences: inliers,
        iterations: params.iterations,
        fitness: Fitness::default(),
        candidates: vec![iso],
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::kabsch::pose_error;
    use crate::math::Vec3;

    #[test]
    fn recovers_transform_with_many_outlier_matches() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let t = Iso3::new(Vec3::new(0.02, 0.01, 0.5), Vec3::new(-0.7, 0.9, 1.6));
        let n = 800usize;
        let src: Vec<Point3> = (0..n)
            .map(|_| {
                Point3::new(
                    rng.gen_range(-0.05..0.05),
                    rng.gen_range(-0.05..0.05),
                    rng.gen_range(-0.03..0.03),
                )
            })
            .collect();
        let tgt: Vec<Point3> = src.iter().map(|p| t * p).collect();
        // 70 % of source points are matched to a random wrong target.
        let s2t: Vec<u32> = (0..n as u32)
            .map(|i| {
                if rng.gen_bool(0.7) {
                    rng.gen_range(0..n as u32)
                } else {
                    i
                }
            })
            .collect();
        let mut t2s: Vec<u32> = (0..n as u32).collect();
        for (i, &j) in s2t.iter().enumerate() {
            if j as usize != i {
                t2s[j as usize] = u32::MAX; // not mutual
            }
        }
        for (j, v) in t2s.iter_mut().enumerate() {
            if *v == u32::MAX {
                *v = ((j + 1) % n) as u32;
            }
        }
        let m = FeatureMatches {
            source_ratio: vec![1.0; s2t.len()],
            source_to_target: s2t,
            target_to_source: t2s,
        };
        let r = fgr(&src, &tgt, &m, &FgrParams::default()).unwrap();
        let (deg, dist) = pose_error(&r.target_from_source, &t);
        assert!(deg < 0.5 && dist < 0.002, "{deg} deg {dist} m");
    }
}
