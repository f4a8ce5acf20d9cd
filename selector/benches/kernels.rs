//! Micro-benchmarks of the engine's kernels (criterion), on W1's dimension (d = 1,024) with
//! few rows, one core each: conditioning, candidate transform, cross pass per panel width,
//! rank-m update, pivoted Cholesky of an RBF kernel, and libm `ln_1p`/`exp` after a faer GEMM
//! with and without the vector-state fix-up.
//!
//! ```text
//! cargo bench -p amf-selector --bench kernels -- --quick
//! ```
//!
//! Throughputs are in floating-point operations per second ("elem/s" = flop/s).

use std::hint::black_box;
use std::time::Duration;

use amf_bridge::view::Kernel;
use amf_selector::engine::bench::{clear_upper_state, Data, Prepared};
use amf_selector::gp::cholesky::pivoted_cholesky;
use amf_selector::gp::kernel::Factor;
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, Par};

const D: usize = 1024;
const N: usize = 2048;
const BLOCK_ROWS: usize = 50;
const BLOCKS: usize = 15;
const N_COND: usize = 512;

fn engine_kernels(c: &mut Criterion) {
    let data = Data::new(N, BLOCKS, BLOCK_ROWS, D, N_COND);
    let req = data.view();
    let (d, nd) = (D as f64, N_COND as f64);

    let prep = Prepared::new(&req, 3 << 20, 256).expect("prepare");
    let mut g = c.benchmark_group("engine");
    g.throughput(Throughput::Elements((nd * d * d + d * d * d / 3.0) as u64));
    g.bench_function("conditioning (n_D=512, d=1024)", |b| {
        b.iter(|| prep.condition().expect("condition"))
    });
    let cols = prep.panel_columns() as f64;
    // P⁻¹Ψ (two triangular solves), Grams, Cholesky, one more solve.
    let m = BLOCK_ROWS as f64;
    g.throughput(Throughput::Elements(
        (2.0 * cols * d * d + cols * m * d) as u64,
    ));
    g.bench_function(
        format!("candidate transform ({cols} columns, sub-panels of 256)"),
        |b| b.iter(|| prep.transform_panel().expect("transform")),
    );
    let narrow = Prepared::new(&req, 3 << 20, 128).expect("prepare");
    g.bench_function(
        format!("candidate transform ({cols} columns, sub-panels of 128)"),
        |b| b.iter(|| narrow.transform_panel().expect("transform")),
    );
    g.throughput(Throughput::Elements((2.0 * m * d * d) as u64));
    g.bench_function("rank-m update (m=50)", |b| {
        b.iter(|| prep.rank_m_update().expect("update"))
    });
    g.finish();

    let mut g = c.benchmark_group("cross pass, one core (N=2048, d=1024)");
    for width in [256usize, 512, 768] {
        // Blocks of 32 rows filling exactly one panel of `width` columns.
        let data = Data::new(N, width / 32, 32, D, N_COND);
        let req = data.view();
        let prep = Prepared::new(&req, width * D * 4, 256).expect("prepare");
        let cols = prep.panel_columns();
        g.throughput(Throughput::Elements((2 * N * cols * D) as u64));
        g.bench_with_input(BenchmarkId::new("panel columns", cols), &prep, |b, prep| {
            b.iter(|| black_box(prep.cross_panel().expect("cross")))
        });
    }
    g.finish();
}

fn pivoted(c: &mut Criterion) {
    let (n, ds) = (2000, 6);
    let points: Vec<f32> = (0..n * ds)
        .map(|i| ((i * 7919) % 1000) as f32 / 1000.0)
        .collect();
    let kernel = Factor::new(Kernel::Rbf, 0.5);
    let diag = vec![1.0; n];
    let a = Mat::<f32>::from_fn(96, 256, |i, j| ((i + j) % 7) as f32);
    let bm = Mat::<f32>::from_fn(256, 64, |i, j| ((i * j) % 5) as f32);
    let mut dst = Mat::<f32>::zeros(96, 64);
    let mut g = c.benchmark_group("gp");
    for clear in [false, true] {
        let label = if clear { "vzeroupper" } else { "dirty" };
        g.bench_function(
            format!("pivoted Cholesky (n=2000, rank<=256, RBF) after a GEMM, {label}"),
            |b| {
                b.iter(|| {
                    matmul(
                        dst.as_mut(),
                        Accum::Replace,
                        a.as_ref(),
                        bm.as_ref(),
                        1.0,
                        Par::Seq,
                    );
                    if clear {
                        clear_upper_state();
                    }
                    pivoted_cholesky(
                        &diag,
                        |p, out| {
                            let a = &points[p * ds..(p + 1) * ds];
                            for (i, o) in out.iter_mut().enumerate() {
                                *o = kernel.eval(a, &points[i * ds..(i + 1) * ds]);
                            }
                        },
                        1e-10,
                        256,
                    )
                    .rank
                })
            },
        );
    }
    g.finish();
}

/// libm after faer's AVX-512 GEMM kernels: 4096 `ln_1p` (the `amf` gain terms) or `exp` (the
/// importance weights and GP kernels) right after a small GEMM, with and without clearing the
/// upper vector state first.
fn libm_after_gemm(c: &mut Criterion) {
    let a = Mat::<f32>::from_fn(96, 256, |i, j| ((i + j) % 7) as f32);
    let bm = Mat::<f32>::from_fn(256, 64, |i, j| ((i * j) % 5) as f32);
    let mut dst = Mat::<f32>::zeros(96, 64);
    let xs: Vec<f64> = (0..4096).map(|i| 1e-3 * i as f64).collect();
    let mut g = c.benchmark_group("libm after GEMM (4096 calls)");
    for clear in [false, true] {
        for (name, f) in [
            ("ln_1p", f64::ln_1p as fn(f64) -> f64),
            ("exp", |x: f64| (-x).exp()),
        ] {
            let label = if clear { "vzeroupper" } else { "dirty" };
            g.bench_function(format!("{name}, {label}"), |b| {
                b.iter(|| {
                    matmul(
                        dst.as_mut(),
                        Accum::Replace,
                        a.as_ref(),
                        bm.as_ref(),
                        1.0,
                        Par::Seq,
                    );
                    if clear {
                        clear_upper_state();
                    }
                    xs.iter().map(|&x| f(black_box(x))).sum::<f64>()
                })
            });
        }
    }
    g.finish();
}

criterion_group! {
    name = kernels;
    config = Criterion::default()
        .sample_size(10)
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_secs(2));
    targets = engine_kernels, pivoted, libm_after_gemm
}
criterion_main!(kernels);
