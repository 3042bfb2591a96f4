//! Point-to-plane ICP with a robust kernel (Tukey's biweight or Huber) on the plane residuals;
//! stops on small relative change of fitness and RMSE, or a small transform update.

use nalgebra::{Matrix6, Rotation3, Translation3, UnitQuaternion, Vector3, Vector6};
use rayon::prelude::*;

use super::cloud::check_points;
use super::kabsch::{check_transform, evaluate_with_guesses, Fitness};
use super::kdtree::KdTree;
use crate::error::{Error, Result};
use crate::math::{Iso3, Point3, Vec3};

/// Source points per parallel work item (fixed, so sums do not depend on the thread count).
const CHUNK: usize = 256;
/// Marks a source point without a previous neighbour (as `evaluate_with_guesses` reads it).
const NO_GUESS: u32 = u32::MAX;

/// One chunk's normal equations, pair count, inlier count and sum of squared distances.
type Partial = (Matrix6<f64>, Vector6<f64>, usize, usize, f64);

/// Down-weighting of large plane residuals.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RobustKernel {
    /// Plain least squares.
    L2,
    /// Huber with threshold k (metres).
    Huber(f64),
    /// Tukey's biweight with cut-off k (metres): residuals beyond k get zero weight.
    Tukey(f64),
}

impl RobustKernel {
    #[inline]
    pub(crate) fn weight(&self, r: f64) -> f64 {
        match *self {
            RobustKernel::L2 => 1.0,
            RobustKernel::Huber(k) => {
                if r.abs() <= k {
                    1.0
                } else {
                    k / r.abs()
                }
            }
            RobustKernel::Tukey(k) => {
                if r.abs() >= k {
                    0.0
                } else {
                    let u = 1.0 - (r / k).powi(2);
                    u * u
                }
            }
        }
    }
}

/// ICP settings; defaults match the workload.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IcpParams {
    /// Pairs farther apart than this are ignored; default 5 mm.
    pub max_correspondence_m: f32,
    /// Iteration cap; default 30.
    pub max_iterations: usize,
    /// Stop when fitness and RMSE change by less than this, relatively; default 1e-6.
    pub relative_change: f64,
    /// Stop when the update rotates less than this (radians) and moves less than `min_translation_m`; default 1e-6.
    pub min_rotation_rad: f64,
    /// See `min_rotation_rad`; default 1e-7 m.
    pub min_translation_m: f64,
    /// Kernel on plane residuals; default Tukey with k = max_correspondence_m.
    pub kernel: RobustKernel,
}

impl Default for IcpParams {
    fn default() -> Self {
        Self {
            max_correspondence_m: 0.005,
            max_iterations: 30,
            relative_change: 1e-6,
            min_rotation_rad: 1e-6,
            min_translation_m: 1e-7,
            kernel: RobustKernel::Tukey(0.005),
        }
    }
}

/// The refined transform and how well it fits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IcpResult {
    /// Refined `target_from_source`.
    pub target_from_source: Iso3,
    /// Share of source points with a target point within `max_correspondence_m`.
    pub fitness: f64,
    /// RMSE of those pairs (point-to-point distance), metres.
    pub inlier_rmse_m: f64,
    /// Iterations run.
    pub iterations: usize,
}

