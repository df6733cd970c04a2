//! Result submission with group commit: handlers validate nothing stateful themselves but
//! queue each submission to one writer task, which takes everything waiting, appends the
//! grids to the shards' staging files, fsyncs them once, and records the lot in a single
//! transaction. Throughput then grows with load instead of paying an fsync and a commit
//! per submission.

use crate::dataset::DatasetSpec;
use crate::db::{count_down_shard, now_ms, value_rows};
use crate::shard::{self, StagingFiles};
use crate::{Coordinator, Error, Result};
use fleet_proto::v1::{self, SolveStatus};
use sqlx::AssertSqlSafe;
use sqlx::{Sqlite, Transaction};
use std::collections::{BTreeMap, HashMap, HashSet};
use std::sync::Arc;
use tokio::sync::{mpsc, oneshot};
use worker::dynamics::{NU, NX};

/// Most submissions folded into one transaction.
const MAX_BATCH: usize = 256;

type Reply = oneshot::Sender<Result<bool>>;

#[derive(Debug, Clone)]
pub struct Ingest {
    queue: mpsc::Sender<(v1::SubmitRequest, Reply)>,
}

impl Ingest {
    pub fn channel() -> (Self, mpsc::Receiver<(v1::SubmitRequest, Reply)>) {
        let (queue, rx) = mpsc::channel(4 * MAX_BATCH);
        (Self { queue }, rx)
    }

    /// Records a job's results; `Ok(true)` means the job was already finished and nothing
    /// changed.
    pub async fn submit(&self, request: v1::SubmitRequest) -> Result<bool> {
        let (reply, answer) = oneshot::channel();
        self.queue
            .send((request, reply))
            .await
            .map_err(|_| Error::ShuttingDown)?;
        answer.await.map_err(|_| Error::ShuttingDown)?
    }
}

pub async fn run_writer(c: Arc<Coordinator>, mut rx: mpsc::Receiver<(v1::SubmitRequest, Reply)>) {
    let mut staging = StagingFiles::default();
    while let Some(first) = rx.recv().await {
        let mut batch = vec![first];
        while batch.len() < MAX_BATCH {
            match rx.try_recv() {
                Ok(next) => batch.push(next),
                Err(_) => break,
            }
        }
        staging = commit_batch(&c, staging, batch).await;
    }
}

/// One trajectory's validated summary and, when converged, its encoded grid.
struct Accepted {
    trajectory_id: i64,
    status: &'static str,
    converged: bool,
    cost: f64,
    final_time: f64,
    iterations: i64,
    attempts: i64,
    solve_ms: f64,
    grid: Option<Vec<u8>>,
}

struct Job {
    id: i64,
    dataset_id: i64,
    shard: i64,
    worker_id: i64,
    /// Index of the submission in its batch.
    outcome: usize,
    results: Vec<Accepted>,
    offsets: Vec<Option<i64>>,
}

/// Lowercase status names shared with the shards' `status` column: `converged`, ...
pub fn status_name(status: SolveStatus) -> &'static str {
    match status {
        SolveStatus::Unspecified => "unspecified",
        SolveStatus::Converged => "converged",
        SolveStatus::IterationLimit => "iteration_limit",
        SolveStatus::Infeasible => "infeasible",
        SolveStatus::QpFailure => "qp_failure",
        SolveStatus::LineSearchFailure => "line_search_failure",
    }
}

