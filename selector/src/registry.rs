//! What the selector keeps for a client between its requests (sessions, sharded rankings):
//! ids, owners, idle expiry, and why an id is no longer known.
//!
//! An entry belongs to the iceoryx2 client port that created it (its owner, the request's
//! origin): only that port may use it, any other gets the kind's "not owner" error. It ends
//! when its owner ends it, after `idle_expiry_s` without use, or when its owner's port is gone
//! from the service (see [`Registry::sweep`]). Entries live in the selector's memory only.
//!
//! Ids are `epoch << 32 | counter`, the epoch drawn at start-up, so an id from an earlier run
//! of the selector is told apart from one this run ended: the error says the selector may
//! have restarted. The ids of recently ended entries are remembered (up to [`TOMBSTONES`]) so
//! the error can also say why one ended.

use std::collections::{HashMap, HashSet, VecDeque};
use std::time::{Duration, Instant};

use amf_bridge::error::WireError;
use amf_bridge::wire::{ErrorCode, FieldId};

/// Ended entries whose end is remembered for the error message.
pub const TOMBSTONES: usize = 4096;

/// What a registry holds, as its errors name it.
#[derive(Debug, Clone, Copy)]
pub struct Names {
    /// "session", "sharded ranking".
    pub what: &'static str,
    /// How a client makes one ("open a session first (session_open answers with its id)").
    pub how_to_open: &'static str,
    /// The code of an unknown id.
    pub unknown: ErrorCode,
    /// The code of another client's id.
    pub not_owner: ErrorCode,
    /// The field the id travels in.
    pub id_field: FieldId,
    /// The configuration key of the idle expiry.
    pub expiry_key: &'static str,
}

/// Why an entry ended.
#[derive(Debug, Clone, PartialEq)]
pub enum Ended {
    /// Its owner closed it.
    Closed,
    /// It ran to its end (a sharded ranking after its last step).
    Finished,
    /// A request about it failed, which ends it; the failure's message.
    Failed(String),
    /// Unused for this many seconds.
    Expired(f64),
    /// Its owner's client port went away (closed, exited or killed).
    OwnerGone,
}

/// One entry and its owner.
#[derive(Debug)]
pub struct Entry<T> {
    /// `UniqueClientId::value()` of the client port that made it.
    pub owner: u128,
    /// What the entry holds.
    pub value: T,
    last_used: Instant,
}

/// The entries of one kind, with their idle expiry.
pub struct Registry<T> {
    names: Names,
    idle_expiry_s: f64,
    epoch: u32,
    counter: u32,
    entries: HashMap<u64, Entry<T>>,
    ended: HashMap<u64, Ended>,
    ended_order: VecDeque<u64>,
}

/// An epoch from the clock and the process id, so that two runs of the selector practically
/// never share one.
pub fn fresh_epoch() -> u32 {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    let mixed = (nanos ^ (u64::from(std::process::id()) << 17)).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    ((mixed >> 32) as u32).max(1)
}

impl<T> Registry<T> {
    /// An empty registry whose ids start with `epoch`.
    pub fn new(names: Names, idle_expiry_s: f64, epoch: u32) -> Self {
        Self {
            names,
            idle_expiry_s,
            epoch,
            counter: 0,
            entries: HashMap::new(),
            ended: HashMap::new(),
            ended_order: VecDeque::new(),
        }
    }

    /// Number of live entries.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// Whether no entry is live.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Every entry's value.
    pub fn values(&self) -> impl Iterator<Item = &T> {
        self.entries.values().map(|e| &e.value)
    }

    /// Entries of `owner`.
    pub fn count_of(&self, owner: u128) -> usize {
        self.entries.values().filter(|e| e.owner == owner).count()
    }

    /// Adds `value` for `owner` under a new id.
    pub fn insert(&mut self, owner: u128, value: T) -> u64 {
        // Ids never repeat within a run: the counter has 2^32 values and wrapping past them
        // skips ids still in use.
        let id = loop {
            self.counter = self.counter.wrapping_add(1).max(1);
            let id = (u64::from(self.epoch) << 32) | u64::from(self.counter);
            if !self.entries.contains_key(&id) {
                break id;
            }
        };
        self.entries.insert(
            id,
            Entry {
                owner,
                value,
                last_used: Instant::now(),
            },
        );
        id
    }

    fn idle(&self) -> Duration {
        Duration::from_secs_f64(self.idle_expiry_s.max(0.0))
    }

    /// The entry `id` for a request of `owner`: unknown, expired (which ends it) and foreign
    /// entries are errors. Marks it used.
    pub fn lookup(&mut self, id: u64, owner: u128) -> Result<&mut Entry<T>, WireError> {
        let Some(entry) = self.entries.get(&id) else {
            return Err(self.unknown(id));
        };
        if entry.owner != owner {
            return Err(WireError::new(
                self.names.not_owner,
                self.names.id_field,
                format!(
                    "{} {id:#x} belongs to another client: only the client port that opened it may use or close it",
                    self.names.what
                ),
            ));
        }
        if entry.last_used.elapsed() > self.idle() {
            self.end(id, Ended::Expired(self.idle_expiry_s));
            return Err(self.unknown(id));
        }
        let entry = self.entries.get_mut(&id).expect("checked above");
        entry.last_used = Instant::now();
        Ok(entry)
    }

