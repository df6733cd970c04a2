//! The trainers' queue: registration, pull-mode leasing of cells to train and trained cells
//! to evaluate (each poll is the trainer's heartbeat and keeps its leases alive), epoch
//! reports, model uploads and results. Like the solver queue, every mutation is one
//! transaction on the single writer connection.

use crate::lease::{Attempt, TRAINERS, key};
use crate::paths;
use crate::solver_queue::FailureOutcome;
use crate::store::{now_ms, value_rows};
use crate::{Coordinator, Error, Result};
use fleet_proto::v1;
use fleet_types::training::EpochMetrics;
use sqlx::{AssertSqlSafe, Sqlite, Transaction};

/// Removes the upload directories of leases that are no longer current (released, expired,
/// lost with their trainer, or finished): an upload only becomes a model with its lease's
/// result, so what is left of any other lease is dead weight on the disk.
pub async fn prune_uploads(c: &Coordinator) -> Result<()> {
    let live: std::collections::HashSet<(i64, i64, i64)> = sqlx::query_as(
        "SELECT sweep_id, cell, lease_id FROM training_jobs WHERE state = 'leased' AND kind = 'train'",
    )
    .fetch_all(&c.db.read)
    .await?
    .into_iter()
    .collect();
    let Ok(sweeps) = std::fs::read_dir(paths::sweeps_dir(&c.config.data_dir)) else {
        return Ok(());
    };
    for sweep in sweeps.flatten() {
        let Ok(entries) = std::fs::read_dir(sweep.path()) else {
            continue;
        };
        for entry in entries.flatten() {
            let (Some(sweep_name), Some(name)) = (
                sweep.file_name().to_str().map(str::to_owned),
                entry.file_name().to_str().map(str::to_owned),
            ) else {
                continue;
            };
            if let Some(upload) = paths::parse_upload(&sweep_name, &name)
                && !live.contains(&upload)
            {
                let path = entry.path();
                if let Err(e) = std::fs::remove_dir_all(&path) {
                    tracing::warn!(path = %path.display(), error = %e, "could not remove a stale upload");
                }
            }
        }
    }
    Ok(())
}

/// Hands leases back (see `lease::Fleet::release`); the uploads of released leases go.
pub async fn release(
    c: &Coordinator,
    trainer_id: u64,
    leases: &[v1::JobLease],
    leaving: bool,
) -> Result<u32> {
    let released = TRAINERS.release(c, trainer_id, leases, leaving).await?;
    if released > 0 {
        prune_uploads(c).await?;
    }
    Ok(released)
}

/// See `lease::Fleet::register`; trainers send no instance, so each registration is new.
pub async fn register(c: &Coordinator, host: &str, backend: &str, threads: u32) -> Result<i64> {
    let mut tx = c.db.write.begin().await?;
    let id = TRAINERS
        .register(&mut tx, host, threads, "", &[("backend", backend)])
        .await?;
    tx.commit().await?;
    Ok(id)
}

