//! `vtl` through the target second moment.
//!
//! `vtl` is linear in the variance reductions, so Σ_a ω_a red_ab = Σ_a ω_a ‖Ŵ_bᵀφ_a‖² =
//! tr(Ŵ_bᵀ G Ŵ_b) with the raw target second moment G = Σ_a ω_a φ_a φ_aᵀ (d × d, computed once
//! with a triangular product): 2·R·d² per step (the product G·Ŵ) instead of 2·N·R·d. All f64.

use faer::linalg::matmul::matmul;
use faer::linalg::matmul::triangular::{self, BlockStructure};
use faer::Accum;

use super::candidates::Panel;
use super::dense::ColMat;
use super::elem::Elem;
use super::kernel;
use super::problem::Problem;

/// G = Σ_a ω_a φ_a φ_aᵀ of the raw embeddings (d × d, both triangles).
pub(crate) fn target_moment(p: &Problem<'_>) -> ColMat {
    const CHUNK: usize = 256;
    let (n, d) = (p.targets.rows, p.dim);
    let mut g = ColMat::zeros(d, d);
    let mut x = ColMat::zeros(d, CHUNK.min(n));
    let mut start = 0;
    while start < n {
        let end = n.min(start + CHUNK);
        kernel::load_weighted_columns(p.targets, start..end, 1.0, &p.target_weights, &mut x);
        let xs = x.first_cols(end - start);
        triangular::matmul(
            g.as_mut(),
            BlockStructure::TriangularLower,
            Accum::Add,
            xs,
            BlockStructure::Rectangular,
            xs.transpose(),
            BlockStructure::Rectangular,
            1.0,
            p.big_par,
        );
        start = end;
    }
    g.mirror_lower();
    g
}

/// gain_b = Σ_{j ∈ b} ŵ_jᵀ G ŵ_j for the blocks of an f64 panel.
pub(crate) fn gains<T: Elem>(p: &Problem<'_>, panel: &Panel<T>, g: &ColMat) -> Vec<f64> {
    let cols = panel.w.ncols();
    let mut w = ColMat::zeros(p.dim, cols);
    for j in 0..cols {
        for (o, x) in w.col_mut(j).iter_mut().zip(panel.w.col(j)) {
            *o = x.to_f64();
        }
    }
    let mut gw = ColMat::zeros(p.dim, cols);
    matmul(
        gw.as_mut(),
        Accum::Replace,
        g.as_ref(),
        w.as_ref(),
        1.0,
        p.big_par,
    );
    panel
        .blocks
        .clone()
        .map(|b| {
            panel
                .columns(p, b)
                .map(|j| {
                    w.col(j)
                        .iter()
                        .zip(gw.col(j))
                        .map(|(a, c)| a * c)
                        .sum::<f64>()
                })
                .sum::<f64>()
                .max(0.0)
        })
        .collect()
}
