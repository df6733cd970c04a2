//! Service mode: `trainer --coordinator URL` pulls the cells of sweeps (and evaluations of
//! trained cells) from the coordinator, as workers pull solver jobs.
//!
//! The trainer keeps no state the coordinator needs: it registers, leases one job at a
//! time, and while it works a heartbeat task keeps polling (which keeps its lease alive), so
//! a killed trainer's job goes back to the queue once it falls silent. Shards are fetched
//! once per dataset into a local cache and checked against the sizes the coordinator
//! recorded when it sealed them.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use clap::Args;
use fleet_proto::v1::{self, TrainingJob, TrainingJobKind};
use fleet_proto::{Backoff, PROTOCOL_VERSION, TrainingClient};
use tokio::io::AsyncWriteExt;
use tonic::Code;

use crate::backend::Backend;
use crate::dataset::{Dataset, Expected, SplitSpec};
use crate::error::{Result, TrainerError};
use crate::export;
use crate::mlp::MlpSpec;
use crate::preprocessing::PreparedDataset;
use crate::training::{TrainEvent, train_cell};
use fleet_types::cell::CellSettings;
use fleet_types::evaluation::evaluate;
use fleet_types::evaluation::law::NetworkLaw;

#[derive(Debug, Clone, Args)]
pub struct FleetArgs {
    /// The coordinator's gRPC URL, e.g. http://coordinator:50051.
    #[arg(long, env = "TRAINER_COORDINATOR")]
    pub coordinator: String,
    /// flex (CPU) or wgpu (GPU; needs a build with `--features wgpu`).
    #[arg(long, env = "TRAINER_BACKEND", default_value = "flex")]
    pub backend: Backend,
    /// File holding the fleet's shared token.
    #[arg(long, env = "TRAINER_TOKEN_FILE")]
    pub token_file: Option<PathBuf>,
    /// Name reported to the coordinator; by default this machine's host name.
    #[arg(long, env = "TRAINER_HOST")]
    pub host: Option<String>,
    /// Where fetched shards and models are kept between jobs.
    #[arg(long, env = "TRAINER_CACHE_DIR", default_value = "./trainer-cache")]
    pub cache_dir: PathBuf,
}

fn invalid(field: &'static str, reason: impl Into<String>) -> TrainerError {
    TrainerError::Setting {
        field,
        reason: reason.into(),
    }
}

fn rpc(what: &str, status: tonic::Status) -> TrainerError {
    TrainerError::Fleet(format!("{what}: {}: {}", status.code(), status.message()))
}

/// Runs the trainer until SIGTERM or ctrl-c.
pub fn run(args: FleetArgs) -> Result<()> {
    run_until(args, None)
}

/// How long each goodbye call may take at shutdown: a coordinator that is gone or hung must
/// not keep the trainer from exiting. A job not handed back is leased again once it expires.
pub const LEAVE_TIMEOUT: Duration = Duration::from_secs(5);

/// Runs the trainer until `stop` turns true, or, with `None`, until SIGTERM or ctrl-c (see
/// `worker::fleet::run_until`).
pub fn run_until(args: FleetArgs, stop: Option<tokio::sync::watch::Receiver<bool>>) -> Result<()> {
    let (endpoint, bearer) = fleet_proto::connection(&args.coordinator, args.token_file.as_deref())
        .map_err(|e| match e {
            fleet_proto::ConnectError::TokenFile(path, source) => TrainerError::io(path, source),
            fleet_proto::ConnectError::Invalid(field, reason) => invalid(field, reason),
        })?;
    let device = args.backend.device()?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .map_err(|e| TrainerError::io("tokio runtime", e))?;
    let result = runtime.block_on(async move {
        let trainer = Trainer {
            client: fleet_proto::training_client(endpoint.connect_lazy(), bearer),
            host: args.host.unwrap_or_else(fleet_proto::host_name),
            backend: args.backend,
            device,
            cache_dir: args.cache_dir,
            trainer_id: 0,
            datasets: HashMap::new(),
            current: None,
            stop: stop.unwrap_or_else(fleet_proto::shutdown_flag),
        };
        trainer.run().await
    });
    // A cell being trained or evaluated runs on a blocking thread that cannot be interrupted;
    // waiting for it (as dropping the runtime would) kept a stopped trainer busy for minutes.
    // Its lease is handed back or expires, so nothing it would produce is needed.
    runtime.shutdown_background();
    result
}

