//! The drain after SIGINT/SIGTERM. tonic's own graceful shutdown stops
//! accepting at once but keeps the listening socket open until every
//! connection has closed, so during a drain new clients complete the TCP
//! handshake into the backlog and then wait, unanswered, for an HTTP/2
//! handshake that never comes: their calls and health checks hang until
//! their deadlines. And a health `Watch` stream never ends by itself, so
//! its connection holds the whole process until the grace period is over.
//!
//! So the drain here runs in two steps:
//!
//! 1. When shutdown begins, health turns NOT_SERVING, every open `Watch`
//!    stream is sent NOT_SERVING and ended, and [`Draining`] answers every
//!    new call but health `UNAVAILABLE` at once, on new connections as on
//!    old ones. Health `Check` keeps answering (NOT_SERVING), for probes
//!    and load balancers. Calls already admitted run on.
//! 2. When the last of those has its answer, the listener is closed
//!    ([`Listener::close`]: new connections are refused by the kernel) and
//!    tonic's graceful shutdown sends GOAWAY on every connection and waits
//!    for them to close.

use super::{HttpRequest, HttpResponse};
use std::future::Future;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use tokio::sync::watch;
use tokio_stream::Stream;
use tonic::codegen::BoxFuture;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_server::Health;
use tonic_health::pb::{HealthCheckRequest, HealthCheckResponse};

/// The message of a call refused because the server is shutting down.
pub const SHUTTING_DOWN: &str = "server shutting down: retry on another replica";

/// Paths of the health service, which keeps answering during the drain.
const HEALTH_PATH: &str = "/grpc.health.v1.Health/";

#[derive(Clone, Copy, Debug, Default)]
struct State {
    draining: bool,
    /// Calls admitted and not yet answered.
    in_flight: usize,
}

/// Whether the drain has begun, and how many admitted calls are still
/// unanswered. One lock (the watch channel's) orders admission against
/// the start of the drain: a call is either counted before the drain
/// begins, and waited for, or refused.
#[derive(Clone, Debug)]
pub(crate) struct Drain(Arc<watch::Sender<State>>);

impl Drain {
    pub(crate) fn new() -> Self {
        Self(Arc::new(watch::Sender::new(State::default())))
    }

    /// Counts a call in flight until the guard drops, unless the drain has
    /// begun.
    fn admit(&self) -> Option<InFlight> {
        let mut admitted = false;
        // Nobody waits for increments: a silent modification, no wake-ups.
        self.0.send_if_modified(|s| {
            if !s.draining {
                s.in_flight += 1;
                admitted = true;
            }
            false
        });
        admitted.then(|| InFlight(self.0.clone()))
    }

    /// From now on new calls are refused and `Watch` streams end.
    pub(crate) fn begin(&self) {
        self.0.send_modify(|s| s.draining = true);
    }

    /// Completes once the drain has begun.
    async fn began(&self) {
        let _ = self.0.subscribe().wait_for(|s| s.draining).await;
    }

    /// Completes once the drain has begun and every admitted call has its
    /// answer.
    pub(crate) async fn idle(&self) {
        let _ = self.0.subscribe().wait_for(|s| s.draining && s.in_flight == 0).await;
    }
}

/// One admitted call; dropped when its response is ready or the call is
/// abandoned.
struct InFlight(Arc<watch::Sender<State>>);

impl Drop for InFlight {
    fn drop(&mut self) {
        // Only the last call of a drain is worth a wake-up.
        self.0.send_if_modified(|s| {
            s.in_flight -= 1;
            s.draining && s.in_flight == 0
        });
    }
}

/// [`Draining`] around every service of the main port.
#[derive(Clone)]
pub(crate) struct DrainLayer(pub(crate) Drain);

impl<S> tower::Layer<S> for DrainLayer {
    type Service = Draining<S>;

    fn layer(&self, inner: S) -> Draining<S> {
        Draining { inner, drain: self.0.clone() }
    }
}

/// Refuses new calls with UNAVAILABLE once the drain has begun, and counts
/// the admitted ones until their responses are ready. (The response body
/// is not waited for here: hyper's graceful shutdown lets open streams
/// finish sending.)
#[derive(Clone)]
pub(crate) struct Draining<S> {
    inner: S,
    drain: Drain,
}

