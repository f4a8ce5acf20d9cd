//! One request, start to finish: validate, rank, time it, and never let a failure escape.
//!
//! Shared by the service and the offline mode, so both answer exactly alike.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::time::Instant;

use amf_bridge::decode::{decode_ping, decode_request, request_kind};
use amf_bridge::error::WireError;
use amf_bridge::limits::{Limits, ParamDefaults};
use amf_bridge::outcome::RankOutcome;
use amf_bridge::response::{empty_success, encode_outcome, error_response};
use amf_bridge::wire::{ErrorCode, FieldId, RequestHeader, RequestKind, ResponseHeader};

use crate::engine::{self, EngineError, EngineErrorKind, EngineOptions};

/// What the handler needs to know about the selector's configuration.
#[derive(Debug, Clone)]
pub struct HandlerConfig {
    pub limits: Limits,
    pub defaults: ParamDefaults,
    pub engine: EngineOptions,
}

fn engine_error(e: EngineError) -> WireError {
    let code = match e.kind {
        EngineErrorKind::InvalidInput => ErrorCode::BadParameter,
        EngineErrorKind::Numerical => ErrorCode::Numerical,
    };
    WireError::new(
        code,
        FieldId::from_name(e.field).unwrap_or(FieldId::Payload),
        e.message,
    )
}

/// Validates and ranks one request; decode time is recorded in the outcome.
pub fn rank_request(
    header: &RequestHeader,
    payload: &[u8],
    config: &HandlerConfig,
) -> Result<RankOutcome, WireError> {
    let started = Instant::now();
    let view = decode_request(header, payload, &config.limits, &config.defaults)?;
    let decode_us = started.elapsed().as_secs_f64() * 1e6;
    let mut outcome = engine::rank(&view, &config.engine).map_err(engine_error)?;
    outcome.timings.decode_us = decode_us;
    Ok(outcome)
}

/// Like [`rank_request`], but a panic anywhere inside becomes an `internal` error.
pub fn rank_request_guarded(
    header: &RequestHeader,
    payload: &[u8],
    config: &HandlerConfig,
) -> Result<RankOutcome, WireError> {
    catch_unwind(AssertUnwindSafe(|| rank_request(header, payload, config))).unwrap_or_else(|panic| {
        let what = panic
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| panic.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "unknown panic".into());
        tracing::error!(request_id = header.request_id, panic = %what, "request handler panicked; answering with an internal error");
        Err(WireError::new(
            ErrorCode::Internal,
            FieldId::Payload,
            format!("internal error while ranking (the selector keeps serving): {what}"),
        ))
    })
}

/// The full response (header and payload words) to one request.
pub fn answer(
    header: &RequestHeader,
    payload: &[u8],
    config: &HandlerConfig,
) -> (ResponseHeader, Vec<u64>) {
    if request_kind(header) == Some(RequestKind::Ping) {
        return match decode_ping(header, payload, &config.limits) {
            Ok(()) => (empty_success(header.request_id), vec![0]),
            Err(error) => (error_response(header.request_id, &error), vec![0]),
        };
    }
    match rank_request_guarded(header, payload, config) {
        Ok(outcome) => {
            let started = Instant::now();
            let (mut response, payload) = encode_outcome(header.request_id, &outcome);
            response.encode_seconds = started.elapsed().as_secs_f64();
            (response, payload)
        }
        Err(error) => {
            tracing::warn!(request_id = header.request_id, code = error.code.name(), field = error.field.name(), message = %error.message, "request rejected");
            (error_response(header.request_id, &error), vec![0])
        }
    }
}
