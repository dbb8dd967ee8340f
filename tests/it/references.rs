//! Maps and graphs by reference (issue: send the world once): the same
//! answers as full requests, misses, bad updates, and tenants.

use alc_test_support as support;
use alc_test_support::exploration;

use exploration::untimed;

use alc::api::AlcService;
use alc::api::state::StateCache;
use alc::proto::{self, active_loop_closure_server::ActiveLoopClosure};
use alc_client::{Client, ClientConfig, Session};
use proptest::prelude::*;
use tonic::{Code, Request};

/// The exploration's requests, as [`exploration::requests`].
struct Run {
    requests: Vec<proto::ComputeTargetRequest>,
}

fn run(seed: u64, steps: usize, moves: bool) -> Run {
    Run { requests: exploration::requests(seed, steps, moves) }
}

/// The same exploration in 3D, as [`exploration::spatial_requests`].
fn spatial_run(seed: u64, steps: usize, moves: bool) -> Run {
    Run { requests: exploration::spatial_requests(seed, steps, moves) }
}

/// The keyframes an update moves: in `moved_planar` and in `moved_spatial`.
fn moved(r: &proto::ComputeTargetRequest) -> (usize, usize) {
    let u = r.graph_update.as_ref();
    let planar = u.and_then(|u| u.moved_planar.as_ref()).map_or(0, |m| m.ids.len());
    let spatial = u.and_then(|u| u.moved_spatial.as_ref()).map_or(0, |m| m.ids.len());
    (planar, spatial)
}

/// The same request as an update of `base` (the last request the service
/// answered, with its response's digests).
fn as_update(base: &(proto::ComputeTargetRequest, proto::ComputeTargetResponse), full: &proto::ComputeTargetRequest) -> proto::ComputeTargetRequest {
    let (old, answer) = base;
    let mut r = full.clone();
    if let Some(u) = alc_client::map_update(old.map.as_ref().unwrap(), &answer.map_digest, full.map.as_ref().unwrap()) {
        r.map = None;
        r.map_update = Some(u);
    }
    if let Some(u) = alc_client::graph_update(
        old.graph.as_ref().unwrap(),
        &old.lighthouses,
        &answer.graph_digest,
        full.graph.as_ref().unwrap(),
        &full.lighthouses,
    ) {
        r.graph = None;
        r.lighthouses.clear();
        r.graph_update = Some(u);
    }
    r
}

