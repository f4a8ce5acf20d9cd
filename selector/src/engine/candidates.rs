//! The candidate side of one greedy step, a panel of blocks at a time.
//!
//! Observing block b (rows Ψ_b, m of them) lowers target a's variance by
//!
//!   red_ab = c_abᵀ M_b⁻¹ c_ab,   c_ab = Ψ_bᵀ P⁻¹ ψ_a,   M_b = Ψ_bᵀ P⁻¹ Ψ_b + ρ² I = L_b L_bᵀ,
//!
//! so red_ab = ‖Ŵ_bᵀ φ_a‖² with Ŵ_b = s·P⁻¹Ψ_b L_b⁻ᵀ (d × m; s = sqrt(σ_p²/κ) turns the raw
//! embedding φ into ψ = sφ). Folding both P⁻¹ and the block's own solve into Ŵ leaves the
//! targets untouched: the cross pass ([`super::cross`]) multiplies Ŵ straight against the
//! request's f32 rows, with no transformed copy of the N×d targets and no per-target solve.
//!
//! Everything here is f64 (P⁻¹Ψ_b, the m×m Grams and their factors); only the finished Ŵ is
//! rounded to the cross products' precision. Work is split over the workers in sub-panels of
//! `transform_columns` columns, each with its own d × that f64 staging buffer.

use std::ops::Range;

use faer::linalg::triangular_solve::solve_lower_triangular_in_place;
use faer::prelude::{Reborrow, ReborrowMut};
use faer::{MatMut, Par};

use super::dense::ColMat;
use super::elem::Elem;
use super::error::EngineError;
use super::kernel;
use super::lanes;
use super::parallel;
use super::plan;
use super::posterior::{cholesky_lower, Posterior};
use super::problem::Problem;

/// The transformed candidates of consecutive blocks.
pub(crate) struct Panel<T> {
    /// Block indices of the panel.
    pub blocks: Range<usize>,
    /// Candidate row of the panel's first column.
    pub first_row: usize,
    /// Ŵ (d × the panel's rows); empty (d × 0) when only variances were asked for.
    pub w: ColMat<T>,
    /// Per block: the mean posterior variance of its own rows (the `uncertainty` gain).
    pub own_variance: Vec<f64>,
}

impl<T: Elem> Panel<T> {
    /// Columns of block `b` (an index into `p.blocks`) within the panel.
    pub(crate) fn columns(&self, p: &Problem<'_>, b: usize) -> Range<usize> {
        let rows = &p.blocks[b];
        rows.start - self.first_row..rows.end - self.first_row
    }
}

/// Builds the panel of `blocks`; Ŵ only when `want_w`.
pub(crate) fn build<T: Elem>(
    p: &Problem<'_>,
    post: &Posterior,
    blocks: Range<usize>,
    want_w: bool,
    workers: usize,
) -> Result<Panel<T>, EngineError> {
    let first_row = p.blocks[blocks.start].start;
    let end_row = p.blocks[blocks.end - 1].end;
    let d = p.dim;
    let mut w = ColMat::<T>::zeros(d, if want_w { end_row - first_row } else { 0 });
    let subs = plan::panels(&p.blocks[blocks.clone()], p.tuning.transform_columns);
    let widths: Vec<usize> = subs
        .iter()
        .map(|s| {
            let b = &p.blocks[blocks.start + s.start..blocks.start + s.end];
            if want_w {
                b.last().map_or(0, |l| l.end) - b.first().map_or(0, |f| f.start)
            } else {
                0
            }
        })
        .collect();
    let staging_cols = subs
        .iter()
        .map(|s| p.blocks[blocks.start + s.start].start..p.blocks[blocks.start + s.end - 1].end)
        .map(|r| r.len())
        .max()
        .unwrap_or(0);
    let jobs: Vec<(Range<usize>, MatMut<'_, T>)> = subs
        .into_iter()
        .map(|s| blocks.start + s.start..blocks.start + s.end)
        .zip(w.split_cols_mut(&widths))
        .collect();
    let results = parallel::map_jobs(
        jobs,
        workers,
        || ColMat::<f64>::zeros(d, staging_cols),
        |staging, (sub, out)| transform_sub_panel(p, post, sub, staging, want_w.then_some(out)),
    )?;
    let mut own_variance = Vec::with_capacity(blocks.len());
    for r in results {
        own_variance.extend(r?);
    }
    Ok(Panel {
        blocks,
        first_row,
        w,
        own_variance,
    })
}

/// One worker's share: loads ψ of the blocks `sub`, solves, factors each M_b and writes Ŵ_b
/// into `out` (the sub-panel's columns of the panel). Returns each block's own mean variance.
fn transform_sub_panel<T: Elem>(
    p: &Problem<'_>,
    post: &Posterior,
    sub: Range<usize>,
    staging: &mut ColMat,
    out: Option<MatMut<'_, T>>,
) -> Result<Vec<f64>, EngineError> {
    let rows = p.blocks[sub.start].start..p.blocks[sub.end - 1].end;
    let n = rows.len();
    kernel::load_columns(p.req.candidates, rows.clone(), p.scale, staging);
    let local: Vec<Range<usize>> = p.blocks[sub.clone()]
        .iter()
        .map(|b| b.start - rows.start..b.end - rows.start)
        .collect();
    let mut x = staging.first_cols_mut(n);
    let solve = post.solve_blocks(x.rb_mut(), &local, out.is_some());
    let mut own = Vec::with_capacity(local.len());
    let mut out = out;
    for ((b, cols), mut gram) in sub.zip(&local).zip(solve.grams) {
        let m = cols.len();
        own.push(
            (0..m)
                .map(|i| (gram.col(i)[i] - p.noise).max(0.0))
                .sum::<f64>()
                / m as f64,
        );
        let Some(out) = out.as_mut() else { continue };
        cholesky_lower(gram.as_mut(), Par::Seq).map_err(|pivot| {
            EngineError::numerical(
                "candidates",
                format!(
                    "Cholesky of the posterior Gram matrix of block {b} ({m} rows) failed at pivot {pivot}"
                ),
            )
        })?;
        // Ŵ_bᵀ = L_b⁻¹ (P⁻¹Ψ_b)ᵀ, then scaled by s and rounded.
        let mut ub = x.rb_mut().subcols_mut(cols.start, m);
        solve_lower_triangular_in_place(gram.as_ref(), ub.rb_mut().transpose_mut(), Par::Seq);
        for j in 0..m {
            let src = ub
                .rb()
                .col(j)
                .try_as_col_major()
                .expect("column-major staging");
            let dst = out.rb_mut().col_mut(cols.start + j);
            let dst = dst.try_as_col_major_mut().expect("column-major panel");
            lanes::scale_round(src.as_slice(), p.scale, dst.as_slice_mut());
        }
    }
    Ok(own)
}
