//! One planning call as the server records it: its span (method, sizes,
//! outcome), its `finished` log line and metrics record written exactly
//! once however it ends, and who made it (its tenant).

use crate::api::limits::RequestCounts;
use crate::api::resolve::Parts;
use crate::api::state::Tenant;
use tonic::{Request, Status};

/// One span per request: its method and size, and (recorded at the end)
/// its outcome as a gRPC status code. Every log line of the request
/// carries these fields.
pub(crate) fn request_span(method: &'static str, c: &RequestCounts, p: &Parts) -> tracing::Span {
    tracing::info_span!(
        "request",
        method,
        keyframes = c.keyframes + c.update_keyframes,
        edges = c.edges + c.update_edges,
        cells = c.map.map_or(0, |m| m.2),
        map_update = p.map_update.is_some(),
        graph_update = p.graph_update.is_some(),
        outcome = tracing::field::Empty,
    )
}

/// One call's record: when it ends (answered, refused, or dropped by its
/// deadline or client) it logs a `finished` line in its span and counts in
/// the metrics, exactly once.
pub(crate) struct Call {
    span: tracing::Span,
    method: &'static str,
    started: std::time::Instant,
    finished: std::cell::Cell<bool>,
    deadline: Option<std::time::Instant>,
}

/// When the call's deadline expires, put in the request's extensions by
/// the server's deadline layer, so that a call dropped unanswered is
/// recorded as DEADLINE_EXCEEDED (its deadline passed) or CANCELLED (its
/// client went away first).
#[derive(Clone, Copy, Debug)]
pub struct CallDeadline(pub std::time::Instant);

impl Call {
    pub(crate) fn new(method: &'static str, span: tracing::Span, deadline: Option<std::time::Instant>) -> Self {
        Self { span, method, started: std::time::Instant::now(), finished: std::cell::Cell::new(false), deadline }
    }

    fn finish(&self, code: tonic::Code, error: Option<&str>) {
        if self.finished.replace(true) {
            return;
        }
        crate::metrics::call_finished(self.method, code, self.started.elapsed().as_secs_f64());
        let code = outcome_name(code);
        self.span.record("outcome", code);
        match error {
            Some(error) => tracing::info!(parent: &self.span, outcome = code, error, "finished"),
            None => tracing::info!(parent: &self.span, outcome = code, "finished"),
        }
    }

    pub(crate) fn failed(&self, status: &Status) {
        self.finish(status.code(), Some(status.message()));
    }

    pub(crate) fn ok(&self) {
        self.finish(tonic::Code::Ok, None);
    }
}

/// A status code as the `outcome` field spells it: tonic's name of it (its
/// `Debug`), without formatting one per call.
fn outcome_name(code: tonic::Code) -> &'static str {
    use tonic::Code::*;
    match code {
        Ok => "Ok",
        Cancelled => "Cancelled",
        Unknown => "Unknown",
        InvalidArgument => "InvalidArgument",
        DeadlineExceeded => "DeadlineExceeded",
        NotFound => "NotFound",
        AlreadyExists => "AlreadyExists",
        PermissionDenied => "PermissionDenied",
        ResourceExhausted => "ResourceExhausted",
        FailedPrecondition => "FailedPrecondition",
        Aborted => "Aborted",
        OutOfRange => "OutOfRange",
        Unimplemented => "Unimplemented",
        Internal => "Internal",
        Unavailable => "Unavailable",
        DataLoss => "DataLoss",
        Unauthenticated => "Unauthenticated",
    }
}

impl Drop for Call {
    /// Dropped unanswered: the deadline expired or the client went away
    /// (the client sees DEADLINE_EXCEEDED or CANCELLED).
    fn drop(&mut self) {
        if self.deadline.is_some_and(|d| std::time::Instant::now() >= d) {
            self.finish(tonic::Code::DeadlineExceeded, Some("dropped before an answer: the deadline expired"));
        } else {
            self.finish(tonic::Code::Cancelled, Some("dropped before an answer: the client went away"));
        }
    }
}


/// Logs a planned request: its sizes, work and outcome.
pub(crate) fn planned(method: &'static str, p: &alc_core::PlanningProblem, d: &alc_core::Decision) {
    tracing::info!(
        method,
        keyframes = p.graph.keyframes().len(),
        edges = p.graph.edges().len(),
        cells = p.grid.as_ref().map_or(0, |g| g.cells.len()),
        candidates = d.statistics.candidate_count,
        astar_calls = d.statistics.astar_calls,
        cells_expanded = d.statistics.cells_expanded,
        seconds = d.statistics.compute_seconds,
        target = d.target.is_ok(),
        "planned"
    );
}

/// The tenant of a call: its bearer token and client certificate.
pub(crate) fn tenant_of<T>(r: &Request<T>) -> Tenant {
    let token = r.metadata().get("authorization").map(|v| v.as_bytes()).map(|v| v.strip_prefix(b"Bearer ").unwrap_or(v));
    let certs = r.peer_certs();
    let cert = certs.as_ref().and_then(|c| c.first()).map(|c| c.as_ref());
    Tenant::of(token, cert)
}

#[cfg(test)]
mod tests {
    #[test]
    fn outcome_names_are_tonics_debug_names() {
        for code in (0..=16).map(tonic::Code::from_i32) {
            assert_eq!(super::outcome_name(code), format!("{code:?}"));
        }
    }
}
