//! One robot exploring a ground-truth map: kinematics with drifting
//! odometry, a narrow depth sensor, a pose-graph SLAM with loop closures
//! and optimization, a frontier explorer on the robot's own (drift-distorted)
//! grid, and the active loop closure strategy that decides when to go back.
//!
//! Frames: the *truth* is the ground-truth map's frame; the robot's
//! *estimate* starts equal to the truth at the start pose and drifts. The
//! robot plans and maps only in its estimate; the world (collisions, what
//! the sensor sees, which places it revisits) is the truth.
//!
//! Time is simulated (fixed steps of `dt`), so a run depends only on the
//! map, the configuration, the strategy and the seed — never on how fast
//! the service answers (that is measured separately, as `service_seconds`).

use super::align::{align_rigid, ate_rmse};
use super::costmap::Costmap;
use super::frontier::Frontiers;
use std::cell::RefCell;
use super::mapping::{GridMapper, map_agreement, sealed_points};
use super::optimize::{Constraint, OptimizeOptions, optimize};
use super::sensor::{DepthSensor, Scan};
use super::closure::{Detector, View};
use super::robot::{ClosureModel, Drift, RobotKind};
use super::world::World;
use alc_core::grid::{OccupancyGrid, Traversability, TraversableGrid};
use alc_core::Point2;
use alc_wire as proto;
use nalgebra::{Isometry2, Matrix3, Vector2};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::VecDeque;
use std::f64::consts::{PI, TAU};

/// When the robot goes back to close a loop.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Strategy {
    /// Frontier exploration only.
    NoAlc,
    /// ALCv1 (the paper's \[5\]): every `period_s` seconds, drive to the
    /// nearest lighthouse and turn 360° there. \[5\]'s period is not in
    /// the paper, so it is swept ([`Strategy::ALCV1_PERIODS`]).
    AlcV1 {
        /// Seconds between visits.
        period_s: u16,
    },
    /// ALCv2 (this paper, Sec. VI-A) with the distance metric: every
    /// `trigger_interval`, ask the service `ShouldTrigger` with the
    /// service's own threshold schedule, falling with the time since the
    /// last active loop closure; when told to, drive its A* path to the
    /// target and turn 360°.
    AlcV2Distance,
    /// ALCv2 with Neighbor D-optimality, as [`Strategy::AlcV2Distance`].
    AlcV2NeighborDOpt,
    /// Our extension of ALCv2 with the distance metric: a constant
    /// threshold from the robot's own drift model, the trip check and the
    /// overdue waiver ([`Threshold::Rule`]).
    AlcV2RuleDistance,
    /// Our extension with Neighbor D-optimality ([`Threshold::Rule`]).
    AlcV2RuleNeighborDOpt,
}

impl Strategy {
    /// ALCv1 at its default period, 60 s.
    pub const ALCV1: Strategy = Strategy::AlcV1 { period_s: 60 };

    /// The ALCv1 periods the sweep runs, s.
    pub const ALCV1_PERIODS: [u16; 3] = [30, 60, 120];

    /// The strategies of the main experiment, in the order of the paper's
    /// Fig. 5 and then our extension.
    pub const MAIN: [Strategy; 5] =
        [Strategy::NoAlc, Strategy::ALCV1, Strategy::AlcV2Distance, Strategy::AlcV2NeighborDOpt, Strategy::AlcV2RuleDistance];

    /// Every strategy with a fixed name (ALCv1 at its default period).
    pub const ALL: [Strategy; 6] = [
        Strategy::NoAlc,
        Strategy::ALCV1,
        Strategy::AlcV2Distance,
        Strategy::AlcV2NeighborDOpt,
        Strategy::AlcV2RuleDistance,
        Strategy::AlcV2RuleNeighborDOpt,
    ];

    /// Short name, as the CLI and the CSV spell it: `alcv1` is ALCv1 at
    /// 60 s, `alcv1-30s` at 30 s.
    pub fn name(self) -> String {
        match self {
            Strategy::NoAlc => "no-alc".into(),
            Strategy::AlcV1 { period_s: 60 } => "alcv1".into(),
            Strategy::AlcV1 { period_s } => format!("alcv1-{period_s}s"),
            Strategy::AlcV2Distance => "alcv2-distance".into(),
            Strategy::AlcV2NeighborDOpt => "alcv2-neighbor".into(),
            Strategy::AlcV2RuleDistance => "alcv2-rule-distance".into(),
            Strategy::AlcV2RuleNeighborDOpt => "alcv2-rule-neighbor".into(),
        }
    }

    /// The strategy named `name` ([`Strategy::name`]; `alcv1-Ns` for any
    /// period of 1..=3600 s).
    pub fn from_name(name: &str) -> Option<Self> {
        if let Some(period) = name.strip_prefix("alcv1-").and_then(|p| p.strip_suffix('s')) {
            return period.parse::<u16>().ok().filter(|p| (1..=3600).contains(p)).map(|period_s| Strategy::AlcV1 { period_s });
        }
        Self::ALL.into_iter().find(|s| s.name() == name)
    }

    /// Whether the strategy asks the service.
    pub fn uses_service(self) -> bool {
        !matches!(self, Strategy::NoAlc | Strategy::AlcV1 { .. })
    }

    /// The metric an ALCv2 strategy asks the service for.
    pub fn metric(self) -> proto::UncertaintyMetric {
        match self {
            Strategy::AlcV2NeighborDOpt | Strategy::AlcV2RuleNeighborDOpt => proto::UncertaintyMetric::NeighborDOpt,
            _ => proto::UncertaintyMetric::Distance,
        }
    }

    /// Whether this is our rule-based extension ([`Threshold::Rule`]).
    pub fn is_rule(self) -> bool {
        matches!(self, Strategy::AlcV2RuleDistance | Strategy::AlcV2RuleNeighborDOpt)
    }
}

/// Everything about the robot, its sensor, its SLAM and its explorer.
/// Lengths in metres, angles in radians, times in simulated seconds.
#[derive(Clone, Debug)]
pub struct SimConfig {
    /// Radius of the round robot.
    pub robot_radius: f64,
    /// Extra distance the robot keeps from obstacles (and from unknown
    /// space) when it plans, m: half a cell of its grid, so that a wall
    /// anywhere inside an occupied cell is at least the radius away.
    pub clearance: f64,
    /// Forward speed.
    pub speed: f64,
    /// Turning rate in place.
    pub turn_rate: f64,
    /// Simulation step, s.
    pub dt: f64,
    /// Which robot and SLAM the world copies ([`crate::robot`]).
    pub robot: RobotKind,
    /// The depth sensor.
    pub sensor: DepthSensor,
    /// A keyframe after this much travel...
    pub keyframe_spacing: f64,
    /// ...or this much turning.
    pub keyframe_turn: f64,
    /// Odometry noise: standard deviation of x, y (m) and heading (rad)
    /// after one metre of travel; variances grow linearly with distance
    /// (a random walk). Turning in place adds heading noise as if each
    /// radian were `turn_noise_metres` of travel. The robot's SLAM weighs
    /// its odometry edges with the same model (a calibrated odometry).
    pub odometry_sigma: [f64; 3],
    /// See `odometry_sigma`: 0.1 m per radian, ours (a differential drive
    /// turning in place slips less per radian than per metre driven).
    pub turn_noise_metres: f64,
    /// When the SLAM accepts a loop closure, and how precise it is: the
    /// world's law, from a real system ([`crate::robot::ClosureModel`]).
    pub closure: ClosureModel,
    /// A target the robot visited without closing a loop is not proposed
    /// again (ALCv2 sends it as an `excluded` area) within this radius
    /// until some loop closes, m.
    pub failed_target_radius: f64,
    /// Our trigger rule's loop-closure assumption (not the world's law,
    /// which the robot does not know): a closure over a position error `e`
    /// succeeds with probability `exp(−e²/c²)`, `c` this many metres.
    pub rule_length_scale: f64,
    /// A 360° rotation makes a lighthouse where the view score is at least
    /// this...
    pub lighthouse_min_score: f64,
    /// ...and the robot drove at least this far since the last one.
    pub lighthouse_spacing: f64,
    /// The robot's grid resolution.
    pub map_resolution: f64,
    /// After an optimization a scan is drawn again in the robot's grid
    /// only when its keyframe moved so far that the end of one of its rays
    /// moves by more than this many cells (see
    /// [`GridMapper::rerender_within`]): half a cell, the grid's own
    /// uncertainty about where a point lies. 0 draws again every scan whose
    /// quantised pose changed, which is exactly a rebuild.
    pub render_tolerance: f64,
    /// A run ends when no frontier is left or when its time budget is over:
    /// this many seconds, or the time [`SimConfig::time_per_area`] gives the
    /// world's reachable free area if that is longer ([`SimConfig::budget`]).
    pub time_budget: f64,
    /// Seconds of exploring per m² of reachable free area (default 6; the
    /// budget divides it by `1 − going_back_share`, 9 s/m² in all). The
    /// slowest of the 240 runs of the README's experiment on the six
    /// smaller maps finished in 8.1 s/m², going back included.
    pub time_per_area: f64,
    /// The strategies may spend at most this fraction of the time so far
    /// going back (driving to an active loop closure target and turning
    /// there); while over it, ALCv1 skips its visits and ALCv2 does not ask.
    /// Bounds the cost of a strategy that would go back again and again.
    pub going_back_share: f64,
    /// The trigger rule's acceptance level: ALCv2 goes back once a loop
    /// closure over the odometry it would remove is expected to be accepted
    /// with this probability or less ([`SimConfig::drift_horizon`]).
    pub rule_acceptance: f64,
    /// ALCv2 asks `ShouldTrigger` this often.
    pub trigger_interval: f64,
    /// Under [`Threshold::Rule`], ALCv2-distance goes back only when the
    /// target's `ΔU` (Eq. 8, metres of odometry) is at least this many
    /// times the travel to it, `l_M`: 2, the drive there and back, so a
    /// trip must remove more odometry than it drives. 0 turns the check
    /// off. The check is waived once the robot has driven
    /// [`SimConfig::overdue_horizon`] since its last loop closure.
    /// Neighbor D-optimality's `ΔU` already falls with the trip (its
    /// closure noise grows with travel) and is not checked: measured with
    /// the same check (its gain of `2 l_M` of drift, [`SimConfig::rule_gain`])
    /// it went back 2–14.5 times per run and its median ATE on the depot's
    /// SLAM-style variant rose from 0.11 m to 0.98 m.
    pub trip_cost_factor: f64,
    /// The acceptance level past which a loop closure is overdue (0.5: a
    /// loop over that much odometry is as likely to fail as to close); see
    /// [`SimConfig::trip_cost_factor`].
    pub overdue_acceptance: f64,
    /// The paper's ALCv2's trigger threshold θ(t) (Sec. VI-A) with the
    /// distance metric, in metres of ΔU: by default the service's own
    /// schedule ([`Threshold::Service`]). The rule strategies always use
    /// [`Threshold::Rule`].
    pub threshold_distance: Threshold,
    /// The same with Neighbor D-optimality, in the service's default scale
    /// (nats per degree of freedom).
    pub threshold_neighbor: Threshold,
    /// The explorer replans after driving this far toward a frontier.
    pub replan_distance: f64,
    /// Frontiers shorter than this are not explored, m (as explore_lite's
    /// `min_frontier_size`): 8-connected groups of frontier cells with
    /// fewer than this over the grid resolution cells.
    pub min_frontier_size: f64,
}

impl SimConfig {
    /// The configuration of `robot` ([`RobotKind`]: its sensor, keyframe
    /// spacing and loop-closure gating) at drift level `drift`; everything
    /// else as [`SimConfig::default`].
    pub fn for_robot(robot: RobotKind, drift: Drift) -> Self {
        let (keyframe_spacing, keyframe_turn) = robot.keyframe_spacing();
        Self {
            robot,
            sensor: robot.sensor(),
            keyframe_spacing,
            keyframe_turn,
            odometry_sigma: drift.sigma(),
            closure: robot.closure(),
            ..Self::default()
        }
    }

    /// The radius the robot plans with: `robot_radius + clearance`, m.
    pub fn planning_radius(&self) -> f64 {
        self.robot_radius + self.clearance
    }

    /// The time budget of a run in `world`, s: `max(time_budget,
    /// time_per_area × reachable free area / (1 − going_back_share))`: the
    /// time to explore the area at the slowest rate measured, plus the
    /// share of the run a strategy may spend going back, the same for every
    /// strategy.
    pub fn budget(&self, world: &World) -> f64 {
        let exploring = 1.0 - self.going_back_share.clamp(0.0, 0.9);
        self.time_budget.max(self.time_per_area * world.reachable_area() / exploring)
    }

    /// The drift horizon `D*`, m: the odometry distance after which the
    /// robot's own drift model makes a loop closure with an old place
    /// accepted with probability [`SimConfig::rule_acceptance`] (0.99) or
    /// less under its own loop-closure model.
    ///
    /// After `D` metres of odometry the position error relative to where
    /// the robot was is Gaussian with variance `σ_x² D` along the way and
    /// `σ_y² D + σ_h² D³/3` across it (the heading random walk, integrated;
    /// [`SimConfig::drift_covariance`]). The loop-closure model accepts
    /// with probability `exp(−|e|²/c_l²)` (`closure_length_scale`), whose
    /// mean over that Gaussian is `1/√((1 + 2σ_∥²/c_l²)(1 + 2σ_⊥²/c_l²))`.
    /// `D*` is where that mean is `rule_acceptance`, found by bisection.
    /// With the defaults (0.02 m and 0.04 rad per √m, `c_l` = 1 m, 0.99):
    /// 2.48 m.
    pub fn drift_horizon(&self) -> f64 {
        self.horizon_at(self.rule_acceptance)
    }

    /// The horizon at [`SimConfig::overdue_acceptance`] (default 0.5:
    /// 14.03 m), past which ALCv2-distance takes any trip the service
    /// proposes.
    pub fn overdue_horizon(&self) -> f64 {
        self.horizon_at(self.overdue_acceptance)
    }

    /// The odometry length, m, after which a loop closure with where the
    /// robot was is accepted with mean probability `level` or less (see
    /// [`SimConfig::drift_horizon`]).
    pub fn horizon_at(&self, level: f64) -> f64 {
        let c2 = self.rule_length_scale * self.rule_length_scale;
        let mean_acceptance = |d: f64| {
            let cov = self.drift_covariance(d);
            1.0 / ((1.0 + 2.0 * cov[(0, 0)] / c2) * (1.0 + 2.0 * cov[(1, 1)] / c2)).sqrt()
        };
        let (mut lo, mut hi) = (0.0, 1.0);
        while mean_acceptance(hi) > level && hi < 1e6 {
            hi *= 2.0;
        }
        for _ in 0..100 {
            let mid = 0.5 * (lo + hi);
            if mean_acceptance(mid) > level { lo = mid } else { hi = mid }
        }
        0.5 * (lo + hi)
    }

    /// Covariance of the relative pose `(x, y, θ)` after `d` metres of
    /// straight odometry (the robot's drift model, `odometry_sigma`): the
    /// random walk `σ_x² d`, `σ_h² d` plus the lateral error the heading
    /// walk integrates, `σ_y² d + σ_h² d³/3`, correlated with the heading
    /// by `σ_h² d²/2`.
    pub fn drift_covariance(&self, d: f64) -> Matrix3<f64> {
        let [sx, sy, sh] = self.odometry_sigma;
        let (vx, vy, vh) = (sx * sx, sy * sy, sh * sh);
        Matrix3::new(vx * d, 0.0, 0.0, 0.0, vy * d + vh * d.powi(3) / 3.0, vh * d * d / 2.0, 0.0, vh * d * d / 2.0, vh * d)
    }

    /// The robot's own loop-closure noise and its growth with travel, as the
    /// service's `closure_noise` (Neighbor D-optimality's `Σ_l`): the
    /// translation and rotation variances of `closure`'s sigma, and the
    /// odometry's variance per metre (`odometry_sigma`).
    pub fn closure_noise(&self) -> proto::ClosureNoise {
        let [cx, cy, ch] = self.closure.sigma();
        let [sx, sy, sh] = self.odometry_sigma;
        proto::ClosureNoise {
            translation_variance: Some(cx.max(cy).powi(2)),
            rotation_variance: Some(ch * ch),
            translation_variance_per_metre: Some(sx.max(sy).powi(2)),
            rotation_variance_per_metre: Some(sh * sh),
        }
    }