/// Checks a submission against its job: one result per initial state, and for converged
/// trajectories a complete, finite grid. Nothing is stored for a submission that fails.
fn validate(
    spec: &DatasetSpec,
    first: i64,
    count: i64,
    results: &[v1::TrajectoryResult],
) -> Result<Vec<Accepted>> {
    if results.len() as i64 != count {
        return Err(Error::invalid(
            "results",
            format!(
                "the job has {count} trajectories, got {} results",
                results.len()
            ),
        ));
    }
    let points = spec.points();
    let mut seen = HashSet::new();
    let mut accepted = Vec::with_capacity(results.len());
    for r in results {
        let id = r.trajectory_id as i64;
        if r.trajectory_id > i64::MAX as u64
            || id < first
            || id >= first + count
            || !seen.insert(id)
        {
            return Err(Error::invalid(
                "results.trajectory_id",
                format!(
                    "{} is not a trajectory of this job ({first}..{}) or appears twice",
                    r.trajectory_id,
                    first + count
                ),
            ));
        }
        let status = SolveStatus::try_from(r.status)
            .ok()
            .filter(|s| *s != SolveStatus::Unspecified)
            .ok_or_else(|| {
                Error::invalid(
                    "results.status",
                    format!("{} is not a solve status", r.status),
                )
            })?;
        if !(r.solve_ms.is_finite() && r.solve_ms >= 0.0) {
            return Err(Error::invalid(
                "results.solve_ms",
                format!("{} is not a duration", r.solve_ms),
            ));
        }
        let converged = status == SolveStatus::Converged;
        let grid = if converged {
            check_grid(r, points)?;
            Some(shard::encode_grid(&r.t, &r.x, &r.u))
        } else {
            if !(r.t.is_empty() && r.x.is_empty() && r.u.is_empty()) {
                return Err(Error::invalid(
                    "results.t",
                    "only converged trajectories carry a grid",
                ));
            }
            None
        };
        accepted.push(Accepted {
            trajectory_id: id,
            status: status_name(status),
            converged,
            cost: r.cost,
            final_time: r.final_time,
            iterations: r.iterations.into(),
            attempts: r.attempts.into(),
            solve_ms: r.solve_ms,
            grid,
        });
    }
    accepted.sort_by_key(|a| a.trajectory_id);
    Ok(accepted)
}

fn check_grid(r: &v1::TrajectoryResult, points: usize) -> Result<()> {
    for (field, values, width) in [("t", &r.t, 1), ("x", &r.x, NX), ("u", &r.u, NU)] {
        let field = format!("results.{field}");
        if values.len() != points * width {
            return Err(Error::invalid(
                field,
                format!(
                    "expected {} values ({points} points × {width}), got {}",
                    points * width,
                    values.len()
                ),
            ));
        }
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(Error::invalid(field, format!("value {i} is {}", values[i])));
        }
    }
    if r.t.windows(2).any(|w| w[1] < w[0]) {
        return Err(Error::invalid("results.t", "times must not decrease"));
    }
    if !(r.cost.is_finite() && r.final_time.is_finite() && r.final_time > 0.0) {
        return Err(Error::invalid(
            "results.final_time",
            format!(
                "a converged trajectory needs a finite cost and T > 0, got J={} T={}",
                r.cost, r.final_time
            ),
        ));
    }
    Ok(())
}

/// Looks the submission's job up and validates it; `None` for a job already finished.
async fn check(
    c: &Coordinator,
    request: &v1::SubmitRequest,
    in_batch: &HashSet<i64>,
) -> Result<Option<Job>> {
    let job_id = i64::try_from(request.job_id)
        .map_err(|_| Error::NotFound(format!("job {}", request.job_id)))?;
    let worker_id = i64::try_from(request.worker_id)
        .map_err(|_| Error::NotFound(format!("worker {}", request.worker_id)))?;
    let worker: Option<i64> = sqlx::query_scalar("SELECT id FROM workers WHERE id = ?")
        .bind(worker_id)
        .fetch_optional(&c.db.read)
        .await?;
    if worker.is_none() {
        return Err(Error::NotFound(format!("worker {worker_id}")));
    }
    let job: Option<(i64, i64, i64, i64, String)> = sqlx::query_as(
        "SELECT dataset_id, shard, first_trajectory, trajectories, state FROM jobs WHERE id = ?",
    )
    .bind(job_id)
    .fetch_optional(&c.db.read)
    .await?;
    let Some((dataset_id, shard, first, count, state)) = job else {
        return Err(Error::NotFound(format!("job {job_id}")));
    };
    // Results are a pure function of the job, so a late result from an expired or
    // released lease is as good as the current holder's: take it, unless one is stored.
    if !matches!(state.as_str(), "queued" | "leased") || in_batch.contains(&job_id) {
        return Ok(None);
    }
    let spec = c.spec(dataset_id).await?;
    let results = validate(&spec, first, count, &request.results)?;
    Ok(Some(Job {
        id: job_id,
        dataset_id,
        shard,
        worker_id,
        outcome: 0,
        results,
        offsets: Vec::new(),
    }))
}

