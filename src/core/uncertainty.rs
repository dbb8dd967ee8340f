//! Uncertainty metrics: the predicted reduction `ΔU` of the relative
//! uncertainty between the robot and a candidate after a loop closure there.

use crate::core::candidates::Candidate;
use crate::core::covariance::{ClosureNoise, CovarianceError, Linearization, log_reduction, relative_covariances};
use crate::core::graph::PoseGraph;

/// A predicted uncertainty reduction `ΔU(p_τ)` (Sec. IV).
///
/// Branch and bound relies on two properties, which every implementation
/// must keep: the value is >= 0, and it does not increase with `travel`
/// (the robot's odometry drifts on the way to the candidate).
///
/// The metric is chosen per request by [`MetricKind`].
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

/// Which uncertainty metric a request uses.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum MetricKind {
    /// The distance-based metric (Eq. 8).
    #[default]
    Distance,
    /// Neighbor D-optimality (Eqs. 5-6).
    NeighborDOptimality,
}

impl UncertaintyMetric for DistanceMetric {
    fn reduction(&self, candidate: &Candidate, travel: f64) -> f64 {
        // Eq. 8.
        (candidate.graph_distance - travel).max(0.0)
    }
}

/// Neighbor D-optimality (Sec. IV-A, Eqs. 5-6): `ΔU = det Σ_- / det Σ_+`
/// with `Σ_+⁻¹ = Σ_-⁻¹ + Σ_{r,v}(l)⁻¹`, where `Σ_-` is the covariance of
/// the relative pose between the robot and the candidate, recovered from
/// the graph's own information ([`covariance`]), and `Σ_{r,v}(l)` the noise
/// of a loop closure reached after travelling `l` ([`ClosureNoise`]).
///
/// `ΔU >= 1` (a loop closure never adds uncertainty) and it falls as `l`
/// grows, because `Σ_{r,v}(l)` grows: `ΔU = det(I + Σ_- Σ_l⁻¹)`, and
/// `Σ_l⁻¹` shrinks in the positive semidefinite order. So `R_ub >= R` and
/// branch and bound stay exact with this metric.
///
/// **Exactness against full-graph D-optimality.** Adding the hypothetical
/// loop closure to the whole graph adds `ΔΛ = Jᵀ Σ_l⁻¹ J` to its
/// information `Λ`, with `J` the relative-pose Jacobian over `(δ_r, δ_v)`.
/// By the matrix determinant lemma,
/// `det(Λ + ΔΛ) / det Λ = det(I + Σ_l⁻¹ J Λ⁻¹ Jᵀ) = det(I + Σ_l⁻¹ Σ_-)`,
/// because `J Λ⁻¹ Jᵀ` is exactly the relative marginal `Σ_-` computed here.
/// That is `ΔU`. The full-graph D-optimality of Eq. 11,
/// `exp(mean log λ(Λ⁻¹))`, therefore falls by the factor `ΔU^{1/N}`
/// (`N` = dimension of the graph), a monotone function of `ΔU`: both
/// criteria rank candidates identically, so Neighbor D-optimality makes
/// exactly the full-graph decision (the paper's Sec. VIII, item 2). The
/// test `neighbor_d_opt_equals_full_graph_determinant_ratio` and the w100
/// experiment check it numerically.
///
/// [`covariance`]: crate::core::covariance
pub struct NeighborDOptimality {
    sigma_minus: std::collections::HashMap<usize, nalgebra::DMatrix<f64>>,
    noise: ClosureNoise,
    dim: usize,
}

impl NeighborDOptimality {
    /// Recovers `Σ_-` for each representative keyframe. `in_component[i]`
    /// says whether keyframe `i` is connected to the robot; only those are
    /// linearized.
    pub fn new(
        graph: &PoseGraph,
        in_component: &[bool],
        representatives: &[usize],
        noise: ClosureNoise,
    ) -> Result<Self, CovarianceError> {
        let lin = Linearization::new(graph, in_component)?;
        let factor = lin.factor()?;
        let mut reps: Vec<usize> = representatives.to_vec();
        reps.sort_unstable();
        reps.dedup();
        let sigmas = relative_covariances(graph, &lin, &factor, &reps);
        Ok(Self { sigma_minus: reps.into_iter().zip(sigmas).collect(), noise, dim: lin.dim })
    }

    /// `Σ_-` between the robot and keyframe `v`, if it was recovered.
    pub fn relative_covariance(&self, v: usize) -> Option<&nalgebra::DMatrix<f64>> {
        self.sigma_minus.get(&v)
    }

    /// `log ΔU` for keyframe `v` after travelling `travel` metres.
    pub fn log_reduction(&self, v: usize, travel: f64) -> f64 {
        match self.sigma_minus.get(&v) {
            Some(s) => log_reduction(s, &self.noise.diagonal(self.dim, travel)),
            None => 0.0,
        }
    }
}

impl UncertaintyMetric for NeighborDOptimality {
    fn reduction(&self, candidate: &Candidate, travel: f64) -> f64 {
        // Eq. 6, from log space; saturates instead of overflowing.
        self.log_reduction(candidate.representative, travel).exp().min(f64::MAX)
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
