//! Owned `rank`, `pool` and `gp` requests, for Rust clients, tests and the offline mode, and
//! their encoding.

use crate::sections::SectionWriter;
use crate::shard::ShardIndex;
use crate::view::{Kernel, Objective, ProductPrecision};
use crate::wire::{FieldId, RequestHeader, RequestKind, PROTOCOL_VERSION, REQUEST_MAGIC};

/// A row-major `rows × cols` f32 matrix.
#[derive(Debug, Clone, PartialEq)]
pub struct OwnedMatrix {
    /// Row-major elements, `rows × cols` of them.
    pub data: Vec<f32>,
    /// Number of rows.
    pub rows: usize,
    /// Number of columns.
    pub cols: usize,
}

impl OwnedMatrix {
    /// A matrix from row-major `data`; panics unless `data.len() == rows × cols`.
    pub fn new(data: Vec<f32>, rows: usize, cols: usize) -> Self {
        assert_eq!(
            data.len(),
            rows * cols,
            "matrix data length must be rows × cols"
        );
        Self { data, rows, cols }
    }
}

/// Scalar parameters as a client states them; `None` leaves the choice to the selector.
#[derive(Debug, Clone, PartialEq)]
pub struct RequestParams {
    /// The objective.
    pub objective: Objective,
    /// ρ²; `None`: the selector's default.
    pub noise_var: Option<f64>,
    /// σ_p²; `None`: the selector's default.
    pub prior_var: Option<f64>,
    /// Normalise the kernel by the mean squared target norm.
    pub normalize: bool,
    /// Number of picks B (0 reads as 1).
    pub batch_size: u32,
    /// Seed of `uniform` and of the sampling offsets.
    pub seed: u64,
    /// `None`: one more than the largest task id in `block_task`/`target_tasks`, or the length
    /// of `task_counts`.
    pub n_tasks: Option<u32>,
    /// Precision of the cross products; `None` lets the selector choose.
    pub precision: Option<ProductPrecision>,
}

impl Default for RequestParams {
    fn default() -> Self {
        Self {
            objective: Objective::Amf,
            noise_var: None,
            prior_var: None,
            normalize: true,
            batch_size: 1,
            seed: 0,
            n_tasks: None,
            precision: None,
        }
    }
}

impl RequestParams {
    /// A request header with these parameters and `n_tasks`, without sections.
    pub fn header(&self, request_id: u64, n_tasks: u32) -> RequestHeader {
        let mut h: RequestHeader = bytemuck::Zeroable::zeroed();
        h.magic = REQUEST_MAGIC;
        h.protocol_version = PROTOCOL_VERSION;
        h.request_id = request_id;
        h.kind = RequestKind::Rank.code();
        h.objective = self.objective.code();
        h.noise_var = self.noise_var.unwrap_or(0.0);
        h.prior_var = self.prior_var.unwrap_or(0.0);
        h.seed = self.seed;
        h.batch_size = self.batch_size;
        h.n_tasks = n_tasks;
        h.normalize = u32::from(self.normalize);
        h.precision = self.precision.map_or(0, ProductPrecision::code);
        h
    }
}

/// The generic request (docs/design.md#the-rank-request) with owned arrays.
#[derive(Debug, Clone, PartialEq)]
pub struct RankRequest {
    /// `f32[n_D, d]`: states already demonstrated.
    pub conditioning: Option<OwnedMatrix>,
    /// `f32[N, d]`: target-occupancy rows.
    pub targets: OwnedMatrix,
    /// `f32[N]`: ω ≥ 0 (`None`: uniform).
    pub target_weights: Option<Vec<f32>>,
    /// `u32[N]`: the task of each target row.
    pub target_tasks: Option<Vec<u32>>,
    /// `f32[R, d]`: rows of all candidate blocks, stacked.
    pub candidates: OwnedMatrix,
    /// `u32[R]`: block of each candidate row (non-decreasing).
    pub candidate_block: Vec<u32>,
    /// `u32[K]`: task of each block.
    pub block_task: Vec<u32>,
    /// `f32[K]`: weight of each block within its task (`None`: 1).
    pub block_weight: Option<Vec<f32>>,
    /// `u32[T]`: demonstrations per task so far (for `rebalance`).
    pub task_counts: Option<Vec<u32>>,
    /// Scalar parameters.
    pub params: RequestParams,
}

impl RankRequest {
    /// The task count the request declares.
    pub fn n_tasks(&self) -> u32 {
        if let Some(n) = self.params.n_tasks {
            return n;
        }
        if let Some(c) = &self.task_counts {
            return c.len() as u32;
        }
        let max_id = self
            .block_task
            .iter()
            .chain(self.target_tasks.iter().flatten())
            .max();
        max_id.map_or(0, |&m| m + 1)
    }

