//! The cross pass: for one candidate panel, every target's variance reduction by every block
//! of the panel, turned into gains. This is the N·R·d term that dominates a ranking.
//!
//! Targets are streamed in chunks straight from the request (f32: the borrowed rows
//! themselves, f64: a converted chunk). Each worker multiplies its chunk against the panel,
//! E = Φ_chunkᵀ Ŵ (chunk × columns, one GEMM with `Par::Seq`, because independent chunks on
//! separate cores scale better than faer's two-thread GEMM), then sums squares over each
//! block's columns (red_ab, see [`super::candidates`]) and accumulates ω_a·gain(v_a, red_ab)
//! per block in f64. Memory per worker: one chunk × columns buffer.
//!
//! f32 round-off: E's entries are dot products of length d, each with a relative error of
//! about √d·2⁻²⁴ of ‖ŵ‖‖φ‖ (blocked accumulation), i.e. the exact answer for targets perturbed
//! by that relative amount — the same order as rounding the embeddings to f32 in the first
//! place, amplified by √d. Gains are then accumulated in f64 over targets. The reference
//! test bounds the resulting relative score error at 1e-4 (observed ≤ 1e-5).

use std::ops::Range;
use std::time::Instant;

use faer::linalg::matmul::matmul;
use faer::{Accum, Par};

use super::candidates::Panel;
use super::cpu;
use super::dense::ColMat;
use super::elem::Elem;
use super::error::EngineError;
use super::parallel;
use super::problem::Problem;

/// How a per-target variance reduction turns into gain.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum TargetGain {
    /// ½ ln((v_a + ρ²)/(v_a|b + ρ²)).
    Amf,
    /// v_a − v_a|b.
    Vtl,
}

impl TargetGain {
    /// Gain of one target with variance `v` whose variance drops by `red`. The drop is clamped
    /// to [0, v] (round-off can push v_a|b slightly below 0), and the log is taken as ln_1p of
    /// the relative drop so that tiny gains keep their relative precision.
    pub(crate) fn of(self, v: f64, red: f64, noise: f64) -> f64 {
        let red = red.clamp(0.0, v);
        match self {
            TargetGain::Amf => 0.5 * (red / (v - red + noise)).ln_1p(),
            TargetGain::Vtl => red,
        }
    }
}

/// Gains of the panel's blocks, with the seconds spent in GEMMs and in reductions (summed
/// over workers, i.e. core-seconds).
pub(crate) struct PanelGains {
    pub gains: Vec<f64>,
    /// With a [`TaskSplit`]: each target's contribution to each task score (targets × tasks,
    /// row-major, unweighted by ω), for the sampling error of [`super::sampling`].
    pub per_target: Option<Vec<f64>>,
    pub gemm_core_seconds: f64,
    pub reduce_core_seconds: f64,
}

/// How block gains combine into task scores: for every block of the request, its task's slot
/// (0..tasks) and its share w_b/Σ_{b' of the task} w_b' (see [`super::scores`]).
pub(crate) struct TaskSplit {
    pub block_slot: Vec<(usize, f64)>,
    pub tasks: usize,
}

/// Per-worker buffers of the cross pass.
struct Buffers<T> {
    cross: ColMat<T>,
    rows: ColMat<T>,
    red: Vec<T>,
}

impl<T: Elem> Buffers<T> {
    fn new(chunk: usize, d: usize, cols: usize) -> Self {
        Self {
            cross: ColMat::zeros(chunk, cols),
            // f32 reads the request in place and never touches this buffer.
            rows: ColMat::zeros(d, if T::IS_F32 { 0 } else { chunk }),
            red: vec![T::default(); chunk],
        }
    }

    /// E = Φ_rowsᵀ Ŵ into the leading rows of `cross`.
    fn multiply(&mut self, p: &Problem<'_>, panel: &Panel<T>, rows: Range<usize>) {
        let x = T::rows(
            p.targets.data,
            p.dim,
            rows.start,
            rows.len(),
            &mut self.rows,
        );
        matmul(
            self.cross.as_mut().subrows_mut(0, rows.len()),
            Accum::Replace,
            x.transpose(),
            panel.w.as_ref(),
            T::from_f64(1.0),
            Par::Seq,
        );
        cpu::clear_upper_state();
    }
}

/// One chunk's contribution: per-block gains (and per-target task scores) and the seconds in
/// GEMM and reduction.
struct ChunkGains {
    gains: Vec<f64>,
    per_target: Vec<f64>,
    gemm: f64,
    reduce: f64,
}

