//! A small, cache-friendly kd-tree for one kind of query only: the exact nearest point within a
//! distance bound, optionally seeded with a guess (the previous ICP iteration's neighbour).
//!
//! ICP and fitness evaluation ignore pairs beyond their correspondence distance, so a search
//! that knows the bound prunes most of the tree for far queries, and a good guess prunes it for
//! near ones. Layout: an implicit balanced tree (node `i` has children `2i+1`, `2i+2`) over
//! leaves of at most [`LEAF`] points, coordinates stored per axis (structure of arrays) in leaf
//! order.

use crate::math::Point3;

/// Points per leaf at most; small leaves keep the scan short once the bound is tight.
const LEAF: usize = 8;

/// Implicit kd-tree over reordered points.
pub(super) struct FlatTree {
    /// Coordinates per axis, in leaf order.
    coords: [Vec<f32>; 3],
    /// Input index of each slot.
    ids: Vec<u32>,
    /// Slot of each input index (to evaluate a guess).
    slot_of: Vec<u32>,
    /// Split axis per inner node.
    axis: Vec<u8>,
    /// Split coordinate per inner node: left child ≤ split ≤ right child.
    split: Vec<f32>,
    /// First slot of each leaf, plus one past the last.
    leaf_start: Vec<u32>,
    /// Levels of inner nodes (0: the root is a leaf).
    depth: u32,
}

impl FlatTree {
    /// Builds the tree; `points` must be non-empty, finite and fewer than 2^32 (the caller checks).
    pub(super) fn new(points: &[Point3]) -> Self {
        let n = points.len();
        let mut depth = 0u32;
        while n >> depth > LEAF {
            depth += 1;
        }
        let inner = (1usize << depth) - 1;
        let mut perm: Vec<u32> = (0..n as u32).collect();
        let mut tree = Self {
            coords: [Vec::new(), Vec::new(), Vec::new()],
            ids: Vec::new(),
            slot_of: vec![0; n],
            axis: vec![0; inner],
            split: vec![0.0; inner],
            leaf_start: vec![0; (1usize << depth) + 1],
            depth,
        };
        tree.build(points, &mut perm, 0, 0, 0);
        tree.leaf_start[1usize << depth] = n as u32;
        for (a, coords) in tree.coords.iter_mut().enumerate() {
            *coords = perm.iter().map(|&i| points[i as usize][a]).collect();
        }
        for (slot, &i) in perm.iter().enumerate() {
            tree.slot_of[i as usize] = slot as u32;
        }
        tree.ids = perm;
        tree
    }

