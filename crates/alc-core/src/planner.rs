//! Alg. 3: the overall target computation, and the trigger decision of
//! Sec. VI-A built on it.

use crate::Point2;
use crate::cancel::Cancel;
use crate::candidates::{
    Candidate, CandidateError, CandidateSet, Lighthouse, WorkLimits, construct_candidates_limited,
};
use crate::covariance::CovarianceError;
use crate::graph::PoseGraph;
use crate::grid::{OccupancyGrid, TileCache, TraversableGrid, Traversability};
use crate::map_distance::{Anchor, GridPath, MapDistance, Reach, STEP_STRAIGHT};
use crate::params::PlannerParams;
use crate::probability::{LoopClosureModel, RecalibratedModel, TanhExpModel};
use crate::reward::{Score, Scorer};
use crate::selection::{
    CandidateOutcome, Evaluation, Probe, Selection, SelectionStrategy, SweepEvent, refutes, select, select_by_sweep,
    select_refining,
};
use crate::trigger;
use crate::uncertainty::{DistanceMetric, MetricKind, NeighborDOptimality, UncertaintyMetric};
use std::time::Instant;

/// Everything one planning request carries, validated.
#[derive(Clone, Debug)]
pub struct PlanningProblem {
    /// The pose graph with `v_r`.
    pub graph: PoseGraph,
    /// The occupancy grid `M` (shared: a server keeps recent maps).
    /// `None` plans on the graph alone: the travel to a candidate is the
    /// straight line, `l_M = d` (as in the paper's w100 experiment, which
    /// has no map), and the path is the robot's and the target's
    /// positions.
    pub grid: Option<std::sync::Arc<OccupancyGrid>>,
    /// Inflated tiles of `grid` kept from earlier requests on it, if any
    /// (they must be `grid`'s: see [`TileCache`]).
    pub tiles: Option<std::sync::Arc<TileCache>>,
    /// The linearization and factorization of `graph` kept from earlier
    /// requests on it, if any (Neighbor D-optimality; it must be `graph`'s:
    /// see [`crate::covariance::FactorCache`]).
    pub factors: Option<std::sync::Arc<crate::covariance::FactorCache>>,
    /// Which cells can be crossed.
    pub traversability: Traversability,
    /// The lighthouses `L`.
    pub lighthouses: Vec<Lighthouse>,
    /// Planner parameters.
    pub params: PlannerParams,
    /// Areas no target may lie in (the request's `excluded`): candidates
    /// there get [`CandidateOutcome::Excluded`]. Usually empty.
    pub excluded: Vec<ExcludedArea>,
}

/// A disc of the grid plane where no candidate may be the target, for
/// instance around a target the robot went to and closed no loop at.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ExcludedArea {
    /// Centre, map frame, metres.
    pub center: Point2,
    /// Radius, metres (>= 0).
    pub radius: f64,
}

impl ExcludedArea {
    /// Whether `p` lies in the disc (distance <= radius).
    pub fn contains(&self, p: Point2) -> bool {
        (p - self.center).norm() <= self.radius
    }
}

/// Why no target was chosen.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NoTargetReason {
    /// Alg. 1 built no candidate.
    NoCandidates,
    /// No candidate is reachable on the map.
    NoneReachable,
    /// The robot stands on no free cell (and none is within the snap
    /// radius), so no search can start.
    RobotBlocked,
    /// There are candidates, but every one lies in an excluded area.
    AllExcluded,
}

/// A candidate's evaluation at its map distance.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Evaluated {
    /// `l(p_r, p_τ, M)`, metres.
    pub map_distance: f64,
    /// `P_LC`, `ΔU` and `R` at `l_M`.
    pub score: Score,
}

/// A candidate with what the planner found about it.
#[derive(Clone, Debug, PartialEq)]
pub struct CandidateReport {
    /// The candidate of Alg. 1.
    pub candidate: Candidate,
    /// Its score at `d`: `R_ub` (Sec. V-D.1).
    pub upper_bound: Score,
    /// What selection did with it.
    pub outcome: CandidateOutcome<Evaluated>,
}

/// Work counters of one request.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Statistics {
    /// `N_τ`.
    pub candidate_count: usize,
    /// A* searches (`N_bnb` for branch and bound).
    pub astar_calls: u32,
    /// Grid cells expanded by all searches.
    pub cells_expanded: u64,
    /// Wall time of the computation, seconds.
    pub compute_seconds: f64,
    /// The part of it spent choosing the target (Alg. 3 line 3): anchors,
    /// searches, and the inflation of the map tiles they touched. Seconds.
    pub search_seconds: f64,
    /// Cells walked by straight-path tests (incremental branch and bound),
    /// not counted in `cells_expanded`.
    pub cells_line_checked: u64,
    /// Candidates whose exact marginal `Σ_-` was recovered (Neighbor
    /// D-optimality; 0 for the distance metric). With
    /// lazy marginals ([`crate::params::MarginalPolicy`]) only those the
    /// cheap bounds could not refute.
    pub exact_marginals: u64,
}

/// The answer of Alg. 3.
#[derive(Clone, Debug, PartialEq)]
pub struct Decision {
    /// Every candidate, in construction order.
    pub candidates: Vec<CandidateReport>,
    /// Index of τ* in `candidates`, or why there is none.
    pub target: Result<usize, NoTargetReason>,
    /// Map-frame waypoints from `p_r` to `p_τ*`; empty without a target.
    pub path: Vec<Point2>,
    /// Work done.
    pub statistics: Statistics,
    /// Indices of keyframes with no graph path to `v_r`.
    pub disconnected_keyframes: Vec<usize>,
    /// Ids of lighthouses none of whose keyframes is connected to `v_r`.
    pub disconnected_lighthouses: Vec<u64>,
    /// The robot's level (heights, metres) candidates had to lie in, if
    /// any ([`PlannerParams::level`]).
    pub level: Option<(f64, f64)>,
    /// Keyframes connected to `v_r` outside that level.
    pub other_level_keyframes: usize,
    /// Lighthouses whose connected keyframes all lie outside it.
    pub other_level_lighthouses: Vec<u64>,
}