    /// The threshold the rule gives for `metric` (see [`Threshold::Rule`]):
    /// `D*` for the distance metric; for Neighbor D-optimality the `ΔU` of
    /// a loop closing `D*` of odometry, `ln det(I + Σ_l⁻¹ Σ(D*)) / 3` with
    /// `Σ(D*)` the drift covariance and `Σ_l` the closure noise at zero
    /// travel. Defaults: 2.48 m and 1.99 nats per degree of freedom.
    pub fn rule_threshold(&self, metric: proto::UncertaintyMetric) -> f64 {
        self.rule_gain(metric, self.drift_horizon())
    }

    /// The `ΔU` for `metric` of a loop closure that removes `odometry`
    /// metres of straight drift: `odometry` itself for the distance metric
    /// (Eq. 8's unit); for Neighbor D-optimality `ln det(I + Σ_l⁻¹ Σ(d)) /
    /// 3` (Eq. 6 in nats per degree of freedom) with `Σ(d)` the drift
    /// covariance and `Σ_l` the closure noise at zero travel.
    pub fn rule_gain(&self, metric: proto::UncertaintyMetric, odometry: f64) -> f64 {
        let horizon = odometry.max(0.0);
        match metric {
            proto::UncertaintyMetric::NeighborDOpt => {
                let noise = self.closure_noise();
                let (t, r) = (noise.translation_variance.unwrap_or(0.0), noise.rotation_variance.unwrap_or(0.0));
                let inverse = Matrix3::from_diagonal(&nalgebra::Vector3::new(1.0 / t, 1.0 / t, 1.0 / r));
                (Matrix3::identity() + inverse * self.drift_covariance(horizon)).determinant().ln() / 3.0
            }
            _ => horizon,
        }
    }
}

/// How ALCv2 sets its trigger threshold θ(t) (Sec. VI-A).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Threshold {
    /// The same rule on every map, from what the robot knows about itself
    /// (the default): a constant `θ` = the gain of closing a loop over the
    /// drift horizon `D*` ([`SimConfig::rule_threshold`]), and the robot's
    /// own loop-closure noise sent as `closure_noise`. ALCv2 does not ask
    /// while it has driven less than `D*` since the last accepted loop
    /// closure. With the distance metric it goes back only when the target's
    /// `ΔU` is at least the odometry of the trip there and back
    /// ([`SimConfig::trip_cost_factor`]), or when a loop closure is overdue
    /// ([`SimConfig::overdue_horizon`]).
    Rule,
    /// The service's default schedule for the metric.
    Service,
    /// An exponential schedule `(initial, floor, time constant s)`.
    Schedule(f64, f64, f64),
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            robot_radius: 0.2,
            clearance: 0.05,
            speed: 0.5,
            turn_rate: 0.8,
            dt: 0.1,
            robot: RobotKind::Visual,
            sensor: RobotKind::Visual.sensor(),
            keyframe_spacing: RobotKind::Visual.keyframe_spacing().0,
            keyframe_turn: RobotKind::Visual.keyframe_spacing().1,
            odometry_sigma: Drift::INTEL_LAB.sigma(),
            turn_noise_metres: 0.1,
            closure: RobotKind::Visual.closure(),
            failed_target_radius: 2.0,
            rule_length_scale: 1.0,
            lighthouse_min_score: 0.5,
            lighthouse_spacing: 8.0,
            map_resolution: 0.1,
            render_tolerance: 0.5,
            time_budget: 900.0,
            time_per_area: 6.0,
            going_back_share: 1.0 / 3.0,
            rule_acceptance: 0.99,
            trigger_interval: 5.0,
            trip_cost_factor: 2.0,
            overdue_acceptance: 0.5,
            threshold_distance: Threshold::Service,
            threshold_neighbor: Threshold::Service,
            replan_distance: 2.0,
            min_frontier_size: 0.5,
        }
    }
}

/// After how many of its own attempts the learning robot refits `P_LC`
/// ([`Learning::every`]'s default): the cross-validation that chooses the
/// recalibrated model needs ten attempts
/// ([`alc_core::calibration::MIN_CROSS_VALIDATION`]).
pub const REFIT_EVERY: usize = 10;

/// The `P_LC` parameters a robot sends: the fit of
/// [`alc_core::calibration::calibrate`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LearnedModel {
    /// `c_v`.
    pub view_score_gain: f64,
    /// `c_l`, metres.
    pub length_scale: f64,
    /// The recalibration, when the calibration chose it.
    pub recalibration: Option<alc_core::probability::Recalibration>,
}

impl LearnedModel {
    /// The service's defaults (`c_v` = 2, `c_l` = 30 m, Eq. 9 as is).
    pub fn defaults() -> Self {
        let d = alc_core::PlannerParams::default();
        Self { view_score_gain: d.view_score_gain, length_scale: d.loop_closure_length_scale, recalibration: None }
    }

    /// The model's `P_LC` for an attempt's members (Eq. 9, recalibrated).
    pub fn probability(&self, members: &[(f64, f64)]) -> f64 {
        let p = alc_core::calibration::attempt_probability(members, self.view_score_gain, self.length_scale).0;
        self.recalibration.map_or(p, |r| r.apply(p))
    }
}

/// How a robot learns `P_LC` from its own attempts (the paper's future
/// work, Sec. VIII): it starts from a fit of `pool` when that holds at
/// least `every` attempts, else from `start` (the service's defaults when
/// unset), and after every `every` attempts of its own refits on `pool`
/// and its attempts so far, with the prior centred on the service's
/// defaults; it sends the fit in every later request.
#[derive(Clone, Debug, Default)]
pub struct Learning {
    /// Refit after every this many attempts of the run; 0: never (the
    /// robot keeps `start`).
    pub every: usize,
    /// Attempts that robots of the same kind logged before this run
    /// (a fleet's pooled log), oldest first.
    pub pool: Vec<alc_core::calibration::Attempt>,
    /// The model to start from, fitted on `pool`; none: the defaults.
    pub start: Option<LearnedModel>,
    /// Replays of each trip from its start with independent noise, to
    /// estimate the world's probability that it closes a loop
    /// ([`AttemptRecord::replays_closed`]); 0: none.
    pub truth_replays: usize,
}

/// What the robot knew and the world did on one attempt.
#[derive(Clone, Debug, PartialEq)]
pub struct AttemptRecord {
    /// `P_LC` of the attempt under the service's defaults.
    pub predicted_defaults: f64,
    /// Under the model the robot sent ([`LearnedModel::probability`]).
    pub predicted: f64,
    /// What the service answered for the target
    /// (`Candidate.loop_closure_probability`).
    pub service_predicted: f64,
    /// Attempts the model in use was fitted on (0 for the defaults).
    pub fitted_on: usize,
    /// Of [`Learning::truth_replays`] replays of the trip, how many closed a
    /// loop.
    pub replays_closed: usize,
    /// Replays run.
    pub replays: usize,
}

/// A planner for replays: a trip never asks the service, so a call is a
/// bug.
struct NoPlanner;

impl Planner for NoPlanner {
    fn should_trigger(&mut self, _: proto::ShouldTriggerRequest) -> Result<proto::ShouldTriggerResponse, String> {
        Err("a replayed trip asked the service".to_string())
    }
}

/// What the simulator asks the service. [`GrpcPlanner`](super::GrpcPlanner)
/// calls a server over gRPC; tests may call the service in process.
pub trait Planner {
    /// `ShouldTrigger`.
    fn should_trigger(&mut self, request: proto::ShouldTriggerRequest) -> Result<proto::ShouldTriggerResponse, String>;

    /// What the last call cost, when the planner measures it
    /// ([`SessionPlanner`](super::SessionPlanner) does).
    fn last_traffic(&self) -> Option<super::CallTraffic> {
        None
    }

    /// A new run starts: a new robot, whose state the server has never
    /// seen.
    fn new_robot(&mut self) {}
}

/// A keyframe of the robot's SLAM.
#[derive(Clone, Debug)]
pub struct Keyframe {
    /// Estimated pose (updated by optimization).
    pub estimate: Isometry2<f64>,
    /// True pose.
    pub truth: Isometry2<f64>,
    /// The scan taken there.
    pub scan: Scan,
    /// View score of the scan, [0, 1].
    pub view_score: f64,
    /// Ids of the visual features in view (sorted, distinct).
    pub features: Vec<u32>,
    /// The scan's hit points, sensor frame.
    pub hits: Vec<Point2>,
    /// Where the scan is drawn in the robot's grid: the estimate as it was
    /// when the scan was last drawn ([`SimConfig::render_tolerance`]).
    pub drawn: Isometry2<f64>,
}

impl Keyframe {
    /// What the loop-closure detector sees of this keyframe.
    fn view(&self) -> View<'_> {
        View { estimate: &self.estimate, truth: &self.truth, features: &self.features, hits: &self.hits }
    }
}

/// What a run measured.
#[derive(Clone, Debug)]
pub struct RunResult {
    /// The strategy.
    pub strategy: Strategy,
    /// The seed.
    pub seed: u64,
    /// Known area of the robot's final grid, m².
    pub explored_area: f64,
    /// Fraction of the world's reachable free area the sensor saw from the
    /// true poses ([`World::coverage`]), in `[0, 1]`.
    pub coverage: f64,
    /// The world's reachable free area, m².
    pub reachable_area: f64,
    /// Simulated time until the coverage first reached 90 %, s (`None` if
    /// it never did).
    pub time_to_90: Option<f64>,
    /// Simulated time until no frontier was left or the budget ran out, s.
    pub duration: f64,
    /// Whether exploration finished (no frontier left) within the budget.
    pub finished: bool,
    /// Absolute trajectory error: RMSE of keyframe positions after rigid
    /// alignment to the truth, m.
    pub ate: f64,
    /// Fraction of known cells of the final grid (aligned) that agree with
    /// the true map.
    pub map_agreement: f64,
    /// Places where the final grid seals a passage the robot drove through.
    pub sealed_passages: usize,
    /// Where they are: a point per sealed passage (estimate's frame).
    pub sealed_points: Vec<Point2>,
    /// Active loop closures started (ALCv1 visits, ALCv2 triggers).
    pub triggers: usize,
    /// Simulated time spent going back (driving to active loop closure
    /// targets and turning there), s.
    pub going_back_seconds: f64,
    /// Loop closures the SLAM accepted.
    pub loop_closures: usize,
    /// Simulated time the strategy spent held by the going-back cap
    /// ([`SimConfig::going_back_share`]): exploring while its share of time
    /// going back was over the cap, so that it could not go back, s.
    pub time_at_cap: f64,
    /// Checks the cap refused: times the strategy was due to decide (ALCv1's
    /// period, ALCv2's trigger interval) while held by the cap.
    pub refused_at_cap: usize,
    /// True distance driven, m.
    pub distance: f64,
    /// Wall time of each call to the service, s.
    pub service_latencies: Vec<f64>,
    /// What each call to the service cost, when the planner measured it.
    pub traffic: Vec<super::CallTraffic>,
    /// Each `ShouldTrigger` answer, in order, with the wall times of its
    /// statistics zeroed: what the robot was told, to compare runs.
    pub answers: Vec<proto::ShouldTriggerResponse>,
    /// The active loop-closure attempts to the service's targets (ALCv2's
    /// trips), as an attempt log has them
    /// ([`alc_core::calibration::Attempt`]): per member keyframe of the
    /// target its view score and `l_-` when the robot set off, and whether
    /// a loop closed before the robot finished its turn there.
    pub attempts: Vec<alc_core::calibration::Attempt>,
    /// For each of `attempts`: the predictions and the replays.
    pub attempt_records: Vec<AttemptRecord>,
    /// The model the robot sent at the end, if it learned one.
    pub learned: Option<LearnedModel>,
    /// Keyframes at the end.
    pub keyframes: usize,
    /// Estimated keyframe positions (the estimate's frame).
    pub estimated_path: Vec<Point2>,
    /// True keyframe positions.
    pub true_path: Vec<Point2>,
    /// Estimated positions where an active loop closure started, in the
    /// final estimate (each moves with the keyframe before it, as the
    /// trajectory does).
    pub trigger_points: Vec<Point2>,
    /// The robot's final grid.
    pub final_grid: OccupancyGrid,
    /// The rigid transform from the estimate's frame to the truth's.
    pub to_truth: Isometry2<f64>,
}

impl RunResult {
    /// Wall time spent waiting for the service, s.
    pub fn service_seconds(&self) -> f64 {
        self.service_latencies.iter().fold(0.0, |a, b| a + b)
    }

    /// Exploration speed as in Fig. 5: explored area over duration, m²/min.
    pub fn speed(&self) -> f64 {
        if self.duration > 0.0 { self.explored_area / self.duration * 60.0 } else { 0.0 }
    }

    /// Coverage speed: 90 % of the reachable free area over the time it
    /// took to see it, m²/min; 0 when the run never got there. Unlike
    /// [`RunResult::speed`] it does not count the time a finished
    /// exploration spends on the last scraps of frontier, so it compares
    /// strategies on maps that all of them explore completely.
    pub fn coverage_speed(&self) -> f64 {
        match self.time_to_90 {
            Some(t) if t > 0.0 => 0.9 * self.reachable_area / t * 60.0,
            _ => 0.0,
        }
    }
}

/// Why a run could not start.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum SimError {
    /// The map cannot be a world (no room for the robot, bad options).
    #[error(transparent)]
    World(#[from] super::world::WorldError),
    /// A configuration value is out of range.
    #[error("simulation config: {0}")]
    Config(String),
    /// The service failed.
    #[error("service: {0}")]
    Service(String),
}

/// Gaussian sample by Box–Muller (no `rand_distr` dependency).
fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    let u: f64 = rng.random::<f64>().max(f64::MIN_POSITIVE);
    let v: f64 = rng.random();
    (-2.0 * u.ln()).sqrt() * (TAU * v).cos()
}

fn wrap(a: f64) -> f64 {
    let mut a = a % TAU;
    if a > PI {
        a -= TAU;
    } else if a <= -PI {
        a += TAU;
    }
    a
}

fn point(p: &Isometry2<f64>) -> Point2 {
    Point2::new(p.translation.x, p.translation.y)
}

/// The robot's geometry at `resolution`: an empty grid over the truth's
/// extent and a margin around it ([`FRAME_MARGIN`]), for the robot's own
/// map.
fn robot_frame(truth: &OccupancyGrid, resolution: f64) -> OccupancyGrid {
    let (w, h) = (truth.width as f64 * truth.resolution, truth.height as f64 * truth.resolution);
    let margin = (FRAME_MARGIN * w.max(h)).max(MIN_FRAME_MARGIN);
    let width = (((w + 2.0 * margin) / resolution).ceil() as usize).max(1);
    let height = (((h + 2.0 * margin) / resolution).ceil() as usize).max(1);
    let (c, s) = (truth.origin_yaw.cos(), truth.origin_yaw.sin());
    OccupancyGrid {
        resolution,
        origin_x: truth.origin_x - margin * (c - s),
        origin_y: truth.origin_y - margin * (s + c),
        origin_yaw: truth.origin_yaw,
        width,
        height,
        cells: vec![alc_core::grid::UNKNOWN; width * height],
    }
}

/// Marks occupied (100) the cell of each point of `points` and every cell
/// whose centre is within `radius` of it.
fn mark_disks(grid: &mut OccupancyGrid, points: &[Point2], radius: f64) {
    for c in disk_cells(grid, points, radius) {
        grid.cells[c] = 100;
    }
}

/// The cells [`mark_disks`] marks (some more than once).
fn disk_cells(grid: &OccupancyGrid, points: &[Point2], radius: f64) -> Vec<usize> {
    let mut cells = Vec::new();
    let r = (radius / grid.resolution).ceil() as i64 + 1;
    for p in points {
        let (gx, gy) = grid.to_grid(*p);
        let (ci, cj) = (gx.floor() as i64, gy.floor() as i64);
        for dj in -r..=r {
            for di in -r..=r {
                let (i, j) = (ci + di, cj + dj);
                if i < 0 || j < 0 || i as usize >= grid.width || j as usize >= grid.height {
                    continue;
                }
                let c = j as usize * grid.width + i as usize;
                if (di == 0 && dj == 0) || (grid.cell_centre(c) - p).norm() <= radius {
                    cells.push(c);
                }
            }
        }
    }
    cells
}

/// The robot's grid reaches this fraction of the truth's longer side
/// beyond the truth on every side (and at least [`MIN_FRAME_MARGIN`]): a
/// drifted estimate puts walls outside the truth's extent (the depot's sit
/// on its image edge), and what falls outside the grid is never mapped.
const FRAME_MARGIN: f64 = 0.2;

/// At least this margin, m.
const MIN_FRAME_MARGIN: f64 = 2.0;