/// A heartbeat, and with `want_job` the next job: sweeps by priority (higher first), then
/// within a priority evaluations first (they finish what is already trained), then cells
/// whose dataset is complete, oldest first.
pub async fn lease(
    c: &Coordinator,
    trainer_id: u64,
    want_job: bool,
) -> Result<Option<v1::TrainingJob>> {
    let trainer_id = key(trainer_id, "trainer")?;
    let now = now_ms();
    let expires = now + c.config.lease_timeout.as_millis() as i64;
    let mut tx = c.db.write.begin().await?;
    TRAINERS.heartbeat(&mut tx, trainer_id, now).await?;
    // A live trainer's poll keeps its jobs leased: an epoch of a large network can outlast
    // any fixed lease, and a trainer that dies stops polling.
    sqlx::query(
        "UPDATE training_jobs SET lease_expires_at = ? WHERE trainer_id = ? AND state = 'leased'",
    )
    .bind(expires)
    .bind(trainer_id)
    .execute(&mut *tx)
    .await?;
    if !want_job {
        tx.commit().await?;
        return Ok(None);
    }
    let leased: Option<(i64, i64, String, i64, i64)> = sqlx::query_as(
        "UPDATE training_jobs SET state = 'leased', lease_id = lease_id + 1, trainer_id = ?, \
         lease_expires_at = ?, started_at = ? WHERE id = ( \
           SELECT j.id FROM training_jobs j JOIN cells c ON c.sweep_id = j.sweep_id AND c.idx = j.cell \
           JOIN datasets d ON d.id = c.dataset_id JOIN sweeps s ON s.id = j.sweep_id \
           WHERE j.state = 'queued' AND s.state = 'running' AND (j.kind = 'evaluate' OR d.state = 'completed') \
           ORDER BY s.priority DESC, j.kind = 'evaluate' DESC, j.id LIMIT 1) \
         RETURNING id, lease_id, kind, sweep_id, cell",
    )
    .bind(trainer_id)
    .bind(expires)
    .bind(now)
    .fetch_optional(&mut *tx)
    .await?;
    let Some((job_id, lease_id, kind, sweep_id, cell)) = leased else {
        tx.commit().await?;
        return Ok(None);
    };
    let (dataset_id, units, layers, activation, sweep_spec): (i64, i64, i64, String, String) =
        sqlx::query_as(
            "SELECT c.dataset_id, c.units, c.layers, c.activation, s.spec FROM cells c \
             JOIN sweeps s ON s.id = c.sweep_id WHERE c.sweep_id = ? AND c.idx = ?",
        )
        .bind(sweep_id)
        .bind(cell)
        .fetch_one(&mut *tx)
        .await?;
    let shards = shard_files(&mut *tx, dataset_id).await?;
    tx.commit().await?;
    let dataset = c.spec(dataset_id).await?;
    let settings = crate::spec::from_stored::<crate::spec::SweepSpec>(&sweep_spec)?.settings();
    tracing::info!(
        job_id,
        trainer_id,
        sweep_id,
        cell,
        kind,
        "training job leased"
    );
    Ok(Some(v1::TrainingJob {
        job_id: job_id as u64,
        lease_id: lease_id as u64,
        kind: if kind == "train" {
            v1::TrainingJobKind::Train
        } else {
            v1::TrainingJobKind::Evaluate
        } as i32,
        sweep_id: sweep_id as u64,
        cell: cell as u32,
        dataset_id: dataset_id as u64,
        problem: dataset.problem.clone(),
        objective: dataset.objective.clone(),
        nodes: dataset.nodes,
        // Empty where the goals are sampled: the shards carry each trajectory's.
        target: dataset.target()?.unwrap_or_default(),
        shards,
        units: units as u32,
        layers: layers as u32,
        activation,
        settings_json: serde_json::to_string(&settings)
            .map_err(|e| Error::Internal(format!("cell settings: {e}")))?,
        lease_expires_unix_ms: expires,
        // An aggregation sweep's (`aggregation::lease`).
        lineage: Vec::new(),
        pick: None,
    }))
}

/// The sealed shards of a dataset, as a training job names them.
pub async fn shard_files<'e, E>(e: E, dataset_id: i64) -> Result<Vec<v1::ShardFile>>
where
    E: sqlx::Executor<'e, Database = Sqlite>,
{
    let shards: Vec<(i64, i64, i64, i64)> = sqlx::query_as(
        "SELECT idx, points_bytes, trajectories_bytes, points_rows FROM shards \
         WHERE dataset_id = ? AND sealed_at IS NOT NULL ORDER BY idx",
    )
    .bind(dataset_id)
    .fetch_all(e)
    .await?;
    Ok(shards
        .into_iter()
        .map(|(index, points, trajectories, rows)| v1::ShardFile {
            index: index as u32,
            points_bytes: points as u64,
            trajectories_bytes: trajectories as u64,
            points_rows: rows as u64,
        })
        .collect())
}

/// The job a current lease names: (sweep, cell, kind).
pub struct LeasedJob {
    pub sweep_id: i64,
    pub cell: i64,
    pub kind: String,
    pub lease_id: i64,
}

