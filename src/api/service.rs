//! The tonic service: each handler only turns its request into a planning
//! call (`AlcService::plan`) and the answer back into its response. A
//! call passes the limits, looks up the cached states it names, is
//! admitted ([`crate::api::admission`]), and then validates, resolves and
//! plans on the blocking pool, off the async runtime's threads, until it
//! is answered or its future is dropped (deadline, disconnect).

use crate::api::admission::{self, Resources, members_memory};
use crate::api::call::{Call, CallDeadline, planned, request_span, tenant_of};
use crate::api::limits::{Limits, RequestCounts};
use crate::api::resolve::{CachedBases, Parts, Resolved, Rpc, resolve};
use crate::api::state::{StateCache, Tenant};
use crate::api::status::{exhausted, plan_failed, rejected};
use crate::api::{FieldError, MemoryBudget, calibrate, response};
use crate::metrics::Metrics;
use crate::proto::{self, active_loop_closure_server::ActiveLoopClosure};
use std::sync::Arc;
use tonic::{Request, Response, Status};

/// The `alc.v1.ActiveLoopClosure` service. Every request carries its
/// state in full or as updates of states in the cache ([`StateCache`]),
/// which only saves work: the answers never depend on it. Clones share the
/// job slots, the memory budget, the cache, the graph states' consistency
/// ([`response::ConsistencyMemo`]) and the metrics.
#[derive(Clone, Debug)]
pub struct AlcService {
    limits: Limits,
    resources: Resources,
    cache: Arc<StateCache>,
    consistency: Arc<response::ConsistencyMemo>,
    metrics: Metrics,
}

impl Default for AlcService {
    fn default() -> Self {
        Self::new(Limits::default())
    }
}

