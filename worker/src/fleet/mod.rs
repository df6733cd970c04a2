//! Fleet mode: `worker --coordinator http://HOST:PORT [--threads N] [--token-file F]`.
//!
//! The worker keeps no state of its own. It registers, then polls the coordinator for
//! jobs (each poll is also its heartbeat), solves their trajectories on N solver threads
//! (one trajectory per thread, off the async runtime), and submits each job when all its
//! trajectories are solved. While the coordinator is away it retries with backoff and
//! keeps solved jobs to submit later; on SIGTERM or ctrl-c it submits what is finished,
//! hands the rest back and exits.

pub mod models;

use crate::WorkerError;
use crate::ocp::{self, OcpSettings, SolveStatus, TaskSolution};
use crate::policy::WarmStart;
use crate::problem::{self, ObjectiveSpec, Problem};
use clap::Args;
use fleet_proto::v1::{
    self, FailureReport, JobLease, LeaseRequest, RegisterRequest, ReleaseRequest, SubmitRequest,
};
use fleet_proto::{Backoff, FleetClient, PROTOCOL_VERSION};
use std::collections::HashMap;
use std::panic::AssertUnwindSafe;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, mpsc as std_mpsc};
use std::time::Duration;
use tokio::sync::{mpsc, watch};
use tonic::Code;

#[derive(Debug, Clone, Args)]
pub struct FleetArgs {
    /// The coordinator's gRPC URL, e.g. http://coordinator:50051.
    #[arg(long, env = "WORKER_COORDINATOR")]
    pub coordinator: String,
    /// Solver threads; by default one per available core.
    #[arg(long, env = "WORKER_THREADS")]
    pub threads: Option<usize>,
    /// File holding the fleet's shared token.
    #[arg(long, env = "WORKER_TOKEN_FILE")]
    pub token_file: Option<PathBuf>,
    /// Name reported to the coordinator; by default this machine's host name.
    #[arg(long, env = "WORKER_HOST")]
    pub host: Option<String>,
    /// Where the models that jobs are warm-started from are kept, one directory per model
    /// (checked against the job's digests before each first use).
    #[arg(long, env = "WORKER_MODEL_CACHE", default_value = "./worker-models")]
    pub model_cache: PathBuf,
}

fn invalid(field: &str, reason: impl std::fmt::Display) -> WorkerError {
    WorkerError::invalid(field, reason.to_string())
}

/// Runs the worker until SIGTERM or ctrl-c.
pub fn run(args: FleetArgs) -> Result<(), WorkerError> {
    run_until(args, None)
}

/// Runs the worker until `stop` turns true, or, with `None`, until SIGTERM or ctrl-c. A host
/// process that runs the worker among other things (`standalone`) passes its own
/// flag, so that it decides when the worker leaves: before the coordinator it talks to stops.
pub fn run_until(args: FleetArgs, stop: Option<watch::Receiver<bool>>) -> Result<(), WorkerError> {
    let threads = match args.threads {
        Some(0) => return Err(invalid("threads", "must be at least 1")),
        Some(n) => n,
        None => std::thread::available_parallelism().map_or(1, |n| n.get()),
    };
    let (endpoint, bearer) = fleet_proto::connection(&args.coordinator, args.token_file.as_deref())
        .map_err(|e| match e {
            fleet_proto::ConnectError::TokenFile(path, cause) => {
                WorkerError::io(path.display().to_string(), cause)
            }
            fleet_proto::ConnectError::Invalid(field, reason) => invalid(field, reason),
        })?;
    // HTTP/2 pings find a connection whose path went dead (a partition: no reset ever comes)
    // within KEEP_ALIVE twice over, failing the calls on it instead of leaving them to the
    // minute-long call timeout; the channel then connects afresh.
    let endpoint = endpoint
        .timeout(Duration::from_secs(60))
        .http2_keep_alive_interval(KEEP_ALIVE)
        .keep_alive_timeout(KEEP_ALIVE)
        .keep_alive_while_idle(true);
    let host = args.host.unwrap_or_else(fleet_proto::host_name);
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .map_err(|e| WorkerError::io("tokio runtime", e))?;
    let result = runtime.block_on(async move {
        // Lazily connected: the channel reconnects by itself whenever a call finds it down.
        let channel = endpoint.connect_lazy();
        let client = fleet_proto::client(channel.clone(), bearer.clone());
        let models = models::ModelStore::new(
            fleet_proto::training_client(channel, bearer),
            args.model_cache,
        );
        let stop = stop.unwrap_or_else(fleet_proto::shutdown_flag);
        Worker::new(client, models, host, threads, stop).run().await
    });
    // Solver threads are plain threads and stop by themselves; nothing on the runtime is
    // worth waiting for once the worker has left.
    runtime.shutdown_background();
    result
}

