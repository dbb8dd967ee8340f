//! Tower layers of the server: the bearer-token check in front of
//! admission, the deadline, and the record of calls that tonic refuses
//! before the planning handler sees them.

use super::{HttpRequest, HttpResponse};
use std::convert::Infallible;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;
use tonic::codegen::BoxFuture;
use tonic::server::NamedService;
use tower::{Service, ServiceExt};

/// The metric and log label of a planning call's path.
pub(super) fn method_of(path: &str) -> &'static str {
    match path.strip_prefix("/alc.v1.ActiveLoopClosure/") {
        Some("ComputeTarget") => "ComputeTarget",
        Some("ShouldTrigger") => "ShouldTrigger",
        Some("CalibrateLoopClosure") => "CalibrateLoopClosure",
        _ => "unknown",
    }
}

/// The bearer-token check of [`super::ServerConfig::auth_token`], in front
/// of load shedding: a call without the token is answered UNAUTHENTICATED
/// without ever taking a job or queue slot, so unauthenticated floods
/// cannot shed authenticated calls. Constant-time comparison, so the token
/// cannot be guessed byte by byte from response times.
#[derive(Clone)]
pub(crate) struct Authenticated<S> {
    inner: S,
    /// The accepted tokens (one per line of the configured text).
    tokens: Option<Arc<[Box<[u8]>]>>,
}

impl<S> Authenticated<S> {
    pub(crate) fn new(inner: S, tokens: Option<&str>) -> Self {
        let tokens = tokens.map(|t| t.lines().map(str::trim).filter(|l| !l.is_empty()).map(|l| l.as_bytes().into()).collect());
        Self { inner, tokens }
    }

    /// Whether the call carries one of the tokens. Every token is compared
    /// in full, so the time taken says nothing about which bytes matched.
    fn admits(&self, headers: &tonic::codegen::http::HeaderMap) -> bool {
        let Some(tokens) = &self.tokens else { return true };
        let given = headers.get("authorization").map(|v| v.as_bytes()).unwrap_or_default();
        let token = given.strip_prefix(b"Bearer ").unwrap_or_default();
        tokens.iter().fold(false, |found, expected| {
            let same = token.len() == expected.len() && token.iter().zip(expected.iter()).fold(0u8, |d, (a, b)| d | (a ^ b)) == 0;
            found | same
        })
    }
}

impl<S: NamedService> NamedService for Authenticated<S> {
    const NAME: &'static str = S::NAME;
}

impl<S> Service<HttpRequest> for Authenticated<S>
where
    S: Service<HttpRequest, Response = HttpResponse, Error = Infallible> + Clone + Send + 'static,
    S::Future: Send + 'static,
{
    type Response = HttpResponse;
    type Error = Infallible;
    type Future = BoxFuture<HttpResponse, Infallible>;

    /// Always ready: the inner service's readiness is admission (it takes
    /// a job or queue slot), so it is asked only for a call with the token,
    /// in [`Service::call`].
    fn poll_ready(&mut self, _cx: &mut Context<'_>) -> Poll<Result<(), Infallible>> {
        Poll::Ready(Ok(()))
    }

    fn call(&mut self, request: HttpRequest) -> Self::Future {
        if !self.admits(request.headers()) {
            let method = method_of(request.uri().path());
            // Counted (UNAUTHENTICATED) by the outermost layer.
            tracing::info!(method, "refused: missing or wrong bearer token");
            let status = tonic::Status::unauthenticated("missing or wrong bearer token (metadata `authorization: Bearer <token>`)");
            return Box::pin(async { Ok(status.into_http()) });
        }
        Box::pin(self.inner.clone().oneshot(request))
    }
}

/// [`Deadline`] around every service of the main port.
#[derive(Clone)]
pub(crate) struct DeadlineLayer(pub(crate) Option<Duration>);

impl<S> tower::Layer<S> for DeadlineLayer {
    type Service = Deadline<S>;

