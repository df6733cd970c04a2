//! The SQLite database: one writer connection (SQLite serialises writers anyway, and a
//! single connection turns every transaction into a critical section of the queue) and a
//! small pool of readers, which WAL lets run beside the writer.

use crate::Result;
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};
use std::path::Path;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

#[derive(Debug, Clone)]
pub struct Db {
    pub write: SqlitePool,
    pub read: SqlitePool,
}

impl Db {
    /// Opens (creating if needed) the database and applies `migrations/`.
    pub async fn open(path: &Path) -> Result<Self> {
        let options = SqliteConnectOptions::new()
            .filename(path)
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            // With WAL, NORMAL can lose the last commits on power loss but never corrupts;
            // staging files are fsynced before the commit that points at them, so a lost
            // commit only means the work is done again.
            .synchronous(SqliteSynchronous::Normal)
            .busy_timeout(Duration::from_secs(10))
            .foreign_keys(true);
        let write = SqlitePoolOptions::new()
            .max_connections(1)
            .connect_with(options.clone())
            .await?;
        sqlx::migrate!("../migrations").run(&write).await?;
        let read = SqlitePoolOptions::new()
            .max_connections(4)
            .connect_with(options.read_only(true))
            .await?;
        Ok(Self { write, read })
    }
}

/// Wall-clock milliseconds since the Unix epoch, the unit of every timestamp column.
pub fn now_ms() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64)
}

/// Rows per multi-row insert: well under SQLite's limit of 32766 bound parameters.
pub const INSERT_CHUNK: usize = 500;

/// Placeholders `(?, ?, ...), (?, ...)` for a multi-row insert. Statements built from these
/// and literal SQL only are what `AssertSqlSafe` vouches for: no data is spliced in.
pub fn value_rows(rows: usize, columns: usize) -> String {
    let row = format!("({})", vec!["?"; columns].join(", "));
    vec![row; rows].join(", ")
}

/// The row count of `table` (a literal) and the first and last id of the page
/// `limit`/`offset` of it by id, so the page's views can be built with range queries.
pub async fn page_range(
    db: &Db,
    table: &'static str,
    limit: i64,
    offset: i64,
) -> Result<(i64, Option<(i64, i64)>)> {
    let (total, first, last): (i64, Option<i64>, Option<i64>) =
        sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "SELECT (SELECT COUNT(*) FROM {table}), MIN(id), MAX(id) FROM \
             (SELECT id FROM {table} ORDER BY id LIMIT ? OFFSET ?)"
        )))
        .bind(limit)
        .bind(offset)
        .fetch_one(&db.read)
        .await?;
    Ok((total, first.zip(last)))
}