/// The path of a breadth-first search on a traversable grid, 8-connected,
/// from `start` to the first cell where `goal` holds, as cell indices.
/// Unit cost per step, so diagonal moves are not penalised; the paths are
/// for driving, where that barely matters.
///
/// Cells where `escape` holds are passable too: the few cells around the
/// start that only inflation blocks, so that a robot standing within its
/// clearance of a wall (or of where it bumped) can leave.
fn bfs(
    grid: &TraversableGrid,
    width: usize,
    height: usize,
    start: usize,
    goal: &impl Fn(usize) -> bool,
    escape: &impl Fn(i64, i64) -> bool,
) -> Option<Vec<usize>> {
    let passable = |i: i64, j: i64| grid.is_free(i, j) || escape(i, j);
    let mut parent = vec![usize::MAX; width * height];
    let mut queue = VecDeque::new();
    parent[start] = start;
    queue.push_back(start);
    while let Some(c) = queue.pop_front() {
        if goal(c) && c != start {
            let mut path = vec![c];
            let mut k = c;
            while parent[k] != k {
                k = parent[k];
                path.push(k);
            }
            path.reverse();
            return Some(path);
        }
        let (i, j) = ((c % width) as i64, (c / width) as i64);
        for (di, dj) in [(1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1)] {
            let (ni, nj) = (i + di, j + dj);
            if !passable(ni, nj) {
                continue;
            }
            // No corner cutting past a blocked cell.
            if di != 0 && dj != 0 && (!passable(i + di, j) || !passable(i, j + dj)) {
                continue;
            }
            let n = nj as usize * width + ni as usize;
            if parent[n] == usize::MAX {
                parent[n] = c;
                queue.push_back(n);
            }
        }
    }
    None
}

/// The cells of `grid` within `cells` cells of point `p` in x and in y
/// (explore_lite's `goalOnBlacklist` tolerance).
fn cells_near(grid: &OccupancyGrid, p: Point2, cells: usize) -> impl Iterator<Item = usize> + '_ {
    let tolerance = cells as f64 * grid.resolution;
    let (gx, gy) = grid.to_grid(p);
    let r = cells as i64 + 1;
    let (ci, cj) = (gx.floor() as i64, gy.floor() as i64);
    (-r..=r).flat_map(move |dj| (-r..=r).map(move |di| (ci + di, cj + dj))).filter_map(move |(i, j)| {
        if i < 0 || j < 0 || i as usize >= grid.width || j as usize >= grid.height {
            return None;
        }
        let c = j as usize * grid.width + i as usize;
        within_cells(grid, c, p, tolerance).then_some(c)
    })
}

/// Whether the centre of cell `c` of `grid` is within `tolerance` metres
/// of `p` in x and in y.
fn within_cells(grid: &OccupancyGrid, c: usize, p: Point2, tolerance: f64) -> bool {
    let d = grid.cell_centre(c) - p;
    d.x.abs() <= tolerance && d.y.abs() <= tolerance
}

/// Longest straight segment of a smoothed path, m.
const MAX_SEGMENT: f64 = 2.0;

/// Bumps without [`BUMP_PROGRESS`] metres of driving before a goal is
/// given up.
const MAX_BUMPS_HERE: usize = 3;

/// How far the robot backs up after a bump before it replans, m.
const BACK_UP: f64 = 0.15;

/// A goal within this many grid cells (in x and in y) of a goal given up
/// is not chosen: explore_lite's tolerance (`goalOnBlacklist`, 5 costmap
/// cells).
const BLACKLIST_CELLS: usize = 5;

/// The robot keeps its exploration goal while a goal cell lies within this
/// many cells of it (in x and in y), as Yamauchi's frontier explorer
/// drives to the frontier it chose until it gets there or gives it up
/// (Yamauchi, "A frontier-based approach for autonomous exploration",
/// CIRA 1997, Sec. 3): the same tolerance as the blacklist's.
const GOAL_KEPT_CELLS: usize = BLACKLIST_CELLS;

/// How far from the robot a frontier it arrived at is looked for, m.
const LOOK_RADIUS: f64 = 1.5;

/// Metres of driving after a look before the robot looks again.
const LOOK_PROGRESS: f64 = 0.3;

/// Metres of driving that count as progress after a bump.
const BUMP_PROGRESS: f64 = 0.5;

/// The cells of `path` (cell indices of `grid`, from a grid search) that a
/// robot following straight lines between them needs: from each kept cell,
/// the farthest later cell (at most `max_segment` metres away) whose
/// straight segment from the kept one crosses only cells free in `free`
/// (every cell the segment passes through, both cells beside a corner it
/// passes exactly through). The first and last cells are kept. A grid
/// search's staircase becomes a few straight legs, so the robot turns at
/// corners instead of at every cell. Cost: O(path × segment cells).
fn pull_string(grid: &OccupancyGrid, free: &TraversableGrid, path: &[usize], max_segment: f64) -> Vec<usize> {
    let Some(&first) = path.first() else { return Vec::new() };
    let clear = |a: usize, b: usize| {
        let (ai, aj) = ((a % grid.width) as f64 + 0.5, (a / grid.width) as f64 + 0.5);
        let (bi, bj) = ((b % grid.width) as f64 + 0.5, (b / grid.width) as f64 + 0.5);
        let (ex, ey) = (bi - ai, bj - aj);
        let len = ex.hypot(ey);
        if len == 0.0 {
            return true;
        }
        matches!(
            alc_core::grid::traverse(grid.width, grid.height, (ai, aj), (ex / len, ey / len), len, |c| {
                if free.is_blocked(c.index) { std::ops::ControlFlow::Break(()) } else { std::ops::ControlFlow::Continue(()) }
            }),
            alc_core::grid::Traversal::Reached
        )
    };
    let max_cells = max_segment / grid.resolution;
    let mut out = vec![first];
    let mut k = 0;
    while k + 1 < path.len() {
        let from = path[k];
        let (fi, fj) = ((from % grid.width) as f64, (from / grid.width) as f64);
        let mut next = k + 1;
        for (m, &c) in path.iter().enumerate().skip(k + 2) {
            let (ci, cj) = ((c % grid.width) as f64, (c / grid.width) as f64);
            if (ci - fi).hypot(cj - fj) > max_cells {
                break;
            }
            if clear(from, c) {
                next = m;
            }
        }
        out.push(path[next]);
        k = next;
    }
    out
}

/// What the robot is doing.
#[derive(Clone, Debug)]
enum Mode {
    /// Driving toward a frontier along `path` (estimate frame).
    Explore { path: Vec<Point2>, driven: f64 },
    /// Driving to an active loop closure target, then turning 360°.
    GoBack { path: Vec<Point2> },
    /// Turning in place; `lighthouse` collects the keyframes of a
    /// lighthouse rotation.
    Rotate { remaining: f64, lighthouse: Option<Vec<usize>> },
    /// Backing up straight after a bump, `remaining` metres, then replanning.
    Back { remaining: f64 },
}

/// The simulation of one robot.
#[derive(Clone)]
pub struct Simulation<'a> {
    config: SimConfig,
    world: &'a World,
    /// The world's grid (solid, cleaned truth).
    truth: &'a OccupancyGrid,
    /// Cells of the truth some ray of a keyframe's scan crossed, from the
    /// true pose (for coverage).
    seen: Vec<bool>,
    /// Reachable free cells of the world marked in `seen`.
    covered: usize,
    /// When `covered` first reached 90 % of the reachable free cells, s.
    time_to_90: Option<f64>,
    strategy: Strategy,
    seed: u64,
    rng: ChaCha8Rng,
    /// True and estimated robot pose.
    true_pose: Isometry2<f64>,
    est_pose: Isometry2<f64>,
    keyframes: Vec<Keyframe>,
    constraints: Vec<Constraint>,
    /// Which constraints are loop closures (the rest are odometry).
    closure_edges: Vec<bool>,
    lighthouses: Vec<Vec<usize>>,
    mapper: GridMapper,
    /// The robot's grid as last built from the mapper.
    grid: OccupancyGrid,
    mode: Mode,
    time: f64,
    since_keyframe: (f64, f64),
    since_lighthouse: f64,
    /// The SLAM's loop-closure detector.
    detector: Detector,
    last_closure_time: f64,
    /// Odometry driven since the last loop closure the SLAM accepted, m.
    since_closure: f64,
    last_trigger_check: f64,
    last_alc: f64,
    /// When the robot last finished driving to an active loop closure
    /// target (it then turns 360° there).
    last_alc_done: f64,
    /// The target keyframe of the active loop closure under way, with the
    /// loop closure count when it began.
    alc_target: Option<(Point2, usize)>,
    /// The attempt of the trip under way to a service target: its members
    /// (view score, `l_-`), and the loop closures before it.
    pending_attempt: Option<(Vec<(f64, f64)>, usize, AttemptRecord)>,
    attempts: Vec<alc_core::calibration::Attempt>,
    records: Vec<AttemptRecord>,
    learning: Learning,
    /// The `P_LC` model the robot sends; none: the service's defaults.
    model: Option<LearnedModel>,
    /// Attempts `model` was fitted on.
    fitted_on: usize,
    /// Where targets were visited without closing a loop (drift put the
    /// robot out of sight of the place): targets within
    /// `closure_range` of one are not tried again until some loop closes,
    /// and the service is asked to propose none there (`excluded`).
    failed_targets: Vec<Point2>,
    distance: f64,
    /// Simulated time spent going back (driving to active loop closure
    /// targets and turning there), s.
    going_back_time: f64,
    triggers: usize,
    /// See [`RunResult::time_at_cap`].
    time_at_cap: f64,
    /// See [`RunResult::refused_at_cap`].
    refused_at_cap: usize,
    /// Where each active loop closure started, relative to the keyframe
    /// before it (so it moves with the graph).
    trigger_points: Vec<(usize, Point2)>,
    service_latencies: Vec<f64>,
    traffic: Vec<super::CallTraffic>,
    answers: Vec<proto::ShouldTriggerResponse>,
    /// Frontier cells (robot grid) given up on: reached but still frontier,
    /// or unreachable in the truth.
    abandoned: Vec<bool>,
    /// The frontier cells of `grid` (with `abandoned`), kept up to date
    /// from the cells that change.
    frontiers: Frontiers,
    /// The planning grid (unknown space and bumps solid) and its inflation
    /// by the planning radius, kept across plans.
    costmap: RefCell<Costmap>,
    /// The robot's grid with unknown space free, inflated by the robot's
    /// radius ([`Costmap::clearance`]): frontiers are reached through its
    /// free cells.
    clearance: Costmap,
    /// Goals given up, each in the frame of the keyframe the robot was last
    /// at when it gave up: no goal is chosen within [`BLACKLIST_CELLS`] of
    /// one (explore_lite's `frontier_blacklist_`).
    blacklist: Vec<(usize, Point2)>,
    /// The exploration goal the robot drives to, in the frame of the
    /// keyframe it was last at when it chose it ([`GOAL_KEPT_CELLS`]).
    goal: Option<(usize, Point2)>,
    /// Where the robot bumped into something its grid did not show, as a
    /// point in the frame of the keyframe it was last at (so it moves with
    /// that keyframe when the graph is optimized, as the scans do). The
    /// planner treats each as an occupied cell, as a costmap's bumper layer
    /// does.
    bumps: Vec<(usize, Point2)>,
    /// Bumps since the robot last drove [`BUMP_PROGRESS`] metres: after
    /// [`MAX_BUMPS_HERE`] the goal is given up.
    bumps_here: usize,
    since_bump: f64,
    /// Metres driven since the robot last turned to look at a frontier it
    /// had arrived at ([`Simulation::look_at_frontier`]).
    since_look: f64,
    stuck: usize,
    finished: bool,
}

impl std::fmt::Debug for Simulation<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Simulation").finish_non_exhaustive()
    }
}

impl<'a> Simulation<'a> {
    /// Places the robot at a seeded cell of `world`'s region (its largest
    /// free area). The world must be made for the configured robot radius.
    pub fn new(world: &'a World, config: SimConfig, strategy: Strategy, seed: u64) -> Result<Self, SimError> {
        let truth = &world.grid;
        if world.robot_radius != config.planning_radius() {
            return Err(SimError::Config(format!(
                "the world was made for a planning radius of {} m, the configuration's is {} m",
                world.robot_radius,
                config.planning_radius()
            )));
        }
        for (name, v) in [
            ("robot_radius", config.robot_radius),
            ("speed", config.speed),
            ("turn_rate", config.turn_rate),
            ("dt", config.dt),
            ("keyframe_spacing", config.keyframe_spacing),
            ("keyframe_turn", config.keyframe_turn),
            ("map_resolution", config.map_resolution),
            ("time_budget", config.time_budget),
            ("trigger_interval", config.trigger_interval),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(SimError::Config(format!("{name} must be > 0, got {v}")));
            }
        }
        if !(config.render_tolerance.is_finite() && config.render_tolerance >= 0.0) {
            return Err(SimError::Config(format!("render_tolerance must be >= 0, got {}", config.render_tolerance)));
        }
        if !(config.trip_cost_factor.is_finite() && config.trip_cost_factor >= 0.0) {
            return Err(SimError::Config(format!("trip_cost_factor must be >= 0, got {}", config.trip_cost_factor)));
        }
        for (name, level) in [("rule_acceptance", config.rule_acceptance), ("overdue_acceptance", config.overdue_acceptance)] {
            if !(level > 0.0 && level < 1.0) {
                return Err(SimError::Config(format!("{name} must be in (0, 1), got {level}")));
            }
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        // The start: a seeded free cell with room to turn, in the largest
        // free region (so the robot is not boxed into a closet).
        let start = world.start_cell(&mut rng);
        let c = truth.cell_centre(start);
        let heading = rng.random::<f64>() * TAU - PI;
        let pose = Isometry2::new(Vector2::new(c.x, c.y), heading);
        let frame = robot_frame(truth, config.map_resolution);
        let (width, height) = (frame.width, frame.height);
        let cells = width * height;
        let mapper = GridMapper::new(&frame);
        let costmap = Costmap::new(&frame, Traversability { robot_radius: config.planning_radius(), ..Default::default() });
        let clearance = Costmap::clearance(&frame, config.robot_radius);
        Ok(Self {
            world,
            seen: vec![false; truth.width * truth.height],
            covered: 0,
            time_to_90: None,
            truth,
            strategy,
            seed,
            rng,
            true_pose: pose,
            est_pose: pose,
            keyframes: Vec::new(),
            constraints: Vec::new(),
            closure_edges: Vec::new(),
            lighthouses: Vec::new(),
            grid: frame,
            mapper,
            // Look around first.
            mode: Mode::Rotate { remaining: TAU, lighthouse: None },
            time: 0.0,
            since_keyframe: (0.0, 0.0),
            since_lighthouse: 0.0,
            detector: Detector::new(config.closure),
            last_closure_time: 0.0,
            since_closure: 0.0,
            last_trigger_check: 0.0,
            last_alc: 0.0,
            last_alc_done: 0.0,
            alc_target: None,
            pending_attempt: None,
            attempts: Vec::new(),
            records: Vec::new(),
            learning: Learning::default(),
            model: None,
            fitted_on: 0,
            failed_targets: Vec::new(),
            distance: 0.0,
            going_back_time: 0.0,
            triggers: 0,
            time_at_cap: 0.0,
            refused_at_cap: 0,
            trigger_points: Vec::new(),
            service_latencies: Vec::new(),
            traffic: Vec::new(),
            answers: Vec::new(),
            abandoned: vec![false; cells],
            frontiers: Frontiers::new(width, height),
            costmap: RefCell::new(costmap),
            clearance,
            blacklist: Vec::new(),
            goal: None,
            bumps: Vec::new(),
            bumps_here: 0,
            since_bump: 0.0,
            since_look: f64::INFINITY,
            stuck: 0,
            finished: false,
            config,
        })
    }

    /// The robot learns `P_LC` as `learning` says: when it refits at all
    /// (`every > 0`) and its fleet's pool holds at least `every` attempts,
    /// it starts from a fit of the pool.
    pub fn with_learning(mut self, learning: Learning) -> Self {
        self.model = learning.start;
        self.fitted_on = if learning.start.is_some() { learning.pool.len() } else { 0 };
        let fit_pool = learning.every > 0 && learning.pool.len() >= learning.every;
        self.learning = learning;
        if fit_pool {
            self.fit();
        }
        self
    }

    /// Runs until no frontier is left or the time budget is over.
    pub fn run(mut self, planner: &mut dyn Planner) -> Result<RunResult, SimError> {
        planner.new_robot();
        self.add_keyframe();
        let budget = self.config.budget(self.world);
        while !self.finished && self.time < budget {
            self.step(planner)?;
        }
        Ok(self.result())
    }

