//! The engine's error type: what went wrong, which request field it concerns, and why.
//!
//! The service turns these into a response status plus a message naming the offending field
//! (docs/design.md#errors: a code, the field it is about and a message), so every error
//! carries a stable `field` name from the wire contract rather than an internal variable name.

use std::fmt;

/// Broad class of an engine failure.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum EngineErrorKind {
    /// The request is well-formed on the wire but its values make the computation undefined
    /// (e.g. normalising by a zero mean squared norm), or it breaks an invariant validation
    /// should have established.
    InvalidInput,
    /// A factorisation failed or a result was not finite (extreme feature scales).
    Numerical,
}

impl fmt::Display for EngineErrorKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            EngineErrorKind::InvalidInput => "invalid input",
            EngineErrorKind::Numerical => "numerical failure",
        })
    }
}

/// An engine failure: its kind, the request field it concerns and a human-readable message.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{kind} in `{field}`: {message}")]
pub struct EngineError {
    /// What kind of failure.
    pub kind: EngineErrorKind,
    /// Wire name of the offending field (`targets`, `target_weights`, `candidates`, ...).
    pub field: &'static str,
    /// Human-readable detail.
    pub message: String,
}

impl EngineError {
    pub(crate) fn invalid(field: &'static str, message: impl Into<String>) -> Self {
        Self {
            kind: EngineErrorKind::InvalidInput,
            field,
            message: message.into(),
        }
    }

    pub(crate) fn numerical(field: &'static str, message: impl Into<String>) -> Self {
        Self {
            kind: EngineErrorKind::Numerical,
            field,
            message: message.into(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn display_names_kind_and_field() {
        let e = EngineError::invalid("targets", "cannot normalize");
        assert_eq!(
            e.to_string(),
            "invalid input in `targets`: cannot normalize"
        );
    }
}