impl Decision {
    /// The chosen candidate τ* and its evaluation.
    pub fn target(&self) -> Option<(&CandidateReport, &Evaluated)> {
        let report = &self.candidates[*self.target.as_ref().ok()?];
        match &report.outcome {
            CandidateOutcome::Evaluated(e) => Some((report, e)),
            _ => None,
        }
    }
}

/// The trigger answer of Sec. VI-A.
#[derive(Clone, Debug, PartialEq)]
pub struct TriggerDecision {
    /// Whether `ΔU(τ*)` exceeds the threshold.
    pub trigger: bool,
    /// `θ(t)` in force.
    pub threshold: f64,
    /// `ΔU(τ*)`, when there is a target.
    pub reduction: Option<f64>,
    /// The target computation.
    pub decision: Decision,
}

/// Why a target could not be computed at all.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PlanError {
    /// The covariance metric could not recover `Σ_-`.
    #[error(transparent)]
    Covariance(#[from] CovarianceError),
    /// The caller cancelled the computation ([`Cancel`]); nothing was
    /// decided.
    #[error("cancelled")]
    Cancelled,
    /// Alg. 1 would build more candidates or members than the
    /// [`WorkLimits`] allow; nothing was searched.
    #[error("{0}")]
    TooLarge(CandidateError),
}

impl From<CandidateError> for PlanError {
    fn from(e: CandidateError) -> Self {
        match e {
            CandidateError::Cancelled => PlanError::Cancelled,
            e => PlanError::TooLarge(e),
        }
    }
}

/// Alg. 3 with the metric the parameters choose (Eq. 8 or Eqs. 5-6) and the
/// paper's probability model (Sec. V-B), within [`WorkLimits::default`]:
/// `Planner::new(problem).compute_target()` ([`Planner`] sets limits, a
/// cancel token, another metric or model).
///
/// ```
/// use alc_core::{EdgeKind, GraphEdge, Keyframe, PlannerParams, PlanningProblem, Pose, PoseGraph, Traversability};
/// use nalgebra::{Isometry2, Vector2};
///
/// // Out 6 m along y = 0 and back along y = 1: the robot, at (0, 1), is
/// // 1 m from the start and 13 m from it along the graph. No map: the
/// // travel to a candidate is the straight line.
/// let points: Vec<(f64, f64)> = (0..7).map(|x| (x as f64, 0.0)).chain((0..7).rev().map(|x| (x as f64, 1.0))).collect();
/// let keyframes: Vec<Keyframe> = points
///     .iter()
///     .enumerate()
///     .map(|(k, &(x, y))| Keyframe { id: k as u64, pose: Pose::Planar(Isometry2::new(Vector2::new(x, y), 0.0)), view_score: 1.0 })
///     .collect();
/// let edges = (1..keyframes.len()).map(|k| GraphEdge::new(k - 1, k, EdgeKind::Odometry)).collect();
/// let graph = PoseGraph::new(keyframes, edges, 13)?;
/// let problem = PlanningProblem {
///     graph,
///     grid: None,
///     tiles: None,
///     factors: None,
///     traversability: Traversability::default(),
///     lighthouses: Vec::new(),
///     params: PlannerParams::default(),
///     excluded: Vec::new(),
/// };
///
/// let decision = alc_core::compute_target(&problem)?;
/// let (report, evaluated) = decision.target().expect("a target");
/// // τ* is the cluster at the start (keyframe 0), reached in 1 m; Eq. 8
/// // gives ΔU = l_G − l_M = 13 − 1.
/// assert_eq!(report.candidate.representative, 0);
/// assert_eq!(evaluated.map_distance, 1.0);
/// assert_eq!(evaluated.score.reduction, 12.0);
/// assert_eq!(decision.path.len(), 2, "the robot's and the target's positions");
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub fn compute_target(problem: &PlanningProblem) -> Result<Decision, PlanError> {
    Planner::new(problem).compute_target()
}

/// Sec. VI-A: computes τ* and triggers when `ΔU(τ*)` exceeds the schedule's
/// threshold at `seconds_since_last_loop_closure`:
/// `Planner::new(problem).should_trigger(seconds_since_last_loop_closure)`.
///
/// ```
/// # use alc_core::{EdgeKind, GraphEdge, Keyframe, PlannerParams, PlanningProblem, Pose, PoseGraph, Traversability};
/// # use nalgebra::{Isometry2, Vector2};
/// #
/// # // Out 6 m along y = 0 and back along y = 1: the robot, at (0, 1), is
/// # // 1 m from the start and 13 m from it along the graph. No map: the
/// # // travel to a candidate is the straight line.
/// # let points: Vec<(f64, f64)> = (0..7).map(|x| (x as f64, 0.0)).chain((0..7).rev().map(|x| (x as f64, 1.0))).collect();
/// # let keyframes: Vec<Keyframe> = points
/// #     .iter()
/// #     .enumerate()
/// #     .map(|(k, &(x, y))| Keyframe { id: k as u64, pose: Pose::Planar(Isometry2::new(Vector2::new(x, y), 0.0)), view_score: 1.0 })
/// #     .collect();
/// # let edges = (1..keyframes.len()).map(|k| GraphEdge::new(k - 1, k, EdgeKind::Odometry)).collect();
/// # let graph = PoseGraph::new(keyframes, edges, 13)?;
/// # let problem = PlanningProblem {
/// #     graph,
/// #     grid: None,
/// #     tiles: None,
/// #     factors: None,
/// #     traversability: Traversability::default(),
/// #     lighthouses: Vec::new(),
/// #     params: PlannerParams::default(),
/// #     excluded: Vec::new(),
/// # };
/// // The problem of [`compute_target`]'s example: ΔU(τ*) = 12.
/// let answer = alc_core::should_trigger(&problem, 0.0)?;
/// assert_eq!(answer.reduction, Some(12.0));
/// // The default schedule starts at θ(0) = 10.
/// assert_eq!(answer.threshold, 10.0);
/// assert!(answer.trigger);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub fn should_trigger(
    problem: &PlanningProblem,
    seconds_since_last_loop_closure: f64,
) -> Result<TriggerDecision, PlanError> {
    Planner::new(problem).should_trigger(seconds_since_last_loop_closure)
}

