//! Support-plane detection: seeded RANSAC on a subsample of the half-resolution cloud, refined by
//! least squares on its inliers.

use super::grow::HalfRes;
use super::SegmentorConfig;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// A plane `normal · x + offset_mm = 0` in camera coordinates (mm), the normal facing the camera
/// (`offset_mm > 0`), so signed distances are positive on the camera's side.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Plane {
    /// Unit normal, camera frame.
    pub normal: [f32; 3],
    /// Offset in mm.
    pub offset_mm: f32,
}

impl Plane {
    /// Signed distance of a camera-frame point (mm) to the plane, positive towards the camera.
    #[inline]
    pub fn signed_distance_mm(&self, p: [f32; 3]) -> f32 {
        self.normal[0] * p[0] + self.normal[1] * p[1] + self.normal[2] * p[2] + self.offset_mm
    }
}

/// The fitted plane plus the inlier rule used to remove it.
#[derive(Debug, Clone, Copy)]
pub(super) struct SupportPlane {
    pub plane: Plane,
    pub min_dist_mm: f32,
    pub rel_dist: f32,
}

impl SupportPlane {
    /// Inlier distance at depth z (mm).
    #[inline]
    pub fn threshold_mm(&self, z: f32) -> f32 {
        self.min_dist_mm.max(self.rel_dist * z)
    }
}

fn plane_from(a: [f32; 3], b: [f32; 3], c: [f32; 3]) -> Option<Plane> {
    let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
    let v = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
    let n = [
        u[1] * v[2] - u[2] * v[1],
        u[2] * v[0] - u[0] * v[2],
        u[0] * v[1] - u[1] * v[0],
    ];
    let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
    if !len.is_finite() || len < 1e-6 {
        return None;
    }
    let n = [n[0] / len, n[1] / len, n[2] / len];
    oriented(n, -(n[0] * a[0] + n[1] * a[1] + n[2] * a[2]))
}

fn oriented(n: [f32; 3], d: f32) -> Option<Plane> {
    if d.abs() < 1e-3 {
        return None; // passes through the camera: seen edge-on, never a support plane
    }
    let s = d.signum();
    Some(Plane {
        normal: [n[0] * s, n[1] * s, n[2] * s],
        offset_mm: d * s,
    })
}

/// Least-squares plane through points (smallest eigenvector of the covariance).
fn refine(points: &[[f32; 3]]) -> Option<Plane> {
    if points.len() < 3 {
        return None;
    }
    let mut mean = [0f64; 3];
    for p in points {
        for k in 0..3 {
            mean[k] += p[k] as f64;
        }
    }
    let n = points.len() as f64;
    mean.iter_mut().for_each(|m| *m /= n);
    let mut cov = nalgebra::Matrix3::<f64>::zeros();
    for p in points {
        let d = nalgebra::Vector3::new(
            p[0] as f64 - mean[0],
            p[1] as f64 - mean[1],
            p[2] as f64 - mean[2],
        );
        cov += d * d.transpose();
    }
    let eig = cov.symmetric_eigen();
    let (mut k, mut best) = (0, f64::INFINITY);
    for i in 0..3 {
        if eig.eigenvalues[i] < best {
            best = eig.eigenvalues[i];
            k = i;
        }
    }
    let nv = eig.eigenvectors.column(k);
    let nn = [nv[0] as f32, nv[1] as f32, nv[2] as f32];
    let d = -(nv[0] * mean[0] + nv[1] * mean[1] + nv[2] * mean[2]) as f32;
    oriented(nn, d)
}

/// Finds the dominant plane of the frame; `None` when no plane explains enough of the valid pixels.
pub(super) fn fit_support_plane(half: &HalfRes, cfg: &SegmentorConfig) -> Option<SupportPlane> {
    // Subsample on a grid: enough points for a stable count, cheap to score.
    let step = 3usize;
    let mut sample: Vec<([f32; 3], [f32; 3])> = Vec::new();
    for y in (0..half.h).step_by(step) {
        for x in (0..half.w).step_by(step) {
            let i = y * half.w + x;
            if half.z[i] > 0.0 && half.normal[i][2] != 0.0 {
                sample.push((half.point(i), half.normal[i]));
            }
        }
    }
    if sample.len() < 30 {
        return None;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let cos_max = 25f32.to_radians().cos();
    let thr = |z: f32| cfg.plane_min_dist_mm.max(cfg.plane_rel_dist * z);
    let agrees = |pl: &Plane, n: &[f32; 3]| {
        (n[0] * pl.normal[0] + n[1] * pl.normal[1] + n[2] * pl.normal[2]).abs() > cos_max
    };
    let count = |pl: &Plane| -> usize {
        sample
            .iter()
            .filter(|(p, n)| pl.signed_distance_mm(*p).abs() < thr(p[2]) && agrees(pl, n))
            .count()
    };
    // A support plane has the scene on its camera side: a large face in front (the top of a
    // box close to the camera) can explain more pixels than the table, but the table and the
    // other objects then lie behind it. Points clearly behind a hypothesis count against it
    // (one pass: each point's distance is computed once).
    let score = |pl: &Plane| -> f32 {
        let (mut inliers, mut behind) = (0usize, 0usize);
        for (p, n) in &sample {
            let d = pl.signed_distance_mm(*p);
            let t = thr(p[2]);
            if d.abs() < t {
                inliers += agrees(pl, n) as usize;
            } else if d < -3.0 * t {
                behind += 1;
            }
        }
        inliers as f32 - cfg.plane_behind_weight * behind as f32
    };
    // Hypotheses drawn in sequence (seeded), scored in parallel; a triple whose own normals
    // disagree with its plane cannot lie on one surface and is skipped before counting.
    let hypotheses: Vec<Plane> = (0..cfg.plane_iterations)
        .filter_map(|_| {
            let a = sample[rng.gen_range(0..sample.len())];
            let b = sample[rng.gen_range(0..sample.len())];
            let c = sample[rng.gen_range(0..sample.len())];
            let pl = plane_from(a.0, b.0, c.0)?;
            (agrees(&pl, &a.1) && agrees(&pl, &b.1) && agrees(&pl, &c.1)).then_some(pl)
        })
        .collect();
    let best: Option<(f32, Plane)> = hypotheses
        .par_iter()
        .enumerate()
        .map(|(k, pl)| (score(pl), k))
        // Best score; the earliest hypothesis on ties, as a sequential loop would pick.
        .max_by(|a, b| a.0.total_cmp(&b.0).then(b.1.cmp(&a.1)))
        .map(|(n, k)| (n, hypotheses[k]));
    let (_, mut pl) = best?;
    // Two refinement rounds on the inliers.
    for _ in 0..2 {
        let inliers: Vec<[f32; 3]> = sample
            .iter()
            .filter(|(p, _)| pl.signed_distance_mm(*p).abs() < thr(p[2]))
            .map(|(p, _)| *p)
            .collect();
        match refine(&inliers) {
            Some(r) => pl = r,
            None => break,
        }
    }
    let share = count(&pl) as f32 / sample.len() as f32;
    tracing::trace!(share, "support plane");
    if share < cfg.plane_min_share {
        return None;
    }
    Some(SupportPlane {
        plane: pl,
        min_dist_mm: cfg.plane_min_dist_mm,
        rel_dist: cfg.plane_rel_dist,
    })
}
