//! GPTQ (Frantar et al., ICLR 2023): error-compensating rounding of a layer's weights on the
//! inverse of its inputs' second moments.

use nalgebra::{Cholesky, DMatrix};
use rayon::prelude::*;
use robocluster_firmware::quant::{self};

/// The order in which GPTQ rounds a layer's inputs, and the upper Cholesky factor of the
/// inverse of their (permuted, damped) second moments.
pub(super) type GptqFactor = (Vec<usize>, Vec<f64>);

/// The GPTQ factor of the second moments `h` (`n x n`): the columns in the order they are
/// rounded (`perm`, by decreasing `h_jj`: the most active inputs first, "act order") and the
/// upper Cholesky factor `U` of the permuted, damped `H^-1 = U^T U` (damping: `damp` times
/// the mean diagonal), row-major. `None` if the damped `H` or its inverse is not positive
/// definite (or holds a non-finite value). nalgebra's Cholesky factorisation and its inverse
/// (docs/PERFORMANCE.md, "GPTQ's factor").
pub(super) fn gptq_factor(h: &[f64], n: usize, act_order: bool, damp: f64) -> Option<GptqFactor> {
    if h.len() != n * n || h.iter().any(|x| !x.is_finite()) {
        return None;
    }
    let mut perm: Vec<usize> = (0..n).collect();
    if act_order {
        perm.sort_by(|&a, &b| h[b * n + b].total_cmp(&h[a * n + a]).then(a.cmp(&b)));
    }
    let mut a = DMatrix::from_fn(n, n, |i, j| h[perm[i] * n + perm[j]]);
    let mean_diag = a.diagonal().iter().sum::<f64>() / n.max(1) as f64;
    let damp = damp * mean_diag.max(1e-12);
    for i in 0..n {
        a[(i, i)] += damp;
    }
    let h_inv = Cholesky::new(a)?.inverse();
    // U = L^T of H^-1 = L L^T, row-major: U[j][i] = L[i][j].
    let l = Cholesky::new(h_inv)?.unpack();
    let mut u = vec![0f64; n * n];
    for i in 0..n {
        for j in 0..=i {
            u[j * n + i] = l[(i, j)];
        }
    }
    Some((perm, u))
}

/// GPTQ rounding of `weights` (`rows x cols`) on the per-channel `scales`, with the factor of
/// [`gptq_factor`].
pub(super) fn gptq_round(
    weights: &[f32],
    cols: usize,
    scales: &[f32],
    factor: &GptqFactor,
) -> Vec<i8> {
    let (perm, u) = factor;
    let mut out = vec![0i8; weights.len()];
    out.par_chunks_mut(cols)
        .zip(weights.par_chunks(cols))
        .zip(scales.par_iter())
        .for_each(|((q, w), &s)| {
            // The row in rounding order.
            let mut w: Vec<f64> = perm.iter().map(|&p| f64::from(w[p])).collect();
            for j in 0..cols {
                let code = quant::quantize_weight(w[j] as f32, s);
                q[perm[j]] = code;
                let err = (w[j] - f64::from(code) * f64::from(s)) / u[j * cols + j];
                let urow = &u[j * cols..(j + 1) * cols];
                for (wk, &ujk) in w.iter_mut().zip(urow).skip(j + 1) {
                    *wk -= err * ujk;
                }
            }
        });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `H^-1 = U^T U` with `U = [[2, 1, 0], [0, 1, 1], [0, 0, 1]]`, so
    /// `H^-1 = [[4, 2, 0], [2, 2, 1], [0, 1, 2]]` (determinant 4) and, by its cofactors,
    /// `H = [[3, -4, 2], [-4, 8, -4], [2, -4, 4]] / 4`.
    const H: [f64; 9] = [0.75, -1.0, 0.5, -1.0, 2.0, -1.0, 0.5, -1.0, 1.0];

    fn assert_close(got: &[f64], want: &[f64]) {
        assert_eq!(got.len(), want.len());
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-12, "{got:?} != {want:?}");
        }
    }

    #[test]
    fn factor_of_a_3x3_matrix_worked_by_hand() {
        // In the inputs' order, undamped: U itself.
        let (perm, u) = gptq_factor(&H, 3, false, 0.0).unwrap();
        assert_eq!(perm, [0, 1, 2]);
        assert_close(&u, &[2.0, 1.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 1.0]);
        // Act order: by decreasing diagonal 2, 1, 0.75, so inputs 1, 2, 0. The permuted
        // inverse is [[2, 1, 2], [1, 2, 0], [2, 0, 4]]; its Cholesky factor L has the columns
        // (sqrt 2, 1/sqrt 2, sqrt 2), (0, sqrt 1.5, -1/sqrt 1.5), (0, 0, sqrt(4/3)), U = L^T.
        let (perm, u) = gptq_factor(&H, 3, true, 0.0).unwrap();
        assert_eq!(perm, [1, 2, 0]);
        let (r2, r15) = (2f64.sqrt(), 1.5f64.sqrt());
        let want = [
            r2,
            1.0 / r2,
            r2,
            0.0,
            r15,
            -1.0 / r15,
            0.0,
            0.0,
            (4.0f64 / 3.0).sqrt(),
        ];
        assert_close(&u, &want);
        // Damping adds `damp` times the mean diagonal (1.25) to the diagonal: with 0.8, the
        // identity is added, H + I = [[1.75, -1, 0.5], [-1, 3, -1], [0.5, -1, 2]], whose
        // factor satisfies U^T U (H + I) = I.
        let (_, u) = gptq_factor(&H, 3, false, 0.8).unwrap();
        let hd = [1.75, -1.0, 0.5, -1.0, 3.0, -1.0, 0.5, -1.0, 2.0];
        let mut utu = [0f64; 9];
        for i in 0..3 {
            for j in 0..3 {
                utu[i * 3 + j] = (0..3).map(|k| u[k * 3 + i] * u[k * 3 + j]).sum();
            }
        }
        let mut prod = [0f64; 9];
        for i in 0..3 {
            for j in 0..3 {
                prod[i * 3 + j] = (0..3).map(|k| utu[i * 3 + k] * hd[k * 3 + j]).sum();
            }
        }
        assert_close(&prod, &[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
    }

    #[test]
    fn no_factor_of_a_matrix_that_is_not_positive_definite() {
        // Eigenvalues 3 and -1.
        assert!(gptq_factor(&[1.0, 2.0, 2.0, 1.0], 2, false, 0.0).is_none());
        assert!(gptq_factor(&[f64::NAN, 0.0, 0.0, 1.0], 2, false, 0.0).is_none());
    }
}