    fn layer(&self, inner: S) -> Deadline<S> {
        Deadline { inner, default: self.0 }
    }
}

/// How much earlier than the client's own deadline the answer is given.
/// tonic applies the client's `grpc-timeout` itself, outside every layer,
/// and ends the call with CANCELLED ("Timeout expired") when it expires;
/// this deadline must expire first for the client to get
/// DEADLINE_EXCEEDED. tonic's timer starts microseconds before this one,
/// and both round up to the same millisecond timer wheel.
const BEFORE_CLIENT_DEADLINE: Duration = Duration::from_millis(5);

/// The call's deadline: the client's `grpc-timeout` or the server's
/// default, whichever is shorter. When it expires, the call's future is
/// dropped (which stops its planning and frees its slot) and the client
/// gets DEADLINE_EXCEEDED, the code gRPC defines for it; tonic's own
/// server timeout answers CANCELLED instead. It covers the wait in the
/// queue and the planning, not the streaming of a response body.
#[derive(Clone)]
pub(crate) struct Deadline<S> {
    inner: S,
    default: Option<Duration>,
}

impl<S> Service<HttpRequest> for Deadline<S>
where
    S: Service<HttpRequest, Response = HttpResponse>,
    S::Future: Send + 'static,
{
    type Response = HttpResponse;
    type Error = S::Error;
    type Future = BoxFuture<HttpResponse, S::Error>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, request: HttpRequest) -> Self::Future {
        let client = grpc_timeout(request.headers());
        let deadline = match (client, self.default) {
            (Some(c), Some(d)) if d < c => Some((d, Whose::Server)),
            (Some(c), _) => Some((c, Whose::Client)),
            (None, Some(d)) => Some((d, Whose::Server)),
            (None, None) => None,
        };
        let Some((limit, whose)) = deadline else { return Box::pin(self.inner.call(request)) };
        let wait = match whose {
            Whose::Client => limit.saturating_sub(BEFORE_CLIENT_DEADLINE),
            Whose::Server => limit,
        };
        let method = method_of(request.uri().path());
        let mut request = request;
        request.extensions_mut().insert(crate::api::call::CallDeadline(std::time::Instant::now() + wait));
        let response = self.inner.call(request);
        Box::pin(async move {
            match tokio::time::timeout(wait, response).await {
                Ok(r) => r,
                Err(_) => {
                    let message = match whose {
                        Whose::Client => format!("deadline exceeded: the client's deadline of {} s", limit.as_secs_f64()),
                        Whose::Server => {
                            format!("deadline exceeded: the server's default deadline of {} s (--default-deadline)", limit.as_secs_f64())
                        }
                    };
                    tracing::info!(method, "{message}");
                    Ok(tonic::Status::deadline_exceeded(message).into_http())
                }
            }
        })
    }
}

#[derive(Clone, Copy)]
enum Whose {
    Client,
    Server,
}

