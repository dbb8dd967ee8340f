//! From a request to a planning problem: the request's parts, the cached
//! states its updates name, and `resolve`, which validates everything
//! and builds the problem the core plans on. The server and in-process
//! callers (benches, the CLI's tests, the scenarios) take this one path.

use crate::api::convert;
use crate::api::error::{Checked, FieldError, finite, num};
use crate::api::state::{Digest, GraphState, MapState, StateCache, Tenant};
use crate::proto;
use alc_core::cancel::Cancel;
use alc_core::PlanningProblem;
use std::sync::Arc;
use tonic::Status;

/// Which RPC a planning call is, with its own fields.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Rpc {
    /// `ComputeTarget`: where to go.
    ComputeTarget,
    /// `ShouldTrigger`: whether to go now.
    ShouldTrigger {
        /// `seconds_since_last_loop_closure`, s.
        seconds_since_last_loop_closure: f64,
    },
}

impl Rpc {
    /// The method's name, as logs and metrics label it.
    pub fn method(&self) -> &'static str {
        match self {
            Rpc::ComputeTarget => "ComputeTarget",
            Rpc::ShouldTrigger { .. } => "ShouldTrigger",
        }
    }

    /// The RPC with its fields checked: seconds finite and >= 0.
    fn validated(self) -> Checked<Self> {
        const FIELD: &str = "seconds_since_last_loop_closure";
        match self {
            Rpc::ComputeTarget => Ok(self),
            Rpc::ShouldTrigger { seconds_since_last_loop_closure: s } => {
                let s = finite(FIELD, s)?;
                if s < 0.0 {
                    return Err(FieldError::new(FIELD, format!("must be >= 0, got {}", num(s))));
                }
                Ok(Rpc::ShouldTrigger { seconds_since_last_loop_closure: s })
            }
        }
    }
}

/// What a planning request carries: the state in full or as updates of
/// cached states, and the call's own settings.
#[derive(Debug, Default)]
pub struct Parts {
    /// The full graph, or
    pub graph: Option<proto::PoseGraph>,
    /// an update of a cached graph state.
    pub graph_update: Option<proto::GraphUpdate>,
    /// The full map, or
    pub map: Option<proto::OccupancyGrid>,
    /// an update of a cached map.
    pub map_update: Option<proto::MapUpdate>,
    /// Which cells can be crossed.
    pub traversability: Option<proto::Traversability>,
    /// The lighthouses (with a full graph).
    pub lighthouses: Vec<proto::Lighthouse>,
    /// Planner parameters.
    pub parameters: Option<proto::PlannerParameters>,
    /// Plan without a map.
    pub graph_only: bool,
    /// Areas no target may lie in.
    pub excluded: Vec<proto::ExcludedArea>,
}

/// The [`Parts`] of a planning request: both RPCs' requests carry the same
/// state fields.
macro_rules! parts_of {
    ($r:expr) => {
        Parts {
            graph: $r.graph,
            graph_update: $r.graph_update,
            map: $r.map,
            map_update: $r.map_update,
            traversability: $r.traversability,
            lighthouses: $r.lighthouses,
            parameters: $r.parameters,
            graph_only: $r.graph_only,
            excluded: $r.excluded,
        }
    };
}

impl From<proto::ComputeTargetRequest> for Parts {
    fn from(r: proto::ComputeTargetRequest) -> Self {
        parts_of!(r)
    }
}

impl Parts {
    /// The parts of a ShouldTrigger request, and the RPC with its seconds
    /// since the last loop closure (validated when the request is resolved).
    pub fn from_should_trigger(r: proto::ShouldTriggerRequest) -> (Self, Rpc) {
        let seconds = r.seconds_since_last_loop_closure;
        let parts = parts_of!(r);
        (parts, Rpc::ShouldTrigger { seconds_since_last_loop_closure: seconds })
    }


    /// The planning problem of a request that carries its state in full,
    /// for in-process callers: resolved as the server resolves it
    /// (`resolve`), with a cache that holds nothing. Stops soon after
    /// `cancel` is set, with an error the caller must not report as the
    /// client's. A request naming a cached state (`graph_update`,
    /// `map_update`) is refused: only a server holds states.
    pub fn into_problem(self, rpc: Rpc, cancel: &Cancel) -> Checked<Resolved> {
        for (set, field) in [(self.graph_update.is_some(), "graph_update"), (self.map_update.is_some(), "map_update")] {
            if set {
                return Err(FieldError::new(field, "names a state cached by a server; in process, send the full state"));
            }
        }
        let cache = StateCache::new(0, 0);
        resolve(self, rpc, CachedBases::default(), &cache, Tenant::of(None, None), cancel)
    }
}

