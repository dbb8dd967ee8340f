//! The per-request limits of issue "every phase bounded": each is refused
//! with RESOURCE_EXHAUSTED naming the field and the flag, before the work it
//! bounds; member ids are capped with the full count reported; the memory
//! budget refuses what it cannot hold and makes the others wait.

use alc_test_support as support;

use alc::api::Limits;
use alc::proto;
use alc::server::ServerConfig;
use support::TestServer;
use tonic::Code;

fn config(limits: Limits) -> ServerConfig {
    ServerConfig { limits, ..Default::default() }
}

/// Fig. 1 with `n` extra keyframes stacked on the robot's start, so that one
/// cluster grows without changing the decision's geometry.
fn crowded(n: usize) -> proto::ComputeTargetRequest {
    let mut r = alc_scenarios::fig1_loop();
    let g = r.graph.as_mut().unwrap();
    let first = g.keyframes[0];
    let next_id = g.keyframes.iter().map(|k| k.id).max().unwrap() + 1;
    for k in 0..n as u64 {
        let mut kf = first;
        kf.id = next_id + k;
        g.keyframes.push(kf);
        g.edges.push(proto::Edge {
            from_id: first.id,
            to_id: next_id + k,
            kind: proto::EdgeKind::LoopClosure.into(),
            ..Default::default()
        });
    }
    r
}

/// The error of a call expected to fail (without printing a huge answer).
fn err<T>(r: Result<tonic::Response<T>, tonic::Status>) -> tonic::Status {
    match r {
        Ok(_) => panic!("expected the call to be refused, it was answered"),
        Err(s) => s,
    }
}

fn refused(status: &tonic::Status, field: &str, flag: &str) {
    assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
    assert!(status.message().starts_with(field), "expected the field {field}: {}", status.message());
    assert!(status.message().contains(flag), "expected the flag {flag}: {}", status.message());
}

#[tokio::test]
async fn edges_lighthouses_and_their_keyframes_are_limited_before_any_work() {
    let base = alc_scenarios::fig1_loop();
    let edges = base.graph.as_ref().unwrap().edges.len();
    let limits = Limits { max_edges: edges, max_lighthouses: 1, max_lighthouse_keyframes: 3, ..Default::default() };
    let server = TestServer::start_with(config(limits)).await;
    let mut client = server.client().await;

    client.compute_target(base.clone()).await.expect("within the limits");

    let status = err(client.compute_target(crowded(1)).await);
    refused(&status, "graph.edges: ", "--max-edges");

    let mut two = base.clone();
    let id = base.graph.as_ref().unwrap().keyframes[0].id;
    two.lighthouses = vec![
        proto::Lighthouse { id: 1, keyframe_ids: vec![id] },
        proto::Lighthouse { id: 2, keyframe_ids: vec![id] },
    ];
    refused(&err(client.compute_target(two).await), "lighthouses: ", "--max-lighthouses");

    let mut long = base.clone();
    long.lighthouses = vec![proto::Lighthouse { id: 1, keyframe_ids: vec![id; 4] }];
    let status = err(client.compute_target(long).await);
    refused(&status, "lighthouses[0].keyframe_ids: ", "--max-lighthouse-keyframes");
    let trigger = crowded(1).should_trigger_request(1.0);
    refused(&err(client.should_trigger(trigger).await), "graph.edges: ", "--max-edges");
    server.stop().await;
}

