//! End-to-end: the real server on loopback, called with the generated
//! client.

use alc_test_support as support;

use alc::proto::{self, compute_target_response::Outcome};
use alc_scenarios as scenarios;
use support::{TestServer, target, to_spatial};

fn position(r: &proto::ComputeTargetRequest, id: u64) -> (f64, f64) {
    let kf = r.graph.as_ref().unwrap().keyframes.iter().find(|k| k.id == id).unwrap();
    match kf.pose.as_ref().unwrap() {
        proto::keyframe::Pose::Planar(p) => (p.x, p.y),
        proto::keyframe::Pose::Spatial(p) => (p.position.unwrap().x, p.position.unwrap().y),
    }
}

#[tokio::test]
async fn fig1_loop_returns_to_where_map_is_short_and_graph_is_long() {
    let server = TestServer::start().await;
    let mut client = server.client().await;
    let request = scenarios::fig1_loop();
    let response = client.compute_target(request.clone()).await.expect("ComputeTarget").into_inner();
    let t = target(&response);
    let (x, y) = position(&request, t.representative_keyframe_id);
    // The target is where the loop started, in the bottom-left corner near
    // (1.5, 1.5): a few metres from the robot on the map, ~50 m back along
    // the graph. (Not exactly at the first keyframe: a seed a few metres on
    // has more keyframes in its cluster, so a larger P_LC by Eq. 9.)
    assert!(x < 5.0 && y < 3.0, "target at ({x}, {y})");
    let l_m = t.map_distance.unwrap();
    assert!(l_m < 5.0, "l_M = {l_m}");
    assert!(t.graph_distance > 40.0, "l_G = {}", t.graph_distance);
    // It beats every candidate elsewhere on the loop.
    for c in &response.candidates {
        if let Some(r) = c.reward {
            assert!(r <= t.reward.unwrap());
        }
    }
    assert!((t.uncertainty_reduction.unwrap() - (t.graph_distance - l_m)).abs() < 1e-9, "Eq. 8");
    assert_eq!(t.status, proto::CandidateStatus::Evaluated as i32);
    assert!(t.reward.unwrap() <= t.reward_upper_bound + 1e-12);
    // The path runs from the robot to the target.
    let (first, last) = (response.path.first().unwrap(), response.path.last().unwrap());
    assert_eq!((first.x, first.y), position(&request, request.graph.as_ref().unwrap().robot_keyframe_id.unwrap()));
    assert_eq!((last.x, last.y), (x, y));
    let stats = response.statistics.unwrap();
    assert_eq!(stats.candidate_count as usize, response.candidates.len());
    // The default strategy probes at least the target: by A* (cells
    // expanded) or, on a free straight line, by walking it.
    assert!(stats.astar_calls >= 1 && stats.cells_expanded + stats.cells_line_checked > 0);
    // The distance metric needs no marginal.
    assert_eq!(stats.exact_marginals, 0);
    // The chosen candidate is listed among the candidates at its index.
    assert_eq!(&response.candidates[t.index as usize], t);
    server.stop().await;
}

