//! Per-task diagnostics of the target rows, before any pick.

use amf_bridge::outcome::TaskDiagnostics;

/// One entry per task: the unweighted mean of v_a over its target rows (NaN when it has none or
/// the request has no `target_tasks`), its number of target rows, and NaN for the effective
/// sample size (only pool requests have importance weights).
pub(crate) fn task_diagnostics(
    n_tasks: usize,
    target_tasks: Option<&[u32]>,
    target_variances: Option<&[f64]>,
) -> Vec<TaskDiagnostics> {
    let (sums, counts) = task_sums(n_tasks, target_tasks, target_variances);
    from_sums(&sums, &counts)
}

/// Per task: Σ v_a over its target rows and their number (zeros without `target_tasks`): the
/// parts of the diagnostics that add up over the shards of a sharded ranking.
pub(crate) fn task_sums(
    n_tasks: usize,
    target_tasks: Option<&[u32]>,
    target_variances: Option<&[f64]>,
) -> (Vec<f64>, Vec<u32>) {
    let mut sums = vec![0.0; n_tasks];
    let mut counts = vec![0u32; n_tasks];
    if let (Some(tasks), Some(vars)) = (target_tasks, target_variances) {
        for (&t, &v) in tasks.iter().zip(vars) {
            sums[t as usize] += v;
            counts[t as usize] += 1;
        }
    }
    (sums, counts)
}

/// The diagnostics of per-task sums and counts (see [`task_sums`]).
pub(crate) fn from_sums(sums: &[f64], counts: &[u32]) -> Vec<TaskDiagnostics> {
    (0..sums.len())
        .map(|t| TaskDiagnostics {
            task: t as u32,
            mean_posterior_variance: if counts[t] > 0 {
                sums[t] / f64::from(counts[t])
            } else {
                f64::NAN
            },
            effective_sample_size: f64::NAN,
            n_targets: counts[t],
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn means_per_task_and_nan_without_rows() {
        let d = task_diagnostics(3, Some(&[0, 2, 0]), Some(&[1.0, 5.0, 3.0]));
        assert_eq!(d[0].mean_posterior_variance, 2.0);
        assert_eq!(d[0].n_targets, 2);
        assert!(d[1].mean_posterior_variance.is_nan());
        assert_eq!(d[1].n_targets, 0);
        assert_eq!(d[2].mean_posterior_variance, 5.0);
        assert!(d[2].effective_sample_size.is_nan());
        let none = task_diagnostics(2, None, None);
        assert!(none
            .iter()
            .all(|t| t.n_targets == 0 && t.mean_posterior_variance.is_nan()));
    }
}
