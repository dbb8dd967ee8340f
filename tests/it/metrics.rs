//! Prometheus metrics on their own HTTP port: request counts by method and
//! canonical gRPC code (refused calls included), latency, queue and decode
//! histograms, shed count, jobs running, queue depth and process metrics,
//! in the format the scrape asks for. Each server counts in its own
//! registry; the second server here shares the first's, as two services
//! of one process would.

use alc_test_support as support;

use alc::server::ServerConfig;
use support::{TestServer, eventually, slow_request};
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

/// Prometheus 2's scrape `Accept` header.
const PROMETHEUS_ACCEPT: &str = "application/openmetrics-text;version=1.0.0,application/openmetrics-text;version=0.0.1;q=0.75,\
                                 text/plain;version=0.0.4;q=0.5,*/*;q=0.1";

/// `GET /metrics` with `accept` (none when `None`): the response's
/// `Content-Type` and body.
async fn get_metrics(addr: std::net::SocketAddr, accept: Option<&str>) -> (String, String) {
    let mut s = tokio::net::TcpStream::connect(addr).await.expect("metrics port");
    let accept = accept.map_or(String::new(), |a| format!("Accept: {a}\r\n"));
    s.write_all(format!("GET /metrics HTTP/1.1\r\nHost: alc\r\n{accept}Connection: close\r\n\r\n").as_bytes()).await.unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).await.unwrap();
    assert!(out.starts_with("HTTP/1.1 200"), "{out}");
    let (head, body) = out.split_once("\r\n\r\n").expect("a body");
    let content_type = head
        .lines()
        .find_map(|l| l.split_once(':').filter(|(k, _)| k.eq_ignore_ascii_case("content-type")).map(|(_, v)| v.trim().to_string()))
        .expect("a Content-Type");
    (content_type, body.to_string())
}

