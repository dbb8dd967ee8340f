//! `Session` against a fake server in process that implements the state
//! references as the proto says: it holds every state it answered on by a
//! digest of its content, rebuilds the state of a request from its updates,
//! refuses unknown digests with FAILED_PRECONDITION and the ErrorInfo
//! reason, and can be told to forget or to fail.

use alc_client::{AttemptLog, Client, ClientConfig, RetryPolicy, Session, SessionStats, apply_calibration, proto};
use prost::Message;
use std::collections::HashMap;
use std::hash::{DefaultHasher, Hash, Hasher};
use std::sync::{Arc, Mutex};
use tonic::{Code, Request, Response, Status};
use tonic_types::{ErrorDetails, StatusExt};

use alc_test_support::apply;

/// A state a request arrived with, as the fake server rebuilt it.
#[derive(Clone, Debug, PartialEq)]
struct Seen {
    map: proto::OccupancyGrid,
    graph: proto::PoseGraph,
    lighthouses: Vec<proto::Lighthouse>,
    /// Whether the map and the graph came by reference.
    map_by_reference: bool,
    graph_by_reference: bool,
}

#[derive(Default)]
struct State {
    maps: HashMap<String, proto::OccupancyGrid>,
    graphs: HashMap<String, (proto::PoseGraph, Vec<proto::Lighthouse>)>,
    /// Every state planned on, in order.
    seen: Vec<Seen>,
    /// encoded_len of every request and response.
    request_bytes: u64,
    response_bytes: u64,
    requests: u64,
    /// The next requests fail with these (`None`: answered).
    fail: std::collections::VecDeque<Option<Status>>,
    /// Answer without digests, as a server that keeps no states.
    no_digests: bool,
    /// Every CalibrateLoopClosure request answered.
    calibrations: Vec<proto::CalibrateLoopClosureRequest>,
}

#[derive(Clone, Default)]
struct Fake(Arc<Mutex<State>>);

fn digest(bytes: &[u8]) -> String {
    let mut h = DefaultHasher::new();
    bytes.hash(&mut h);
    format!("fake:{:016x}", h.finish())
}

fn not_found(reason: &str, field: &str) -> Status {
    let details = ErrorDetails::with_error_info(reason, proto::status::ERROR_DOMAIN, HashMap::from([("field".to_string(), field.to_string())]));
    Status::with_error_details(Code::FailedPrecondition, format!("{field}: unknown base digest"), details)
}

impl Fake {
    /// Rebuilds the request's state and answers with its digests.
    #[allow(clippy::too_many_arguments)]
    fn plan(
        &self,
        bytes: usize,
        map: Option<proto::OccupancyGrid>,
        map_update: Option<proto::MapUpdate>,
        graph: Option<proto::PoseGraph>,
        lighthouses: Vec<proto::Lighthouse>,
        graph_update: Option<proto::GraphUpdate>,
    ) -> Result<proto::ComputeTargetResponse, Status> {
        let mut s = self.0.lock().unwrap();
        s.requests += 1;
        s.request_bytes += bytes as u64;
        if let Some(status) = s.fail.pop_front().flatten() {
            return Err(status);
        }
        let (map, map_by_reference) = match (map, map_update) {
            (Some(m), None) => (m, false),
            (None, Some(u)) => {
                let base = s.maps.get(&u.base_digest).ok_or_else(|| not_found(proto::status::REASON_MAP_NOT_FOUND, "map_update.base_digest"))?;
                (apply::apply_map_update(base, &u).map_err(Status::invalid_argument)?, true)
            }
            _ => return Err(Status::invalid_argument("map: exactly one of map and map_update")),
        };
        let ((graph, lighthouses), graph_by_reference) = match (graph, graph_update) {
            (Some(g), None) => ((g, lighthouses), false),
            (None, Some(u)) if lighthouses.is_empty() => {
                let (g, l) = s.graphs.get(&u.base_digest).ok_or_else(|| not_found(proto::status::REASON_GRAPH_NOT_FOUND, "graph_update.base_digest"))?;
                (apply::apply_graph_update(g, l, &u).map_err(Status::invalid_argument)?, true)
            }
            _ => return Err(Status::invalid_argument("graph: exactly one of graph and graph_update, lighthouses only with graph")),
        };
        let map_digest = digest(&map.encode_to_vec());
        let graph_state = proto::PoseGraph { robot_keyframe_id: None, ..graph.clone() };
        let mut graph_bytes = graph_state.encode_to_vec();
        for l in &lighthouses {
            graph_bytes.extend(l.encode_to_vec());
        }
        let graph_digest = digest(&graph_bytes);
        s.maps.insert(map_digest.clone(), map.clone());
        s.graphs.insert(graph_digest.clone(), (graph_state, lighthouses.clone()));
        s.seen.push(Seen { map, graph, lighthouses, map_by_reference, graph_by_reference });
        let (map_digest, graph_digest) = if s.no_digests { (String::new(), String::new()) } else { (map_digest, graph_digest) };
        let response = proto::ComputeTargetResponse {
            outcome: Some(proto::compute_target_response::Outcome::NoTargetReason(proto::NoTargetReason::NoCandidates as i32)),
            map_digest,
            graph_digest,
            ..Default::default()
        };
        Ok(response)
    }
}