#[tokio::test]
async fn candidates_and_cluster_members_are_limited_before_the_search() {
    // Fig. 1 builds a handful of candidates; stride 1 makes one per
    // qualifying keyframe.
    let mut many = alc_scenarios::fig1_loop();
    many.parameters.get_or_insert_with(Default::default).downsample_stride = Some(1);
    let open = TestServer::start().await;
    let answer = open.client().await.compute_target(many.clone()).await.expect("default limits").into_inner();
    let n = answer.candidates.len();
    let members: usize = answer.candidates.iter().map(|c| c.member_count as usize).sum();
    assert!(n > 3 && members > n, "{n} candidates, {members} members");
    open.stop().await;

    let server = TestServer::start_with(config(Limits { max_candidates: n - 1, ..Default::default() })).await;
    let status = err(server.client().await.compute_target(many.clone()).await);
    refused(&status, "parameters: ", "--max-candidates");
    assert!(status.message().contains(&format!("{n} candidates")), "{}", status.message());
    server.stop().await;

    let server = TestServer::start_with(config(Limits { max_cluster_members: members - 1, ..Default::default() })).await;
    let status = err(server.client().await.compute_target(many.clone()).await);
    refused(&status, "parameters.cluster_radius: ", "--max-cluster-members");
    server.stop().await;

    let server = TestServer::start_with(config(Limits { max_cluster_members: members, max_candidates: n, ..Default::default() })).await;
    server.client().await.compute_target(many).await.expect("exactly at the limits");
    server.stop().await;
}

#[tokio::test]
async fn member_ids_are_capped_and_the_count_is_always_given() {
    let request = crowded(40);
    let open = TestServer::start().await;
    let full = open.client().await.compute_target(request.clone()).await.unwrap().into_inner();
    open.stop().await;
    let big = full.candidates.iter().max_by_key(|c| c.member_count).unwrap();
    assert!(big.member_count > 40, "the crowded cluster: {}", big.member_count);
    for c in &full.candidates {
        assert_eq!(c.member_keyframe_ids.len(), c.member_count as usize, "under the default cap every id is listed");
    }

    let server = TestServer::start_with(config(Limits { max_member_ids: 5, ..Default::default() })).await;
    let capped = server.client().await.compute_target(request).await.unwrap().into_inner();
    server.stop().await;
    assert_eq!(support::target(&capped).index, support::target(&full).index, "the cap changes what is listed, not the answer");
    for (c, f) in capped.candidates.iter().zip(&full.candidates) {
        assert_eq!(c.member_count, f.member_count);
        let k = (f.member_count as usize).min(5);
        assert_eq!(c.member_keyframe_ids, f.member_keyframe_ids[..k], "the first ids, in order");
        assert_eq!(c.reward_upper_bound.to_bits(), f.reward_upper_bound.to_bits());
    }
}

#[tokio::test]
async fn a_response_that_could_pass_the_message_limit_is_refused_before_the_search() {
    let mut request = crowded(2000);
    // Exhaustive search would run an A* per candidate: the refusal must
    // come first, whatever the strategy.
    let p = request.parameters.get_or_insert_with(Default::default);
    p.downsample_stride = Some(1);
    p.strategy = proto::SelectionStrategy::Exhaustive.into();
    let limits = Limits { max_response_bytes: 512 * 1024, ..Default::default() };
    let server = TestServer::start_with(config(limits)).await;
    let status = err(server.client().await.compute_target(request.clone()).await);
    refused(&status, "parameters: ", "--max-message-bytes");
    assert!(status.message().contains("member ids"), "{}", status.message());
    server.stop().await;

    // With few ids per candidate the same request fits.
    let limits = Limits { max_response_bytes: 512 * 1024, max_member_ids: 1, ..Default::default() };
    let server = TestServer::start_with(config(limits)).await;
    let r = server.client().await.compute_target(request).await.expect("fits with one id each").into_inner();
    assert!(prost::Message::encoded_len(&r) <= 512 * 1024);
    server.stop().await;
}

#[tokio::test]
async fn the_memory_budget_refuses_what_it_cannot_hold() {
    let request = alc_scenarios::fig1_loop();
    let server = TestServer::start_with(ServerConfig { max_memory: 256 * 1024, ..Default::default() }).await;
    let status = err(server.client().await.compute_target(request.clone()).await);
    assert_eq!(status.code(), Code::ResourceExhausted);
    assert!(status.message().contains("--max-memory"), "{}", status.message());
    server.stop().await;
    let server = TestServer::start_with(ServerConfig { max_memory: 64 << 20, ..Default::default() }).await;
    server.client().await.compute_target(request).await.expect("within the budget");
    server.stop().await;
}

