//! The greedy steps on an NVIDIA GPU: the same quantities as the CPU phases, in the
//! representation that suits a GPU.
//!
//! The CPU keeps the posterior as a Cholesky factor and applies P⁻¹ by triangular solves and
//! rank-m updates, which are latency-bound on a GPU. Here the posterior covariance of the
//! weights, C = P⁻¹ (d × d, f64), is held explicitly, so that everything is a GEMM:
//!
//! * build C once: from the conditioning rows (weight route, n_D ≥ d: P = I + Ψ_OᵀΨ_O/ρ²,
//!   Cholesky and inverse by cuSOLVER; function route, n_D < d: C = I − ZZᵀ with
//!   Z = Ψ_Oᵀ L_K⁻ᵀ, L_K the Cholesky factor of Ψ_OΨ_Oᵀ + ρ²I), or from a session's factor;
//! * target variances v_a = ψ_aᵀCψ_a: one f64 GEMM per chunk of targets;
//! * per step: U = CΨ_R (f64 GEMM), the block Grams M_b = Ψ_bᵀU_b + ρ²I, their Cholesky
//!   factors and V_b = U_b L_b⁻ᵀ (a kernel per block), Ŵ = s·V rounded to f32; the cross
//!   products E = Φ_Tᵀ Ŵ (one f32 or TF32 GEMM per chunk of targets) and the per-block
//!   reduction red_ab = Σ_{c∈b} E_ac², gain = ω_a·½ln(1 + red/(v − red + ρ²)) (or red for
//!   `vtl`) summed per block in a fixed order;
//! * per pick of block b: v_a ← v_a − ‖Ŵ_bᵀφ_a‖² (a narrow GEMM), and C ← C − V_bV_bᵀ, which
//!   is Woodbury's identity for observing Ψ_b: C − CΨ_b M_b⁻¹ Ψ_bᵀC.
//!
//! Numerically C is bounded (0 ⪯ C ⪯ I), so forming it explicitly costs an absolute error of
//! about ε·κ(L) on entries of size at most 1, and each downdate ε more: the reference tests
//! (`gpu_*` in selector/tests/engine_reference.rs, run on the device by scripts/gpu_test.sh)
//! bound the score error against an independent f64
//! reference on random and adversarial requests, as for the CPU.
//!
//! Copies: the request's rows are uploaded on a copy stream in chunks (directly from the
//! registered shared memory where the service registered it, see `crate::cuda::host`) while
//! the compute stream builds C and computes the first chunks' variances.

use amf_bridge::outcome::CrossPrecision;
use amf_bridge::view::Objective;

use crate::cuda::{self, BlockTable, DevBuf, GemmMath, Gpu, GpuError, Mark, Op, Operand, Output};
use crate::engine::cross::TargetGain;
use crate::engine::cross::TaskSplit;
use crate::engine::dense::ColMat;
use crate::engine::error::EngineError;
use crate::engine::gains::StepGains;
use crate::engine::greedy::{self, Selection, Steps};
use crate::engine::options::GpuPrecision;
use crate::engine::plan::Precision;
use crate::engine::posterior::Posterior;
use crate::engine::problem::Problem;
use crate::engine::profile::{PhaseStat, Profile};
use crate::engine::session::SessionPosterior;

/// Device memory the CUDA context and cuBLAS keep for themselves, left free.
pub(crate) const RESERVE_BYTES: u64 = 256 << 20;
/// Most device memory for one cross-product chunk E (targets × panel columns).
const MAX_CROSS_BYTES: u64 = 1 << 30;
/// Most device memory for the f64 staging of the variance pass (two d × chunk buffers).
const VARIANCE_STAGING_BYTES: usize = 256 << 20;
/// Target rows per cross-product chunk are a multiple of this (the gain kernel's tile).
const ROW_QUANTUM: usize = 256;

/// How the GPU computes the cross products.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum CrossMath {
    F32,
    Tf32,
    F64,
}

impl CrossMath {
    fn of(precision: Precision, gpu: GpuPrecision) -> Self {
        match (precision, gpu) {
            (Precision::F64, _) => CrossMath::F64,
            (Precision::F32, GpuPrecision::F32) => CrossMath::F32,
            (Precision::F32, GpuPrecision::Tf32) => CrossMath::Tf32,
        }
    }

    fn elem_bytes(self) -> usize {
        match self {
            CrossMath::F64 => 8,
            _ => 4,
        }
    }

    pub(super) fn report(self) -> CrossPrecision {
        match self {
            CrossMath::F32 => CrossPrecision::F32,
            CrossMath::Tf32 => CrossPrecision::Tf32,
            CrossMath::F64 => CrossPrecision::F64,
        }
    }

    fn gemm(self) -> GemmMath {
        match self {
            CrossMath::Tf32 => GemmMath::Tf32,
            _ => GemmMath::F32,
        }
    }
}

/// What the steps compute per block.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Strategy {
    PerTarget(TargetGain),
    Uncertainty,
}

/// Whether the GPU backend implements `objective` the way `p` plans it.
pub(crate) fn supports(p: &Problem<'_>, objective: Objective) -> bool {
    match objective {
        Objective::Amf | Objective::Uncertainty => true,
        Objective::Vtl => !p.vtl_moment,
        Objective::Uniform | Objective::Rebalance => false,
    }
}