/// One planning call on a [`PlanningProblem`] and its options: built by
/// [`Planner::new`] and the option methods, run by
/// [`Planner::compute_target`] (Alg. 3), [`Planner::should_trigger`]
/// (Sec. VI-A), or in two phases by [`Planner::prepare`] (Alg. 3 line 1)
/// and [`Prepared::compute_target`] (lines 2-3).
///
/// By default the metric is the one the parameters choose (Eq. 8 or
/// Eqs. 5-6), the probability model the paper's (Sec. V-B, from the
/// parameters), candidate construction is limited by
/// [`WorkLimits::default`], and nothing cancels the call.
///
/// ```
/// # use alc_core::{EdgeKind, GraphEdge, Keyframe, PlannerParams, PlanningProblem, Pose, PoseGraph, Traversability};
/// # use nalgebra::{Isometry2, Vector2};
/// #
/// # // Out 6 m along y = 0 and back along y = 1: the robot, at (0, 1), is
/// # // 1 m from the start and 13 m from it along the graph. No map: the
/// # // travel to a candidate is the straight line.
/// # let points: Vec<(f64, f64)> = (0..7).map(|x| (x as f64, 0.0)).chain((0..7).rev().map(|x| (x as f64, 1.0))).collect();
/// # let keyframes: Vec<Keyframe> = points
/// #     .iter()
/// #     .enumerate()
/// #     .map(|(k, &(x, y))| Keyframe { id: k as u64, pose: Pose::Planar(Isometry2::new(Vector2::new(x, y), 0.0)), view_score: 1.0 })
/// #     .collect();
/// # let edges = (1..keyframes.len()).map(|k| GraphEdge::new(k - 1, k, EdgeKind::Odometry)).collect();
/// # let graph = PoseGraph::new(keyframes, edges, 13)?;
/// # let problem = PlanningProblem {
/// #     graph,
/// #     grid: None,
/// #     tiles: None,
/// #     factors: None,
/// #     traversability: Traversability::default(),
/// #     lighthouses: Vec::new(),
/// #     params: PlannerParams::default(),
/// #     excluded: Vec::new(),
/// # };
/// use alc_core::candidates::WorkLimits;
/// use alc_core::planner::PlanError;
/// use alc_core::probability::TanhExpModel;
/// use alc_core::uncertainty::DistanceMetric;
/// use alc_core::{Cancel, Planner};
///
/// // The problem of [`compute_target`]'s example, in two phases: the
/// // candidates first (two clusters), then the search on them.
/// let cancel = Cancel::new();
/// let planner = Planner::new(&problem).limits(WorkLimits::default()).cancel(&cancel);
/// let prepared = planner.prepare()?;
/// assert_eq!(prepared.candidates.candidates.len(), 2);
/// let decision = prepared.compute_target()?;
/// assert_eq!(decision.target().map(|(r, _)| r.candidate.representative), Some(0));
///
/// // Past the limits nothing is searched; once cancelled nothing is decided.
/// let one = WorkLimits { max_candidates: 1, ..WorkLimits::default() };
/// assert!(matches!(Planner::new(&problem).limits(one).compute_target(), Err(PlanError::TooLarge(_))));
/// cancel.cancel();
/// assert_eq!(planner.compute_target(), Err(PlanError::Cancelled));
///
/// // Another metric and probability model: P_LC = tanh(100 s_v) ≈ 1 at
/// // any distance, so R(τ*) = −c_t l_M + ΔU = −0.1 + 12.
/// let certain = TanhExpModel { view_score_gain: 100.0, length_scale: f64::MAX };
/// let decision = Planner::new(&problem).with_metric(&DistanceMetric).with_model(&certain).compute_target()?;
/// let (_, evaluated) = decision.target().expect("a target");
/// assert!((evaluated.score.reward - 11.9).abs() < 1e-9);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
#[derive(Clone)]
pub struct Planner<'a> {
    problem: &'a PlanningProblem,
    limits: WorkLimits,
    cancel: Cancel,
    started: Option<Instant>,
    metric: Option<&'a dyn UncertaintyMetric>,
    model: Option<&'a dyn LoopClosureModel>,
}

impl std::fmt::Debug for Planner<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Planner")
            .field("limits", &self.limits)
            .field("cancelled", &self.cancel.is_cancelled())
            .field("started", &self.started)
            .field("metric", &self.metric.map(|_| "custom"))
            .field("model", &self.model.map(|_| "custom"))
            .finish_non_exhaustive()
    }
}

impl<'a> Planner<'a> {
    /// A call on `problem` with the default options.
    pub fn new(problem: &'a PlanningProblem) -> Self {
        Self { problem, limits: WorkLimits::default(), cancel: Cancel::new(), started: None, metric: None, model: None }
    }

    /// Limits candidate construction: past them the call fails with
    /// [`PlanError::TooLarge`] before any search.
    pub fn limits(self, limits: WorkLimits) -> Self {
        Self { limits, ..self }
    }

    /// Stops the call soon after `cancel` (a clone sharing its flag) is
    /// set, with [`PlanError::Cancelled`]: the searches check it at every
    /// expansion.
    pub fn cancel(self, cancel: &Cancel) -> Self {
        Self { cancel: cancel.clone(), ..self }
    }

    /// When the call began, for [`Statistics::compute_seconds`] (by default
    /// when [`Planner::prepare`] or a terminal method is called), so that
    /// work done before it (validating the request) is counted.
    pub fn started(self, at: Instant) -> Self {
        Self { started: Some(at), ..self }
    }

