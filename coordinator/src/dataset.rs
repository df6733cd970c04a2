//! A dataset: M tasks of a problem (initial states, and goals where they are sampled) drawn
//! reproducibly from a seed, solved for one objective, queued as small jobs and collected
//! into shards.

use crate::spec::dataset::WarmStartDigests;
use crate::spec::{self, DatasetSpec};
use crate::store::{Db, now_ms};
use crate::{Error, Result};
use serde::Serialize;
use sqlx::{Sqlite, Transaction};
use std::collections::HashMap;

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

/// Creates the dataset with its shards, jobs and tasks in one transaction, so a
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
    create_with_tasks_in(tx, spec, priority, spec.tasks()?).await
}

/// [`create_in`] with the spec's M tasks given (an aggregation round's picks) instead of
/// drawn from its seed; they are stored in batches as they come.
pub async fn create_with_tasks_in(
    tx: &mut Transaction<'_, Sqlite>,
    spec: &DatasetSpec,
    priority: i64,
    mut tasks: impl Iterator<Item = worker::problem::Task>,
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
    crate::shard::create(tx, id, &shard_rows).await?;
    crate::solver_queue::enqueue(tx, id, &job_rows).await?;
    // In batches, so that a dataset's tasks are never all in memory at once.
    let sampled = spec.sampled_goals()?;
    let mut first = 0;
    loop {
        let batch: Vec<_> = tasks.by_ref().take(TASK_BATCH).collect();
        if batch.is_empty() {
            break;
        }
        crate::store::insert_tasks(tx, id, first, &batch, sampled).await?;
        first += batch.len();
    }
    if first as u64 != spec.trajectories {
        return Err(Error::Internal(format!(
            "dataset of {} trajectories given {first} tasks",
            spec.trajectories
        )));
    }
    Ok(id)
}

/// Records the digests of dataset `id`'s warm-start model, which its leased jobs carry.
pub async fn set_warm_start(
    tx: &mut Transaction<'_, Sqlite>,
    id: i64,
    digests: &WarmStartDigests,
) -> Result<()> {
    sqlx::query(
        "UPDATE datasets SET warm_start_card_sha256 = ?, warm_start_weights_sha256 = ? WHERE id = ?",
    )
    .bind(&digests.card_sha256)
    .bind(&digests.weights_sha256)
    .bind(id)
    .execute(&mut **tx)
    .await?;
    Ok(())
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
    /// The dataset's problem (`GET /api/v1/problems/{name}`), also where its spec leaves
    /// the default out.
    pub problem: String,
    /// The validated spec, every default filled in (the request's shape, `priority` aside).
    pub spec: DatasetSpec,
    pub created_at_ms: i64,
    pub first_done_at_ms: Option<i64>,
    pub finished_at_ms: Option<i64>,
    pub progress: Progress,
    /// The data directory's free space while the dataset runs: `short` while its results
    /// are refused for want of space. Absent for a finished dataset.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub storage: Option<crate::storage::StorageView>,
}

impl DatasetView {
    /// The view with the coordinator's storage state, where the dataset is still running.
    pub fn with_storage(mut self, storage: &crate::storage::Storage) -> Self {
        if self.state == "running" {
            self.storage = Some(storage.view());
        }
        self
    }
}

const RATE_WINDOW_MS: i64 = 60_000;

/// Tasks drawn and inserted at a time when a dataset is created: about 1 MB of them.
const TASK_BATCH: usize = 10_000;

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
    let (total, range) = crate::store::page_range(db, "datasets", limit, offset).await?;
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
            let spec: DatasetSpec = spec::from_stored(&row.spec)?;
            Ok(DatasetView {
                id: row.id,
                priority: row.priority,
                problem: spec.problem.clone(),
                spec,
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
                storage: None,
                state: row.state,
            })
        })
        .collect()
}
