//! The workers' gRPC service.

use crate::{Coordinator, Error, queue};
use fleet_proto::PROTOCOL_VERSION;
use fleet_proto::v1::fleet_server::Fleet;
use fleet_proto::v1::*;
use std::sync::Arc;
use tonic::{Request, Response, Status};

/// Longest host name a worker may register with.
const MAX_HOST_LEN: usize = 255;
/// More threads than any machine has is a malformed registration.
const MAX_THREADS: u32 = 4096;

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
        let protocol = r.version.map(|v| v.protocol);
        if protocol != Some(PROTOCOL_VERSION) {
            return Err(Error::Protocol(format!(
                "the worker speaks fleet protocol {}, this coordinator speaks {PROTOCOL_VERSION}; \
                 run matching versions of the worker and the coordinator",
                protocol.map_or("(none)".to_owned(), |p| p.to_string())
            ))
            .into());
        }
        if r.host.is_empty() || r.host.len() > MAX_HOST_LEN {
            return Err(
                Error::invalid("host", format!("must be 1 to {MAX_HOST_LEN} bytes")).into(),
            );
        }
        if r.threads == 0 || r.threads > MAX_THREADS {
            return Err(Error::invalid(
                "threads",
                format!("{} is outside 1..={MAX_THREADS}", r.threads),
            )
            .into());
        }
        let worker_id = queue::register(&self.coordinator, &r.host, r.threads).await?;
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
        let jobs = queue::lease(&self.coordinator, r.worker_id, r.max_jobs).await?;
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
        let outcome = queue::report_failure(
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
        let released = queue::release(&self.coordinator, r.worker_id, &r.leases, r.leaving).await?;
        Ok(Response::new(ReleaseAck { released }))
    }
}

impl FleetService {
    fn poll_interval_ms(&self) -> u32 {
        self.coordinator.config.poll_interval.as_millis() as u32
    }
}
