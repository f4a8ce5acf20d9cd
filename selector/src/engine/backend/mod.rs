//! Where a ranking's dense products run: the CPU (faer, in the phase modules beside this one)
//! or an NVIDIA GPU (`gpu`), chosen per ranking from [`GpuOptions`] and the request. Both
//! compute the same quantities; the plan, the scores, the greedy loop and the answer are
//! shared, and both are tested against the same independent f64 reference.
//!
//! `engine.device`:
//! * `cpu` (default): CUDA is never loaded.
//! * `cuda`: every ranking the GPU backend implements runs on the GPU (`gpu::supports`:
//!   `amf`, per-target `vtl`, `uncertainty`, exact mode); the service refuses to start without
//!   a usable GPU ([`init`]).
//! * `auto`: the GPU when one initialised and the ranking's work reaches
//!   `engine.gpu_min_gflop`; otherwise the CPU, silently on machines without a GPU.
//!
//! A ranking the GPU cannot hold (memory budget or free memory), or that fails on the GPU
//! (any CUDA error, or a factorisation the GPU finds not positive definite), is computed on
//! the CPU from scratch; the answer's [`DeviceReport`] says where it ran and why.

pub(crate) mod gpu;

use amf_bridge::outcome::{ComputeDevice, CrossPrecision, DeviceFallback, DeviceReport};
use amf_bridge::view::Objective;

use crate::cuda::{self, DeviceInfo, GpuError};

use super::greedy::Selection;
use super::options::{Device, GpuOptions};
use super::plan::Precision;
use super::problem::Problem;
use super::profile::Profile;
use super::session::SessionPosterior;

/// Initialises the GPU a configuration asks for, once per process, before the first request:
/// `Ok(None)` for `cpu` (and `auto` without a GPU, which is logged), the device for `cuda`
/// and `auto` with a GPU, and an error for `cuda` without a usable GPU.
pub fn init(opts: &GpuOptions) -> Result<Option<DeviceInfo>, GpuError> {
    match opts.device {
        Device::Cpu => Ok(None),
        Device::Cuda => shared(opts).map(|gpu| Some(lock(gpu).info().clone())),
        Device::Auto => match shared(opts) {
            Ok(gpu) => Ok(Some(lock(gpu).info().clone())),
            Err(e) => {
                tracing::info!(reason = %e, "engine.device = \"auto\": no usable GPU, the CPU computes every ranking");
                Ok(None)
            }
        },
    }
}

/// Registers the shared memory of a request with the GPU once, so that its rows are copied
/// at link speed (see `crate::cuda::host`). A no-op unless a GPU is configured and initialised.
pub fn register_request_memory(opts: &GpuOptions, payload: &[u8]) {
    if opts.device == Device::Cpu {
        return;
    }
    if let Some(gpu) = cuda::initialised() {
        lock(gpu).register_host(payload, true);
    }
}

/// Benchmarks: registers (`Some`) anonymous host memory the caller keeps alive until it
/// calls this again with `None`, which unregisters everything.
#[doc(hidden)]
pub fn pin_for_benchmark(bytes: Option<&[u8]>) {
    if let Some(gpu) = cuda::initialised() {
        let mut gpu = lock(gpu);
        match bytes {
            Some(b) => gpu.register_host(b, false),
            None => gpu.forget_host(),
        }
    }
}

/// Benchmarks: the initialised GPU's GEMM and copy ceilings (see [`cuda::Peaks`]).
#[doc(hidden)]
pub fn gpu_peaks(
    shape: (usize, usize, usize),
    copy_bytes: usize,
    repeats: usize,
) -> Result<cuda::Peaks, GpuError> {
    let gpu = cuda::initialised()
        .ok_or_else(|| GpuError::Unavailable("the GPU is not initialised".into()))?;
    let mut gpu = lock(gpu);
    cuda::guard(|| gpu.measure_peaks(shape, copy_bytes, repeats))
}

fn shared(opts: &GpuOptions) -> Result<&'static std::sync::Mutex<cuda::Gpu>, GpuError> {
    cuda::shared(opts.ordinal, opts.memory_budget_bytes)
}

