//! The exact engine of amf-selector: a validated [`RankRequestView`] in, a [`RankOutcome`] out,
//! with the semantics of DESIGN.md §3.
//!
//! Formulation (weight space, whitened): with kernel features ψ = sqrt(σ_p²/κ)·φ, the posterior
//! precision of the linear model's weights is P = I + Ψ_DᵀΨ_D/ρ² = L Lᵀ, and the posterior
//! covariance of any two rows is z(x)ᵀz(y) with z = L⁻¹ψ. Gains of a block need only the
//! whitened candidates, an m×m Cholesky per block, and whitened targets streamed in chunks; no
//! N×N (or N×R) matrix is ever formed.
//!
//! Modules, one job each:
//! - `problem`: the request prepared for computation (block ranges, ω, scale, parallelism);
//! - `kernel`: κ and the f32 → scaled f64 feature columns;
//! - `dense`: padded column-major buffers as faer views;
//! - `posterior`: P, its Cholesky factor, whitening, conditioning on more rows;
//! - `gains`: per-block gains of `amf`, `vtl`, `uncertainty`;
//! - `scores`: block gains → task scores, ranking order and tie-breaks;
//! - `greedy`: the greedy batch, and the `uniform` and `rebalance` policies;
//! - `rng`: SplitMix64 for `uniform`;
//! - `diagnostics`: per-task posterior variance of the targets;
//! - `parallel`: chunked work over scoped threads.

mod dense;
mod diagnostics;
mod error;
mod gains;
mod greedy;
mod kernel;
mod parallel;
mod posterior;
mod problem;
mod rng;
mod scores;

use std::time::Instant;

use amf_bridge::outcome::{ComputeMode, RankOutcome, Timings};
use amf_bridge::view::{Objective, RankRequestView};

pub use error::{EngineError, EngineErrorKind};

use posterior::Posterior;
use problem::Problem;

/// How the engine may use the machine.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EngineOptions {
    /// Worker threads for the chunked target passes and the large factorisations (≥ 1; 0 is
    /// read as 1).
    pub threads: usize,
}

impl Default for EngineOptions {
    fn default() -> Self {
        Self { threads: 2 }
    }
}

/// Ranks the tasks of a validated request and chooses its batch (DESIGN.md §3).
///
/// Fills `timings.compute_us`; the caller owns the other timings. Errors are returned, never
/// panicked: `InvalidInput` when the request makes the kernel or the weights undefined (zero
/// target norms under `normalize`, all-zero target weights), `Numerical` when a factorisation
/// fails or a gain is not finite.
pub fn rank(req: &RankRequestView<'_>, opts: &EngineOptions) -> Result<RankOutcome, EngineError> {
    let started = Instant::now();
    let p = Problem::new(req, opts)?;
    let want_variances = req.target_tasks.is_some();
    let objective = req.params.objective;

    let selection = match objective {
        Objective::Amf | Objective::Vtl | Objective::Uncertainty => {
            greedy::greedy(&p, objective, conditioned_posterior(&p)?, want_variances)?
        }
        Objective::Uniform | Objective::Rebalance => {
            let mut s = if objective == Objective::Uniform {
                greedy::uniform(&p)
            } else {
                greedy::rebalance(&p)
            };
            if want_variances {
                s.target_variances =
                    Some(gains::target_variances(&p, &conditioned_posterior(&p)?)?);
            }
            s
        }
    };
    let diagnostics = diagnostics::task_diagnostics(
        req.params.n_tasks as usize,
        req.target_tasks,
        selection.target_variances.as_deref(),
    );
    Ok(RankOutcome {
        ranking: selection.ranking,
        picks: selection.picks,
        diagnostics,
        mode: ComputeMode::Exact,
        timings: Timings {
            compute_us: started.elapsed().as_secs_f64() * 1e6,
            ..Timings::default()
        },
    })
}

/// The posterior given the request's conditioning rows.
fn conditioned_posterior(p: &Problem<'_>) -> Result<Posterior, EngineError> {
    let started = Instant::now();
    let mut post = Posterior::prior(p.dim, p.scale, p.noise, p.big_par);
    let rows = p.req.conditioning.rows;
    post.observe(p.req.conditioning, 0..rows, "conditioning")?;
    tracing::debug!(
        rows,
        elapsed_us = started.elapsed().as_secs_f64() * 1e6,
        "conditioned posterior"
    );
    Ok(post)
}
