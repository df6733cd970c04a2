//! The worker crate's one error type.

use std::path::PathBuf;
use thiserror::Error;

/// Underlying errors are part of the one-line message (`cause`), not a separate source that
/// an error report would print a second time.
#[derive(Debug, Error)]
pub enum WorkerError {
    /// Bad input: names the offending field and says why.
    #[error("invalid {field}: {reason}")]
    Invalid { field: String, reason: String },
    #[error("{path}: {cause}")]
    Io { path: String, cause: std::io::Error },
    /// The coordinator refused this worker for good (wrong token, protocol mismatch).
    #[error("the coordinator refused this worker: {0}")]
    Refused(String),
    /// A model file that does not read as a policy: names the file and what is wrong.
    #[error("{}: model: {reason}", path.display())]
    Model { path: PathBuf, reason: String },
    #[error("{path}: not valid JSON for {expected}: {cause}")]
    Json {
        path: String,
        expected: &'static str,
        cause: serde_json::Error,
    },
}

impl WorkerError {
    pub fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::Invalid {
            field: field.into(),
            reason: reason.into(),
        }
    }

    pub fn model(path: impl Into<PathBuf>, reason: impl ToString) -> Self {
        Self::Model {
            path: path.into(),
            reason: reason.to_string(),
        }
    }

    pub fn io(path: impl Into<String>, cause: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            cause,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::error::Error as _;

    #[test]
    fn a_cause_is_printed_once_in_the_message_and_is_not_also_a_source() {
        let io = WorkerError::io("cases.json", std::io::Error::other("gone"));
        assert_eq!(io.to_string(), "cases.json: gone");
        assert!(io.source().is_none());
    }
}
