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
