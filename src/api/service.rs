//! The tonic service: validation and planning run on the blocking pool, off
//! the async runtime's worker threads, and stop when the request is dropped
//! (its deadline expired or its client went away).

use crate::api::state::{Digest, GraphState, MapState, StateCache, Tenant};
use crate::api::{convert, response};

use alc_core::cancel::{Cancel, CancelOnDrop};
use alc_core::candidates::WorkLimits;
use crate::proto::{self, active_loop_closure_server::ActiveLoopClosure};
use std::sync::Arc;

use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tonic::{Request, Response, Status};

/// Per-request limits, checked before the work they bound. Each is a flag
/// and an environment variable of `alc-server`; a request past one gets
/// `RESOURCE_EXHAUSTED` naming the field and the flag.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Limits {
    /// Most grid cells (`width × height`) a request may carry.
    pub max_grid_cells: u64,
    /// Most keyframes a request's graph may carry.
    pub max_keyframes: usize,
    /// Most edges a request's graph may carry.
    pub max_edges: usize,
    /// Most lighthouses a request may carry.
    pub max_lighthouses: usize,
    /// Most rectangles a map update may carry.
    pub max_map_patches: usize,
    /// Most keyframe ids one lighthouse may name.
    pub max_lighthouse_keyframes: usize,
    /// Most candidates `N_τ` (checked after the graph distances, before any
    /// cluster is built).
    pub max_candidates: usize,
    /// Most cluster members `Σ |V(τ)|` over all candidates (construction
    /// stops as soon as the count passes it).
    pub max_cluster_members: usize,
    /// Member keyframe ids reported per candidate (`member_count` always
    /// gives the full count).
    pub max_member_ids: usize,
    /// Largest response, bytes: a request whose response could be larger
    /// is refused before the search.
    pub max_response_bytes: usize,
}

impl Default for Limits {
    /// 4096 × 4096 cells, 200,000 keyframes, 1,000,000 edges, 10,000
    /// lighthouses of up to 1,000 keyframes, 100,000 map update
    /// rectangles, 100,000 candidates holding
    /// 16,777,216 members, 1,000 member ids per candidate, 64 MiB responses:
    /// far beyond a building, well within the default message size.
    fn default() -> Self {
        let work = WorkLimits::default();
        Self {
            max_grid_cells: 4096 * 4096,
            max_keyframes: 200_000,
            max_edges: 1_000_000,
            max_lighthouses: 10_000,
            max_map_patches: 100_000,
            max_lighthouse_keyframes: 1_000,
            max_candidates: work.max_candidates,
            max_cluster_members: work.max_cluster_members,
            max_member_ids: 1_000,
            max_response_bytes: alc_wire::MAX_MESSAGE_BYTES,
        }
    }
}

impl Limits {
    /// The limits of candidate construction.
    pub fn work(&self) -> WorkLimits {
        WorkLimits { max_candidates: self.max_candidates, max_cluster_members: self.max_cluster_members }
    }
}

/// What the per-request limits look at, counted either on a decoded
/// request or on its undecoded wire bytes, so that both refuse the same
/// requests with the same message ([`Limits::refusal`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RequestCounts {
    /// The map's `width`, `height` and the cells actually sent (the length
    /// of `data`), when the request has a map.
    pub map: Option<(u32, u32, u64)>,
    /// Keyframes of the graph.
    pub keyframes: usize,
    /// Edges of the graph.
    pub edges: usize,
    /// Lighthouses.
    pub lighthouses: usize,
    /// The first lighthouse naming more than
    /// [`Limits::max_lighthouse_keyframes`] ids: its index and its count.
    pub long_lighthouse: Option<(usize, usize)>,
    /// Rectangles of a map update.
    pub patches: usize,
}