/// The current lease of a live trainer (`lease::Fleet::current_lease`) and what it names.
async fn current_lease(
    tx: &mut Transaction<'_, Sqlite>,
    trainer_id: u64,
    job_id: u64,
    lease_id: u64,
) -> Result<LeasedJob> {
    let (_, job_id) = TRAINERS
        .current_lease(tx, trainer_id, job_id, lease_id)
        .await?;
    let (sweep_id, cell, kind): (i64, i64, String) =
        sqlx::query_as("SELECT sweep_id, cell, kind FROM training_jobs WHERE id = ?")
            .bind(job_id)
            .fetch_one(&mut **tx)
            .await?;
    Ok(LeasedJob {
        sweep_id,
        cell,
        kind,
        lease_id: lease_id as i64,
    })
}

/// Checks a lease without changing anything (uploads check before writing a byte).
pub async fn check_lease(
    c: &Coordinator,
    trainer_id: u64,
    job_id: u64,
    lease_id: u64,
) -> Result<LeasedJob> {
    let mut tx = c.db.write.begin().await?;
    let job = current_lease(&mut tx, trainer_id, job_id, lease_id).await?;
    tx.commit().await?;
    Ok(job)
}

/// Records one epoch of a running cell; `Ok(false)` tells the trainer its lease is gone.
pub async fn report_epoch(c: &Coordinator, r: &v1::EpochReport) -> Result<bool> {
    let mut tx = c.db.write.begin().await?;
    let job = match current_lease(&mut tx, r.trainer_id, r.job_id, r.lease_id).await {
        Ok(job) => job,
        Err(Error::Conflict(_)) => return Ok(false),
        Err(e) => return Err(e),
    };
    if job.kind != "train" {
        return Err(Error::invalid("job_id", "epochs belong to training jobs"));
    }
    for (field, value) in [
        ("train_loss", r.train_loss),
        ("validation_loss", r.validation_loss),
        ("learning_rate", r.learning_rate),
        ("seconds", r.seconds),
    ] {
        if !value.is_finite() {
            return Err(Error::invalid(field, format!("{value} is not finite")));
        }
    }
    if r.epoch == 0 {
        return Err(Error::invalid("epoch", "epochs are numbered from 1"));
    }
    if r.epoch == 1 {
        // A re-leased cell starts its history again.
        sqlx::query("DELETE FROM cell_epochs WHERE sweep_id = ? AND cell = ?")
            .bind(job.sweep_id)
            .bind(job.cell)
            .execute(&mut *tx)
            .await?;
    }
    let metrics = EpochMetrics {
        epoch: r.epoch as usize,
        train_loss: r.train_loss,
        validation_loss: r.validation_loss,
        learning_rate: r.learning_rate,
        seconds: r.seconds,
        improved: r.improved,
    };
    insert_epoch(&mut tx, job.sweep_id, job.cell, &metrics).await?;
    sqlx::query(
        "UPDATE cells SET epochs = ?, \
         best_epoch = CASE WHEN ? THEN ? ELSE best_epoch END, \
         best_validation_loss = CASE WHEN ? THEN ? ELSE best_validation_loss END \
         WHERE sweep_id = ? AND idx = ?",
    )
    .bind(r.epoch as i64)
    .bind(r.improved)
    .bind(r.epoch as i64)
    .bind(r.improved)
    .bind(r.validation_loss)
    .bind(job.sweep_id)
    .bind(job.cell)
    .execute(&mut *tx)
    .await?;
    tx.commit().await?;
    Ok(true)
}

/// One row of a cell's epoch history (replacing a row of the same epoch).
async fn insert_epoch(
    tx: &mut Transaction<'_, Sqlite>,
    sweep_id: i64,
    cell: i64,
    m: &EpochMetrics,
) -> Result<()> {
    sqlx::query(
        "INSERT OR REPLACE INTO cell_epochs (sweep_id, cell, epoch, train_loss, validation_loss, learning_rate, seconds, improved) \
         VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
    )
    .bind(sweep_id)
    .bind(cell)
    .bind(m.epoch as i64)
    .bind(m.train_loss)
    .bind(m.validation_loss)
    .bind(m.learning_rate)
    .bind(m.seconds)
    .bind(m.improved)
    .execute(&mut **tx)
    .await?;
    Ok(())
}

