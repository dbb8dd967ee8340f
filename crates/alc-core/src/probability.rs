//! The probability of getting a loop closure, `P_LC` (Sec. V-B, Eq. 9).

/// A model of the probability of closing a loop at one keyframe.
///
/// Branch and bound relies on two properties, which every implementation
/// must keep: the value lies in [0, 1], and it does not increase with
/// `l_minus` (more uncertainty never makes a loop closure likelier).
pub trait LoopClosureModel: Send + Sync {
    /// `P_LC` for a keyframe with view score `view_score` whose relative
    /// uncertainty to the robot's future pose is `l_minus` metres.
    fn keyframe_probability(&self, view_score: f64, l_minus: f64) -> f64;

    /// The cluster's `P_LC` from Eq. 9's value `eq9`: the identity, or a
    /// [`Recalibration`]. It must be non-decreasing and map [0, 1] into
    /// [0, 1], so that the cluster's `P_LC` keeps both properties above.
    fn cluster(&self, eq9: f64) -> f64 {
        eq9
    }
}

/// A monotone recalibration of Eq. 9's cluster probability, learned from a
/// robot's attempts ([`crate::calibration`]): logistic in the log-odds,
/// `P' = σ(a + b · logit(P))` with `b > 0`, so `P'` rises with `P` and
/// hence, like `P`, with every member's view score and falls with its
/// `l_-`. `P` is kept in `[10⁻¹², 1 − 10⁻¹²]` before the logit.
/// `a = 0, b = 1` is the identity.
///
/// ```
/// use alc_core::probability::Recalibration;
///
/// let r = Recalibration { intercept: 0.5, slope: 2.0 };
/// // logit(0.25) = ln(1/3); σ(0.5 + 2 ln(1/3)) = 0.15482809896025465.
/// assert!((r.apply(0.25) - 0.15482809896025465).abs() < 1e-15);
/// assert!(r.apply(0.2) < r.apply(0.3));
/// ```
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Recalibration {
    /// `a`, in log-odds.
    pub intercept: f64,
    /// `b`, > 0.
    pub slope: f64,
}

/// Eq. 9's probabilities are kept this far from 0 and 1 before a logit.
pub const LOGIT_EPS: f64 = 1e-12;

/// `ln(p / (1 − p))` with `p` kept in `[LOGIT_EPS, 1 − LOGIT_EPS]`.
pub fn logit(p: f64) -> f64 {
    let p = p.clamp(LOGIT_EPS, 1.0 - LOGIT_EPS);
    (p / (1.0 - p)).ln()
}

/// `1 / (1 + e^{−u})`, without overflow for large `|u|`.
pub fn sigmoid(u: f64) -> f64 {
    if u >= 0.0 {
        1.0 / (1.0 + (-u).exp())
    } else {
        let e = u.exp();
        e / (1.0 + e)
    }
}

impl Recalibration {
    /// The identity.
    pub const IDENTITY: Recalibration = Recalibration { intercept: 0.0, slope: 1.0 };

    /// `σ(a + b · logit(p))`.
    pub fn apply(&self, p: f64) -> f64 {
        sigmoid(self.intercept + self.slope * logit(p)).clamp(0.0, 1.0)
    }
}

/// The paper's model with a [`Recalibration`] of Eq. 9's value.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RecalibratedModel {
    /// The per-keyframe model.
    pub model: TanhExpModel,
    /// Applied to Eq. 9's cluster probability.
    pub recalibration: Recalibration,
}

impl LoopClosureModel for RecalibratedModel {
    fn keyframe_probability(&self, view_score: f64, l_minus: f64) -> f64 {
        self.model.keyframe_probability(view_score, l_minus)
    }

    fn cluster(&self, eq9: f64) -> f64 {
        self.recalibration.apply(eq9)
    }
}

/// The paper's model (Sec. V-B, the formula before Eq. 9):
/// `P_LC(p_v) = tanh(c_v s_v) · exp(-l_-² / c_l²)`.
///
/// ```
/// use alc_core::probability::{LoopClosureModel, TanhExpModel, l_minus};
///
/// // The defaults: c_v = 2, c_l = 30 m.
/// let model = TanhExpModel { view_score_gain: 2.0, length_scale: 30.0 };
/// // A keyframe 12 m away along the graph, the robot 4 m from it.
/// let p = model.keyframe_probability(1.0, l_minus(12.0, 4.0));
/// assert!((0.0..=1.0).contains(&p));
/// assert!((p - 2f64.tanh() * (-(16.0f64 / 30.0).powi(2)).exp()).abs() < 1e-15);
/// // More uncertainty never makes a loop closure likelier.
/// assert!(model.keyframe_probability(1.0, l_minus(12.0, 40.0)) < p);
/// ```
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TanhExpModel {
    /// `c_v`, dimensionless, > 0.
    pub view_score_gain: f64,
    /// `c_l`, metres, > 0.
    pub length_scale: f64,
}

impl LoopClosureModel for TanhExpModel {
    fn keyframe_probability(&self, view_score: f64, l_minus: f64) -> f64 {
        // Sec. V-B: tanh(c_v s_v) × exp(-l_-² / c_l²).
        let p = (self.view_score_gain * view_score).tanh()
            * (-(l_minus / self.length_scale).powi(2)).exp();
        p.clamp(0.0, 1.0)
    }
}