impl Limits {
    /// Why a request of these counts is refused (the message of its
    /// `RESOURCE_EXHAUSTED`, naming the field and the flag), or `None`
    /// within the limits. The first limit passed, in a fixed order: map,
    /// keyframes, edges, lighthouses, one lighthouse's ids.
    pub fn refusal(&self, c: &RequestCounts) -> Option<String> {
        // The cells actually sent: a width × height that does not match
        // them is malformed, and validation says so (INVALID_ARGUMENT).
        if let Some((width, height, cells)) = c.map
            && cells > self.max_grid_cells
        {
            return Some(format!(
                "map: {width} × {height} = {cells} cells is more than this server accepts ({}, set by --max-grid-cells)",
                self.max_grid_cells
            ));
        }
        if c.keyframes > self.max_keyframes {
            return Some(format!(
                "graph.keyframes: {} keyframes is more than this server accepts ({}, set by --max-keyframes)",
                c.keyframes, self.max_keyframes
            ));
        }
        if c.edges > self.max_edges {
            return Some(format!(
                "graph.edges: {} edges is more than this server accepts ({}, set by --max-edges)",
                c.edges, self.max_edges
            ));
        }
        if c.lighthouses > self.max_lighthouses {
            return Some(format!(
                "lighthouses: {} lighthouses is more than this server accepts ({}, set by --max-lighthouses)",
                c.lighthouses, self.max_lighthouses
            ));
        }
        if c.patches > self.max_map_patches {
            return Some(format!(
                "map_update.patches: {} rectangles is more than this server accepts ({}, set by --max-map-patches); send the full map",
                c.patches, self.max_map_patches
            ));
        }
        if let Some((i, ids)) = c.long_lighthouse
            && ids > self.max_lighthouse_keyframes
        {
            return Some(format!(
                "lighthouses[{i}].keyframe_ids: {ids} keyframes is more than this server accepts per lighthouse ({}, set by --max-lighthouse-keyframes)",
                self.max_lighthouse_keyframes
            ));
        }
        None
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

impl From<proto::ComputeTargetRequest> for Parts {
    fn from(r: proto::ComputeTargetRequest) -> Self {
        Self {
            graph: r.graph,
            graph_update: r.graph_update,
            map: r.map,
            map_update: r.map_update,
            traversability: r.traversability,
            lighthouses: r.lighthouses,
            parameters: r.parameters,
            graph_only: r.graph_only,
            excluded: r.excluded,
        }
    }
}

impl Parts {
    fn from_should_trigger(r: proto::ShouldTriggerRequest) -> (Self, f64) {
        let seconds = r.seconds_since_last_loop_closure;
        let parts = Self {
            graph: r.graph,
            graph_update: r.graph_update,
            map: r.map,
            map_update: r.map_update,
            traversability: r.traversability,
            lighthouses: r.lighthouses,
            parameters: r.parameters,
            graph_only: r.graph_only,
            excluded: r.excluded,
        };
        (parts, seconds)
    }

    /// What the request carries itself, as the limits count it.
    pub(crate) fn carried(&self, max_lighthouse_keyframes: usize) -> RequestCounts {
        let g = self.graph.as_ref();
        let u = self.graph_update.as_ref();
        let added_lighthouses = u.map_or(&[][..], |u| &u.added_lighthouses[..]);
        let all_lighthouses = self.lighthouses.iter().chain(added_lighthouses);
        RequestCounts {
            map: self.map.as_ref().map(|m| (m.width, m.height, m.data.len() as u64)),
            keyframes: g.map_or(0, |g| g.keyframes.len())
                + u.map_or(0, |u| u.added_keyframes.len() + u.updated_keyframes.len() + moves(u)),
            edges: g.map_or(0, |g| g.edges.len()) + u.map_or(0, |u| u.added_edges.len()),
            lighthouses: self.lighthouses.len() + added_lighthouses.len(),
            long_lighthouse: all_lighthouses
                .enumerate()
                .find(|(_, lh)| lh.keyframe_ids.len() > max_lighthouse_keyframes)
                .map(|(i, lh)| (i, lh.keyframe_ids.len())),
            patches: self.map_update.as_ref().map_or(0, |m| m.patches.len()),
        }
    }
}

/// Entries of an update's `moved_planar`: its longest column.
fn moves(u: &proto::GraphUpdate) -> usize {
    u.moved_planar.as_ref().map_or(0, |m| m.ids.len().max(m.x_xor.len()).max(m.y_xor.len()).max(m.yaw_xor.len()))
}

/// The cached states a request builds on, looked up before admission.
struct Bases {
    map: Option<Arc<MapState>>,
    graph: Option<Arc<GraphState>>,
}

/// `FAILED_PRECONDITION` for a reference the cache does not hold, with the
/// ErrorInfo a client resends on.
fn not_held(field: &str, what: &str, digest: &str, reason: &str) -> Status {
    use tonic_types::{ErrorDetails, StatusExt};
    let metadata = std::collections::HashMap::from([("field".to_owned(), field.to_owned()), ("digest".to_owned(), digest.to_owned())]);
    let details = ErrorDetails::with_error_info(reason, alc_wire::status::ERROR_DOMAIN, metadata);
    Status::with_error_details(
        tonic::Code::FailedPrecondition,
        format!(
            "{field}: this server does not hold the {what} {digest} (evicted from its cache, sent to another replica, or \
             lost in a restart); send the full {what} instead"
        ),
        details,
    )
}

fn exhausted(message: String) -> Status {
    Status::resource_exhausted(message)
}

/// The `alc.v1.ActiveLoopClosure` service. Every request carries its
/// state in full or as updates of states in the cache ([`StateCache`]),
/// which only saves work: the answers never depend on it. Clones share the
/// job slots, the memory budget and the cache.
#[derive(Clone, Debug)]
pub struct AlcService {
    limits: Limits,
    /// One permit per planning job: held by the blocking work itself, so a
    /// job that outlives its request still holds its slot until it stops.
    jobs: Arc<Semaphore>,
    memory: Arc<MemoryBudget>,
    cache: Arc<StateCache>,
    metrics: crate::metrics::Metrics,
}

impl Default for AlcService {
    fn default() -> Self {
        Self::new(Limits::default())
    }
}

impl AlcService {
    /// The service with these per-request limits, one job per CPU and the
    /// default memory budget.
    pub fn new(limits: Limits) -> Self {
        let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
        Self::with_resources(limits, cpus, MemoryBudget::default_bytes())
    }

    /// The service with `jobs` planning jobs at once and `memory_bytes` of
    /// working memory shared by the requests in flight.
    pub fn with_resources(limits: Limits, jobs: usize, memory_bytes: u64) -> Self {
        Self {
            limits,
            jobs: Arc::new(Semaphore::new(jobs.max(1))),
            memory: Arc::new(MemoryBudget::new(memory_bytes)),
            cache: Arc::new(StateCache::default()),
            metrics: crate::metrics::Metrics::new(),
        }
    }

    /// The service counting its running jobs in `metrics` (its cache
    /// counts where it was made to, see [`StateCache::counted_in`]).
    pub fn with_metrics(mut self, metrics: crate::metrics::Metrics) -> Self {
        self.metrics = metrics;
        self
    }

    /// The registry the service counts its running jobs in.
    pub fn metrics(&self) -> &crate::metrics::Metrics {
        &self.metrics
    }

    /// The service keeping recent maps and graph states in `cache`.
    pub fn with_cache(mut self, cache: StateCache) -> Self {
        self.cache = Arc::new(cache);
        self
    }

    /// The cache of maps and graph states.
    pub fn cache(&self) -> &StateCache {
        &self.cache
    }

    /// `RESOURCE_EXHAUSTED`, naming the field, when the request is larger
    /// than the limits: cheap checks on the decoded sizes (O(lighthouses)),
    /// so an oversized request costs no validation or planning. The server
    /// refuses the same requests, with the same words, from the wire bytes
    /// before decoding (`crate::server::wire`); this check stays for
    /// in-process callers of the service.
    fn check_limits(&self, counts: &RequestCounts) -> Result<(), Status> {
        self.limits.refusal(counts).map_or(Ok(()), |message| Err(exhausted(message)))
    }

    /// The cached states the request's updates name: `INVALID_ARGUMENT`
    /// when the request is not one full state or update of each,
    /// `FAILED_PRECONDITION` (reason MAP_NOT_FOUND or GRAPH_NOT_FOUND) when
    /// this server does not hold a base. O(1).
    fn bases(&self, tenant: Tenant, p: &Parts) -> Result<Bases, Status> {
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
                Some(self.cache.maps.get(tenant, d).ok_or_else(|| {
                    not_held("map_update.base_digest", "map", &u.base_digest, REASON_MAP_NOT_FOUND)
                })?)
            }
        };
        let graph = match &p.graph_update {
            None => None,
            Some(u) => {
                let d = Digest::parse("graph_update.base_digest", &u.base_digest)?;
                Some(self.cache.graphs.get(tenant, d).ok_or_else(|| {
                    not_held("graph_update.base_digest", "graph", &u.base_digest, REASON_GRAPH_NOT_FOUND)
                })?)
            }
        };
        Ok(Bases { map, graph })
    }

