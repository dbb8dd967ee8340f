//! `ComputeTarget` end to end over gRPC on loopback, and where the time
//! outside the planning core goes.
//!
//! # What it measures
//!
//! The request is a simulated exploration of a ROS map
//! ([`Exploration::generate`], default `data/maps/warehouse.yaml`, 2,000
//! keyframes, seed 1) with the whole map as the grid. The real server
//! ([`alc::server::bind`] + [`alc::server::serve`], exactly as
//! `alc_test_support::TestServer` starts it) runs in this process on
//! `127.0.0.1:0`, and a generated client talks to it over TCP.
//!
//! For every selection strategy (the server default, i.e. the request with
//! no parameters, then BranchAndBound, IncrementalBranchAndBound and
//! DijkstraSweep; Exhaustive only with `--exhaustive`, it is slow) a few
//! warm-up calls are made, then N timed calls (default 50). Each timed call
//! is the client-side round trip of `ComputeTarget`: client encode, HTTP/2
//! over loopback, server decode, validation, planning, response building,
//! response encode, client decode. The request is cloned *before* the clock
//! starts (the client API takes it by value). From each response it takes
//! `statistics.compute_seconds`, the planning core's own wall time measured
//! inside the server ("core").
//!
//! Then, outside gRPC, on the same request, it times (medians over N) the
//! pieces the round trip is made of that can be run on their own:
//!
//! * `req enc`: `prost` encode of the request (`encode_to_vec`);
//! * `req dec`: `ComputeTargetRequest::decode` of those bytes;
//! * `validate`: [`alc::api::compute_target_problem`] (validation
//!   and conversion to the core types);
//! * `core`: [`alc_core::planner::compute_target`] called directly;
//! * `resp build`, `resp enc`, `resp dec`: building the response from the
//!   decision, and encoding/decoding it.
//!
//! Every call must return the same target (candidate index, representative
//! keyframe and position), across calls, strategies and the direct core
//! call; the bench panics otherwise. Nothing is asserted about time.
//!
//! # How to run it
//!
//! ```sh
//! cargo bench --bench grpc_e2e
//! cargo bench --bench grpc_e2e -- --keyframes 10000
//! cargo bench --bench grpc_e2e -- --map data/maps/depot.yaml --iterations 100
//! cargo bench --bench grpc_e2e -- --exhaustive --iterations 3
//! ```
//!
//! Options (each also read from an environment variable):
//! `--map PATH` (`ALC_BENCH_MAP`, relative paths are taken from the
//! package root), `--keyframes N` (`ALC_BENCH_KEYFRAMES`, default 2000),
//! `--seed N` (`ALC_BENCH_SEED`, default 1), `--iterations N`
//! (`ALC_BENCH_ITERATIONS`, default 50), `--warmup N`
//! (`ALC_BENCH_WARMUP`, default 3), `--exhaustive`
//! (`ALC_BENCH_EXHAUSTIVE=true`; an Exhaustive call on the default
//! warehouse request takes seconds, hence the fewer iterations above).
//! Progress goes to stderr, the tables to stdout. At the defaults the
//! bench runs in about 15 s on two cores; with `--keyframes 10000` it
//! takes minutes, since BranchAndBound then needs most of a second per
//! call.
//!
//! # How to read the output
//!
//! Table 1 (gRPC): `rtt p50`/`rtt p99` are the client round trip
//! percentiles (nearest rank; with 50 calls p99 is the slowest call),
//! `core p50` the median server-side core time, `outside p50` the median
//! over calls of `rtt - core` in milliseconds. `out% p50` is the median
//! over calls of `1 - core/rtt`, `out% agg` is `1 - Σcore/Σrtt` (the share
//! of all the time spent outside the core). `A*` is the response's A* call
//! count.
//!
//! Table 2 (breakdown, milliseconds, medians): the pieces above measured
//! on their own. `known` is the sum of the non-core pieces
//! (`req enc + req dec + validate + resp build + resp enc + resp dec`);
//! `rest` is `outside p50 - known`: what is left for the transport itself
//! (HTTP/2 framing and flow control, loopback TCP, copies into and out of
//! the socket buffers), the hand-off to the blocking pool and task wake-ups.
//! So `rtt ≈ req enc + rest + req dec + validate + core + resp build +
//! resp enc + resp dec`. Medians do not add exactly, and the pieces run
//! here with warm caches, so `rest` is an estimate; comparing `core` in
//! both tables shows how much the core itself slows down inside the
//! server (there every request's memory is fresh, so the core also pays
//! the page faults of first touching it, which the warm loop here does
//! not). When `rest` is negative the pieces were slower on their own than
//! within the round trip.
//!
//! A round trip that stays at about the same value whatever the strategy's
//! core time is the signature of a fixed wait on the connection rather
//! than of work, e.g. Nagle's algorithm on one end holding small frames
//! until the other end's delayed ACK (40 ms on Linux); `rest` then carries
//! it.
//!
//! Last, one line per strategy says whether the share outside the core is
//! within the project's floor of 15 % (by both measures).
//!
//! Then the same request (default strategy) on one server, side by side:
//! compressed each way, and by reference with zstd, as a robot sends it
//! once the server holds its state: `reference, unchanged` names the map
//! and graph state of the first call (only the robot keyframe), `update,
//! +1 keyframe` adds the last keyframe and its edges to a state without
//! them, `trigger, reference` is the unchanged reference as a
//! `ShouldTrigger` call (120 s since the last loop closure), and
//! `reference, plain` the unchanged reference uncompressed both ways
//! (without the client's own cost of compressing and decompressing, which
//! a tonic client pays per message). `empty call`
//! is a `grpc.health.v1` Check on the same server: the fixed cost of a
//! call, made after each timed by-reference call (so that both see the same
//! load) and as many times on its own at the end (the `empty call` row). For
//! each by-reference row, `rtt - empty call` (medians, against the row of
//! empty calls) is what the call costs beyond an empty one, against its core
//! time; the floor for it is `rtt - empty call - core <= 0.3 ms` (p50),
//! and a line per row says whether it holds, and what the difference is
//! against the empty calls made alongside.
//!
//! The runtime is a multi-threaded tokio runtime built here with one worker
//! per core: client and server share it, as they would share a robot's
//! machine; the planning runs on tokio's blocking pool as in production.

