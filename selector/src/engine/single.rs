//! `vtl` over one-row candidate blocks, updated incrementally between greedy steps.
//!
//! When every block is a single row ψ_b (one candidate state per block, as in activeft's
//! VTL), gain_b = Σ_a ω_a red_ab = s²·q_b/(c_b + ρ²) with u_b = P⁻¹ψ_b, c_b = ψ_bᵀu_b (the
//! candidate's posterior variance) and q_b = u_bᵀ G u_b (G = Σ_a ω_a φ_a φ_aᵀ, the raw target
//! second moment of [`super::moment`]). Observing a pick j with σ_j = c_j + ρ² changes P⁻¹ by
//! the rank one −u_j u_jᵀ/σ_j (Sherman–Morrison), so with k_jb = u_jᵀψ_b and
//! m_b = u_jᵀ G u_b:
//!
//!   c_b ← c_b − k_jb²/σ_j,   q_b ← q_b − 2β_b m_b + β_b² q_j,   β_b = k_jb/σ_j.
//!
//! Both k_jb and m_b are dot products of the raw candidate rows with two d-vectors (u_j and
//! t_j = P⁻¹G u_j), so a step after the first costs O(R·d + d²) instead of the 2·R·d² of
//! re-transforming every candidate, and no d × R matrix is ever held: one pass over the f32
//! candidate rows, both products of a row together in AVX2 registers ([`super::lanes`]),
//! split over the cores by row chunks (activeft's problem: 20 MB per step, from the L3 cache). P⁻¹x is the conditioned
//! posterior's solve minus the picks' rank-one terms Σ_i g_i (g_iᵀx)/σ_i. The first step is the
//! full transform (f64), as in [`super::gains`]. Exact: the same quantities as the general path,
//! in a different order of operations.

use std::ops::Range;
use std::time::Instant;

use faer::linalg::matmul::matmul;
use faer::linalg::matmul::triangular::{self, BlockStructure};
use faer::{Accum, Par};

use amf_bridge::view::Objective;

use super::cpu;
use super::dense::ColMat;
use super::error::EngineError;
use super::gains;
use super::greedy::Selection;
use super::kernel;
use super::lanes;
use super::moment;
use super::parallel;
use super::plan;
use super::posterior::{cholesky_lower, Posterior};
use super::problem::Problem;
use super::profile::{self, Profile};
use super::scores;

/// A slice of the candidates' (c_b, q_b) to update, with its first row.
type ScanJob<'s> = (usize, (&'s mut [f64], &'s mut [f64]));

/// Whether the incremental path applies: `vtl` through the target moment, every block one row.
pub(crate) fn applies(p: &Problem<'_>, objective: Objective) -> bool {
    objective == Objective::Vtl
        && p.vtl_moment
        && !p.blocks.is_empty()
        && p.blocks.iter().all(|b| b.len() == 1)
}

/// The target second moment G, as its Cholesky factor L_G when G is positive definite (the
/// quadratic forms xᵀGx = ‖L_Gᵀx‖² then cost half a product), else G itself.
enum Moment {
    Factor(ColMat),
    Full(ColMat),
}

impl Moment {
    fn new(mut g: ColMat) -> Self {
        let full = g.clone();
        match cholesky_lower(g.as_mut(), Par::Seq) {
            Ok(()) => Moment::Factor(g),
            Err(_) => Moment::Full(full),
        }
    }

    fn bytes(&self) -> usize {
        match self {
            Moment::Factor(m) | Moment::Full(m) => m.bytes(),
        }
    }

    /// Flops of the quadratic forms of `cols` columns.
    fn form_flops(&self, d: usize, cols: usize) -> f64 {
        let full = 2.0 * (cols * d * d) as f64;
        match self {
            Moment::Factor(_) => full / 2.0,
            Moment::Full(_) => full,
        }
    }