    /// The counts of the state the request makes with its bases, for the
    /// limits, and the working memory it may need.
    fn totals(&self, p: &Parts, bases: &Bases, carried: &RequestCounts) -> (RequestCounts, u64) {
        let mut c = *carried;
        let mut cells = carried.map.map_or(0, |m| m.2);
        if let (Some(b), Some(u)) = (&bases.map, &p.map_update) {
            let (w, h) = b.updated_size(u);
            let total = u64::from(w) * u64::from(h);
            c.map = Some((w, h, total));
            cells = total + u.patches.iter().map(|p| p.data.len() as u64).sum::<u64>();
        }
        let mut ids: usize = p.lighthouses.iter().map(|l| l.keyframe_ids.len()).sum();
        let mut information: usize = p.graph.as_ref().map_or(0, |g| g.edges.iter().map(|e| e.information.len()).sum());
        if let (Some(b), Some(u)) = (&bases.graph, &p.graph_update) {
            let (k, e, l) = b.updated_counts(u);
            c.keyframes = k + u.updated_keyframes.len() + moves(u);
            c.edges = e;
            c.lighthouses = l;
            ids = b.lighthouse_keyframe_ids() + u.added_lighthouses.iter().map(|l| l.keyframe_ids.len()).sum::<usize>();
            information = b.information_values() + u.added_edges.iter().map(|e| e.information.len()).sum::<usize>();
        }
        let memory = estimate_memory_of(c.keyframes, c.edges, cells, ids, information);
        (c, memory)
    }

    /// Admission of a request that passed the limits: its working memory
    /// (estimated from its sizes) from the budget, then a job slot. Both
    /// waits are bounded by the request's deadline, which drops this future.
    async fn admit(&self, bytes: u64) -> Result<Admission, Status> {
        let memory = self.memory.reserve(bytes).await?;
        let job = self.jobs.clone().acquire_owned().await.map_err(|_| Status::unavailable("the server is shutting down"))?;
        Ok(Admission { _job: job, memory })
    }