/// Marks the sweep completed once none of its jobs is left to run.
pub async fn finish_sweep_if_done(tx: &mut Transaction<'_, Sqlite>, sweep_id: i64) -> Result<()> {
    let open: i64 = sqlx::query_scalar(
        "SELECT COUNT(*) FROM training_jobs WHERE sweep_id = ? AND state IN ('queued', 'leased')",
    )
    .bind(sweep_id)
    .fetch_one(&mut **tx)
    .await?;
    if open == 0 {
        sqlx::query(
            "UPDATE sweeps SET state = 'completed', finished_at = ? WHERE id = ? AND state = 'running'",
        )
        .bind(now_ms())
        .bind(sweep_id)
        .execute(&mut **tx)
        .await?;
    }
    Ok(())
}

/// A trained cell: its uploaded files become the cell's model, its report its metrics,
/// and its evaluation is queued.
pub async fn complete_training(c: &Coordinator, r: &v1::TrainingResult) -> Result<()> {
    let report: fleet_types::model::TrainingReport = serde_json::from_str(&r.report_json)
        .map_err(|e| Error::invalid("report_json", format!("not a training report: {e}")))?;
    let mut tx = c.db.write.begin().await?;
    let job = current_lease(&mut tx, r.trainer_id, r.job_id, r.lease_id).await?;
    if job.kind != "train" {
        return Err(Error::invalid("job_id", "not a training job"));
    }
    let upload = paths::upload_dir(&c.config.data_dir, job.sweep_id, job.cell, job.lease_id);
    for file in paths::MODEL_FILES {
        if !upload.join(file).is_file() {
            return Err(Error::invalid(
                "model",
                format!("{file} was not uploaded before the result"),
            ));
        }
    }
    let dest = paths::model_dir(&c.config.data_dir, job.sweep_id, job.cell);
    if dest.exists() {
        std::fs::remove_dir_all(&dest).map_err(|e| Error::io(&dest, e))?;
    }
    std::fs::rename(&upload, &dest).map_err(|e| Error::io(&dest, e))?;
    let now = now_ms();
    let mut summary = serde_json::to_value(&report).map_err(|e| Error::Internal(e.to_string()))?;
    // The history lives in cell_epochs, row per epoch.
    summary.as_object_mut().map(|o| o.remove("history"));
    let best = report
        .history
        .iter()
        .find(|m| m.epoch == report.best_epoch)
        .map(|m| m.validation_loss);
    sqlx::query(
        "UPDATE cells SET epochs = ?, best_epoch = ?, best_validation_loss = ?, report = ?, \
         mae_normalised = ?, trained_at = ?, evaluation = NULL, evaluated_at = NULL \
         WHERE sweep_id = ? AND idx = ?",
    )
    .bind(report.history.len() as i64)
    .bind(report.best_epoch as i64)
    .bind(best)
    .bind(summary.to_string())
    .bind(report.test.mae_normalised)
    .bind(now)
    .bind(job.sweep_id)
    .bind(job.cell)
    .execute(&mut *tx)
    .await?;
    sqlx::query("DELETE FROM cell_epochs WHERE sweep_id = ? AND cell = ?")
        .bind(job.sweep_id)
        .bind(job.cell)
        .execute(&mut *tx)
        .await?;
    for m in &report.history {
        insert_epoch(&mut tx, job.sweep_id, job.cell, m).await?;
    }
    mark_done(&mut tx, r.job_id, now).await?;
    queue_evaluation(&mut tx, job.sweep_id, job.cell).await?;
    tx.commit().await?;
    tracing::info!(
        sweep_id = job.sweep_id,
        cell = job.cell,
        mae = report.test.mae_normalised,
        "cell trained"
    );
    Ok(())
}

