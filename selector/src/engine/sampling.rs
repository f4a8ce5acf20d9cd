//! Beyond the exact budget: a weighted, task-stratified sample of the target rows.
//!
//! The per-target objectives (`amf`, `vtl` per target) cost about B·2·N·R·d. When that exceeds
//! [`Tuning::exact_budget_flops`](super::Tuning), the engine keeps the posterior, every
//! candidate block and every greedy step exact and replaces only the N target rows by n ≤ N
//! draws, n = budget / (B·2·R·d):
//!
//! * strata are the target tasks (`target_tasks`; one stratum without it), with weights
//!   W_t = Σ_{a ∈ t} ω_a; stratum t gets n_t ∝ W_t draws (largest remainders, at least 4:
//!   fewer make a poor variance estimate);
//! * within a stratum, systematic sampling with probability ∝ ω_a (one uniform offset from the
//!   request's seed, then steps of W_t/n_t along the cumulative weights), each draw weighing
//!   W_t/n_t; a stratum with no more positive-weight rows than draws is taken whole, exactly;
//! * so every gain is an unbiased estimate Σ_t W_t · mean_{draws of t} gain(a), the greedy
//!   picks follow the estimated scores, and κ stays that of all N rows.
//!
//! Uncertainty (first step): with h_j(c) the per-target score of task c at draw j, the
//! standard error of score(c) is sqrt(Σ_t W_t² s_t²(h(c))/n_t) (the with-replacement formula,
//! conservative for systematic sampling; exact strata contribute 0), and the ranking's
//! stability is reported as the normal-approximation probability that the top task's score
//! exceeds each other task's, minimised over the others.

use super::problem::Problem;
use super::rng::SplitMix64;

/// The drawn target rows.
pub(crate) struct Sample {
    /// Row of each draw in the request's targets (repeats possible).
    pub rows: Vec<usize>,
    /// Stratum of each draw.
    pub strata: Vec<usize>,
    /// Weight of each draw (W_t/n_t, or ω_a in an exact stratum); they sum to 1.
    pub weights: Vec<f64>,
    /// The drawn rows, gathered (row-major, draws × d).
    pub data: Vec<f32>,
    /// W_t of each stratum.
    pub stratum_weight: Vec<f64>,
    /// Draws of each stratum.
    pub stratum_draws: Vec<usize>,
    /// Whether the stratum was taken whole (no sampling error).
    pub stratum_exact: Vec<bool>,
}

/// Draws for a budget, or `None` when the exact computation fits it (or is not per target).
pub(crate) fn sample_size(p: &Problem<'_>, budget: Option<f64>, per_target: bool) -> Option<usize> {
    let budget = budget?;
    let (n, r, d) = (p.targets.rows, p.req.candidates.rows, p.dim);
    let steps = (p.req.params.batch_size as usize).max(1);
    let per_row = steps as f64 * 2.0 * r as f64 * d as f64;
    if !per_target || per_row * n as f64 <= budget || per_row == 0.0 {
        return None;
    }
    let draws = (budget / per_row).floor() as usize;
    let strata = stratum_count(p);
    Some(draws.max(4 * strata).min(n))
}

fn stratum_count(p: &Problem<'_>) -> usize {
    match p.req.target_tasks {
        Some(_) => p.req.params.n_tasks as usize,
        None => 1,
    }
}

/// Draws `n` target rows (see the module documentation).
pub(crate) fn draw(p: &Problem<'_>, n: usize) -> Sample {
    let n_strata = stratum_count(p).max(1);
    let stratum_of = |a: usize| p.req.target_tasks.map_or(0, |t| t[a] as usize);
    let mut members: Vec<Vec<usize>> = vec![Vec::new(); n_strata];
    for a in 0..p.targets.rows {
        if p.target_weights[a] > 0.0 {
            members[stratum_of(a)].push(a);
        }
    }
    let stratum_weight: Vec<f64> = members
        .iter()
        .map(|m| m.iter().map(|&a| p.target_weights[a]).sum())
        .collect();
    let allocation = allocate(n, &stratum_weight, &members);
    let mut rng = SplitMix64::new(p.req.params.seed ^ 0x5EED_5A3B_1E5A_3B1E);
    let mut sample = Sample {
        rows: Vec::with_capacity(n),
        strata: Vec::with_capacity(n),
        weights: Vec::with_capacity(n),
        data: Vec::new(),
        stratum_weight: stratum_weight.clone(),
        stratum_draws: vec![0; n_strata],
        stratum_exact: vec![false; n_strata],
    };
    for (t, rows) in members.iter().enumerate() {
        let k = allocation[t];
        if k == 0 || rows.is_empty() {
            continue;
        }
        if k >= rows.len() {
            // Small stratum: every positive-weight row once, with its own weight.
            for &a in rows {
                sample.push(a, t, p.target_weights[a]);
            }
            sample.stratum_draws[t] = rows.len();
            sample.stratum_exact[t] = true;
            continue;
        }
        let w_t = stratum_weight[t];
        let step = w_t / k as f64;
        let offset = unit(&mut rng) * step;
        let mut cumulative = 0.0;
        let mut i = 0;
        for j in 0..k {
            let point = offset + j as f64 * step;
            while i + 1 < rows.len() && cumulative + p.target_weights[rows[i]] <= point {
                cumulative += p.target_weights[rows[i]];
                i += 1;
            }
            sample.push(rows[i], t, step);
        }
        sample.stratum_draws[t] = k;
    }
    let d = p.dim;
    sample.data = Vec::with_capacity(sample.rows.len() * d);
    for &a in &sample.rows {
        sample.data.extend_from_slice(p.targets.row(a));
    }
    sample
}

