//! Planning decisions to responses.

use alc_core::planner::{CandidateReport, Decision, NoTargetReason, TriggerDecision};
use alc_core::{CandidateOutcome, CandidateSource, PoseGraph};
use alc_core::candidates::{Candidate, CandidateSet};
use crate::api::state::{Digest, Tenant};
use crate::proto;
use prost::Message;
use prost::encoding::encoded_len_varint;

/// Most bytes one candidate's entry takes besides its member ids: every
/// scalar at its widest varint or fixed size, with tags and length
/// prefixes (index 6, source 13, representative id 11, pose 29, seven
/// doubles 63, status 2, member count 6, the ids' tag and length 6, the
/// entry's own tag and length 6).
const CANDIDATE_BYTES: usize = 142;

/// Bytes of a response's fixed parts: the outcome tag, the statistics, and
/// ShouldTrigger's trigger, threshold, ΔU and wrapping.
const FIXED_BYTES: usize = 128;

/// The member ids a candidate's entry reports: its first `cap` members.
fn reported(c: &Candidate, cap: usize) -> impl Iterator<Item = usize> + '_ {
    c.members.keyframes().take(cap)
}

/// Most bytes one reported member adds besides its id: its `members`
/// entry (`AttemptMember`, two doubles with tags 18, length 1, field 16's
/// two-byte tag 2).
const MEMBER_BYTES: usize = 21;

/// The two digests (`map_digest`, `graph_digest`): key, length and 71
/// characters each.
const DIGEST_BYTES: usize = 2 * (1 + 1 + 71);

/// The level (tag, length, two doubles with their tags) and the count of
/// keyframes on other levels (tag and a varint).
const LEVEL_BYTES: usize = 2 + 2 * 9 + 1 + 10;

/// An upper bound on the encoded size of the response to candidates `set`
/// on `graph`, reporting at most `max_member_ids` ids per candidate, for
/// either RPC, except for the path of τ* (at most one point per cell of its
/// grid path, 22 bytes each), which only the search can tell. O(candidates
/// × min(members, max_member_ids) + keyframes).
pub fn size_bound(graph: &PoseGraph, graph_distance: &[f64], set: &CandidateSet, max_member_ids: usize) -> usize {
    let kfs = graph.keyframes();
    let entry = |c: &Candidate| {
        CANDIDATE_BYTES + reported(c, max_member_ids).map(|k| encoded_len_varint(kfs[k].id) + MEMBER_BYTES).sum::<usize>()
    };
    let entries: Vec<usize> = set.candidates.iter().map(entry).collect();
    // τ* is sent twice: as the target and in the list.
    let target = entries.iter().copied().max().unwrap_or(0);
    let disconnected: usize = graph_distance
        .iter()
        .zip(kfs)
        .filter(|(d, _)| d.is_infinite())
        .map(|(_, k)| encoded_len_varint(k.id))
        .sum::<usize>();
    let lighthouses: usize = set.disconnected_lighthouses.iter().map(|&id| encoded_len_varint(id)).sum();
    let other_level: usize = set.other_level_lighthouses.iter().map(|&id| encoded_len_varint(id)).sum();
    FIXED_BYTES + entries.iter().sum::<usize>() + target + 6 + disconnected + 6 + lighthouses + DIGEST_BYTES
        + LEVEL_BYTES + 6 + other_level + CONSISTENCY_BYTES
}

/// Most bytes of `consistency`: two `EdgeResiduals` (count 6, four doubles
/// 36, tag and length 2), the worst edge (two ids 22, two doubles 18, a
/// bool 2, tag and length 2), and the field's own tag and length 3.
const CONSISTENCY_BYTES: usize = 2 * 44 + 44 + 3;

