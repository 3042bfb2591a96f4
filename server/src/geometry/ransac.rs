//! RANSAC over 3D–3D correspondences: 3-point samples, an edge-length check before Kabsch, a
//! distance check after it, truncated-quadratic scoring on the correspondences, early exit on
//! confidence, and seeded parallel batches whose result does not depend on the thread count.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::kabsch::{kabsch, kabsch_weighted, Fitness};
use crate::error::{Error, Result};
use crate::math::{Iso3, Point3};

/// RANSAC settings; defaults follow the workload (5 mm voxels).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RansacParams {
    /// A correspondence is an inlier when the moved source lies this close to its target; default 7.5 mm.
    pub max_correspondence_m: f32,
    /// Hard cap on hypotheses; default 100 000.
    pub max_iterations: usize,
    /// Stop once this probability of having drawn an all-inlier sample is reached; default 0.999.
    pub confidence: f64,
    /// Edge-length similarity a sample's three pairs must reach (0..1); default 0.9.
    pub edge_length_ratio: f32,
    /// Hypotheses per independently seeded batch; default 512.
    pub batch_size: usize,
    /// Seed of every batch's RNG (batch b uses stream b); default 0.
    pub seed: u64,
}

impl Default for RansacParams {
    fn default() -> Self {
        Self {
            max_correspondence_m: 0.0075,
            max_iterations: 100_000,
            confidence: 0.999,
            edge_length_ratio: 0.9,
            batch_size: 512,
            seed: 0,
        }
    }
}

/// Outcome of a global registration stage.
#[derive(Debug, Clone, PartialEq)]
pub struct GlobalResult {
    /// Maps source points onto the target.
    pub target_from_source: Iso3,
    /// Correspondences agreeing with the transform.
    pub inlier_correspondences: usize,
    /// Hypotheses drawn (RANSAC) or optimisation steps (FGR).
    pub iterations: usize,
    /// Filled in by the pipeline from a nearest-neighbour evaluation; zero here.
    pub fitness: Fitness,
}

/// Batches run per round; fixed so that early exit happens at the same point on any machine.
const ROUND_BATCHES: usize = 16;

#[derive(Clone, Copy)]
struct Best {
    score: f32,
    inliers: usize,
    batch: usize,
    transform: Iso3,
}

/// Estimates `target_from_source` from candidate correspondences (source index, target index).
pub fn ransac(
    source: &[Point3],
    target: &[Point3],
    correspondences: &[(u32, u32)],
    params: &RansacParams,
) -> Result<GlobalResult> {
    validate(source, target, correspondences, params)?;
    let corr: Vec<(Point3, Point3)> = correspondences
        .iter()
        .map(|&(i, j)| (source[i as usize], target[j as usize]))
        .collect();
    let thr2 = params.max_correspondence_m * params.max_correspondence_m;
    let sim = params.edge_length_ratio;
    let n = corr.len();
    let batch_size = params.batch_size.max(1);
    let total_batches = params.max_iterations.div_ceil(batch_size);

    let mut best: Option<Best> = None;
    let mut done = 0usize;
    let mut batch0 = 0usize;
    while batch0 < total_batches {
        let round_end = (batch0 + ROUND_BATCHES).min(total_batches);
        let round_best = (batch0..round_end)
            .into_par_iter()
            .filter_map(|b| {
                let iters = batch_size.min(params.max_iterations - b * batch_size);
                run_batch(&corr, thr2, sim, iters, params.seed, b)
            })
            .reduce_with(better);
        done += (batch0..round_end)
            .map(|b| batch_size.min(params.max_iterations - b * batch_size))
            .sum::<usize>();
        batch0 = round_end;
        best = match (best, round_best) {
            (Some(a), Some(b)) => Some(better(a, b)),
            (a, b) => a.or(b),
        };
        if let Some(b) = &best {
            if done >= needed_iterations(b.inliers as f64 / n as f64, params.confidence) {
                break;
            }
        }
    }
    let best = best.ok_or_else(|| {
        Error::invalid(
            "correspondences",
            "no sample passed the edge-length and distance checks",
        )
    })?;
    // Polish on the consensus set: least squares over inliers, twice (the set grows as T improves).
    let mut t = best.transform;
    let mut inliers = best.inliers;
    for _ in 0..3 {
        let set: Vec<(Point3, Point3, f64)> = corr
            .iter()
            .filter(|(s, d)| (t * s - d).norm_squared() <= thr2)
            .map(|&(s, d)| (s, d, 1.0))
            .collect();
        if set.len() < 3 {
            break;
        }
        match kabsch_weighted(set.iter().copied()) {
            Some(t2) => {
                let count = corr
                    .iter()
                    .filter(|(s, d)| (t2 * s - d).norm_squared() <= thr2)
                    .count();
                if count < inliers {
                    break;
                }
                t = t2;
                inliers = count;
            }
            None => break,
        }
    }
    tracing::trace!(iterations = done, inliers, "ransac done");
    Ok(GlobalResult {
        target_from_source: t,
        inlier_correspondences: inliers,
        iterations: done,
        fitness: Fitness::default(),
    })
}