async fn answer(s: &AlcService, r: proto::ComputeTargetRequest) -> Result<proto::ComputeTargetResponse, tonic::Status> {
    s.compute_target(Request::new(r)).await.map(|r| r.into_inner())
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 40, .. ProptestConfig::default() })]

    /// Exploration-like sequences (maps that grow in what was seen, graphs
    /// that grow, loop closures that move poses; in 2D or in 3D; the
    /// distance metric or Neighbor D-optimality): the answer to each
    /// request sent as an update of the previous one is the answer to the
    /// same state sent in full, field by field and bit for bit (digests
    /// included; with Neighbor D-optimality, `ΔU` and the rewards within the
    /// tolerance of an extended factorization), and the updates do go by
    /// reference, moved keyframes as moves of their kind (`moved_planar`,
    /// `moved_spatial`).
    #[test]
    fn updates_get_the_answers_of_the_full_state(
        seed in 1u64..1000,
        steps in 3usize..7,
        moves in any::<bool>(),
        dopt in any::<bool>(),
        spatial in any::<bool>(),
    ) {
        let mut run = if spatial { spatial_run(seed, steps, moves) } else { run(seed, steps, moves) };
        if dopt {
            // Neighbor D-optimality: a held state's factorization, and an
            // update's factors copied from its base's, must change nothing.
            for r in &mut run.requests {
                let p = r.parameters.get_or_insert_with(Default::default);
                p.metric = proto::UncertaintyMetric::NeighborDOpt as i32;
            }
        }
        runtime().block_on(async {
            let by_reference = AlcService::default();
            let mut last: Option<(proto::ComputeTargetRequest, proto::ComputeTargetResponse)> = None;
            let mut updates = 0;
            let (mut planar_moves, mut spatial_moves) = (0, 0);
            for full in &run.requests {
                // A fresh server each time for the full answer: no cache.
                let expected = answer(&AlcService::default(), full.clone()).await.expect("full request");
                let request = match &last {
                    Some(base) => as_update(base, full),
                    None => full.clone(),
                };
                updates += usize::from(request.map_update.is_some()) + usize::from(request.graph_update.is_some());
                let (p, s) = moved(&request);
                (planar_moves, spatial_moves) = (planar_moves + p, spatial_moves + s);
                let got = answer(&by_reference, request).await.expect("update");
                // An update of a held Neighbor D-optimality state extends its
                // factorization: ΔU within the protocol's tolerance.
                let tolerance = if dopt { support::tolerance::EXTENDED_FACTORIZATION } else { 0.0 };
                prop_assert_eq!(support::tolerance::within(&untimed(expected.clone()), untimed(got.clone()), tolerance), untimed(expected.clone()));
                last = Some((full.clone(), got));
            }
            prop_assert!(updates >= 2 * (run.requests.len() - 1), "every later request went by reference: {}", updates);
            // A loop closure moves keyframes at the third call.
            let (ours, others) = if spatial { (spatial_moves, planar_moves) } else { (planar_moves, spatial_moves) };
            prop_assert_eq!(others, 0);
            prop_assert_eq!(ours > 0, moves, "{} keyframes moved", ours);
            Ok(())
        })?;
    }
}

#[test]
fn a_zero_byte_cache_answers_every_call_right_by_resending() {
    runtime().block_on(async {
        let server = support::TestServer::start_with(alc::server::ServerConfig {
            map_cache_bytes: 0,
            graph_cache_bytes: 0,
            ..Default::default()
        })
        .await;
        let reference = support::TestServer::start().await;
        let client = |addr| async move { Client::connect(ClientConfig::new(format!("http://{addr}"))).await.unwrap() };
        let mut zero = Session::new(client(server.addr).await);
        let mut cached = Session::new(client(reference.addr).await);
        for full in run(3, 5, true).requests {
            let a = zero.compute_target(full.clone()).await.expect("zero-byte cache");
            let b = cached.compute_target(full).await.expect("cache");
            assert_eq!(untimed(a), untimed(b));
        }
        let (z, c) = (zero.stats(), cached.stats());
        // Nothing held: every later reference missed and was resent whole.
        assert_eq!(z.misses, z.calls - 1, "{z:?}");
        assert_eq!(c.misses, 0, "{c:?}");
        assert!(c.request_bytes * 3 < z.request_bytes, "references save bytes: {c:?} vs {z:?}");
    });
}

/// The session's stats and the server's own count of hits agree, over a
/// live server with zstd, in 2D and in 3D (moves as `moved_spatial`).
#[test]
fn a_session_refers_to_what_the_server_holds() {
    runtime().block_on(async {
        let server = support::TestServer::start().await;
        for requests in [run(11, 6, true).requests, spatial_run(11, 6, true).requests] {
            let hits_before = server.metrics.cache_lookups("map", true);
            let mut s = Session::new(Client::connect(ClientConfig::new(format!("http://{}", server.addr))).await.unwrap());
            for full in &requests {
                let got = s.compute_target(full.clone()).await.expect("session call");
                let want = answer(&AlcService::default().with_cache(StateCache::new(0, 0)), full.clone()).await.unwrap();
                assert_eq!(untimed(got), untimed(want));
            }
            let st = s.stats();
            assert_eq!((st.calls, st.misses), (requests.len() as u64, 0), "{st:?}");
            assert_eq!(st.map_references, requests.len() as u64 - 1);
            assert!(server.metrics.cache_lookups("map", true) >= hits_before + st.map_references);
        }
    });
}

