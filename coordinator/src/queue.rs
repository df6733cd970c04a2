//! The job queue: registration, pull-mode leasing (each poll is the worker's heartbeat)
//! and failure reports; hand-backs and liveness are [`crate::lease`]'s. Every mutation is
//! one transaction on the single writer connection, so a job's state changes are totally
//! ordered.

use crate::db::{count_down_shard, now_ms, value_rows};
use crate::lease::{self, WORKERS};
use crate::{Coordinator, Error, Result};
use fleet_proto::v1;
use sqlx::AssertSqlSafe;
use sqlx::{Sqlite, Transaction};

/// Cap on jobs per lease call, whatever the worker registered.
pub const MAX_JOBS_PER_LEASE: u32 = 64;

/// The status recorded for the trajectories of a job that ran out of attempts.
pub const JOB_FAILED: &str = "job_failed";

/// A new worker id; or, for a host and instance already registered (the same process
/// registering again after a coordinator restart or an outage), that worker's id, alive again,
/// so it is counted once and its late results still match their leases.
pub async fn register(c: &Coordinator, host: &str, threads: u32, instance: &str) -> Result<i64> {
    let now = now_ms();
    let mut tx = c.db.write.begin().await?;
    let known: Option<i64> = if instance.is_empty() {
        None
    } else {
        sqlx::query_scalar(
            "SELECT id FROM workers WHERE host = ? AND instance = ? ORDER BY id DESC",
        )
        .bind(host)
        .bind(instance)
        .fetch_optional(&mut *tx)
        .await?
    };
    let id =
        match known {
            Some(id) => {
                sqlx::query(
                "UPDATE workers SET threads = ?, state = 'alive', last_poll_at = ? WHERE id = ?",
            )
            .bind(threads as i64)
            .bind(now)
            .bind(id)
            .execute(&mut *tx)
            .await?;
                id
            }
            None => sqlx::query_scalar(
                "INSERT INTO workers (host, threads, state, registered_at, last_poll_at, instance) \
                 VALUES (?, ?, 'alive', ?, ?, NULLIF(?, '')) RETURNING id",
            )
            .bind(host)
            .bind(threads as i64)
            .bind(now)
            .bind(now)
            .bind(instance)
            .fetch_one(&mut *tx)
            .await?,
        };
    tx.commit().await?;
    Ok(id)
}

pub async fn lease(c: &Coordinator, worker_id: u64, max_jobs: u32) -> Result<Vec<v1::Job>> {
    let worker_id = lease::key(worker_id, "worker")?;
    let now = now_ms();
    let expires = now + c.config.lease_timeout.as_millis() as i64;
    let mut tx = c.db.write.begin().await?;
    WORKERS.heartbeat(&mut tx, worker_id, now).await?;
    // One lease per solver thread the worker registered and one queued behind, all calls
    // together: asking for more, or asking again, cannot hand one worker the queue.
    let (threads, held): (i64, i64) = sqlx::query_as(
        "SELECT threads, (SELECT COUNT(*) FROM jobs WHERE worker_id = ? AND state = 'leased') \
         FROM workers WHERE id = ?",
    )
    .bind(worker_id)
    .bind(worker_id)
    .fetch_one(&mut *tx)
    .await?;
    let room = (threads + 1 - held).clamp(0, MAX_JOBS_PER_LEASE.into()) as u32;
    let wanted = max_jobs.min(room) as usize;
    let picked = if wanted == 0 {
        Vec::new()
    } else {
        next_jobs(&mut tx, wanted).await?
    };
    let mut leased: Vec<(i64, i64, i64, i64, i64)> = Vec::with_capacity(picked.len());
    if !picked.is_empty() {
        let sql = format!(
            "UPDATE jobs SET state = 'leased', lease_id = lease_id + 1, worker_id = ?, leased_to = ?, \
             lease_expires_at = ? WHERE id IN ({}) RETURNING id, lease_id, dataset_id, first_trajectory, trajectories",
            vec!["?"; picked.len()].join(", ")
        );
        // Plain `?` only: sqlx numbers unnamed parameters on their own, so mixing them with
        // `?N` in one statement binds the wrong values.
        let mut q = sqlx::query_as(AssertSqlSafe(sql))
            .bind(worker_id)
            .bind(worker_id)
            .bind(expires);
        for id in &picked {
            q = q.bind(*id);
        }
        leased = q.fetch_all(&mut *tx).await?;
        // RETURNING follows no particular order; hand the jobs out in queue order.
        leased.sort_by_key(|(id, ..)| picked.iter().position(|p| p == id));
    }
    let mut jobs = Vec::with_capacity(leased.len());
    for (job_id, lease_id, dataset_id, first, count) in leased {
        let spec = c.spec(dataset_id).await?;
        let states: Vec<(i64, f64, f64, f64, f64, f64)> = sqlx::query_as(
            "SELECT id, x, vx, z, vz, theta FROM initial_states WHERE dataset_id = ? AND id >= ? AND id < ? ORDER BY id",
        )
        .bind(dataset_id)
        .bind(first)
        .bind(first + count)
        .fetch_all(&mut *tx)
        .await?;
        jobs.push(v1::Job {
            job_id: job_id as u64,
            lease_id: lease_id as u64,
            dataset_id: dataset_id as u64,
            objective: v1::Objective::from(spec.objective) as i32,
            nodes: spec.nodes,
            target: spec.target.to_vec(),
            initial_states: states
                .into_iter()
                .map(|(id, x, vx, z, vz, theta)| v1::InitialState {
                    trajectory_id: id as u64,
                    x0: vec![x, vx, z, vz, theta],
                })
                .collect(),
            lease_expires_unix_ms: expires,
        });
    }
    tx.commit().await?;
    Ok(jobs)
}

