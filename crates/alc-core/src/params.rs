//! Planner parameters and their defaults. The proto comments and the README
//! table document the same values; they are defined only here.

use crate::candidates::ClusterParams;
use crate::covariance::ClosureNoise;
use crate::selection::SelectionStrategy;
use crate::uncertainty::MetricKind;
use crate::trigger::ThresholdSchedule;

/// Parameters of candidate construction (Alg. 1), `P_LC` (Sec. V-B), the
/// reward (Eq. 10), selection (Alg. 2) and the trigger (Sec. VI-A).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PlannerParams {
    /// `c_E`, metres.
    pub max_euclidean_range: f64,
    /// `c_G`, metres.
    pub min_graph_distance: f64,
    /// `c_s`, in [0, 1].
    pub min_view_score: f64,
    /// Every how many keyframes one seeds a cluster.
    pub downsample_stride: usize,
    /// Neighbourhood radius of a cluster, metres.
    pub cluster_radius: f64,
    /// `c_v`.
    pub view_score_gain: f64,
    /// `c_l`, metres.
    pub loop_closure_length_scale: f64,
    /// `c_t`, units of ΔU per metre.
    pub travel_cost_weight: f64,
    /// How τ* is found.
    pub strategy: SelectionStrategy,
    /// Trigger threshold schedule.
    pub trigger_schedule: ThresholdSchedule,
    /// The uncertainty metric giving `ΔU`.
    pub metric: MetricKind,
    /// Noise model of a hypothetical loop closure (Neighbor D-optimality).
    pub closure_noise: ClosureNoise,
}

impl PlannerParams {
    /// Upper limit on the cluster radius, metres: a cluster is a small
    /// neighbourhood (Sec. V-A), and a bound keeps cluster building cheap.
    pub const MAX_CLUSTER_RADIUS: f64 = 10.0;

    /// A bound on every distance a validated request can produce, metres:
    /// `d`, `l_M`, `l_G` and so the travel `l` of Eq. 10 and Eq. 4.
    /// Positions lie within ±1e9 m, so `d` and one edge are at most
    /// `2√3·1e9 ≈ 3.5e9` m; a shortest graph path has fewer edges than the
    /// request has keyframes, fewer than 2^62 (each takes bytes on the
    /// wire), so `l_G < 1.6e28` m; a grid path crosses each of at most
    /// `(2^32)²` cells once, at most `√2 · 100` m each, so `l_M < 2.7e21` m.
    /// For the distance metric `ΔU <= l_G` (Eq. 8) is below it too.
    pub const MAX_DISTANCE: f64 = 1e30;

    /// Upper limit on `c_t` (ΔU per metre): `c_t · l <= 1e270 · 1e30 =
    /// 1e300` ([`Self::MAX_DISTANCE`]), so the travel cost of Eq. 10 is
    /// finite, and `R = −c_t l + P_LC ΔU`, a difference of two finite
    /// non-negative terms, is finite too.
    pub const MAX_TRAVEL_COST_WEIGHT: f64 = 1e270;

    /// The parameters of candidate construction (Alg. 1).
    pub fn clustering(&self) -> ClusterParams {
        ClusterParams {
            max_euclidean_range: self.max_euclidean_range,
            min_graph_distance: self.min_graph_distance,
            min_view_score: self.min_view_score,
            downsample_stride: self.downsample_stride,
            cluster_radius: self.cluster_radius,
        }
    }
}

impl Default for PlannerParams {
    fn default() -> Self {
        Self {
            max_euclidean_range: 15.0,
            min_graph_distance: 5.0,
            min_view_score: 0.3,
            downsample_stride: 5,
            cluster_radius: 1.0,
            view_score_gain: 2.0,
            loop_closure_length_scale: 30.0,
            travel_cost_weight: 0.1,
            strategy: SelectionStrategy::IncrementalBranchAndBound,
            trigger_schedule: ThresholdSchedule::default(),
            metric: MetricKind::Distance,
            closure_noise: ClosureNoise::default(),
        }
    }
}
