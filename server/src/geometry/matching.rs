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

fn nearest_all(index_of: &[Fpfh], queries: &[Fpfh]) -> Result<Vec<u32>> {
    let tree = FeatureTree::new_from_slice(index_of)
        .map_err(|e| Error::Internal(format!("feature kd-tree: {e:?}")))?;
    Ok(queries
        .par_iter()
        .map(|q| {
            tree.query(q)
                .nearest_one::<SquaredEuclidean<f32>>()
                .execute()
                .item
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
    Ok(FeatureMatches {
        source_to_target: s2t?,
        target_to_source: t2s?,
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
