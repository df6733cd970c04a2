//! A dataset: M initial states drawn reproducibly from a seed, solved for one objective,
//! queued as small jobs and collected into shards.

use crate::db::{Db, now_ms, value_rows};
use crate::spec::{self, DatasetSpec};
use crate::{Error, Result};
use serde::Serialize;
use sqlx::AssertSqlSafe;
use sqlx::{Sqlite, Transaction};
use std::collections::HashMap;
use worker::dynamics::State;

/// The oldest dataset (not cancelled) stored with exactly this spec: specs are stored as
/// one serialisation of the validated request, so equal requests find each other.
pub async fn find(db: &Db, spec: &DatasetSpec) -> Result<Option<i64>> {
    Ok(sqlx::query_scalar(
        "SELECT id FROM datasets WHERE spec = ? AND state != 'cancelled' ORDER BY id LIMIT 1",
    )
    .bind(spec::stored(spec)?)
    .fetch_optional(&db.read)
    .await?)
}

/// Rows per multi-row insert: well under SQLite's limit of 32766 bound parameters.
const INSERT_CHUNK: usize = 500;

/// Creates the dataset with its shards, jobs and initial states in one transaction, so a
/// failure leaves nothing behind.
pub async fn create(db: &Db, spec: &DatasetSpec) -> Result<i64> {
    let mut tx = db.write.begin().await?;
    let id = create_in(&mut tx, spec, 0).await?;
    tx.commit().await?;
    Ok(id)
}

/// [`create`] inside the caller's transaction (which can then record an idempotency key
/// with it), at a queue priority.
pub async fn create_in(
    tx: &mut Transaction<'_, Sqlite>,
    spec: &DatasetSpec,
    priority: i64,
) -> Result<i64> {
    let id: i64 = sqlx::query_scalar(
        "INSERT INTO datasets (spec, trajectories, shards, state, created_at, priority) \
         VALUES (?, ?, ?, 'running', ?, ?) RETURNING id",
    )
    .bind(spec::stored(spec)?)
    .bind(spec.trajectories as i64)
    .bind(spec.shards() as i64)
    .bind(now_ms())
    .bind(priority)
    .fetch_one(&mut **tx)
    .await?;

    let mut shard_rows = Vec::new();
    let mut job_rows = Vec::new();
    for shard in 0..spec.shards() {
        let first = shard * spec.shard_size;
        let count = spec.shard_size.min(spec.trajectories - first);
        shard_rows.push([shard, first, count]);
        let mut job_first = first;
        while job_first < first + count {
            let n = spec.job_size().min(first + count - job_first);
            job_rows.push([shard, job_first, n]);
            job_first += n;
        }
    }
    for chunk in shard_rows.chunks(INSERT_CHUNK) {
        let sql = format!(
            "INSERT INTO shards (dataset_id, idx, first_trajectory, trajectories, remaining) VALUES {}",
            value_rows(chunk.len(), 5)
        );
        let mut q = sqlx::query(AssertSqlSafe(sql));
        for [shard, first, count] in chunk {
            q = q
                .bind(id)
                .bind(*shard as i64)
                .bind(*first as i64)
                .bind(*count as i64)
                .bind(*count as i64);
        }
        q.execute(&mut **tx).await?;
    }
    for chunk in job_rows.chunks(INSERT_CHUNK) {
        let sql = format!(
            "INSERT INTO jobs (dataset_id, shard, first_trajectory, trajectories, state) VALUES {}",
            value_rows(chunk.len(), 5)
        );
        let mut q = sqlx::query(AssertSqlSafe(sql));
        for [shard, first, count] in chunk {
            q = q
                .bind(id)
                .bind(*shard as i64)
                .bind(*first as i64)
                .bind(*count as i64)
                .bind("queued");
        }
        q.execute(&mut **tx).await?;
    }
    // The sampler is a stream, so even a million states never sit in memory at once.
    let mut states = spec
        .bounds
        .sampler(spec.seed)
        .take(spec.trajectories as usize)
        .enumerate();
    loop {
        let chunk: Vec<(usize, State)> = states.by_ref().take(INSERT_CHUNK).collect();
        if chunk.is_empty() {
            break;
        }
        let sql = format!(
            "INSERT INTO initial_states (dataset_id, id, x, vx, z, vz, theta) VALUES {}",
            value_rows(chunk.len(), 7)
        );
        let mut q = sqlx::query(AssertSqlSafe(sql));
        for (i, x0) in &chunk {
            q = q.bind(id).bind(*i as i64);
            for v in x0 {
                q = q.bind(*v);
            }
        }
        q.execute(&mut **tx).await?;
    }
    Ok(id)
}

