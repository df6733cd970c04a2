//! The coordinator's one error type, mapped onto HTTP responses and gRPC statuses.

use axum::Json;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use thiserror::Error;

/// Underlying errors are part of the one-line message, not a separate source that an error
/// report would print a second time.
#[derive(Debug, Error)]
pub enum Error {
    /// Bad input: names the offending field and says why.
    #[error("invalid {field}: {reason}")]
    Invalid { field: String, reason: String },
    #[error("{0} not found")]
    NotFound(String),
    /// The request is well formed but the resource's state forbids it.
    #[error("{0}")]
    Conflict(String),
    /// A conflict caused by one field of the request (409 naming it), e.g. an
    /// `Idempotency-Key` reused with a different body.
    #[error("{field}: {reason}")]
    ConflictOn { field: String, reason: String },
    #[error("method {0} not allowed")]
    MethodNotAllowed(String),
    #[error("missing or wrong token")]
    Unauthenticated,
    /// Refused because of where the request comes from (a header names it).
    #[error("{field}: {reason}")]
    Forbidden { field: String, reason: String },
    #[error("{0}")]
    UnsupportedMediaType(String),
    #[error("{0}")]
    Protocol(String),
    #[error("database: {0}")]
    Db(sqlx::Error),
    #[error("database migration: {0}")]
    Migrate(sqlx::migrate::MigrateError),
    #[error("{path}: {cause}")]
    Io { path: String, cause: std::io::Error },
    #[error("parquet: {0}")]
    Parquet(parquet::errors::ParquetError),
    #[error("arrow: {0}")]
    Arrow(arrow_schema::ArrowError),
    #[error("internal: {0}")]
    Internal(String),
    #[error("the coordinator is shutting down")]
    ShuttingDown,
    /// The data directory is short of space: results are refused, nothing of them is stored,
    /// and the submitter should keep them and retry (docs/CONTRACTS.md, "Faults").
    #[error(
        "the data directory {data_dir} is short of space ({} free, reserve {}{}): results are \
         refused until space is freed; keep them and retry",
        mib(*free_bytes),
        mib(*reserve_bytes),
        cause.as_ref().map_or(String::new(), |c| format!("; a write failed: {c}"))
    )]
    StorageFull {
        data_dir: String,
        free_bytes: u64,
        reserve_bytes: u64,
        cause: Option<String>,
    },
}

// `?` on the libraries' errors, without `#[from]`: that would also make them the source.
macro_rules! from_cause {
    ($($variant:ident($cause:ty)),* $(,)?) => {$(
        impl From<$cause> for Error {
            fn from(cause: $cause) -> Self {
                Self::$variant(cause)
            }
        }
    )*};
}

from_cause!(
    Db(sqlx::Error),
    Migrate(sqlx::migrate::MigrateError),
    Parquet(parquet::errors::ParquetError),
    Arrow(arrow_schema::ArrowError),
);

pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Bytes in MiB with two decimals, for messages.
pub fn mib(bytes: u64) -> String {
    format!("{:.2} MiB", bytes as f64 / (1024.0 * 1024.0))
}

