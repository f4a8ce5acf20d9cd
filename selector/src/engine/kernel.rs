//! The linear kernel of docs/design.md#semantics-of-rank as explicit features.
//!
//! k(x, x') = σ_p²·φ(x)ᵀφ(x')/κ is the inner product of ψ(x) = sqrt(σ_p²/κ)·φ(x), so the engine
//! never evaluates k: it scales each f32 row once, on the fly, as it converts it to f64 for the
//! factorisation it feeds. κ is the mean squared norm of the target rows when `normalize` is on,
//! which makes scores invariant to the overall scale of the embeddings (gradient embeddings
//! change scale by orders of magnitude during fine-tuning).

use std::ops::Range;

use amf_bridge::view::{MatrixView, RankParams};

use super::dense::ColMat;
use super::error::EngineError;
use super::lanes;
use super::parallel;

/// sqrt(σ_p²/κ): the factor that turns an embedding φ into kernel features ψ.
pub(crate) fn feature_scale(
    params: &RankParams,
    targets: MatrixView<'_, f32>,
    threads: usize,
) -> Result<f64, EngineError> {
    let kappa = if params.normalize {
        mean_squared_norm(targets, threads)
    } else {
        1.0
    };
    scale_of_kappa(params.prior_var, kappa)
}

/// sqrt(σ_p²/κ) for a given κ (the mean squared norm of the targets; of every shard's targets
/// in a sharded ranking), refusing a zero or non-finite κ or scale.
pub(crate) fn scale_of_kappa(prior_var: f64, kappa: f64) -> Result<f64, EngineError> {
    if !(kappa > 0.0 && kappa.is_finite()) {
        return Err(EngineError::invalid(
            "targets",
            "cannot normalize: mean squared norm of target rows is 0",
        ));
    }
    let scale = (prior_var / kappa).sqrt();
    if !(scale > 0.0 && scale.is_finite()) {
        return Err(EngineError::numerical(
            "prior_var",
            format!(
                "kernel scale sqrt(prior_var/kappa) = sqrt({prior_var}/{kappa}) is not a positive finite number",
            ),
        ));
    }
    Ok(scale)
}

/// κ = mean over rows of ‖φ‖², accumulated in f64 (f32 squares of large values overflow) in
/// eight independent lanes, so that the compiler vectorises it (one serial f64 sum over the
/// N×d entries was 30–80 ms for W1, more than the whole conditioning), over `threads` cores.
pub(crate) fn mean_squared_norm(rows: MatrixView<'_, f32>, threads: usize) -> f64 {
    if rows.rows == 0 {
        return 0.0;
    }
    sum_squared_norms(rows, threads) / rows.rows as f64
}

/// Entries per partial sum of [`sum_squared_norms`] (1 MiB of f32). Fixed, so that the order
/// of the additions, and with it the last bit of κ, does not depend on the thread count.
const NORM_CHUNK: usize = 1 << 18;

/// Σ over rows of ‖φ‖² (see [`mean_squared_norm`]); 0 for no rows. The partial sums of
/// `NORM_CHUNK` entries are added in order, whichever of `threads` workers made them: on the
/// GPU path this pass over W1's 82 MB of targets was 21 ms on one core of the device machine,
/// half of the whole ranking.
pub(crate) fn sum_squared_norms(rows: MatrixView<'_, f32>, threads: usize) -> f64 {
    let data = rows.data;
    let chunk_sum = |r: Range<usize>| lane_sum_of_squares(&data[r]);
    // One thread, or one chunk, runs inline. A worker cannot panic in this sum; were one to,
    // the same partial sums on this thread give the same bits.
    parallel::map_chunks(data.len(), NORM_CHUNK, threads, || (), |_, r| chunk_sum(r)).map_or_else(
        |_| {
            (0..data.len().div_ceil(NORM_CHUNK))
                .map(|c| chunk_sum(c * NORM_CHUNK..data.len().min((c + 1) * NORM_CHUNK)))
                .sum()
        },
        |parts| parts.iter().sum(),
    )
}