    /// Scores with `metric` instead of the one the parameters choose.
    pub fn with_metric(self, metric: &'a dyn UncertaintyMetric) -> Self {
        Self { metric: Some(metric), ..self }
    }

    /// Uses `model` for `P_LC` instead of the paper's (Sec. V-B).
    pub fn with_model(self, model: &'a dyn LoopClosureModel) -> Self {
        Self { model: Some(model), ..self }
    }

    /// The problem it plans on.
    pub fn problem(&self) -> &'a PlanningProblem {
        self.problem
    }

    /// Alg. 3: the target τ*, its path and every candidate's evaluation.
    pub fn compute_target(&self) -> Result<Decision, PlanError> {
        self.prepare()?.compute_target()
    }

    /// Sec. VI-A: computes τ* ([`Planner::compute_target`]) and triggers
    /// when `ΔU(τ*)` exceeds the schedule's threshold at
    /// `seconds_since_last_loop_closure`.
    pub fn should_trigger(&self, seconds_since_last_loop_closure: f64) -> Result<TriggerDecision, PlanError> {
        self.prepare()?.should_trigger(seconds_since_last_loop_closure)
    }

    /// The graph distances and the candidates of Alg. 3 line 1 (Alg. 1),
    /// within the limits: the first phase of every planning call, after
    /// which the service bounds the response's size before the search.
    pub fn prepare(&self) -> Result<Prepared<'a>, PlanError> {
        let started = self.started.unwrap_or_else(Instant::now);
        let problem = self.problem;
        let cancel = &self.cancel;
        let graph_distance = problem.graph.distances_from_robot_cancellable(cancel).ok_or(PlanError::Cancelled)?;
        // Alg. 3 line 1 (Alg. 1).
        let clustering = problem.params.clustering_for(&problem.graph);
        let candidates = construct_candidates_limited(&problem.graph, &graph_distance, &problem.lighthouses, &clustering, &self.limits, cancel)?;
        Ok(Prepared { planner: self.clone(), started, graph_distance, candidates })
    }
}

/// The first phase of a planning call ([`Planner::prepare`]): what Alg. 3
/// line 1 computed, to inspect before the search runs on it
/// ([`Prepared::compute_target`]).
pub struct Prepared<'a> {
    planner: Planner<'a>,
    started: Instant,
    /// `l(v_r, v, G)` for every keyframe `v`; infinite for those not
    /// connected to `v_r`.
    pub graph_distance: Vec<f64>,
    /// The candidates of Alg. 1.
    pub candidates: CandidateSet,
}

impl std::fmt::Debug for Prepared<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Prepared")
            .field("planner", &self.planner)
            .field("keyframes", &self.graph_distance.len())
            .field("candidates", &self.candidates.candidates.len())
            .finish_non_exhaustive()
    }
}

impl Prepared<'_> {
    /// Alg. 3 lines 2-3 on these candidates, with the planner's options.
    pub fn compute_target(self) -> Result<Decision, PlanError> {
        let Prepared { planner, started, graph_distance, candidates: set } = self;
        let (problem, cancel) = (planner.problem, &planner.cancel);
        let params = &problem.params;
        let paper_model = TanhExpModel {
            view_score_gain: params.view_score_gain,
            length_scale: params.loop_closure_length_scale,
        };
        let recalibrated = params.loop_closure_recalibration.map(|recalibration| RecalibratedModel { model: paper_model, recalibration });
        let model: &dyn LoopClosureModel = match (&planner.model, &recalibrated) {
            (Some(m), _) => *m,
            (None, Some(r)) => r,
            (None, None) => &paper_model,
        };
        if cancel.is_cancelled() {
            return Err(PlanError::Cancelled);
        }
        let decision = match (planner.metric, params.metric) {
            (Some(metric), _) => plan(problem, started, &graph_distance, set, metric, None, model, cancel)?,
            (None, MetricKind::Distance) => plan(problem, started, &graph_distance, set, &DistanceMetric, None, model, cancel)?,
            (None, MetricKind::NeighborDOptimality) => {
                let in_component: Vec<bool> = graph_distance.iter().map(|d| d.is_finite()).collect();
                let reps: Vec<usize> = set.candidates.iter().map(|c| c.representative).collect();
                if reps.is_empty() {
                    plan(problem, started, &graph_distance, set, &DistanceMetric, None, model, cancel)?
                } else {
                    let factors = problem.factors.as_deref();
                    let (graph, noise) = (&problem.graph, params.closure_noise);
                    let is_lazy = params.marginals.lazy(in_component.iter().filter(|&&c| c).count());
                    let metric = if is_lazy {
                        NeighborDOptimality::new_lazy(graph, &in_component, &reps, noise, cancel, factors)
                    } else {
                        NeighborDOptimality::new_cached(graph, &in_component, &reps, noise, cancel, factors)
                    }
                    .map_err(covariance_error)?
                    .with_scale(params.d_optimality_scale);
                    if cancel.is_cancelled() {
                        return Err(PlanError::Cancelled);
                    }
                    let lazy = is_lazy.then_some(&metric);
                    let mut decision = plan(problem, started, &graph_distance, set, &metric, lazy, model, cancel)?;
                    if lazy.is_none() {
                        decision.statistics.exact_marginals = decision.statistics.candidate_count as u64;
                    }
                    decision
                }
            }
        };
        // A cancelled search reports its goals unreachable: whatever it
        // decided is not an answer.
        if cancel.is_cancelled() {
            return Err(PlanError::Cancelled);
        }
        Ok(decision)
    }

    /// Sec. VI-A on these candidates: [`Prepared::compute_target`], then
    /// [`trigger_decision`].
    pub fn should_trigger(self, seconds_since_last_loop_closure: f64) -> Result<TriggerDecision, PlanError> {
        let problem = self.planner.problem;
        let decision = self.compute_target()?;
        trigger_decision(problem, seconds_since_last_loop_closure, decision)
    }
}