    /// The header (without the section table) for request `request_id`.
    pub fn header(&self, request_id: u64) -> RequestHeader {
        self.params.header(request_id, self.n_tasks())
    }

    /// Header and payload words, sections in the canonical order.
    pub fn encode(&self, request_id: u64) -> (RequestHeader, Vec<u64>) {
        self.encode_kind(request_id, true, |_| {})
    }

    /// A `shard_open` of this request as shard `shard`: its `targets` are that shard's rows,
    /// the rest is the whole ranking's.
    pub fn encode_shard_open(
        &self,
        request_id: u64,
        shard: ShardIndex,
    ) -> (RequestHeader, Vec<u64>) {
        let (mut header, payload) = self.encode_kind(request_id, true, |w| {
            w.push_u32(FieldId::ShardIndex, &[2], &[shard.index, shard.count]);
        });
        header.kind = RequestKind::ShardOpen.code();
        (header, payload)
    }

    /// A `session_rank` of this request against session `session_id`: the same arrays but
    /// `conditioning` (the session's rows take its place).
    pub fn encode_session_rank(
        &self,
        request_id: u64,
        session_id: u64,
    ) -> (RequestHeader, Vec<u64>) {
        let (mut header, payload) = self.encode_kind(request_id, false, |_| {});
        header.kind = RequestKind::SessionRank.code();
        header.session_id = session_id;
        (header, payload)
    }

    fn encode_kind(
        &self,
        request_id: u64,
        with_conditioning: bool,
        extra: impl FnOnce(&mut SectionWriter),
    ) -> (RequestHeader, Vec<u64>) {
        let mut w = SectionWriter::new();
        let matrix = |w: &mut SectionWriter, field, m: &OwnedMatrix| {
            w.push_f32(field, &[m.rows, m.cols], &m.data)
        };
        if let Some(c) = self.conditioning.as_ref().filter(|_| with_conditioning) {
            matrix(&mut w, FieldId::Conditioning, c);
        }
        matrix(&mut w, FieldId::Targets, &self.targets);
        if let Some(v) = &self.target_weights {
            w.push_f32(FieldId::TargetWeights, &[v.len()], v);
        }
        if let Some(v) = &self.target_tasks {
            w.push_u32(FieldId::TargetTasks, &[v.len()], v);
        }
        matrix(&mut w, FieldId::Candidates, &self.candidates);
        w.push_u32(
            FieldId::CandidateBlock,
            &[self.candidate_block.len()],
            &self.candidate_block,
        );
        w.push_u32(
            FieldId::BlockTask,
            &[self.block_task.len()],
            &self.block_task,
        );
        if let Some(v) = &self.block_weight {
            w.push_f32(FieldId::BlockWeight, &[v.len()], v);
        }
        if let Some(v) = &self.task_counts {
            w.push_u32(FieldId::TaskCounts, &[v.len()], v);
        }
        extra(&mut w);
        let mut header = self.header(request_id);
        header.payload_bytes = w.payload_bytes();
        let (payload, sections, n_sections) = w.finish();
        header.sections = sections;
        header.n_sections = n_sections;
        (header, payload)
    }
}

/// The importance-weight options of pool and GP requests; `None` leaves the choice to the
/// selector.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PoolOptions {
    /// Temperature τ (default 1).
    pub temperature: Option<f64>,
    /// Proxy blocks kept per task, the heaviest first (0: all).
    pub max_proxies: u32,
}

/// The kernel options of a GP request; `None` leaves the choice to the selector.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GpOptions {
    /// Radial profile of both factors.
    pub kernel: Kernel,
    /// ℓ_s (default [`crate::view::DEFAULT_STATE_LENGTHSCALE`]).
    pub state_lengthscale: Option<f64>,
    /// ℓ_c (default [`crate::view::DEFAULT_TASK_LENGTHSCALE`]).
    pub task_lengthscale: Option<f64>,
}

impl Default for GpOptions {
    fn default() -> Self {
        Self {
            kernel: Kernel::Rbf,
            state_lengthscale: None,
            task_lengthscale: None,
        }
    }
}

/// The trajectory arrays shared by pool and GP requests (docs/design.md#pool-request).
#[derive(Debug, Clone, PartialEq)]
pub struct TrajectoryArrays {
    /// `u32[S]`: trajectory of each pool state (non-decreasing).
    pub pool_traj: Vec<u32>,
    /// `u32[M]`: task of each trajectory.
    pub traj_task: Vec<u32>,
    /// `f32[M, T]`: Σ_t log π(a_t | s_t, c).
    pub traj_loglik: OwnedMatrix,
    /// `f32[T]`: μ (default uniform).
    pub task_weights: Option<Vec<f32>>,
}

