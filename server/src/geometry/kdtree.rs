//! A thin wrapper over kiddo's immutable kd-tree for 3D points, so the rest of the geometry code
//! speaks `Point3` and squared metres and never touches kiddo's generic query builder. Nearest
//! queries (ICP's correspondence search, fitness) go to a flat tree of our own that knows the
//! caller's distance bound and a start guess ([`KdTree::nearest_within`]).

use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};

use crate::error::{Error, Result};
use crate::math::Point3;

mod flat;

type Sq = SquaredEuclidean<f32>;

/// Nearest-neighbour index over a fixed set of points; items are indices into the input slice.
pub struct KdTree {
    tree: ImmutableKdTree<f32, 3>,
    flat: flat::FlatTree,
    len: usize,
}

impl KdTree {
    /// Builds the index; rejects an empty or non-finite input since every query would be meaningless.
    pub fn new(points: &[Point3]) -> Result<Self> {
        if points.is_empty() {
            return Err(Error::invalid("points", "cannot index an empty cloud"));
        }
        if points.len() > u32::MAX as usize {
            return Err(Error::invalid("points", "more than 2^32 points"));
        }
        let coords: Vec<[f32; 3]> = points.iter().map(|p| [p.x, p.y, p.z]).collect();
        if coords.iter().flatten().any(|c| !c.is_finite()) {
            return Err(Error::invalid(
                "points",
                "contains NaN or infinite coordinates",
            ));
        }
        let tree = ImmutableKdTree::new_from_slice(&coords)
            .map_err(|e| Error::Internal(format!("kd-tree construction: {e:?}")))?;
        Ok(Self {
            tree,
            flat: flat::FlatTree::new(points),
            len: points.len(),
        })
    }

    /// Number of indexed points.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Always false: an empty tree cannot be built.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Index of and squared distance to the nearest indexed point.
    #[inline]
    pub fn nearest(&self, query: &Point3) -> (usize, f32) {
        self.flat
            .nearest_within(query, f32::MAX, None)
            .unwrap_or_else(|| {
                // Unreachable for finite queries; a NaN query falls back to kiddo's answer.
                let q = [query.x, query.y, query.z];
                let r = self.tree.query(&q).nearest_one::<Sq>().execute();
                (r.item as usize, r.distance)
            })
    }

    /// Index of and squared distance to the nearest indexed point if it lies within
    /// `max_dist2` (squared metres, inclusive), else `None`. `guess` is any index, e.g. the
    /// previous answer for a point that moved a little: it only makes the search faster, the
    /// answer is exact either way.
    #[inline]
    pub fn nearest_within(
        &self,
        query: &Point3,
        max_dist2: f32,
        guess: Option<usize>,
    ) -> Option<(usize, f32)> {
        self.flat.nearest_within(query, max_dist2, guess)
    }

    /// The `k` nearest points (index, squared distance), nearest first, appended to `out` after
    /// clearing it, so callers can reuse one buffer per thread.
    pub fn knn_into(&self, query: &Point3, k: usize, out: &mut Vec<(usize, f32)>) {
        out.clear();
        let Some(k) = NonZeroUsize::new(k.min(self.len)) else {
            return;
        };
        let q = [query.x, query.y, query.z];
        let found = self.tree.query(&q).nearest_n::<Sq>(k).execute();
        out.extend(found.into_iter().map(|r| (r.item as usize, r.distance)));
    }

    /// All points within `radius` (index, squared distance), in no particular order, into `out`.
    pub fn radius_into(&self, query: &Point3, radius: f32, out: &mut Vec<(usize, f32)>) {
        out.clear();
        let q = [query.x, query.y, query.z];
        self.tree
            .query(&q)
            .within::<Sq>(radius * radius)
            .unsorted()
            .visit(|r| out.push((r.item as usize, r.distance)));
    }

    /// Up to `max_nn` nearest points within `radius`, in no particular order (neighbourhood
    /// statistics need no sorting).
    pub fn hybrid_unsorted_into(
        &self,
        query: &Point3,
        radius: f32,
        max_nn: usize,
        out: &mut Vec<(usize, f32)>,
    ) {
        self.radius_into(query, radius, out);
        if out.len() > max_nn {
            out.select_nth_unstable_by(max_nn, |a, b| a.1.total_cmp(&b.1));
            out.truncate(max_nn);
        }
    }

    /// Up to `max_nn` nearest points within `radius` (Open3D's "hybrid" search), nearest first.
    pub fn hybrid_into(
        &self,
        query: &Point3,
        radius: f32,
        max_nn: usize,
        out: &mut Vec<(usize, f32)>,
    ) {
        self.radius_into(query, radius, out);
        if out.len() > max_nn {
            out.select_nth_unstable_by(max_nn, |a, b| a.1.total_cmp(&b.1));
            out.truncate(max_nn);
        }
        out.sort_unstable_by(|a, b| a.1.total_cmp(&b.1));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn queries_match_brute_force() {
        let pts: Vec<Point3> = (0..500)
            .map(|i| {
                let f = i as f32;
                Point3::new((f * 0.37).sin(), (f * 0.11).cos(), (f * 0.07).sin() * 0.5)
            })
            .collect();
        let tree = KdTree::new(&pts).unwrap();
        let q = Point3::new(0.1, 0.2, 0.0);
        let mut brute: Vec<(usize, f32)> = pts
            .iter()
            .enumerate()
            .map(|(i, p)| (i, (p - q).norm_squared()))
            .collect();
        brute.sort_by(|a, b| a.1.total_cmp(&b.1));
        assert_eq!(tree.nearest(&q).0, brute[0].0);
        let mut out = Vec::new();
        tree.knn_into(&q, 10, &mut out);
        let got: Vec<usize> = out.iter().map(|r| r.0).collect();
        let want: Vec<usize> = brute[..10].iter().map(|r| r.0).collect();
        assert_eq!(got, want);
        tree.radius_into(&q, 0.3, &mut out);
        let n = brute.iter().filter(|r| r.1 <= 0.09).count();
        assert_eq!(out.len(), n);
        tree.hybrid_into(&q, 1.0, 5, &mut out);
        assert_eq!(out.iter().map(|r| r.0).collect::<Vec<_>>(), want[..5]);
    }

    #[test]
    fn rejects_empty_and_nan() {
        assert!(KdTree::new(&[]).is_err());
        assert!(KdTree::new(&[Point3::new(f32::NAN, 0.0, 0.0)]).is_err());
    }
}
