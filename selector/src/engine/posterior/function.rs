//! Function space: P⁻¹ = I − Ψ_Oᵀ K⁻¹ Ψ_O with the kernel matrix K = Ψ_OΨ_Oᵀ + ρ²I of the n
//! observed rows (Woodbury), K = L_K L_Kᵀ.
//!
//! Cheaper than weight space when n ≪ d (few demonstrations, large embeddings): building it
//! costs O(n² d + n³) instead of O(n d² + d³), applying it ~4·n·d per column instead of d².
//! Observing m more rows borders L_K (O(n m d + n² m + m³)); the factor is never recomputed.
//!
//! The prior-minus-correction form cancels when a direction is observed many times over; in
//! f64 the relative error is about ε·(1 + σ²_max/ρ²), far below what the scores need, and the
//! reference test checks it on collinear and mixed-norm data.

use std::ops::Range;

use faer::linalg::matmul::matmul;
use faer::linalg::matmul::triangular::{self, BlockStructure};
use faer::linalg::triangular_solve::{
    solve_lower_triangular_in_place, solve_upper_triangular_in_place,
};
use faer::prelude::{Reborrow, ReborrowMut};
use faer::{Accum, MatMut, Par};

use super::{add_noise, cholesky_lower, BlockSolve};
use crate::engine::dense::ColMat;
use crate::engine::error::EngineError;

/// Posterior in function space.
#[derive(Clone)]
pub(crate) struct FunctionSpace {
    dim: usize,
    noise: f64,
    /// Ψ_O: the scaled observed rows as columns (d × n).
    rows: ColMat,
    /// L_K (n × n, lower triangle valid).
    factor: ColMat,
}

impl FunctionSpace {
    pub(crate) fn prior(dim: usize, noise: f64) -> Self {
        Self {
            dim,
            noise,
            rows: ColMat::zeros(dim, 0),
            factor: ColMat::zeros(0, 0),
        }
    }

    pub(crate) fn dim(&self) -> usize {
        self.dim
    }

    pub(crate) fn noise(&self) -> f64 {
        self.noise
    }

    /// Ψ_O: the scaled observed rows as columns (d × n).
    pub(crate) fn observed_columns(&self) -> &ColMat {
        &self.rows
    }

    pub(crate) fn observed(&self) -> usize {
        self.rows.ncols()
    }

    /// L_K with K = Ψ_OΨ_Oᵀ + ρ²I = L_K L_Kᵀ (n × n, lower triangle valid).
    pub(crate) fn factor(&self) -> &ColMat {
        &self.factor
    }

    pub(crate) fn bytes(&self) -> usize {
        self.rows.bytes() + self.factor.bytes()
    }

    /// Conditions on `m` feature columns written (scaled) by `load(0..m, buf)`: borders L_K.
    pub(crate) fn observe(
        &mut self,
        m: usize,
        load: &dyn Fn(Range<usize>, &mut ColMat),
        field: &'static str,
        par: Par,
    ) -> Result<(), EngineError> {
        if m == 0 {
            return Ok(());
        }
        let n = self.observed();
        let fail = |pivot: usize| {
            EngineError::numerical(
                field,
                format!(
                    "Cholesky of the kernel matrix K + ρ²I over {} observed rows failed at pivot {pivot}; \
                     the features are too large or not finite",
                    n + m
                ),
            )
        };
        let mut x = ColMat::zeros(self.dim, m);
        load(0..m, &mut x);
        if (0..m).any(|j| x.col(j).iter().any(|v| !v.is_finite())) {
            return Err(fail(n));
        }
        // B = L_K⁻¹ Ψ_Oᵀ X (n × m): the new rows' kernel against the old, whitened.
        let mut b = ColMat::zeros(n, m);
        if n > 0 {
            matmul(
                b.as_mut(),
                Accum::Replace,
                self.rows.as_ref().transpose(),
                x.as_ref(),
                1.0,
                par,
            );
            solve_lower_triangular_in_place(self.factor.as_ref(), b.as_mut(), par);
        }
        // Schur complement XᵀX + ρ²I − BᵀB (m × m), factored.
        let mut s = ColMat::zeros(m, m);
        triangular::matmul(
            s.as_mut(),
            BlockStructure::TriangularLower,
            Accum::Replace,
            x.as_ref().transpose(),
            BlockStructure::Rectangular,
            x.as_ref(),
            BlockStructure::Rectangular,
            1.0,
            par,
        );
        if n > 0 {
            triangular::matmul(
                s.as_mut(),
                BlockStructure::TriangularLower,
                Accum::Add,
                b.as_ref().transpose(),
                BlockStructure::Rectangular,
                b.as_ref(),
                BlockStructure::Rectangular,
                -1.0,
                par,
            );
        }
        add_noise(&mut s, self.noise);
        cholesky_lower(s.as_mut(), par).map_err(|i| fail(n + i))?;
        if (0..m).any(|i| !s.col(i)[i].is_finite()) {
            return Err(fail(n));
        }
        // L_K ← [[L_K, 0], [Bᵀ, L_S]], Ψ_O ← [Ψ_O, X].
        let mut factor = ColMat::zeros(n + m, n + m);
        for j in 0..n {
            factor.col_mut(j)[..n].copy_from_slice(&self.factor.col(j)[..n]);
            for i in 0..m {
                factor.col_mut(j)[n + i] = b.col(i)[j];
            }
        }
        for j in 0..m {
            factor.col_mut(n + j)[n..].copy_from_slice(s.col(j));
        }
        let mut rows = ColMat::zeros(self.dim, n + m);
        for j in 0..n {
            rows.col_mut(j).copy_from_slice(self.rows.col(j));
        }
        for j in 0..m {
            rows.col_mut(n + j).copy_from_slice(x.col(j));
        }
        self.factor = factor;
        self.rows = rows;
        Ok(())
    }

