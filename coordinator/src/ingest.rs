//! Result submission with group commit: handlers validate nothing stateful themselves but
//! queue each submission to one writer task, which takes everything waiting, appends the
//! grids to the shards' staging files, fsyncs them once, and records the lot in a single
//! transaction. Throughput then grows with load instead of paying an fsync and a commit
//! per submission.

use crate::shard::{self, StagingFiles};
use crate::spec::DatasetSpec;
use crate::store::{StoredTask, now_ms, value_rows};
use crate::{Coordinator, Error, Result};
use fleet_proto::v1::{self, SolveStatus};
use sqlx::AssertSqlSafe;
use sqlx::{Sqlite, Transaction};
use std::collections::{BTreeMap, HashMap, HashSet};
use std::sync::Arc;
use tokio::sync::{mpsc, oneshot};
use worker::problem::{ObjectiveSpec, Problem};
use worker::validation::{self, Claim, Tolerances};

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
    /// The lease the submission named, the job's latest when it was checked.
    lease_id: i64,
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

/// What a dataset's jobs pose, resolved once per submission: the problem, the objective,
/// K and the fixed target (`None` where each task has its goal).
struct Posed {
    problem: &'static dyn Problem,
    objective: &'static ObjectiveSpec,
    nodes: usize,
    target: Option<Vec<f64>>,
}

impl Posed {
    fn of(spec: &DatasetSpec) -> Result<Self> {
        Ok(Self {
            problem: spec.problem()?,
            objective: spec.objective()?,
            nodes: spec.nodes as usize,
            target: spec.target()?,
        })
    }
}

/// Checks a submission against its job: one result per task, and for converged
/// trajectories a grid that solves the job's problem (see [`worker::validation`]). A
/// non-converged result carries no grid, and its cost is NaN whatever it says, as the
/// shards' contract has it. Nothing is stored for a submission that fails.
fn validate(
    posed: &Posed,
    first: i64,
    tasks: &[StoredTask],
    results: &[v1::TrajectoryResult],
) -> Result<Vec<Accepted>> {
    let count = tasks.len() as i64;
    if results.len() as i64 != count {
        return Err(Error::invalid(
            "results",
            format!(
                "the job has {count} trajectories, got {} results",
                results.len()
            ),
        ));
    }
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
        let (cost, final_time, grid) = if converged {
            check_solution(posed, &tasks[(id - first) as usize], r)?;
            let (nx, nu) = (posed.problem.nx(), posed.problem.nu());
            (
                r.cost,
                r.final_time,
                Some(shard::encode_grid(&r.t, &r.x, &r.u, nx, nu)),
            )
        } else {
            if !(r.t.is_empty() && r.x.is_empty() && r.u.is_empty()) {
                return Err(Error::invalid(
                    "results.t",
                    "only converged trajectories carry a grid",
                ));
            }
            // The last iterate's T, when it is one; a non-finite T becomes NaN like the cost.
            let final_time = if r.final_time.is_finite() && r.final_time >= 0.0 {
                r.final_time
            } else {
                f64::NAN
            };
            (f64::NAN, final_time, None)
        };
        accepted.push(Accepted {
            trajectory_id: id,
            status: status_name(status),
            converged,
            cost,
            final_time,
            iterations: r.iterations.into(),
            attempts: r.attempts.into(),
            solve_ms: r.solve_ms,
            grid,
        });
    }
    accepted.sort_by_key(|a| a.trajectory_id);
    Ok(accepted)
}

/// The request field each check of [`worker::validation`] reads.
fn checked_field(check: &str) -> &'static str {
    match check {
        "time_grid" => "results.t",
        "final_time" => "results.final_time",
        "cost" => "results.cost",
        "bounds" | "defects" => "results.u",
        _ => "results.x",
    }
}

/// The lengths of a converged grid, before anything reads it: 2K−1 values of t, and per
/// point the problem's nx states in x and nu controls in u.
fn check_lengths(posed: &Posed, r: &v1::TrajectoryResult) -> Result<()> {
    let points = 2 * posed.nodes - 1;
    let (nx, nu) = (posed.problem.nx(), posed.problem.nu());
    for (field, values, width) in [("t", &r.t, 1), ("x", &r.x, nx), ("u", &r.u, nu)] {
        if values.len() != points * width {
            return Err(Error::invalid(
                format!("results.{field}"),
                format!(
                    "trajectory {} has {} values of {field}, but {} has {points} points × {width}",
                    r.trajectory_id,
                    values.len(),
                    posed.problem.name()
                ),
            ));
        }
    }
    Ok(())
}

