//! Uncertainty metrics: the predicted reduction `ΔU` of the relative
//! uncertainty between the robot and a candidate after a loop closure there.

use crate::core::candidates::Candidate;

/// A predicted uncertainty reduction `ΔU(p_τ)` (Sec. IV).
///
/// Branch and bound relies on two properties, which every implementation
/// must keep: the value is >= 0, and it does not increase with `travel`
/// (the robot's odometry drifts on the way to the candidate).
pub trait UncertaintyMetric: Send + Sync {
    /// `ΔU` for a loop closure at `candidate` reached after `travel` metres.
    fn reduction(&self, candidate: &Candidate, travel: f64) -> f64;
}

/// The distance-based metric (Sec. IV-B, Eq. 8). Graph distance stands for
/// relative uncertainty (Eq. 7); a loop closure at `p_v` reached after
/// travelling `l_M` adds a path of that length between `p_r` and `p_v`, so
/// the new graph distance is `min(l_G, l_M)` and
/// `ΔU = l(p_r, p_v, G) - l(p_r, p_v, G') = max(0, l_G - l_M)`, metres.
/// Eq. 8 writes `l_G - l_M`; the `max` is the same formula read on `G'`,
/// where the shortest path cannot be longer than the old one.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct DistanceMetric;

impl UncertaintyMetric for DistanceMetric {
    fn reduction(&self, candidate: &Candidate, travel: f64) -> f64 {
        // Eq. 8.
        (candidate.graph_distance - travel).max(0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::candidates::tests::candidate;

    #[test]
    fn eq8_by_hand() {
        // l_G = 12.5 m, l_M = 4.25 m: ΔU = 8.25 m.
        let c = candidate(12.5, 3.0, &[(1.0, 12.5)]);
        assert_eq!(DistanceMetric.reduction(&c, 4.25), 8.25);
        // A path longer than the graph distance removes nothing.
        assert_eq!(DistanceMetric.reduction(&c, 20.0), 0.0);
    }
}