    fn build(
        &mut self,
        points: &[Point3],
        perm: &mut [u32],
        offset: usize,
        node: usize,
        level: u32,
    ) {
        if level == self.depth {
            let leaf = node - ((1usize << self.depth) - 1);
            self.leaf_start[leaf] = offset as u32;
            return;
        }
        // Split the widest extent at the median, so both halves hold half the points.
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        for &i in perm.iter() {
            let p = &points[i as usize];
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        let a = (0..3)
            .max_by(|&x, &y| (hi[x] - lo[x]).total_cmp(&(hi[y] - lo[y])))
            .unwrap_or(0);
        let mid = perm.len() / 2;
        if !perm.is_empty() {
            perm.select_nth_unstable_by(mid.min(perm.len() - 1), |&x, &y| {
                points[x as usize][a].total_cmp(&points[y as usize][a])
            });
        }
        self.axis[node] = a as u8;
        self.split[node] = perm.get(mid).map_or(0.0, |&i| points[i as usize][a]);
        let (left, right) = perm.split_at_mut(mid);
        self.build(points, left, offset, 2 * node + 1, level + 1);
        self.build(points, right, offset + mid, 2 * node + 2, level + 1);
    }

    /// The input index of, and squared distance to, the nearest point whose squared distance is
    /// at most `max_d2`; `guess` (an input index) may be any point, it only speeds the search.
    #[inline]
    pub(super) fn nearest_within(
        &self,
        query: &Point3,
        max_d2: f32,
        guess: Option<usize>,
    ) -> Option<(usize, f32)> {
        let q = [query.x, query.y, query.z];
        // Accept d2 <= max_d2: the bound is exclusive, so start one step above it.
        let mut best = (u32::MAX, next_up(max_d2));
        if let Some(g) = guess.and_then(|g| self.slot_of.get(g)) {
            let d2 = self.dist2(*g as usize, &q);
            if d2 < best.1 {
                best = (*g, d2);
            }
        }
        self.search(&q, &mut best);
        (best.0 != u32::MAX).then(|| (self.ids[best.0 as usize] as usize, best.1))
    }

    #[inline(always)]
    fn dist2(&self, slot: usize, q: &[f32; 3]) -> f32 {
        let dx = self.coords[0][slot] - q[0];
        let dy = self.coords[1][slot] - q[1];
        let dz = self.coords[2][slot] - q[2];
        dx * dx + dy * dy + dz * dz
    }

    /// Depth-first search with the incremental distance to each node's cell (`rd`, built from
    /// the per-axis offsets `off`), a lower bound for every point below the node. Iterative:
    /// the far children met on the way down wait on a small stack, nearest last.
    #[inline]
    fn search(&self, q: &[f32; 3], best: &mut (u32, f32)) {
        let inner = self.split.len();
        let mut stack = [(0u32, 0f32, [0f32; 3]); 64];
        let mut top = 1usize;
        while top > 0 {
            top -= 1;
            let (node, rd, off) = stack[top];
            if rd >= best.1 {
                continue;
            }
            let mut node = node as usize;
            while node < inner {
                let a = self.axis[node] as usize;
                let d = q[a] - self.split[node];
                let (near, far) = if d <= 0.0 {
                    (2 * node + 1, 2 * node + 2)
                } else {
                    (2 * node + 2, 2 * node + 1)
                };
                let far_rd = rd - off[a] * off[a] + d * d;
                if far_rd < best.1 {
                    let mut far_off = off;
                    far_off[a] = d;
                    stack[top] = (far as u32, far_rd, far_off);
                    top += 1;
                }
                node = near;
            }
            let leaf = node - inner;
            let (s, e) = (
                self.leaf_start[leaf] as usize,
                self.leaf_start[leaf + 1] as usize,
            );
            let (xs, ys, zs) = (
                &self.coords[0][s..e],
                &self.coords[1][s..e],
                &self.coords[2][s..e],
            );
            for k in 0..xs.len() {
                let dx = xs[k] - q[0];
                let dy = ys[k] - q[1];
                let dz = zs[k] - q[2];
                let d2 = dx * dx + dy * dy + dz * dz;
                if d2 < best.1 {
                    *best = ((s + k) as u32, d2);
                }
            }
        }
    }
}

/// The next representable float above a non-negative finite `x`.
fn next_up(x: f32) -> f32 {
    if x.is_finite() && x >= 0.0 {
        f32::from_bits(x.to_bits() + 1)
    } else {
        x
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn brute(points: &[Point3], q: &Point3, max_d2: f32) -> Option<(usize, f32)> {
        points
            .iter()
            .enumerate()
            .map(|(i, p)| (i, (p - q).norm_squared()))
            .filter(|r| r.1 <= max_d2)
            .min_by(|a, b| a.1.total_cmp(&b.1))
    }

    #[test]
    fn bounded_nearest_matches_brute_force_with_and_without_guesses() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for n in [1usize, 2, 7, 8, 9, 100, 1000, 3001] {
            // A surface-like cloud with duplicates and a few far points.
            let mut pts: Vec<Point3> = (0..n)
                .map(|_| {
                    let (u, v): (f32, f32) = (rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0));
                    Point3::new(u * 0.1, v * 0.1, 0.02 * (u * 3.0).sin())
                })
                .collect();
            if n > 10 {
                pts[5] = pts[3];
            }
            let tree = FlatTree::new(&pts);
            for _ in 0..300 {
                let q = Point3::new(
                    rng.gen_range(-0.15..0.15),
                    rng.gen_range(-0.15..0.15),
                    rng.gen_range(-0.05..0.05),
                );
                for max_d2 in [1e-6f32, 1e-4, 1e-3, f32::MAX] {
                    let want = brute(&pts, &q, max_d2);
                    let guess = rng.gen_range(0..n);
                    for g in [None, Some(guess)] {
                        let got = tree.nearest_within(&q, max_d2, g);
                        match (got, want) {
                            (None, None) => {}
                            (Some(a), Some(b)) => {
                                assert_eq!(a.1, b.1, "n {n} distance");
                                assert_eq!(pts[a.0], pts[b.0], "n {n} point");
                            }
                            _ => panic!("n {n} max {max_d2}: {got:?} vs {want:?}"),
                        }
                    }
                }
            }
        }
    }
}