/// Streams all targets against `panel`.
pub(crate) fn panel_gains<T: Elem>(
    p: &Problem<'_>,
    panel: &Panel<T>,
    variances: &[f64],
    kind: TargetGain,
    split: Option<&TaskSplit>,
    workers: usize,
) -> Result<PanelGains, EngineError> {
    let (n, d) = (p.targets.rows, p.dim);
    let cols = panel.w.ncols();
    let chunk = chunk_rows(p);
    let blocks: Vec<_> = panel.blocks.clone().map(|b| panel.columns(p, b)).collect();
    let chunks = parallel::map_chunks(
        n,
        chunk,
        workers,
        || Buffers::<T>::new(chunk, d, cols),
        |w, rows| {
            let len = rows.len();
            let started = Instant::now();
            w.multiply(p, panel, rows.clone());
            let mid = Instant::now();
            let omega = &p.target_weights[rows.clone()];
            let v = &variances[rows.clone()];
            let mut per_target = vec![0.0; split.map_or(0, |s| s.tasks * len)];
            let gains = blocks
                .iter()
                .zip(panel.blocks.clone())
                .map(|(block, b)| {
                    let red = &mut w.red[..len];
                    red.fill(T::default());
                    for c in block.clone() {
                        for (r, &e) in red.iter_mut().zip(&w.cross.col(c)[..len]) {
                            *r += e * e;
                        }
                    }
                    let gain = |j: usize| kind.of(v[j], red[j].to_f64(), p.noise);
                    if let Some(split) = split {
                        let (slot, share) = split.block_slot[b];
                        for j in 0..len {
                            per_target[j * split.tasks + slot] += share * gain(j);
                        }
                    }
                    (0..len).map(|j| omega[j] * gain(j)).sum::<f64>()
                })
                .collect();
            ChunkGains {
                gains,
                per_target,
                gemm: (mid - started).as_secs_f64(),
                reduce: mid.elapsed().as_secs_f64(),
            }
        },
    )?;
    let mut out = PanelGains {
        gains: vec![0.0; blocks.len()],
        per_target: split.map(|s| Vec::with_capacity(n * s.tasks)),
        gemm_core_seconds: 0.0,
        reduce_core_seconds: 0.0,
    };
    for c in chunks {
        for (g, x) in out.gains.iter_mut().zip(&c.gains) {
            *g += x;
        }
        if let Some(all) = out.per_target.as_mut() {
            all.extend_from_slice(&c.per_target);
        }
        out.gemm_core_seconds += c.gemm;
        out.reduce_core_seconds += c.reduce;
    }
    Ok(out)
}

/// v_a − ‖Ŵ_bᵀφ_a‖² for every target, where `panel` holds the picked block alone: the
/// variances after observing it, without re-solving any target.
pub(crate) fn subtract_reduction<T: Elem>(
    p: &Problem<'_>,
    panel: &Panel<T>,
    variances: &mut [f64],
    workers: usize,
) -> Result<(), EngineError> {
    let (n, d) = (p.targets.rows, p.dim);
    let cols = panel.w.ncols();
    let chunk = chunk_rows(p);
    let current: &[f64] = variances;
    let chunks = parallel::map_chunks(
        n,
        chunk,
        workers,
        || Buffers::<T>::new(chunk, d, cols),
        |w, rows| {
            let len = rows.len();
            w.multiply(p, panel, rows.clone());
            let mut red = vec![0.0f64; len];
            for c in 0..cols {
                for (r, &e) in red.iter_mut().zip(&w.cross.col(c)[..len]) {
                    *r += (e * e).to_f64();
                }
            }
            red.iter()
                .zip(&current[rows])
                .map(|(r, v)| (v - r).max(0.0))
                .collect::<Vec<f64>>()
        },
    )?;
    for (c, v) in chunks.into_iter().enumerate() {
        variances[c * chunk..c * chunk + v.len()].copy_from_slice(&v);
    }
    Ok(())
}

/// Target rows per chunk: the tuning's chunk, but at least 16 chunks when there are more than
/// 16·16 rows, so that two or more workers balance. Independent of the worker count, so that
/// the summation order (and the result) does not depend on it.
pub(crate) fn chunk_rows(p: &Problem<'_>) -> usize {
    let n = p.targets.rows;
    p.tuning.target_chunk.min(n.div_ceil(16).max(16)).max(1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn amf_gain_is_half_log_ratio() {
        let (v, red, noise) = (0.7f64, 0.3, 0.1);
        let expect = 0.5 * ((v + noise) / (v - red + noise)).ln();
        assert!((TargetGain::Amf.of(v, red, noise) - expect).abs() < 1e-15);
        // round-off below zero is clamped
        assert_eq!(TargetGain::Vtl.of(0.2, 0.2000001, noise), 0.2);
        assert_eq!(TargetGain::Amf.of(0.2, -1e-18, noise), 0.0);
    }
}
