//! The client a robot links: the generated stub over a tonic channel with
//! connection options (TLS, mutual TLS, a bearer token, a deadline) and
//! the retry policy of the README. Requests are the wire types of
//! [`alc_wire`], re-exported here as [`proto`]; `alc-formats` builds them
//! from g2o/TORO and ROS map files.
//!
//! ```
//! # #[tokio::main(flavor = "current_thread")]
//! # async fn main() -> Result<(), Box<dyn std::error::Error>> {
//! # let server = alc_test_support::TestServer::start().await;
//! # let url = format!("http://{}", server.addr);
//! use alc_client::{Client, ClientConfig, proto};
//! use proto::compute_target_response::Outcome;
//! // A robot's graph, map and lighthouses: here the paper's Fig. 1 loop.
//! let request: proto::ComputeTargetRequest = alc_scenarios::fig1_loop();
//! let mut client = Client::connect(ClientConfig::new(url)).await?; // e.g. "http://localhost:50051"
//! let response = client.compute_target(request.clone()).await?;
//! let Some(Outcome::Target(target)) = &response.outcome else { panic!("no target: {:?}", response.outcome) };
//! assert!(!target.member_keyframe_ids.is_empty());
//! // Whether to go there now, 5 minutes after the last loop closure.
//! let trigger = client.should_trigger(request.should_trigger_request(300.0)).await?;
//! assert!(trigger.plan.is_some());
//! # Ok(()) }
//! ```
//!
//! # Sending the state by reference
//!
//! A robot plans again and again on a map and a graph that change little
//! between calls. A [`Session`] wraps a [`Client`] and takes the same full
//! requests, but once the server has answered one it sends the next as a
//! reference to that state (the digests of the response) plus what changed:
//! the map's changed cells and growth ([`map_update`]), the graph's new and
//! moved keyframes, new edges and new lighthouses ([`graph_update`]).
//!
//! ```
//! # #[tokio::main(flavor = "current_thread")]
//! # async fn main() -> Result<(), Box<dyn std::error::Error>> {
//! # let server = alc_test_support::TestServer::start().await;
//! # let url = format!("http://{}", server.addr);
//! use alc_client::{Client, ClientConfig, Session};
//! let mut session = Session::new(Client::connect(ClientConfig::new(url)).await?);
//! let mut slam = || alc_scenarios::fig1_loop(); // the robot's full state at each call
//! let first = session.compute_target(slam()).await?;
//! let second = session.compute_target(slam()).await?; // sent by reference
//! assert_eq!(first.outcome, second.outcome);
//! assert_eq!((session.stats().calls, session.stats().map_references, session.stats().misses), (2, 1, 0));
//! # Ok(()) }
//! ```
//!
//! * The answers are those of the full requests: an update rebuilds the
//!   new state on the server bit for bit, or it is not sent (the map
//!   shrank, keyframes were dropped or reordered, ...: then the full part
//!   goes).
//! * The session holds a copy of the last map, graph and lighthouses the
//!   server answered on, to diff the next request against: it costs the
//!   size of the map and of the graph in the robot's memory.
//!   [`Session::with_references`]`(client, false)` holds nothing and sends
//!   every request in full.
//! * A miss (a server that does not hold the referenced state: evicted,
//!   restarted, another replica) answers `FAILED_PRECONDITION` with reason
//!   [`MAP_NOT_FOUND`](proto::status::REASON_MAP_NOT_FOUND) or
//!   [`GRAPH_NOT_FOUND`](proto::status::REASON_GRAPH_NOT_FOUND); the
//!   session forgets what it holds and sends the full request once more,
//!   so the caller sees the answer, not the miss. It costs one round trip.
//! * Each replica holds only the states it answered on. Behind a balancer
//!   that spreads calls over replicas, set [`ClientConfig::robot_id`]: it
//!   goes with every call as [`ROBOT_ID_HEADER`] metadata, for a balancer
//!   that hashes on it (docker/envoy.yaml) to keep sending the robot to
//!   the same replica. Without affinity the answers are the same, with a
//!   miss (and a full resend) whenever a call lands on another replica.
//! * [`Session::stats`] counts calls, references, misses and the bytes
//!   sent and received.
//!
//! # Calibrating P_LC from the robot's own trips
//!
//! Each target the service proposes carries its member keyframes' view
//! scores and `l_-` (`Candidate.members`) and the `P_LC` it predicted. An
//! [`AttemptLog`] keeps them while the robot drives there and records
//! whether a loop closed; it appends each finished trip to a JSON Lines
//! file (the format `alc calibrate` reads, docs/design/calibration.md) and
//! turns the log into a `CalibrateLoopClosure` request, whose fitted
//! parameters [`apply_calibration`] puts into the robot's.
//!
//! ```
//! # #[tokio::main(flavor = "current_thread")]
//! # async fn main() -> Result<(), Box<dyn std::error::Error>> {
//! # let server = alc_test_support::TestServer::start().await;
//! # let url = format!("http://{}", server.addr);
//! # let dir = std::env::temp_dir().join(format!("alc-client-doctest-{}", std::process::id()));
//! # std::fs::create_dir_all(&dir)?;
//! # let path = dir.join("attempts.jsonl");
//! # let drive_and_ask_the_slam = |_: &[alc_client::proto::Point2D]| true;
//! use alc_client::{AttemptLog, Client, ClientConfig, apply_calibration, proto};
//! use proto::compute_target_response::Outcome;
//! let mut client = Client::connect(ClientConfig::new(url)).await?;
//! let mut parameters = proto::PlannerParameters::default(); // what the robot plans with
//! let mut log = AttemptLog::open(&path)?; // earlier runs' trips, or none yet
//! for _trip in 0..3 {
//!     let request = proto::ComputeTargetRequest { parameters: Some(parameters), ..alc_scenarios::fig1_loop() };
//!     let plan = client.compute_target(request).await?;
//!     let Some(Outcome::Target(target)) = &plan.outcome else { continue };
//!     let ticket = log.propose(target)?; // setting off
//!     let closed = drive_and_ask_the_slam(&plan.path); // there: did a loop close?
//!     log.resolve(ticket, closed)?;
//!     log.append(&path)?; // one line per trip, synced
//! }
//! let calibration = client.calibrate_loop_closure(log.calibrate_request(Some(&parameters))).await?;
//! apply_calibration(&mut parameters, calibration.parameters.as_ref().expect("always set"));
//! assert!(parameters.view_score_gain.is_some() && parameters.loop_closure_length_scale.is_some());
//! // The next plans use the fitted P_LC; the file keeps the trips for the next fit.
//! assert_eq!(AttemptLog::load(&path)?.len(), 3);
//! # std::fs::remove_dir_all(&dir)?;
//! # Ok(()) }
//! ```
//!
//! * Only an EVALUATED candidate (a response's target) has members:
//!   [`AttemptLog::propose`] refuses others. A trip that ends without an
//!   outcome (cancelled, another target chosen) is
//!   [abandoned](AttemptLog::abandon), not resolved; trips under way are
//!   never written.
//! * The attempts' members do not depend on `c_v` and `c_l`, so old
//!   attempts stay valid after a new fit; the prior is centred on the
//!   parameters in use. Logs of robots of the same kind pool
//!   ([`AttemptLog::merge`]); [`AttemptLog::calibrate_request_newest`]
//!   keeps a large log within the server's `--max-attempts` and
//!   `--max-attempt-members`.
//!
//! It must not depend on the server, the planning core, the simulator,
//! the renderer or the file formats: only the wire types, tonic's channel,
//! prost, tokio's timer and serde_json (for the attempt log).

