//! Production behaviour: size limits, load shedding with a bounded queue,
//! and cancellation of planning when a request's deadline expires. Its own
//! test binary, because it reads the process-wide count of running
//! planning jobs.

use alc_test_support as support;

use alc::server::ServerConfig;
use support::{TestServer, eventually, slow_request};
use std::time::Duration;
use tonic::Code;

/// The tests that count running jobs take turns: the count is per process.
static JOBS_GAUGE: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

fn config(jobs: usize, queue: usize) -> ServerConfig {
    ServerConfig { max_concurrent_jobs: jobs, queue, default_deadline: None, ..Default::default() }
}

fn with_timeout<T>(message: T, seconds: f64) -> tonic::Request<T> {
    let mut r = tonic::Request::new(message);
    r.set_timeout(Duration::from_secs_f64(seconds));
    r
}

/// A deadline that expires mid-search stops the search: the job ends long
/// before the seconds it would take, and the slot serves the next request.
/// Then: with one job slot and a queue of one, a third request is shed at
/// once with RESOURCE_EXHAUSTED while the first runs and the second waits,
/// and both of those are cancelled by their deadlines, not left running.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn deadlines_cancel_planning_and_a_full_queue_sheds() {
    let _turn = JOBS_GAUGE.lock().await;
    let slow = slow_request();
    let light = alc_scenarios::fig1_loop();

    // Without a deadline the slow request runs for seconds (exhaustive
    // search over the candidates of 6,000 keyframes, seconds in release): check it is slow
    // enough for what follows to mean anything.
    let server = TestServer::start_with(config(1, 0)).await;
    let mut client = server.client().await;
    let status = client.compute_target(with_timeout(slow.clone(), 0.3)).await.expect_err("deadline");
    assert!(matches!(status.code(), Code::DeadlineExceeded | Code::Cancelled), "{status:?}");
    // The job saw the cancellation and ended: no planning job is left.
    assert!(eventually(1.0, || server.metrics.running_jobs() == 0).await, "the cancelled job kept running");
    // And the single slot serves the next request.
    let r = client.compute_target(light.clone()).await.expect("served after the cancellation");
    assert!(r.into_inner().outcome.is_some());
    server.stop().await;

    // One slot, one place in the queue.
    let server = TestServer::start_with(config(1, 1)).await;
    let first = {
        let mut c = server.client().await;
        let r = slow.clone();
        tokio::spawn(async move { c.compute_target(with_timeout(r, 1.5)).await })
    };
    assert!(eventually(10.0, || server.metrics.running_jobs() == 1).await, "the first job never started");
    let second = {
        let mut c = server.client().await;
        let r = slow.clone();
        tokio::spawn(async move { c.compute_target(with_timeout(r, 1.5)).await })
    };
    // Give the second request time to reach the queue.
    tokio::time::sleep(Duration::from_millis(300)).await;
    let mut c = server.client().await;
    let shed = c.compute_target(light.clone()).await.expect_err("shed");
    assert_eq!(shed.code(), Code::ResourceExhausted, "{shed:?}");
    assert!(shed.message().contains("overloaded"), "{}", shed.message());
    // Clients tell shedding by its details, not its text.
    assert_eq!(alc_client::reason(&shed).as_deref(), Some(alc_wire::status::REASON_OVERLOADED), "{shed:?}");
    assert_eq!(alc_client::retry_delay(&shed), Some(alc::server::SHED_RETRY_DELAY));
    assert!(alc_client::retryable(&shed));
    // Health and reflection are not behind the queue.
    let mut health = tonic_health::pb::health_client::HealthClient::new(server.channel().await);
    let h = health.check(tonic_health::pb::HealthCheckRequest { service: String::new() }).await.expect("health");
    assert_eq!(h.into_inner().status, tonic_health::pb::health_check_response::ServingStatus::Serving as i32);
    for task in [first, second] {
        let status = task.await.unwrap().expect_err("deadline");
        assert!(matches!(status.code(), Code::DeadlineExceeded | Code::Cancelled), "{status:?}");
    }
    assert!(eventually(1.0, || server.metrics.running_jobs() == 0).await, "cancelled jobs kept running");
    let r = c.compute_target(light).await.expect("served once the load is gone");
    assert!(r.into_inner().outcome.is_some());
    server.stop().await;
}