/// A scrape as Prometheus makes it: OpenMetrics, with its content type and
/// the `# EOF` it requires.
async fn scrape(addr: std::net::SocketAddr) -> String {
    let (content_type, body) = get_metrics(addr, Some(PROMETHEUS_ACCEPT)).await;
    assert_eq!(content_type, "application/openmetrics-text; version=1.0.0; charset=utf-8");
    assert!(body.ends_with("# EOF\n"), "{body}");
    body
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_count_calls_codes_latency_and_shedding() {
    let server =
        TestServer::start_with(ServerConfig { max_concurrent_jobs: 1, queue: 0, default_deadline: None, ..Default::default() }).await;
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let metrics_addr = listener.local_addr().unwrap();
    let metrics = server.metrics.clone();
    tokio::spawn(alc::metrics::serve(metrics.clone(), listener, std::future::pending()));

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
    assert!(eventually(10.0, || server.metrics.running_jobs() == 1).await);
    let during = scrape(metrics_addr).await;
    assert!(during.contains("alc_jobs_running 1"), "{during}");
    let shed = client.compute_target(good.clone()).await.expect_err("shed");
    assert_eq!(shed.code(), tonic::Code::ResourceExhausted);
    let _ = slow.await.unwrap();

    // The slow call was dropped by its deadline: counted as
    // DEADLINE_EXCEEDED once the server has seen the drop (its deadline
    // layer fires just before the client's own timer; were the client's
    // reset first, the call would count as CANCELLED: either, once).
    let expired = r#"alc_requests_total{method="ComputeTarget",code="DEADLINE_EXCEEDED"} 1"#;
    let cancelled = r#"alc_requests_total{method="ComputeTarget",code="CANCELLED"} 1"#;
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
        "the dropped call counts once, as DEADLINE_EXCEEDED (or CANCELLED): {text}"
    );
    for line in [
        r#"alc_requests_total{method="ComputeTarget",code="OK"} 1"#,
        r#"alc_requests_total{method="ComputeTarget",code="INVALID_ARGUMENT"} 1"#,
        r#"alc_requests_total{method="ShouldTrigger",code="OK"} 1"#,
        // The shed call is counted too, and its duration.
        r#"alc_requests_total{method="ComputeTarget",code="RESOURCE_EXHAUSTED"} 1"#,
        r#"alc_request_duration_seconds_count{method="ComputeTarget"} 4"#,
        // Queue and decode times of the calls that got a worker slot.
        r#"alc_request_queue_seconds_count{method="ComputeTarget"} 3"#,
        r#"alc_request_decode_seconds_count{method="ComputeTarget"} 3"#,
        "alc_shed_total 1",
        "# TYPE alc_request_duration_seconds histogram",
        "# TYPE alc_queue_depth gauge",
    ] {
        assert!(text.contains(line), "missing {line:?} in\n{text}");
    }

    // Bytes that are no protobuf message never reach the handler: tonic
    // answers INTERNAL (as grpc-go and grpc-java do); the server counts
    // the call under that code and keeps serving.
    let garbage = support::call_raw(server.channel().await, support::GARBAGE).await.expect_err("undecodable");
    assert_eq!(garbage.code(), tonic::Code::Internal, "{garbage:?}");
    assert!(garbage.message().contains("decode"), "{}", garbage.message());
    client.compute_target(good.clone()).await.expect("served after the undecodable call");
    let text = scrape(metrics_addr).await;
    for line in [
        r#"alc_requests_total{method="ComputeTarget",code="INTERNAL"} 1"#,
        r#"alc_requests_total{method="ComputeTarget",code="OK"} 2"#,
        // The undecodable call's duration counts; it got a worker slot
        // (its bytes are read there) but never reached the handler.
        r#"alc_request_duration_seconds_count{method="ComputeTarget"} 6"#,
        r#"alc_request_queue_seconds_count{method="ComputeTarget"} 5"#,
        r#"alc_request_decode_seconds_count{method="ComputeTarget"} 4"#,
    ] {
        assert!(text.contains(line), "missing {line:?} in\n{text}");
    }
    // No Rust-style code name is left.
    assert!(!text.contains(r#"code="Ok""#) && !text.contains("InvalidArgument"), "{text}");
    // The standard process metrics, read from /proc.
    #[cfg(target_os = "linux")]
    for name in ["process_cpu_seconds_total", "process_resident_memory_bytes", "process_open_fds", "process_start_time_seconds"] {
        let value: f64 = text
            .lines()
            .find_map(|l| l.strip_prefix(name).and_then(|rest| rest.strip_prefix(' ')))
            .unwrap_or_else(|| panic!("no {name} in\n{text}"))
            .parse()
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        assert!(value > 0.0, "{name} {value}");
    }
    server.stop().await;

    // Calls refused by the bearer-token check never reach admission, and
    // count as UNAUTHENTICATED.
    let locked = TestServer::start_with(ServerConfig { auth_token: Some("s3cret".into()), metrics, ..Default::default() }).await;
    let refused = locked.client().await.should_trigger(good.should_trigger_request(30.0)).await.expect_err("no token");
    assert_eq!(refused.code(), tonic::Code::Unauthenticated);
    let text = scrape(metrics_addr).await;
    assert!(text.contains(r#"alc_requests_total{method="ShouldTrigger",code="UNAUTHENTICATED"} 1"#), "{text}");
    locked.stop().await;
}

/// Without an OpenMetrics `Accept` (curl, older agents), `/metrics` is the
/// Prometheus text format 0.0.4, which has no `# EOF` and names counters by
/// their `_total` samples; either way the content type says what it is.
#[tokio::test]
async fn the_content_type_names_the_format_served() {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(alc::metrics::serve(alc::metrics::Metrics::new(), listener, std::future::pending()));
    for accept in [None, Some("*/*"), Some("text/plain;version=0.0.4")] {
        let (content_type, body) = get_metrics(addr, accept).await;
        assert_eq!(content_type, "text/plain; version=0.0.4; charset=utf-8", "{accept:?}");
        assert!(!body.contains("# EOF"), "{accept:?}: {body}");
        assert!(body.contains("# TYPE alc_shed_total counter\n"), "{accept:?}: {body}");
    }
    let (content_type, body) = get_metrics(addr, Some("application/openmetrics-text; version=1.0.0")).await;
    assert_eq!(content_type, "application/openmetrics-text; version=1.0.0; charset=utf-8");
    assert!(body.ends_with("# EOF\n") && body.contains("# TYPE alc_shed counter\n"), "{body}");
}
