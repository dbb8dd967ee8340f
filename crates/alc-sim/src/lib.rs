//! `alc-sim`: a seeded 2D simulation of robots exploring a ground-truth ROS
//! map, with the alc service in the loop as a robot would call it.
//!
//! * [`sensor`] — the narrow depth sensor, ray-cast against the true map,
//!   and the view score.
//! * [`mapping`] — the robot's occupancy grid from scans at estimated
//!   poses; map quality measures.
//! * [`optimize`] — SE(2) pose-graph optimization (Levenberg–Marquardt over
//!   the service's sparse Cholesky).
//! * [`align`] — trajectory alignment and absolute trajectory error.
//! * [`world`] — the ground truth as the robot's world: unknown is solid,
//!   SLAM speckle and one-cell gaps cleaned, the reachable free area.
//! * [`robot`] — the two simulated robots and every constant of the
//!   world, with the real system each comes from.
//! * [`closure`] — loop-closure detection as ORB-SLAM2 and slam_toolbox
//!   gate it.
//! * [`explore`] — one robot: drift, SLAM, frontier exploration, the
//!   strategies.
//! * [`experiment`] — many runs: CSV, plots, summary.
//! * [`learning`] — robots that learn `P_LC` from their attempts against
//!   the service's defaults, paired by map and seed.
//! * [`plots`] — SVG box plots and maps.
//! * [`stats`] — median, bootstrap interval and Wilcoxon test of paired differences.
//! * [`slam_style`] — SLAM-style variants of a ground-truth map: walls as
//!   unknown borders with scattered hits, speckle, and free space leaking
//!   through doors and windows.
//! * [`traffic`] — requests through an `alc_client::Session`, and what
//!   they cost on the wire.
//! * [`experiments`] — the paper's W100 experiment: Neighbor D-optimality
//!   against the full graph's, sparse and dense.
//!
//! [`SessionPlanner`] sends the robot's requests through an
//! [`alc_client::Session`] (the map and graph by reference to the state the
//! server last answered on, or always in full) and measures what each call
//! cost ([`CallTraffic`]).
//!
//! The `alc-sim` binary runs the server in its own process (the server
//! package is a dependency for that) and calls it over gRPC, through
//! `alc-client`, as a robot would. This crate is the top of the
//! workspace: nothing else may depend on it.

pub mod align;
pub mod closure;
pub mod experiment;
pub mod experiments;
pub mod explore;
pub mod learning;
mod costmap;
mod frontier;
pub mod mapping;
pub mod optimize;
pub mod robot;
pub mod plots;
pub mod slam_style;
pub mod stats;
pub mod sensor;
pub mod traffic;
pub mod world;

use alc_wire as proto;
pub use traffic::{CallTraffic, SessionPlanner, Traffic};

/// [`explore::Planner`] over gRPC: a [`alc_client::Client`] (with its
/// retries) driven from a simulation thread through a runtime handle.
pub struct GrpcPlanner {
    handle: tokio::runtime::Handle,
    client: alc_client::Client,
}

impl std::fmt::Debug for GrpcPlanner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GrpcPlanner").finish_non_exhaustive()
    }
}

impl GrpcPlanner {
    /// Calls go through `client` on the runtime of `handle`. The simulation
    /// must not run on that runtime's own threads (it blocks on each call).
    pub fn new(handle: tokio::runtime::Handle, client: alc_client::Client) -> Self {
        Self { handle, client }
    }
}

impl explore::Planner for GrpcPlanner {
    fn should_trigger(&mut self, request: proto::ShouldTriggerRequest) -> Result<proto::ShouldTriggerResponse, String> {
        self.handle.block_on(self.client.should_trigger(request)).map_err(|s| format!("ShouldTrigger: {:?}: {}", s.code(), s.message()))
    }
}