/// Σ x² in f64 over eight lanes.
fn lane_sum_of_squares(data: &[f32]) -> f64 {
    let mut lanes = [0.0f64; 8];
    let mut chunks = data.chunks_exact(8);
    for c in &mut chunks {
        for (acc, &x) in lanes.iter_mut().zip(c) {
            let x = f64::from(x);
            *acc += x * x;
        }
    }
    let tail: f64 = chunks
        .remainder()
        .iter()
        .map(|&x| f64::from(x) * f64::from(x))
        .sum();
    lanes.iter().sum::<f64>() + tail
}

/// Writes ψ of rows `rows` of `src` into the leading `rows.len()` columns of `dst` (`d × ≥ len`).
pub(crate) fn load_columns(
    src: MatrixView<'_, f32>,
    rows: Range<usize>,
    scale: f64,
    dst: &mut ColMat,
) {
    for (j, r) in rows.enumerate() {
        lanes::scale_into(src.row(r), scale, dst.col_mut(j));
    }
}

/// Like [`load_columns`], with column `j` also multiplied by sqrt(weights[rows.start + j]), so
/// that `X Xᵀ` is the weighted second moment Σ ω ψ ψᵀ.
pub(crate) fn load_weighted_columns(
    src: MatrixView<'_, f32>,
    rows: Range<usize>,
    scale: f64,
    weights: &[f64],
    dst: &mut ColMat,
) {
    for (j, r) in rows.enumerate() {
        lanes::scale_into(src.row(r), scale * weights[r].sqrt(), dst.col_mut(j));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalised_scale_divides_by_mean_squared_norm() {
        let data = [3.0f32, 4.0, 0.0, 0.0];
        let targets = MatrixView::new(&data, 2, 2).unwrap();
        let params = RankParams {
            prior_var: 2.0,
            ..RankParams::default()
        };
        // κ = (25 + 0)/2 = 12.5, scale = sqrt(2/12.5) = 0.4
        assert!((feature_scale(&params, targets, 1).unwrap() - 0.4).abs() < 1e-15);
        let raw = RankParams {
            normalize: false,
            ..params
        };
        assert!((feature_scale(&raw, targets, 1).unwrap() - 2f64.sqrt()).abs() < 1e-15);
    }

    #[test]
    fn zero_targets_cannot_be_normalised() {
        let data = [0.0f32; 6];
        let targets = MatrixView::new(&data, 3, 2).unwrap();
        let err = feature_scale(&RankParams::default(), targets, 1).unwrap_err();
        assert_eq!(err.field, "targets");
    }

    /// The sum over chunks against a plain f64 sum (random values spanning 2⁻²⁰…2²⁰, sizes
    /// around the chunk edges), and the same bits for every thread count.
    #[test]
    fn sum_of_squares_matches_f64_and_does_not_depend_on_the_threads() {
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        for len in [
            0,
            1,
            7,
            8,
            9,
            NORM_CHUNK - 1,
            NORM_CHUNK,
            NORM_CHUNK + 3,
            5 * NORM_CHUNK + 11,
        ] {
            let data: Vec<f32> = (0..len)
                .map(|_| {
                    let mantissa = (next() % 2001) as f32 / 1000.0 - 1.0;
                    mantissa * 2f32.powi((next() % 41) as i32 - 20)
                })
                .collect();
            let rows = MatrixView::new(&data, len, 1).unwrap();
            let reference: f64 = data.iter().map(|&x| f64::from(x) * f64::from(x)).sum();
            let one = sum_squared_norms(rows, 1);
            assert!(
                (one - reference).abs() <= 1e-12 * reference.max(f64::MIN_POSITIVE),
                "len {len}: {one} vs {reference}"
            );
            for threads in [2, 3, 8] {
                assert_eq!(
                    sum_squared_norms(rows, threads).to_bits(),
                    one.to_bits(),
                    "len {len}"
                );
            }
        }
    }
}
