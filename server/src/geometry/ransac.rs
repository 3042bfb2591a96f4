//! RANSAC over 3D–3D correspondences: 3-point samples, an edge-length check before Kabsch, a
//! distance check after it, truncated-quadratic scoring on the correspondences, early exit on
//! confidence, and seeded parallel batches whose result does not depend on the thread count.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::grid::OccupancyGrid;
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

/// Batches run per round; fixed so that early exit happens at the same point on any machine.
const ROUND_BATCHES: usize = 16;

#[derive(Clone, Copy)]
struct Best {
    score: f32,
    batch: usize,
    transform: Iso3,
}

/// Two hypotheses closer than this (rotation, and displacement of the correspondences' centroid)
/// count as one when keeping the top few.
const SAME_ROTATION_RAD: f32 = 10.0 * std::f32::consts::PI / 180.0;
const SAME_DISPLACEMENT_M: f32 = 0.01;

/// The best few mutually distinct hypotheses, best first.
#[derive(Clone)]
struct TopK {
    k: usize,
    centre: Point3,
    items: Vec<Best>,
}

impl TopK {
    fn new(k: usize, centre: Point3) -> Self {
        Self {
            k: k.max(1),
            centre,
            items: Vec::with_capacity(k.max(1) + 1),
        }
    }

    /// Score a newcomer must beat to enter (0 while not full).
    #[inline]
    fn to_beat(&self) -> f32 {
        if self.items.len() < self.k {
            0.0
        } else {
            self.items.last().map_or(0.0, |b| b.score)
        }
    }

    fn same(&self, a: &Iso3, b: &Iso3) -> bool {
        a.rotation.angle_to(&b.rotation) < SAME_ROTATION_RAD
            && (a * self.centre - b * self.centre).norm() < SAME_DISPLACEMENT_M
    }

    /// Higher score first; ties to the lower batch (order-independent merging).
    fn ahead(a: &Best, b: &Best) -> bool {
        a.score > b.score || (a.score == b.score && a.batch < b.batch)
    }

    fn push(&mut self, c: Best) {
        if c.score <= 0.0 {
            return;
        }
        if let Some(pos) = self
            .items
            .iter()
            .position(|b| self.same(&b.transform, &c.transform))
        {
            if !Self::ahead(&c, &self.items[pos]) {
                return;
            }
            self.items.remove(pos);
        } else if self.items.len() >= self.k && !Self::ahead(&c, self.items.last().expect("full")) {
            return;
        }
        let at = self
            .items
            .iter()
            .position(|b| Self::ahead(&c, b))
            .unwrap_or(self.items.len());
        self.items.insert(at, c);
        self.items.truncate(self.k);
    }

    fn merge(mut self, other: TopK) -> TopK {
        for c in other.items {
            self.push(c);
        }
        self
    }
}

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
        let round_end = (batch0 + ROUND_BATCHES).min(total_batches);
        let round: Vec<TopK> = (batch0..round_end)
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
        for r in round {
            top = top.merge(r);
        }
        if let Some(b) = top.items.first() {
            // The inlier ratio of the sampled head bounds how many draws are needed (guided
            // sampling only raises the chance of an all-inlier triple, so this stays valid).
            let head_inliers = src[..pool]
                .iter()
                .zip(&dst[..pool])
                .filter(|(s, d)| (b.transform * *s - *d).norm_squared() <= thr2)
                .count();
            if done >= needed_iterations(head_inliers as f64 / pool as f64, params.confidence) {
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
    let inliers = score_transform(&t, &src, &dst, thr2).1;
    tracing::trace!(iterations = done, inliers, score, "ransac done");
    Ok(GlobalResult {
        target_from_source: t,
        inlier_correspondences: inliers,
        iterations: done,
        fitness: Fitness::default(),
        candidates: polished.iter().map(|p| p.0).collect(),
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

#[inline]
fn edges_similar(a: f32, b: f32, sim: f32) -> bool {
    let (lo, hi) = if a < b { (a, b) } else { (b, a) };
    lo >= hi * sim
}

/// What every batch shares.
struct BatchCtx<'a> {
    src: &'a [Point3],
    dst: &'a [Point3],
    pool: usize,
    scoring: &'a Scoring<'a>,
    thr2: f32,
    sim: f32,
    probes: usize,
    seed: u64,
    keep: usize,
    centre: Point3,
}

impl BatchCtx<'_> {
    /// Edge-length checker for pairs i, j: a rigid motion preserves the distance.
    #[inline]
    fn edge_ok(&self, i: usize, j: usize) -> bool {
        edges_similar(
            (self.src[i] - self.src[j]).norm_squared(),
            (self.dst[i] - self.dst[j]).norm_squared(),
            self.sim * self.sim,
        )
    }

    /// The second and third pairs of a sample seeded by `a`, or `None` when none qualify.
    #[inline]
    fn partners(&self, rng: &mut ChaCha8Rng, a: usize) -> Option<(usize, usize)> {
        let n = self.pool;
        if self.probes == 0 {
            let (b, c) = (rng.gen_range(0..n), rng.gen_range(0..n));
            if a == b || b == c || a == c {
                return None;
            }
            let ok = self.edge_ok(a, b) && self.edge_ok(b, c) && self.edge_ok(a, c);
            return ok.then_some((b, c));
        }
        let b = (0..self.probes)
            .map(|_| rng.gen_range(0..n))
            .find(|&b| b != a && self.edge_ok(a, b))?;
        let c = (0..4 * self.probes)
            .map(|_| rng.gen_range(0..n))
            .find(|&c| c != a && c != b && self.edge_ok(a, c) && self.edge_ok(b, c))?;
        Some((b, c))
    }
}

fn run_batch(ctx: &BatchCtx<'_>, iters: usize, batch: usize) -> TopK {
    let mut rng = ChaCha8Rng::seed_from_u64(ctx.seed);
    rng.set_stream(batch as u64);
    let (src, dst, thr2) = (ctx.src, ctx.dst, ctx.thr2);
    let mut top = TopK::new(ctx.keep, ctx.centre);
    for _ in 0..iters {
        let a = rng.gen_range(0..ctx.pool);
        let Some((b, c)) = ctx.partners(&mut rng, a) else {
            continue;
        };
        let sample = [
            (a as u32, a as u32),
            (b as u32, b as u32),
            (c as u32, c as u32),
        ];
        let Some(t) = kabsch(src, dst, &sample) else {
            continue;
        };
        // Distance checker on the sample itself.
        if [a, b, c]
            .iter()
            .any(|&i| (t * src[i] - dst[i]).norm_squared() > thr2)
        {
            continue;
        }
        let to_beat = top.to_beat();
        let score = ctx.scoring.score_bounded(&t, src, dst, thr2, to_beat);
        if score > to_beat {
            top.push(Best {
                score,
                batch,
                transform: t,
            });
        }
    }
    top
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

    type Scene = (Vec<Point3>, Vec<Point3>, Vec<(u32, u32)>, Iso3);

    fn scene(outlier_ratio: f64, seed: u64) -> Scene {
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