fn covariance_error(e: CovarianceError) -> PlanError {
    match e {
        CovarianceError::Cancelled => PlanError::Cancelled,
        e => PlanError::Covariance(e),
    }
}

/// Alg. 3 lines 2-3 on the candidates of line 1 outside the request's
/// excluded areas; the excluded ones are reported in their places with
/// [`CandidateOutcome::Excluded`] and their bound. The test costs
/// `O(N_τ · |excluded|)`.
#[allow(clippy::too_many_arguments)]
fn plan(
    problem: &PlanningProblem,
    started: Instant,
    graph_distance: &[f64],
    mut set: CandidateSet,
    metric: &dyn UncertaintyMetric,
    lazy: Option<&NeighborDOptimality>,
    model: &dyn LoopClosureModel,
    cancel: &Cancel,
) -> Result<Decision, PlanError> {
    if problem.excluded.is_empty() {
        return plan_candidates(problem, started, graph_distance, set, metric, lazy, model, cancel);
    }
    let all = std::mem::take(&mut set.candidates);
    let mut excluded = Vec::new();
    let mut is_excluded = Vec::with_capacity(all.len());
    for c in all {
        let out = problem.excluded.iter().any(|a| a.contains(c.position));
        is_excluded.push(out);
        if out { excluded.push(c) } else { set.candidates.push(c) }
    }
    let kept = set.candidates.len();
    let mut decision = plan_candidates(problem, started, graph_distance, set, metric, lazy, model, cancel)?;
    if excluded.is_empty() || decision.candidates.len() != kept {
        // Nothing excluded, or a cancelled call (its caller discards it).
        return Ok(decision);
    }
    // An excluded candidate is never refined: with lazy marginals its R_ub
    // is the path bound's.
    let bound_metric = lazy.map(|m| m.bounding());
    let metric: &dyn UncertaintyMetric = match &bound_metric {
        Some(b) => b,
        None => metric,
    };
    let scorer = Scorer { metric, model, travel_cost_weight: problem.params.travel_cost_weight };
    let mut kept_reports = std::mem::take(&mut decision.candidates).into_iter();
    let mut excluded = excluded.into_iter();
    let mut index_of_kept = Vec::with_capacity(kept);
    decision.candidates = is_excluded
        .iter()
        .enumerate()
        .filter_map(|(i, &out)| {
            if out {
                let candidate = excluded.next()?;
                Some(CandidateReport { upper_bound: scorer.upper_bound(&candidate), candidate, outcome: CandidateOutcome::Excluded })
            } else {
                index_of_kept.push(i);
                kept_reports.next()
            }
        })
        .collect();
    decision.statistics.candidate_count = decision.candidates.len();
    decision.target = match decision.target {
        Ok(k) => Ok(index_of_kept[k]),
        Err(NoTargetReason::NoCandidates) => Err(NoTargetReason::AllExcluded),
        Err(reason) => Err(reason),
    };
    Ok(decision)
}

/// `R_ub` of every candidate (Alg. 3 line 2) in two levels when Neighbor
/// D-optimality's marginals are lazy: first from the path bound `P_v ≥ Σ_-`
/// ([`crate::path_bound`]), which costs no marginal, then exact, recovered
/// the first time selection cannot refute the candidate without it. Both
/// are upper bounds on `R`: the exact one because `l_M ≥ d`, the path one
/// because `ΔU` is monotone in `Σ_-` (Eq. 6) and `R` in `ΔU` (Eq. 10).
///
/// Selection orders and prunes by `keys`: the first bound's reward, widened
/// for path bounds by `10⁻⁹ · max(1, c_t d + P_LC ΔU)` so that rounding in
/// two different computations of nearly the same `ΔU` (on a tree the path
/// bound is exact) never puts a path bound below the exact `R` it bounds.
/// Scores are clamped to the exact bound, as without refinement.
struct Bounds<'m, 'g> {
    first: Vec<Score>,
    keys: Vec<f64>,
    exact: Vec<std::cell::OnceCell<Score>>,
    lazy: Option<&'m NeighborDOptimality<'g>>,
    error: std::cell::RefCell<Option<PlanError>>,
}

impl<'m, 'g> Bounds<'m, 'g> {
    /// The exact `R_ub` of candidate `i`, recovering its `Σ_-` if needed;
    /// `None` once a refinement failed (the error is kept for the caller).
    fn exact(&self, i: usize, candidate: &Candidate, scorer: &Scorer, cancel: &Cancel) -> Option<Score> {
        if let Some(s) = self.exact[i].get() {
            return Some(*s);
        }
        if self.error.borrow().is_some() {
            return None;
        }
        let metric = self.lazy?;
        match metric.refine(candidate.representative, cancel) {
            // At most the path bound, which it is mathematically: where
            // rounding in the two computations says otherwise, the order
            // selection relies on (key >= R_ub >= R) still holds.
            Ok(()) => Some(*self.exact[i].get_or_init(|| scorer.upper_bound(candidate).at_most(&self.first[i]))),
            Err(e) => {
                *self.error.borrow_mut() = Some(covariance_error(e));
                None
            }
        }
    }

    /// Whether candidate `i` still has only its path bound.
    fn unrefined(&self, i: usize) -> bool {
        self.lazy.is_some() && self.exact[i].get().is_none()
    }

    /// The `R_ub` reported for candidate `i`: exact when known.
    fn reported(&self, i: usize) -> Score {
        self.exact[i].get().copied().unwrap_or(self.first[i])
    }

    fn refined(&self) -> u64 {
        if self.lazy.is_some() { self.exact.iter().filter(|e| e.get().is_some()).count() as u64 } else { 0 }
    }
}

/// A path bound's reward widened against rounding ([`Bounds`]).
fn widened(score: &Score, travel_cost_weight: f64) -> f64 {
    let magnitude = travel_cost_weight * score.travel + score.probability * score.reduction;
    score.reward + 1e-9 * magnitude.max(1.0)
}