pub use alc_wire as proto;

mod attempts;
mod diff;
mod session;
pub use attempts::{Attempt, AttemptError, AttemptLog, LogError, SERVER_MAX_ATTEMPT_MEMBERS, SERVER_MAX_ATTEMPTS, Ticket, apply_calibration};
pub use diff::{DIFF_BAND_ROWS, MERGE_CELLS, graph_update, map_update};
pub use session::{Session, SessionStats};

use proto::active_loop_closure_client::ActiveLoopClosureClient;
use tonic_types::StatusExt;
use std::future::Future;
use std::time::Duration;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint, Identity};

/// The server the CLI talks to when none is given.
pub const DEFAULT_SERVER: &str = "http://localhost:50051";

/// HTTP/2 flow-control window of each stream and of the connection,
/// bytes: large enough that a multi-megabyte map goes out without waiting
/// for window updates on a link with some latency.
pub const WINDOW_BYTES: u32 = 8 * 1024 * 1024;

/// TLS material for the connection, PEM-encoded.
#[derive(Clone, Default)]
pub struct ClientTls {
    /// CA certificate that signed the server's certificate. `None`: the
    /// operating system's roots are not loaded, so this is needed for any
    /// server whose CA is not compiled in (always, for a private fleet CA).
    pub ca: Option<Vec<u8>>,
    /// Client certificate chain and key, for mutual TLS.
    pub identity: Option<(Vec<u8>, Vec<u8>)>,
    /// The name the server's certificate must carry. Default: the host of
    /// the endpoint.
    pub domain: Option<String>,
}