use alc::proto::{self, active_loop_closure_client::ActiveLoopClosureClient, compute_target_response::Outcome};
use tonic::codec::CompressionEncoding;
use alc_scenarios::exploration::{Exploration, ExplorationConfig};
use clap::Parser;
use prost::Message;
use std::hint::black_box;
use std::path::PathBuf;
use std::time::Instant;
use tonic::transport::Channel;

/// The project's floor for the share of the round trip spent outside the
/// planning core.
const OUTSIDE_CORE_FLOOR: f64 = 0.15;

/// The project's floor for a by-reference call: its round trip, less an
/// empty call's and its core time (medians), seconds.
const REFERENCE_OVERHEAD_FLOOR: f64 = 0.3e-3;

/// `ComputeTarget` over gRPC on loopback vs. the planning core alone.
#[derive(Debug, Parser)]
#[command(name = "grpc_e2e")]
struct Args {
    /// ROS map_server YAML file; relative paths are taken from the package
    /// root. Default: data/maps/warehouse.yaml.
    #[arg(long, env = "ALC_BENCH_MAP")]
    map: Option<PathBuf>,
    /// Keyframes of the simulated exploration (the request's graph size).
    #[arg(long, env = "ALC_BENCH_KEYFRAMES", default_value_t = 2000)]
    keyframes: usize,
    /// Seed of the simulated exploration.
    #[arg(long, env = "ALC_BENCH_SEED", default_value_t = 1)]
    seed: u64,
    /// Timed calls per strategy (and timed runs of each piece).
    #[arg(long, env = "ALC_BENCH_ITERATIONS", default_value_t = 50,
          value_parser = clap::value_parser!(u32).range(1..))]
    iterations: u32,
    /// Untimed warm-up calls per strategy.
    #[arg(long, env = "ALC_BENCH_WARMUP", default_value_t = 3)]
    warmup: u32,
    /// Also run the Exhaustive strategy (an A* to every candidate: slow).
    #[arg(long, env = "ALC_BENCH_EXHAUSTIVE")]
    exhaustive: bool,
    /// `cargo bench` passes `--bench` to harness = false benches; accepted
    /// and ignored.
    #[arg(long, hide = true)]
    bench: bool,
}