    /// Ends entry `id` (if it is there) and remembers why; returns its value.
    pub fn end(&mut self, id: u64, why: Ended) -> Option<T> {
        let entry = self.entries.remove(&id)?;
        tracing::info!(what = self.names.what, id = format!("{id:#x}"), reason = ?why, "ended");
        if self.ended_order.len() >= TOMBSTONES {
            if let Some(old) = self.ended_order.pop_front() {
                self.ended.remove(&old);
            }
        }
        self.ended.insert(id, why);
        self.ended_order.push_back(id);
        Some(entry.value)
    }

    /// The error for an id that is not (or no longer) known, saying why where it can.
    pub fn unknown(&self, id: u64) -> WireError {
        let what = self.names.what;
        let field = self.names.id_field.name();
        let message = if id == 0 {
            format!(
                "{} is 0: {}",
                self.names.id_field.name(),
                self.names.how_to_open
            )
        } else if let Some(why) = self.ended.get(&id) {
            match why {
                Ended::Closed => format!("unknown {what} {id:#x} ({field}): it was closed"),
                Ended::Finished => format!(
                    "unknown {what} {id:#x} ({field}): it finished (its last step was answered)"
                ),
                Ended::Failed(message) => {
                    format!("unknown {what} {id:#x} ({field}): it failed and was freed ({message})")
                }
                Ended::Expired(s) => format!(
                    "unknown {what} {id:#x} ({field}): {what} expired after {s:.0} s unused ({}) and was freed; open a new one",
                    self.names.expiry_key
                ),
                Ended::OwnerGone => format!(
                    "unknown {what} {id:#x} ({field}): its owner's client went away and it was dropped with it"
                ),
            }
        } else if (id >> 32) as u32 != self.epoch {
            format!(
                "unknown {what} {id:#x} ({field}): this selector run never opened it; the selector may have restarted ({what}s do not survive a restart): open a new one"
            )
        } else {
            format!("unknown {what} {id:#x} ({field}): it was closed or expired")
        };
        WireError::new(self.names.unknown, self.names.id_field, message)
    }

    /// Ends entries unused for longer than the idle expiry, and, with `live_owners`, those
    /// whose owner is not among them. Returns how many ended.
    pub fn sweep(&mut self, live_owners: Option<&HashSet<u128>>) -> usize {
        let idle = self.idle();
        let mut gone = Vec::new();
        for (&id, e) in &self.entries {
            if live_owners.is_some_and(|live| !live.contains(&e.owner)) {
                gone.push((id, Ended::OwnerGone));
            } else if e.last_used.elapsed() > idle {
                gone.push((id, Ended::Expired(self.idle_expiry_s)));
            }
        }
        let n = gone.len();
        for (id, why) in gone {
            self.end(id, why);
        }
        n
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const NAMES: Names = Names {
        what: "thing",
        how_to_open: "open one first",
        unknown: ErrorCode::UnknownRanking,
        not_owner: ErrorCode::NotRankingOwner,
        id_field: FieldId::RankingId,
        expiry_key: "things.idle_expiry_s",
    };

    #[test]
    fn owners_expiry_and_reasons() {
        let mut r = Registry::new(NAMES, 3600.0, 7);
        let a = r.insert(1, "a");
        let b = r.insert(2, "b");
        assert_ne!(a, b);
        assert_eq!(a >> 32, 7);
        assert_eq!(r.lookup(a, 1).unwrap().value, "a");
        assert_eq!(r.lookup(a, 2).unwrap_err().code, ErrorCode::NotRankingOwner);
        assert_eq!(r.count_of(1), 1);
        r.end(a, Ended::Finished);
        let e = r.lookup(a, 1).unwrap_err();
        assert_eq!(e.code, ErrorCode::UnknownRanking);
        assert!(e.message.contains("finished"), "{}", e.message);
        let e = r.lookup((8u64 << 32) | 1, 1).unwrap_err();
        assert!(e.message.contains("restarted"), "{}", e.message);
        assert!(r
            .lookup(0, 1)
            .unwrap_err()
            .message
            .contains("open one first"));
        let live: HashSet<u128> = [1].into();
        assert_eq!(r.sweep(Some(&live)), 1);
        assert!(r.lookup(b, 2).unwrap_err().message.contains("went away"));
        let mut r = Registry::new(NAMES, 0.0, 7);
        let c = r.insert(1, "c");
        std::thread::sleep(Duration::from_millis(5));
        let e = r.lookup(c, 1).unwrap_err();
        assert!(e.message.contains("things.idle_expiry_s"), "{}", e.message);
        assert!(r.is_empty());
    }
}