/// Alg. 3 lines 2-3 on `set`. `lazy` is `metric` itself when it is a
/// Neighbor D-optimality whose marginals are recovered on demand.
#[allow(clippy::too_many_arguments)]
fn plan_candidates(
    problem: &PlanningProblem,
    started: Instant,
    graph_distance: &[f64],
    set: CandidateSet,
    metric: &dyn UncertaintyMetric,
    lazy: Option<&NeighborDOptimality>,
    model: &dyn LoopClosureModel,
    cancel: &Cancel,
) -> Result<Decision, PlanError> {
    let params = &problem.params;
    let disconnected_keyframes =
        graph_distance.iter().enumerate().filter(|(_, d)| d.is_infinite()).map(|(i, _)| i).collect();
    let c_t = params.travel_cost_weight;
    let scorer = Scorer { metric, model, travel_cost_weight: c_t };
    // With lazy marginals: the path bound orders the candidates; the
    // tighter bound (the local subgraph's too) is asked before a marginal.
    let bound_metric = lazy.map(|m| m.bounding());
    let bound_scorer = bound_metric.as_ref().map(|b| Scorer { metric: b, model, travel_cost_weight: c_t });
    let first_scorer = bound_scorer.as_ref().unwrap_or(&scorer);
    let tight_metric = lazy.map(|m| m.tight_bounding());
    let tight_scorer = tight_metric.as_ref().map(|b| Scorer { metric: b, model, travel_cost_weight: c_t });
    let level = params.level(&problem.graph);
    // Alg. 3 line 2: R_ub for every candidate, O(Σ |V(τ)|) (and one d × d
    // Cholesky each for a path bound). A cancelled call stops here; its
    // caller discards the decision.
    let first: Vec<Score> = set
        .candidates
        .iter()
        .map_while(|c| (!cancel.is_cancelled()).then(|| first_scorer.upper_bound(c)))
        .collect();
    if first.len() < set.candidates.len() {
        let statistics = Statistics::default();
        return Ok(Decision {
            candidates: Vec::new(),
            target: Err(NoTargetReason::NoCandidates),
            path: Vec::new(),
            statistics,
            disconnected_keyframes,
            disconnected_lighthouses: set.disconnected_lighthouses,
            level,
            other_level_keyframes: set.other_level_keyframes,
            other_level_lighthouses: set.other_level_lighthouses,
        });
    }
    let keys = first.iter().map(|s| if lazy.is_some() { widened(s, c_t) } else { s.reward }).collect();
    let exact = first
        .iter()
        .map(|s| if lazy.is_some() { std::cell::OnceCell::new() } else { std::cell::OnceCell::from(*s) })
        .collect();
    let bounds = Bounds { first, keys, exact, lazy, error: std::cell::RefCell::new(None) };
    let mut statistics = Statistics { candidate_count: set.candidates.len(), ..Default::default() };
    let finish = |candidates: Vec<Candidate>,
                  outcomes: Vec<CandidateOutcome<Evaluated>>,
                  target,
                  path,
                  mut statistics: Statistics| {
        if let Some(e) = bounds.error.borrow_mut().take() {
            return Err(e);
        }
        statistics.exact_marginals = bounds.refined();
        statistics.compute_seconds = started.elapsed().as_secs_f64();
        Ok(Decision {
            candidates: candidates
                .into_iter()
                .enumerate()
                .zip(outcomes)
                .map(|((i, candidate), outcome)| CandidateReport { candidate, upper_bound: bounds.reported(i), outcome })
                .collect(),
            target,
            path,
            statistics,
            disconnected_keyframes,
            disconnected_lighthouses: set.disconnected_lighthouses,
            level,
            other_level_keyframes: set.other_level_keyframes,
            other_level_lighthouses: set.other_level_lighthouses,
        })
    };
    if set.candidates.is_empty() {
        return finish(set.candidates, Vec::new(), Err(NoTargetReason::NoCandidates), Vec::new(), statistics);
    }

    let robot_point = problem.graph.keyframes()[problem.graph.robot()].pose.planar_position();
    let search_started = Instant::now();
    let exact = |i: usize| bounds.exact(i, &set.candidates[i], &scorer, cancel);
    let Some(grid) = &problem.grid else {
        // Graph-only planning: l_M = d for every candidate, so R = R_ub
        // and τ* is the candidate with the largest bound, chosen by the same
        // selection (and tie rule) as with a map; no search runs.
        let selection = select(SelectionStrategy::BranchAndBound, &bounds.keys, |i| {
            let candidate = &set.candidates[i];
            let upper = exact(i)?;
            let map_distance = candidate.euclidean_distance;
            let score = clamped_score(&scorer, candidate, map_distance, &upper);
            Some(Evaluation { reward: score.reward, summary: Evaluated { map_distance, score }, payload: () })
        });
        statistics.search_seconds = search_started.elapsed().as_secs_f64();
        let (target, path) = match selection.best {
            Some((i, ())) => (Ok(i), vec![robot_point, set.candidates[i].position]),
            None => (Err(NoTargetReason::NoneReachable), Vec::new()),
        };
        return finish(set.candidates, selection.outcomes, target, path, statistics);
    };
    // The grid is prepared only once candidates exist.
    let free = match &problem.tiles {
        Some(cache) => TraversableGrid::with_cache(grid, &problem.traversability, cache),
        None => TraversableGrid::new(grid, &problem.traversability),
    };
    let mut search = MapDistance::new(grid, &free, problem.traversability.snap_radius).with_cancel(cancel.clone());
    let Some(start) = search.anchor(robot_point) else {
        let outcomes = set.candidates.iter().map(|_| CandidateOutcome::Unreachable).collect();
        return finish(set.candidates, outcomes, Err(NoTargetReason::RobotBlocked), Vec::new(), statistics);
    };

    // Alg. 3 line 3 (Alg. 2, the exhaustive reference, or the sweep).
    let context = Context { search: &search, start: &start, candidates: &set.candidates, scorer: &scorer, bound_scorer: tight_scorer.as_ref(), bounds: &bounds, cancel };
    let selection = match params.strategy {
        SelectionStrategy::IncrementalBranchAndBound => incremental_selection(&context),
        SelectionStrategy::DijkstraSweep => sweep_selection(&context),
        strategy => {
            let mut evaluate = |i: usize, upper: &Score| {
                let candidate = &set.candidates[i];
                let goal = search.anchor(candidate.position)?;
                let path = search.shortest_path(&start, &goal)?;
                let map_distance = path.length.max(candidate.euclidean_distance);
                let score = clamped_score(&scorer, candidate, map_distance, upper);
                Some(Evaluation { reward: score.reward, summary: Evaluated { map_distance, score }, payload: path })
            };
            if strategy == SelectionStrategy::BranchAndBound {
                // Alg. 2 in order of the first bound; a candidate it cannot
                // prune gets its exact R_ub, which may still prune it
                // before its A* (never with exact bounds: the order already
                // stops at the first bound below R(τ*)).
                select_refining(&bounds.keys, |i, best| {
                    if cancel.is_cancelled() {
                        return Probe::Unreachable;
                    }
                    let d = set.candidates[i].euclidean_distance;
                    if best.is_some() && cheap_refutes(&bounds, tight_scorer.as_ref(), &set.candidates, i, d, best) {
                        return Probe::Refuted;
                    }
                    let Some(upper) = exact(i) else { return Probe::Refuted };
                    if refutes(upper.reward, best) {
                        return Probe::Refuted;
                    }
                    match evaluate(i, &upper) {
                        Some(e) => Probe::Evaluated(e),
                        None => Probe::Unreachable,
                    }
                })
            } else {
                select(strategy, &bounds.keys, |i| evaluate(i, &exact(i)?))
            }
        }
    };
    statistics.search_seconds = search_started.elapsed().as_secs_f64();
    statistics.astar_calls = search.astar_calls();
    statistics.cells_expanded = search.cells_expanded();
    statistics.cells_line_checked = search.cells_line_checked();
    let (target, path) = match selection.best {
        Some((i, path)) => (Ok(i), search.waypoints(robot_point, &path, set.candidates[i].position)),
        None => (Err(NoTargetReason::NoneReachable), Vec::new()),
    };
    finish(set.candidates, selection.outcomes, target, path, statistics)
}