impl std::fmt::Debug for ClientTls {
    /// Never prints the key.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ClientTls")
            .field("ca", &self.ca.is_some())
            .field("mutual", &self.identity.is_some())
            .field("domain", &self.domain)
            .finish()
    }
}

/// When and how often a failed call is tried again: exponential backoff
/// from `initial_backoff`, doubling up to `max_backoff`, for at most
/// `max_attempts` tries in all. Only [`retryable`] failures are retried;
/// every RPC of the service is idempotent, so a retry is always safe.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RetryPolicy {
    /// Tries in all, including the first (1: never retry).
    pub max_attempts: u32,
    /// Wait before the second try.
    pub initial_backoff: Duration,
    /// Longest wait between tries.
    pub max_backoff: Duration,
}

impl Default for RetryPolicy {
    /// The README's policy: 5 tries, 10 ms doubling, at most 1 s apart.
    fn default() -> Self {
        Self { max_attempts: 5, initial_backoff: Duration::from_millis(10), max_backoff: Duration::from_secs(1) }
    }
}

impl RetryPolicy {
    /// Never retry.
    pub fn none() -> Self {
        Self { max_attempts: 1, ..Self::default() }
    }

    /// The wait after failed try number `attempt` (1-based).
    pub fn backoff(&self, attempt: u32) -> Duration {
        let doubled = self.initial_backoff.saturating_mul(1u32.checked_shl(attempt.saturating_sub(1)).unwrap_or(u32::MAX));
        doubled.min(self.max_backoff)
    }

    /// The wait after failed try number `attempt` when the server asked for
    /// `hint` (its `RetryInfo`): the longer of the two, still at most
    /// `max_backoff`.
    pub fn wait(&self, attempt: u32, hint: Option<Duration>) -> Duration {
        self.backoff(attempt).max(hint.unwrap_or_default()).min(self.max_backoff)
    }
}

/// How to reach a server.
#[derive(Clone, Debug)]
pub struct ClientConfig {
    /// `host:port` or `http://host:port` (plaintext), or
    /// `https://host:port` (TLS); see [`endpoint_uri`].
    pub endpoint: String,
    /// TLS options; required for `https://` endpoints, since the client
    /// trusts no CA by default.
    pub tls: Option<ClientTls>,
    /// Sent as `authorization: Bearer <token>` with every planning call.
    pub token: Option<String>,
    /// Deadline of each try (sent as `grpc-timeout`). Default 60 s.
    pub timeout: Option<Duration>,
    /// Longest wait for a connection. Default 5 s.
    pub connect_timeout: Duration,
    /// Retries of [`retryable`] failures.
    pub retry: RetryPolicy,
    /// Largest message sent or received, bytes. Default: the server's
    /// default, [`proto::MAX_MESSAGE_BYTES`].
    pub max_message_bytes: usize,
    /// How requests are compressed (`grpc-encoding`); `None` sends them
    /// as they are. Default zstd: large maps and pose graphs compress well
    /// (docs/results/benchmarks.md has the ratios). Responses come
    /// compressed the same way (the client accepts zstd and gzip).
    pub compression: Option<Compression>,
    /// Sent as [`ROBOT_ID_HEADER`]` : <id>` metadata with every planning
    /// call, for a load balancer that routes by consistent hashing on it
    /// (Envoy's `RING_HASH`, Istio's `consistentHash.httpHeaderName`): each
    /// robot then keeps reaching the replica that holds its map and graph,
    /// and a [`Session`]'s references hit. Without it, or behind a balancer
    /// that ignores it, the answers are the same, with more misses (full
    /// resends). The server itself ignores it. Default `None`.
    pub robot_id: Option<String>,
}

