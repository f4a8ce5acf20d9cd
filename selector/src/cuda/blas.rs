//! cuBLAS and cuSOLVER calls with their shapes checked against the buffers.
//!
//! Each function checks every matrix it passes (rows, columns, leading dimension, offset)
//! against the length of the device buffer it lives in ([`check_extent`]) before the call:
//! that check is what makes the `unsafe` library calls sound. All calls run on the compute
//! stream the handles were created with.

use std::sync::Arc;

use cudarc::cublas::result as cublas_result;
use cudarc::cublas::sys as cublas;
use cudarc::cusolver::safe::DnHandle;
use cudarc::cusolver::sys as cusolver;
use cudarc::driver::{CudaSlice, CudaStream, DevicePtr, DevicePtrMut};

use super::{check_extent, GpuError};

/// Transposition of a GEMM operand.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Op {
    N,
    T,
}

impl Op {
    fn cublas(self) -> cublas::cublasOperation_t {
        match self {
            Op::N => cublas::cublasOperation_t::CUBLAS_OP_N,
            Op::T => cublas::cublasOperation_t::CUBLAS_OP_T,
        }
    }

    /// (rows, cols) of the stored matrix whose `op` is m × k.
    fn stored(self, m: usize, k: usize) -> (usize, usize) {
        match self {
            Op::N => (m, k),
            Op::T => (k, m),
        }
    }
}

/// A matrix operand: a buffer, the element where the matrix starts, its leading dimension.
pub(crate) struct Operand<'a, T> {
    pub buf: &'a CudaSlice<T>,
    pub offset: usize,
    pub ld: usize,
}

/// A matrix the call writes.
pub(crate) struct Output<'a, T> {
    pub buf: &'a mut CudaSlice<T>,
    pub offset: usize,
    pub ld: usize,
}

fn int(x: usize) -> i32 {
    // check_extent has verified that every size passed here fits in an i32.
    i32::try_from(x).unwrap_or(i32::MAX)
}

fn blas_err(call: &'static str) -> impl Fn(cublas_result::CublasError) -> GpuError {
    move |e| GpuError::call(call, e)
}

/// The cuBLAS handle of the compute stream.
pub(crate) struct Blas {
    handle: cublas::cublasHandle_t,
    stream: Arc<CudaStream>,
}

// SAFETY: a cuBLAS handle may be used from any thread as long as calls are not concurrent;
// the `Gpu` that owns it lives behind a mutex, so calls are serialised.
unsafe impl Send for Blas {}

impl Drop for Blas {
    fn drop(&mut self) {
        // SAFETY: the handle was created by `create_handle` and is destroyed once, here.
        let _ = unsafe { cublas_result::destroy_handle(self.handle) };
    }
}

/// Element types of the cross products.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum GemmMath {
    /// Plain f32 FMA (cuBLAS default math: no tensor cores).
    F32,
    /// f32 storage, TF32 tensor-core products with f32 accumulation.
    Tf32,
}

impl Blas {
    pub(crate) fn new(stream: Arc<CudaStream>) -> Result<Self, GpuError> {
        let handle = cublas_result::create_handle().map_err(blas_err("cublasCreate"))?;
        // SAFETY: `handle` was just created; the stream belongs to the same context and
        // outlives the handle (the `Blas` keeps an Arc of it).
        unsafe { cublas_result::set_stream(handle, stream.cu_stream() as _) }
            .map_err(blas_err("cublasSetStream"))?;
        // SAFETY: a valid handle; the math mode is a plain enum value.
        unsafe { cublas::cublasSetMathMode(handle, cublas::cublasMath_t::CUBLAS_DEFAULT_MATH) }
            .result()
            .map_err(blas_err("cublasSetMathMode"))?;
        Ok(Self { handle, stream })
    }