/// A job's dataset, prepared for training, with a sample of its raw training states (what
/// on-policy aggregation's drift is measured from, before scaling rewrites the buffers).
#[derive(Clone)]
struct Loaded {
    prepared: Arc<PreparedDataset>,
    states: Arc<Vec<Vec<f64>>>,
}

/// Training states kept for the drift measure: enough to cover the data, few enough that
/// the nearest-state search over every candidate stays within seconds.
const DRIFT_STATES: usize = 20_000;

struct Trainer {
    client: TrainingClient,
    host: String,
    backend: Backend,
    device: burn::tensor::Device,
    cache_dir: PathBuf,
    trainer_id: u64,
    /// Loaded datasets by (datasets of the lineage, split), so the cells of one dataset
    /// share one load.
    datasets: HashMap<(Vec<u64>, String), Loaded>,
    /// The lease being worked on, handed back when the trainer leaves.
    current: Option<v1::JobLease>,
    /// Set by SIGTERM or ctrl-c (or the host process), whenever it comes.
    stop: tokio::sync::watch::Receiver<bool>,
}

/// What ended a session with the coordinator.
enum End {
    Shutdown,
    Reconnect(String),
}

impl Trainer {
    async fn run(mut self) -> Result<()> {
        let mut backoff = Backoff::default();
        loop {
            // A stop cuts a call in progress short, so a hung coordinator cannot hold it up.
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
                        _ = stop.wait_for(|s| *s) => return Ok(()),
                    }
                }
            }
        }
    }

    async fn session(&mut self, backoff: &mut Backoff) -> Result<End> {
        let threads = std::thread::available_parallelism().map_or(1, |n| n.get()) as u32;
        let registered = self
            .client
            .register_trainer(v1::RegisterTrainerRequest {
                version: Some(v1::Version {
                    protocol: PROTOCOL_VERSION,
                }),
                host: self.host.clone(),
                backend: self.backend.to_string(),
                threads,
            })
            .await;
        let reply = match registered {
            Ok(r) => r.into_inner(),
            Err(status) => return classify(status),
        };
        backoff.reset();
        self.trainer_id = reply.worker_id;
        tracing::info!(trainer_id = self.trainer_id, backend = %self.backend, "registered with the coordinator");
        loop {
            let leased = self
                .client
                .lease_training(v1::TrainingLeaseRequest {
                    trainer_id: self.trainer_id,
                    want_job: true,
                })
                .await;
            let reply = match leased {
                Ok(r) => r.into_inner(),
                Err(status) => return classify(status),
            };
            let poll = Duration::from_millis(reply.poll_interval_ms.max(1).into());
            let mut stop = self.stop.clone();
            let Some(job) = reply.job else {
                tokio::select! {
                    _ = tokio::time::sleep(poll) => continue,
                    _ = stop.wait_for(|s| *s) => return Ok(End::Shutdown),
                }
            };
            let heartbeat = self.heartbeat(poll);
            let (job_id, lease_id) = (job.job_id, job.lease_id);
            self.current = Some(v1::JobLease { job_id, lease_id });
            let outcome = tokio::select! {
                outcome = self.work(job) => outcome,
                // leave() hands the job back unfinished: no attempt is charged for a shutdown.
                _ = stop.wait_for(|s| *s) => {
                    heartbeat.abort();
                    return Ok(End::Shutdown);
                }
            };
            heartbeat.abort();
            self.current = None;
            match outcome {
                Ok(()) => {}
                Err(JobError::Rpc(status)) => {
                    if matches!(status.code(), Code::FailedPrecondition | Code::NotFound) {
                        // The lease moved on (expired, cancelled): nothing to report.
                        tracing::warn!(job_id, reason = status.message(), "job abandoned");
                    } else {
                        return classify(status);
                    }
                }
                Err(JobError::Failed(e)) => {
                    tracing::error!(job_id, error = %e, "job failed");
                    let reported = self
                        .client
                        .report_training_failure(v1::TrainingFailure {
                            trainer_id: self.trainer_id,
                            job_id,
                            lease_id,
                            reason: fleet_proto::fit_reason(e.to_string()),
                        })
                        .await;
                    if let Err(status) = reported
                        && !matches!(status.code(), Code::FailedPrecondition | Code::NotFound)
                    {
                        return classify(status);
                    }
                }
            }
        }
    }

    /// Polls without asking for work while a job runs, which keeps its lease alive.
    fn heartbeat(&self, every: Duration) -> tokio::task::JoinHandle<()> {
        let mut client = self.client.clone();
        let trainer_id = self.trainer_id;
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(every);
            tick.tick().await;
            loop {
                tick.tick().await;
                let beat = client
                    .lease_training(v1::TrainingLeaseRequest {
                        trainer_id,
                        want_job: false,
                    })
                    .await;
                if let Err(status) = beat {
                    tracing::warn!(error = %status.message(), "heartbeat failed");
                }
            }
        })
    }

    /// Hands back the job in progress and says goodbye, within [`LEAVE_TIMEOUT`].
    async fn leave(&mut self) -> Result<()> {
        let release = self.client.release_training(v1::TrainingRelease {
            trainer_id: self.trainer_id,
            leases: self.current.take().into_iter().collect(),
            leaving: true,
        });
        match tokio::time::timeout(LEAVE_TIMEOUT, release).await {
            Ok(Ok(_)) => tracing::info!("handed back the job in progress; exiting"),
            Ok(Err(e)) => {
                tracing::warn!(error = %e, "could not hand back the lease; it will expire")
            }
            Err(_) => tracing::warn!("the coordinator did not answer; the lease will expire"),
        }
        Ok(())
    }

    async fn work(&mut self, job: TrainingJob) -> Result<(), JobError> {
        let settings: CellSettings = serde_json::from_str(&job.settings_json)
            .map_err(|e| JobError::Failed(TrainerError::Fleet(format!("settings_json: {e}"))))?;
        match TrainingJobKind::try_from(job.kind) {
            Ok(TrainingJobKind::Train) => self.train(&job, &settings).await,
            Ok(TrainingJobKind::Evaluate) => self.evaluate(&job, &settings).await,
            _ => Err(JobError::Failed(TrainerError::Fleet(format!(
                "unknown job kind {}",
                job.kind
            )))),
        }
    }

    /// The dataset of a job, fetched and loaded once per (datasets, split): the job's own,
    /// after those of the earlier aggregation rounds where it has a lineage.
    async fn dataset(&mut self, job: &TrainingJob, split: &SplitSpec) -> Result<Loaded, JobError> {
        let mut parts: Vec<(u64, &[v1::ShardFile])> = job
            .lineage
            .iter()
            .map(|l| (l.dataset_id, l.shards.as_slice()))
            .collect();
        parts.push((job.dataset_id, &job.shards));
        let key = (
            parts.iter().map(|(id, _)| *id).collect::<Vec<_>>(),
            serde_json::to_string(split).unwrap_or_default(),
        );
        if let Some(d) = self.datasets.get(&key) {
            return Ok(d.clone());
        }
        let expected = expected(job)?;
        let mut dirs = Vec::with_capacity(parts.len());
        for (dataset_id, shards) in parts {
            dirs.push(self.fetch_shards(dataset_id, shards).await?);
        }
        let split = split.clone();
        let (prepared, states) = tokio::task::spawn_blocking(move || -> Result<_> {
            let dataset = Dataset::from_lineage(&dirs, &split, &expected)?;
            let states = dataset.state_sample(crate::dataset::Subset::Train, DRIFT_STATES);
            Ok((PreparedDataset::new(dataset)?, states))
        })
        .await
        .map_err(|e| JobError::Failed(TrainerError::Fleet(format!("loading task: {e}"))))??;
        let loaded = Loaded {
            prepared: Arc::new(prepared),
            states: Arc::new(states),
        };
        // One dataset at a time in memory: cells arrive grouped by dataset.
        self.datasets.clear();
        self.datasets.insert(key, loaded.clone());
        Ok(loaded)
    }

    /// Downloads the shards of a dataset that the cache lacks (or holds at another size).
    async fn fetch_shards(
        &mut self,
        dataset_id: u64,
        shards: &[v1::ShardFile],
    ) -> Result<PathBuf, JobError> {
        let dir = self.cache_dir.join(format!("dataset-{dataset_id:05}"));
        tokio::fs::create_dir_all(&dir)
            .await
            .map_err(|e| TrainerError::io(&dir, e))?;
        for shard in shards {
            for (kind, bytes) in [
                ("points", shard.points_bytes),
                ("trajectories", shard.trajectories_bytes),
            ] {
                let path = dir.join(format!("shard-{:05}.{kind}.parquet", shard.index));
                if tokio::fs::metadata(&path)
                    .await
                    .is_ok_and(|m| m.len() == bytes)
                {
                    continue;
                }
                let stream = self
                    .client
                    .fetch_shard(v1::ShardRequest {
                        dataset_id,
                        index: shard.index,
                        kind: kind.into(),
                    })
                    .await?
                    .into_inner();
                let got = download(stream, &path).await?;
                if got != bytes {
                    let _ = tokio::fs::remove_file(&path).await;
                    return Err(JobError::Failed(TrainerError::Shard {
                        path,
                        reason: format!("received {got} bytes, the coordinator sealed {bytes}"),
                    }));
                }
            }
        }
        Ok(dir)
    }

    async fn train(&mut self, job: &TrainingJob, settings: &CellSettings) -> Result<(), JobError> {
        let spec = MlpSpec {
            units: job.units as usize,
            layers: job.layers as usize,
            activation: job.activation.parse().map_err(TrainerError::from)?,
        };
        spec.validate()?;
        let data = self.dataset(job, &settings.split).await?.prepared;
        let out = self.cache_dir.join(format!(
            "sweep-{:05}-cell-{:05}-lease-{}",
            job.sweep_id, job.cell, job.lease_id
        ));
        let (epochs_tx, mut epochs_rx) = tokio::sync::mpsc::unbounded_channel();
        let (training, device, out_dir) =
            (settings.training.clone(), self.device.clone(), out.clone());
        let task = tokio::task::spawn_blocking(move || -> Result<()> {
            let trained = train_cell(&data, &spec, &training, &device, |event| {
                // Nobody reads the epochs any more: the job was given up (a stop, the
                // coordinator gone). `train_cell` cannot be cancelled, so leave it by unwinding
                // at the next minibatch instead of training on for minutes beside the next job;
                // `resume_unwind` skips the panic hook, and nobody awaits the task by then.
                if epochs_tx.is_closed() {
                    std::panic::resume_unwind(Box::new(Abandoned));
                }
                match event {
                    TrainEvent::Epoch(m) => {
                        let _ = epochs_tx.send(m.clone());
                    }
                    TrainEvent::Retry {
                        attempt,
                        learning_rate,
                    } => tracing::warn!(
                        %spec,
                        attempt,
                        learning_rate,
                        "cell diverged; training it again at a tenth of the rate"
                    ),
                    _ => {}
                }
            })?;
            export::save(&trained, &out_dir)?;
            Ok(())
        });
        while let Some(m) = epochs_rx.recv().await {
            let ack = self
                .client
                .report_epoch(v1::EpochReport {
                    trainer_id: self.trainer_id,
                    job_id: job.job_id,
                    lease_id: job.lease_id,
                    epoch: m.epoch as u32,
                    train_loss: m.train_loss,
                    validation_loss: m.validation_loss,
                    learning_rate: m.learning_rate,
                    seconds: m.seconds,
                    improved: m.improved,
                })
                .await?
                .into_inner();
            if ack.stop {
                tracing::warn!(
                    job_id = job.job_id,
                    "lease no longer current; its result will be refused"
                );
            }
        }
        task.await
            .map_err(|e| JobError::Failed(TrainerError::Fleet(format!("training task: {e}"))))??;
        for name in [
            export::SAFETENSORS_FILE,
            export::CARD_FILE,
            export::RECORD_FILE,
            export::REPORT_FILE,
        ] {
            self.upload(job, &out.join(name), name).await?;
        }
        let report_path = out.join(export::REPORT_FILE);
        let report_json = tokio::fs::read_to_string(&report_path)
            .await
            .map_err(|e| TrainerError::io(&report_path, e))?;
        self.client
            .complete_training(v1::TrainingResult {
                trainer_id: self.trainer_id,
                job_id: job.job_id,
                lease_id: job.lease_id,
                report_json,
            })
            .await?;
        let _ = tokio::fs::remove_dir_all(&out).await;
        tracing::info!(
            sweep_id = job.sweep_id,
            cell = job.cell,
            "cell trained and uploaded"
        );
        Ok(())
    }

    async fn upload(&mut self, job: &TrainingJob, path: &Path, name: &str) -> Result<(), JobError> {
        let bytes = tokio::fs::read(path)
            .await
            .map_err(|e| TrainerError::io(path, e))?;
        const CHUNK: usize = 1 << 20;
        let mut chunks: Vec<v1::FileChunk> = bytes
            .chunks(CHUNK)
            .map(|data| v1::FileChunk {
                data: data.to_vec(),
                ..v1::FileChunk::default()
            })
            .collect();
        if chunks.is_empty() {
            chunks.push(v1::FileChunk::default());
        }
        chunks[0].trainer_id = self.trainer_id;
        chunks[0].job_id = job.job_id;
        chunks[0].lease_id = job.lease_id;
        chunks[0].name = name.to_owned();
        self.client.upload_model(tokio_stream::iter(chunks)).await?;
        Ok(())
    }

    /// Flies the trained cell's network on its dataset's test trajectories (the paper's
    /// Algorithm 1, equilibrium, stability time, profiles) and sends the result.
    async fn evaluate(
        &mut self,
        job: &TrainingJob,
        settings: &CellSettings,
    ) -> Result<(), JobError> {
        let Expected { problem, .. } = expected(job)?;
        let (objective, target) = (job.objective.clone(), job.target.clone());
        let model_dir = self.cache_dir.join(format!(
            "sweep-{:05}-cell-{:05}-model",
            job.sweep_id, job.cell
        ));
        tokio::fs::create_dir_all(&model_dir)
            .await
            .map_err(|e| TrainerError::io(&model_dir, e))?;
        for name in [export::SAFETENSORS_FILE, export::CARD_FILE] {
            let stream = self
                .client
                .fetch_model(v1::ModelRequest {
                    sweep_id: job.sweep_id,
                    cell: job.cell,
                    name: name.into(),
                })
                .await?
                .into_inner();
            download(stream, &model_dir.join(name)).await?;
        }
        let Loaded { prepared, states } = self.dataset(job, &settings.split).await?;
        let (evaluation_settings, nodes, dir) = (
            settings.evaluation.clone(),
            job.nodes as usize,
            model_dir.clone(),
        );
        let pick = job.pick.clone();
        let (evaluation, picked) = tokio::task::spawn_blocking(move || -> Result<_> {
            let law = NetworkLaw::load_for(&dir, &problem)?;
            let input = prepared
                .dataset()
                .evaluation_input(&objective, target, nodes)?;
            let evaluation = evaluate(&law, &input, &evaluation_settings)?;
            let picked = match pick {
                Some(pick) => pick_states(&law, &input, &evaluation_settings, &pick, &states)?,
                None => Vec::new(),
            };
            let json = serde_json::to_string(&evaluation)
                .map_err(|e| TrainerError::Evaluation(format!("serialising the result: {e}")))?;
            Ok((json, picked))
        })
        .await
        .map_err(|e| JobError::Failed(TrainerError::Fleet(format!("evaluation task: {e}"))))??;
        self.client
            .complete_evaluation(v1::EvaluationResult {
                trainer_id: self.trainer_id,
                job_id: job.job_id,
                lease_id: job.lease_id,
                evaluation_json: evaluation,
                picked,
            })
            .await?;
        let _ = tokio::fs::remove_dir_all(&model_dir).await;
        tracing::info!(sweep_id = job.sweep_id, cell = job.cell, "cell evaluated");
        Ok(())
    }
}

