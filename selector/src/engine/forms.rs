//! The candidates' quadratic forms q = uᵀGu with the target second moment G, in f64 or in f32
//! with a per-candidate error bound.
//!
//! The one-row `vtl` path ([`super::single`]) needs q_b for every candidate once (R·d² flops,
//! activeft's problem: 2.6 GFLOP, most of its work) and then only rank-one updates in f64. In
//! f64 that product runs at the f64 GEMM rate; [`Forms32`] runs it at the f32 rate and
//! returns, with each q̂_b, a bound E_b ≥ |q̂_b − q_b| that holds whatever the summation order
//! of the f32 product (the standard bound for dot products, γ_k = k·u/(1 − k·u), u = 2⁻²⁴):
//!
//! * factor form, q = ‖L_Gᵀx‖²: every entry of the product is a length-d dot product of f32
//!   numbers that are within u of L_G and x, so ‖ŷ − y‖ ≤ γ_{d+3}·‖|L_G|ᵀ|x|‖ ≤
//!   γ_{d+3}·‖L_G‖_F·‖x‖ =: e, and |‖ŷ‖² − ‖y‖²| ≤ e·(2‖ŷ‖ + e);
//! * full form, q = xᵀ(Gx): |q̂ − q| ≤ γ_{d+4}·|x|ᵀ|G||x| ≤ γ_{d+4}·‖G‖_F·‖x‖²;
//!
//! plus the f64 summation of the d terms (γ_{d+1} of f64, relative). The bound is worst case:
//! on activeft's problem it is ~8e-5 of q, the observed error ~1e-7 (median) and 1e-6 (max).
//! The greedy uses the bounds to decide which picks it may take from f32 values and which
//! candidates to recompute in f64 first (`single.rs`).

use faer::linalg::matmul::matmul;
use faer::linalg::matmul::triangular::{self, BlockStructure};
use faer::{Accum, Par};

use super::cpu;
use super::dense::ColMat;
use super::lanes;
use super::posterior::cholesky_lower;

/// γ_k = k·u/(1 − k·u) for unit round-off `u`: the relative error bound of a k-term sum of
/// products computed in that precision.
fn gamma(k: usize, u: f64) -> f64 {
    let ku = k as f64 * u;
    ku / (1.0 - ku)
}

/// Unit round-off of f32 and f64.
const U32: f64 = 1.0 / (1u64 << 24) as f64;
const U64: f64 = f64::EPSILON / 2.0;

/// The target second moment G, as its Cholesky factor L_G when G is positive definite (the
/// quadratic forms xᵀGx = ‖L_Gᵀx‖² then cost half a product), else G itself.
pub(crate) enum Moment {
    Factor(ColMat),
    Full(ColMat),
}

impl Moment {
    /// Factors `g` with `par` (over both cores the 512 × 512 factor of activeft's problem
    /// takes about 1 ms less than on one).
    pub(crate) fn new(mut g: ColMat, par: Par) -> Self {
        let full = g.clone();
        match cholesky_lower(g.as_mut(), par) {
            Ok(()) => Moment::Factor(g),
            Err(_) => Moment::Full(full),
        }
    }

    pub(crate) fn bytes(&self) -> usize {
        match self {
            Moment::Factor(m) | Moment::Full(m) => m.bytes(),
        }
    }

    /// Flops of the quadratic forms of `cols` columns.
    pub(crate) fn form_flops(&self, d: usize, cols: usize) -> f64 {
        let full = 2.0 * (cols * d * d) as f64;
        match self {
            Moment::Factor(_) => full / 2.0,
            Moment::Full(_) => full,
        }
    }

    /// x_jᵀ G x_j of the first `len` columns of `x`; `work` (same shape) is clobbered.
    pub(crate) fn quadratic_forms(&self, x: &ColMat, work: &mut ColMat, len: usize) -> Vec<f64> {
        let xs = x.first_cols(len);
        match self {
            Moment::Factor(l) => triangular::matmul(
                work.first_cols_mut(len),
                BlockStructure::Rectangular,
                Accum::Replace,
                l.as_ref().transpose(),
                BlockStructure::TriangularUpper,
                xs,
                BlockStructure::Rectangular,
                1.0,
                Par::Seq,
            ),
            Moment::Full(g) => matmul(
                work.first_cols_mut(len),
                Accum::Replace,
                g.as_ref(),
                xs,
                1.0,
                Par::Seq,
            ),
        }
        cpu::clear_upper_state();
        (0..len)
            .map(|j| match self {
                // ‖L_Gᵀx‖² or xᵀ(Gx).
                Moment::Factor(_) => lanes::sum_squares(work.col(j)),
                Moment::Full(_) => lanes::dot(x.col(j), work.col(j)),
            })
            .collect()
    }

