//! The `alc` CLI end to end against a live server on loopback: the same
//! answers as the library client, the JSON request it writes, the SVG it
//! draws, and errors that name the file and line.

use alc_test_support as support;

use alc_formats::{RequestFiles, requests as files};
use alc_wire::{self as proto, compute_target_response::Outcome};
use support::TestServer;
use std::path::{Path, PathBuf};
use std::process::Output;

fn repo(path: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..").join(path).display().to_string()
}

/// The committed warehouse example: g2o graph, lighthouses, view scores.
fn example_args() -> Vec<String> {
    [
        ("--graph", "examples/warehouse/run.g2o"),
        ("--map", "data/maps/warehouse.yaml"),
        ("--lighthouses", "examples/warehouse/lighthouses.txt"),
        ("--view-scores", "examples/warehouse/view_scores.txt"),
    ]
    .iter()
    .flat_map(|(flag, path)| [flag.to_string(), repo(path)])
    .collect()
}

fn example_files() -> RequestFiles {
    let mut f = RequestFiles::new(repo("examples/warehouse/run.g2o"), repo("data/maps/warehouse.yaml"));
    f.lighthouses = Some(repo("examples/warehouse/lighthouses.txt").into());
    f.view_scores = Some(repo("examples/warehouse/view_scores.txt").into());
    f
}

async fn alc(args: Vec<String>) -> Output {
    tokio::task::spawn_blocking(move || std::process::Command::new(env!("CARGO_BIN_EXE_alc")).args(args).output().unwrap())
        .await
        .unwrap()
}

/// `alc <sub> <the example's file flags>`.
fn command(sub: &str) -> Vec<String> {
    let mut args = vec![sub.to_string()];
    args.extend(example_args());
    args
}

fn with(mut args: Vec<String>, more: &[&str]) -> Vec<String> {
    args.extend(more.iter().map(|s| s.to_string()));
    args
}

