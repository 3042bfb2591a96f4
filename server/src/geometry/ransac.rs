//! RANSAC over 3D–3D correspondences: 3-point samples (uniform or edge-guided), an edge-length
//! check before Kabsch, a distance check after it, scoring on the correspondences or by
//! whole-cloud fitness, early exit on confidence, the best few distinct hypotheses kept, and
//! seeded parallel batches whose result does not depend on the thread count.

use rayon::prelude::*;

use super::grid::OccupancyGrid;
use super::kabsch::{kabsch_weighted, Fitness};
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
    /// Samples are drawn from the first this-many correspondences (callers pass them best first,
    /// e.g. by descriptor ratio) while scoring uses all; 0 = all. Default 0.
    pub sample_from_best: usize,
    /// Guided sampling: after drawing the first pair uniformly, probe up to this many random pairs
    /// for a second one whose edge to the first passes the edge-length check, and up to 4× as many
    /// for a third agreeing with both; 0 = plain uniform triples (Open3D's way). Every draw of a
    /// first pair counts as one iteration either way. Default 0.
    pub guided_probes: usize,
    /// Keep this many mutually distinct best hypotheses (best first in `GlobalResult::candidates`)
    /// so a caller can refine several and pick by fit; default 1.
    pub keep_top: usize,
    /// Hypotheses per independently seeded batch; default 512.
    pub batch_size: usize,
    /// Seed of every batch's RNG (batch b uses stream b); default 0.
    pub seed: u64,
    /// Batches drawn between two early-exit checks; default 16. Fewer let the confidence exit
    /// end the search sooner (a check costs one pass over the sampled head); the result still
    /// does not depend on the thread count.
    pub round_batches: usize,
}

impl Default for RansacParams {
    fn default() -> Self {
        Self {
            max_correspondence_m: 0.0075,
            max_iterations: 100_000,
            confidence: 0.999,
            edge_length_ratio: 0.9,
            sample_from_best: 0,
            guided_probes: 0,
            keep_top: 1,
            batch_size: 512,
            seed: 0,
            round_batches: 16,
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
    /// The distinct best hypotheses, best first (the first is `target_from_source`); RANSAC keeps
    /// `keep_top` of them, FGR just its one.
    pub candidates: Vec<Iso3>,
}

/// How hypotheses are ranked.
#[derive(Clone, Copy)]
pub enum Scoring<'a> {
    /// Truncated quadratic over the correspondences (cheap; fine when many are correct).
    Correspondences,
    /// Share of `source_points` landing near the target (Open3D's fitness, via an occupancy
    /// grid built at the inlier distance): robust when few correspondences are exactly right.
    Fitness {
        /// Source points to test (a subsample is enough).
        source_points: &'a [Point3],
        /// Grid over the target at `max_correspondence_m`.
        target_grid: &'a OccupancyGrid,
    },
}

impl Scoring<'_> {
    /// Like `score`, but gives up (returning 0) once the first eighth of the fitness points
    /// shows the hypothesis cannot get near `to_beat` (a bail-out test).
    #[inline]
    fn score_bounded(
        &self,
        t: &Iso3,
        src: &[Point3],
        dst: &[Point3],
        thr2: f32,
        to_beat: f32,
    ) -> f32 {
        if let Scoring::Fitness {
            source_points,
            target_grid,
        } = self
        {
            let n = source_points.len();
            let head = n / 8;
            if head >= 32 && to_beat > 0.0 {
                let m = t.to_homogeneous();
                let near = |s: &Point3| {
                    target_grid.near(&Point3::new(
                        m[(0, 0)] * s.x + m[(0, 1)] * s.y + m[(0, 2)] * s.z + m[(0, 3)],
                        m[(1, 0)] * s.x + m[(1, 1)] * s.y + m[(1, 2)] * s.z + m[(1, 3)],
                        m[(2, 0)] * s.x + m[(2, 1)] * s.y + m[(2, 2)] * s.z + m[(2, 3)],
                    ))
                };
                let first = source_points[..head].iter().filter(|s| near(s)).count() as f32;
                // Half the rate the current best needs: loose enough to rarely reject a winner.
                if first < 0.5 * to_beat * head as f32 / n as f32 {
                    return 0.0;
                }
                return first + source_points[head..].iter().filter(|s| near(s)).count() as f32;
            }
        }
        self.score(t, src, dst, thr2)
    }

    #[inline]
    fn score(&self, t: &Iso3, src: &[Point3], dst: &[Point3], thr2: f32) -> f32 {
        match self {
            Scoring::Correspondences => score_transform(t, src, dst, thr2).0,
            Scoring::Fitness {
                source_points,
                target_grid,
            } => {
                let m = t.to_homogeneous();
                source_points
                    .iter()
                    .filter(|s| {
                        let p = Point3::new(
                            m[(0, 0)] * s.x + m[(0, 1)] * s.y + m[(0, 2)] * s.z + m[(0, 3)],
                            m[(1, 0)] * s.x + m[(1, 1)] * s.y + m[(1, 2)] * s.z + m[(1, 3)],
                            m[(2, 0)] * s.x + m[(2, 1)] * s.y + m[(2, 2)] * s.z + m[(2, 3)],
                        );
                        target_grid.near(&p)
                    })
                    .count() as f32
            }
        }
    }
}

mod sampler;

use sampler::{run_batch, BatchCtx, Probes, TopK};