    /// Q = L_K⁻¹ Ψ_Oᵀ X (n × k).
    fn whitened_kernel(&self, x: MatMut<'_, f64>) -> ColMat {
        let n = self.observed();
        let mut q = ColMat::zeros(n, x.ncols());
        matmul(
            q.as_mut(),
            Accum::Replace,
            self.rows.as_ref().transpose(),
            x.rb(),
            1.0,
            Par::Seq,
        );
        solve_lower_triangular_in_place(self.factor.as_ref(), q.as_mut(), Par::Seq);
        q
    }

    /// v_j = ‖x_j‖² − ‖L_K⁻¹Ψ_O x_j‖², clamped at 0 (round-off of the cancellation).
    pub(crate) fn variances(&self, x: MatMut<'_, f64>, out: &mut [f64]) {
        let prior: Vec<f64> = (0..out.len())
            .map(|j| x.rb().col(j).iter().map(|v| v * v).sum())
            .collect();
        if self.observed() == 0 {
            out.copy_from_slice(&prior);
            return;
        }
        let q = self.whitened_kernel(x);
        for (j, o) in out.iter_mut().enumerate() {
            let explained: f64 = q.col(j).iter().map(|v| v * v).sum();
            *o = (prior[j] - explained).max(0.0);
        }
    }

    /// M_b = X_bᵀX_b − Q_bᵀQ_b + ρ²I, and X ← X − Ψ_O L_K⁻ᵀ Q = P⁻¹X when asked.
    pub(crate) fn solve_blocks(
        &self,
        mut x: MatMut<'_, f64>,
        blocks: &[Range<usize>],
        want_solution: bool,
    ) -> BlockSolve {
        let n = self.observed();
        let mut q = (n > 0).then(|| self.whitened_kernel(x.rb_mut()));
        let grams = blocks
            .iter()
            .map(|b| {
                let xb = x.rb().subcols(b.start, b.len());
                let mut g = ColMat::zeros(b.len(), b.len());
                triangular::matmul(
                    g.as_mut(),
                    BlockStructure::TriangularLower,
                    Accum::Replace,
                    xb.transpose(),
                    BlockStructure::Rectangular,
                    xb,
                    BlockStructure::Rectangular,
                    1.0,
                    Par::Seq,
                );
                if let Some(q) = &q {
                    let qb = q.as_ref().subcols(b.start, b.len());
                    triangular::matmul(
                        g.as_mut(),
                        BlockStructure::TriangularLower,
                        Accum::Add,
                        qb.transpose(),
                        BlockStructure::Rectangular,
                        qb,
                        BlockStructure::Rectangular,
                        -1.0,
                        Par::Seq,
                    );
                }
                add_noise(&mut g, self.noise);
                g
            })
            .collect();
        if want_solution {
            if let Some(q) = q.as_mut() {
                solve_upper_triangular_in_place(
                    self.factor.as_ref().transpose(),
                    q.as_mut(),
                    Par::Seq,
                );
                matmul(
                    x,
                    Accum::Add,
                    self.rows.as_ref(),
                    q.as_ref(),
                    -1.0,
                    Par::Seq,
                );
            }
        }
        BlockSolve { grams }
    }
}