/// The precision a GPU ranking of `p` reports.
pub(crate) fn precision_of(
    p: &Problem<'_>,
    objective: Objective,
    gpu: GpuPrecision,
) -> CrossPrecision {
    match objective {
        Objective::Uncertainty => CrossPrecision::None,
        _ => CrossMath::of(p.precision, gpu).report(),
    }
}

/// Device memory a ranking needs besides the cross-product chunk, and the smallest chunk.
pub(crate) struct MemoryPlan {
    pub fixed_bytes: u64,
    pub min_cross_bytes: u64,
}

/// Sizes of the device buffers (see the module documentation for what each holds).
pub(crate) fn memory_plan(
    p: &Problem<'_>,
    objective: Objective,
    want_variances: bool,
    gpu: GpuPrecision,
) -> MemoryPlan {
    let (n, r, d, nd) = (
        p.targets.rows as u64,
        p.req.candidates.rows as u64,
        p.dim as u64,
        p.req.conditioning.rows as u64,
    );
    let per_target = objective != Objective::Uncertainty;
    let math = CrossMath::of(p.precision, gpu);
    let targets = per_target || want_variances;
    let grams: u64 = p.blocks.iter().map(|b| (b.len() * b.len()) as u64).sum();
    let max_block = p.blocks.iter().map(|b| b.len()).max().unwrap_or(0) as u64;
    let mut fixed = r * d * (4 + 8 + 8) + d * d * 8 * 2 + grams * 8 + 64 * p.blocks.len() as u64;
    if per_target && math != CrossMath::F64 {
        fixed += r * d * 4;
    }
    if targets {
        let chunk = variance_chunk(p.dim, p.targets.rows) as u64;
        fixed += n * d * 4 + 16 * n + 2 * d * chunk * 8;
    }
    fixed += nd * d * 12 + if nd < d { nd * nd * 8 } else { 0 };
    let quantum = ROW_QUANTUM as u64;
    let staging = if math == CrossMath::F64 {
        d * quantum * 8
    } else {
        0
    };
    MemoryPlan {
        fixed_bytes: fixed + staging,
        min_cross_bytes: if per_target {
            quantum * max_block.max(1) * math.elem_bytes() as u64
        } else {
            0
        },
    }
}

/// Target rows per chunk of the variance pass: two d × chunk f64 buffers within
/// `VARIANCE_STAGING_BYTES`.
fn variance_chunk(d: usize, n: usize) -> usize {
    (VARIANCE_STAGING_BYTES / (16 * d.max(1)))
        .max(ROW_QUANTUM)
        .min(n.max(1))
}

/// The greedy selection on the GPU, from the request's conditioning rows or `session`'s
/// posterior. `cross_bytes` is the memory granted to one cross-product chunk.
#[allow(clippy::too_many_arguments)]
pub(crate) fn greedy_on(
    gpu: &Gpu,
    p: &Problem<'_>,
    objective: Objective,
    session: Option<&SessionPosterior>,
    want_variances: bool,
    precision: GpuPrecision,
    cross_bytes: u64,
    profile: &mut Profile,
) -> Result<Selection, GpuError> {
    let result = cuda::guard(|| {
        gpu.bind()?;
        let mut steps = GpuSteps::new(
            gpu,
            p,
            objective,
            session,
            want_variances,
            precision,
            cross_bytes,
        )?;
        let variances = if want_variances {
            let v = steps
                .variances
                .as_ref()
                .ok_or_else(|| GpuError::call("target variances", "not computed"))?;
            Some(gpu.download(v, p.targets.rows)?)
        } else {
            None
        };
        let selection = if p.ranked_tasks().is_empty() {
            Ok(Selection {
                ranking: Vec::new(),
                picks: Vec::new(),
                target_variances: variances,
            })
        } else {
            greedy::run(p, &mut steps, variances, None, profile)
        };
        gpu.finish()?;
        steps.timer.flush(profile)?;
        match (selection, steps.failure.take()) {
            (_, Some(e)) => Err(e),
            (Ok(s), None) => Ok(s),
            (Err(e), None) => Err(GpuError::call("greedy", e.message)),
        }
    });
    result.inspect_err(|_| {
        // Drain what was queued so that nothing still runs on buffers being freed.
        let _ = gpu.finish();
    })
}

/// The phases the timer attributes GPU time to.
#[derive(Debug, Clone, Copy)]
enum Phase {
    Upload,
    Conditioning,
    Variances,
    Transform,
    Cross,
    Reduce,
    VarianceUpdate,
    PosteriorUpdate,
}

fn phase_stat(profile: &mut Profile, phase: Phase) -> &mut PhaseStat {
    let ph = &mut profile.phases;
    match phase {
        Phase::Upload => &mut ph.host_to_device,
        Phase::Conditioning => &mut ph.conditioning,
        Phase::Variances => &mut ph.target_variances,
        Phase::Transform => &mut ph.candidate_transform,
        Phase::Cross => &mut ph.cross_gemm,
        Phase::Reduce => &mut ph.gain_reduction,
        Phase::VarianceUpdate => &mut ph.variance_update,
        Phase::PosteriorUpdate => &mut ph.posterior_update,
    }
}