    fn step(&mut self, planner: &mut dyn Planner) -> Result<(), SimError> {
        if let Mode::Explore { .. } = self.mode {
            self.maybe_go_back(planner)?;
        }
        let (forward, turn) = match &mut self.mode {
            Mode::Rotate { remaining, .. } => {
                let turn = (self.config.turn_rate * self.config.dt).min(remaining.abs()).copysign(*remaining);
                *remaining -= turn;
                (0.0, turn)
            }
            Mode::Explore { path, .. } | Mode::GoBack { path } => follow(path, &self.est_pose, &self.config),
            Mode::Back { remaining } => {
                let back = (self.config.speed * self.config.dt).min(*remaining);
                *remaining -= back;
                (-back, 0.0)
            }
        };
        self.time += self.config.dt;
        if matches!(self.mode, Mode::GoBack { .. }) || (self.alc_target.is_some() && matches!(self.mode, Mode::Rotate { .. })) {
            self.going_back_time += self.config.dt;
        }
        if forward == 0.0 && turn == 0.0 {
            self.arrived();
            return Ok(());
        }
        if !self.drive(forward, turn) {
            if let Mode::Back { remaining } = &mut self.mode {
                // Something behind too: replan from here.
                *remaining = 0.0;
                return Ok(());
            }
            self.stuck += 1;
            if self.stuck > 20 {
                // Blocked in the truth where the estimate sees free space:
                // remember the obstacle and plan around it; after a few
                // bumps with no progress (or when going back), give up
                // this goal.
                self.stuck = 0;
                self.bump(forward);
                if matches!(self.mode, Mode::Explore { .. }) && self.bumps_here < MAX_BUMPS_HERE {
                    self.mode = Mode::Back { remaining: BACK_UP };
                } else {
                    self.bumps_here = 0;
                    self.give_up_goal();
                    self.mode = Mode::Rotate { remaining: PI / 2.0, lighthouse: None };
                }
            }
            return Ok(());
        }
        self.stuck = 0;
        self.since_bump += forward.abs();
        self.since_look += forward.abs();
        if self.since_bump >= BUMP_PROGRESS {
            self.bumps_here = 0;
        }
        if let Mode::Explore { driven, .. } = &mut self.mode {
            *driven += forward;
            if *driven >= self.config.replan_distance {
                self.plan_exploration();
            }
        }
        if self.since_keyframe.0 >= self.config.keyframe_spacing || self.since_keyframe.1 >= self.config.keyframe_turn {
            self.add_keyframe();
        }
        if let Mode::Rotate { remaining, .. } = self.mode
            && remaining.abs() <= 1e-12
        {
            self.arrived();
        }
        Ok(())
    }

    /// Moves by the commanded `forward` metres and `turn` radians. The
    /// odometry reports the command; the truth moves by the command plus
    /// noise. Returns false (and moves neither) when the truth would
    /// collide.
    fn drive(&mut self, forward: f64, turn: f64) -> bool {
        let [sx, sy, sh] = self.config.odometry_sigma;
        let travel = forward.abs() + self.config.turn_noise_metres * turn.abs();
        let scale = travel.sqrt();
        let (nx, ny, nh) = (
            gaussian(&mut self.rng) * sx * forward.abs().sqrt(),
            gaussian(&mut self.rng) * sy * forward.abs().sqrt(),
            gaussian(&mut self.rng) * sh * scale,
        );
        let command = Isometry2::new(Vector2::new(forward, 0.0), turn);
        let actual = Isometry2::new(Vector2::new(forward + nx, ny), turn + nh);
        let next = self.true_pose * actual;
        if forward != 0.0 && !self.contacts(point(&next), self.config.robot_radius).is_empty() {
            return false;
        }
        self.true_pose = next;
        self.est_pose *= command;
        self.distance += actual.translation.vector.norm();
        self.since_keyframe.0 += forward.abs();
        self.since_keyframe.1 += turn.abs();
        self.since_lighthouse += forward.abs();
        self.since_closure += forward.abs();
        true
    }

    /// The solid truth cells whose centres are within `radius` of `p`
    /// itself (all of them off the grid's edge count as one: the cell index
    /// `usize::MAX`). The robot's centre at `p` collides when this is not
    /// empty; at cell centres, where planned paths run, this is the world's
    /// own model (a grid inflated by `radius`). The bumper then reports
    /// exactly the cells that stopped it, where they are relative to the
    /// robot. (Measured from the centre of `p`'s cell instead, a step that
    /// moved the robot away from a cell could still collide with it, and
    /// the bump told the planner nothing about where the robot could go: a
    /// robot on the small house bumped 63 times from one spot and gave up
    /// every frontier.)
    fn contacts(&self, p: Point2, radius: f64) -> Vec<usize> {
        let truth = self.truth;
        let (gx, gy) = truth.to_grid(p);
        let r = (radius / truth.resolution).ceil() as i64 + 1;
        let mut out = Vec::new();
        for dj in -r..=r {
            for di in -r..=r {
                let (i, j) = (gx.floor() as i64 + di, gy.floor() as i64 + dj);
                if i < 0 || j < 0 || i as usize >= truth.width || j as usize >= truth.height {
                    if out.first() != Some(&usize::MAX) {
                        out.insert(0, usize::MAX);
                    }
                    continue;
                }
                let c = j as usize * truth.width + i as usize;
                if truth.cells[c] >= super::world::OCCUPIED_THRESHOLD && (truth.cell_centre(c) - p).norm() <= radius + 1e-9 {
                    out.push(c);
                }
            }
        }
        out
    }

    /// The robot's bumper, after the truth stopped a move of `forward`
    /// metres: the solid cells its disk would have touched are where it
    /// hit something. It knows them in its own frame, and so places them
    /// relative to its estimated pose (and to its last keyframe, so that
    /// they move with it when the graph is optimized).
    fn bump(&mut self, forward: f64) {
        let truth = self.truth;
        let next = self.true_pose * Point2::new(forward, 0.0);
        let k = self.keyframes.len() - 1;
        let before = self.bumps.len();
        for c in self.contacts(next, self.config.robot_radius) {
            if c == usize::MAX {
                continue;
            }
            let rel = self.true_pose.inverse_transform_point(&truth.cell_centre(c));
            let at = self.keyframes[k].estimate.inverse_transform_point(&(self.est_pose * rel));
            self.bumps.push((k, at));
        }
        if self.bumps.len() == before {
            // The grid's edge: a contact straight ahead.
            let rel = Point2::new(self.config.robot_radius + truth.resolution, 0.0);
            let at = self.keyframes[k].estimate.inverse_transform_point(&(self.est_pose * rel));
            self.bumps.push((k, at));
        }
        self.bumps_here += 1;
        self.since_bump = 0.0;
    }

    /// Odometry information for a motion of `travel` metres and `turn`
    /// radians: the inverse of the random walk's covariance.
    fn odometry_information(&self, travel: f64, turn: f64) -> Matrix3<f64> {
        let [sx, sy, sh] = self.config.odometry_sigma;
        let t = travel.max(1e-3);
        let h = (travel + self.config.turn_noise_metres * turn).max(1e-3);
        Matrix3::from_diagonal(&nalgebra::Vector3::new(1.0 / (sx * sx * t), 1.0 / (sy * sy * t), 1.0 / (sh * sh * h)))
    }

    fn add_keyframe(&mut self) {
        let scan = self.config.sensor.scan(self.truth, &self.true_pose);
        let features = self.config.sensor.features_of_scan(&self.world.features, &self.true_pose, &scan);
        let view_score = self.config.sensor.score_of_features(&features);
        let hits = scan.hit_points();
        self.mark_seen(&scan);
        let k = self.keyframes.len();
        if let Some(prev) = self.keyframes.last() {
            let measurement = prev.estimate.inv_mul(&self.est_pose);
            let information = self.odometry_information(self.since_keyframe.0, self.since_keyframe.1);
            self.constraints.push(Constraint { from: k - 1, to: k, measurement, information });
            self.closure_edges.push(false);
        }
        self.mapper.integrate(&self.est_pose, &scan);
        self.keyframes.push(Keyframe { estimate: self.est_pose, truth: self.true_pose, scan, view_score, features, hits, drawn: self.est_pose });
        self.since_keyframe = (0.0, 0.0);
        if let Mode::Rotate { lighthouse: Some(members), .. } = &mut self.mode {
            members.push(k);
        }
        if self.try_loop_closure(k) {
            self.optimize_and_remap();
        } else {
            self.refresh_grid();
        }
        // A lighthouse where the view is rich and the last is far.
        if matches!(self.mode, Mode::Explore { .. })
            && view_score >= self.config.lighthouse_min_score
            && self.since_lighthouse >= self.config.lighthouse_spacing
        {
            self.since_lighthouse = 0.0;
            self.mode = Mode::Rotate { remaining: TAU, lighthouse: Some(vec![k]) };
        }
    }

    /// Marks the truth cells the rays of `scan` (taken at the true pose)
    /// crossed, up to and including the cell each hit.
    fn mark_seen(&mut self, scan: &Scan) {
        let truth = self.truth;
        let start = truth.to_grid(point(&self.true_pose));
        let heading = self.true_pose.rotation.angle();
        for (b, r) in scan.bearings.iter().zip(&scan.ranges) {
            let (dy, dx) = (heading + b - truth.origin_yaw).sin_cos();
            let reach = r.unwrap_or(scan.max_range) / truth.resolution + 1e-6;
            let (seen, covered, world) = (&mut self.seen, &mut self.covered, self.world);
            super::sensor::traverse(truth, start, (dx, dy), reach, |idx, _, side| {
                if !side && !seen[idx] {
                    seen[idx] = true;
                    *covered += usize::from(world.is_reachable(idx));
                }
                false
            });
        }
        if self.time_to_90.is_none() && self.covered * 10 >= self.world.reachable_cells() * 9 {
            self.time_to_90 = Some(self.time);
        }
    }

    /// Whether keyframe `k` closed a loop (and the constraint was added):
    /// the SLAM's detector ([`SimConfig::closure`], [`crate::closure`])
    /// decides, and the closure measures the true relative pose with the
    /// model's noise.
    fn try_loop_closure(&mut self, k: usize) -> bool {
        let keyframes = &self.keyframes;
        let Some(j) = self.detector.observe(k, &|i| keyframes[i].view()) else { return false };
        let (old, kf) = (&self.keyframes[j], &self.keyframes[k]);
        let true_rel = old.truth.inv_mul(&kf.truth);
        let [sx, sy, sh] = self.config.closure.sigma();
        let noise = Isometry2::new(Vector2::new(gaussian(&mut self.rng) * sx, gaussian(&mut self.rng) * sy), gaussian(&mut self.rng) * sh);
        let information = Matrix3::from_diagonal(&nalgebra::Vector3::new(1.0 / (sx * sx), 1.0 / (sy * sy), 1.0 / (sh * sh)));
        self.constraints.push(Constraint { from: j, to: k, measurement: true_rel * noise, information });
        self.closure_edges.push(true);
        self.detector.linked(j, k);
        self.last_closure_time = self.time;
        self.since_closure = 0.0;
        self.failed_targets.clear();
        true
    }

    /// Pose-graph optimization after a loop closure, then the grid rebuilt
    /// from the scans at the corrected poses.
    fn optimize_and_remap(&mut self) {
        let mut poses: Vec<Isometry2<f64>> = self.keyframes.iter().map(|k| k.estimate).collect();
        let options = OptimizeOptions::default();
        if optimize(&mut poses, &self.constraints, 0, &options).is_err() {
            // Keep the unoptimized estimate; the graph is always connected
            // and finite here, so this is not expected.
            return;
        }
        for (kf, p) in self.keyframes.iter_mut().zip(poses) {
            kf.estimate = p;
        }
        let keyframes = &self.keyframes;
        self.detector.moved(keyframes.len(), &|i| keyframes[i].view());
        // The robot stands at the newest keyframe.
        self.est_pose = self.keyframes.last().expect("a keyframe was just added").estimate;
        // Only the scans that moved by more than the render tolerance are
        // drawn again: exactly the map a rebuild from all scans at the poses
        // they are drawn at gives.
        let tolerance = self.config.render_tolerance;
        self.mapper.rerender_within(self.keyframes.iter_mut().map(|k| (&mut k.drawn, &k.estimate, &k.scan)), tolerance);
        self.refresh_grid();
        // The paths planned in the old estimate are stale.
        match &self.mode {
            Mode::Explore { .. } => self.plan_exploration(),
            Mode::GoBack { .. } => self.mode = Mode::Rotate { remaining: TAU, lighthouse: None },
            Mode::Rotate { .. } | Mode::Back { .. } => {}
        }
    }

    /// Brings `grid`, and what is kept from it (the frontier cells), up to
    /// date with the mapper from the cells that changed.
    fn refresh_grid(&mut self) {
        let changed = self.mapper.take_changed();
        let cells = self.mapper.cells();
        for &c in &changed {
            self.grid.cells[c] = cells[c];
        }
        self.frontiers.update(&self.grid.cells, &self.abandoned, changed.iter().copied());
        self.costmap.get_mut().cells_changed(&self.grid, &changed);
        self.clearance.cells_changed(&self.grid, &changed);
    }

    /// Sets one cell of the robot's grid by hand (tests draw maps so),
    /// keeping what is kept from the grid up to date.
    #[cfg(test)]
    fn set_grid_cell(&mut self, c: usize, value: u8) {
        self.grid.cells[c] = value;
        self.frontiers.update(&self.grid.cells, &self.abandoned, [c]);
        self.costmap.get_mut().cells_changed(&self.grid, &[c]);
        self.clearance.cells_changed(&self.grid, &[c]);
        // The next refresh from the mapper overwrites the edit.
        self.mapper.mark_changed([c]);
    }

    /// After the robot's grid was edited by hand as a whole: what is kept
    /// from it is made again.
    #[cfg(test)]
    fn grid_edited(&mut self) {
        self.frontiers = Frontiers::new(self.grid.width, self.grid.height);
        self.frontiers.update(&self.grid.cells, &self.abandoned, 0..self.grid.cells.len());
        *self.costmap.get_mut() = Costmap::new(&self.grid, self.traversability());
        self.clearance = Costmap::clearance(&self.grid, self.config.robot_radius);
        // The next refresh from the mapper overwrites the edits.
        self.mapper.mark_changed(0..self.grid.cells.len());
    }

    /// How the robot plans on its grid: obstacles and unknown space kept
    /// `planning_radius` away.
    fn traversability(&self) -> Traversability {
        Traversability { robot_radius: self.config.planning_radius(), ..Default::default() }
    }

    /// The robot's cell in its grid, if inside.
    fn robot_cell(&self) -> Option<usize> {
        let (gx, gy) = self.grid.to_grid(point(&self.est_pose));
        let (i, j) = (gx.floor(), gy.floor());
        (i >= 0.0 && j >= 0.0 && (i as usize) < self.grid.width && (j as usize) < self.grid.height)
            .then(|| j as usize * self.grid.width + i as usize)
    }

    /// A path on the robot's grid from the robot to the first cell where
    /// `goal` holds, as map-frame points (estimate).
    fn plan(&self, goal: impl Fn(usize) -> bool) -> Option<Vec<Point2>> {
        let start = self.robot_cell()?;
        let bumps: Vec<Point2> = self.bumps.iter().map(|&(k, at)| self.keyframes[k].estimate * at).collect();
        // The first try, with the full radius, on the kept planning grid
        // (unknown space is planned around like an obstacle: the robot has
        // not seen what is there) with each bump's cell marked, as
        // `mark_disks` with a radius of 0 marks it.
        let mut costmap = self.costmap.borrow_mut();
        costmap.set_bumps(&self.grid, disk_cells(&self.grid, &bumps, 0.0));
        let full_free = costmap.traversable();
        if let Some(path) = bfs(&full_free, self.grid.width, self.grid.height, start, &goal, &|_: i64, _: i64| false) {
            return Some(pull_string(&self.grid, &full_free, &path, MAX_SEGMENT).into_iter().skip(1).map(|c| self.grid.cell_centre(c)).collect());
        }
        // The smaller radii below are for getting away from where the robot
        // stands, not for reaching the goal: a goal must have room for the
        // full planning radius, or the robot drives into contact with what
        // is next to it, bumps, and gives it up (as move_base refuses a goal
        // in the inflated zone of its costmap). Only when the robot's own
        // cell lacks that room (it starts boxed in by its first scans, or
        // stands in a narrow place) any goal will do: a goal with room may
        // be beyond the next turn.
        let roomy = |c: usize| goal(c) && !full_free.is_blocked(c);
        let boxed_in = full_free.is_blocked(start);
        self.fallback_plan(start, &bumps, &roomy).or_else(|| if boxed_in { self.fallback_plan(start, &bumps, &goal) } else { None })
    }

