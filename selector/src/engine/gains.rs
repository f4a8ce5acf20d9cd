//! Per-block gains of the `amf`, `vtl` and `uncertainty` objectives at the current posterior.
//!
//! All three start from the whitened candidates Z_C = L⁻¹Ψ_Cᵀ (d × R): the posterior covariance
//! of two rows is the inner product of their columns (see [`super::posterior`]).
//!
//! * Observing block b (rows Z_b, m columns) lowers target a's variance by
//!   red_ab = c_abᵀ M_b⁻¹ c_ab, with c_ab = Z_bᵀ z_a and M_b = Z_bᵀ Z_b + ρ² I_m = L_b L_bᵀ;
//!   so red_ab = ‖L_b⁻¹ c_ab‖² and v_a|b = v_a − red_ab.
//! * `amf` needs every red_ab (a log per target): targets are streamed in chunks, whitened,
//!   multiplied against all of Z_C at once (one GEMM, R × chunk), and each block's rows of the
//!   product are solved against L_b in place. Memory stays O(d·R + R·chunk): never N×N or N×R.
//! * `vtl` is linear in red_ab, so Σ_a ω_a red_ab = tr(M_b⁻¹ Z_bᵀ W Z_b) with the whitened
//!   target second moment W = L⁻¹ (Σ_a ω_a ψ_a ψ_aᵀ) L⁻ᵀ (d × d): R·d² work per step instead
//!   of N·R·d. The per-target pass is kept for requests where it is cheaper (N small).
//! * `uncertainty` is the mean of ‖z_r‖² over the block's own rows.

use amf_bridge::view::Objective;
use faer::linalg::matmul::matmul;
use faer::linalg::matmul::triangular::{self, BlockStructure};
use faer::linalg::triangular_solve::solve_lower_triangular_in_place;
use faer::{Accum, MatRef, Par};

use super::dense::ColMat;
use super::error::EngineError;
use super::kernel;
use super::parallel;
use super::posterior::{cholesky_lower, Posterior};
use super::problem::Problem;

/// Upper bound on the per-worker R × chunk cross-covariance buffer, in f64 entries (32 MiB).
const CROSS_BUFFER_ENTRIES: usize = 1 << 22;
/// Chunk bounds for streaming targets.
const MIN_TARGET_CHUNK: usize = 16;
const MAX_TARGET_CHUNK: usize = 1024;

/// One greedy step's gains.
pub(crate) struct StepGains {
    /// gain_b for every block.
    pub gains: Vec<f64>,
    /// v_a of every target row, when asked for.
    pub target_variances: Option<Vec<f64>>,
}

/// How a per-target variance reduction turns into gain.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum TargetGain {
    /// ½ ln((v_a + ρ²)/(v_a|b + ρ²)).
    Amf,
    /// v_a − v_a|b.
    Vtl,
}

impl TargetGain {
    /// Gain of one target with variance `v` whose variance drops by `red`. The drop is clamped
    /// to [0, v] (round-off can push v_a|b slightly below 0), and the log is taken as ln_1p of
    /// the relative drop so that tiny gains keep their relative precision.
    fn of(self, v: f64, red: f64, noise: f64) -> f64 {
        let red = red.clamp(0.0, v);
        match self {
            TargetGain::Amf => 0.5 * (red / (v - red + noise)).ln_1p(),
            TargetGain::Vtl => red,
        }
    }
}

enum Strategy {
    PerTarget(TargetGain),
    /// `vtl` through the target second moment G = Σ ω ψ ψᵀ (constant across steps).
    VtlMoment(ColMat),
    Uncertainty,
}

/// Computes block gains for one objective; holds what stays fixed across greedy steps.
pub(crate) struct GainEvaluator<'p, 'a> {
    problem: &'p Problem<'a>,
    strategy: Strategy,
}

impl<'p, 'a> GainEvaluator<'p, 'a> {
    /// `objective` must be `amf`, `vtl` or `uncertainty`.
    pub(crate) fn new(problem: &'p Problem<'a>, objective: Objective) -> Self {
        let strategy = match objective {
            Objective::Vtl if moment_is_cheaper(problem) => {
                let started = std::time::Instant::now();
                let moment = target_moment(problem);
                tracing::debug!(
                    elapsed_us = started.elapsed().as_secs_f64() * 1e6,
                    "target second moment"
                );
                Strategy::VtlMoment(moment)
            }
            Objective::Vtl => Strategy::PerTarget(TargetGain::Vtl),
            Objective::Uncertainty => Strategy::Uncertainty,
            _ => Strategy::PerTarget(TargetGain::Amf),
        };
        Self { problem, strategy }
    }

    #[cfg(test)]
    fn with_strategy(problem: &'p Problem<'a>, strategy: Strategy) -> Self {
        Self { problem, strategy }
    }

