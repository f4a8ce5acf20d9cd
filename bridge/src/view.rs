//! Typed, borrowed views of a validated request.
//!
//! Everything here borrows from the request's shared-memory payload (or from arrays the offline
//! mode read from a file): a validated request is a set of slices and a few scalars, and the
//! engine reads them in place.

/// A row-major matrix view: `rows × cols` elements of `T`, row `i` at `data[i*cols .. (i+1)*cols]`.
#[derive(Debug, Clone, Copy)]
pub struct MatrixView<'a, T> {
    pub data: &'a [T],
    pub rows: usize,
    pub cols: usize,
}

impl<'a, T> MatrixView<'a, T> {
    /// A view of `data` as `rows × cols`; `None` if the lengths disagree.
    pub fn new(data: &'a [T], rows: usize, cols: usize) -> Option<Self> {
        (rows.checked_mul(cols)? == data.len()).then_some(Self { data, rows, cols })
    }

    /// An empty `0 × cols` view.
    pub fn empty(cols: usize) -> Self {
        Self {
            data: &[],
            rows: 0,
            cols,
        }
    }

    /// Row `i` (panics when out of range, like slice indexing).
    pub fn row(&self, i: usize) -> &'a [T] {
        &self.data[i * self.cols..(i + 1) * self.cols]
    }
}

/// The objective a `rank` request optimises (DESIGN.md §3).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Objective {
    /// Sum of per-target marginal information gains (nats).
    Amf,
    /// Sum of per-target posterior variance reductions.
    Vtl,
    /// Mean posterior variance of the block's own rows.
    Uncertainty,
    /// Independent uniform draws over the ranked tasks.
    Uniform,
    /// Fewest demonstrations first.
    Rebalance,
}

impl Objective {
    pub const ALL: [Objective; 5] = [
        Objective::Amf,
        Objective::Vtl,
        Objective::Uncertainty,
        Objective::Uniform,
        Objective::Rebalance,
    ];

    /// The wire code of this objective.
    pub fn code(self) -> u32 {
        match self {
            Objective::Amf => 0,
            Objective::Vtl => 1,
            Objective::Uncertainty => 2,
            Objective::Uniform => 3,
            Objective::Rebalance => 4,
        }
    }

    /// The objective with wire code `code`, if any.
    pub fn from_code(code: u32) -> Option<Self> {
        Self::ALL.into_iter().find(|o| o.code() == code)
    }

    /// The lowercase name used in npz files, JSON and the Python client.
    pub fn name(self) -> &'static str {
        match self {
            Objective::Amf => "amf",
            Objective::Vtl => "vtl",
            Objective::Uncertainty => "uncertainty",
            Objective::Uniform => "uniform",
            Objective::Rebalance => "rebalance",
        }
    }

    /// The objective called `name`, if any.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|o| o.name() == name)
    }
}

/// Scalar parameters of a `rank` request, already checked for range.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RankParams {
    pub objective: Objective,
    /// Demonstration noise ρ² (> 0).
    pub noise_var: f64,
    /// Prior variance σ_p² (> 0).
    pub prior_var: f64,
    /// Divide the kernel by the mean squared norm of the target rows.
    pub normalize: bool,
    /// Number of picks B (≥ 1).
    pub batch_size: u32,
    /// Seed of the `uniform` draws.
    pub seed: u64,
    /// Number of tasks T (every task id is `< n_tasks`).
    pub n_tasks: u32,
}

impl Default for RankParams {
    fn default() -> Self {
        Self {
            objective: Objective::Amf,
            noise_var: 0.1,
            prior_var: 1.0,
            normalize: true,
            batch_size: 1,
            seed: 0,
            n_tasks: 0,
        }
    }
}

/// A validated generic `rank` request (DESIGN.md §3), borrowed from its payload.
///
/// Invariants established by validation: all matrices share `dim` columns and hold finite
/// values; `targets.rows ≥ 1`; `candidate_block` is non-decreasing with every value `< n_blocks`
/// and every block has at least one row; `block_task[k] < n_tasks`; weights are finite and
/// `≥ 0`; optional arrays, when present, have their documented lengths.
#[derive(Debug, Clone, Copy)]
pub struct RankRequestView<'a> {
    pub params: RankParams,
    /// `f32[n_D, d]`, may have zero rows.
    pub conditioning: MatrixView<'a, f32>,
    /// `f32[N, d]`, at least one row.
    pub targets: MatrixView<'a, f32>,
    /// `f32[N]`; `None` means uniform.
    pub target_weights: Option<&'a [f32]>,
    /// `u32[N]`; `None` means no per-task diagnostics of the targets.
    pub target_tasks: Option<&'a [u32]>,
    /// `f32[R, d]`, the rows of all candidate blocks, each block contiguous.
    pub candidates: MatrixView<'a, f32>,
    /// `u32[R]`, non-decreasing block index of each candidate row.
    pub candidate_block: &'a [u32],
    /// `u32[K]`, task of each block.
    pub block_task: &'a [u32],
    /// `f32[K]`; `None` means 1 for every block.
    pub block_weight: Option<&'a [f32]>,
    /// `u32[T]`; `None` means zero demonstrations of every task.
    pub task_counts: Option<&'a [u32]>,
}

impl RankRequestView<'_> {
    /// Embedding dimension d.
    pub fn dim(&self) -> usize {
        self.targets.cols
    }

    /// Number of candidate blocks K.
    pub fn n_blocks(&self) -> usize {
        self.block_task.len()
    }
}
