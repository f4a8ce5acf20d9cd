//! The `#[repr(C)]` structs and codes that cross shared memory.
//!
//! This file is the single source of truth of the layout. The Python client mirrors it with
//! ctypes and a test compares the mirror field by field against `amf-selector wire-layout
//! --json`, which is generated from these definitions (see [`crate::layout`]). iceoryx2 checks
//! only the type name, size and alignment of each header, so a reordered field would otherwise
//! corrupt data silently.
//!
//! A request is a [`RequestHeader`] (the iceoryx2 user header) and a payload of `u64` words
//! (8-byte aligned in shared memory). The header's section table says where each named array
//! lies in the payload: byte offset (a multiple of [`SECTION_ALIGN`]), dtype, shape and byte
//! length. A response is a [`ResponseHeader`] and a payload laid out the same way.

use iceoryx2::prelude::ZeroCopySend;

/// `b"AMFq"` read as a little-endian u32: the first field of every request header.
pub const REQUEST_MAGIC: u32 = u32::from_le_bytes(*b"AMFq");
/// `b"AMFr"` read as a little-endian u32: the first field of every response header.
pub const RESPONSE_MAGIC: u32 = u32::from_le_bytes(*b"AMFr");
/// Bumped on every incompatible change of anything in this file.
pub const PROTOCOL_VERSION: u32 = 3;
/// Capacity of a header's section table.
pub const MAX_SECTIONS: usize = 16;
/// Every section starts at a multiple of this many bytes from the payload start.
pub const SECTION_ALIGN: u64 = 64;
/// Capacity of the response's UTF-8 message (NUL padded).
pub const MESSAGE_CAPACITY: usize = 256;
/// Maximum number of dimensions of a section.
pub const MAX_NDIM: usize = 3;

/// Where one named array lies in the payload.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[type_name("amf::SectionEntry")]
#[repr(C)]
pub struct SectionEntry {
    /// A [`FieldId`] code.
    pub field: u32,
    /// A [`DType`] code.
    pub dtype: u32,
    /// Number of dimensions used in `shape` (0 = scalar, up to [`MAX_NDIM`]).
    pub ndim: u32,
    /// Zero (keeps `shape` 8-byte aligned).
    pub reserved: u32,
    /// Extent of each dimension; unused dimensions are 0.
    pub shape: [u64; MAX_NDIM],
    /// Byte offset from the payload start, a multiple of [`SECTION_ALIGN`].
    pub offset: u64,
    /// Byte length; must equal the product of `shape` times the dtype's size.
    pub nbytes: u64,
}

/// The iceoryx2 user header of a request.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[type_name("amf::RequestHeader")]
#[repr(C)]
pub struct RequestHeader {
    /// [`REQUEST_MAGIC`].
    pub magic: u32,
    /// [`PROTOCOL_VERSION`] of the client.
    pub protocol_version: u32,
    /// Chosen by the client, echoed in the response.
    pub request_id: u64,
    /// A [`RequestKind`] code.
    pub kind: u32,
    /// An [`crate::view::Objective`] code.
    pub objective: u32,
    /// Demonstration noise ρ²; 0 selects the configured default.
    pub noise_var: f64,
    /// Prior variance σ_p²; 0 selects the configured default.
    pub prior_var: f64,
    /// Seed of randomised objectives.
    pub seed: u64,
    /// Importance-weight temperature τ (pool requests); 0 selects 1.
    pub temperature: f64,
    /// Number of picks B; 0 selects 1.
    pub batch_size: u32,
    /// Number of tasks T.
    pub n_tasks: u32,
    /// 1: normalise the kernel by the mean squared target norm; 0: do not.
    pub normalize: u32,
    /// Proxies kept per task (pool requests); 0 keeps all.
    pub max_proxies: u32,
    /// Number of used entries of `sections`.
    pub n_sections: u32,
    /// A [`crate::view::Kernel`] code (GP requests; rbf 0, matern52 1).
    pub kernel: u32,
    /// State lengthscale ℓ_s of the GP kernel; 0 selects
    /// [`crate::view::DEFAULT_STATE_LENGTHSCALE`].
    pub state_lengthscale: f64,
    /// Task lengthscale ℓ_c of the GP kernel; 0 selects
    /// [`crate::view::DEFAULT_TASK_LENGTHSCALE`].
    pub task_lengthscale: f64,
    /// Bytes of the payload the client filled (at most the loaned slice's bytes).
    pub payload_bytes: u64,
    /// The session a `session_append`, `session_rank` or `session_close` is about (the id the
    /// answer to `session_open` carried); 0 for every other kind.
    pub session_id: u64,
    /// `session_open`: an explicit kernel normaliser κ > 0 (0: none; κ then comes from the
    /// `targets` given at open, or is 1 with `normalize` 0). Ignored by every other kind.
    pub kappa: f64,
    /// The sharded ranking a `shard_step` or `shard_close` continues (the id the answer to
    /// `shard_open` or `shard_pool_open` carried); 0 for every other kind.
    pub ranking_id: u64,
    /// Precision of the cross products of the ranking kinds (`rank`, `pool`, `gp`,
    /// `session_rank`, `shard_open`, `shard_pool_open`): 0 lets the selector choose (f32 for
    /// large requests), 1 is f32, 2 is f64 (scores to ~1e-12 instead of ~1e-5 relative).
    pub precision: u32,
    /// Zero (keeps `sections` 8-byte aligned).
    pub reserved: u32,
    /// Where each named array lies in the payload (`n_sections` used).
    pub sections: [SectionEntry; MAX_SECTIONS],
}