async fn mark_done(tx: &mut Transaction<'_, Sqlite>, job_id: u64, now: i64) -> Result<()> {
    sqlx::query(
        "UPDATE training_jobs SET state = 'done', finished_at = ?, lease_expires_at = NULL WHERE id = ?",
    )
    .bind(now)
    .bind(job_id as i64)
    .execute(&mut **tx)
    .await?;
    Ok(())
}

/// Queues the train jobs of `count` new cells of a sweep from cell `first`.
pub async fn enqueue_training(
    tx: &mut Transaction<'_, Sqlite>,
    sweep_id: i64,
    first: i64,
    count: usize,
) -> Result<()> {
    let sql = format!(
        "INSERT INTO training_jobs (sweep_id, cell, kind, state) VALUES {}",
        value_rows(count, 4)
    );
    let mut q = sqlx::query(AssertSqlSafe(sql));
    for i in 0..count as i64 {
        q = q
            .bind(sweep_id)
            .bind(first + i)
            .bind("train")
            .bind("queued");
    }
    q.execute(&mut **tx).await?;
    Ok(())
}

/// Queues (or re-queues, replacing the old result) the evaluation of a trained cell.
pub async fn queue_evaluation(
    tx: &mut Transaction<'_, Sqlite>,
    sweep_id: i64,
    cell: i64,
) -> Result<()> {
    sqlx::query(
        "INSERT INTO training_jobs (sweep_id, cell, kind, state) VALUES (?, ?, 'evaluate', 'queued') \
         ON CONFLICT (sweep_id, cell, kind) DO UPDATE SET state = 'queued', attempts = 0, \
         trainer_id = NULL, lease_expires_at = NULL, last_error = NULL, finished_at = NULL",
    )
    .bind(sweep_id)
    .bind(cell)
    .execute(&mut **tx)
    .await?;
    Ok(())
}

/// Stores an evaluation result in the caller's transaction and marks its job done (the
/// caller, `aggregation::complete_evaluation`, then finishes the sweep if nothing is left).
pub async fn record_evaluation(
    tx: &mut Transaction<'_, Sqlite>,
    r: &v1::EvaluationResult,
) -> Result<LeasedJob> {
    let evaluation: serde_json::Value = serde_json::from_str(&r.evaluation_json)
        .map_err(|e| Error::invalid("evaluation_json", format!("not JSON: {e}")))?;
    if !evaluation.is_object() {
        return Err(Error::invalid("evaluation_json", "expected a JSON object"));
    }
    let job = current_lease(tx, r.trainer_id, r.job_id, r.lease_id).await?;
    if job.kind != "evaluate" {
        return Err(Error::invalid("job_id", "not an evaluation job"));
    }
    let now = now_ms();
    sqlx::query("UPDATE cells SET evaluation = ?, evaluated_at = ? WHERE sweep_id = ? AND idx = ?")
        .bind(evaluation.to_string())
        .bind(now)
        .bind(job.sweep_id)
        .bind(job.cell)
        .execute(&mut **tx)
        .await?;
    mark_done(tx, r.job_id, now).await?;
    tracing::info!(sweep_id = job.sweep_id, cell = job.cell, "cell evaluated");
    Ok(job)
}

/// A failure report counts against the job's attempts.
pub async fn report_failure(c: &Coordinator, r: &v1::TrainingFailure) -> Result<FailureOutcome> {
    let mut tx = c.db.write.begin().await?;
    let (_, job_id) = TRAINERS
        .current_lease(&mut tx, r.trainer_id, r.job_id, r.lease_id)
        .await?;
    let attempts = add_attempts(c, &mut tx, &[job_id], &r.reason).await?;
    tx.commit().await?;
    Ok(FailureOutcome::of(&attempts))
}