#[tonic::async_trait]
impl proto::active_loop_closure_server::ActiveLoopClosure for Fake {
    async fn compute_target(&self, request: Request<proto::ComputeTargetRequest>) -> Result<Response<proto::ComputeTargetResponse>, Status> {
        let r = request.into_inner();
        let response = self.plan(r.encoded_len(), r.map, r.map_update, r.graph, r.lighthouses, r.graph_update)?;
        self.0.lock().unwrap().response_bytes += response.encoded_len() as u64;
        Ok(Response::new(response))
    }

    async fn should_trigger(&self, request: Request<proto::ShouldTriggerRequest>) -> Result<Response<proto::ShouldTriggerResponse>, Status> {
        let r = request.into_inner();
        let plan = self.plan(r.encoded_len(), r.map, r.map_update, r.graph, r.lighthouses, r.graph_update)?;
        let response = proto::ShouldTriggerResponse { trigger: false, threshold: 10.0, uncertainty_reduction: None, plan: Some(plan) };
        self.0.lock().unwrap().response_bytes += response.encoded_len() as u64;
        Ok(Response::new(response))
    }

    /// Fails as told, else answers deterministically: c_v the number of
    /// attempts, c_l the prior's centre.
    async fn calibrate_loop_closure(&self, request: Request<proto::CalibrateLoopClosureRequest>) -> Result<Response<proto::CalibrateLoopClosureResponse>, Status> {
        let r = request.into_inner();
        let mut s = self.0.lock().unwrap();
        s.requests += 1;
        if let Some(status) = s.fail.pop_front().flatten() {
            return Err(status);
        }
        let parameters = proto::PlannerParameters {
            view_score_gain: Some(r.attempts.len() as f64),
            loop_closure_length_scale: Some(r.prior_loop_closure_length_scale.unwrap_or(30.0)),
            ..Default::default()
        };
        s.calibrations.push(r);
        Ok(Response::new(proto::CalibrateLoopClosureResponse {
            parameters: Some(parameters),
            model: proto::CalibrationModel::Paper.into(),
            ..Default::default()
        }))
    }
}

/// A fake server on a free port of 127.0.0.1.
async fn serve() -> (Fake, std::net::SocketAddr) {
    let fake = Fake::default();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let address = listener.local_addr().unwrap();
    let service = proto::active_loop_closure_server::ActiveLoopClosureServer::new(fake.clone());
    tokio::spawn(tonic::transport::Server::builder().add_service(service).serve_with_incoming(tonic::transport::server::TcpIncoming::from(listener)));
    (fake, address)
}

/// A fake server on a free port and a session to it.
async fn start(references: bool) -> (Fake, Session) {
    let (fake, address) = serve().await;
    let mut config = ClientConfig::new(format!("http://{address}"));
    config.retry = RetryPolicy { max_attempts: 20, ..RetryPolicy::default() };
    config.compression = None;
    let client = Client::connect(config).await.unwrap();
    (fake, Session::with_references(client, references))
}