    /// gain_b of every block given `post`; also v_a of every target if `want_target_variances`.
    pub(crate) fn evaluate(
        &self,
        post: &Posterior,
        want_target_variances: bool,
    ) -> Result<StepGains, EngineError> {
        let p = self.problem;
        let started = std::time::Instant::now();
        let zc = whitened_candidates(p, post);
        let whitened_us = started.elapsed().as_secs_f64() * 1e6;
        let (gains, variances) = match &self.strategy {
            Strategy::Uncertainty => (uncertainty_gains(p, &zc), None),
            Strategy::VtlMoment(moment) => {
                let factors = BlockFactors::new(p, &zc)?;
                (vtl_moment_gains(p, post, &zc, &factors, moment), None)
            }
            Strategy::PerTarget(kind) => {
                let factors = BlockFactors::new(p, &zc)?;
                per_target_gains(p, post, &zc, &factors, *kind, want_target_variances)?
            }
        };
        if let Some(b) = gains.iter().position(|g| !g.is_finite()) {
            return Err(EngineError::numerical(
                "candidates",
                format!("the gain of block {b} is not finite; the feature scale is too extreme"),
            ));
        }
        let gains_us = started.elapsed().as_secs_f64() * 1e6 - whitened_us;
        let target_variances = match variances {
            Some(v) => Some(v),
            None if want_target_variances => Some(target_variances(p, post)?),
            None => None,
        };
        tracing::debug!(
            whitened_us,
            gains_us,
            total_us = started.elapsed().as_secs_f64() * 1e6,
            "block gains"
        );
        Ok(StepGains {
            gains,
            target_variances,
        })
    }
}

/// Z_C = L⁻¹ Ψ_Cᵀ, d × R.
fn whitened_candidates(p: &Problem<'_>, post: &Posterior) -> ColMat {
    let r = p.req.candidates.rows;
    let mut zc = ColMat::zeros(p.dim, r);
    kernel::load_columns(p.req.candidates, 0..r, p.scale, &mut zc);
    post.whiten(zc.as_mut(), p.big_par);
    zc
}

/// Cholesky factors L_b of M_b = Z_bᵀ Z_b + ρ² I for every block.
struct BlockFactors {
    factors: Vec<ColMat>,
}

impl BlockFactors {
    fn new(p: &Problem<'_>, zc: &ColMat) -> Result<Self, EngineError> {
        let mut factors = Vec::with_capacity(p.blocks.len());
        for (b, rows) in p.blocks.iter().enumerate() {
            let m = rows.len();
            let zb = zc.as_ref().subcols(rows.start, m);
            let mut gram = ColMat::zeros(m, m);
            triangular::matmul(
                gram.as_mut(),
                BlockStructure::TriangularLower,
                Accum::Replace,
                zb.transpose(),
                BlockStructure::Rectangular,
                zb,
                BlockStructure::Rectangular,
                1.0,
                Par::Seq,
            );
            for i in 0..m {
                gram.col_mut(i)[i] += p.noise;
            }
            cholesky_lower(&mut gram, Par::Seq).map_err(|pivot| {
                EngineError::numerical(
                    "candidates",
                    format!(
                        "Cholesky of the posterior Gram matrix of block {b} ({m} rows) failed at pivot {pivot}"
                    ),
                )
            })?;
            factors.push(gram);
        }
        Ok(Self { factors })
    }

    fn factor(&self, b: usize) -> MatRef<'_, f64> {
        self.factors[b].as_ref()
    }
}

/// Rows of targets streamed at a time: bounded by the cross buffer, and small enough that
/// every worker gets chunks.
fn target_chunk(p: &Problem<'_>, workers: usize) -> usize {
    let n = p.req.targets.rows;
    let by_memory = (CROSS_BUFFER_ENTRIES / p.req.candidates.rows.max(1))
        .clamp(MIN_TARGET_CHUNK, MAX_TARGET_CHUNK);
    by_memory.min(n.div_ceil(workers.max(1))).max(1)
}

/// Per-worker buffers and accumulators of the per-target pass.
struct TargetWorker {
    gains: Vec<f64>,
    variances: Vec<(usize, Vec<f64>)>,
    z: ColMat,
    cross: ColMat,
}

