//! The gRPC services: `Fleet` for solver workers, `Training` for trainers.

use crate::{Coordinator, Error, aggregation, lease, shard, solver_queue, training_queue};
use fleet_proto::PROTOCOL_VERSION;
use fleet_proto::v1::fleet_server::Fleet;
use fleet_proto::v1::training_server::Training;
use fleet_proto::v1::*;
use std::path::PathBuf;
use std::sync::Arc;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio_stream::StreamExt;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

/// Longest host name a worker may register with.
const MAX_HOST_LEN: usize = 255;
/// More threads than any machine has is a malformed registration.
const MAX_THREADS: u32 = 4096;
/// Longest `RegisterRequest.instance`.
const MAX_INSTANCE_LEN: usize = 64;
/// Largest model file a trainer may upload; the paper's largest network is well under 1 MiB.
pub const MAX_UPLOAD_BYTES: u64 = 64 << 20;

fn check_reason(reason: &str) -> Result<(), Status> {
    if reason.len() > fleet_proto::MAX_REASON_BYTES {
        return Err(Error::invalid(
            "reason",
            format!(
                "{} bytes, more than {}",
                reason.len(),
                fleet_proto::MAX_REASON_BYTES
            ),
        )
        .into());
    }
    Ok(())
}

pub struct FleetService {
    pub coordinator: Arc<Coordinator>,
}

#[tonic::async_trait]
impl Fleet for FleetService {
    async fn register(
        &self,
        request: Request<RegisterRequest>,
    ) -> Result<Response<RegisterResponse>, Status> {
        let r = request.into_inner();
        check_registration(r.version.as_ref(), &r.host, r.threads)?;
        if r.instance.len() > MAX_INSTANCE_LEN {
            return Err(Error::invalid(
                "instance",
                format!("must be at most {MAX_INSTANCE_LEN} bytes"),
            )
            .into());
        }
        let worker_id =
            solver_queue::register(&self.coordinator, &r.host, r.threads, &r.instance).await?;
        tracing::info!(
            worker_id,
            host = r.host,
            threads = r.threads,
            "worker registered"
        );
        Ok(Response::new(RegisterResponse {
            worker_id: worker_id as u64,
            poll_interval_ms: self.poll_interval_ms(),
        }))
    }

    async fn lease(
        &self,
        request: Request<LeaseRequest>,
    ) -> Result<Response<LeaseResponse>, Status> {
        let r = request.into_inner();
        let jobs = solver_queue::lease(&self.coordinator, r.worker_id, r.max_jobs).await?;
        Ok(Response::new(LeaseResponse {
            jobs,
            poll_interval_ms: self.poll_interval_ms(),
        }))
    }

    async fn submit(
        &self,
        request: Request<SubmitRequest>,
    ) -> Result<Response<SubmitResponse>, Status> {
        let duplicate = self.coordinator.ingest.submit(request.into_inner()).await?;
        Ok(Response::new(SubmitResponse { duplicate }))
    }

    async fn report_failure(
        &self,
        request: Request<FailureReport>,
    ) -> Result<Response<FailureAck>, Status> {
        let r = request.into_inner();
        check_reason(&r.reason)?;
        let outcome = solver_queue::report_failure(
            &self.coordinator,
            r.worker_id,
            r.job_id,
            r.lease_id,
            &r.reason,
        )
        .await?;
        Ok(Response::new(FailureAck {
            job_failed: outcome.job_failed,
            attempts: outcome.attempts,
        }))
    }

    async fn release(
        &self,
        request: Request<ReleaseRequest>,
    ) -> Result<Response<ReleaseAck>, Status> {
        let r = request.into_inner();
        let released = lease::WORKERS
            .release(&self.coordinator, r.worker_id, &r.leases, r.leaving)
            .await?;
        Ok(Response::new(ReleaseAck { released }))
    }
}

impl FleetService {
    fn poll_interval_ms(&self) -> u32 {
        self.coordinator.config.poll_interval.as_millis() as u32
    }
}

