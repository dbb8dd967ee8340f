//! The Python example client (examples/python/alc_client.py, grpcio) against
//! a live server: its answers match the Rust client's, it sends the bearer
//! token, its later calls go by reference to the state the server holds,
//! and a miss (a server that holds nothing) is resent in full and answered.
//!
//! The Python interpreter is `$ALC_PYTHON` when set (used as is). Otherwise
//! the test makes a venv once at `$CARGO_TARGET_TMPDIR/python-venv` with
//! `python3 -m venv` and installs examples/python/requirements.txt into it
//! (needs Python 3 with venv and pip, and PyPI; see alc_test_support::venv).
//! When this fails, the test fails and says what to install.

use alc_test_support as support;
use alc_test_support::venv;

use alc::proto::{self, compute_target_response::Outcome};
use support::TestServer;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

/// A committed proto3 JSON request.
fn from_json<M: prost::Message + Default>(name: &str, path: &str) -> M {
    alc_formats::requests::read_json(&Path::new(ROOT).join(path), name).unwrap_or_else(|e| panic!("{e}"))
}

/// The interpreter for the client, provisioned once per test process;
/// panics with what to install when there is none.
fn python() -> PathBuf {
    static PYTHON: OnceLock<Result<PathBuf, String>> = OnceLock::new();
    match PYTHON.get_or_init(venv::client_python) {
        Ok(p) => p.clone(),
        Err(e) => panic!("{e}"),
    }
}

/// What one run of the client gave.
struct ClientRun {
    success: bool,
    stdout: String,
    stderr: String,
}

/// Runs alc_client.py with `args` (blocking; at most 120 s).
fn run_client(args: &[&str]) -> ClientRun {
    use std::io::Read;
    let python = python();
    let mut child = Command::new(&python)
        .arg(Path::new(ROOT).join("examples/python/alc_client.py"))
        .args(args)
        .env("no_grpc_proxy", "127.0.0.1,localhost")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("{} did not start: {e}", python.display()));
    // Read both pipes on threads, so that a large output cannot block the child.
    let mut out = child.stdout.take().unwrap();
    let mut err = child.stderr.take().unwrap();
    let out = std::thread::spawn(move || {
        let mut s = String::new();
        out.read_to_string(&mut s).map(|_| s)
    });
    let err = std::thread::spawn(move || {
        let mut s = String::new();
        err.read_to_string(&mut s).map(|_| s)
    });
    let deadline = Instant::now() + Duration::from_secs(120);
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            panic!("alc_client.py {args:?} ran for more than 120 s");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    ClientRun {
        success: status.success(),
        stdout: out.join().unwrap().expect("client stdout"),
        stderr: err.join().unwrap().expect("client stderr"),
    }
}

/// Runs `f` on the blocking pool; its panic becomes the test's.
async fn blocking<T: Send + 'static>(f: impl FnOnce() -> T + Send + 'static) -> T {
    tokio::task::spawn_blocking(f).await.unwrap_or_else(|e| std::panic::resume_unwind(e.into_panic()))
}

async fn run_client_async(args: Vec<String>) -> ClientRun {
    blocking(move || run_client(&args.iter().map(String::as_str).collect::<Vec<_>>())).await
}