#[tokio::test]
async fn branch_and_bound_needs_fewer_astar_calls_than_exhaustive_for_the_same_target() {
    let server = TestServer::start().await;
    let mut client = server.client().await;
    let request = scenarios::lawnmower_room();
    let run = |strategy: proto::SelectionStrategy| {
        let mut r = request.clone();
        r.parameters.as_mut().unwrap().strategy = strategy.into();
        r
    };
    let bnb_request = run(proto::SelectionStrategy::BranchAndBound);
    let ex_request = run(proto::SelectionStrategy::Exhaustive);
    let bnb = client.compute_target(bnb_request).await.unwrap().into_inner();
    let ex = client.compute_target(ex_request).await.unwrap().into_inner();
    let (tb, te) = (target(&bnb), target(&ex));
    assert_eq!(tb.index, te.index);
    assert_eq!(tb.reward, te.reward);
    let (sb, se) = (bnb.statistics.unwrap(), ex.statistics.unwrap());
    println!(
        "lawnmower_room: N_tau = {}; branch and bound: {} A* calls, {} cells expanded; exhaustive: {} A* calls, {} cells expanded",
        sb.candidate_count, sb.astar_calls, sb.cells_expanded, se.astar_calls, se.cells_expanded
    );
    assert!(sb.candidate_count >= 50, "many candidates: {}", sb.candidate_count);
    assert_eq!(se.astar_calls, se.candidate_count, "exhaustive searches every candidate");
    assert!(sb.astar_calls < se.astar_calls);
    assert!(sb.cells_expanded < se.cells_expanded);
    let pruned = bnb.candidates.iter().filter(|c| c.status == proto::CandidateStatus::Pruned as i32).count();
    assert_eq!(pruned as u32 + sb.astar_calls, sb.candidate_count);
    // Every pruned candidate's bound is below the chosen reward (Alg. 2 line 5).
    for c in bnb.candidates.iter().filter(|c| c.status == proto::CandidateStatus::Pruned as i32) {
        assert!(c.reward_upper_bound < tb.reward.unwrap());
        assert!(c.reward.is_none() && c.map_distance.is_none());
    }
    server.stop().await;
}

#[tokio::test]
async fn trigger_fires_only_once_enough_time_has_passed() {
    let server = TestServer::start().await;
    let mut client = server.client().await;
    let mut base = scenarios::fig1_loop();
    base.parameters = Some(proto::PlannerParameters {
        trigger_schedule: Some(proto::ThresholdSchedule {
            shape: proto::ThresholdShape::Linear.into(),
            initial: Some(100.0),
            floor: Some(5.0),
            time_constant: Some(100.0),
        }),
        ..Default::default()
    });
    let ask = |seconds: f64| base.should_trigger_request(seconds);
    let mut answers = Vec::new();
    for seconds in [0.0, 30.0, 60.0, 90.0, 200.0] {
        let r = client.should_trigger(ask(seconds)).await.unwrap().into_inner();
        let du = r.uncertainty_reduction.expect("there is a target");
        let plan_du = target(r.plan.as_ref().unwrap()).uncertainty_reduction.unwrap();
        assert_eq!(du, plan_du, "ΔU(τ*) is the plan's target's");
        // Linear: θ(t) = max(5, 100 - 0.95 t).
        assert!((r.threshold - (100.0 - 0.95 * seconds).max(5.0)).abs() < 1e-9);
        assert_eq!(r.trigger, du > r.threshold);
        answers.push((seconds, r.trigger, du));
    }
    // ΔU(τ*) is ~47 m: below θ at 0 s and 30 s, above it from 60 s on.
    let fired: Vec<bool> = answers.iter().map(|a| a.1).collect();
    assert_eq!(fired, [false, false, true, true, true], "{answers:?}");
    server.stop().await;
}

#[tokio::test]
async fn no_candidates_is_an_answer_not_an_error() {
    let server = TestServer::start().await;
    let mut client = server.client().await;
    let mut request = scenarios::fig1_loop();
    request.parameters = Some(proto::PlannerParameters { min_view_score: Some(1.0), ..Default::default() });
    let r = client.compute_target(request).await.unwrap().into_inner();
    assert_eq!(r.outcome, Some(Outcome::NoTargetReason(proto::NoTargetReason::NoCandidates.into())));
    assert!(r.candidates.is_empty() && r.path.is_empty());
    assert_eq!(r.statistics.unwrap().astar_calls, 0);
    server.stop().await;
}