#[derive(Debug, Clone, Serialize, PartialEq, utoipa::ToSchema)]
pub struct Progress {
    pub total: i64,
    /// Converged trajectories stored.
    pub done: i64,
    /// Trajectories recorded with a non-converged status (solver or job failure).
    pub failed: i64,
    pub leased: i64,
    pub queued: i64,
    pub cancelled: i64,
    /// Trajectories recorded per second over the last minute.
    pub trajectories_per_second: f64,
    pub eta_seconds: Option<f64>,
    pub shards_total: i64,
    pub shards_sealed: i64,
}

#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct DatasetView {
    pub id: i64,
    /// `running`, `completed` or `cancelled`.
    pub state: String,
    /// Queue priority: higher first, oldest first within a priority.
    pub priority: i64,
    /// The validated spec, every default filled in (the request's shape, `priority` aside).
    pub spec: DatasetSpec,
    pub created_at_ms: i64,
    pub first_done_at_ms: Option<i64>,
    pub finished_at_ms: Option<i64>,
    pub progress: Progress,
}

const RATE_WINDOW_MS: i64 = 60_000;

#[derive(sqlx::FromRow)]
struct DatasetRow {
    id: i64,
    spec: String,
    state: String,
    priority: i64,
    trajectories: i64,
    shards: i64,
    converged: i64,
    failed: i64,
    created_at: i64,
    first_done_at: Option<i64>,
    finished_at: Option<i64>,
}

pub async fn view(db: &Db, id: i64) -> Result<DatasetView> {
    views_between(db, id, id)
        .await?
        .pop()
        .ok_or_else(|| Error::NotFound(format!("dataset {id}")))
}

pub async fn list(db: &Db) -> Result<Vec<DatasetView>> {
    Ok(list_page(db, i64::MAX, 0).await?.1)
}

/// The total count and one page of datasets, oldest first.
pub async fn list_page(db: &Db, limit: i64, offset: i64) -> Result<(i64, Vec<DatasetView>)> {
    let (total, range) = crate::db::page_range(db, "datasets", limit, offset).await?;
    Ok(match range {
        Some((first, last)) => (total, views_between(db, first, last).await?),
        None => (total, Vec::new()),
    })
}

