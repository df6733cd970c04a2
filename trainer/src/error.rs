use std::path::PathBuf;

/// Everything the trainer library can fail with; each variant names the file, field or
/// setting at fault so a bad shard or flag is diagnosable from the message alone. Underlying
/// errors are part of that one-line message (`cause`), not a separate source to print again.
#[derive(Debug, thiserror::Error)]
pub enum TrainerError {
    #[error("{path}: {cause}")]
    Io {
        path: PathBuf,
        cause: std::io::Error,
    },
    #[error("{path}: not a readable Parquet file: {cause}")]
    Parquet {
        path: PathBuf,
        cause: parquet::errors::ParquetError,
    },
    #[error("{path}: reading record batch: {cause}")]
    Arrow {
        path: PathBuf,
        cause: arrow_schema::ArrowError,
    },
    #[error("{path}: column `{column}`: {reason}")]
    Schema {
        path: PathBuf,
        column: String,
        reason: String,
    },
    #[error("{path}: {reason}")]
    Shard { path: PathBuf, reason: String },
    #[error("dataset: {0}")]
    Dataset(String),
    /// The training device could not be brought up.
    #[error("backend {backend}: {reason}")]
    Device {
        backend: &'static str,
        reason: String,
    },
    #[error("invalid setting `{field}`: {reason}")]
    Setting { field: &'static str, reason: String },
    #[error("training diverged: {0}")]
    Diverged(String),
    /// The coordinator refused a call or sent something unusable.
    #[error("fleet: {0}")]
    Fleet(String),
    #[error("evaluation: {0}")]
    Evaluation(String),
    #[error("{path}: model export: {reason}")]
    Export { path: PathBuf, reason: String },
    /// What the worker's policy code refused (the law, its scalers, features or files).
    #[error(transparent)]
    Policy(worker::WorkerError),
}

pub type Result<T, E = TrainerError> = std::result::Result<T, E>;

impl TrainerError {
    pub(crate) fn io(path: impl Into<PathBuf>, cause: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            cause,
        }
    }

    pub(crate) fn setting(field: &'static str, reason: impl Into<String>) -> Self {
        Self::Setting {
            field,
            reason: reason.into(),
        }
    }

    pub(crate) fn export(path: impl Into<PathBuf>, reason: impl ToString) -> Self {
        Self::Export {
            path: path.into(),
            reason: reason.to_string(),
        }
    }
}

/// The shared types' errors keep their kind, so callers match the same variants whichever
/// crate a check lives in.
impl From<fleet_types::Error> for TrainerError {
    fn from(e: fleet_types::Error) -> Self {
        use fleet_types::Error as E;
        match e {
            E::Io { path, cause } => Self::Io { path, cause },
            E::Setting { field, reason } => Self::Setting { field, reason },
            E::Dataset(reason) => Self::Dataset(reason),
            E::Diverged(reason) => Self::Diverged(reason),
            E::Evaluation(reason) => Self::Evaluation(reason),
            E::Model { path, reason } => Self::Export { path, reason },
            E::Policy(e) => e.into(),
        }
    }
}

impl From<worker::WorkerError> for TrainerError {
    fn from(e: worker::WorkerError) -> Self {
        match e {
            worker::WorkerError::Model { path, reason } => Self::Export { path, reason },
            other => Self::Policy(other),
        }
    }
}
