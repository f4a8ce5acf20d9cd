//! The Gaussian posterior in weight space, whitened.
//!
//! With ψ as explicit features (see [`super::kernel`]), the GP with kernel ψᵀψ' is the Bayesian
//! linear model f(x) = ψ(x)ᵀw, w ~ N(0, I_d). After observing rows D with noise ρ² the posterior
//! of w has precision P = I_d + Ψ_DᵀΨ_D/ρ² = L Lᵀ, and
//!
//!   Cov(f(x), f(y) | D) = ψ(x)ᵀ P⁻¹ ψ(y) = z(x)ᵀ z(y),   z(x) = L⁻¹ ψ(x).
//!
//! So one d×d Cholesky factor replaces the n_D×n_D system of the function-space formula, its
//! cost does not grow with the number of targets or candidates, and every posterior quantity
//! becomes an inner product of whitened columns, which keeps it non-negative by construction
//! (no k(x,x) − k_xD(...)k_Dx cancellation). Conditioning on more rows only adds to P.

use std::ops::Range;

use amf_bridge::view::MatrixView;
use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::cholesky::llt::factor::{cholesky_in_place, cholesky_in_place_scratch};
use faer::linalg::matmul::triangular::{self, BlockStructure};
use faer::linalg::triangular_solve::solve_lower_triangular_in_place;
use faer::{Accum, MatMut, Par};

use super::dense::ColMat;
use super::error::EngineError;
use super::kernel;

/// Rows added to P per triangular product; bounds the f64 staging buffer to d × 1024.
const OBSERVE_CHUNK: usize = 1024;

/// Posterior over the weights after some observed rows.
pub(crate) struct Posterior {
    dim: usize,
    scale: f64,
    noise: f64,
    par: Par,
    /// P (lower triangle valid); `None` while nothing has been observed (P = I).
    precision: Option<ColMat>,
    /// L with P = L Lᵀ (lower triangle valid); `None` means L = I.
    factor: Option<ColMat>,
}

impl Posterior {
    /// The prior: nothing observed, P = L = I, and whitening is the identity (no d×d work at
    /// all, which matters when d is large and the request has no conditioning rows).
    pub(crate) fn prior(dim: usize, scale: f64, noise: f64, par: Par) -> Self {
        Self {
            dim,
            scale,
            noise,
            par,
            precision: None,
            factor: None,
        }
    }

    /// Conditions on rows `rows` of `src` (observed with noise ρ²): P += Ψᵀ Ψ / ρ², then refactors.
    /// `field` names the request field in a failure message.
    pub(crate) fn observe(
        &mut self,
        src: MatrixView<'_, f32>,
        rows: Range<usize>,
        field: &'static str,
    ) -> Result<(), EngineError> {
        if rows.is_empty() {
            return Ok(());
        }
        let d = self.dim;
        let precision = self.precision.get_or_insert_with(|| ColMat::identity(d));
        let mut staging = ColMat::zeros(d, OBSERVE_CHUNK.min(rows.len()));
        let mut start = rows.start;
        while start < rows.end {
            let end = rows.end.min(start + OBSERVE_CHUNK);
            let n = end - start;
            kernel::load_columns(src, start..end, self.scale, &mut staging);
            let x = staging.first_cols(n);
            triangular::matmul(
                precision.as_mut(),
                BlockStructure::TriangularLower,
                Accum::Add,
                x,
                BlockStructure::Rectangular,
                x.transpose(),
                BlockStructure::Rectangular,
                1.0 / self.noise,
                self.par,
            );
            start = end;
        }
        let mut factor = precision.clone();
        cholesky_lower(&mut factor, self.par).map_err(|pivot| {
            EngineError::numerical(
                field,
                format!(
                    "Cholesky of the posterior precision I + ΨᵀΨ/ρ² (d = {d}) failed at pivot {pivot}; \
                     the features are too large or not finite"
                ),
            )
        })?;
        self.factor = Some(factor);
        Ok(())
    }

    /// x ← L⁻¹ x for a `d × n` block of feature columns.
    pub(crate) fn whiten(&self, x: MatMut<'_, f64>, par: Par) {
        if let Some(l) = &self.factor {
            solve_lower_triangular_in_place(l.as_ref(), x, par);
        }
    }

    /// L, or `None` when it is the identity.
    pub(crate) fn factor(&self) -> Option<&ColMat> {
        self.factor.as_ref()
    }
}

/// In-place lower Cholesky of a symmetric positive definite matrix (lower triangle read).
/// Returns the failing pivot on error.
pub(crate) fn cholesky_lower(a: &mut ColMat, par: Par) -> Result<(), usize> {
    let n = a.nrows();
    let mut mem = MemBuffer::new(cholesky_in_place_scratch::<f64>(n, par, Default::default()));
    let stack = MemStack::new(&mut mem);
    cholesky_in_place(
        a.as_mut(),
        Default::default(),
        par,
        stack,
        Default::default(),
    )
    .map(|_| ())
    .map_err(|e| match e {
        faer::linalg::cholesky::llt::factor::LltError::NonPositivePivot { index } => index,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Posterior variance of a 1-d model: prior 1, one observation of x = 2 with noise 0.5
    /// gives precision 1 + 4/0.5 = 9, so the whitened feature of x is 2/3 and v = 4/9.
    #[test]
    fn one_dimensional_posterior() {
        let data = [2.0f32];
        let rows = MatrixView::new(&data, 1, 1).unwrap();
        let mut p = Posterior::prior(1, 1.0, 0.5, Par::Seq);
        p.observe(rows, 0..1, "conditioning").unwrap();
        let mut x = ColMat::zeros(1, 1);
        x.col_mut(0)[0] = 2.0;
        p.whiten(x.as_mut(), Par::Seq);
        assert!((x.col(0)[0] - 2.0 / 3.0).abs() < 1e-15);
    }

    #[test]
    fn non_finite_precision_is_an_error() {
        let data = [f32::MAX, f32::MAX];
        let rows = MatrixView::new(&data, 1, 2).unwrap();
        // scale 1e200: ψ² = 1e400·… overflows to inf
        let mut p = Posterior::prior(2, 1e200, 0.1, Par::Seq);
        let e = p.observe(rows, 0..1, "conditioning").unwrap_err();
        assert_eq!(e.field, "conditioning");
    }
}
