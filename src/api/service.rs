//! The tonic service: validation and planning run on the blocking pool, off
//! the async runtime's worker threads, and stop when the request is dropped
//! (its deadline expired or its client went away).

use crate::api::{convert, response};
use crate::core;
use crate::core::cancel::{Cancel, CancelOnDrop};
use crate::proto::{self, active_loop_closure_server::ActiveLoopClosure};
use std::sync::atomic::{AtomicUsize, Ordering};
use tonic::{Request, Response, Status};

/// Per-request size limits, checked before any work on the request.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Limits {
    /// Most grid cells (`width × height`) a request may carry.
    pub max_grid_cells: u64,
    /// Most keyframes a request's graph may carry.
    pub max_keyframes: usize,
}

impl Default for Limits {
    /// 4096 × 4096 cells and 200,000 keyframes: far beyond a building, well
    /// within the default message size.
    fn default() -> Self {
        Self { max_grid_cells: 4096 * 4096, max_keyframes: 200_000 }
    }
}

/// The `alc.v1.ActiveLoopClosure` service. Stateless: every request carries
/// all it needs.
#[derive(Clone, Copy, Debug, Default)]
pub struct AlcService {
    limits: Limits,
}

impl AlcService {
    /// The service with these per-request limits.
    pub fn new(limits: Limits) -> Self {
        Self { limits }
    }

    /// `RESOURCE_EXHAUSTED`, naming the field, when the request is larger
    /// than the limits: cheap checks on the undecoded sizes, so an oversized
    /// request costs no validation or planning.
    fn check_limits(&self, graph: Option<&proto::PoseGraph>, map: Option<&proto::OccupancyGrid>) -> Result<(), Status> {
        // The cells actually sent: a width × height that does not match
        // them is malformed, and validation says so (INVALID_ARGUMENT).
        if let Some(m) = map
            && m.data.len() as u64 > self.limits.max_grid_cells
        {
            return Err(Status::resource_exhausted(format!(
                "map: {} × {} = {} cells is more than this server accepts ({}, set by --max-grid-cells)",
                m.width,
                m.height,
                m.data.len(),
                self.limits.max_grid_cells
            )));
        }
        if let Some(g) = graph
            && g.keyframes.len() > self.limits.max_keyframes
        {
            return Err(Status::resource_exhausted(format!(
                "graph.keyframes: {} keyframes is more than this server accepts ({}, set by --max-keyframes)",
                g.keyframes.len(),
                self.limits.max_keyframes
            )));
        }
        Ok(())
    }
}

/// Planning jobs running right now in this process, on the blocking pool:
/// a job that keeps running after its request was dropped shows here.
pub fn running_jobs() -> usize {
    RUNNING.load(Ordering::Relaxed)
}

static RUNNING: AtomicUsize = AtomicUsize::new(0);

/// Decrements [`RUNNING`] when a job ends, however it ends.
struct Running;

impl Drop for Running {
    fn drop(&mut self) {
        RUNNING.fetch_sub(1, Ordering::Relaxed);
    }
}

/// Runs CPU-bound work on tokio's blocking pool. A panic in it (a bug, never
/// bad input) becomes INTERNAL for this request; the server keeps serving.
async fn blocking<T: Send + 'static>(work: impl FnOnce() -> Result<T, Status> + Send + 'static) -> Result<T, Status> {
    let work = move || {
        RUNNING.fetch_add(1, Ordering::Relaxed);
        let _running = Running;
        work()
    };
    tokio::task::spawn_blocking(work).await.map_err(|e| {
        tracing::error!(error = %e, "planning task failed");
        Status::internal("planning failed unexpectedly")
    })?
}

/// One span per request: its method and size, and (recorded at the end)
/// its outcome as a gRPC status code. Every log line of the request
/// carries these fields.
fn request_span(method: &'static str, graph: Option<&proto::PoseGraph>, map: Option<&proto::OccupancyGrid>) -> tracing::Span {
    tracing::info_span!(
        "request",
        method,
        keyframes = graph.map_or(0, |g| g.keyframes.len()),
        edges = graph.map_or(0, |g| g.edges.len()),
        cells = map.map_or(0, |m| m.data.len()),
        outcome = tracing::field::Empty,
    )
}

/// One call's record: when it ends (answered, refused, or dropped by its
/// deadline or client) it logs a `finished` line in its span and counts in
/// the metrics, exactly once.
struct Call {
    span: tracing::Span,
    method: &'static str,
    started: std::time::Instant,
    finished: std::cell::Cell<bool>,
}

impl Call {
    fn new(method: &'static str, span: tracing::Span) -> Self {
        Self { span, method, started: std::time::Instant::now(), finished: std::cell::Cell::new(false) }
    }

    fn finish(&self, code: tonic::Code, error: Option<&str>) {
        if self.finished.replace(true) {
            return;
        }
        crate::metrics::call_finished(self.method, code, self.started.elapsed().as_secs_f64());
        let code = format!("{code:?}");
        self.span.record("outcome", code.as_str());
        match error {
            Some(error) => tracing::info!(parent: &self.span, outcome = code, error, "finished"),
            None => tracing::info!(parent: &self.span, outcome = code, "finished"),
        }
    }