    /// The tries of [`Simulation::plan`] after the first, toward `goal`.
    fn fallback_plan(&self, start: usize, bumps: &[Point2], goal: &dyn Fn(usize) -> bool) -> Option<Vec<Point2>> {
        let solid = OccupancyGrid {
            cells: self.grid.cells.iter().map(|&c| super::costmap::solid(c)).collect(),
            ..super::sensor::geometry(&self.grid)
        };
        // The robot's own cell may read blocked (inflation, a bump, or a
        // wall that drift moved onto it): plan from it anyway, and when even
        // its neighbours are blocked, with only the robot's radius (what
        // the truth needs), then with half the planning radius. Bumps keep
        // the full planning radius in every try: the truth blocked the
        // robot there, and a smaller clearance would plan it into the same
        // spot again.
        let full = self.traversability();
        let bare = Traversability { robot_radius: self.config.robot_radius, ..full };
        let half = Traversability { robot_radius: full.robot_radius / 2.0, ..full };
        // Last, when even that finds no way (the robot stands where bumps
        // and inflation block every neighbour), the cells within the
        // planning radius of the robot that are not themselves obstacles
        // are passable, so that it can back out.
        [(bare, false), (half, false), (full, true)].iter().find_map(|&(t, escape)| {
            // Escaping, the cells within the robot's radius of a bump stay
            // closed: the truth stopped the robot there, and a way out
            // through them leads back into the same obstacle. Without bumps
            // there is nothing to mark, and no copy of the grid.
            let disk = if escape { self.config.robot_radius } else { full.robot_radius - t.robot_radius };
            let grid = if bumps.is_empty() {
                std::borrow::Cow::Borrowed(&solid)
            } else {
                let mut grid = solid.clone();
                mark_disks(&mut grid, bumps, disk);
                std::borrow::Cow::Owned(grid)
            };
            let free = TraversableGrid::new(&grid, &t);
            let (si, sj) = ((start % grid.width) as i64, (start / grid.width) as i64);
            let reach = (t.robot_radius / grid.resolution).ceil() as i64;
            let escape = |i: i64, j: i64| {
                escape
                    && (i - si).abs().max((j - sj).abs()) <= reach
                    && i >= 0
                    && j >= 0
                    && (i as usize) < grid.width
                    && (j as usize) < grid.height
                    && grid.cells[j as usize * grid.width + i as usize] < super::world::OCCUPIED_THRESHOLD
            };
            let path = bfs(&free, self.grid.width, self.grid.height, start, &goal, &escape)?;
            Some(pull_string(&self.grid, &free, &path, MAX_SEGMENT).into_iter().skip(1).map(|c| self.grid.cell_centre(c)).collect())
        })
    }

    /// Whether robot-grid cell `c` is a frontier: free and next to at least
    /// two unknown cells.
    fn is_frontier(&self, c: usize) -> bool {
        self.frontiers.contains(c)
    }

    /// The frontier cells of the frontiers (8-connected groups of frontier
    /// cells) at least [`SimConfig::min_frontier_size`] long, counted as
    /// cells times the resolution: smaller ones are scraps a laser grid
    /// leaves at corners and behind furniture legs, not unexplored space.
    /// Computed over the frontier cells kept up to date, not over the grid.
    fn frontier_cells(&mut self) -> Vec<usize> {
        let min_cells = (self.config.min_frontier_size / self.grid.resolution).ceil().max(1.0) as usize;
        self.frontiers.groups(min_cells)
    }

    /// Cells within reach of a frontier: at most `planning_radius` + two
    /// cells (8-connected steps) from a frontier cell, so that a cell the
    /// robot can stand on (kept `planning_radius` from unknown space) is a
    /// goal when the frontier it looks at is within its sensor's range.
    ///
    /// The steps, and the frontier cells they start from, stay in the
    /// robot's clearance ([`Costmap::clearance`]: at least the robot's
    /// radius from what its grid shows occupied), as explore_lite finds
    /// frontiers only through the costmap's cells of no cost. A gap the
    /// robot does not fit through, which the sensor saw through into a room
    /// it cannot enter, leaves a fan of free cells behind it whose edges
    /// are frontier: no goal on the robot's side of the gap looks at them.
    fn frontier_goals(&mut self) -> Vec<bool> {
        let sources = self.frontier_cells();
        let clear = self.clearance.traversable();
        let g = &self.grid;
        let reach = (self.config.planning_radius() / g.resolution).ceil() as u32 + 2;
        let mut steps = vec![u32::MAX; g.width * g.height];
        let mut queue = VecDeque::new();
        for c in sources {
            if !clear.is_blocked(c) {
                steps[c] = 0;
                queue.push_back(c);
            }
        }
        while let Some(c) = queue.pop_front() {
            if steps[c] >= reach {
                continue;
            }
            let (i, j) = ((c % g.width) as i64, (c / g.width) as i64);
            for (di, dj) in [(1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1)] {
                let (ni, nj) = (i + di, j + dj);
                if ni < 0 || nj < 0 || ni as usize >= g.width || nj as usize >= g.height {
                    continue;
                }
                let n = nj as usize * g.width + ni as usize;
                let cell = g.cells[n];
                if steps[n] == u32::MAX && cell != alc_core::grid::UNKNOWN && cell < 65 && !clear.is_blocked_at(ni as usize, nj as usize) {
                    steps[n] = steps[c] + 1;
                    queue.push_back(n);
                }
            }
        }
        let mut goals: Vec<bool> = steps.into_iter().map(|s| s != u32::MAX).collect();
        // Goals on the blacklist are not goals: within BLACKLIST_CELLS cells
        // in x and y of a goal given up, as explore_lite's
        // `goalOnBlacklist`.
        for &(k, at) in &self.blacklist {
            for c in cells_near(g, self.keyframes[k].estimate * at, BLACKLIST_CELLS) {
                goals[c] = false;
            }
        }
        goals
    }

    fn plan_exploration(&mut self) {
        let goals = self.frontier_goals();
        // The goal the robot drives to holds while goal cells are left
        // within GOAL_KEPT_CELLS of it; the plan goes to the nearest.
        let mut path = None;
        if let Some((k, at)) = self.goal {
            let p = self.keyframes[k].estimate * at;
            if cells_near(&self.grid, p, GOAL_KEPT_CELLS).any(|c| goals[c]) {
                let tolerance = GOAL_KEPT_CELLS as f64 * self.grid.resolution;
                path = self.plan(|c| goals[c] && within_cells(&self.grid, c, p, tolerance));
            }
        }
        if path.is_none() {
            path = self.plan(|c| goals[c]);
        }
        if path.is_none() && !self.bumps.is_empty() && goals.iter().any(|&g| g) {
            // Frontiers are left but none can be reached: the bumps may wall
            // the robot in (drift moved them, or they closed a doorway).
            // Forget them and try again before calling exploration done.
            self.bumps.clear();
            path = self.plan(|c| goals[c]);
        }
        match path {
            Some(path) => {
                let goal = path.last().copied().unwrap_or_else(|| point(&self.est_pose));
                let k = self.keyframes.len() - 1;
                self.goal = Some((k, self.keyframes[k].estimate.inverse_transform_point(&goal)));
                self.mode = Mode::Explore { path, driven: 0.0 };
            }
            None => {
                self.goal = None;
                self.finished = true;
            }
        }
    }

    /// Gives up the current goal: the cells around it, and the goal itself
    /// goes on the blacklist ([`BLACKLIST_CELLS`]), as explore_lite
    /// blacklists a goal that made no progress (`explore.cpp`,
    /// `frontier_blacklist_`).
    fn give_up_goal(&mut self) {
        let goal = match &self.mode {
            Mode::Explore { path, .. } | Mode::GoBack { path } => path.last().copied(),
            Mode::Rotate { .. } | Mode::Back { .. } => None,
        }
        .unwrap_or_else(|| point(&self.est_pose));
        let (w, h) = (self.grid.width, self.grid.height);
        let (gx, gy) = self.grid.to_grid(goal);
        let r = ((self.config.planning_radius() + 0.4) / self.grid.resolution).ceil() as i64;
        let mut disk = Vec::new();
        for dj in -r..=r {
            for di in -r..=r {
                let (i, j) = (gx.floor() as i64 + di, gy.floor() as i64 + dj);
                if i >= 0 && j >= 0 && (i as usize) < w && (j as usize) < h {
                    let c = j as usize * w + i as usize;
                    if !self.abandoned[c] {
                        self.abandoned[c] = true;
                        disk.push(c);
                    }
                }
            }
        }
        // Abandoning a cell can only end its own frontier.
        self.frontiers.update(&self.grid.cells, &self.abandoned, disk);
        // The goal goes on the blacklist, in the frame of the last keyframe
        // so that it moves with the map.
        self.goal = None;
        let k = self.keyframes.len() - 1;
        self.blacklist.push((k, self.keyframes[k].estimate.inverse_transform_point(&goal)));
    }

    /// The current path or rotation is done.
    fn arrived(&mut self) {
        match std::mem::replace(&mut self.mode, Mode::Explore { path: Vec::new(), driven: 0.0 }) {
            Mode::Rotate { lighthouse: Some(members), .. } => {
                if members.len() >= 2 {
                    self.lighthouses.push(members);
                }
                self.plan_exploration();
            }
            Mode::GoBack { .. } => {
                self.last_alc_done = self.time;
                self.mode = Mode::Rotate { remaining: TAU, lighthouse: None };
            }
            Mode::Back { .. } => self.plan_exploration(),
            Mode::Explore { .. } => {
                // Near a frontier that is still a frontier: turn to look at
                // it; if it was in view already (glass, a gap the sensor
                // cannot resolve), or the robot looked at it and it is
                // still there, give it up.
                if !self.look_at_frontier() {
                    self.give_up_goal();
                    self.plan_exploration();
                }
            }
            Mode::Rotate { .. } => {
                // The end of the turn at an active loop closure target:
                // remember a target that closed nothing.
                if let Some((target, closures)) = self.alc_target.take()
                    && self.loop_closures() == closures
                {
                    self.failed_targets.push(target);
                }
                if let Some((members, closures, record)) = self.pending_attempt.take() {
                    self.attempts.push(alc_core::calibration::Attempt { members, closed: self.loop_closures() > closures });
                    self.records.push(record);
                    self.refit();
                }
                self.plan_exploration()
            }
        }
    }

    /// Turns toward the nearest frontier cell within [`LOOK_RADIUS`] when it
    /// is outside the sensor's field of view and the robot has not just
    /// looked. Returns whether it turns.
    fn look_at_frontier(&mut self) -> bool {
        if self.since_look < LOOK_PROGRESS {
            return false;
        }
        let g = &self.grid;
        let here = point(&self.est_pose);
        let (gx, gy) = g.to_grid(here);
        let r = (LOOK_RADIUS / g.resolution).ceil() as i64;
        let mut nearest: Option<(Point2, f64)> = None;
        for dj in -r..=r {
            for di in -r..=r {
                let (i, j) = (gx.floor() as i64 + di, gy.floor() as i64 + dj);
                if i < 0 || j < 0 || i as usize >= g.width || j as usize >= g.height {
                    continue;
                }
                let c = j as usize * g.width + i as usize;
                if !self.is_frontier(c) {
                    continue;
                }
                let p = g.cell_centre(c);
                let d = (p - here).norm();
                if d <= LOOK_RADIUS && nearest.is_none_or(|(_, bd)| d < bd) {
                    nearest = Some((p, d));
                }
            }
        }
        let Some((p, _)) = nearest else { return false };
        let to = p - here;
        let turn = wrap(to.y.atan2(to.x) - self.est_pose.rotation.angle());
        if turn.abs() <= self.config.sensor.fov / 2.0 {
            return false;
        }
        self.since_look = 0.0;
        self.mode = Mode::Rotate { remaining: turn, lighthouse: None };
        true
    }

    /// The threshold rule of an ALCv2 strategy: [`Threshold::Rule`] for our
    /// extension, the configured one (by default the service's schedule)
    /// for the paper's.
    fn threshold(&self) -> Threshold {
        match self.strategy {
            s if s.is_rule() => Threshold::Rule,
            Strategy::AlcV2NeighborDOpt => self.config.threshold_neighbor,
            _ => self.config.threshold_distance,
        }
    }

    /// Whether the strategy is due to decide now: ALCv1's period since its
    /// last visit, ALCv2's trigger interval since its last question.
    fn due(&self) -> bool {
        match self.strategy {
            Strategy::NoAlc => false,
            Strategy::AlcV1 { period_s } => self.time - self.last_alc >= f64::from(period_s) && !self.lighthouses.is_empty(),
            _ => self.time - self.last_trigger_check >= self.config.trigger_interval,
        }
    }

    /// The strategy's check: whether to interrupt exploration and go back.
    fn maybe_go_back(&mut self, planner: &mut dyn Planner) -> Result<(), SimError> {
        if self.strategy == Strategy::NoAlc {
            return Ok(());
        }
        if self.going_back_time > self.config.going_back_share * self.time {
            // Held by the cap: counted, so that a run that lives at the cap
            // shows it.
            self.time_at_cap += self.config.dt;
            if self.due() {
                self.refused_at_cap += 1;
                self.last_alc = self.time;
                self.last_trigger_check = self.time;
            }
            return Ok(());
        }
        if !self.due() {
            return Ok(());
        }
        match self.strategy {
            Strategy::NoAlc => Ok(()),
            Strategy::AlcV1 { .. } => {
                self.last_alc = self.time;
                // The nearest lighthouse by path on the robot's grid.
                let targets: Vec<usize> = self
                    .lighthouses
                    .iter()
                    .filter_map(|members| {
                        let kf = &self.keyframes[members[0]];
                        let (gx, gy) = self.grid.to_grid(point(&kf.estimate));
                        (gx >= 0.0 && gy >= 0.0 && (gx as usize) < self.grid.width && (gy as usize) < self.grid.height)
                            .then(|| gy as usize * self.grid.width + gx as usize)
                    })
                    .collect();
                if let Some(path) = self.plan(|c| targets.contains(&c)) {
                    let at = path.last().copied().unwrap_or_else(|| point(&self.est_pose));
                    self.alc_target = Some((at, self.loop_closures()));
                    self.start_going_back(path);
                }
                Ok(())
            }
            _ => {
                // The rule does not ask while the robot is within its drift
                // horizon of the last loop closure: its pose is still tied
                // to the map, and there is nothing a trip could save yet.
                let threshold = self.threshold();
                if threshold == Threshold::Rule && self.since_closure < self.config.drift_horizon() {
                    return Ok(());
                }
                self.last_trigger_check = self.time;
                let request = self.trigger_request();
                let started = std::time::Instant::now();
                let response = planner.should_trigger(request).map_err(SimError::Service)?;
                let elapsed = started.elapsed().as_secs_f64();
                match planner.last_traffic() {
                    Some(t) => {
                        self.service_latencies.push(t.seconds);
                        self.traffic.push(t);
                    }
                    None => self.service_latencies.push(elapsed),
                }
                let mut answer = response.clone();
                if let Some(s) = answer.plan.as_mut().and_then(|p| p.statistics.as_mut()) {
                    s.compute_seconds = 0.0;
                    s.search_seconds = 0.0;
                }
                self.answers.push(answer);
                if !response.trigger {
                    return Ok(());
                }
                let Some(plan) = response.plan else { return Ok(()) };
                let Some(proto::compute_target_response::Outcome::Target(target)) = &plan.outcome else { return Ok(()) };
                let at = target.representative_pose.map_or(Point2::origin(), |p| Point2::new(p.x, p.y));
                // With the distance metric the rule goes back only when the
                // trip removes more odometry than it drives there and back
                // (ΔU and l_M are both metres of odometry). Neighbor
                // D-optimality's ΔU already shrinks with the trip, through
                // the closure noise's growth with travel.
                if self.strategy == Strategy::AlcV2RuleDistance {
                    let trip = self.config.trip_cost_factor * target.map_distance.unwrap_or(0.0);
                    // Past the horizon where a loop closure with the place
                    // it left is a coin flip, waiting only makes it worse:
                    // any trip the service proposes is taken.
                    let overdue = self.since_closure >= self.config.overdue_horizon();
                    if target.uncertainty_reduction.unwrap_or(0.0) < trip && !overdue {
                        return Ok(());
                    }
                }
                if self.failed_targets.iter().any(|f| (f - at).norm() <= self.config.failed_target_radius) {
                    return Ok(());
                }
                let path: Vec<Point2> = plan.path.iter().map(|q| Point2::new(q.x, q.y)).collect();
                if path.len() >= 2 {
                    self.alc_target = Some((at, self.loop_closures()));
                    // The attempt as the service described it: each
                    // member's view score and l_- (Sec. V-B).
                    let members: Vec<(f64, f64)> = target.members.iter().map(|m| (m.view_score, m.l_minus)).collect();
                    let model = self.model.unwrap_or_else(LearnedModel::defaults);
                    let record = AttemptRecord {
                        predicted_defaults: LearnedModel::defaults().probability(&members),
                        predicted: model.probability(&members),
                        service_predicted: target.loop_closure_probability.unwrap_or(0.0),
                        fitted_on: if self.model.is_some() { self.fitted_on } else { 0 },
                        replays_closed: 0,
                        replays: 0,
                    };
                    self.pending_attempt = Some((members, self.loop_closures(), record));
                    self.start_going_back(path[1..].to_vec());
                    if self.learning.truth_replays > 0 {
                        let closed = self.replay_trip(self.learning.truth_replays)?;
                        if let Some((_, _, record)) = self.pending_attempt.as_mut() {
                            record.replays_closed = closed;
                            record.replays = self.learning.truth_replays;
                        }
                    }
                }
                Ok(())
            }
        }
    }