/// The views of the datasets with ids in `first..=last`, by id, in three queries whatever
/// their number and one per dataset still running or just finished: the dashboard's event
/// stream lists every dataset each second.
async fn views_between(db: &Db, first: i64, last: i64) -> Result<Vec<DatasetView>> {
    let rows: Vec<DatasetRow> = sqlx::query_as(
        "SELECT id, spec, state, priority, trajectories, shards, converged, failed, created_at, \
         first_done_at, finished_at FROM datasets WHERE id BETWEEN ? AND ? ORDER BY id",
    )
    .bind(first)
    .bind(last)
    .fetch_all(&db.read)
    .await?;
    let jobs: HashMap<(i64, String), i64> = sqlx::query_as(
        "SELECT dataset_id, state, SUM(trajectories) FROM jobs WHERE dataset_id BETWEEN ? AND ? \
         GROUP BY dataset_id, state",
    )
    .bind(first)
    .bind(last)
    .fetch_all(&db.read)
    .await?
    .into_iter()
    .map(|(d, state, n): (i64, String, i64)| ((d, state), n))
    .collect();
    let now = now_ms();
    // Per dataset, so that results_by_time serves (dataset_id, done_at) as one range: grouped
    // over an id range it would read every result of those datasets. Datasets finished
    // before the window have no result in it.
    let mut recent: HashMap<i64, i64> = HashMap::new();
    for row in rows
        .iter()
        .filter(|r| r.finished_at.is_none_or(|t| t > now - RATE_WINDOW_MS))
    {
        let n: i64 =
            sqlx::query_scalar("SELECT COUNT(*) FROM results WHERE dataset_id = ? AND done_at > ?")
                .bind(row.id)
                .bind(now - RATE_WINDOW_MS)
                .fetch_one(&db.read)
                .await?;
        recent.insert(row.id, n);
    }
    let sealed: HashMap<i64, i64> = sqlx::query_as(
        "SELECT dataset_id, COUNT(*) FROM shards WHERE dataset_id BETWEEN ? AND ? \
         AND sealed_at IS NOT NULL GROUP BY dataset_id",
    )
    .bind(first)
    .bind(last)
    .fetch_all(&db.read)
    .await?
    .into_iter()
    .collect();
    rows.into_iter()
        .map(|row| {
            let count = |s: &str| jobs.get(&(row.id, s.to_owned())).copied().unwrap_or(0);
            // A dataset younger than the window would otherwise report a rate that is too low.
            let window_ms = row
                .first_done_at
                .map_or(RATE_WINDOW_MS, |t| (now - t).clamp(1_000, RATE_WINDOW_MS));
            let rate = recent.get(&row.id).copied().unwrap_or(0) as f64 * 1000.0 / window_ms as f64;
            let (queued, leased) = (count("queued"), count("leased"));
            let eta_seconds =
                (row.state == "running" && rate > 0.0).then(|| (queued + leased) as f64 / rate);
            Ok(DatasetView {
                id: row.id,
                priority: row.priority,
                spec: spec::from_stored(&row.spec)?,
                created_at_ms: row.created_at,
                first_done_at_ms: row.first_done_at,
                finished_at_ms: row.finished_at,
                progress: Progress {
                    total: row.trajectories,
                    done: row.converged,
                    failed: row.failed,
                    leased,
                    queued,
                    cancelled: count("cancelled"),
                    trajectories_per_second: rate,
                    eta_seconds,
                    shards_total: row.shards,
                    shards_sealed: sealed.get(&row.id).copied().unwrap_or(0),
                },
                state: row.state,
            })
        })
        .collect()
}

/// Changes the dataset's queue priority (any state: it only matters while jobs are queued).
pub async fn set_priority(db: &Db, id: i64, priority: i64) -> Result<()> {
    crate::db::set_priority(db, crate::db::Cancellable::Dataset, id, priority).await
}

/// Stops handing out the dataset's jobs; sealed shards stay available.
pub async fn cancel(db: &Db, id: i64) -> Result<()> {
    crate::db::cancel(db, crate::db::Cancellable::Dataset, id).await
}

/// What a rerun of failed work put back in the queue.
#[derive(Debug, Clone, Default, Serialize, PartialEq, Eq, utoipa::ToSchema)]
pub struct Rerun {
    /// Jobs re-queued with a fresh attempt budget.
    pub requeued_jobs: i64,
    /// Their trajectories (datasets), whose `job_failed` records were dropped.
    pub requeued_trajectories: i64,
    /// Sealed shards reopened to take them (datasets); their Parquet files are withdrawn
    /// and written again when the shard completes.
    pub reopened_shards: i64,
}