fn validate(
    source: &[Point3],
    target: &[Point3],
    correspondences: &[(u32, u32)],
    params: &RansacParams,
) -> Result<()> {
    if correspondences.len() < 3 {
        return Err(Error::invalid(
            "correspondences",
            format!("need at least 3, got {}", correspondences.len()),
        ));
    }
    if correspondences
        .iter()
        .any(|&(i, j)| i as usize >= source.len() || j as usize >= target.len())
    {
        return Err(Error::invalid("correspondences", "index out of range"));
    }
    if !(params.max_correspondence_m.is_finite() && params.max_correspondence_m > 0.0) {
        return Err(Error::invalid("max_correspondence_m", "must be > 0"));
    }
    if !(params.confidence > 0.0 && params.confidence < 1.0) {
        return Err(Error::invalid("confidence", "must be in (0, 1)"));
    }
    if !(0.0..1.0).contains(&params.edge_length_ratio) || params.max_iterations == 0 {
        return Err(Error::invalid(
            "ransac_params",
            "edge_length_ratio must be in [0, 1) and max_iterations >= 1",
        ));
    }
    Ok(())
}

/// Higher score wins; ties go to the lower batch index so the result is order-independent.
fn better(a: Best, b: Best) -> Best {
    if b.score > a.score || (b.score == a.score && b.batch < a.batch) {
        b
    } else {
        a
    }
}

/// Samples needed for `confidence` at inlier ratio `w` with 3-point samples.
fn needed_iterations(w: f64, confidence: f64) -> usize {
    let p3 = w.clamp(0.0, 1.0).powi(3);
    if p3 <= 0.0 {
        return usize::MAX;
    }
    if p3 >= 1.0 {
        return 1;
    }
    ((1.0 - confidence).ln() / (1.0 - p3).ln()).ceil().max(1.0) as usize
}

#[inline]
fn edges_similar(a: f32, b: f32, sim: f32) -> bool {
    let (lo, hi) = if a < b { (a, b) } else { (b, a) };
    lo >= hi * sim
}

fn run_batch(
    corr: &[(Point3, Point3)],
    thr2: f32,
    sim: f32,
    iters: usize,
    seed: u64,
    batch: usize,
) -> Option<Best> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(batch as u64);
    let n = corr.len();
    let mut best: Option<Best> = None;
    let src: Vec<Point3> = corr.iter().map(|c| c.0).collect();
    let dst: Vec<Point3> = corr.iter().map(|c| c.1).collect();
    for _ in 0..iters {
        let a = rng.gen_range(0..n);
        let b = rng.gen_range(0..n);
        let c = rng.gen_range(0..n);
        if a == b || b == c || a == c {
            continue;
        }
        // Edge-length checker: a rigid motion preserves the triangle's side lengths.
        let ok = [(a, b), (b, c), (a, c)]
            .iter()
            .all(|&(i, j)| edges_similar((src[i] - src[j]).norm(), (dst[i] - dst[j]).norm(), sim));
        if !ok {
            continue;
        }
        let sample = [
            (a as u32, a as u32),
            (b as u32, b as u32),
            (c as u32, c as u32),
        ];
        let Some(t) = kabsch(&src, &dst, &sample) else {
            continue;
        };
        // Distance checker on the sample itself.
        if [a, b, c]
            .iter()
            .any(|&i| (t * src[i] - dst[i]).norm_squared() > thr2)
        {
            continue;
        }
        let (score, inliers) = score_transform(&t, &src, &dst, thr2);
        let cand = Best {
            score,
            inliers,
            batch,
            transform: t,
        };
        best = Some(match best {
            Some(cur) if cur.score >= score => cur,
            _ => cand,
        });
    }
    best
}