    /// Replays the trip just started `replays` times from here, each with
    /// its own noise (odometry, sensor) and the same world, until the robot
    /// has turned at the target; returns how many closed a loop. The run
    /// itself is untouched: each replay drives a copy. Cost per replay: a
    /// copy of the simulation and the trip's steps.
    fn replay_trip(&mut self, replays: usize) -> Result<usize, SimError> {
        // What a replay does not need stays out of the copies.
        let answers = std::mem::take(&mut self.answers);
        let traffic = std::mem::take(&mut self.traffic);
        let latencies = std::mem::take(&mut self.service_latencies);
        let learning = std::mem::take(&mut self.learning);
        let budget = self.config.budget(self.world);
        let mut closed = 0;
        let mut outcome = Ok(());
        for r in 0..replays {
            let mut copy = self.clone();
            // A stream of its own for each (run, attempt, replay).
            let stream = self.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ ((self.attempts.len() as u64) << 20) ^ r as u64;
            copy.rng = ChaCha8Rng::seed_from_u64(stream ^ 0x5EED_0F_7E1A_u64);
            let before = copy.attempts.len();
            while copy.pending_attempt.is_some() && !copy.finished && copy.time < budget {
                if let Err(e) = copy.step(&mut NoPlanner) {
                    outcome = Err(e);
                    break;
                }
            }
            if outcome.is_err() {
                break;
            }
            closed += usize::from(copy.attempts.get(before).is_some_and(|a| a.closed));
        }
        self.answers = answers;
        self.traffic = traffic;
        self.service_latencies = latencies;
        self.learning = learning;
        outcome.map(|()| closed)
    }

    /// After every [`Learning::every`] attempts of the run: [`Self::fit`].
    fn refit(&mut self) {
        let every = self.learning.every;
        if every == 0 || self.attempts.len() % every != 0 {
            return;
        }
        self.fit();
    }

    /// The calibration on the pool and the run's attempts becomes the
    /// model the robot sends.
    fn fit(&mut self) {
        let all: Vec<alc_core::calibration::Attempt> = self.learning.pool.iter().chain(&self.attempts).cloned().collect();
        let d = LearnedModel::defaults();
        let prior = alc_core::calibration::Prior { view_score_gain: d.view_score_gain, length_scale: d.length_scale, log_sd: 1.0 };
        // The attempts come from the service's own answers, which are
        // valid: a fit that fails keeps the model in use.
        if let Ok(c) = alc_core::calibration::calibrate(&all, &prior, &alc_core::Cancel::new()) {
            self.model = Some(LearnedModel { view_score_gain: c.fit.view_score_gain, length_scale: c.fit.length_scale, recalibration: c.recalibration() });
            self.fitted_on = all.len();
        }
    }

    fn loop_closures(&self) -> usize {
        self.closure_edges.iter().filter(|&&c| c).count()
    }

    fn start_going_back(&mut self, path: Vec<Point2>) {
        self.triggers += 1;
        let k = self.keyframes.len() - 1;
        let at = self.keyframes[k].estimate.inverse_transform_point(&Point2::from(self.est_pose.translation.vector));
        self.trigger_points.push((k, at));
        // Back from the trip, the robot chooses its frontier afresh.
        self.goal = None;
        self.mode = Mode::GoBack { path: densify(&path, 0.5) };
    }

    /// The `ShouldTrigger` request of the robot's current state.
    pub fn trigger_request(&self) -> proto::ShouldTriggerRequest {
        let keyframes = self
            .keyframes
            .iter()
            .enumerate()
            .map(|(i, k)| proto::Keyframe {
                id: i as u64,
                view_score: k.view_score,
                pose: Some(proto::keyframe::Pose::Planar(proto::Pose2D {
                    x: k.estimate.translation.x,
                    y: k.estimate.translation.y,
                    yaw: k.estimate.rotation.angle(),
                })),
            })
            .collect();
        let edges = self
            .constraints
            .iter()
            .zip(&self.closure_edges)
            .map(|(c, &closure)| {
                let m = &c.information;
                proto::Edge {
                    from_id: c.from as u64,
                    to_id: c.to as u64,
                    kind: if closure { proto::EdgeKind::LoopClosure } else { proto::EdgeKind::Odometry } as i32,
                    // Upper triangle, row by row (g2o order).
                    information: vec![m[(0, 0)], m[(0, 1)], m[(0, 2)], m[(1, 1)], m[(1, 2)], m[(2, 2)]],
                    measurement: Some(proto::edge::Measurement::PlanarMeasurement(proto::Pose2D {
                        x: c.measurement.translation.x,
                        y: c.measurement.translation.y,
                        yaw: c.measurement.rotation.angle(),
                    })),
                }
            })
            .collect();
        let (metric, threshold) = (self.strategy.metric(), self.threshold());
        let schedule = |initial: f64, floor: f64, time_constant: f64| proto::ThresholdSchedule {
            shape: proto::ThresholdShape::Exponential as i32,
            initial: Some(initial),
            floor: Some(floor),
            time_constant: Some(time_constant),
        };
        let (trigger_schedule, closure_noise) = match threshold {
            Threshold::Rule => {
                let theta = self.config.rule_threshold(metric);
                let noise = (metric == proto::UncertaintyMetric::NeighborDOpt).then(|| self.config.closure_noise());
                (Some(schedule(theta, theta, 1.0)), noise)
            }
            Threshold::Service => (None, None),
            Threshold::Schedule(initial, floor, time_constant) => (Some(schedule(initial, floor, time_constant)), None),
        };
        proto::ShouldTriggerRequest {
            graph: Some(proto::PoseGraph { keyframes, edges, robot_keyframe_id: Some(self.keyframes.len().saturating_sub(1) as u64) }),
            map: Some(alc_formats::grid_to_proto(&self.grid)),
            traversability: Some(proto::Traversability { robot_radius: Some(self.config.planning_radius()), ..Default::default() }),
            lighthouses: self
                .lighthouses
                .iter()
                .enumerate()
                .map(|(i, m)| proto::Lighthouse { id: i as u64, keyframe_ids: m.iter().map(|&k| k as u64).collect() })
                .collect(),
            parameters: Some(proto::PlannerParameters {
                metric: metric as i32,
                trigger_schedule,
                closure_noise,
                // P_LC's `c_l` and `c_v` are the service's defaults unless
                // the robot learned them from its own attempts: it does not
                // know the world's loop-closure law.
                view_score_gain: self.model.map(|m| m.view_score_gain),
                loop_closure_length_scale: self.model.map(|m| m.length_scale),
                loop_closure_recalibration: self
                    .model
                    .and_then(|m| m.recalibration)
                    .map(|r| proto::LoopClosureRecalibration { intercept: r.intercept, slope: r.slope }),
                ..Default::default()
            }),
            // The threshold falls with the time since the last active loop
            // closure (Sec. VI-A): since the robot last finished going back
            // (or since the start). Under the rule (our extension) a loop
            // closure the SLAM made on its own counts too, whichever is
            // later.
            seconds_since_last_loop_closure: if threshold == Threshold::Rule {
                self.time - self.last_closure_time.max(self.last_alc_done)
            } else {
                self.time - self.last_alc_done
            },
            // The targets visited since the last loop closure that closed
            // nothing, each with the range a loop closure needs: the
            // service proposes the best target elsewhere instead of the
            // same place again (the most recent, within the protocol's
            // limit).
            excluded: self.failed_targets[self.failed_targets.len().saturating_sub(proto::limits::MAX_EXCLUDED_AREAS)..]
                .iter()
                .map(|f| proto::ExcludedArea { center: Some(proto::Point2D { x: f.x, y: f.y }), radius: self.config.failed_target_radius })
                .collect(),
            ..Default::default()
        }
    }

    fn result(self) -> RunResult {
        let estimated_path: Vec<Point2> = self.keyframes.iter().map(|k| point(&k.estimate)).collect();
        let true_path: Vec<Point2> = self.keyframes.iter().map(|k| point(&k.truth)).collect();
        let to_truth = align_rigid(&estimated_path, &true_path).unwrap_or_else(Isometry2::identity);
        let ate = ate_rmse(&estimated_path, &true_path).unwrap_or(0.0);
        let grid = self.mapper.grid();
        // One search for the sealed places gives both their count and where they are.
        let sealed_points = sealed_points(&grid, &estimated_path);
        RunResult {
            strategy: self.strategy,
            seed: self.seed,
            explored_area: self.mapper.known_area(),
            coverage: self.world.coverage(&self.seen),
            reachable_area: self.world.reachable_area(),
            time_to_90: self.time_to_90,
            duration: self.time,
            finished: self.finished,
            ate,
            map_agreement: map_agreement(&grid, self.truth, &to_truth),
            sealed_passages: sealed_points.len(),
            sealed_points,
            triggers: self.triggers,
            going_back_seconds: self.going_back_time,
            time_at_cap: self.time_at_cap,
            refused_at_cap: self.refused_at_cap,
            loop_closures: self.loop_closures(),
            distance: self.distance,
            service_latencies: self.service_latencies,
            traffic: self.traffic,
            answers: self.answers,
            attempts: self.attempts,
            attempt_records: self.records,
            learned: self.model,
            keyframes: self.keyframes.len(),
            estimated_path,
            true_path,
            trigger_points: self.trigger_points.iter().map(|&(k, at)| self.keyframes[k].estimate * at).collect(),
            final_grid: grid,
            to_truth,
        }
    }
}

/// Points every at most `step` metres along `path`, so the follower's
/// look-ahead never skips a corner.
fn densify(path: &[Point2], step: f64) -> Vec<Point2> {
    let mut out = Vec::with_capacity(path.len());
    for (k, p) in path.iter().enumerate() {
        if k > 0 {
            let q = path[k - 1];
            let n = ((p - q).norm() / step).ceil() as usize;
            for s in 1..n {
                out.push(q + (p - q) * (s as f64 / n as f64));
            }
        }
        out.push(*p);
    }
    out
}