/// Streams targets in chunks: v_a = ‖z_a‖², red_ab for every block, gains accumulated.
fn per_target_gains(
    p: &Problem<'_>,
    post: &Posterior,
    zc: &ColMat,
    factors: &BlockFactors,
    kind: TargetGain,
    want_variances: bool,
) -> Result<(Vec<f64>, Option<Vec<f64>>), EngineError> {
    let (n, d, r) = (p.req.targets.rows, p.dim, p.req.candidates.rows);
    let flops = n as f64 * (d as f64) * (d as f64 + 2.0 * r as f64);
    let workers = parallel::workers_for(flops, p.threads);
    let chunk = target_chunk(p, workers);
    let n_blocks = p.blocks.len();
    let states = parallel::map_chunks(
        n,
        chunk,
        workers,
        || TargetWorker {
            gains: vec![0.0; n_blocks],
            variances: Vec::new(),
            z: ColMat::zeros(d, chunk),
            cross: ColMat::zeros(r, chunk),
        },
        |w, rows| {
            let len = rows.len();
            kernel::load_columns(p.req.targets, rows.clone(), p.scale, &mut w.z);
            post.whiten(w.z.first_cols_mut(len), Par::Seq);
            let v: Vec<f64> = (0..len)
                .map(|j| w.z.col(j).iter().map(|x| x * x).sum())
                .collect();
            matmul(
                w.cross.first_cols_mut(len),
                Accum::Replace,
                zc.as_ref().transpose(),
                w.z.first_cols(len),
                1.0,
                Par::Seq,
            );
            for (b, block) in p.blocks.iter().enumerate() {
                let m = block.len();
                solve_lower_triangular_in_place(
                    factors.factor(b),
                    w.cross.first_cols_mut(len).subrows_mut(block.start, m),
                    Par::Seq,
                );
                let mut g = 0.0;
                for (j, &va) in v.iter().enumerate() {
                    let red: f64 = w.cross.col(j)[block.clone()].iter().map(|x| x * x).sum();
                    g += p.target_weights[rows.start + j] * kind.of(va, red, p.noise);
                }
                w.gains[b] += g;
            }
            if want_variances {
                w.variances.push((rows.start, v));
            }
        },
    )?;
    let mut gains = vec![0.0; n_blocks];
    let mut variances = want_variances.then(|| vec![0.0; n]);
    for s in states {
        for (g, x) in gains.iter_mut().zip(&s.gains) {
            *g += x;
        }
        if let Some(all) = variances.as_mut() {
            for (start, v) in s.variances {
                all[start..start + v.len()].copy_from_slice(&v);
            }
        }
    }
    Ok((gains, variances))
}

/// v_a = ‖L⁻¹ψ_a‖² of every target row (for diagnostics when the objective does not need them).
pub(crate) fn target_variances(p: &Problem<'_>, post: &Posterior) -> Result<Vec<f64>, EngineError> {
    let (n, d) = (p.req.targets.rows, p.dim);
    let workers = parallel::workers_for(n as f64 * (d * d) as f64, p.threads);
    let chunk = MAX_TARGET_CHUNK.min(n.div_ceil(workers)).max(1);
    let states = parallel::map_chunks(
        n,
        chunk,
        workers,
        || (ColMat::zeros(d, chunk), Vec::new()),
        |(z, out): &mut (ColMat, Vec<(usize, Vec<f64>)>), rows| {
            let len = rows.len();
            kernel::load_columns(p.req.targets, rows.clone(), p.scale, z);
            post.whiten(z.first_cols_mut(len), Par::Seq);
            let v = (0..len)
                .map(|j| z.col(j).iter().map(|x| x * x).sum())
                .collect();
            out.push((rows.start, v));
        },
    )?;
    let mut all = vec![0.0; n];
    for (_, parts) in states {
        for (start, v) in parts {
            all[start..start + v.len()].copy_from_slice(&v);
        }
    }
    Ok(all)
}

/// The moment route pays R·d² + d³ per step (plus N·d² once); the per-target route N·R·d.
fn moment_is_cheaper(p: &Problem<'_>) -> bool {
    let (n, r, d) = (
        p.req.targets.rows as f64,
        p.req.candidates.rows as f64,
        p.dim as f64,
    );
    n * r * d > r * d * d + d * d * d
}

/// G = Σ_a ω_a ψ_a ψ_aᵀ (d × d, both triangles).
fn target_moment(p: &Problem<'_>) -> ColMat {
    let (n, d) = (p.req.targets.rows, p.dim);
    let mut g = ColMat::zeros(d, d);
    let chunk = MAX_TARGET_CHUNK.min(n);
    let mut x = ColMat::zeros(d, chunk);
    let mut start = 0;
    while start < n {
        let end = n.min(start + chunk);
        kernel::load_weighted_columns(
            p.req.targets,
            start..end,
            p.scale,
            &p.target_weights,
            &mut x,
        );
        let xs = x.first_cols(end - start);
        triangular::matmul(
            g.as_mut(),
            BlockStructure::TriangularLower,
            Accum::Add,
            xs,
            BlockStructure::Rectangular,
            xs.transpose(),
            BlockStructure::Rectangular,
            1.0,
            p.big_par,
        );
        start = end;
    }
    g.mirror_lower();
    g
}

