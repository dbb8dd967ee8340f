//! The `alc-server` binary: listens where told, serves health, and exits
//! cleanly on SIGTERM.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::Duration;
use tonic_health::pb::{HealthCheckRequest, health_check_response::ServingStatus, health_client::HealthClient};

use alc_test_support as support;

/// Starts the binary and returns it with the address it logged.
fn start(args: &[&str], env: &[(&str, &str)]) -> (Child, String) {
    let (child, addr, _) = start_logged(args, env);
    (child, addr)
}

/// Lines the binary wrote on stderr so far.
pub(crate) type Logs = std::sync::Arc<std::sync::Mutex<Vec<String>>>;

/// [`start`], and every line of its stderr, collected as it comes.
pub(crate) fn start_logged(args: &[&str], env: &[(&str, &str)]) -> (Child, String, Logs) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_alc-server"))
        .args(args)
        .envs(env.iter().copied())
        .env("ALC_LOG", "info")
        .env("NO_COLOR", "1")
        .stderr(Stdio::piped())
        .stdout(Stdio::null())
        .spawn()
        .expect("spawn alc-server");
    let stderr = child.stderr.take().unwrap();
    let logs = Logs::default();
    // Reading on, so the child never blocks on a full pipe.
    let collected = logs.clone();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            collected.lock().unwrap().push(line);
        }
    });
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    while std::time::Instant::now() < deadline {
        let addr = logs.lock().unwrap().iter().find_map(|l| Some(l.split_once("listening on ")?.1.trim().to_string()));
        if let Some(addr) = addr {
            return (child, addr, logs);
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let _ = child.kill();
    let _ = child.wait();
    panic!("alc-server did not log its address within 30 s");
}

async fn health(addr: &str) -> i32 {
    let channel = tonic::transport::Channel::from_shared(format!("http://{addr}")).unwrap().connect().await.expect("connect");
    let mut client = HealthClient::new(channel);
    client.check(HealthCheckRequest { service: "alc.v1.ActiveLoopClosure".into() }).await.unwrap().into_inner().status
}

pub(crate) async fn terminate(child: &mut Child) {
    let status = Command::new("kill").args(["-TERM", &child.id().to_string()]).status().expect("kill");
    assert!(status.success());
    for _ in 0..300 {
        if let Some(code) = child.try_wait().unwrap() {
            assert!(code.success(), "alc-server exited with {code}");
            return;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let _ = child.kill();
    panic!("alc-server did not exit within 6 s of SIGTERM");
}

#[tokio::test]
async fn listens_on_flag_address_and_stops_on_sigterm() {
    let (mut child, addr) = start(&["--listen", "127.0.0.1:0"], &[]);
    assert!(addr.starts_with("127.0.0.1:"), "{addr}");
    assert_eq!(health(&addr).await, ServingStatus::Serving as i32);
    terminate(&mut child).await;
}

#[tokio::test]
async fn listens_on_environment_address() {
    let (mut child, addr) = start(&[], &[("ALC_LISTEN", "127.0.0.1:0")]);
    assert!(addr.starts_with("127.0.0.1:"), "{addr}");
    assert_eq!(health(&addr).await, ServingStatus::Serving as i32);
    terminate(&mut child).await;
}

#[tokio::test]
async fn a_client_holding_its_connection_cannot_delay_exit_beyond_the_grace_period() {
    let (mut child, addr) = start(&["--listen", "127.0.0.1:0", "--grace-period", "0.5"], &[]);
    // The channel stays open, and this thread blocks so its runtime never
    // answers the server's GOAWAY.
    let channel = tonic::transport::Channel::from_shared(format!("http://{addr}")).unwrap().connect().await.unwrap();
    let mut client = HealthClient::new(channel.clone());
    client.check(HealthCheckRequest { service: String::new() }).await.unwrap();
    Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap();
    let started = std::time::Instant::now();
    let code = loop {
        if let Some(code) = child.try_wait().unwrap() {
            break code;
        }
        assert!(started.elapsed() < Duration::from_secs(20), "alc-server ignored its grace period");
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(code.success(), "{code}");
    drop(channel);
}

#[test]
fn rejects_a_bad_listen_address_with_a_clear_message() {
    let out = Command::new(env!("CARGO_BIN_EXE_alc-server")).args(["--listen", "not-an-address"]).output().unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("--listen"), "{stderr}");
}

/// The client retry policy of the README, as the client library has it.
use alc_client::retryable;

/// Scale-out is replicas behind a load balancer: three servers, a client
/// that sends round-robin over them and retries UNAVAILABLE on the next
/// replica (the retry policy the README gives), and one replica killed
/// with SIGKILL while four flows of requests run. No request is lost.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn three_replicas_with_client_round_robin_lose_no_request_when_one_is_killed() {
    use alc::proto::active_loop_closure_client::ActiveLoopClosureClient;
    use std::sync::Arc;
    use std::sync::atomic::{AtomicUsize, Ordering};
    let mut replicas: Vec<(Child, String)> = (0..3).map(|_| start(&["--listen", "127.0.0.1:0"], &[])).collect();
    let clients: Vec<_> = replicas
        .iter()
        .map(|(_, addr)| {
            let channel = tonic::transport::Channel::from_shared(format!("http://{addr}")).unwrap().connect_lazy();
            ActiveLoopClosureClient::new(channel)
        })
        .collect();
    let request = alc_scenarios::fig1_loop();
    let next = Arc::new(AtomicUsize::new(0));
    let served: Arc<Vec<AtomicUsize>> = Arc::new((0..3).map(|_| AtomicUsize::new(0)).collect());
    let retries = Arc::new(AtomicUsize::new(0));
    let (flows, per_flow) = (4, 30);
    let mut tasks = Vec::new();
    for _ in 0..flows {
        let (clients, request, next, served, retries) =
            (clients.clone(), request.clone(), next.clone(), served.clone(), retries.clone());
        tasks.push(tokio::spawn(async move {
            for _ in 0..per_flow {
                // Round robin over the replicas; on UNAVAILABLE, the next
                // one, after a short backoff that doubles.
                let mut k = next.fetch_add(1, Ordering::Relaxed) % 3;
                let mut backoff = Duration::from_millis(10);
                let mut attempts = 0;
                loop {
                    match clients[k].clone().compute_target(request.clone()).await {
                        Ok(r) => {
                            assert!(r.into_inner().outcome.is_some());
                            served[k].fetch_add(1, Ordering::Relaxed);
                            break;
                        }
                        Err(s) if retryable(&s) && attempts < 5 => {
                            retries.fetch_add(1, Ordering::Relaxed);
                            attempts += 1;
                            k = (k + 1) % 3;
                            tokio::time::sleep(backoff).await;
                            backoff *= 2;
                        }
                        Err(s) => panic!("request lost: {s:?}"),
                    }
                }
            }
        }));
    }
    // Kill replica 1 once the flows are under way.
    while served.iter().map(|s| s.load(Ordering::Relaxed)).sum::<usize>() < 20 {
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    replicas[1].0.kill().expect("SIGKILL");
    replicas[1].0.wait().expect("reap");
    let killed_at = served[1].load(Ordering::Relaxed);
    for t in tasks {
        t.await.expect("flow");
    }
    let counts: Vec<usize> = served.iter().map(|s| s.load(Ordering::Relaxed)).collect();
    assert_eq!(counts.iter().sum::<usize>(), flows * per_flow, "every request served once: {counts:?}");
    assert!(counts[0] > 0 && counts[2] > 0, "{counts:?}");
    assert!(counts[1] <= killed_at + flows, "the killed replica kept serving: {counts:?}");
    assert!(retries.load(Ordering::Relaxed) > 0, "no request met the killed replica");
    for i in [0, 2] {
        terminate(&mut replicas[i].0).await;
    }
}

/// `--log-format json`: every line on stderr is one JSON object, and each
/// request logs a `finished` line inside its span, with the method, the
/// request's size and the outcome as a gRPC code.
#[tokio::test]
async fn json_logs_carry_one_span_per_request_with_size_and_outcome() {
    let log = std::env::temp_dir().join(format!("alc-json-log-{}.jsonl", std::process::id()));
    let file = std::fs::File::create(&log).unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_alc-server"))
        .args(["--listen", "127.0.0.1:0", "--log-format", "json"])
        .env("ALC_LOG", "info")
        .stderr(file)
        .stdout(Stdio::null())
        .spawn()
        .expect("spawn alc-server");
    let read_lines = || -> Vec<serde_json::Value> {
        std::fs::read_to_string(&log)
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("not JSON ({e}): {l}")))
            .collect()
    };
    let mut addr = None;
    for _ in 0..1500 {
        addr = read_lines().iter().find_map(|v| {
            let m = v["fields"]["message"].as_str()?;
            Some(m.split_once("listening on ")?.1.to_string())
        });
        if addr.is_some() {
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let addr = addr.expect("alc-server logged no address");
    let channel = tonic::transport::Channel::from_shared(format!("http://{addr}")).unwrap().connect().await.unwrap();
    let mut client = alc::proto::active_loop_closure_client::ActiveLoopClosureClient::new(channel);
    let request = alc_scenarios::fig1_loop();
    let keyframes = request.graph.as_ref().unwrap().keyframes.len();
    client.compute_target(request.clone()).await.expect("planned");
    let mut bad = request;
    bad.graph.as_mut().unwrap().robot_keyframe_id = Some(987_654);
    client.compute_target(bad).await.expect_err("invalid");
    terminate(&mut child).await;
    let lines = read_lines();
    let finished: Vec<&serde_json::Value> =
        lines.iter().filter(|v| v["fields"]["message"].as_str() == Some("finished")).collect();
    assert_eq!(finished.len(), 2, "{lines:?}");
    let outcomes: Vec<&str> = finished.iter().map(|v| v["fields"]["outcome"].as_str().unwrap()).collect();
    assert_eq!(outcomes, ["Ok", "InvalidArgument"]);
    for f in finished {
        assert_eq!(f["span"]["method"].as_str(), Some("ComputeTarget"), "{f}");
        assert_eq!(f["span"]["keyframes"].as_u64(), Some(keyframes as u64), "{f}");
        assert!(f["span"]["cells"].as_u64().unwrap() > 0, "{f}");
    }
    let _ = std::fs::remove_file(&log);
}

/// `--health-check` asks the server at `--listen` over the gRPC health
/// protocol: success while it serves, failure where nothing listens. The
/// container images use it as their health check.
#[tokio::test]
async fn health_check_flag_reports_serving_and_failure() {
    let (mut child, addr) = start(&["--listen", "127.0.0.1:0"], &[]);
    let check = |addr: &str| {
        Command::new(env!("CARGO_BIN_EXE_alc-server")).args(["--health-check", "--listen", addr]).output().unwrap()
    };
    let ok = check(&addr);
    assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stderr));
    terminate(&mut child).await;
    let down = check(&addr);
    assert!(!down.status.success());
    assert!(String::from_utf8_lossy(&down.stderr).contains(&addr), "{}", String::from_utf8_lossy(&down.stderr));
}

/// The first logged line containing `prefix`, from the prefix's end to the
/// next whitespace, waiting up to 10 s for it.
async fn logged_after(logs: &Logs, prefix: &str) -> String {
    for _ in 0..500 {
        let found = logs.lock().unwrap().iter().find_map(|l| Some(l.split_once(prefix)?.1.split_whitespace().next()?.to_string()));
        if let Some(f) = found {
            return f;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    panic!("nothing logged with {prefix:?}");
}

async fn scrape(addr: &str) -> String {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut s = tokio::net::TcpStream::connect(addr).await.expect("metrics port");
    s.write_all(b"GET /metrics HTTP/1.1\r\nHost: alc\r\nConnection: close\r\n\r\n").await.unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).await.unwrap();
    out
}

/// SIGTERM as a client of the real binary sees it: an open health `Watch`
/// gets NOT_SERVING and ends, new calls get UNAVAILABLE at once (on a new
/// connection and on one opened before), health `Check` says NOT_SERVING,
/// the call in flight completes, and then the process exits 0 and the port
/// refuses connections. Also: undecodable request bytes get INTERNAL and a
/// warn line, and the server keeps serving. The timeline goes to stderr
/// (`--nocapture`).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_refuses_new_calls_at_once_and_lets_the_call_in_flight_finish() {
    use alc::proto::active_loop_closure_client::ActiveLoopClosureClient;
    use tonic::Code;
    let args = ["--listen", "127.0.0.1:0", "--metrics-listen", "127.0.0.1:0", "--grace-period", "30", "--max-jobs", "2"];
    let (mut child, addr, logs) = start_logged(&args, &[]);
    let metrics = logged_after(&logs, "metrics on http://").await.trim_end_matches("/metrics").to_string();
    let lazy = || tonic::transport::Channel::from_shared(format!("http://{addr}")).unwrap().connect_lazy();
    let health_request = || HealthCheckRequest { service: alc::server::SERVICE_NAME.into() };
    let sanity = Duration::from_secs(5);

    let garbage = support::call_raw(lazy(), support::GARBAGE).await.expect_err("undecodable");
    assert_eq!(garbage.code(), Code::Internal, "{garbage:?}");
    let warned = || logs.lock().unwrap().iter().any(|l| l.contains("WARN") && l.contains("refused before planning") && l.contains("code=Internal"));
    assert!(support::eventually(5.0, warned).await, "no warn line for the undecodable call");

    let before = lazy();
    let mut watch = HealthClient::new(before.clone()).watch(health_request()).await.expect("watch").into_inner();
    assert_eq!(watch.message().await.unwrap().map(|r| r.status), Some(ServingStatus::Serving as i32));
    let in_flight = {
        let mut c = ActiveLoopClosureClient::new(lazy()).max_encoding_message_size(alc::server::MAX_MESSAGE_BYTES);
        let slow = support::in_flight_request();
        tokio::spawn(async move {
            let r = c.compute_target(slow).await;
            (r, std::time::Instant::now())
        })
    };
    let mut running = false;
    for _ in 0..500 {
        if scrape(&metrics).await.contains("alc_jobs_running 1") {
            running = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert!(running, "the slow call never started");

    let sigterm = std::time::Instant::now();
    assert!(Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap().success());
    let ms = |t: std::time::Instant| t.duration_since(sigterm).as_secs_f64() * 1000.0;
    let mut timeline = Vec::new();

    let update = tokio::time::timeout(sanity, watch.message()).await.expect("no watch update");
    assert_eq!(update.expect("watch").map(|r| r.status), Some(ServingStatus::NotServing as i32));
    timeline.push(("watch: NOT_SERVING", ms(std::time::Instant::now())));
    let end = tokio::time::timeout(sanity, watch.message()).await.expect("the watch stream did not end");
    assert!(end.expect("the watch stream ends cleanly").is_none());
    timeline.push(("watch: stream ended (OK)", ms(std::time::Instant::now())));

    for (which, channel) in [("new call, new connection: UNAVAILABLE", lazy()), ("new call, old connection: UNAVAILABLE", before.clone())] {
        let asked = std::time::Instant::now();
        let r = tokio::time::timeout(sanity, ActiveLoopClosureClient::new(channel).compute_target(alc_scenarios::fig1_loop()))
            .await
            .expect("a new call hung during the drain");
        let status = r.expect_err("a new call was served during the drain");
        assert_eq!(status.code(), Code::Unavailable, "{which}: {status:?}");
        assert_eq!(status.message(), alc::server::SHUTTING_DOWN);
        timeline.push((which, ms(std::time::Instant::now())));
        eprintln!("  {which}: answered {:.1} ms after it was sent", asked.elapsed().as_secs_f64() * 1000.0);
    }
    let check = tokio::time::timeout(sanity, HealthClient::new(lazy()).check(health_request())).await.expect("health hung");
    assert_eq!(check.expect("health answers during the drain").into_inner().status, ServingStatus::NotServing as i32);
    timeline.push(("health Check, new connection: NOT_SERVING", ms(std::time::Instant::now())));

    let (response, done) = in_flight.await.unwrap();
    assert!(response.expect("the call in flight completes").into_inner().outcome.is_some());
    timeline.push(("in-flight call: OK", ms(done)));
    let mut exited = None;
    for _ in 0..1500 {
        if let Some(code) = child.try_wait().unwrap() {
            exited = Some(code);
            break;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let code = exited.expect("alc-server did not exit within 15 s of its last call");
    assert!(code.success(), "{code}");
    timeline.push(("process exited 0", ms(std::time::Instant::now())));
    let after = ActiveLoopClosureClient::new(lazy()).compute_target(alc_scenarios::fig1_loop()).await.expect_err("served after exit");
    assert_eq!(after.code(), Code::Unavailable, "{after:?}");
    for (what, at) in timeline {
        eprintln!("  {at:8.1} ms after SIGTERM: {what}");
    }
    drop(before);
}