/// The iceoryx2 user header of a response.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[type_name("amf::ResponseHeader")]
#[repr(C)]
pub struct ResponseHeader {
    /// [`RESPONSE_MAGIC`].
    pub magic: u32,
    /// [`PROTOCOL_VERSION`] of the selector.
    pub protocol_version: u32,
    /// The request's `request_id`.
    pub request_id: u64,
    /// An [`ErrorCode`] code; 0 is success.
    pub status: u32,
    /// The [`FieldId`] an error is about (0 if none).
    pub error_field: u32,
    /// A [`crate::outcome::ComputeMode`] code.
    pub mode: u32,
    /// Number of used entries of `sections`.
    pub n_sections: u32,
    /// Seconds spent validating the request.
    pub decode_seconds: f64,
    /// Seconds spent in the engine.
    pub compute_seconds: f64,
    /// Seconds spent writing the response.
    pub encode_seconds: f64,
    /// Bytes of the payload the selector filled.
    pub payload_bytes: u64,
    /// The session the request was about: the new id in the answer to `session_open`, the
    /// request's id for the other session kinds, 0 otherwise.
    pub session_id: u64,
    /// The sharded ranking the request was about: the new id in the answer to `shard_open` and
    /// `shard_pool_open`, the request's id for `shard_step` and `shard_close`, 0 otherwise.
    pub ranking_id: u64,
    /// UTF-8 error message, NUL padded.
    pub message: [u8; MESSAGE_CAPACITY],
    /// Where each named array lies in the payload (`n_sections` used).
    pub sections: [SectionEntry; MAX_SECTIONS],
}

/// Element type of a section.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DType {
    /// 32-bit float.
    F32,
    /// 32-bit unsigned integer.
    U32,
    /// 64-bit float.
    F64,
}

impl DType {
    /// Every dtype.
    pub const ALL: [DType; 3] = [DType::F32, DType::U32, DType::F64];
    /// The wire code (`SectionEntry::dtype`).
    pub fn code(self) -> u32 {
        match self {
            DType::F32 => 1,
            DType::U32 => 2,
            DType::F64 => 3,
        }
    }
    /// The dtype with wire code `code`, if any.
    pub fn from_code(code: u32) -> Option<Self> {
        Self::ALL.into_iter().find(|d| d.code() == code)
    }
    /// Bytes per element.
    pub fn size(self) -> u64 {
        match self {
            DType::F32 | DType::U32 => 4,
            DType::F64 => 8,
        }
    }
    /// The name used in errors and the wire-layout export.
    pub fn name(self) -> &'static str {
        match self {
            DType::F32 => "f32",
            DType::U32 => "u32",
            DType::F64 => "f64",
        }
    }
}

