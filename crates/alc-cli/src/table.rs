//! Responses as readable text: the target's numbers, the best candidates,
//! and the work done. Distances are metres; `ΔU` is in the units of the
//! request's metric (metres of graph distance for DISTANCE, log-det for
//! NEIGHBOR_D_OPT).

use alc_wire::{self as proto, candidate::Source, compute_target_response::Outcome};
use crate::fmt_number;
use std::fmt::Write;

/// How many candidates a table lists unless asked for all.
pub const TOP: usize = 10;

fn opt(v: Option<f64>, decimals: usize) -> String {
    fmt_number::optional(v, decimals, "-")
}

fn num(v: f64, decimals: usize) -> String {
    fmt_number::number(v, decimals)
}

fn source(c: &proto::Candidate) -> String {
    match &c.source {
        Some(Source::LighthouseId(id)) => format!("lighthouse {id}"),
        Some(Source::KeyframeCluster(k)) => format!("cluster at kf {}", k.seed_keyframe_id),
        None => "-".into(),
    }
}

fn status(c: &proto::Candidate) -> &'static str {
    match c.status() {
        proto::CandidateStatus::Evaluated => "evaluated",
        proto::CandidateStatus::Unreachable => "unreachable",
        proto::CandidateStatus::Pruned => "pruned",
        proto::CandidateStatus::Excluded => "excluded",
        proto::CandidateStatus::Unspecified => "-",
    }
}

fn reason(r: i32) -> &'static str {
    match proto::NoTargetReason::try_from(r) {
        Ok(proto::NoTargetReason::NoCandidates) => "no candidates (no lighthouse, and no keyframe passes the range, view score and graph distance tests)",
        Ok(proto::NoTargetReason::NoneReachable) => "no candidate is reachable on the map",
        Ok(proto::NoTargetReason::RobotBlocked) => "the robot's cell is blocked or outside the map",
        Ok(proto::NoTargetReason::AllExcluded) => "every candidate lies in an excluded area",
        _ => "unspecified",
    }
}