/// One failed attempt per job (`lease::Fleet::add_attempts`); a sweep whose last open job
/// failed is completed.
pub async fn add_attempts(
    c: &Coordinator,
    tx: &mut Transaction<'_, Sqlite>,
    job_ids: &[i64],
    reason: &str,
) -> Result<Vec<Attempt>> {
    let attempts = TRAINERS
        .add_attempts(tx, job_ids, reason, c.config.max_attempts)
        .await?;
    for attempt in attempts.iter().filter(|a| a.failed) {
        let (sweep_id, cell): (i64, i64) =
            sqlx::query_as("SELECT sweep_id, cell FROM training_jobs WHERE id = ?")
                .bind(attempt.job_id)
                .fetch_one(&mut **tx)
                .await?;
        tracing::warn!(
            sweep_id,
            cell,
            reason,
            "training job failed after its last attempt"
        );
        finish_sweep_if_done(tx, sweep_id).await?;
    }
    Ok(attempts)
}

/// Cells waiting for a cancelled dataset would wait forever: their train jobs are
/// cancelled, and a sweep left with nothing else to run completes. (Their jobs can only be
/// queued: cells are leased once their dataset is completed.)
pub async fn cancel_waiting_on(tx: &mut Transaction<'_, Sqlite>, dataset: i64) -> Result<()> {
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
        finish_sweep_if_done(tx, sweep).await?;
    }
    Ok(())
}

/// Train jobs on `dataset_id` that have started (leased, done or failed): its data must not
/// change under them.
pub async fn cells_started_on(tx: &mut Transaction<'_, Sqlite>, dataset_id: i64) -> Result<i64> {
    Ok(sqlx::query_scalar(
        "SELECT COUNT(*) FROM training_jobs j JOIN cells c ON c.sweep_id = j.sweep_id AND c.idx = j.cell \
         WHERE c.dataset_id = ? AND j.kind = 'train' AND j.state IN ('leased', 'done', 'failed')",
    )
    .bind(dataset_id)
    .fetch_one(&mut **tx)
    .await?)
}

/// Puts a sweep's failed jobs back in the queue with a fresh attempt budget; how many.
pub async fn requeue_failed(tx: &mut Transaction<'_, Sqlite>, sweep_id: i64) -> Result<i64> {
    Ok(sqlx::query(
        "UPDATE training_jobs SET state = 'queued', attempts = 0, last_error = NULL, trainer_id = NULL, \
         lease_expires_at = NULL, started_at = NULL, finished_at = NULL WHERE sweep_id = ? AND state = 'failed'",
    )
    .bind(sweep_id)
    .execute(&mut **tx)
    .await?
    .rows_affected() as i64)
}

#[derive(Debug, Clone, serde::Serialize, utoipa::ToSchema)]
pub struct TrainerView {
    pub id: i64,
    pub host: String,
    pub backend: String,
    pub threads: i64,
    pub state: String,
    pub seconds_since_last_poll: f64,
    /// What it is working on now.
    #[schema(value_type = Option<Object>)]
    pub job: Option<serde_json::Value>,
    pub jobs_done: i64,
}

pub async fn trainers(c: &Coordinator) -> Result<Vec<TrainerView>> {
    let now = now_ms();
    let rows: Vec<(i64, String, String, i64, String, i64, i64)> = sqlx::query_as(
        "SELECT t.id, t.host, t.backend, t.threads, t.state, t.last_poll_at, \
         (SELECT COUNT(*) FROM training_jobs j WHERE j.trainer_id = t.id AND j.state = 'done') \
         FROM trainers t ORDER BY t.id",
    )
    .fetch_all(&c.db.read)
    .await?;
    let current: Vec<(i64, i64, i64, String)> = sqlx::query_as(
        "SELECT trainer_id, sweep_id, cell, kind FROM training_jobs WHERE state = 'leased'",
    )
    .fetch_all(&c.db.read)
    .await?;
    Ok(rows
        .into_iter()
        .map(|(id, host, backend, threads, state, last_poll, jobs_done)| TrainerView {
            job: current
                .iter()
                .find(|(t, ..)| *t == id)
                .map(|(_, sweep, cell, kind)| serde_json::json!({"sweep_id": sweep, "cell": cell, "kind": kind})),
            id,
            host,
            backend,
            threads,
            state,
            seconds_since_last_poll: (now - last_poll).max(0) as f64 / 1000.0,
            jobs_done,
        })
        .collect())
}