/// The graph's edge residuals ([`alc_core::consistency`]), O(edges): the
/// response's `consistency`. It depends only on the keyframes' poses and
/// the edges, which a graph state's digest covers, so the service computes
/// it once per state ([`compute_target_response_with`]).
pub fn consistency(graph: &PoseGraph) -> proto::GraphConsistency {
    let c = alc_core::consistency::consistency(graph);
    let stats = |s: &alc_core::consistency::ResidualStats| proto::EdgeResiduals {
        count: u32::try_from(s.count).unwrap_or(u32::MAX),
        median_translation: s.median_translation,
        max_translation: s.max_translation,
        median_rotation: s.median_rotation,
        max_rotation: s.max_rotation,
    };
    let (kfs, edges) = (graph.keyframes(), graph.edges());
    proto::GraphConsistency {
        loop_closures: Some(stats(&c.loop_closures)),
        odometry: Some(stats(&c.odometry)),
        worst_edge: c.worst.map(|w| {
            let e = &edges[w.edge];
            proto::WorstEdge {
                from_keyframe_id: kfs[e.from].id,
                to_keyframe_id: kfs[e.to].id,
                translation: w.translation,
                rotation: w.rotation,
                loop_closure: e.kind == alc_core::EdgeKind::LoopClosure,
            }
        }),
    }
}

/// The [`consistency`] of recent graph states, by tenant and digest: a call
/// on a state the server holds (a reference, or the same graph sent again)
/// takes it from here instead of going over every edge again. The digest
/// covers every pose and edge the consistency is made of, so a held entry
/// is the one the graph would give; entries are small (about 250 bytes),
/// and the least recently used goes first.
#[derive(Debug)]
pub(crate) struct ConsistencyMemo(std::sync::Mutex<lru::LruCache<(Tenant, Digest), proto::GraphConsistency>>);

/// Graph states whose consistency the memo keeps.
const CONSISTENCY_MEMO_ENTRIES: usize = 1024;

impl Default for ConsistencyMemo {
    fn default() -> Self {
        let entries = std::num::NonZeroUsize::new(CONSISTENCY_MEMO_ENTRIES).unwrap_or(std::num::NonZeroUsize::MIN);
        Self(std::sync::Mutex::new(lru::LruCache::new(entries)))
    }
}

impl ConsistencyMemo {
    /// The consistency of `graph`, the graph of the state with `digest`:
    /// the memo's, or computed and kept.
    pub(crate) fn of(&self, tenant: Tenant, digest: Digest, graph: &PoseGraph) -> proto::GraphConsistency {
        let lock = || self.0.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(c) = lock().get(&(tenant, digest)) {
            return *c;
        }
        // Computed outside the lock: calls on other states do not wait.
        let c = consistency(graph);
        lock().put((tenant, digest), c);
        c
    }
}

/// RESOURCE_EXHAUSTED for a response over the limit. Only the path can
/// make one once [`size_bound`] passed.
fn check_size(bytes: usize, limit: usize) -> Result<(), tonic::Status> {
    if bytes > limit {
        return Err(tonic::Status::resource_exhausted(format!(
            "path: the response with the path to the target is {bytes} bytes, more than this server sends ({limit}, \
             set by --max-message-bytes)"
        )));
    }
    Ok(())
}

/// The ComputeTarget response for a decision on `graph`, with at most
/// `max_member_ids` member ids per candidate, refused when its encoding
/// is over `max_bytes`.
pub fn compute_target_response(
    graph: &PoseGraph,
    d: &Decision,
    max_member_ids: usize,
    max_bytes: usize,
) -> Result<proto::ComputeTargetResponse, tonic::Status> {
    compute_target_response_with(graph, d, consistency(graph), max_member_ids, max_bytes)
}

/// [`compute_target_response`] with the graph's [`consistency`] already
/// computed.
pub fn compute_target_response_with(
    graph: &PoseGraph,
    d: &Decision,
    consistency: proto::GraphConsistency,
    max_member_ids: usize,
    max_bytes: usize,
) -> Result<proto::ComputeTargetResponse, tonic::Status> {
    let r = build(graph, d, consistency, max_member_ids);
    check_size(r.encoded_len(), max_bytes)?;
    Ok(r)
}

