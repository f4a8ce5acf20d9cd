//! The selector's stateful sessions: who owns each, what it holds, when it ends.
//!
//! A session is opened by one iceoryx2 client port (its owner, the request's origin) and only
//! that port may append to, rank against or close it; any other gets `not_session_owner`. It
//! ends when its owner closes it, after `sessions.idle_expiry_s` without use, or when its owner's
//! port is gone from the service (the client closed it, exited, or was killed: the selector's
//! periodic dead-node clean-up removes a killed client's port, and the same tick drops its
//! sessions). Sessions live in the selector's memory only: a restarted selector has none.
//!
//! Ids are `epoch << 32 | counter`, the epoch drawn at start-up, so an id from an earlier run
//! of the selector is told apart from one this run closed: the error says the selector may
//! have restarted. The ids of recently ended sessions are remembered (up to
//! [`TOMBSTONES`]) so the error can also say why one ended.

use std::collections::{HashMap, HashSet, VecDeque};
use std::time::{Duration, Instant};

use amf_bridge::decode::{KappaSource, SessionOpenView};
use amf_bridge::error::WireError;
use amf_bridge::limits::SessionLimits;
use amf_bridge::response::SessionInfo;
use amf_bridge::view::MatrixView;
use amf_bridge::wire::{ErrorCode, FieldId};

use crate::engine::{self, EngineError, EngineOptions, SessionPosterior};

/// Ended sessions whose end is remembered for the error message.
pub const TOMBSTONES: usize = 4096;

/// Why a session ended.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Ended {
    /// Closed by its owner.
    Closed,
    /// Unused for this many seconds.
    Expired(f64),
    /// Its owner's client port went away (closed, exited or killed).
    OwnerGone,
}

/// One open session.
pub struct Session {
    /// `UniqueClientId::value()` of the client port that opened it.
    pub owner: u128,
    /// Its posterior.
    pub posterior: SessionPosterior,
    last_used: Instant,
}