#[tokio::test]
async fn unreachable_candidates_and_blocked_robot_are_reported() {
    let server = TestServer::start().await;
    let mut client = server.client().await;
    // Cut the Fig. 1 loop twice, across the left corridor at y = 3 and
    // across the top corridor at x = 10: the robot (at (1.5, 4)) keeps only
    // the top-left part.
    let mut request = scenarios::fig1_loop();
    let walls = [(3.0, 3.0, 17.0, 9.0), (0.0, 2.8, 3.0, 3.2), (9.8, 9.0, 10.2, 12.0)];
    request.map = Some(scenarios::walled_grid(20.0, 12.0, 0.1, &walls));
    request.parameters = Some(proto::PlannerParameters { min_graph_distance: Some(0.5), ..Default::default() });
    let r = client.compute_target(request.clone()).await.unwrap().into_inner();
    let t = target(&r);
    let unreachable =
        r.candidates.iter().filter(|c| c.status == proto::CandidateStatus::Unreachable as i32).count();
    assert!(unreachable > 0, "the candidates beyond the wall are unreachable");
    let (x, y) = position(&request, t.representative_keyframe_id);
    assert!(y > 3.0 && x < 10.0, "the target ({x}, {y}) is on the robot's side");
    for c in &r.candidates {
        let (x, y) = c.representative_pose.map(|p| (p.x, p.y)).unwrap();
        if y < 2.8 || x > 10.2 {
            assert_eq!(c.status, proto::CandidateStatus::Unreachable as i32, "candidate at ({x}, {y})");
        }
    }

    // A robot inside an obstacle with no free cell within the snap radius.
    request.map = Some(scenarios::walled_grid(20.0, 12.0, 0.1, &[(3.0, 3.0, 17.0, 9.0), (0.0, 3.0, 3.0, 5.0)]));
    let r = client.compute_target(request).await.unwrap().into_inner();
    assert_eq!(r.outcome, Some(Outcome::NoTargetReason(proto::NoTargetReason::RobotBlocked.into())));
    server.stop().await;
}

#[tokio::test]
async fn spatial_graph_is_projected_on_the_grid_plane() {
    let server = TestServer::start().await;
    let mut client = server.client().await;
    let planar = scenarios::fig1_loop();
    let spatial = to_spatial(planar.clone(), 0.0);
    let a = client.compute_target(planar).await.unwrap().into_inner();
    let b = client.compute_target(spatial).await.unwrap().into_inner();
    let (ta, tb) = (target(&a), target(&b));
    assert_eq!(ta.representative_keyframe_id, tb.representative_keyframe_id);
    assert!((ta.reward.unwrap() - tb.reward.unwrap()).abs() < 1e-9);
    assert!((ta.representative_pose.unwrap().yaw - tb.representative_pose.unwrap().yaw).abs() < 1e-9);
    server.stop().await;
}

#[tokio::test]
async fn health_and_reflection_are_served() {
    use tonic_health::pb::{HealthCheckRequest, health_check_response::ServingStatus, health_client::HealthClient};
    use tonic_reflection::pb::v1::{
        ServerReflectionRequest, server_reflection_client::ServerReflectionClient,
        server_reflection_request::MessageRequest, server_reflection_response::MessageResponse,
    };
    let server = TestServer::start().await;
    let channel = server.channel().await;
    let mut health = HealthClient::new(channel.clone());
    for service in ["", alc::server::SERVICE_NAME] {
        let r = health.check(HealthCheckRequest { service: service.into() }).await.unwrap().into_inner();
        assert_eq!(r.status, ServingStatus::Serving as i32, "service {service:?}");
    }
    let mut reflection = ServerReflectionClient::new(channel.clone());
    let request = ServerReflectionRequest { host: String::new(), message_request: Some(MessageRequest::ListServices(String::new())) };
    let mut stream = reflection.server_reflection_info(tokio_stream::iter([request])).await.unwrap().into_inner();
    let reply = stream.message().await.unwrap().unwrap();
    let Some(MessageResponse::ListServicesResponse(list)) = reply.message_response else { panic!("{reply:?}") };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    assert!(names.contains(&alc::server::SERVICE_NAME.to_string()), "{names:?}");
    assert!(names.contains(&"grpc.health.v1.Health".to_string()), "{names:?}");

    // The v1alpha protocol, which older grpcurl versions use, answers too.
    use tonic_reflection::pb::v1alpha::{
        ServerReflectionRequest as AlphaRequest, server_reflection_client::ServerReflectionClient as AlphaClient,
        server_reflection_request::MessageRequest as AlphaMessage,
        server_reflection_response::MessageResponse as AlphaResponse,
    };
    let mut alpha = AlphaClient::new(channel);
    let request = AlphaRequest {
        host: String::new(),
        message_request: Some(AlphaMessage::FileContainingSymbol("alc.v1.ComputeTargetRequest".into())),
    };
    let mut stream = alpha.server_reflection_info(tokio_stream::iter([request])).await.unwrap().into_inner();
    let reply = stream.message().await.unwrap().unwrap();
    assert!(matches!(reply.message_response, Some(AlphaResponse::FileDescriptorResponse(ref f)) if !f.file_descriptor_proto.is_empty()));
    server.stop().await;
}