/// The metadata key [`ClientConfig::robot_id`] is sent under.
pub const ROBOT_ID_HEADER: &str = "x-robot-id";

/// A compression of gRPC messages that alc servers accept and send.
pub use tonic::codec::CompressionEncoding as Compression;

impl ClientConfig {
    /// Defaults for `endpoint`: no TLS, no token, 60 s deadline, the
    /// README's retry policy, zstd.
    pub fn new(endpoint: impl Into<String>) -> Self {
        Self {
            endpoint: endpoint.into(),
            tls: None,
            token: None,
            timeout: Some(Duration::from_secs(60)),
            connect_timeout: Duration::from_secs(5),
            retry: RetryPolicy::default(),
            max_message_bytes: proto::MAX_MESSAGE_BYTES,
            compression: Some(Compression::Zstd),
            robot_id: None,
        }
    }
}

/// Why a client could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// The endpoint is neither `host:port` nor an `http://` or `https://`
    /// URI.
    #[error("server address {endpoint:?}: {reason} (expected host:port such as localhost:50051, or http://host:port, or https://host:port for TLS)")]
    Endpoint {
        /// As given.
        endpoint: String,
        /// The parser's reason.
        reason: String,
    },
    /// The TLS options are inconsistent with the endpoint.
    #[error("server {endpoint}: {reason}")]
    Tls {
        /// As given.
        endpoint: String,
        /// What is wrong.
        reason: String,
    },
    /// The token cannot be sent as a header value.
    #[error("the token is not a valid header value (printable ASCII only)")]
    Token,
    /// The robot id cannot be sent as a header value.
    #[error("the robot id is not a valid header value (printable ASCII only)")]
    RobotId,
}

/// The URI of a server address as people write it: `host:port` (the form
/// grpcurl, `alc-server --listen` and the Python client use) is plaintext,
/// `http://host:port`; `http://` and `https://` URIs are taken as they are.
/// The host may be a name, an IPv4 address or a bracketed IPv6 address
/// (`[::1]:50051`). Anything else is [`ClientError::Endpoint`] saying what
/// is wrong: another scheme, no port, a port that is not a number in
/// 1..=65535, no host, spaces, a path.
pub fn endpoint_uri(address: &str) -> Result<String, ClientError> {
    let error = |reason: String| ClientError::Endpoint { endpoint: address.to_string(), reason };
    if address.is_empty() {
        return Err(error("empty".into()));
    }
    if let Some(c) = address.chars().find(|c| c.is_whitespace() || c.is_control()) {
        return Err(error(format!("contains {c:?}")));
    }
    if let Some((scheme, rest)) = address.split_once("://") {
        if !matches!(scheme, "http" | "https") {
            return Err(error(format!("unsupported scheme {scheme:?}: use http:// (plaintext) or https:// (TLS)")));
        }
        let authority = rest.split_once('/').map_or(rest, |(a, _)| a);
        if authority.is_empty() {
            return Err(error("no host after the scheme".into()));
        }
        let uri: tonic::codegen::http::Uri = address.parse().map_err(|e| error(format!("not a URI: {e}")))?;
        if uri.host().is_none_or(str::is_empty) {
            return Err(error("no host".into()));
        }
        return Ok(address.to_string());
    }
    let Some((host, port)) = address.rsplit_once(':') else {
        return Err(error("no port: write host:port".into()));
    };
    if host.is_empty() {
        return Err(error("no host before the port".into()));
    }
    let ipv6 = host.starts_with('[') && host.ends_with(']') && host[1..host.len() - 1].parse::<std::net::Ipv6Addr>().is_ok();
    if !ipv6 && (host.contains(':') || host.contains('[') || host.contains(']')) {
        return Err(error("an IPv6 address goes in brackets, as in [::1]:50051".into()));
    }
    if !ipv6 && !host.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '-' | '_')) {
        return Err(error(format!("{host:?} is not a host name or address")));
    }
    match port.parse::<u16>() {
        Ok(p) if p > 0 => Ok(format!("http://{host}:{p}")),
        _ => Err(error(format!("port {port:?} is not a number in 1..=65535"))),
    }
}