/// Refines `init` (target_from_source) by point-to-plane ICP against a target with normals.
pub fn icp_point_to_plane(
    source: &[Point3],
    target: &[Point3],
    target_normals: &[Vec3],
    target_tree: &KdTree,
    init: &Iso3,
    params: &IcpParams,
) -> Result<IcpResult> {
    check_points(source, "source")?;
    check_points(target, "target")?;
    check_transform(init, "init")?;
    if target_normals.len() != target.len() || target_tree.len() != target.len() {
        return Err(Error::invalid(
            "target_normals",
            "need one normal per target point and a tree over the target",
        ));
    }
    if !(params.max_correspondence_m.is_finite() && params.max_correspondence_m > 0.0) {
        return Err(Error::invalid("max_correspondence_m", "must be > 0"));
    }
    let max2 = params.max_correspondence_m * params.max_correspondence_m;
    let mut t = *init;
    let mut prev: Option<(f64, f64)> = None;
    let mut iterations = 0;
    // Each source point's last neighbour: points move little between iterations, so it is a
    // tight start bound for the next search (the answer stays exact).
    let mut last_nn = vec![NO_GUESS; source.len()];
    for _ in 0..params.max_iterations {
        iterations += 1;
        let m = t;
        // Fixed-size chunks, summed in order: identical results for any thread count.
        let partial: Vec<Partial> = source
            .par_chunks(CHUNK)
            .zip(last_nn.par_chunks_mut(CHUNK))
            .map(|(chunk, guesses)| {
                // Lower triangle of JᵀWJ, row by row: the matrix is symmetric and Cholesky
                // reads only this half.
                let mut lower = [0f64; 21];
                let mut b = Vector6::<f64>::zeros();
                let mut n = 0usize;
                let (mut inl, mut sd2) = (0usize, 0f64);
                for (s, guess) in chunk.iter().zip(guesses) {
                    let ps = m * s;
                    let hint = (*guess != NO_GUESS).then_some(*guess as usize);
                    let Some((j, d2)) = target_tree.nearest_within(&ps, max2, hint) else {
                        continue;
                    };
                    *guess = j as u32;
                    inl += 1;
                    sd2 += d2 as f64;
                    let nt = target_normals[j].cast::<f64>();
                    let pt = target[j].coords.cast::<f64>();
                    let p = ps.coords.cast::<f64>();
                    let r = (p - pt).dot(&nt);
                    let w = params.kernel.weight(r);
                    if w <= 0.0 {
                        continue;
                    }
                    let c = p.cross(&nt);
                    let jrow = Vector6::new(c.x, c.y, c.z, nt.x, nt.y, nt.z);
                    let wj = w * jrow;
                    let mut k = 0;
                    for row in 0..6 {
                        for col in 0..=row {
                            lower[k] += wj[row] * jrow[col];
                            k += 1;
                        }
                    }
                    b -= wj * r;
                    n += 1;
                }
                (symmetric_from_lower(&lower), b, n, inl, sd2)
            })
            .collect();
        let mut a = Matrix6::<f64>::zeros();
        let mut b = Vector6::<f64>::zeros();
        let (mut n, mut inl, mut sd2) = (0, 0, 0f64);
        for (pa, pb, pn, pi, ps) in &partial {
            a += pa;
            b += pb;
            n += pn;
            inl += pi;
            sd2 += ps;
        }
        // Fitness and RMSE of the transform this iteration started from (as Open3D reports them).
        let cur = (
            inl as f64 / source.len() as f64,
            if inl > 0 {
                (sd2 / inl as f64).sqrt()
            } else {
                0.0
            },
        );
        let converged = prev.is_some_and(|(f, r)| {
            rel(cur.0, f) < params.relative_change && rel(cur.1, r) < params.relative_change
        });
        prev = Some(cur);
        if converged || n < 6 {
            break;
        }
        let Some(xi) = a.cholesky().map(|c| c.solve(&b)) else {
            break;
        };
        t = update_from_twist(&xi, &Vector3::zeros()) * t;
        if settled(&xi, params.min_rotation_rad, params.min_translation_m) {
            break;
        }
    }
    Ok(finished(
        source,
        &last_nn,
        target_tree,
        &t,
        params.max_correspondence_m,
        iterations,
    ))
}

/// The result at the last transform `t`: fitness and RMSE of its pairs within
/// `max_correspondence_m`, searched from each source point's last neighbour in `last_nn`.
pub(crate) fn finished(
    source: &[Point3],
    last_nn: &[u32],
    target_tree: &KdTree,
    t: &Iso3,
    max_correspondence_m: f32,
    iterations: usize,
) -> IcpResult {
    let Fitness {
        fitness,
        inlier_rmse_m,
        ..
    } = evaluate_with_guesses(source, Some(last_nn), target_tree, t, max_correspondence_m);
    IcpResult {
        target_from_source: *t,
        fitness,
        inlier_rmse_m,
        iterations,
    }
}

