//! InfoNCE over segment representations, with its gradient.

use nalgebra::DMatrix;

/// Mean over ordered positive pairs (i ≠ j) of
/// `−log( exp(s_ij/τ) / (exp(s_ij/τ) + Σ_n exp(s_in/τ)) )`, and its gradient with respect to the
/// representation columns `r` (`dim × segments`, unit columns). With one positive the only pair
/// is (i, i), which still pushes the negatives away.
pub fn info_nce(r: &DMatrix<f32>, pos: &[usize], neg: &[usize], tau: f32) -> (f32, DMatrix<f32>) {
    let mut grad = DMatrix::<f32>::zeros(r.nrows(), r.ncols());
    let loss = info_nce_into(r, pos, neg, tau, Some(&mut grad));
    (loss, grad)
}

/// [`info_nce`]'s loss alone (the same number), for a step whose gradient comes from other
/// representations: it skips the gradient's work.
pub fn info_nce_loss(r: &DMatrix<f32>, pos: &[usize], neg: &[usize], tau: f32) -> f32 {
    info_nce_into(r, pos, neg, tau, None)
}

/// `ln(1 + eˣ)` without overflow.
fn softplus(x: f64) -> f64 {
    if x > 0.0 {
        x + (-x).exp().ln_1p()
    } else {
        x.exp().ln_1p()
    }
}

/// The loss, adding its gradient into `grad` (zeros, shaped like `r`) when given.
///
/// With `L_i = ln Σ_n exp(s_in/τ)` (the negatives' log-sum-exp of positive i), every pair's
/// term is `softplus(L_i − s_ij/τ)`, and its gradient with respect to `s_in` is
/// `q_in · σ(L_i − s_ij/τ) / τ` with `q_in` the softmax over the negatives, which does not
/// depend on j. So the negatives' share of the gradient is summed over j first: the cost is
/// O(P·N + P²) per step rather than O(P²·N), which is what lets 64 references adapt as fast
/// as 20 did.
fn info_nce_into(
    r: &DMatrix<f32>,
    pos: &[usize],
    neg: &[usize],
    tau: f32,
    mut grad: Option<&mut DMatrix<f32>>,
) -> f32 {
    if pos.is_empty() {
        return 0.0;
    }
    let single = pos.len() == 1;
    let pairs = if single {
        1
    } else {
        pos.len() * (pos.len() - 1)
    };
    let scale = 1.0 / pairs as f64;
    let tau64 = tau as f64;
    let mut loss = 0f64;
    // One buffer for a positive's softmax over the negatives.
    let mut q = vec![0f64; neg.len()];
    for &i in pos {
        let ri = r.column(i);
        // L_i and q_in (−∞ and nothing without negatives: then every term is 0).
        let mut mx = f64::NEG_INFINITY;
        for (e, &n) in q.iter_mut().zip(neg) {
            *e = (ri.dot(&r.column(n)) / tau) as f64;
            mx = mx.max(*e);
        }
        let mut z = 0f64;
        for e in q.iter_mut() {
            *e = (*e - mx).exp();
            z += *e;
        }
        let lse = if neg.is_empty() {
            f64::NEG_INFINITY
        } else {
            mx + z.ln()
        };
        // Σ_j σ(L_i − a_ij): how strongly positive i's negatives are pushed away.
        let mut sigma_sum = 0f64;
        for &j in pos {
            if j == i && !single {
                continue;
            }
            let a = (ri.dot(&r.column(j)) / tau) as f64;
            let x = lse - a;
            if x == f64::NEG_INFINITY {
                continue;
            }
            loss += softplus(x);
            let sig = 1.0 / (1.0 + (-x).exp());
            sigma_sum += sig;
            // d l / d s_ij = −σ/τ. `r` and `grad` are different matrices, so the columns are
            // read in place. s_ii = |r_i|² is constant on the sphere: no gradient through it.
            if let (Some(grad), false) = (grad.as_deref_mut(), j == i) {
                let g_ij = (-sig / tau64 * scale) as f32;
                grad.column_mut(i).axpy(g_ij, &r.column(j), 1.0);
                grad.column_mut(j).axpy(g_ij, &ri, 1.0);
            }
        }
        let Some(grad) = grad.as_deref_mut() else {
            continue;
        };
        if neg.is_empty() || sigma_sum == 0.0 {
            continue;
        }
        let c = sigma_sum / z / tau64 * scale;
        for (k, &n) in neg.iter().enumerate() {
            let g = (q[k] * c) as f32;
            grad.column_mut(i).axpy(g, &r.column(n), 1.0);
            grad.column_mut(n).axpy(g, &ri, 1.0);
        }
    }
    (loss * scale) as f32
}