/// Whether a failed call should be tried again: `UNAVAILABLE` (no server
/// there, or it is shutting down), `RESOURCE_EXHAUSTED` from load shedding
/// (the server is full; a later try or another replica may have room), or a
/// connection that broke under the call (tonic reports `UNKNOWN` with the
/// transport, HTTP/2 I/O or GOAWAY error as its source: a replica killed
/// while it sent its answer). Planning calls change nothing on the server
/// but its cache, so trying one again is safe. Never `INVALID_ARGUMENT`
/// and the like: the same request fails the same way.
///
/// Shedding is told from a request over a size limit (also
/// `RESOURCE_EXHAUSTED`, but not worth repeating) by the status details:
/// a `google.rpc.ErrorInfo` with reason
/// [`REASON_OVERLOADED`](proto::status::REASON_OVERLOADED), never by the
/// message text.
pub fn retryable(s: &tonic::Status) -> bool {
    match s.code() {
        tonic::Code::Unavailable => return true,
        tonic::Code::ResourceExhausted => return reason(s).as_deref() == Some(proto::status::REASON_OVERLOADED),
        _ => {}
    }
    let mut source = std::error::Error::source(s);
    while let Some(e) = source {
        if e.is::<tonic::transport::Error>() || e.is::<std::io::Error>() {
            return true;
        }
        // h2 keeps the I/O error of a broken connection inside its own
        // error, without exposing it as the source.
        if let Some(h2) = e.downcast_ref::<h2::Error>()
            && (h2.is_io() || h2.is_go_away())
        {
            return true;
        }
        source = e.source();
    }
    false
}

/// The reason of the status's `google.rpc.ErrorInfo`, when it has one from
/// alc's [domain](proto::status::ERROR_DOMAIN).
pub fn reason(s: &tonic::Status) -> Option<String> {
    let details = s.get_error_details();
    let info = details.error_info()?;
    (info.domain == proto::status::ERROR_DOMAIN).then(|| info.reason.clone())
}

/// The wait the server asks for in the status's `google.rpc.RetryInfo`.
pub fn retry_delay(s: &tonic::Status) -> Option<Duration> {
    s.get_error_details().retry_info()?.retry_delay
}

/// A connection to an alc server. Cheap to clone: clones share the
/// connection (HTTP/2 multiplexes their calls).
#[derive(Clone, Debug)]
pub struct Client {
    inner: ActiveLoopClosureClient<Channel>,
    channel: Channel,
    token: Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>>,
    robot_id: Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>>,
    timeout: Option<Duration>,
    retry: RetryPolicy,
}

impl Client {
    /// Sets up a connection to `config.endpoint`. The connection is made on
    /// the first call, so a server that is not up yet is retried by the
    /// retry policy like any `UNAVAILABLE`.
    pub async fn connect(config: ClientConfig) -> Result<Self, ClientError> {
        let uri = endpoint_uri(&config.endpoint)?;
        let https = uri.starts_with("https://");
        let mut endpoint = Endpoint::from_shared(uri)
            .map_err(|e| ClientError::Endpoint { endpoint: config.endpoint.clone(), reason: e.to_string() })?
            .connect_timeout(config.connect_timeout)
            .tcp_nodelay(true)
            .initial_stream_window_size(Some(WINDOW_BYTES))
            .initial_connection_window_size(Some(WINDOW_BYTES));
        match (&config.tls, https) {
            (Some(tls), true) => {
                let mut t = ClientTlsConfig::new();
                if let Some(ca) = &tls.ca {
                    t = t.ca_certificate(Certificate::from_pem(ca));
                }
                if let Some((cert, key)) = &tls.identity {
                    t = t.identity(Identity::from_pem(cert, key));
                }
                if let Some(domain) = &tls.domain {
                    t = t.domain_name(domain.clone());
                }
                endpoint = endpoint
                    .tls_config(t)
                    .map_err(|e| ClientError::Tls { endpoint: config.endpoint.clone(), reason: e.to_string() })?;
            }
            (None, true) => {
                return Err(ClientError::Tls {
                    endpoint: config.endpoint.clone(),
                    reason: "an https:// server needs a CA certificate to trust (--ca)".into(),
                });
            }
            (Some(_), false) => {
                return Err(ClientError::Tls {
                    endpoint: config.endpoint.clone(),
                    reason: "TLS options given for a plaintext server (host:port or http://); use https://".into(),
                });
            }
            (None, false) => {}
        }
        Self::from_channel(endpoint.connect_lazy(), config)
    }

