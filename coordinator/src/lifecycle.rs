//! What happens to a dataset or a sweep as a whole, above the two queues: cancelling it,
//! changing its priority, re-running what failed, and the periodic sweep of silent members
//! and overdue leases, which applies each queue's consequences of a failed attempt.

use crate::lease::{TRAINERS, WORKERS};
use crate::store::{Db, now_ms};
use crate::{Coordinator, Error, Result, shard, solver_queue, training_queue};
use serde::Serialize;
use sqlx::{Sqlite, Transaction};
use std::sync::Arc;
use std::time::Duration;

/// What is submitted with a priority and cancelled together with its open jobs.
#[derive(Debug, Clone, Copy)]
pub enum Cancellable {
    Dataset,
    Sweep,
}

impl Cancellable {
    /// (noun, table); literals only, for `AssertSqlSafe`.
    fn names(self) -> (&'static str, &'static str) {
        match self {
            Self::Dataset => ("dataset", "datasets"),
            Self::Sweep => ("sweep", "sweeps"),
        }
    }
}

/// Sets a dataset's or sweep's queue priority, in any state (it matters while jobs wait).
pub async fn set_priority(db: &Db, what: Cancellable, id: i64, priority: i64) -> Result<()> {
    let (noun, table) = what.names();
    let changed = sqlx::query(sqlx::AssertSqlSafe(format!(
        "UPDATE {table} SET priority = ? WHERE id = ?"
    )))
    .bind(priority)
    .bind(id)
    .execute(&db.write)
    .await?
    .rows_affected();
    if changed == 0 {
        return Err(Error::NotFound(format!("{noun} {id}")));
    }
    Ok(())
}

/// Cancels a dataset or sweep and its queued and leased jobs in one transaction: unknown is
/// a 404, completed a 409, already cancelled changes nothing. Finished work stays. A sweep
/// takes with it the datasets its aggregation rounds created that are still solving: nobody
/// else trains on them, and their solves would otherwise run on for a sweep that is gone.
pub async fn cancel(db: &Db, what: Cancellable, id: i64) -> Result<()> {
    let (noun, table) = what.names();
    let mut tx = db.write.begin().await?;
    let state: Option<String> = sqlx::query_scalar(sqlx::AssertSqlSafe(format!(
        "SELECT state FROM {table} WHERE id = ?"
    )))
    .bind(id)
    .fetch_optional(&mut *tx)
    .await?;
    match state.as_deref() {
        None => return Err(Error::NotFound(format!("{noun} {id}"))),
        Some("completed") => {
            return Err(Error::Conflict(format!("{noun} {id} is already completed")));
        }
        Some("cancelled") => return Ok(()),
        Some(_) => {}
    }
    mark_cancelled(&mut tx, what, id).await?;
    match what {
        Cancellable::Dataset => cancel_dataset_jobs(&mut tx, id).await?,
        Cancellable::Sweep => {
            TRAINERS.cancel_open(&mut tx, id).await?;
            for dataset in running_round_datasets(&mut tx, id).await? {
                mark_cancelled(&mut tx, Cancellable::Dataset, dataset).await?;
                cancel_dataset_jobs(&mut tx, dataset).await?;
            }
        }
    }
    tx.commit().await?;
    Ok(())
}

async fn mark_cancelled(
    tx: &mut Transaction<'_, Sqlite>,
    what: Cancellable,
    id: i64,
) -> Result<()> {
    let (_, table) = what.names();
    sqlx::query(sqlx::AssertSqlSafe(format!(
        "UPDATE {table} SET state = 'cancelled', finished_at = ? WHERE id = ?"
    )))
    .bind(now_ms())
    .bind(id)
    .execute(&mut **tx)
    .await?;
    Ok(())
}

/// A cancelled dataset's queued and leased solves, and the cells that wait for it.
async fn cancel_dataset_jobs(tx: &mut Transaction<'_, Sqlite>, dataset: i64) -> Result<()> {
    WORKERS.cancel_open(tx, dataset).await?;
    training_queue::cancel_waiting_on(tx, dataset).await
}

/// The datasets that `sweep`'s aggregation rounds created (their spec's `lineage.sweep`)
/// and that are still solving.
async fn running_round_datasets(tx: &mut Transaction<'_, Sqlite>, sweep: i64) -> Result<Vec<i64>> {
    Ok(sqlx::query_scalar(
        "SELECT id FROM datasets WHERE state = 'running' \
         AND json_extract(spec, '$.lineage.sweep') = ? ORDER BY id",
    )
    .bind(sweep)
    .fetch_all(&mut **tx)
    .await?)
}