/// How often an idle connection to the coordinator is pinged, and how long a ping may go
/// unanswered before the connection counts as dead.
const KEEP_ALIVE: Duration = Duration::from_secs(5);

/// How long each goodbye call (submitting what is finished, handing back the rest) may take
/// at shutdown: a coordinator that is gone or hung must not keep the worker from exiting.
/// What is not handed back is leased again once it expires.
pub const LEAVE_TIMEOUT: Duration = Duration::from_secs(5);

/// One trajectory for a solver thread.
struct Task {
    job_id: u64,
    slot: usize,
    trajectory_id: u64,
    posed: Posed,
    x0: Vec<f64>,
    goal: Vec<f64>,
}

/// What a job asks to be solved, resolved against this worker's registry.
#[derive(Clone)]
pub struct Posed {
    pub problem: &'static dyn Problem,
    pub objective: &'static ObjectiveSpec,
    pub nodes: usize,
    /// The policy whose rollout starts each NLP, where the job names one.
    pub policy: Option<Arc<WarmStart>>,
}

/// One trajectory of a job: its id, x0 and goal, each the problem's nx states.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    pub id: u64,
    pub x0: Vec<f64>,
    pub goal: Vec<f64>,
}

/// Resolves a job's problem and objective by name and checks its dimensions: each initial
/// state's x0 has nx values, and its goal is its own `goal` where the problem's goals are
/// sampled, or the job's `target` where it has a fixed target (never both). The error names
/// the field; an unknown problem or objective lists the known names.
pub fn resolve(job: &v1::Job) -> Result<(Posed, Vec<Trajectory>), WorkerError> {
    let problem = problem::by_name(&job.problem)?;
    let objective = problem.spec().objective(&job.objective)?;
    let nx = problem.nx();
    let sampled = matches!(problem.spec().goal, problem::Goal::Sampled { .. });
    let dimension = |field: String, values: &[f64]| {
        if values.len() == nx {
            Ok(())
        } else {
            Err(invalid(
                &field,
                format!(
                    "{} values, but problem {} has {nx} states",
                    values.len(),
                    problem.name()
                ),
            ))
        }
    };
    if sampled && !job.target.is_empty() {
        return Err(invalid(
            "target",
            format!(
                "problem {}'s goals are sampled per trajectory; a job carries no target",
                problem.name()
            ),
        ));
    }
    if !sampled {
        dimension("target".to_owned(), &job.target)?;
    }
    let trajectories = job
        .initial_states
        .iter()
        .map(|s| {
            let id = s.trajectory_id;
            dimension(format!("initial_states[{id}].x0"), &s.x0)?;
            let goal = if sampled {
                dimension(format!("initial_states[{id}].goal"), &s.goal)?;
                s.goal.clone()
            } else if s.goal.is_empty() {
                job.target.clone()
            } else {
                return Err(invalid(
                    &format!("initial_states[{id}].goal"),
                    format!("problem {} has a fixed target", problem.name()),
                ));
            };
            Ok(Trajectory {
                id,
                x0: s.x0.clone(),
                goal,
            })
        })
        .collect::<Result<_, WorkerError>>()?;
    let posed = Posed {
        problem,
        objective,
        nodes: job.nodes as usize,
        policy: None,
    };
    Ok((posed, trajectories))
}

/// Solves one trajectory of a job as every worker does: the default settings at the job's K,
/// from the job's policy where it names one ([`ocp::solve_task_from`]).
pub fn solve(posed: &Posed, x0: &[f64], goal: &[f64]) -> TaskSolution {
    let settings = OcpSettings {
        nodes: posed.nodes,
        ..OcpSettings::default()
    };
    ocp::solve_task_from(
        posed.policy.as_deref(),
        posed.problem,
        posed.objective,
        x0,
        goal,
        posed.nodes,
        &settings,
    )
}