/// Every open session of a selector, with the limits they are held to.
pub struct SessionStore {
    limits: SessionLimits,
    epoch: u32,
    counter: u32,
    sessions: HashMap<u64, Session>,
    ended: HashMap<u64, Ended>,
    ended_order: VecDeque<u64>,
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
    /// An empty store; the epoch comes from the clock and the process id, so that two runs of
    /// the selector practically never share one.
    pub fn new(limits: SessionLimits) -> Self {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as u64);
        let mixed =
            (nanos ^ (u64::from(std::process::id()) << 17)).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        let epoch = ((mixed >> 32) as u32).max(1);
        Self::with_epoch(limits, epoch)
    }

    /// An empty store whose ids start with `epoch` (tests).
    pub fn with_epoch(limits: SessionLimits, epoch: u32) -> Self {
        Self {
            limits,
            epoch,
            counter: 0,
            sessions: HashMap::new(),
            ended: HashMap::new(),
            ended_order: VecDeque::new(),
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
        self.sessions.values().map(|s| s.posterior.bytes()).sum()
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
            KappaSource::Targets(t) => engine::kappa_of(t).map_err(engine_error)?,
        };
        let mut posterior = SessionPosterior::new(rows.cols, view.noise_var, view.prior_var, kappa)
            .map_err(engine_error)?;
        posterior.append(rows, opts).map_err(engine_error)?;
        // Ids never repeat within a run: the counter has 2^32 values and wrapping past them
        // skips ids still open.
        let id = loop {
            self.counter = self.counter.wrapping_add(1).max(1);
            let id = (u64::from(self.epoch) << 32) | u64::from(self.counter);
            if !self.sessions.contains_key(&id) {
                break id;
            }
        };
        let info = Self::info(id, &posterior);
        self.sessions.insert(
            id,
            Session {
                owner,
                posterior,
                last_used: Instant::now(),
            },
        );
        tracing::info!(
            session_id = format!("{id:#x}"),
            owner = format!("{owner:#x}"),
            rows = info.rows,
            kappa,
            "session opened"
        );
        Ok(info)
    }

    fn remember(&mut self, id: u64, why: Ended) {
        if self.ended_order.len() >= TOMBSTONES {
            if let Some(old) = self.ended_order.pop_front() {
                self.ended.remove(&old);
            }
        }
        self.ended.insert(id, why);
        self.ended_order.push_back(id);
    }

    fn end(&mut self, id: u64, why: Ended) {
        if self.sessions.remove(&id).is_some() {
            tracing::info!(session_id = format!("{id:#x}"), reason = ?why, "session ended");
            self.remember(id, why);
        }
    }

    fn unknown(&self, id: u64) -> WireError {
        let message = if id == 0 {
            "session_id is 0: open a session first (session_open answers with its id)".to_string()
        } else if let Some(why) = self.ended.get(&id) {
            match why {
                Ended::Closed => format!("unknown session {id:#x}: it was closed"),
                Ended::Expired(s) => format!(
                    "unknown session {id:#x}: session expired after {s:.0} s unused (sessions.idle_expiry_s) and was freed; open a new one"
                ),
                Ended::OwnerGone => format!(
                    "unknown session {id:#x}: its owner's client went away and the session was dropped with it"
                ),
            }
        } else if (id >> 32) as u32 != self.epoch {
            format!(
                "unknown session {id:#x}: this selector run never opened it; the selector may have restarted (sessions do not survive a restart): open a new session"
            )
        } else {
            format!("unknown session {id:#x}: it was closed or expired")
        };
        WireError::new(ErrorCode::UnknownSession, FieldId::SessionId, message)
    }

    /// The session `id` for a request of `owner`: unknown, expired (which frees it) and
    /// foreign sessions are errors. Marks it used.
    pub fn lookup(&mut self, id: u64, owner: u128) -> Result<&mut Session, WireError> {
        let idle = Duration::from_secs_f64(self.limits.idle_expiry_s.max(0.0));
        let Some(session) = self.sessions.get(&id) else {
            return Err(self.unknown(id));
        };
        if session.owner != owner {
            return Err(WireError::new(
                ErrorCode::NotSessionOwner,
                FieldId::SessionId,
                format!(
                    "session {id:#x} belongs to another client: only the client port that opened a session may use or close it"
                ),
            ));
        }
        if session.last_used.elapsed() > idle {
            self.end(id, Ended::Expired(self.limits.idle_expiry_s));
            return Err(self.unknown(id));
        }
        let session = self.sessions.get_mut(&id).expect("checked above");
        session.last_used = Instant::now();
        Ok(session)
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
            let s = &self.lookup(id, owner)?.posterior;
            (s.rows() + rows.rows, s.bytes(), s.dim())
        };
        self.check_rows(total as u64)?;
        self.check_bytes(SessionPosterior::bytes_with(dim, total).saturating_sub(now_bytes))?;
        let session = self.sessions.get_mut(&id).expect("looked up above");
        session.posterior.append(rows, opts).map_err(engine_error)?;
        Ok(Self::info(id, &session.posterior))
    }

    /// Closes session `id` of `owner`; returns what it held.
    pub fn close(&mut self, id: u64, owner: u128) -> Result<SessionInfo, WireError> {
        let info = Self::info(id, &self.lookup(id, owner)?.posterior);
        self.end(id, Ended::Closed);
        Ok(info)
    }

    /// Drops sessions unused for longer than `sessions.idle_expiry_s`, and, with `live_owners`,
    /// those whose owner is not among them. Returns how many were dropped.
    pub fn sweep(&mut self, live_owners: Option<&HashSet<u128>>) -> usize {
        let idle = Duration::from_secs_f64(self.limits.idle_expiry_s.max(0.0));
        let mut gone = Vec::new();
        for (&id, s) in &self.sessions {
            if live_owners.is_some_and(|live| !live.contains(&s.owner)) {
                gone.push((id, Ended::OwnerGone));
            } else if s.last_used.elapsed() > idle {
                gone.push((id, Ended::Expired(self.limits.idle_expiry_s)));
            }
        }
        let n = gone.len();
        for (id, why) in gone {
            self.end(id, why);
        }
        n
    }
}