    /// C ← α·op(A)·op(B) + β·C in f64 (C is m × n, op(A) m × k).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn dgemm(
        &self,
        ta: Op,
        tb: Op,
        (m, n, k): (usize, usize, usize),
        alpha: f64,
        a: Operand<'_, f64>,
        b: Operand<'_, f64>,
        beta: f64,
        c: Output<'_, f64>,
    ) -> Result<(), GpuError> {
        if m == 0 || n == 0 {
            return Ok(());
        }
        let (ar, ac) = ta.stored(m, k);
        let (br, bc) = tb.stored(k, n);
        check_extent("cublasDgemm A", a.buf.len(), a.offset, ar, ac, a.ld)?;
        check_extent("cublasDgemm B", b.buf.len(), b.offset, br, bc, b.ld)?;
        check_extent("cublasDgemm C", c.buf.len(), c.offset, m, n, c.ld)?;
        let (pa, _ra) = a.buf.device_ptr(&self.stream);
        let (pb, _rb) = b.buf.device_ptr(&self.stream);
        let (pc, _rc) = c.buf.device_ptr_mut(&self.stream);
        // SAFETY: the three extents were checked above (k = 0 reads nothing), the pointers
        // are device allocations of the handle's context, and α, β live across the call.
        unsafe {
            cublas::cublasDgemm_v2(
                self.handle,
                ta.cublas(),
                tb.cublas(),
                int(m),
                int(n),
                int(k),
                &alpha,
                (pa as *const f64).add(a.offset),
                int(a.ld.max(1)),
                (pb as *const f64).add(b.offset),
                int(b.ld.max(1)),
                &beta,
                (pc as *mut f64).add(c.offset),
                int(c.ld.max(1)),
            )
        }
        .result()
        .map_err(blas_err("cublasDgemm"))
    }

    /// C ← α·op(A)·op(B) + β·C in f32 storage, with `math` products.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn sgemm(
        &self,
        math: GemmMath,
        ta: Op,
        tb: Op,
        (m, n, k): (usize, usize, usize),
        alpha: f32,
        a: Operand<'_, f32>,
        b: Operand<'_, f32>,
        beta: f32,
        c: Output<'_, f32>,
    ) -> Result<(), GpuError> {
        if m == 0 || n == 0 {
            return Ok(());
        }
        let (ar, ac) = ta.stored(m, k);
        let (br, bc) = tb.stored(k, n);
        check_extent("cublasGemmEx A", a.buf.len(), a.offset, ar, ac, a.ld)?;
        check_extent("cublasGemmEx B", b.buf.len(), b.offset, br, bc, b.ld)?;
        check_extent("cublasGemmEx C", c.buf.len(), c.offset, m, n, c.ld)?;
        let compute = match math {
            GemmMath::F32 => cublas::cublasComputeType_t::CUBLAS_COMPUTE_32F,
            GemmMath::Tf32 => cublas::cublasComputeType_t::CUBLAS_COMPUTE_32F_FAST_TF32,
        };
        let f32_type = cublas::cudaDataType::CUDA_R_32F;
        let (pa, _ra) = a.buf.device_ptr(&self.stream);
        let (pb, _rb) = b.buf.device_ptr(&self.stream);
        let (pc, _rc) = c.buf.device_ptr_mut(&self.stream);
        // SAFETY: extents checked above; f32 buffers match the CUDA_R_32F types passed; the
        // scalars are f32 as the 32F compute types require and live across the call.
        unsafe {
            cublas::cublasGemmEx(
                self.handle,
                ta.cublas(),
                tb.cublas(),
                int(m),
                int(n),
                int(k),
                (&alpha as *const f32).cast(),
                (pa as *const f32).add(a.offset).cast(),
                f32_type,
                int(a.ld.max(1)),
                (pb as *const f32).add(b.offset).cast(),
                f32_type,
                int(b.ld.max(1)),
                (&beta as *const f32).cast(),
                (pc as *mut f32).add(c.offset).cast(),
                f32_type,
                int(c.ld.max(1)),
                compute,
                cublas::cublasGemmAlgo_t::CUBLAS_GEMM_DEFAULT,
            )
        }
        .result()
        .map_err(blas_err("cublasGemmEx"))
    }

    /// Lower triangle of C ← α·A·Aᵀ + β·C (`Op::N`, A n × k) or α·AᵀA + β·C (`Op::T`, A k × n).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn dsyrk_lower(
        &self,
        trans: Op,
        n: usize,
        k: usize,
        alpha: f64,
        a: Operand<'_, f64>,
        beta: f64,
        c: Output<'_, f64>,
    ) -> Result<(), GpuError> {
        if n == 0 {
            return Ok(());
        }
        let (ar, ac) = trans.stored(n, k);
        check_extent("cublasDsyrk A", a.buf.len(), a.offset, ar, ac, a.ld)?;
        check_extent("cublasDsyrk C", c.buf.len(), c.offset, n, n, c.ld)?;
        let (pa, _ra) = a.buf.device_ptr(&self.stream);
        let (pc, _rc) = c.buf.device_ptr_mut(&self.stream);
        // SAFETY: extents checked above; scalars live across the call.
        unsafe {
            cublas::cublasDsyrk_v2(
                self.handle,
                cublas::cublasFillMode_t::CUBLAS_FILL_MODE_LOWER,
                trans.cublas(),
                int(n),
                int(k),
                &alpha,
                (pa as *const f64).add(a.offset),
                int(a.ld.max(1)),
                &beta,
                (pc as *mut f64).add(c.offset),
                int(c.ld.max(1)),
            )
        }
        .result()
        .map_err(blas_err("cublasDsyrk"))
    }

    /// B ← B·L⁻ᵀ for a lower-triangular L (n × n) and B (m × n), in place.
    pub(crate) fn dtrsm_right_lower_transposed(
        &self,
        m: usize,
        n: usize,
        l: Operand<'_, f64>,
        b: Output<'_, f64>,
    ) -> Result<(), GpuError> {
        if m == 0 || n == 0 {
            return Ok(());
        }
        check_extent("cublasDtrsm A", l.buf.len(), l.offset, n, n, l.ld)?;
        check_extent("cublasDtrsm B", b.buf.len(), b.offset, m, n, b.ld)?;
        let one = 1.0f64;
        let (pl, _rl) = l.buf.device_ptr(&self.stream);
        let (pb, _rb) = b.buf.device_ptr_mut(&self.stream);
        // SAFETY: extents checked above; the scalar lives across the call.
        unsafe {
            cublas::cublasDtrsm_v2(
                self.handle,
                cublas::cublasSideMode_t::CUBLAS_SIDE_RIGHT,
                cublas::cublasFillMode_t::CUBLAS_FILL_MODE_LOWER,
                cublas::cublasOperation_t::CUBLAS_OP_T,
                cublas::cublasDiagType_t::CUBLAS_DIAG_NON_UNIT,
                int(m),
                int(n),
                &one,
                (pl as *const f64).add(l.offset),
                int(l.ld.max(1)),
                (pb as *mut f64).add(b.offset),
                int(b.ld.max(1)),
            )
        }
        .result()
        .map_err(blas_err("cublasDtrsm"))
    }
}