    /// G u (a d × 1 column).
    pub(crate) fn apply(&self, u: &ColMat) -> ColMat {
        let d = u.nrows();
        let mut h = ColMat::zeros(d, 1);
        match self {
            Moment::Factor(l) => {
                let mut y = ColMat::zeros(d, 1);
                triangular::matmul(
                    y.as_mut(),
                    BlockStructure::Rectangular,
                    Accum::Replace,
                    l.as_ref().transpose(),
                    BlockStructure::TriangularUpper,
                    u.as_ref(),
                    BlockStructure::Rectangular,
                    1.0,
                    Par::Seq,
                );
                triangular::matmul(
                    h.as_mut(),
                    BlockStructure::Rectangular,
                    Accum::Replace,
                    l.as_ref(),
                    BlockStructure::TriangularLower,
                    y.as_ref(),
                    BlockStructure::Rectangular,
                    1.0,
                    Par::Seq,
                );
            }
            Moment::Full(g) => {
                matmul(
                    h.as_mut(),
                    Accum::Replace,
                    g.as_ref(),
                    u.as_ref(),
                    1.0,
                    Par::Seq,
                );
            }
        }
        cpu::clear_upper_state();
        h
    }
}

/// The moment's matrix (L_G or G) rounded to f32 with its Frobenius norm (in f64), for the
/// forms of requests whose products run in f32 (`plan::Precision`).
pub(crate) struct Forms32 {
    m: ColMat<f32>,
    factor: bool,
    frobenius: f64,
}

/// One candidate's form in f32: the value q̂ (f64) and the bound E ≥ |q̂ − q| (`inf` when the
/// f32 numbers overflowed: the caller computes that form in f64).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Form32 {
    pub q: f64,
    pub bound: f64,
}

impl Forms32 {
    pub(crate) fn new(g: &Moment) -> Self {
        let (src, factor) = match g {
            Moment::Factor(l) => (l, true),
            Moment::Full(g) => (g, false),
        };
        let d = src.nrows();
        let mut m = ColMat::<f32>::zeros(d, d);
        let mut frobenius = 0.0;
        for j in 0..d {
            // A factor's strictly upper part still holds G (the factorisation is in place):
            // it stays 0 here, since the block-row product below multiplies it.
            let from = if factor { j } else { 0 };
            let col = &src.col(j)[from..];
            frobenius += lanes::sum_squares(col);
            for (o, x) in m.col_mut(j)[from..].iter_mut().zip(col) {
                *o = *x as f32;
            }
        }
        Self {
            m,
            factor,
            frobenius: frobenius.sqrt(),
        }
    }

    pub(crate) fn bytes(&self) -> usize {
        self.m.bytes()
    }

    /// x_jᵀ G x_j of the first `len` columns of `x` (f64, rounded into `x32`) with their
    /// bounds (module documentation); `work` is clobbered.
    pub(crate) fn quadratic_forms(
        &self,
        x: &ColMat,
        x32: &mut ColMat<f32>,
        work: &mut ColMat<f32>,
        len: usize,
    ) -> Vec<Form32> {
        for j in 0..len {
            lanes::scale_round(x.col(j), 1.0, x32.col_mut(j));
        }
        let xs = x32.first_cols(len);
        if self.factor {
            // L_Gᵀx by block rows of L_Gᵀ (upper triangular), each a plain GEMM over the
            // columns from its diagonal block on (the zeros below that block's diagonal are
            // multiplied too): 1.1·d² instead of d² flops, but at ~70 GFLOP/s on one core
            // against ~50 for faer's triangular product (d = 512, 128 columns).
            const ROWS: usize = 64;
            let (d, lt) = (x.nrows(), self.m.as_ref().transpose());
            let mut out = work.first_cols_mut(len);
            for i0 in (0..d).step_by(ROWS) {
                let rows = ROWS.min(d - i0);
                matmul(
                    out.as_mut().subrows_mut(i0, rows),
                    Accum::Replace,
                    lt.subrows(i0, rows).subcols(i0, d - i0),
                    xs.subrows(i0, d - i0),
                    1.0f32,
                    Par::Seq,
                );
            }
        } else {
            matmul(
                work.first_cols_mut(len),
                Accum::Replace,
                self.m.as_ref(),
                xs,
                1.0f32,
                Par::Seq,
            );
        }
        cpu::clear_upper_state();
        (0..len)
            .map(|j| {
                let norm = lanes::sum_squares(x.col(j)).sqrt();
                if self.factor {
                    let q = lanes::sum_squares_f32(work.col(j));
                    self.factor_bound(q, norm, x.nrows())
                } else {
                    let q = lanes::dot_f32(x32.col(j), work.col(j));
                    self.full_bound(q, norm, x.nrows())
                }
            })
            .collect()
    }