/// What the map-search strategies share.
struct Context<'a, 'm, 'g> {
    search: &'a MapDistance<'a>,
    start: &'a Anchor,
    candidates: &'a [Candidate],
    /// Scores with the exact metric (refined first when lazy).
    scorer: &'a Scorer<'a>,
    /// Scores with the cheap bounds (the tighter of the path's and the
    /// local subgraph's), when lazy.
    bound_scorer: Option<&'a Scorer<'a>>,
    bounds: &'a Bounds<'m, 'g>,
    cancel: &'a Cancel,
}

impl Context<'_, '_, '_> {
    fn exact(&self, i: usize) -> Option<Score> {
        self.bounds.exact(i, &self.candidates[i], self.scorer, self.cancel)
    }

    /// Whether candidate `i`'s cheap bound at `travel` already refutes it
    /// against `best` (false once it is refined, or without cheap bounds).
    fn path_bound_refutes(&self, i: usize, travel: f64, best: Option<f64>) -> bool {
        cheap_refutes(self.bounds, self.bound_scorer, self.candidates, i, travel, best)
    }
}

/// Whether candidate `i`'s cheap bound (`scorer`'s) at `travel` refutes it
/// against `best`; false once it is refined, or without cheap bounds.
fn cheap_refutes(bounds: &Bounds, scorer: Option<&Scorer>, candidates: &[Candidate], i: usize, travel: f64, best: Option<f64>) -> bool {
    match scorer {
        Some(b) if bounds.unrefined(i) => {
            let travel = travel.max(candidates[i].euclidean_distance);
            refutes(widened(&b.score(&candidates[i], travel), b.travel_cost_weight), best)
        }
        _ => false,
    }
}

/// The score at a map distance, clamped to the score at `d`.
///
/// Rounding aside, a path is never shorter than the straight line, and the
/// caller clamps `map_distance >= d` so that holds exactly. R ≤ R_ub holds
/// mathematically for every metric; rounding in a metric's arithmetic
/// (log-determinants, for instance) may break it by an ulp, which could let
/// branch and bound prune a candidate it must not. So each term is clamped
/// to its value at `d`.
fn clamped_score(scorer: &Scorer, candidate: &Candidate, map_distance: f64, upper: &Score) -> Score {
    scorer.score(candidate, map_distance).at_most(upper)
}