/// `host:port` (as grpcurl and `alc-server --listen` write it) reaches
/// the server in plaintext, as `http://host:port` does.
#[tokio::test]
async fn host_port_and_http_urls_both_reach_the_server() {
    let (fake, address) = serve().await;
    for endpoint in [address.to_string(), format!("localhost:{}", address.port()), format!("http://{address}")] {
        let mut config = ClientConfig::new(endpoint.clone());
        config.retry = RetryPolicy { max_attempts: 20, ..RetryPolicy::default() };
        config.compression = None;
        let mut client = Client::connect(config).await.unwrap_or_else(|e| panic!("{endpoint}: {e}"));
        let response = client.compute_target(full_request(0)).await;
        assert!(response.is_ok(), "{endpoint}: {response:?}");
    }
    assert_eq!(fake.0.lock().unwrap().seen.len(), 3, "three calls arrived");
}

fn keyframe(id: u64, x: f64) -> proto::Keyframe {
    proto::Keyframe { id, pose: Some(proto::keyframe::Pose::Planar(proto::Pose2D { x, y: 0.0, yaw: 0.0 })), view_score: 0.5 }
}

fn odometry(from_id: u64, to_id: u64) -> proto::Edge {
    proto::Edge { from_id, to_id, kind: proto::EdgeKind::Odometry as i32, ..Default::default() }
}

/// The robot's full request after `step` steps: a map that grows to the
/// left every third step and sees one more cell each step, a graph of one
/// keyframe per step whose last keyframe moves, a lighthouse every fifth.
fn full_request(step: u64) -> proto::ComputeTargetRequest {
    let grown = (step / 3) as u32 * 10;
    let (w, h) = (200 + grown, 150);
    let mut data = vec![0xFFu8; (w * h) as usize];
    for i in 0..=step as usize {
        data[(i % 150) * w as usize + grown as usize + 5 + i] = 0;
    }
    let map = proto::OccupancyGrid {
        resolution: 0.05,
        origin: Some(proto::Pose2D { x: -5.0 - f64::from(grown) * 0.05, y: -3.75, yaw: 0.0 }),
        width: w,
        height: h,
        data,
    };
    let keyframes: Vec<proto::Keyframe> = (0..=step).map(|i| keyframe(i, i as f64 + if i == step { 0.25 } else { 0.0 })).collect();
    let edges = (1..=step).map(|i| odometry(i - 1, i)).collect();
    let lighthouses = (0..=step / 5).map(|i| proto::Lighthouse { id: 100 + i, keyframe_ids: vec![i * 5] }).collect();
    proto::ComputeTargetRequest {
        graph: Some(proto::PoseGraph { keyframes, edges, robot_keyframe_id: Some(step) }),
        map: Some(map),
        lighthouses,
        ..Default::default()
    }
}

/// The state the server should have planned on for `request`.
fn expected(request: &proto::ComputeTargetRequest, map_by_reference: bool, graph_by_reference: bool) -> Seen {
    Seen {
        map: request.map.clone().unwrap(),
        graph: request.graph.clone().unwrap(),
        lighthouses: request.lighthouses.clone(),
        map_by_reference,
        graph_by_reference,
    }
}

fn check_bytes(fake: &Fake, stats: SessionStats) {
    let s = fake.0.lock().unwrap();
    assert_eq!(stats.request_bytes, s.request_bytes, "the session counts what the server decoded");
    assert_eq!(stats.response_bytes, s.response_bytes);
}

#[tokio::test]
async fn later_requests_go_by_reference_and_the_server_plans_on_the_full_state() {
    let (fake, mut session) = start(true).await;
    let mut full_bytes = 0;
    for step in 0..12 {
        let request = full_request(step);
        full_bytes += request.encoded_len() as u64;
        let response = session.compute_target(request.clone()).await.unwrap();
        assert!(!response.map_digest.is_empty());
        let seen = fake.0.lock().unwrap().seen.last().cloned().unwrap();
        assert_eq!(seen, expected(&request, step > 0, step > 0), "step {step}");
    }
    let stats = session.stats();
    assert_eq!(
        (stats.calls, stats.map_references, stats.graph_references, stats.misses),
        (12, 11, 11, 0),
        "{stats:?}"
    );
    check_bytes(&fake, stats);
    assert!(stats.request_bytes * 5 < full_bytes, "references send far less: {} of {full_bytes} bytes", stats.request_bytes);
}