/// Truncated quadratic (MSAC) score and inlier count over all correspondences.
#[inline]
fn score_transform(t: &Iso3, src: &[Point3], dst: &[Point3], thr2: f32) -> (f32, usize) {
    let m = t.to_homogeneous();
    let inv = 1.0 / thr2;
    let mut score = 0f32;
    let mut inliers = 0usize;
    for (s, d) in src.iter().zip(dst) {
        let x = m[(0, 0)] * s.x + m[(0, 1)] * s.y + m[(0, 2)] * s.z + m[(0, 3)] - d.x;
        let y = m[(1, 0)] * s.x + m[(1, 1)] * s.y + m[(1, 2)] * s.z + m[(1, 3)] - d.y;
        let z = m[(2, 0)] * s.x + m[(2, 1)] * s.y + m[(2, 2)] * s.z + m[(2, 3)] - d.z;
        let e = x * x + y * y + z * z;
        if e <= thr2 {
            score += 1.0 - e * inv;
            inliers += 1;
        }
    }
    (score, inliers)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::kabsch::pose_error;
    use crate::math::Vec3;

    fn scene(outlier_ratio: f64, seed: u64) -> (Vec<Point3>, Vec<Point3>, Vec<(u32, u32)>, Iso3) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let t = Iso3::new(Vec3::new(0.05, -0.02, 0.4), Vec3::new(0.4, -1.1, 2.0));
        let n = 600;
        let src: Vec<Point3> = (0..n)
            .map(|_| {
                Point3::new(
                    rng.gen_range(-0.05..0.05),
                    rng.gen_range(-0.05..0.05),
                    rng.gen_range(-0.05..0.05),
                )
            })
            .collect();
        let tgt: Vec<Point3> = src
            .iter()
            .map(|p| {
                if rng.gen_bool(outlier_ratio) {
                    Point3::new(
                        rng.gen_range(-0.1..0.1),
                        rng.gen_range(-0.1..0.1),
                        rng.gen_range(0.3..0.5),
                    )
                } else {
                    t * p
                        + Vec3::new(
                            rng.gen_range(-1e-3..1e-3),
                            rng.gen_range(-1e-3..1e-3),
                            rng.gen_range(-1e-3..1e-3),
                        )
                }
            })
            .collect();
        let corr = (0..n as u32).map(|i| (i, i)).collect();
        (src, tgt, corr, t)
    }

    #[test]
    fn recovers_transform_with_90_percent_outliers() {
        let (s, d, c, t) = scene(0.9, 3);
        let r = ransac(&s, &d, &c, &RansacParams::default()).unwrap();
        let (deg, m) = pose_error(&r.target_from_source, &t);
        assert!(deg < 1.0 && m < 0.002, "{deg} deg {m} m");
    }

    #[test]
    fn same_result_for_any_thread_count() {
        let (s, d, c, _) = scene(0.8, 5);
        let p = RansacParams::default();
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let three = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        let a = one.install(|| ransac(&s, &d, &c, &p).unwrap());
        let b = three.install(|| ransac(&s, &d, &c, &p).unwrap());
        assert_eq!(a, b);
    }

    #[test]
    fn degenerate_inputs_are_errors() {
        let p = RansacParams::default();
        let pts = vec![Point3::origin(); 3];
        assert!(ransac(&pts, &pts, &[(0, 0), (1, 1)], &p).is_err());
        assert!(ransac(&pts, &pts, &[(0, 0), (1, 1), (5, 2)], &p).is_err());
        // Coincident points never pass Kabsch: a clear error, not a panic.
        assert!(ransac(&pts, &pts, &[(0, 0), (1, 1), (2, 2)], &p).is_err());
    }
}