/// GPU time per phase, from event pairs read once the work is done.
#[derive(Default)]
struct Timer {
    spans: Vec<(Phase, Mark, Mark, f64)>,
}

impl Timer {
    fn span(&mut self, phase: Phase, start: Mark, end: Mark, flops: f64) {
        self.spans.push((phase, start, end, flops));
    }

    /// Adds every span to `profile` (after [`Gpu::finish`]).
    fn flush(&mut self, profile: &mut Profile) -> Result<(), GpuError> {
        for (phase, start, end, flops) in self.spans.drain(..) {
            let stat = phase_stat(profile, phase);
            stat.seconds += cuda::elapsed(&start, &end)?;
            stat.flops += flops;
        }
        Ok(())
    }
}

/// The device state of one GPU ranking (see the module documentation).
struct GpuSteps<'g, 'p, 'a> {
    gpu: &'g Gpu,
    p: &'p Problem<'a>,
    strategy: Strategy,
    math: CrossMath,
    table: BlockTable,
    /// Φ_T (d × N, f32, the request's rows) when the targets are needed.
    targets: Option<DevBuf<f32>>,
    /// Ψ_R = s·Φ_R (d × R, f64).
    x: DevBuf<f64>,
    /// C = P⁻¹ (d × d, f64, both triangles).
    cov: DevBuf<f64>,
    /// C is exactly I (nothing observed yet).
    identity: bool,
    /// U = CΨ_R, then V_b = U_b L_b⁻ᵀ in place (d × R, f64).
    u: DevBuf<f64>,
    /// Ŵ = s·V in f32 (d × R), for f32 and TF32 cross products.
    w: Option<DevBuf<f32>>,
    grams: DevBuf<f64>,
    own: DevBuf<f64>,
    fail: DevBuf<i32>,
    /// v_a of every target (device), and ω.
    variances: Option<DevBuf<f64>>,
    omega: Option<DevBuf<f64>>,
    /// The cross-product chunk E, its rows and the block panels it is cut into.
    cross: Option<CrossBuffers>,
    timer: Timer,
    /// The first GPU error of a step (the `Steps` interface carries engine errors only).
    failure: Option<GpuError>,
}

struct CrossBuffers {
    e32: Option<DevBuf<f32>>,
    e64: Option<DevBuf<f64>>,
    /// d × rows f64 staging of the targets for f64 products.
    staging: Option<DevBuf<f64>>,
    rows: usize,
    panels: Vec<std::ops::Range<usize>>,
    partial: DevBuf<f64>,
}

impl<'g, 'p, 'a> GpuSteps<'g, 'p, 'a> {
    #[allow(clippy::too_many_arguments)]
    fn new(
        gpu: &'g Gpu,
        p: &'p Problem<'a>,
        objective: Objective,
        session: Option<&SessionPosterior>,
        want_variances: bool,
        precision: GpuPrecision,
        cross_bytes: u64,
    ) -> Result<Self, GpuError> {
        let strategy = match objective {
            Objective::Vtl => Strategy::PerTarget(TargetGain::Vtl),
            Objective::Uncertainty => Strategy::Uncertainty,
            _ => Strategy::PerTarget(TargetGain::Amf),
        };
        let math = CrossMath::of(p.precision, precision);
        let (n, r, d) = (p.targets.rows, p.req.candidates.rows, p.dim);
        let per_target = matches!(strategy, Strategy::PerTarget(_));
        let need_targets = per_target || want_variances;
        let mut timer = Timer::default();

        // Uploads first (copy stream), so that they overlap with building C.
        let copy_start = gpu.mark_copy()?;
        let mut cond_raw = None;
        let mut cond_upload = None;
        if session.is_none() && p.req.conditioning.rows > 0 {
            let mut buf = gpu.alloc::<f32>(p.req.conditioning.data.len())?;
            cond_upload = Some(gpu.upload(p.req.conditioning.data, &mut buf, 0)?);
            cond_raw = Some(buf);
        }
        let mut cand_raw = gpu.alloc::<f32>(r * d)?;
        let cand_upload = gpu.upload(p.req.candidates.data, &mut cand_raw, 0)?;
        let chunk = variance_chunk(d, n);
        let mut target_uploads = Vec::new();
        let targets = if need_targets {
            let mut buf = gpu.alloc::<f32>(n * d)?;
            for start in (0..n).step_by(chunk) {
                let rows = chunk.min(n - start);
                let src = &p.targets.data[start * d..(start + rows) * d];
                target_uploads.push(gpu.upload(src, &mut buf, start * d)?);
            }
            Some(buf)
        } else {
            None
        };
        let copy_end = gpu.mark_copy()?;
        timer.span(Phase::Upload, copy_start, copy_end, 0.0);

        let starts: Vec<usize> = p
            .blocks
            .iter()
            .map(|b| b.start)
            .chain(std::iter::once(r))
            .collect();
        let table = gpu.block_table(&starts)?;
        let k = p.blocks.len();
        let mut steps = Self {
            gpu,
            p,
            strategy,
            math,
            grams: gpu.alloc::<f64>(table.gram_len())?,
            table,
            targets,
            x: gpu.alloc::<f64>(r * d)?,
            cov: gpu.alloc::<f64>(d * d)?,
            identity: true,
            u: gpu.alloc::<f64>(r * d)?,
            w: if per_target && math != CrossMath::F64 {
                Some(gpu.alloc::<f32>(r * d)?)
            } else {
                None
            },
            own: gpu.zeros::<f64>(k)?,
            fail: gpu.zeros::<i32>(k)?,
            variances: None,
            omega: None,
            cross: None,
            timer,
            failure: None,
        };
        let started = gpu.mark()?;
        let flops = steps.build_covariance(session, cond_raw, cond_upload.as_ref())?;
        let built = gpu.mark()?;
        steps.timer.span(Phase::Conditioning, started, built, flops);

        gpu.wait(&cand_upload)?;
        let cand_view = cand_raw.slice(..r * d);
        let mut x_view = steps.x.slice_mut(..r * d);
        gpu.widen_scaled(&cand_view, &mut x_view, r * d, p.scale)?;
        drop(cand_raw);

        if need_targets {
            steps.target_variances(chunk, &target_uploads)?;
        }
        if per_target {
            steps.cross = Some(steps.cross_buffers(cross_bytes)?);
        }
        Ok(steps)
    }

