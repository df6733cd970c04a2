//! `Idempotency-Key` on the creating `POST`s: the first request with a key creates the
//! resource and records the key with the request's canonical form (its validated JSON,
//! every default filled in) in the same transaction; a retry with the same key and the
//! same request gets the first result back (200, the same id) and creates nothing; the
//! same key with a different request is a 409 naming the header. Records live in SQLite
//! (`idempotency_keys`), so they survive restarts.

use crate::store::now_ms;
use crate::{Error, Result};
use sqlx::{Sqlite, SqlitePool, Transaction};

/// The header that names a creating request.
pub const IDEMPOTENCY_KEY: &str = "Idempotency-Key";

/// Where a creating request stands: a retry of one that already created its resource, or a
/// fresh one with the transaction to create it in.
pub enum Claim {
    Replayed(i64),
    Fresh(Fresh),
}

/// A creation in progress; [`Fresh::commit`] records its key with the new resource's id.
pub struct Fresh {
    pub tx: Transaction<'static, Sqlite>,
    scope: &'static str,
    key: Option<String>,
    request: String,
}

/// Opens the creation of a resource in `scope` (a table name: `datasets`, `sweeps`) for a
/// request in canonical form, under an optional key.
pub async fn claim(
    pool: &SqlitePool,
    scope: &'static str,
    key: Option<String>,
    request: String,
) -> Result<Claim> {
    let mut tx = pool.begin().await?;
    if let Some(key) = &key
        && let Some(id) = replayed(&mut tx, scope, key, &request).await?
    {
        return Ok(Claim::Replayed(id));
    }
    Ok(Claim::Fresh(Fresh {
        tx,
        scope,
        key,
        request,
    }))
}

impl Fresh {
    pub async fn commit(mut self, resource_id: i64) -> Result<()> {
        if let Some(key) = &self.key {
            record(&mut self.tx, self.scope, key, &self.request, resource_id).await?;
        }
        self.tx.commit().await?;
        Ok(())
    }
}

/// The resource a key already created, if any; a different request under it is an error.
async fn replayed(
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

async fn record(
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