    /// x_jᵀ G x_j of the first `len` columns of `x`; `work` (same shape) is clobbered.
    fn quadratic_forms(&self, x: &ColMat, work: &mut ColMat, len: usize) -> Vec<f64> {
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
    fn apply(&self, u: &ColMat) -> ColMat {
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

/// The picks so far as rank-one corrections of the conditioned posterior's P⁻¹.
struct Picks {
    /// g_i = P_{i-1}⁻¹ψ_i and σ_i = ψ_iᵀ g_i + ρ² of each pick i.
    terms: Vec<(Vec<f64>, f64)>,
}

impl Picks {
    /// x ← P⁻¹x at the current posterior (a d × 1 column).
    fn solve(&self, post: &Posterior, x: &mut ColMat) {
        let orig: Vec<f64> = x.col(0).to_vec();
        let one = std::slice::from_ref(&(0..1));
        post.solve_blocks(x.first_cols_mut(1), one, true);
        let xs = x.col_mut(0);
        for (g, sigma) in &self.terms {
            let coef = lanes::dot(g, &orig) / sigma;
            for (o, gi) in xs.iter_mut().zip(g) {
                *o -= coef * gi;
            }
        }
    }
}

/// c_b (posterior variances) and q_b = u_bᵀ G u_b of every candidate row at `post`, a panel of
/// `transform_columns` rows per job; also the core-seconds of solves and of G products.
fn initial_pass(
    p: &Problem<'_>,
    post: &Posterior,
    g: &Moment,
    workers: usize,
) -> Result<(Vec<f64>, Vec<f64>, f64, f64), EngineError> {
    let (r, d) = (p.req.candidates.rows, p.dim);
    let cols = p.tuning.transform_columns.clamp(1, r.max(1));
    let parts = parallel::map_chunks(
        r,
        cols,
        workers,
        || (ColMat::zeros(d, cols), ColMat::zeros(d, cols)),
        |(x, gx), rows: Range<usize>| {
            let len = rows.len();
            let started = Instant::now();
            kernel::load_columns(p.req.candidates, rows, p.scale, x);
            let c: Vec<f64> = if post.observed() == 0 {
                // The prior: u_b = ψ_b, c_b = ‖ψ_b‖².
                (0..len).map(|j| lanes::sum_squares(x.col(j))).collect()
            } else {
                let blocks: Vec<Range<usize>> = (0..len).map(|j| j..j + 1).collect();
                let solve = post.solve_blocks(x.first_cols_mut(len), &blocks, true);
                solve
                    .grams
                    .iter()
                    .map(|m| (m.col(0)[0] - p.noise).max(0.0))
                    .collect()
            };
            let mid = Instant::now();
            let q = g.quadratic_forms(x, gx, len);
            (
                c,
                q,
                (mid - started).as_secs_f64(),
                mid.elapsed().as_secs_f64(),
            )
        },
    )?;
    let (mut c, mut q) = (Vec::with_capacity(r), Vec::with_capacity(r));
    let (mut solve_s, mut gemm_s) = (0.0, 0.0);
    for (pc, pq, a, b) in parts {
        c.extend(pc);
        q.extend(pq);
        solve_s += a;
        gemm_s += b;
    }
    Ok((c, q, solve_s, gemm_s))
}

/// Block gains s²·q_b/(c_b + ρ²) (each block is one row).
fn block_gains(p: &Problem<'_>, c: &[f64], q: &[f64]) -> Result<Vec<f64>, EngineError> {
    let s2 = p.scale * p.scale;
    let gains: Vec<f64> = p
        .blocks
        .iter()
        .map(|b| (s2 * q[b.start] / (c[b.start].max(0.0) + p.noise)).max(0.0))
        .collect();
    if let Some(b) = gains.iter().position(|g| !g.is_finite()) {
        return Err(EngineError::numerical(
            "candidates",
            format!("the gain of block {b} is not finite; the feature scale is too extreme"),
        ));
    }
    Ok(gains)
}

/// The greedy batch of `vtl` over one-row blocks (see the module documentation); `post` is
/// the posterior given the request's conditioning rows.
pub(crate) fn greedy(
    p: &Problem<'_>,
    post: Posterior,
    want_target_variances: bool,
    profile: &mut Profile,
) -> Result<Selection, EngineError> {
    let batch = p.req.params.batch_size as usize;
    let (r, d) = (p.req.candidates.rows, p.dim);
    let mut selection = Selection {
        ranking: Vec::new(),
        picks: Vec::with_capacity(batch),
        target_variances: None,
    };
    if want_target_variances {
        selection.target_variances = Some(gains::initial_variances(p, &post, profile)?);
    }
    let started = Instant::now();
    let g = Moment::new(moment::target_moment(p));
    let n = p.targets.rows as f64;
    let factor = (d * d * d) as f64 / 3.0;
    profile::add(
        &mut profile.phases.moment,
        started,
        n * (d * d) as f64 + factor,
    );

    // Step 0: every candidate transformed once.
    let started = Instant::now();
    let transform =
        plan::transform_flops(post.space(), post.observed(), d, (0..r).map(|_| 1), false);
    let products = g.form_flops(d, r);
    let workers = parallel::workers_for(transform + products, p.threads);
    let (mut c, mut q, solve_s, gemm_s) = initial_pass(p, &post, &g, workers)?;
    let wall = started.elapsed().as_secs_f64();
    let share = if solve_s + gemm_s > 0.0 {
        solve_s / (solve_s + gemm_s)
    } else {
        1.0
    };
    profile.phases.candidate_transform.seconds += wall * share;
    profile.phases.candidate_transform.flops += transform;
    profile.phases.moment.seconds += wall * (1.0 - share);
    profile.phases.moment.flops += products;
    profile.panels = r.div_ceil(p.tuning.transform_columns.max(1));
    profile.workers = profile.workers.max(workers);
    let staging = workers * 2 * d * p.tuning.transform_columns.min(r) * 8;
    profile.held(post.bytes() + g.bytes() + staging + 2 * r * 8);

    let mut picks = Picks { terms: Vec::new() };
    let mut gains = block_gains(p, &c, &q)?;
    for step in 0..batch.max(1) {
        profile.steps += 1;
        let task_scores = scores::task_scores(p, &gains);
        let Some(pick) = scores::best(&task_scores) else {
            break;
        };
        if step == 0 {
            selection.ranking = scores::ranking(task_scores);
        }
        if step == batch {
            break;
        }
        selection.picks.push(pick);
        if step + 1 >= batch {
            break;
        }
        let Some(b) = p.pick_block(pick) else {
            continue;
        };
        let started = Instant::now();
        let j = p.blocks[b].start;
        // u = P⁻¹ψ_j, σ = ψ_jᵀu + ρ², h = G u, t = P⁻¹h, q_j = uᵀh.
        let mut u = ColMat::zeros(d, 1);
        kernel::load_columns(p.req.candidates, j..j + 1, p.scale, &mut u);
        let psi: Vec<f64> = u.col(0).to_vec();
        picks.solve(&post, &mut u);
        let sigma = lanes::dot(&psi, u.col(0)).max(0.0) + p.noise;
        let mut h = g.apply(&u);
        let qj = lanes::dot(u.col(0), h.col(0));
        picks.solve(&post, &mut h);
        let (uu, tt) = (u.col(0).to_vec(), h.col(0).to_vec());
        let s = p.scale;
        let scan = 4.0 * (r * d) as f64;
        let jobs: Vec<ScanJob<'_>> = {
            let rows = 1024;
            c.chunks_mut(rows)
                .zip(q.chunks_mut(rows))
                .enumerate()
                .map(|(i, (cc, qq))| (i * rows, (cc, qq)))
                .collect()
        };
        parallel::map_jobs(
            jobs,
            parallel::workers_for(scan, p.threads),
            || (),
            |_, (first, (cc, qq))| {
                for (i, (cb, qb)) in cc.iter_mut().zip(qq.iter_mut()).enumerate() {
                    let (a, m) = lanes::dots2(p.req.candidates.row(first + i), &uu, &tt);
                    let (k, m) = (s * a, s * m);
                    let beta = k / sigma;
                    *cb -= k * beta;
                    *qb += beta * (beta * qj - 2.0 * m);
                }
            },
        )?;
        picks.terms.push((uu, sigma));
        let flops = plan::observe_flops(post.space(), post.observed(), d, 1) * 2.0
            + 2.0 * (d * d) as f64
            + scan;
        profile::add(&mut profile.phases.posterior_update, started, flops);
        gains = block_gains(p, &c, &q)?;
        tracing::debug!(
            step,
            pick,
            elapsed_us = started.elapsed().as_secs_f64() * 1e6,
            "greedy step (one-row vtl)"
        );
    }
    Ok(selection)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::greedy;
    use crate::engine::options::EngineOptions;
    use crate::engine::plan::Tuning;
    use crate::engine::posterior::Space;
    use amf_bridge::view::{MatrixView, RankParams, RankRequestView};

    use crate::engine::rng::test_uniforms as random;

    /// The incremental path and the general greedy agree on scores and picks, in both
    /// representations, with and without conditioning rows, several blocks per task and
    /// block weights (a task picked twice included).
    #[test]
    fn incremental_vtl_equals_general_greedy() {
        let (d, n, r) = (6, 40, 12);
        for (nd, space) in [
            (0, Space::Function),
            (0, Space::Weight),
            (5, Space::Weight),
            (5, Space::Function),
        ] {
            let targets = random(n * d, 1);
            let cands = random(r * d, 2);
            let cond = random(nd * d, 3);
            let weights: Vec<f32> = random(n, 4).iter().map(|x| x + 0.6).collect();
            let block_weight: Vec<f32> = random(r, 5).iter().map(|x| x + 0.7).collect();
            let cb: Vec<u32> = (0..r as u32).collect();
            let bt: Vec<u32> = (0..r as u32).map(|b| b % 4).collect();
            let req = RankRequestView {
                params: RankParams {
                    objective: Objective::Vtl,
                    n_tasks: 4,
                    batch_size: 6,
                    noise_var: 0.05,
                    ..RankParams::default()
                },
                conditioning: MatrixView::new(&cond, nd, d).unwrap(),
                targets: MatrixView::new(&targets, n, d).unwrap(),
                target_weights: Some(&weights),
                target_tasks: None,
                candidates: MatrixView::new(&cands, r, d).unwrap(),
                candidate_block: &cb,
                block_task: &bt,
                block_weight: Some(&block_weight),
                task_counts: None,
            };
            let tuning = Tuning {
                space: Some(space),
                transform_columns: 5,
                ..Tuning::default()
            };
            let p = Problem::new(&req, &EngineOptions::default(), &tuning).unwrap();
            assert!(applies(&p, Objective::Vtl));
            let post = || {
                let mut post = Posterior::prior(p.space, d, p.noise);
                post.observe_rows(req.conditioning, 0..nd, p.scale, "conditioning", p.big_par)
                    .unwrap();
                post
            };
            let mut profile = Profile::default();
            let a = greedy(&p, post(), true, &mut profile).unwrap();
            let b = greedy::greedy(&p, Objective::Vtl, post(), true, None, &mut profile).unwrap();
            assert_eq!(a.picks, b.picks, "nd={nd} {space:?}");
            assert_eq!(a.ranking.len(), b.ranking.len());
            for (x, y) in a.ranking.iter().zip(&b.ranking) {
                assert_eq!(x.task, y.task);
                assert!(
                    (x.score - y.score).abs() <= 1e-10 * y.score.abs().max(1e-12),
                    "{} vs {}",
                    x.score,
                    y.score
                );
            }
            assert_eq!(a.target_variances, b.target_variances);
        }
    }
}
