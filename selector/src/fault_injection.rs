//! A hidden test hook that makes the request handler misbehave on purpose.
//!
//! `amf-selector serve --fault-injection SPEC` (the flag is hidden from `--help`) installs a plan
//! that [`before_request`] applies inside the handler's `catch_unwind`, to every `rank`, `pool`
//! and `gp` request. `SPEC` is a comma-separated list of
//!
//! * `panic-on-seed=N`: panic while handling any request whose header carries `seed = N`; the
//!   selector must answer it with an `internal` error and keep serving;
//! * `delay-on-seed=N:MS`: sleep `MS` milliseconds before handling a request with `seed = N`,
//!   which keeps a request in flight long enough for a test to kill a process around it.
//!
//! Only the multi-process tests (`tests/rust/faults.rs`, `tests/rust/bad_input.rs`) use it. With
//! no plan installed the hook is one relaxed atomic load per request.

use std::str::FromStr;
use std::sync::OnceLock;
use std::time::Duration;

use amf_bridge::wire::RequestHeader;

/// What to do to which request.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct FaultPlan {
    /// Panic on requests with this seed.
    pub panic_on_seed: Option<u64>,
    /// Sleep this long before handling requests with this seed.
    pub delay_on_seed: Option<(u64, Duration)>,
}

static PLAN: OnceLock<FaultPlan> = OnceLock::new();

/// Why a `--fault-injection` spec was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("--fault-injection {spec:?}: {reason} (expected panic-on-seed=N and/or delay-on-seed=N:MS, comma separated)")]
pub struct FaultSpecError {
    spec: String,
    reason: String,
}

impl FromStr for FaultPlan {
    type Err = FaultSpecError;

    fn from_str(spec: &str) -> Result<Self, Self::Err> {
        let err = |reason: String| FaultSpecError {
            spec: spec.to_string(),
            reason,
        };
        let number = |s: &str| {
            s.trim()
                .parse::<u64>()
                .map_err(|e| err(format!("{s:?} is not a number: {e}")))
        };
        let mut plan = FaultPlan::default();
        for item in spec.split(',').filter(|s| !s.trim().is_empty()) {
            match item.trim().split_once('=') {
                Some(("panic-on-seed", seed)) => plan.panic_on_seed = Some(number(seed)?),
                Some(("delay-on-seed", value)) => {
                    let (seed, ms) = value
                        .split_once(':')
                        .ok_or_else(|| err(format!("{item:?} lacks :MS")))?;
                    plan.delay_on_seed = Some((number(seed)?, Duration::from_millis(number(ms)?)));
                }
                _ => return Err(err(format!("unknown fault {item:?}"))),
            }
        }
        Ok(plan)
    }
}

/// Installs `plan` for the life of the process; a second call is refused.
pub fn install(plan: FaultPlan) -> Result<(), FaultPlan> {
    if plan != FaultPlan::default() {
        tracing::warn!(
            ?plan,
            "fault injection is active: this selector misbehaves on purpose"
        );
    }
    PLAN.set(plan)
}

/// Applies the installed plan to one request (called inside the handler's `catch_unwind`).
pub fn before_request(header: &RequestHeader) {
    let Some(plan) = PLAN.get() else { return };
    if let Some((seed, delay)) = plan.delay_on_seed {
        if header.seed == seed {
            std::thread::sleep(delay);
        }
    }
    if plan.panic_on_seed == Some(header.seed) {
        panic!(
            "fault injection: panic-on-seed={} (request id {:#x})",
            header.seed, header.request_id
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::EngineOptions;
    use crate::handler::{answer, HandlerConfig};
    use amf_bridge::request::{OwnedMatrix, RankRequest, RequestParams};
    use amf_bridge::response::{decode_response, message_of};
    use amf_bridge::wire::ErrorCode;

    const PANIC_SEED: u64 = 0xFA17_0001;

    fn request(seed: u64) -> RankRequest {
        RankRequest {
            conditioning: None,
            targets: OwnedMatrix::new(vec![1.0, 0.0, 0.0, 1.0], 2, 2),
            target_weights: None,
            target_tasks: None,
            candidates: OwnedMatrix::new(vec![1.0, 0.0, 0.0, 1.0], 2, 2),
            candidate_block: vec![0, 1],
            block_task: vec![0, 1],
            block_weight: None,
            task_counts: None,
            params: RequestParams {
                seed,
                ..RequestParams::default()
            },
        }
    }

    #[test]
    fn specs_parse_and_bad_ones_are_refused() {
        let plan: FaultPlan = "panic-on-seed=7, delay-on-seed=9:250".parse().unwrap();
        assert_eq!(plan.panic_on_seed, Some(7));
        assert_eq!(plan.delay_on_seed, Some((9, Duration::from_millis(250))));
        assert_eq!("".parse::<FaultPlan>().unwrap(), FaultPlan::default());
        for bad in [
            "panic-on-seed",
            "panic-on-seed=x",
            "delay-on-seed=3",
            "explode=1",
        ] {
            let err = bad.parse::<FaultPlan>().unwrap_err();
            assert!(err.to_string().contains("panic-on-seed=N"), "{err}");
        }
    }

    #[test]
    fn a_panic_inside_the_handler_becomes_an_internal_error_and_the_next_request_succeeds() {
        // The plan is process-wide; no other unit test uses this seed.
        let _ = install(FaultPlan {
            panic_on_seed: Some(PANIC_SEED),
            delay_on_seed: None,
        });
        let config = HandlerConfig {
            limits: Default::default(),
            defaults: Default::default(),
            engine: EngineOptions::default(),
        };
        let (header, payload) = request(PANIC_SEED).encode(41);
        let (response, words) = answer(&header, bytemuck::cast_slice(&payload), &config);
        assert_eq!(response.request_id, 41);
        assert_eq!(response.status, ErrorCode::Internal.code());
        let message = message_of(&response);
        assert!(message.contains("panic-on-seed"), "{message}");
        assert!(decode_response(&response, bytemuck::cast_slice(&words)).is_err());

        let (header, payload) = request(PANIC_SEED + 1).encode(42);
        let (response, words) = answer(&header, bytemuck::cast_slice(&payload), &config);
        assert_eq!(response.status, 0, "{}", message_of(&response));
        let outcome = decode_response(&response, bytemuck::cast_slice(&words)).unwrap();
        assert_eq!(outcome.ranking.len(), 2);
    }
}