#[tokio::test]
async fn without_references_every_request_is_full() {
    let (fake, mut session) = start(false).await;
    let mut full_bytes = 0;
    for step in 0..4 {
        let request = full_request(step);
        full_bytes += request.encoded_len() as u64;
        session.compute_target(request.clone()).await.unwrap();
        assert_eq!(fake.0.lock().unwrap().seen.last().cloned().unwrap(), expected(&request, false, false));
    }
    let stats = session.stats();
    assert_eq!((stats.calls, stats.map_references, stats.graph_references, stats.misses), (4, 0, 0, 0));
    assert_eq!(stats.request_bytes, full_bytes);
    check_bytes(&fake, stats);
}

#[tokio::test]
async fn a_miss_is_resent_in_full_once() {
    let (fake, mut session) = start(true).await;
    session.compute_target(full_request(0)).await.unwrap();
    // The server loses its states (a restart, another replica).
    fake.0.lock().unwrap().maps.clear();
    fake.0.lock().unwrap().graphs.clear();
    let request = full_request(1);
    session.compute_target(request.clone()).await.unwrap();
    assert_eq!(fake.0.lock().unwrap().seen.last().cloned().unwrap(), expected(&request, false, false));
    let stats = session.stats();
    assert_eq!((stats.calls, stats.map_references, stats.graph_references, stats.misses), (2, 1, 1, 1), "{stats:?}");
    assert_eq!(fake.0.lock().unwrap().requests, 3, "the first try, the miss, the full resend");
    check_bytes(&fake, stats);

    // Only the graph is lost: one miss, one full resend.
    fake.0.lock().unwrap().graphs.clear();
    let request = full_request(2);
    session.compute_target(request.clone()).await.unwrap();
    assert_eq!(fake.0.lock().unwrap().seen.last().cloned().unwrap(), expected(&request, false, false));
    assert_eq!(session.stats().misses, 2);
    // And references resume after it.
    let request = full_request(3);
    session.compute_target(request.clone()).await.unwrap();
    assert_eq!(fake.0.lock().unwrap().seen.last().cloned().unwrap(), expected(&request, true, true));
    check_bytes(&fake, session.stats());
}

#[tokio::test]
async fn a_miss_is_resent_once_and_a_failed_resend_is_the_callers() {
    let (fake, mut session) = start(true).await;
    let map_miss = || Some(not_found(proto::status::REASON_MAP_NOT_FOUND, "map_update.base_digest"));
    session.compute_target(full_request(0)).await.unwrap();
    // A miss, then the resend fails: its error is the answer, and nothing
    // is held any more.
    fake.0.lock().unwrap().fail = [map_miss(), Some(Status::internal("boom"))].into();
    let error = session.compute_target(full_request(1)).await.unwrap_err();
    assert_eq!(error.code(), Code::Internal);
    let request = full_request(2);
    session.compute_target(request.clone()).await.unwrap();
    assert_eq!(fake.0.lock().unwrap().seen.last().cloned().unwrap(), expected(&request, false, false));
    // A miss on the full resend (a confused server) is not resent again.
    fake.0.lock().unwrap().fail = [map_miss(), map_miss()].into();
    let error = session.compute_target(full_request(3)).await.unwrap_err();
    assert_eq!(error.code(), Code::FailedPrecondition);
    // A full request refused that way is the caller's too.
    fake.0.lock().unwrap().fail = [map_miss()].into();
    let error = session.compute_target(full_request(4)).await.unwrap_err();
    assert_eq!(error.code(), Code::FailedPrecondition);
    let stats = session.stats();
    assert_eq!((stats.calls, stats.map_references, stats.misses), (5, 2, 2), "{stats:?}");
    assert_eq!(fake.0.lock().unwrap().requests, 1 + 2 + 1 + 2 + 1);
    check_bytes(&fake, stats);
}