/// A Neighbor D-optimality call reserves its sparse factor's memory once
/// the symbolic analysis knows it: sphere2500 under a budget that admits
/// the request's up-front estimate but not the factor as well is refused
/// with RESOURCE_EXHAUSTED naming the factor and --max-memory; with room
/// for both it is answered.
#[tokio::test]
async fn a_sparse_factor_is_reserved_from_the_memory_budget() {
    let file = alc_formats::read_graph(&support::repo_path("data/graphs/sphere2500.g2o")).expect("sphere2500");
    let last = file.vertices.iter().map(|v| v.id).max().unwrap();
    let mut request = alc_scenarios::fig1_loop();
    request.graph = Some(file.to_proto_graph(last, |_| 0.5));
    request.lighthouses.clear();
    request.parameters = Some(proto::PlannerParameters { metric: proto::UncertaintyMetric::NeighborDOpt as i32, ..Default::default() });
    let mut answers = Vec::new();
    // The estimate is about 21 MiB, the factor about 18 MiB more.
    for mib in [30u64, 512] {
        let server = TestServer::start_with(ServerConfig { max_memory: mib << 20, ..Default::default() }).await;
        answers.push(server.client().await.compute_target(request.clone()).await);
        server.stop().await;
    }
    let status = answers[0].as_ref().expect_err("the factor does not fit in 30 MiB besides the estimate");
    assert_eq!(status.code(), Code::ResourceExhausted, "{}", status.message());
    assert!(status.message().contains("with its sparse factor") && status.message().contains("--max-memory"), "{}", status.message());
    answers[1].as_ref().expect("512 MiB holds both");
}

/// The response bound checked before the search is an upper bound on the
/// encoded response, for both RPCs and any cap, once the path is added.
#[test]
fn the_response_size_bound_is_an_upper_bound() {
    use alc_core::planner::{Planner, trigger_decision};
    for (extra, stride) in [(0, 5), (0, 1), (30, 1), (300, 2)] {
        let mut request = crowded(extra);
        request.parameters.get_or_insert_with(Default::default).downsample_stride = Some(stride);
        request.lighthouses = vec![proto::Lighthouse { id: u64::MAX, keyframe_ids: vec![u64::MAX - 1] }];
        request.graph.as_mut().unwrap().keyframes.push(proto::Keyframe {
            id: u64::MAX - 1,
            pose: Some(proto::keyframe::Pose::Planar(proto::Pose2D { x: 1.0, y: 1.0, yaw: 0.0 })),
            view_score: 1.0,
        });
        let problem = alc::api::compute_target_problem(request).unwrap();
        for cap in [0, 1, 7, 1000] {
            let cancel = alc_core::Cancel::new();
            let prepared = Planner::new(&problem).cancel(&cancel).prepare().unwrap();
            let bound = alc::api::response::size_bound(&problem.graph, &prepared.graph_distance, &prepared.candidates, cap);
            let decision = prepared.compute_target().unwrap();
            let path = 22 * decision.path.len();
            let r = alc::api::response::compute_target_response(&problem.graph, &decision, cap, usize::MAX).unwrap();
            let t = trigger_decision(&problem, 100.0, decision).unwrap();
            let t = alc::api::response::should_trigger_response(&problem.graph, &t, cap, usize::MAX).unwrap();
            for len in [prost::Message::encoded_len(&r), prost::Message::encoded_len(&t)] {
                assert!(len <= bound + path, "{extra} extra, stride {stride}, cap {cap}: {len} > {bound} + {path}");
            }
            assert!(!r.disconnected_keyframe_ids.is_empty() && !r.disconnected_lighthouse_ids.is_empty());
        }
    }
}

