//! Generated gRPC types for the coordinator ⇄ worker/trainer protocol (`proto/fleet.proto`).

use tonic::metadata::AsciiMetadataValue;
use tonic::service::Interceptor;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;

/// Version of `fleet.proto` this build speaks; peers with another are refused at registration.
pub const PROTOCOL_VERSION: u32 = 2;

pub mod v1 {
    tonic::include_proto!("fleet.v1");
}

/// Client-side auth: sends the fleet's shared token as `authorization: Bearer <token>`.
#[derive(Debug, Clone, Default)]
pub struct BearerToken(Option<AsciiMetadataValue>);

impl BearerToken {
    /// `None` when the coordinator runs without a token. Fails for a token that cannot be a
    /// header value (not visible ASCII).
    pub fn new(token: Option<&str>) -> Result<Self, tonic::metadata::errors::InvalidMetadataValue> {
        token
            .map(|t| format!("Bearer {t}").parse())
            .transpose()
            .map(Self)
    }
}

impl Interceptor for BearerToken {
    fn call(
        &mut self,
        mut request: tonic::Request<()>,
    ) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(value) = &self.0 {
            request
                .metadata_mut()
                .insert("authorization", value.clone());
        }
        Ok(request)
    }
}

/// Longest failure reason the coordinator accepts, in bytes.
pub const MAX_REASON_BYTES: usize = 1024;

/// `reason` cut to [`MAX_REASON_BYTES`] at a character boundary, so a long message (a
/// solver's panic, a refusal quoting the coordinator) still gets reported.
pub fn fit_reason(mut reason: String) -> String {
    if reason.len() > MAX_REASON_BYTES {
        let mut end = MAX_REASON_BYTES;
        while !reason.is_char_boundary(end) {
            end -= 1;
        }
        reason.truncate(end);
    }
    reason
}

/// A fresh id for this process's registrations (`RegisterRequest.instance`): 64 bits from
/// the standard library's per-process random hash keys, which need no RNG dependency.
pub fn instance_id() -> String {
    use std::hash::{BuildHasher, Hasher};
    let mut hasher = std::collections::hash_map::RandomState::new().build_hasher();
    hasher.write_u32(std::process::id());
    format!("{:016x}", hasher.finish())
}

/// This machine's host name, as peers report it when they register.
pub fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_owned())
        .ok()
        .filter(|h| !h.is_empty())
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_else(|| "unknown".to_owned())
}

/// Resolves on the first SIGTERM or ctrl-c after the call (ctrl-c only where a SIGTERM
/// handler cannot be installed). A signal is seen only by listeners that exist when it
/// arrives, so a loop that must not miss one holds a [`shutdown_flag`] instead of calling
/// this again and again.
pub async fn shutdown_signal() {
    let Ok(mut term) = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
    else {
        let _ = tokio::signal::ctrl_c().await;
        return;
    };
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {}
        _ = term.recv() => {}
    }
}

/// A flag that turns true on the first SIGTERM or ctrl-c from now on and stays true, fed by
/// one listener task on the current runtime: `flag.wait_for(|stop| *stop)` at any point
/// later still sees a signal that came in between.
pub fn shutdown_flag() -> tokio::sync::watch::Receiver<bool> {
    use tokio::signal::unix::{SignalKind, signal};
    let (tx, rx) = tokio::sync::watch::channel(false);
    // Registered now rather than when the task first runs, so that a signal arriving in
    // between is caught instead of taking the default action (ending the process).
    let handlers = signal(SignalKind::terminate()).and_then(|term| {
        let interrupt = signal(SignalKind::interrupt())?;
        Ok((term, interrupt))
    });
    tokio::spawn(async move {
        match handlers {
            Ok((mut term, mut interrupt)) => {
                tokio::select! {
                    _ = term.recv() => {}
                    _ = interrupt.recv() => {}
                }
            }
            Err(_) => shutdown_signal().await,
        }
        let _ = tx.send(true);
    });
    rx
}

/// Exponential backoff between attempts to reach the coordinator: 100 ms, doubling, at most
/// 5 s, back to 100 ms once a session is established.
#[derive(Debug, Clone)]
pub struct Backoff {
    next: std::time::Duration,
}

