//! The planning core of *Probabilistic Active Loop Closure for Autonomous
//! Exploration*: plain synchronous Rust over the core's own types.
//!
//! It must not depend on protobuf, tokio, tonic or anything of the wire or
//! the server (its `Cargo.toml` has none of them); the server converts and
//! validates requests into these types. [`compute_target`] and
//! [`should_trigger`] plan with the defaults; a [`Planner`] bounds the work
//! by [`candidates::WorkLimits`], stops it through [`Cancel`], or plans with
//! another metric or probability model.
//!
//! # Example
//!
//! A robot drove three sides of a 4 m square, one keyframe a metre, and
//! stands at the last one, 4 m from where it started but 12 m from it
//! along the graph: going back there closes a loop.
//!
//! ```
//! use alc_core::{
//!     EdgeKind, GraphEdge, Keyframe, OccupancyGrid, PlannerParams, PlanningProblem, Pose, PoseGraph,
//!     Traversability, compute_target, should_trigger,
//! };
//! use nalgebra::{Isometry2, Vector2};
//!
//! // (0, 0) → (4, 0) → (4, 4) → (0, 4).
//! let mut points = Vec::new();
//! points.extend((0..4).map(|k| (k as f64, 0.0)));
//! points.extend((0..4).map(|k| (4.0, k as f64)));
//! points.extend((0..5).map(|k| (4.0 - k as f64, 4.0)));
//! let keyframes: Vec<Keyframe> = points
//!     .iter()
//!     .enumerate()
//!     .map(|(k, &(x, y))| Keyframe { id: k as u64, pose: Pose::Planar(Isometry2::new(Vector2::new(x, y), 0.0)), view_score: 1.0 })
//!     .collect();
//! let edges = (1..keyframes.len()).map(|k| GraphEdge::new(k - 1, k, EdgeKind::Odometry)).collect();
//! let robot = keyframes.len() - 1;
//! let graph = PoseGraph::new(keyframes, edges, robot)?;
//!
//! // A free 7 m × 7 m map around it, 10 cm cells.
//! let grid = OccupancyGrid {
//!     resolution: 0.1,
//!     origin_x: -1.5,
//!     origin_y: -1.5,
//!     origin_yaw: 0.0,
//!     width: 70,
//!     height: 70,
//!     cells: vec![0; 70 * 70],
//! };
//! let problem = PlanningProblem {
//!     graph,
//!     grid: Some(grid.into()),
//!     tiles: None,
//!     factors: None,
//!     traversability: Traversability::default(),
//!     lighthouses: Vec::new(),
//!     params: PlannerParams::default(),
//!     excluded: Vec::new(),
//! };
//!
//! // Alg. 3: the target is the cluster at the start, keyframe 0.
//! let decision = compute_target(&problem)?;
//! let (report, evaluated) = decision.target().expect("a target");
//! assert_eq!(report.candidate.representative, 0);
//! assert_eq!(report.candidate.graph_distance, 12.0);
//! // The map path is at least the straight 4 m, and Eq. 8 gives
//! // ΔU = l_G − l_M.
//! assert!(evaluated.map_distance >= 4.0);
//! assert!((evaluated.score.reduction - (12.0 - evaluated.map_distance)).abs() < 1e-9);
//! // The path leads from the robot to the target.
//! assert_eq!(decision.path.first(), Some(&alc_core::Point2::new(0.0, 4.0)));
//! assert_eq!(decision.path.last(), Some(&alc_core::Point2::new(0.0, 0.0)));
//!
//! // Sec. VI-A: ΔU ≈ 7.9 is below the threshold right after a loop
//! // closure (10 by default) but above it ten minutes later (≈ 2.05).
//! assert!(!should_trigger(&problem, 0.0)?.trigger);
//! assert!(should_trigger(&problem, 600.0)?.trigger);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
//!
//! Each concept lives in the module named after it; the paper column
//! gives its place in the paper where it has one:
//!
//! | concept | paper | file |
//! | --- | --- | --- |
//! | pose graph, graph distance `l(v_r, ·, G)` | Sec. III | [`graph`] |
//! | occupancy grid, obstacle inflation | Sec. III | [`grid`] |
//! | map distance `l(p_r, p_τ, M)` by A* | Sec. III | [`map_distance`] |
//! | candidate construction, its work limits | Alg. 1, Sec. V-A | [`candidates`] |
//! | covariance recovery: linearization, sparse Cholesky, marginals `Σ_-`, closure noise `Σ_{r,v}(l)` | Sec. IV-A.2, Eq. 4 | [`covariance`] |
//! | upper bounds on `Σ_-` along a path and on a local subgraph | — (bounds on Sec. IV-A's `Σ_-`) | [`path_bound`] |
//! | uncertainty reduction `ΔU`: Neighbor D-optimality, distance metric | Eqs. 5-6, Eq. 8 | [`uncertainty`] |
//! | full-graph D-optimality, the reference for Neighbor D-optimality | Eq. 11, Sec. VII-A | [`d_optimality`] |
//! | loop closure probability `P_LC` | Sec. V-B, Eq. 9 | [`probability`] |
//! | reward `R` and its bound `R_ub` | Eq. 10, Sec. V-D.1 | [`reward`] |
//! | branch and bound, exhaustive search | Alg. 2 | [`selection`] |
//! | overall target computation | Alg. 3 | [`planner`] |
//! | trigger threshold | Sec. VI-A | [`trigger`] |
//! | planner parameters and their defaults | — | [`params`] |
//! | cooperative cancellation of a computation | — | [`cancel`] |
//! | disagreement of a graph's poses with its measurements | — | [`consistency`] |

pub mod cancel;
pub mod consistency;
pub mod calibration;
pub mod candidates;
pub mod covariance;
pub mod d_optimality;
pub mod graph;
pub mod grid;
pub mod map_distance;
pub mod params;
pub mod path_bound;
pub mod planner;
pub mod probability;
pub mod reward;
pub mod selection;
pub mod trigger;
pub mod uncertainty;

pub use cancel::Cancel;
pub use candidates::{Candidate, CandidateSource, Lighthouse};
pub use graph::{EdgeKind, GraphEdge, Information, Keyframe, Pose, PoseGraph};
pub use grid::{OccupancyGrid, Traversability};
pub use params::PlannerParams;
pub use planner::{Decision, ExcludedArea, NoTargetReason, Planner, PlanningProblem, compute_target, should_trigger};
pub use selection::{CandidateOutcome, SelectionStrategy};
pub use trigger::{ThresholdSchedule, ThresholdShape};

/// A point on the grid plane, map frame, metres.
pub type Point2 = nalgebra::Point2<f64>;
