use std::path::PathBuf;

/// What the shared types can fail with: a setting out of range, a model file that does not
/// read, or a flight the evaluation cannot fly. Each names the field or file at fault.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{path}: {cause}")]
    Io {
        path: PathBuf,
        cause: std::io::Error,
    },
    #[error("invalid setting `{field}`: {reason}")]
    Setting { field: &'static str, reason: String },
    #[error("dataset: {0}")]
    Dataset(String),
    #[error("training diverged: {0}")]
    Diverged(String),
    #[error("evaluation: {0}")]
    Evaluation(String),
    #[error("{path}: model: {reason}")]
    Model { path: PathBuf, reason: String },
    /// What the worker's policy code refused (the law, its scalers, features or files).
    #[error(transparent)]
    Policy(worker::WorkerError),
}

/// A model file the worker's reader refuses keeps its kind; the rest say what they are.
impl From<worker::WorkerError> for Error {
    fn from(e: worker::WorkerError) -> Self {
        match e {
            worker::WorkerError::Model { path, reason } => Self::Model { path, reason },
            other => Self::Policy(other),
        }
    }
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub fn io(path: impl Into<PathBuf>, cause: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            cause,
        }
    }

    pub fn setting(field: &'static str, reason: impl Into<String>) -> Self {
        Self::Setting {
            field,
            reason: reason.into(),
        }
    }

    pub fn model(path: impl Into<PathBuf>, reason: impl ToString) -> Self {
        Self::Model {
            path: path.into(),
            reason: reason.to_string(),
        }
    }
}