/// gain_b = tr(M_b⁻¹ Z_bᵀ W Z_b) = Σ_ij (Y_b W)_ij (Y_b)_ij with Y_b = L_b⁻¹ Z_bᵀ, W = L⁻¹ G L⁻ᵀ.
fn vtl_moment_gains(
    p: &Problem<'_>,
    post: &Posterior,
    zc: &ColMat,
    factors: &BlockFactors,
    moment: &ColMat,
) -> Vec<f64> {
    let (d, r) = (p.dim, p.req.candidates.rows);
    let w = match post.factor() {
        None => moment.clone(),
        Some(l) => {
            // L⁻¹ G, then L⁻¹ (L⁻¹ G)ᵀ = L⁻¹ G L⁻ᵀ (G symmetric).
            let mut half = moment.clone();
            solve_lower_triangular_in_place(l.as_ref(), half.as_mut(), p.big_par);
            let mut w = ColMat::zeros(d, d);
            w.as_mut().copy_from(half.as_ref().transpose());
            solve_lower_triangular_in_place(l.as_ref(), w.as_mut(), p.big_par);
            w
        }
    };
    // Y = Z_Cᵀ (R × d), each block's rows solved against its L_b.
    let mut y = ColMat::zeros(r, d);
    y.as_mut().copy_from(zc.as_ref().transpose());
    for (b, block) in p.blocks.iter().enumerate() {
        solve_lower_triangular_in_place(
            factors.factor(b),
            y.as_mut().subrows_mut(block.start, block.len()),
            Par::Seq,
        );
    }
    let mut yw = ColMat::zeros(r, d);
    matmul(
        yw.as_mut(),
        Accum::Replace,
        y.as_ref(),
        w.as_ref(),
        1.0,
        p.big_par,
    );
    let mut row_dot = vec![0.0; r];
    for j in 0..d {
        for ((acc, a), b) in row_dot.iter_mut().zip(yw.col(j)).zip(y.col(j)) {
            *acc += a * b;
        }
    }
    p.blocks
        .iter()
        .map(|block| row_dot[block.clone()].iter().sum::<f64>().max(0.0))
        .collect()
}

/// gain_b = mean over the block's rows of their own posterior variance ‖z_r‖².
fn uncertainty_gains(p: &Problem<'_>, zc: &ColMat) -> Vec<f64> {
    p.blocks
        .iter()
        .map(|block| {
            let total: f64 = block
                .clone()
                .map(|r| zc.col(r).iter().map(|x| x * x).sum::<f64>())
                .sum();
            total / block.len() as f64
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::rng::SplitMix64;
    use crate::engine::EngineOptions;
    use amf_bridge::view::{MatrixView, RankParams, RankRequestView};

    fn random(n: usize, seed: u64) -> Vec<f32> {
        let mut r = SplitMix64::new(seed);
        (0..n)
            .map(|_| (r.next_u64() >> 11) as f32 / (1u64 << 53) as f32 - 0.5)
            .collect()
    }

    /// The moment route and the per-target route of `vtl` are the same sum, reordered.
    #[test]
    fn vtl_moment_route_equals_per_target_route() {
        let d = 5;
        let (n, r, nd) = (30, 9, 7);
        let targets = random(n * d, 1);
        let cands = random(r * d, 2);
        let cond = random(nd * d, 3);
        let weights = random(n, 4).iter().map(|x| x + 0.5).collect::<Vec<f32>>();
        let cb = [0u32, 0, 0, 1, 1, 2, 2, 2, 2];
        let req = RankRequestView {
            params: RankParams {
                objective: Objective::Vtl,
                n_tasks: 3,
                ..RankParams::default()
            },
            conditioning: MatrixView::new(&cond, nd, d).unwrap(),
            targets: MatrixView::new(&targets, n, d).unwrap(),
            target_weights: Some(&weights),
            target_tasks: None,
            candidates: MatrixView::new(&cands, r, d).unwrap(),
            candidate_block: &cb,
            block_task: &[0, 1, 2],
            block_weight: None,
            task_counts: None,
        };
        let p = Problem::new(&req, &EngineOptions::default()).unwrap();
        assert!(moment_is_cheaper(&p));
        let mut post = Posterior::prior(d, p.scale, p.noise, Par::Seq);
        post.observe(req.conditioning, 0..nd, "conditioning")
            .unwrap();
        let a = GainEvaluator::with_strategy(&p, Strategy::VtlMoment(target_moment(&p)))
            .evaluate(&post, false)
            .unwrap()
            .gains;
        let b = GainEvaluator::with_strategy(&p, Strategy::PerTarget(TargetGain::Vtl))
            .evaluate(&post, false)
            .unwrap()
            .gains;
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() <= 1e-12 * y.abs().max(1e-3), "{x} vs {y}");
        }
    }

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
