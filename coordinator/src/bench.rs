//! `coordinator bench-ingest`: an in-process coordinator on loopback and N simulated workers
//! that lease jobs and submit pre-solved results over gRPC as fast as they can. Prints
//! trajectories recorded per second, and when the last shard sealed.
//!
//! Every result is validated against its job as a real one is, so the results must be
//! solutions: the dataset's box of initial states is the single point of hover at the target,
//! where hovering in place for T seconds solves the problem exactly.

use crate::config::Config;
use crate::dataset;
use crate::spec::{Body, DatasetSpec};
use crate::{Coordinator, Error, Result};
use clap::Args;
use fleet_proto::v1::{
    self, LeaseRequest, RegisterRequest, SolveStatus, SubmitRequest, TrajectoryResult,
};
use fleet_proto::{BearerToken, PROTOCOL_VERSION};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(Debug, Clone, Args)]
pub struct BenchArgs {
    /// Concurrent simulated workers, each with its own connection.
    #[arg(long, default_value_t = 40)]
    pub workers: usize,
    #[arg(long, default_value_t = 100_000)]
    pub trajectories: u64,
    #[arg(long, default_value_t = 30)]
    pub nodes: u32,
    #[arg(long, default_value_t = 8)]
    pub job_size: u64,
    #[arg(long, default_value_t = 1000)]
    pub shard_size: u64,
    /// Jobs each simulated worker asks for per lease call.
    #[arg(long, default_value_t = 2)]
    pub jobs_per_lease: u32,
    /// Data directory; by default a fresh one under the system temp directory, removed afterwards.
    #[arg(long)]
    pub data_dir: Option<PathBuf>,
}

const TOKEN: &str = "bench-token";

pub async fn run(args: BenchArgs) -> Result<()> {
    let temporary = args.data_dir.is_none();
    let data_dir = args.data_dir.clone().unwrap_or_else(|| {
        std::env::temp_dir().join(format!("coordinator-bench-{}", std::process::id()))
    });
    let config = Config {
        data_dir: data_dir.clone(),
        http_addr: "127.0.0.1:0".parse().expect("literal address"),
        grpc_addr: "127.0.0.1:0".parse().expect("literal address"),
        token: Some(TOKEN.to_owned()),
        auth_reads: false,
        lease_timeout: Duration::from_secs(600),
        worker_timeout: Duration::from_secs(60),
        poll_interval: Duration::from_secs(1),
        max_attempts: 3,
        max_trajectories: u64::MAX,
        reserve_bytes: 0,
    };
    let mut served = crate::InProcess::start(config, std::future::pending()).await?;
    let (c, addresses) = (served.coordinator.clone(), served.addresses);
    let spec = Body::<DatasetSpec>::parse(
        serde_json::json!({
            "objective": "qoc", "trajectories": args.trajectories, "nodes": args.nodes, "seed": 1,
            "job_size": args.job_size, "shard_size": args.shard_size,
            "bounds": {"x": [0, 0], "vx": [0, 0], "z": [0, 0], "vz": [0, 0], "theta": [0, 0]},
        })
        .to_string()
        .as_bytes(),
        &u64::MAX,
    )?
    .spec;
    let created = Instant::now();
    let dataset_id = dataset::create(&c.db, &spec).await?;
    println!(
        "created dataset {dataset_id}: {} trajectories, K={}, job size {}, in {:.2} s",
        args.trajectories,
        args.nodes,
        args.job_size,
        created.elapsed().as_secs_f64()
    );
    let channel = tonic::transport::Endpoint::from_shared(format!("http://{}", addresses.grpc))
        .map_err(|e| Error::Internal(e.to_string()))?;
    let start = Instant::now();
    let mut tasks = Vec::new();
    for i in 0..args.workers {
        let channel = channel
            .connect()
            .await
            .map_err(|e| Error::Internal(format!("connecting simulated worker {i}: {e}")))?;
        tasks.push(tokio::spawn(simulated_worker(
            c.clone(),
            channel,
            dataset_id,
            spec.points(),
            args.jobs_per_lease,
        )));
    }
    for task in tasks {
        task.await.map_err(|e| Error::Internal(e.to_string()))??;
    }
    let recorded = start.elapsed().as_secs_f64();
    loop {
        let view = dataset::view(&c.db, dataset_id).await?;
        if view.state == "completed" {
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let sealed = start.elapsed().as_secs_f64();
    let m = args.trajectories as f64;
    println!(
        "ingest: {} trajectories from {} simulated workers recorded in {recorded:.2} s = {:.0} trajectories/s; \
         all {} shards sealed after {sealed:.2} s = {:.0} trajectories/s",
        args.trajectories,
        args.workers,
        m / recorded,
        spec.shards(),
        m / sealed
    );
    served.stop();
    served.finished().await?;
    if temporary {
        std::fs::remove_dir_all(&data_dir).map_err(|e| Error::io(&data_dir, e))?;
    }
    Ok(())
}

async fn simulated_worker(
    c: Arc<Coordinator>,
    channel: tonic::transport::Channel,
    dataset_id: i64,
    points: usize,
    jobs_per_lease: u32,
) -> Result<()> {
    let token = BearerToken::new(Some(TOKEN)).map_err(|e| Error::Internal(e.to_string()))?;
    let mut client = fleet_proto::client(channel, token);
    let rpc = |e: tonic::Status| Error::Internal(format!("rpc: {e}"));
    let worker_id = client
        .register(RegisterRequest {
            version: Some(v1::Version {
                protocol: PROTOCOL_VERSION,
            }),
            host: "bench".into(),
            // Room for the leases it asks for at once.
            threads: jobs_per_lease.max(1),
            instance: String::new(),
        })
        .await
        .map_err(rpc)?
        .into_inner()
        .worker_id;
    loop {
        let jobs = client
            .lease(LeaseRequest {
                worker_id,
                max_jobs: jobs_per_lease,
            })
            .await
            .map_err(rpc)?
            .into_inner()
            .jobs;
        if jobs.is_empty() {
            let p = dataset::view(&c.db, dataset_id).await?.progress;
            if p.done + p.failed == p.total {
                return Ok(());
            }
            tokio::time::sleep(Duration::from_millis(5)).await;
            continue;
        }
        for job in jobs {
            let results = job
                .initial_states
                .iter()
                .map(|s| presolved(s, points))
                .collect();
            client
                .submit(SubmitRequest {
                    worker_id,
                    job_id: job.job_id,
                    lease_id: job.lease_id,
                    results,
                })
                .await
                .map_err(rpc)?;
        }
    }
}

/// The exact solution from x0 = target: hover there for T = 2 s at thrust m·g. Every defect
/// is zero, and J is the QOC cost of that constant thrust.
fn presolved(state: &v1::InitialState, points: usize) -> TrajectoryResult {
    let final_time = 2.0;
    let thrust = worker::dynamics::QuadcopterParams::default().hover_thrust();
    let t = (0..points)
        .map(|j| final_time * j as f64 / (points - 1) as f64)
        .collect();
    TrajectoryResult {
        trajectory_id: state.trajectory_id,
        status: SolveStatus::Converged as i32,
        cost: final_time * thrust * thrust,
        final_time,
        iterations: 12,
        attempts: 1,
        solve_ms: 10.0,
        t,
        x: state.x0.repeat(points),
        u: [thrust, 0.0].repeat(points),
    }
}