struct Solved {
    job_id: u64,
    slot: usize,
    result: Result<v1::TrajectoryResult, String>,
}

/// A leased job being solved.
struct InFlight {
    job: v1::Job,
    results: Vec<Option<v1::TrajectoryResult>>,
}

/// A finished job waiting to be sent.
#[derive(Clone)]
enum Outgoing {
    Results(SubmitRequest),
    Failure {
        job_id: u64,
        lease_id: u64,
        reason: String,
    },
}

/// Why a session with the coordinator ended.
enum End {
    Shutdown,
    /// The coordinator is unreachable or forgot us: register again after a pause.
    Reconnect(String),
}

struct Worker {
    client: FleetClient,
    /// The policies jobs are warm-started from, fetched once per model.
    models: models::ModelStore,
    host: String,
    /// Sent with every registration, so the coordinator gives this process its id back.
    instance: String,
    threads: usize,
    worker_id: u64,
    tasks: std_mpsc::Sender<Task>,
    solved: mpsc::UnboundedReceiver<Solved>,
    /// Tells solver threads to skip queued trajectories: they are handed back instead.
    abandon: Arc<AtomicBool>,
    in_flight: HashMap<u64, InFlight>,
    /// Finished jobs whose submission has not gone through yet.
    unsent: Vec<Outgoing>,
    /// While the coordinator refuses results for want of space (`RESOURCE_EXHAUSTED`), the
    /// next try at handing them in; no new work is asked for meanwhile.
    deferred_until: Option<tokio::time::Instant>,
    storage_backoff: Backoff,
    stop: watch::Receiver<bool>,
}

impl Worker {
    fn new(
        client: FleetClient,
        models: models::ModelStore,
        host: String,
        threads: usize,
        stop: watch::Receiver<bool>,
    ) -> Self {
        let (tasks, task_rx) = std_mpsc::channel::<Task>();
        let (solved_tx, solved) = mpsc::unbounded_channel();
        let abandon = Arc::new(AtomicBool::new(false));
        let task_rx = Arc::new(Mutex::new(task_rx));
        for _ in 0..threads {
            let (task_rx, solved_tx, abandon) =
                (task_rx.clone(), solved_tx.clone(), abandon.clone());
            std::thread::spawn(move || solver_thread(&task_rx, &solved_tx, &abandon));
        }
        Self {
            client,
            models,
            host,
            instance: fleet_proto::instance_id(),
            threads,
            worker_id: 0,
            tasks,
            solved,
            abandon,
            in_flight: HashMap::new(),
            unsent: Vec::new(),
            deferred_until: None,
            storage_backoff: Backoff::default(),
            stop,
        }
    }

    async fn run(mut self) -> Result<(), WorkerError> {
        let mut backoff = Backoff::default();
        loop {
            // A stop cuts a call in progress short: a coordinator that hangs must not keep the
            // worker from leaving (leave() bounds its own calls).
            let mut stop = self.stop.clone();
            let end = tokio::select! {
                end = self.session(&mut backoff) => end?,
                _ = stop.wait_for(|s| *s) => End::Shutdown,
            };
            match end {
                End::Shutdown => return self.leave().await,
                End::Reconnect(why) => {
                    let delay = backoff.next_delay();
                    tracing::warn!(
                        reason = why,
                        retry_in_ms = delay.as_millis() as u64,
                        "coordinator unavailable"
                    );
                    let mut stop = self.stop.clone();
                    tokio::select! {
                        _ = tokio::time::sleep(delay) => {}
                        _ = stop.wait_for(|s| *s) => return self.leave().await,
                    }
                }
            }
        }
    }