impl Backoff {
    const MIN: std::time::Duration = std::time::Duration::from_millis(100);
    const MAX: std::time::Duration = std::time::Duration::from_secs(5);

    /// The pause before the next attempt; each call doubles the one after.
    pub fn next_delay(&mut self) -> std::time::Duration {
        let delay = self.next;
        self.next = (delay * 2).min(Self::MAX);
        delay
    }

    pub fn reset(&mut self) {
        self.next = Self::MIN;
    }
}

impl Default for Backoff {
    fn default() -> Self {
        Self { next: Self::MIN }
    }
}

/// The fleet's shared token from a file, surrounding whitespace ignored.
pub fn read_token_file(path: &std::path::Path) -> std::io::Result<String> {
    std::fs::read_to_string(path).map(|t| t.trim().to_owned())
}

/// Why a peer's connection settings are unusable.
#[derive(Debug)]
pub enum ConnectError {
    TokenFile(std::path::PathBuf, std::io::Error),
    /// A bad flag: its name and why.
    Invalid(&'static str, String),
}

/// The coordinator's endpoint (lazily connected, 5 s connect timeout) and the bearer token
/// from `token_file`, as every fleet peer (worker, trainer) needs them.
pub fn connection(
    url: &str,
    token_file: Option<&std::path::Path>,
) -> Result<(tonic::transport::Endpoint, BearerToken), ConnectError> {
    let token = token_file
        .map(|path| read_token_file(path).map_err(|e| ConnectError::TokenFile(path.to_owned(), e)))
        .transpose()?;
    let bearer = BearerToken::new(token.as_deref()).map_err(|_| {
        ConnectError::Invalid("token-file", "the token must be visible ASCII".into())
    })?;
    let endpoint = tonic::transport::Endpoint::from_shared(url.to_owned())
        .map_err(|e| ConnectError::Invalid("coordinator", format!("{url:?} is not a URL: {e}")))?
        .connect_timeout(std::time::Duration::from_secs(5));
    Ok((endpoint, bearer))
}

/// A fleet client that authenticates every call.
pub type FleetClient = v1::fleet_client::FleetClient<InterceptedService<Channel, BearerToken>>;

pub fn client(channel: Channel, token: BearerToken) -> FleetClient {
    v1::fleet_client::FleetClient::with_interceptor(channel, token)
}

/// A training-fleet client that authenticates every call.
pub type TrainingClient =
    v1::training_client::TrainingClient<InterceptedService<Channel, BearerToken>>;

pub fn training_client(channel: Channel, token: BearerToken) -> TrainingClient {
    v1::training_client::TrainingClient::with_interceptor(channel, token)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    /// The current-thread runtime cannot run the listener task before the signal lands, so
    /// this is the window between the call and the task's first poll.
    #[tokio::test]
    async fn a_sigterm_before_the_listener_task_runs_still_sets_the_flag() {
        let mut flag = shutdown_flag();
        let sent = std::process::Command::new("kill")
            .args(["-TERM", &std::process::id().to_string()])
            .status()
            .expect("kill runs");
        assert!(sent.success());
        tokio::time::timeout(Duration::from_secs(10), flag.wait_for(|stop| *stop))
            .await
            .expect("the flag is set within 10 s")
            .expect("the listener task is alive");
    }

    #[test]
    fn a_long_reason_is_cut_at_a_character_boundary() {
        let cut = fit_reason("é".repeat(MAX_REASON_BYTES));
        assert_eq!(cut.len(), MAX_REASON_BYTES);
        assert!(cut.chars().all(|c| c == 'é'));
        assert_eq!(fit_reason("short".into()), "short");
    }

    #[test]
    fn backoff_doubles_to_its_cap_and_resets() {
        let mut b = Backoff::default();
        let delays: Vec<_> = (0..8).map(|_| b.next_delay().as_millis()).collect();
        assert_eq!(delays, [100, 200, 400, 800, 1600, 3200, 5000, 5000]);
        b.reset();
        assert_eq!(b.next_delay(), Duration::from_millis(100));
    }
}