/// What a call decided, compared across calls and strategies. Only the
/// candidate's identity and position: rewards and map distances of the
/// target are computed along different search orders and need not agree to
/// the last bit.
#[derive(Clone, Debug, PartialEq)]
enum Decided {
    Target { index: u32, keyframe: u64, x: f64, y: f64 },
    NoTarget(i32),
}

fn decided(r: &proto::ComputeTargetResponse) -> Decided {
    match r.outcome.as_ref().expect("response without outcome") {
        Outcome::Target(t) => {
            let p = t.representative_pose.unwrap_or_default();
            Decided::Target { index: t.index, keyframe: t.representative_keyframe_id, x: p.x, y: p.y }
        }
        Outcome::NoTargetReason(reason) => Decided::NoTarget(*reason),
    }
}

/// Per-strategy results of the gRPC run.
struct Grpc {
    rtt: Vec<f64>,
    core: Vec<f64>,
    /// Empty calls made alongside, one after each timed call (by-reference
    /// rows only).
    empty: Vec<f64>,
    response_bytes: usize,
    astar_calls: u32,
    candidates: u32,
}

/// Per-strategy medians of the pieces run on their own, seconds.
struct Pieces {
    core: f64,
    response_build: f64,
    response_encode: f64,
    response_decode: f64,
}

/// Strategy-independent pieces, seconds.
struct RequestPieces {
    clone: f64,
    encode: f64,
    decode: f64,
    validate: f64,
}

fn median(xs: &[f64]) -> f64 {
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 { v[n / 2] } else { (v[n / 2 - 1] + v[n / 2]) / 2.0 }
}

/// Nearest-rank percentile, `p` in (0, 1].
fn percentile(xs: &[f64], p: f64) -> f64 {
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    let rank = ((p * v.len() as f64).ceil() as usize).clamp(1, v.len());
    v[rank - 1]
}

/// Median wall time of `f` over `n` runs, each on a fresh input from
/// `setup` (untimed). The output is dropped after the clock stops, so
/// freeing it is not counted: the pieces are timed for what they compute.
fn time_median<I, T>(n: u32, mut setup: impl FnMut() -> I, mut f: impl FnMut(I) -> T) -> f64 {
    let mut times = Vec::with_capacity(n as usize);
    for _ in 0..n {
        let input = setup();
        let t0 = Instant::now();
        let out = black_box(f(black_box(input)));
        times.push(t0.elapsed().as_secs_f64());
        drop(out);
    }
    median(&times)
}

fn ms(s: f64) -> f64 {
    s * 1e3
}

fn pct(x: f64) -> f64 {
    x * 100.0
}

fn label(s: proto::SelectionStrategy) -> &'static str {
    match s {
        proto::SelectionStrategy::Unspecified => "default (unspecified)",
        proto::SelectionStrategy::BranchAndBound => "BranchAndBound",
        proto::SelectionStrategy::Exhaustive => "Exhaustive",
        proto::SelectionStrategy::DijkstraSweep => "DijkstraSweep",
        proto::SelectionStrategy::IncrementalBranchAndBound => "IncrementalBranchAndBound",
    }
}

/// The request with `strategy`; the server default leaves the parameters
/// out altogether, as a client that does not care would.
fn with_strategy(
    base: &proto::ComputeTargetRequest,
    strategy: proto::SelectionStrategy,
) -> proto::ComputeTargetRequest {
    let mut r = base.clone();
    r.parameters = match strategy {
        proto::SelectionStrategy::Unspecified => None,
        s => Some(proto::PlannerParameters { strategy: s.into(), ..Default::default() }),
    };
    r
}

/// A health client on the server: the empty call.
type Health = tonic_health::pb::health_client::HealthClient<Channel>;

/// The compressions compared, with their `grpc-encoding` names.
const COMPRESSIONS: [(Option<CompressionEncoding>, &str); 3] =
    [(None, "none"), (Some(CompressionEncoding::Gzip), "gzip"), (Some(CompressionEncoding::Zstd), "zstd")];

async fn client(addr: std::net::SocketAddr) -> ActiveLoopClosureClient<Channel> {
    let channel = Channel::from_shared(format!("http://{addr}")).expect("uri").connect().await.expect("connect");
    ActiveLoopClosureClient::new(channel)
        .max_decoding_message_size(alc::server::MAX_MESSAGE_BYTES)
        .max_encoding_message_size(alc::server::MAX_MESSAGE_BYTES)
}