fn error_info(s: &tonic::Status) -> (String, std::collections::HashMap<String, String>) {
    use tonic_types::StatusExt;
    let info = s.get_details_error_info().expect("an ErrorInfo");
    assert_eq!(info.domain, "alc.v1");
    (info.reason, info.metadata)
}

#[test]
fn unknown_bases_are_failed_preconditions_naming_the_field_and_the_digest() {
    runtime().block_on(async {
        let s = AlcService::default();
        let full = run(5, 3, false).requests.remove(0);
        let first = answer(&s, full.clone()).await.unwrap();
        let unknown = "blake3:".to_owned() + &"ab".repeat(32);
        let mut r = full.clone();
        r.map = None;
        r.map_update = Some(proto::MapUpdate { base_digest: unknown.clone(), ..Default::default() });
        let e = answer(&s, r).await.unwrap_err();
        assert_eq!(e.code(), Code::FailedPrecondition, "{e:?}");
        assert!(e.message().starts_with("map_update.base_digest: "), "{}", e.message());
        let (reason, meta) = error_info(&e);
        assert_eq!(reason, "MAP_NOT_FOUND");
        assert_eq!(meta["digest"], unknown);
        assert_eq!(meta["field"], "map_update.base_digest");

        let mut r = full.clone();
        r.graph = None;
        r.lighthouses.clear();
        r.graph_update = Some(proto::GraphUpdate { base_digest: first.map_digest.clone(), robot_keyframe_id: Some(0), ..Default::default() });
        let e = answer(&s, r).await.unwrap_err();
        assert_eq!(e.code(), Code::FailedPrecondition, "a map's digest is no graph's");
        assert_eq!(error_info(&e).0, "GRAPH_NOT_FOUND");

        // Malformed digests and contradictory requests: INVALID_ARGUMENT.
        let mut r = full.clone();
        r.map = None;
        r.map_update = Some(proto::MapUpdate { base_digest: "latest".into(), ..Default::default() });
        let e = answer(&s, r).await.unwrap_err();
        assert_eq!((e.code(), e.message().split(':').next().unwrap()), (Code::InvalidArgument, "map_update.base_digest"));
        let mut r = full.clone();
        r.map_update = Some(proto::MapUpdate { base_digest: first.map_digest.clone(), ..Default::default() });
        let e = answer(&s, r).await.unwrap_err();
        assert_eq!((e.code(), e.message().split(':').next().unwrap()), (Code::InvalidArgument, "map_update"));
        let mut r = full.clone();
        r.graph = None;
        r.lighthouses = vec![proto::Lighthouse { id: 1, keyframe_ids: vec![0] }];
        r.graph_update = Some(proto::GraphUpdate { base_digest: first.graph_digest.clone(), robot_keyframe_id: Some(0), ..Default::default() });
        let e = answer(&s, r).await.unwrap_err();
        assert_eq!((e.code(), e.message().split(':').next().unwrap()), (Code::InvalidArgument, "lighthouses"));
        let mut r = full.clone();
        r.map_update = None;
        r.graph_update = Some(proto::GraphUpdate { base_digest: first.graph_digest.clone(), robot_keyframe_id: Some(0), ..Default::default() });
        let e = answer(&s, r).await.unwrap_err();
        assert_eq!((e.code(), e.message().split(':').next().unwrap()), (Code::InvalidArgument, "graph_update"));
    });
}

