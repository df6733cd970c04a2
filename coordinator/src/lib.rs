//! The fleet's coordinator: owns the job queues (SQLite) of solver workers and trainers,
//! the results (Parquet shards, trained models, evaluations) and the APIs (REST for people,
//! gRPC for workers and trainers). Workers and trainers are stateless; all state lives here
//! and survives restarts.

pub mod aggregation;
pub mod api;
pub mod auth;
pub mod bench;
pub mod cli;
pub mod config;
pub mod dataset;
pub mod error;
pub mod flights;
pub mod grpc;
pub mod idempotency;
pub mod ingest;
pub mod lease;
pub mod lifecycle;
pub mod metrics;
pub mod paths;
pub mod preset;
pub mod results;
pub mod shard;
pub mod solver_queue;
pub mod spec;
pub mod storage;
pub mod store;
pub mod sweep;
pub mod tables;
pub mod training_queue;

pub use config::Config;
pub use error::{Error, Result};

use spec::DatasetSpec;
use std::collections::HashMap;
use std::future::Future;
use std::net::SocketAddr;
use std::sync::{Arc, RwLock};
use store::Db;

/// The shared state behind both APIs.
pub struct Coordinator {
    pub db: Db,
    pub config: Config,
    pub auth: auth::Auth,
    /// When this process started; workers get one full timeout from here to reconnect.
    pub started_at_ms: i64,
    /// Specs never change after creation, so they are cached on first use.
    specs: RwLock<HashMap<i64, Arc<DatasetSpec>>>,
    /// The data directory's free space, against the reserve.
    pub storage: storage::Storage,
    ingest: ingest::Ingest,
    sealer: shard::Sealer,
}

impl Coordinator {
    /// Opens the database and starts the background tasks (ingest writer, sealer, lease
    /// sweeper); shards left complete but unsealed by a crash are sealed now.
    pub async fn open(config: Config) -> Result<Arc<Self>> {
        std::fs::create_dir_all(&config.data_dir).map_err(|e| Error::io(&config.data_dir, e))?;
        let db = Db::open(&paths::database(&config.data_dir)).await?;
        let (ingest, ingest_rx) = ingest::Ingest::channel();
        let (sealer, sealer_rx) = shard::Sealer::channel();
        let storage = storage::Storage::new(&config.data_dir, config.reserve_bytes);
        let c = Arc::new(Self {
            db,
            auth: auth::Auth::new(config.token.clone(), config.auth_reads)
                .loopback_hosts_only(config.token.is_none() && config.http_addr.ip().is_loopback()),
            config,
            started_at_ms: store::now_ms(),
            specs: RwLock::default(),
            storage,
            ingest,
            sealer,
        });
        tokio::spawn(ingest::run_writer(c.clone(), ingest_rx));
        tokio::spawn(shard::run_sealer(c.clone(), sealer_rx));
        tokio::spawn(lifecycle::run_sweeper(c.clone()));
        c.seal_completed(&shard::unsealed_complete(&c).await?);
        // Uploads of leases that a crash or stop left behind.
        training_queue::prune_uploads(&c).await?;
        Ok(c)
    }

    pub async fn spec(&self, dataset_id: i64) -> Result<Arc<DatasetSpec>> {
        if let Some(spec) = self.specs.read().expect("spec cache lock").get(&dataset_id) {
            return Ok(spec.clone());
        }
        let text: Option<String> = sqlx::query_scalar("SELECT spec FROM datasets WHERE id = ?")
            .bind(dataset_id)
            .fetch_optional(&self.db.read)
            .await?;
        let text = text.ok_or_else(|| Error::NotFound(format!("dataset {dataset_id}")))?;
        let spec = Arc::new(spec::from_stored::<DatasetSpec>(&text)?);
        self.specs
            .write()
            .expect("spec cache lock")
            .insert(dataset_id, spec.clone());
        Ok(spec)
    }

    pub(crate) fn seal_completed(&self, shards: &[(i64, i64)]) {
        for &(dataset_id, index) in shards {
            self.sealer.seal(dataset_id, index);
        }
    }
}

/// Where a running coordinator listens.
#[derive(Debug, Clone, Copy)]
pub struct Addresses {
    pub http: SocketAddr,
    pub grpc: SocketAddr,
}

