//! The adapted head: standardise → Linear → ReLU → Linear, with hand-written backward and Adam.

use crate::error::{Error, Result};
use nalgebra::DMatrix;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Products narrower than this many columns per core run on one core.
const MIN_PAR_COLS: usize = 1024;

/// `a · b` with the product's columns split over the cores. Each element is still one
/// matrix-multiply kernel's sum over the same k in the same order (the column split does not
/// touch the k loop), so the result is bit for bit the serial product's, for any thread count.
pub(crate) fn par_mul(a: &DMatrix<f32>, b: &DMatrix<f32>) -> DMatrix<f32> {
    let (m, n) = (a.nrows(), b.ncols());
    let parts = rayon::current_num_threads().min(n / MIN_PAR_COLS);
    if parts < 2 || m == 0 {
        return a * b;
    }
    let cols = n.div_ceil(parts);
    let mut out = DMatrix::<f32>::zeros(m, n);
    out.as_mut_slice()
        .par_chunks_mut(m * cols)
        .enumerate()
        .for_each(|(k, chunk)| {
            let c0 = k * cols;
            let width = chunk.len() / m;
            let mut view = nalgebra::DMatrixViewMut::from_slice(chunk, m, width);
            view.gemm(1.0, a, &b.columns(c0, width), 0.0);
        });
    out
}

/// `a · bᵀ` for a long shared dimension (a gradient's sum over every column), with the
/// product's rows split over the cores: again each element is the serial kernel's sum.
pub(crate) fn par_mul_transposed(a: &DMatrix<f32>, b: &DMatrix<f32>) -> DMatrix<f32> {
    let bt = b.transpose();
    let m = a.nrows();
    let parts = rayon::current_num_threads()
        .min(m / 8)
        .min(a.ncols() / MIN_PAR_COLS);
    if parts < 2 {
        return a * bt;
    }
    let rows = m.div_ceil(parts);
    let blocks: Vec<DMatrix<f32>> = (0..m)
        .step_by(rows)
        .collect::<Vec<_>>()
        .into_par_iter()
        .map(|r0| a.rows(r0, rows.min(m - r0)) * &bt)
        .collect();
    let mut out = DMatrix::<f32>::zeros(m, bt.ncols());
    for (block, r0) in blocks.iter().zip((0..m).step_by(rows)) {
        out.rows_mut(r0, block.nrows()).copy_from(block);
    }
    out
}

/// Two-layer MLP over standardised frozen features; weights column-major (nalgebra order).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Head {
    /// Input channels.
    pub d_in: usize,
    /// Hidden width.
    pub hidden: usize,
    /// Output width.
    pub d_out: usize,
    /// Per-channel mean of the reference features.
    pub mean: Vec<f32>,
    /// Per-channel 1/std of the reference features.
    pub inv_std: Vec<f32>,
    /// `hidden × d_in`.
    pub w1: Vec<f32>,
    /// `hidden`.
    pub b1: Vec<f32>,
    /// `d_out × hidden`.
    pub w2: Vec<f32>,
    /// `d_out`.
    pub b2: Vec<f32>,
}

/// Activations kept for the backward pass.
pub(crate) struct Forward {
    pub z1: DMatrix<f32>,
    pub h1: DMatrix<f32>,
    pub y: DMatrix<f32>,
}

/// Gradients, shaped like the head's parameters.
pub(crate) struct Grads {
    pub w1: DMatrix<f32>,
    pub b1: DMatrix<f32>,
    pub w2: DMatrix<f32>,
    pub b2: DMatrix<f32>,
}

impl Head {
    /// He-initialised weights from `normal` (a seeded N(0,1) sampler); small positive hidden
    /// biases so few units start dead, zero output biases.
    pub(crate) fn init(
        d_in: usize,
        hidden: usize,
        d_out: usize,
        mean: Vec<f32>,
        inv_std: Vec<f32>,
        normal: &mut dyn FnMut() -> f32,
    ) -> Self {
        let s1 = (2.0 / d_in as f32).sqrt();
        let s2 = (1.0 / hidden as f32).sqrt();
        Self {
            d_in,
            hidden,
            d_out,
            mean,
            inv_std,
            w1: (0..hidden * d_in).map(|_| normal() * s1).collect(),
            b1: vec![0.05; hidden],
            w2: (0..d_out * hidden).map(|_| normal() * s2).collect(),
            b2: vec![0.0; d_out],
        }
    }

    /// Checks every size against `d_in` (used when a state is loaded).
    pub fn validate(&self, d_in: usize) -> Result<()> {
        let ok = self.d_in == d_in
            && self.mean.len() == d_in
            && self.inv_std.len() == d_in
            && self.w1.len() == self.hidden * d_in
            && self.b1.len() == self.hidden
            && self.w2.len() == self.d_out * self.hidden
            && self.b2.len() == self.d_out;
        if !ok {
            return Err(Error::invalid(
                "adapted_state.head",
                "parameter sizes are inconsistent",
            ));
        }
        let finite = [
            &self.mean,
            &self.inv_std,
            &self.w1,
            &self.b1,
            &self.w2,
            &self.b2,
        ]
        .iter()
        .all(|v| v.iter().all(|x| x.is_finite()));
        if !finite {
            return Err(Error::invalid(
                "adapted_state.head",
                "contains NaN or infinite values",
            ));
        }
        Ok(())
    }