    /// The limits on what the request carries, its bases, the limits on
    /// the state it makes, admission; then, on the blocking pool with the
    /// admission's permits: validation (and the updates), the cache, the
    /// candidates, the response bound, the search and the response.
    #[allow(clippy::too_many_arguments)]
    async fn plan<Res>(
        &self,
        method: &'static str,
        deadline: Option<std::time::Instant>,
        tenant: Tenant,
        parts: Parts,
        seconds: Option<f64>,
        answer: impl FnOnce(&alc_core::PlanningProblem, f64, alc_core::Decision, &Limits, Digests) -> Result<Res, Status> + Send + 'static,
    ) -> Result<Res, Status>
    where
        Res: Send + 'static,
    {
        let carried = parts.carried(self.limits.max_lighthouse_keyframes);
        let span = request_span(method, &carried, &parts);
        let call = Call::new(method, span.clone(), deadline);
        let admission = async {
            self.check_limits(&carried)?;
            let bases = self.bases(tenant, &parts)?;
            let (totals, memory) = self.totals(&parts, &bases, &carried);
            self.check_limits(&totals)?;
            Ok::<_, Status>((self.admit(memory).await?, bases))
        }
        .await
        .inspect_err(|st| call.failed(st))?;
        let (admission, bases) = admission;
        // Dropping this future (deadline, disconnect) drops the guard, which
        // stops the blocking work at its next check of the token.
        let cancel = Cancel::new();
        let _guard = CancelOnDrop(cancel.clone());
        let limits = self.limits;
        let cache = self.cache.clone();
        let metrics = self.metrics.clone();
        let large = admission.memory.bytes >= TRIM_AFTER_BYTES;
        let dropped_trim = cancel.clone();
        let reply = blocking(move || {
            // Declared first, so dropped last, after the request's working
            // memory: a call whose client is gone (nobody waits for its
            // answer) gives that memory back to the system here.
            let _trim = TrimIfDropped { large, cancel: dropped_trim };
            let mut admission = admission;
            // Declared after the admission, so dropped before it: the job
            // stops counting as running before its slot can go to the next.
            let _running = metrics.job_started();
            let _in_span = span.enter();
            let started = std::time::Instant::now();
            let (problem, seconds, digests) = match resolve(parts, seconds, bases, &cache, tenant, &cancel) {
                Ok(p) => p,
                // A stopped validation is not the client's error.
                Err(_) if cancel.is_cancelled() => {
                    return Err(Status::cancelled("planning stopped: the deadline expired or the client cancelled"));
                }
                Err(e) => {
                    rejected(method, &e);
                    return Err(e.into());
                }
            };
            let prepared = alc_core::Planner::new(&problem)
                .limits(limits.work())
                .cancel(&cancel)
                .started(started)
                .prepare()
                .map_err(|e| plan_failed(method, &problem, e))?;
            let set = &prepared.candidates;
            // The members are known now: their memory joins the reservation,
            // and the response's size is bounded before any search.
            admission.memory.grow(members_memory(set))?;
            let bound = response::size_bound(&problem.graph, &prepared.graph_distance, set, limits.max_member_ids);
            if bound > limits.max_response_bytes {
                return Err(exhausted(format!(
                    "parameters: the response would hold {} candidates with {} member ids, up to {} bytes, more than \
                     this server sends ({}, set by --max-message-bytes); raise parameters.downsample_stride, lower \
                     parameters.max_euclidean_range, or lower --max-member-ids",
                    set.candidates.len(),
                    set.candidates.iter().map(|c| c.members.len().min(limits.max_member_ids)).sum::<usize>(),
                    bound,
                    limits.max_response_bytes
                )));
            }
            let decision = prepared.compute_target().map_err(|e| plan_failed(method, &problem, e));
            // A Neighbor D-optimality call may have kept its factorization
            // with the graph state: the cache counts it from now on.
            if problem.params.metric == alc_core::uncertainty::MetricKind::NeighborDOptimality {
                cache.graphs.reweigh(tenant, digests.graph_key);
            }
            let decision = decision?;
            planned(method, &problem, &decision);
            answer(&problem, seconds, decision, &limits, digests)
        })
        .await;
        // The request's working memory is free now: hand it back to the
        // system, off the answer's path.
        if large {
            tokio::task::spawn_blocking(release_free_memory);
        }
        let reply = reply.inspect_err(|st| call.failed(st))?;
        call.ok();
        Ok(reply)
    }
}

/// The digests of the state a call was planned on, for its response.
pub struct Digests {
    /// The graph state's key in the cache.
    graph_key: Digest,
    /// `map_digest`.
    pub map: String,
    /// `graph_digest`.
    pub graph: String,
}

/// A state a call plans on: built for it, or one the cache holds.
enum State<T> {
    New(T),
    Held(Arc<T>),
}

impl<T> State<T> {
    fn get(&self) -> &T {
        match self {
            State::New(t) => t,
            State::Held(t) => t,
        }
    }
}

