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

/// The loss, adding its gradient into `grad` (zeros, shaped like `r`) when given.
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
    let pairs: Vec<(usize, usize)> = if pos.len() == 1 {
        vec![(pos[0], pos[0])]
    } else {
        pos.iter()
            .flat_map(|&i| pos.iter().filter(move |&&j| j != i).map(move |&j| (i, j)))
            .collect()
    };
    let scale = 1.0 / pairs.len() as f64;
    let mut loss = 0f64;
    // Similarities of each positive to all negatives, divided by τ, shared by all its pairs.
    let neg_logits: Vec<Vec<f64>> = pos
        .iter()
        .map(|&i| {
            neg.iter()
                .map(|&n| (r.column(i).dot(&r.column(n)) / tau) as f64)
                .collect()
        })
        .collect();
    let index_of = |i: usize| pos.iter().position(|&p| p == i).unwrap_or(0);
    // One buffer for every pair's exponentials (this runs once per pair and adaptation step).
    let mut en = vec![0f64; neg.len()];
    for &(i, j) in &pairs {
        let ln = &neg_logits[index_of(i)];
        let sij = r.column(i).dot(&r.column(j));
        let a = (sij / tau) as f64;
        let mx = ln.iter().fold(a, |m, &s| m.max(s));
        let ea = (a - mx).exp();
        for (e, &s) in en.iter_mut().zip(ln) {
            *e = (s - mx).exp();
        }
        let z = ea + en.iter().sum::<f64>();
        loss += -(a - mx) + z.ln();
        // d l / d s_ij = (p_j − 1)/τ ; d l / d s_in = p_n/τ. `r` and `grad` are different
        // matrices, so the columns are read in place.
        let Some(grad) = grad.as_deref_mut() else {
            continue;
        };
        let g_ij = ((ea / z - 1.0) / tau as f64 * scale) as f32;
        if i == j {
            // s_ii = |r_i|² is constant on the sphere: no gradient through it.
        } else {
            grad.column_mut(i).axpy(g_ij, &r.column(j), 1.0);
            grad.column_mut(j).axpy(g_ij, &r.column(i), 1.0);
        }
        for (k, &n) in neg.iter().enumerate() {
            let g = (en[k] / z / tau as f64 * scale) as f32;
            grad.column_mut(i).axpy(g, &r.column(n), 1.0);
            grad.column_mut(n).axpy(g, &r.column(i), 1.0);
        }
    }
    (loss * scale) as f32
}
