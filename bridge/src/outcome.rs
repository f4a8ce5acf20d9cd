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

/// Where a ranking's dense products ran.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ComputeDevice {
    /// The CPU engine (faer and the vectorised lanes).
    #[default]
    Cpu,
    /// A CUDA GPU (cuBLAS and the NVRTC kernels).
    Cuda,
}

/// Arithmetic of a ranking's target × candidate cross products.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CrossPrecision {
    /// The objective has no cross products (`uncertainty`, `vtl` through the target moment,
    /// `uniform`, `rebalance`).
    #[default]
    None,
    /// f32 products with f32 accumulation.
    F32,
    /// TF32 tensor-core products with f32 accumulation (GPU only, when configured).
    Tf32,
    /// f64 products (requests whose cross products are too small for f32 to pay).
    F64,
}

/// Why a selector configured for a GPU (`engine.device` "cuda" or "auto") computed a ranking
/// on the CPU.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DeviceFallback {
    /// None: the ranking ran where it was configured to (or the selector is CPU-only).
    #[default]
    None,
    /// `auto`: the cross products are below `engine.gpu_min_gflop`, where the CPU is as fast.
    SmallRequest,
    /// The GPU backend does not implement this route (one-row-block or moment `vtl`, sampled
    /// rankings, `uniform`, `rebalance`, pool and GP requests' own reductions).
    Unsupported,
    /// `auto` on a machine without a usable GPU.
    NoGpu,
    /// The GPU had too little free memory (or budget) for the request.
    Memory,
    /// A GPU call failed (the CPU then computed the ranking; the selector log has the error).
    GpuError,
}

macro_rules! wire_codes {
    ($t:ty { $($variant:ident = $code:expr, $name:expr;)* }) => {
        impl $t {
            /// Every value, in wire-code order.
            pub const ALL: &'static [$t] = &[$(<$t>::$variant,)*];
            /// The value's code on the wire.
            pub fn code(self) -> u32 { match self { $(<$t>::$variant => $code,)* } }
            /// The value a wire code stands for (`None` for an unknown code).
            pub fn from_code(code: u32) -> Option<Self> {
                match code { $($code => Some(<$t>::$variant),)* _ => None }
            }
            /// The value's name, as the Python client and the JSON output spell it.
            pub fn name(self) -> &'static str { match self { $(<$t>::$variant => $name,)* } }
        }
    };
}

wire_codes!(ComputeDevice { Cpu = 0, "cpu"; Cuda = 1, "cuda"; });
wire_codes!(CrossPrecision { None = 0, "none"; F32 = 1, "f32"; Tf32 = 2, "tf32"; F64 = 3, "f64"; });
wire_codes!(DeviceFallback {
    None = 0, "none";
    SmallRequest = 1, "small_request";
    Unsupported = 2, "unsupported";
    NoGpu = 3, "no_gpu";
    Memory = 4, "memory";
    GpuError = 5, "gpu_error";
});

/// Where and how a ranking was computed (response sections 47-49).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct DeviceReport {
    /// Where the dense products ran.
    pub device: ComputeDevice,
    /// The arithmetic of the cross products.
    pub precision: CrossPrecision,
    /// Why a GPU-configured selector ran this ranking on the CPU, if it did.
    pub fallback: DeviceFallback,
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
    /// Where the dense products ran, in which precision, and why not on the GPU if one was
    /// configured.
    #[serde(default)]
    pub device: DeviceReport,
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