#[tokio::test]
async fn an_excluded_target_gives_way_to_the_next_best_in_full_and_by_reference() {
    let server = TestServer::start().await;
    let mut client = server.client().await;
    let request = scenarios::fig1_loop();
    let first = client.compute_target(request.clone()).await.expect("ComputeTarget").into_inner();
    let t = target(&first).clone();
    let p = t.representative_pose.unwrap();
    // The next best outside a 1 m disc around τ*, from the first answer:
    // every candidate it evaluated keeps its reward.
    let inside = |c: &proto::Candidate| {
        let q = c.representative_pose.unwrap();
        (q.x - p.x).hypot(q.y - p.y) <= 1.0
    };
    let mut excluded = request.clone();
    excluded.excluded = vec![proto::ExcludedArea { center: Some(proto::Point2D { x: p.x, y: p.y }), radius: 1.0 }];
    let second = client.compute_target(excluded.clone()).await.expect("ComputeTarget with an exclusion").into_inner();
    let u = target(&second);
    assert!(!inside(u), "the new target lies outside the disc");
    assert_eq!(second.candidates.len(), first.candidates.len());
    for (a, b) in second.candidates.iter().zip(&first.candidates) {
        if inside(b) {
            assert_eq!(a.status, proto::CandidateStatus::Excluded as i32, "candidate {}", a.index);
            assert_eq!((a.reward, a.map_distance), (None, None));
        } else if let (Some(ra), Some(rb)) = (a.reward, b.reward) {
            assert_eq!(ra, rb, "candidate {}", a.index);
        }
        assert_eq!(a.reward_upper_bound, b.reward_upper_bound);
    }
    for c in second.candidates.iter().filter(|c| !inside(c)) {
        assert!(c.reward.is_none_or(|r| r <= u.reward.unwrap()));
    }
    // The same exclusion on a ShouldTrigger request, and on a request by
    // reference to the state the server holds: the same target. The
    // exclusion is not kept: the next call without it gets τ* again.
    let trig = client.should_trigger(excluded.should_trigger_request(0.0)).await.expect("ShouldTrigger").into_inner();
    assert_eq!(target(trig.plan.as_ref().unwrap()).index, u.index);
    let mut by_reference = excluded.clone();
    by_reference.graph = None;
    by_reference.lighthouses.clear();
    by_reference.graph_update = alc_client::graph_update(
        request.graph.as_ref().unwrap(),
        &request.lighthouses,
        &second.graph_digest,
        request.graph.as_ref().unwrap(),
        &request.lighthouses,
    );
    assert!(by_reference.graph_update.is_some());
    let third = client.compute_target(by_reference.clone()).await.expect("by reference").into_inner();
    assert_eq!(target(&third).index, u.index);
    by_reference.excluded.clear();
    let fourth = client.compute_target(by_reference).await.expect("by reference, no exclusion").into_inner();
    assert_eq!(target(&fourth).index, t.index);
    // Every candidate excluded: no target, with the reason.
    let mut all = request.clone();
    all.excluded = first
        .candidates
        .iter()
        .map(|c| {
            let q = c.representative_pose.unwrap();
            proto::ExcludedArea { center: Some(proto::Point2D { x: q.x, y: q.y }), radius: 0.0 }
        })
        .collect();
    let none = client.compute_target(all).await.expect("all excluded").into_inner();
    assert_eq!(none.outcome, Some(Outcome::NoTargetReason(proto::NoTargetReason::AllExcluded as i32)));
    assert!(none.path.is_empty());
    server.stop().await;
}
