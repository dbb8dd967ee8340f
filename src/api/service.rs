//! The tonic service: validation and planning run on the blocking pool, off
//! the async runtime's worker threads.

use crate::api::{convert, response};
use crate::core;
use crate::proto::{self, active_loop_closure_server::ActiveLoopClosure};
use tonic::{Request, Response, Status};

/// The `alc.v1.ActiveLoopClosure` service. Stateless: every request carries
/// all it needs.
#[derive(Clone, Copy, Debug, Default)]
pub struct AlcService;

/// Runs CPU-bound work on tokio's blocking pool. A panic in it (a bug, never
/// bad input) becomes INTERNAL for this request; the server keeps serving.
async fn blocking<T: Send + 'static>(work: impl FnOnce() -> Result<T, Status> + Send + 'static) -> Result<T, Status> {
    tokio::task::spawn_blocking(work).await.map_err(|e| {
        tracing::error!(error = %e, "planning task failed");
        Status::internal("planning failed unexpectedly")
    })?
}

fn rejected(method: &'static str, e: &crate::api::FieldError) {
    tracing::info!(method, error = %e, "rejected: invalid argument");
}

/// A planning error as a status. The only one today comes from covariance
/// recovery on a graph whose information the client sent: bad input.
fn plan_failed(method: &'static str, p: &core::PlanningProblem, e: core::planner::PlanError) -> Status {
    use core::covariance::CovarianceError;
    let core::planner::PlanError::Covariance(e) = e;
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
        let reply = blocking(move || {
            let problem = convert::compute_target_problem(request).inspect_err(|e| rejected("ComputeTarget", e))?;
            let decision = core::compute_target(&problem).map_err(|e| plan_failed("ComputeTarget", &problem, e))?;
            planned("ComputeTarget", &problem, &decision);
            Ok(response::compute_target_response(&problem.graph, &decision))
        })
        .await?;
        Ok(Response::new(reply))
    }

    async fn should_trigger(
        &self,
        request: Request<proto::ShouldTriggerRequest>,
    ) -> Result<Response<proto::ShouldTriggerResponse>, Status> {
        let request = request.into_inner();
        let reply = blocking(move || {
            let (problem, seconds) =
                convert::should_trigger_problem(request).inspect_err(|e| rejected("ShouldTrigger", e))?;
            let decision =
                core::should_trigger(&problem, seconds).map_err(|e| plan_failed("ShouldTrigger", &problem, e))?;
            planned("ShouldTrigger", &problem, &decision.decision);
            tracing::info!(trigger = decision.trigger, threshold = decision.threshold, "trigger decision");
            Ok(response::should_trigger_response(&problem.graph, &decision))
        })
        .await?;
        Ok(Response::new(reply))
    }
}