/// The cuSOLVER handle of the compute stream.
pub(crate) struct Solver {
    handle: DnHandle,
    stream: Arc<CudaStream>,
}

/// Which factorisation routine failed, and where.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct NotPositiveDefinite {
    /// 0-based index of the failing pivot.
    pub pivot: usize,
}

impl Solver {
    pub(crate) fn new(stream: Arc<CudaStream>) -> Result<Self, GpuError> {
        let handle =
            DnHandle::new(stream.clone()).map_err(|e| GpuError::call("cusolverDnCreate", e))?;
        Ok(Self { handle, stream })
    }

    /// In place: A (n × n, lower triangle) ← its Cholesky factor L. `Ok(Err)` when A is not
    /// positive definite.
    pub(crate) fn factor(
        &self,
        n: usize,
        a: Output<'_, f64>,
    ) -> Result<Result<(), NotPositiveDefinite>, GpuError> {
        self.run(n, a, Routine::Factor)
    }

    /// In place: L (n × n, lower, a Cholesky factor of A) ← the lower triangle of A⁻¹.
    pub(crate) fn invert_factored(&self, n: usize, a: Output<'_, f64>) -> Result<(), GpuError> {
        match self.run(n, a, Routine::Invert)? {
            Ok(()) => Ok(()),
            Err(e) => Err(GpuError::call(
                "cusolverDnDpotri",
                format!("singular factor at {}", e.pivot),
            )),
        }
    }

