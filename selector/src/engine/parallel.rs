//! A static split of chunked work over scoped threads.
//!
//! faer's own two-thread GEMM scales poorly here (~1.2× in f64, notes/dependencies.md), while
//! independent chunks on separate cores, each running `Par::Seq` kernels, scale almost
//! linearly. Chunks are dealt round-robin (worker w takes chunks w, w + W, ...), so the
//! floating-point summation order and hence the result depend only on the thread count.

use std::ops::Range;

use super::error::EngineError;

/// Runs `work(state, chunk)` over `0..n` cut into chunks of `chunk` items on up to `threads`
/// workers, each with its own `init()` state; returns the states in worker order.
pub(crate) fn map_chunks<S, I, F>(
    n: usize,
    chunk: usize,
    threads: usize,
    init: I,
    work: F,
) -> Result<Vec<S>, EngineError>
where
    S: Send,
    I: Fn() -> S + Sync,
    F: Fn(&mut S, Range<usize>) + Sync,
{
    let chunk = chunk.max(1);
    let n_chunks = n.div_ceil(chunk);
    let workers = threads.clamp(1, n_chunks.max(1));
    let run = |w: usize| {
        let mut state = init();
        let mut c = w;
        while c < n_chunks {
            work(&mut state, c * chunk..n.min((c + 1) * chunk));
            c += workers;
        }
        state
    };
    if workers == 1 {
        return Ok(vec![run(0)]);
    }
    let run = &run;
    let joined: Vec<std::thread::Result<S>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (1..workers).map(|w| scope.spawn(move || run(w))).collect();
        let first = run(0);
        let mut out = vec![Ok(first)];
        out.extend(handles.into_iter().map(|h| h.join()));
        out
    });
    joined
        .into_iter()
        .map(|r| {
            r.map_err(|_| {
                EngineError::numerical("engine", "internal error: a worker thread panicked")
            })
        })
        .collect()
}

/// Worker count for a pass of about `flops` floating-point operations: one thread below a few
/// million (spawning costs tens of microseconds), `threads` above.
pub(crate) fn workers_for(flops: f64, threads: usize) -> usize {
    if flops < 4e6 {
        1
    } else {
        threads.max(1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_item_is_visited_once() {
        for threads in 1..4 {
            for n in [0usize, 1, 7, 100] {
                let states =
                    map_chunks(n, 3, threads, Vec::new, |s: &mut Vec<usize>, r| s.extend(r))
                        .unwrap();
                let mut all: Vec<usize> = states.into_iter().flatten().collect();
                all.sort_unstable();
                assert_eq!(all, (0..n).collect::<Vec<_>>());
            }
        }
    }
}
