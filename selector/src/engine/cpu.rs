//! A CPU-state fix-up after faer's GEMM kernels.
//!
//! faer's x86 matrix-multiply micro-kernels (hand-written AVX-512 assembly) return without
//! `vzeroupper`, leaving the upper halves of the vector registers dirty. Code compiled for the
//! x86-64 baseline then pays a state-transition penalty on every switch to and from VEX code:
//! measured here, a libm `ln_1p` went from ~10 ns to ~250 ns per call after one GEMM, which
//! made the per-target log terms of `amf` cost as much as the GEMMs. Issuing `vzeroupper`
//! after the GEMMs (through pulp's safe feature token, no `unsafe`) restores the fast path.
//! libm's `exp` is hit as hard (`cargo bench --bench kernels -- libm`: 4096 calls 47 µs clean,
//! 636 µs dirty), so the request handler, the pool's importance weights and the GP kernel
//! features clear the state on entry too.

use faer::traits::pulp::x86::V3;

/// Clears the upper vector state (a no-op on CPUs without AVX2).
pub(crate) fn clear_upper_state() {
    if let Some(v3) = V3::try_new() {
        v3.avx._mm256_zeroupper();
    }
}
