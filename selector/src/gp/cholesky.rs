//! Pivoted (partial) Cholesky factorisation of a positive semi-definite matrix given lazily,
//! one column at a time: K ≈ L Lᵀ with L of `rank` columns, never forming K.
//!
//! Each step takes the largest residual diagonal as pivot p (ties: the smallest index),
//! evaluates column p of K, subtracts what the previous columns explain and scales it by
//! 1/sqrt(residual_p). The residual R = K − L Lᵀ stays positive semi-definite, so every entry
//! satisfies |R_ij| ≤ sqrt(R_ii R_jj) ≤ max_i R_ii: the final largest residual diagonal bounds
//! the error of every reconstructed entry. Cost: `rank` column evaluations plus O(n·rank²).

/// The factor L (n × rank, column-major), its pivots and the final residual bound.
#[derive(Debug, Clone, PartialEq)]
pub struct PivotedCholesky {
    /// Order of the factorised matrix.
    pub n: usize,
    /// Columns of L kept.
    pub rank: usize,
    /// Column j of L at `factor[j·n .. (j+1)·n]`.
    pub factor: Vec<f64>,
    /// The pivot of each column, in order.
    pub pivots: Vec<usize>,
    /// Largest residual diagonal max_i (K − L Lᵀ)_ii when the factorisation stopped (≥ 0).
    pub residual: f64,
}

impl PivotedCholesky {
    /// Row `i` of L (strided; `rank` values).
    pub fn row(&self, i: usize) -> impl Iterator<Item = f64> + '_ {
        (0..self.rank).map(move |j| self.factor[j * self.n + i])
    }
}

/// Factorises the PSD matrix with diagonal `diag` whose column p `column(p, out)` writes into
/// `out` (length n), until the largest residual diagonal is ≤ `tolerance` or `max_rank`
/// columns were taken.
pub fn pivoted_cholesky(
    diag: &[f64],
    mut column: impl FnMut(usize, &mut [f64]),
    tolerance: f64,
    max_rank: usize,
) -> PivotedCholesky {
    let n = diag.len();
    let max_rank = max_rank.min(n);
    let mut residual: Vec<f64> = diag.iter().map(|&d| d.max(0.0)).collect();
    let mut factor: Vec<f64> = Vec::new();
    let mut pivots = Vec::new();
    let mut col = vec![0.0; n];
    let largest = |r: &[f64]| {
        r.iter()
            .enumerate()
            .fold((0, f64::NEG_INFINITY), |best, (i, &v)| {
                if v > best.1 {
                    (i, v)
                } else {
                    best
                }
            })
    };
    loop {
        let (p, dp) = largest(&residual);
        if n == 0 || dp <= tolerance || pivots.len() >= max_rank {
            break;
        }
        column(p, &mut col);
        for j in 0..pivots.len() {
            let lj = &factor[j * n..(j + 1) * n];
            let lp = lj[p];
            if lp != 0.0 {
                for (c, &l) in col.iter_mut().zip(lj) {
                    *c -= lp * l;
                }
            }
        }
        let scale = dp.sqrt();
        let inv = 1.0 / scale;
        for c in col.iter_mut() {
            *c *= inv;
        }
        // Rows already pivoted are explained exactly; keep L lower-trapezoidal in pivot order.
        for &q in &pivots {
            col[q] = 0.0;
        }
        col[p] = scale;
        for (r, &c) in residual.iter_mut().zip(&col) {
            *r = (*r - c * c).max(0.0);
        }
        residual[p] = 0.0;
        factor.extend_from_slice(&col);
        pivots.push(p);
    }
    let bound = if n == 0 { 0.0 } else { largest(&residual).1 };
    PivotedCholesky {
        n,
        rank: pivots.len(),
        factor,
        pivots,
        residual: bound.max(0.0),
    }
}

#[cfg(test)]
mod tests {
    use super::super::kernel::Factor;
    use super::*;
    use amf_bridge::view::Kernel;

