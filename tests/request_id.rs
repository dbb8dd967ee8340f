//! The request id: the client's W3C trace id, or a fresh one, echoed in
//! `x-request-id` and carried by every log line of the call. Its own test
//! binary: the log subscriber is per process.

use alc_test_support as support;

use support::TestServer;

/// Log lines written by this process, captured by the test's subscriber.
#[derive(Clone, Default)]
struct Logs(std::sync::Arc<std::sync::Mutex<Vec<u8>>>);

impl std::io::Write for Logs {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().extend_from_slice(b);
        Ok(b.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

/// The client's W3C trace id (or, without a `traceparent`, a fresh id) is
/// the call's request id: echoed in `x-request-id`, on answers and
/// refusals alike, and a field of every log line the call writes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_request_id_is_in_the_response_and_every_log_line() {
    let logs = Logs::default();
    let writer = logs.clone();
    tracing_subscriber::fmt().with_ansi(false).with_writer(move || writer.clone()).try_init().expect("the only subscriber");
    let server = TestServer::start().await;
    let mut client = server.client().await;
    let trace = "4bf92f3577b34da6a3ce929d0e0e4736";
    let with_trace = |r| {
        let mut r = tonic::Request::new(r);
        r.metadata_mut().insert("traceparent", format!("00-{trace}-00f067aa0ba902b7-01").parse().unwrap());
        r
    };
    let good = alc_scenarios::fig1_loop();
    let answered = client.compute_target(with_trace(good.clone())).await.expect("planned");
    assert_eq!(answered.metadata().get("x-request-id").and_then(|v| v.to_str().ok()), Some(trace));
    let mut bad = good.clone();
    bad.graph.as_mut().unwrap().robot_keyframe_id = Some(424_242);
    let refused = client.compute_target(with_trace(bad)).await.expect_err("invalid");
    assert_eq!(refused.metadata().get("x-request-id").and_then(|v| v.to_str().ok()), Some(trace));
    // Without a traceparent: a fresh id per call.
    let ids: Vec<String> = futures_ids(&mut client, &good).await;
    assert!(ids.iter().all(|id| id.len() == 32 && id != trace) && ids[0] != ids[1], "{ids:?}");
    server.stop().await;
    // A call refused before planning (here by the bearer-token check) has
    // its id too, in the header and in the refusal's log line.
    let locked = TestServer::start_with(alc::server::ServerConfig { auth_token: Some("s3cret".into()), ..Default::default() }).await;
    let unauthenticated = locked.client().await.compute_target(with_trace(good.clone())).await.expect_err("no token");
    assert_eq!(unauthenticated.code(), tonic::Code::Unauthenticated);
    assert_eq!(unauthenticated.metadata().get("x-request-id").and_then(|v| v.to_str().ok()), Some(trace));
    locked.stop().await;

    let text = String::from_utf8(logs.0.lock().unwrap().clone()).unwrap();
    let lines: Vec<&str> = text.lines().filter(|l| l.contains("ComputeTarget")).collect();
    assert!(lines.iter().filter(|l| l.contains("finished")).count() >= 4, "{text}");
    for line in &lines {
        assert!(line.contains("request_id="), "a call's log line without its request id: {line}");
    }
    let traced: Vec<&&str> = lines.iter().filter(|l| l.contains(&format!("request_id={trace}"))).collect();
    assert!(traced.iter().any(|l| l.contains("finished") && l.contains("outcome")), "{text}");
    assert!(traced.iter().any(|l| l.contains("invalid argument")), "{text}");
    assert!(traced.iter().any(|l| l.contains("missing or wrong bearer token")), "{text}");
    assert!(traced.iter().any(|l| l.contains("finished before planning") && l.contains("outcome=Unauthenticated")), "{text}");
    for id in &ids {
        assert!(lines.iter().any(|l| l.contains(&format!("request_id={id}")) && l.contains("finished")), "{id}: {text}");
    }
}

/// Two untraced calls' request ids.
async fn futures_ids(
    client: &mut alc::proto::active_loop_closure_client::ActiveLoopClosureClient<tonic::transport::Channel>,
    request: &alc::proto::ComputeTargetRequest,
) -> Vec<String> {
    let mut ids = Vec::new();
    for _ in 0..2 {
        let r = client.compute_target(request.clone()).await.expect("planned");
        ids.push(r.metadata().get("x-request-id").and_then(|v| v.to_str().ok()).expect("an id").to_string());
    }
    ids
}
