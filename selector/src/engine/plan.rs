//! How to compute a request: weight or function space, f32 or f64 cross products, and how
//! the candidates are cut into panels. Every choice is exact; they differ in cost only (and,
//! for f32, in round-off, see [`super::cross`]).
//!
//! The cost model counts floating-point operations of the phases that differ between the
//! two spaces (docs/design.md#cost-of-an-exact-ranking), with n_k = n_D + k·m observed rows at
//! step k:
//!
//! | phase | weight space | function space |
//! |---|---|---|
//! | conditioning | n_D d² + d³/3 | n_D² d + n_D³/3 |
//! | target variances (once) | N d² | N (2 n_D d + n_D²) |
//! | candidate transform, step k | 2 R d² (0 while L = I) | R (4 n_k d + 2 n_k²) |
//! | pick k | ~4 d² m (rank-m update) | 2 m n_k d + m n_k² (bordering) |
//!
//! The cross products (2·N·R·d per step) and the block Grams are the same in both.

use std::ops::Range;

use super::posterior::Space;

/// Precision of the cross-covariance products.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// f32 products (the large-request default; see `cross.rs` for the error bound).
    F32,
    /// f64 products.
    F64,
}

impl From<amf_bridge::view::ProductPrecision> for Precision {
    fn from(p: amf_bridge::view::ProductPrecision) -> Self {
        match p {
            amf_bridge::view::ProductPrecision::F32 => Precision::F32,
            amf_bridge::view::ProductPrecision::F64 => Precision::F64,
        }
    }
}

/// Knobs that change how, not what, the engine computes. Results depend on them only through
/// round-off (f32, summation order).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tuning {
    /// Representation of the posterior; `None` chooses the cheaper by the cost model.
    pub space: Option<Space>,
    /// Precision of the N·R·d cross products (and of the first step's R·d² quadratic forms of
    /// one-row `vtl`, `forms.rs`); `None` chooses f32 from `f32_min_flops` up.
    pub precision: Option<Precision>,
    /// With `precision: None`, requests whose cross products need at least this many
    /// floating-point operations use f32 (below it, f64 costs under ~20 ms).
    pub f32_min_flops: f64,
    /// Budget of one panel of transformed candidates (d × columns), in bytes. Smaller panels
    /// save memory and stream the targets once more per panel (the single-core GEMM rate is
    /// the same at 256, 512 and 768 columns: `cargo bench --bench kernels`). The default
    /// (3 MiB, ~750 columns at d = 1024 in f32) keeps W1's working memory at ~17% of the
    /// request (with 128 transform columns); 1 MiB saves ~1.5 MB more for ~10% more CPU time.
    pub panel_bytes: usize,
    /// Target rows per cross-product GEMM (per worker); the target-variance pass uses half.
    pub target_chunk: usize,
    /// Candidate columns per f64 staging buffer of the candidate transform (per worker):
    /// 128 and 256 run at the same single-core rate within the noise of the bench (±5%), and
    /// 128 saves d·128·8 bytes per worker (2 MB on W1's two workers).
    pub transform_columns: usize,
    /// When `amf` (or per-target `vtl`) would need more than this many flops for its cross
    /// products (B·2·N·R·d), the target rows are sampled by weight, stratified by task, to fit
    /// it (the `sampling` module); `None` (the default) is always exact. The outcome then
    /// has mode `Sampled` and a `SamplingSummary`; the profile has the full
    /// [`super::profile::SamplingReport`]. The service sets it from `engine.exact_budget_gflop`
    /// through [`super::options::EngineOptions`].
    pub exact_budget_flops: Option<f64>,
    /// GPU only: device memory for one chunk of the cross products E (targets × candidate
    /// columns); `None` takes what the memory budget leaves (up to 1 GiB). Small values make
    /// small requests use several target chunks and candidate panels (tests).
    pub gpu_cross_bytes: Option<usize>,
}

impl Default for Tuning {
    fn default() -> Self {
        Self {
            space: None,
            precision: None,
            f32_min_flops: 2e9,
            panel_bytes: 3 << 20,
            target_chunk: 256,
            transform_columns: 128,
            exact_budget_flops: None,
            gpu_cross_bytes: None,
        }
    }
}

/// Sizes the cost model needs.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Sizes {
    pub n_targets: usize,
    pub n_candidates: usize,
    pub dim: usize,
    pub n_conditioning: usize,
    /// Greedy steps that score (max(B, 1)).
    pub steps: usize,
    /// Rows added per pick (the largest block).
    pub pick_rows: usize,
    /// Whether target variances are needed (per-target objectives, diagnostics).
    pub target_variances: bool,
}