    fn random(seed: u64) -> impl FnMut() -> f64 {
        let mut state = seed;
        move || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        }
    }

    /// Max |K − L Lᵀ| over all entries.
    fn reconstruction_error(k: &[f64], n: usize, f: &PivotedCholesky) -> f64 {
        let mut worst: f64 = 0.0;
        for i in 0..n {
            let li: Vec<f64> = f.row(i).collect();
            for j in 0..n {
                let lj = f.row(j);
                let approx: f64 = li.iter().zip(lj).map(|(a, b)| a * b).sum();
                worst = worst.max((k[i * n + j] - approx).abs());
            }
        }
        worst
    }

    fn kernel_matrix(points: &[Vec<f32>], kernel: Kernel, lengthscale: f64) -> Vec<f64> {
        let f = Factor::new(kernel, lengthscale);
        let n = points.len();
        (0..n * n)
            .map(|ij| 2.5 * f.eval(&points[ij / n], &points[ij % n]))
            .collect()
    }

    fn factorise(k: &[f64], n: usize, tol: f64, max_rank: usize) -> PivotedCholesky {
        let diag: Vec<f64> = (0..n).map(|i| k[i * n + i]).collect();
        pivoted_cholesky(
            &diag,
            |p, out| out.copy_from_slice(&k[p * n..(p + 1) * n]),
            tol,
            max_rank,
        )
    }

    #[test]
    fn reconstruction_error_is_within_the_reported_bound() {
        let mut next = random(3);
        for kernel in Kernel::ALL {
            for (n, dim, lengthscale) in [(40, 2, 1.0), (60, 3, 0.3), (25, 1, 2.0)] {
                let points: Vec<Vec<f32>> = (0..n)
                    .map(|_| (0..dim).map(|_| next() as f32).collect())
                    .collect();
                let k = kernel_matrix(&points, kernel, lengthscale);
                for tol in [1e-10 * 2.5, 1e-4, 0.3] {
                    let f = factorise(&k, n, tol, n);
                    assert!(f.residual <= tol || f.rank == n, "stopped early");
                    let err = reconstruction_error(&k, n, &f);
                    assert!(
                        err <= f.residual + 1e-12,
                        "{kernel:?} n={n} tol={tol}: error {err} above bound {}",
                        f.residual
                    );
                }
                // A coarse tolerance needs fewer columns than a fine one.
                let coarse = factorise(&k, n, 0.3, n);
                let fine = factorise(&k, n, 2.5e-10, n);
                assert!(coarse.rank <= fine.rank);
            }
        }
    }

    #[test]
    fn duplicates_and_rank_deficiency_stop_at_the_true_rank() {
        // Three distinct points, each repeated: rank 3 exactly.
        let base = [vec![0.0f32], vec![1.0], vec![2.5]];
        let points: Vec<Vec<f32>> = (0..9).map(|i| base[i % 3].clone()).collect();
        let k = kernel_matrix(&points, Kernel::Rbf, 1.0);
        let f = factorise(&k, 9, 2.5e-10, 9);
        assert_eq!(f.rank, 3);
        assert_eq!(f.pivots[0], 0, "ties go to the smallest index");
        assert!(reconstruction_error(&k, 9, &f) <= 1e-12);
    }

    #[test]
    fn max_rank_caps_the_factor_and_reports_the_residual() {
        let mut next = random(5);
        let points: Vec<Vec<f32>> = (0..30)
            .map(|_| vec![next() as f32 * 3.0, next() as f32 * 3.0])
            .collect();
        let k = kernel_matrix(&points, Kernel::Matern52, 0.2);
        let f = factorise(&k, 30, 0.0, 5);
        assert_eq!(f.rank, 5);
        assert!(f.residual > 0.0);
        assert!(reconstruction_error(&k, 30, &f) <= f.residual + 1e-12);
        let empty = pivoted_cholesky(&[], |_, _| {}, 0.0, 10);
        assert_eq!((empty.rank, empty.residual), (0, 0.0));
    }
}
