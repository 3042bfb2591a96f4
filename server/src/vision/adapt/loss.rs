//! InfoNCE over segment representations, with its gradient.

use nalgebra::DMatrix;

/// Mean over ordered positive pairs (i ≠ j) of
/// `−log( exp(s_ij/τ) / (exp(s_ij/τ) + Σ_n exp(s_in/τ)) )`, and its gradient with respect to the
/// representation columns `r` (`dim × segments`, unit columns). With one positive the only pair
/// is (i, i), which still pushes the negatives away.
pub fn info_nce(r: &DMatrix<f32>, pos: &[usize], neg: &[usize], tau: f32) -> (f32, DMatrix<f32>) {
    let mut grad = DMatrix::<f32>::zeros(r.nrows(), r.ncols());
    if pos.is_empty() {
        return (0.0, grad);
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
    // Similarities of each positive to all negatives, shared by all its pairs.
    let neg_sims: Vec<Vec<f32>> = pos
        .iter()
        .map(|&i| neg.iter().map(|&n| r.column(i).dot(&r.column(n))).collect())
        .collect();
    let index_of = |i: usize| pos.iter().position(|&p| p == i).unwrap_or(0);
    for &(i, j) in &pairs {
        let sn = &neg_sims[index_of(i)];
        let sij = r.column(i).dot(&r.column(j));
        let a = (sij / tau) as f64;
        let mx = sn.iter().fold(a, |m, &s| m.max((s / tau) as f64));
        let ea = (a - mx).exp();
        let en: Vec<f64> = sn.iter().map(|&s| ((s / tau) as f64 - mx).exp()).collect();
        let z = ea + en.iter().sum::<f64>();
        loss += -(a - mx) + z.ln();
        // d l / d s_ij = (p_j − 1)/τ ; d l / d s_in = p_n/τ.
        let g_ij = ((ea / z - 1.0) / tau as f64 * scale) as f32;
        if i == j {
            // s_ii = |r_i|² is constant on the sphere: no gradient through it.
        } else {
            let rj = r.column(j).clone_owned();
            let ri = r.column(i).clone_owned();
            grad.column_mut(i).axpy(g_ij, &rj, 1.0);
            grad.column_mut(j).axpy(g_ij, &ri, 1.0);
        }
        let ri = r.column(i).clone_owned();
        for (k, &n) in neg.iter().enumerate() {
            let g = (en[k] / z / tau as f64 * scale) as f32;
            let rn = r.column(n).clone_owned();
            grad.column_mut(i).axpy(g, &rn, 1.0);
            grad.column_mut(n).axpy(g, &ri, 1.0);
        }
    }
    ((loss * scale) as f32, grad)
}
