//! End-to-end with the Neighbor D-optimality metric (Eqs. 5-6) on 2D and
//! 3D graphs, over the wire.

use alc_test_support as support;

use alc::proto;
use alc_scenarios as scenarios;
use support::{TestServer, target, to_spatial};
use std::path::Path;

/// Neighbor D-optimality as the paper's ratio (Eq. 6), which these tests
/// check; `the_default_scale_is_the_log_ratio_per_degree_of_freedom`
/// relates it to the default.
fn neighbor_params() -> proto::PlannerParameters {
    proto::PlannerParameters {
        metric: proto::UncertaintyMetric::NeighborDOpt.into(),
        d_optimality_scale: proto::DOptimalityScale::Ratio.into(),
        ..Default::default()
    }
}

/// Gives every edge of the Fig. 1 loop an information matrix (odometry
/// σ = 5 cm, 0.01 rad per edge) and a measurement equal to the estimate.
fn with_information(mut r: proto::ComputeTargetRequest, spatial: bool) -> proto::ComputeTargetRequest {
    let g = r.graph.as_mut().unwrap();
    for e in &mut g.edges {
        e.information = if spatial {
            // Upper triangle of diag(400, 400, 400, 4e4, 4e4, 4e4) over
            // (x, y, z, qx, qy, qz): rotation σ = 0.01 rad is qvec σ = 0.005.
            let mut v = Vec::new();
            for row in 0..6 {
                for col in row..6 {
                    v.push(if row != col { 0.0 } else if row < 3 { 400.0 } else { 4e4 });
                }
            }
            v
        } else {
            vec![400.0, 0.0, 0.0, 400.0, 0.0, 1e4]
        };
    }
    r
}

fn check_candidates(r: &proto::ComputeTargetResponse) {
    // A small graph: every candidate's marginal is recovered, as the
    // statistics say (the lazy search starts at 5,000 keyframes).
    let stats = r.statistics.as_ref().unwrap();
    assert_eq!(stats.exact_marginals, u64::from(stats.candidate_count), "{stats:?}");
    for c in &r.candidates {
        if let Some(du) = c.uncertainty_reduction {
            assert!(du.is_finite() && du >= 1.0, "ΔU is a ratio >= 1 (Eq. 6): {du}");
            assert!(c.reward.unwrap() <= c.reward_upper_bound);
        }
    }
}

/// The Fig. 1 loop (in 3D at z = 0.3 m when `spatial`) with information on
/// every edge, asking for Neighbor D-optimality.
fn fig1_neighbor(spatial: bool) -> proto::ComputeTargetRequest {
    let base = scenarios::fig1_loop();
    let base = if spatial { to_spatial(base, 0.3) } else { base };
    let mut request = with_information(base, spatial);
    request.parameters = Some(neighbor_params());
    request
}

#[tokio::test]
async fn neighbor_d_opt_on_the_fig1_loop_in_2d_and_3d() {
    let server = TestServer::start().await;
    let mut client = server.client().await;
    for spatial in [false, true] {
        let mut request = fig1_neighbor(spatial);
        let response = client.compute_target(request.clone()).await.unwrap().into_inner();
        check_candidates(&response);
        let t = target(&response);
        let p = t.representative_pose.unwrap();
        // The relative uncertainty grows along the odometry chain, so the
        // largest reduction is where the loop started, as with Eq. 8.
        assert!(p.x < 5.0 && p.y < 3.0, "spatial = {spatial}: target at ({}, {})", p.x, p.y);
        assert!(t.uncertainty_reduction.unwrap() > 10.0, "{:?}", t.uncertainty_reduction);

        // Branch and bound and exhaustive search agree on this metric too.
        request.parameters.as_mut().unwrap().strategy = proto::SelectionStrategy::Exhaustive.into();
        let exhaustive = client.compute_target(request.clone()).await.unwrap().into_inner();
        assert_eq!(target(&exhaustive).index, t.index);
        assert_eq!(target(&exhaustive).reward, t.reward);
        assert!(exhaustive.statistics.unwrap().astar_calls >= response.statistics.unwrap().astar_calls);

        // ShouldTrigger: a threshold above ΔU(τ*) holds, one below fires.
        let du = t.uncertainty_reduction.unwrap();
        for (initial, fires) in [(du * 2.0, false), (du / 2.0, true)] {
            request.parameters = Some(proto::PlannerParameters {
                trigger_schedule: Some(proto::ThresholdSchedule {
                    initial: Some(initial),
                    floor: Some(initial),
                    ..Default::default()
                }),
                ..neighbor_params()
            });
            let r = client.should_trigger(request.should_trigger_request(5.0)).await.unwrap().into_inner();
            assert_eq!(r.trigger, fires, "threshold {initial}, ΔU {du}");
            assert_eq!(r.uncertainty_reduction, Some(du));
        }
    }
    server.stop().await;
}

