//! Comparing an answer by update with the full request's when the server
//! extended a held factorization (Neighbor D-optimality): `ΔU` and the
//! rewards computed from it agree to [`EXTENDED_FACTORIZATION`] relative,
//! and every other field is the same.

use alc::proto;

/// The relative tolerance of `ΔU` (and so of `P_LC · ΔU` and the reward)
/// between an extended factorization and a fresh one, as the protocol
/// promises it.
pub const EXTENDED_FACTORIZATION: f64 = 1e-9;

/// Whether `a` and `b` agree within `rel` relative (both absent, or both
/// present and close).
fn close(a: Option<f64>, b: Option<f64>, rel: f64) -> bool {
    match (a, b) {
        (Some(a), Some(b)) => a == b || (a - b).abs() <= rel * a.abs().max(b.abs()),
        (None, None) => true,
        _ => false,
    }
}

/// The candidate's values computed from `ΔU` taken from `e` where they
/// agree within `rel`.
fn candidate_within(g: &mut proto::Candidate, e: &proto::Candidate, rel: f64) {
    if close(g.uncertainty_reduction, e.uncertainty_reduction, rel) {
        g.uncertainty_reduction = e.uncertainty_reduction;
    }
    if close(g.reward, e.reward, rel) {
        g.reward = e.reward;
    }
    if close(Some(g.reward_upper_bound), Some(e.reward_upper_bound), rel) {
        g.reward_upper_bound = e.reward_upper_bound;
    }
}

/// `got` with each candidate's `uncertainty_reduction`, `reward` and
/// `reward_upper_bound` (and the target's) set to `expected`'s where the
/// two agree within `rel`: equal to `expected` when they agree there and
/// everywhere else, so that `assert_eq!` on the result shows any other
/// difference.
pub fn within(expected: &proto::ComputeTargetResponse, mut got: proto::ComputeTargetResponse, rel: f64) -> proto::ComputeTargetResponse {
    for (g, e) in got.candidates.iter_mut().zip(&expected.candidates) {
        candidate_within(g, e, rel);
    }
    use proto::compute_target_response::Outcome;
    if let (Some(Outcome::Target(g)), Some(Outcome::Target(e))) = (got.outcome.as_mut(), expected.outcome.as_ref()) {
        candidate_within(g, e, rel);
    }
    got
}

/// [`within`] for `ShouldTrigger`: its plan, and its own
/// `uncertainty_reduction`.
pub fn trigger_within(expected: &proto::ShouldTriggerResponse, mut got: proto::ShouldTriggerResponse, rel: f64) -> proto::ShouldTriggerResponse {
    if close(got.uncertainty_reduction, expected.uncertainty_reduction, rel) {
        got.uncertainty_reduction = expected.uncertainty_reduction;
    }
    if let (Some(g), Some(e)) = (got.plan.take(), expected.plan.as_ref()) {
        got.plan = Some(within(e, g, rel));
    }
    got
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn values_within_the_tolerance_are_taken_and_others_left() {
        let c = |u: f64| proto::Candidate { uncertainty_reduction: Some(u), reward: Some(u - 1.0), ..Default::default() };
        let expected = proto::ComputeTargetResponse { candidates: vec![c(100.0), c(5.0)], ..Default::default() };
        let got = proto::ComputeTargetResponse { candidates: vec![c(100.0 * (1.0 + 1e-12)), c(5.1)], ..Default::default() };
        let out = within(&expected, got, EXTENDED_FACTORIZATION);
        assert_eq!(out.candidates[0], expected.candidates[0]);
        assert_eq!(out.candidates[1].uncertainty_reduction, Some(5.1));
        assert_ne!(out, expected);
    }
}
