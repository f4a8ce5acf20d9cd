//! The GPU's measured ceilings, for the benchmarks' lower bounds: cuBLAS GEMM rates in the
//! precisions the backend uses, and host-to-device copy bandwidth from pageable and from
//! registered memory. Measured in the same run as what is compared with them.

use super::{elapsed, GemmMath, Gpu, GpuError, Op, Operand, Output};

/// Measured rates.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct Peaks {
    /// GFLOP/s of an m × n × k f32 product (best of the repeats).
    pub f32_gflops: f64,
    /// The same in TF32 tensor-core arithmetic.
    pub tf32_gflops: f64,
    /// The same in f64.
    pub f64_gflops: f64,
    /// The shape used (m, n, k).
    pub shape: (usize, usize, usize),
    /// GB/s of one host-to-device copy of `copy_bytes` from pageable memory.
    pub h2d_pageable_gbps: f64,
    /// The same from memory registered with CUDA.
    pub h2d_registered_gbps: f64,
    /// Bytes of the timed copies.
    pub copy_bytes: usize,
}

/// Deterministic, non-zero test data (zeros can run faster than real data).
fn data<T: From<f32>>(n: usize, seed: usize) -> Vec<T> {
    (0..n)
        .map(|i| T::from((((i * 7 + seed * 13) % 17) as f32 - 8.0) / 8.0))
        .collect()
}

impl Gpu {
    /// GEMM rates for (m, n, k) and copy bandwidth for `copy_bytes`, best of `repeats`.
    pub fn measure_peaks(
        &mut self,
        (m, n, k): (usize, usize, usize),
        copy_bytes: usize,
        repeats: usize,
    ) -> Result<Peaks, GpuError> {
        self.bind()?;
        let flops = 2.0 * (m * n * k) as f64;
        let mut peaks = Peaks {
            shape: (m, n, k),
            copy_bytes,
            ..Peaks::default()
        };
        {
            let a = self.compute_upload(&data::<f32>(m * k, 1))?;
            let b = self.compute_upload(&data::<f32>(k * n, 2))?;
            let mut c = self.zeros::<f32>(m * n)?;
            for (math, out) in [
                (GemmMath::F32, &mut peaks.f32_gflops),
                (GemmMath::Tf32, &mut peaks.tf32_gflops),
            ] {
                let mut best = f64::INFINITY;
                for _ in 0..repeats.max(1) + 1 {
                    let start = self.mark()?;
                    self.blas.sgemm(
                        math,
                        Op::N,
                        Op::N,
                        (m, n, k),
                        1.0,
                        Operand {
                            buf: &a,
                            offset: 0,
                            ld: m,
                        },
                        Operand {
                            buf: &b,
                            offset: 0,
                            ld: k,
                        },
                        0.0,
                        Output {
                            buf: &mut c,
                            offset: 0,
                            ld: m,
                        },
                    )?;
                    let end = self.mark()?;
                    self.finish()?;
                    best = best.min(elapsed(&start, &end)?);
                }
                *out = flops / best / 1e9;
            }
        }
        {
            let a = self.compute_upload(&data::<f64>(m * k, 3))?;
            let b = self.compute_upload(&data::<f64>(k * n, 4))?;
            let mut c = self.zeros::<f64>(m * n)?;
            let mut best = f64::INFINITY;
            for _ in 0..repeats.max(1) + 1 {
                let start = self.mark()?;
                self.blas.dgemm(
                    Op::N,
                    Op::N,
                    (m, n, k),
                    1.0,
                    Operand {
                        buf: &a,
                        offset: 0,
                        ld: m,
                    },
                    Operand {
                        buf: &b,
                        offset: 0,
                        ld: k,
                    },
                    0.0,
                    Output {
                        buf: &mut c,
                        offset: 0,
                        ld: m,
                    },
                )?;
                let end = self.mark()?;
                self.finish()?;
                best = best.min(elapsed(&start, &end)?);
            }
            peaks.f64_gflops = flops / best / 1e9;
        }
        let host: Vec<u8> = data::<f32>(copy_bytes / 4, 5)
            .iter()
            .flat_map(|x: &f32| x.to_le_bytes())
            .collect();
        let mut dev = self.alloc::<u8>(host.len())?;
        for registered in [false, true] {
            if registered {
                self.register_host(&host, false);
            }
            let mut best = f64::INFINITY;
            for _ in 0..repeats.max(1) + 1 {
                let start = self.mark_copy()?;
                let _ = self.upload(&host, &mut dev, 0)?;
                let end = self.mark_copy()?;
                self.finish()?;
                best = best.min(elapsed(&start, &end)?);
            }
            let gbps = host.len() as f64 / best / 1e9;
            if registered {
                peaks.h2d_registered_gbps = gbps;
            } else {
                peaks.h2d_pageable_gbps = gbps;
            }
        }
        self.forget_host();
        Ok(peaks)
    }

    /// A device copy of `host` (synchronous).
    fn compute_upload<T: cudarc::driver::DeviceRepr>(
        &self,
        host: &[T],
    ) -> Result<super::DevBuf<T>, GpuError> {
        let mut buf = self.alloc::<T>(host.len())?;
        let up = self.upload(host, &mut buf, 0)?;
        self.wait(&up)?;
        self.finish()?;
        Ok(buf)
    }
}