    /// Builds C; returns its flops.
    fn build_covariance(
        &mut self,
        session: Option<&SessionPosterior>,
        cond_raw: Option<DevBuf<f32>>,
        cond_upload: Option<&cuda::Upload>,
    ) -> Result<f64, GpuError> {
        let gpu = self.gpu;
        let d = self.p.dim;
        let noise = self.p.noise;
        gpu.scaled_identity(&mut self.cov, d, 1.0)?;
        if let Some(session) = session {
            return self.covariance_from_posterior(session.posterior());
        }
        let (Some(raw), Some(upload)) = (cond_raw, cond_upload) else {
            return Ok(0.0);
        };
        let nd = self.p.req.conditioning.rows;
        gpu.wait(upload)?;
        let mut psi = gpu.alloc::<f64>(nd * d)?;
        {
            let raw_view = raw.slice(..nd * d);
            let mut psi_view = psi.slice_mut(..nd * d);
            gpu.widen_scaled(&raw_view, &mut psi_view, nd * d, self.p.scale)?;
        }
        drop(raw);
        self.identity = false;
        let (n64, d64) = (nd as f64, d as f64);
        if nd >= d {
            // Weight route: P = I + ΨΨᵀ/ρ² (lower), factor, invert.
            gpu.blas.dsyrk_lower(
                Op::N,
                d,
                nd,
                1.0 / noise,
                Operand {
                    buf: &psi,
                    offset: 0,
                    ld: d,
                },
                1.0,
                Output {
                    buf: &mut self.cov,
                    offset: 0,
                    ld: d,
                },
            )?;
            factor_or_fail(
                gpu.solver.factor(
                    d,
                    Output {
                        buf: &mut self.cov,
                        offset: 0,
                        ld: d,
                    },
                )?,
                "precision P",
                d,
            )?;
            gpu.solver.invert_factored(
                d,
                Output {
                    buf: &mut self.cov,
                    offset: 0,
                    ld: d,
                },
            )?;
            gpu.mirror_lower(&mut self.cov, d)?;
            Ok(n64 * d64 * d64 + d64 * d64 * d64)
        } else {
            // Function route: K = ΨᵀΨ + ρ²I, Z = Ψ L_K⁻ᵀ, C = I − ZZᵀ.
            let mut kmat = gpu.alloc::<f64>(nd * nd)?;
            gpu.scaled_identity(&mut kmat, nd, noise)?;
            gpu.blas.dsyrk_lower(
                Op::T,
                nd,
                d,
                1.0,
                Operand {
                    buf: &psi,
                    offset: 0,
                    ld: d,
                },
                1.0,
                Output {
                    buf: &mut kmat,
                    offset: 0,
                    ld: nd,
                },
            )?;
            factor_or_fail(
                gpu.solver.factor(
                    nd,
                    Output {
                        buf: &mut kmat,
                        offset: 0,
                        ld: nd,
                    },
                )?,
                "kernel matrix K + ρ²I",
                nd,
            )?;
            self.downdate_by_whitened(&mut psi, &kmat, nd)?;
            Ok(2.0 * n64 * n64 * d64 + n64 * n64 * n64 / 3.0 + n64 * d64 * d64)
        }
    }

