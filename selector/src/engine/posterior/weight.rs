//! Weight space: P = I + Ψ_OᵀΨ_O/ρ² = L Lᵀ, a d×d factor whose cost does not grow with the
//! number of targets or candidates.
//!
//! The first observation builds P with a triangular product (half a GEMM) and factors it in
//! place (P itself is not kept: it would double the memory). Later observations, the greedy
//! picks, are rank-m updates of L (faer's `rank_r_update_clobber`, O(d²m)), never a fresh
//! O(d³) factorisation.

use std::ops::Range;

use faer::linalg::cholesky::llt::update::rank_r_update_clobber;
use faer::linalg::matmul::triangular::{self, BlockStructure};
use faer::linalg::triangular_solve::{
    solve_lower_triangular_in_place, solve_upper_triangular_in_place,
};
use faer::prelude::{Reborrow, ReborrowMut};
use faer::{Accum, Col, MatMut, Par};

use super::{add_noise, cholesky_lower, BlockSolve};
use crate::engine::dense::ColMat;
use crate::engine::error::EngineError;

/// Rows added to P (or to L by a rank update) per step; bounds the f64 staging to d × 256.
const OBSERVE_CHUNK: usize = 256;

/// Posterior in weight space.
#[derive(Clone)]
pub(crate) struct WeightSpace {
    dim: usize,
    noise: f64,
    observed: usize,
    /// L with P = L Lᵀ (lower triangle valid); `None` means L = I (nothing observed), which
    /// makes every solve free.
    factor: Option<ColMat>,
}

impl WeightSpace {
    pub(crate) fn prior(dim: usize, noise: f64) -> Self {
        Self {
            dim,
            noise,
            observed: 0,
            factor: None,
        }
    }

    pub(crate) fn observed(&self) -> usize {
        self.observed
    }

    pub(crate) fn bytes(&self) -> usize {
        self.factor.as_ref().map_or(0, ColMat::bytes)
    }

    /// L with P = L Lᵀ (lower triangle valid), `None` while nothing is observed.
    pub(crate) fn factor(&self) -> Option<&ColMat> {
        self.factor.as_ref()
    }

    /// Conditions on `m` feature columns, which `load(range, buf)` writes (scaled) into the
    /// leading columns of `buf`, a chunk at a time: the staging buffer stays d × 256 whatever
    /// the number of rows.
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
        let dim = self.dim;
        let fail = |pivot: usize| {
            EngineError::numerical(
                field,
                format!(
                    "Cholesky of the posterior precision I + ΨᵀΨ/ρ² (d = {dim}) failed at pivot {pivot}; \
                     the features are too large or not finite"
                ),
            )
        };
        let mut staging = ColMat::zeros(dim, OBSERVE_CHUNK.min(m));
        // Nothing observed yet: build P (lower triangle) and factor it once.
        let mut precision = self.factor.is_none().then(|| ColMat::identity(dim));
        let mut start = 0;
        while start < m {
            let end = m.min(start + OBSERVE_CHUNK);
            let n = end - start;
            load(start..end, &mut staging);
            if (0..n).any(|j| staging.col(j).iter().any(|v| !v.is_finite())) {
                return Err(fail(0));
            }
            match (precision.as_mut(), self.factor.as_mut()) {
                (Some(p), _) => {
                    let x = staging.first_cols(n);
                    triangular::matmul(
                        p.as_mut(),
                        BlockStructure::TriangularLower,
                        Accum::Add,
                        x,
                        BlockStructure::Rectangular,
                        x.transpose(),
                        BlockStructure::Rectangular,
                        1.0 / self.noise,
                        par,
                    );
                }
                (None, Some(l)) => {
                    // L Lᵀ + X diag(1/ρ²) Xᵀ in place (X is clobbered: it is the staging copy).
                    let mut alpha = Col::<f64>::from_fn(n, |_| 1.0 / self.noise);
                    rank_r_update_clobber(
                        l.as_mut(),
                        staging.first_cols_mut(n),
                        alpha.as_diagonal_mut(),
                    )
                    .map_err(|e| match e {
                        faer::linalg::cholesky::llt::factor::LltError::NonPositivePivot {
                            index,
                        } => fail(index),
                    })?;
                }
                (None, None) => unreachable!("either P is being built or L exists"),
            }
            start = end;
        }
        if let Some(mut p) = precision {
            cholesky_lower(p.as_mut(), par).map_err(fail)?;
            self.factor = Some(p);
        }
        let l = self.factor.as_ref().expect("factor was just set");
        if let Some(i) = (0..dim).find(|&i| !l.col(i)[i].is_finite()) {
            return Err(fail(i));
        }
        self.observed += m;
        Ok(())
    }

    /// x ← L⁻¹ x.
    fn whiten(&self, x: MatMut<'_, f64>) {
        if let Some(l) = &self.factor {
            solve_lower_triangular_in_place(l.as_ref(), x, Par::Seq);
        }
    }

    /// v_j = ‖L⁻¹x_j‖².
    pub(crate) fn variances(&self, mut x: MatMut<'_, f64>, out: &mut [f64]) {
        self.whiten(x.rb_mut());
        for (j, o) in out.iter_mut().enumerate() {
            *o = x.rb().col(j).iter().map(|v| v * v).sum();
        }
    }

    /// Z = L⁻¹X, M_b = Z_bᵀZ_b + ρ²I, and X ← L⁻ᵀZ = P⁻¹X when asked.
    pub(crate) fn solve_blocks(
        &self,
        mut x: MatMut<'_, f64>,
        blocks: &[Range<usize>],
        want_solution: bool,
    ) -> BlockSolve {
        self.whiten(x.rb_mut());
        let grams = blocks
            .iter()
            .map(|b| {
                let z = x.rb().subcols(b.start, b.len());
                let mut g = ColMat::zeros(b.len(), b.len());
                triangular::matmul(
                    g.as_mut(),
                    BlockStructure::TriangularLower,
                    Accum::Replace,
                    z.transpose(),
                    BlockStructure::Rectangular,
                    z,
                    BlockStructure::Rectangular,
                    1.0,
                    Par::Seq,
                );
                add_noise(&mut g, self.noise);
                g
            })
            .collect();
        if want_solution {
            if let Some(l) = &self.factor {
                solve_upper_triangular_in_place(l.as_ref().transpose(), x, Par::Seq);
            }
        }
        BlockSolve { grams }
    }
}