    /// A client over a channel made elsewhere, e.g. one that balances over
    /// several replicas (`Channel::balance_list`) or goes through a custom
    /// connector. Of `config`, `endpoint`, `tls` and `connect_timeout` are
    /// ignored (they are the channel's); the token, robot id, deadline,
    /// retries, message size and compression apply as for
    /// [`Client::connect`].
    pub fn from_channel(channel: Channel, config: ClientConfig) -> Result<Self, ClientError> {
        let token = match &config.token {
            Some(t) => Some(format!("Bearer {t}").parse().map_err(|_| ClientError::Token)?),
            None => None,
        };
        let robot_id = match &config.robot_id {
            Some(id) => Some(id.parse().map_err(|_| ClientError::RobotId)?),
            None => None,
        };
        let mut inner = ActiveLoopClosureClient::new(channel.clone())
            .max_decoding_message_size(config.max_message_bytes)
            .max_encoding_message_size(config.max_message_bytes)
            .accept_compressed(Compression::Zstd)
            .accept_compressed(Compression::Gzip);
        if let Some(c) = config.compression {
            inner = inner.send_compressed(c);
        }
        Ok(Self { inner, channel, token, robot_id, timeout: config.timeout, retry: config.retry })
    }

    /// The underlying channel, e.g. for the health service.
    pub fn channel(&self) -> Channel {
        self.channel.clone()
    }

    fn request<T>(&self, message: T) -> tonic::Request<T> {
        let mut request = tonic::Request::new(message);
        if let Some(t) = &self.token {
            request.metadata_mut().insert("authorization", t.clone());
        }
        if let Some(id) = &self.robot_id {
            request.metadata_mut().insert(ROBOT_ID_HEADER, id.clone());
        }
        if let Some(d) = self.timeout {
            request.set_timeout(d);
        }
        request
    }

    /// Calls `call` until it succeeds, fails in a way not [`retryable`], or
    /// the retry policy's tries are used up; returns the last result.
    async fn with_retries<T, M: Clone, F, Fut>(&mut self, message: &M, mut call: F) -> Result<T, tonic::Status>
    where
        F: FnMut(ActiveLoopClosureClient<Channel>, tonic::Request<M>) -> Fut,
        Fut: Future<Output = Result<tonic::Response<T>, tonic::Status>>,
    {
        let mut attempt = 1;
        loop {
            let result = call(self.inner.clone(), self.request(message.clone())).await;
            match result {
                Ok(r) => return Ok(r.into_inner()),
                Err(s) if attempt < self.retry.max_attempts.max(1) && retryable(&s) => {
                    tracing::debug!(attempt, code = ?s.code(), "retrying: {}", s.message());
                    tokio::time::sleep(self.retry.wait(attempt, retry_delay(&s))).await;
                    attempt += 1;
                }
                Err(s) => return Err(s),
            }
        }
    }

    /// `ComputeTarget`, with retries.
    pub async fn compute_target(&mut self, request: proto::ComputeTargetRequest) -> Result<proto::ComputeTargetResponse, tonic::Status> {
        self.compute_target_ref(&request).await
    }