    /// C ← C − Z Zᵀ with Z = Ψ L⁻ᵀ (Ψ d × n, clobbered), L (n × n) lower; then mirrors C.
    fn downdate_by_whitened(
        &mut self,
        psi: &mut DevBuf<f64>,
        l: &DevBuf<f64>,
        n: usize,
    ) -> Result<(), GpuError> {
        let gpu = self.gpu;
        let d = self.p.dim;
        gpu.blas.dtrsm_right_lower_transposed(
            d,
            n,
            Operand {
                buf: l,
                offset: 0,
                ld: n,
            },
            Output {
                buf: psi,
                offset: 0,
                ld: d,
            },
        )?;
        gpu.blas.dsyrk_lower(
            Op::N,
            d,
            n,
            -1.0,
            Operand {
                buf: psi,
                offset: 0,
                ld: d,
            },
            1.0,
            Output {
                buf: &mut self.cov,
                offset: 0,
                ld: d,
            },
        )?;
        gpu.mirror_lower(&mut self.cov, d)
    }

    /// C from a session's posterior (its factor, uploaded).
    fn covariance_from_posterior(&mut self, post: &Posterior) -> Result<f64, GpuError> {
        let gpu = self.gpu;
        let d = self.p.dim;
        let d64 = d as f64;
        match post {
            Posterior::Weight(w) => {
                let Some(l) = w.factor() else {
                    return Ok(0.0);
                };
                let host = packed(l);
                let up = gpu.upload(&host, &mut self.cov, 0)?;
                gpu.wait(&up)?;
                gpu.solver.invert_factored(
                    d,
                    Output {
                        buf: &mut self.cov,
                        offset: 0,
                        ld: d,
                    },
                )?;
                gpu.finish()?; // the upload read `host`, which is dropped at the end of this arm
                gpu.mirror_lower(&mut self.cov, d)?;
                self.identity = false;
                Ok(2.0 * d64 * d64 * d64 / 3.0)
            }
            Posterior::Function(f) => {
                let n = f.observed();
                if n == 0 {
                    return Ok(0.0);
                }
                let rows = packed(f.observed_columns());
                let factor = packed(f.factor());
                let mut psi = gpu.alloc::<f64>(d * n)?;
                let mut l = gpu.alloc::<f64>(n * n)?;
                let a = gpu.upload(&rows, &mut psi, 0)?;
                let b = gpu.upload(&factor, &mut l, 0)?;
                gpu.wait(&a)?;
                gpu.wait(&b)?;
                self.downdate_by_whitened(&mut psi, &l, n)?;
                gpu.finish()?; // the host copies are dropped at the end of this arm
                self.identity = false;
                let n64 = n as f64;
                Ok(2.0 * n64 * d64 * d64)
            }
        }
    }

    /// v_a = ψ_aᵀCψ_a of every target, chunk by chunk as the uploads complete.
    fn target_variances(&mut self, chunk: usize, uploads: &[cuda::Upload]) -> Result<(), GpuError> {
        let gpu = self.gpu;
        let (n, d) = (self.p.targets.rows, self.p.dim);
        let mut v = gpu.alloc::<f64>(n)?;
        let mut xs = gpu.alloc::<f64>(d * chunk)?;
        let mut ys = gpu.alloc::<f64>(d * chunk)?;
        let targets = self
            .targets
            .as_ref()
            .ok_or_else(|| GpuError::call("target variances", "targets not uploaded"))?;
        let started = gpu.mark()?;
        for (i, upload) in uploads.iter().enumerate() {
            let start = i * chunk;
            let rows = chunk.min(n - start);
            gpu.wait(upload)?;
            {
                let src = targets.slice(start * d..(start + rows) * d);
                let mut dst = xs.slice_mut(..rows * d);
                gpu.widen_scaled(&src, &mut dst, rows * d, self.p.scale)?;
            }
            if !self.identity {
                gpu.blas.dgemm(
                    Op::N,
                    Op::N,
                    (d, rows, d),
                    1.0,
                    Operand {
                        buf: &self.cov,
                        offset: 0,
                        ld: d,
                    },
                    Operand {
                        buf: &xs,
                        offset: 0,
                        ld: d,
                    },
                    0.0,
                    Output {
                        buf: &mut ys,
                        offset: 0,
                        ld: d,
                    },
                )?;
            }
            let y = if self.identity { &xs } else { &ys };
            let mut out = v.slice_mut(start..start + rows);
            gpu.column_quadratic(
                &xs.slice(..rows * d),
                &y.slice(..rows * d),
                d,
                rows,
                &mut out,
            )?;
        }
        let done = gpu.mark()?;
        let (n64, d64) = (n as f64, d as f64);
        let flops = if self.identity {
            2.0 * n64 * d64
        } else {
            2.0 * n64 * d64 * d64 + 2.0 * n64 * d64
        };
        self.timer.span(Phase::Variances, started, done, flops);
        let mut omega = gpu.alloc::<f64>(n)?;
        let up = gpu.upload(&self.p.target_weights, &mut omega, 0)?;
        gpu.wait(&up)?;
        self.variances = Some(v);
        self.omega = Some(omega);
        Ok(())
    }

