//! The SQLite database: one writer connection (SQLite serialises writers anyway, and a
//! single connection turns every transaction into a critical section of the queue) and a
//! small pool of readers, which WAL lets run beside the writer.

use crate::{Error, Result};
use sqlx::sqlite::{
    Sqlite, SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions,
    SqliteSynchronous,
};
use sqlx::{AssertSqlSafe, Transaction};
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
        move_initial_states(&write).await?;
        let read = SqlitePoolOptions::new()
            .max_connections(4)
            .connect_with(options.read_only(true))
            .await?;
        Ok(Self { write, read })
    }
}

/// Moves the quadcopter's initial states of a database from before migration 0006 (a
/// column per state) into `tasks`, bit for bit, and drops their table, in one transaction:
/// a crash leaves either table whole, and the next start finishes the move.
async fn move_initial_states(write: &SqlitePool) -> Result<()> {
    let old: i64 = sqlx::query_scalar(
        "SELECT COUNT(*) FROM sqlite_master WHERE type = 'table' AND name = 'initial_states'",
    )
    .fetch_one(write)
    .await?;
    if old == 0 {
        return Ok(());
    }
    let mut tx = write.begin().await?;
    let mut after = (-1i64, -1i64);
    loop {
        type Row = (i64, i64, f64, f64, f64, f64, f64);
        let rows: Vec<Row> = sqlx::query_as(
            "SELECT dataset_id, id, x, vx, z, vz, theta FROM initial_states \
             WHERE (dataset_id, id) > (?, ?) ORDER BY dataset_id, id LIMIT ?",
        )
        .bind(after.0)
        .bind(after.1)
        .bind(INSERT_CHUNK as i64)
        .fetch_all(&mut *tx)
        .await?;
        let Some(&(dataset_id, id, ..)) = rows.last() else {
            break;
        };
        after = (dataset_id, id);
        let sql = format!(
            "INSERT INTO tasks (dataset_id, id, x0, goal) VALUES {}",
            value_rows(rows.len(), 4)
        );
        let mut q = sqlx::query(AssertSqlSafe(sql));
        for (dataset_id, id, x, vx, z, vz, theta) in rows {
            q = q
                .bind(dataset_id)
                .bind(id)
                .bind(encode(&[x, vx, z, vz, theta]))
                .bind(None::<Vec<u8>>);
        }
        q.execute(&mut *tx).await?;
    }
    sqlx::query("DROP TABLE initial_states")
        .execute(&mut *tx)
        .await?;
    tx.commit().await?;
    Ok(())
}

/// One stored task of a dataset: the trajectory's x0 and, where goals are sampled, its goal.
#[derive(Debug, Clone, PartialEq)]
pub struct StoredTask {
    pub id: i64,
    pub x0: Vec<f64>,
    /// `None` for a problem with a fixed target (the dataset's spec holds it).
    pub goal: Option<Vec<f64>>,
}

impl StoredTask {
    /// From a `tasks` row's columns.
    pub fn decode(id: i64, x0: &[u8], goal: Option<&[u8]>) -> Result<Self> {
        Ok(Self {
            id,
            x0: decode(x0, "x0")?,
            goal: goal.map(|g| decode(g, "goal")).transpose()?,
        })
    }
}

