//! Settings of `coordinator serve` and `standalone`: flags, then environment variables, then
//! an optional TOML file (`--config`), in that order of precedence.

use clap::Args;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

#[derive(Debug, Clone, Args)]
pub struct ServeArgs {
    /// TOML file of settings, keyed by the long flag names with `_` for `-` (e.g.
    /// `data_dir = "/var/lib/fleet"`, `lease_timeout_s = 300`); flags and environment
    /// variables override it.
    #[arg(long, env = "COORDINATOR_CONFIG")]
    pub config: Option<PathBuf>,
    /// Directory for the database and the shards.
    #[arg(long, env = "COORDINATOR_DATA_DIR", default_value = "./data")]
    pub data_dir: PathBuf,
    /// REST API address.
    #[arg(long, env = "COORDINATOR_HTTP_ADDR", default_value = "0.0.0.0:8080")]
    pub http_addr: SocketAddr,
    /// gRPC address for workers.
    #[arg(long, env = "COORDINATOR_GRPC_ADDR", default_value = "0.0.0.0:50051")]
    pub grpc_addr: SocketAddr,
    /// File holding the shared token (surrounding whitespace ignored).
    #[arg(long, env = "COORDINATOR_TOKEN_FILE", conflicts_with = "token")]
    pub token_file: Option<PathBuf>,
    /// The shared token itself. Without a token or token file, nothing is authenticated.
    #[arg(long, env = "COORDINATOR_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// Require the token for REST reads too (mutating calls always need it).
    #[arg(long, env = "COORDINATOR_AUTH_READS")]
    pub auth_reads: bool,
    /// A lease not finished within this many seconds returns its job to the queue.
    #[arg(long, env = "COORDINATOR_LEASE_TIMEOUT_S", default_value_t = 120.0)]
    pub lease_timeout_s: f64,
    /// A worker silent for this many seconds is lost and its leases are released.
    #[arg(long, env = "COORDINATOR_WORKER_TIMEOUT_S", default_value_t = 10.0)]
    pub worker_timeout_s: f64,
    /// How often workers are told to poll when they have nothing to ask for.
    #[arg(long, env = "COORDINATOR_POLL_INTERVAL_MS", default_value_t = 1000)]
    pub poll_interval_ms: u32,
    /// Failed attempts after which a job is recorded as failed.
    #[arg(long, env = "COORDINATOR_MAX_ATTEMPTS", default_value_t = 3)]
    pub max_attempts: u32,
    /// Largest number of trajectories one dataset may ask for.
    #[arg(
        long,
        env = "COORDINATOR_MAX_TRAJECTORIES",
        default_value_t = 1_000_000
    )]
    pub max_trajectories: u64,
}

/// Validated settings.
#[derive(Debug, Clone)]
pub struct Config {
    pub data_dir: PathBuf,
    pub http_addr: SocketAddr,
    pub grpc_addr: SocketAddr,
    pub token: Option<String>,
    pub auth_reads: bool,
    pub lease_timeout: Duration,
    pub worker_timeout: Duration,
    pub poll_interval: Duration,
    pub max_attempts: u32,
    pub max_trajectories: u64,
}

impl ServeArgs {
    pub fn into_config(self) -> crate::Result<Config> {
        let token = match (&self.token_file, self.token) {
            (Some(path), _) => Some(crate::auth::read_token_file(path)?),
            (None, Some(token)) => Some(crate::auth::check_token("token", token)?),
            (None, None) => None,
        };
        let seconds = |field: &str, s: f64| {
            if s.is_finite() && s > 0.0 {
                Ok(Duration::from_secs_f64(s))
            } else {
                Err(crate::Error::invalid(
                    field,
                    format!("{s} is not a positive number of seconds"),
                ))
            }
        };
        if self.max_attempts == 0 {
            return Err(crate::Error::invalid("max-attempts", "must be at least 1"));
        }
        if self.poll_interval_ms == 0 {
            return Err(crate::Error::invalid(
                "poll-interval-ms",
                "must be at least 1",
            ));
        }
        let worker_timeout = seconds("worker-timeout-s", self.worker_timeout_s)?;
        let poll_interval = Duration::from_millis(self.poll_interval_ms.into());
        if worker_timeout <= poll_interval {
            return Err(crate::Error::invalid(
                "worker-timeout-s",
                "must be longer than the poll interval, or every worker is lost between polls",
            ));
        }
        Ok(Config {
            data_dir: self.data_dir,
            http_addr: self.http_addr,
            grpc_addr: self.grpc_addr,
            token,
            auth_reads: self.auth_reads,
            lease_timeout: seconds("lease-timeout-s", self.lease_timeout_s)?,
            worker_timeout,
            poll_interval,
            max_attempts: self.max_attempts,
            max_trajectories: self.max_trajectories,
        })
    }
}