/// A converged trajectory must solve its job's problem: checked with the worker library's
/// own transcription, so the coordinator and the solver agree on what a solution is.
fn check_solution(posed: &Posed, task: &StoredTask, r: &v1::TrajectoryResult) -> Result<()> {
    check_lengths(posed, r)?;
    let goal = match (&posed.target, &task.goal) {
        (Some(target), _) => target.as_slice(),
        (None, Some(goal)) => goal.as_slice(),
        (None, None) => {
            return Err(Error::Internal(format!(
                "trajectory {} of a problem with sampled goals has no stored goal",
                task.id
            )));
        }
    };
    let job = validation::Job {
        problem: posed.problem,
        objective: posed.objective,
        nodes: posed.nodes,
        x0: &task.x0,
        goal,
    };
    let claim = Claim {
        t: &r.t,
        x: &r.x,
        u: &r.u,
        final_time: r.final_time,
        cost: Some(r.cost),
    };
    validation::check(&job, &claim, &Tolerances::default()).map_err(|e| match e {
        worker::WorkerError::Invalid { field, reason } => Error::invalid(
            checked_field(&field),
            format!(
                "trajectory {} fails the {field} check: {reason}",
                r.trajectory_id
            ),
        ),
        other => Error::Internal(other.to_string()),
    })
}

/// Only the worker that a job's latest lease went to may submit for it, naming that lease:
/// while it holds the lease, or late, after the lease expired or was handed back, as long as
/// nobody has leased the job since. Results are a pure function of the job, so a late one is
/// as good as a fresh one; anything else (another worker's job, an old or made-up lease, a job
/// never leased) is refused.
fn check_lease(
    job_id: i64,
    request: &v1::SubmitRequest,
    latest: i64,
    leased_to: Option<i64>,
) -> Result<()> {
    let worker_id = i64::try_from(request.worker_id).ok();
    if request.lease_id == latest as u64 && leased_to.is_some() && leased_to == worker_id {
        return Ok(());
    }
    Err(Error::Conflict(format!(
        "lease {} of job {job_id} does not belong to worker {}: the job's latest lease is {latest}{}; \
         only its holder may submit",
        request.lease_id,
        request.worker_id,
        leased_to.map_or(String::new(), |w| format!(", leased to worker {w}"))
    )))
}

