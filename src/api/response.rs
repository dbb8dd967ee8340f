//! Planning decisions to responses.

use crate::core::planner::{CandidateReport, Decision, NoTargetReason, TriggerDecision};
use crate::core::{CandidateOutcome, CandidateSource, PoseGraph};
use crate::proto;

/// The ComputeTarget response for a decision on `graph`.
pub fn compute_target_response(graph: &PoseGraph, d: &Decision) -> proto::ComputeTargetResponse {
    let kfs = graph.keyframes();
    let candidates: Vec<proto::Candidate> =
        d.candidates.iter().enumerate().map(|(i, c)| candidate(graph, i, c)).collect();
    let outcome = match d.target {
        Ok(i) => proto::compute_target_response::Outcome::Target(candidates[i].clone()),
        Err(reason) => proto::compute_target_response::Outcome::NoTargetReason(
            match reason {
                NoTargetReason::NoCandidates => proto::NoTargetReason::NoCandidates,
                NoTargetReason::NoneReachable => proto::NoTargetReason::NoneReachable,
                NoTargetReason::RobotBlocked => proto::NoTargetReason::RobotBlocked,
            }
            .into(),
        ),
    };
    let s = &d.statistics;
    proto::ComputeTargetResponse {
        outcome: Some(outcome),
        candidates,
        path: d.path.iter().map(|p| proto::Point2D { x: p.x, y: p.y }).collect(),
        statistics: Some(proto::PlanningStatistics {
            candidate_count: s.candidate_count as u32,
            astar_calls: s.astar_calls,
            cells_expanded: s.cells_expanded,
            compute_seconds: s.compute_seconds,
            search_seconds: s.search_seconds,
            cells_line_checked: s.cells_line_checked,
        }),
        disconnected_keyframe_ids: d.disconnected_keyframes.iter().map(|&i| kfs[i].id).collect(),
        disconnected_lighthouse_ids: d.disconnected_lighthouses.clone(),
    }
}

/// The ShouldTrigger response.
pub fn should_trigger_response(graph: &PoseGraph, t: &TriggerDecision) -> proto::ShouldTriggerResponse {
    proto::ShouldTriggerResponse {
        trigger: t.trigger,
        threshold: t.threshold,
        uncertainty_reduction: t.reduction,
        plan: Some(compute_target_response(graph, &t.decision)),
    }
}

fn candidate(graph: &PoseGraph, index: usize, r: &CandidateReport) -> proto::Candidate {
    let kfs = graph.keyframes();
    let c = &r.candidate;
    let source = match c.source {
        CandidateSource::Lighthouse(id) => proto::candidate::Source::LighthouseId(id),
        CandidateSource::Cluster { seed } => {
            proto::candidate::Source::KeyframeCluster(proto::KeyframeClusterSource { seed_keyframe_id: kfs[seed].id })
        }
    };
    let (status, evaluated) = match &r.outcome {
        CandidateOutcome::Evaluated(e) => (proto::CandidateStatus::Evaluated, Some(e)),
        CandidateOutcome::Unreachable => (proto::CandidateStatus::Unreachable, None),
        CandidateOutcome::Pruned => (proto::CandidateStatus::Pruned, None),
    };
    proto::Candidate {
        index: index as u32,
        source: Some(source),
        representative_keyframe_id: kfs[c.representative].id,
        representative_pose: Some(proto::Pose2D { x: c.position.x, y: c.position.y, yaw: c.yaw }),
        member_keyframe_ids: c.members.iter().map(|m| kfs[m.keyframe].id).collect(),
        map_distance: evaluated.map(|e| e.map_distance),
        graph_distance: c.graph_distance,
        euclidean_distance: c.euclidean_distance,
        loop_closure_probability: evaluated.map(|e| e.score.probability),
        uncertainty_reduction: evaluated.map(|e| e.score.reduction),
        reward: evaluated.map(|e| e.score.reward),
        reward_upper_bound: r.upper_bound.reward,
        status: status.into(),
    }
}