/// Binds both listeners, opens the coordinator, reports the addresses through
/// `on_ready`, and serves until `shutdown` resolves.
pub async fn serve(
    config: Config,
    on_ready: impl FnOnce(Arc<Coordinator>, Addresses),
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<()> {
    let http = tokio::net::TcpListener::bind(config.http_addr)
        .await
        .map_err(|e| Error::io(config.http_addr.to_string(), e))?;
    let grpc = tokio::net::TcpListener::bind(config.grpc_addr)
        .await
        .map_err(|e| Error::io(config.grpc_addr.to_string(), e))?;
    let addresses = Addresses {
        http: http
            .local_addr()
            .map_err(|e| Error::io("http listener", e))?,
        grpc: grpc
            .local_addr()
            .map_err(|e| Error::io("grpc listener", e))?,
    };
    if config.token.is_none() {
        tracing::warn!(
            "no token configured: the REST and gRPC APIs are open to anyone who can reach them"
        );
    }
    let c = Coordinator::open(config).await?;
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    tokio::spawn(async move {
        shutdown.await;
        let _ = stop_tx.send(true);
    });
    let stopped = |mut rx: tokio::sync::watch::Receiver<bool>| async move {
        let _ = rx.wait_for(|stop| *stop).await;
    };
    let auth = c.auth.clone();
    let service = fleet_proto::v1::fleet_server::FleetServer::with_interceptor(
        grpc::FleetService {
            coordinator: c.clone(),
        },
        move |request| auth.check_grpc(request),
    );
    let auth = c.auth.clone();
    let training = fleet_proto::v1::training_server::TrainingServer::with_interceptor(
        grpc::TrainingService {
            coordinator: c.clone(),
        },
        move |request| auth.check_grpc(request),
    );
    let grpc_server = tonic::transport::Server::builder()
        .add_service(service)
        .add_service(training)
        .serve_with_incoming_shutdown(
            // An accepted socket keeps Nagle's algorithm unless told otherwise (the builder's
            // `tcp_nodelay` does not reach a listener of our own), and Nagle against the
            // worker's delayed ACK held each lease and submit for 40 ms: a QOC dataset
            // ran at 143 trajectories/s on two threads that solve 1,300.
            tonic::transport::server::TcpIncoming::from(grpc).with_nodelay(Some(true)),
            stopped(stop_rx.clone()),
        );
    let http_server =
        axum::serve(http, api::router(c.clone())).with_graceful_shutdown(stopped(stop_rx));
    tracing::info!(http = %addresses.http, grpc = %addresses.grpc, "coordinator listening");
    on_ready(c, addresses);
    let (grpc_result, http_result) = tokio::join!(grpc_server, http_server);
    grpc_result.map_err(|e| Error::Internal(format!("gRPC server: {e}")))?;
    http_result.map_err(|e| Error::io("http server", e))?;
    Ok(())
}

/// A coordinator served on this process's runtime, for the commands that drive it from the
/// inside (`standalone`, `bench-ingest`).
pub struct InProcess {
    pub coordinator: Arc<Coordinator>,
    pub addresses: Addresses,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    server: tokio::task::JoinHandle<Result<()>>,
}

impl InProcess {
    /// Serves `config` until `shutdown` resolves or [`InProcess::stop`] is called. What
    /// stopped it from starting (a port in use, a bad database) is the error returned.
    pub async fn start(
        config: Config,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> Result<Self> {
        let (ready_tx, ready_rx) = tokio::sync::oneshot::channel();
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let server = tokio::spawn(serve(
            config,
            move |c, addresses| {
                let _ = ready_tx.send((c, addresses));
            },
            async move {
                tokio::select! {
                    _ = shutdown => {}
                    _ = stop_rx => {}
                }
            },
        ));
        match ready_rx.await {
            Ok((coordinator, addresses)) => Ok(Self {
                coordinator,
                addresses,
                stop: Some(stop_tx),
                server,
            }),
            Err(_) => Err(Self::joined(server.await).err().unwrap_or_else(|| {
                Error::Internal("the coordinator stopped before it listened".into())
            })),
        }
    }

    /// Asks both servers to stop; [`InProcess::finished`] then returns once they have.
    pub fn stop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
    }

    /// Waits until the servers stop (after [`InProcess::stop`] or the shutdown future).
    pub async fn finished(self) -> Result<()> {
        // Dropping the stop sender would stop the servers, so it lives until they have.
        let Self { stop, server, .. } = self;
        let result = Self::joined(server.await);
        drop(stop);
        result
    }

    fn joined(joined: std::result::Result<Result<()>, tokio::task::JoinError>) -> Result<()> {
        joined.map_err(|e| Error::Internal(format!("coordinator task: {e}")))?
    }
}