    /// Gradual underflow: each of the d f32 products and sums of an entry may lose up to the
    /// smallest subnormal, and so may each rounded input; an absolute term per entry.
    fn underflow(&self, d: usize) -> f64 {
        const SMALLEST: f64 = 1.401_298_464_324_817e-45; // 2⁻¹⁴⁹
        3.0 * d as f64 * SMALLEST * (1.0 + self.frobenius)
    }

    /// q̂ = ‖ŷ‖² with ‖ŷ − y‖ ≤ e = γ_{d+3}·‖L_G‖_F·‖x‖ (+ underflow).
    fn factor_bound(&self, q: f64, norm: f64, d: usize) -> Form32 {
        let e = gamma(d + 3, U32) * self.frobenius * norm + self.underflow(d) * (d as f64).sqrt();
        let bound = e * (2.0 * q.sqrt() + e) + gamma(d + 1, U64) * q;
        Form32::checked(q, bound)
    }

    /// q̂ = x̂ᵀ(Ĝx̂) with |q̂ − q| ≤ γ_{d+4}·‖G‖_F·‖x‖² (+ underflow).
    fn full_bound(&self, q: f64, norm: f64, d: usize) -> Form32 {
        let bound = gamma(d + 4, U32) * self.frobenius * norm * norm
            + self.underflow(d) * d as f64 * norm
            + gamma(d + 1, U64) * q.abs();
        Form32::checked(q, bound)
    }
}

impl Form32 {
    fn checked(q: f64, bound: f64) -> Self {
        if q.is_finite() && bound.is_finite() {
            Self { q, bound }
        } else {
            Self {
                q: f64::NAN,
                bound: f64::INFINITY,
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A d×d moment G = AᵀA (+ a rank-deficient one), candidates of mixed norms: every f32
    /// form is within its bound of the f64 form, and the bound is not vacuous (below 1e-3 of
    /// q for these well-scaled rows).
    #[test]
    fn f32_forms_are_within_their_bounds_of_the_f64_forms() {
        let mut state = 7u64;
        let mut unif = move || {
            state = state
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1);
            (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        for (d, n, cols) in [(5, 12, 9), (64, 200, 40), (130, 90, 33)] {
            let mut a = ColMat::zeros(d, n);
            for j in 0..n {
                for v in a.col_mut(j) {
                    *v = unif();
                }
            }
            let mut g = ColMat::zeros(d, d);
            for i in 0..d {
                for k in 0..d {
                    let s: f64 = (0..n).map(|j| a.col(j)[i] * a.col(j)[k]).sum();
                    g.col_mut(k)[i] = s;
                }
            }
            let moment = Moment::new(g, Par::Seq);
            assert_eq!(matches!(moment, Moment::Factor(_)), n >= d, "d={d} n={n}");
            let forms = Forms32::new(&moment);
            let mut x = ColMat::zeros(d, cols);
            for j in 0..cols {
                let scale = [1e-3, 1.0, 1e4][j % 3];
                for v in x.col_mut(j) {
                    *v = scale * unif();
                }
            }
            let (mut x32, mut w32) = (ColMat::<f32>::zeros(d, cols), ColMat::<f32>::zeros(d, cols));
            let got = forms.quadratic_forms(&x, &mut x32, &mut w32, cols);
            let mut work = ColMat::zeros(d, cols);
            let want = moment.quadratic_forms(&x, &mut work, cols);
            for (j, (f, q)) in got.iter().zip(&want).enumerate() {
                assert!(
                    (f.q - q).abs() <= f.bound,
                    "d={d} column {j}: |{} − {q}| > {}",
                    f.q,
                    f.bound
                );
                if n >= d {
                    assert!(
                        f.bound <= 1e-3 * q,
                        "d={d} column {j}: bound {} of {q}",
                        f.bound
                    );
                }
            }
        }
    }

    /// Rows whose f32 products overflow give no value and an infinite bound.
    #[test]
    fn overflowing_f32_forms_ask_for_f64() {
        let d = 4;
        let mut g = ColMat::zeros(d, d);
        for i in 0..d {
            g.col_mut(i)[i] = 1.0;
        }
        let forms = Forms32::new(&Moment::new(g, Par::Seq));
        let mut x = ColMat::zeros(d, 1);
        x.col_mut(0).fill(1e39);
        let (mut x32, mut w32) = (ColMat::<f32>::zeros(d, 1), ColMat::<f32>::zeros(d, 1));
        let f = forms.quadratic_forms(&x, &mut x32, &mut w32, 1)[0];
        assert!(f.q.is_nan() && f.bound == f64::INFINITY, "{f:?}");
    }
}