impl TrajectoryArrays {
    fn push(&self, w: &mut SectionWriter) {
        w.push_u32(FieldId::PoolTraj, &[self.pool_traj.len()], &self.pool_traj);
        w.push_u32(FieldId::TrajTask, &[self.traj_task.len()], &self.traj_task);
        let ll = &self.traj_loglik;
        w.push_f32(FieldId::TrajLoglik, &[ll.rows, ll.cols], &ll.data);
        if let Some(v) = &self.task_weights {
            w.push_f32(FieldId::TaskWeights, &[v.len()], v);
        }
    }
}

fn finish(mut header: RequestHeader, w: SectionWriter) -> (RequestHeader, Vec<u64>) {
    header.payload_bytes = w.payload_bytes();
    let (payload, sections, n_sections) = w.finish();
    header.sections = sections;
    header.n_sections = n_sections;
    (header, payload)
}

/// The pool request (docs/design.md#pool-request) with owned arrays.
#[derive(Debug, Clone, PartialEq)]
pub struct PoolRequest {
    /// `f32[T, S, d]` in row-major order: pool state `s` paired with task `c` at row `c·S + s`.
    pub pool_embeddings: Vec<f32>,
    /// `[T, S, d]`.
    pub pool_shape: [usize; 3],
    /// Trajectories of the pool states and their log-likelihoods.
    pub trajectories: TrajectoryArrays,
    /// `f32[n_D, d]`; `None`: the default (every pool state with its own trajectory's task);
    /// zero rows: explicitly empty.
    pub conditioning: Option<OwnedMatrix>,
    /// `u32[T]`: demonstrations per task so far.
    pub task_counts: Option<Vec<u32>>,
    /// `n_tasks` is ignored: it is `pool_shape[0]`.
    pub params: RequestParams,
    /// Importance-weight options.
    pub pool: PoolOptions,
}

impl PoolRequest {
    /// Header and payload words.
    pub fn encode(&self, request_id: u64) -> (RequestHeader, Vec<u64>) {
        self.encode_with(request_id, |_| {})
    }

    /// A `shard_pool_open` of this pool as shard `shard`: its trajectories are that shard's.
    pub fn encode_shard_open(
        &self,
        request_id: u64,
        shard: ShardIndex,
    ) -> (RequestHeader, Vec<u64>) {
        let (mut header, payload) = self.encode_with(request_id, |w| {
            w.push_u32(FieldId::ShardIndex, &[2], &[shard.index, shard.count]);
        });
        header.kind = RequestKind::ShardPoolOpen.code();
        (header, payload)
    }

    fn encode_with(
        &self,
        request_id: u64,
        extra: impl FnOnce(&mut SectionWriter),
    ) -> (RequestHeader, Vec<u64>) {
        let mut w = SectionWriter::new();
        if let Some(c) = &self.conditioning {
            w.push_f32(FieldId::Conditioning, &[c.rows, c.cols], &c.data);
        }
        if let Some(v) = &self.task_counts {
            w.push_u32(FieldId::TaskCounts, &[v.len()], v);
        }
        w.push_f32(
            FieldId::PoolEmbeddings,
            &self.pool_shape,
            &self.pool_embeddings,
        );
        self.trajectories.push(&mut w);
        extra(&mut w);
        let mut header = self.params.header(request_id, self.pool_shape[0] as u32);
        header.kind = RequestKind::Pool.code();
        header.temperature = self.pool.temperature.unwrap_or(0.0);
        header.max_proxies = self.pool.max_proxies;
        finish(header, w)
    }
}

/// The GP request (docs/design.md#gp-request) with owned arrays.
#[derive(Debug, Clone, PartialEq)]
pub struct GpRequest {
    /// `f32[S, d_s]`.
    pub pool_states: OwnedMatrix,
    /// `f32[T, d_c]`.
    pub task_features: OwnedMatrix,
    /// Trajectories of the pool states and their log-likelihoods.
    pub trajectories: TrajectoryArrays,
    /// `(f32[n_D, d_s], u32[n_D])`; `None`: the default pairing; zero rows: explicitly empty.
    pub conditioning: Option<(OwnedMatrix, Vec<u32>)>,
    /// `u32[T]`: demonstrations per task so far.
    pub task_counts: Option<Vec<u32>>,
    /// `n_tasks` is ignored (it is `task_features.rows`), and so is `normalize`.
    pub params: RequestParams,
    /// Importance-weight options.
    pub pool: PoolOptions,
    /// Kernel options.
    pub gp: GpOptions,
}