/// Estimates `target_from_source` from candidate correspondences (source index, target index).
pub fn ransac(
    source: &[Point3],
    target: &[Point3],
    correspondences: &[(u32, u32)],
    scoring: Scoring<'_>,
    params: &RansacParams,
) -> Result<GlobalResult> {
    validate(source, target, correspondences, params)?;
    let corr: Vec<(Point3, Point3)> = correspondences
        .iter()
        .map(|&(i, j)| (source[i as usize], target[j as usize]))
        .collect();
    let src: Vec<Point3> = corr.iter().map(|c| c.0).collect();
    let dst: Vec<Point3> = corr.iter().map(|c| c.1).collect();
    let pool = match params.sample_from_best {
        0 => corr.len(),
        k => k.clamp(3, corr.len()),
    };
    let thr2 = params.max_correspondence_m * params.max_correspondence_m;
    let sim = params.edge_length_ratio;
    let batch_size = params.batch_size.max(1);
    let total_batches = params.max_iterations.div_ceil(batch_size);

    let centre =
        Point3::from(src.iter().map(|p| p.coords).sum::<crate::math::Vec3>() / src.len() as f32);
    let mut top = TopK::new(params.keep_top, centre);
    let mut probes = Probes::default();
    let mut done = 0usize;
    let mut batch0 = 0usize;
    let ctx = BatchCtx {
        src: &src,
        dst: &dst,
        pool,
        scoring: &scoring,
        thr2,
        sim,
        probes: params.guided_probes,
        seed: params.seed,
        keep: params.keep_top,
        centre,
    };
    while batch0 < total_batches {
        // Rounds of a fixed size, so the early exit happens at the same point on any machine.
        let round_end = (batch0 + params.round_batches.max(1)).min(total_batches);
        let round: Vec<(TopK, Probes)> = (batch0..round_end)
            .into_par_iter()
            .map(|b| {
                let iters = batch_size.min(params.max_iterations - b * batch_size);
                run_batch(&ctx, iters, b)
            })
            .collect();
        done += (batch0..round_end)
            .map(|b| batch_size.min(params.max_iterations - b * batch_size))
            .sum::<usize>();
        batch0 = round_end;
        // Merged in batch order, so the result does not depend on the thread count.
        for (r, p) in round {
            top = top.merge(r);
            probes.add(&p);
        }
        if let Some(b) = top.items.first() {
            // The inlier ratio of the sampled head bounds how many draws are needed; guided
            // sampling raises the chance of an all-inlier triple, estimated from the probes.
            let head_inliers: Vec<usize> = (0..pool)
                .filter(|&i| (b.transform * src[i] - dst[i]).norm_squared() <= thr2)
                .collect();
            let w = head_inliers.len() as f64 / pool as f64;
            let mut needed = needed_iterations(w, params.confidence);
            if params.guided_probes > 0 {
                needed = needed.min(ctx.guided_needed(&head_inliers, &probes, params.confidence));
            }
            if done >= needed {
                break;
            }
        }
    }
    if top.items.is_empty() {
        return Err(Error::invalid(
            "correspondences",
            "no sample passed the edge-length and distance checks",
        ));
    }
    let polished: Vec<(Iso3, f32)> = top
        .items
        .iter()
        .map(|b| polish(&corr, &src, &dst, &scoring, thr2, b.transform, b.score))
        .collect();
    let (t, score) = polished[0];
    // Polishing can pull two hypotheses onto the same pose: keep the first of each.
    let mut candidates: Vec<Iso3> = Vec::with_capacity(polished.len());
    for (c, _) in &polished {
        if !candidates.iter().any(|k| top.same(k, c)) {
            candidates.push(*c);
        }
    }
    let inliers = score_transform(&t, &src, &dst, thr2).1;
    tracing::trace!(iterations = done, inliers, score, "ransac done");
    Ok(GlobalResult {
        target_from_source: t,
        inlier_correspondences: inliers,
        iterations: done,
        fitness: Fitness::default(),
        candidates,
    })
}

/// Least squares on the consensus set while the score does not drop.
fn polish(
    corr: &[(Point3, Point3)],
    src: &[Point3],
    dst: &[Point3],
    scoring: &Scoring<'_>,
    thr2: f32,
    start: Iso3,
    start_score: f32,
) -> (Iso3, f32) {
    let (mut t, mut score) = (start, start_score);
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
                let s2 = scoring.score(&t2, src, dst, thr2);
                if s2 < score {
                    break;
                }
                t = t2;
                score = s2;
            }
            None => break,
        }
    }
    (t, score)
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
pub(super) mod tests {
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::geometry::kabsch::pose_error;
    use crate::math::Vec3;

    pub(super) type Scene = (Vec<Point3>, Vec<Point3>, Vec<(u32, u32)>, Iso3);

    /// 600 pairs on a 10 cm cube under a known transform, `outlier_ratio` of them random.
    pub(super) fn scene(outlier_ratio: f64, seed: u64) -> Scene {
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
        let r = ransac(
            &s,
            &d,
            &c,
            Scoring::Correspondences,
            &RansacParams::default(),
        )
        .unwrap();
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
        let a = one.install(|| ransac(&s, &d, &c, Scoring::Correspondences, &p).unwrap());
        let b = three.install(|| ransac(&s, &d, &c, Scoring::Correspondences, &p).unwrap());
        assert_eq!(a, b);
    }

    #[test]
    fn degenerate_inputs_are_errors() {
        let p = RansacParams::default();
        let pts = vec![Point3::origin(); 3];
        assert!(ransac(&pts, &pts, &[(0, 0), (1, 1)], Scoring::Correspondences, &p).is_err());
        assert!(ransac(
            &pts,
            &pts,
            &[(0, 0), (1, 1), (5, 2)],
            Scoring::Correspondences,
            &p
        )
        .is_err());
        // Coincident points never pass Kabsch: a clear error, not a panic.
        assert!(ransac(
            &pts,
            &pts,
            &[(0, 0), (1, 1), (2, 2)],
            Scoring::Correspondences,
            &p
        )
        .is_err());
    }
}