/// Re-queues the dataset's jobs that ran out of attempts (`job_failed` trajectories).
///
/// Trajectories the solver finished without converging are not rerun: a result is a pure
/// function of the job, so the same solver would give the same status again. A shard
/// sealed with failed jobs is reopened: its staging file is rebuilt from its points file
/// and it seals again when the re-queued jobs are done. Refused (409) for a cancelled
/// dataset and for one that a sweep has started training on, whose data must not change
/// under it.
pub async fn rerun_failed(c: &crate::Coordinator, id: i64) -> Result<Rerun> {
    let mut tx = c.db.write.begin().await?;
    let state: Option<String> = sqlx::query_scalar("SELECT state FROM datasets WHERE id = ?")
        .bind(id)
        .fetch_optional(&mut *tx)
        .await?;
    match state.as_deref() {
        None => return Err(Error::NotFound(format!("dataset {id}"))),
        Some("cancelled") => {
            return Err(Error::Conflict(format!(
                "dataset {id} was cancelled; its jobs do not run again"
            )));
        }
        Some(_) => {}
    }
    let jobs: Vec<(i64, i64, i64)> = sqlx::query_as(
        "SELECT shard, first_trajectory, trajectories FROM jobs WHERE dataset_id = ? AND state = 'failed' ORDER BY id",
    )
    .bind(id)
    .fetch_all(&mut *tx)
    .await?;
    if jobs.is_empty() {
        return Ok(Rerun::default());
    }
    let trained: i64 = sqlx::query_scalar(
        "SELECT COUNT(*) FROM training_jobs j JOIN cells c ON c.sweep_id = j.sweep_id AND c.idx = j.cell \
         WHERE c.dataset_id = ? AND j.kind = 'train' AND j.state IN ('leased', 'done', 'failed')",
    )
    .bind(id)
    .fetch_one(&mut *tx)
    .await?;
    if trained > 0 {
        return Err(Error::Conflict(format!(
            "dataset {id} has {trained} sweep cells trained or training on it; rerunning its failed \
             jobs would change their data (create a new dataset instead)"
        )));
    }
    let mut per_shard: std::collections::BTreeMap<i64, i64> = Default::default();
    let mut trajectories = 0;
    for &(shard, first, count) in &jobs {
        *per_shard.entry(shard).or_default() += count;
        trajectories += count;
        let dropped = sqlx::query(
            "DELETE FROM results WHERE dataset_id = ? AND trajectory_id >= ? AND trajectory_id < ? AND status = ?",
        )
        .bind(id)
        .bind(first)
        .bind(first + count)
        .bind(crate::queue::JOB_FAILED)
        .execute(&mut *tx)
        .await?
        .rows_affected();
        if dropped != count as u64 {
            return Err(Error::Internal(format!(
                "failed job of dataset {id} at trajectory {first}: {dropped} of {count} job_failed records"
            )));
        }
    }
    let mut reopened = 0;
    for (&shard, &count) in &per_shard {
        let sealed: Option<i64> =
            sqlx::query_scalar("SELECT sealed_at FROM shards WHERE dataset_id = ? AND idx = ?")
                .bind(id)
                .bind(shard)
                .fetch_one(&mut *tx)
                .await?;
        if sealed.is_some() {
            crate::shard::restore_staging(c, &mut tx, id, shard).await?;
            reopened += 1;
        }
        sqlx::query(
            "UPDATE shards SET remaining = remaining + ?, sealed_at = NULL, points_rows = NULL, \
             points_bytes = NULL, trajectories_bytes = NULL WHERE dataset_id = ? AND idx = ?",
        )
        .bind(count)
        .bind(id)
        .bind(shard)
        .execute(&mut *tx)
        .await?;
    }
    sqlx::query(
        "UPDATE jobs SET state = 'queued', attempts = 0, last_error = NULL, worker_id = NULL, \
         lease_expires_at = NULL WHERE dataset_id = ? AND state = 'failed'",
    )
    .bind(id)
    .execute(&mut *tx)
    .await?;
    sqlx::query(
        "UPDATE datasets SET failed = failed - ?, state = 'running', finished_at = NULL WHERE id = ?",
    )
    .bind(trajectories)
    .bind(id)
    .execute(&mut *tx)
    .await?;
    tx.commit().await?;
    tracing::info!(
        id,
        jobs = jobs.len(),
        trajectories,
        reopened,
        "failed jobs of dataset re-queued"
    );
    Ok(Rerun {
        requeued_jobs: jobs.len() as i64,
        requeued_trajectories: trajectories,
        reopened_shards: reopened,
    })
}