/// [`SelectionStrategy::IncrementalBranchAndBound`]: [`select_refining`]
/// with every A* on one search tree from the robot. A probe refutes a
/// candidate when its score at the length of the cheapest path its A* could
/// still find (the open list's smallest `g + h`; before any expansion, the
/// octile distance) falls below the best reward. With lazy marginals, the
/// path bound at the octile distance is tried first, then the exact
/// `R_ub`, before any expansion.
fn incremental_selection(cx: &Context) -> Selection<Evaluated, GridPath> {
    let (search, start, candidates, scorer) = (cx.search, cx.start, cx.candidates, cx.scorer);
    let mut tree = search.tree(start);
    let selection = select_refining(&cx.bounds.keys, |i, best| {
        // A cancelled call's selection is discarded: no more bounds (each a
        // solve on the local factor) for the candidates left.
        if cx.cancel.is_cancelled() {
            return Probe::Unreachable;
        }
        let candidate = &candidates[i];
        let Some(goal) = search.anchor(candidate.position) else { return Probe::Unreachable };
        let d = candidate.euclidean_distance;
        if best.is_some() && cx.path_bound_refutes(i, search.length(start, search.octile(start, &goal), &goal), best) {
            return Probe::Refuted;
        }
        let Some(upper) = cx.exact(i) else { return Probe::Refuted };
        let score_at = |cost: u64| {
            let map_distance = search.length(start, cost, &goal).max(d);
            (map_distance, clamped_score(scorer, candidate, map_distance, &upper))
        };
        // With lazy marginals the exact bound at the octile distance is
        // tried before the probe counts as a search: a refinement is not a
        // reason to run more A* than branch and bound does.
        if cx.bound_scorer.is_some() && refutes(score_at(search.octile(start, &goal)).1.reward, best) {
            return Probe::Refuted;
        }
        // The bound only falls as f grows, so it is re-scored once per cell
        // of growth: the search may run a fraction of a cell longer than it
        // must, never shorter, and scoring (a sum over the cluster) stays
        // off the per-expansion path.
        let mut next_check = 0u64;
        let refute = |f: u64| {
            if best.is_none() || f < next_check {
                return false;
            }
            next_check = f.saturating_add(STEP_STRAIGHT);
            refutes(score_at(f).1.reward, best)
        };
        match search.reach(&mut tree, &goal, refute) {
            Reach::Found(cost) => {
                let (map_distance, score) = score_at(cost);
                let path = GridPath { length: search.length(start, cost, &goal), cost, cells: Vec::new() };
                Probe::Evaluated(Evaluation { reward: score.reward, summary: Evaluated { map_distance, score }, payload: (goal.cell, path) })
            }
            Reach::Unreachable => Probe::Unreachable,
            Reach::Refuted => Probe::Refuted,
        }
    });
    // The tree keeps every settled cell's parent: τ*'s path costs nothing.
    let best = selection.best.map(|(i, (cell, mut path))| {
        path.cells = tree.path(cell);
        (i, path)
    });
    Selection { outcomes: selection.outcomes, best }
}

/// [`SelectionStrategy::DijkstraSweep`]: one Dijkstra sweep from the robot
/// feeding [`select_by_sweep`]. A candidate's bound at sweep radius `r` is
/// its score at `max(d, l)` with `l` the length of a path of grid cost `r`
/// to its goal cell, the shortest any path it has left can be. With lazy
/// marginals that score is the path bound's until the path bound stops
/// refuting it; only then is its `Σ_-` recovered.
fn sweep_selection(cx: &Context) -> Selection<Evaluated, GridPath> {
    let (search, start, candidates, scorer) = (cx.search, cx.start, cx.candidates, cx.scorer);
    let goals: Vec<Option<Anchor>> = candidates.iter().map(|c| search.anchor(c.position)).collect();
    let unreachable: Vec<bool> = goals.iter().map(Option::is_none).collect();
    // Goal cells, sorted, for the lookup per settled cell; a bit mask in
    // front keeps the common case (no goal here) to one load.
    let mut by_cell: Vec<(usize, usize)> =
        goals.iter().enumerate().filter_map(|(i, g)| g.map(|g| (g.cell, i))).collect();
    by_cell.sort_unstable();
    let mut mask = vec![0u64; search.cell_count().div_ceil(64)];
    for &(cell, _) in &by_cell {
        mask[cell / 64] |= 1 << (cell % 64);
    }
    let mut next_radius = 0u64;
    let mut tree = search.tree(start);
    let events = search.sweep(&mut tree).flat_map(|(cell, cost)| {
        // Report the radius once per cell of growth: checking more often
        // would only stop the sweep a fraction of a cell earlier.
        let radius = (cost >= next_radius).then(|| {
            next_radius = cost.saturating_add(STEP_STRAIGHT);
            SweepEvent::Radius(cost)
        });
        let here: &[(usize, usize)] = if mask[cell / 64] & (1 << (cell % 64)) != 0 {
            let lo = by_cell.partition_point(|&(c, _)| c < cell);
            let hi = by_cell.partition_point(|&(c, _)| c <= cell);
            &by_cell[lo..hi]
        } else {
            &[]
        };
        radius.into_iter().chain(here.iter().map(move |&(_, i)| SweepEvent::Reached { candidate: i, cost }))
    });
    let length = |i: usize, cost: u64| {
        // Only candidates with a goal cell are ever reached or bounded.
        let d = candidates[i].euclidean_distance;
        goals[i].as_ref().map_or(d, |goal| search.length(start, cost, goal).max(d))
    };
    let selection = select_by_sweep(
        &cx.bounds.keys,
        &unreachable,
        events,
        |i, r, best| {
            if cx.path_bound_refutes(i, length(i, r), Some(best)) {
                return f64::NEG_INFINITY;
            }
            // A failed refinement stops the sweep; the error is reported.
            cx.exact(i).map_or(f64::NEG_INFINITY, |upper| clamped_score(scorer, &candidates[i], length(i, r), &upper).reward)
        },
        |i, cost, best| {
            let map_distance = length(i, cost);
            if cx.path_bound_refutes(i, map_distance, best) {
                return None;
            }
            let upper = cx.exact(i)?;
            let score = clamped_score(scorer, &candidates[i], map_distance, &upper);
            let path = goals[i].as_ref().map(|g| GridPath { length: search.length(start, cost, g), cost, cells: vec![g.cell] });
            Some(Evaluation { reward: score.reward, summary: Evaluated { map_distance, score }, payload: path })
        },
    );
    // The sweep settled τ*'s cell: its parents give the path for free.
    let best = selection.best.and_then(|(i, path)| {
        let mut path = path?;
        path.cells = tree.path(path.cells[0]);
        Some((i, path))
    });
    Selection { outcomes: selection.outcomes, best }
}

/// Sec. VI-A on a decision already made.
pub fn trigger_decision(
    problem: &PlanningProblem,
    seconds_since_last_loop_closure: f64,
    decision: Decision,
) -> Result<TriggerDecision, PlanError> {
    let threshold = problem.params.trigger_schedule.threshold(seconds_since_last_loop_closure);
    let reduction = decision.target().map(|(_, e)| e.score.reduction);
    let trigger = reduction.is_some_and(|du| trigger::should_trigger(du, threshold));
    Ok(TriggerDecision { trigger, threshold, reduction, decision })
}