/// The `grpc-timeout` header (gRPC over HTTP/2: at most 8 digits and a
/// unit); `None` when absent or malformed (ignored, as tonic does).
fn grpc_timeout(headers: &tonic::codegen::http::HeaderMap) -> Option<Duration> {
    let value = headers.get("grpc-timeout")?.to_str().ok()?;
    let (digits, unit) = value.split_at(value.len().checked_sub(1)?);
    if digits.is_empty() || digits.len() > 8 || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    let n: u64 = digits.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(n * 3600),
        "M" => Duration::from_secs(n * 60),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

/// Around the generated planning server: a call that tonic answers before
/// the handler runs (undecodable request bytes: INTERNAL; a message over
/// `--max-message-bytes`: OUT_OF_RANGE; an unknown method: UNIMPLEMENTED)
/// would otherwise leave no log line but the outermost layer's, since the
/// handler is where calls are logged. Such a call gets a warn line saying
/// why; it is counted, like every call, by the outermost layer.
#[derive(Clone)]
pub(crate) struct LogRefusals<S>(pub(crate) S);

impl<S> Service<HttpRequest> for LogRefusals<S>
where
    S: Service<HttpRequest, Response = HttpResponse>,
    S::Future: Send + 'static,
{
    type Response = HttpResponse;
    type Error = S::Error;
    type Future = BoxFuture<HttpResponse, S::Error>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), S::Error>> {
        self.0.poll_ready(cx)
    }

    fn call(&mut self, request: HttpRequest) -> Self::Future {
        let method = method_of(request.uri().path());
        let call = self.0.call(request);
        Box::pin(async move {
            let response = call.await?;
            // A refusal is trailers-only: its status is in the headers.
            if crate::metrics::current_call_handled().is_none()
                && let Some(status) = tonic::Status::from_header_map(response.headers())
                && status.code() != tonic::Code::Ok
            {
                // tonic's names, as the handler's `finished` lines have them.
                tracing::warn!(method, code = ?status.code(), error = status.message(), "refused before planning: the request could not be decoded, was too large, or named no method");
            }
            Ok(response)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(v: &str) -> tonic::codegen::http::HeaderMap {
        let mut h = tonic::codegen::http::HeaderMap::new();
        h.insert("grpc-timeout", v.parse().unwrap());
        h
    }

    #[test]
    fn grpc_timeout_parses_every_unit_and_ignores_malformed_values() {
        assert_eq!(grpc_timeout(&header("2H")), Some(Duration::from_secs(7200)));
        assert_eq!(grpc_timeout(&header("3M")), Some(Duration::from_secs(180)));
        assert_eq!(grpc_timeout(&header("10S")), Some(Duration::from_secs(10)));
        assert_eq!(grpc_timeout(&header("250m")), Some(Duration::from_millis(250)));
        assert_eq!(grpc_timeout(&header("99999999u")), Some(Duration::from_micros(99_999_999)));
        assert_eq!(grpc_timeout(&header("7n")), Some(Duration::from_nanos(7)));
        for bad in ["", "S", "123456789S", "10s", "1.5S", "-1S", "10"] {
            assert_eq!(grpc_timeout(&header(bad)), None, "{bad:?}");
        }
        assert_eq!(grpc_timeout(&tonic::codegen::http::HeaderMap::new()), None);
    }

    /// The status a response carries in its headers (trailers-only).
    fn status_of(r: &HttpResponse) -> tonic::Status {
        tonic::Status::from_header_map(r.headers()).expect("a trailers-only response")
    }

    /// Which deadline ends a call that never answers: the shorter of the
    /// client's and the server's, as DEADLINE_EXCEEDED naming it; without
    /// either the call is left alone.
    #[tokio::test]
    async fn the_shorter_deadline_ends_a_call_with_deadline_exceeded() {
        let never = tower::service_fn(|_: HttpRequest| std::future::pending::<Result<HttpResponse, Infallible>>());
        let request = |timeout: Option<&str>| {
            let mut r = HttpRequest::new(tonic::body::Body::default());
            *r.uri_mut() = "/alc.v1.ActiveLoopClosure/ComputeTarget".parse().unwrap();
            if let Some(t) = timeout {
                r.headers_mut().insert("grpc-timeout", t.parse().unwrap());
            }
            r
        };
        let hour = Some(Duration::from_secs(3600));
        for (default, timeout, whose) in [
            (Some(Duration::from_millis(50)), None, "--default-deadline"),
            (Some(Duration::from_millis(50)), Some("1H"), "--default-deadline"),
            (hour, Some("50m"), "the client's deadline of 0.05 s"),
            (None, Some("50000u"), "the client's deadline of 0.05 s"),
        ] {
            let mut service = tower::Layer::layer(&DeadlineLayer(default), never);
            let r = tokio::time::timeout(Duration::from_secs(5), service.ready().await.unwrap().call(request(timeout)))
                .await
                .expect("the deadline did not fire")
                .unwrap();
            let status = status_of(&r);
            assert_eq!(status.code(), tonic::Code::DeadlineExceeded, "{timeout:?}");
            assert!(status.message().contains(whose), "{timeout:?}: {}", status.message());
        }
        let mut no_default = tower::Layer::layer(&DeadlineLayer(None), never);
        let unbounded = tokio::time::timeout(Duration::from_millis(200), no_default.ready().await.unwrap().call(request(None))).await;
        assert!(unbounded.is_err(), "a call without any deadline was ended");
        // A call that answers in time passes through untouched.
        let quick = tower::service_fn(|_: HttpRequest| async { Ok::<_, Infallible>(tonic::Status::ok("").into_http()) });
        let mut quick = tower::Layer::layer(&DeadlineLayer(Some(Duration::from_secs(5))), quick);
        let r = quick.ready().await.unwrap().call(request(Some("5S"))).await.unwrap();
        assert_eq!(status_of(&r).code(), tonic::Code::Ok);
    }

    /// A planning call to `path` with `authorization` metadata (if any).
    fn call_with(authorization: Option<&str>) -> HttpRequest {
        let mut r = HttpRequest::new(tonic::body::Body::default());
        *r.uri_mut() = "/alc.v1.ActiveLoopClosure/ShouldTrigger".parse().unwrap();
        if let Some(a) = authorization {
            r.headers_mut().insert("authorization", a.parse().unwrap());
        }
        r
    }

    /// Without one of the tokens a call is answered UNAUTHENTICATED and the
    /// service behind (admission) never sees it, not even asked to be
    /// ready; with one it passes, whichever line of the token file it is.
    #[tokio::test]
    async fn only_calls_with_a_token_reach_admission() {
        let (mock, mut handle) = tower_test::mock::pair::<HttpRequest, HttpResponse>();
        let inner = mock.map_err(|e| -> Infallible { panic!("the mock failed: {e}") });
        let mut service = Authenticated::new(inner, Some("first\n\n  second  \n"));
        handle.allow(0);
        for bad in [None, Some("Bearer"), Some("Bearer "), Some("first"), Some("Bearer firs"), Some("Bearer firstsecond"), Some("bearer first")] {
            let r = service.ready().await.unwrap().call(call_with(bad)).await.unwrap();
            assert_eq!(status_of(&r).code(), tonic::Code::Unauthenticated, "{bad:?}");
        }
        assert!(
            tokio::time::timeout(Duration::from_millis(20), handle.next_request()).await.is_err(),
            "a call without the token reached admission"
        );
        handle.allow(2);
        for good in ["Bearer first", "Bearer second"] {
            let answer = tokio::spawn(service.ready().await.unwrap().call(call_with(Some(good))));
            let (request, reply) = handle.next_request().await.expect("the call passed");
            assert_eq!(request.headers()["authorization"], good);
            reply.send_response(tonic::Status::ok("").into_http());
            assert_eq!(status_of(&answer.await.unwrap().unwrap()).code(), tonic::Code::Ok);
        }
        // Without configured tokens every call passes.
        let (mock, mut handle) = tower_test::mock::pair::<HttpRequest, HttpResponse>();
        let mut open = Authenticated::new(mock.map_err(|e| -> Infallible { panic!("{e}") }), None);
        let answer = tokio::spawn(open.ready().await.unwrap().call(call_with(None)));
        handle.next_request().await.expect("passed").1.send_response(tonic::Status::ok("").into_http());
        assert_eq!(status_of(&answer.await.unwrap().unwrap()).code(), tonic::Code::Ok);
    }

    #[test]
    fn method_labels_are_the_planning_methods_or_unknown() {
        assert_eq!(method_of("/alc.v1.ActiveLoopClosure/ComputeTarget"), "ComputeTarget");
        assert_eq!(method_of("/alc.v1.ActiveLoopClosure/ShouldTrigger"), "ShouldTrigger");
        assert_eq!(method_of("/alc.v1.ActiveLoopClosure/Nope"), "unknown");
        assert_eq!(method_of("/other/ComputeTarget"), "unknown");
    }
}
