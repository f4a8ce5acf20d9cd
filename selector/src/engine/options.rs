//! How the engine may use the machine: [`EngineOptions`], set by the service from its
//! configuration and read by every phase below `mod.rs` (so it lives at the bottom of the
//! engine's layering, beside [`super::plan::Tuning`], not in `mod.rs` on top of it).

use super::plan::Tuning;

/// How the engine may use the machine.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EngineOptions {
    /// Worker threads for the chunked target passes and the large factorisations (≥ 1; 0 is
    /// read as 1).
    pub threads: usize,
    /// Floating-point operations beyond which the per-target objectives sample the target
    /// rows instead of visiting all of them (see `sampling`); `None` is always exact.
    pub exact_budget_flops: Option<f64>,
}

impl EngineOptions {
    /// The default [`Tuning`] with these options' exact budget.
    pub(crate) fn tuning(&self) -> Tuning {
        Tuning {
            exact_budget_flops: self.exact_budget_flops,
            ..Tuning::default()
        }
    }
}

impl Default for EngineOptions {
    fn default() -> Self {
        Self {
            threads: 2,
            exact_budget_flops: None,
        }
    }
}
