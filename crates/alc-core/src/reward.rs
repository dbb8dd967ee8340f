//! The reward `R(τ)` (Eq. 10) and its upper bound `R_ub(τ)` (Sec. V-D.1).

use crate::candidates::Candidate;
use crate::probability::{LoopClosureModel, cluster_probability};
use crate::uncertainty::UncertaintyMetric;

/// Eq. 10: `R = -c_t l_M + P_LC ΔU`.
///
/// ```
/// use alc_core::reward::reward;
///
/// // c_t = 0.1 per metre, 4 m of travel, P_LC = 0.5, ΔU = 8:
/// // R = −0.4 + 4.
/// assert!((reward(0.1, 4.0, 0.5, 8.0) - 3.6).abs() < 1e-12);
/// // A longer way to the same gain is worth less.
/// assert!(reward(0.1, 10.0, 0.5, 8.0) < reward(0.1, 4.0, 0.5, 8.0));
/// ```
pub fn reward(travel_cost_weight: f64, travel: f64, probability: f64, reduction: f64) -> f64 {
    -travel_cost_weight * travel + probability * reduction
}

/// Everything the reward depends on, evaluated at one travel length.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Score {
    /// Travel length the score was evaluated at, metres (`l_M` for `R`,
    /// `d` for `R_ub`).
    pub travel: f64,
    /// `P_LC(p_τ)` (Eq. 9).
    pub probability: f64,
    /// `ΔU(p_τ)`.
    pub reduction: f64,
    /// `R(τ)` (Eq. 10).
    pub reward: f64,
}

impl Score {
    /// This score with each term clamped to at most `bound`'s: the score at
    /// `l_M` may not exceed the one at `d <= l_M`, whatever rounding says.
    pub fn at_most(mut self, bound: &Score) -> Score {
        self.probability = self.probability.min(bound.probability);
        self.reduction = self.reduction.min(bound.reduction);
        self.reward = self.reward.min(bound.reward);
        self
    }
}

/// Scores candidates with one metric, one probability model and `c_t`.
pub struct Scorer<'a> {
    /// The uncertainty metric giving `ΔU`.
    pub metric: &'a dyn UncertaintyMetric,
    /// The probability model giving `P_LC`.
    pub model: &'a dyn LoopClosureModel,
    /// `c_t` (Eq. 10).
    pub travel_cost_weight: f64,
}

impl std::fmt::Debug for Scorer<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Scorer").field("travel_cost_weight", &self.travel_cost_weight).finish_non_exhaustive()
    }
}

impl Scorer<'_> {
    /// The candidate's score had the robot travelled `travel` metres to it.
    /// Every term uses the same travel length, so the reward, as a function
    /// of `travel`, is non-increasing: `-c_t l` falls, and `P_LC` and `ΔU`
    /// are non-negative and non-increasing.
    pub fn score(&self, candidate: &Candidate, travel: f64) -> Score {
        let probability = cluster_probability(
            self.model,
            candidate.members.iter().map(|m| (m.view_score, m.graph_distance)),
            travel,
        );
        let reduction = self.metric.reduction(candidate, travel);
        Score { travel, probability, reduction, reward: reward(self.travel_cost_weight, travel, probability, reduction) }
    }

    /// Sec. V-D.1: `R_ub` replaces `l(p_r, p_τ, M)` by `d(p_r, p_τ)`
    /// everywhere in Eq. 10. Since every map path is at least as long as the
    /// straight line, `d <= l_M`, and with the monotonicity of
    /// [`Scorer::score`], `R_ub >= R`.
    pub fn upper_bound(&self, candidate: &Candidate) -> Score {
        self.score(candidate, candidate.euclidean_distance)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::candidates::tests::candidate;
    use crate::probability::TanhExpModel;
    use crate::uncertainty::DistanceMetric;

    #[test]
    fn eq10_by_hand() {
        // c_t = 0.1, l_M = 5, P_LC = 0.5, ΔU = 7: R = -0.5 + 3.5 = 3.
        assert!((reward(0.1, 5.0, 0.5, 7.0) - 3.0).abs() < 1e-15);
    }

    #[test]
    fn reward_and_upper_bound_by_hand() {
        // One keyframe, s_v = 0.5, l_G = 10; d = 3, l_M = 4.
        // c_v = 2, c_l = 10, c_t = 0.2.
        // R:    P = tanh(1) exp(-(14/10)²) = 0.76159416 · 0.14085842 = 0.10727...
        //       ΔU = 6, R = -0.8 + 6 P = -0.1563...
        // R_ub: P = tanh(1) exp(-(13/10)²) = 0.76159416 · 0.18451952 = 0.14052...
        //       ΔU = 7, R_ub = -0.6 + 7 P = 0.3837...
        let model = TanhExpModel { view_score_gain: 2.0, length_scale: 10.0 };
        let scorer = Scorer { metric: &DistanceMetric, model: &model, travel_cost_weight: 0.2 };
        let c = candidate(10.0, 3.0, &[(0.5, 10.0)]);
        let r = scorer.score(&c, 4.0);
        let p = 1.0f64.tanh() * (-1.96f64).exp();
        assert!((r.probability - p).abs() < 1e-15);
        assert_eq!(r.reduction, 6.0);
        assert!((r.reward - (-0.8 + 6.0 * p)).abs() < 1e-14);
        assert!((r.reward - -0.1563).abs() < 1e-4);
        let ub = scorer.upper_bound(&c);
        let p_ub = 1.0f64.tanh() * (-1.69f64).exp();
        assert_eq!(ub.travel, 3.0);
        assert!((ub.reward - (-0.6 + 7.0 * p_ub)).abs() < 1e-14);
        assert!((ub.reward - 0.3837).abs() < 1e-4);
        assert!(ub.reward >= r.reward);
    }
}