impl GpRequest {
    /// Header and payload words.
    pub fn encode(&self, request_id: u64) -> (RequestHeader, Vec<u64>) {
        let mut w = SectionWriter::new();
        if let Some(v) = &self.task_counts {
            w.push_u32(FieldId::TaskCounts, &[v.len()], v);
        }
        self.trajectories.push(&mut w);
        let s = &self.pool_states;
        w.push_f32(FieldId::PoolStates, &[s.rows, s.cols], &s.data);
        let f = &self.task_features;
        w.push_f32(FieldId::TaskFeatures, &[f.rows, f.cols], &f.data);
        if let Some((states, tasks)) = &self.conditioning {
            w.push_f32(
                FieldId::ConditioningStates,
                &[states.rows, states.cols],
                &states.data,
            );
            w.push_u32(FieldId::ConditioningTasks, &[tasks.len()], tasks);
        }
        let mut header = self
            .params
            .header(request_id, self.task_features.rows as u32);
        header.kind = RequestKind::Gp.code();
        header.normalize = 0;
        header.temperature = self.pool.temperature.unwrap_or(0.0);
        header.max_proxies = self.pool.max_proxies;
        header.kernel = self.gp.kernel.code();
        header.state_lengthscale = self.gp.state_lengthscale.unwrap_or(0.0);
        header.task_lengthscale = self.gp.task_lengthscale.unwrap_or(0.0);
        finish(header, w)
    }
}

/// How a session fixes its kernel normaliser κ at open.
#[derive(Debug, Clone, PartialEq)]
pub enum SessionKappa {
    /// κ = 1 (`normalize` 0).
    One,
    /// An explicit κ > 0.
    Value(f64),
    /// κ = the mean squared norm of these rows (sent at open, not kept).
    Targets(OwnedMatrix),
}

/// A `session_open` request with owned arrays.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionOpenRequest {
    /// `f32[n_D, d]`: the first rows (zero rows allowed: the shape still fixes d).
    pub conditioning: OwnedMatrix,
    /// How κ is fixed for the session's life.
    pub kappa: SessionKappa,
    /// ρ²; `None`: the selector's default.
    pub noise_var: Option<f64>,
    /// σ_p²; `None`: the selector's default.
    pub prior_var: Option<f64>,
}

fn session_header(request_id: u64, kind: RequestKind, session_id: u64) -> RequestHeader {
    let mut h: RequestHeader = bytemuck::Zeroable::zeroed();
    h.magic = REQUEST_MAGIC;
    h.protocol_version = PROTOCOL_VERSION;
    h.request_id = request_id;
    h.kind = kind.code();
    h.session_id = session_id;
    h
}

impl SessionOpenRequest {
    /// Header and payload words.
    pub fn encode(&self, request_id: u64) -> (RequestHeader, Vec<u64>) {
        let mut w = SectionWriter::new();
        let c = &self.conditioning;
        w.push_f32(FieldId::Conditioning, &[c.rows, c.cols], &c.data);
        let mut header = session_header(request_id, RequestKind::SessionOpen, 0);
        header.noise_var = self.noise_var.unwrap_or(0.0);
        header.prior_var = self.prior_var.unwrap_or(0.0);
        match &self.kappa {
            SessionKappa::One => header.normalize = 0,
            SessionKappa::Value(k) => {
                header.normalize = 1;
                header.kappa = *k;
            }
            SessionKappa::Targets(t) => {
                header.normalize = 1;
                w.push_f32(FieldId::Targets, &[t.rows, t.cols], &t.data);
            }
        }
        finish(header, w)
    }
}

/// A `session_append` of `rows` (`f32[m, d]`) to session `session_id`.
pub fn encode_session_append(
    request_id: u64,
    session_id: u64,
    rows: &OwnedMatrix,
) -> (RequestHeader, Vec<u64>) {
    let mut w = SectionWriter::new();
    w.push_f32(FieldId::Conditioning, &[rows.rows, rows.cols], &rows.data);
    finish(
        session_header(request_id, RequestKind::SessionAppend, session_id),
        w,
    )
}

/// A `session_close` of session `session_id`.
pub fn encode_session_close(request_id: u64, session_id: u64) -> (RequestHeader, Vec<u64>) {
    finish(
        session_header(request_id, RequestKind::SessionClose, session_id),
        SectionWriter::new(),
    )
}