fn build(graph: &PoseGraph, d: &Decision, consistency: proto::GraphConsistency, max_member_ids: usize) -> proto::ComputeTargetResponse {
    let kfs = graph.keyframes();
    let candidates: Vec<proto::Candidate> =
        d.candidates.iter().enumerate().map(|(i, c)| candidate(graph, i, c, max_member_ids)).collect();
    let outcome = match d.target {
        Ok(i) => proto::compute_target_response::Outcome::Target(candidates[i].clone()),
        Err(reason) => proto::compute_target_response::Outcome::NoTargetReason(
            match reason {
                NoTargetReason::NoCandidates => proto::NoTargetReason::NoCandidates,
                NoTargetReason::NoneReachable => proto::NoTargetReason::NoneReachable,
                NoTargetReason::RobotBlocked => proto::NoTargetReason::RobotBlocked,
                NoTargetReason::AllExcluded => proto::NoTargetReason::AllExcluded,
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
            exact_marginals: s.exact_marginals,
        }),
        disconnected_keyframe_ids: d.disconnected_keyframes.iter().map(|&i| kfs[i].id).collect(),
        disconnected_lighthouse_ids: d.disconnected_lighthouses.clone(),
        // Set by the service, which knows the state's digests.
        map_digest: String::new(),
        graph_digest: String::new(),
        level: d.level.map(|(min_z, max_z)| proto::HeightBand { min_z, max_z }),
        other_level_keyframe_count: d.other_level_keyframes as u64,
        other_level_lighthouse_ids: d.other_level_lighthouses.clone(),
        consistency: Some(consistency),
    }
}

/// The ShouldTrigger response, as [`compute_target_response`].
pub fn should_trigger_response(
    graph: &PoseGraph,
    t: &TriggerDecision,
    max_member_ids: usize,
    max_bytes: usize,
) -> Result<proto::ShouldTriggerResponse, tonic::Status> {
    should_trigger_response_with(graph, t, consistency(graph), max_member_ids, max_bytes)
}

/// [`should_trigger_response`] with the graph's [`consistency`] already
/// computed.
pub fn should_trigger_response_with(
    graph: &PoseGraph,
    t: &TriggerDecision,
    consistency: proto::GraphConsistency,
    max_member_ids: usize,
    max_bytes: usize,
) -> Result<proto::ShouldTriggerResponse, tonic::Status> {
    let r = proto::ShouldTriggerResponse {
        trigger: t.trigger,
        threshold: t.threshold,
        uncertainty_reduction: t.reduction,
        plan: Some(build(graph, &t.decision, consistency, max_member_ids)),
    };
    check_size(r.encoded_len(), max_bytes)?;
    Ok(r)
}

fn candidate(graph: &PoseGraph, index: usize, r: &CandidateReport, max_member_ids: usize) -> proto::Candidate {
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
        CandidateOutcome::Excluded => (proto::CandidateStatus::Excluded, None),
    };
    proto::Candidate {
        index: index as u32,
        source: Some(source),
        representative_keyframe_id: kfs[c.representative].id,
        representative_pose: Some(proto::Pose2D { x: c.position.x, y: c.position.y, yaw: c.yaw }),
        member_keyframe_ids: reported(c, max_member_ids).map(|k| kfs[k].id).collect(),
        member_count: c.members.len() as u32,
        // Sec. V-B: l_- = l(p_r, p_v, G) + l_M, the inputs of Eq. 9.
        members: evaluated
            .map(|e| {
                c.members
                    .iter()
                    .take(max_member_ids)
                    .map(|m| proto::AttemptMember { view_score: m.view_score, l_minus: alc_core::probability::l_minus(m.graph_distance, e.map_distance) })
                    .collect()
            })
            .unwrap_or_default(),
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The memo gives what the graph gives, by tenant and state.
    #[test]
    fn the_memo_keeps_each_states_consistency() {
        let problem = crate::api::compute_target_problem(alc_scenarios::fig1_loop()).unwrap();
        let graph = &problem.graph;
        let memo = ConsistencyMemo::default();
        let (t, d) = (Tenant::ANONYMOUS, Digest([7; 32]));
        assert_eq!(memo.of(t, d, graph), consistency(graph));
        assert_eq!(memo.0.lock().unwrap().len(), 1);
        assert_eq!(memo.of(t, d, graph), consistency(graph), "held");
        assert_eq!(memo.0.lock().unwrap().len(), 1);
        memo.of(Tenant::of(Some(b"token"), None), d, graph);
        memo.of(t, Digest([8; 32]), graph);
        assert_eq!(memo.0.lock().unwrap().len(), 3, "one entry per tenant and state");
    }
}