fn check_registration(version: Option<&Version>, host: &str, threads: u32) -> Result<(), Status> {
    let protocol = version.map(|v| v.protocol);
    if protocol != Some(PROTOCOL_VERSION) {
        return Err(Error::Protocol(format!(
            "the peer speaks fleet protocol {}, this coordinator speaks {PROTOCOL_VERSION}; \
             run matching versions of the worker, trainer and coordinator",
            protocol.map_or("(none)".to_owned(), |p| p.to_string())
        ))
        .into());
    }
    if host.is_empty() || host.len() > MAX_HOST_LEN {
        return Err(Error::invalid("host", format!("must be 1 to {MAX_HOST_LEN} bytes")).into());
    }
    if threads == 0 || threads > MAX_THREADS {
        return Err(
            Error::invalid("threads", format!("{threads} is outside 1..={MAX_THREADS}")).into(),
        );
    }
    Ok(())
}

/// Bytes per streamed file chunk: well under gRPC's 4 MiB message limit.
const CHUNK_BYTES: usize = 1 << 20;

/// Streams a file in chunks from a task, so a large shard never sits in memory.
fn stream_file(path: PathBuf) -> ReceiverStream<Result<FileChunk, Status>> {
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    tokio::spawn(async move {
        let mut file = match tokio::fs::File::open(&path).await {
            Ok(f) => f,
            Err(e) => {
                let _ = tx.send(Err(Error::io(&path, e).into())).await;
                return;
            }
        };
        loop {
            let mut data = vec![0; CHUNK_BYTES];
            match file.read(&mut data).await {
                Ok(0) => return,
                Ok(n) => {
                    data.truncate(n);
                    let chunk = FileChunk {
                        data,
                        ..FileChunk::default()
                    };
                    if tx.send(Ok(chunk)).await.is_err() {
                        return;
                    }
                }
                Err(e) => {
                    let _ = tx.send(Err(Error::io(&path, e).into())).await;
                    return;
                }
            }
        }
    });
    ReceiverStream::new(rx)
}

pub struct TrainingService {
    pub coordinator: Arc<Coordinator>,
}

#[tonic::async_trait]
impl Training for TrainingService {
    async fn register_trainer(
        &self,
        request: Request<RegisterTrainerRequest>,
    ) -> Result<Response<RegisterResponse>, Status> {
        let r = request.into_inner();
        check_registration(r.version.as_ref(), &r.host, r.threads)?;
        if !matches!(r.backend.as_str(), "flex" | "wgpu") {
            return Err(Error::invalid(
                "backend",
                format!("{:?} is not one of flex, wgpu", r.backend),
            )
            .into());
        }
        let trainer_id =
            training_queue::register(&self.coordinator, &r.host, &r.backend, r.threads).await?;
        tracing::info!(
            trainer_id,
            host = r.host,
            backend = r.backend,
            "trainer registered"
        );
        Ok(Response::new(RegisterResponse {
            worker_id: trainer_id as u64,
            poll_interval_ms: self.poll_interval_ms(),
        }))
    }

    async fn lease_training(
        &self,
        request: Request<TrainingLeaseRequest>,
    ) -> Result<Response<TrainingLeaseResponse>, Status> {
        let r = request.into_inner();
        let job = aggregation::lease(&self.coordinator, r.trainer_id, r.want_job).await?;
        Ok(Response::new(TrainingLeaseResponse {
            job,
            poll_interval_ms: self.poll_interval_ms(),
        }))
    }

    type FetchShardStream = ReceiverStream<Result<FileChunk, Status>>;

    async fn fetch_shard(
        &self,
        request: Request<ShardRequest>,
    ) -> Result<Response<Self::FetchShardStream>, Status> {
        let r = request.into_inner();
        let dataset_id = i64::try_from(r.dataset_id)
            .map_err(|_| Error::NotFound(format!("dataset {}", r.dataset_id)))?;
        let path =
            shard::sealed_file(&self.coordinator, dataset_id, r.index.into(), &r.kind).await?;
        Ok(Response::new(stream_file(path)))
    }

    async fn report_epoch(
        &self,
        request: Request<EpochReport>,
    ) -> Result<Response<EpochAck>, Status> {
        let r = request.into_inner();
        let current = training_queue::report_epoch(&self.coordinator, &r).await?;
        Ok(Response::new(EpochAck {
            stop: !current,
            lease_expires_unix_ms: 0,
        }))
    }

