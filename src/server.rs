//! The gRPC server: the planning service with the standard health and
//! reflection services, and a clean shutdown.
//!
//! A planning call passes, from the outside in: `Observe` (request id,
//! tracing span, and the count and duration of every call), `Draining`
//! (UNAVAILABLE once shutdown began), `Deadline`
//! (DEADLINE_EXCEEDED), the router, `Authenticated`
//! (UNAUTHENTICATED, before any slot is taken), `Shed` (RESOURCE_EXHAUSTED
//! when every job slot is busy and the queue full), `WireLimits`
//! (RESOURCE_EXHAUSTED for a request over the per-request limits, from its
//! wire bytes, before prost decodes and allocates it), `LogRefusals`
//! (logs what tonic refuses before the handler), `CompressResponses`
//! (compresses the answer as the client's `grpc-accept-encoding` asks), and
//! the generated server with the handler.

mod compress;
mod drain;
mod layers;
pub mod observe;
pub mod wire;

pub use drain::SHUTTING_DOWN;

use crate::api::AlcService;
use crate::api::limits::Limits;
use std::convert::Infallible;
use std::task::{Context, Poll};
use std::time::Duration;
use tonic::codegen::{BoxFuture, http};
use tonic::server::NamedService;
use tower::{BoxError, Service};
use crate::proto::{self, active_loop_closure_server::ActiveLoopClosureServer};
use tonic::codec::CompressionEncoding;
use std::future::Future;
use std::net::SocketAddr;
use tokio::net::TcpListener;
use tonic_health::ServingStatus;

/// Largest request or response accepted by default, bytes: room for a
/// 4,000 × 4,000 grid (16 MB of cells) plus a large pose graph. The
/// protocol's constant, shared with clients through the wire crate.
pub use alc_wire::MAX_MESSAGE_BYTES;

/// HTTP/2 flow-control window per stream and per connection, bytes.
pub const MAX_WINDOW_BYTES: u32 = 8 * 1024 * 1024;

/// Largest HTTP/2 frame the server accepts, bytes (HTTP/2 allows up to
/// 16 MiB − 1; the default is 16 KiB).
pub const MAX_FRAME_BYTES: u32 = 1024 * 1024;

/// The message of a request shed by load shedding (RESOURCE_EXHAUSTED),
/// for people. Clients tell shedding from a request over the size limits
/// (also RESOURCE_EXHAUSTED, but not worth retrying) by the status's
/// `google.rpc.ErrorInfo` (reason `OVERLOADED`, see
/// [`alc_wire::status`]), never by this text.
pub const OVERLOADED: &str = "server overloaded: every planning worker is busy and the queue is full; retry with backoff";

/// The wait a shed request's `google.rpc.RetryInfo` asks for: about what
/// one planning call on a small map takes.
pub const SHED_RETRY_DELAY: std::time::Duration = std::time::Duration::from_millis(50);

/// Fully qualified name of the planning service, as health checks name it.
pub use alc_wire::SERVICE_NAME;

/// A status with alc's `google.rpc.ErrorInfo` (`reason`, domain
/// [`alc_wire::status::ERROR_DOMAIN`]) and, when given, a
/// `google.rpc.RetryInfo` with `retry_delay`.
pub fn status_with_reason(code: tonic::Code, message: &str, reason: &str, retry_delay: Option<std::time::Duration>) -> tonic::Status {
    use tonic_types::{ErrorDetails, StatusExt};
    let mut details = ErrorDetails::with_error_info(reason, alc_wire::status::ERROR_DOMAIN, std::collections::HashMap::new());
    if retry_delay.is_some() {
        details.set_retry_info(retry_delay);
    }
    tonic::Status::with_error_details(code, message, details)
}

