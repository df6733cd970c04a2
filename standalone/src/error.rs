//! The standalone pipeline's one error type.

use thiserror::Error;

#[derive(Debug, Error)]
pub enum Error {
    /// What the in-process coordinator refused or failed with, as it would say over REST.
    #[error(transparent)]
    Coordinator(#[from] coordinator::Error),
    /// A bad command-line value: names the flag and says why.
    #[error("invalid {field}: {reason}")]
    Invalid { field: String, reason: String },
    #[error("{path}: {cause}")]
    Io { path: String, cause: std::io::Error },
    /// A stored record that does not read back (a training report, an evaluation).
    #[error("internal: {0}")]
    Internal(String),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::Invalid {
            field: field.into(),
            reason: reason.into(),
        }
    }

    pub fn io(path: impl AsRef<std::path::Path>, cause: std::io::Error) -> Self {
        Self::Io {
            path: path.as_ref().display().to_string(),
            cause,
        }
    }
}
