//! Planner parameters and their defaults. The proto comments and the README
//! table document the same values; they are defined only here.

use crate::candidates::ClusterParams;
use crate::covariance::ClosureNoise;
use crate::selection::SelectionStrategy;
use crate::uncertainty::{DOptScale, MetricKind};
use crate::trigger::ThresholdSchedule;

/// Parameters of candidate construction (Alg. 1), `P_LC` (Sec. V-B), the
/// reward (Eq. 10), selection (Alg. 2) and the trigger (Sec. VI-A).
///
/// [`Default`] gives the service's defaults (the distance metric); change
/// what differs:
///
/// ```
/// use alc_core::PlannerParams;
/// use alc_core::uncertainty::MetricKind;
///
/// let defaults = PlannerParams::default();
/// assert_eq!(defaults.metric, MetricKind::Distance);
/// assert_eq!((defaults.max_euclidean_range, defaults.min_graph_distance), (15.0, 5.0));
/// assert_eq!(defaults.travel_cost_weight, 0.1);
///
/// let nearer = PlannerParams { max_euclidean_range: 8.0, ..PlannerParams::default() };
/// assert_eq!(nearer.clustering().max_euclidean_range, 8.0);
/// ```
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
    /// A recalibration of Eq. 9's cluster probability learned from the
    /// robot's attempts ([`crate::calibration`]); none: Eq. 9 as is.
    pub loop_closure_recalibration: Option<crate::probability::Recalibration>,
    /// `c_t`, units of ΔU per metre.
    pub travel_cost_weight: f64,
    /// How τ* is found.
    pub strategy: SelectionStrategy,
    /// Trigger threshold schedule.
    pub trigger_schedule: ThresholdSchedule,
    /// The uncertainty metric giving `ΔU`.
    pub metric: MetricKind,
    /// The scale of `ΔU` for Neighbor D-optimality.
    pub d_optimality_scale: DOptScale,
    /// Without a height band: keyframes whose height differs from the
    /// robot's by more than this are on another level and no candidates,
    /// metres (infinite: no filter).
    pub max_height_difference: f64,
    /// The height band `[min, max]` of the map's level, metres: keyframes
    /// outside it are no candidates; it replaces `max_height_difference`.
    pub height_band: Option<(f64, f64)>,
    /// Noise model of a hypothetical loop closure (Neighbor D-optimality).
    pub closure_noise: ClosureNoise,
    /// Which candidates get an exact marginal `Σ_-` (Neighbor
    /// D-optimality). Not part of the protocol: the answer is the same
    /// either way.
    pub marginals: MarginalPolicy,
}

/// Which candidates Neighbor D-optimality recovers the exact `Σ_-` of.
/// All give the same target, `l_M`, `ΔU` and `R`, bit for bit.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum MarginalPolicy {
    /// [`MarginalPolicy::Lazy`] on graphs whose robot component has at
    /// least [`MarginalPolicy::LAZY_FROM_KEYFRAMES`] keyframes, else
    /// [`MarginalPolicy::All`]: on small graphs a marginal costs much less
    /// than the bounds that would spare it (the path tree over the whole
    /// component). The default.
    #[default]
    Auto,
    /// Only the candidates whose cheap bounds ([`crate::path_bound`])
    /// cannot refute them, as the search reaches them in bound order.
    /// `R_ub` is reported exact for those, and from the bounds (larger) for
    /// the rest.
    Lazy,
    /// Every candidate, before the search (the planner before the bounds;
    /// the reference of tests and benches). `R_ub` is exact for all.
    All,
}

impl MarginalPolicy {
    /// Component size from which [`MarginalPolicy::Auto`] is lazy.
    pub const LAZY_FROM_KEYFRAMES: usize = 5000;

    /// Whether a component of `keyframes` gets lazy marginals.
    pub fn lazy(self, keyframes: usize) -> bool {
        match self {
            MarginalPolicy::Auto => keyframes >= Self::LAZY_FROM_KEYFRAMES,
            MarginalPolicy::Lazy => true,
            MarginalPolicy::All => false,
        }
    }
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
            level: None,
        }
    }

    /// [`Self::clustering`] with the robot's level in `graph`: the
    /// height band when one is given, else for a graph with SE(3) poses
    /// the robot's height ± `max_height_difference` (when finite), else
    /// none (a planar graph is one level).
    pub fn clustering_for(&self, graph: &crate::graph::PoseGraph) -> ClusterParams {
        ClusterParams { level: self.level(graph), ..self.clustering() }
    }

    /// The band of heights [`Self::clustering_for`] uses, metres.
    pub fn level(&self, graph: &crate::graph::PoseGraph) -> Option<(f64, f64)> {
        if let Some(band) = self.height_band {
            return Some(band);
        }
        let spatial = graph.keyframes().iter().any(|k| matches!(k.pose, crate::graph::Pose::Spatial(_)));
        if !spatial || !self.max_height_difference.is_finite() {
            return None;
        }
        let z = graph.keyframes()[graph.robot()].pose.position().z;
        Some((z - self.max_height_difference, z + self.max_height_difference))
    }

    /// The defaults for a metric and scale: those of [`Default`] for the
    /// distance metric (metres of `ΔU`) and for Neighbor D-optimality as a
    /// ratio (the paper's Eq. 6 as the service has always read it), and,
    /// for Neighbor D-optimality in nats per degree of freedom
    /// ([`DOptScale::LogPerDof`]):
    ///
    /// * `c_t = 0.01` per metre: 10 m of travel cost 0.1 nat, about a
    ///   tenth of a typical gain (as 10 m cost 1 m of a typical 10 m gain
    ///   with the distance metric's 0.1);
    /// * `θ(t)` from 1.25 at `t = 0` (each axis's variance shrunk by
    ///   `e^1.25 ≈ 3.5`: a relative standard deviation about 1.6 times the
    ///   loop closure's) down to 0.5 (variance shrunk by 1.65: relative
    ///   uncertainty about that of the loop closure), time constant 120 s.
    ///   Chosen with the simulator on the two maps in the repository, where
    ///   a higher start (2.0) left a larger trajectory error.
    pub fn defaults_for(metric: MetricKind, scale: DOptScale) -> Self {
        let mut p = Self { metric, d_optimality_scale: scale, ..Self::default() };
        if metric == MetricKind::NeighborDOptimality && scale == DOptScale::LogPerDof {
            p.travel_cost_weight = 0.01;
            p.trigger_schedule = ThresholdSchedule { initial: 1.25, floor: 0.5, ..ThresholdSchedule::default() };
        }
        p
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
            loop_closure_recalibration: None,
            travel_cost_weight: 0.1,
            strategy: SelectionStrategy::IncrementalBranchAndBound,
            trigger_schedule: ThresholdSchedule::default(),
            metric: MetricKind::Distance,
            d_optimality_scale: DOptScale::LogPerDof,
            max_height_difference: 1.0,
            height_band: None,
            closure_noise: ClosureNoise::default(),
            marginals: MarginalPolicy::Auto,
        }
    }
}