async fn commit_batch(
    c: &Arc<Coordinator>,
    staging: StagingFiles,
    batch: Vec<(v1::SubmitRequest, Reply)>,
) -> StagingFiles {
    let (requests, replies): (Vec<_>, Vec<_>) = batch.into_iter().unzip();
    let mut outcomes: Vec<Option<Result<bool>>> = Vec::with_capacity(requests.len());
    let result = record(c, staging, &requests, &mut outcomes).await;
    let (staging, committed) = match result {
        Ok((staging, completed)) => {
            c.seal_completed(&completed);
            (staging, Ok(()))
        }
        Err((staging, e)) => (staging, Err(e)),
    };
    for (reply, outcome) in replies.into_iter().zip(outcomes) {
        let answer = match (outcome, &committed) {
            (Some(Ok(true)), _) => Ok(true),
            (Some(Err(e)), _) => Err(e),
            (_, Ok(())) => Ok(false),
            (_, Err(e)) => Err(Error::Internal(format!("results not stored: {e}"))),
        };
        // A submitter that hung up no longer needs the answer.
        let _ = reply.send(answer);
    }
    staging
}

/// Validates, stages and records a batch. `outcomes[i]` is `Some` for submissions settled
/// without being stored (duplicates, errors) and `None` for those this commit stores.
async fn record(
    c: &Arc<Coordinator>,
    staging: StagingFiles,
    requests: &[v1::SubmitRequest],
    outcomes: &mut Vec<Option<Result<bool>>>,
) -> Result<(StagingFiles, Vec<(i64, i64)>), (StagingFiles, Error)> {
    // Validation reads and the staging fsync run without the writer connection, so leases
    // proceed meanwhile; the transaction below re-checks that each job is still open.
    let mut jobs = Vec::new();
    let mut in_batch = HashSet::new();
    for request in requests {
        match check(c, request, &in_batch).await {
            Ok(Some(mut job)) => {
                in_batch.insert(job.id);
                job.outcome = outcomes.len();
                jobs.push(job);
                outcomes.push(None);
            }
            Ok(None) => outcomes.push(Some(Ok(true))),
            Err(e) => outcomes.push(Some(Err(e))),
        }
    }
    if jobs.is_empty() {
        return Ok((staging, Vec::new()));
    }
    let data_dir = c.config.data_dir.clone();
    let staged = tokio::task::spawn_blocking(move || {
        let mut staging = staging;
        let result = stage(&data_dir, &mut staging, &mut jobs).map(|()| jobs);
        (staging, result)
    })
    .await;
    let (mut staging, jobs) = match staged {
        Ok((staging, Ok(jobs))) => (staging, jobs),
        Ok((staging, Err(e))) => return Err((staging, e)),
        Err(e) => {
            return Err((
                StagingFiles::default(),
                Error::Internal(format!("staging task: {e}")),
            ));
        }
    };
    let mut tx = match c.db.write.begin().await {
        Ok(tx) => tx,
        Err(e) => return Err((staging, e.into())),
    };
    let jobs = match still_open(&mut tx, jobs, outcomes).await {
        Ok(jobs) => jobs,
        Err(e) => return Err((staging, e)),
    };
    match store(&mut tx, &jobs).await {
        Ok(completed) => match tx.commit().await {
            Ok(()) => {
                for &(dataset_id, shard) in &completed {
                    staging.close(dataset_id, shard);
                }
                Ok((staging, completed))
            }
            Err(e) => Err((staging, e.into())),
        },
        Err(e) => Err((staging, e)),
    }
}

/// Drops the jobs that finished, failed or were cancelled since they were checked; their
/// submissions become duplicates and their staged bytes are never referenced.
async fn still_open(
    tx: &mut Transaction<'_, Sqlite>,
    jobs: Vec<Job>,
    outcomes: &mut [Option<Result<bool>>],
) -> Result<Vec<Job>> {
    let mut open = HashSet::new();
    for chunk in jobs.chunks(500) {
        let sql = format!(
            "SELECT id FROM jobs WHERE state IN ('queued', 'leased') AND id IN ({})",
            vec!["?"; chunk.len()].join(", ")
        );
        let mut q = sqlx::query_scalar::<_, i64>(AssertSqlSafe(sql));
        for job in chunk {
            q = q.bind(job.id);
        }
        open.extend(q.fetch_all(&mut **tx).await?);
    }
    Ok(jobs
        .into_iter()
        .filter(|job| {
            let keep = open.contains(&job.id);
            if !keep {
                outcomes[job.outcome] = Some(Ok(true));
            }
            keep
        })
        .collect())
}