/// Whether a graph update changes nothing (it only names the robot).
fn graph_unchanged(u: &proto::GraphUpdate) -> bool {
    let moves = u.moved_planar.as_ref().is_none_or(|m| m.ids.is_empty() && m.x_xor.is_empty() && m.y_xor.is_empty() && m.yaw_xor.is_empty());
    u.added_keyframes.is_empty() && u.added_edges.is_empty() && u.updated_keyframes.is_empty() && u.added_lighthouses.is_empty() && moves
}

/// The request's state, validated and built from its full parts or its
/// updates of the bases, kept in the cache (once all of the request is
/// valid: a refused request leaves the cache as it was), as a planning
/// problem. Also returns the seconds since the last loop closure
/// (ShouldTrigger) and the digests.
fn resolve(
    p: Parts,
    seconds: Option<f64>,
    bases: Bases,
    cache: &StateCache,
    tenant: Tenant,
    cancel: &Cancel,
) -> Result<(alc_core::PlanningProblem, f64, Digests), crate::api::FieldError> {
    use crate::api::FieldError;
    let seconds = match seconds {
        None => 0.0,
        Some(s) => {
            let s = crate::api::error::finite("seconds_since_last_loop_closure", s)?;
            if s < 0.0 {
                return Err(FieldError::new("seconds_since_last_loop_closure", format!("must be >= 0, got {}", crate::api::error::num(s))));
            }
            s
        }
    };
    let mut held_robot = None;
    let graph = match (p.graph, &p.graph_update, &bases.graph) {
        (Some(g), _, _) => State::New(GraphState::new(g, &p.lighthouses, cancel)?),
        // Nothing changed: the held state itself, nothing copied or hashed.
        (None, Some(u), Some(base)) if graph_unchanged(u) => {
            let id = u.robot_keyframe_id.ok_or_else(|| FieldError::new("graph_update.robot_keyframe_id", "required"))?;
            let robot = base
                .index_of(id)
                .ok_or_else(|| FieldError::new("graph_update.robot_keyframe_id", format!("unknown keyframe {id}")))?;
            held_robot = Some(robot);
            State::Held(base.clone())
        }
        (None, Some(u), Some(base)) => State::New(base.update(u, cancel)?),
        _ => return Err(FieldError::new("graph", "required (or graph_update)")),
    };
    if p.graph_only && (p.map.is_some() || p.map_update.is_some()) {
        let field = if p.map.is_some() { "map" } else { "map_update" };
        return Err(FieldError::new(field, "must be unset with graph_only (planning without a map)"));
    }
    let map = match (p.map, &p.map_update, &bases.map) {
        _ if p.graph_only => None,
        (Some(m), _, _) => Some(State::New(MapState::new(convert::occupancy_grid(m).map_err(|e| e.within("map"))?))),
        // The base itself: nothing to build or hash.
        (None, Some(u), Some(base)) if u.resize.is_none() && u.patches.is_empty() => Some(State::Held(base.clone())),
        (None, Some(u), Some(base)) => Some(State::New(base.update(u, cancel)?)),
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
        State::New(m) => cache.maps.insert(tenant, m.digest, Arc::new(m)),
        State::Held(m) => m,
    });
    let graph = match graph {
        State::New(g) => cache.graphs.insert(tenant, g.digest, Arc::new(g)),
        State::Held(g) => g,
    };
    let digests = Digests {
        graph_key: graph.digest,
        map: map.as_ref().map_or_else(String::new, |m| m.digest.to_string()),
        graph: graph.digest.to_string(),
    };
    let problem = alc_core::PlanningProblem {
        graph: graph.graph.with_robot(robot).map_err(|e| crate::api::FieldError::new("graph", format!("inconsistent graph: {e}")))?,
        grid: map.as_ref().map(|m| m.grid.clone()),
        tiles: map.as_ref().map(|m| m.tiles.clone()),
        factors: Some(graph.factors.clone()),
        traversability,
        lighthouses: graph.lighthouses.clone(),
        params,
        excluded,
    };
    Ok((problem, seconds, digests))
}

/// Bytes of working memory a request may need besides its cluster
/// members, from its sizes alone: the decoded graph, its index and adjacency,
/// the graph distances, the map's inflation tiles and search pages, the
/// lighthouses, and (for Neighbor D-optimality) the linearized system and
/// its factor. The coefficients are upper bounds measured by the
/// adversarial bench (`benches/adversarial.rs`), with margin.
pub fn estimate_memory_of(keyframes: usize, edges: usize, cells: u64, lighthouse_ids: usize, information: usize) -> u64 {
    const BASE: u64 = 1 << 20;
    BASE + 400 * keyframes as u64 + 360 * edges as u64 + 24 * cells + 24 * lighthouse_ids as u64 + 160 * information as u64
}

/// Bytes the candidates add: their member pool and their reports.
fn members_memory(set: &alc_core::candidates::CandidateSet) -> u64 {
    4 * set.member_count() as u64 + 512 * set.candidates.len() as u64
}