/// Validates a ComputeTarget request that carries its state in full (the
/// map cells are moved, not copied): [`Parts::into_problem`], which
/// resolves it as the server does.
pub fn compute_target_problem(r: proto::ComputeTargetRequest) -> Checked<PlanningProblem> {
    Parts::from(r).into_problem(Rpc::ComputeTarget, &Cancel::new()).map(|r| r.problem)
}

/// Validates a ShouldTrigger request that carries its state in full; also
/// returns the seconds since the last active loop closure.
pub fn should_trigger_problem(r: proto::ShouldTriggerRequest) -> Checked<(PlanningProblem, f64)> {
    let (parts, rpc) = Parts::from_should_trigger(r);
    let resolved = parts.into_problem(rpc, &Cancel::new())?;
    let seconds = match resolved.rpc {
        Rpc::ShouldTrigger { seconds_since_last_loop_closure } => seconds_since_last_loop_closure,
        Rpc::ComputeTarget => 0.0,
    };
    Ok((resolved.problem, seconds))
}

/// The cached states a request builds on, looked up before admission.
#[derive(Debug, Default)]
pub(crate) struct CachedBases {
    pub(crate) map: Option<Arc<MapState>>,
    pub(crate) graph: Option<Arc<GraphState>>,
}

impl CachedBases {
    /// The cached states the request's updates name: `INVALID_ARGUMENT`
    /// when the request is not one full state or update of each,
    /// `FAILED_PRECONDITION` (reason MAP_NOT_FOUND or GRAPH_NOT_FOUND) when
    /// `cache` does not hold a base. O(1).
    pub(crate) fn look_up(cache: &StateCache, tenant: Tenant, p: &Parts) -> Result<Self, Status> {
        use alc_wire::status::{REASON_GRAPH_NOT_FOUND, REASON_MAP_NOT_FOUND};
        let invalid = |field: &str, problem: &str| -> Status { crate::api::FieldError::new(field, problem).into() };
        if p.graph.is_some() && p.graph_update.is_some() {
            return Err(invalid("graph_update", "set either graph or graph_update, not both"));
        }
        if p.map.is_some() && p.map_update.is_some() {
            return Err(invalid("map_update", "set either map or map_update, not both"));
        }
        if p.graph_update.is_some() && !p.lighthouses.is_empty() {
            return Err(invalid(
                "lighthouses",
                "must be empty with graph_update: the state holds the lighthouses; add new ones in graph_update.added_lighthouses",
            ));
        }
        let map = match &p.map_update {
            None => None,
            Some(u) => {
                let d = Digest::parse("map_update.base_digest", &u.base_digest)?;
                Some(cache.maps.get(tenant, d).ok_or_else(|| {
                    crate::api::status::not_held("map_update.base_digest", "map", &u.base_digest, REASON_MAP_NOT_FOUND)
                })?)
            }
        };
        let graph = match &p.graph_update {
            None => None,
            Some(u) => {
                let d = Digest::parse("graph_update.base_digest", &u.base_digest)?;
                Some(cache.graphs.get(tenant, d).ok_or_else(|| {
                    crate::api::status::not_held("graph_update.base_digest", "graph", &u.base_digest, REASON_GRAPH_NOT_FOUND)
                })?)
            }
        };
        Ok(Self { map, graph })
    }
}

/// A planning request resolved: its problem, its RPC with validated
/// fields, and the digests of its state.
#[derive(Debug)]
pub struct Resolved {
    /// What the core plans on.
    pub problem: alc_core::PlanningProblem,
    /// The RPC, its fields validated.
    pub rpc: Rpc,
    /// The digests of the state, for the response.
    pub digests: Digests,
}

/// The digests of the state a call was planned on, for its response.
#[derive(Debug)]
pub struct Digests {
    /// The graph state's key in the cache.
    pub(crate) graph_key: Digest,
    /// `map_digest`.
    pub map: String,
    /// `graph_digest`.
    pub graph: String,
}

/// A state a call plans on: built for it from what it sent, or one the
/// cache holds (used as it is).
enum Source<T> {
    Built(T),
    Cached(Arc<T>),
}

impl<T> Source<T> {
    fn get(&self) -> &T {
        match self {
            Source::Built(t) => t,
            Source::Cached(t) => t,
        }
    }
}

/// Whether a graph update changes nothing (it only names the robot).
fn graph_unchanged(u: &proto::GraphUpdate) -> bool {
    let planar = u.moved_planar.as_ref().is_none_or(|m| m.ids.is_empty() && m.x_xor.is_empty() && m.y_xor.is_empty() && m.yaw_xor.is_empty());
    let spatial = u.moved_spatial.as_ref().is_none_or(|m| {
        [&m.ids, &m.x_xor, &m.y_xor, &m.z_xor, &m.qx_xor, &m.qy_xor, &m.qz_xor, &m.qw_xor].iter().all(|c| c.is_empty())
    });
    u.added_keyframes.is_empty() && u.added_edges.is_empty() && u.updated_keyframes.is_empty() && u.added_lighthouses.is_empty() && planar && spatial
}

