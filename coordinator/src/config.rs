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
    /// REST API address [default: 0.0.0.0:8080 with a token, 127.0.0.1:8080 without].
    #[arg(long, env = "COORDINATOR_HTTP_ADDR")]
    pub http_addr: Option<SocketAddr>,
    /// gRPC address for workers [default: 0.0.0.0:50051 with a token, 127.0.0.1:50051 without].
    #[arg(long, env = "COORDINATOR_GRPC_ADDR")]
    pub grpc_addr: Option<SocketAddr>,
    /// Serve a non-loopback address without a token: anyone who can reach it may then create
    /// and cancel work and feed results to the fleet.
    #[arg(long, env = "COORDINATOR_INSECURE_NO_AUTH")]
    pub insecure_no_auth: bool,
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
    /// Free space (MiB) the data directory keeps: below it results are refused (workers keep
    /// them and retry) and no jobs are leased, until space is freed. It is the room that
    /// sealing complete shards and the queue's own bookkeeping still need.
    #[arg(long, env = "COORDINATOR_RESERVE_MB", default_value_t = 64.0)]
    pub reserve_mb: f64,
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
    /// Free bytes below which the data directory is short (see `crate::storage`).
    pub reserve_bytes: u64,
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
        if !(self.reserve_mb.is_finite() && self.reserve_mb >= 0.0) {
            return Err(crate::Error::invalid(
                "reserve-mb",
                format!("{} is not a size in MiB (0 or more)", self.reserve_mb),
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
        let http_addr = listen_addr(
            "http-addr",
            self.http_addr,
            8080,
            &token,
            self.insecure_no_auth,
        )?;
        let grpc_addr = listen_addr(
            "grpc-addr",
            self.grpc_addr,
            50051,
            &token,
            self.insecure_no_auth,
        )?;
        Ok(Config {
            data_dir: self.data_dir,
            http_addr,
            grpc_addr,
            token,
            auth_reads: self.auth_reads,
            lease_timeout: seconds("lease-timeout-s", self.lease_timeout_s)?,
            worker_timeout,
            poll_interval,
            max_attempts: self.max_attempts,
            max_trajectories: self.max_trajectories,
            reserve_bytes: (self.reserve_mb * 1024.0 * 1024.0) as u64,
        })
    }
}

/// Where to listen: every interface with a token, loopback only without one (nothing would
/// authenticate the callers). A non-loopback address without a token is refused unless
/// `--insecure-no-auth` says that is meant.
fn listen_addr(
    field: &str,
    given: Option<SocketAddr>,
    port: u16,
    token: &Option<String>,
    insecure_no_auth: bool,
) -> crate::Result<SocketAddr> {
    use std::net::{IpAddr, Ipv4Addr};
    let open = token.is_some() || insecure_no_auth;
    let addr = given.unwrap_or_else(|| {
        let ip = if token.is_some() {
            Ipv4Addr::UNSPECIFIED
        } else {
            Ipv4Addr::LOCALHOST
        };
        SocketAddr::new(IpAddr::V4(ip), port)
    });
    if !addr.ip().is_loopback() && !open {
        return Err(crate::Error::invalid(
            field,
            format!(
                "{addr} is reachable from other machines and no token is set: give one with \
                 --token-file, listen on 127.0.0.1, or pass --insecure-no-auth"
            ),
        ));
    }
    Ok(addr)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn resolve(given: Option<&str>, token: bool, insecure: bool) -> crate::Result<SocketAddr> {
        let token = token.then(|| "t".to_owned());
        listen_addr(
            "http-addr",
            given.map(|a| a.parse().unwrap()),
            8080,
            &token,
            insecure,
        )
    }

    #[test]
    fn without_a_token_only_loopback_is_served_unless_insecure_is_asked_for() {
        assert_eq!(
            resolve(None, false, false).unwrap().to_string(),
            "127.0.0.1:8080"
        );
        assert_eq!(
            resolve(None, true, false).unwrap().to_string(),
            "0.0.0.0:8080"
        );
        assert!(resolve(Some("[::1]:9"), false, false).is_ok());
        let refused = resolve(Some("0.0.0.0:9"), false, false).unwrap_err();
        assert!(refused.to_string().contains("http-addr"), "{refused}");
        assert!(resolve(Some("0.0.0.0:9"), false, true).is_ok());
        assert!(resolve(Some("192.168.1.2:9"), true, false).is_ok());
    }
}