/// Requests that reserved at least this much working memory return the
/// allocator's free memory to the system when they end (see
/// [`release_free_memory`]).
const TRIM_AFTER_BYTES: u64 = 64 << 20;

/// Returns free heap memory to the system. glibc's allocator keeps freed
/// memory in its arenas (a container limit sees it as used: after a burst
/// of large requests the server held hundreds of MiB it no longer used);
/// `malloc_trim` gives back what is free. A no-op with other allocators.
fn release_free_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu", not(feature = "jemalloc"), not(feature = "mimalloc")))]
    {
        unsafe extern "C" {
            fn malloc_trim(pad: usize) -> i32;
        }
        // SAFETY: malloc_trim only releases free memory of glibc's own
        // arenas; it takes no pointer and is thread-safe.
        unsafe {
            malloc_trim(0);
        }
    }
}

/// Runs [`release_free_memory`] when dropped, for a large call that was
/// cancelled (answered calls trim after their answer is handed over).
struct TrimIfDropped {
    large: bool,
    cancel: Cancel,
}

impl Drop for TrimIfDropped {
    fn drop(&mut self) {
        if self.large && self.cancel.is_cancelled() {
            release_free_memory();
        }
    }
}

/// The permits a request holds while it is planned.
struct Admission {
    _job: OwnedSemaphorePermit,
    memory: Reservation,
}

/// The server-wide budget of working memory (`--max-memory`): a request
/// reserves its estimate before it runs, waiting while others hold the
/// budget, and is refused when its estimate alone is more than the budget.
#[derive(Debug)]
pub struct MemoryBudget {
    /// Permits of [`MemoryBudget::UNIT`] bytes.
    permits: Arc<Semaphore>,
    total_units: u32,
}

impl MemoryBudget {
    /// Bytes per permit.
    pub const UNIT: u64 = 64 * 1024;

    /// A budget of `bytes` (at least one unit, at most 2³² units).
    pub fn new(bytes: u64) -> Self {
        let units = (bytes / Self::UNIT).clamp(1, u64::from(u32::MAX >> 3)) as u32;
        Self { permits: Arc::new(Semaphore::new(units as usize)), total_units: units }
    }

    /// The budget in bytes.
    pub fn bytes(&self) -> u64 {
        u64::from(self.total_units) * Self::UNIT
    }

    /// The default: three quarters of the container's memory limit (cgroup
    /// v2 `memory.max`, or v1 `memory.limit_in_bytes`) when there is one,
    /// else of the machine's memory.
    pub fn default_bytes() -> u64 {
        Self::memory_limit() / 4 * 3
    }

    /// The container's memory limit (cgroup v2 `memory.max`, or v1
    /// `memory.limit_in_bytes`) when there is one, else the machine's
    /// memory, bytes.
    pub fn memory_limit() -> u64 {
        let read = |p: &str| std::fs::read_to_string(p).ok().and_then(|s| s.trim().parse::<u64>().ok());
        let physical = std::fs::read_to_string("/proc/meminfo").ok().and_then(|s| {
            s.lines().find_map(|l| l.strip_prefix("MemTotal:")).and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
        });
        let physical = physical.map_or(8 << 30, |kib| kib * 1024);
        let cgroup = read("/sys/fs/cgroup/memory.max").or_else(|| read("/sys/fs/cgroup/memory/memory.limit_in_bytes"));
        // cgroup v1 reports "no limit" as a huge number.
        cgroup.filter(|&c| c < physical).unwrap_or(physical)
    }

    fn units(bytes: u64) -> u64 {
        bytes.div_ceil(Self::UNIT).max(1)
    }

    fn refused(&self, bytes: u64) -> Status {
        exhausted(format!(
            "the request needs about {} MiB of working memory, more than this server's memory budget ({} MiB, set by --max-memory)",
            bytes.div_ceil(1 << 20),
            self.bytes() >> 20
        ))
    }

    /// Waits until `bytes` of the budget are free and reserves them.
    async fn reserve(self: &Arc<Self>, bytes: u64) -> Result<Reservation, Status> {
        let units = Self::units(bytes);
        if units > u64::from(self.total_units) {
            return Err(self.refused(bytes));
        }
        let permit = self.permits.clone().acquire_many_owned(units as u32).await.map_err(|_| self.refused(bytes))?;
        Ok(Reservation { budget: self.clone(), permit, bytes })
    }
}

/// Part of the [`MemoryBudget`], given back when dropped.
struct Reservation {
    budget: Arc<MemoryBudget>,
    permit: OwnedSemaphorePermit,
    bytes: u64,
}