#[tokio::test]
async fn neighbor_d_opt_needs_information_on_every_edge() {
    let server = TestServer::start().await;
    let mut client = server.client().await;
    let mut request = scenarios::fig1_loop();
    request.parameters = Some(neighbor_params());
    let status = client.compute_target(request).await.unwrap_err();
    assert_eq!(status.code(), tonic::Code::InvalidArgument);
    assert!(
        status.message().starts_with("graph.edges[0].information: required when parameters.metric is UNCERTAINTY_METRIC_NEIGHBOR_D_OPT"),
        "{}",
        status.message()
    );
    let mut bad_noise = with_information(scenarios::fig1_loop(), false);
    bad_noise.parameters = Some(proto::PlannerParameters {
        closure_noise: Some(proto::ClosureNoise { rotation_variance: Some(0.0), ..Default::default() }),
        ..neighbor_params()
    });
    let status = client.compute_target(bad_noise).await.unwrap_err();
    assert!(status.message().starts_with("parameters.closure_noise.rotation_variance: must be in [1e-18, 1e270], got 0"), "{}", status.message());
    server.stop().await;
}

/// A real graph from `data/graphs/` in an all-free map around it.
fn real_graph_request(file: &str) -> proto::ComputeTargetRequest {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("data/graphs").join(file);
    let graph_file = alc_formats::read_graph(&path).unwrap();
    let last = graph_file.vertices.last().unwrap().id;
    let graph = graph_file.to_proto_graph(last, |id| 0.4 + 0.5 * ((id * 7919 % 101) as f64 / 100.0));
    let (mut lo, mut hi) = ((f64::MAX, f64::MAX), (f64::MIN, f64::MIN));
    for v in &graph_file.vertices {
        let p = v.pose.planar_position();
        lo = (lo.0.min(p.x), lo.1.min(p.y));
        hi = (hi.0.max(p.x), hi.1.max(p.y));
    }
    let resolution = 0.25;
    let (width, height) = ((((hi.0 - lo.0) + 4.0) / resolution) as u32, (((hi.1 - lo.1) + 4.0) / resolution) as u32);
    let map = proto::OccupancyGrid {
        resolution,
        origin: Some(proto::Pose2D { x: lo.0 - 2.0, y: lo.1 - 2.0, yaw: 0.0 }),
        width,
        height,
        data: vec![0; (width * height) as usize],
    };
    proto::ComputeTargetRequest {
        graph: Some(graph),
        map: Some(map),
        traversability: None,
        lighthouses: vec![],
        parameters: Some(neighbor_params()),
        ..Default::default()
    }
}

#[tokio::test]
async fn neighbor_d_opt_on_real_2d_and_3d_graphs() {
    let server = TestServer::start().await;
    let mut client = server.client().await;
    for file in ["intel.g2o", "sphere2500.g2o"] {
        let request = real_graph_request(file);
        let response = client.compute_target(request).await.unwrap_or_else(|e| panic!("{file}: {e}")).into_inner();
        check_candidates(&response);
        let stats = response.statistics.unwrap();
        println!(
            "{file}: N_tau = {}, A* calls = {}, compute {:.3} s",
            stats.candidate_count, stats.astar_calls, stats.compute_seconds
        );
        assert!(stats.candidate_count > 0, "{file}");
        let t = target(&response);
        assert!(t.uncertainty_reduction.unwrap() >= 1.0);
    }
    server.stop().await;
}