#[tokio::test]
async fn other_errors_keep_the_held_state() {
    let (fake, mut session) = start(true).await;
    session.compute_target(full_request(0)).await.unwrap();
    for status in [
        Status::invalid_argument("graph.keyframes[3]: no"),
        // FAILED_PRECONDITION without alc's reason is no miss.
        Status::failed_precondition("something else"),
        Status::with_error_details(
            Code::FailedPrecondition,
            "foreign",
            ErrorDetails::with_error_info(proto::status::REASON_MAP_NOT_FOUND, "example.com", HashMap::new()),
        ),
    ] {
        let code = status.code();
        fake.0.lock().unwrap().fail = [Some(status)].into();
        let error = session.compute_target(full_request(1)).await.unwrap_err();
        assert_eq!(error.code(), code);
        assert!(error.get_error_details().error_info().is_none_or(|i| i.domain != proto::status::ERROR_DOMAIN));
    }
    assert_eq!(session.stats().misses, 0);
    assert_eq!(fake.0.lock().unwrap().requests, 4, "no resend");
    // Still by reference to the first state.
    let request = full_request(2);
    session.compute_target(request.clone()).await.unwrap();
    assert_eq!(fake.0.lock().unwrap().seen.last().cloned().unwrap(), expected(&request, true, true));
    check_bytes(&fake, session.stats());
}

#[tokio::test]
async fn should_trigger_refers_to_the_plans_digests() {
    let (fake, mut session) = start(true).await;
    for step in 0..3 {
        let request = full_request(step);
        let response = session.should_trigger(request.should_trigger_request(30.0)).await.unwrap();
        assert!(response.plan.is_some_and(|p| !p.graph_digest.is_empty()));
        assert_eq!(fake.0.lock().unwrap().seen.last().cloned().unwrap(), expected(&request, step > 0, step > 0));
    }
    // The two RPCs share the held state.
    let request = full_request(3);
    session.compute_target(request.clone()).await.unwrap();
    assert_eq!(fake.0.lock().unwrap().seen.last().cloned().unwrap(), expected(&request, true, true));
    assert_eq!(session.stats().map_references, 3);
    check_bytes(&fake, session.stats());
}

#[tokio::test]
async fn a_server_without_digests_gets_full_requests() {
    let (fake, mut session) = start(true).await;
    fake.0.lock().unwrap().no_digests = true;
    for step in 0..3 {
        let request = full_request(step);
        session.compute_target(request.clone()).await.unwrap();
        assert_eq!(fake.0.lock().unwrap().seen.last().cloned().unwrap(), expected(&request, false, false));
    }
    assert_eq!(session.stats().map_references, 0);
}

#[tokio::test]
async fn forget_and_undiffable_changes_send_the_full_part() {
    let (fake, mut session) = start(true).await;
    session.compute_target(full_request(5)).await.unwrap();
    session.forget();
    let request = full_request(6);
    session.compute_target(request.clone()).await.unwrap();
    assert_eq!(fake.0.lock().unwrap().seen.last().cloned().unwrap(), expected(&request, false, false));

    // The map shrinks and a keyframe is dropped: no update, both in full;
    // then the state held is the new one.
    let request = full_request(0);
    session.compute_target(request.clone()).await.unwrap();
    assert_eq!(fake.0.lock().unwrap().seen.last().cloned().unwrap(), expected(&request, false, false));
    // Only the graph changes incompatibly: the map still goes by reference.
    let mut request = full_request(0);
    request.graph.as_mut().unwrap().keyframes[0].id = 42;
    request.graph.as_mut().unwrap().robot_keyframe_id = Some(42);
    session.compute_target(request.clone()).await.unwrap();
    assert_eq!(fake.0.lock().unwrap().seen.last().cloned().unwrap(), expected(&request, true, false));
    check_bytes(&fake, session.stats());
}

#[tokio::test]
async fn session_calls_can_be_spawned() {
    fn send<T: Send>(_: T) {}
    let (_, mut session) = start(true).await;
    send(session.compute_target(full_request(0)));
    send(session.should_trigger(full_request(0).should_trigger_request(1.0)));
}

