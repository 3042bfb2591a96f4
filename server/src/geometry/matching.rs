//! Correspondences from descriptors: nearest neighbours in FPFH space, both ways, so RANSAC and
//! FGR can share one matching pass (and its mutual filter).

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

use super::fpfh::{Fpfh, FPFH_DIM};
use crate::error::{Error, Result};

/// Nearest-neighbour matches in both directions between two descriptor sets.
#[derive(Debug, Clone)]
pub struct FeatureMatches {
    /// For each source descriptor, the index of its nearest target descriptor.
    pub source_to_target: Vec<u32>,
    /// For each target descriptor, the index of its nearest source descriptor.
    pub target_to_source: Vec<u32>,
    /// For each source descriptor, nearest / second-nearest target distance (Lowe's ratio):
    /// low means a distinctive match.
    pub source_ratio: Vec<f32>,
}

impl FeatureMatches {
    /// Pairs (source, target) that are each other's nearest neighbour.
    pub fn mutual(&self) -> Vec<(u32, u32)> {
        self.source_to_target
            .iter()
            .enumerate()
            .filter(|&(i, &j)| self.target_to_source[j as usize] as usize == i)
            .map(|(i, &j)| (i as u32, j))
            .collect()
    }

    /// Every source point with its nearest target (the one-way set).
    pub fn forward(&self) -> Vec<(u32, u32)> {
        self.source_to_target
            .iter()
            .enumerate()
            .map(|(i, &j)| (i as u32, j))
            .collect()
    }

    /// Forward pairs ordered by distinctiveness (ascending ratio, ties by index): RANSAC samples
    /// from the head of this list and scores on all of it.
    pub fn forward_by_ratio(&self) -> Vec<(u32, u32)> {
        let mut v = self.forward();
        v.sort_by(|a, b| {
            self.source_ratio[a.0 as usize]
                .total_cmp(&self.source_ratio[b.0 as usize])
                .then(a.0.cmp(&b.0))
        });
        v
    }

    /// Union of both directions, deduplicated and sorted (what FGR starts from before its tests).
    pub fn union(&self) -> Vec<(u32, u32)> {
        let mut v = self.forward();
        v.extend(
            self.target_to_source
                .iter()
                .enumerate()
                .map(|(j, &i)| (i, j as u32)),
        );
        v.sort_unstable();
        v.dedup();
        v
    }
}

type FeatureTree = ImmutableKdTree<f32, FPFH_DIM>;

/// Nearest index and nearest/second-nearest distance ratio for every query.
fn nearest_all(index_of: &[Fpfh], queries: &[Fpfh]) -> Result<Vec<(u32, f32)>> {
    let tree = FeatureTree::new_from_slice(index_of)
        .map_err(|e| Error::Internal(format!("feature kd-tree: {e:?}")))?;
    let two = std::num::NonZeroUsize::new(2.min(index_of.len())).expect("non-empty");
    Ok(queries
        .par_iter()
        .map(|q| {
            let r = tree
                .query(q)
                .nearest_n::<SquaredEuclidean<f32>>(two)
                .execute();
            let ratio = if r.len() > 1 && r[1].distance > 0.0 {
                (r[0].distance / r[1].distance).sqrt()
            } else {
                1.0
            };
            (r[0].item, ratio)
        })
        .collect())
}

/// Matches descriptors both ways with kd-trees in the 33-D descriptor space.
pub fn match_features(source: &[Fpfh], target: &[Fpfh]) -> Result<FeatureMatches> {
    if source.is_empty() || target.is_empty() {
        return Err(Error::invalid("features", "no descriptors to match"));
    }
    if source
        .iter()
        .chain(target)
        .any(|f| f.iter().any(|v| !v.is_finite()))
    {
        return Err(Error::invalid(
            "features",
            "contains NaN or infinite values",
        ));
    }
    let (s2t, t2s) = rayon::join(
        || nearest_all(target, source),
        || nearest_all(source, target),
    );
    let (s2t, t2s) = (s2t?, t2s?);
    Ok(FeatureMatches {
        source_to_target: s2t.iter().map(|m| m.0).collect(),
        target_to_source: t2s.iter().map(|m| m.0).collect(),
        source_ratio: s2t.iter().map(|m| m.1).collect(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_are_exact_nearest_neighbours() {
        let mk = |i: usize, shift: f32| {
            let mut f = [0f32; FPFH_DIM];
            for (k, v) in f.iter_mut().enumerate() {
                *v = ((i * 7 + k * 3) % 11) as f32 + shift + (i as f32) * 0.01;
            }
            f
        };
        let src: Vec<Fpfh> = (0..200).map(|i| mk(i, 0.0)).collect();
        let tgt: Vec<Fpfh> = (0..200).rev().map(|i| mk(i, 0.001)).collect();
        let m = match_features(&src, &tgt).unwrap();
        for (i, q) in src.iter().enumerate() {
            let best = (0..tgt.len())
                .min_by(|&a, &b| {
                    let da: f32 = q.iter().zip(&tgt[a]).map(|(x, y)| (x - y).powi(2)).sum();
                    let db: f32 = q.iter().zip(&tgt[b]).map(|(x, y)| (x - y).powi(2)).sum();
                    da.total_cmp(&db)
                })
                .unwrap();
            assert_eq!(m.source_to_target[i] as usize, best);
        }
        assert_eq!(m.mutual().len(), 200);
        assert!(match_features(&[], &tgt).is_err());
    }
}