/// Errors that stop the server.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    /// The reflection service could not be built from the descriptors.
    #[error("reflection: {0}")]
    Reflection(#[from] tonic_reflection::server::Error),
    /// The transport failed.
    #[error("transport: {0}")]
    Transport(#[from] tonic::transport::Error),
    /// Binding or reading the listener failed.
    #[error("listener: {0}")]
    Io(#[from] std::io::Error),
}

/// Binds `addr` (port 0 picks a free port) and returns the listener with
/// the address it got.
pub async fn bind(addr: SocketAddr) -> Result<(TcpListener, SocketAddr), ServerError> {
    let listener = TcpListener::bind(addr).await?;
    let local = listener.local_addr()?;
    Ok((listener, local))
}

/// How the server runs. Every field has a default ([`ServerConfig::default`]).
#[derive(Clone, Debug, PartialEq)]
pub struct ServerConfig {
    /// Planning requests computed at once; more wait in the queue. Default:
    /// the number of CPUs.
    pub max_concurrent_jobs: usize,
    /// Planning requests that may wait for a worker; beyond, requests are
    /// refused at once with RESOURCE_EXHAUSTED. Default: 2 per worker.
    pub queue: usize,
    /// Largest request or response, bytes. Default [`MAX_MESSAGE_BYTES`].
    pub max_message_bytes: usize,
    /// Deadline of a request that brings none (the client's `grpc-timeout`
    /// wins when it is shorter). Default 60 s; `None`: no default.
    pub default_deadline: Option<Duration>,
    /// Per-request size limits.
    pub limits: Limits,
    /// Working memory the requests in flight may reserve together, bytes
    /// (see [`crate::api::admission::MemoryBudget`]). Default: three quarters
    /// of the container's memory limit, or of the machine's memory.
    pub max_memory: u64,
    /// Bytes of recent maps (with their inflated tiles) kept for requests
    /// that refer to them (see [`crate::api::state`]). Default
    /// [`crate::api::state::StateCache::default_bytes`]; 0 keeps none.
    pub map_cache_bytes: u64,
    /// Bytes of recent graph states kept likewise. Same default.
    pub graph_cache_bytes: u64,
    /// Serve TLS instead of plaintext. Default: plaintext.
    pub tls: Option<TlsFiles>,
    /// When set, planning calls must carry `authorization: Bearer <token>`
    /// or get UNAUTHENTICATED; health and reflection stay open for probes.
    /// One or more tokens, one per line (blank lines are ignored): each
    /// token is a tenant of its own, whose cached maps and graphs no other
    /// token can use.
    pub auth_token: Option<String>,
    /// The registry the server counts in (serve it with
    /// [`crate::metrics::serve`]). Default: a new one; clones of a config
    /// share it.
    pub metrics: crate::metrics::Metrics,
}

/// TLS material, PEM-encoded.
#[derive(Clone, PartialEq, Eq)]
pub struct TlsFiles {
    /// The server's certificate chain.
    pub cert: Vec<u8>,
    /// The server's private key.
    pub key: Vec<u8>,
    /// When set, mutual TLS: clients must present a certificate that this
    /// CA signed, or the handshake fails.
    pub client_ca: Option<Vec<u8>>,
}

impl std::fmt::Debug for TlsFiles {
    /// Never prints the key.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TlsFiles").field("mutual", &self.client_ca.is_some()).finish_non_exhaustive()
    }
}

impl Default for ServerConfig {
    fn default() -> Self {
        let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
        Self {
            max_concurrent_jobs: cpus,
            queue: 2 * cpus,
            max_message_bytes: MAX_MESSAGE_BYTES,
            default_deadline: Some(Duration::from_secs(60)),
            limits: Limits::default(),
            max_memory: crate::api::admission::MemoryBudget::default_bytes(),
            map_cache_bytes: crate::api::state::StateCache::default_bytes(),
            graph_cache_bytes: crate::api::state::StateCache::default_bytes(),
            tls: None,
            auth_token: None,
            metrics: crate::metrics::Metrics::new(),
        }
    }
}

/// Serves with [`ServerConfig::default`]; see [`serve_with`].
pub async fn serve(listener: TcpListener, shutdown: impl Future<Output = ()> + Send) -> Result<(), ServerError> {
    serve_with(listener, &ServerConfig::default(), shutdown).await
}

/// The planning service behind load shedding: requests beyond the workers
/// wait in a bounded queue ([`Queue`]), at most `max_concurrent_jobs` run,
/// and when the queue is full a request is refused at once with
/// RESOURCE_EXHAUSTED instead of growing memory and latency. Health and
/// reflection are not behind it, so probes answer under any load.
#[derive(Clone)]
struct Shed<S> {
    inner: S,
    metrics: crate::metrics::Metrics,
    /// Why the inner service could not become ready, answered on the next
    /// call (the router wants an infallible service).
    broken: Option<std::sync::Arc<BoxError>>,
}

impl<S> NamedService for Shed<S> {
    const NAME: &'static str = SERVICE_NAME;
}

type HttpRequest = http::Request<tonic::body::Body>;
type HttpResponse = http::Response<tonic::body::Body>;

impl<S> Service<HttpRequest> for Shed<S>
where
    S: Service<HttpRequest, Response = HttpResponse, Error = BoxError>,
    S::Future: Send + 'static,
{
    type Response = HttpResponse;
    type Error = Infallible;
    type Future = BoxFuture<HttpResponse, Infallible>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Infallible>> {
        match self.inner.poll_ready(cx) {
            Poll::Ready(Ok(())) => Poll::Ready(Ok(())),
            Poll::Ready(Err(e)) => {
                self.broken = Some(std::sync::Arc::new(e));
                Poll::Ready(Ok(()))
            }
            Poll::Pending => Poll::Pending,
        }
    }

    fn call(&mut self, request: HttpRequest) -> Self::Future {
        if let Some(e) = self.broken.take() {
            let metrics = self.metrics.clone();
            return Box::pin(async move { Ok(overload_status(&metrics, &**e).into_http()) });
        }
        let response = self.inner.call(request);
        let metrics = self.metrics.clone();
        Box::pin(async move {
            let admitted = metrics.admitted();
            let answer = response.await;
            drop(admitted);
            Ok(answer.unwrap_or_else(|e| overload_status(&metrics, &*e).into_http()))
        })
    }
}

/// Admission to the planning service: at most `jobs + queue` calls at
/// once, each holding its place until its response is ready or it is
/// dropped; beyond, a call is refused at once (tower's `Overloaded`, which
/// [`Shed`] answers). Of the admitted calls `jobs` go on, the others wait
/// in the order they came for one of the `jobs` slots. The wait is in the
/// call's own future (its deadline covers it, dropping it leaves the
/// queue), with no task of its own between the call and the service, as a
/// `tower::buffer` would put there (one more hand-off per call).
#[derive(Clone)]
struct Queue<S> {
    inner: S,
    admitted: std::sync::Arc<tokio::sync::Semaphore>,
    jobs: std::sync::Arc<tokio::sync::Semaphore>,
}

impl<S> Queue<S> {
    fn new(inner: S, jobs: usize, queue: usize) -> Self {
        let semaphore = |n: usize| std::sync::Arc::new(tokio::sync::Semaphore::new(n));
        Self { inner, admitted: semaphore(jobs + queue), jobs: semaphore(jobs) }
    }
}

impl<S> Service<HttpRequest> for Queue<S>
where
    S: Service<HttpRequest, Response = HttpResponse, Error = Infallible> + Clone + Send + 'static,
    S::Future: Send + 'static,
{
    type Response = HttpResponse;
    type Error = BoxError;
    type Future = BoxFuture<HttpResponse, BoxError>;

    /// Always ready: whether there is room is decided per call.
    fn poll_ready(&mut self, _cx: &mut Context<'_>) -> Poll<Result<(), BoxError>> {
        Poll::Ready(Ok(()))
    }

    fn call(&mut self, request: HttpRequest) -> Self::Future {
        let Ok(admitted) = self.admitted.clone().try_acquire_owned() else {
            return Box::pin(async { Err(BoxError::from(tower::load_shed::error::Overloaded::new())) });
        };
        let (jobs, inner) = (self.jobs.clone(), self.inner.clone());
        Box::pin(async move {
            // Fair: the waiting calls get the slots in the order they came.
            let slot = jobs.acquire_owned().await.map_err(BoxError::from)?;
            let response = tower::ServiceExt::oneshot(inner, request).await.map_err(BoxError::from)?;
            drop((slot, admitted));
            Ok(response)
        })
    }
}

/// RESOURCE_EXHAUSTED for a shed request (the client should back off and
/// retry, or try another replica); UNAVAILABLE if the queue itself failed.
fn overload_status(metrics: &crate::metrics::Metrics, e: &(dyn std::error::Error + Send + Sync + 'static)) -> tonic::Status {
    if e.is::<tower::load_shed::error::Overloaded>() {
        tracing::warn!("shed a request: every planning worker is busy and the queue is full");
        metrics.shed();
        status_with_reason(tonic::Code::ResourceExhausted, OVERLOADED, alc_wire::status::REASON_OVERLOADED, Some(SHED_RETRY_DELAY))
    } else {
        tracing::error!(error = %e, "planning queue failed");
        tonic::Status::unavailable(format!("planning queue failed: {e}"))
    }
}

/// The descriptors reflection serves: alc's proto, the health service,
/// and google/rpc/error_details.proto and status.proto with their imports
/// (any.proto, duration.proto), so that grpcurl and other reflection
/// clients can decode the `google.rpc.BadRequest`, `ErrorInfo` and
/// `RetryInfo` details of our errors (`grpc-status-details-bin`).
fn reflection() -> tonic_reflection::server::Builder<'static> {
    tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_types::pb::FILE_DESCRIPTOR_SET)
}