/// Each bad update is refused naming its field, and the cache is left as
/// it was: the base still answers, and nothing new was kept.
#[test]
fn bad_updates_name_their_field_and_leave_the_cache_as_it_was() {
    runtime().block_on(async {
        let s = AlcService::default();
        let full = run(7, 3, false).requests.remove(2);
        let first = answer(&s, full.clone()).await.unwrap();
        let g = full.graph.as_ref().unwrap();
        let map = full.map.as_ref().unwrap();
        let last_id = g.keyframes.last().unwrap().id;
        let kf = |id: u64| proto::Keyframe { id, ..g.keyframes[0] };
        let graph_update = |u: proto::GraphUpdate| {
            let mut r = full.clone();
            r.graph = None;
            r.lighthouses.clear();
            r.graph_update = Some(proto::GraphUpdate { base_digest: first.graph_digest.clone(), robot_keyframe_id: Some(last_id), ..u });
            r
        };
        let map_update = |u: proto::MapUpdate| {
            let mut r = full.clone();
            r.map = None;
            r.map_update = Some(proto::MapUpdate { base_digest: first.map_digest.clone(), ..u });
            r
        };
        let edge = |a: u64, b: u64| proto::Edge { from_id: a, to_id: b, kind: proto::EdgeKind::Odometry as i32, ..Default::default() };
        let patch = |x: u32, y: u32, w: u32, h: u32| proto::MapPatch { x, y, width: w, height: h, data: vec![0; (w * h) as usize] };
        let cases = vec![
            (graph_update(proto::GraphUpdate { added_keyframes: vec![kf(last_id)], ..Default::default() }), "graph_update.added_keyframes[0].id"),
            (graph_update(proto::GraphUpdate { added_edges: vec![edge(last_id, 1 << 40)], ..Default::default() }), "graph_update.added_edges[0].to_id"),
            (graph_update(proto::GraphUpdate { updated_keyframes: vec![kf(1 << 40)], ..Default::default() }), "graph_update.updated_keyframes[0].id"),
            (map_update(proto::MapUpdate { patches: vec![patch(map.width - 1, 0, 2, 1)], ..Default::default() }), "map_update.patches[0].x"),
            (map_update(proto::MapUpdate { patches: vec![patch(0, map.height, 1, 1)], ..Default::default() }), "map_update.patches[0].y"),
            (
                map_update(proto::MapUpdate {
                    resize: Some(proto::MapResize { origin: map.origin, width: map.width - 1, height: map.height }),
                    ..Default::default()
                }),
                "map_update.resize",
            ),
        ];
        let (maps, graphs) = (s.cache().maps.len(), s.cache().graphs.len());
        for (request, field) in cases {
            let e = answer(&s, request).await.unwrap_err();
            assert_eq!(e.code(), Code::InvalidArgument, "{field}: {e:?}");
            assert_eq!(e.message().split(": ").next().unwrap(), field, "{}", e.message());
            assert_eq!((s.cache().maps.len(), s.cache().graphs.len()), (maps, graphs), "{field}: nothing kept");
        }
        // The base still answers as before.
        let same = answer(&s, graph_update(proto::GraphUpdate::default())).await.unwrap();
        assert_eq!(untimed(same), untimed(first));
    });
}

/// With several tokens, one tenant cannot build on another's states even
/// knowing their digests.
#[test]
fn a_tenant_cannot_use_another_tenants_digest() {
    runtime().block_on(async {
        let server = support::TestServer::start_with(alc::server::ServerConfig {
            auth_token: Some("robot-a-token\nrobot-b-token\n".into()),
            ..Default::default()
        })
        .await;
        let connect = |token: &'static str| {
            let addr = server.addr;
            async move {
                let mut c = ClientConfig::new(format!("http://{addr}"));
                c.token = Some(token.into());
                Client::connect(c).await.unwrap()
            }
        };
        let mut a = connect("robot-a-token").await;
        let mut b = connect("robot-b-token").await;
        let full = run(9, 3, false).requests.remove(1);
        let first = a.compute_target(full.clone()).await.expect("tenant a");
        let mut by_ref = full.clone();
        by_ref.map = None;
        by_ref.map_update = Some(proto::MapUpdate { base_digest: first.map_digest.clone(), ..Default::default() });
        assert!(a.compute_target(by_ref.clone()).await.is_ok(), "a uses its own digest");
        let e = b.compute_target(by_ref).await.unwrap_err();
        assert_eq!(e.code(), Code::FailedPrecondition, "b may not use a's map: {e:?}");
        assert_eq!(error_info(&e).0, "MAP_NOT_FOUND");
        // Both tokens are admitted; another is not.
        let mut c = connect("robot-c-token").await;
        assert_eq!(c.compute_target(full).await.unwrap_err().code(), Code::Unauthenticated);
    });
}

