//! Where a ranking's time goes: per-phase wall time and floating-point operations, the choices
//! the planner made, and the engine's own working memory. For benchmarks and logs; computing
//! it costs a few clock reads per phase.
//!
//! Flop counts are the standard ones (a GEMM m×k×n is 2mkn, a triangular solve n×n with k
//! right-hand sides n²k, a Cholesky n³/3), counted from the shapes, not measured.

use std::time::Instant;

use super::plan::Precision;
use super::posterior::Space;

/// Time and work of one phase, summed over the greedy steps.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct PhaseStat {
    /// Wall-clock seconds.
    pub seconds: f64,
    /// Floating-point operations, by the engine's own count.
    pub flops: f64,
}

impl PhaseStat {
    /// Achieved rate.
    pub fn gflops(&self) -> f64 {
        if self.seconds > 0.0 {
            self.flops / self.seconds / 1e9
        } else {
            0.0
        }
    }
}

/// The phases of one ranking.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct Phases {
    /// κ, block ranges, weights.
    pub setup: PhaseStat,
    /// Conditioning on the request's rows: P and its Cholesky factor (weight space) or the
    /// kernel matrix and its factor (function space).
    pub conditioning: PhaseStat,
    /// v_a = ψ_aᵀP⁻¹ψ_a of every target, once.
    pub target_variances: PhaseStat,
    /// Per step: P⁻¹Ψ_b, the block Grams M_b, their Cholesky factors and Ŵ_b = P⁻¹Ψ_b L_b⁻ᵀ.
    pub candidate_transform: PhaseStat,
    /// Per step: the target × candidate products Φ_Tᵀ Ŵ (the dominant term).
    pub cross_gemm: PhaseStat,
    /// Per step: per-block squared norms and the ln terms of the gains.
    pub gain_reduction: PhaseStat,
    /// Per pick: v_a ← v_a − ‖Ŵ_bᵀφ_a‖² for the picked block.
    pub variance_update: PhaseStat,
    /// Per pick: rank-m update of L (weight) or bordering of L_K (function).
    pub posterior_update: PhaseStat,
    /// `vtl` only, when it uses the target second moment: G = Σω φφᵀ and G·Ŵ.
    pub moment: PhaseStat,
}

/// A ranking's profile.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct Profile {
    /// Representation chosen (or forced).
    pub space: Option<Space>,
    /// Precision of the cross products.
    pub precision: Option<Precision>,
    /// Candidate panels per step.
    pub panels: usize,
    /// Greedy steps scored.
    pub steps: usize,
    /// Worker threads of the chunked passes.
    pub workers: usize,
    /// Estimated flops of the space-dependent phases in weight space.
    pub cost_weight_space: f64,
    /// The same in function space.
    pub cost_function_space: f64,
    /// Largest working memory the engine held at once, by its own accounting of its large
    /// buffers (factor, panel, per-worker chunks), in bytes.
    pub peak_buffer_bytes: usize,
    /// Time and work of each phase.
    pub phases: Phases,
    /// Set when the target rows were sampled (beyond the exact budget).
    pub sampling: Option<SamplingReport>,
    /// Wall time of the whole call.
    pub total_seconds: f64,
}

/// What a sampled ranking reports beside the ranking (the `sampling` module); the response
/// carries its summary (`amf_bridge::outcome::SamplingSummary`).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct SamplingReport {
    /// The budget: the flops the cross products may spend.
    pub budget_flops: f64,
    /// What the exact computation would have cost (B·2·N·R·d).
    pub exact_flops: f64,
    /// Draws used.
    pub sampled_targets: usize,
    /// The request's target rows.
    pub total_targets: usize,
    /// Strata (target tasks with weight).
    pub strata: usize,
    /// Strata taken whole (no sampling error).
    pub exact_strata: usize,
    /// First-step score and its standard error, per ranked task (ascending id).
    pub scores: Vec<TaskEstimate>,
    /// min over the other tasks of P(score(top) > score(other)), normal approximation.
    pub top_pick_confidence: f64,
}

/// An estimated task score.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct TaskEstimate {
    /// Task id.
    pub task: u32,
    /// Its estimated first-step score.
    pub score: f64,
    /// The score's standard error.
    pub stderr: f64,
}

impl Profile {
    /// Records a buffer high-water mark.
    pub(crate) fn held(&mut self, bytes: usize) {
        self.peak_buffer_bytes = self.peak_buffer_bytes.max(bytes);
    }
}

/// Adds the time since `started` and `flops` to a phase.
pub(crate) fn add(stat: &mut PhaseStat, started: Instant, flops: f64) {
    stat.seconds += started.elapsed().as_secs_f64();
    stat.flops += flops;
}