/// The rigid update of a solved twist `xi` = (ω, v) whose turn is about `centre`:
/// `x ↦ R(ω) (x − centre) + centre + v`.
pub(crate) fn update_from_twist(xi: &Vector6<f64>, centre: &Vector3<f64>) -> Iso3 {
    let omega = Vector3::new(xi[0], xi[1], xi[2]);
    let v = Vector3::new(xi[3], xi[4], xi[5]);
    let dr = Rotation3::new(omega);
    let moved = centre - dr * centre + v;
    Iso3::from_parts(
        Translation3::new(moved.x as f32, moved.y as f32, moved.z as f32),
        UnitQuaternion::from_rotation_matrix(&dr.cast::<f32>()),
    )
}

/// Whether a twist turns less than `min_rotation_rad` and moves less than `min_translation_m`.
pub(crate) fn settled(xi: &Vector6<f64>, min_rotation_rad: f64, min_translation_m: f64) -> bool {
    xi.fixed_rows::<3>(0).norm() < min_rotation_rad
        && xi.fixed_rows::<3>(3).norm() < min_translation_m
}

/// The symmetric 6×6 matrix whose lower triangle is `lower` (row by row).
pub(crate) fn symmetric_from_lower(lower: &[f64; 21]) -> Matrix6<f64> {
    let mut m = Matrix6::<f64>::zeros();
    let mut k = 0;
    for row in 0..6 {
        for col in 0..=row {
            m[(row, col)] = lower[k];
            m[(col, row)] = lower[k];
            k += 1;
        }
    }
    m
}

fn rel(a: f64, b: f64) -> f64 {
    let d = (a - b).abs();
    if b.abs() > 0.0 {
        d / b.abs()
    } else {
        d
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::kabsch::pose_error;
    use crate::geometry::normals::{estimate_normals, NormalParams, Orientation};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn refines_a_perturbed_pose_under_noise_and_outliers() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        // A wavy surface: enough curvature to pin all six degrees of freedom.
        let target: Vec<Point3> = (0..3600)
            .map(|i| {
                let (x, y) = (
                    (i % 60) as f32 * 0.002 - 0.06,
                    (i / 60) as f32 * 0.002 - 0.06,
                );
                Point3::new(
                    x,
                    y,
                    0.5 + 0.01 * (x * 50.0).sin() + 0.01 * (y * 35.0).cos(),
                )
            })
            .collect();
        let tree = KdTree::new(&target).unwrap();
        let normals = estimate_normals(
            &target,
            &tree,
            &NormalParams::default(),
            Orientation::TowardViewpoint(Point3::origin()),
        )
        .unwrap();
        let truth = Iso3::new(
            Vec3::new(0.003, -0.002, 0.004),
            Vec3::new(0.03, -0.02, 0.04),
        );
        let inv = truth.inverse();
        let mut source: Vec<Point3> = target
            .iter()
            .step_by(2)
            .map(|p| {
                inv * p
                    + Vec3::new(
                        rng.gen_range(-5e-4..5e-4),
                        rng.gen_range(-5e-4..5e-4),
                        rng.gen_range(-5e-4..5e-4),
                    )
            })
            .collect();
        source.extend((0..200).map(|_| Point3::new(rng.gen_range(-0.1..0.1), 0.0, 0.3)));
        let r = icp_point_to_plane(
            &source,
            &target,
            &normals,
            &tree,
            &Iso3::identity(),
            &IcpParams {
                max_correspondence_m: 0.01,
                kernel: RobustKernel::Tukey(0.01),
                ..Default::default()
            },
        )
        .unwrap();
        let (deg, m) = pose_error(&r.target_from_source, &truth);
        assert!(deg < 0.2 && m < 5e-4, "{deg} deg {m} m");
        assert!(r.fitness > 0.85 && r.inlier_rmse_m < 1e-3 && r.iterations <= 30);
    }

    #[test]
    fn bad_inputs_are_errors() {
        let pts = vec![Point3::new(0.0, 0.0, 1.0); 4];
        let tree = KdTree::new(&pts).unwrap();
        let p = IcpParams::default();
        assert!(
            icp_point_to_plane(&[], &pts, &[Vec3::z(); 4], &tree, &Iso3::identity(), &p).is_err()
        );
        assert!(
            icp_point_to_plane(&pts, &pts, &[Vec3::z(); 3], &tree, &Iso3::identity(), &p).is_err()
        );
    }
}
