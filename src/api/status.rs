//! Errors as gRPC statuses: what planning fails with, and the cache misses
//! a client resends on.

use tonic::Status;

/// A candidate limit as `RESOURCE_EXHAUSTED`, naming the parameters that
/// make the candidates and the flag that limits them.
pub(crate) fn too_large(method: &'static str, e: &alc_core::candidates::CandidateError) -> Status {
    use alc_core::candidates::CandidateError;
    let message = match e {
        CandidateError::TooManyCandidates { count, limit } => format!(
            "parameters: {count} candidates pass the filters of Alg. 1, more than this server plans ({limit}, set by \
             --max-candidates); raise parameters.downsample_stride or lower parameters.max_euclidean_range"
        ),
        CandidateError::TooManyMembers { limit, candidates, total, .. } => format!(
            "parameters.cluster_radius: the clusters hold more than {limit} keyframes in all (passed at candidate \
             {candidates} of {total}), more than this server plans (set by --max-cluster-members); lower \
             parameters.cluster_radius or raise parameters.downsample_stride"
        ),
        CandidateError::Cancelled => return Status::cancelled("planning stopped: the deadline expired or the client cancelled"),
    };
    tracing::info!(method, error = %message, "refused: too much work");
    exhausted(message)
}

/// A planning error as a status: covariance recovery failing on the
/// information the client sent is bad input (INVALID_ARGUMENT naming the
/// field); a candidate limit is RESOURCE_EXHAUSTED; a cancelled plan is
/// CANCELLED.
pub(crate) fn plan_failed(method: &'static str, p: &alc_core::PlanningProblem, e: alc_core::planner::PlanError) -> Status {
    use alc_core::covariance::CovarianceError;
    let e = match e {
        alc_core::planner::PlanError::Covariance(e) => e,
        alc_core::planner::PlanError::Cancelled => {
            tracing::info!(method, "cancelled: deadline expired or client gone");
            return Status::cancelled("planning stopped: the deadline expired or the client cancelled");
        }
        alc_core::planner::PlanError::TooLarge(e) => return too_large(method, &e),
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
        CovarianceError::Unrepresentable { keyframes } => {
            let ids: Vec<u64> = keyframes.iter().map(|&i| kfs[i].id).collect();
            crate::api::FieldError::new(
                "graph",
                format!(
                    "Neighbor D-optimality's ΔU between keyframes {ids:?} is beyond the double range (over 1.8e308): the edges' \
                     information leaves their relative pose almost unconstrained next to parameters.closure_noise; \
                     check the information matrices' scale"
                ),
            )
        }
        CovarianceError::Cancelled => {
            return Status::cancelled("planning stopped: the deadline expired or the client cancelled");
        }
        CovarianceError::WouldOverrun { step, predicted, left, variables } => {
            let message = format!(
                "planning stopped before {} of the information matrix ({variables} variables): at this server's pace it \
                 would take about {:.2} s, more than the {:.2} s left before the deadline; set a longer deadline \
                 (grpc-timeout) or send a smaller graph",
                step.name(),
                predicted.as_secs_f64(),
                left.as_secs_f64()
            );
            tracing::info!(method, error = %message, "refused: would overrun its deadline");
            return Status::deadline_exceeded(message);
        }
        CovarianceError::OutOfMemory(s) => {
            tracing::info!(method, error = %s, "factor refused by the memory budget");
            return Status::resource_exhausted(s);
        }
        CovarianceError::Factorization(s) => {
            tracing::error!(method, error = %s, "covariance recovery failed");
            return Status::internal(format!("covariance recovery failed: {s}"));
        }
    };
    rejected(method, &field);
    field.into()
}
/// `FAILED_PRECONDITION` for a reference the cache does not hold, with the
/// ErrorInfo a client resends on.
pub(crate) fn not_held(field: &str, what: &str, digest: &str, reason: &str) -> Status {
    use tonic_types::{ErrorDetails, StatusExt};
    let metadata = std::collections::HashMap::from([("field".to_owned(), field.to_owned()), ("digest".to_owned(), digest.to_owned())]);
    let details = ErrorDetails::with_error_info(reason, alc_wire::status::ERROR_DOMAIN, metadata);
    Status::with_error_details(
        tonic::Code::FailedPrecondition,
        format!(
            "{field}: this server does not hold the {what} {digest} (evicted from its cache, sent to another replica, or \
             lost in a restart); send the full {what} instead"
        ),
        details,
    )
}

/// RESOURCE_EXHAUSTED with `message` (which names the field and the flag).
pub(crate) fn exhausted(message: String) -> Status {
    Status::resource_exhausted(message)
}

/// Logs a request refused as INVALID_ARGUMENT.
pub(crate) fn rejected(method: &'static str, e: &crate::api::FieldError) {
    tracing::info!(method, error = %e, "rejected: invalid argument");
}

#[cfg(test)]
mod tests {
    use super::*;
    use alc_core::covariance::{CovarianceError, pace::Step};
    use alc_core::planner::PlanError;
    use alc_core::{EdgeKind, GraphEdge, Keyframe, PlannerParams, PlanningProblem, Pose, PoseGraph, Traversability};
    use std::time::Duration;

    /// A factorization the pace refused is DEADLINE_EXCEEDED at once, with
    /// the step, the prediction and the time left in seconds and what the
    /// client can do; not CANCELLED, not INTERNAL.
    #[test]
    fn a_step_refused_for_its_deadline_is_deadline_exceeded_with_what_to_do() {
        let keyframes = (0..2)
            .map(|k| Keyframe { id: k, pose: Pose::Planar(nalgebra::Isometry2::new(nalgebra::Vector2::new(k as f64, 0.0), 0.0)), view_score: 1.0 })
            .collect();
        let graph = PoseGraph::new(keyframes, vec![GraphEdge::new(0, 1, EdgeKind::Odometry)], 1).unwrap();
        let problem = PlanningProblem {
            graph,
            grid: None,
            tiles: None,
            factors: None,
            traversability: Traversability::default(),
            lighthouses: Vec::new(),
            params: PlannerParams::default(),
            excluded: Vec::new(),
        };
        let e = CovarianceError::WouldOverrun {
            step: Step::Simplicial,
            predicted: Duration::from_millis(2500),
            left: Duration::from_millis(400),
            variables: 29_997,
        };
        let status = plan_failed("ShouldTrigger", &problem, PlanError::Covariance(e));
        assert_eq!(status.code(), tonic::Code::DeadlineExceeded, "{status:?}");
        assert_eq!(
            status.message(),
            "planning stopped before the numeric factorization of the information matrix (29997 variables): at this \
             server's pace it would take about 2.50 s, more than the 0.40 s left before the deadline; set a longer \
             deadline (grpc-timeout) or send a smaller graph"
        );
    }
}