#[tokio::test(flavor = "multi_thread")]
async fn python_client_agrees_with_the_rust_client() {
    // Provision first, so that the pip install does not eat into any deadline.
    blocking(python).await;
    let server = TestServer::start().await;
    let gzip_before = server.metrics.compressed_requests("gzip");
    let out = run_client_async(vec!["--server".into(), server.addr.to_string(), "--json".into()]).await;
    assert!(out.success, "alc_client.py failed:\n{}{}", out.stdout, out.stderr);
    // Both of its calls came gzip-compressed (the other test here only
    // adds to the count).
    assert!(server.metrics.compressed_requests("gzip") >= gzip_before + 2, "alc_client.py did not send gzip");
    let json: serde_json::Value =
        serde_json::from_str(&out.stdout).unwrap_or_else(|e| panic!("stdout is not JSON ({e}):\n{}", out.stdout));

    let mut client = server.client().await;
    let request: proto::ComputeTargetRequest =
        from_json("alc.v1.ComputeTargetRequest", "examples/requests/compute_target.json");
    let rust = client.compute_target(request).await.unwrap().into_inner();
    let Some(Outcome::Target(t)) = &rust.outcome else { panic!("Rust client: {:?}", rust.outcome) };
    let py = &json["computeTarget"]["target"];
    assert_eq!(py["index"].as_u64(), Some(u64::from(t.index)), "index; Python target: {py}");
    // uint64 is a string in proto3 JSON.
    assert_eq!(
        py["representativeKeyframeId"].as_str(),
        Some(t.representative_keyframe_id.to_string().as_str()),
        "representative keyframe; Python target: {py}"
    );
    let (py_reward, reward) = (py["reward"].as_f64().expect("reward"), t.reward.expect("reward"));
    assert!((py_reward - reward).abs() <= 1e-9 * reward.abs().max(1.0), "reward {py_reward} vs {reward}");
    same_keys(&json["computeTarget"], &alc_cli::to_json(&rust, "alc.v1.ComputeTargetResponse"));

    let request: proto::ShouldTriggerRequest =
        from_json("alc.v1.ShouldTriggerRequest", "examples/requests/should_trigger.json");
    let rust = client.should_trigger(request).await.unwrap().into_inner();
    let py = &json["shouldTrigger"];
    assert_eq!(py["trigger"].as_bool(), Some(rust.trigger), "trigger; Python: {}", py["trigger"]);
    assert!((py["threshold"].as_f64().expect("threshold") - rust.threshold).abs() < 1e-9);
    same_keys(py, &alc_cli::to_json(&rust, "alc.v1.ShouldTriggerResponse"));
    server.stop().await;
}

/// Every key path of a JSON value (`target.representativeKeyframeId`,
/// `candidates[].index`, ...), over all elements of arrays.
fn key_paths(value: &serde_json::Value, prefix: &str, out: &mut std::collections::BTreeSet<String>) {
    match value {
        serde_json::Value::Object(map) => {
            for (key, v) in map {
                let path = if prefix.is_empty() { key.clone() } else { format!("{prefix}.{key}") };
                out.insert(path.clone());
                key_paths(v, &path, out);
            }
        }
        serde_json::Value::Array(items) => items.iter().for_each(|v| key_paths(v, &format!("{prefix}[]"), out)),
        _ => {}
    }
}

/// One JSON dialect: the Python client's `--json` has the same keys as
/// `alc --json` (alc_cli::to_json) for the same response, lowerCamelCase.
fn same_keys(python: &serde_json::Value, alc: &str) {
    let alc: serde_json::Value = serde_json::from_str(alc).unwrap();
    let (mut py_keys, mut alc_keys) = (Default::default(), Default::default());
    key_paths(python, "", &mut py_keys);
    key_paths(&alc, "", &mut alc_keys);
    assert!(!alc_keys.is_empty());
    let only_py: Vec<_> = py_keys.difference(&alc_keys).collect();
    let only_alc: Vec<_> = alc_keys.difference(&py_keys).collect();
    assert!(only_py.is_empty() && only_alc.is_empty(), "keys only in Python's JSON: {only_py:?}; only in alc's: {only_alc:?}");
    assert!(alc_keys.iter().all(|k| !k.contains('_')), "not lowerCamelCase: {alc_keys:?}");
}

