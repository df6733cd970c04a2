//! The job queue: registration, pull-mode leasing (each poll is the worker's heartbeat)
//! and failure reports; hand-backs and liveness are [`crate::lease`]'s. Every mutation is
//! one transaction on the single writer connection, so a job's state changes are totally
//! ordered.

use crate::lease::{self, Attempt, WORKERS};
use crate::store::{INSERT_CHUNK, now_ms, value_rows};
use crate::{Coordinator, Result};
use fleet_proto::v1;
use sqlx::AssertSqlSafe;
use sqlx::{Sqlite, Transaction};

/// Gives every open lease `ms` more: the time the coordinator could not take results.
pub async fn extend_leases(db: &crate::store::Db, ms: i64) -> Result<()> {
    sqlx::query("UPDATE jobs SET lease_expires_at = lease_expires_at + ? WHERE state = 'leased'")
        .bind(ms)
        .execute(&db.write)
        .await?;
    Ok(())
}

/// Queues a new dataset's jobs, each `[shard, first trajectory, trajectories]`.
pub async fn enqueue(
    tx: &mut Transaction<'_, Sqlite>,
    dataset_id: i64,
    jobs: &[[u64; 3]],
) -> Result<()> {
    for chunk in jobs.chunks(INSERT_CHUNK) {
        let sql = format!(
            "INSERT INTO jobs (dataset_id, shard, first_trajectory, trajectories, state) VALUES {}",
            value_rows(chunk.len(), 5)
        );
        let mut q = sqlx::query(AssertSqlSafe(sql));
        for [shard, first, count] in chunk {
            q = q
                .bind(dataset_id)
                .bind(*shard as i64)
                .bind(*first as i64)
                .bind(*count as i64)
                .bind("queued");
        }
        q.execute(&mut **tx).await?;
    }
    Ok(())
}

/// Cap on jobs per lease call, whatever the worker registered.
pub const MAX_JOBS_PER_LEASE: u32 = 64;

/// The status recorded for the trajectories of a job that ran out of attempts.
pub const JOB_FAILED: &str = "job_failed";

/// See `lease::Fleet::register`.
pub async fn register(c: &Coordinator, host: &str, threads: u32, instance: &str) -> Result<i64> {
    let mut tx = c.db.write.begin().await?;
    let id = WORKERS
        .register(&mut tx, host, threads, instance, &[])
        .await?;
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
    // A data directory short of space takes no results, so it hands out no work that would
    // only wait for it (the poll still counts as the heartbeat).
    let wanted = if c.storage.is_short() {
        0
    } else {
        max_jobs.min(room) as usize
    };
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
        let tasks = crate::store::tasks(&mut *tx, dataset_id, first, count).await?;
        let warm_start = match spec.warm_start_model {
            None => None,
            Some(model) => Some(warm_start(&mut tx, dataset_id, model).await?),
        };
        jobs.push(v1::Job {
            job_id: job_id as u64,
            lease_id: lease_id as u64,
            dataset_id: dataset_id as u64,
            problem: spec.problem.clone(),
            objective: spec.objective.clone(),
            nodes: spec.nodes,
            // Empty where the goals are sampled: each initial state carries its own.
            target: spec.target()?.unwrap_or_default(),
            initial_states: tasks
                .into_iter()
                .map(|t| v1::InitialState {
                    trajectory_id: t.id as u64,
                    x0: t.x0,
                    goal: t.goal.unwrap_or_default(),
                })
                .collect(),
            lease_expires_unix_ms: expires,
            warm_start,
        });
    }
    tx.commit().await?;
    Ok(jobs)
}