    fn failed(&self, status: &Status) {
        self.finish(status.code(), Some(status.message()));
    }

    fn ok(&self) {
        self.finish(tonic::Code::Ok, None);
    }
}

impl Drop for Call {
    /// Dropped unanswered: the deadline expired or the client went away
    /// (the client sees DEADLINE_EXCEEDED or CANCELLED).
    fn drop(&mut self) {
        self.finish(tonic::Code::Cancelled, Some("dropped before an answer: deadline expired or client went away"));
    }
}

fn rejected(method: &'static str, e: &crate::api::FieldError) {
    tracing::info!(method, error = %e, "rejected: invalid argument");
}

/// A planning error as a status. The only one today comes from covariance
/// recovery on a graph whose information the client sent: bad input.
fn plan_failed(method: &'static str, p: &core::PlanningProblem, e: core::planner::PlanError) -> Status {
    use core::covariance::CovarianceError;
    let e = match e {
        core::planner::PlanError::Covariance(e) => e,
        core::planner::PlanError::Cancelled => {
            tracing::info!(method, "cancelled: deadline expired or client gone");
            return Status::cancelled("planning stopped: the deadline expired or the client cancelled");
        }
    };
    let kfs = p.graph.keyframes();
    let field: crate::api::FieldError = match e {
        CovarianceError::MissingInformation { edge } => crate::api::FieldError::new(
            format!("graph.edges[{edge}].information"),
            "required when parameters.metric is UNCERTAINTY_METRIC_NEIGHBOR_D_OPT",
        ),
        CovarianceError::Singular { keyframes } => {
            let ids: Vec<u64> = keyframes.iter().map(|&i| kfs[i].id).collect();
            crate::api::FieldError::new(
                "graph",
                format!("the information matrix is singular: keyframes {ids:?} are not constrained by the edges' information"),
            )
        }
        CovarianceError::Factorization(s) => {
            tracing::error!(method, error = %s, "covariance recovery failed");
            return Status::internal(format!("covariance recovery failed: {s}"));
        }
    };
    rejected(method, &field);
    field.into()
}

fn planned(method: &'static str, p: &core::PlanningProblem, d: &core::Decision) {
    tracing::info!(
        method,
        keyframes = p.graph.keyframes().len(),
        edges = p.graph.edges().len(),
        cells = p.grid.cells.len(),
        candidates = d.statistics.candidate_count,
        astar_calls = d.statistics.astar_calls,
        cells_expanded = d.statistics.cells_expanded,
        seconds = d.statistics.compute_seconds,
        target = d.target.is_ok(),
        "planned"
    );
}

#[tonic::async_trait]
impl ActiveLoopClosure for AlcService {
    async fn compute_target(
        &self,
        request: Request<proto::ComputeTargetRequest>,
    ) -> Result<Response<proto::ComputeTargetResponse>, Status> {
        let request = request.into_inner();
        let span = request_span("ComputeTarget", request.graph.as_ref(), request.map.as_ref());
        let call = Call::new("ComputeTarget", span.clone());
        self.check_limits(request.graph.as_ref(), request.map.as_ref()).inspect_err(|s| call.failed(s))?;
        // Dropping this future (deadline, disconnect) drops the guard, which
        // stops the blocking work at its next search expansion.
        let cancel = Cancel::new();
        let _guard = CancelOnDrop(cancel.clone());
        let job_span = span.clone();
        let reply = blocking(move || {
            let _in_span = job_span.enter();
            let problem = convert::compute_target_problem(request).inspect_err(|e| rejected("ComputeTarget", e))?;
            let decision = core::planner::compute_target_cancellable(&problem, &cancel)
                .map_err(|e| plan_failed("ComputeTarget", &problem, e))?;
            planned("ComputeTarget", &problem, &decision);
            Ok(response::compute_target_response(&problem.graph, &decision))
        })
        .await
        .inspect_err(|s| call.failed(s))?;
        call.ok();
        Ok(Response::new(reply))
    }

    async fn should_trigger(
        &self,
        request: Request<proto::ShouldTriggerRequest>,
    ) -> Result<Response<proto::ShouldTriggerResponse>, Status> {
        let request = request.into_inner();
        let span = request_span("ShouldTrigger", request.graph.as_ref(), request.map.as_ref());
        let call = Call::new("ShouldTrigger", span.clone());
        self.check_limits(request.graph.as_ref(), request.map.as_ref()).inspect_err(|s| call.failed(s))?;
        let cancel = Cancel::new();
        let _guard = CancelOnDrop(cancel.clone());
        let job_span = span.clone();
        let reply = blocking(move || {
            let _in_span = job_span.enter();
            let (problem, seconds) =
                convert::should_trigger_problem(request).inspect_err(|e| rejected("ShouldTrigger", e))?;
            let decision = core::planner::should_trigger_cancellable(&problem, seconds, &cancel)
                .map_err(|e| plan_failed("ShouldTrigger", &problem, e))?;
            planned("ShouldTrigger", &problem, &decision.decision);
            tracing::info!(trigger = decision.trigger, threshold = decision.threshold, "trigger decision");
            Ok(response::should_trigger_response(&problem.graph, &decision))
        })
        .await
        .inspect_err(|s| call.failed(s))?;
        call.ok();
        Ok(Response::new(reply))
    }
}
