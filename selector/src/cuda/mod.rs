//! The CUDA boundary of the selector: the one place with `unsafe` code, audited.
//!
//! Everything the GPU backend of the engine (`engine::backend::gpu`) needs from an NVIDIA GPU
//! goes through the safe functions of this module: device memory, copies, cuBLAS and
//! cuSOLVER calls with their shapes checked against the buffers before the call, and the
//! backend's own kernels (`kernels.cu`, compiled at run time by NVRTC). The binding is
//! `cudarc` with run-time loading: the selector builds without a CUDA toolkit and runs on
//! machines without a GPU, where [`shared`] reports the GPU as unavailable instead of failing.
//!
//! Rules kept here (every `unsafe` block says which one it relies on in a `// SAFETY:` note):
//! * a cuBLAS/cuSOLVER call or kernel launch only after checking that every matrix it touches
//!   (rows, columns, leading dimension) lies inside its buffer (`check_extent`);
//! * one compute stream for all kernels and library calls, one copy stream for uploads,
//!   ordered by explicit events (cudarc's automatic event tracking is off), and both streams
//!   synchronised before any host memory a copy reads or writes goes out of scope;
//! * host memory is registered with the driver only through [`host::Registry`], which keeps
//!   each registration tied to the mapping it was made for.
//!
//! A panic inside the binding (cudarc panics when a library or symbol is missing) is caught at
//! the entry points and reported as [`GpuError::Panic`], so that the caller falls back to the
//! CPU instead of losing the request.

#![allow(unsafe_code)]
#![deny(clippy::undocumented_unsafe_blocks)]

mod blas;
pub mod host;
mod kernels;
mod peak;

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::{Arc, Mutex, OnceLock};

use cudarc::driver::{sys, CudaContext, CudaEvent, CudaSlice, CudaStream, DeviceRepr};

pub(crate) use blas::{Blas, GemmMath, NotPositiveDefinite, Op, Operand, Output, Solver};
pub(crate) use kernels::{BlockTable, Kernels};

pub use peak::Peaks;

/// A device buffer.
pub(crate) type DevBuf<T> = CudaSlice<T>;

/// A point in a stream's work, for timing ([`Gpu::mark`], [`elapsed`]).
pub(crate) type Mark = CudaEvent;

/// Why the GPU could not be used, or a GPU operation failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GpuError {
    /// No usable GPU: a library is missing, no device, or it failed to initialise.
    #[error("no usable CUDA GPU: {0}")]
    Unavailable(String),
    /// The GPU has too little free memory for the request.
    #[error("the GPU has {free_mib} MiB free (budget {budget_mib} MiB), the request needs {need_mib} MiB")]
    OutOfMemory {
        /// What the request needs on the GPU, MiB.
        need_mib: u64,
        /// The GPU's free memory, MiB.
        free_mib: u64,
        /// The configured budget (`engine.gpu_memory_mib`), MiB.
        budget_mib: u64,
    },
    /// A CUDA driver, cuBLAS, cuSOLVER or NVRTC call failed.
    #[error("{call}: {detail}")]
    Call {
        /// The library call that failed.
        call: &'static str,
        /// The library's error.
        detail: String,
    },
    /// A panic inside the CUDA binding, caught at the boundary.
    #[error("the CUDA binding panicked: {0}")]
    Panic(String),
}

impl GpuError {
    pub(crate) fn call(call: &'static str, detail: impl std::fmt::Debug) -> Self {
        GpuError::Call {
            call,
            detail: format!("{detail:?}"),
        }
    }
}

/// What the selector reports about its GPU.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct DeviceInfo {
    /// The CUDA device ordinal.
    pub ordinal: usize,
    /// The device's name, as the driver reports it.
    pub name: String,
    /// Compute capability (major, minor).
    pub compute_capability: (i32, i32),
    /// Total device memory, bytes.
    pub total_bytes: u64,
    /// Streaming multiprocessors.
    pub multiprocessors: i32,
}