/// Serves `alc.v1.ActiveLoopClosure`, `grpc.health.v1.Health` and gRPC
/// reflection (v1 and v1alpha) on `listener` until `shutdown` completes.
/// Health reports SERVING while the server runs. Once shutdown begins it
/// reports NOT_SERVING, health `Watch` streams end, new calls get
/// UNAVAILABLE and in-flight requests are let finish; then the listener
/// closes and the connections get GOAWAY.
pub async fn serve_with(
    listener: TcpListener,
    config: &ServerConfig,
    shutdown: impl Future<Output = ()> + Send,
) -> Result<(), ServerError> {
    serve_with_health(listener, None, config, shutdown).await
}

/// [`serve_with`], and when `health_listener` is given, the health service
/// alone there too, always in plaintext: probes that cannot speak TLS
/// (Kubernetes' gRPC probes, `alc-server --health-check`) can then check a
/// TLS server. It reports the same status, NOT_SERVING during the drain,
/// and stops after the main server.
pub async fn serve_with_health(
    listener: TcpListener,
    health_listener: Option<TcpListener>,
    config: &ServerConfig,
    shutdown: impl Future<Output = ()> + Send,
) -> Result<(), ServerError> {
    let drain = drain::Drain::new();
    let health = tonic_health::server::HealthReporter::new();
    let health_service = tonic_health::pb::health_server::HealthServer::new(drain::DrainingHealth::new(health.clone(), drain.clone()));
    let (stop_health, health_stopped) = tokio::sync::oneshot::channel::<()>();
    let health_only = health_listener.map(|l| {
        let service = health_service.clone();
        let incoming = tonic::transport::server::TcpIncoming::from(l).with_nodelay(Some(true));
        tokio::spawn(
            tonic::transport::Server::builder()
                .add_service(service)
                .serve_with_incoming_shutdown(incoming, async move {
                    let _ = health_stopped.await;
                }),
        )
    });
    health.set_serving::<ActiveLoopClosureServer<AlcService>>().await;
    let reflection_v1 = reflection().build_v1()?;
    let reflection_v1alpha = reflection().build_v1alpha()?;
    // The response limit is the message limit; the job slots are held by
    // the planning work itself (see `AlcService`), so a job that outlives
    // its dropped request still counts against --max-jobs.
    let limits = Limits { max_response_bytes: config.max_message_bytes.min(config.limits.max_response_bytes), ..config.limits };
    let service = AlcService::with_resources(limits, config.max_concurrent_jobs.max(1), config.max_memory)
        .with_cache(crate::api::state::StateCache::counted_in(config.map_cache_bytes, config.graph_cache_bytes, &config.metrics))
        .with_metrics(config.metrics.clone());
    // gzip and zstd both ways: requests so compressed are decompressed
    // (bounded) by the wire scan in front; responses are compressed, when
    // the client's grpc-accept-encoding asks for one of them, by the layer
    // around the generated server (with a zstd context per thread, where
    // tonic would make one per message).
    let planner = ActiveLoopClosureServer::new(service)
        .max_decoding_message_size(config.max_message_bytes)
        .max_encoding_message_size(config.max_message_bytes)
        .accept_compressed(CompressionEncoding::Zstd)
        .accept_compressed(CompressionEncoding::Gzip);
    let planner = compress::CompressResponses::new(planner, config.max_message_bytes);
    let planner = layers::LogRefusals(planner);
    // The wire scan sits inside admission, where tonic would read the
    // body anyway: the request bytes buffered at once stay bounded by the
    // job and queue slots (jobs + queue messages of at most
    // --max-message-bytes), as they are without it. In front of the
    // shedding, every connection could make the server buffer a whole
    // message, unbounded by any slot.
    let planner = wire::WireLimits::new(planner, limits, config.max_message_bytes);
    let jobs = config.max_concurrent_jobs.max(1);
    // A queue of 0 means no waiting at all: shed whenever every worker is
    // busy.
    let queued = Queue::new(planner, jobs, config.queue);
    let planner = Shed { inner: tower::util::BoxCloneSyncService::new(queued), metrics: config.metrics.clone(), broken: None };
    // The token is checked before admission: a call without it never
    // takes a job or queue slot.
    let planner = layers::Authenticated::new(planner, config.auth_token.as_deref());
    // TCP_NODELAY must be set on the accepted sockets themselves: the
    // builder's `tcp_nodelay` is ignored for a caller-supplied incoming
    // stream, and without it Nagle's algorithm holds the small response
    // frames until the client's delayed ACK, ~40 ms per call on Linux.
    let listener = drain::Listener::new(tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true)));
    let shutdown = {
        let (drain, listener) = (drain.clone(), listener.clone());
        async move {
            shutdown.await;
            tracing::info!("shutting down: health NOT_SERVING, new calls UNAVAILABLE, draining in-flight calls");
            health.set_service_status("", ServingStatus::NotServing).await;
            health.set_not_serving::<ActiveLoopClosureServer<AlcService>>().await;
            drain.begin();
            drain.idle().await;
            // Only now: tonic's graceful shutdown (GOAWAY on every
            // connection) follows this future's end.
            tracing::info!("in-flight calls answered: closing the listener and the connections");
            listener.close();
        }
    };
    let mut builder = tonic::transport::Server::builder();
    if let Some(tls) = &config.tls {
        let mut t = tonic::transport::ServerTlsConfig::new()
            .identity(tonic::transport::Identity::from_pem(&tls.cert, &tls.key));
        if let Some(ca) = &tls.client_ca {
            t = t.client_ca_root(tonic::transport::Certificate::from_pem(ca));
        }
        builder = builder.tls_config(t)?;
    }
    // No `builder.timeout(..)`: tonic's timeout answers CANCELLED; the
    // Deadline layer answers DEADLINE_EXCEEDED.
    let served = builder
        .layer(observe::ObserveLayer(config.metrics.clone()))
        .layer(drain::DrainLayer(drain))
        .layer(layers::DeadlineLayer(config.default_deadline))
        // Requests carry whole maps (megabytes); HTTP/2's default 64 KiB
        // windows would make the client wait for a window update every
        // 64 KiB.
        .initial_stream_window_size(Some(MAX_WINDOW_BYTES))
        .initial_connection_window_size(Some(MAX_WINDOW_BYTES))
        // And larger frames: fewer headers and wake-ups per megabyte.
        .max_frame_size(Some(MAX_FRAME_BYTES))
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(planner)
        .serve_with_incoming_shutdown(listener, shutdown)
        .await;
    let _ = stop_health.send(());
    if let Some(task) = health_only {
        match task.await {
            Ok(r) => r?,
            Err(e) => tracing::error!("health server task failed: {e}"),
        }
    }
    served?;
    Ok(())
}