impl Reservation {
    /// Adds `bytes` to the reservation without waiting (the job already
    /// holds a job slot, and waiting here could deadlock jobs on each
    /// other): `RESOURCE_EXHAUSTED` when the budget has not that much free.
    fn grow(&mut self, bytes: u64) -> Result<(), Status> {
        let units = MemoryBudget::units(bytes);
        let total = self.bytes + bytes;
        if MemoryBudget::units(total) > u64::from(self.budget.total_units) {
            return Err(self.budget.refused(total));
        }
        let more = self.budget.permits.clone().try_acquire_many_owned(units as u32).map_err(|_| {
            exhausted(format!(
                "the request's clusters need {} MiB more working memory and the server's memory budget ({} MiB, \
                 --max-memory) is in use by other requests; retry with backoff",
                bytes.div_ceil(1 << 20),
                self.budget.bytes() >> 20
            ))
        })?;
        self.permit.merge(more);
        self.bytes = total;
        Ok(())
    }
}


/// Runs CPU-bound work on tokio's blocking pool. A panic in it (a bug, never
/// bad input) becomes INTERNAL for this request; the server keeps serving.
async fn blocking<T: Send + 'static>(work: impl FnOnce() -> Result<T, Status> + Send + 'static) -> Result<T, Status> {
    tokio::task::spawn_blocking(work).await.map_err(|e| {
        tracing::error!(error = %e, "planning task failed");
        Status::internal("planning failed unexpectedly")
    })?
}

/// One span per request: its method and size, and (recorded at the end)
/// its outcome as a gRPC status code. Every log line of the request
/// carries these fields.
fn request_span(method: &'static str, c: &RequestCounts, p: &Parts) -> tracing::Span {
    tracing::info_span!(
        "request",
        method,
        keyframes = c.keyframes,
        edges = c.edges,
        cells = c.map.map_or(0, |m| m.2),
        map_update = p.map_update.is_some(),
        graph_update = p.graph_update.is_some(),
        outcome = tracing::field::Empty,
    )
}

/// One call's record: when it ends (answered, refused, or dropped by its
/// deadline or client) it logs a `finished` line in its span and counts in
/// the metrics, exactly once.
struct Call {
    span: tracing::Span,
    method: &'static str,
    started: std::time::Instant,
    finished: std::cell::Cell<bool>,
    deadline: Option<std::time::Instant>,
}

/// When the call's deadline expires, put in the request's extensions by
/// the server's deadline layer, so that a call dropped unanswered is
/// recorded as DEADLINE_EXCEEDED (its deadline passed) or CANCELLED (its
/// client went away first).
#[derive(Clone, Copy, Debug)]
pub struct CallDeadline(pub std::time::Instant);

impl Call {
    fn new(method: &'static str, span: tracing::Span, deadline: Option<std::time::Instant>) -> Self {
        Self { span, method, started: std::time::Instant::now(), finished: std::cell::Cell::new(false), deadline }
    }

    fn finish(&self, code: tonic::Code, error: Option<&str>) {
        if self.finished.replace(true) {
            return;
        }
        crate::metrics::call_finished(self.method, code, self.started.elapsed().as_secs_f64());
        let code = format!("{code:?}");
        self.span.record("outcome", code.as_str());
        match error {
            Some(error) => tracing::info!(parent: &self.span, outcome = code, error, "finished"),
            None => tracing::info!(parent: &self.span, outcome = code, "finished"),
        }
    }

    fn failed(&self, status: &Status) {
        self.finish(status.code(), Some(status.message()));
    }

    fn ok(&self) {
        self.finish(tonic::Code::Ok, None);
    }
}

impl Drop for Call {
    /// Dropped unanswered: the deadline expired or the client went away
    /// (the client sees DEADLINE_EXCEEDED or CANCELLED).
    fn drop(&mut self) {
        if self.deadline.is_some_and(|d| std::time::Instant::now() >= d) {
            self.finish(tonic::Code::DeadlineExceeded, Some("dropped before an answer: the deadline expired"));
        } else {
            self.finish(tonic::Code::Cancelled, Some("dropped before an answer: the client went away"));
        }
    }
}

fn rejected(method: &'static str, e: &crate::api::FieldError) {
    tracing::info!(method, error = %e, "rejected: invalid argument");
}

/// A planning error as a status. The only one today comes from covariance
/// recovery on a graph whose information the client sent: bad input.
/// A candidate limit as `RESOURCE_EXHAUSTED`, naming the parameters that
/// make the candidates and the flag that limits them.
fn too_large(method: &'static str, e: &alc_core::candidates::CandidateError) -> Status {
    use alc_core::candidates::CandidateError;
    let message = match e {
        CandidateError::TooManyCandidates { count, limit } => format!(
            "parameters: {count} candidates pass the filters of Alg. 1, more than this server plans ({limit}, set by \
             --max-candidates); raise parameters.downsample_stride or lower parameters.max_euclidean_range"
        ),
        CandidateError::TooManyMembers { limit, candidates, total, .. } => format!(
            "parameters.cluster_radius: the clusters hold more than {limit} keyframes in all (passed at candidate \
             {candidates} of {total}), more than this server plans (set by --max-cluster-members); lower \
             parameters.cluster_radius or raise parameters.downsample_stride"
        ),
        CandidateError::Cancelled => return Status::cancelled("planning stopped: the deadline expired or the client cancelled"),
    };
    tracing::info!(method, error = %message, "refused: too much work");
    exhausted(message)
}