fn stdout(o: &Output) -> String {
    assert!(o.status.success(), "alc failed: {}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8(o.stdout.clone()).unwrap()
}

fn failure(o: &Output) -> String {
    assert!(!o.status.success(), "alc succeeded: {}", String::from_utf8_lossy(&o.stdout));
    assert_eq!(o.status.code(), Some(1), "runtime errors exit 1");
    String::from_utf8(o.stderr.clone()).unwrap()
}

fn target_of(r: &proto::ComputeTargetResponse) -> &proto::Candidate {
    match &r.outcome {
        Some(Outcome::Target(t)) => t,
        other => panic!("no target: {other:?}"),
    }
}

/// `--compression` picks the request's encoding; the answer is the same.
/// (Only this test sends gzip, so its count is exact; the others send the
/// default zstd.)
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_compression_flag_picks_the_encoding() {
    let server = TestServer::start().await;
    let url = format!("http://{}", server.addr);
    let mut answers = Vec::new();
    for (flag, gzip_calls) in [("gzip", 1), ("none", 0), ("zstd", 0)] {
        let before = server.metrics.compressed_requests("gzip");
        let json = stdout(&alc(with(command("target"), &["--server", &url, "--json", "--compression", flag])).await);
        assert_eq!(server.metrics.compressed_requests("gzip") - before, gzip_calls, "--compression {flag}");
        let got: proto::ComputeTargetResponse = files::from_json(&json, "alc.v1.ComputeTargetResponse", "stdout").unwrap();
        answers.push(target_of(&got).clone());
    }
    assert!(answers.windows(2).all(|w| w[0] == w[1]), "{answers:?}");
    let bad = alc(with(command("target"), &["--server", &url, "--compression", "brotli"])).await;
    assert_eq!(bad.status.code(), Some(2), "a bad flag exits 2");
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn target_and_trigger_answer_as_the_library_client_does() {
    let server = TestServer::start().await;
    let url = format!("http://{}", server.addr);
    let request = example_files().compute_target_request().unwrap();
    let expected = server.client().await.compute_target(request.clone()).await.unwrap().into_inner();

    let args = command("target");
    let json = stdout(&alc(with(args.clone(), &["--server", &url, "--json"])).await);
    let got: proto::ComputeTargetResponse = files::from_json(&json, "alc.v1.ComputeTargetResponse", "stdout").unwrap();
    assert_eq!(target_of(&got), target_of(&expected));
    assert_eq!(got.path, expected.path);

    let table = stdout(&alc(with(args, &["--server", &url])).await);
    let t = target_of(&expected);
    assert!(table.starts_with(&format!("target: candidate {} ", t.index)), "{table}");
    assert!(table.contains(&format!("R     reward                   {:.3}", t.reward.unwrap())), "{table}");

    let args = command("trigger");
    let json = stdout(&alc(with(args, &["--server", &url, "--since", "600", "--json"])).await);
    let got: proto::ShouldTriggerResponse = files::from_json(&json, "alc.v1.ShouldTriggerResponse", "stdout").unwrap();
    let want = server.client().await.should_trigger(request.should_trigger_request(600.0)).await.unwrap().into_inner();
    assert_eq!((got.trigger, got.threshold), (want.trigger, want.threshold));
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn request_writes_json_that_the_server_accepts_as_the_same_request() {
    let dir = std::env::temp_dir().join(format!("alc-cli-request-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("request.json");
    let out = alc(with(command("request"), &["--strategy", "exhaustive", "--robot-radius", "0.2", "-o", &file.display().to_string()])).await;
    stdout(&out);
    let written: proto::ComputeTargetRequest = files::read_json(&file, "alc.v1.ComputeTargetRequest").unwrap();
    let mut expected = example_files();
    expected.parameters = Some(proto::PlannerParameters { strategy: proto::SelectionStrategy::Exhaustive as i32, ..Default::default() });
    expected.traversability = Some(proto::Traversability { robot_radius: Some(0.2), ..Default::default() });
    assert_eq!(written, expected.compute_target_request().unwrap());
    let server = TestServer::start().await;
    let response = server.client().await.compute_target(written).await.unwrap().into_inner();
    assert!(matches!(response.outcome, Some(Outcome::Target(_))));
    // With --since it is a ShouldTriggerRequest.
    let json = stdout(&alc(with(command("request"), &["--since", "12.5"])).await);
    let trigger: proto::ShouldTriggerRequest = files::from_json(&json, "alc.v1.ShouldTriggerRequest", "stdout").unwrap();
    assert_eq!(trigger.seconds_since_last_loop_closure, 12.5);
    server.stop().await;
    std::fs::remove_dir_all(&dir).unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn render_writes_an_svg_of_the_decision() {
    let server = TestServer::start().await;
    let svg_path = std::env::temp_dir().join(format!("alc-cli-render-{}.svg", std::process::id()));
    let out = alc(with(command("render"), &["--server", &format!("http://{}", server.addr), "-o", &svg_path.display().to_string(), "--title", "warehouse <1000>"])).await;
    stdout(&out);
    let svg = std::fs::read_to_string(&svg_path).unwrap();
    let doc = roxmltree::Document::parse(&svg).expect("well-formed SVG");
    assert_eq!(doc.root_element().tag_name().name(), "svg");
    let has = |id: &str| doc.descendants().any(|n| n.attribute("id") == Some(id));
    for id in ["map", "odometry-edges", "loop-closure-edges", "lighthouses", "candidates", "target", "path", "robot", "legend", "key-numbers"] {
        assert!(has(id), "no element with id {id}");
    }
    assert!(svg.contains("warehouse &lt;1000&gt;"), "the title, escaped");
    std::fs::remove_file(&svg_path).unwrap();
    server.stop().await;
}

/// A scratch directory with the example's files, to break one at a time.
struct Scratch(PathBuf);

impl Scratch {
    fn new(name: &str) -> Self {
        let dir = std::env::temp_dir().join(format!("alc-cli-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        Self(dir)
    }

    fn write(&self, name: &str, text: &str) -> String {
        let p = self.0.join(name);
        std::fs::write(&p, text).unwrap();
        p.display().to_string()
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn file_errors_name_the_file_and_line() {
    let scratch = Scratch::new("errors");
    let graph = std::fs::read_to_string(repo("examples/warehouse/run.g2o")).unwrap();
    let mut lines: Vec<&str> = graph.lines().collect();
    lines[6] = "VERTEX_SE2 6 1.0 oops 0.0";
    let bad_graph = scratch.write("bad.g2o", &lines.join("\n"));
    let map = repo("data/maps/warehouse.yaml");
    let local = |graph: &str, extra: &[&str]| {
        let mut a = vec!["target".to_string(), "--local".into(), "--graph".into(), graph.to_string(), "--map".into(), map.clone()];
        a.extend(extra.iter().map(|s| s.to_string()));
        a
    };
    let good_graph = repo("examples/warehouse/run.g2o");
    let e = failure(&alc(local(&bad_graph, &[])).await);
    assert!(e.contains(&format!("{bad_graph}:7:")), "{e}");

    let lighthouses = scratch.write("l.txt", "# ok\n0 1 2 3\n1 4 99999\n");
    let e = failure(&alc(local(&good_graph, &["--lighthouses", &lighthouses])).await);
    assert!(e.contains(&format!("{lighthouses}:3: a lighthouse names keyframe 99999")), "{e}");

    let scores = scratch.write("v.txt", "0 0.5\n1 2.0\n");
    let e = failure(&alc(local(&good_graph, &["--view-scores", &scores])).await);
    assert!(e.contains(&format!("{scores}:2: view score \"2.0\" is not a number in [0, 1]")), "{e}");

    let params = scratch.write("p.json", "{\n  \"travelCostWeight\": \"heavy\"\n}\n");
    let e = failure(&alc(local(&good_graph, &["--params", &params])).await);
    assert!(e.contains(&format!("{params}:2:")), "{e}");

    let yaml = scratch.write("map.yaml", "image: nowhere.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n");
    let mut args = local(&good_graph, &[]);
    args[5] = yaml;
    let e = failure(&alc(args).await);
    assert!(e.contains("nowhere.pgm: cannot read"), "{e}");

    let e = failure(&alc(local(&good_graph, &["--robot", "123456"])).await);
    assert!(e.contains("the robot keyframe 123456 is not in the pose graph"), "{e}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn server_errors_say_what_failed_and_what_to_do() {
    // Nothing listens on port 1: UNAVAILABLE after the retries, with a hint.
    let e = failure(&alc(with(command("target"), &["--server", "http://127.0.0.1:1", "--attempts", "2"])).await);
    assert!(e.contains("server http://127.0.0.1:1: Unavailable") && e.contains("is alc-server running"), "{e}");
    // A token-guarded server: refused without the token, served with it.
    let server = TestServer::start_with(alc::server::ServerConfig { auth_token: Some("fleet-token".into()), ..Default::default() }).await;
    let url = format!("http://{}", server.addr);
    let e = failure(&alc(with(command("target"), &["--server", &url])).await);
    assert!(e.contains("Unauthenticated") && e.contains("--token-file"), "{e}");
    let scratch = Scratch::new("token");
    let token = scratch.write("token", "fleet-token\n");
    stdout(&alc(with(command("target"), &["--server", &url, "--token-file", &token])).await);
    // The server's INVALID_ARGUMENT reaches the user with the field.
    let params = scratch.write("p.json", "{\"travelCostWeight\": -1}");
    let e = failure(&alc(with(command("target"), &["--server", &url, "--token-file", &token, "--params", &params])).await);
    assert!(e.contains("InvalidArgument") && e.contains("travel_cost_weight"), "{e}");
    server.stop().await;
}

/// No `--map`: a graph-only request, planned with `l_M = d` and no search,
/// as the paper's w100 experiment; public pose-graph data sets have no map.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_a_map_the_plan_is_made_on_the_graph_alone() {
    let server = TestServer::start().await;
    let url = format!("http://{}", server.addr);
    let graph = repo("data/graphs/intel.g2o");
    let json = stdout(&alc(vec!["request".into(), "--graph".into(), graph.clone()]).await);
    let request: proto::ComputeTargetRequest = files::from_json(&json, "alc.v1.ComputeTargetRequest", "stdout").unwrap();
    assert!(request.graph_only && request.map.is_none());

    let json = stdout(&alc(vec!["target".into(), "--graph".into(), graph, "--server".into(), url, "--json".into()]).await);
    let got: proto::ComputeTargetResponse = files::from_json(&json, "alc.v1.ComputeTargetResponse", "stdout").unwrap();
    let t = target_of(&got);
    assert_eq!(t.map_distance, Some(t.euclidean_distance));
    assert_eq!(got.path.len(), 2);
    assert_eq!(got.statistics.unwrap().astar_calls, 0);
    assert!(got.map_digest.is_empty());
    let want = server.client().await.compute_target(request).await.unwrap().into_inner();
    assert_eq!(target_of(&got), target_of(&want), "the CLI's answer is the library's");
    assert_eq!((got.candidates.len(), &got.path), (want.candidates.len(), &want.path));
    server.stop().await;
}

/// `alc render` without `--map` draws the graph on a blank sheet.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn render_without_a_map_draws_the_graph_alone() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("intel.svg");
    let args = vec!["render".into(), "--local".into(), "--graph".into(), repo("data/graphs/intel.g2o"), "-o".into(), out.display().to_string()];
    let o = alc(args).await;
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let svg = std::fs::read_to_string(&out).unwrap();
    roxmltree::Document::parse(&svg).expect("well-formed SVG");
    assert!(svg.contains("τ*"), "the target is drawn");
}