/// An initialised GPU: its context, the two streams, the library handles and the compiled
/// kernels. One ranking at a time uses it (behind the mutex of [`shared`]).
pub struct Gpu {
    info: DeviceInfo,
    host: host::Registry,
    ctx: Arc<CudaContext>,
    compute: Arc<CudaStream>,
    copy: Arc<CudaStream>,
    pub(crate) blas: Blas,
    pub(crate) solver: Solver,
    pub(crate) kernels: Kernels,
}

static SHARED: OnceLock<Result<Mutex<Gpu>, GpuError>> = OnceLock::new();

/// The process's GPU (device `ordinal` of the first call, keeping up to `pool_bytes` of freed
/// device memory for the next ranking), initialised on first use; later calls return the same
/// result whatever their arguments.
pub fn shared(ordinal: usize, pool_bytes: u64) -> Result<&'static Mutex<Gpu>, GpuError> {
    SHARED
        .get_or_init(|| guard(|| Gpu::new(ordinal, pool_bytes)).map(Mutex::new))
        .as_ref()
        .map_err(Clone::clone)
}

/// The GPU if [`shared`] already initialised it.
pub fn initialised() -> Option<&'static Mutex<Gpu>> {
    SHARED.get()?.as_ref().ok()
}

/// The initialised GPU's description, if [`shared`] succeeded before.
pub fn info() -> Option<DeviceInfo> {
    let gpu = SHARED.get()?.as_ref().ok()?;
    gpu.lock().ok().map(|g| g.info.clone())
}

/// Runs `f`, turning a panic inside the CUDA binding into [`GpuError::Panic`].
pub fn guard<T>(f: impl FnOnce() -> Result<T, GpuError>) -> Result<T, GpuError> {
    catch_unwind(AssertUnwindSafe(f)).unwrap_or_else(|panic| {
        let what = panic
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| panic.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "unknown panic".into());
        Err(GpuError::Panic(what))
    })
}

/// The shared libraries the backend loads, by cudarc's module name.
fn missing_libraries() -> Vec<&'static str> {
    let mut missing = Vec::new();
    // SAFETY: `is_culib_present` only tries to dlopen the library under its usual names and
    // closes it again; it runs no code of the library beyond its initialisers, which are the
    // same ones any later use would run.
    if !unsafe { cudarc::driver::sys::is_culib_present() } {
        missing.push("libcuda (the NVIDIA driver)");
    }
    // SAFETY: as above.
    if !unsafe { cudarc::cublas::sys::is_culib_present() } {
        missing.push("libcublas");
    }
    // SAFETY: as above.
    if !unsafe { cudarc::cusolver::sys::is_culib_present() } {
        missing.push("libcusolver");
    }
    // SAFETY: as above.
    if !unsafe { cudarc::nvrtc::sys::is_culib_present() } {
        missing.push("libnvrtc");
    }
    missing
}

impl Gpu {
    fn new(ordinal: usize, pool_bytes: u64) -> Result<Self, GpuError> {
        let missing = missing_libraries();
        if !missing.is_empty() {
            return Err(GpuError::Unavailable(format!(
                "cannot load {} (put the CUDA 13 libraries on LD_LIBRARY_PATH, e.g. the lib \
                 folders of the nvidia-* pip packages)",
                missing.join(", ")
            )));
        }
        let count = CudaContext::device_count()
            .map_err(|e| GpuError::Unavailable(format!("cuInit/cuDeviceGetCount: {e:?}")))?;
        if ordinal >= count.max(0) as usize {
            return Err(GpuError::Unavailable(format!(
                "engine.cuda_device = {ordinal}, but the driver sees {count} device(s)"
            )));
        }
        let ctx = CudaContext::new(ordinal)
            .map_err(|e| GpuError::Unavailable(format!("cannot create a context: {e:?}")))?;
        // SAFETY: with tracking off, ordering between streams is this module's job: the engine
        // side uses one compute stream for everything and makes it wait on the copy stream's
        // events before it reads an upload (`Upload::wait`), and [`Gpu::finish`] synchronises
        // both streams before a ranking returns. No slice is shared with any other stream.
        unsafe { ctx.disable_event_tracking() };
        let name = ctx
            .name()
            .map_err(|e| GpuError::call("cuDeviceGetName", e))?;
        let compute_capability = ctx
            .compute_capability()
            .map_err(|e| GpuError::call("cuDeviceGetAttribute", e))?;
        let total_bytes = ctx
            .total_mem()
            .map_err(|e| GpuError::call("cuDeviceTotalMem", e))? as u64;
        let multiprocessors = ctx
            .attribute(sys::CUdevice_attribute::CU_DEVICE_ATTRIBUTE_MULTIPROCESSOR_COUNT)
            .map_err(|e| GpuError::call("cuDeviceGetAttribute", e))?;
        let compute = ctx
            .new_stream()
            .map_err(|e| GpuError::call("cuStreamCreate", e))?;
        let copy = ctx
            .new_stream()
            .map_err(|e| GpuError::call("cuStreamCreate", e))?;
        keep_pool_memory(&ctx, pool_bytes)?;
        let blas = Blas::new(compute.clone())?;
        let solver = Solver::new(compute.clone())?;
        let kernels = Kernels::compile(&ctx, compute_capability)?;
        let info = DeviceInfo {
            ordinal,
            name,
            compute_capability,
            total_bytes,
            multiprocessors,
        };
        tracing::info!(?info, "CUDA GPU ready");
        Ok(Self {
            info,
            host: host::Registry::default(),
            ctx,
            compute,
            copy,
            blas,
            solver,
            kernels,
        })
    }