    /// Registers and works until shutdown or until the coordinator is lost.
    async fn session(&mut self, backoff: &mut Backoff) -> Result<End, WorkerError> {
        let registered = self
            .client
            .register(RegisterRequest {
                version: Some(v1::Version {
                    protocol: PROTOCOL_VERSION,
                }),
                host: self.host.clone(),
                threads: self.threads as u32,
                instance: self.instance.clone(),
            })
            .await;
        let reply = match registered {
            Ok(r) => r.into_inner(),
            Err(status) => return classify(status),
        };
        backoff.reset();
        self.worker_id = reply.worker_id;
        tracing::info!(
            worker_id = self.worker_id,
            threads = self.threads,
            "registered with the coordinator"
        );
        let mut poll_interval = Duration::from_millis(reply.poll_interval_ms.max(1).into());
        if let Err(end) = self.flush_unsent().await {
            return end;
        }
        let mut tick = tokio::time::interval(poll_interval);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let mut stop = self.stop.clone();
        loop {
            tokio::select! {
                _ = stop.wait_for(|s| *s) => return Ok(End::Shutdown),
                Some(solved) = self.solved.recv() => {
                    if let Some(outgoing) = self.record(solved) {
                        self.unsent.push(outgoing);
                        if let Err(end) = self.flush_unsent().await {
                            return end;
                        }
                        // A job finished, so there is room: ask for more right away.
                        if let Err(end) = self.poll(&mut poll_interval).await {
                            return end;
                        }
                    }
                }
                _ = tick.tick() => {
                    // Results the coordinator had no room for are tried again first.
                    if let Err(end) = self.flush_unsent().await {
                        return end;
                    }
                    let before = poll_interval;
                    if let Err(end) = self.poll(&mut poll_interval).await {
                        return end;
                    }
                    if poll_interval != before {
                        tick = tokio::time::interval(poll_interval);
                    }
                }
            }
        }
    }

    /// Leases enough jobs to keep every thread busy with one job queued behind, or just
    /// sends the heartbeat when there is no room.
    async fn poll(&mut self, poll_interval: &mut Duration) -> Result<(), Result<End, WorkerError>> {
        // Work solved now could not be handed in either: only the heartbeat, then.
        let want = if self.deferred_until.is_some() {
            0
        } else {
            (self.threads + 1).saturating_sub(self.in_flight.len())
        };
        let reply = self
            .client
            .lease(LeaseRequest {
                worker_id: self.worker_id,
                max_jobs: want as u32,
            })
            .await
            .map_err(classify)?
            .into_inner();
        *poll_interval = Duration::from_millis(reply.poll_interval_ms.max(1).into());
        for job in reply.jobs {
            self.start(job).await?;
        }
        Ok(())
    }

    /// Queues a job's trajectories for the solver threads, or reports it failed if it
    /// cannot be solved as sent.
    async fn start(&mut self, job: v1::Job) -> Result<(), Result<End, WorkerError>> {
        let (mut posed, trajectories) = match resolve(&job) {
            Ok(resolved) => resolved,
            Err(e) => {
                let reason = format!("the job cannot be solved as sent: {e}");
                return self.report_failure(job.job_id, job.lease_id, reason).await;
            }
        };
        if let Some(model) = &job.warm_start {
            match self.models.policy(model, posed.problem).await {
                Ok(policy) => posed.policy = Some(policy),
                Err(e) => {
                    let reason = format!("the job's warm-start model cannot be used: {e}");
                    return self.report_failure(job.job_id, job.lease_id, reason).await;
                }
            }
        }
        let tasks: Vec<Task> = trajectories
            .into_iter()
            .enumerate()
            .map(|(slot, t)| Task {
                job_id: job.job_id,
                slot,
                trajectory_id: t.id,
                posed: posed.clone(),
                x0: t.x0,
                goal: t.goal,
            })
            .collect();
        self.in_flight.insert(
            job.job_id,
            InFlight {
                results: vec![None; job.initial_states.len()],
                job,
            },
        );
        for task in tasks {
            // The solver threads live as long as the worker; a send cannot fail before then.
            let _ = self.tasks.send(task);
        }
        Ok(())
    }