/// On-policy aggregation's next starts: `pick`'s fresh starts flown by `law` through the
/// evaluation's problem and objective, and the visited states picked from them.
fn pick_states(
    law: &NetworkLaw,
    input: &fleet_types::evaluation::EvaluationInput,
    settings: &fleet_types::evaluation::EvaluationSettings,
    pick: &v1::AggregationPick,
    states: &[Vec<f64>],
) -> Result<Vec<v1::InitialState>> {
    use fleet_types::evaluation::aggregation::{self, PickSettings, Start};
    let problem =
        worker::problem::by_name(&input.problem).map_err(|e| invalid("problem", e.to_string()))?;
    let objective = problem
        .spec()
        .objective(&input.objective)
        .map_err(|e| invalid("objective", e.to_string()))?;
    let starts: Vec<Start> = pick
        .starts
        .iter()
        .map(|s| Start {
            x0: s.x0.clone(),
            goal: s.goal.clone(),
        })
        .collect();
    // The picking flights keep their own integrator (PickSettings::new's fixed step), not the
    // evaluation's tolerances: they only say where the policy goes, and at the evaluation's
    // 1e-8 a round's picking ran for over 25 minutes.
    let mut pick_settings = PickSettings::new(pick.pick.parse()?, pick.count as usize, pick.seed);
    pick_settings.threads = settings.threads;
    let picked = aggregation::pick(
        law,
        problem,
        objective,
        &input.target,
        &starts,
        states,
        &pick_settings,
    )?;
    tracing::info!(
        pick = %pick.pick,
        flights = starts.len(),
        picked = picked.len(),
        "states picked for the next aggregation round"
    );
    Ok(picked
        .into_iter()
        .map(|p| v1::InitialState {
            trajectory_id: p.start as u64,
            x0: p.x0,
            goal: p.goal,
        })
        .collect())
}