    /// The cross-product chunk within `bytes`: all targets if they fit, and the block panels.
    fn cross_buffers(&self, bytes: u64) -> Result<CrossBuffers, GpuError> {
        let gpu = self.gpu;
        let (n, d, r) = (self.p.targets.rows, self.p.dim, self.p.req.candidates.rows);
        let elem = self.math.elem_bytes();
        let bytes = bytes.clamp(1, MAX_CROSS_BYTES) as usize;
        let max_block = self.p.blocks.iter().map(|b| b.len()).max().unwrap_or(1);
        // Prefer all candidate columns in one panel and as many target rows as fit.
        let rows_all = bytes / (r.max(1) * elem);
        let (rows, panels) = if rows_all >= ROW_QUANTUM.min(n) {
            (rows_all, std::iter::once(0..self.p.blocks.len()).collect())
        } else {
            let cols = (bytes / (ROW_QUANTUM * elem)).max(max_block);
            (
                ROW_QUANTUM,
                crate::engine::plan::panels(&self.p.blocks, cols),
            )
        };
        let rows = if rows >= n {
            n
        } else {
            (rows / ROW_QUANTUM * ROW_QUANTUM).max(ROW_QUANTUM).min(n)
        };
        let widest = panels
            .iter()
            .map(|pn| {
                self.table.host.starts[pn.end] as usize - self.table.host.starts[pn.start] as usize
            })
            .max()
            .unwrap_or(0)
            .max(max_block);
        let tiles_total = n.div_ceil(ROW_QUANTUM) + n.div_ceil(rows.max(1));
        let widest_blocks = panels.iter().map(|pn| pn.len()).max().unwrap_or(1);
        Ok(CrossBuffers {
            e32: if self.math == CrossMath::F64 {
                None
            } else {
                Some(gpu.alloc::<f32>(rows * widest)?)
            },
            e64: if self.math == CrossMath::F64 {
                Some(gpu.alloc::<f64>(rows * widest)?)
            } else {
                None
            },
            staging: if self.math == CrossMath::F64 {
                Some(gpu.alloc::<f64>(d * rows)?)
            } else {
                None
            },
            rows,
            panels,
            partial: gpu.alloc::<f64>(tiles_total * widest_blocks)?,
        })
    }

    /// U = CΨ_R, the Grams, and (with `solve`) V and Ŵ for every block.
    fn transform(&mut self, solve: bool) -> Result<(), GpuError> {
        let gpu = self.gpu;
        let (d, r) = (self.p.dim, self.p.req.candidates.rows);
        let started = gpu.mark()?;
        if self.identity {
            gpu.copy_device(&self.x, &mut self.u, r * d)?;
        } else {
            gpu.blas.dgemm(
                Op::N,
                Op::N,
                (d, r, d),
                1.0,
                Operand {
                    buf: &self.cov,
                    offset: 0,
                    ld: d,
                },
                Operand {
                    buf: &self.x,
                    offset: 0,
                    ld: d,
                },
                0.0,
                Output {
                    buf: &mut self.u,
                    offset: 0,
                    ld: d,
                },
            )?;
        }
        gpu.block_grams(
            &self.x,
            &self.u,
            d,
            &self.table,
            self.p.noise,
            &mut self.grams,
        )?;
        let k = self.table.n_blocks();
        gpu.block_factor_solve(
            &self.table,
            0..k,
            &mut self.grams,
            &mut self.u,
            if solve { self.w.as_mut() } else { None },
            (d, self.p.scale, self.p.noise),
            solve,
            &mut self.own,
            &mut self.fail,
        )?;
        let done = gpu.mark()?;
        let sizes = self.p.blocks.iter().map(|b| b.len());
        let observed = usize::from(!self.identity);
        // One product with C (2·d²·R, none while C = I), the Grams (~m²·d each, the lower
        // tiles), and with `solve` each block's factor (m³/3) and solve (m²·d).
        let d64 = d as f64;
        let mut flops = observed as f64 * 2.0 * d64 * d64 * r as f64;
        for m in sizes {
            let m = m as f64;
            flops += m * m * d64;
            if solve {
                flops += m * m * m / 3.0 + m * m * d64;
            }
        }
        self.timer.span(Phase::Transform, started, done, flops);
        self.check_factors(0..k)
    }

    /// Fails when a block's Gram factorisation failed.
    fn check_factors(&self, blocks: std::ops::Range<usize>) -> Result<(), GpuError> {
        let fail = self.gpu.download(&self.fail, self.table.n_blocks())?;
        for b in blocks {
            if fail[b] != 0 {
                let m = self.p.blocks[b].len();
                return Err(GpuError::call(
                    "block Cholesky",
                    format!(
                        "the posterior Gram matrix of block {b} ({m} rows) is not positive definite at pivot {}",
                        fail[b] - 1
                    ),
                ));
            }
        }
        Ok(())
    }