/// Looks the submission's job up, checks the lease and validates the results; `None` for a
/// job already finished (the submission is a duplicate).
async fn check(
    c: &Coordinator,
    request: &v1::SubmitRequest,
    in_batch: &HashSet<i64>,
) -> Result<Option<Job>> {
    let job_id = i64::try_from(request.job_id)
        .map_err(|_| Error::NotFound(format!("job {}", request.job_id)))?;
    type Row = (i64, i64, i64, i64, String, i64, Option<i64>);
    let job: Option<Row> = sqlx::query_as(
        "SELECT dataset_id, shard, first_trajectory, trajectories, state, lease_id, leased_to \
         FROM jobs WHERE id = ?",
    )
    .bind(job_id)
    .fetch_optional(&c.db.read)
    .await?;
    let Some((dataset_id, shard, first, count, state, latest, leased_to)) = job else {
        return Err(Error::NotFound(format!("job {job_id}")));
    };
    check_lease(job_id, request, latest, leased_to)?;
    if !matches!(state.as_str(), "queued" | "leased") || in_batch.contains(&job_id) {
        return Ok(None);
    }
    let posed = Posed::of(&*c.spec(dataset_id).await?)?;
    let tasks = crate::store::tasks(&c.db.read, dataset_id, first, count).await?;
    let results = validate(&posed, first, &tasks, &request.results)?;
    Ok(Some(Job {
        id: job_id,
        lease_id: latest,
        dataset_id,
        shard,
        // check_lease made sure this is the worker of the lease.
        worker_id: leased_to.unwrap_or_default(),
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
            // Each submitter hears why, and that it should keep its results and retry.
            (_, Err(e)) if e.is_storage_full() => Err(c.storage.refusal()),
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
    let mut bad: BTreeMap<u64, i64> = BTreeMap::new();
    for request in requests {
        match check(c, request, &in_batch).await {
            Ok(Some(mut job)) => {
                in_batch.insert(job.id);
                job.outcome = outcomes.len();
                jobs.push(job);
                outcomes.push(None);
            }
            Ok(None) => outcomes.push(Some(Ok(true))),
            Err(e) => {
                // Invalid results only come after the lease check, so from the lease's holder.
                if matches!(e, Error::Invalid { .. }) {
                    tracing::warn!(
                        worker_id = request.worker_id,
                        job_id = request.job_id,
                        error = %e,
                        "results refused"
                    );
                    *bad.entry(request.worker_id).or_default() += 1;
                }
                outcomes.push(Some(Err(e)));
            }
        }
    }
    if let Err(e) = count_bad_results(c, &bad).await {
        return Err((staging, e));
    }
    if jobs.is_empty() {
        return Ok((staging, Vec::new()));
    }
    // Below the reserve nothing is staged: the workers keep their results and retry.
    if let Err(e) = c.storage.check() {
        c.storage.count_refused(jobs.len());
        return Err((staging, e));
    }
    let submitted = jobs.len();
    let short_of_space = |e: Error| {
        if e.is_storage_full() {
            tracing::error!(error = %e, "a write found the data directory full; results are refused until space is freed");
            c.storage.note_full(&e);
            c.storage.count_refused(submitted);
            c.storage.refusal()
        } else {
            e
        }
    };
    let data_dir = c.config.data_dir.clone();
    let staged = tokio::task::spawn_blocking(move || {
        let mut staging = staging;
        let result = stage(&data_dir, &mut staging, &mut jobs).map(|()| jobs);
        (staging, result)
    })
    .await;
    let (mut staging, jobs) = match staged {
        Ok((staging, Ok(jobs))) => (staging, jobs),
        Ok((mut staging, Err(e))) => {
            staging.rollback();
            return Err((staging, short_of_space(e)));
        }
        Err(e) => {
            return Err((
                StagingFiles::default(),
                Error::Internal(format!("staging task: {e}")),
            ));
        }
    };
    let recorded = async {
        let mut tx = c.db.write.begin().await?;
        let jobs = still_open(&mut tx, jobs, outcomes).await?;
        let completed = store(&mut tx, &jobs).await?;
        Ok::<_, Error>((tx, completed))
    }
    .await;
    let (tx, completed) = match recorded {
        Ok(recorded) => recorded,
        // Nothing points at the batch's bytes: the transaction rolls back as it drops.
        Err(e) => {
            staging.rollback();
            return Err((staging, short_of_space(e)));
        }
    };
    // A failed commit is not known to have rolled back everywhere, so the bytes stay
    // (unreferenced at worst).
    staging.settle();
    match tx.commit().await {
        Ok(()) => {
            for &(dataset_id, shard) in &completed {
                staging.close(dataset_id, shard);
            }
            Ok((staging, completed))
        }
        Err(e) => Err((staging, short_of_space(e.into()))),
    }
}

/// Submissions refused as invalid, per worker, for the fleet views and `/metrics`.
async fn count_bad_results(c: &Coordinator, bad: &BTreeMap<u64, i64>) -> Result<()> {
    for (&worker_id, &n) in bad {
        sqlx::query("UPDATE workers SET bad_results = bad_results + ? WHERE id = ?")
            .bind(n)
            .bind(worker_id as i64)
            .execute(&c.db.write)
            .await?;
    }
    Ok(())
}

/// Drops the jobs that finished, failed or were cancelled since they were checked (their
/// submissions become duplicates) and those leased again meanwhile (refused, as for any
/// lease that is no longer the latest); their staged bytes are never referenced.
async fn still_open(
    tx: &mut Transaction<'_, Sqlite>,
    jobs: Vec<Job>,
    outcomes: &mut [Option<Result<bool>>],
) -> Result<Vec<Job>> {
    let mut open = HashMap::new();
    for chunk in jobs.chunks(500) {
        let sql = format!(
            "SELECT id, lease_id, leased_to FROM jobs WHERE state IN ('queued', 'leased') AND id IN ({})",
            vec!["?"; chunk.len()].join(", ")
        );
        let mut q = sqlx::query_as::<_, (i64, i64, Option<i64>)>(AssertSqlSafe(sql));
        for job in chunk {
            q = q.bind(job.id);
        }
        open.extend(
            q.fetch_all(&mut **tx)
                .await?
                .into_iter()
                .map(|(id, lease, to)| (id, (lease, to))),
        );
    }
    Ok(jobs
        .into_iter()
        .filter(|job| match open.get(&job.id) {
            Some(&(lease, to)) if lease == job.lease_id && to == Some(job.worker_id) => true,
            Some(&(lease, _)) => {
                outcomes[job.outcome] = Some(Err(Error::Conflict(format!(
                    "job {} was leased again (lease {lease}) while its results were checked",
                    job.id
                ))));
                false
            }
            None => {
                outcomes[job.outcome] = Some(Ok(true));
                false
            }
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
        if crate::shard::count_down(tx, dataset_id, shard, n).await? {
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
