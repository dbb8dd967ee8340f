//! Prometheus metrics on their own HTTP port: request counts by method and
//! code, latency histograms, shed count, jobs running and queue depth. Its
//! own test binary: the metrics are per process.

mod common;

use alc::server::ServerConfig;
use common::{TestServer, eventually, slow_request};
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

async fn scrape(addr: std::net::SocketAddr) -> String {
    let mut s = tokio::net::TcpStream::connect(addr).await.expect("metrics port");
    s.write_all(b"GET /metrics HTTP/1.1\r\nHost: alc\r\nConnection: close\r\n\r\n").await.unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).await.unwrap();
    assert!(out.starts_with("HTTP/1.1 200"), "{out}");
    assert!(out.contains("text/plain; version=0.0.4"), "{out}");
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_count_calls_codes_latency_and_shedding() {
    let server =
        TestServer::start_with(ServerConfig { max_concurrent_jobs: 1, queue: 0, default_deadline: None, ..Default::default() }).await;
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let metrics_addr = listener.local_addr().unwrap();
    tokio::spawn(alc::metrics::serve(listener, std::future::pending()));

    let mut client = server.client().await;
    let good = alc_scenarios::fig1_loop();
    client.compute_target(good.clone()).await.expect("planned");
    let mut bad = good.clone();
    bad.graph.as_mut().unwrap().robot_keyframe_id = Some(424_242);
    client.compute_target(bad).await.expect_err("invalid");
    client.should_trigger(good.should_trigger_request(30.0)).await.expect("trigger");

    // One slow call holds the only job slot; the next is shed.
    let slow = {
        let mut c = server.client().await;
        let mut r = tonic::Request::new(slow_request());
        r.set_timeout(Duration::from_secs(1));
        tokio::spawn(async move { c.compute_target(r).await })
    };
    assert!(eventually(10.0, || alc::api::service::running_jobs() == 1).await);
    let during = scrape(metrics_addr).await;
    assert!(during.contains("alc_jobs_running 1"), "{during}");
    let shed = client.compute_target(good.clone()).await.expect_err("shed");
    assert_eq!(shed.code(), tonic::Code::ResourceExhausted);
    let _ = slow.await.unwrap();

    // The slow call was dropped by its deadline: counted as
    // DeadlineExceeded once the server has seen the drop (its deadline
    // layer fires just before the client's own timer; were the client's
    // reset first, the call would count as Cancelled: either, once).
    let expired = r#"alc_requests_total{method="ComputeTarget",code="DeadlineExceeded"} 1"#;
    let cancelled = r#"alc_requests_total{method="ComputeTarget",code="Cancelled"} 1"#;
    let mut text = scrape(metrics_addr).await;
    for _ in 0..100 {
        if text.contains(expired) || text.contains(cancelled) {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
        text = scrape(metrics_addr).await;
    }
    assert!(
        text.contains(expired) != text.contains(cancelled),
        "the dropped call counts once, as DeadlineExceeded (or Cancelled): {text}"
    );
    for line in [
        r#"alc_requests_total{method="ComputeTarget",code="Ok"} 1"#,
        r#"alc_requests_total{method="ComputeTarget",code="InvalidArgument"} 1"#,
        r#"alc_requests_total{method="ShouldTrigger",code="Ok"} 1"#,
        r#"alc_request_duration_seconds_count{method="ComputeTarget"} 3"#,
        "alc_shed_total 1",
        "# TYPE alc_request_duration_seconds histogram",
        "# TYPE alc_queue_depth gauge",
    ] {
        assert!(text.contains(line), "missing {line:?} in\n{text}");
    }

    // Bytes that are no protobuf message never reach the handler: tonic
    // answers INTERNAL (as grpc-go and grpc-java do); the server counts
    // the call under that code and keeps serving.
    let garbage = common::call_raw(server.channel().await, common::GARBAGE).await.expect_err("undecodable");
    assert_eq!(garbage.code(), tonic::Code::Internal, "{garbage:?}");
    assert!(garbage.message().contains("decode"), "{}", garbage.message());
    client.compute_target(good).await.expect("served after the undecodable call");
    let text = scrape(metrics_addr).await;
    for line in [
        r#"alc_requests_total{method="ComputeTarget",code="Internal"} 1"#,
        r#"alc_requests_total{method="ComputeTarget",code="Ok"} 2"#,
        // Nothing ran on a worker for the undecodable call.
        r#"alc_request_duration_seconds_count{method="ComputeTarget"} 4"#,
    ] {
        assert!(text.contains(line), "missing {line:?} in\n{text}");
    }
    server.stop().await;
}