impl Sample {
    fn push(&mut self, row: usize, stratum: usize, weight: f64) {
        self.rows.push(row);
        self.strata.push(stratum);
        self.weights.push(weight);
    }
}

/// A uniform draw in [0, 1).
fn unit(rng: &mut SplitMix64) -> f64 {
    (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64
}

/// n draws over strata ∝ W_t by largest remainders, at least 4 per stratum with weight (all
/// of its rows if it has fewer), at most its row count.
fn allocate(n: usize, weights: &[f64], members: &[Vec<usize>]) -> Vec<usize> {
    let total: f64 = weights.iter().sum();
    let floor_of = |t: usize| members[t].len().min(4);
    let mut out: Vec<usize> = (0..weights.len())
        .map(|t| {
            if weights[t] > 0.0 {
                let share = (n as f64 * weights[t] / total).floor() as usize;
                share.max(floor_of(t)).min(members[t].len())
            } else {
                0
            }
        })
        .collect();
    let mut given: usize = out.iter().sum();
    // Largest remainders first, while draws are left and the stratum has rows to spare.
    let mut order: Vec<usize> = (0..weights.len()).filter(|&t| weights[t] > 0.0).collect();
    order.sort_by(|&a, &b| {
        let ra = n as f64 * weights[a] / total - out[a] as f64;
        let rb = n as f64 * weights[b] / total - out[b] as f64;
        rb.partial_cmp(&ra)
            .unwrap_or(std::cmp::Ordering::Equal)
            .then(a.cmp(&b))
    });
    while given < n {
        let before = given;
        for &t in &order {
            if given < n && out[t] < members[t].len() {
                out[t] += 1;
                given += 1;
            }
        }
        if given == before {
            break;
        }
    }
    out
}

/// Standard error of each task score from the per-draw task scores `h` (draws × tasks,
/// row-major).
pub(crate) fn standard_errors(sample: &Sample, h: &[f64], n_tasks: usize) -> Vec<f64> {
    let var = stratified_variance(sample, n_tasks, |j, c| h[j * n_tasks + c]);
    var.iter().map(|v| v.sqrt()).collect()
}

/// min over c ≠ `best` of P(score(best) > score(c)) under the normal approximation.
pub(crate) fn top_pick_confidence(sample: &Sample, h: &[f64], scores: &[f64], best: usize) -> f64 {
    let n_tasks = scores.len();
    let mut confidence: f64 = 1.0;
    for c in (0..n_tasks).filter(|&c| c != best) {
        let var =
            stratified_variance(sample, 1, |j, _| h[j * n_tasks + best] - h[j * n_tasks + c])[0];
        let gap = scores[best] - scores[c];
        let p = if var > 0.0 {
            normal_cdf(gap / var.sqrt())
        } else if gap > 0.0 {
            1.0
        } else {
            0.5
        };
        confidence = confidence.min(p);
    }
    confidence
}

/// Σ_t W_t² s_t²(x)/n_t for each of `k` quantities x(j, c) of the draws.
fn stratified_variance(sample: &Sample, k: usize, x: impl Fn(usize, usize) -> f64) -> Vec<f64> {
    let n_strata = sample.stratum_weight.len();
    let mut sum = vec![0.0; n_strata * k];
    let mut sq = vec![0.0; n_strata * k];
    for (j, &t) in sample.strata.iter().enumerate() {
        for c in 0..k {
            let v = x(j, c);
            sum[t * k + c] += v;
            sq[t * k + c] += v * v;
        }
    }
    let mut var = vec![0.0; k];
    for t in 0..n_strata {
        let n_t = sample.stratum_draws[t];
        if sample.stratum_exact[t] || n_t < 2 {
            continue;
        }
        let w = sample.stratum_weight[t];
        for c in 0..k {
            let mean = sum[t * k + c] / n_t as f64;
            let s2 = ((sq[t * k + c] - n_t as f64 * mean * mean) / (n_t - 1) as f64).max(0.0);
            var[c] += w * w * s2 / n_t as f64;
        }
    }
    var
}

/// Φ(z), by erfc with the Numerical Recipes Chebyshev fit (relative error < 1.2e-7).
fn normal_cdf(z: f64) -> f64 {
    let x = -z / std::f64::consts::SQRT_2;
    let t = 1.0 / (1.0 + 0.5 * x.abs());
    let poly = -x * x - 1.265_512_23
        + t * (1.000_023_68
            + t * (0.374_091_96
                + t * (0.096_784_18
                    + t * (-0.186_288_06
                        + t * (0.278_868_07
                            + t * (-1.135_203_98
                                + t * (1.488_515_87 + t * (-0.822_152_23 + t * 0.170_872_77))))))));
    let erfc = t * poly.exp();
    0.5 * if x >= 0.0 { erfc } else { 2.0 - erfc }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normal_cdf_matches_known_values() {
        for (z, p) in [
            (0.0, 0.5),
            (1.0, 0.841_344_746),
            (-1.96, 0.024_997_895),
            (3.0, 0.998_650_102),
        ] {
            assert!((normal_cdf(z) - p).abs() < 1e-7, "{z}: {}", normal_cdf(z));
        }
    }

    #[test]
    fn allocation_is_proportional_with_floors_and_caps() {
        let members: Vec<Vec<usize>> = vec![(0..100).collect(), (0..100).collect(), vec![7]];
        let a = allocate(20, &[0.7, 0.25, 0.05], &members);
        assert_eq!(a.iter().sum::<usize>(), 20);
        assert_eq!(a[2], 1); // one row: taken whole
        assert!(a[0] >= 13 && a[1] >= 4, "{a:?}");
        assert_eq!(
            allocate(5, &[1.0, 0.0], &[(0..10).collect(), vec![]]),
            vec![5, 0]
        );
    }
}