    /// `ShouldTrigger`, with retries.
    pub async fn should_trigger(&mut self, request: proto::ShouldTriggerRequest) -> Result<proto::ShouldTriggerResponse, tonic::Status> {
        self.should_trigger_ref(&request).await
    }

    /// `CalibrateLoopClosure`, with retries: `P_LC`'s parameters fitted to
    /// the robot's attempts, e.g. [`AttemptLog::calibrate_request`]; put
    /// the response's `parameters` into the robot's with
    /// [`apply_calibration`]. Stateless on the server (no session, no
    /// references), so any replica answers.
    pub async fn calibrate_loop_closure(
        &mut self,
        request: proto::CalibrateLoopClosureRequest,
    ) -> Result<proto::CalibrateLoopClosureResponse, tonic::Status> {
        self.with_retries(&request, |mut c, r| async move { c.calibrate_loop_closure(r).await }).await
    }

    /// `ComputeTarget` of a request the caller keeps (each try sends a
    /// copy, as [`Client::compute_target`] does).
    pub(crate) async fn compute_target_ref(&mut self, request: &proto::ComputeTargetRequest) -> Result<proto::ComputeTargetResponse, tonic::Status> {
        self.with_retries(request, |mut c, r| async move { c.compute_target(r).await }).await
    }