    /// E = Φ_{rows}ᵀ Ŵ_{cols} (rows × cols, ld rows) into the chunk buffer.
    fn multiply(
        &mut self,
        rows: std::ops::Range<usize>,
        cols: std::ops::Range<usize>,
    ) -> Result<(), GpuError> {
        let gpu = self.gpu;
        let d = self.p.dim;
        let (m, nc) = (rows.len(), cols.len());
        let targets = self
            .targets
            .as_ref()
            .ok_or_else(|| GpuError::call("cross", "targets not uploaded"))?;
        let cross = self
            .cross
            .as_mut()
            .ok_or_else(|| GpuError::call("cross", "no buffers"))?;
        match self.math {
            CrossMath::F32 | CrossMath::Tf32 => {
                let w = self
                    .w
                    .as_ref()
                    .ok_or_else(|| GpuError::call("cross", "no Ŵ"))?;
                let e = cross
                    .e32
                    .as_mut()
                    .ok_or_else(|| GpuError::call("cross", "no E"))?;
                gpu.blas.sgemm(
                    self.math.gemm(),
                    Op::T,
                    Op::N,
                    (m, nc, d),
                    1.0,
                    Operand {
                        buf: targets,
                        offset: rows.start * d,
                        ld: d,
                    },
                    Operand {
                        buf: w,
                        offset: cols.start * d,
                        ld: d,
                    },
                    0.0,
                    Output {
                        buf: e,
                        offset: 0,
                        ld: m,
                    },
                )
            }
            CrossMath::F64 => {
                let staging = cross
                    .staging
                    .as_mut()
                    .ok_or_else(|| GpuError::call("cross", "no staging"))?;
                {
                    let src = targets.slice(rows.start * d..rows.end * d);
                    let mut dst = staging.slice_mut(..m * d);
                    gpu.widen_scaled(&src, &mut dst, m * d, 1.0)?;
                }
                let e = cross
                    .e64
                    .as_mut()
                    .ok_or_else(|| GpuError::call("cross", "no E"))?;
                gpu.blas.dgemm(
                    Op::T,
                    Op::N,
                    (m, nc, d),
                    self.p.scale,
                    Operand {
                        buf: staging,
                        offset: 0,
                        ld: d,
                    },
                    Operand {
                        buf: &self.u,
                        offset: cols.start * d,
                        ld: d,
                    },
                    0.0,
                    Output {
                        buf: e,
                        offset: 0,
                        ld: m,
                    },
                )
            }
        }
    }

    /// Per-target gains of every block at the current C (after `transform(true)`).
    fn cross_gains(&mut self, kind: TargetGain) -> Result<Vec<f64>, GpuError> {
        let gpu = self.gpu;
        let (n, d) = (self.p.targets.rows, self.p.dim);
        let (rows_per_chunk, panels) = {
            let c = self
                .cross
                .as_ref()
                .ok_or_else(|| GpuError::call("cross", "no buffers"))?;
            (c.rows, c.panels.clone())
        };
        let kind_code = match kind {
            TargetGain::Amf => 0,
            TargetGain::Vtl => 1,
        };
        let mut gains = vec![0.0; self.p.blocks.len()];
        for panel in panels {
            let col0 = self.table.host.starts[panel.start] as usize;
            let col1 = self.table.host.starts[panel.end] as usize;
            let nb = panel.len();
            let mut tile = 0;
            for start in (0..n).step_by(rows_per_chunk) {
                let rows = rows_per_chunk.min(n - start);
                let t0 = gpu.mark()?;
                self.multiply(start..start + rows, col0..col1)?;
                let t1 = gpu.mark()?;
                let t1_reduce = gpu.mark()?;
                let v = self
                    .variances
                    .as_ref()
                    .ok_or_else(|| GpuError::call("cross", "no variances"))?;
                let omega = self
                    .omega
                    .as_ref()
                    .ok_or_else(|| GpuError::call("cross", "no ω"))?;
                let cross = self
                    .cross
                    .as_mut()
                    .ok_or_else(|| GpuError::call("cross", "no buffers"))?;
                let vs = v.slice(start..start + rows);
                let ws = omega.slice(start..start + rows);
                match (&cross.e32, &cross.e64) {
                    (Some(e), _) => gpu.panel_gains(
                        e,
                        rows,
                        &self.table,
                        panel.clone(),
                        (&vs, &ws),
                        (self.p.noise, kind_code),
                        &mut cross.partial,
                        tile * nb,
                    )?,
                    (None, Some(e)) => gpu.panel_gains(
                        e,
                        rows,
                        &self.table,
                        panel.clone(),
                        (&vs, &ws),
                        (self.p.noise, kind_code),
                        &mut cross.partial,
                        tile * nb,
                    )?,
                    (None, None) => return Err(GpuError::call("cross", "no E")),
                }
                let t2 = gpu.mark()?;
                let cols = (col1 - col0) as f64;
                self.timer
                    .span(Phase::Cross, t0, t1, 2.0 * rows as f64 * cols * d as f64);
                self.timer
                    .span(Phase::Reduce, t1_reduce, t2, 2.0 * rows as f64 * cols);
                tile += Gpu::gain_tiles(rows);
            }
            let cross = self
                .cross
                .as_ref()
                .ok_or_else(|| GpuError::call("cross", "no buffers"))?;
            let partial = gpu.download(&cross.partial, tile * nb)?;
            for t in 0..tile {
                for (i, g) in gains[panel.clone()].iter_mut().enumerate() {
                    *g += partial[t * nb + i];
                }
            }
        }
        Ok(gains)
    }