/// The target (or why there is none), the candidates (the [`TOP`] by
/// reward, or `all`), and the work done.
pub fn target(r: &proto::ComputeTargetResponse, all: bool) -> String {
    let mut out = String::new();
    match &r.outcome {
        Some(Outcome::Target(t)) => {
            let p = t.representative_pose.unwrap_or_default();
            let _ = writeln!(
                out,
                "target: candidate {} ({}), keyframe {} at x {} m, y {} m",
                t.index,
                source(t),
                t.representative_keyframe_id,
                num(p.x, 2),
                num(p.y, 2)
            );
            let _ = writeln!(out, "  l_M   map distance (A*)        {} m", opt(t.map_distance, 2));
            let _ = writeln!(out, "  l_G   graph distance           {} m", num(t.graph_distance, 2));
            let _ = writeln!(out, "  P_LC  loop closure probability {}", opt(t.loop_closure_probability, 3));
            let _ = writeln!(out, "  ΔU    uncertainty reduction    {}", opt(t.uncertainty_reduction, 3));
            let _ = writeln!(out, "  R     reward                   {}", opt(t.reward, 3));
            let _ = writeln!(out, "  path: {} points", r.path.len());
        }
        Some(Outcome::NoTargetReason(why)) => {
            let _ = writeln!(out, "no target: {}", reason(*why));
        }
        None => {
            let _ = writeln!(out, "no target: the response has no outcome");
        }
    }
    let count = |s: proto::CandidateStatus| r.candidates.iter().filter(|c| c.status() == s).count();
    let excluded = match count(proto::CandidateStatus::Excluded) {
        0 => String::new(),
        n => format!(", {n} excluded"),
    };
    let _ = writeln!(
        out,
        "\ncandidates: {} ({} evaluated, {} pruned, {} unreachable{excluded})",
        r.candidates.len(),
        count(proto::CandidateStatus::Evaluated),
        count(proto::CandidateStatus::Pruned),
        count(proto::CandidateStatus::Unreachable)
    );
    if !r.candidates.is_empty() {
        let mut order: Vec<&proto::Candidate> = r.candidates.iter().collect();
        // Best reward first; unevaluated ones after, by their bound.
        order.sort_by(|a, b| {
            let key = |c: &proto::Candidate| (c.reward.is_some(), c.reward.unwrap_or(c.reward_upper_bound));
            let (ka, kb) = (key(a), key(b));
            kb.0.cmp(&ka.0).then(kb.1.total_cmp(&ka.1))
        });
        let shown = if all { order.len() } else { order.len().min(TOP) };
        let _ = writeln!(
            out,
            "{:>5}  {:<20} {:>9} {:>9} {:>9} {:>6} {:>8} {:>8} {:>8}  status",
            "#", "source", "keyframe", "l_M m", "l_G m", "P_LC", "ΔU", "R", "R_ub"
        );
        for c in &order[..shown] {
            let _ = writeln!(
                out,
                "{:>5}  {:<20} {:>9} {:>9} {:>9} {:>6} {:>8} {:>8} {:>8}  {}",
                c.index,
                source(c),
                c.representative_keyframe_id,
                opt(c.map_distance, 2),
                num(c.graph_distance, 2),
                opt(c.loop_closure_probability, 3),
                opt(c.uncertainty_reduction, 3),
                opt(c.reward, 3),
                num(c.reward_upper_bound, 3),
                status(c)
            );
        }
        if shown < order.len() {
            let _ = writeln!(out, "  … {} more (--all lists every candidate)", order.len() - shown);
        }
    }
    if let Some(s) = &r.statistics {
        let _ = writeln!(
            out,
            "\nwork: {} A* searches, {} cells expanded, {} walked on straight lines; planning {} ms (search {} ms)",
            fmt_number::count(u64::from(s.astar_calls)),
            fmt_number::count(s.cells_expanded),
            fmt_number::count(s.cells_line_checked),
            num(s.compute_seconds * 1e3, 2),
            num(s.search_seconds * 1e3, 2)
        );
        if s.exact_marginals > 0 {
            let _ = writeln!(
                out,
                "exact marginals: {} of {} candidates (the rest ruled out by their path bound)",
                fmt_number::count(s.exact_marginals),
                fmt_number::count(u64::from(s.candidate_count))
            );
        }
    }
    if !r.disconnected_keyframe_ids.is_empty() || !r.disconnected_lighthouse_ids.is_empty() {
        let _ = writeln!(
            out,
            "warning: {} keyframes and {} lighthouses are not connected to the robot's keyframe in the graph",
            r.disconnected_keyframe_ids.len(),
            r.disconnected_lighthouse_ids.len()
        );
    }
    if let Some(level) = r.level {
        let _ = writeln!(
            out,
            "level: candidates lie at z in [{}, {}] m; {} keyframes and {} lighthouses on other levels are not candidates",
            num(level.min_z, 2),
            num(level.max_z, 2),
            fmt_number::count(r.other_level_keyframe_count),
            r.other_level_lighthouse_ids.len()
        );
    }
    out
}

/// The trigger decision, then the plan behind it as [`target`] prints it.
pub fn trigger(r: &proto::ShouldTriggerResponse, all: bool) -> String {
    let mut out = format!(
        "trigger: {}  (ΔU {} vs threshold {})\n\n",
        if r.trigger { "YES, go to the target now" } else { "no, keep exploring" },
        opt(r.uncertainty_reduction, 3),
        num(r.threshold, 3)
    );
    if let Some(plan) = &r.plan {
        out.push_str(&target(plan, all));
    }
    out
}

/// Median loop-closure translation residual, metres, above which `alc`
/// warns that the graph looks unoptimized. The README's measurements: the
/// optimized public graphs have medians of centimetres, their initial
/// guesses of tens of metres; a SLAM that runs its optimizer leaves its
/// closures at the noise of its scan matcher, well under this.
pub const INCONSISTENT_LOOP_CLOSURE_M: f64 = 0.5;

