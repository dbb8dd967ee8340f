//! The committed JSON requests (what the README's grpcurl example sends)
//! decode under the proto3 JSON mapping and get a sensible answer.

use alc_test_support as support;

use alc::proto::{self, compute_target_response::Outcome};
use support::TestServer;

fn from_json<M: prost::Message + Default>(name: &str, path: &str) -> M {
    alc_formats::requests::read_json(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(path), name).unwrap_or_else(|e| panic!("{e}"))
}

#[tokio::test]
async fn committed_compute_target_json_gets_the_fig1_target() {
    let request: proto::ComputeTargetRequest =
        from_json("alc.v1.ComputeTargetRequest", "examples/requests/compute_target.json");
    // It is the Fig. 1 scenario on a 0.25 m grid.
    let expected = alc_scenarios::fig1_loop_at(0.25);
    assert_eq!(request.graph, expected.graph);
    assert_eq!(request.map, expected.map);
    let server = TestServer::start().await;
    let response = server.client().await.compute_target(request).await.unwrap().into_inner();
    let Some(Outcome::Target(t)) = response.outcome else { panic!("{:?}", response.outcome) };
    let p = t.representative_pose.unwrap();
    assert!(p.x < 5.0 && p.y < 3.0, "target near the loop's start, got ({}, {})", p.x, p.y);
    server.stop().await;
}

#[tokio::test]
async fn committed_should_trigger_json_triggers() {
    let request: proto::ShouldTriggerRequest =
        from_json("alc.v1.ShouldTriggerRequest", "examples/requests/should_trigger.json");
    assert_eq!(request.seconds_since_last_loop_closure, 90.0);
    let server = TestServer::start().await;
    let response = server.client().await.should_trigger(request).await.unwrap().into_inner();
    // Default schedule at 90 s: 2 + 8 exp(-0.75) = 5.78; ΔU(τ*) is ~45 m.
    assert!((response.threshold - (2.0 + 8.0 * (-0.75f64).exp())).abs() < 1e-9);
    assert!(response.trigger, "{response:?}");
    server.stop().await;
}

/// The committed attempts are the first 30 of the design page's example
/// log, and the server fits them.
#[tokio::test]
async fn committed_calibrate_json_is_the_example_log_and_is_fitted() {
    let request: proto::CalibrateLoopClosureRequest = from_json("alc.v1.CalibrateLoopClosureRequest", "examples/requests/calibrate.json");
    let log = std::fs::read_to_string(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/design/calibration-example.jsonl")).unwrap();
    assert_eq!(request.attempts.len(), 30);
    for (a, line) in request.attempts.iter().zip(log.lines()) {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        assert_eq!(a.closed, v["closed"].as_bool().unwrap());
        let members: Vec<(f64, f64)> = v["members"].as_array().unwrap().iter().map(|m| (m["view_score"].as_f64().unwrap(), m["l_minus"].as_f64().unwrap())).collect();
        assert_eq!(a.members.iter().map(|m| (m.view_score, m.l_minus)).collect::<Vec<_>>(), members);
    }
    let server = TestServer::start().await;
    let response = server.client().await.calibrate_loop_closure(request).await.unwrap().into_inner();
    let p = response.parameters.unwrap();
    // 30 attempts from c_v = 0.8, c_l = 12 m move the defaults (2, 30 m) towards them.
    assert!(p.view_score_gain.unwrap() < 2.0 && p.loop_closure_length_scale.unwrap() < 30.0, "{p:?}");
    assert!(response.cross_validation.is_some());
    server.stop().await;
}