/// Appends every converged grid to its shard's staging file and fsyncs them, before the
/// commit that points at them: a crash in between leaves only unreferenced bytes.
fn stage(data_dir: &std::path::Path, staging: &mut StagingFiles, jobs: &mut [Job]) -> Result<()> {
    for job in jobs.iter_mut() {
        job.offsets = job
            .results
            .iter()
            .map(|r| {
                r.grid
                    .as_ref()
                    .map(|grid| staging.append(data_dir, job.dataset_id, job.shard, grid))
                    .transpose()
            })
            .collect::<Result<_>>()?;
    }
    staging.sync()
}

/// Records the staged jobs; returns the shards this completed.
async fn store(tx: &mut Transaction<'_, Sqlite>, jobs: &[Job]) -> Result<Vec<(i64, i64)>> {
    let now = now_ms();
    let rows: Vec<(&Job, &Accepted, Option<i64>)> = jobs
        .iter()
        .flat_map(|j| {
            j.results
                .iter()
                .zip(&j.offsets)
                .map(move |(r, o)| (j, r, *o))
        })
        .collect();
    for chunk in rows.chunks(500) {
        let sql = format!(
            "INSERT INTO results (dataset_id, trajectory_id, status, cost, final_time, iterations, attempts, solve_ms, \
             worker_id, done_at, staging_offset) VALUES {}",
            value_rows(chunk.len(), 11)
        );
        let mut q = sqlx::query(AssertSqlSafe(sql));
        for (job, r, offset) in chunk {
            // SQLite stores NaN as NULL; the shard writer turns NULL back into NaN.
            q = q
                .bind(job.dataset_id)
                .bind(r.trajectory_id)
                .bind(r.status)
                .bind(r.cost)
                .bind(r.final_time)
                .bind(r.iterations)
                .bind(r.attempts)
                .bind(r.solve_ms)
                .bind(job.worker_id)
                .bind(now)
                .bind(*offset);
        }
        q.execute(&mut **tx).await?;
    }
    for chunk in jobs.chunks(500) {
        let sql = format!(
            "UPDATE jobs SET state = 'done', lease_expires_at = NULL WHERE id IN ({})",
            vec!["?"; chunk.len()].join(", ")
        );
        let mut q = sqlx::query(AssertSqlSafe(sql));
        for job in chunk {
            q = q.bind(job.id);
        }
        q.execute(&mut **tx).await?;
    }
    let mut per_shard: BTreeMap<(i64, i64), i64> = BTreeMap::new();
    let mut per_dataset: BTreeMap<i64, (i64, i64)> = BTreeMap::new();
    let mut per_worker: HashMap<i64, i64> = HashMap::new();
    for job in jobs {
        let n = job.results.len() as i64;
        let converged = job.results.iter().filter(|r| r.converged).count() as i64;
        *per_shard.entry((job.dataset_id, job.shard)).or_default() += n;
        let d = per_dataset.entry(job.dataset_id).or_default();
        d.0 += converged;
        d.1 += n - converged;
        *per_worker.entry(job.worker_id).or_default() += n;
    }
    let mut completed = Vec::new();
    for ((dataset_id, shard), n) in per_shard {
        if count_down_shard(tx, dataset_id, shard, n).await? {
            completed.push((dataset_id, shard));
        }
    }
    for (dataset_id, (converged, failed)) in per_dataset {
        sqlx::query(
            "UPDATE datasets SET converged = converged + ?, failed = failed + ?, first_done_at = COALESCE(first_done_at, ?) \
             WHERE id = ?",
        )
        .bind(converged)
        .bind(failed)
        .bind(now)
        .bind(dataset_id)
        .execute(&mut **tx)
        .await?;
    }
    for (worker_id, n) in per_worker {
        sqlx::query("UPDATE workers SET trajectories_done = trajectories_done + ? WHERE id = ?")
            .bind(n)
            .bind(worker_id)
            .execute(&mut **tx)
            .await?;
    }
    Ok(completed)
}