/// The warning for a graph whose loop closures disagree with its poses by
/// a median of more than [`INCONSISTENT_LOOP_CLOSURE_M`]; `None` otherwise
/// (or without the field: an older server).
pub fn consistency_warning(c: Option<&proto::GraphConsistency>) -> Option<String> {
    let lc = c?.loop_closures.as_ref()?;
    if lc.count == 0 || lc.median_translation.is_nan() || lc.median_translation <= INCONSISTENT_LOOP_CLOSURE_M {
        return None;
    }
    let worst = c?.worst_edge.as_ref().map_or_else(String::new, |w| {
        format!(" (worst: edge {} -> {}, {:.2} m, {:.3} rad)", w.from_keyframe_id, w.to_keyframe_id, w.translation, w.rotation)
    });
    Some(format!(
        "warning: the graph looks unoptimized: its {} loop closures disagree with the poses by a median of {:.2} m \
         (max {:.2} m){worst}, more than {INCONSISTENT_LOOP_CLOSURE_M} m; distances are planned on these poses. \
         Optimize it first: pass --optimize, or run `alc optimize`.",
        lc.count, lc.median_translation, lc.max_translation
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn candidate(index: u32, reward: Option<f64>, status: proto::CandidateStatus) -> proto::Candidate {
        proto::Candidate {
            index,
            source: Some(Source::LighthouseId(u64::from(index) + 100)),
            representative_keyframe_id: u64::from(index),
            reward,
            reward_upper_bound: 9.0 - f64::from(index),
            map_distance: reward.map(|_| 3.25),
            status: status as i32,
            ..Default::default()
        }
    }

    #[test]
    fn the_table_lists_the_best_reward_first_and_counts_statuses() {
        let c = vec![
            candidate(0, Some(1.5), proto::CandidateStatus::Evaluated),
            candidate(1, None, proto::CandidateStatus::Pruned),
            candidate(2, Some(2.5), proto::CandidateStatus::Evaluated),
            candidate(3, None, proto::CandidateStatus::Unreachable),
        ];
        let r = proto::ComputeTargetResponse { outcome: Some(Outcome::Target(c[2].clone())), candidates: c, ..Default::default() };
        let text = target(&r, false);
        assert!(text.starts_with("target: candidate 2 (lighthouse 102), keyframe 2"), "{text}");
        assert!(text.contains("candidates: 4 (2 evaluated, 1 pruned, 1 unreachable)"), "{text}");
        let rows: Vec<&str> = text.lines().filter(|l| l.contains("lighthouse 10")).skip(1).collect();
        let order: Vec<&str> = rows.iter().map(|l| l.split_whitespace().next().unwrap()).collect();
        // Evaluated by reward (2, 0), then the rest by bound (1: 8.0, 3: 6.0).
        assert_eq!(order, ["2", "0", "1", "3"], "{text}");
        assert!(rows[0].contains("3.25") && rows[0].ends_with("evaluated"));
    }

    #[test]
    fn no_target_says_why_and_the_trigger_line_leads() {
        let plan = proto::ComputeTargetResponse {
            outcome: Some(Outcome::NoTargetReason(proto::NoTargetReason::NoneReachable as i32)),
            ..Default::default()
        };
        let t = proto::ShouldTriggerResponse { trigger: false, threshold: 2.0, uncertainty_reduction: None, plan: Some(plan) };
        let text = trigger(&t, true);
        assert!(text.starts_with("trigger: no, keep exploring  (ΔU - vs threshold 2.000)"), "{text}");
        assert!(text.contains("no target: no candidate is reachable on the map"), "{text}");
    }

    #[test]
    fn the_consistency_warning_needs_a_large_median() {
        let with = |median: f64, count: u32| proto::GraphConsistency {
            loop_closures: Some(proto::EdgeResiduals { count, median_translation: median, max_translation: 2.0 * median, ..Default::default() }),
            odometry: Some(proto::EdgeResiduals::default()),
            worst_edge: Some(proto::WorstEdge { from_keyframe_id: 7, to_keyframe_id: 3, translation: 2.0 * median, rotation: 0.25, loop_closure: true }),
        };
        let text = consistency_warning(Some(&with(72.0, 40))).expect("a warning");
        assert!(text.contains("40 loop closures") && text.contains("median of 72.00 m") && text.contains("--optimize"), "{text}");
        assert!(text.contains("edge 7 -> 3, 144.00 m"), "{text}");
        assert_eq!(consistency_warning(Some(&with(0.5, 40))), None);
        assert_eq!(consistency_warning(Some(&with(0.02, 40))), None);
        assert_eq!(consistency_warning(Some(&with(9.0, 0))), None);
        assert_eq!(consistency_warning(None), None);
    }
}
