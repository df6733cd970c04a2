//! The worker crate's one error type.

use thiserror::Error;

#[derive(Debug, Error)]
pub enum WorkerError {
    /// Bad input: names the offending field and says why.
    #[error("invalid {field}: {reason}")]
    Invalid { field: String, reason: String },
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    /// The coordinator refused this worker for good (wrong token, protocol mismatch).
    #[error("the coordinator refused this worker: {0}")]
    Refused(String),
    #[error("{path}: not valid JSON for {expected}: {source}")]
    Json {
        path: String,
        expected: &'static str,
        #[source]
        source: serde_json::Error,
    },
}

impl WorkerError {
    pub fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::Invalid {
            field: field.into(),
            reason: reason.into(),
        }
    }
}
