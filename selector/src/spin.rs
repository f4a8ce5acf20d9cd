//! Busy-polling after an answer (`[service] spin_us`): a client that sends its next request
//! soon after the last answer finds the selector awake, so the request is picked up without a
//! scheduler wake-up; once the window passes without a request the selector blocks again and
//! costs no CPU.
//!
//! Polling only pays while clients come back within the window. A window that catches nothing
//! (the client is busy with other work, or the machine is oversubscribed and the client is not
//! running) costs a whole window of CPU on a core the producer may want, so after such a window
//! the next ones are skipped, twice as many after each further miss, up to
//! [`MAX_SKIPPED_WINDOWS`]; a window that catches a request resets this. Between polls the
//! selector yields its core, so polling only uses CPU time that no other thread wants.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Most windows skipped after a run of windows that caught nothing.
pub const MAX_SKIPPED_WINDOWS: u32 = 64;

/// How long the selector keeps polling after its last answer, and whether it currently does.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SpinWindow {
    /// Polling stops once this long has passed since the last request answered.
    window: Duration,
    /// Polling stops once this long has passed in all, however busy the port is, so that the
    /// event loop (the dead-client clean-up tick, signals) runs at least this often.
    episode_cap: Duration,
    /// Windows to skip after the last miss (doubles per miss, 0 after a hit).
    backoff: u32,
    /// Windows still to skip.
    skip: u32,
}

/// What one window did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Spun {
    /// Polling is off, or this window was skipped after misses.
    No,
    /// It polled and caught this many requests (0: a miss).
    Caught(u64),
}

impl SpinWindow {
    /// A window of `window` after each answer, of at most `episode_cap` in a row.
    pub fn new(window: Duration, episode_cap: Duration) -> Self {
        Self {
            window,
            episode_cap,
            backoff: 0,
            skip: 0,
        }
    }

    /// Whether the selector never polls (a zero window): it only wakes on notifications.
    pub fn is_off(&self) -> bool {
        self.window.is_zero()
    }

    /// Polls with `serve` (which answers what is waiting and returns how many it answered)
    /// until the window passes without a request, the episode cap passes, or `stop` is raised;
    /// returns how many requests were answered. Skips the window (answers nothing) while
    /// backing off after misses.
    ///
    /// At the end the request listener is drained (`drain`) and `serve` runs once more. The
    /// clients' notifications of the requests caught while polling are still pending; draining
    /// them keeps the event loop from waking at once for nothing. A request sent just before
    /// the drain may have had its notification consumed by it, so it is answered right here
    /// instead of waiting for the next clean-up tick.
    pub fn run(
        &mut self,
        stop: &AtomicBool,
        serve: impl FnMut() -> u64,
        drain: impl FnOnce(),
    ) -> u64 {
        match self.poll(stop, serve, drain) {
            Spun::No => 0,
            Spun::Caught(n) => n,
        }
    }