    /// The device this context runs on.
    pub fn info(&self) -> &DeviceInfo {
        &self.info
    }

    /// Makes the GPU's context current on the calling thread (the libraries' calls use the
    /// thread's current context; the service may rank on another thread than it initialised on).
    pub(crate) fn bind(&self) -> Result<(), GpuError> {
        self.ctx
            .bind_to_thread()
            .map_err(|e| GpuError::call("cuCtxSetCurrent", e))
    }

    /// Free and total device memory in bytes.
    pub fn memory(&self) -> Result<(u64, u64), GpuError> {
        self.ctx
            .mem_get_info()
            .map(|(free, total)| (free as u64, total as u64))
            .map_err(|e| GpuError::call("cuMemGetInfo", e))
    }

    /// An uninitialised device buffer of `len` elements (stream-ordered on the compute
    /// stream). Every buffer the engine allocates is written before it is read: the engine's
    /// tests poison nothing because no read of unwritten memory reaches a result (checked by
    /// the reference tests on the device).
    pub(crate) fn alloc<T: DeviceRepr>(&self, len: usize) -> Result<CudaSlice<T>, GpuError> {
        // SAFETY: the memory is uninitialised; every caller writes it (upload, kernel or
        // library call) before the first read, on the compute stream or behind its events.
        unsafe { self.compute.alloc::<T>(len.max(1)) }
            .map_err(|e| GpuError::call("cuMemAllocAsync", e))
    }

    /// A zeroed device buffer.
    pub(crate) fn zeros<T: DeviceRepr + cudarc::driver::ValidAsZeroBits>(
        &self,
        len: usize,
    ) -> Result<CudaSlice<T>, GpuError> {
        self.compute
            .alloc_zeros::<T>(len.max(1))
            .map_err(|e| GpuError::call("cuMemAllocAsync", e))
    }

    /// Copies `src` into `dst[offset..offset + src.len()]` on the copy stream and returns the
    /// event the compute stream must wait for before reading it. `src` must stay alive and
    /// unchanged until [`Gpu::finish`] (the engine's borrowed request outlives the ranking).
    pub(crate) fn upload<T: DeviceRepr>(
        &self,
        src: &[T],
        dst: &mut CudaSlice<T>,
        offset: usize,
    ) -> Result<Upload, GpuError> {
        check_extent(
            "cuMemcpyHtoDAsync",
            dst.len(),
            offset,
            src.len(),
            1,
            src.len().max(1),
        )?;
        // `dst` was allocated in stream order on the compute stream: the copy stream may write
        // it only after that point of the compute stream.
        self.copy
            .join(&self.compute)
            .map_err(|e| GpuError::call("cuStreamWaitEvent", e))?;
        if !src.is_empty() {
            let mut view = dst.slice_mut(offset..offset + src.len());
            self.copy
                .memcpy_htod(src, &mut view)
                .map_err(|e| GpuError::call("cuMemcpyHtoDAsync", e))?;
        }
        let event = self
            .copy
            .record_event(None)
            .map_err(|e| GpuError::call("cuEventRecord", e))?;
        Ok(Upload { event })
    }