/// The problem and objective a job names, which its shards and model must be of. Both are
/// required: protocol 2 always sends them (the target is empty where goals are sampled).
fn expected(job: &TrainingJob) -> Result<Expected, JobError> {
    for (field, value) in [("problem", &job.problem), ("objective", &job.objective)] {
        if value.is_empty() {
            return Err(JobError::Failed(TrainerError::Fleet(format!(
                "TrainingJob.{field} is empty"
            ))));
        }
    }
    Ok(Expected::new(&job.problem, Some(&job.objective)))
}

/// The payload that unwinds an abandoned training (see `Trainer::train`).
struct Abandoned;

/// Why a job did not complete: the coordinator refused a call (the lease moved on, or the
/// coordinator is away), or the work itself failed (reported as a failed attempt).
enum JobError {
    Rpc(tonic::Status),
    Failed(TrainerError),
}

impl From<tonic::Status> for JobError {
    fn from(s: tonic::Status) -> Self {
        Self::Rpc(s)
    }
}

impl From<TrainerError> for JobError {
    fn from(e: TrainerError) -> Self {
        Self::Failed(e)
    }
}

impl From<fleet_types::Error> for JobError {
    fn from(e: fleet_types::Error) -> Self {
        Self::Failed(e.into())
    }
}

async fn download(
    mut stream: tonic::Streaming<v1::FileChunk>,
    path: &Path,
) -> Result<u64, JobError> {
    let partial = path.with_extension("part");
    let mut file = tokio::fs::File::create(&partial)
        .await
        .map_err(|e| TrainerError::io(&partial, e))?;
    let mut bytes = 0u64;
    while let Some(chunk) = stream.message().await? {
        bytes += chunk.data.len() as u64;
        file.write_all(&chunk.data)
            .await
            .map_err(|e| TrainerError::io(&partial, e))?;
    }
    file.sync_all()
        .await
        .map_err(|e| TrainerError::io(&partial, e))?;
    tokio::fs::rename(&partial, path)
        .await
        .map_err(|e| TrainerError::io(path, e))?;
    Ok(bytes)
}

/// Unreachable coordinator, or one that forgot us: register again. Anything else is a bug
/// on one side and stops the trainer with the coordinator's message.
fn classify(status: tonic::Status) -> Result<End> {
    match status.code() {
        Code::Unavailable | Code::Unknown | Code::DeadlineExceeded | Code::Cancelled => {
            Ok(End::Reconnect(status.message().to_owned()))
        }
        Code::NotFound | Code::FailedPrecondition if status.message().contains("trainer") => {
            Ok(End::Reconnect(status.message().to_owned()))
        }
        _ => Err(rpc("coordinator refused", status)),
    }
}