    /// `ShouldTrigger` of a request the caller keeps.
    pub(crate) async fn should_trigger_ref(&mut self, request: &proto::ShouldTriggerRequest) -> Result<proto::ShouldTriggerResponse, tonic::Status> {
        self.with_retries(request, |mut c, r| async move { c.should_trigger(r).await }).await
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_doubles_from_the_initial_wait_up_to_the_cap() {
        let p = RetryPolicy { max_attempts: 10, initial_backoff: Duration::from_millis(10), max_backoff: Duration::from_millis(70) };
        let waits: Vec<u128> = (1..=6).map(|a| p.backoff(a).as_millis()).collect();
        assert_eq!(waits, [10, 20, 40, 70, 70, 70]);
        assert_eq!(p.backoff(1000), Duration::from_millis(70), "no overflow on absurd attempt counts");
    }

    use std::collections::HashMap;
    use tonic::{Code, Status};
    use tonic_types::ErrorDetails;

    fn overloaded(delay: Option<Duration>) -> Status {
        let mut details = ErrorDetails::with_error_info(proto::status::REASON_OVERLOADED, proto::status::ERROR_DOMAIN, HashMap::new());
        if delay.is_some() {
            details.set_retry_info(delay);
        }
        Status::with_error_details(Code::ResourceExhausted, "busy", details)
    }

    #[test]
    fn the_servers_retry_delay_lengthens_the_wait_up_to_the_cap() {
        let p = RetryPolicy { max_attempts: 10, initial_backoff: Duration::from_millis(10), max_backoff: Duration::from_millis(500) };
        let s = overloaded(Some(Duration::from_millis(200)));
        assert_eq!(retry_delay(&s), Some(Duration::from_millis(200)));
        assert_eq!(reason(&s).as_deref(), Some("OVERLOADED"));
        assert_eq!(p.wait(1, retry_delay(&s)), Duration::from_millis(200));
        assert_eq!(p.wait(6, retry_delay(&s)), Duration::from_millis(320), "the own backoff when longer");
        assert_eq!(p.wait(1, Some(Duration::from_secs(60))), Duration::from_millis(500), "capped");
        assert_eq!(p.wait(2, None), Duration::from_millis(20));
    }

    #[test]
    fn only_transient_failures_are_retryable() {
        assert!(retryable(&Status::unavailable("connection refused")));
        assert!(retryable(&overloaded(None)));
        assert!(!retryable(&Status::resource_exhausted("map: 20000000 cells exceed the limit")));
        // The text alone does not make shedding: only the ErrorInfo does.
        assert!(!retryable(&Status::resource_exhausted("server overloaded")));
        let foreign = Status::with_error_details(
            Code::ResourceExhausted,
            "quota",
            ErrorDetails::with_error_info(proto::status::REASON_OVERLOADED, "example.com", HashMap::new()),
        );
        assert!(!retryable(&foreign), "a reason from another domain");
        for code in [Code::InvalidArgument, Code::Unauthenticated, Code::DeadlineExceeded, Code::Internal, Code::Unknown] {
            assert!(!retryable(&Status::new(code, "x")), "{code:?}");
        }
        let broken = Status::from_error(Box::new(std::io::Error::new(std::io::ErrorKind::ConnectionReset, "reset")));
        assert!(retryable(&broken), "a connection reset under the call");
        // h2's I/O errors (a replica killed while it sent its answer) have
        // no public constructor: tests/it/binary.rs's three replicas meet
        // them. A stream reset for a protocol error is not one.
        let refused = Status::from_error(Box::new(h2::Error::from(h2::Reason::PROTOCOL_ERROR)));
        assert!(!retryable(&refused), "a stream the server reset for a protocol error");
    }

    #[test]
    fn host_port_is_plaintext_and_urls_are_kept() {
        assert_eq!(endpoint_uri("localhost:50051").unwrap(), "http://localhost:50051");
        assert_eq!(endpoint_uri("127.0.0.1:50051").unwrap(), "http://127.0.0.1:50051");
        assert_eq!(endpoint_uri("[::1]:50051").unwrap(), "http://[::1]:50051");
        assert_eq!(endpoint_uri("alc-server.fleet.svc:443").unwrap(), "http://alc-server.fleet.svc:443");
        assert_eq!(endpoint_uri("http://localhost:50051").unwrap(), "http://localhost:50051");
        assert_eq!(endpoint_uri("https://alc.example.com:8443").unwrap(), "https://alc.example.com:8443");
    }

    #[test]
    fn nonsense_addresses_say_what_is_wrong() {
        for (address, reason) in [
            ("", "empty"),
            ("localhost", "no port"),
            ("localhost:", "port \"\" is not a number"),
            ("localhost:http", "port \"http\" is not a number"),
            ("localhost:99999", "port \"99999\""),
            ("localhost:0", "port \"0\""),
            (":50051", "no host"),
            ("::1:50051", "IPv6 address goes in brackets"),
            ("local host:50051", "contains ' '"),
            ("localhost/alc:50051", "is not a host name"),
            ("ftp://localhost:50051", "unsupported scheme \"ftp\""),
            ("grpc://localhost:50051", "unsupported scheme"),
            ("http://", "no host"),
            ("http://:50051", "no host"),
        ] {
            let e = endpoint_uri(address).expect_err(address).to_string();
            assert!(e.contains(reason), "{address:?}: {e}");
            assert!(e.contains("expected host:port"), "{address:?}: {e}");
        }
    }

    #[tokio::test]
    async fn connect_refuses_a_nonsense_address_before_any_call() {
        let e = Client::connect(ClientConfig::new("localhost")).await.expect_err("no port");
        assert!(matches!(e, ClientError::Endpoint { .. }), "{e}");
        let mut config = ClientConfig::new("localhost:50051");
        config.tls = Some(ClientTls::default());
        let e = Client::connect(config).await.expect_err("TLS options for host:port").to_string();
        assert!(e.contains("use https://"), "{e}");
    }

    fn lazy_channel() -> Channel {
        Endpoint::from_static("http://127.0.0.1:1").connect_lazy()
    }

    #[tokio::test]
    async fn the_robot_id_goes_with_every_call_as_metadata() {
        let mut config = ClientConfig::new("unused: the channel is given");
        config.robot_id = Some("rover-7".into());
        config.token = Some("t0ken".into());
        let client = Client::from_channel(lazy_channel(), config).unwrap();
        let request = client.request(());
        assert_eq!(request.metadata().get(ROBOT_ID_HEADER).unwrap(), "rover-7");
        assert_eq!(request.metadata().get("authorization").unwrap(), "Bearer t0ken");

        let client = Client::from_channel(lazy_channel(), ClientConfig::new("unused")).unwrap();
        assert!(client.request(()).metadata().get(ROBOT_ID_HEADER).is_none(), "no id by default");

        let mut config = ClientConfig::new("unused");
        config.robot_id = Some("rover\n7".into());
        assert!(matches!(Client::from_channel(lazy_channel(), config), Err(ClientError::RobotId)));
    }
}