impl<S> tower::Service<HttpRequest> for Draining<S>
where
    S: tower::Service<HttpRequest, Response = HttpResponse>,
    S::Future: Send + 'static,
{
    type Response = HttpResponse;
    type Error = S::Error;
    type Future = BoxFuture<HttpResponse, S::Error>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, request: HttpRequest) -> Self::Future {
        if request.uri().path().starts_with(HEALTH_PATH) {
            return Box::pin(self.inner.call(request));
        }
        let Some(in_flight) = self.drain.admit() else {
            tracing::debug!(path = request.uri().path(), "refused: shutting down");
            let status = super::status_with_reason(tonic::Code::Unavailable, SHUTTING_DOWN, alc_wire::status::REASON_SHUTTING_DOWN, None);
            return Box::pin(async move { Ok(status.into_http()) });
        };
        let response = self.inner.call(request);
        Box::pin(async move {
            let response = response.await;
            drop(in_flight);
            response
        })
    }
}

/// The health service, with `Watch` streams that end when the drain
/// begins, after a last NOT_SERVING; `Check` is tonic-health's.
pub(crate) struct DrainingHealth {
    inner: tonic_health::server::HealthService,
    drain: Drain,
}

impl DrainingHealth {
    pub(crate) fn new(reporter: tonic_health::server::HealthReporter, drain: Drain) -> Self {
        Self { inner: tonic_health::server::HealthService::from_health_reporter(reporter), drain }
    }
}

#[tonic::async_trait]
impl Health for DrainingHealth {
    async fn check(&self, request: tonic::Request<HealthCheckRequest>) -> Result<tonic::Response<HealthCheckResponse>, tonic::Status> {
        self.inner.check(request).await
    }

    type WatchStream = WatchUntilDrain;

    async fn watch(&self, request: tonic::Request<HealthCheckRequest>) -> Result<tonic::Response<WatchUntilDrain>, tonic::Status> {
        let inner = self.inner.watch(request).await?.into_inner();
        let drain = self.drain.clone();
        Ok(tonic::Response::new(WatchUntilDrain {
            inner,
            drained: Box::pin(async move { drain.began().await }),
            last: None,
            ended: false,
        }))
    }
}

/// A `Watch` stream that, once the drain begins, sends NOT_SERVING (unless
/// that was its last message) and ends, so that it does not hold its
/// connection, and the process, open for the whole grace period.
pub(crate) struct WatchUntilDrain {
    inner: tonic_health::server::WatchStream,
    drained: Pin<Box<dyn Future<Output = ()> + Send>>,
    last: Option<i32>,
    ended: bool,
}

impl Stream for WatchUntilDrain {
    type Item = Result<HealthCheckResponse, tonic::Status>;

    fn poll_next(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Self::Item>> {
        let this = &mut *self;
        if this.ended {
            return Poll::Ready(None);
        }
        if this.drained.as_mut().poll(cx).is_ready() {
            this.ended = true;
            let not_serving = ServingStatus::NotServing as i32;
            return Poll::Ready((this.last != Some(not_serving)).then(|| Ok(HealthCheckResponse { status: not_serving })));
        }
        let next = Pin::new(&mut this.inner).poll_next(cx);
        if let Poll::Ready(Some(Ok(r))) = &next {
            this.last = Some(r.status);
        }
        next
    }
}

/// The main listener, which the drain closes (drops) before tonic would:
/// tonic keeps its incoming stream, and so the socket, until every
/// connection has closed.
#[derive(Clone)]
pub(crate) struct Listener(Arc<Mutex<Option<tonic::transport::server::TcpIncoming>>>);

impl Listener {
    pub(crate) fn new(incoming: tonic::transport::server::TcpIncoming) -> Self {
        Self(Arc::new(Mutex::new(Some(incoming))))
    }

    /// Closes the socket: from now on connections are refused.
    pub(crate) fn close(&self) {
        drop(self.0.lock().unwrap_or_else(|e| e.into_inner()).take());
    }
}

impl Stream for Listener {
    type Item = <tonic::transport::server::TcpIncoming as Stream>::Item;

    fn poll_next(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Self::Item>> {
        match self.0.lock().unwrap_or_else(|e| e.into_inner()).as_mut() {
            Some(incoming) => Pin::new(incoming).poll_next(cx),
            None => Poll::Ready(None),
        }
    }
}