    /// A timing event recorded now on the copy stream.
    pub(crate) fn mark_copy(&self) -> Result<CudaEvent, GpuError> {
        self.copy
            .record_event(Some(sys::CUevent_flags::CU_EVENT_DEFAULT))
            .map_err(|e| GpuError::call("cuEventRecord", e))
    }

    /// dst[..n] = src[..n] on the compute stream.
    pub(crate) fn copy_device<T: DeviceRepr>(
        &self,
        src: &CudaSlice<T>,
        dst: &mut CudaSlice<T>,
        n: usize,
    ) -> Result<(), GpuError> {
        check_extent("cuMemcpyDtoDAsync src", src.len(), 0, n, 1, n.max(1))?;
        check_extent("cuMemcpyDtoDAsync dst", dst.len(), 0, n, 1, n.max(1))?;
        if n == 0 {
            return Ok(());
        }
        let mut view = dst.slice_mut(..n);
        self.compute
            .memcpy_dtod(&src.slice(..n), &mut view)
            .map_err(|e| GpuError::call("cuMemcpyDtoDAsync", e))
    }

    /// Makes the compute stream wait for an upload.
    pub(crate) fn wait(&self, upload: &Upload) -> Result<(), GpuError> {
        self.compute
            .wait(&upload.event)
            .map_err(|e| GpuError::call("cuStreamWaitEvent", e))
    }

    /// Copies `src[..n]` to the host (after the compute stream's work queued before it).
    pub(crate) fn download<T: DeviceRepr + Default + Clone>(
        &self,
        src: &CudaSlice<T>,
        n: usize,
    ) -> Result<Vec<T>, GpuError> {
        check_extent("cuMemcpyDtoH", src.len(), 0, n, 1, n.max(1))?;
        if n == 0 {
            return Ok(Vec::new());
        }
        self.compute
            .clone_dtoh(&src.slice(..n))
            .map_err(|e| GpuError::call("cuMemcpyDtoH", e))
    }

    /// Waits for all queued work on both streams and reports any error it raised.
    pub(crate) fn finish(&self) -> Result<(), GpuError> {
        self.copy
            .synchronize()
            .map_err(|e| GpuError::call("cuStreamSynchronize", e))?;
        self.compute
            .synchronize()
            .map_err(|e| GpuError::call("cuStreamSynchronize", e))?;
        self.ctx
            .check_err()
            .map_err(|e| GpuError::call("a deferred CUDA call", e))
    }

    /// A timing event recorded now on the compute stream.
    pub(crate) fn mark(&self) -> Result<CudaEvent, GpuError> {
        self.compute
            .record_event(Some(sys::CUevent_flags::CU_EVENT_DEFAULT))
            .map_err(|e| GpuError::call("cuEventRecord", e))
    }

    /// Registers the pages of `bytes` with the driver once (see [`host::Registry`]):
    /// `file_backed` asks for shared-memory (file) mappings only, whose identity the registry
    /// can check before every use; anonymous memory is registered only for callers that keep
    /// it alive and call [`Gpu::forget_host`] before freeing it (benchmarks).
    pub fn register_host(&mut self, bytes: &[u8], file_backed: bool) {
        if let Err(e) = self.ctx.bind_to_thread() {
            tracing::warn!(error = ?e, "cannot bind the CUDA context; host memory stays pageable");
            return;
        }
        self.host.register(bytes, file_backed);
    }

    /// Unregisters every host range (before the caller frees registered anonymous memory).
    pub fn forget_host(&mut self) {
        if self.ctx.bind_to_thread().is_ok() {
            self.host.clear();
        }
    }

    /// Host registrations made and reused so far, and the bytes registered now.
    pub fn host_registrations(&self) -> (u64, u64, usize) {
        (
            self.host.registrations,
            self.host.reuses,
            self.host.registered_bytes(),
        )
    }
}

/// An upload's completion, for [`Gpu::wait`].
pub(crate) struct Upload {
    event: CudaEvent,
}

