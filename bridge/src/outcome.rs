//! What the engine answers: the ranking, the picks, per-task diagnostics and timings.

use serde::{Deserialize, Serialize};

/// One ranked task and its score at the first greedy step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RankedTask {
    /// Task id.
    pub task: u32,
    /// Its score (nats for `amf`; 0 for `uniform`; −count for `rebalance`).
    pub score: f64,
}

/// Per-task diagnostics, one entry per task id `0..n_tasks`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TaskDiagnostics {
    /// Task id.
    pub task: u32,
    /// Mean posterior variance (before any pick) of the task's target rows; NaN if it has none
    /// or the request carried no `target_tasks`.
    pub mean_posterior_variance: f64,
    /// Effective sample size of the task's importance weights; NaN for generic requests.
    pub effective_sample_size: f64,
    /// Number of target rows of the task (0 without `target_tasks`).
    pub n_targets: u32,
}

/// How the scores were computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ComputeMode {
    /// Exact posterior over every target row.
    Exact,
    /// The work exceeded the selector's exact budget (`engine.exact_budget_gflop`): the
    /// posterior, the candidates and the greedy steps are exact, the target rows a weighted
    /// task-stratified sample; the response carries [`SamplingSummary`].
    Sampled,
}

impl ComputeMode {
    /// Every mode.
    pub const ALL: [ComputeMode; 2] = [ComputeMode::Exact, ComputeMode::Sampled];
    /// The wire code (response header field `mode`).
    pub fn code(self) -> u32 {
        match self {
            ComputeMode::Exact => 0,
            ComputeMode::Sampled => 1,
        }
    }
    /// The mode with wire code `code`, if any.
    pub fn from_code(code: u32) -> Option<Self> {
        Self::ALL.into_iter().find(|m| m.code() == code)
    }
    /// The lowercase name used in JSON and the Python client.
    pub fn name(self) -> &'static str {
        match self {
            ComputeMode::Exact => "exact",
            ComputeMode::Sampled => "sampled",
        }
    }
}

/// How good a sampled ranking is: what was sampled, each score's standard error and how
/// stable the top pick is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SamplingSummary {
    /// Target rows drawn (with repeats).
    pub sampled_targets: u64,
    /// The request's target rows.
    pub total_targets: u64,
    /// Standard error of each ranked task's score, in ranking order (0 for a task whose
    /// estimate has no sampling error).
    pub score_stderr: Vec<f64>,
    /// min over the other ranked tasks of P(score(top) > score(other)) under the normal
    /// approximation: near 1, the top pick would survive an exact computation.
    pub top_pick_confidence: f64,
}

/// Wall-clock time of each phase, in microseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Timings {
    /// Validating the request and building views.
    pub decode_us: f64,
    /// The engine.
    pub compute_us: f64,
    /// Writing the response.
    pub encode_us: f64,
}

/// The answer to a `rank` request.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RankOutcome {
    /// Ranked tasks, score descending, ties to the smaller task id.
    pub ranking: Vec<RankedTask>,
    /// The batch of `batch_size` tasks to request, in pick order.
    pub picks: Vec<u32>,
    /// Per-task diagnostics, one entry per task id `0..n_tasks`.
    pub diagnostics: Vec<TaskDiagnostics>,
    /// Exact, or sampled beyond the exact budget.
    pub mode: ComputeMode,
    /// Present exactly when `mode` is [`ComputeMode::Sampled`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sampling: Option<SamplingSummary>,
    /// Time of each phase.
    pub timings: Timings,
}

/// The answer to any request kind: the ranking, plus what only some kinds report.
///
/// Serialised (offline JSON) as the [`RankOutcome`]'s keys plus `kernel_residual` and
/// `feature_rank` where present.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Answer {
    /// The ranking.
    #[serde(flatten)]
    pub outcome: RankOutcome,
    /// GP requests: the largest residual diagonal of the pivoted Cholesky factorisation of the
    /// kernel over the request's (state, task) pairs, a bound on every kernel entry's error.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kernel_residual: Option<f64>,
    /// GP requests: the number of exact finite features (the factorisation's rank).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub feature_rank: Option<u32>,
}

impl From<RankOutcome> for Answer {
    fn from(outcome: RankOutcome) -> Self {
        Self {
            outcome,
            kernel_residual: None,
            feature_rank: None,
        }
    }
}