/// Completes on SIGINT or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        if let Err(e) = tokio::signal::ctrl_c().await {
            tracing::error!(error = %e, "cannot listen for SIGINT");
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(e) => {
                tracing::error!(error = %e, "cannot listen for SIGTERM");
                std::future::pending::<()>().await;
            }
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => tracing::info!("SIGINT received"),
        _ = term => tracing::info!("SIGTERM received"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tower::ServiceExt;

    fn request() -> HttpRequest {
        let mut r = HttpRequest::new(tonic::body::Body::default());
        *r.uri_mut() = "/alc.v1.ActiveLoopClosure/ComputeTarget".parse().unwrap();
        r
    }

    fn status_of(r: &HttpResponse) -> tonic::Status {
        tonic::Status::from_header_map(r.headers()).expect("a trailers-only response")
    }

    /// With one job slot and one place in the queue: the first call runs,
    /// the second waits (the service does not see it), the third is
    /// refused at once; a waiting call that is dropped leaves its place,
    /// and each answer lets the next one in.
    #[tokio::test]
    async fn the_queue_runs_jobs_lets_queue_wait_and_refuses_the_rest() {
        let (mock, mut handle) = tower_test::mock::pair::<HttpRequest, HttpResponse>();
        let mut queue = Queue::new(mock.map_err(|e| -> Infallible { panic!("the mock failed: {e}") }), 1, 1);
        let ok = || tonic::Status::ok("").into_http();
        let first = tokio::spawn(queue.call(request()));
        let (_, reply) = handle.next_request().await.expect("the first call runs");
        let second = tokio::spawn(queue.call(request()));
        let refused = queue.call(request()).await.expect_err("no room");
        assert!(refused.is::<tower::load_shed::error::Overloaded>(), "{refused}");
        let waits = tokio::time::timeout(std::time::Duration::from_millis(20), handle.next_request()).await;
        assert!(waits.is_err(), "the second call did not wait for the job slot");
        // Dropped while waiting: its place is free again.
        second.abort();
        let _ = second.await;
        let third = tokio::spawn(queue.call(request()));
        reply.send_response(ok());
        assert_eq!(status_of(&first.await.unwrap().unwrap()).code(), tonic::Code::Ok);
        let (_, reply) = handle.next_request().await.expect("the waiting call runs once the slot is free");
        reply.send_response(ok());
        assert_eq!(status_of(&third.await.unwrap().unwrap()).code(), tonic::Code::Ok);
    }

    /// Load shedding as a client sees it: tower's `Overloaded` becomes
    /// RESOURCE_EXHAUSTED with the OVERLOADED reason and a retry delay, and
    /// is counted; any other failure of the queue is UNAVAILABLE, answered
    /// on the next call even when it came from `poll_ready`; a call is
    /// counted as admitted while it is in flight.
    #[tokio::test]
    async fn shedding_answers_resource_exhausted_and_counts() {
        let metrics = crate::metrics::Metrics::new();
        let (mock, mut handle) = tower_test::mock::pair::<HttpRequest, HttpResponse>();
        let mut shed = Shed { inner: mock, metrics: metrics.clone(), broken: None };

        let call = tokio::spawn(shed.ready().await.unwrap().call(request()));
        let (_, reply) = handle.next_request().await.unwrap();
        // The mock takes the request when called; the call's future counts
        // itself admitted when first polled.
        let admitted = async {
            while !metrics.render().contains("alc_queue_depth 1") {
                tokio::time::sleep(std::time::Duration::from_millis(1)).await;
            }
        };
        tokio::time::timeout(std::time::Duration::from_secs(5), admitted).await.expect("the call counts as admitted");
        reply.send_error(tower::load_shed::error::Overloaded::new());
        let status = status_of(&call.await.unwrap().unwrap());
        assert_eq!(status.code(), tonic::Code::ResourceExhausted);
        assert_eq!(status.message(), OVERLOADED);
        use tonic_types::StatusExt;
        let details = status.get_error_details();
        assert_eq!(details.error_info().map(|i| i.reason.as_str()), Some(alc_wire::status::REASON_OVERLOADED));
        assert_eq!(details.retry_info().and_then(|r| r.retry_delay), Some(SHED_RETRY_DELAY));
        let text = metrics.render();
        assert!(text.contains("alc_shed_total 1") && text.contains("alc_queue_depth 0"), "{text}");

        handle.send_error("the queue's worker is gone");
        let answer = shed.ready().await.unwrap().call(request()).await.unwrap();
        assert_eq!(status_of(&answer).code(), tonic::Code::Unavailable);
        assert!(metrics.render().contains("alc_shed_total 1"), "a broken queue is not shedding");
    }
}