/// A rerun's precondition: the dataset or sweep exists (404) and was not cancelled (409).
async fn refuse_if_cancelled(
    tx: &mut sqlx::Transaction<'_, sqlx::Sqlite>,
    what: Cancellable,
    id: i64,
) -> Result<()> {
    let (noun, table) = what.names();
    let state: Option<String> = sqlx::query_scalar(sqlx::AssertSqlSafe(format!(
        "SELECT state FROM {table} WHERE id = ?"
    )))
    .bind(id)
    .fetch_optional(&mut **tx)
    .await?;
    match state.as_deref() {
        None => Err(Error::NotFound(format!("{noun} {id}"))),
        Some("cancelled") => Err(Error::Conflict(format!(
            "{noun} {id} was cancelled; its jobs do not run again"
        ))),
        Some(_) => Ok(()),
    }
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
pub async fn rerun_dataset(c: &Coordinator, id: i64) -> Result<Rerun> {
    let mut tx = c.db.write.begin().await?;
    refuse_if_cancelled(&mut tx, Cancellable::Dataset, id).await?;
    let jobs = solver_queue::failed_jobs(&mut tx, id).await?;
    if jobs.is_empty() {
        return Ok(Rerun::default());
    }
    let trained = training_queue::cells_started_on(&mut tx, id).await?;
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
        let dropped = solver_queue::drop_job_failed(&mut tx, id, first, count).await?;
        if dropped != count as u64 {
            return Err(Error::Internal(format!(
                "failed job of dataset {id} at trajectory {first}: {dropped} of {count} job_failed records"
            )));
        }
    }
    let mut reopened = 0;
    for (&shard, &count) in &per_shard {
        if shard::reopen(c, &mut tx, id, shard, count).await? {
            reopened += 1;
        }
    }
    solver_queue::requeue_failed(&mut tx, id).await?;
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

/// Re-queues the sweep's training and evaluation jobs that ran out of attempts, with a
/// fresh attempt budget; a completed sweep runs again until they finish. Refused (409) for
/// a cancelled sweep.
pub async fn rerun_sweep(db: &Db, id: i64) -> Result<Rerun> {
    let mut tx = db.write.begin().await?;
    refuse_if_cancelled(&mut tx, Cancellable::Sweep, id).await?;
    let requeued = training_queue::requeue_failed(&mut tx, id).await?;
    if requeued > 0 {
        sqlx::query("UPDATE sweeps SET state = 'running', finished_at = NULL WHERE id = ?")
            .bind(id)
            .execute(&mut *tx)
            .await?;
    }
    tx.commit().await?;
    tracing::info!(id, requeued, "failed jobs of sweep re-queued");
    Ok(Rerun {
        requeued_jobs: requeued,
        ..Default::default()
    })
}

/// How often the sweeper looks for silent workers and overdue leases.
const SWEEP_INTERVAL: Duration = Duration::from_millis(500);

pub async fn run_sweeper(c: Arc<Coordinator>) {
    let mut tick = tokio::time::interval(SWEEP_INTERVAL);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tick.tick().await;
        if let Err(e) = sweep(&c).await {
            tracing::error!(error = %e, "lease sweep failed");
        }
    }
}

/// Declares lost every worker and trainer silent for longer than the worker timeout
/// (releasing its leases without using up attempts), then expires overdue leases of live
/// ones (which does count an attempt: the job, not its holder, is the likely problem).
pub async fn sweep(c: &Coordinator) -> Result<()> {
    let now = now_ms();
    // Workers get a full timeout after a coordinator restart to find it again.
    let silent_since = now - c.config.worker_timeout.as_millis() as i64;
    // While the data directory is short of space the lease clock stands still: a holder
    // waiting to hand in its results must not cost its job an attempt. Once there is room,
    // the leases get the time back.
    let short = c.storage.refresh();
    let pause = c.storage.take_pause();
    if pause > 0 {
        if let Err(e) = solver_queue::extend_leases(&c.db, pause).await {
            c.storage.untake_pause(pause);
            return Err(e);
        }
        tracing::info!(
            pause_ms = pause,
            "leases extended by the time the data directory was short"
        );
    }
    let mut tx = c.db.write.begin().await?;
    let after_grace = c.started_at_ms < silent_since;
    let mut training_released = 0;
    if after_grace {
        WORKERS.lose_silent(&mut tx, silent_since).await?;
        training_released = TRAINERS.lose_silent(&mut tx, silent_since).await?;
    }
    let expired = if short {
        Vec::new()
    } else {
        WORKERS.expired(&mut tx, now).await?
    };
    let mut completed = Vec::new();
    if !expired.is_empty() {
        tracing::warn!(jobs = expired.len(), "leases expired");
        completed = solver_queue::add_attempts(c, &mut tx, &expired, "lease expired")
            .await?
            .1;
        sqlx::query("UPDATE counters SET value = value + ? WHERE name = 'lease_expiries'")
            .bind(expired.len() as i64)
            .execute(&mut *tx)
            .await?;
    }
    let expired = TRAINERS.expired(&mut tx, now).await?;
    if !expired.is_empty() {
        tracing::warn!(jobs = expired.len(), "training leases expired");
        training_queue::add_attempts(c, &mut tx, &expired, "lease expired").await?;
        training_released += expired.len() as u32;
    }
    tx.commit().await?;
    c.seal_completed(&completed);
    if training_released > 0 {
        training_queue::prune_uploads(c).await?;
    }
    Ok(())
}