/// `l_-(p'_r, p_v, G') = l(p_r, p_v, G) + l(p_r, p'_r, M)` (Sec. V-B): the
/// uncertainty between the robot's future pose `p'_r` (at the candidate,
/// after travelling `travel` metres) and keyframe `v`, before the loop
/// closure: out along the graph, back along the map.
pub fn l_minus(graph_distance: f64, travel: f64) -> f64 {
    graph_distance + travel
}

/// Eq. 9: `P_LC(p_τ) = 1 - Π_i (1 - P_LC(p_{v_i}))` over the cluster's
/// keyframes, given as `(view score s_v, graph distance l(p_r, p_v, G))`.
///
/// ```
/// use alc_core::probability::{LoopClosureModel, TanhExpModel, cluster_probability, l_minus};
///
/// let model = TanhExpModel { view_score_gain: 2.0, length_scale: 30.0 };
/// let members = [(1.0, 12.0), (0.5, 13.0)];
/// let p = cluster_probability(&model, members, 4.0);
/// assert!((0.0..=1.0).contains(&p));
/// // One of the two closing a loop is likelier than either alone.
/// let each = members.map(|(s, l_g)| model.keyframe_probability(s, l_minus(l_g, 4.0)));
/// assert!(p > each[0] && p > each[1]);
/// assert!((p - (1.0 - (1.0 - each[0]) * (1.0 - each[1]))).abs() < 1e-15);
/// ```
pub fn cluster_probability(
    model: &dyn LoopClosureModel,
    members: impl IntoIterator<Item = (f64, f64)>,
    travel: f64,
) -> f64 {
    let miss: f64 = members
        .into_iter()
        .map(|(s, l_g)| 1.0 - model.keyframe_probability(s, l_minus(l_g, travel)))
        .product();
    model.cluster((1.0 - miss).clamp(0.0, 1.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    const MODEL: TanhExpModel = TanhExpModel { view_score_gain: 2.0, length_scale: 10.0 };

    #[test]
    fn keyframe_probability_by_hand() {
        // s_v = 0.5, c_v = 2: tanh(1) = 0.7615941559557649.
        // l_G = 4, travel 2: l_- = 6, c_l = 10: exp(-0.36) = 0.6976763260710310.
        // Product: 0.5313462126843859.
        let p = MODEL.keyframe_probability(0.5, l_minus(4.0, 2.0));
        assert!((p - 0.7615941559557649 * 0.697676326071031).abs() < 1e-15);
        assert!((p - 0.5313462126843859).abs() < 1e-15);
    }

    #[test]
    fn cluster_probability_eq9_by_hand() {
        // Two keyframes: s = 1 with l_G = 0 and s = 0.25 with l_G = 10;
        // travel 0. P_1 = tanh(2) · 1 = 0.9640275800758169;
        // P_2 = tanh(0.5) · exp(-1) = 0.46211715726000974 · 0.36787944117144233
        //     = 0.17000340...
        // Eq. 9: 1 - (1 - P_1)(1 - P_2) = 1 - 0.0359724199 · 0.8299966 = 0.970143...
        let p = cluster_probability(&MODEL, [(1.0, 0.0), (0.25, 10.0)], 0.0);
        let p1 = 2.0f64.tanh();
        let p2 = 0.5f64.tanh() * (-1.0f64).exp();
        assert!((p - (1.0 - (1.0 - p1) * (1.0 - p2))).abs() < 1e-15);
        assert!((p - 0.970143).abs() < 1e-6);
    }

    #[test]
    fn empty_cluster_and_zero_view_score_give_zero() {
        assert_eq!(cluster_probability(&MODEL, [], 1.0), 0.0);
        assert_eq!(MODEL.keyframe_probability(0.0, 0.0), 0.0);
    }

    #[test]
    fn recalibrated_eq9_by_hand() {
        // The cluster of `cluster_probability_eq9_by_hand`, P = 0.9701430138,
        // recalibrated with a = −1, b = 0.5:
        // logit(P) = ln(0.9701430 / 0.0298570) = 3.4810246;
        // u = −1 + 0.5 · 3.4810246 = 0.7405123; σ(u) = 0.6771079.
        let model = RecalibratedModel { model: MODEL, recalibration: Recalibration { intercept: -1.0, slope: 0.5 } };
        let p = cluster_probability(&model, [(1.0, 0.0), (0.25, 10.0)], 0.0);
        assert!((p - 0.677_107_876_6).abs() < 1e-9, "{p}");
        // The identity changes nothing; a recalibration keeps P in [0, 1]
        // and non-decreasing, at the ends too.
        let identity = RecalibratedModel { model: MODEL, recalibration: Recalibration::IDENTITY };
        let plain = cluster_probability(&MODEL, [(1.0, 0.0), (0.25, 10.0)], 0.0);
        assert!((cluster_probability(&identity, [(1.0, 0.0), (0.25, 10.0)], 0.0) - plain).abs() < 1e-12);
        let r = Recalibration { intercept: 40.0, slope: 30.0 };
        let mut last = 0.0;
        for k in 0..=100 {
            let q = r.apply(k as f64 / 100.0);
            assert!((0.0..=1.0).contains(&q) && q >= last, "{k}: {q}");
            last = q;
        }
        assert_eq!(sigmoid(-800.0), 0.0);
        assert_eq!(sigmoid(800.0), 1.0);
    }

    #[test]
    fn probability_falls_with_travel() {
        let mut last = 1.0;
        for k in 0..50 {
            let p = cluster_probability(&MODEL, [(0.9, 3.0), (0.4, 7.0)], k as f64);
            assert!((0.0..=1.0).contains(&p) && p <= last);
            last = p;
        }
    }
}
