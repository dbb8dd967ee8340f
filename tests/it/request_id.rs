//! The request id: the client's W3C trace id, or a fresh one, echoed in
//! `x-request-id` and carried by every log line of the call, as an
//! operator reads them in the `alc-server` binary's log.

use crate::binary::{Logs, start_logged, terminate};

/// A client of the binary at `addr`.
async fn client(addr: &str) -> alc::proto::active_loop_closure_client::ActiveLoopClosureClient<tonic::transport::Channel> {
    let channel = tonic::transport::Channel::from_shared(format!("http://{addr}")).unwrap().connect().await.expect("connect");
    alc::proto::active_loop_closure_client::ActiveLoopClosureClient::new(channel)
}

/// `request` with the W3C `traceparent` of trace `trace`.
fn with_trace<T>(request: T, trace: &str) -> tonic::Request<T> {
    let mut r = tonic::Request::new(request);
    r.metadata_mut().insert("traceparent", format!("00-{trace}-00f067aa0ba902b7-01").parse().unwrap());
    r
}

fn request_id<T>(r: &tonic::Response<T>) -> Option<String> {
    r.metadata().get("x-request-id").and_then(|v| v.to_str().ok()).map(str::to_string)
}

/// The lines logged so far, once the server stopped.
fn text(logs: &Logs) -> String {
    logs.lock().unwrap().join("\n")
}

/// The client's W3C trace id (or, without a `traceparent`, a fresh id) is
/// the call's request id: echoed in `x-request-id`, on answers and
/// refusals alike, and a field of every log line the call writes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_request_id_is_in_the_response_and_every_log_line() {
    let trace = "4bf92f3577b34da6a3ce929d0e0e4736";
    let (mut child, addr, logs) = start_logged(&["--listen", "127.0.0.1:0"], &[]);
    let mut c = client(&addr).await;
    let good = alc_scenarios::fig1_loop();
    let answered = c.compute_target(with_trace(good.clone(), trace)).await.expect("planned");
    assert_eq!(request_id(&answered).as_deref(), Some(trace));
    let mut bad = good.clone();
    bad.graph.as_mut().unwrap().robot_keyframe_id = Some(424_242);
    let refused = c.compute_target(with_trace(bad, trace)).await.expect_err("invalid");
    assert_eq!(refused.metadata().get("x-request-id").and_then(|v| v.to_str().ok()), Some(trace));
    // Without a traceparent: a fresh id per call.
    let mut ids = Vec::new();
    for _ in 0..2 {
        ids.push(request_id(&c.compute_target(good.clone()).await.expect("planned")).expect("an id"));
    }
    assert!(ids.iter().all(|id| id.len() == 32 && id != trace) && ids[0] != ids[1], "{ids:?}");
    terminate(&mut child).await;
    let planned = text(&logs);

    // A call refused before planning (here by the bearer-token check) has
    // its id too, in the header and in the refusal's log line.
    let token = std::env::temp_dir().join(format!("alc-request-id-token-{}", std::process::id()));
    std::fs::write(&token, "s3cret\n").unwrap();
    let (mut locked, addr, locked_logs) = start_logged(&["--listen", "127.0.0.1:0", "--auth-token-file", token.to_str().unwrap()], &[]);
    let unauthenticated = client(&addr).await.compute_target(with_trace(good.clone(), trace)).await.expect_err("no token");
    assert_eq!(unauthenticated.code(), tonic::Code::Unauthenticated);
    assert_eq!(unauthenticated.metadata().get("x-request-id").and_then(|v| v.to_str().ok()), Some(trace));
    terminate(&mut locked).await;
    let _ = std::fs::remove_file(&token);

    let text = format!("{planned}\n{}", text(&locked_logs));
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