/// Validation stops when its call is cancelled, and says so without
/// blaming a field; the same request validates when it is not.
#[test]
fn validation_stops_when_cancelled() {
    let request = crowded(5000);
    let cancel = alc_core::Cancel::new();
    let problem = |r: alc::proto::ComputeTargetRequest| alc::api::Parts::from(r).into_problem(alc::api::Rpc::ComputeTarget, &cancel);
    assert!(problem(request.clone()).is_ok());
    cancel.cancel();
    let e = problem(request.clone()).unwrap_err();
    assert!(e.problem.contains("cancelled"), "{e}");
    let (parts, rpc) = alc::api::Parts::from_should_trigger(request.should_trigger_request(1.0));
    assert!(parts.into_problem(rpc, &cancel).is_err());
}

/// `crowded(m)` with its first `moved` keyframes moved 1 cm along x, and
/// `extra` more keyframes (each with its edge) stacked on the first.
fn moved_and_grown(m: usize, extra: usize, moved: usize) -> proto::ComputeTargetRequest {
    let mut r = crowded(m + extra);
    for k in r.graph.as_mut().unwrap().keyframes.iter_mut().take(moved) {
        if let Some(proto::keyframe::Pose::Planar(p)) = k.pose.as_mut() {
            p.x += 0.01;
        }
    }
    r
}

#[tokio::test]
async fn an_update_counts_the_graph_it_makes_as_the_same_graph_sent_in_full() {
    // A base of n keyframes and e edges; limits of n + 1 and e + 1. The
    // next state moves keyframes (a re-optimisation: all of them, then
    // half) and adds one or two: the update's moved keyframes replace
    // theirs, so the state has n + 1 or n + 2 keyframes, whether it comes
    // in full or by update.
    let base = crowded(40);
    let g = base.graph.clone().unwrap();
    let (n, e) = (g.keyframes.len(), g.edges.len());
    let server = TestServer::start_with(config(Limits { max_keyframes: n + 1, max_edges: e + 1, ..Default::default() })).await;
    let mut client = server.client().await;
    let held = client.compute_target(base.clone()).await.expect("the base, within the limits").into_inner();
    for (extra, moving) in [(1, n), (2, n / 2)] {
        let full = moved_and_grown(40, extra, moving);
        let mut update = full.clone();
        update.graph = None;
        update.lighthouses.clear();
        update.graph_update = alc_client::graph_update(&g, &base.lighthouses, &held.graph_digest, full.graph.as_ref().unwrap(), &full.lighthouses);
        let u = update.graph_update.as_ref().expect("an update");
        let moved = u.moved_planar.as_ref().map_or(0, |m| m.ids.len()) + u.updated_keyframes.len();
        assert!(moved + 1 >= moving && u.added_keyframes.len() == extra, "{moved} moved, {} added", u.added_keyframes.len());
        let (a, b) = (client.compute_target(full).await, client.compute_target(update.clone()).await);
        if extra == 1 {
            // At the limits: both answered, alike.
            let (a, b) = (a.expect("full, at the limit").into_inner(), b.expect("by update, at the limit").into_inner());
            assert_eq!((a.outcome, a.graph_digest), (b.outcome, b.graph_digest));
        } else {
            // One over: both refused, each naming the field it carried.
            let (a, b) = (err(a), err(b));
            refused(&a, "graph.keyframes: ", "--max-keyframes");
            refused(&b, "graph_update.added_keyframes: ", "--max-keyframes");
            assert!(b.message().contains(&format!("has {} keyframes ({n} of its base and 2 added", n + 2)), "{}", b.message());
        }
    }
    // An update carrying more entries than the limit is refused before its
    // base is looked up, naming graph_update.
    let mut long = base.clone();
    long.graph = None;
    long.lighthouses.clear();
    let kf = g.keyframes[0];
    long.graph_update = Some(proto::GraphUpdate {
        base_digest: held.graph_digest.clone(),
        added_keyframes: (0..n as u64 + 2).map(|k| proto::Keyframe { id: 1 << 40 | k, ..kf }).collect(),
        ..Default::default()
    });
    refused(&err(client.compute_target(long).await), "graph_update: ", "--max-keyframes");
    server.stop().await;
}