    /// Stores a solved trajectory; returns what to send once the job is complete.
    fn record(&mut self, solved: Solved) -> Option<Outgoing> {
        let entry = self.in_flight.get_mut(&solved.job_id)?;
        match solved.result {
            Ok(result) => entry.results[solved.slot] = Some(result),
            Err(reason) => {
                // One trajectory the worker cannot solve fails the whole job.
                let entry = self.in_flight.remove(&solved.job_id)?;
                return Some(Outgoing::Failure {
                    job_id: entry.job.job_id,
                    lease_id: entry.job.lease_id,
                    reason,
                });
            }
        }
        if entry.results.iter().any(Option::is_none) {
            return None;
        }
        let entry = self.in_flight.remove(&solved.job_id)?;
        Some(Outgoing::Results(SubmitRequest {
            worker_id: self.worker_id,
            job_id: entry.job.job_id,
            lease_id: entry.job.lease_id,
            results: entry.results.into_iter().flatten().collect(),
        }))
    }

    async fn report_failure(
        &mut self,
        job_id: u64,
        lease_id: u64,
        reason: String,
    ) -> Result<(), Result<End, WorkerError>> {
        tracing::error!(job_id, reason, "reporting a failed job");
        let reported = self
            .client
            .report_failure(FailureReport {
                worker_id: self.worker_id,
                job_id,
                lease_id,
                reason: fleet_proto::fit_reason(reason),
            })
            .await;
        match reported {
            Ok(_) => Ok(()),
            // The lease moved on (expired, or the job finished elsewhere): the report is moot.
            Err(status) if matches!(status.code(), Code::FailedPrecondition | Code::NotFound) => {
                Ok(())
            }
            Err(status) => Err(classify(status)),
        }
    }

    /// Sends finished jobs. With the coordinator unreachable they stay for the next session;
    /// refused for want of space, they stay and are tried again with backoff, the session
    /// (and so the heartbeat, and the leases) going on meanwhile.
    async fn flush_unsent(&mut self) -> Result<(), Result<End, WorkerError>> {
        if self
            .deferred_until
            .is_some_and(|at| tokio::time::Instant::now() < at)
        {
            return Ok(());
        }
        // Each stays listed until it went through, so a call cut short (shutdown) loses nothing.
        while let Some(outgoing) = self.unsent.last().cloned() {
            let sent = match &outgoing {
                Outgoing::Results(request) => {
                    let (job_id, lease_id) = (request.job_id, request.lease_id);
                    let mut request = request.clone();
                    request.worker_id = self.worker_id;
                    match self.client.submit(request).await {
                        Ok(_) => {
                            if self.deferred_until.take().is_some() {
                                tracing::info!("the coordinator takes results again");
                            }
                            self.storage_backoff.reset();
                            Ok(())
                        }
                        Err(status) if status.code() == Code::ResourceExhausted => {
                            let delay = self.storage_backoff.next_delay();
                            if self.deferred_until.is_none() {
                                tracing::warn!(
                                    jobs = self.unsent.len(),
                                    reason = status.message(),
                                    "the coordinator has no room for results; keeping them to retry"
                                );
                            }
                            self.deferred_until = Some(tokio::time::Instant::now() + delay);
                            return Ok(());
                        }
                        Err(status) if status.code() == Code::InvalidArgument => {
                            // The coordinator rejects what we computed: a failed attempt.
                            let reason = format!("submission rejected: {}", status.message());
                            self.report_failure(job_id, lease_id, reason).await
                        }
                        // The job is gone (its dataset was removed), or our lease is no
                        // longer its latest (someone else has it now): nothing to keep.
                        Err(status)
                            if matches!(
                                status.code(),
                                Code::NotFound | Code::FailedPrecondition
                            ) =>
                        {
                            tracing::warn!(job_id, reason = status.message(), "result dropped");
                            Ok(())
                        }
                        Err(status) => Err(classify(status)),
                    }
                }
                Outgoing::Failure {
                    job_id,
                    lease_id,
                    reason,
                } => {
                    self.report_failure(*job_id, *lease_id, reason.clone())
                        .await
                }
            };
            sent?;
            self.unsent.pop();
        }
        // Everything went through (or was settled otherwise): new work may be asked for.
        self.deferred_until = None;
        Ok(())
    }

