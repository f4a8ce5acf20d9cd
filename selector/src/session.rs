//! The selector's stateful sessions: what each holds, its limits, and how it is opened, grown
//! and closed.
//!
//! A session is opened by one iceoryx2 client port (its owner) and only that port may append
//! to, rank against or close it; any other gets `not_session_owner`. Ownership, idle expiry
//! (`sessions.idle_expiry_s`), the end with the owner's port and the ids (which tell a
//! restarted selector's from a closed session's) are the [`crate::registry`]'s. Sessions live
//! in the selector's memory only: a restarted selector has none.

use std::collections::HashSet;

use amf_bridge::decode::{KappaSource, SessionOpenView};
use amf_bridge::error::WireError;
use amf_bridge::limits::SessionLimits;
use amf_bridge::response::SessionInfo;
use amf_bridge::view::MatrixView;
use amf_bridge::wire::{ErrorCode, FieldId};

use crate::engine::{self, EngineError, EngineOptions, SessionPosterior};
use crate::registry::{fresh_epoch, Ended, Names, Registry};

const NAMES: Names = Names {
    what: "session",
    how_to_open: "open a session first (session_open answers with its id)",
    unknown: ErrorCode::UnknownSession,
    not_owner: ErrorCode::NotSessionOwner,
    id_field: FieldId::SessionId,
    expiry_key: "sessions.idle_expiry_s",
};

/// Every open session of a selector, with the limits they are held to.
pub struct SessionStore {
    limits: SessionLimits,
    sessions: Registry<SessionPosterior>,
}

fn limit(field: FieldId, message: String) -> WireError {
    WireError::new(ErrorCode::LimitExceeded, field, message)
}

/// An engine error of a session request as a wire error.
pub fn engine_error(e: EngineError) -> WireError {
    let code = match e.kind {
        engine::EngineErrorKind::InvalidInput => ErrorCode::BadParameter,
        engine::EngineErrorKind::Numerical => ErrorCode::Numerical,
    };
    WireError::new(
        code,
        FieldId::from_name(e.field).unwrap_or(FieldId::Payload),
        e.message,
    )
}

impl SessionStore {
    /// An empty store with a fresh epoch.
    pub fn new(limits: SessionLimits) -> Self {
        Self::with_epoch(limits, fresh_epoch())
    }

    /// An empty store whose ids start with `epoch` (tests).
    pub fn with_epoch(limits: SessionLimits, epoch: u32) -> Self {
        Self {
            limits,
            sessions: Registry::new(NAMES, limits.idle_expiry_s, epoch),
        }
    }

    /// Sessions open now.
    pub fn len(&self) -> usize {
        self.sessions.len()
    }

    /// Whether no session is open.
    pub fn is_empty(&self) -> bool {
        self.sessions.is_empty()
    }

    /// Bytes all open sessions' posteriors hold.
    pub fn bytes(&self) -> u64 {
        self.sessions.values().map(SessionPosterior::bytes).sum()
    }

    fn info(id: u64, s: &SessionPosterior) -> SessionInfo {
        SessionInfo {
            session_id: id,
            kappa: s.kappa(),
            rows: s.rows() as u64,
            bytes: s.bytes(),
        }
    }

    fn check_rows(&self, rows: u64) -> Result<(), WireError> {
        if rows > self.limits.max_rows {
            return Err(limit(
                FieldId::Conditioning,
                format!(
                    "the session would hold {rows} conditioning rows; the limit sessions.max_rows is {}",
                    self.limits.max_rows
                ),
            ));
        }
        Ok(())
    }

    /// `extra` more bytes must fit under `sessions.max_bytes`.
    fn check_bytes(&self, extra: u64) -> Result<(), WireError> {
        let held = self.bytes();
        if held.saturating_add(extra) > self.limits.max_bytes {
            return Err(limit(
                FieldId::Conditioning,
                format!(
                    "the session's posterior needs {extra} more bytes but open sessions hold {held}; the limit sessions.max_bytes is {}",
                    self.limits.max_bytes
                ),
            ));
        }
        Ok(())
    }

    /// Opens a session for `owner` and conditions it on the request's rows.
    pub fn open(
        &mut self,
        owner: u128,
        view: &SessionOpenView<'_>,
        opts: &EngineOptions,
    ) -> Result<SessionInfo, WireError> {
        if self.sessions.len() as u64 >= u64::from(self.limits.max_sessions) {
            return Err(limit(
                FieldId::SessionId,
                format!(
                    "{} sessions are open; the limit sessions.max_sessions is {}: close one first",
                    self.sessions.len(),
                    self.limits.max_sessions
                ),
            ));
        }
        let rows = view.conditioning;
        self.check_rows(rows.rows as u64)?;
        self.check_bytes(SessionPosterior::bytes_with(rows.cols, rows.rows))?;
        let kappa = match view.kappa {
            KappaSource::One => 1.0,
            KappaSource::Explicit(k) => k,
            KappaSource::Targets { rows, sum_squares } => {
                engine::kappa_of(rows, Some(sum_squares)).map_err(engine_error)?
            }
        };
        let mut posterior = SessionPosterior::new(rows.cols, view.noise_var, view.prior_var, kappa)
            .map_err(engine_error)?;
        posterior.append(rows, opts).map_err(engine_error)?;
        let mut info = Self::info(0, &posterior);
        info.session_id = self.sessions.insert(owner, posterior);
        let id = info.session_id;
        tracing::info!(
            session_id = format!("{id:#x}"),
            owner = format!("{owner:#x}"),
            rows = info.rows,
            kappa,
            "session opened"
        );
        Ok(info)
    }

    /// The session `id` for a request of `owner` (see [`Registry::lookup`]); marks it used.
    pub fn lookup(&mut self, id: u64, owner: u128) -> Result<&mut SessionPosterior, WireError> {
        Ok(&mut self.sessions.lookup(id, owner)?.value)
    }

    /// Appends rows to session `id` of `owner`, within the row and memory limits.
    pub fn append(
        &mut self,
        id: u64,
        owner: u128,
        rows: MatrixView<'_, f32>,
        opts: &EngineOptions,
    ) -> Result<SessionInfo, WireError> {
        let (total, now_bytes, dim) = {
            let s = self.lookup(id, owner)?;
            (s.rows() + rows.rows, s.bytes(), s.dim())
        };
        self.check_rows(total as u64)?;
        self.check_bytes(SessionPosterior::bytes_with(dim, total).saturating_sub(now_bytes))?;
        let session = self.lookup(id, owner)?;
        session.append(rows, opts).map_err(engine_error)?;
        Ok(Self::info(id, session))
    }

    /// Closes session `id` of `owner`; returns what it held.
    pub fn close(&mut self, id: u64, owner: u128) -> Result<SessionInfo, WireError> {
        let info = Self::info(id, self.lookup(id, owner)?);
        self.sessions.end(id, Ended::Closed);
        Ok(info)
    }

    /// Drops sessions unused for longer than `sessions.idle_expiry_s`, and, with `live_owners`,
    /// those whose owner is not among them. Returns how many were dropped.
    pub fn sweep(&mut self, live_owners: Option<&HashSet<u128>>) -> usize {
        self.sessions.sweep(live_owners)
    }
}