    fn run(
        &self,
        n: usize,
        a: Output<'_, f64>,
        routine: Routine,
    ) -> Result<Result<(), NotPositiveDefinite>, GpuError> {
        if n == 0 {
            return Ok(Ok(()));
        }
        check_extent("cusolverDn A", a.buf.len(), a.offset, n, n, a.ld)?;
        let lower = cusolver::cublasFillMode_t::CUBLAS_FILL_MODE_LOWER;
        let h = self.handle.cu();
        let (pa, _ra) = a.buf.device_ptr_mut(&self.stream);
        let pa = (pa as *mut f64).wrapping_add(a.offset);
        let lda = int(a.ld);
        let mut lwork: i32 = 0;
        // SAFETY: the matrix extent was checked; `lwork` is a valid out-pointer.
        let status = unsafe {
            match routine {
                Routine::Factor => {
                    cusolver::cusolverDnDpotrf_bufferSize(h, lower, int(n), pa, lda, &mut lwork)
                }
                Routine::Invert => {
                    cusolver::cusolverDnDpotri_bufferSize(h, lower, int(n), pa, lda, &mut lwork)
                }
            }
        };
        status
            .result()
            .map_err(|e| GpuError::call("cusolverDn bufferSize", e))?;
        let lwork = usize::try_from(lwork.max(1)).unwrap_or(1);
        // SAFETY: the workspace is written by the solver before it is read.
        let mut work = unsafe { self.stream.alloc::<f64>(lwork) }
            .map_err(|e| GpuError::call("cuMemAllocAsync", e))?;
        let mut info = self
            .stream
            .alloc_zeros::<i32>(1)
            .map_err(|e| GpuError::call("cuMemAllocAsync", e))?;
        {
            let (pw, _rw) = work.device_ptr_mut(&self.stream);
            let (pi, _ri) = info.device_ptr_mut(&self.stream);
            let (pw, pi) = (pw as *mut f64, pi as *mut i32);
            // SAFETY: A's extent was checked; the workspace has the length cuSOLVER asked
            // for; `info` is one device int.
            let status = unsafe {
                match routine {
                    Routine::Factor => {
                        cusolver::cusolverDnDpotrf(h, lower, int(n), pa, lda, pw, int(lwork), pi)
                    }
                    Routine::Invert => {
                        cusolver::cusolverDnDpotri(h, lower, int(n), pa, lda, pw, int(lwork), pi)
                    }
                }
            };
            status
                .result()
                .map_err(|e| GpuError::call("cusolverDn potrf/potri", e))?;
        }
        let code = self
            .stream
            .clone_dtoh(&info)
            .map_err(|e| GpuError::call("cuMemcpyDtoH", e))?;
        match code.first().copied().unwrap_or(0) {
            0 => Ok(Ok(())),
            bad if bad > 0 => Ok(Err(NotPositiveDefinite {
                pivot: bad as usize - 1,
            })),
            bad => Err(GpuError::call("cusolverDn", format!("info = {bad}"))),
        }
    }
}

/// The two cuSOLVER routines the backend uses.
#[derive(Debug, Clone, Copy)]
enum Routine {
    /// potrf: Cholesky factor.
    Factor,
    /// potri: inverse from the factor.
    Invert,
}