    fn mats(&self) -> (DMatrix<f32>, DMatrix<f32>) {
        (
            DMatrix::from_column_slice(self.hidden, self.d_in, &self.w1),
            DMatrix::from_column_slice(self.d_out, self.hidden, &self.w2),
        )
    }

    /// Forward pass over already standardised columns (`d_in × n`).
    pub(crate) fn forward_standardised(&self, x: &DMatrix<f32>) -> Forward {
        let (w1, w2) = self.mats();
        let mut z1 = par_mul(&w1, x);
        for mut col in z1.column_iter_mut() {
            for (v, b) in col.iter_mut().zip(&self.b1) {
                *v += b;
            }
        }
        let h1 = z1.map(|v| v.max(0.0));
        let mut y = par_mul(&w2, &h1);
        for mut col in y.column_iter_mut() {
            for (v, b) in col.iter_mut().zip(&self.b2) {
                *v += b;
            }
        }
        Forward { z1, h1, y }
    }

    /// Head outputs (`d_out × n`) for raw feature columns (`d_in × n`).
    pub fn forward(&self, x_raw: &DMatrix<f32>) -> DMatrix<f32> {
        let mut x = x_raw.clone();
        for mut col in x.column_iter_mut() {
            for k in 0..col.len() {
                col[k] = (col[k] - self.mean[k]) * self.inv_std[k];
            }
        }
        self.forward_standardised(&x).y
    }

    /// Backward pass: `d_m` is the loss gradient per segment mean (`d_out × segments`);
    /// `seg_of` maps a column to its segment and weight in that segment's mean.
    pub(crate) fn backward(
        &self,
        x: &DMatrix<f32>,
        fw: &Forward,
        d_m: &DMatrix<f32>,
        seg_of: &dyn Fn(usize) -> (usize, f32),
    ) -> Grads {
        let (_, w2) = self.mats();
        let n = x.ncols();
        let mut d_y = DMatrix::<f32>::zeros(self.d_out, n);
        for c in 0..n {
            let (s, w) = seg_of(c);
            d_y.column_mut(c).axpy(w, &d_m.column(s), 0.0);
        }
        let g_w2 = par_mul_transposed(&d_y, &fw.h1);
        let g_b2 = d_y.column_sum();
        let mut d_h = par_mul(&w2.transpose(), &d_y);
        d_h.zip_apply(&fw.z1, |g, z| {
            if z <= 0.0 {
                *g = 0.0
            }
        });
        let g_w1 = par_mul_transposed(&d_h, x);
        let g_b1 = d_h.column_sum();
        Grads {
            w1: g_w1,
            b1: DMatrix::from_column_slice(self.hidden, 1, g_b1.as_slice()),
            w2: g_w2,
            b2: DMatrix::from_column_slice(self.d_out, 1, g_b2.as_slice()),
        }
    }

    fn params_mut(&mut self) -> [&mut Vec<f32>; 4] {
        [&mut self.w1, &mut self.b1, &mut self.w2, &mut self.b2]
    }
}

/// Adam (β1 0.9, β2 0.999, ε 1e-8) over the head's four parameter arrays.
pub(crate) struct Adam {
    lr: f32,
    t: i32,
    m: [Vec<f32>; 4],
    v: [Vec<f32>; 4],
}

impl Adam {
    pub fn new(head: &Head, lr: f32) -> Self {
        let z = |n: usize| vec![0f32; n];
        let sizes = [head.w1.len(), head.b1.len(), head.w2.len(), head.b2.len()];
        Self {
            lr,
            t: 0,
            m: sizes.map(z),
            v: sizes.map(z),
        }
    }

    pub fn step(&mut self, head: &mut Head, g: &Grads) {
        self.t += 1;
        let (b1, b2, eps) = (0.9f32, 0.999f32, 1e-8f32);
        let c1 = 1.0 - b1.powi(self.t);
        let c2 = 1.0 - b2.powi(self.t);
        let grads = [
            g.w1.as_slice(),
            g.b1.as_slice(),
            g.w2.as_slice(),
            g.b2.as_slice(),
        ];
        for (k, p) in head.params_mut().into_iter().enumerate() {
            for (i, w) in p.iter_mut().enumerate() {
                let gi = grads[k][i];
                self.m[k][i] = b1 * self.m[k][i] + (1.0 - b1) * gi;
                self.v[k][i] = b2 * self.v[k][i] + (1.0 - b2) * gi * gi;
                *w -= self.lr * (self.m[k][i] / c1) / ((self.v[k][i] / c2).sqrt() + eps);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random(rows: usize, cols: usize, rng: &mut ChaCha8Rng) -> DMatrix<f32> {
        DMatrix::from_fn(rows, cols, |_, _| rng.gen_range(-1.0f32..1.0))
    }

    /// The split products are the serial ones bit for bit, on any number of threads.
    #[test]
    fn parallel_products_equal_the_serial_ones_exactly() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (w, x) = (random(64, 80, &mut rng), random(80, 5003, &mut rng));
        let (d, h) = (random(32, 5003, &mut rng), random(64, 5003, &mut rng));
        for threads in [1, 2, 3] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                assert_eq!(par_mul(&w, &x), &w * &x, "{threads} threads");
                assert_eq!(
                    par_mul_transposed(&d, &h),
                    &d * h.transpose(),
                    "{threads} threads"
                );
                assert_eq!(
                    par_mul(&w, &x.columns(0, 10).into_owned()),
                    &w * x.columns(0, 10)
                );
            });
        }
    }
}