/// What a request asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RequestKind {
    /// The generic request (docs/design.md#the-rank-request).
    Rank,
    /// Checks the envelope and the section table, does no math and answers with an empty
    /// success: a health check, and the probe of the transport benchmark.
    Ping,
    /// The pool request (docs/design.md#pool-request): embeddings of a pool of trajectories
    /// re-paired with every task; the selector computes the importance weights and reduces it
    /// to a `rank`.
    Pool,
    /// The GP request (docs/design.md#gp-request): raw pool states and task features with an
    /// explicit product kernel (AMF-GP).
    Gp,
    /// Opens a stateful session: `conditioning` rows (possibly `[0, d]`, which fixes d),
    /// `noise_var`, `prior_var` and the kernel normaliser κ, fixed for the session's life
    /// (`kappa`, or the mean squared norm of `targets`, or 1 with `normalize` 0). The answer
    /// carries the new `session_id`.
    SessionOpen,
    /// Appends `conditioning` rows to session `session_id` (an incremental update of its
    /// posterior).
    SessionAppend,
    /// A `rank` body without `conditioning`, ranked against session `session_id`'s posterior
    /// (which it does not change).
    SessionRank,
    /// Closes session `session_id` and frees its memory.
    SessionClose,
    /// Opens one shard of a sharded ranking (docs/sharded.md): a `rank` body whose `targets`
    /// are this host's share of the target rows (possibly none), with the candidates and the
    /// conditioning of the whole ranking, and `shard_index` (this shard's index, the number of
    /// shards). The selector keeps the request's shared memory until the ranking ends; the
    /// answer carries the new `ranking_id` and the first partial sums to reduce.
    ShardOpen,
    /// Opens one shard of a sharded pool ranking: a `pool` body whose trajectories are this
    /// host's (possibly none), and `shard_index`.
    ShardPoolOpen,
    /// Continues sharded ranking `ranking_id` with the reductions over every shard of the
    /// partials of the previous answer (`shard_step` says which step it answers).
    ShardStep,
    /// Ends sharded ranking `ranking_id` before its last step and frees it.
    ShardClose,
}

impl RequestKind {
    /// Every kind.
    pub const ALL: [RequestKind; 12] = [
        RequestKind::Rank,
        RequestKind::Ping,
        RequestKind::Pool,
        RequestKind::Gp,
        RequestKind::SessionOpen,
        RequestKind::SessionAppend,
        RequestKind::SessionRank,
        RequestKind::SessionClose,
        RequestKind::ShardOpen,
        RequestKind::ShardPoolOpen,
        RequestKind::ShardStep,
        RequestKind::ShardClose,
    ];
    /// The wire code (header field `kind`).
    pub fn code(self) -> u32 {
        match self {
            RequestKind::Rank => 1,
            RequestKind::Ping => 2,
            RequestKind::Pool => 3,
            RequestKind::Gp => 4,
            RequestKind::SessionOpen => 5,
            RequestKind::SessionAppend => 6,
            RequestKind::SessionRank => 7,
            RequestKind::SessionClose => 8,
            RequestKind::ShardOpen => 9,
            RequestKind::ShardPoolOpen => 10,
            RequestKind::ShardStep => 11,
            RequestKind::ShardClose => 12,
        }
    }
    /// The kind with wire code `code`, if any.
    pub fn from_code(code: u32) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.code() == code)
    }
    /// The lowercase name used in npz files (`kind`) and errors.
    pub fn name(self) -> &'static str {
        match self {
            RequestKind::Rank => "rank",
            RequestKind::Ping => "ping",
            RequestKind::Pool => "pool",
            RequestKind::Gp => "gp",
            RequestKind::SessionOpen => "session_open",
            RequestKind::SessionAppend => "session_append",
            RequestKind::SessionRank => "session_rank",
            RequestKind::SessionClose => "session_close",
            RequestKind::ShardOpen => "shard_open",
            RequestKind::ShardPoolOpen => "shard_pool_open",
            RequestKind::ShardStep => "shard_step",
            RequestKind::ShardClose => "shard_close",
        }
    }
    /// Whether this kind is about a stateful session.
    pub fn is_session(self) -> bool {
        matches!(
            self,
            RequestKind::SessionOpen
                | RequestKind::SessionAppend
                | RequestKind::SessionRank
                | RequestKind::SessionClose
        )
    }
    /// Whether this kind is about a sharded ranking.
    pub fn is_shard(self) -> bool {
        matches!(
            self,
            RequestKind::ShardOpen
                | RequestKind::ShardPoolOpen
                | RequestKind::ShardStep
                | RequestKind::ShardClose
        )
    }
    /// The kind called `name`, if any.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.name() == name)
    }
}