/// Requests beyond the server's size limits are refused before any work,
/// naming the field and the flag that sets the limit.
#[tokio::test]
async fn oversized_requests_are_refused_with_resource_exhausted() {
    let limits = alc::api::Limits { max_grid_cells: 10_000, max_keyframes: 50, ..Default::default() };
    let server = TestServer::start_with(ServerConfig { limits, ..Default::default() }).await;
    let mut client = server.client().await;
    let request = alc_scenarios::fig1_loop();
    let map = request.map.as_ref().unwrap();
    let cells = u64::from(map.width) * u64::from(map.height);
    assert!(cells > 10_000, "the scenario must exceed the test limit");
    let status = client.compute_target(request.clone()).await.expect_err("too many cells");
    assert_eq!(status.code(), Code::ResourceExhausted);
    assert_eq!(alc_client::reason(&status), None, "a size limit is no shedding");
    assert!(!alc_client::retryable(&status), "retrying a request over a limit fails again");
    assert!(status.message().starts_with("map: ") && status.message().contains("--max-grid-cells"), "{}", status.message());

    let mut small_map = request.clone();
    small_map.map = Some(alc_scenarios::walled_grid(5.0, 5.0, 0.1, &[]));
    assert!(small_map.graph.as_ref().unwrap().keyframes.len() > 50);
    let status = client.compute_target(small_map.clone()).await.expect_err("too many keyframes");
    assert_eq!(status.code(), Code::ResourceExhausted);
    assert!(status.message().starts_with("graph.keyframes: "), "{}", status.message());
    let trigger = small_map.should_trigger_request(10.0);
    let status = client.should_trigger(trigger).await.expect_err("too many keyframes");
    assert_eq!(status.code(), Code::ResourceExhausted);
    server.stop().await;
}

/// The core honours a cancelled flag whatever the strategy: nothing is
/// decided, and without the flag the same problem plans normally.
#[test]
fn a_cancelled_computation_returns_cancelled() {
    use alc_core::planner::{PlanError, Planner};
    let request = alc_scenarios::fig1_loop();
    let problem = alc::api::compute_target_problem(request).expect("valid");
    for strategy in [
        alc_core::SelectionStrategy::BranchAndBound,
        alc_core::SelectionStrategy::IncrementalBranchAndBound,
        alc_core::SelectionStrategy::DijkstraSweep,
        alc_core::SelectionStrategy::Exhaustive,
    ] {
        let mut p = problem.clone();
        p.params.strategy = strategy;
        let cancel = alc_core::Cancel::new();
        assert!(Planner::new(&p).cancel(&cancel).compute_target().is_ok(), "{strategy:?}");
        cancel.cancel();
        assert_eq!(Planner::new(&p).cancel(&cancel).compute_target().unwrap_err(), PlanError::Cancelled, "{strategy:?}");
        assert_eq!(Planner::new(&p).cancel(&cancel).should_trigger(5.0).unwrap_err(), PlanError::Cancelled);
    }
}