/// The warm-start model of dataset `dataset_id`'s jobs, with the digests recorded when it
/// was created (empty where none were: the worker then refuses the model, naming them).
async fn warm_start(
    tx: &mut Transaction<'_, Sqlite>,
    dataset_id: i64,
    model: crate::spec::dataset::ModelRef,
) -> Result<v1::WarmStartModel> {
    let (card, weights): (Option<String>, Option<String>) = sqlx::query_as(
        "SELECT warm_start_card_sha256, warm_start_weights_sha256 FROM datasets WHERE id = ?",
    )
    .bind(dataset_id)
    .fetch_one(&mut **tx)
    .await?;
    Ok(v1::WarmStartModel {
        sweep_id: model.sweep,
        cell: model.cell,
        card_sha256: card.unwrap_or_default(),
        weights_sha256: weights.unwrap_or_default(),
    })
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

/// What a failure report did to its job.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FailureOutcome {
    pub job_failed: bool,
    pub attempts: u32,
}

impl FailureOutcome {
    /// Of the one job a report names.
    pub fn of(attempts: &[Attempt]) -> Self {
        attempts.first().map_or(
            Self {
                job_failed: false,
                attempts: 0,
            },
            |a| Self {
                job_failed: a.failed,
                attempts: a.attempts,
            },
        )
    }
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
    let mut tx = c.db.write.begin().await?;
    let (_, job_id) = WORKERS
        .current_lease(&mut tx, worker_id, job_id, lease_id)
        .await?;
    let (attempts, completed) = add_attempts(c, &mut tx, &[job_id], reason).await?;
    tx.commit().await?;
    c.seal_completed(&completed);
    Ok(FailureOutcome::of(&attempts))
}