/// Estimated flops of the space-dependent phases, for each space.
pub(crate) fn space_cost(s: &Sizes, space: Space) -> f64 {
    let (n, r, d, nd) = (
        s.n_targets as f64,
        s.n_candidates as f64,
        s.dim as f64,
        s.n_conditioning as f64,
    );
    let m = s.pick_rows as f64;
    let tv = if s.target_variances { 1.0 } else { 0.0 };
    let mut total = 0.0;
    match space {
        Space::Weight => {
            if s.n_conditioning > 0 {
                total += nd * d * d + d * d * d / 3.0 + tv * n * d * d;
            }
            for k in 0..s.steps {
                if s.n_conditioning > 0 || k > 0 {
                    total += 2.0 * r * d * d;
                }
                if k + 1 < s.steps {
                    total += 4.0 * d * d * m;
                }
            }
        }
        Space::Function => {
            total += nd * nd * d + nd * nd * nd / 3.0 + tv * n * (2.0 * nd * d + nd * nd);
            for k in 0..s.steps {
                let nk = nd + k as f64 * m;
                total += r * (4.0 * nk * d + 2.0 * nk * nk);
                if k + 1 < s.steps {
                    total += 2.0 * m * nk * d + m * nk * nk + m * m * m / 3.0;
                }
            }
        }
    }
    total
}

/// The cheaper space by [`space_cost`] (weight space on a tie).
pub(crate) fn choose_space(s: &Sizes) -> Space {
    if space_cost(s, Space::Function) < space_cost(s, Space::Weight) {
        Space::Function
    } else {
        Space::Weight
    }
}

/// Flops of transforming candidate blocks of `sizes` rows (see [`super::candidates`]) with
/// `observed` rows in the posterior; `with_w` adds the second solve and the block solves.
pub(crate) fn transform_flops(
    space: Space,
    observed: usize,
    dim: usize,
    sizes: impl Iterator<Item = usize>,
    with_w: bool,
) -> f64 {
    let (n, d) = (observed as f64, dim as f64);
    let solves = if with_w { 2.0 } else { 1.0 };
    let mut total = 0.0;
    for m in sizes {
        let m = m as f64;
        total += m * m * d; // Gram
        total += match (space, observed) {
            (_, 0) => 0.0,
            (Space::Weight, _) => solves * m * d * d,
            (Space::Function, _) => solves * m * (2.0 * n * d + n * n) + m * m * n,
        };
        if with_w {
            total += m * m * m / 3.0 + m * m * d;
        }
    }
    total
}

/// Flops of v_a for `rows` columns.
pub(crate) fn variance_flops(space: Space, observed: usize, dim: usize, rows: usize) -> f64 {
    let (n, d, r) = (observed as f64, dim as f64, rows as f64);
    match (space, observed) {
        (_, 0) => 2.0 * r * d,
        (Space::Weight, _) => r * d * d + 2.0 * r * d,
        (Space::Function, _) => r * (2.0 * n * d + n * n + 2.0 * d),
    }
}

/// Flops of observing `m` rows when `observed` are already in.
pub(crate) fn observe_flops(space: Space, observed: usize, dim: usize, m: usize) -> f64 {
    let (n, d, m) = (observed as f64, dim as f64, m as f64);
    match (space, observed) {
        (Space::Weight, 0) => m * d * d + d * d * d / 3.0,
        (Space::Weight, _) => 2.0 * m * d * d,
        (Space::Function, _) => 2.0 * m * n * d + m * n * n + m * m * d + m * m * m / 3.0,
    }
}

/// Consecutive block ranges whose columns (rows of `blocks`) fit `max_columns` each, balanced
/// so that panels have similar widths; a block wider than the budget is a panel of its own.
pub(crate) fn panels(blocks: &[Range<usize>], max_columns: usize) -> Vec<Range<usize>> {
    let total: usize = blocks.iter().map(|b| b.len()).sum();
    if blocks.is_empty() {
        return Vec::new();
    }
    let n_panels = total.div_ceil(max_columns.max(1)).max(1);
    let target = total.div_ceil(n_panels);
    let mut out = Vec::new();
    let mut start = 0;
    let mut cols = 0;
    for (i, b) in blocks.iter().enumerate() {
        if cols > 0 && cols + b.len() > target {
            out.push(start..i);
            start = i;
            cols = 0;
        }
        cols += b.len();
    }
    out.push(start..blocks.len());
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sizes(n_conditioning: usize, dim: usize) -> Sizes {
        Sizes {
            n_targets: 20_000,
            n_candidates: 5_000,
            dim,
            n_conditioning,
            steps: 4,
            pick_rows: 50,
            target_variances: true,
        }
    }

    #[test]
    fn many_demonstrations_choose_weight_space_few_choose_function_space() {
        assert_eq!(choose_space(&sizes(2000, 1024)), Space::Weight);
        assert_eq!(choose_space(&sizes(100, 4096)), Space::Function);
        assert_eq!(choose_space(&sizes(0, 1024)), Space::Function);
        assert_eq!(choose_space(&sizes(20_000, 64)), Space::Weight);
    }

    #[test]
    fn panels_cover_blocks_in_order_within_budget() {
        let blocks: Vec<Range<usize>> = (0..10).map(|b| b * 50..(b + 1) * 50).collect();
        let p = panels(&blocks, 120);
        assert_eq!(p, vec![0..2, 2..4, 4..6, 6..8, 8..10]);
        assert_eq!(panels(&blocks, 10_000), vec![0..10]);
        // a block wider than the budget stands alone
        let wide = vec![0..5, 5..300, 300..301];
        assert_eq!(panels(&wide, 100), vec![0..1, 1..2, 2..3]);
        assert!(panels(&[], 100).is_empty());
    }
}
