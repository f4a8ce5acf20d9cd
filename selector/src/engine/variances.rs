//! v_a = ψ_aᵀ P⁻¹ ψ_a of every target row at the conditioned posterior, once per ranking.
//!
//! Later steps never re-solve a target: observing block b lowers v_a by exactly red_ab, which
//! [`super::cross::subtract_reduction`] computes with one narrow GEMM. This pass is f64 (each
//! variance enters every gain of its target), chunked and split over the workers.

use super::dense::ColMat;
use super::error::EngineError;
use super::kernel;
use super::parallel;
use super::posterior::Posterior;
use super::problem::Problem;

/// v_a of every target row.
pub(crate) fn target_variances(
    p: &Problem<'_>,
    post: &Posterior,
    workers: usize,
) -> Result<Vec<f64>, EngineError> {
    let (n, d) = (p.targets.rows, p.dim);
    // Half the cross pass's chunk: the f64 staging (d × chunk per worker) is this pass's whole
    // working memory, and the triangular solves run as fast on 128 columns as on 256.
    let chunk = (super::cross::chunk_rows(p) / 2).max(16);
    let chunks = parallel::map_chunks(
        n,
        chunk,
        workers,
        || ColMat::zeros(d, chunk),
        |z, rows| {
            let len = rows.len();
            kernel::load_columns(p.targets, rows, p.scale, z);
            let mut v = vec![0.0; len];
            post.variances(z.first_cols_mut(len), &mut v);
            v
        },
    )?;
    Ok(chunks.concat())
}
