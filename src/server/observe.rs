//! The server's outermost layer: every call on the main port gets a
//! request id and a tracing span that carries it, and every planning call
//! is counted once, with its whole duration, when its answer is sent —
//! also the calls that the layers inside refuse before the planning
//! handler (drain, deadline, bearer token, load shedding, wire limits,
//! undecodable bytes).
//!
//! The request id is the W3C Trace Context trace id (the second field of a
//! valid `traceparent` header) when the client sends one, so that the
//! server's log lines join the client's trace; otherwise a fresh random
//! id of the same form (32 lowercase hex digits). It is the `request_id`
//! field of the `call` span, which is the parent of every span and log
//! line of the call, and the response's `x-request-id` header.

use super::{HttpRequest, HttpResponse};
use crate::metrics::CallRecord;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use tonic::codegen::BoxFuture;
use tonic::codegen::http::{HeaderMap, HeaderValue};
use tracing::Instrument;

/// The response header that echoes the call's request id.
pub const REQUEST_ID_HEADER: &str = "x-request-id";

/// The trace id of a W3C `traceparent` header
/// (`version-traceid-parentid-flags`, lowercase hex) when it is valid:
/// version not `ff`, and neither id all zeros (the specification's invalid
/// values). Later versions may append fields after the flags.
pub fn trace_id(traceparent: &str) -> Option<&str> {
    let mut fields = traceparent.trim().split('-');
    let (version, trace, parent, flags) = (fields.next()?, fields.next()?, fields.next()?, fields.next()?);
    let hex = |s: &str, n: usize| s.len() == n && s.bytes().all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b));
    let zero = |s: &str| s.bytes().all(|b| b == b'0');
    let valid = hex(version, 2)
        && version != "ff"
        && hex(trace, 32)
        && !zero(trace)
        && hex(parent, 16)
        && !zero(parent)
        && hex(flags, 2)
        && (version != "00" || fields.next().is_none());
    valid.then_some(trace)
}

/// A fresh request id: 128 random bits as 32 hex digits, the form of a
/// trace id. The bits come from std's randomly keyed SipHash over a
/// process-wide counter and the clock: unique per call, not a secret.
fn fresh_id() -> String {
    use std::hash::{BuildHasher, Hasher};
    use std::sync::OnceLock;
    use std::sync::atomic::{AtomicU64, Ordering};
    static KEYS: OnceLock<[std::collections::hash_map::RandomState; 2]> = OnceLock::new();
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let keys = KEYS.get_or_init(|| [std::collections::hash_map::RandomState::new(), std::collections::hash_map::RandomState::new()]);
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos());
    let half = |k: &std::collections::hash_map::RandomState| {
        let mut h = k.build_hasher();
        h.write_u64(n);
        h.write_u128(nanos);
        h.finish()
    };
    format!("{:016x}{:016x}", half(&keys[0]), half(&keys[1]))
}

/// The request id of a call with these headers.
pub fn request_id(headers: &HeaderMap) -> String {
    headers.get("traceparent").and_then(|v| v.to_str().ok()).and_then(trace_id).map_or_else(fresh_id, str::to_string)
}

/// [`Observe`] around every service of the main port.
#[derive(Clone)]
pub(crate) struct ObserveLayer(pub(crate) crate::metrics::Metrics);

impl<S> tower::Layer<S> for ObserveLayer {
    type Service = Observe<S>;

    fn layer(&self, inner: S) -> Observe<S> {
        Observe { inner, metrics: self.0.clone() }
    }
}

/// See the module's documentation.
#[derive(Clone)]
pub(crate) struct Observe<S> {
    inner: S,
    metrics: crate::metrics::Metrics,
}

impl<S> tower::Service<HttpRequest> for Observe<S>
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

    fn call(&mut self, mut request: HttpRequest) -> Self::Future {
        let path = request.uri().path();
        let planning = path.starts_with("/alc.v1.ActiveLoopClosure/");
        let method = super::layers::method_of(path);
        let id = request_id(request.headers());
        let span = tracing::info_span!("call", request_id = %id, path = %path);
        let record = CallRecord::new(self.metrics.clone(), method, planning);
        request.extensions_mut().insert(record.clone());
        let response = {
            let _entered = span.enter();
            self.inner.call(request)
        };
        let guard = Finish { record: record.clone(), span: span.clone() };
        let call = crate::metrics::in_call(record, response);
        Box::pin(
            async move {
                // Declared in this order, so that a call dropped unanswered
                // drops its inner future (whose handler then records how it
                // ended) before the guard counts it.
                let guard = guard;
                let call = call;
                let mut response = call.await?;
                if let Ok(value) = HeaderValue::from_str(&id) {
                    response.headers_mut().insert(REQUEST_ID_HEADER, value);
                }
                // A trailers-only answer (every refusal) carries its status
                // in the headers: the call ends here.
                if let Some(code) = header_code(response.headers()) {
                    guard.finish(code);
                    return Ok(response);
                }
                let (parts, body) = response.into_parts();
                Ok(HttpResponse::from_parts(parts, tonic::body::Body::new(Counted { inner: body, guard: Some(guard) })))
            }
            .instrument(span),
        )
    }
}

