//! From block gains to task scores, and the ranking order.
//!
//! score(c) = Σ_{b of c} w_b gain_b / Σ_{b of c} w_b: a weighted mean, so a task's score does not
//! grow with how many proxy blocks it happens to have. When every weight of a task is 0 the
//! weighted mean is undefined and the plain mean is used. Order: score descending, ties to the
//! smaller task id; scores are finite here, so this comparison is a total order.

use std::cmp::Ordering;

use amf_bridge::outcome::RankedTask;

use super::cross::TaskSplit;
use super::problem::Problem;

/// Scores of the ranked tasks (those with a block), in ascending task id.
pub(crate) fn task_scores(p: &Problem<'_>, gains: &[f64]) -> Vec<RankedTask> {
    p.task_blocks
        .iter()
        .enumerate()
        .filter(|(_, blocks)| !blocks.is_empty())
        .map(|(task, blocks)| RankedTask {
            task: task as u32,
            score: weighted_mean(p, blocks, |b| gains[b]),
        })
        .collect()
}

/// The task score's weighted mean of `value` over a task's `blocks` (non-empty).
pub(crate) fn weighted_mean(
    p: &Problem<'_>,
    blocks: &[usize],
    value: impl Fn(usize) -> f64,
) -> f64 {
    let w: f64 = blocks.iter().map(|&b| p.block_weights[b]).sum();
    if w > 0.0 {
        blocks
            .iter()
            .map(|&b| p.block_weights[b] * value(b))
            .sum::<f64>()
            / w
    } else {
        blocks.iter().map(|&b| value(b)).sum::<f64>() / blocks.len() as f64
    }
}

/// The same weighted means as [`task_scores`], as per-block shares of task slots (ranked tasks
/// in ascending id), for per-target task scores.
pub(crate) fn task_split(p: &Problem<'_>) -> TaskSplit {
    let mut block_slot = vec![(0, 0.0); p.blocks.len()];
    let mut slot = 0;
    for blocks in p.task_blocks.iter().filter(|b| !b.is_empty()) {
        let w: f64 = blocks.iter().map(|&b| p.block_weights[b]).sum();
        for &b in blocks {
            let share = if w > 0.0 {
                p.block_weights[b] / w
            } else {
                1.0 / blocks.len() as f64
            };
            block_slot[b] = (slot, share);
        }
        slot += 1;
    }
    TaskSplit {
        block_slot,
        tasks: slot,
    }
}

/// Ranking order: higher score first, then smaller task id.
pub(crate) fn rank_order(a: &RankedTask, b: &RankedTask) -> Ordering {
    b.score
        .partial_cmp(&a.score)
        .unwrap_or(Ordering::Equal)
        .then(a.task.cmp(&b.task))
}

/// `scores` sorted into ranking order.
pub(crate) fn ranking(mut scores: Vec<RankedTask>) -> Vec<RankedTask> {
    scores.sort_by(rank_order);
    scores
}

/// The first task in ranking order.
pub(crate) fn best(scores: &[RankedTask]) -> Option<u32> {
    scores
        .iter()
        .min_by(|a, b| rank_order(a, b))
        .map(|t| t.task)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rt(task: u32, score: f64) -> RankedTask {
        RankedTask { task, score }
    }

    #[test]
    fn ties_go_to_the_smaller_id() {
        let s = vec![rt(3, 1.0), rt(1, 2.0), rt(0, 1.0), rt(2, 2.0)];
        let r: Vec<u32> = ranking(s.clone()).iter().map(|t| t.task).collect();
        assert_eq!(r, vec![1, 2, 0, 3]);
        assert_eq!(best(&s), Some(1));
        assert_eq!(best(&[]), None);
        // -0.0 and 0.0 tie
        assert_eq!(best(&[rt(1, 0.0), rt(0, -0.0)]), Some(0));
    }
}