/// Values as little-endian f64, the layout of the `tasks` blobs.
fn encode(values: &[f64]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

/// A `tasks` blob's values; `what` names the column for the error.
fn decode(blob: &[u8], what: &str) -> Result<Vec<f64>> {
    if !blob.len().is_multiple_of(8) {
        return Err(Error::Internal(format!(
            "a stored {what} of {} bytes is not a list of f64",
            blob.len()
        )));
    }
    Ok(blob
        .chunks_exact(8)
        .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")))
        .collect())
}

/// Stores the tasks of a new dataset, numbered from `first`; a goal is kept only where
/// `sampled`.
pub async fn insert_tasks(
    tx: &mut Transaction<'_, Sqlite>,
    dataset_id: i64,
    first: usize,
    tasks: &[worker::problem::Task],
    sampled: bool,
) -> Result<()> {
    for (c, chunk) in tasks.chunks(INSERT_CHUNK).enumerate() {
        let sql = format!(
            "INSERT INTO tasks (dataset_id, id, x0, goal) VALUES {}",
            value_rows(chunk.len(), 4)
        );
        let mut q = sqlx::query(AssertSqlSafe(sql));
        for (i, task) in chunk.iter().enumerate() {
            q = q
                .bind(dataset_id)
                .bind((first + c * INSERT_CHUNK + i) as i64)
                .bind(encode(&task.x0))
                .bind(sampled.then(|| encode(&task.goal)));
        }
        q.execute(&mut **tx).await?;
    }
    Ok(())
}

/// The tasks `first..first + count` of a dataset, by id.
pub async fn tasks<'e, E>(e: E, dataset_id: i64, first: i64, count: i64) -> Result<Vec<StoredTask>>
where
    E: sqlx::Executor<'e, Database = Sqlite>,
{
    let rows: Vec<(i64, Vec<u8>, Option<Vec<u8>>)> = sqlx::query_as(
        "SELECT id, x0, goal FROM tasks WHERE dataset_id = ? AND id >= ? AND id < ? ORDER BY id",
    )
    .bind(dataset_id)
    .bind(first)
    .bind(first + count)
    .fetch_all(e)
    .await?;
    rows.into_iter()
        .map(|(id, x0, goal)| StoredTask::decode(id, &x0, goal.as_deref()))
        .collect()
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

#[cfg(test)]
mod tests {
    use super::*;

    /// A database from before migration 0006 keeps its quadcopter states, bit for bit.
    #[tokio::test]
    async fn the_old_initial_states_move_into_tasks_exactly() {
        let dir = tempfile::tempdir().unwrap();
        let db = Db::open(&dir.path().join("db.sqlite")).await.unwrap();
        sqlx::query(
            "CREATE TABLE initial_states (dataset_id INTEGER NOT NULL, id INTEGER NOT NULL, \
             x REAL NOT NULL, vx REAL NOT NULL, z REAL NOT NULL, vz REAL NOT NULL, \
             theta REAL NOT NULL, PRIMARY KEY (dataset_id, id)) WITHOUT ROWID",
        )
        .execute(&db.write)
        .await
        .unwrap();
        sqlx::query(
            "INSERT INTO datasets (id, spec, trajectories, shards, state, created_at) \
             VALUES (1, '{}', 1200, 1, 'running', 0)",
        )
        .execute(&db.write)
        .await
        .unwrap();
        // More rows than one chunk, with values whose last bits a decimal round trip loses.
        let state = |i: i64| {
            let v = 0.1 + i as f64 / 3.0;
            [
                v,
                -v / 7.0,
                1e-300 * v,
                f64::EPSILON * v,
                std::f64::consts::PI / v,
            ]
        };
        for i in 0..1200 {
            let x = state(i);
            sqlx::query("INSERT INTO initial_states VALUES (1, ?, ?, ?, ?, ?, ?)")
                .bind(i)
                .bind(x[0])
                .bind(x[1])
                .bind(x[2])
                .bind(x[3])
                .bind(x[4])
                .execute(&db.write)
                .await
                .unwrap();
        }
        move_initial_states(&db.write).await.unwrap();
        let moved = tasks(&db.read, 1, 0, 2000).await.unwrap();
        assert_eq!(moved.len(), 1200);
        for (i, task) in moved.iter().enumerate() {
            assert_eq!(task.id, i as i64);
            assert_eq!(task.x0, state(i as i64).to_vec());
            assert_eq!(task.goal, None);
        }
        let left: i64 =
            sqlx::query_scalar("SELECT COUNT(*) FROM sqlite_master WHERE name = 'initial_states'")
                .fetch_one(&db.read)
                .await
                .unwrap();
        assert_eq!(left, 0, "the old table is dropped");
        // A second start finds nothing to move.
        move_initial_states(&db.write).await.unwrap();
    }
}