fn plan_failed(method: &'static str, p: &alc_core::PlanningProblem, e: alc_core::planner::PlanError) -> Status {
    use alc_core::covariance::CovarianceError;
    let e = match e {
        alc_core::planner::PlanError::Covariance(e) => e,
        alc_core::planner::PlanError::Cancelled => {
            tracing::info!(method, "cancelled: deadline expired or client gone");
            return Status::cancelled("planning stopped: the deadline expired or the client cancelled");
        }
        alc_core::planner::PlanError::TooLarge(e) => return too_large(method, &e),
    };
    let kfs = p.graph.keyframes();
    let field: crate::api::FieldError = match e {
        CovarianceError::MissingInformation { edge } => crate::api::FieldError::new(
            format!("graph.edges[{edge}].information"),
            "required when parameters.metric is UNCERTAINTY_METRIC_NEIGHBOR_D_OPT",
        ),
        CovarianceError::Singular { keyframes } => {
            let ids: Vec<u64> = keyframes.iter().map(|&i| kfs[i].id).collect();
            crate::api::FieldError::new(
                "graph",
                format!("the information matrix is singular: keyframes {ids:?} are not constrained by the edges' information"),
            )
        }
        CovarianceError::Unrepresentable { keyframes } => {
            let ids: Vec<u64> = keyframes.iter().map(|&i| kfs[i].id).collect();
            crate::api::FieldError::new(
                "graph",
                format!(
                    "Neighbor D-optimality's ΔU between keyframes {ids:?} is beyond the double range (over 1.8e308): the edges' \
                     information leaves their relative pose almost unconstrained next to parameters.closure_noise; \
                     check the information matrices' scale"
                ),
            )
        }
        CovarianceError::Cancelled => {
            return Status::cancelled("planning stopped: the deadline expired or the client cancelled");
        }
        CovarianceError::Factorization(s) => {
            tracing::error!(method, error = %s, "covariance recovery failed");
            return Status::internal(format!("covariance recovery failed: {s}"));
        }
    };
    rejected(method, &field);
    field.into()
}

fn planned(method: &'static str, p: &alc_core::PlanningProblem, d: &alc_core::Decision) {
    tracing::info!(
        method,
        keyframes = p.graph.keyframes().len(),
        edges = p.graph.edges().len(),
        cells = p.grid.as_ref().map_or(0, |g| g.cells.len()),
        candidates = d.statistics.candidate_count,
        astar_calls = d.statistics.astar_calls,
        cells_expanded = d.statistics.cells_expanded,
        seconds = d.statistics.compute_seconds,
        target = d.target.is_ok(),
        "planned"
    );
}

/// The tenant of a call: its bearer token and client certificate.
fn tenant_of<T>(r: &Request<T>) -> Tenant {
    let token = r.metadata().get("authorization").map(|v| v.as_bytes()).map(|v| v.strip_prefix(b"Bearer ").unwrap_or(v));
    let certs = r.peer_certs();
    let cert = certs.as_ref().and_then(|c| c.first()).map(|c| c.as_ref());
    Tenant::of(token, cert)
}

#[tonic::async_trait]
impl ActiveLoopClosure for AlcService {
    async fn compute_target(
        &self,
        request: Request<proto::ComputeTargetRequest>,
    ) -> Result<Response<proto::ComputeTargetResponse>, Status> {
        let deadline = request.extensions().get::<CallDeadline>().map(|d| d.0);
        let tenant = tenant_of(&request);
        self.plan("ComputeTarget", deadline, tenant, request.into_inner().into(), None, |problem, _, decision, limits, digests| {
            let mut r = response::compute_target_response(&problem.graph, &decision, limits.max_member_ids, limits.max_response_bytes)?;
            r.map_digest = digests.map;
            r.graph_digest = digests.graph;
            Ok(r)
        })
        .await
        .map(Response::new)
    }

    async fn should_trigger(
        &self,
        request: Request<proto::ShouldTriggerRequest>,
    ) -> Result<Response<proto::ShouldTriggerResponse>, Status> {
        let deadline = request.extensions().get::<CallDeadline>().map(|d| d.0);
        let tenant = tenant_of(&request);
        let (parts, seconds) = Parts::from_should_trigger(request.into_inner());
        self.plan("ShouldTrigger", deadline, tenant, parts, Some(seconds), |problem, seconds, decision, limits, digests| {
            let decision = alc_core::planner::trigger_decision(problem, seconds, decision)
                .map_err(|e| plan_failed("ShouldTrigger", problem, e))?;
            tracing::info!(trigger = decision.trigger, threshold = decision.threshold, "trigger decision");
            let mut r = response::should_trigger_response(&problem.graph, &decision, limits.max_member_ids, limits.max_response_bytes)?;
            if let Some(plan) = r.plan.as_mut() {
                plan.map_digest = digests.map;
                plan.graph_digest = digests.graph;
            }
            Ok(r)
        })
        .await
        .map(Response::new)
    }
}