/// A planning call's answer, by RPC.
enum Answer {
    ComputeTarget(proto::ComputeTargetResponse),
    ShouldTrigger(proto::ShouldTriggerResponse),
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
            resources: Resources::new(jobs, memory_bytes),
            cache: Arc::new(StateCache::default()),
            consistency: Arc::default(),
            metrics: Metrics::new(),
        }
    }

    /// The service counting its running jobs in `metrics` (its cache
    /// counts where it was made to, see [`StateCache::counted_in`]).
    pub fn with_metrics(mut self, metrics: Metrics) -> Self {
        self.metrics = metrics;
        self
    }

    /// The registry the service counts its running jobs in.
    pub fn metrics(&self) -> &Metrics {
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

    /// The limits on what the request carries, its cached bases, the limits
    /// on the state it makes, admission; then, on the blocking pool as an
    /// admitted job: validation (and the updates), the cache, the
    /// candidates, the response bound, the search and the response.
    async fn plan(&self, rpc: Rpc, deadline: Option<std::time::Instant>, tenant: Tenant, parts: Parts) -> Result<Answer, Status> {
        let method = rpc.method();
        let carried = RequestCounts::carried_by(&parts, self.limits.max_lighthouse_keyframes);
        let span = request_span(method, &carried, &parts);
        let call = Call::new(method, span.clone(), deadline);
        let admitted = async {
            self.check_limits(&carried)?;
            let bases = CachedBases::look_up(&self.cache, tenant, &parts)?;
            let (state, memory) = RequestCounts::of_state(&parts, &bases, &carried);
            self.check_limits(&state)?;
            Ok::<_, Status>((self.resources.admit(memory, deadline).await?, bases))
        }
        .await
        .inspect_err(|st| call.failed(st))?;
        // Dropping this future (deadline, disconnect) drops the guard, which
        // stops the job at its next check of its token.
        let ((job, _cancel_on_drop), bases) = admitted;
        let (limits, cache, consistency) = (self.limits, self.cache.clone(), self.consistency.clone());
        let reply = admission::run(job, &self.metrics, move |job| {
            let _in_span = span.enter();
            let started = std::time::Instant::now();
            let cancel = job.cancel().clone();
            let Resolved { problem, rpc, digests } = match resolve(parts, rpc, bases, &cache, tenant, &cancel) {
                Ok(r) => r,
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
            job.grow_memory(members_memory(set))?;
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
            let (max_ids, max_bytes) = (limits.max_member_ids, limits.max_response_bytes);
            let consistency = consistency.of(tenant, digests.graph_key, &problem.graph);
            match rpc {
                Rpc::ComputeTarget => {
                    let mut r = response::compute_target_response_with(&problem.graph, &decision, consistency, max_ids, max_bytes)?;
                    r.map_digest = digests.map;
                    r.graph_digest = digests.graph;
                    Ok(Answer::ComputeTarget(r))
                }
                Rpc::ShouldTrigger { seconds_since_last_loop_closure } => {
                    let decision = alc_core::planner::trigger_decision(&problem, seconds_since_last_loop_closure, decision)
                        .map_err(|e| plan_failed(method, &problem, e))?;
                    tracing::info!(trigger = decision.trigger, threshold = decision.threshold, "trigger decision");
                    let mut r = response::should_trigger_response_with(&problem.graph, &decision, consistency, max_ids, max_bytes)?;
                    if let Some(plan) = r.plan.as_mut() {
                        plan.map_digest = digests.map;
                        plan.graph_digest = digests.graph;
                    }
                    Ok(Answer::ShouldTrigger(r))
                }
            }
        })
        .await
        .inspect_err(|st| call.failed(st))?;
        call.ok();
        Ok(reply)
    }
}

/// The deadline the server's deadline layer put in the request's
/// extensions, if any.
fn deadline_of<T>(request: &Request<T>) -> Option<std::time::Instant> {
    request.extensions().get::<CallDeadline>().map(|d| d.0)
}

#[tonic::async_trait]
impl ActiveLoopClosure for AlcService {
    async fn compute_target(
        &self,
        request: Request<proto::ComputeTargetRequest>,
    ) -> Result<Response<proto::ComputeTargetResponse>, Status> {
        let (deadline, tenant) = (deadline_of(&request), tenant_of(&request));
        match self.plan(Rpc::ComputeTarget, deadline, tenant, request.into_inner().into()).await? {
            Answer::ComputeTarget(r) => Ok(Response::new(r)),
            Answer::ShouldTrigger(_) => Err(Status::internal("planning answered another RPC")),
        }
    }

    async fn should_trigger(
        &self,
        request: Request<proto::ShouldTriggerRequest>,
    ) -> Result<Response<proto::ShouldTriggerResponse>, Status> {
        let (deadline, tenant) = (deadline_of(&request), tenant_of(&request));
        let (parts, rpc) = Parts::from_should_trigger(request.into_inner());
        match self.plan(rpc, deadline, tenant, parts).await? {
            Answer::ShouldTrigger(r) => Ok(Response::new(r)),
            Answer::ComputeTarget(_) => Err(Status::internal("planning answered another RPC")),
        }
    }

    async fn calibrate_loop_closure(
        &self,
        request: Request<proto::CalibrateLoopClosureRequest>,
    ) -> Result<Response<proto::CalibrateLoopClosureResponse>, Status> {
        let deadline = deadline_of(&request);
        Ok(Response::new(self.calibrate(deadline, request.into_inner()).await?))
    }
}

impl AlcService {
    /// The limits on attempts and members, admission with the memory they
    /// need ([`calibrate::memory_of`]), then on the blocking pool:
    /// validation and the fit ([`alc_core::calibration::calibrate`]),
    /// stopped at its next check when the call's future is dropped. The
    /// server refuses the same oversized requests, with the same words,
    /// from the wire bytes before decoding
    /// ([`crate::server::wire::scan_attempts`]); the check here stays for
    /// in-process callers.
    async fn calibrate(&self, deadline: Option<std::time::Instant>, request: proto::CalibrateLoopClosureRequest) -> Result<proto::CalibrateLoopClosureResponse, Status> {
        const METHOD: &str = "CalibrateLoopClosure";
        let attempts = request.attempts.len();
        let members: usize = request.attempts.iter().map(|a| a.members.len()).sum();
        let span = tracing::info_span!("request", method = METHOD, attempts, members, outcome = tracing::field::Empty);
        let call = Call::new(METHOD, span.clone(), deadline);
        let admitted = async {
            if let Some(message) = self.limits.attempts_refusal(attempts, members) {
                return Err(exhausted(message));
            }
            self.resources.admit(calibrate::memory_of(attempts, members), deadline).await
        }
        .await
        .inspect_err(|st| call.failed(st))?;
        let (job, _cancel_on_drop) = admitted;
        let reply = admission::run(job, &self.metrics, move |job| {
            let _in_span = span.enter();
            let cancel = job.cancel().clone();
            let (attempts, prior) = calibrate::attempts_and_prior(&request).inspect_err(|e| rejected(METHOD, e))?;
            drop(request);
            match alc_core::calibration::calibrate(&attempts, &prior, &cancel) {
                Ok(c) => {
                    tracing::info!(model = ?c.model, view_score_gain = c.fit.view_score_gain, length_scale = c.fit.length_scale, "calibrated");
                    Ok(calibrate::response(&c))
                }
                Err(alc_core::calibration::CalibrationError::Cancelled) => {
                    Err(Status::cancelled("calibration stopped: the deadline expired or the client cancelled"))
                }
                // Validated above: a field the core still refuses is named as it names it.
                Err(alc_core::calibration::CalibrationError::Invalid { field, message }) => Err(FieldError::new(field, message).into()),
            }
        })
        .await
        .inspect_err(|st| call.failed(st))?;
        call.ok();
        Ok(reply)
    }
}