macro_rules! field_ids {
    ($($variant:ident = $code:literal, $name:literal;)*) => {
        /// The named arrays and parameters of the wire contract (docs/design.md#3-wire-contract).
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        pub enum FieldId { $(#[doc = concat!("`", $name, "`.")] $variant,)* }

        impl FieldId {
            /// Every field.
            pub const ALL: &'static [FieldId] = &[$(FieldId::$variant,)*];
            /// The wire code (`SectionEntry::field`, `ResponseHeader::error_field`).
            pub fn code(self) -> u32 { match self { $(FieldId::$variant => $code,)* } }
            /// The field with wire code `code`, if any.
            pub fn from_code(code: u32) -> Option<Self> {
                match code { $($code => Some(FieldId::$variant),)* _ => None }
            }
            /// The field's name: npz key, Python keyword and JSON name.
            pub fn name(self) -> &'static str { match self { $(FieldId::$variant => $name,)* } }
            /// The field called `name`, if any.
            pub fn from_name(name: &str) -> Option<Self> {
                match name { $($name => Some(FieldId::$variant),)* _ => None }
            }
        }
    };
}

field_ids! {
    // Request arrays.
    Conditioning = 1, "conditioning";
    Targets = 2, "targets";
    TargetWeights = 3, "target_weights";
    TargetTasks = 4, "target_tasks";
    Candidates = 5, "candidates";
    CandidateBlock = 6, "candidate_block";
    BlockTask = 7, "block_task";
    BlockWeight = 8, "block_weight";
    TaskCounts = 9, "task_counts";
    // Request arrays of pool and GP requests.
    PoolEmbeddings = 10, "pool_embeddings";
    PoolTraj = 11, "pool_traj";
    TrajTask = 12, "traj_task";
    TrajLoglik = 13, "traj_loglik";
    TaskWeights = 14, "task_weights";
    PoolStates = 15, "pool_states";
    TaskFeatures = 16, "task_features";
    ConditioningStates = 17, "conditioning_states";
    ConditioningTasks = 18, "conditioning_tasks";
    // Request arrays of the sharded kinds (docs/sharded.md).
    ShardIndex = 19, "shard_index";
    ShardStep = 20, "shard_step";
    ReducedSum = 21, "reduced_sum";
    ReducedMax = 22, "reduced_max";
    GatheredValues = 23, "gathered_values";
    GatheredValueCounts = 24, "gathered_value_counts";
    GatheredRows = 25, "gathered_rows";
    GatheredRowCounts = 26, "gathered_row_counts";
    // Response arrays.
    RankingTask = 32, "ranking_task";
    RankingScore = 33, "ranking_score";
    Picks = 34, "picks";
    DiagMeanVariance = 35, "diag_mean_variance";
    DiagEffectiveSampleSize = 36, "diag_effective_sample_size";
    DiagTargetCount = 37, "diag_target_count";
    KernelResidual = 38, "kernel_residual";
    FeatureRank = 39, "feature_rank";
    // Response arrays of sampled rankings (mode 1).
    ScoreStderr = 40, "score_stderr";
    SampledTargets = 41, "sampled_targets";
    TotalTargets = 42, "total_targets";
    TopPickConfidence = 43, "top_pick_confidence";
    // Response scalars of the session kinds.
    SessionKappa = 44, "session_kappa";
    SessionRows = 45, "session_rows";
    SessionBytes = 46, "session_bytes";
    // Response scalars of every ranking: where and how it was computed (protocol v3).
    ComputeDevice = 47, "compute_device";
    CrossPrecision = 48, "cross_precision";
    DeviceFallback = 49, "device_fallback";
    // Response arrays of the sharded kinds: what the next `shard_step` answers and the
    // partials each shard contributes to it.
    ShardNextStep = 50, "shard_next_step";
    PartialSum = 51, "partial_sum";
    PartialMax = 52, "partial_max";
    PartialValues = 53, "partial_values";
    PartialRows = 54, "partial_rows";
    // Header fields and parameters, named by errors.
    Header = 64, "header";
    Payload = 65, "payload";
    Kind = 66, "kind";
    ObjectiveParam = 67, "objective";
    NoiseVar = 68, "noise_var";
    PriorVar = 69, "prior_var";
    Normalize = 70, "normalize";
    BatchSize = 71, "batch_size";
    Seed = 72, "seed";
    NTasks = 73, "n_tasks";
    Temperature = 74, "temperature";
    MaxProxies = 75, "max_proxies";
    KernelParam = 76, "kernel";
    StateLengthscale = 77, "state_lengthscale";
    TaskLengthscale = 78, "task_lengthscale";
    SessionId = 79, "session_id";
    Kappa = 80, "kappa";
    RankingId = 81, "ranking_id";
    Precision = 82, "precision";
}

macro_rules! error_codes {
    ($($variant:ident = $code:literal, $name:literal, $doc:literal;)*) => {
        /// Status of a response. Every error names a field and, where one applies, the limit.
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        pub enum ErrorCode { $(#[doc = $doc] $variant,)* }

        impl ErrorCode {
            /// Every code.
            pub const ALL: &'static [ErrorCode] = &[$(ErrorCode::$variant,)*];
            /// The wire code (`ResponseHeader::status`).
            pub fn code(self) -> u32 { match self { $(ErrorCode::$variant => $code,)* } }
            /// The error code with wire code `code`, if any.
            pub fn from_code(code: u32) -> Option<Self> {
                match code { $($code => Some(ErrorCode::$variant),)* _ => None }
            }
            /// The lowercase name used in errors and by the Python client.
            pub fn name(self) -> &'static str { match self { $(ErrorCode::$variant => $name,)* } }
            /// What the code means, in one sentence.
            pub fn description(self) -> &'static str { match self { $(ErrorCode::$variant => $doc,)* } }
        }
    };
}

error_codes! {
    Ok = 0, "ok", "success";
    BadMagic = 1, "bad_magic", "the header does not start with the protocol's magic number";
    VersionMismatch = 2, "version_mismatch", "client and selector speak different protocol versions";
    BadParameter = 3, "bad_parameter", "a scalar parameter is out of range or unknown";
    BadSection = 4, "bad_section", "a section's offset, length or alignment is inconsistent with the payload";
    MissingField = 5, "missing_field", "a required array is absent";
    DuplicateField = 6, "duplicate_field", "an array appears twice in the section table";
    BadDtype = 7, "bad_dtype", "an array has the wrong element type";
    BadShape = 8, "bad_shape", "an array's dimensions disagree with the contract or with each other";
    NonFinite = 9, "non_finite", "an array holds NaN or Inf";
    NegativeValue = 10, "negative_value", "a weight or variance is negative";
    OutOfRange = 11, "out_of_range", "an id or index is out of range";
    LimitExceeded = 12, "limit_exceeded", "the request exceeds a configured limit";
    Unsupported = 13, "unsupported", "the request kind or option is not supported by this selector";
    Numerical = 14, "numerical", "the posterior could not be computed stably";
    Internal = 15, "internal", "the selector failed internally; the request was not answered with a result";
    UnknownSession = 16, "unknown_session", "the session is not open on this selector: closed, expired, dropped with its client, or lost when the selector restarted";
    NotSessionOwner = 17, "not_session_owner", "the session belongs to another client";
    UnknownRanking = 18, "unknown_ranking", "the sharded ranking is not open on this selector: finished, closed, failed, expired, dropped with its client, or lost when the selector restarted";
    NotRankingOwner = 19, "not_ranking_owner", "the sharded ranking belongs to another client";
    OutOfSequence = 20, "out_of_sequence", "a shard_step answers another step than the one the sharded ranking is at (a step repeated, skipped or sent to the wrong selector)";
}

// iceoryx2 initialises user headers with `Default` when it loans a sample.
impl Default for RequestHeader {
    fn default() -> Self {
        bytemuck::Zeroable::zeroed()
    }
}

impl Default for ResponseHeader {
    fn default() -> Self {
        bytemuck::Zeroable::zeroed()
    }
}

impl Default for SectionEntry {
    fn default() -> Self {
        Self::zeroed()
    }
}