/// An attempt log goes out as the request, retried like a planning call,
/// and through a session without touching its state or counters.
#[tokio::test]
async fn calibrate_loop_closure_sends_the_log_with_retries() {
    let (fake, mut session) = start(true).await;
    let log = AttemptLog::from_jsonl(
        "{\"members\": [{\"view_score\": 0.5, \"l_minus\": 12.25}, {\"view_score\": 1.0, \"l_minus\": 3.0}], \"closed\": true, \"predicted\": 0.6}\n\
         {\"members\": [{\"view_score\": 0.0, \"l_minus\": 1e-7}], \"closed\": false}\n",
    )
    .unwrap();
    let in_use = proto::PlannerParameters { view_score_gain: Some(0.8), loop_closure_length_scale: Some(12.0), ..Default::default() };
    let request = log.calibrate_request(Some(&in_use));
    fake.0.lock().unwrap().fail = [Some(Status::unavailable("restarting"))].into();
    let response = session.calibrate_loop_closure(request.clone()).await.unwrap();
    assert_eq!(fake.0.lock().unwrap().requests, 2, "UNAVAILABLE, then answered");
    assert_eq!(fake.0.lock().unwrap().calibrations, std::slice::from_ref(&request));
    assert_eq!(
        request.attempts[0],
        proto::LoopClosureAttempt {
            members: vec![proto::AttemptMember { view_score: 0.5, l_minus: 12.25 }, proto::AttemptMember { view_score: 1.0, l_minus: 3.0 }],
            closed: true
        }
    );
    assert_eq!((request.prior_view_score_gain, request.prior_loop_closure_length_scale), (Some(0.8), Some(12.0)));
    let mut parameters = in_use;
    apply_calibration(&mut parameters, response.parameters.as_ref().unwrap());
    assert_eq!((parameters.view_score_gain, parameters.loop_closure_length_scale), (Some(2.0), Some(12.0)));
    assert_eq!(session.stats(), SessionStats::default(), "no planning call counted");

    // An argument error is not retried.
    fake.0.lock().unwrap().fail = [Some(Status::invalid_argument("attempts[0].members: must hold at least one member"))].into();
    let error = session.client().calibrate_loop_closure(request).await.unwrap_err();
    assert_eq!(error.code(), Code::InvalidArgument);
    assert_eq!(fake.0.lock().unwrap().requests, 3);
}

/// The whole loop on the real server: plan, propose the target, resolve
/// it, persist, read back, calibrate, plan with the fitted parameters.
#[tokio::test]
async fn trips_to_real_targets_calibrate_on_the_real_server() {
    let server = alc_test_support::TestServer::start().await;
    let mut client = Client::connect(ClientConfig::new(format!("http://{}", server.addr))).await.unwrap();
    let mut log = AttemptLog::new();
    for closed in [true, false, true] {
        let plan = client.compute_target(alc_scenarios::fig1_loop()).await.unwrap();
        let target = alc_test_support::target(&plan);
        assert!(!target.members.is_empty() && target.members.len() == target.member_keyframe_ids.len());
        let ticket = log.propose(target).unwrap();
        let attempt = log.resolve(ticket, closed).unwrap();
        assert_eq!(attempt.members, target.members);
        assert_eq!(attempt.predicted, target.loop_closure_probability);
    }
    // A candidate the search did not evaluate is no attempt.
    let plan = client.compute_target(alc_scenarios::fig1_loop()).await.unwrap();
    if let Some(other) = plan.candidates.iter().find(|c| c.status != proto::CandidateStatus::Evaluated as i32) {
        assert!(log.propose(other).is_err(), "{other:?}");
    }
    let log = AttemptLog::from_jsonl(&log.to_jsonl()).unwrap();
    assert_eq!(log.len(), 3);
    let response = client.calibrate_loop_closure(log.calibrate_request(None)).await.unwrap();
    let fitted = response.parameters.expect("parameters");
    let (c_v, c_l) = (fitted.view_score_gain.unwrap(), fitted.loop_closure_length_scale.unwrap());
    assert!(c_v.is_finite() && c_v > 0.0 && c_l.is_finite() && c_l > 0.0, "{fitted:?}");
    assert_eq!(response.model, proto::CalibrationModel::Paper as i32, "below 10 attempts: the paper's family");

    let mut request = alc_scenarios::fig1_loop();
    let parameters = request.parameters.get_or_insert_default();
    apply_calibration(parameters, &fitted);
    assert_eq!((parameters.view_score_gain, parameters.loop_closure_length_scale), (Some(c_v), Some(c_l)));
    let plan = client.compute_target(request).await.unwrap();
    assert!(alc_test_support::target(&plan).loop_closure_probability.is_some());
}
