//! iceoryx2 service names of a selector instance, and instance-name validation.
//!
//! An instance `NAME` owns three services:
//! * `amf-selector/NAME/rank`: request-response, request = [`crate::wire::RequestHeader`] +
//!   `[u64]` payload, response = [`crate::wire::ResponseHeader`] + `[u64]` payload;
//! * `amf-selector/NAME/rank/request-ready`: event; a client notifies it after sending a request,
//!   which wakes the selector's WaitSet (no busy polling anywhere);
//! * `amf-selector/NAME/rank/response-ready`: event; the selector notifies it after sending
//!   responses; every client's listener wakes and checks its own pending responses.

use serde::Serialize;

/// Longest accepted instance name.
pub const MAX_INSTANCE_NAME_LEN: usize = 64;

/// The instance used when none is given.
pub const DEFAULT_INSTANCE: &str = "default";

/// The service names of one instance.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct ServiceNames {
    /// The request-response service.
    pub rank: String,
    /// The event a client notifies after sending a request.
    pub request_ready: String,
    /// The event the selector notifies after answering.
    pub response_ready: String,
}

impl ServiceNames {
    /// The names of instance `instance`, after validating it.
    pub fn for_instance(instance: &str) -> Result<Self, InstanceNameError> {
        validate_instance_name(instance)?;
        Ok(Self::format(instance))
    }

    /// The names with the literal placeholder `{instance}` (for the wire-layout export).
    pub fn template() -> Self {
        Self::format("{instance}")
    }

    fn format(instance: &str) -> Self {
        Self {
            rank: format!("amf-selector/{instance}/rank"),
            request_ready: format!("amf-selector/{instance}/rank/request-ready"),
            response_ready: format!("amf-selector/{instance}/rank/response-ready"),
        }
    }
}

/// Why an instance name was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum InstanceNameError {
    /// The name is empty.
    #[error("instance name is empty")]
    Empty,
    /// The name is longer than [`MAX_INSTANCE_NAME_LEN`] bytes.
    #[error("instance name is {len} bytes long; the limit is {MAX_INSTANCE_NAME_LEN}")]
    TooLong {
        /// Its length in bytes.
        len: usize,
    },
    /// The name holds a character outside `[A-Za-z0-9_-]`.
    #[error(
        "instance name {name:?} contains {bad:?}; allowed are ASCII letters, digits, '-' and '_' \
         (names become shared-memory file names, so nothing may escape the directory)"
    )]
    BadCharacter {
        /// The name.
        name: String,
        /// The first character that is not allowed.
        bad: char,
    },
}

/// Instance names become parts of shared-memory file names: only `[A-Za-z0-9_-]{1,64}`.
pub fn validate_instance_name(name: &str) -> Result<(), InstanceNameError> {
    if name.is_empty() {
        return Err(InstanceNameError::Empty);
    }
    if name.len() > MAX_INSTANCE_NAME_LEN {
        return Err(InstanceNameError::TooLong { len: name.len() });
    }
    if let Some(bad) = name
        .chars()
        .find(|c| !(c.is_ascii_alphanumeric() || *c == '-' || *c == '_'))
    {
        return Err(InstanceNameError::BadCharacter {
            name: name.to_string(),
            bad,
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accepts_plain_names() {
        assert!(ServiceNames::for_instance("job-7_a").is_ok());
        assert_eq!(
            ServiceNames::for_instance("x").unwrap().rank,
            "amf-selector/x/rank"
        );
    }

    #[test]
    fn refuses_escapes_and_oddities() {
        for bad in ["", "../etc", "a/b", "a b", "é", "a\0b", &"x".repeat(65)] {
            assert!(validate_instance_name(bad).is_err(), "{bad:?} accepted");
        }
    }
}