impl Error {
    pub fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::Invalid {
            field: field.into(),
            reason: reason.into(),
        }
    }

    pub fn forbidden(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::Forbidden {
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

    /// Whether this failed for want of space: ENOSPC or EDQUOT from a file, `SQLITE_FULL`
    /// from the database, either inside a Parquet write, or a refusal already.
    pub fn is_storage_full(&self) -> bool {
        fn io_full(e: &std::io::Error) -> bool {
            e.kind() == std::io::ErrorKind::StorageFull
                || e.kind() == std::io::ErrorKind::QuotaExceeded
                || matches!(e.raw_os_error(), Some(28 | 122))
        }
        match self {
            Error::StorageFull { .. } => true,
            Error::Io { cause, .. } => io_full(cause),
            // SQLITE_FULL (13) and its extended codes, which keep 13 in the low byte.
            Error::Db(sqlx::Error::Database(e)) => e
                .code()
                .and_then(|c| c.parse::<i64>().ok())
                .is_some_and(|c| c & 0xff == 13),
            Error::Db(sqlx::Error::Io(e)) => io_full(e),
            Error::Parquet(parquet::errors::ParquetError::External(e)) => {
                e.downcast_ref::<std::io::Error>().is_some_and(io_full)
            }
            _ => false,
        }
    }

    fn field(&self) -> Option<&str> {
        match self {
            Error::Invalid { field, .. }
            | Error::ConflictOn { field, .. }
            | Error::Forbidden { field, .. } => Some(field),
            Error::UnsupportedMediaType(_) => Some("Content-Type"),
            _ => None,
        }
    }

    fn status(&self) -> StatusCode {
        if self.is_storage_full() {
            return StatusCode::INSUFFICIENT_STORAGE;
        }
        match self {
            Error::Invalid { .. } => StatusCode::BAD_REQUEST,
            Error::NotFound(_) => StatusCode::NOT_FOUND,
            Error::Conflict(_) | Error::ConflictOn { .. } => StatusCode::CONFLICT,
            Error::MethodNotAllowed(_) => StatusCode::METHOD_NOT_ALLOWED,
            Error::Unauthenticated => StatusCode::UNAUTHORIZED,
            Error::Forbidden { .. } => StatusCode::FORBIDDEN,
            Error::UnsupportedMediaType(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            Error::Protocol(_) => StatusCode::BAD_REQUEST,
            Error::ShuttingDown => StatusCode::SERVICE_UNAVAILABLE,
            _ => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }
}

impl From<worker::WorkerError> for Error {
    fn from(e: worker::WorkerError) -> Self {
        match e {
            worker::WorkerError::Invalid { field, reason } => Error::Invalid { field, reason },
            other => Error::Internal(other.to_string()),
        }
    }
}

/// The one JSON shape of every REST error response.
#[derive(Debug, serde::Serialize, serde::Deserialize, utoipa::ToSchema)]
pub struct ErrorBody {
    /// What went wrong, for people.
    pub error: String,
    /// The request field, query parameter or header at fault, when there is one.
    pub field: Option<String>,
}

impl IntoResponse for Error {
    fn into_response(self) -> Response {
        let status = self.status();
        if status == StatusCode::INTERNAL_SERVER_ERROR {
            tracing::error!(error = %self, "request failed");
        }
        let body = ErrorBody {
            error: self.to_string(),
            field: self.field().map(str::to_owned),
        };
        (status, Json(body)).into_response()
    }
}

impl From<Error> for tonic::Status {
    fn from(e: Error) -> Self {
        let message = e.to_string();
        // Whatever write found the disk full (a heartbeat's, a registration's), the peer
        // should wait and retry, not take it for a bug.
        if e.is_storage_full() {
            return tonic::Status::resource_exhausted(message);
        }
        match e {
            Error::Invalid { .. } => tonic::Status::invalid_argument(message),
            Error::NotFound(_) => tonic::Status::not_found(message),
            Error::Conflict(_) | Error::ConflictOn { .. } => {
                tonic::Status::failed_precondition(message)
            }
            Error::MethodNotAllowed(_) => tonic::Status::unimplemented(message),
            Error::Unauthenticated => tonic::Status::unauthenticated(message),
            Error::Forbidden { .. } => tonic::Status::permission_denied(message),
            Error::UnsupportedMediaType(_) => tonic::Status::invalid_argument(message),
            Error::Protocol(_) => tonic::Status::failed_precondition(message),
            Error::ShuttingDown => tonic::Status::unavailable(message),
            _ => {
                tracing::error!(error = %message, "rpc failed");
                tonic::Status::internal(message)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::error::Error as _;

    #[test]
    fn a_cause_is_printed_once_in_the_message_and_is_not_also_a_source() {
        let io = Error::io("/data", std::io::Error::other("disk on fire"));
        assert_eq!(io.to_string(), "/data: disk on fire");
        assert!(io.source().is_none());
        let db = Error::from(sqlx::Error::RowNotFound);
        assert!(db.to_string().starts_with("database: "));
        assert!(db.source().is_none());
    }
}
