//! Choosing the batch: greedy conditioning for the information objectives, and the `uniform`
//! and `rebalance` baselines.
//!
//! Greedy (docs/design.md#batches): score all tasks, pick the best, condition the posterior on
//! the rows of its highest-weight proxy block (no labels are needed: the posterior variance
//! does not depend on them), re-score, repeat. A task may be picked again; its gain has
//! shrunk because its own block is now observed.

use amf_bridge::outcome::RankedTask;
use amf_bridge::view::Objective;

use super::error::EngineError;
use super::gains::{self, GainEvaluator};
use super::posterior::Posterior;
use super::problem::Problem;
use super::profile::Profile;
use super::rng::SplitMix64;
use super::sampling::{self, Sample};
use super::scores;

/// Ranking (first-step scores), picks, and v_a before any pick when asked for.
pub(crate) struct Selection {
    pub ranking: Vec<RankedTask>,
    pub picks: Vec<u32>,
    pub target_variances: Option<Vec<f64>>,
}

/// Greedy batch for `amf`, `vtl` or `uncertainty`, starting from `post` (the posterior given the
/// request's conditioning rows). With `sample` (p's targets are that sample), the first step
/// also estimates the scores' standard errors into `profile.sampling`.
pub(crate) fn greedy(
    p: &Problem<'_>,
    objective: Objective,
    mut post: Posterior,
    want_target_variances: bool,
    sample: Option<&Sample>,
    profile: &mut Profile,
) -> Result<Selection, EngineError> {
    let batch = p.req.params.batch_size as usize;
    let mut selection = Selection {
        ranking: Vec::new(),
        picks: Vec::with_capacity(batch),
        target_variances: None,
    };
    if p.ranked_tasks().is_empty() {
        if want_target_variances {
            selection.target_variances = Some(gains::initial_variances(p, &post, profile)?);
        }
        return Ok(selection);
    }
    let mut evaluator = GainEvaluator::new(p, objective, &post, profile)?;
    if want_target_variances {
        selection.target_variances = Some(match evaluator.variances() {
            Some(v) => v.to_vec(),
            None => gains::initial_variances(p, &post, profile)?,
        });
    }
    let split = sample.map(|_| scores::task_split(p));
    // At least one scoring step, so that a request for zero picks still gets its ranking.
    for step in 0..batch.max(1) {
        let started = std::time::Instant::now();
        let out = evaluator.evaluate(&post, split.as_ref().filter(|_| step == 0), profile)?;
        profile.steps += 1;
        let task_scores = scores::task_scores(p, &out.gains);
        let Some(pick) = scores::best(&task_scores) else {
            break;
        };
        if step == 0 {
            if let (Some(sample), Some(h), Some(report)) =
                (sample, out.per_target.as_deref(), profile.sampling.as_mut())
            {
                let values: Vec<f64> = task_scores.iter().map(|t| t.score).collect();
                let stderr = sampling::standard_errors(sample, h, values.len());
                let best = task_scores.iter().position(|t| t.task == pick).unwrap_or(0);
                report.top_pick_confidence =
                    sampling::top_pick_confidence(sample, h, &values, best);
                report.scores = task_scores
                    .iter()
                    .zip(stderr)
                    .map(|(t, se)| super::profile::TaskEstimate {
                        task: t.task,
                        score: t.score,
                        stderr: se,
                    })
                    .collect();
            }
            selection.ranking = scores::ranking(task_scores);
        }
        if step == batch {
            break;
        }
        selection.picks.push(pick);
        if step + 1 < batch {
            if let Some(b) = p.pick_block(pick) {
                evaluator.observe_pick(&mut post, b, profile)?;
            }
        }
        tracing::debug!(
            step,
            pick,
            elapsed_us = started.elapsed().as_secs_f64() * 1e6,
            "greedy step"
        );
    }
    Ok(selection)
}

/// `uniform`: every ranked task scores 0 (so the ranking is by id); picks are `batch_size`
/// SplitMix64 draws over the ranked tasks in ascending id.
pub(crate) fn uniform(p: &Problem<'_>) -> Selection {
    let ranked = p.ranked_tasks();
    let ranking = ranked
        .iter()
        .map(|&task| RankedTask { task, score: 0.0 })
        .collect();
    let mut rng = SplitMix64::new(p.req.params.seed);
    let picks = if ranked.is_empty() {
        Vec::new()
    } else {
        (0..p.req.params.batch_size)
            .map(|_| ranked[rng.index(ranked.len())])
            .collect()
    };
    Selection {
        ranking,
        picks,
        target_variances: None,
    }
}

/// `rebalance`: score −count; each pick takes the ranked task with the fewest demonstrations
/// (ties to the smaller id) and counts it.
pub(crate) fn rebalance(p: &Problem<'_>) -> Selection {
    let ranked = p.ranked_tasks();
    let count = |t: u32| p.req.task_counts.map_or(0, |c| u64::from(c[t as usize]));
    let mut counts: Vec<(u32, u64)> = ranked.iter().map(|&t| (t, count(t))).collect();
    let ranking = scores::ranking(
        counts
            .iter()
            .map(|&(task, c)| RankedTask {
                task,
                score: 0.0 - c as f64,
            })
            .collect(),
    );
    let mut picks = Vec::new();
    if !counts.is_empty() {
        for _ in 0..p.req.params.batch_size {
            // `ranked` is ascending, so min_by_key's first-minimum rule breaks ties to the smaller id.
            if let Some(entry) = counts.iter_mut().min_by_key(|(_, c)| *c) {
                picks.push(entry.0);
                entry.1 += 1;
            }
        }
    }
    Selection {
        ranking,
        picks,
        target_variances: None,
    }
}
