//! RANSAC's inner loop: uniform or edge-guided triples, Kabsch, the distance check and scoring per
//! seeded batch, a top-k list of mutually distinct hypotheses, and the probe statistics that
//! make the guided early exit possible.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::Scoring;
use crate::geometry::kabsch::kabsch;
use crate::math::{Iso3, Point3};

#[derive(Clone, Copy)]
pub(super) struct Best {
    pub(super) score: f32,
    pub(super) batch: usize,
    pub(super) transform: Iso3,
}

/// Two hypotheses closer than this (rotation, and displacement of the correspondences' centroid)
/// count as one when keeping the top few.
const SAME_ROTATION_RAD: f32 = 10.0 * std::f32::consts::PI / 180.0;
const SAME_DISPLACEMENT_M: f32 = 0.01;

/// The best few mutually distinct hypotheses, best first.
#[derive(Clone)]
pub(super) struct TopK {
    k: usize,
    centre: Point3,
    pub(super) items: Vec<Best>,
}

impl TopK {
    pub(super) fn new(k: usize, centre: Point3) -> Self {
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

    /// Whether two hypotheses count as one (close rotation and close centroid displacement).
    pub(super) fn same(&self, a: &Iso3, b: &Iso3) -> bool {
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

    pub(super) fn merge(mut self, other: TopK) -> TopK {
        for c in other.items {
            self.push(c);
        }
        self
    }
}

#[inline]
fn edges_similar(a: f32, b: f32, sim: f32) -> bool {
    let (lo, hi) = if a < b { (a, b) } else { (b, a) };
    lo >= hi * sim
}

/// Guided sampling's probe counts: how often a random pair passes the edge check against the
/// first pair (b) and against both (c).
#[derive(Default, Clone, Copy)]
pub(super) struct Probes {
    b_tries: u64,
    b_hits: u64,
    c_tries: u64,
    c_hits: u64,
}

impl Probes {
    pub(super) fn add(&mut self, o: &Probes) {
        self.b_tries += o.b_tries;
        self.b_hits += o.b_hits;
        self.c_tries += o.c_tries;
        self.c_hits += o.c_hits;
    }
}

/// Inliers sampled when measuring how many of them pass the edge check with each other.
const COMPAT_SAMPLE: usize = 96;

/// What every batch shares.
pub(super) struct BatchCtx<'a> {
    pub(super) src: &'a [Point3],
    pub(super) dst: &'a [Point3],
    pub(super) pool: usize,
    pub(super) scoring: &'a Scoring<'a>,
    pub(super) thr2: f32,
    pub(super) sim: f32,
    pub(super) probes: usize,
    pub(super) seed: u64,
    pub(super) keep: usize,
    pub(super) centre: Point3,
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
    fn partners(
        &self,
        rng: &mut ChaCha8Rng,
        a: usize,
        probes: &mut Probes,
    ) -> Option<(usize, usize)> {
        let n = self.pool;
        if self.probes == 0 {
            let (b, c) = (rng.gen_range(0..n), rng.gen_range(0..n));
            if a == b || b == c || a == c {
                return None;
            }
            let ok = self.edge_ok(a, b) && self.edge_ok(b, c) && self.edge_ok(a, c);
            return ok.then_some((b, c));
        }
        let mut found = None;
        for _ in 0..self.probes {
            probes.b_tries += 1;
            let b = rng.gen_range(0..n);
            if b != a && self.edge_ok(a, b) {
                found = Some(b);
                break;
            }
        }
        let b = found?;
        probes.b_hits += 1;
        for _ in 0..4 * self.probes {
            probes.c_tries += 1;
            let c = rng.gen_range(0..n);
            if c != a && c != b && self.edge_ok(a, c) && self.edge_ok(b, c) {
                probes.c_hits += 1;
                return Some((b, c));
            }
        }
        None
    }

    /// Draws needed for `confidence` under guided sampling when `inliers` (indices into the
    /// pool) are the true matches: P(all-inlier triple) = P(a ∈ I) · P(b ∈ I | a) · P(c ∈ I | a, b),
    /// where b is uniform over the pairs compatible with a (about q_b · n of them, q_b measured by
    /// the probes) of which the inliers compatible with a are a share f_b measured on the inliers
    /// themselves; likewise for c.
    pub(super) fn guided_needed(
        &self,
        inliers: &[usize],
        probes: &Probes,
        confidence: f64,
    ) -> usize {
        let k = inliers.len();
        if k < 3 || probes.b_hits == 0 || probes.c_hits == 0 {
            return usize::MAX;
        }
        let n = self.pool as f64;
        let q_b = probes.b_hits as f64 / probes.b_tries as f64;
        let q_c = probes.c_hits as f64 / probes.c_tries as f64;
        let step = k.div_ceil(COMPAT_SAMPLE);
        let sub: Vec<usize> = inliers.iter().step_by(step).copied().collect();
        let m = sub.len();
        let (mut pairs, mut compatible, mut triples, mut third) = (0u64, 0u64, 0u64, 0u64);
        for (x, &i) in sub.iter().enumerate() {
            for &j in &sub[x + 1..] {
                pairs += 1;
                if !self.edge_ok(i, j) {
                    continue;
                }
                compatible += 1;
                for &l in &sub {
                    if l != i && l != j {
                        triples += 1;
                        third += u64::from(self.edge_ok(i, l) && self.edge_ok(j, l));
                    }
                }
            }
        }
        if m < 3 || compatible == 0 || triples == 0 {
            return usize::MAX;
        }
        let f_b = compatible as f64 / pairs as f64;
        let f_c = third as f64 / triples as f64;
        let p_b = (f_b * (k - 1) as f64 / (q_b * n)).min(1.0);
        let p_c = (f_c * (k - 2) as f64 / (q_c * n)).min(1.0);
        let p = (k as f64 / n) * p_b * p_c;
        if p >= 1.0 {
            return 1;
        }
        ((1.0 - confidence).ln() / (1.0 - p).ln()).ceil().max(1.0) as usize
    }
}

pub(super) fn run_batch(ctx: &BatchCtx<'_>, iters: usize, batch: usize) -> (TopK, Probes) {
    let mut rng = ChaCha8Rng::seed_from_u64(ctx.seed);
    rng.set_stream(batch as u64);
    let (src, dst, thr2) = (ctx.src, ctx.dst, ctx.thr2);
    let mut top = TopK::new(ctx.keep, ctx.centre);
    let mut probes = Probes::default();
    for _ in 0..iters {
        let a = rng.gen_range(0..ctx.pool);
        let Some((b, c)) = ctx.partners(&mut rng, a, &mut probes) else {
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
    (top, probes)
}

#[cfg(test)]
mod tests {
    use super::super::tests::scene;
    use super::super::{ransac, RansacParams, Scoring};
    use crate::geometry::kabsch::pose_error;

    fn guided() -> RansacParams {
        RansacParams {
            guided_probes: 64,
            keep_top: 4,
            ..Default::default()
        }
    }

    #[test]
    fn guided_sampling_recovers_and_exits_early_at_3_percent_inliers() {
        // 18 inliers of 600: uniform triples would need ~250k draws for 0.999.
        let (s, d, c, t) = scene(0.97, 7);
        let r = ransac(&s, &d, &c, Scoring::Correspondences, &guided()).unwrap();
        let (deg, m) = pose_error(&r.target_from_source, &t);
        assert!(deg < 1.0 && m < 0.002, "{deg} deg {m} m");
        assert!(r.iterations < 100_000, "no early exit: {}", r.iterations);
        let plain = ransac(
            &s,
            &d,
            &c,
            Scoring::Correspondences,
            &RansacParams::default(),
        )
        .unwrap();
        assert_eq!(
            plain.iterations, 100_000,
            "uniform sampling cannot exit here"
        );
    }

    #[test]
    fn candidates_are_distinct_and_best_first() {
        let (s, d, c, _) = scene(0.9, 11);
        let r = ransac(&s, &d, &c, Scoring::Correspondences, &guided()).unwrap();
        assert!(!r.candidates.is_empty() && r.candidates.len() <= 4);
        assert_eq!(r.candidates[0], r.target_from_source);
        for (i, a) in r.candidates.iter().enumerate() {
            for b in &r.candidates[i + 1..] {
                let (deg, m) = pose_error(a, b);
                assert!(deg > 5.0 || m > 0.005, "near-duplicate candidates");
            }
        }
    }

    #[test]
    fn guided_result_is_the_same_for_any_thread_count() {
        let (s, d, c, _) = scene(0.95, 5);
        let run = |threads| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| ransac(&s, &d, &c, Scoring::Correspondences, &guided()).unwrap())
        };
        assert_eq!(run(1), run(3));
    }
}