    /// v_a ← v_a − ‖Ŵ_bᵀφ_a‖² for the picked block `b` (Ŵ at the current C).
    fn lower_variances(&mut self, b: usize) -> Result<(), GpuError> {
        let gpu = self.gpu;
        let (n, d) = (self.p.targets.rows, self.p.dim);
        let cols = self.p.blocks[b].clone();
        let rows_per_chunk = self.cross.as_ref().map_or(n, |c| c.rows);
        let started = gpu.mark()?;
        for start in (0..n).step_by(rows_per_chunk.max(1)) {
            let rows = rows_per_chunk.min(n - start);
            self.multiply(start..start + rows, cols.clone())?;
            let v = self
                .variances
                .as_mut()
                .ok_or_else(|| GpuError::call("variance update", "no variances"))?;
            let cross = self
                .cross
                .as_ref()
                .ok_or_else(|| GpuError::call("variance update", "no buffers"))?;
            let mut vs = v.slice_mut(start..start + rows);
            match (&cross.e32, &cross.e64) {
                (Some(e), _) => gpu.subtract_reduction(e, rows, cols.len(), &mut vs)?,
                (None, Some(e)) => gpu.subtract_reduction(e, rows, cols.len(), &mut vs)?,
                (None, None) => return Err(GpuError::call("variance update", "no E")),
            }
        }
        let done = gpu.mark()?;
        self.timer.span(
            Phase::VarianceUpdate,
            started,
            done,
            2.0 * (n * cols.len() * d) as f64,
        );
        Ok(())
    }

    /// C ← C − V_bV_bᵀ.
    fn observe(&mut self, b: usize) -> Result<(), GpuError> {
        let gpu = self.gpu;
        let d = self.p.dim;
        let rows = self.p.blocks[b].clone();
        let m = rows.len();
        let started = gpu.mark()?;
        gpu.blas.dgemm(
            Op::N,
            Op::T,
            (d, d, m),
            -1.0,
            Operand {
                buf: &self.u,
                offset: rows.start * d,
                ld: d,
            },
            Operand {
                buf: &self.u,
                offset: rows.start * d,
                ld: d,
            },
            1.0,
            Output {
                buf: &mut self.cov,
                offset: 0,
                ld: d,
            },
        )?;
        let done = gpu.mark()?;
        self.timer.span(
            Phase::PosteriorUpdate,
            started,
            done,
            2.0 * (d * d * m) as f64,
        );
        self.identity = false;
        Ok(())
    }

    fn evaluate_gpu(&mut self) -> Result<Vec<f64>, GpuError> {
        match self.strategy {
            Strategy::Uncertainty => {
                self.transform(false)?;
                self.gpu.download(&self.own, self.table.n_blocks())
            }
            Strategy::PerTarget(kind) => {
                self.transform(true)?;
                self.cross_gains(kind)
            }
        }
    }

    fn observe_gpu(&mut self, b: usize) -> Result<(), GpuError> {
        match self.strategy {
            Strategy::Uncertainty => {
                // V_b was not formed by the step (only the Grams were): factor and solve it now.
                let d = self.p.dim;
                self.gpu.block_factor_solve(
                    &self.table,
                    b..b + 1,
                    &mut self.grams,
                    &mut self.u,
                    None,
                    (d, self.p.scale, self.p.noise),
                    true,
                    &mut self.own,
                    &mut self.fail,
                )?;
                self.check_factors(b..b + 1)?;
            }
            Strategy::PerTarget(_) => self.lower_variances(b)?,
        }
        self.observe(b)
    }

    /// Records a GPU error for the caller and turns it into an engine error for the loop.
    fn fail(&mut self, e: GpuError) -> EngineError {
        let message = e.to_string();
        self.failure.get_or_insert(e);
        EngineError::numerical("gpu", message)
    }
}

impl Steps for GpuSteps<'_, '_, '_> {
    fn evaluate(
        &mut self,
        _split: Option<&TaskSplit>,
        profile: &mut Profile,
    ) -> Result<StepGains, EngineError> {
        let gains = self.evaluate_gpu().map_err(|e| self.fail(e))?;
        if let Some(b) = gains.iter().position(|g| !g.is_finite()) {
            return Err(self.fail(GpuError::call(
                "gains",
                format!("the gain of block {b} is not finite"),
            )));
        }
        profile.panels = self.cross.as_ref().map_or(1, |c| c.panels.len());
        Ok(StepGains {
            gains,
            per_target: None,
        })
    }

    fn observe_pick(&mut self, b: usize, _profile: &mut Profile) -> Result<(), EngineError> {
        self.observe_gpu(b).map_err(|e| self.fail(e))
    }
}

/// A factorisation outcome as a GPU error (the CPU then decides what the request gets).
fn factor_or_fail(
    outcome: Result<(), cuda::NotPositiveDefinite>,
    what: &str,
    n: usize,
) -> Result<(), GpuError> {
    outcome.map_err(|e| {
        GpuError::call(
            "cusolverDnDpotrf",
            format!(
                "Cholesky of the {what} ({n} × {n}) failed at pivot {}",
                e.pivot
            ),
        )
    })
}

/// A column-major copy of `m` with leading dimension = its rows (the device layout).
fn packed(m: &ColMat) -> Vec<f64> {
    let mut out = Vec::with_capacity(m.nrows() * m.ncols());
    for j in 0..m.ncols() {
        out.extend_from_slice(m.col(j));
    }
    out
}