/// A second call on the same map finds the inflated tiles of the first.
#[test]
fn a_second_call_on_a_map_reuses_its_inflated_tiles() {
    runtime().block_on(async {
        let s = AlcService::default();
        let full = run(2, 3, false).requests.remove(2);
        let first = answer(&s, full.clone()).await.unwrap();
        let held = s.cache().maps.get(alc::api::state::Tenant::ANONYMOUS, alc::api::state::Digest::parse("", &first.map_digest).unwrap()).unwrap();
        let tiles = held.tiles.tiles_prepared();
        assert!(tiles > 0, "the first call inflated tiles");
        let again = answer(&s, full).await.unwrap();
        assert_eq!(untimed(again), untimed(first));
        assert_eq!(held.tiles.tiles_prepared(), tiles, "the second call inflated nothing new");
    });
}

/// The sequences above are not trivial: their requests have targets, in
/// 2D and in 3D.
#[test]
fn the_sequences_have_targets() {
    runtime().block_on(async {
        let mut targets = 0;
        let mut calls = 0;
        for seed in 1..6 {
            for r in run(seed, 5, true).requests.into_iter().chain(spatial_run(seed, 5, true).requests) {
                calls += 1;
                let a = answer(&AlcService::default(), r).await.unwrap();
                targets += usize::from(matches!(a.outcome, Some(proto::compute_target_response::Outcome::Target(_))));
            }
        }
        assert!(targets * 2 >= calls, "{targets} targets in {calls} calls");
    });
}

/// Neighbor D-optimality on a held graph state reuses the linearization
/// and factorization a call kept with it: the same answers as a fresh
/// server, for the same robot and for another one, and the cache counts
/// the factorization.
#[test]
fn a_held_graph_state_keeps_its_factorization_and_answers_the_same() {
    runtime().block_on(async {
        let held = AlcService::default();
        let mut requests = run(4, 4, false).requests;
        let dopt = Some(proto::PlannerParameters { metric: proto::UncertaintyMetric::NeighborDOpt as i32, ..Default::default() });
        for r in &mut requests {
            r.parameters = dopt;
            assert!(r.graph.as_ref().unwrap().edges.iter().all(|e| !e.information.is_empty()), "the exploration carries information");
        }
        let full = requests.pop().unwrap();
        let first = answer(&held, full.clone()).await.expect("D-opt call");
        let key = alc::api::state::Digest::parse("", &first.graph_digest).unwrap();
        let state = held.cache().graphs.get(alc::api::state::Tenant::ANONYMOUS, key).unwrap();
        let kept = state.factors.held_bytes().expect("the factorization was kept");
        assert!(held.cache().graphs.bytes() >= kept as u64, "the shelf counts the factorization");
        let g = full.graph.as_ref().unwrap();
        for robot in [g.robot_keyframe_id.unwrap(), g.keyframes[g.keyframes.len() / 2].id] {
            let mut by_ref = full.clone();
            by_ref.graph = None;
            by_ref.lighthouses.clear();
            by_ref.graph_update = Some(proto::GraphUpdate { base_digest: first.graph_digest.clone(), robot_keyframe_id: Some(robot), ..Default::default() });
            let mut whole = full.clone();
            whole.graph.as_mut().unwrap().robot_keyframe_id = Some(robot);
            let expected = answer(&AlcService::default(), whole).await.unwrap();
            let got = answer(&held, by_ref).await.unwrap();
            assert_eq!(untimed(got), untimed(expected), "robot {robot}");
        }
    });
}
