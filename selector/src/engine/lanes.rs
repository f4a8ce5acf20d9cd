//! Vectorised row kernels: f32 request rows against f64 vectors, and f64 dot products.
//!
//! The crate is compiled for the x86-64 baseline (SSE2), so plain loops over f32 rows turn
//! into one-element-at-a-time conversions: the one-row `vtl` scan ran at ~1.5 GFLOP/s that
//! way. Each dot product here sums in eight independent lanes (a fixed order) and has two
//! forms with the same arithmetic: one written with pulp's AVX2+FMA vectors (4 lanes × 2),
//! run inside its safe token (`V3::vectorize`: runtime dispatch, no `unsafe`) when the CPU
//! has it, and a portable one otherwise. The conversions are plain loops compiled under the
//! same token. On a given machine the result is deterministic; between a machine with FMA
//! and one without it differs by rounding only (fused vs separate multiply-add).

use faer::traits::pulp::x86::V3;
use faer::traits::pulp::{as_arrays, f32x4, f64x4};

use super::elem::Elem;

/// a·b + c, fused when the kernel runs with FMA.
#[inline(always)]
fn madd<const FMA: bool>(a: f64, b: f64, c: f64) -> f64 {
    if FMA {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

/// Runs `kernel::<true>` under AVX2+FMA when available, else `kernel::<false>`.
macro_rules! dispatch {
    ($kernel:ident ( $($arg:expr),* )) => {
        match V3::try_new() {
            Some(v3) => v3.vectorize(
                #[inline(always)]
                || $kernel::<true>($($arg),*),
            ),
            None => $kernel::<false>($($arg),*),
        }
    };
}

#[inline(always)]
fn dot_kernel<const FMA: bool>(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0.0f64; 8];
    let (a8, a_tail) = a.split_at(n / 8 * 8);
    let (b8, b_tail) = b.split_at(n / 8 * 8);
    for (x, y) in a8.chunks_exact(8).zip(b8.chunks_exact(8)) {
        for l in 0..8 {
            acc[l] = madd::<FMA>(x[l], y[l], acc[l]);
        }
    }
    let mut tail = 0.0;
    for (x, y) in a_tail.iter().zip(b_tail) {
        tail = madd::<FMA>(*x, *y, tail);
    }
    fold(acc) + tail
}

/// [`dot_kernel::<true>`] in AVX2 registers: lanes 0–3 in `lo`, 4–7 in `hi`.
#[inline(always)]
fn dot_v3(v3: V3, a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let body = n / 8 * 8;
    let (a4, _) = as_arrays::<4, f64>(&a[..body]);
    let (b4, _) = as_arrays::<4, f64>(&b[..body]);
    let (mut lo, mut hi) = (v3.splat_f64x4(0.0), v3.splat_f64x4(0.0));
    for (x, y) in a4.chunks_exact(2).zip(b4.chunks_exact(2)) {
        lo = v3.mul_add_f64x4(f64s(x[0]), f64s(y[0]), lo);
        hi = v3.mul_add_f64x4(f64s(x[1]), f64s(y[1]), hi);
    }
    let mut tail = 0.0;
    for (x, y) in a[body..n].iter().zip(&b[body..n]) {
        tail = x.mul_add(*y, tail);
    }
    fold(lanes(lo, hi)) + tail
}

/// Σ a_i b_i over the common length.
pub(crate) fn dot(a: &[f64], b: &[f64]) -> f64 {
    match V3::try_new() {
        Some(v3) => v3.vectorize(
            #[inline(always)]
            || dot_v3(v3, a, b),
        ),
        None => dot_kernel::<false>(a, b),
    }
}

/// Σ a_i².
pub(crate) fn sum_squares(a: &[f64]) -> f64 {
    dot(a, a)
}

#[inline(always)]
fn dot_f32_kernel<const FMA: bool>(a: &[f32], b: &[f32]) -> f64 {
    let n = a.len().min(b.len());
    let mut acc = [0.0f64; 8];
    let (a8, a_tail) = a[..n].split_at(n / 8 * 8);
    let (b8, b_tail) = b[..n].split_at(n / 8 * 8);
    for (x, y) in a8.chunks_exact(8).zip(b8.chunks_exact(8)) {
        for l in 0..8 {
            acc[l] = madd::<FMA>(f64::from(x[l]), f64::from(y[l]), acc[l]);
        }
    }
    let mut tail = 0.0;
    for (x, y) in a_tail.iter().zip(b_tail) {
        tail = madd::<FMA>(f64::from(*x), f64::from(*y), tail);
    }
    fold(acc) + tail
}

/// Σ a_i b_i of two f32 vectors, each product and the sum in f64 (the conversions are exact).
pub(crate) fn dot_f32(a: &[f32], b: &[f32]) -> f64 {
    dispatch!(dot_f32_kernel(a, b))
}

/// Σ a_i² of an f32 vector, in f64.
pub(crate) fn sum_squares_f32(a: &[f32]) -> f64 {
    dot_f32(a, a)
}

#[inline(always)]
fn dots2_kernel<const FMA: bool>(row: &[f32], u: &[f64], t: &[f64]) -> (f64, f64) {
    let n = row.len().min(u.len()).min(t.len());
    let (row, u, t) = (&row[..n], &u[..n], &t[..n]);
    let mut a = [0.0f64; 8];
    let mut m = [0.0f64; 8];
    let body = n / 8 * 8;
    for ((r, uu), tt) in row[..body]
        .chunks_exact(8)
        .zip(u[..body].chunks_exact(8))
        .zip(t[..body].chunks_exact(8))
    {
        for l in 0..8 {
            let x = f64::from(r[l]);
            a[l] = madd::<FMA>(x, uu[l], a[l]);
            m[l] = madd::<FMA>(x, tt[l], m[l]);
        }
    }
    let (mut ta, mut tm) = (0.0, 0.0);
    for i in body..n {
        let x = f64::from(row[i]);
        ta = madd::<FMA>(x, u[i], ta);
        tm = madd::<FMA>(x, t[i], tm);
    }
    (fold(a) + ta, fold(m) + tm)
}

/// [`dots2_kernel::<true>`] in AVX2 registers.
#[inline(always)]
fn dots2_v3(v3: V3, row: &[f32], u: &[f64], t: &[f64]) -> (f64, f64) {
    let n = row.len().min(u.len()).min(t.len());
    let body = n / 8 * 8;
    let (r4, _) = as_arrays::<4, f32>(&row[..body]);
    let (u4, _) = as_arrays::<4, f64>(&u[..body]);
    let (t4, _) = as_arrays::<4, f64>(&t[..body]);
    let zero = v3.splat_f64x4(0.0);
    let (mut a_lo, mut a_hi, mut m_lo, mut m_hi) = (zero, zero, zero, zero);
    for ((r, uu), tt) in r4
        .chunks_exact(2)
        .zip(u4.chunks_exact(2))
        .zip(t4.chunks_exact(2))
    {
        let x_lo = v3.convert_f32x4_to_f64x4(f32x4(r[0][0], r[0][1], r[0][2], r[0][3]));
        let x_hi = v3.convert_f32x4_to_f64x4(f32x4(r[1][0], r[1][1], r[1][2], r[1][3]));
        a_lo = v3.mul_add_f64x4(x_lo, f64s(uu[0]), a_lo);
        a_hi = v3.mul_add_f64x4(x_hi, f64s(uu[1]), a_hi);
        m_lo = v3.mul_add_f64x4(x_lo, f64s(tt[0]), m_lo);
        m_hi = v3.mul_add_f64x4(x_hi, f64s(tt[1]), m_hi);
    }
    let (mut ta, mut tm) = (0.0, 0.0);
    for i in body..n {
        let x = f64::from(row[i]);
        ta = x.mul_add(u[i], ta);
        tm = x.mul_add(t[i], tm);
    }
    (fold(lanes(a_lo, a_hi)) + ta, fold(lanes(m_lo, m_hi)) + tm)
}

/// (φ·u, φ·t) of one raw f32 row against two f64 vectors, accumulated in f64: both dot
/// products of a row in one pass over it.
pub(crate) fn dots2(row: &[f32], u: &[f64], t: &[f64]) -> (f64, f64) {
    match V3::try_new() {
        Some(v3) => v3.vectorize(
            #[inline(always)]
            || dots2_v3(v3, row, u, t),
        ),
        None => dots2_kernel::<false>(row, u, t),
    }
}

#[inline(always)]
fn scale_kernel<const FMA: bool>(src: &[f32], scale: f64, dst: &mut [f64]) {
    for (o, &x) in dst.iter_mut().zip(src) {
        *o = scale * f64::from(x);
    }
}

/// dst_i = scale·src_i (f32 → f64) over the common length.
pub(crate) fn scale_into(src: &[f32], scale: f64, dst: &mut [f64]) {
    dispatch!(scale_kernel(src, scale, dst))
}

#[inline(always)]
fn round_kernel<T: Elem, const FMA: bool>(src: &[f64], scale: f64, dst: &mut [T]) {
    for (o, &x) in dst.iter_mut().zip(src) {
        *o = T::from_f64(scale * x);
    }
}

/// dst_i = scale·src_i, rounded to the element type of `dst`, over the common length.
pub(crate) fn scale_round<T: Elem>(src: &[f64], scale: f64, dst: &mut [T]) {
    match V3::try_new() {
        Some(v3) => v3.vectorize(
            #[inline(always)]
            || round_kernel::<T, true>(src, scale, dst),
        ),
        None => round_kernel::<T, false>(src, scale, dst),
    }
}

#[inline(always)]
fn f64s(x: [f64; 4]) -> f64x4 {
    f64x4(x[0], x[1], x[2], x[3])
}

/// The eight lanes of two AVX2 accumulators, in the portable kernels' order.
#[inline(always)]
fn lanes(lo: f64x4, hi: f64x4) -> [f64; 8] {
    [lo.0, lo.1, lo.2, lo.3, hi.0, hi.1, hi.2, hi.3]
}

/// The eight lanes summed pairwise (a fixed order).
#[inline(always)]
fn fold(l: [f64; 8]) -> f64 {
    ((l[0] + l[4]) + (l[2] + l[6])) + ((l[1] + l[5]) + (l[3] + l[7]))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every kernel, on lengths around the lane width, against a plain f64 sum (both the
    /// dispatched path and the portable one).
    #[test]
    fn kernels_match_plain_sums() {
        for n in [0usize, 1, 7, 8, 9, 15, 16, 17, 63, 512, 1027] {
            let row: Vec<f32> = (0..n)
                .map(|i| ((i * 37 % 29) as f32 - 14.0) / 7.0)
                .collect();
            let u: Vec<f64> = (0..n).map(|i| ((i * 11 % 13) as f64 - 6.0) / 3.0).collect();
            let t: Vec<f64> = (0..n).map(|i| ((i * 5 % 17) as f64 - 8.0) / 9.0).collect();
            let want_a: f64 = row.iter().zip(&u).map(|(&x, y)| f64::from(x) * y).sum();
            let want_m: f64 = row.iter().zip(&t).map(|(&x, y)| f64::from(x) * y).sum();
            let close = |got: f64, want: f64| (got - want).abs() <= 1e-12 * (1.0 + want.abs());
            for (a, m) in [
                dots2(&row, &u, &t),
                dots2_kernel::<false>(&row, &u, &t),
                dots2_kernel::<true>(&row, &u, &t),
            ] {
                assert!(close(a, want_a) && close(m, want_m), "n={n}: {a} {m}");
            }
            if let Some(v3) = V3::try_new() {
                // The AVX2 form is the portable FMA kernel, bit for bit.
                let fused = dots2_kernel::<true>(&row, &u, &t);
                assert_eq!(v3.vectorize(|| dots2_v3(v3, &row, &u, &t)), fused, "n={n}");
                let fused = dot_kernel::<true>(&u, &t);
                assert_eq!(v3.vectorize(|| dot_v3(v3, &u, &t)), fused, "n={n}");
            }
            let want: f64 = u.iter().zip(&t).map(|(a, b)| a * b).sum();
            assert!(close(dot(&u, &t), want), "n={n}");
            let want: f64 = u.iter().map(|a| a * a).sum();
            assert!(close(sum_squares(&u), want), "n={n}");
            let want: f64 = row.iter().map(|&x| f64::from(x) * f64::from(x)).sum();
            assert!(close(sum_squares_f32(&row), want), "n={n}");
            assert!(close(dot_f32_kernel::<false>(&row, &row), want), "n={n}");
            let mut out = vec![0.0; n];
            scale_into(&row, 0.5, &mut out);
            assert!(out.iter().zip(&row).all(|(o, &x)| *o == 0.5 * f64::from(x)));
            let mut rounded = vec![0.0f32; n];
            scale_round(&u, 0.25, &mut rounded);
            assert!(rounded.iter().zip(&u).all(|(o, x)| *o == (0.25 * x) as f32));
        }
    }
}