/// The GPU, also after a panic in an earlier ranking (its state is per-ranking buffers, freed
/// when that ranking unwound; the handles stay valid).
fn lock(gpu: &'static std::sync::Mutex<cuda::Gpu>) -> std::sync::MutexGuard<'static, cuda::Gpu> {
    gpu.lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// What the CPU reports for a ranking of `p` with `objective`.
pub(crate) fn cpu_report(
    p: &Problem<'_>,
    objective: Objective,
    fallback: DeviceFallback,
) -> DeviceReport {
    let per_target = objective == Objective::Amf || (objective == Objective::Vtl && !p.vtl_moment);
    DeviceReport {
        device: ComputeDevice::Cpu,
        precision: if per_target {
            match p.precision {
                Precision::F32 => CrossPrecision::F32,
                Precision::F64 => CrossPrecision::F64,
            }
        } else {
            CrossPrecision::None
        },
        fallback,
    }
}

/// Floating-point work of a GPU ranking of `p`: the cross products and candidate transforms
/// of every step (the `auto` threshold compares against it).
fn work_flops(p: &Problem<'_>, objective: Objective) -> f64 {
    let (n, r, d) = (
        p.targets.rows as f64,
        p.req.candidates.rows as f64,
        p.dim as f64,
    );
    let steps = f64::from(p.req.params.batch_size.max(1));
    let cross = if objective == Objective::Uncertainty {
        0.0
    } else {
        2.0 * n * r * d
    };
    steps * (cross + 2.0 * r * d * d)
}

/// The outcome of trying the GPU for a greedy ranking.
pub(crate) enum Attempt {
    /// The GPU computed it.
    Done(Selection, DeviceReport),
    /// The CPU must: why (for the report).
    Cpu(DeviceFallback),
}

/// Runs the greedy selection on the GPU when `opts` and the request allow it.
/// `sampled`/`single` say that the CPU plan takes a route the GPU does not implement.
#[allow(clippy::too_many_arguments)]
pub(crate) fn try_gpu(
    p: &Problem<'_>,
    objective: Objective,
    session: Option<&SessionPosterior>,
    want_variances: bool,
    cpu_only_route: bool,
    opts: &GpuOptions,
    profile: &mut Profile,
) -> Attempt {
    if opts.device == Device::Cpu {
        return Attempt::Cpu(DeviceFallback::None);
    }
    if cpu_only_route || !gpu::supports(p, objective) {
        return Attempt::Cpu(DeviceFallback::Unsupported);
    }
    if opts.device == Device::Auto && work_flops(p, objective) < opts.min_flops {
        return Attempt::Cpu(DeviceFallback::SmallRequest);
    }
    let gpu = match shared(opts) {
        Ok(gpu) => gpu,
        Err(e) => {
            if opts.device == Device::Cuda {
                tracing::warn!(error = %e, "engine.device = \"cuda\" but the GPU is unavailable; ranking on the CPU");
            }
            return Attempt::Cpu(DeviceFallback::NoGpu);
        }
    };
    let gpu = lock(gpu);
    let plan = gpu::memory_plan(p, objective, want_variances, opts.precision);
    let (free, _) = match gpu.memory() {
        Ok(m) => m,
        Err(e) => {
            tracing::warn!(error = %e, "cannot read the GPU's free memory; ranking on the CPU");
            return Attempt::Cpu(DeviceFallback::GpuError);
        }
    };
    let budget = opts
        .memory_budget_bytes
        .min(free.saturating_sub(gpu::RESERVE_BYTES));
    let need = plan.fixed_bytes + plan.min_cross_bytes;
    if need > budget {
        tracing::info!(
            need_mib = need >> 20,
            budget_mib = budget >> 20,
            free_mib = free >> 20,
            "the request does not fit the GPU's memory budget; ranking on the CPU"
        );
        return Attempt::Cpu(DeviceFallback::Memory);
    }
    let cross_bytes = match p.tuning.gpu_cross_bytes {
        Some(cap) => (cap as u64).max(plan.min_cross_bytes),
        None => budget - plan.fixed_bytes,
    };
    let mut gpu_profile = profile.clone();
    match gpu::greedy_on(
        &gpu,
        p,
        objective,
        session,
        want_variances,
        opts.precision,
        cross_bytes,
        &mut gpu_profile,
    ) {
        Ok(selection) => {
            *profile = gpu_profile;
            profile.workers = 1;
            profile.space = None;
            let report = DeviceReport {
                device: ComputeDevice::Cuda,
                precision: gpu::precision_of(p, objective, opts.precision),
                fallback: DeviceFallback::None,
            };
            Attempt::Done(selection, report)
        }
        Err(e) => {
            tracing::warn!(error = %e, "the GPU ranking failed; ranking on the CPU");
            let fallback = match e {
                GpuError::Call { detail, .. } if detail.contains("OUT_OF_MEMORY") => {
                    DeviceFallback::Memory
                }
                _ => DeviceFallback::GpuError,
            };
            Attempt::Cpu(fallback)
        }
    }
}