    async fn upload_model(
        &self,
        request: Request<Streaming<FileChunk>>,
    ) -> Result<Response<UploadAck>, Status> {
        let mut stream = request.into_inner();
        let Some(first) = stream.next().await.transpose()? else {
            return Err(Error::invalid("upload", "empty stream").into());
        };
        if !crate::paths::MODEL_FILES.contains(&first.name.as_str()) {
            return Err(Error::invalid(
                "name",
                format!(
                    "{:?} is not one of {}",
                    first.name,
                    crate::paths::MODEL_FILES.join(", ")
                ),
            )
            .into());
        }
        let job = training_queue::check_lease(
            &self.coordinator,
            first.trainer_id,
            first.job_id,
            first.lease_id,
        )
        .await?;
        if job.kind != "train" {
            return Err(Error::invalid("job_id", "models belong to training jobs").into());
        }
        let dir = crate::paths::upload_dir(
            &self.coordinator.config.data_dir,
            job.sweep_id,
            job.cell,
            job.lease_id,
        );
        tokio::fs::create_dir_all(&dir)
            .await
            .map_err(|e| Error::io(&dir, e))?;
        let path = dir.join(&first.name);
        let mut file = tokio::fs::File::create(&path)
            .await
            .map_err(|e| Error::io(&path, e))?;
        let written = async {
            let mut bytes = 0u64;
            let mut chunk = first.data;
            loop {
                bytes += chunk.len() as u64;
                if bytes > MAX_UPLOAD_BYTES {
                    return Err(Status::from(Error::invalid(
                        "data",
                        format!("{} is larger than {MAX_UPLOAD_BYTES} bytes", first.name),
                    )));
                }
                file.write_all(&chunk)
                    .await
                    .map_err(|e| Error::io(&path, e))?;
                match stream.next().await.transpose()? {
                    Some(next) => chunk = next.data,
                    None => break,
                }
            }
            file.sync_all().await.map_err(|e| Error::io(&path, e))?;
            Ok(bytes)
        }
        .await;
        match written {
            Ok(bytes) => Ok(Response::new(UploadAck { bytes })),
            Err(status) => {
                // Nothing half-written stays behind to be taken for the model.
                let _ = tokio::fs::remove_file(&path).await;
                Err(status)
            }
        }
    }

    async fn complete_training(
        &self,
        request: Request<TrainingResult>,
    ) -> Result<Response<CompleteAck>, Status> {
        training_queue::complete_training(&self.coordinator, &request.into_inner()).await?;
        Ok(Response::new(CompleteAck { duplicate: false }))
    }

    type FetchModelStream = ReceiverStream<Result<FileChunk, Status>>;

    async fn fetch_model(
        &self,
        request: Request<ModelRequest>,
    ) -> Result<Response<Self::FetchModelStream>, Status> {
        let r = request.into_inner();
        let path = crate::sweep::model_file(
            &self.coordinator.db,
            &self.coordinator.config.data_dir,
            r.sweep_id as i64,
            r.cell.into(),
            &r.name,
        )
        .await?;
        Ok(Response::new(stream_file(path)))
    }

    async fn complete_evaluation(
        &self,
        request: Request<EvaluationResult>,
    ) -> Result<Response<CompleteAck>, Status> {
        aggregation::complete_evaluation(&self.coordinator, &request.into_inner()).await?;
        Ok(Response::new(CompleteAck { duplicate: false }))
    }

    async fn report_training_failure(
        &self,
        request: Request<TrainingFailure>,
    ) -> Result<Response<FailureAck>, Status> {
        let r = request.into_inner();
        check_reason(&r.reason)?;
        let outcome = training_queue::report_failure(&self.coordinator, &r).await?;
        Ok(Response::new(FailureAck {
            job_failed: outcome.job_failed,
            attempts: outcome.attempts,
        }))
    }

    async fn release_training(
        &self,
        request: Request<TrainingRelease>,
    ) -> Result<Response<ReleaseAck>, Status> {
        let r = request.into_inner();
        let released =
            training_queue::release(&self.coordinator, r.trainer_id, &r.leases, r.leaving).await?;
        Ok(Response::new(ReleaseAck { released }))
    }
}

impl TrainingService {
    fn poll_interval_ms(&self) -> u32 {
        self.coordinator.config.poll_interval.as_millis() as u32
    }
}