/// The request's state, validated and built from its full parts or its
/// updates of the bases, kept in the cache (once all of the request is
/// valid: a refused request leaves the cache as it was), as a planning
/// problem, with the RPC's own fields validated and the digests of the
/// state. The one conversion from a request to a problem: the server's,
/// and in-process callers' through [`Parts::into_problem`].
pub(crate) fn resolve(
    p: Parts,
    rpc: Rpc,
    bases: CachedBases,
    cache: &StateCache,
    tenant: Tenant,
    cancel: &Cancel,
) -> Checked<Resolved> {
    let rpc = rpc.validated()?;
    let mut held_robot = None;
    let graph = match (p.graph, &p.graph_update, &bases.graph) {
        (Some(g), _, _) => Source::Built(GraphState::new(g, &p.lighthouses, cancel)?),
        // Nothing changed: the held state itself, nothing copied or hashed.
        (None, Some(u), Some(base)) if graph_unchanged(u) => {
            let id = u.robot_keyframe_id.ok_or_else(|| FieldError::new("graph_update.robot_keyframe_id", "required"))?;
            let robot = base
                .index_of(id)
                .ok_or_else(|| FieldError::new("graph_update.robot_keyframe_id", format!("unknown keyframe {id}")))?;
            held_robot = Some(robot);
            Source::Cached(base.clone())
        }
        (None, Some(u), Some(base)) => Source::Built(base.update(u, cancel)?),
        _ => return Err(FieldError::new("graph", "required (or graph_update)")),
    };
    if p.graph_only && (p.map.is_some() || p.map_update.is_some()) {
        let field = if p.map.is_some() { "map" } else { "map_update" };
        return Err(FieldError::new(field, "must be unset with graph_only (planning without a map)"));
    }
    let map = match (p.map, &p.map_update, &bases.map) {
        _ if p.graph_only => None,
        (Some(m), _, _) => Some(Source::Built(MapState::new(convert::occupancy_grid(m).map_err(|e| e.within("map"))?))),
        // The base itself: nothing to build or hash.
        (None, Some(u), Some(base)) if u.resize.is_none() && u.patches.is_empty() => Some(Source::Cached(base.clone())),
        (None, Some(u), Some(base)) => Some(Source::Built(base.update(u, cancel)?)),
        _ => return Err(FieldError::new("map", "required (or map_update, or graph_only to plan without a map)")),
    };
    let traversability = convert::traversability(p.traversability.unwrap_or_default()).map_err(|e| e.within("traversability"))?;
    let params = convert::parameters(p.parameters.unwrap_or_default()).map_err(|e| e.within("parameters"))?;
    let excluded = convert::excluded_areas(&p.excluded)?;
    let base_edges = p.graph_update.is_some().then(|| bases.graph.as_ref().map_or(0, |g| g.graph.edges().len()));
    convert::information_required(&graph.get().graph, &params, |k| match base_edges {
        None => format!("graph.edges[{k}].information"),
        Some(n) if k < n => format!("graph_update.base_digest: edge {k} of the base state has no information; graph.edges[{k}].information"),
        Some(n) => format!("graph_update.added_edges[{}].information", k - n),
    })?;
    // Everything is valid: keep the new states (an equal one already held
    // is used instead, with what it derived, such as inflated tiles).
    let robot = held_robot.unwrap_or_else(|| graph.get().graph.robot());
    convert::level_holds_robot(&graph.get().graph, robot, &params)?;
    let map = map.map(|map| match map {
        Source::Built(m) => cache.maps.insert(tenant, m.digest, Arc::new(m)),
        Source::Cached(m) => m,
    });
    let graph = match graph {
        Source::Built(g) => cache.graphs.insert(tenant, g.digest, Arc::new(g)),
        Source::Cached(g) => g,
    };
    let digests = Digests {
        graph_key: graph.digest,
        map: map.as_ref().map_or_else(String::new, |m| m.digest.to_string()),
        graph: graph.digest.to_string(),
    };
    let problem = alc_core::PlanningProblem {
        graph: graph.graph.with_robot(robot).map_err(|e| FieldError::new("graph", format!("inconsistent graph: {e}")))?,
        grid: map.as_ref().map(|m| m.grid.clone()),
        tiles: map.as_ref().map(|m| m.tiles.clone()),
        factors: Some(graph.factors.clone()),
        traversability,
        lighthouses: graph.lighthouses.clone(),
        params,
        excluded,
    };
    Ok(Resolved { problem, rpc, digests })
}