    fn poll(
        &mut self,
        stop: &AtomicBool,
        mut serve: impl FnMut() -> u64,
        drain: impl FnOnce(),
    ) -> Spun {
        if self.is_off() {
            return Spun::No;
        }
        if self.skip > 0 {
            self.skip -= 1;
            return Spun::No;
        }
        let started = Instant::now();
        let mut last_answer = started;
        let mut answered = 0;
        loop {
            let served = serve();
            let now = Instant::now();
            if served > 0 {
                answered += served;
                last_answer = now;
            }
            if now - last_answer >= self.window
                || now - started >= self.episode_cap
                || stop.load(Ordering::Relaxed)
            {
                break;
            }
            // Yield rather than spin in place: where another thread is runnable on this core
            // (a producer's second GEMM thread, another client) it runs now; where none is,
            // this returns at once and polling goes on.
            std::thread::yield_now();
        }
        if answered > 0 {
            self.backoff = 0;
        } else {
            self.backoff = (self.backoff * 2).clamp(1, MAX_SKIPPED_WINDOWS);
            self.skip = self.backoff;
        }
        drain();
        Spun::Caught(answered + serve())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::cell::Cell;

    const MS: Duration = Duration::from_millis(1);

    #[test]
    fn a_zero_window_never_polls() {
        let calls = Cell::new(0);
        let mut window = SpinWindow::new(Duration::ZERO, 100 * MS);
        let answered = window.run(
            &AtomicBool::new(false),
            || {
                calls.set(calls.get() + 1);
                1
            },
            || panic!("nothing to drain when off"),
        );
        assert_eq!((answered, calls.get()), (0, 0));
        assert!(window.is_off());
    }

    #[test]
    fn polling_ends_one_window_after_the_last_request_then_drains_and_looks_again() {
        // Requests arrive at 0, 1 and 2 ms; the window is 3 ms: polling must last until about
        // 5 ms (never less), then drain, then one more look.
        let started = Instant::now();
        let arrivals = [0, 1, 2].map(|ms| started + ms * MS);
        let next = Cell::new(0);
        let drained_at = Cell::new(None);
        let last_look = Cell::new(None);
        let answered = SpinWindow::new(3 * MS, 1000 * MS).run(
            &AtomicBool::new(false),
            || {
                if drained_at.get().is_some() {
                    last_look.set(Some(Instant::now()));
                    return 7;
                }
                let i = next.get();
                if i < arrivals.len() && Instant::now() >= arrivals[i] {
                    next.set(i + 1);
                    1
                } else {
                    0
                }
            },
            || drained_at.set(Some(Instant::now())),
        );
        assert_eq!(
            answered,
            3 + 7,
            "three requests while polling, seven at the last look"
        );
        let drained = drained_at.get().expect("drained") - started;
        assert!(
            drained >= 5 * MS,
            "stopped {drained:?} after start, before the window passed"
        );
        assert!(last_look.get().expect("looked again") >= drained_at.get().unwrap());
    }

    #[test]
    fn a_busy_port_still_returns_to_the_event_loop_after_the_episode_cap() {
        let started = Instant::now();
        let answered = SpinWindow::new(10 * MS, 20 * MS).run(&AtomicBool::new(false), || 1, || {});
        let took = started.elapsed();
        assert!(took >= 20 * MS, "returned after {took:?}, before the cap");
        assert!(answered > 1);
    }

    #[test]
    fn windows_that_catch_nothing_are_skipped_ever_more_until_one_catches_a_request() {
        let mut window = SpinWindow::new(MS / 10, 1000 * MS);
        let stop = AtomicBool::new(false);
        let miss = |w: &mut SpinWindow| w.poll(&stop, || 0, || {});
        // Miss, skip 1, miss, skip 2, miss, skip 4, ... up to the cap.
        let mut pattern = Vec::new();
        for _ in 0..(1 + 1 + 1 + 2 + 1 + 4 + 1 + 8) {
            pattern.push(miss(&mut window) == Spun::No);
        }
        let skipped = |n| std::iter::repeat_n(true, n);
        let expected: Vec<bool> = std::iter::once(false)
            .chain(skipped(1))
            .chain([false])
            .chain(skipped(2))
            .chain([false])
            .chain(skipped(4))
            .chain([false])
            .chain(skipped(8))
            .collect();
        assert_eq!(pattern, expected);
        for _ in 0..200 {
            miss(&mut window);
        }
        assert_eq!(window.backoff, MAX_SKIPPED_WINDOWS);
        // A window that catches a request ends the backing off.
        while window.skip > 0 {
            assert_eq!(miss(&mut window), Spun::No);
        }
        let first = Cell::new(true);
        let caught = window.poll(&stop, || u64::from(first.replace(false)), || {});
        assert_eq!(caught, Spun::Caught(1));
        assert_eq!((window.backoff, window.skip), (0, 0));
        assert_ne!(miss(&mut window), Spun::No, "the next window polls again");
    }

    #[test]
    fn a_termination_request_ends_polling_at_once() {
        let stop = AtomicBool::new(true);
        let calls = Cell::new(0);
        let started = Instant::now();
        SpinWindow::new(60_000 * MS, 60_000 * MS).run(
            &stop,
            || {
                calls.set(calls.get() + 1);
                0
            },
            || {},
        );
        assert!(started.elapsed() < 60_000 * MS);
        assert_eq!(calls.get(), 2, "one poll, then the look after the drain");
    }
}