    /// Submits what is finished, hands back the rest, and says goodbye.
    async fn leave(mut self) -> Result<(), WorkerError> {
        tracing::info!("shutting down: finishing or handing back leases");
        self.abandon.store(true, Ordering::SeqCst);
        // One last try at results that were waiting for room at the coordinator.
        self.deferred_until = None;
        while let Ok(solved) = self.solved.try_recv() {
            if let Some(outgoing) = self.record(solved) {
                self.unsent.push(outgoing);
            }
        }
        let flushed = tokio::time::timeout(LEAVE_TIMEOUT, self.flush_unsent()).await;
        if !matches!(flushed, Ok(Ok(()))) {
            tracing::warn!(
                jobs = self.unsent.len(),
                "could not submit finished jobs before leaving"
            );
        }
        let leases = self
            .in_flight
            .values()
            .map(|f| JobLease {
                job_id: f.job.job_id,
                lease_id: f.job.lease_id,
            })
            .collect::<Vec<_>>();
        let release = self.client.release(ReleaseRequest {
            worker_id: self.worker_id,
            leases,
            leaving: true,
        });
        match tokio::time::timeout(LEAVE_TIMEOUT, release).await {
            Ok(Ok(r)) => tracing::info!(
                released = r.into_inner().released,
                "handed back unfinished jobs; exiting"
            ),
            Ok(Err(e)) => {
                tracing::warn!(error = %e, "could not hand back leases; they will expire")
            }
            Err(_) => tracing::warn!("the coordinator did not answer; the leases will expire"),
        }
        Ok(())
    }
}

/// What a failed call means for the session.
fn classify(status: tonic::Status) -> Result<End, WorkerError> {
    match status.code() {
        Code::Unauthenticated | Code::PermissionDenied => {
            Err(WorkerError::Refused(status.message().to_owned()))
        }
        Code::FailedPrecondition if status.message().contains("protocol") => {
            Err(WorkerError::Refused(status.message().to_owned()))
        }
        _ => Ok(End::Reconnect(format!(
            "{:?}: {}",
            status.code(),
            status.message()
        ))),
    }
}

fn solver_thread(
    tasks: &Mutex<std_mpsc::Receiver<Task>>,
    solved: &mpsc::UnboundedSender<Solved>,
    abandon: &AtomicBool,
) {
    loop {
        let task = match tasks.lock().map(|rx| rx.recv()) {
            Ok(Ok(task)) => task,
            _ => return,
        };
        if abandon.load(Ordering::SeqCst) {
            continue;
        }
        // `solve_task` does not panic for finite input; should it anyway, the job is reported
        // failed instead of silently losing a solver thread.
        let outcome = std::panic::catch_unwind(AssertUnwindSafe(|| {
            solve(&task.posed, &task.x0, &task.goal)
        }));
        let result = match outcome {
            Ok(solution) => Ok(to_result(task.trajectory_id, &solution)),
            Err(_) => Err(format!("the solver panicked on x0 {:?}", task.x0)),
        };
        if solved
            .send(Solved {
                job_id: task.job_id,
                slot: task.slot,
                result,
            })
            .is_err()
        {
            return;
        }
    }
}