/// The command that follows `path` from `pose`: (forward metres, turn
/// radians) for one step. Drops waypoints within reach; (0, 0) at the end.
fn follow(path: &mut Vec<Point2>, pose: &Isometry2<f64>, config: &SimConfig) -> (f64, f64) {
    let here = point(pose);
    while let Some(w) = path.first() {
        if (w - here).norm() < 0.15 {
            path.remove(0);
        } else {
            break;
        }
    }
    let Some(w) = path.first() else { return (0.0, 0.0) };
    let to = w - here;
    let heading_error = wrap(to.y.atan2(to.x) - pose.rotation.angle());
    let max_turn = config.turn_rate * config.dt;
    if heading_error.abs() > 0.35 {
        // Turn in place toward the waypoint.
        return (0.0, heading_error.clamp(-max_turn, max_turn));
    }
    let forward = (config.speed * config.dt).min(to.norm());
    (forward, heading_error.clamp(-max_turn, max_turn) * 0.5)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_follower_turns_toward_a_waypoint_behind_then_drives() {
        let config = SimConfig::default();
        let pose = Isometry2::new(Vector2::new(0.0, 0.0), 0.0);
        let mut path = vec![Point2::new(-1.0, 0.0)];
        let (f, t) = follow(&mut path, &pose, &config);
        assert_eq!(f, 0.0);
        assert!((t.abs() - config.turn_rate * config.dt).abs() < 1e-12);
        let mut ahead = vec![Point2::new(1.0, 0.0)];
        let (f, t) = follow(&mut ahead, &pose, &config);
        assert!((f - config.speed * config.dt).abs() < 1e-12 && t == 0.0);
        let mut reached = vec![Point2::new(0.1, 0.0)];
        assert_eq!(follow(&mut reached, &pose, &config), (0.0, 0.0));
        assert!(reached.is_empty());
    }

    /// The configuration the rule's numbers are worked by hand for: drift
    /// 0.02 m and 0.04 rad per √m, closures of 0.03 m and 0.01 rad.
    fn hand_config() -> SimConfig {
        SimConfig {
            odometry_sigma: [0.02, 0.02, 0.04],
            closure: ClosureModel::Visual(crate::robot::VisualClosure { sigma: [0.03, 0.03, 0.01], ..crate::robot::VisualClosure::ORB_SLAM2 }),
            ..SimConfig::default()
        }
    }

    #[test]
    fn the_drift_horizon_and_the_rule_thresholds_by_hand() {
        // Drift model of `hand_config`: σ_x = σ_y = 0.02 m/√m, σ_h =
        // 0.04 rad/√m, so per metre 0.0004 m² and 0.0016 rad². After 2.5 m:
        // along 0.0004·2.5 = 0.001 m², across 0.001 + 0.0016·2.5³/3 =
        // 0.0093333 m², heading 0.004 rad², heading–across 0.0016·2.5²/2 =
        // 0.005.
        let config = hand_config();
        let cov = config.drift_covariance(2.5);
        let expected = Matrix3::new(0.001, 0.0, 0.0, 0.0, 0.001 + 0.025 / 3.0, 0.005, 0.0, 0.005, 0.004);
        assert!((cov - expected).abs().max() < 1e-12, "{cov}");
        // Mean acceptance exp(−|e|²/c_l²) over that Gaussian, c_l = 1 m:
        // 1/√((1 + 2·0.001)(1 + 2·0.0093333)) = 1/√(1.002 · 1.0186667) =
        // 1/√1.020704 = 0.98981: just below 0.99, so D* is just below 2.5 m.
        let acceptance = 1.0 / ((1.0 + 2.0 * cov[(0, 0)]) * (1.0 + 2.0 * cov[(1, 1)])).sqrt();
        assert!((acceptance - 0.98981).abs() < 1e-5, "{acceptance}");
        let horizon = config.drift_horizon();
        assert!((horizon - 2.4814).abs() < 1e-3, "D* = {horizon}");
        assert_eq!(config.rule_threshold(proto::UncertaintyMetric::Distance), horizon);
        // Neighbor: Σ_l = diag(0.03², 0.03², 0.01²) = diag(0.0009, 0.0009,
        // 0.0001); det(I + Σ_l⁻¹ Σ(D*)) = (1 + Σxx/0.0009)·((1 +
        // Σyy/0.0009)(1 + Σhh/0.0001) − Σyh²/(0.0009·0.0001)) ≈ 388.0 at
        // D* = 2.4814, and ln(388.0)/3 = 1.9870 nats per degree of freedom.
        let c = config.drift_covariance(horizon);
        let det = (1.0 + c[(0, 0)] / 0.0009) * ((1.0 + c[(1, 1)] / 0.0009) * (1.0 + c[(2, 2)] / 0.0001) - c[(1, 2)] * c[(1, 2)] / (0.0009 * 0.0001));
        assert!((det / 388.0 - 1.0).abs() < 1e-3, "det {det}");
        let theta = config.rule_threshold(proto::UncertaintyMetric::NeighborDOpt);
        assert!((theta - det.ln() / 3.0).abs() < 1e-9 && (theta - 1.9870).abs() < 1e-3, "θ = {theta}");
        // At an acceptance level of 1/2 the horizon is 14.03 m.
        let half = SimConfig { rule_acceptance: 0.5, ..hand_config() };
        assert!((half.drift_horizon() - 14.0278).abs() < 1e-3);
        // The closure noise the robot sends is its own.
        let noise = config.closure_noise();
        assert_eq!(noise.translation_variance, Some(0.03f64.powi(2)));
        assert_eq!(noise.rotation_variance, Some(0.01f64.powi(2)));
        assert_eq!(noise.rotation_variance_per_metre, Some(0.04f64.powi(2)));
        // More heading drift: the horizon shrinks (roughly as σ_h^(-2/3)).
        let drifty = SimConfig { odometry_sigma: [0.02, 0.02, 0.08], ..hand_config() };
        assert!(drifty.drift_horizon() < 0.7 * horizon);
    }

    #[test]
    fn the_budget_grows_with_the_reachable_area() {
        // A 40 m × 40 m walled room at 0.1 m: the wall is one cell, so the
        // reachable free area is 398² cells = 1,584.04 m², and 6 s/m² give
        // 9,504.24 s of exploring; with a third of the run allowed for going
        // back, 9,504.24 / (2/3) = 14,256.36 s.
        let map = alc_formats::grid_from_proto(alc_scenarios::walled_grid(40.0, 40.0, 0.1, &[]));
        let config = SimConfig::default();
        let world = World::new(&map, config.planning_radius(), &Default::default()).unwrap();
        let area = world.reachable_area();
        assert!((area - 1584.04).abs() < 1e-6, "{area}");
        assert!((config.budget(&world) - 14_256.36).abs() < 1e-6, "{}", config.budget(&world));
        let no_going_back = SimConfig { going_back_share: 0.0, ..SimConfig::default() };
        assert!((no_going_back.budget(&world) - 9_504.24).abs() < 1e-6);
        let small = SimConfig { time_per_area: 0.0, ..SimConfig::default() };
        assert_eq!(small.budget(&world), 900.0);
    }

    /// A walled 10 m × 10 m room (0.1 m cells) with `obstacles`.
    fn room(obstacles: &[alc_scenarios::Rect]) -> (World, SimConfig) {
        let map = alc_formats::grid_from_proto(alc_scenarios::walled_grid(10.0, 10.0, 0.1, obstacles));
        let config = hand_config();
        (World::new(&map, config.planning_radius(), &Default::default()).unwrap(), config)
    }

    /// A simulation in `world` at pose `at` (x, y, heading) with one
    /// keyframe taken, whose own grid is then made all free (a sensor that
    /// missed everything).
    fn placed<'w>(world: &'w World, config: &SimConfig, at: (f64, f64, f64)) -> Simulation<'w> {
        let mut sim = Simulation::new(world, config.clone(), Strategy::NoAlc, 1).unwrap();
        sim.true_pose = Isometry2::new(Vector2::new(at.0, at.1), at.2);
        sim.est_pose = sim.true_pose;
        sim.add_keyframe();
        sim.grid.cells.iter_mut().for_each(|c| *c = 0);
        sim.grid_edited();
        sim
    }

    /// The least distance from `p` to the polyline `from`, `path...`.
    fn clearance(from: Point2, path: &[Point2], p: Point2) -> f64 {
        let mut prev = from;
        let mut best = f64::INFINITY;
        for &q in path {
            let d = q - prev;
            let t = ((p - prev).dot(&d) / d.norm_squared().max(1e-12)).clamp(0.0, 1.0);
            best = best.min((prev + d * t - p).norm());
            prev = q;
        }
        best
    }

    #[test]
    fn the_robot_grid_reaches_beyond_the_truth_on_every_side() {
        // 40 m × 20 m at 0.05 m: the margin is 0.2 · 40 = 8 m, so the
        // robot's 0.1 m grid is 56 m × 36 m = 560 × 360 cells, and the
        // truth's origin corner is 80 cells in along both axes, whatever
        // the origin's yaw.
        for yaw in [0.0, 0.7, -PI / 2.0] {
            let truth = OccupancyGrid { resolution: 0.05, origin_x: 3.0, origin_y: -2.0, origin_yaw: yaw, width: 800, height: 400, cells: vec![0; 320_000] };
            let frame = robot_frame(&truth, 0.1);
            assert_eq!((frame.width, frame.height), (560, 360));
            let (gx, gy) = frame.to_grid(Point2::new(3.0, -2.0));
            assert!((gx - 80.0).abs() < 1e-9 && (gy - 80.0).abs() < 1e-9, "yaw {yaw}: ({gx}, {gy})");
            // The truth's far corner is 80 cells from the far edges.
            let far = truth.cell_centre(truth.width * truth.height - 1);
            let (fx, fy) = frame.to_grid(far);
            assert!((fx - 479.75).abs() < 1e-9 && (fy - 279.75).abs() < 1e-9, "yaw {yaw}: ({fx}, {fy})");
        }
        // A small map gets the 2 m minimum: 5 m + 2 · 2 m = 90 cells.
        let small = OccupancyGrid { resolution: 0.1, origin_x: 0.0, origin_y: 0.0, origin_yaw: 0.0, width: 50, height: 50, cells: vec![0; 2500] };
        assert_eq!(robot_frame(&small, 0.1).width, 90);
    }

    #[test]
    fn a_bump_puts_the_unseen_post_in_the_plan() {
        // A 0.1 m post at (3.35, 5.05) that the robot's grid does not show.
        // The robot at (2.5, 5.05) facing it drives until the truth blocks
        // it (its centre within 0.2 m of the post), bumps, and then plans
        // to (5, 5.05) around the post.
        let (world, config) = room(&[(3.3, 5.0, 3.4, 5.1)]);
        let post = Point2::new(3.35, 5.05);
        let mut sim = placed(&world, &config, (2.5, 5.05, 0.0));
        let (gx, gy) = sim.grid.to_grid(Point2::new(5.0, 5.05));
        let goal = gy.floor() as usize * sim.grid.width + gx.floor() as usize;
        let before = sim.plan(|c| c == goal).unwrap();
        let start = point(&sim.est_pose);
        assert!(clearance(start, &before, post) < 0.1, "without the bump the plan goes straight through");
        let mut blocked = false;
        for _ in 0..40 {
            if !sim.drive(0.05, 0.0) {
                blocked = true;
                break;
            }
        }
        assert!(blocked, "the truth stops the robot at the post");
        sim.bump(0.05);
        assert!(!sim.bumps.is_empty());
        for &(k, at) in &sim.bumps {
            let p = sim.keyframes[k].estimate * at;
            assert!((p - post).norm() < 0.1, "bump at {p}, post at {post}");
        }
        let start = point(&sim.est_pose);
        let after = sim.plan(|c| c == goal).unwrap();
        assert!(clearance(start, &after, post) >= config.robot_radius, "the plan keeps the robot's radius from the bumped post");
        // A bump moves with its keyframe when the graph is optimized.
        let shift = Isometry2::new(Vector2::new(0.3, 0.0), 0.0);
        sim.keyframes[0].estimate = shift * sim.keyframes[0].estimate;
        let (k, at) = sim.bumps[0];
        assert!((sim.keyframes[k].estimate * at - post).norm() > 0.2);
    }

    /// The cell of `sim`'s grid at (x, y).
    fn cell_at(sim: &Simulation<'_>, x: f64, y: f64) -> usize {
        let (i, j) = sim.grid.to_grid(Point2::new(x, y));
        j.floor() as usize * sim.grid.width + i.floor() as usize
    }

    /// Draws on `sim`'s grid a wall at x = 6.05 with a gap of `gap` cells
    /// from y = 5.0, unknown space beyond it, and a fan of free cells the
    /// sensor saw through the gap: 3 cells wide, to x = 8.05.
    fn draw_wall_with_a_fan(sim: &mut Simulation<'_>, gap: usize) {
        let (w, h) = (sim.grid.width, sim.grid.height);
        for c in 0..w * h {
            let p = sim.grid.cell_centre(c);
            let in_gap = p.y > 5.0 && p.y < 5.0 + 0.1 * gap as f64;
            let in_fan = p.y > 5.0 && p.y < 5.3 && p.x < 8.1;
            sim.grid.cells[c] = if (p.x - 6.05).abs() < 0.01 {
                if in_gap { 0 } else { 100 }
            } else if p.x > 6.1 && !in_fan {
                alc_core::grid::UNKNOWN
            } else {
                0
            };
        }
        sim.grid_edited();
    }

    #[test]
    fn a_fan_seen_through_a_gap_the_robot_does_not_fit_through_gives_no_goal() {
        let (world, config) = room(&[]);
        let mut sim = placed(&world, &config, (3.0, 5.0, 0.0));
        // A 0.3 m gap: narrower than the robot (0.5 m across). The fan's
        // edges are frontier, but every cell in the gap is within the
        // robot's radius of the wall, so no goal on the robot's side (or
        // anywhere: the fan's own cells are kept from the unknown around
        // them by the planner) can be reached.
        draw_wall_with_a_fan(&mut sim, 3);
        assert!(!sim.frontier_cells().is_empty(), "the fan's edges are frontier");
        let goals = sim.frontier_goals();
        let robot_side = (0..goals.len()).filter(|&c| goals[c] && sim.grid.cell_centre(c).x < 6.0).count();
        assert_eq!(robot_side, 0);
        sim.plan_exploration();
        assert!(sim.finished, "nothing left that the robot can explore");
        // A 1 m gap (a door): the robot's side of it has goals, and the
        // robot drives to one.
        let mut sim = placed(&world, &config, (3.0, 5.0, 0.0));
        draw_wall_with_a_fan(&mut sim, 10);
        let goals = sim.frontier_goals();
        let robot_side = (0..goals.len()).filter(|&c| goals[c] && sim.grid.cell_centre(c).x < 6.0).count();
        assert!(robot_side > 0);
        sim.plan_exploration();
        assert!(!sim.finished && matches!(&sim.mode, Mode::Explore { path, .. } if !path.is_empty()));
    }

    #[test]
    fn the_robot_keeps_its_goal_until_it_is_explored() {
        let (world, config) = room(&[]);
        let mut sim = placed(&world, &config, (5.0, 5.0, 0.0));
        let unknown_block = |sim: &mut Simulation<'_>, x0: f64, y0: f64, value: u8| {
            for k in 0..100 {
                let c = cell_at(sim, x0 + 0.1 * (k % 10) as f64, y0 + 0.1 * (k / 10) as f64);
                sim.set_grid_cell(c, value);
            }
        };
        let goal = |sim: &Simulation<'_>| match &sim.mode {
            Mode::Explore { path, .. } => *path.last().expect("a path"),
            _ => panic!("not exploring"),
        };
        // One frontier, 1 m × 1 m of unknown centred on (1.5, 8.5), 4.9 m
        // away: the robot chooses it.
        unknown_block(&mut sim, 1.05, 8.05, alc_core::grid::UNKNOWN);
        sim.plan_exploration();
        let (first, second) = (Point2::new(1.5, 8.5), Point2::new(8.0, 5.0));
        assert!((goal(&sim) - first).norm() < 1.5, "{:?}", goal(&sim));
        // A second one appears, centred on (8.0, 5.0), 3 m away: the robot
        // keeps the first.
        unknown_block(&mut sim, 7.55, 4.55, alc_core::grid::UNKNOWN);
        sim.plan_exploration();
        assert!((goal(&sim) - first).norm() < 1.5, "kept: {:?}", goal(&sim));
        // The first is seen: the robot goes to the other.
        unknown_block(&mut sim, 1.05, 8.05, 0);
        sim.plan_exploration();
        assert!((goal(&sim) - second).norm() < 1.5, "the other: {:?}", goal(&sim));
        // A goal given up is not kept.
        sim.give_up_goal();
        assert!(sim.goal.is_none());
    }

    #[test]
    fn a_goal_without_room_is_planned_to_only_from_a_place_without_room() {
        let (world, config) = room(&[]);
        // A wall at x = 7.05 in the all-free grid; the goal 0.2 m from it has
        // room for half the planning radius (0.15 m), not for the robot.
        let mut sim = placed(&world, &config, (3.0, 5.05, 0.0));
        for y in 0..100 {
            let c = cell_at(&sim, 7.05, 0.05 + 0.1 * y as f64);
            sim.set_grid_cell(c, 100);
        }
        let target = cell_at(&sim, 6.85, 5.05);
        assert!(sim.plan(|c| c == target).is_none(), "standing in the open");
        // Standing 0.2 m from the wall itself, the robot may go there: the
        // smaller radii get it out of where it stands.
        sim.est_pose = Isometry2::new(Vector2::new(6.85, 3.05), 0.0);
        let path = sim.plan(|c| c == target).expect("boxed in, any goal will do");
        assert!((path.last().unwrap() - sim.grid.cell_centre(target)).norm() < 1e-9);
    }

    #[test]
    fn a_goal_given_up_is_blacklisted_with_explore_lite_s_tolerance_and_moves_with_its_keyframe() {
        let (world, config) = room(&[]);
        let mut sim = placed(&world, &config, (5.0, 5.0, 0.0));
        let g = sim.grid.clone();
        let cell = |x: f64, y: f64| {
            let (i, j) = g.to_grid(Point2::new(x, y));
            j.floor() as usize * g.width + i.floor() as usize
        };
        // Unknown from x = 7.0 m on: a long frontier at x = 6.95 m, and goals
        // up to planning radius + 2 cells (0.45 m) before it.
        for c in 0..g.width * g.height {
            if g.cell_centre(c).x > 7.0 {
                sim.grid.cells[c] = alc_core::grid::UNKNOWN;
            }
        }
        sim.grid_edited();
        let goals = sim.frontier_goals();
        for y in [5.05, 5.45, 5.65, 6.05] {
            assert!(goals[cell(6.75, y)], "({}, {y}) is a goal", 6.75);
        }
        // Blacklisted at (6.75, 5.05): goals within 5 cells (0.5 m) in x and
        // y of it are not goals.
        sim.blacklist.push((0, sim.keyframes[0].estimate.inverse_transform_point(&Point2::new(6.75, 5.05))));
        let goals = sim.frontier_goals();
        assert!(!goals[cell(6.75, 5.05)] && !goals[cell(6.75, 5.45)] && !goals[cell(6.35, 4.65)]);
        assert!(goals[cell(6.75, 5.65)] && goals[cell(6.75, 6.05)]);
        // An optimization moves the keyframe up by a metre: the blacklisted
        // place moves with it.
        sim.keyframes[0].estimate = Isometry2::new(Vector2::new(5.0, 6.0), 0.0);
        let goals = sim.frontier_goals();
        assert!(goals[cell(6.75, 5.05)] && !goals[cell(6.75, 6.05)]);
        // give_up_goal puts the goal on the list.
        sim.mode = Mode::Explore { path: vec![Point2::new(6.75, 8.05)], driven: 0.0 };
        sim.give_up_goal();
        assert_eq!(sim.blacklist.len(), 2);
        assert!((sim.keyframes[0].estimate * sim.blacklist[1].1 - Point2::new(6.75, 8.05)).norm() < 1e-9);
    }

    #[test]
    fn scraps_of_frontier_are_not_explored_and_the_robot_looks_before_giving_up() {
        let (world, config) = room(&[]);
        let mut sim = placed(&world, &config, (5.0, 5.0, 0.0));
        let g = sim.grid.clone();
        let cell = |x: f64, y: f64| {
            let (i, j) = g.to_grid(Point2::new(x, y));
            j.floor() as usize * g.width + i.floor() as usize
        };
        // A 1 × 2 pocket of unknown at (7.05..7.15, 7.05): a frontier cell
        // needs two unknown neighbours, which only the 2 + 2 cells along
        // its long sides have. They make two groups of 2 cells, under the
        // 5 cells (0.5 m) of a frontier worth exploring.
        sim.set_grid_cell(cell(7.05, 7.05), alc_core::grid::UNKNOWN);
        sim.set_grid_cell(cell(7.15, 7.05), alc_core::grid::UNKNOWN);
        let scraps: Vec<usize> = (0..g.width * g.height).filter(|&c| sim.is_frontier(c)).collect();
        assert_eq!(scraps.len(), 4, "{scraps:?}");
        assert!(sim.frontier_cells().is_empty());
        // A 1 m strip of unknown behind the robot, 0.65 m away: the columns
        // beside it are two frontiers of 10 cells each (the cells beyond its
        // ends touch one unknown cell).
        for k in 0..10 {
            sim.set_grid_cell(cell(4.35, 4.55 + 0.1 * k as f64), alc_core::grid::UNKNOWN);
        }
        let kept = sim.frontier_cells();
        assert_eq!(kept.len(), 20);
        assert!(kept.iter().all(|&c| (g.cell_centre(c) - Point2::new(4.35, 5.0)).norm() < 0.8));
        // The frontier is behind (the sensor sees ±43.5°): the robot turns
        // toward its nearest cell, about 180°.
        assert!(sim.look_at_frontier());
        let Mode::Rotate { remaining, lighthouse: None } = sim.mode else { panic!("not turning") };
        assert!(remaining.abs() > 2.5 && remaining.abs() <= PI, "{remaining}");
        // Having just looked, it does not look again before driving 0.3 m.
        assert!(!sim.look_at_frontier());
        sim.since_look = LOOK_PROGRESS;
        sim.est_pose = Isometry2::new(Vector2::new(5.0, 5.0), PI);
        assert!(!sim.look_at_frontier(), "a frontier in view is not looked at again");
    }

    #[test]
    fn a_stuck_robot_bumps_backs_up_and_replans() {
        // Driving at the unseen post: after 2 s blocked the robot records
        // the bump, backs up 0.15 m and plans again.
        let (world, config) = room(&[(3.3, 5.0, 3.4, 5.1)]);
        let mut sim = placed(&world, &config, (2.5, 5.05, 0.0));
        sim.mode = Mode::Explore { path: vec![Point2::new(5.0, 5.05)], driven: 0.0 };
        let mut planner = Counting(0);
        let mut stopped_at = None;
        for _ in 0..200 {
            sim.step(&mut planner).unwrap();
            if let Mode::Back { .. } = sim.mode {
                stopped_at = Some(sim.true_pose.translation.x);
                break;
            }
        }
        let stopped_at = stopped_at.expect("the robot bumped");
        assert!(!sim.bumps.is_empty());
        for _ in 0..20 {
            sim.step(&mut planner).unwrap();
            if !matches!(sim.mode, Mode::Back { .. }) {
                break;
            }
        }
        // The keyframes' scans left unknown space around: it has somewhere
        // to go.
        assert!(!sim.finished);
        assert!(matches!(&sim.mode, Mode::Explore { path, .. } if !path.is_empty()), "replanned after backing up");
        let backed = stopped_at - sim.true_pose.translation.x;
        assert!((backed - BACK_UP).abs() < 0.03, "backed up {backed} m");
    }

    #[test]
    fn contacts_are_measured_from_where_the_robot_is() {
        // A one-cell post at (3.35, 5.05). At x = 3.12 the robot's centre is
        // 0.23 m from the post's centre: no contact, though the centre of
        // its cell (3.15) is 0.2 m away. At 3.16 it is 0.19 m away: contact,
        // exactly the post's cell.
        let (world, config) = room(&[(3.3, 5.0, 3.4, 5.1)]);
        let sim = placed(&world, &config, (2.5, 5.05, 0.0));
        let post = world.grid.to_grid(Point2::new(3.35, 5.05));
        let post = post.1.floor() as usize * world.grid.width + post.0.floor() as usize;
        assert!(sim.contacts(Point2::new(3.12, 5.05), config.robot_radius).is_empty());
        assert_eq!(sim.contacts(Point2::new(3.16, 5.05), config.robot_radius), vec![post]);
        // Stepping away from the post never collides with it.
        assert!(sim.contacts(Point2::new(3.11, 5.05), config.robot_radius).is_empty());
    }

    #[test]
    fn a_robot_boxed_in_by_its_map_backs_out_but_not_through_a_bump() {
        // Drift put the robot in a pocket of its own map: occupied cells
        // 0.1 m west, north and south of it, open to the east. Every
        // neighbour of its cell is within every clearance tried of a wall,
        // so only the last try finds a way: through the cells near it that
        // are not obstacles themselves, east and out.
        let (world, config) = room(&[]);
        let mut sim = placed(&world, &config, (5.05, 5.05, 0.0));
        for (x, y) in [(4.95, 4.95), (4.95, 5.05), (4.95, 5.15), (5.05, 5.15), (5.15, 5.15), (5.05, 4.95), (5.15, 4.95)] {
            let (gx, gy) = sim.grid.to_grid(Point2::new(x, y));
            let c = gy.floor() as usize * sim.grid.width + gx.floor() as usize;
            sim.set_grid_cell(c, 100);
        }
        let (gx, gy) = sim.grid.to_grid(Point2::new(8.05, 5.05));
        let goal = gy.floor() as usize * sim.grid.width + gx.floor() as usize;
        let path = sim.plan(|c| c == goal).expect("the robot backs out");
        assert!((path.last().unwrap() - Point2::new(8.05, 5.05)).norm() < 1e-9);
        assert!(path.iter().all(|p| p.x > 5.1), "{path:?}");
        // A bump 0.28 m east of it: the truth stopped it there, so no way
        // out may pass within its radius (0.2 m) of that spot. The pocket's
        // only exit does, so there is no plan (and exploration forgets the
        // bumps and tries again, as the next test shows). Escaping through
        // any cell that is not itself an obstacle, as before, led straight
        // back into the bump.
        let bump = Point2::new(5.33, 5.05);
        sim.bumps.push((0, sim.keyframes[0].estimate.inverse_transform_point(&bump)));
        let blocked = sim.plan(|c| c == goal);
        assert!(blocked.is_none(), "{blocked:?}");
        // Further off (0.45 m) the bump leaves the exit open, and the way
        // out keeps the robot's radius from it.
        sim.bumps[0] = (0, sim.keyframes[0].estimate.inverse_transform_point(&Point2::new(5.50, 5.05)));
        let path = sim.plan(|c| c == goal).expect("the exit is open");
        let from = Point2::new(5.05, 5.05);
        assert!(clearance(from, &path, Point2::new(5.50, 5.05)) >= config.robot_radius, "{path:?}");
    }

    #[test]
    fn bumps_that_wall_the_robot_in_are_forgotten_before_exploration_ends() {
        // A ring of bumps 0.6 m around the robot (beyond the cells it may
        // leave through) and unknown space outside: no frontier can be
        // reached with the bumps, so they are forgotten and the robot goes.
        let (world, config) = room(&[]);
        let mut sim = placed(&world, &config, (5.05, 5.05, 0.0));
        for k in 0..10 {
            let (i, j) = sim.grid.to_grid(Point2::new(8.05, 4.55 + 0.1 * k as f64));
            let c = j.floor() as usize * sim.grid.width + i.floor() as usize;
            sim.set_grid_cell(c, alc_core::grid::UNKNOWN);
        }
        let centre = Point2::new(5.05, 5.05);
        for k in 0..80 {
            let a = k as f64 * TAU / 80.0;
            let p = centre + Vector2::new(0.6 * a.cos(), 0.6 * a.sin());
            sim.bumps.push((0, sim.keyframes[0].estimate.inverse_transform_point(&p)));
        }
        let goals = sim.frontier_goals();
        assert!(goals.iter().any(|&g| g));
        assert!(sim.plan(|c| goals[c]).is_none(), "walled in by the bumps");
        sim.plan_exploration();
        assert!(!sim.finished);
        assert!(sim.bumps.is_empty());
        assert!(matches!(&sim.mode, Mode::Explore { path, .. } if !path.is_empty()));
    }

    /// A robot of `strategy` exploring at (5, 5) at 100 s, `since` metres
    /// after its last loop closure, due to ask the service.
    fn exploring<'w>(world: &'w World, config: &SimConfig, strategy: Strategy, since: f64) -> Simulation<'w> {
        let mut sim = placed(world, config, (5.0, 5.0, 0.0));
        sim.strategy = strategy;
        sim.mode = Mode::Explore { path: vec![Point2::new(6.0, 5.0)], driven: 0.0 };
        sim.time = 100.0;
        sim.since_closure = since;
        sim
    }

    /// Counts the calls and never triggers.
    struct Counting(usize);

    impl Planner for Counting {
        fn should_trigger(&mut self, _: proto::ShouldTriggerRequest) -> Result<proto::ShouldTriggerResponse, String> {
            self.0 += 1;
            Ok(proto::ShouldTriggerResponse::default())
        }
    }

    #[test]
    fn the_rule_does_not_ask_within_the_drift_horizon_of_the_last_loop_closure() {
        // D* = 2.48 m with the defaults: at 2.4 m since the last loop
        // closure ALCv2 does not ask; at 2.5 m it does. A schedule asks
        // whatever the distance.
        let (world, config) = room(&[]);
        for (threshold, since, calls) in [
            (Threshold::Rule, 2.4, 0),
            (Threshold::Rule, 2.5, 1),
            (Threshold::Schedule(1.0, 1.0, 1.0), 0.0, 1),
        ] {
            let config = SimConfig { threshold_distance: threshold, ..config.clone() };
            let strategy = if threshold == Threshold::Rule { Strategy::AlcV2RuleDistance } else { Strategy::AlcV2Distance };
            let mut sim = exploring(&world, &config, strategy, since);
            let mut planner = Counting(0);
            sim.maybe_go_back(&mut planner).unwrap();
            assert_eq!(planner.0, calls, "{threshold:?} at {since} m");
        }
    }

    #[test]
    fn targets_that_closed_nothing_are_excluded_in_the_next_request() {
        let (world, config) = room(&[]);
        let mut sim = exploring(&world, &config, Strategy::AlcV2NeighborDOpt, 20.0);
        assert!(sim.trigger_request().excluded.is_empty());
        // The end of a turn at a target that closed no loop.
        sim.alc_target = Some((Point2::new(3.0, 4.0), sim.loop_closures()));
        sim.mode = Mode::Rotate { remaining: 0.0, lighthouse: None };
        sim.arrived();
        let excluded = sim.trigger_request().excluded;
        assert_eq!(excluded.len(), 1);
        assert_eq!(excluded[0].center, Some(proto::Point2D { x: 3.0, y: 4.0 }));
        assert_eq!(excluded[0].radius, config.failed_target_radius);
        // Within the protocol's limit: the most recent ones.
        let limit = proto::limits::MAX_EXCLUDED_AREAS;
        sim.failed_targets.extend((0..limit + 5).map(|k| Point2::new(k as f64, 0.0)));
        let excluded = sim.trigger_request().excluded;
        assert_eq!(excluded.len(), limit);
        assert_eq!(excluded.last().and_then(|a| a.center), Some(proto::Point2D { x: (limit + 4) as f64, y: 0.0 }));
    }

    #[test]
    fn the_robot_never_sends_the_world_s_loop_closure_law() {
        // P_LC's c_l and c_v are the service's defaults for every strategy:
        // the robot does not know how its world accepts loop closures.
        let (world, config) = room(&[]);
        for strategy in [Strategy::AlcV2Distance, Strategy::AlcV2NeighborDOpt, Strategy::AlcV2RuleDistance, Strategy::AlcV2RuleNeighborDOpt] {
            let mut sim = exploring(&world, &config, strategy, 20.0);
            sim.last_closure_time = 90.0;
            sim.last_alc_done = 40.0;
            let request = sim.trigger_request();
            let p = request.parameters.unwrap();
            assert_eq!((p.loop_closure_length_scale, p.view_score_gain), (None, None), "{}", strategy.name());
            assert_eq!(p.metric, strategy.metric() as i32);
            if strategy.is_rule() {
                // Our extension: a constant θ and, with Neighbor
                // D-optimality, the SLAM's own closure covariance; time since
                // the later of a loop closure and the last trip.
                let s = p.trigger_schedule.unwrap();
                assert_eq!(s.initial, s.floor);
                assert_eq!(p.closure_noise.is_some(), strategy == Strategy::AlcV2RuleNeighborDOpt);
                assert_eq!(request.seconds_since_last_loop_closure, 10.0);
            } else {
                // The paper's: the service's schedule, falling with the time
                // since the last active loop closure (Sec. VI-A).
                assert!(p.trigger_schedule.is_none() && p.closure_noise.is_none());
                assert_eq!(request.seconds_since_last_loop_closure, 60.0);
            }
        }
    }

    /// Always triggers, at a target `distance` m away with reduction `du`.
    struct Offering {
        distance: f64,
        du: f64,
    }

    impl Planner for Offering {
        fn should_trigger(&mut self, _: proto::ShouldTriggerRequest) -> Result<proto::ShouldTriggerResponse, String> {
            let target = proto::Candidate {
                representative_pose: Some(proto::Pose2D { x: 5.0 + self.distance, y: 5.0, yaw: 0.0 }),
                map_distance: Some(self.distance),
                uncertainty_reduction: Some(self.du),
                ..Default::default()
            };
            Ok(proto::ShouldTriggerResponse {
                trigger: true,
                threshold: 0.0,
                uncertainty_reduction: Some(self.du),
                plan: Some(proto::ComputeTargetResponse {
                    outcome: Some(proto::compute_target_response::Outcome::Target(target)),
                    path: vec![proto::Point2D { x: 5.0, y: 5.0 }, proto::Point2D { x: 5.0 + self.distance, y: 5.0 }],
                    ..Default::default()
                }),
            })
        }
    }

    #[test]
    fn the_rule_goes_back_only_when_the_trip_removes_more_than_it_drives() {
        // A target 2 m away: the drive there and back is 4 m of odometry.
        // With the distance metric the gain of closing 4 m is 4 m, so a
        // reduction of 3.9 m is refused and 4.1 m accepted; with the factor
        // at 0 any reduction the service triggers on is taken.
        let (world, config) = room(&[]);
        // Past the overdue horizon (14.03 m since the last loop closure at
        // acceptance 1/2) any trip is taken.
        assert!((config.overdue_horizon() - 14.0278).abs() < 1e-3);
        for (factor, du, since, goes) in [(2.0, 3.9, 10.0, false), (2.0, 4.1, 10.0, true), (0.0, 0.1, 10.0, true), (2.0, 3.9, 14.1, true)] {
            let config = SimConfig { trip_cost_factor: factor, ..config.clone() };
            let mut sim = exploring(&world, &config, Strategy::AlcV2RuleDistance, since);
            sim.maybe_go_back(&mut Offering { distance: 2.0, du }).unwrap();
            assert_eq!(matches!(sim.mode, Mode::GoBack { .. }), goes, "factor {factor}, ΔU {du}, {since} m since the last loop closure");
            if goes {
                // The start is drawn where the optimized graph puts it: it
                // moves with the keyframe before it.
                assert_eq!(sim.trigger_points.len(), 1);
                sim.keyframes[0].estimate = Isometry2::new(Vector2::new(6.0, 5.0), 0.0);
                let drawn = sim.result().trigger_points;
                assert!((drawn[0] - Point2::new(6.0, 5.0)).norm() < 1e-9, "{drawn:?}");
            }
        }
        // Neighbor D-optimality is not checked (its ΔU falls with travel
        // already): what the service triggers on is taken. The gain of
        // closing 4 m of drift (what the check would have asked). Σ(4) =
        // [[0.0016, 0, 0], [0, 0.0016 + 0.0016·64/3, 0.0128], [0, 0.0128,
        // 0.0064]] = Σyy 0.0357333; with Σ_l = diag(0.0009, 0.0009,
        // 0.0001): (1 + 1.77778)·((1 + 39.7037)(1 + 64) − 0.0128²/9e-8)
        // = 2.77778 · (2645.741 − 1820.444) = 2292.49, ln/3 = 2.5791.
        let gain = config.rule_gain(proto::UncertaintyMetric::NeighborDOpt, 4.0);
        assert!((gain - 2292.49f64.ln() / 3.0).abs() < 1e-4, "{gain}");
        assert_eq!(config.rule_gain(proto::UncertaintyMetric::Distance, 4.0), 4.0);
        assert_eq!(config.rule_gain(proto::UncertaintyMetric::NeighborDOpt, 0.0), 0.0);
        for du in [0.01, gain - 0.01, gain + 0.01] {
            let mut sim = exploring(&world, &config, Strategy::AlcV2RuleNeighborDOpt, 10.0);
            sim.maybe_go_back(&mut Offering { distance: 2.0, du }).unwrap();
            assert!(matches!(sim.mode, Mode::GoBack { .. }), "Neighbor ΔU {du}");
        }
        let bad = SimConfig { trip_cost_factor: -1.0, ..config.clone() };
        assert!(matches!(Simulation::new(&world, bad, Strategy::AlcV2Distance, 1), Err(SimError::Config(_))));
    }

    #[test]
    fn densify_keeps_the_corners_and_bounds_the_spacing() {
        let path = [Point2::new(0.0, 0.0), Point2::new(2.0, 0.0), Point2::new(2.0, 1.0)];
        let d = densify(&path, 0.5);
        assert_eq!(d.first(), Some(&path[0]));
        assert!(d.contains(&path[1]) && d.last() == Some(&path[2]));
        assert!(d.windows(2).all(|w| (w[1] - w[0]).norm() <= 0.5 + 1e-12));
    }

    #[test]
    fn odometry_noise_is_a_random_walk_with_the_configured_sigma() {
        // One metre in 100 steps of 1 cm: the heading error's standard
        // deviation over many runs is sigma_h · sqrt(1 m).
        let truth = alc_formats::grid_from_proto(alc_scenarios::walled_grid(40.0, 40.0, 0.1, &[]));
        let config = SimConfig::default();
        let truth = World::new(&truth, config.planning_radius(), &Default::default()).unwrap();
        let mut errors = Vec::new();
        for seed in 0..400 {
            let mut sim = Simulation::new(&truth, config.clone(), Strategy::NoAlc, seed).unwrap();
            sim.true_pose = Isometry2::new(Vector2::new(20.0, 20.0), 0.0);
            sim.est_pose = sim.true_pose;
            for _ in 0..100 {
                assert!(sim.drive(0.01, 0.0));
            }
            errors.push(wrap(sim.true_pose.rotation.angle() - sim.est_pose.rotation.angle()));
        }
        let sd = (errors.iter().map(|e| e * e).sum::<f64>() / errors.len() as f64).sqrt();
        let expected = config.odometry_sigma[2];
        assert!((sd - expected).abs() < 0.15 * expected, "heading sd {sd} vs {expected}");
    }
}
