//! Generated gRPC types for the coordinator ⇄ worker/trainer protocol (`proto/fleet.proto`).

use tonic::metadata::AsciiMetadataValue;
use tonic::service::Interceptor;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;

/// Version of `fleet.proto` this build speaks; peers with another are refused at registration.
pub const PROTOCOL_VERSION: u32 = 1;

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

/// This machine's host name, as peers report it when they register.
pub fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_owned())
        .ok()
        .filter(|h| !h.is_empty())
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_else(|| "unknown".to_owned())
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
