//! The one error type of the wire contract: a code, the field it is about and a message that
//! names the limit that was broken.

use crate::wire::{ErrorCode, FieldId};

/// A request the selector refuses, or a response a client cannot read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{} ({}): {message}", code.name(), field.name())]
pub struct WireError {
    /// What kind of failure.
    pub code: ErrorCode,
    /// The request field (or header parameter) it is about.
    pub field: FieldId,
    /// Human-readable detail naming the value and the limit.
    pub message: String,
}

impl WireError {
    /// An error with `code` about `field`.
    pub fn new(code: ErrorCode, field: FieldId, message: impl Into<String>) -> Self {
        Self {
            code,
            field,
            message: message.into(),
        }
    }
}

/// Shorthand for `Err(WireError::new(..))`.
pub(crate) fn fail<T>(
    code: ErrorCode,
    field: FieldId,
    message: impl Into<String>,
) -> Result<T, WireError> {
    Err(WireError::new(code, field, message))
}