/// Seconds between two timing events (recorded by [`Gpu::mark`], both completed).
pub(crate) fn elapsed(start: &CudaEvent, end: &CudaEvent) -> Result<f64, GpuError> {
    start
        .elapsed_ms(end)
        .map(|ms| f64::from(ms) * 1e-3)
        .map_err(|e| GpuError::call("cuEventElapsedTime", e))
}

/// Keeps up to `pool_bytes` of freed device memory in the stream-ordered pool between rankings
/// (the default threshold of 0 returns it to the driver at every synchronisation, and the next
/// ranking pays for fresh allocations; more than the budget would hold memory the fine-tuning
/// job may need).
fn keep_pool_memory(ctx: &Arc<CudaContext>, pool_bytes: u64) -> Result<(), GpuError> {
    if !ctx.has_async_alloc() {
        return Ok(());
    }
    let mut pool: sys::CUmemoryPool = std::ptr::null_mut();
    // SAFETY: `pool` is a valid out-pointer; the device handle comes from a live context.
    unsafe { sys::cuDeviceGetDefaultMemPool(&mut pool, ctx.cu_device()) }
        .result()
        .map_err(|e| GpuError::call("cuDeviceGetDefaultMemPool", e))?;
    let mut threshold: u64 = pool_bytes;
    // SAFETY: the release threshold attribute takes a pointer to a u64, which `threshold` is,
    // alive for the call; `pool` was just returned by the driver.
    unsafe {
        sys::cuMemPoolSetAttribute(
            pool,
            sys::CUmemPool_attribute::CU_MEMPOOL_ATTR_RELEASE_THRESHOLD,
            (&mut threshold as *mut u64).cast(),
        )
    }
    .result()
    .map_err(|e| GpuError::call("cuMemPoolSetAttribute", e))
}

/// Checks that a `rows × cols` column-major matrix with leading dimension `ld`, starting
/// at element `offset`, lies inside a buffer of `len` elements.
pub(crate) fn check_extent(
    what: &'static str,
    len: usize,
    offset: usize,
    rows: usize,
    cols: usize,
    ld: usize,
) -> Result<(), GpuError> {
    let fits = if rows == 0 || cols == 0 {
        true
    } else {
        ld >= rows
            && (cols - 1)
                .checked_mul(ld)
                .and_then(|x| x.checked_add(rows))
                .and_then(|x| x.checked_add(offset))
                .is_some_and(|end| end <= len)
    };
    if fits && i32::try_from(rows.max(cols).max(ld)).is_ok() {
        Ok(())
    } else {
        Err(GpuError::Call {
            call: what,
            detail: format!(
                "a {rows}×{cols} matrix (ld {ld}) at offset {offset} does not fit a buffer of {len} elements or the 32-bit sizes of the library"
            ),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn extents_are_checked() {
        assert!(check_extent("t", 12, 0, 3, 4, 3).is_ok());
        assert!(check_extent("t", 12, 1, 3, 4, 3).is_err());
        assert!(check_extent("t", 11, 0, 3, 4, 3).is_err());
        assert!(check_extent("t", 12, 0, 4, 3, 3).is_err()); // ld < rows
        assert!(check_extent("t", 0, 5, 0, 4, 3).is_ok()); // empty
        assert!(check_extent("t", usize::MAX, 0, 3, usize::MAX, 3).is_err());
    }

    /// Without the CUDA libraries (CI), the GPU is reported unavailable, with the reason, and
    /// nothing panics; with AMF_EXPECT_CUDA set (the device machine), it initialises.
    #[test]
    fn a_machine_without_cuda_reports_the_gpu_unavailable() {
        let expect_gpu = std::env::var_os("AMF_EXPECT_CUDA").is_some();
        match shared(0, 0) {
            Ok(_) if expect_gpu => {}
            Err(e) if expect_gpu => panic!("AMF_EXPECT_CUDA is set but the GPU failed: {e}"),
            Err(GpuError::Unavailable(reason)) => assert!(!reason.is_empty()),
            Err(other) => panic!("unexpected error kind: {other}"),
            Ok(_) => panic!("a GPU initialised, but AMF_EXPECT_CUDA is not set"),
        }
    }
}