/// Graceful shutdown, as a client sees it: once it begins, an open health
/// `Watch` stream gets NOT_SERVING and ends; new calls get UNAVAILABLE at
/// once, on a new connection as on one opened before; health `Check` says
/// NOT_SERVING; the request already planning completes normally; then the
/// port is closed.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_drains_in_flight_requests_and_refuses_new_ones() {
    let _turn = JOBS_GAUGE.lock().await;
    use tonic_health::pb::{HealthCheckRequest, health_check_response::ServingStatus, health_client::HealthClient};
    let sanity = Duration::from_secs(5);
    let server = TestServer::start_with(config(2, 2)).await;
    let addr = server.addr;
    let lazy = || tonic::transport::Channel::from_shared(format!("http://{addr}")).unwrap().connect_lazy();
    let health_request = || HealthCheckRequest { service: alc::server::SERVICE_NAME.into() };
    let before = server.channel().await;
    let mut watch = HealthClient::new(before.clone()).watch(health_request()).await.expect("watch").into_inner();
    assert_eq!(watch.message().await.unwrap().map(|r| r.status), Some(ServingStatus::Serving as i32));
    // Seconds of planning: certainly still in flight when shutdown begins.
    let slow = alc_test_support::in_flight_request();
    let in_flight = {
        let mut c = server.client().await;
        tokio::spawn(async move { c.compute_target(slow).await })
    };
    assert!(eventually(10.0, || server.metrics.running_jobs() == 1).await, "never started");
    let metrics = server.metrics.clone();
    let stopping = tokio::spawn(server.stop());

    let update = tokio::time::timeout(sanity, watch.message()).await.expect("no watch update");
    assert_eq!(update.expect("watch").map(|r| r.status), Some(ServingStatus::NotServing as i32));
    let end = tokio::time::timeout(sanity, watch.message()).await.expect("the watch stream did not end");
    assert!(end.expect("the watch stream ends cleanly").is_none(), "more watch messages after NOT_SERVING");

    let fresh = lazy();
    let mut calls = [alc::proto::active_loop_closure_client::ActiveLoopClosureClient::new(fresh.clone()),
        alc::proto::active_loop_closure_client::ActiveLoopClosureClient::new(before.clone())];
    for (which, c) in ["a new connection", "a connection opened before"].into_iter().zip(&mut calls) {
        let refused = tokio::time::timeout(sanity, c.compute_target(alc_scenarios::fig1_loop())).await.expect("a new call hung");
        let status = refused.expect_err("a new call was served during the drain");
        assert_eq!(status.code(), Code::Unavailable, "{which}: {status:?}");
        assert_eq!(status.message(), alc::server::SHUTTING_DOWN, "{which}");
        assert_eq!(alc_client::reason(&status).as_deref(), Some(alc_wire::status::REASON_SHUTTING_DOWN), "{which}");
    }
    for (which, channel) in [("a new connection", fresh), ("a connection opened before", before)] {
        let check = tokio::time::timeout(sanity, HealthClient::new(channel).check(health_request())).await.expect("health hung");
        assert_eq!(check.expect("health answers during the drain").into_inner().status, ServingStatus::NotServing as i32, "{which}");
    }
    assert_eq!(metrics.running_jobs(), 1, "the in-flight job must still be running here");

    let response = in_flight.await.unwrap().expect("the in-flight request completes");
    assert!(response.into_inner().outcome.is_some());
    tokio::time::timeout(Duration::from_secs(30), stopping).await.expect("the server did not stop").unwrap();
    // Once drained, the port is closed.
    let after = alc::proto::active_loop_closure_client::ActiveLoopClosureClient::new(lazy())
        .compute_target(alc_scenarios::fig1_loop())
        .await
        .expect_err("served after the drain");
    assert_eq!(after.code(), Code::Unavailable, "{after:?}");
}

/// The server's default deadline ends a call with DEADLINE_EXCEEDED (tonic's
/// own timeout would say CANCELLED), naming the flag, and its planning
/// stops; a shorter client deadline wins over it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_default_deadline_ends_calls_with_deadline_exceeded() {
    let _turn = JOBS_GAUGE.lock().await;
    let server = TestServer::start_with(ServerConfig { default_deadline: Some(Duration::from_millis(500)), ..config(2, 2) }).await;
    let mut client = server.client().await;
    let slow = slow_request();
    let status = client.compute_target(slow.clone()).await.expect_err("the default deadline");
    assert_eq!(status.code(), Code::DeadlineExceeded, "{status:?}");
    assert!(status.message().contains("--default-deadline"), "{}", status.message());
    assert!(eventually(1.0, || server.metrics.running_jobs() == 0).await, "the planning kept running");
    // A shorter client deadline: the server ends the call at it, just
    // before tonic's client does (that one says CANCELLED, its own code for
    // its own timer), so either may report.
    let status = client.compute_target(with_timeout(slow, 0.2)).await.expect_err("the client deadline");
    match status.code() {
        Code::DeadlineExceeded => assert!(status.message().contains("client's deadline"), "{}", status.message()),
        Code::Cancelled => assert_eq!(status.message(), "Timeout expired", "{status:?}"),
        _ => panic!("{status:?}"),
    }
    // A call well within the deadline is served.
    let r = client.compute_target(alc_scenarios::fig1_loop()).await.expect("served");
    assert!(r.into_inner().outcome.is_some());
    server.stop().await;
}