/// Counts one failed attempt for each leased job (`lease::Fleet::add_attempts`); a job
/// whose budget is spent has every trajectory recorded as [`JOB_FAILED`]. Returns the
/// attempts and the shards (dataset, index) this completed.
pub async fn add_attempts(
    c: &Coordinator,
    tx: &mut Transaction<'_, Sqlite>,
    job_ids: &[i64],
    reason: &str,
) -> Result<(Vec<Attempt>, Vec<(i64, i64)>)> {
    let now = now_ms();
    let mut completed = Vec::new();
    let attempts = WORKERS
        .add_attempts(tx, job_ids, reason, c.config.max_attempts)
        .await?;
    for attempt in attempts.iter().filter(|a| a.failed) {
        let (dataset_id, shard, first, count): (i64, i64, i64, i64) = sqlx::query_as(
            "SELECT dataset_id, shard, first_trajectory, trajectories FROM jobs WHERE id = ?",
        )
        .bind(attempt.job_id)
        .fetch_one(&mut **tx)
        .await?;
        tracing::warn!(
            job_id = attempt.job_id,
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
        if crate::shard::count_down(tx, dataset_id, shard, count).await? {
            completed.push((dataset_id, shard));
        }
    }
    Ok((attempts, completed))
}

/// The failed jobs of a dataset: (shard, first trajectory, trajectories), in id order.
pub async fn failed_jobs(
    tx: &mut Transaction<'_, Sqlite>,
    dataset_id: i64,
) -> Result<Vec<(i64, i64, i64)>> {
    Ok(sqlx::query_as(
        "SELECT shard, first_trajectory, trajectories FROM jobs WHERE dataset_id = ? AND state = 'failed' ORDER BY id",
    )
    .bind(dataset_id)
    .fetch_all(&mut **tx)
    .await?)
}

/// Drops the [`JOB_FAILED`] records of `count` trajectories from `first`; how many it dropped.
pub async fn drop_job_failed(
    tx: &mut Transaction<'_, Sqlite>,
    dataset_id: i64,
    first: i64,
    count: i64,
) -> Result<u64> {
    Ok(sqlx::query(
        "DELETE FROM results WHERE dataset_id = ? AND trajectory_id >= ? AND trajectory_id < ? AND status = ?",
    )
    .bind(dataset_id)
    .bind(first)
    .bind(first + count)
    .bind(JOB_FAILED)
    .execute(&mut **tx)
    .await?
    .rows_affected())
}

/// Puts a dataset's failed jobs back in the queue with a fresh attempt budget.
pub async fn requeue_failed(tx: &mut Transaction<'_, Sqlite>, dataset_id: i64) -> Result<()> {
    sqlx::query(
        "UPDATE jobs SET state = 'queued', attempts = 0, last_error = NULL, worker_id = NULL, \
         lease_expires_at = NULL WHERE dataset_id = ? AND state = 'failed'",
    )
    .bind(dataset_id)
    .execute(&mut **tx)
    .await?;
    Ok(())
}

#[derive(Debug, serde::Serialize, utoipa::ToSchema)]
pub struct WorkerView {
    pub id: i64,
    pub host: String,
    pub threads: i64,
    pub state: String,
    pub seconds_since_last_poll: f64,
    pub trajectories_done: i64,
    /// Over the last minute.
    pub trajectories_per_second: f64,
    /// Submissions refused because a result failed validation against its job.
    pub bad_results: i64,
}

const RATE_WINDOW_MS: i64 = 60_000;

/// The worker count and one page of workers, by id.
pub async fn workers_page(
    c: &Coordinator,
    limit: i64,
    offset: i64,
) -> Result<(i64, Vec<WorkerView>)> {
    let now = now_ms();
    let total: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM workers")
        .fetch_one(&c.db.read)
        .await?;
    type Row = (i64, String, i64, String, i64, i64, i64, i64);
    let rows: Vec<Row> = sqlx::query_as(
        "SELECT w.id, w.host, w.threads, w.state, w.last_poll_at, w.trajectories_done, \
         (SELECT COUNT(*) FROM results r WHERE r.worker_id = w.id AND r.done_at > ?), w.bad_results \
         FROM workers w ORDER BY w.id LIMIT ? OFFSET ?",
    )
    .bind(now - RATE_WINDOW_MS)
    .bind(limit)
    .bind(offset)
    .fetch_all(&c.db.read)
    .await?;
    let views: Vec<WorkerView> = rows
        .into_iter()
        .map(
            |(id, host, threads, state, last_poll, done, recent, bad_results)| WorkerView {
                id,
                host,
                threads,
                state,
                seconds_since_last_poll: (now - last_poll).max(0) as f64 / 1000.0,
                trajectories_done: done,
                trajectories_per_second: recent as f64 * 1000.0 / RATE_WINDOW_MS as f64,
                bad_results,
            },
        )
        .collect();
    Ok((total, views))
}

/// The solver queue's state machine against a temporary SQLite, without the servers: lease,
/// failure and attempts, expiry, a lost worker, and idempotent completion.
#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use crate::dataset;
    use crate::spec::DatasetSpec;
    use std::sync::Arc;
    use std::time::Duration;

    async fn coordinator(dir: &std::path::Path, lease_timeout: Duration) -> Arc<Coordinator> {
        Coordinator::open(Config {
            data_dir: dir.to_owned(),
            http_addr: "127.0.0.1:0".parse().unwrap(),
            grpc_addr: "127.0.0.1:0".parse().unwrap(),
            token: None,
            auth_reads: false,
            lease_timeout,
            worker_timeout: Duration::from_millis(300),
            poll_interval: Duration::from_millis(100),
            max_attempts: 2,
            max_trajectories: 1000,
            reserve_bytes: 0,
        })
        .await
        .unwrap()
    }

    /// A QOC dataset of `m` trajectories, one per job, `m` per shard.
    async fn dataset(c: &Coordinator, m: u64) -> i64 {
        let body = format!(
            r#"{{"objective":"qoc","trajectories":{m},"nodes":10,"seed":3,"shard_size":{m},"job_size":1}}"#
        );
        let spec = crate::spec::Body::<DatasetSpec>::parse(body.as_bytes(), &1000)
            .unwrap()
            .spec;
        dataset::create(&c.db, &spec).await.unwrap()
    }

    async fn job_state(c: &Coordinator, job_id: u64) -> (String, i64) {
        sqlx::query_as("SELECT state, attempts FROM jobs WHERE id = ?")
            .bind(job_id as i64)
            .fetch_one(&c.db.read)
            .await
            .unwrap()
    }

    #[tokio::test]
    async fn a_worker_leases_one_job_per_thread_and_one_behind() {
        let dir = tempfile::tempdir().unwrap();
        let c = coordinator(dir.path(), Duration::from_secs(60)).await;
        dataset(&c, 10).await;
        let w = register(&c, "host", 2, "a").await.unwrap() as u64;
        assert_eq!(lease(&c, w, 64).await.unwrap().len(), 3);
        assert!(lease(&c, w, 64).await.unwrap().is_empty(), "no room left");
        // The same process registering again keeps its id and its leases.
        assert_eq!(register(&c, "host", 2, "a").await.unwrap() as u64, w);
        assert!(lease(&c, w, 64).await.unwrap().is_empty());
    }

    #[tokio::test]
    async fn trainers_register_through_the_same_lease_table_with_their_backend() {
        let dir = tempfile::tempdir().unwrap();
        let c = coordinator(dir.path(), Duration::from_secs(60)).await;
        let a = crate::training_queue::register(&c, "gpu", "wgpu", 4)
            .await
            .unwrap();
        let b = crate::training_queue::register(&c, "gpu", "wgpu", 4)
            .await
            .unwrap();
        assert_ne!(a, b, "a trainer without an instance registers afresh");
        let backend: String = sqlx::query_scalar("SELECT backend FROM trainers WHERE id = ?")
            .bind(a)
            .fetch_one(&c.db.read)
            .await
            .unwrap();
        assert_eq!(backend, "wgpu");
        assert!(
            crate::training_queue::lease(&c, a as u64, true)
                .await
                .unwrap()
                .is_none()
        );
    }

    #[tokio::test]
    async fn failures_use_up_attempts_and_a_stale_lease_changes_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let c = coordinator(dir.path(), Duration::from_secs(60)).await;
        let d = dataset(&c, 1).await;
        let w = register(&c, "host", 1, "").await.unwrap() as u64;
        let job = lease(&c, w, 1).await.unwrap().remove(0);
        let stale = report_failure(&c, w, job.job_id, job.lease_id + 1, "x").await;
        assert!(matches!(stale, Err(crate::Error::Conflict(_))), "{stale:?}");
        assert_eq!(job_state(&c, job.job_id).await, ("leased".into(), 0));

        let first = report_failure(&c, w, job.job_id, job.lease_id, "diverged")
            .await
            .unwrap();
        assert_eq!((first.job_failed, first.attempts), (false, 1));
        assert_eq!(job_state(&c, job.job_id).await, ("queued".into(), 1));
        let again = lease(&c, w, 1).await.unwrap().remove(0);
        assert_eq!(again.lease_id, job.lease_id + 1);
        let last = report_failure(&c, w, again.job_id, again.lease_id, "diverged")
            .await
            .unwrap();
        assert_eq!((last.job_failed, last.attempts), (true, 2));
        assert_eq!(job_state(&c, job.job_id).await, ("failed".into(), 2));
        let failed: i64 =
            sqlx::query_scalar("SELECT COUNT(*) FROM results WHERE dataset_id = ? AND status = ?")
                .bind(d)
                .bind(JOB_FAILED)
                .fetch_one(&c.db.read)
                .await
                .unwrap();
        assert_eq!(failed, 1, "the job's trajectory is recorded as job_failed");
    }

    #[tokio::test]
    async fn an_expired_lease_counts_an_attempt_and_a_lost_worker_does_not() {
        let dir = tempfile::tempdir().unwrap();
        let c = coordinator(dir.path(), Duration::from_millis(1)).await;
        dataset(&c, 2).await;
        let w = register(&c, "host", 1, "").await.unwrap() as u64;
        let jobs = lease(&c, w, 2).await.unwrap();
        tokio::time::sleep(Duration::from_millis(20)).await;
        crate::lifecycle::sweep(&c).await.unwrap();
        for job in &jobs {
            assert_eq!(job_state(&c, job.job_id).await, ("queued".into(), 1));
        }

        let dir = tempfile::tempdir().unwrap();
        let c = coordinator(dir.path(), Duration::from_secs(60)).await;
        dataset(&c, 2).await;
        let w = register(&c, "host", 1, "").await.unwrap() as u64;
        let jobs = lease(&c, w, 2).await.unwrap();
        // Past the restart grace and the worker timeout, without a poll.
        tokio::time::sleep(Duration::from_millis(700)).await;
        crate::lifecycle::sweep(&c).await.unwrap();
        for job in &jobs {
            assert_eq!(job_state(&c, job.job_id).await, ("queued".into(), 0));
        }
        let lost = lease(&c, w, 1).await;
        assert!(matches!(lost, Err(crate::Error::Conflict(_))), "{lost:?}");
    }

    #[tokio::test]
    async fn a_job_completes_once_however_often_its_results_arrive() {
        let dir = tempfile::tempdir().unwrap();
        let c = coordinator(dir.path(), Duration::from_secs(60)).await;
        let d = dataset(&c, 1).await;
        let w = register(&c, "host", 1, "").await.unwrap() as u64;
        let job = lease(&c, w, 1).await.unwrap().remove(0);
        let (posed, trajectories) = worker::fleet::resolve(&job).unwrap();
        let t = &trajectories[0];
        let solution = worker::fleet::solve(&posed, &t.x0, &t.goal);
        let request = v1::SubmitRequest {
            worker_id: w,
            job_id: job.job_id,
            lease_id: job.lease_id,
            results: vec![worker::fleet::to_result(
                job.initial_states[0].trajectory_id,
                &solution,
            )],
        };
        assert!(!c.ingest.submit(request.clone()).await.unwrap(), "recorded");
        assert!(c.ingest.submit(request).await.unwrap(), "a duplicate");
        assert_eq!(job_state(&c, job.job_id).await.0, "done");
        let (converged, failed): (i64, i64) =
            sqlx::query_as("SELECT converged, failed FROM datasets WHERE id = ?")
                .bind(d)
                .fetch_one(&c.db.read)
                .await
                .unwrap();
        assert_eq!(converged + failed, 1, "counted once");
    }

    /// The column names and key-value metadata of a sealed shard file.
    fn layout_of(
        path: &std::path::Path,
    ) -> (Vec<String>, std::collections::HashMap<String, String>) {
        use parquet::file::reader::{FileReader, SerializedFileReader};
        let file = std::fs::File::open(path).unwrap();
        let reader = SerializedFileReader::new(file).unwrap();
        let meta = reader.metadata().file_metadata();
        let columns = meta
            .schema_descr()
            .columns()
            .iter()
            .map(|c| c.name().to_owned())
            .collect();
        let kv = meta
            .key_value_metadata()
            .into_iter()
            .flatten()
            .filter_map(|kv| Some((kv.key.clone(), kv.value.clone()?)))
            .collect();
        (columns, kv)
    }

    /// A cart-pole dataset through lease, solve, submission and sealing: the jobs carry each
    /// task's goal and no target, a grid of the wrong length is refused naming the trajectory
    /// and field, and the shards have the cart-pole's columns, goals and metadata.
    #[tokio::test]
    async fn a_cartpole_dataset_is_sealed_with_its_own_columns_goals_and_metadata() {
        use arrow_array::cast::AsArray;
        use arrow_array::types::Float64Type;
        let dir = tempfile::tempdir().unwrap();
        let c = coordinator(dir.path(), Duration::from_secs(60)).await;
        let body = r#"{"problem":"cartpole","objective":"energy-time","trajectories":3,"nodes":12,"seed":7,"job_size":1}"#;
        let spec = crate::spec::Body::<DatasetSpec>::parse(body.as_bytes(), &1000)
            .unwrap()
            .spec;
        let d = dataset::create(&c.db, &spec).await.unwrap();
        let w = register(&c, "host", 3, "").await.unwrap() as u64;
        let jobs = lease(&c, w, 3).await.unwrap();
        let tasks = worker::problem::by_name("cartpole")
            .unwrap()
            .spec()
            .sample_tasks(7, 3);
        let mut converged = 0;
        for job in &jobs {
            assert_eq!(
                (job.problem.as_str(), job.objective.as_str()),
                ("cartpole", "energy-time")
            );
            assert!(job.target.is_empty());
            let s = &job.initial_states[0];
            let task = &tasks[s.trajectory_id as usize];
            assert_eq!((&s.x0, &s.goal), (&task.x0, &task.goal));
            let (posed, trajectories) = worker::fleet::resolve(job).unwrap();
            let t = &trajectories[0];
            let result =
                worker::fleet::to_result(t.id, &worker::fleet::solve(&posed, &t.x0, &t.goal));
            let request = |result: v1::TrajectoryResult| v1::SubmitRequest {
                worker_id: w,
                job_id: job.job_id,
                lease_id: job.lease_id,
                results: vec![result],
            };
            if result.status == v1::SolveStatus::Converged as i32 {
                converged += 1;
                let mut short = result.clone();
                short.x.pop();
                match c.ingest.submit(request(short)).await {
                    Err(crate::Error::Invalid { field, reason }) => {
                        assert_eq!(field, "results.x");
                        assert!(reason.contains(&format!("trajectory {}", t.id)), "{reason}");
                    }
                    other => panic!("a short grid: {other:?}"),
                }
            }
            assert!(!c.ingest.submit(request(result)).await.unwrap());
        }
        let sealed = async {
            while crate::shard::list(&c, d).await.unwrap().is_empty() {
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        };
        tokio::time::timeout(Duration::from_secs(20), sealed)
            .await
            .unwrap();
        assert!(converged > 0, "a grid was checked and stored");
        let names = ["x", "x_dot", "theta", "theta_dot"];
        let goals: Vec<String> = names.iter().map(|n| format!("goal_{n}")).collect();
        let metadata = [
            ("problem", "cartpole"),
            ("objective", "energy-time"),
            ("nodes", "12"),
        ];
        let (columns, kv) = layout_of(&crate::paths::shard(dir.path(), d, 0, "points"));
        let mut expected: Vec<String> = [
            "trajectory_id",
            "point",
            "t",
            "x",
            "x_dot",
            "theta",
            "theta_dot",
            "force",
        ]
        .map(String::from)
        .to_vec();
        expected.extend(goals.clone());
        assert_eq!(columns, expected);
        for (k, v) in metadata {
            assert_eq!(kv.get(k).map(String::as_str), Some(v), "{k}");
        }
        let path = crate::paths::shard(dir.path(), d, 0, "trajectories");
        let (columns, kv) = layout_of(&path);
        let mut expected = vec!["trajectory_id".to_owned()];
        expected.extend(names.iter().map(|n| format!("x0_{n}")));
        expected.extend(goals.clone());
        expected.extend(
            [
                "status",
                "cost",
                "final_time",
                "iterations",
                "attempts",
                "solve_ms",
            ]
            .map(String::from),
        );
        assert_eq!(columns, expected);
        for (k, v) in metadata {
            assert_eq!(kv.get(k).map(String::as_str), Some(v), "{k}");
        }
        let file = std::fs::File::open(&path).unwrap();
        let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
            .unwrap()
            .build()
            .unwrap();
        for batch in reader {
            let batch = batch.unwrap();
            for (k, goal) in goals.iter().enumerate() {
                let values = batch
                    .column_by_name(goal)
                    .unwrap()
                    .as_primitive::<Float64Type>();
                let drawn: Vec<f64> = tasks.iter().map(|t| t.goal[k]).collect();
                assert_eq!(values.values().to_vec(), drawn, "{goal}");
            }
        }
    }
}