async fn run_grpc(
    client: &mut ActiveLoopClosureClient<Channel>,
    request: &proto::ComputeTargetRequest,
    args: &Args,
    expected: &mut Option<Decided>,
    name: &str,
    mut health: Option<&mut Health>,
) -> Grpc {
    let mut check = |r: &proto::ComputeTargetResponse| {
        let d = decided(r);
        match expected {
            Some(e) => assert_eq!(&d, e, "{name}: target differs from the first call's"),
            None => *expected = Some(d),
        }
    };
    for _ in 0..args.warmup {
        let r = client.compute_target(request.clone()).await.expect("ComputeTarget").into_inner();
        check(&r);
    }
    let n = args.iterations as usize;
    let mut out = Grpc {
        rtt: Vec::with_capacity(n),
        core: Vec::with_capacity(n),
        empty: Vec::new(),
        response_bytes: 0,
        astar_calls: 0,
        candidates: 0,
    };
    for _ in 0..n {
        // The client takes the request by value; the clone is ours, not
        // the round trip's.
        let r = request.clone();
        let t0 = Instant::now();
        let response = client.compute_target(r).await;
        let rtt = t0.elapsed().as_secs_f64();
        let response = response.expect("ComputeTarget").into_inner();
        check(&response);
        let stats = response.statistics.expect("statistics");
        out.rtt.push(rtt);
        out.core.push(stats.compute_seconds);
        out.response_bytes = response.encoded_len();
        out.astar_calls = stats.astar_calls;
        out.candidates = stats.candidate_count;
        if let Some(h) = health.as_deref_mut() {
            out.empty.push(empty_call(h).await);
        }
    }
    out
}

/// A `grpc.health.v1` Check's round trip, seconds.
async fn empty_call(health: &mut Health) -> f64 {
    let t = Instant::now();
    health.check(tonic_health::pb::HealthCheckRequest { service: String::new() }).await.expect("Check");
    t.elapsed().as_secs_f64()
}

/// [`run_grpc`] for `ShouldTrigger`: its plan's target is checked, its
/// plan's statistics give the core time.
async fn run_trigger(
    client: &mut ActiveLoopClosureClient<Channel>,
    request: &proto::ShouldTriggerRequest,
    args: &Args,
    expected: &Decided,
    health: &mut Health,
) -> Grpc {
    let plan = |r: proto::ShouldTriggerResponse| {
        let plan = r.plan.expect("ShouldTrigger without a plan");
        assert_eq!(&decided(&plan), expected, "trigger: target differs from ComputeTarget's");
        plan
    };
    for _ in 0..args.warmup {
        plan(client.should_trigger(request.clone()).await.expect("ShouldTrigger").into_inner());
    }
    let n = args.iterations as usize;
    let mut out =
        Grpc { rtt: Vec::with_capacity(n), core: Vec::with_capacity(n), empty: Vec::new(), response_bytes: 0, astar_calls: 0, candidates: 0 };
    for _ in 0..n {
        let r = request.clone();
        let t0 = Instant::now();
        let response = client.should_trigger(r).await;
        let rtt = t0.elapsed().as_secs_f64();
        let response = response.expect("ShouldTrigger").into_inner();
        out.response_bytes = response.encoded_len();
        let plan = plan(response);
        let stats = plan.statistics.expect("statistics");
        out.rtt.push(rtt);
        out.core.push(stats.compute_seconds);
        out.astar_calls = stats.astar_calls;
        out.candidates = stats.candidate_count;
        out.empty.push(empty_call(health).await);
    }
    out
}

fn request_pieces(request: &proto::ComputeTargetRequest, n: u32) -> RequestPieces {
    let bytes = request.encode_to_vec();
    RequestPieces {
        clone: time_median(n, || (), |()| request.clone()),
        encode: time_median(n, || (), |()| request.encode_to_vec()),
        decode: time_median(n, || (), |()| proto::ComputeTargetRequest::decode(bytes.as_slice()).expect("decode")),
        validate: time_median(
            n,
            || request.clone(),
            |r| alc::api::compute_target_problem(r).expect("valid request"),
        ),
    }
}