#[tokio::test]
async fn information_of_any_scale_gives_the_exact_reduction_or_names_the_graph() {
    // Every information matrix of the Fig. 1 loop times `s`. Σ_- scales by
    // 1/s while Σ_l does not, so ΔU = det(Σ_-/s + Σ_l)/det Σ_l: 1 to double
    // precision for s = 1e300; beyond the largest double for s = 1e-300 and
    // 1e-308 (entries down to 1e-308·400, valid and positive definite),
    // which must be an error naming the graph, not a saturated or collapsed
    // ΔU.
    let server = TestServer::start().await;
    let mut client = server.client().await;
    for spatial in [false, true] {
        let request = fig1_neighbor(spatial);
        let scale = |s: f64| {
            let mut r = request.clone();
            for e in &mut r.graph.as_mut().unwrap().edges {
                e.information.iter_mut().for_each(|x| *x *= s);
            }
            r
        };
        let huge = client.compute_target(scale(1e300)).await.unwrap().into_inner();
        check_candidates(&huge);
        assert!(huge.candidates.iter().all(|c| c.uncertainty_reduction.is_none_or(|du| du == 1.0)), "spatial = {spatial}");
        // Weaker information, larger ΔU, still a double.
        let one = target(&client.compute_target(scale(1.0)).await.unwrap().into_inner()).uncertainty_reduction.unwrap();
        let weak = target(&client.compute_target(scale(1e-20)).await.unwrap().into_inner()).uncertainty_reduction.unwrap();
        assert!(weak.is_finite() && weak > 1e20 * one, "spatial = {spatial}: {weak} vs {one}");
        for s in [1e-300, 1e-308] {
            let status = client.compute_target(scale(s)).await.unwrap_err();
            assert_eq!(status.code(), tonic::Code::InvalidArgument, "spatial = {spatial}, s = {s:e}");
            assert!(
                status.message().starts_with("graph: Neighbor D-optimality's ΔU between keyframes")
                    && status.message().contains("beyond the double range"),
                "spatial = {spatial}, s = {s:e}: {}",
                status.message()
            );
        }
    }
    server.stop().await;
}

/// The default scale, `D_OPTIMALITY_SCALE_LOG_PER_DOF`, is
/// `ln(det Σ_- / det Σ_+) / n` with `n` = 3 in SE(2) and 6 in SE(3): the
/// same search as the paper's ratio (Eq. 6), every ΔU its log per degree
/// of freedom, R (Eq. 10) with that ΔU and its default `c_t` = 0.01 per m,
/// and the trigger thresholds (Sec. VI-A) on that scale: θ(0) = 1.25 nats
/// per degree of freedom, falling to 0.5.
#[tokio::test]
async fn the_default_scale_is_the_log_ratio_per_degree_of_freedom() {
    let server = TestServer::start().await;
    let mut client = server.client().await;
    for (spatial, dof) in [(false, 3.0), (true, 6.0)] {
        let mut ratio = fig1_neighbor(spatial);
        ratio.parameters.as_mut().unwrap().strategy = proto::SelectionStrategy::Exhaustive.into();
        let mut log = ratio.clone();
        log.parameters.as_mut().unwrap().d_optimality_scale = proto::DOptimalityScale::Unspecified.into();
        let a = client.compute_target(ratio.clone()).await.unwrap().into_inner();
        let b = client.compute_target(log.clone()).await.unwrap().into_inner();
        assert_eq!(a.candidates.len(), b.candidates.len());
        let mut evaluated = 0;
        for (x, y) in a.candidates.iter().zip(&b.candidates) {
            assert_eq!((x.index, x.map_distance, x.loop_closure_probability), (y.index, y.map_distance, y.loop_closure_probability));
            let (Some(r), Some(l)) = (x.uncertainty_reduction, y.uncertainty_reduction) else { continue };
            evaluated += 1;
            assert!((l - r.ln() / dof).abs() <= 1e-12 * (1.0 + l.abs()), "spatial = {spatial}: {l} vs ln({r}) / {dof}");
            let (p, m) = (y.loop_closure_probability.unwrap(), y.map_distance.unwrap());
            let want = p * l - 0.01 * m;
            assert!((y.reward.unwrap() - want).abs() <= 1e-12 * (1.0 + want.abs()), "R {:?} vs {want}", y.reward);
        }
        assert!(evaluated > 3, "{evaluated}");
        // Readable magnitudes: the 3D ratio is in the thousands or more,
        // its log per degree of freedom of order 1.
        let best = target(&b).uncertainty_reduction.unwrap();
        assert!((0.1..5.0).contains(&best), "spatial = {spatial}: ΔU {best}");

        // The default schedule on this scale: right after a loop closure
        // (t = 0) the threshold is 1.25 and this loop does not trigger; long
        // after, it falls to 0.5, and the loop's gain does.
        let now = client.should_trigger(log.should_trigger_request(0.0)).await.unwrap().into_inner();
        assert_eq!(now.threshold, 1.25);
        assert!(!now.trigger, "spatial = {spatial}: triggered at t = 0 with ΔU {:?}", now.uncertainty_reduction);
        let later = client.should_trigger(log.should_trigger_request(3600.0)).await.unwrap().into_inner();
        assert!((later.threshold - 0.5).abs() < 1e-9, "{}", later.threshold);
        assert!(later.trigger, "spatial = {spatial}: ΔU {:?}", later.uncertainty_reduction);
        // The paper's ratio keeps the distance metric's schedule, 10 at t = 0.
        let paper = client.should_trigger(ratio.should_trigger_request(0.0)).await.unwrap().into_inner();
        assert_eq!(paper.threshold, 10.0);
    }
}