/// The `grpc-status` of a header or trailer map, if it has one.
fn header_code(headers: &HeaderMap) -> Option<tonic::Code> {
    let value = headers.get("grpc-status")?.to_str().ok()?.parse::<i32>().ok()?;
    Some(tonic::Code::from_i32(value))
}

/// Counts its call when told its code, or when dropped before (the client
/// went away, or the response could not be sent): then with the code the
/// handler recorded, else CANCELLED.
struct Finish {
    record: Arc<CallRecord>,
    span: tracing::Span,
}

impl Finish {
    fn finish(&self, code: tonic::Code) {
        if self.record.finish(code) && self.record.handled().is_none() && self.record.counted() {
            // The handler logs its own `finished` line; this call never
            // reached it. Its outcome in tonic's names, as the handler's.
            tracing::info!(parent: &self.span, outcome = ?code, "finished before planning");
        }
    }
}

impl Drop for Finish {
    fn drop(&mut self) {
        let code = self.record.handled().unwrap_or(tonic::Code::Cancelled);
        self.finish(code);
    }
}

/// A response body that counts its call when its trailers (with the
/// status) pass, or when it is dropped unfinished.
struct Counted {
    inner: tonic::body::Body,
    guard: Option<Finish>,
}

impl http_body::Body for Counted {
    type Data = tonic::codegen::Bytes;
    type Error = tonic::Status;

    fn poll_frame(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Result<http_body::Frame<tonic::codegen::Bytes>, tonic::Status>>> {
        let this = &mut *self;
        let frame = Pin::new(&mut this.inner).poll_frame(cx);
        match &frame {
            Poll::Ready(Some(Ok(f))) => {
                if let Some(code) = f.trailers_ref().and_then(header_code)
                    && let Some(guard) = this.guard.take()
                {
                    guard.finish(code);
                }
            }
            Poll::Ready(Some(Err(status))) => {
                if let Some(guard) = this.guard.take() {
                    guard.finish(status.code());
                }
            }
            // Ended without a status trailer: the handler's code, else OK
            // (the body ended cleanly).
            Poll::Ready(None) => {
                if let Some(guard) = this.guard.take() {
                    guard.finish(guard.record.handled().unwrap_or(tonic::Code::Ok));
                }
            }
            Poll::Pending => {}
        }
        frame
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn traceparent_gives_its_trace_id_only_when_valid() {
        let good = "00-4bf92f3577b34da6a3ce929d0e0e4736-00f067aa0ba902b7-01";
        assert_eq!(trace_id(good), Some("4bf92f3577b34da6a3ce929d0e0e4736"));
        // A later version may carry more fields.
        assert_eq!(trace_id("01-4bf92f3577b34da6a3ce929d0e0e4736-00f067aa0ba902b7-01-extra"), Some("4bf92f3577b34da6a3ce929d0e0e4736"));
        for bad in [
            "",
            "00-4bf92f3577b34da6a3ce929d0e0e4736-00f067aa0ba902b7",
            "00-4bf92f3577b34da6a3ce929d0e0e4736-00f067aa0ba902b7-01-extra",
            "ff-4bf92f3577b34da6a3ce929d0e0e4736-00f067aa0ba902b7-01",
            "00-00000000000000000000000000000000-00f067aa0ba902b7-01",
            "00-4bf92f3577b34da6a3ce929d0e0e4736-0000000000000000-01",
            "00-4BF92F3577B34DA6A3CE929D0E0E4736-00f067aa0ba902b7-01",
            "00-4bf92f3577b34da6a3ce929d0e0e473-00f067aa0ba902b7-01",
            "00-4bf92f3577b34da6a3ce929d0e0e4736-00f067aa0ba902b7-1",
        ] {
            assert_eq!(trace_id(bad), None, "{bad:?}");
        }
    }

    #[test]
    fn fresh_ids_are_trace_id_shaped_and_distinct() {
        let ids: std::collections::HashSet<String> = (0..1000).map(|_| fresh_id()).collect();
        assert_eq!(ids.len(), 1000);
        for id in &ids {
            assert!(trace_id(&format!("00-{id}-00f067aa0ba902b7-01")).is_some(), "{id}");
        }
        let mut headers = HeaderMap::new();
        assert_eq!(request_id(&headers).len(), 32);
        headers.insert("traceparent", HeaderValue::from_static("00-4bf92f3577b34da6a3ce929d0e0e4736-00f067aa0ba902b7-01"));
        assert_eq!(request_id(&headers), "4bf92f3577b34da6a3ce929d0e0e4736");
    }
}