fn strategy_pieces(request: &proto::ComputeTargetRequest, n: u32, expected: &Decided, name: &str) -> Pieces {
    let problem = alc::api::compute_target_problem(request.clone()).expect("valid request");
    let decision = alc_core::planner::compute_target(&problem).expect("compute_target");
    let response = alc::api::response::compute_target_response(&problem.graph, &decision, usize::MAX, usize::MAX).unwrap();
    assert_eq!(&decided(&response), expected, "{name}: the core alone chose another target than over gRPC");
    let bytes = response.encode_to_vec();
    Pieces {
        core: time_median(n, || (), |()| alc_core::planner::compute_target(&problem).expect("compute_target")),
        response_build: time_median(
            n,
            || (),
            |()| alc::api::response::compute_target_response(&problem.graph, &decision, usize::MAX, usize::MAX).unwrap(),
        ),
        response_encode: time_median(n, || (), |()| response.encode_to_vec()),
        response_decode: time_median(
            n,
            || (),
            |()| proto::ComputeTargetResponse::decode(bytes.as_slice()).expect("decode"),
        ),
    }
}

fn main() {
    let args = Args::parse();
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let map = match &args.map {
        Some(p) if p.is_absolute() => p.clone(),
        Some(p) => root.join(p),
        None => root.join("data/maps/warehouse.yaml"),
    };

    let t0 = Instant::now();
    let grid = alc_formats::ros_map::read_ros_map(&map).unwrap_or_else(|e| panic!("{}: {e}", map.display()));
    let config = ExplorationConfig { target_keyframes: args.keyframes, ..Default::default() };
    let exploration = Exploration::generate(&grid, &config, args.seed).expect("exploration");
    let base = exploration.request(alc_formats::grid_to_proto(&grid));
    eprintln!("grpc_e2e: scenario generated in {:.1} s", t0.elapsed().as_secs_f64());

    let mut strategies = vec![
        proto::SelectionStrategy::Unspecified,
        proto::SelectionStrategy::BranchAndBound,
        proto::SelectionStrategy::IncrementalBranchAndBound,
        proto::SelectionStrategy::DijkstraSweep,
    ];
    if args.exhaustive {
        strategies.push(proto::SelectionStrategy::Exhaustive);
    }
    let requests: Vec<_> = strategies.iter().map(|&s| with_strategy(&base, s)).collect();

    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build().expect("tokio runtime");
    let mut expected: Option<Decided> = None;
    let mut compressed: Vec<(&str, u64, Grpc)> = Vec::new();
    let mut referenced: Vec<(&str, usize, u64, Grpc)> = Vec::new();
    let mut empty_call: Vec<f64> = Vec::new();
    let grpc: Vec<Grpc> = runtime.block_on(async {
        let (listener, addr) = alc::server::bind("127.0.0.1:0".parse().expect("addr")).await.expect("bind");
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let config = alc::server::ServerConfig::default();
        let metrics = config.metrics.clone();
        let server = tokio::spawn(async move {
            alc::server::serve_with(listener, &config, async {
                let _ = stopped.await;
            })
            .await
            .expect("server");
        });
        let mut client = client(addr).await;
        let mut out = Vec::new();
        for (&s, request) in strategies.iter().zip(&requests) {
            eprintln!("grpc_e2e: gRPC {} ...", label(s));
            out.push(run_grpc(&mut client, request, &args, &mut expected, label(s), None).await);
        }
        drop(client);
        // The default strategy again, compressed each way, side by side.
        for (encoding, name) in COMPRESSIONS {
            eprintln!("grpc_e2e: gRPC compressed with {name} ...");
            let mut c = crate::client(addr).await;
            if let Some(e) = encoding {
                c = c.send_compressed(e).accept_compressed(e);
            }
            let sent_before = metrics.compressed_request_bytes(name);
            let calls = u64::from(args.warmup + args.iterations);
            let g = run_grpc(&mut c, &requests[0], &args, &mut expected, name, None).await;
            let sent = (metrics.compressed_request_bytes(name) - sent_before) / calls.max(1);
            compressed.push((name, sent, g));
        }
        // By reference (zstd): the state the server holds, unchanged, and
        // the same state as an update of the one before it (its last
        // keyframe and edges appended), as a robot sends it.
        let mut c = crate::client(addr).await.send_compressed(CompressionEncoding::Zstd).accept_compressed(CompressionEncoding::Zstd);
        let first = c.compute_target(requests[0].clone()).await.expect("full call").into_inner();
        let full = &requests[0];
        let graph = full.graph.as_ref().expect("graph");
        let robot = graph.robot_keyframe_id;
        let unchanged = proto::ComputeTargetRequest {
            graph: None,
            map: None,
            lighthouses: Vec::new(),
            graph_update: Some(proto::GraphUpdate { base_digest: first.graph_digest.clone(), robot_keyframe_id: robot, ..Default::default() }),
            map_update: Some(proto::MapUpdate { base_digest: first.map_digest.clone(), ..Default::default() }),
            ..full.clone()
        };
        let n = graph.keyframes.len();
        let mut before = full.clone();
        let g = before.graph.as_mut().expect("graph");
        let last = g.keyframes.pop().expect("a keyframe");
        let last_id = last.id;
        let (kept, added): (Vec<_>, Vec<_>) = g.edges.drain(..).partition(|e| e.from_id != last_id && e.to_id != last_id);
        g.edges = kept;
        g.robot_keyframe_id = g.keyframes.last().map(|k| k.id);
        before.lighthouses.retain(|l| !l.keyframe_ids.contains(&last_id));
        let appended_lighthouses: Vec<_> = full.lighthouses.iter().filter(|l| l.keyframe_ids.contains(&last_id)).cloned().collect();
        let base = c.compute_target(before.clone()).await.expect("base call").into_inner();
        // Only when the full graph is the base's plus the appended parts in
        // order (the exploration appends edges to the last keyframe last).
        let whole = before.graph.as_ref().unwrap().edges.iter().chain(&added).eq(graph.edges.iter());
        let update = whole.then(|| proto::ComputeTargetRequest {
            graph: None,
            map: None,
            lighthouses: Vec::new(),
            graph_update: Some(proto::GraphUpdate {
                base_digest: base.graph_digest.clone(),
                added_keyframes: vec![last],
                added_edges: added,
                added_lighthouses: appended_lighthouses,
                robot_keyframe_id: robot,
                ..Default::default()
            }),
            map_update: Some(proto::MapUpdate { base_digest: base.map_digest.clone(), ..Default::default() }),
            ..full.clone()
        });
        // The cost of a call that does no work: grpc.health.v1 Check on the
        // same server (uncompressed: its messages are a few bytes, and the
        // health service takes no compressed calls), made alongside each
        // by-reference call and on its own at the end.
        let channel = Channel::from_shared(format!("http://{addr}")).expect("uri").connect().await.expect("connect");
        let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
        eprintln!("grpc_e2e: gRPC by reference ...");
        let sent_before = metrics.compressed_request_bytes("zstd");
        let calls = u64::from(args.warmup + args.iterations);
        let g = run_grpc(&mut c, &unchanged, &args, &mut expected, "reference", Some(&mut health)).await;
        let sent = (metrics.compressed_request_bytes("zstd") - sent_before) / calls.max(1);
        referenced.push(("reference, unchanged", unchanged.encoded_len(), sent, g));
        match update {
            Some(update) => {
                let sent_before = metrics.compressed_request_bytes("zstd");
                let g = run_grpc(&mut c, &update, &args, &mut expected, "update", Some(&mut health)).await;
                let sent = (metrics.compressed_request_bytes("zstd") - sent_before) / calls.max(1);
                referenced.push(("update, +1 keyframe", update.encoded_len(), sent, g));
            }
            None => eprintln!("grpc_e2e: the last keyframe's edges are not the graph's last ({n} keyframes): no update row"),
        }
        eprintln!("grpc_e2e: gRPC ShouldTrigger by reference ...");
        let trigger = unchanged.should_trigger_request(120.0);
        let sent_before = metrics.compressed_request_bytes("zstd");
        let g = run_trigger(&mut c, &trigger, &args, expected.as_ref().expect("a target"), &mut health).await;
        let sent = (metrics.compressed_request_bytes("zstd") - sent_before) / calls.max(1);
        referenced.push(("trigger, reference", trigger.encoded_len(), sent, g));
        // The unchanged reference again, uncompressed both ways: what the
        // call costs without the client's compression contexts.
        eprintln!("grpc_e2e: gRPC by reference, uncompressed ...");
        let mut plain = crate::client(addr).await;
        let g = run_grpc(&mut plain, &unchanged, &args, &mut expected, "reference, uncompressed", Some(&mut health)).await;
        referenced.push(("reference, plain", unchanged.encoded_len(), unchanged.encoded_len() as u64, g));
        for i in 0..args.warmup + args.iterations {
            let t = crate::empty_call(&mut health).await;
            if i >= args.warmup {
                empty_call.push(t);
            }
        }
        let _ = stop.send(());
        server.await.expect("server task");
        out
    });
    let expected = expected.expect("at least one call");

    eprintln!("grpc_e2e: pieces on their own ...");
    let req = request_pieces(&base, args.iterations);
    let pieces: Vec<Pieces> = strategies
        .iter()
        .zip(&requests)
        .map(|(&s, r)| strategy_pieces(r, args.iterations, &expected, label(s)))
        .collect();

    // Header: what was measured.
    let graph = base.graph.as_ref().expect("graph");
    let grid_proto = base.map.as_ref().expect("map");
    println!();
    println!(
        "grpc_e2e: {} (seed {}): {} keyframes, {} edges, {} lighthouses, grid {} x {} ({} cells), {} candidates",
        map.strip_prefix(&root).unwrap_or(&map).display(),
        args.seed,
        graph.keyframes.len(),
        graph.edges.len(),
        base.lighthouses.len(),
        grid_proto.width,
        grid_proto.height,
        grid_proto.data.len(),
        grpc[0].candidates,
    );
    println!(
        "request {} bytes (grid {} bytes); {} timed calls per strategy after {} warm-up; target {:?}",
        base.encoded_len(),
        grid_proto.data.len(),
        args.iterations,
        args.warmup,
        expected,
    );
    println!("request clone (excluded from the round trip): {:.3} ms", ms(req.clone));

    println!();
    println!("gRPC round trip (client side) vs. core time reported by the server; ms unless noted");
    println!(
        "{:<26} {:>10} {:>9} {:>6} {:>9} {:>9} {:>9} {:>11} {:>9} {:>9}",
        "strategy",
        "req bytes",
        "resp B",
        "A*",
        "rtt p50",
        "rtt p99",
        "core p50",
        "outside p50",
        "out% p50",
        "out% agg"
    );
    for ((&s, g), request) in strategies.iter().zip(&grpc).zip(&requests) {
        let outside: Vec<f64> = g.rtt.iter().zip(&g.core).map(|(r, c)| r - c).collect();
        let share: Vec<f64> = g.rtt.iter().zip(&g.core).map(|(r, c)| 1.0 - c / r).collect();
        let aggregate = 1.0 - g.core.iter().sum::<f64>() / g.rtt.iter().sum::<f64>();
        println!(
            "{:<26} {:>10} {:>9} {:>6} {:>9.3} {:>9.3} {:>9.3} {:>11.3} {:>8.1}% {:>8.1}%",
            label(s),
            request.encoded_len(),
            g.response_bytes,
            g.astar_calls,
            ms(median(&g.rtt)),
            ms(percentile(&g.rtt, 0.99)),
            ms(median(&g.core)),
            ms(median(&outside)),
            pct(median(&share)),
            pct(aggregate),
        );
    }

    println!();
    println!("breakdown: pieces run on their own outside gRPC, medians, ms (known = sum of non-core pieces)");
    println!(
        "{:<26} {:>8} {:>8} {:>8} {:>8} {:>10} {:>8} {:>8} {:>8} {:>11} {:>8}",
        "strategy",
        "req enc",
        "req dec",
        "validate",
        "core",
        "resp build",
        "resp enc",
        "resp dec",
        "known",
        "outside p50",
        "rest"
    );
    for ((&s, g), p) in strategies.iter().zip(&grpc).zip(&pieces) {
        let outside: Vec<f64> = g.rtt.iter().zip(&g.core).map(|(r, c)| r - c).collect();
        let known = req.encode + req.decode + req.validate + p.response_build + p.response_encode + p.response_decode;
        println!(
            "{:<26} {:>8.3} {:>8.3} {:>8.3} {:>8.3} {:>10.3} {:>8.3} {:>8.3} {:>8.3} {:>11.3} {:>8.3}",
            label(s),
            ms(req.encode),
            ms(req.decode),
            ms(req.validate),
            ms(p.core),
            ms(p.response_build),
            ms(p.response_encode),
            ms(p.response_decode),
            ms(known),
            ms(median(&outside)),
            ms(median(&outside) - known),
        );
    }

    println!();
    for (&s, g) in strategies.iter().zip(&grpc) {
        let share = median(&g.rtt.iter().zip(&g.core).map(|(r, c)| 1.0 - c / r).collect::<Vec<_>>());
        let aggregate = 1.0 - g.core.iter().sum::<f64>() / g.rtt.iter().sum::<f64>();
        let verdict = match (share <= OUTSIDE_CORE_FLOOR, aggregate <= OUTSIDE_CORE_FLOOR) {
            (true, true) => "HOLDS",
            (false, false) => "DOES NOT HOLD",
            _ => "HOLDS BY ONE MEASURE ONLY",
        };
        println!(
            "{:<26} outside the core: median {:.1} %, aggregate {:.1} % -> floor <= {:.0} % {verdict}",
            label(s),
            pct(share),
            pct(aggregate),
            pct(OUTSIDE_CORE_FLOOR),
        );
    }

    println!();
    println!("compression (default strategy, same server, one run): request bytes on the wire per call, round trip, ms");
    println!("{:<8} {:>12} {:>9} {:>9} {:>9} {:>9}", "encoding", "req bytes", "ratio", "rtt p50", "rtt p99", "core p50");
    let full = requests[0].encoded_len() as u64;
    for (name, sent, g) in &compressed {
        let bytes = if *name == "none" { full } else { *sent };
        println!(
            "{:<8} {:>12} {:>8.1}x {:>9.3} {:>9.3} {:>9.3}",
            name,
            bytes,
            full as f64 / bytes.max(1) as f64,
            ms(median(&g.rtt)),
            ms(percentile(&g.rtt, 0.99)),
            ms(median(&g.core)),
        );
    }

    println!();
    println!("by reference (default strategy, zstd but the plain row, same server): request bytes per call, round trip vs core, ms");
    println!(
        "{:<22} {:>10} {:>10} {:>9} {:>9} {:>9} {:>9} {:>10}",
        "request", "enc bytes", "wire bytes", "rtt p50", "rtt p99", "core p50", "rtt/core", "vs full"
    );
    let zstd_full = compressed.iter().find(|c| c.0 == "zstd").map(|c| median(&c.2.rtt)).unwrap_or(f64::NAN);
    let empty = median(&empty_call);
    for (name, encoded, sent, g) in &referenced {
        println!(
            "{:<22} {:>10} {:>10} {:>9.3} {:>9.3} {:>9.3} {:>8.2}x {:>9.2}x",
            name,
            encoded,
            sent,
            ms(median(&g.rtt)),
            ms(percentile(&g.rtt, 0.99)),
            ms(median(&g.core)),
            median(&g.rtt) / median(&g.core),
            zstd_full / median(&g.rtt),
        );
    }
    println!(
        "{:<22} {:>10} {:>10} {:>9.3} {:>9.3} {:>9}   (grpc.health.v1 Check, same server, uncompressed: the fixed cost of a call here)",
        "empty call",
        "",
        "",
        ms(empty),
        ms(percentile(&empty_call, 0.99)),
        "",
    );
    for (name, _, _, g) in &referenced {
        let rtt = median(&g.rtt);
        println!(
            "{name}: rtt - empty call = {:.3} ms against a core of {:.3} ms ({:.2}x)",
            ms(rtt - empty),
            ms(median(&g.core)),
            (rtt - empty) / median(&g.core)
        );
    }
    // The floor against the row of empty calls; in parentheses against
    // the empty calls made alongside, which saw the row's load (and follow
    // a planning call, so they are slower than back to back).
    for (name, _, _, g) in &referenced {
        let over = median(&g.rtt) - empty - median(&g.core);
        let alongside = median(&g.empty);
        let verdict = if over <= REFERENCE_OVERHEAD_FLOOR { "HOLDS" } else { "DOES NOT HOLD" };
        println!(
            "{name}: rtt - empty call - core = {:.3} ms -> floor <= {:.3} ms {verdict} (against the empty calls alongside, {:.3} ms: {:.3} ms)",
            ms(over),
            ms(REFERENCE_OVERHEAD_FLOOR),
            ms(alongside),
            ms(median(&g.rtt) - alongside - median(&g.core)),
        );
    }
}