#[tokio::test(flavor = "multi_thread")]
async fn python_client_sends_the_bearer_token() {
    blocking(python).await;
    let config = alc::server::ServerConfig { auth_token: Some("t0ken".into()), ..Default::default() };
    let server = TestServer::start_with(config).await;
    let addr = server.addr.to_string();

    let out = run_client_async(vec!["--server".into(), addr.clone(), "--json".into()]).await;
    assert!(!out.success, "succeeded without a token:\n{}", out.stdout);
    assert!(out.stderr.contains("UNAUTHENTICATED"), "stderr does not name UNAUTHENTICATED:\n{}", out.stderr);

    let out = run_client_async(vec!["--server".into(), addr, "--json".into(), "--token".into(), "t0ken".into()]).await;
    assert!(out.success, "failed with the token:\n{}{}", out.stdout, out.stderr);
    let json: serde_json::Value = serde_json::from_str(&out.stdout).expect("JSON on stdout");
    assert!(json["computeTarget"]["target"].is_object(), "no target: {json}");
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread")]
async fn python_client_sends_later_calls_by_reference() {
    blocking(python).await;
    let server = TestServer::start().await;
    let hits_before = server.metrics.cache_lookups("map", true);
    let args = ["--server", &server.addr.to_string(), "--json", "--repeat", "3", "--robot-id", "rover-7"];
    let out = run_client_async(args.iter().map(|a| a.to_string()).collect()).await;
    assert!(out.success, "alc_client.py --repeat 3 failed:\n{}{}", out.stdout, out.stderr);
    let json: serde_json::Value = serde_json::from_str(&out.stdout).unwrap_or_else(|e| panic!("stdout is not JSON ({e}):\n{}", out.stdout));
    assert!(json["computeTarget"]["target"].is_object(), "no target: {json}");
    let calls = json["calls"].as_array().unwrap_or_else(|| panic!("no calls: {json}"));
    // ComputeTarget and ShouldTrigger, three times each.
    assert_eq!(calls.len(), 6, "{calls:?}");
    let parts = |c: &serde_json::Value| c["byReference"].as_array().unwrap().iter().map(|p| p.as_str().unwrap().to_string()).collect::<Vec<_>>();
    let sent = |c: &serde_json::Value| c["bytesSent"].as_u64().unwrap();
    assert_eq!(calls[0]["rpc"], "ComputeTarget");
    assert!(parts(&calls[0]).is_empty(), "the first call goes in full: {}", calls[0]);
    for c in &calls[1..] {
        // ShouldTrigger's example has ComputeTarget's map and graph, so it
        // refers to them too.
        assert_eq!(parts(c), ["map", "graph"], "a later call by reference: {c}");
        assert!(c["miss"].is_null(), "the server holds the state: {c}");
        assert!(sent(c) * 10 < sent(&calls[0]), "a reference is small: {c} vs {}", calls[0]);
    }
    assert_eq!(calls[4]["rpc"], "ComputeTarget");
    assert_eq!(calls[4]["call"], 3);
    // The server found the map each time (other tests only add to the count).
    assert!(server.metrics.cache_lookups("map", true) >= hits_before + 5, "the server did not hit its cache");
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread")]
async fn python_client_resends_a_miss_in_full() {
    blocking(python).await;
    let config = alc::server::ServerConfig { map_cache_bytes: 0, ..Default::default() };
    let server = TestServer::start_with(config).await;
    let args = ["--server", &server.addr.to_string(), "--repeat", "2"];
    let out = run_client_async(args.iter().map(|a| a.to_string()).collect()).await;
    assert!(out.success, "alc_client.py failed on a miss:\n{}{}", out.stdout, out.stderr);
    let line = |prefix: &str| {
        out.stdout.lines().find(|l| l.starts_with(prefix)).unwrap_or_else(|| panic!("no line {prefix:?}:\n{}", out.stdout)).to_string()
    };
    let first = line("ComputeTarget call 1/2:");
    assert!(first.contains("(map in full, graph in full)") && !first.contains("NOT_FOUND"), "{first}");
    let second = line("ComputeTarget call 2/2:");
    assert!(second.contains("map by reference"), "{second}");
    assert!(second.contains("MAP_NOT_FOUND: resent in full"), "the miss was not resent:\n{}", out.stdout);
    // And answered: the summary follows, with a target.
    assert!(out.stdout.contains("target candidate"), "no answer after the resend:\n{}", out.stdout);
    assert!(line("ShouldTrigger call 2/2:").contains("MAP_NOT_FOUND: resent in full"), "{}", out.stdout);

    // Every call in full: nothing to miss.
    let args = ["--server", &server.addr.to_string(), "--repeat", "2", "--no-references"];
    let out = run_client_async(args.iter().map(|a| a.to_string()).collect()).await;
    assert!(out.success, "{}{}", out.stdout, out.stderr);
    assert!(!out.stdout.contains("by reference") && !out.stdout.contains("NOT_FOUND"), "{}", out.stdout);
    server.stop().await;
}