/// The ids of up to `wanted` queued jobs in queue order: datasets by priority (higher
/// first), then oldest first; each dataset's jobs in id order. One indexed probe per running
/// dataset rather than a sort of the whole queue.
async fn next_jobs(tx: &mut Transaction<'_, Sqlite>, wanted: usize) -> Result<Vec<i64>> {
    let datasets: Vec<i64> = sqlx::query_scalar(
        "SELECT id FROM datasets WHERE state = 'running' ORDER BY priority DESC, id",
    )
    .fetch_all(&mut **tx)
    .await?;
    let mut ids = Vec::with_capacity(wanted);
    for dataset_id in datasets {
        let more: Vec<i64> = sqlx::query_scalar(
            "SELECT id FROM jobs WHERE dataset_id = ? AND state = 'queued' ORDER BY id LIMIT ?",
        )
        .bind(dataset_id)
        .bind((wanted - ids.len()) as i64)
        .fetch_all(&mut **tx)
        .await?;
        ids.extend(more);
        if ids.len() >= wanted {
            break;
        }
    }
    Ok(ids)
}

pub struct FailureOutcome {
    pub job_failed: bool,
    pub attempts: u32,
}

/// A failure report counts against the job's attempts; a stale one (the job was re-leased
/// or finished meanwhile) is refused and changes nothing.
pub async fn report_failure(
    c: &Coordinator,
    worker_id: u64,
    job_id: u64,
    lease_id: u64,
    reason: &str,
) -> Result<FailureOutcome> {
    let worker_id = lease::key(worker_id, "worker")?;
    let job_id = lease::key(job_id, "job")?;
    let mut tx = c.db.write.begin().await?;
    WORKERS.check_alive(&mut tx, worker_id).await?;
    let job: Option<(String, i64, Option<i64>)> =
        sqlx::query_as("SELECT state, lease_id, worker_id FROM jobs WHERE id = ?")
            .bind(job_id)
            .fetch_optional(&mut *tx)
            .await?;
    let Some((state, current_lease, holder)) = job else {
        return Err(Error::NotFound(format!("job {job_id}")));
    };
    if state != "leased" || current_lease as u64 != lease_id || holder != Some(worker_id) {
        return Err(Error::Conflict(format!(
            "lease {lease_id} of job {job_id} is not current (job is {state}, lease {current_lease})"
        )));
    }
    let failed = add_attempts(c, &mut tx, &[job_id], reason).await?;
    let attempts: i64 = sqlx::query_scalar("SELECT attempts FROM jobs WHERE id = ?")
        .bind(job_id)
        .fetch_one(&mut *tx)
        .await?;
    tx.commit().await?;
    c.seal_completed(&failed);
    Ok(FailureOutcome {
        job_failed: !failed.is_empty(),
        attempts: attempts as u32,
    })
}

/// Counts one failed attempt for each leased job: back to the queue, or, with the budget
/// spent, failed with every trajectory recorded as [`JOB_FAILED`]. Returns the shards
/// (dataset, index) this completed.
pub async fn add_attempts(
    c: &Coordinator,
    tx: &mut Transaction<'_, Sqlite>,
    job_ids: &[i64],
    reason: &str,
) -> Result<Vec<(i64, i64)>> {
    let now = now_ms();
    let mut completed = Vec::new();
    for &job_id in job_ids {
        let (state, dataset_id, shard, first, count): (String, i64, i64, i64, i64) = sqlx::query_as(
            "UPDATE jobs SET attempts = attempts + 1, last_error = ?, worker_id = NULL, lease_expires_at = NULL, \
             state = CASE WHEN attempts + 1 >= ? THEN 'failed' ELSE 'queued' END \
             WHERE id = ? RETURNING state, dataset_id, shard, first_trajectory, trajectories",
        )
        .bind(reason)
        .bind(c.config.max_attempts as i64)
        .bind(job_id)
        .fetch_one(&mut **tx)
        .await?;
        if state != "failed" {
            continue;
        }
        tracing::warn!(
            job_id,
            dataset_id,
            reason,
            "job failed after its last attempt"
        );
        let sql = format!(
            "INSERT INTO results (dataset_id, trajectory_id, status, iterations, attempts, done_at) VALUES {}",
            value_rows(count as usize, 6)
        );
        let mut q = sqlx::query(AssertSqlSafe(sql));
        for id in first..first + count {
            q = q
                .bind(dataset_id)
                .bind(id)
                .bind(JOB_FAILED)
                .bind(0)
                .bind(0)
                .bind(now);
        }
        q.execute(&mut **tx).await?;
        sqlx::query("UPDATE datasets SET failed = failed + ? WHERE id = ?")
            .bind(count)
            .bind(dataset_id)
            .execute(&mut **tx)
            .await?;
        if count_down_shard(tx, dataset_id, shard, count).await? {
            completed.push((dataset_id, shard));
        }
    }
    Ok(completed)
}