/// The wire form of a solution, x and u row-major in the problem's order; only a converged
/// one carries its grid.
pub fn to_result(trajectory_id: u64, s: &TaskSolution) -> v1::TrajectoryResult {
    let converged = s.status == SolveStatus::Converged;
    let status = match s.status {
        SolveStatus::Converged => v1::SolveStatus::Converged,
        SolveStatus::IterationLimit => v1::SolveStatus::IterationLimit,
        SolveStatus::Infeasible => v1::SolveStatus::Infeasible,
        SolveStatus::QpFailure => v1::SolveStatus::QpFailure,
        SolveStatus::LineSearchFailure => v1::SolveStatus::LineSearchFailure,
    };
    v1::TrajectoryResult {
        trajectory_id,
        status: status as i32,
        cost: s.cost,
        final_time: s.final_time,
        iterations: s.iterations as u32,
        attempts: s.attempts as u32,
        solve_ms: s.solve_ms,
        t: if converged { s.t.clone() } else { Vec::new() },
        x: if converged {
            s.x.iter().flatten().copied().collect()
        } else {
            Vec::new()
        },
        u: if converged {
            s.u.iter().flatten().copied().collect()
        } else {
            Vec::new()
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn job(
        problem: &str,
        objective: &str,
        target: Vec<f64>,
        x0: Vec<f64>,
        goal: Vec<f64>,
    ) -> v1::Job {
        v1::Job {
            problem: problem.to_owned(),
            objective: objective.to_owned(),
            nodes: 8,
            target,
            initial_states: vec![v1::InitialState {
                trajectory_id: 3,
                x0,
                goal,
            }],
            ..v1::Job::default()
        }
    }

    fn field_of(job: &v1::Job) -> (String, String) {
        match resolve(job) {
            Err(WorkerError::Invalid { field, reason }) => (field, reason),
            Err(other) => panic!("expected a field error, got {other}"),
            Ok(_) => panic!("expected a field error, the job resolved"),
        }
    }

    #[test]
    fn a_fixed_target_is_every_trajectorys_goal_and_a_sampled_goal_its_own() {
        let (posed, t) = resolve(&job(
            "quadcopter",
            "toc",
            vec![0.0; 5],
            vec![1.0; 5],
            vec![],
        ))
        .unwrap();
        assert_eq!(
            (posed.problem.name(), posed.objective.name, posed.nodes),
            ("quadcopter", "toc", 8)
        );
        assert_eq!(
            t,
            vec![Trajectory {
                id: 3,
                x0: vec![1.0; 5],
                goal: vec![0.0; 5]
            }]
        );
        let (posed, t) = resolve(&job(
            "cartpole",
            "energy-time",
            vec![],
            vec![0.5; 4],
            vec![0.25; 4],
        ))
        .unwrap();
        assert_eq!(posed.problem.name(), "cartpole");
        assert_eq!(t[0].goal, vec![0.25; 4]);
    }

    #[test]
    fn a_job_that_cannot_be_solved_as_sent_names_its_field() {
        let cases = [
            (
                job("rocket", "qoc", vec![0.0; 5], vec![1.0; 5], vec![]),
                "problem",
                "quadcopter, cartpole",
            ),
            (
                job("quadcopter", "energy", vec![0.0; 5], vec![1.0; 5], vec![]),
                "objective",
                "qoc, toc",
            ),
            (
                job("quadcopter", "qoc", vec![0.0; 4], vec![1.0; 5], vec![]),
                "target",
                "5 states",
            ),
            (
                job("quadcopter", "qoc", vec![0.0; 5], vec![1.0; 6], vec![]),
                "initial_states[3].x0",
                "6 values",
            ),
            (
                job(
                    "quadcopter",
                    "qoc",
                    vec![0.0; 5],
                    vec![1.0; 5],
                    vec![0.0; 5],
                ),
                "initial_states[3].goal",
                "fixed target",
            ),
            (
                job(
                    "cartpole",
                    "energy-time",
                    vec![0.0; 4],
                    vec![0.5; 4],
                    vec![0.0; 4],
                ),
                "target",
                "sampled",
            ),
            (
                job("cartpole", "energy-time", vec![], vec![0.5; 4], vec![]),
                "initial_states[3].goal",
                "0 values",
            ),
        ];
        for (job, field, says) in cases {
            let (got, reason) = field_of(&job);
            assert_eq!(got, field, "{reason}");
            assert!(reason.contains(says), "{field}: {reason}");
        }
    }

    /// The fleet solves the quadcopter through the registry as `ocp::solve` does, so stored
    /// datasets and new ones agree.
    #[test]
    fn the_quadcopter_is_solved_as_ocp_solve_solves_it() {
        let x0 = [-5.0, 2.0, 0.0, 2.0, 0.0];
        let (posed, t) =
            resolve(&job("quadcopter", "qoc", vec![0.0; 5], x0.to_vec(), vec![])).unwrap();
        let ours = solve(&posed, &t[0].x0, &t[0].goal);
        let settings = OcpSettings {
            nodes: 8,
            ..OcpSettings::default()
        };
        let typed = ocp::solve(ocp::Objective::Qoc, &x0, &[0.0; 5], &settings);
        assert!(ours.converged());
        assert_eq!((ours.cost, ours.final_time), (typed.cost, typed.final_time));
        let wire = to_result(3, &ours);
        assert_eq!(
            (wire.x.len(), wire.u.len(), wire.t.len()),
            (5 * 15, 2 * 15, 15)
        );
        assert_eq!(wire.x[..5], typed.x[0]);
    }
}
