//! Request validation of every kind (`decode_request`, `decode_pool_request`,
//! `decode_gp_request`, `decode_ping`, the `decode_session_*` and `decode_shard_*` families)
//! under the default and under tight limits: never panics, and whatever it accepts satisfies
//! the contract's invariants.
#![no_main]

use amf_bridge::decode::{
    decode_gp_request, decode_ping, decode_pool_request, decode_request, decode_session_append,
    decode_session_close, decode_session_open, decode_session_rank, KappaSource,
};
use amf_bridge::limits::{Limits, ParamDefaults};
use amf_bridge::shard::{
    decode_shard_close, decode_shard_open, decode_shard_pool_open, decode_shard_step,
};
use amf_bridge::wire::RequestHeader;
use amf_fuzz::{bytes, check_matrix, contiguous, ids_below, split, within};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((header, words, len)) = split::<RequestHeader>(data) else {
        return;
    };
    let payload = bytes(&words, len);
    let defaults = ParamDefaults::default();
    let tight = Limits {
        max_request_bytes: 1 << 16,
        max_rows: 64,
        max_dim: 16,
        max_tasks: 8,
        max_blocks: 16,
        max_batch: 4,
    };
    for limits in [Limits::default(), tight] {
        let _ = decode_ping(&header, payload, &limits);
        if let Ok(v) = decode_request(&header, payload, &limits, &defaults) {
            let t = v.params.n_tasks as usize;
            assert!(v.params.noise_var > 0.0 && v.params.prior_var > 0.0);
            assert!(v.params.batch_size >= 1 && v.params.batch_size <= limits.max_batch);
            assert!(t >= 1 && v.params.n_tasks <= limits.max_tasks);
            check_matrix(&v.targets, payload);
            check_matrix(&v.conditioning, payload);
            check_matrix(&v.candidates, payload);
            assert!(v.targets.rows >= 1 && v.candidates.rows >= 1);
            assert!(v.targets.cols >= 1);
            assert_eq!(v.candidates.cols, v.targets.cols);
            assert_eq!(v.conditioning.cols, v.targets.cols);
            assert!(v.targets.rows as u64 <= limits.max_rows);
            assert!(v.targets.cols as u64 <= limits.max_dim);
            assert_eq!(v.candidate_block.len(), v.candidates.rows);
            contiguous(v.candidate_block, v.block_task.len());
            ids_below(v.block_task, t);
            within(v.block_task, payload);
            if let Some(w) = v.target_weights {
                assert_eq!(w.len(), v.targets.rows);
                assert!(w.iter().all(|x| x.is_finite() && *x >= 0.0));
            }
            if let Some(w) = v.block_weight {
                assert_eq!(w.len(), v.block_task.len());
                assert!(w.iter().all(|x| x.is_finite() && *x >= 0.0));
            }
            if let Some(tt) = v.target_tasks {
                assert_eq!(tt.len(), v.targets.rows);
                ids_below(tt, t);
            }
            if let Some(c) = v.task_counts {
                assert_eq!(c.len(), t);
            }
        }
        if let Ok(v) = decode_pool_request(&header, payload, &limits, &defaults) {
            let t = v.params.n_tasks as usize;
            check_matrix(&v.pool_embeddings, payload);
            assert_eq!(v.pool_embeddings.rows % t, 0);
            let s = v.pool_embeddings.rows / t;
            assert_eq!(v.trajectories.pool_traj.len(), s);
            contiguous(v.trajectories.pool_traj, v.trajectories.traj_task.len());
            ids_below(v.trajectories.traj_task, t);
            check_matrix(&v.trajectories.traj_loglik, payload);
            if let Some(c) = v.conditioning {
                check_matrix(&c, payload);
                assert_eq!(c.cols, v.pool_embeddings.cols);
            }
            assert!(v.pool.temperature.is_finite() && v.pool.temperature > 0.0);
        }
        if let Ok(v) = decode_gp_request(&header, payload, &limits, &defaults) {
            let t = v.params.n_tasks as usize;
            check_matrix(&v.pool_states, payload);
            check_matrix(&v.task_features, payload);
            assert_eq!(v.task_features.rows, t);
            assert_eq!(v.trajectories.pool_traj.len(), v.pool_states.rows);
            contiguous(v.trajectories.pool_traj, v.trajectories.traj_task.len());
            if let Some(c) = v.conditioning {
                check_matrix(&c.states, payload);
                assert_eq!(c.tasks.len(), c.states.rows);
                ids_below(c.tasks, t);
            }
            assert!(v.gp.state_lengthscale > 0.0 && v.gp.task_lengthscale > 0.0);
        }
        let _ = decode_session_close(&header, payload, &limits);
        let _ = decode_shard_close(&header, payload, &limits);
        if let Ok(v) = decode_shard_open(&header, payload, &limits, &defaults) {
            assert!(v.shard.index < v.shard.count);
            let r = v.request;
            check_matrix(&r.targets, payload);
            check_matrix(&r.candidates, payload);
            check_matrix(&r.conditioning, payload);
            assert!(r.candidates.rows >= 1 && r.targets.cols >= 1);
            assert_eq!(r.candidates.cols, r.targets.cols);
            contiguous(r.candidate_block, r.block_task.len());
            ids_below(r.block_task, r.params.n_tasks as usize);
            if let Some(tt) = r.target_tasks {
                assert_eq!(tt.len(), r.targets.rows);
                ids_below(tt, r.params.n_tasks as usize);
            }
        }
        if let Ok(v) = decode_shard_pool_open(&header, payload, &limits, &defaults) {
            assert!(v.shard.index < v.shard.count);
            let t = v.request.params.n_tasks as usize;
            check_matrix(&v.request.pool_embeddings, payload);
            assert_eq!(v.request.pool_embeddings.rows % t, 0);
            let traj = &v.request.trajectories;
            assert_eq!(traj.pool_traj.len(), v.request.pool_embeddings.rows / t);
            contiguous(traj.pool_traj, traj.traj_task.len());
            ids_below(traj.traj_task, t);
        }
        if let Ok(v) = decode_shard_step(&header, payload, &limits) {
            assert!(v.sum.iter().chain(v.max).all(|x| x.is_finite()));
            if let Some(g) = v.values {
                let total: usize = g.counts.iter().map(|&c| c as usize).sum();
                assert_eq!(total, g.data.len());
                assert!(g.data.iter().all(|x| x.is_finite()));
                for i in 0..=g.shards() {
                    let _ = g.part(i);
                }
            }
            if let Some(g) = v.rows {
                let total: usize = g.counts.iter().map(|&c| c as usize).sum();
                assert_eq!(total * g.width, g.data.len());
                assert!(g.data.iter().all(|x| x.is_finite()));
                for i in 0..=g.shards() {
                    let _ = g.part(i);
                }
            }
        }
        if let Ok(v) = decode_session_open(&header, payload, &limits, &defaults) {
            check_matrix(&v.conditioning, payload);
            assert!(v.conditioning.cols >= 1);
            assert!(v.noise_var > 0.0 && v.prior_var > 0.0);
            match v.kappa {
                KappaSource::One => {}
                KappaSource::Explicit(k) => assert!(k.is_finite() && k > 0.0),
                KappaSource::Targets {
                    rows: t,
                    sum_squares,
                } => {
                    check_matrix(&t, payload);
                    assert_eq!(t.cols, v.conditioning.cols);
                    assert!(sum_squares.is_finite() && sum_squares >= 0.0);
                }
            }
        }
        // A session's dimension comes from its open; try a few.
        for dim in [1, 8, 16] {
            if let Ok(rows) = decode_session_append(&header, payload, &limits, dim) {
                check_matrix(&rows, payload);
                assert_eq!(rows.cols, dim);
            }
            if let Ok(v) = decode_session_rank(&header, payload, &limits, &defaults, dim) {
                check_matrix(&v.targets, payload);
                check_matrix(&v.candidates, payload);
                assert_eq!((v.targets.cols, v.candidates.cols), (dim, dim));
                assert_eq!(v.conditioning.rows, 0);
                contiguous(v.candidate_block, v.block_task.len());
                ids_below(v.block_task, v.params.n_tasks as usize);
            }
        }
    }
});
