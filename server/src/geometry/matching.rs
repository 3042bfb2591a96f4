//! Correspondences from descriptors: nearest neighbours in FPFH space, both ways, so RANSAC and
//! FGR can share one matching pass (and its mutual filter).

use nalgebra::DMatrix;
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

/// Source rows per parallel task and target columns per tile: a 128 × 2048 tile of squared
/// distances (1 MiB) stays in cache while it is scanned.
const ROW_BLOCK: usize = 128;
const COL_BLOCK: usize = 2048;

/// Best two target candidates of one source row: (squared distance, index) each.
#[derive(Clone, Copy)]
struct BestTwo {
    d0: f32,
    i0: u32,
    d1: f32,
}

impl BestTwo {
    const EMPTY: Self = Self {
        d0: f32::INFINITY,
        i0: u32::MAX,
        d1: f32::INFINITY,
    };

    #[inline]
    fn push(&mut self, d: f32, i: u32) {
        if d < self.d0 {
            self.d1 = self.d0;
            self.d0 = d;
            self.i0 = i;
        } else if d < self.d1 {
            self.d1 = d;
        }
    }
}

/// One row block's best two targets per row and best (squared distance, source) per target.
type BlockBest = (Vec<BestTwo>, Vec<(f32, u32)>);

/// Exact nearest neighbours both ways from one pass over the full distance matrix, computed in
/// cache-sized tiles as ‖s‖² + ‖t‖² − 2 s·t with a matrix product (SIMD, via nalgebra's
/// matrixmultiply backend): in 33-D a kd-tree visits most leaves anyway, so the dense product is
/// many times faster. Ties go to the lower index, and the result is independent of the thread
/// count. Returns per source (nearest target, nearest/second distance ratio) and per target its
/// nearest source.
fn nearest_both_ways(source: &[Fpfh], target: &[Fpfh]) -> (Vec<(u32, f32)>, Vec<u32>) {
    let flat = |f: &[Fpfh]| -> Vec<f32> { f.iter().flat_map(|d| d.iter().copied()).collect() };
    let (fs, ft) = (flat(source), flat(target));
    // Column j of each matrix is descriptor j.
    let s_mat = DMatrix::from_column_slice(FPFH_DIM, source.len(), &fs);
    let t_mat = DMatrix::from_column_slice(FPFH_DIM, target.len(), &ft);
    let sq = |f: &[Fpfh]| -> Vec<f32> {
        f.iter()
            .map(|d| d.iter().map(|v| v * v).sum::<f32>())
            .collect()
    };
    let (ns, nt) = (sq(source), sq(target));
    let m = target.len();
    let blocks: Vec<BlockBest> = (0..source.len().div_ceil(ROW_BLOCK))
        .into_par_iter()
        .map(|b| {
            let r0 = b * ROW_BLOCK;
            let rows = ROW_BLOCK.min(source.len() - r0);
            let a = s_mat.columns(r0, rows).transpose();
            let mut best = vec![BestTwo::EMPTY; rows];
            let mut col_best = vec![(f32::INFINITY, u32::MAX); m];
            let mut tile = DMatrix::<f32>::zeros(rows, COL_BLOCK.min(m));
            for c0 in (0..m).step_by(COL_BLOCK) {
                let cols = COL_BLOCK.min(m - c0);
                if tile.ncols() != cols {
                    tile = DMatrix::zeros(rows, cols);
                }
                // tile = −2 · Sᵀ T over this block.
                tile.gemm(-2.0, &a, &t_mat.columns(c0, cols), 0.0);
                for (jj, col) in tile.column_iter().enumerate() {
                    let j = c0 + jj;
                    let tj = nt[j];
                    let cb = &mut col_best[j];
                    for (ii, &v) in col.iter().enumerate() {
                        let d = (ns[r0 + ii] + tj + v).max(0.0);
                        best[ii].push(d, j as u32);
                        if d < cb.0 {
                            *cb = (d, (r0 + ii) as u32);
                        }
                    }
                }
            }
            (best, col_best)
        })
        .collect();
    let mut s2t = Vec::with_capacity(source.len());
    let mut t2s = vec![(f32::INFINITY, u32::MAX); m];
    for (best, col_best) in blocks {
        s2t.extend(best.iter().map(|b| {
            let ratio = if b.d1.is_finite() && b.d1 > 0.0 {
                (b.d0 / b.d1).sqrt()
            } else {
                1.0
            };
            (b.i0, ratio)
        }));
        // Blocks come in source order, so a strict comparison keeps the lowest index on ties.
        for (t, c) in t2s.iter_mut().zip(col_best) {
            if c.0 < t.0 {
                *t = c;
            }
        }
    }
    (s2t, t2s.into_iter().map(|t| t.1).collect())
}

/// Matches descriptors both ways (exact nearest neighbours in the 33-D descriptor space).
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
    let (s2t, t2s) = nearest_both_ways(source, target);
    Ok(FeatureMatches {
        source_to_target: s2t.iter().map(|m| m.0).collect(),
        target_to_source: t2s,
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

    #[test]
    fn both_directions_are_nearest_across_tile_boundaries() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let mut gen = |n: usize| -> Vec<Fpfh> {
            (0..n)
                .map(|_| {
                    let mut f = [0f32; FPFH_DIM];
                    f.iter_mut().for_each(|v| *v = rng.gen_range(0.0..60.0));
                    f
                })
                .collect()
        };
        // More rows than one row block and more columns than one column tile.
        let (src, tgt) = (gen(ROW_BLOCK + 45), gen(COL_BLOCK + 77));
        let m = match_features(&src, &tgt).unwrap();
        let d2 =
            |a: &Fpfh, b: &Fpfh| -> f32 { a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum() };
        for (i, q) in src.iter().enumerate() {
            let mut ds: Vec<f32> = tgt.iter().map(|t| d2(q, t)).collect();
            let got = ds[m.source_to_target[i] as usize];
            ds.sort_by(f32::total_cmp);
            assert!(got <= ds[0] * 1.0001 + 1e-3, "row {i}: {got} vs {}", ds[0]);
            let ratio = (ds[0] / ds[1]).sqrt();
            assert!((m.source_ratio[i] - ratio).abs() < 1e-3, "ratio of row {i}");
        }
        for (j, t) in tgt.iter().enumerate() {
            let best = src.iter().map(|q| d2(q, t)).fold(f32::INFINITY, f32::min);
            let got = d2(&src[m.target_to_source[j] as usize], t);
            assert!(got <= best * 1.0001 + 1e-3, "column {j}: {got} vs {best}");
        }
        assert!(match_features(&src, &[[f32::NAN; FPFH_DIM]]).is_err());
    }
}
