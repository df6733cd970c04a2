//! `Idempotency-Key` on the creating `POST`s: the first request with a key creates the
//! resource and records the key with the request's canonical form (its validated JSON,
//! every default filled in) in the same transaction; a retry with the same key and the
//! same request gets the first result back (200, the same id) and creates nothing; the
//! same key with a different request is a 409 naming the header. Records live in SQLite
//! (`idempotency_keys`), so they survive restarts.

use super::IDEMPOTENCY_KEY;
use crate::db::now_ms;
use crate::{Error, Result};
use sqlx::{Sqlite, Transaction};

/// The resource a key already created, if any; a different request under it is an error.
pub async fn replayed(
    tx: &mut Transaction<'_, Sqlite>,
    scope: &str,
    key: &str,
    request: &str,
) -> Result<Option<i64>> {
    let row: Option<(String, i64)> = sqlx::query_as(
        "SELECT request, resource_id FROM idempotency_keys WHERE scope = ? AND key = ?",
    )
    .bind(scope)
    .bind(key)
    .fetch_optional(&mut **tx)
    .await?;
    match row {
        None => Ok(None),
        Some((first, id)) if first == request => Ok(Some(id)),
        Some((_, id)) => Err(Error::ConflictOn {
            field: IDEMPOTENCY_KEY.into(),
            reason: format!(
                "this key was used for a different request, which created {} {id}",
                scope.trim_end_matches('s')
            ),
        }),
    }
}

pub async fn record(
    tx: &mut Transaction<'_, Sqlite>,
    scope: &str,
    key: &str,
    request: &str,
    resource_id: i64,
) -> Result<()> {
    sqlx::query(
        "INSERT INTO idempotency_keys (scope, key, request, resource_id, created_at) VALUES (?, ?, ?, ?, ?)",
    )
    .bind(scope)
    .bind(key)
    .bind(request)
    .bind(resource_id)
    .bind(now_ms())
    .execute(&mut **tx)
    .await?;
    Ok(())
}
