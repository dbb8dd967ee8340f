//! Planner parameters and their defaults. The proto comments and the README
//! table document the same values; they are defined only here.

use crate::core::covariance::ClosureNoise;
use crate::core::selection::SelectionStrategy;
use crate::core::uncertainty::MetricKind;
use crate::core::trigger::ThresholdSchedule;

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
