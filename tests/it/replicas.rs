//! Several replicas, each with its own state cache, behind a balancer: a
//! robot's session whose calls land on any replica (no affinity) gets the
//! answers of full requests, paying a miss and a full resend whenever a
//! call lands on a replica that does not hold the state it refers to; with
//! affinity (every call to the replica holding its state, as Envoy's
//! `RING_HASH` on `x-robot-id` does in docker/envoy.yaml) it never misses.

use alc_test_support as support;
use alc_test_support::exploration as explorations;

use alc::api::AlcService;
use alc::proto::{self, active_loop_closure_server::ActiveLoopClosure};
use alc_client::{Client, ClientConfig, Session, SessionStats};
use explorations::untimed;
use support::TestServer;
use tonic::transport::{Channel, Endpoint};

const REPLICAS: usize = 3;
const STEPS: usize = 30;

/// The robot's full requests, loop closures included.
fn exploration(seed: u64, steps: usize) -> Vec<proto::ComputeTargetRequest> {
    explorations::requests(seed, steps, true)
}

/// The answer of a fresh single server (nothing cached) to the full request.
async fn fresh_answer(full: proto::ComputeTargetRequest) -> proto::ComputeTargetResponse {
    let service = AlcService::default();
    service.compute_target(tonic::Request::new(full)).await.expect("full request").into_inner()
}

async fn replicas() -> Vec<TestServer> {
    let mut servers = Vec::new();
    for _ in 0..REPLICAS {
        servers.push(TestServer::start().await);
    }
    servers
}

fn endpoint(server: &TestServer) -> Endpoint {
    Endpoint::from_shared(format!("http://{}", server.addr)).unwrap()
}

fn config(robot_id: &str) -> ClientConfig {
    let mut c = ClientConfig::new("unused: the channel is given");
    c.robot_id = Some(robot_id.into());
    c
}

/// Drives `session` through `requests`, checking each answer against a
/// fresh server's; the session's counters at the end.
async fn drive(session: &mut Session, requests: &[proto::ComputeTargetRequest]) -> SessionStats {
    for (i, full) in requests.iter().enumerate() {
        let got = session.compute_target(full.clone()).await.unwrap_or_else(|e| panic!("call {i}: {e:?}"));
        let want = fresh_answer(full.clone()).await;
        assert_eq!(untimed(got), untimed(want), "call {i}: the answer differs from the full request's");
    }
    session.stats()
}

/// Client-side balancing over three replicas with no affinity: tonic's
/// balancer (power of two choices, i.e. for one call at a time a uniform
/// pick) spreads the calls, so references made on one replica miss on the
/// others, and every answer is still the full request's.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_affinity_references_miss_and_the_answers_are_right() {
    let servers = replicas().await;
    let channel = Channel::balance_list(servers.iter().map(endpoint));
    let mut session = Session::new(Client::from_channel(channel, config("rover-1")).unwrap());
    let requests = exploration(21, STEPS);
    let st = drive(&mut session, &requests).await;
    let rate = st.misses as f64 / st.calls as f64;
    eprintln!(
        "replicas: {REPLICAS} replicas, no affinity: {} misses in {} calls (miss rate {:.2}), {} map and {} graph references, {} request bytes",
        st.misses, st.calls, rate, st.map_references, st.graph_references, st.request_bytes
    );
    assert_eq!(st.calls, STEPS as u64);
    assert!(st.misses > 0, "calls spread over {REPLICAS} replicas never missed: {st:?}");
    assert!(st.misses < st.calls, "{st:?}");
    // After the first call every call goes by reference (a miss resends it
    // in full, and the next call refers to that answer's state).
    assert_eq!(st.map_references, st.calls - 1, "{st:?}");
    for s in servers {
        s.stop().await;
    }
}

/// With affinity (every call of the robot to the replica that holds its
/// state: what a balancer hashing on `x-robot-id` does), the same run never
/// misses, and sends far fewer bytes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_affinity_references_never_miss() {
    let servers = replicas().await;
    let requests = exploration(21, STEPS);
    // The replica a hash of the robot id picks; the others get nothing.
    let robot = "rover-1";
    let pick = robot.bytes().map(usize::from).sum::<usize>() % REPLICAS;
    let channel = endpoint(&servers[pick]).connect_lazy();
    let mut session = Session::new(Client::from_channel(channel, config(robot)).unwrap());
    let st = drive(&mut session, &requests).await;
    eprintln!(
        "replicas: affinity to replica {pick}: {} misses in {} calls, {} request bytes",
        st.misses, st.calls, st.request_bytes
    );
    assert_eq!((st.calls, st.misses), (STEPS as u64, 0), "{st:?}");
    assert_eq!((st.map_references, st.graph_references), (st.calls - 1, st.calls - 1), "{st:?}");

    // The same run in full each time, for the bytes references save.
    let mut full = Session::with_references(Client::from_channel(endpoint(&servers[pick]).connect_lazy(), config(robot)).unwrap(), false);
    for r in &requests {
        full.compute_target(r.clone()).await.unwrap();
    }
    let f = full.stats();
    assert!(st.request_bytes * 3 < f.request_bytes, "references save bytes: {st:?} vs {f:?}");
    for s in servers {
        s.stop().await;
    }
}
