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

/// Placeholders `(?, ?, ...), (?, ...)` for a multi-row insert. Statements built from these
/// and literal SQL only are what `AssertSqlSafe` vouches for: no data is spliced in.
pub fn value_rows(rows: usize, columns: usize) -> String {
    let row = format!("({})", vec!["?"; columns].join(", "));
    vec![row; rows].join(", ")
}

/// Count `n` trajectories of a shard as finished; true when that was the shard's last.
pub async fn count_down_shard(
    tx: &mut sqlx::Transaction<'_, sqlx::Sqlite>,
    dataset_id: i64,
    shard: i64,
    n: i64,
) -> Result<bool> {
    let remaining: i64 = sqlx::query_scalar(
        "UPDATE shards SET remaining = remaining - ? WHERE dataset_id = ? AND idx = ? RETURNING remaining",
    )
    .bind(n)
    .bind(dataset_id)
    .bind(shard)
    .fetch_one(&mut **tx)
    .await?;
    Ok(remaining == 0)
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

/// What is submitted with a priority and cancelled together with its open jobs.
#[derive(Debug, Clone, Copy)]
pub enum Cancellable {
    Dataset,
    Sweep,
}

impl Cancellable {
    /// (noun, table, jobs table, the jobs' column naming it); literals only, for `AssertSqlSafe`.
    fn names(self) -> (&'static str, &'static str, &'static str, &'static str) {
        match self {
            Self::Dataset => ("dataset", "datasets", "jobs", "dataset_id"),
            Self::Sweep => ("sweep", "sweeps", "training_jobs", "sweep_id"),
        }
    }
}

/// Sets a dataset's or sweep's queue priority, in any state (it matters while jobs wait).
pub async fn set_priority(db: &Db, what: Cancellable, id: i64, priority: i64) -> Result<()> {
    let (noun, table, ..) = what.names();
    let changed = sqlx::query(sqlx::AssertSqlSafe(format!(
        "UPDATE {table} SET priority = ? WHERE id = ?"
    )))
    .bind(priority)
    .bind(id)
    .execute(&db.write)
    .await?
    .rows_affected();
    if changed == 0 {
        return Err(crate::Error::NotFound(format!("{noun} {id}")));
    }
    Ok(())
}

/// Cancels a dataset or sweep and its queued and leased jobs in one transaction: unknown is
/// a 404, completed a 409, already cancelled changes nothing. Finished work stays.
pub async fn cancel(db: &Db, what: Cancellable, id: i64) -> Result<()> {
    let (noun, table, jobs, column) = what.names();
    let mut tx = db.write.begin().await?;
    let state: Option<String> = sqlx::query_scalar(sqlx::AssertSqlSafe(format!(
        "SELECT state FROM {table} WHERE id = ?"
    )))
    .bind(id)
    .fetch_optional(&mut *tx)
    .await?;
    match state.as_deref() {
        None => return Err(crate::Error::NotFound(format!("{noun} {id}"))),
        Some("completed") => {
            return Err(crate::Error::Conflict(format!(
                "{noun} {id} is already completed"
            )));
        }
        Some("cancelled") => return Ok(()),
        Some(_) => {}
    }
    sqlx::query(sqlx::AssertSqlSafe(format!(
        "UPDATE {table} SET state = 'cancelled', finished_at = ? WHERE id = ?"
    )))
    .bind(now_ms())
    .bind(id)
    .execute(&mut *tx)
    .await?;
    sqlx::query(sqlx::AssertSqlSafe(format!(
        "UPDATE {jobs} SET state = 'cancelled' WHERE {column} = ? AND state IN ('queued', 'leased')"
    )))
    .bind(id)
    .execute(&mut *tx)
    .await?;
    if let Cancellable::Dataset = what {
        cancel_cells_of_dataset(&mut tx, id).await?;
    }
    tx.commit().await?;
    Ok(())
}

/// Cells waiting for a cancelled dataset would wait forever: their train jobs are
/// cancelled, and a sweep left with nothing else to run completes. (Their jobs can only be
/// queued: cells are leased once their dataset is completed.)
async fn cancel_cells_of_dataset(
    tx: &mut sqlx::Transaction<'_, sqlx::Sqlite>,
    dataset: i64,
) -> Result<()> {
    let mut sweeps: Vec<i64> = sqlx::query_scalar(
        "UPDATE training_jobs SET state = 'cancelled', last_error = 'its dataset was cancelled' \
         WHERE state = 'queued' AND kind = 'train' AND EXISTS (SELECT 1 FROM cells c \
         WHERE c.sweep_id = training_jobs.sweep_id AND c.idx = training_jobs.cell AND c.dataset_id = ?) \
         RETURNING sweep_id",
    )
    .bind(dataset)
    .fetch_all(&mut **tx)
    .await?;
    sweeps.sort_unstable();
    sweeps.dedup();
    for sweep in sweeps {
        crate::training_queue::finish_sweep_if_done(tx, sweep).await?;
    }
    Ok(())
}
