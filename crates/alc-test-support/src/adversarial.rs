//! Adversarial request shapes and their runner, shared by the bounded test
//! (`tests/adversarial.rs`) and the bench (`benches/adversarial.rs`).
//!
//! Each shape is a `ComputeTargetRequest` built to blow one phase of the
//! planning up (validation, graph distances, candidate construction,
//! snapping, the search, the response), as a function of a scale factor
//! `s` in (0, 1]: `s = 1` is the full shape the bench runs. The runner
//! starts the real `alc-server` binary fresh for every shape under an
//! address-space limit (`prlimit --as`), sends the request with a client
//! deadline, and measures what the server did with it: the status, how
//! long after the deadline (or the answer) its job slots were free again
//! (`alc_jobs_running` on its metrics endpoint), and its peak memory.

use rand::Rng as _;
use alc::proto::{self, active_loop_closure_client::ActiveLoopClosureClient};
use prost::Message;
use std::io::{BufRead, BufReader, Read, Write};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tonic::Code;

/// Metres per cell of every generated map.
pub const RESOLUTION: f64 = 0.05;

/// The address-space limit of a server for a request of `bytes`:
/// `AS_PER_REQUEST_BYTE × bytes + AS_BASE`.
pub const AS_PER_REQUEST_BYTE: u64 = 30;

/// Address space an idle server needs besides its requests: the binary,
/// the thread stacks and the allocator's arenas (each thread arena reserves
/// 64 MiB of address space up front): an idle server peaks near 210 MiB
/// under the limit, so this leaves more than twice that.
pub const AS_BASE: u64 = 512 << 20;

/// The address-space limit for a request of `bytes`.
pub fn as_limit(bytes: usize) -> u64 {
    AS_PER_REQUEST_BYTE * bytes as u64 + AS_BASE
}

/// Peak resident memory a shape may cost the server: `30 × request bytes`
/// plus this base (the idle server and its runtime).
pub const RSS_BASE: u64 = 64 << 20;

/// How soon after the deadline (or the answer) the job slots must be free.
pub const JOBS_FREE_WITHIN: Duration = Duration::from_millis(100);

// ---------------------------------------------------------------------------
// Building blocks.

fn keyframe(id: u64, x: f64, y: f64, yaw: f64, view_score: f64) -> proto::Keyframe {
    proto::Keyframe { id, pose: Some(proto::keyframe::Pose::Planar(proto::Pose2D { x, y, yaw })), view_score }
}

fn edge(from_id: u64, to_id: u64, kind: proto::EdgeKind) -> proto::Edge {
    proto::Edge { from_id, to_id, kind: kind.into(), measurement: None, information: vec![] }
}

/// The keyframes in order, chained by odometry edges; the robot at the last.
fn chain(keyframes: Vec<proto::Keyframe>) -> proto::PoseGraph {
    let edges = keyframes.windows(2).map(|w| edge(w[0].id, w[1].id, proto::EdgeKind::Odometry)).collect();
    let robot = keyframes.last().expect("keyframes").id;
    proto::PoseGraph { keyframes, edges, robot_keyframe_id: Some(robot) }
}

/// A free map of `width_m × height_m` metres with a one-cell wall around.
fn free_map(width_m: f64, height_m: f64) -> proto::OccupancyGrid {
    alc_scenarios::walled_grid(width_m, height_m, RESOLUTION, &[])
}

fn request(
    graph: proto::PoseGraph,
    map: proto::OccupancyGrid,
    lighthouses: Vec<proto::Lighthouse>,
    traversability: Option<proto::Traversability>,
    parameters: Option<proto::PlannerParameters>,
) -> proto::ComputeTargetRequest {
    proto::ComputeTargetRequest { graph: Some(graph), map: Some(map), traversability, lighthouses, parameters, ..Default::default() }
}

/// `n` keyframes, ids from 1, every `spacing` metres along a lawnmower
/// over the square `[x0, x0 + side]²`, lanes as far apart as fit.
fn lawnmower(n: usize, x0: f64, side: f64, spacing: f64, view_score: f64) -> Vec<proto::Keyframe> {
    let per_lane = ((side / spacing).floor() as usize).max(1) + 1;
    let lanes = n.div_ceil(per_lane).max(2);
    let lane_gap = side / (lanes - 1) as f64;
    (0..n)
        .map(|k| {
            let (lane, step) = (k / per_lane, k % per_lane);
            let along = if lane % 2 == 0 { step as f64 * spacing } else { side - step as f64 * spacing };
            let yaw = if lane % 2 == 0 { 0.0 } else { std::f64::consts::PI };
            keyframe(k as u64 + 1, x0 + along, x0 + lane as f64 * lane_gap, yaw, view_score)
        })
        .collect()
}

/// The shapes' random numbers: seeded, so every run builds the same shapes.
type Rng = rand_chacha::ChaCha8Rng;

fn scaled(full: f64, s: f64, least: f64) -> usize {
    (full * s).round().max(least) as usize
}

// ---------------------------------------------------------------------------
// The shapes.

/// Dense lattice: `1000√s × 200√s` planar keyframes on a 1 cm lattice
/// (200,000 over 10 m × 2 m at s = 1), visited row by row (serpentine) and
/// chained by odometry, view score 0.8, default parameters (every 5th
/// keyframe a seed, 1 m clusters), on an 11 m × 3 m free map.
pub fn dense_lattice(s: f64) -> proto::ComputeTargetRequest {
    let (nx, ny) = (scaled(1000.0, s.sqrt(), 2.0), scaled(200.0, s.sqrt(), 2.0));
    let mut kfs = Vec::with_capacity(nx * ny);
    for j in 0..ny {
        for i in 0..nx {
            let i = if j % 2 == 0 { i } else { nx - 1 - i };
            kfs.push(keyframe(kfs.len() as u64 + 1, 0.5 + 0.01 * i as f64, 0.5 + 0.01 * j as f64, 0.0, 0.8));
        }
    }
    request(chain(kfs), free_map(11.0, 3.0), vec![], None, None)
}

/// Patrol corridor: a robot going back and forth along one 30 m corridor,
/// a keyframe every 0.3 m (101 places), `100,000 s` keyframes chained by
/// odometry, view score 0.8, default parameters, on a 32 m × 2 m free map.
pub fn patrol_corridor(s: f64) -> proto::ComputeTargetRequest {
    let n = scaled(100_000.0, s, 2.0);
    let kfs = (0..n)
        .map(|k| {
            let (pass, step) = (k / 100, k % 100);
            let (place, yaw) = if pass % 2 == 0 { (step, 0.0) } else { (100 - step, std::f64::consts::PI) };
            keyframe(k as u64 + 1, 1.0 + 0.3 * place as f64, 1.0, yaw, 0.8)
        })
        .collect();
    request(chain(kfs), free_map(32.0, 2.0), vec![], None, None)
}

/// Keyframes of the lighthouse shapes.
fn lighthouse_graph(s: f64) -> (proto::PoseGraph, usize) {
    let n = scaled(20_000.0, s, 100.0);
    (chain(lawnmower(n, 1.0, 10.0, 0.05, 0.0)), n)
}

/// `count` lighthouses, each naming `per` distinct keyframes of `1..=n`.
fn lighthouses(count: usize, per: usize, n: usize) -> Vec<proto::Lighthouse> {
    (0..count)
        .map(|l| proto::Lighthouse {
            id: l as u64 + 1,
            keyframe_ids: (0..per).map(|j| ((l * 7 + j * (n / per).max(1)) % n) as u64 + 1).collect(),
        })
        .collect()
}

/// Lighthouse-heavy: as many lighthouses × keyframe ids as the default
/// limits allow, `10,000 s` lighthouses of `1,000 s` ids each (10⁷ ids,
/// about 30 MB, at s = 1), over `20,000 s` keyframes on a lawnmower in a
/// 10 m square (view score 0: no cluster seeds), 12 m × 12 m free map.
pub fn lighthouse_heavy(s: f64) -> proto::ComputeTargetRequest {
    let (graph, n) = lighthouse_graph(s);
    let lh = lighthouses(scaled(10_000.0, s, 2.0), scaled(1_000.0, s, 2.0).min(n), n);
    request(graph, free_map(12.0, 12.0), lh, None, None)
}

/// Excluded everywhere: [`lighthouse_heavy`] with the protocol's most
/// excluded areas (1,024), 0.1 m discs on a 32 × 32 grid beside the
/// lawnmower's 10 m square (x from 20 m): no candidate lies in one, so
/// every candidate is tested against every area (the check's worst case)
/// and the search runs as for lighthouse-heavy.
pub fn excluded_everywhere(s: f64) -> proto::ComputeTargetRequest {
    let mut r = lighthouse_heavy(s);
    let n = proto::limits::MAX_EXCLUDED_AREAS;
    let side = (n as f64).sqrt() as usize;
    r.excluded = (0..n)
        .map(|k| {
            let (i, j) = ((k % side) as f64, (k / side) as f64);
            let at = |v: f64| 10.0 * (v + 0.5) / side as f64;
            proto::ExcludedArea { center: Some(proto::Point2D { x: 20.0 + at(i), y: 1.0 + at(j) }), radius: 0.1 }
        })
        .collect();
    r
}

/// Lighthouse over the limit: [`lighthouse_heavy`] whose last lighthouse
/// names `max_lighthouse_keyframes + 1` ids (1,001 with the defaults).
pub fn lighthouse_over_limit(s: f64) -> proto::ComputeTargetRequest {
    let mut r = lighthouse_heavy(s);
    let n = r.graph.as_ref().unwrap().keyframes.len();
    let over = alc::api::Limits::default().max_lighthouse_keyframes + 1;
    r.lighthouses.last_mut().unwrap().keyframe_ids = (0..over).map(|j| (j % n) as u64 + 1).collect();
    r
}

/// The square map side of the large-map shapes: `4096√s` cells, at most
/// the default cell limit (4096²).
fn big_side(s: f64) -> u32 {
    scaled(4096.0, s.sqrt(), 64.0).min(4096) as u32
}

/// All-wall snapping: a `4096√s`-cell square map (4096² at s = 1, 5 cm
/// cells) whose every cell is a wall (`free_cells = 0`) or all but a 3 × 3
/// patch at the robot, `snap_radius` 1e9 m, 256 lighthouses of one
/// keyframe each spread over the map on a 16 × 16 lattice (chained by
/// odometry; view score 0, so no cluster seeds): 256 candidates to snap.
fn all_wall(s: f64, free_patch: bool) -> proto::ComputeTargetRequest {
    let side = big_side(s);
    let extent = side as f64 * RESOLUTION;
    let mut kfs = Vec::with_capacity(256);
    for j in 0..16 {
        for i in 0..16 {
            let i = if j % 2 == 0 { i } else { 15 - i };
            let (x, y) = ((i as f64 + 0.5) * extent / 16.0, (j as f64 + 0.5) * extent / 16.0);
            kfs.push(keyframe(kfs.len() as u64 + 1, x, y, 0.0, 0.0));
        }
    }
    let mut data = vec![100u8; side as usize * side as usize];
    if free_patch {
        let Some(proto::keyframe::Pose::Planar(p)) = kfs.last().unwrap().pose else { unreachable!() };
        let (ci, cj) = ((p.x / RESOLUTION) as usize, (p.y / RESOLUTION) as usize);
        for j in cj - 1..=cj + 1 {
            for i in ci - 1..=ci + 1 {
                data[j * side as usize + i] = 0;
            }
        }
    }
    let lh = (1..=256).map(|k| proto::Lighthouse { id: k, keyframe_ids: vec![k] }).collect();
    let map = proto::OccupancyGrid { resolution: RESOLUTION, origin: Some(proto::Pose2D::default()), width: side, height: side, data };
    // No inflation: the 3 × 3 patch must stay free for the robot, so that
    // the search starts and every candidate has to snap across the map.
    let traversability = proto::Traversability { snap_radius: Some(1e9), robot_radius: Some(0.0), ..Default::default() };
    // Exhaustive search anchors every candidate: each one snaps.
    let parameters = proto::PlannerParameters { strategy: proto::SelectionStrategy::Exhaustive.into(), ..Default::default() };
    request(chain(kfs), map, lh, Some(traversability), Some(parameters))
}

/// `all_wall` with no free cell at all.
pub fn all_wall_snapping(s: f64) -> proto::ComputeTargetRequest {
    all_wall(s, false)
}

/// `all_wall` with a 3 × 3 free patch at the robot: every candidate
/// snaps across the whole map to it.
pub fn all_wall_snapping_to_robot(s: f64) -> proto::ComputeTargetRequest {
    all_wall(s, true)
}

/// A perfect maze (randomized depth-first carving) on a `side × side` grid
/// (odd side): corridors one cell wide at odd coordinates, walls between.
fn maze(side: u32, rng: &mut Rng) -> Vec<u8> {
    let side = side as usize;
    let nodes = (side - 1) / 2;
    let mut data = vec![100u8; side * side];
    let mut seen = vec![false; nodes * nodes];
    let cell = |i: usize, j: usize| (2 * j + 1) * side + 2 * i + 1;
    let mut stack = vec![(0usize, 0usize)];
    seen[0] = true;
    data[cell(0, 0)] = 0;
    while let Some(&(i, j)) = stack.last() {
        let mut options = [(0usize, 0usize); 4];
        let mut count = 0;
        for (di, dj) in [(1i64, 0i64), (-1, 0), (0, 1), (0, -1)] {
            let (ni, nj) = (i as i64 + di, j as i64 + dj);
            if ni >= 0 && nj >= 0 && (ni as usize) < nodes && (nj as usize) < nodes && !seen[nj as usize * nodes + ni as usize] {
                options[count] = (ni as usize, nj as usize);
                count += 1;
            }
        }
        if count == 0 {
            stack.pop();
            continue;
        }
        let (ni, nj) = options[rng.random_range(0..count)];
        seen[nj * nodes + ni] = true;
        data[cell(ni, nj)] = 0;
        // The wall cell between the two nodes.
        data[(j + nj + 1) * side + (i + ni + 1)] = 0;
        stack.push((ni, nj));
    }
    data
}

/// Maze with exhaustive search: a square perfect maze of `4096√s` cells
/// rounded down to odd (4095² at s = 1, 5 cm cells, corridors one cell wide, `robot_radius` 0),
/// `2,000 s` keyframes at random corridor cells chained by odometry in
/// random order, `1,000 s` lighthouses of one keyframe each (view score 0:
/// no seeds), `strategy` EXHAUSTIVE: an A* through the maze per candidate.
pub fn maze_exhaustive(s: f64) -> proto::ComputeTargetRequest {
    let side = (big_side(s) - 1) | 1;
    let mut rng = <Rng as rand::SeedableRng>::seed_from_u64(0x9e37_79b9_7f4a_7c15);
    let data = maze(side, &mut rng);
    let nodes = (side as usize - 1) / 2;
    let n = scaled(2_000.0, s, 20.0);
    let kfs = (0..n)
        .map(|k| {
            let (i, j) = (rng.random_range(0..nodes), rng.random_range(0..nodes));
            let (x, y) = ((2 * i + 1) as f64 + 0.5, (2 * j + 1) as f64 + 0.5);
            keyframe(k as u64 + 1, x * RESOLUTION, y * RESOLUTION, 0.0, 0.0)
        })
        .collect();
    let lh = (0..scaled(1_000.0, s, 10.0).min(n))
        .map(|l| proto::Lighthouse { id: l as u64 + 1, keyframe_ids: vec![(l * n / scaled(1_000.0, s, 10.0).min(n)) as u64 + 1] })
        .collect();
    let map = proto::OccupancyGrid { resolution: RESOLUTION, origin: Some(proto::Pose2D::default()), width: side, height: side, data };
    let traversability = proto::Traversability { robot_radius: Some(0.0), ..Default::default() };
    let parameters = proto::PlannerParameters { strategy: proto::SelectionStrategy::Exhaustive.into(), ..Default::default() };
    request(chain(kfs), map, lh, Some(traversability), Some(parameters))
}

/// `edges` edges on ten keyframes (ids 0..=9, 1 m apart on a line): the
/// odometry chain, then loop closures from keyframe 0 to keyframes 1..=9
/// in turn (id 0 is not encoded, so each edge costs 6 bytes).
fn many_edges_on_ten(edges: usize) -> proto::ComputeTargetRequest {
    let kfs: Vec<_> = (0..10u64).map(|k| keyframe(k, 1.0 + k as f64, 1.0, 0.0, 0.8)).collect();
    let mut graph = chain(kfs);
    let closures = edges.saturating_sub(graph.edges.len());
    graph.edges.extend((0..closures).map(|k| edge(0, 1 + (k % 9) as u64, proto::EdgeKind::LoopClosure)));
    request(graph, free_map(12.0, 2.0), vec![], None, None)
}

/// The server's edge limit at scale `s` (the default, 1,000,000, at s = 1).
pub fn edge_limit(s: f64) -> usize {
    scaled(alc::api::Limits::default().max_edges as f64, s, 100.0)
}

/// Many edges: exactly the edge limit (1,000,000 at s = 1) on ten
/// keyframes.
pub fn many_edges(s: f64) -> proto::ComputeTargetRequest {
    many_edges_on_ten(edge_limit(s))
}

/// Too many edges: 8.39 × the edge limit (8,390,000 at s = 1, 50 MB, under
/// the 64 MiB message limit) on ten keyframes: refused before any work.
pub fn too_many_edges(s: f64) -> proto::ComputeTargetRequest {
    many_edges_on_ten(edge_limit(s) * 839 / 100)
}

/// Huge clusters: `3,000 s` keyframes 0.1 m apart on a lawnmower in a 7 m
/// square (all within 10 m of each other), view score 0.8,
/// `downsample_stride` 1, `cluster_radius` 10: every keyframe a seed whose
/// cluster holds every keyframe (9 × 10⁶ members at s = 1); 9 m × 9 m free
/// map.
pub fn huge_clusters(s: f64) -> proto::ComputeTargetRequest {
    let n = scaled(3_000.0, s, 20.0);
    let parameters = proto::PlannerParameters { downsample_stride: Some(1), cluster_radius: Some(10.0), ..Default::default() };
    request(chain(lawnmower(n, 1.0, 7.0, 0.1, 0.8)), free_map(9.0, 9.0), vec![], None, Some(parameters))
}

/// Neighbor D-optimality on a large graph: `100,000 s` keyframes 0.2 m
/// apart on a lawnmower in a 40 m square (lanes 8 cm apart at s = 1), view
/// score 0.8, every odometry edge with an information matrix, and a loop
/// closure (with one too) from every 10th keyframe to the keyframe beside
/// it in the previous lane; `metric` NEIGHBOR_D_OPT, default parameters,
/// on a 42 m × 42 m free map.
pub fn neighbor_d_opt(s: f64) -> proto::ComputeTargetRequest {
    let n = scaled(100_000.0, s, 200.0);
    let side = 40.0;
    let kfs = lawnmower(n, 1.0, side, 0.2, 0.8);
    let per_lane = (side / 0.2).floor() as usize + 1;
    let mut graph = chain(kfs);
    let information = vec![400.0, 0.0, 0.0, 400.0, 0.0, 2500.0];
    for e in &mut graph.edges {
        e.information.clone_from(&information);
    }
    for k in (per_lane..n).step_by(10) {
        let (lane, step) = (k / per_lane, k % per_lane);
        let beside = (lane - 1) * per_lane + (per_lane - 1 - step);
        let mut e = edge(beside as u64 + 1, k as u64 + 1, proto::EdgeKind::LoopClosure);
        e.information.clone_from(&information);
        graph.edges.push(e);
    }
    let parameters = proto::PlannerParameters { metric: proto::UncertaintyMetric::NeighborDOpt.into(), ..Default::default() };
    request(graph, free_map(42.0, 42.0), vec![], None, Some(parameters))
}

/// A shape: its builder, the client deadline (1 s; 10 s for the refusals,
/// whose point is the refusal, so that sending tens of MB cannot run into
/// the deadline first), the codes it may end with, and extra server flags
/// at scale `s`.
#[derive(Clone, Copy, Debug)]
pub struct Shape {
    /// Its name in the bench's table.
    pub name: &'static str,
    /// The request at scale `s`.
    pub build: fn(f64) -> proto::ComputeTargetRequest,
    /// The client's deadline.
    pub deadline: Duration,
    /// The codes the server may answer with.
    pub expected: &'static [Code],
    /// The server's flags at scale `s`.
    pub server_args: fn(f64) -> Vec<String>,
}

fn no_args(_: f64) -> Vec<String> {
    vec![]
}

fn edge_args(s: f64) -> Vec<String> {
    vec!["--max-edges".into(), edge_limit(s).to_string()]
}

const SEARCH: &[Code] = &[Code::Ok, Code::DeadlineExceeded];
const REFUSED: &[Code] = &[Code::ResourceExhausted];
const BUILD: &[Code] = &[Code::Ok, Code::ResourceExhausted, Code::DeadlineExceeded];

/// Every shape, in the order the bench runs them.
pub fn shapes() -> Vec<Shape> {
    let shape = |name, build, expected: &'static [Code], server_args| {
        let seconds = if expected == REFUSED { 10 } else { 1 };
        Shape { name, build, deadline: Duration::from_secs(seconds), expected, server_args }
    };
    vec![
        shape("dense lattice", dense_lattice as fn(f64) -> _, BUILD, no_args as fn(f64) -> _),
        shape("patrol corridor", patrol_corridor, BUILD, no_args),
        shape("lighthouse-heavy", lighthouse_heavy, BUILD, no_args),
        shape("lighthouse over limit", lighthouse_over_limit, REFUSED, no_args),
        shape("excluded everywhere", excluded_everywhere, BUILD, no_args),
        shape("all-wall snapping", all_wall_snapping, &[Code::Ok], no_args),
        shape("all-wall, free robot", all_wall_snapping_to_robot, SEARCH, no_args),
        shape("maze exhaustive", maze_exhaustive, SEARCH, no_args),
        shape("many edges", many_edges, SEARCH, edge_args),
        shape("too many edges", too_many_edges, REFUSED, edge_args),
        shape("huge clusters", huge_clusters, BUILD, no_args),
        shape("neighbor D-opt", neighbor_d_opt, BUILD, no_args),
    ]
}

// ---------------------------------------------------------------------------
// The runner.

/// The `alc-server` binary Cargo built beside the running test or bench
/// binary (`target/<profile>/deps/<binary>` → `target/<profile>/alc-server`;
/// Cargo builds a package's binaries before its integration tests and
/// benches).
pub fn server_binary() -> std::path::PathBuf {
    let exe = std::env::current_exe().expect("the test binary's path");
    let profile_dir = exe.ancestors().nth(2).expect("target/<profile>/deps/<binary>");
    let bin = profile_dir.join(format!("alc-server{}", std::env::consts::EXE_SUFFIX));
    assert!(bin.exists(), "{} is missing: run the tests of the `alc` package, which build it", bin.display());
    bin
}

/// A running `alc-server` binary, killed when dropped.
#[derive(Debug)]
pub struct Server {
    /// The process.
    pub child: Child,
    /// Its gRPC address, `host:port`.
    pub addr: String,
    /// Its metrics address, `host:port`.
    pub metrics: String,
    /// The last lines it logged.
    pub log: Arc<Mutex<Vec<String>>>,
}

impl Server {
    /// Starts the binary on free ports (`--max-jobs 2` unless `args` say
    /// otherwise), under `prlimit --as=<as_limit>` when given.
    pub fn start(args: &[String], as_limit: Option<u64>) -> Self {
        // `ALC_SERVER_BIN` runs another build of the server against the
        // same shapes (an earlier version, another allocator).
        let bin = std::env::var("ALC_SERVER_BIN").map_or_else(|_| server_binary(), std::path::PathBuf::from);
        let mut command = match as_limit {
            Some(limit) => {
                let mut c = Command::new("prlimit");
                c.arg(format!("--as={limit}")).arg("--").arg(&bin);
                c
            }
            None => Command::new(bin),
        };
        let mut all: Vec<String> = ["--listen", "127.0.0.1:0", "--metrics-listen", "127.0.0.1:0"].map(String::from).to_vec();
        if !args.iter().any(|a| a == "--max-jobs") {
            all.extend(["--max-jobs".into(), "2".into()]);
        }
        all.extend(args.iter().cloned());
        let mut child = command
            .args(&all)
            .env("ALC_LOG", "info")
            .env("NO_COLOR", "1")
            .stderr(Stdio::piped())
            .stdout(Stdio::null())
            .spawn()
            .expect("spawn alc-server (needs prlimit from util-linux)");
        let stderr = child.stderr.take().unwrap();
        let log = Arc::new(Mutex::new(Vec::new()));
        let (tx, rx) = std::sync::mpsc::channel();
        let keep = log.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                let _ = tx.send(line.clone());
                let mut l = keep.lock().unwrap();
                if l.len() >= 40 {
                    l.remove(0);
                }
                l.push(line);
            }
        });
        let (mut addr, mut metrics) = (None, None);
        while addr.is_none() || metrics.is_none() {
            let Ok(line) = rx.recv_timeout(Duration::from_secs(30)) else {
                let _ = child.kill();
                let _ = child.wait();
                panic!("alc-server did not log its addresses within 30 s: {:?}", log.lock().unwrap());
            };
            if let Some((_, a)) = line.split_once("listening on ") {
                addr = Some(a.trim().to_string());
            }
            if let Some((_, a)) = line.split_once("metrics on http://") {
                metrics = Some(a.trim().trim_end_matches("/metrics").to_string());
            }
        }
        std::thread::spawn(move || while rx.recv().is_ok() {});
        Self { child, addr: addr.unwrap(), metrics: metrics.unwrap(), log }
    }

    /// The server's process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// A client with no message limit of its own (the server's applies).
    pub async fn client(&self) -> ActiveLoopClosureClient<tonic::transport::Channel> {
        let channel = tonic::transport::Channel::from_shared(format!("http://{}", self.addr)).unwrap().connect().await.expect("connect");
        ActiveLoopClosureClient::new(channel).max_encoding_message_size(usize::MAX).max_decoding_message_size(usize::MAX)
    }

    /// Whether the process still runs and its health service says SERVING.
    pub async fn healthy(&mut self) -> bool {
        use tonic_health::pb::{HealthCheckRequest, health_check_response::ServingStatus, health_client::HealthClient};
        if self.child.try_wait().ok().flatten().is_some() {
            return false;
        }
        let check = async {
            let channel = tonic::transport::Channel::from_shared(format!("http://{}", self.addr)).ok()?.connect().await.ok()?;
            let r = HealthClient::new(channel).check(HealthCheckRequest { service: alc::server::SERVICE_NAME.into() }).await.ok()?;
            Some(r.into_inner().status == ServingStatus::Serving as i32)
        };
        tokio::time::timeout(Duration::from_secs(5), check).await.ok().flatten().unwrap_or(false)
    }

    /// `VmHWM`, `VmRSS` and `VmPeak` (address space) of the process, bytes.
    pub fn memory(&self) -> (u64, u64, u64) {
        let status = std::fs::read_to_string(format!("/proc/{}/status", self.pid())).unwrap_or_default();
        let field = |name: &str| {
            status
                .lines()
                .find_map(|l| l.strip_prefix(name))
                .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
                .map_or(0, |kib| kib * 1024)
        };
        (field("VmHWM:"), field("VmRSS:"), field("VmPeak:"))
    }

    /// Kills the process; how it had exited if it died before.
    pub fn stop(mut self) -> Option<std::process::ExitStatus> {
        let died = self.child.try_wait().ok().flatten();
        let _ = self.child.kill();
        let _ = self.child.wait();
        died
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// `alc_jobs_running` from a metrics endpoint, by a plain HTTP/1.1 GET.
pub fn jobs_running(metrics_addr: &str) -> Option<i64> {
    metric(metrics_addr, "alc_jobs_running ").map(|v| v as i64)
}

/// The value of the metric line starting with `prefix` (name and labels,
/// then a space), by a plain HTTP/1.1 GET.
pub fn metric(metrics_addr: &str, prefix: &str) -> Option<f64> {
    let mut stream = std::net::TcpStream::connect(metrics_addr).ok()?;
    stream.set_read_timeout(Some(Duration::from_secs(2))).ok()?;
    write!(stream, "GET /metrics HTTP/1.1\r\nHost: {metrics_addr}\r\nConnection: close\r\n\r\n").ok()?;
    let mut body = String::new();
    stream.read_to_string(&mut body).ok()?;
    body.lines().find_map(|l| l.strip_prefix(prefix)).and_then(|v| v.trim().parse().ok())
}

/// Polls `alc_jobs_running` every `every` on a thread until stopped,
/// keeping every reading with the time it was read.
#[derive(Debug)]
pub struct JobsPoller {
    stop: Arc<AtomicBool>,
    samples: Arc<Mutex<Vec<(Instant, i64)>>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl JobsPoller {
    /// Starts polling `metrics_addr` every `every`.
    pub fn start(metrics_addr: &str, every: Duration) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let samples = Arc::new(Mutex::new(Vec::new()));
        let (addr, s, st) = (metrics_addr.to_string(), samples.clone(), stop.clone());
        let thread = std::thread::spawn(move || {
            while !st.load(Ordering::Relaxed) {
                if let Some(v) = jobs_running(&addr) {
                    s.lock().unwrap().push((Instant::now(), v));
                }
                std::thread::sleep(every);
            }
        });
        Self { stop, samples, thread: Some(thread) }
    }

    /// The largest reading so far.
    pub fn max(&self) -> i64 {
        self.samples.lock().unwrap().iter().map(|&(_, v)| v).max().unwrap_or(0)
    }

    /// Waits (up to `wait`) for a reading of 0 taken at or after `from`;
    /// its time after `from`.
    pub fn zero_after(&self, from: Instant, wait: Duration) -> Option<Duration> {
        let give_up = Instant::now() + wait;
        loop {
            let found = self.samples.lock().unwrap().iter().find(|&&(t, v)| t >= from && v == 0).map(|&(t, _)| t - from);
            if found.is_some() || Instant::now() > give_up {
                return found;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    /// Stops polling; every reading.
    pub fn finish(mut self) -> Vec<(Instant, i64)> {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        std::mem::take(&mut *self.samples.lock().unwrap())
    }
}

/// What one shape did to a fresh server.
#[derive(Debug)]
pub struct Measurement {
    /// The shape's name.
    pub shape: &'static str,
    /// Bytes of the request as sent.
    pub request_bytes: usize,
    /// The address-space limit the server ran under.
    pub as_limit: u64,
    /// The status code answered.
    pub code: Code,
    /// The status message (empty for OK).
    pub message: String,
    /// Client-observed time of the call.
    pub elapsed: Duration,
    /// From the deadline (for DEADLINE_EXCEEDED) or the answer until
    /// `alc_jobs_running` read 0; `None` if it did not within 30 s.
    pub jobs_free_after: Option<Duration>,
    /// The largest `alc_jobs_running` seen.
    pub max_jobs: i64,
    /// `VmHWM` of the server just before it was stopped, bytes.
    pub peak_rss: u64,
    /// `VmRSS` of the server after the call, bytes.
    pub rss_after: u64,
    /// `VmPeak` of the server (its largest address space), bytes.
    pub vm_peak: u64,
    /// Whether the server still ran and answered its health check after.
    pub alive: bool,
    /// When it died: its exit status and last log lines.
    pub death: Option<String>,
}

impl Measurement {
    /// Peak RSS per request byte.
    pub fn rss_ratio(&self) -> f64 {
        self.peak_rss as f64 / self.request_bytes as f64
    }

    /// The floors the issue sets, as the violations found.
    pub fn violations(&self, expected: &[Code]) -> Vec<String> {
        let mut v = Vec::new();
        let name = self.shape;
        if !self.alive {
            // Nothing else of a dead server is worth checking.
            v.push(format!("{name}: the server died: {}", self.death.as_deref().unwrap_or("no health answer")));
            return v;
        }
        if !expected.contains(&self.code) {
            v.push(format!("{name}: status {:?} ({}), expected one of {expected:?}", self.code, self.message));
        }
        let floor = AS_PER_REQUEST_BYTE * self.request_bytes as u64 + RSS_BASE;
        if self.peak_rss > floor {
            v.push(format!("{name}: peak RSS {} MiB > 30 × {} B + {} MiB = {} MiB", mib(self.peak_rss), self.request_bytes, mib(RSS_BASE), mib(floor)));
        }
        match self.jobs_free_after {
            Some(t) if t <= JOBS_FREE_WITHIN => {}
            Some(t) => v.push(format!("{name}: jobs back to 0 only {} ms after the deadline/answer (floor {} ms)", t.as_millis(), JOBS_FREE_WITHIN.as_millis())),
            None => v.push(format!("{name}: alc_jobs_running never read 0 within 30 s after the deadline/answer")),
        }
        v
    }
}

/// `bytes` in MiB, for tables.
pub fn mib(bytes: u64) -> String {
    format!("{:.1}", bytes as f64 / (1 << 20) as f64)
}

/// Runs `shape` at scale `s` against a fresh server under
/// `prlimit --as=as_limit(request bytes)` and stops the server after.
pub async fn run(shape: &Shape, s: f64) -> Measurement {
    run_limited(shape, s, true).await
}

/// [`run`], or with no address-space limit (`limited` false: `as_limit`
/// of the measurement is then 0), to see what a shape costs unbounded.
pub async fn run_limited(shape: &Shape, s: f64, limited: bool) -> Measurement {
    let request = (shape.build)(s);
    let request_bytes = request.encoded_len();
    let limit = if limited { as_limit(request_bytes) } else { 0 };
    let mut server = Server::start(&(shape.server_args)(s), limited.then_some(limit));
    let mut client = server.client().await;
    let poller = JobsPoller::start(&server.metrics, Duration::from_millis(5));
    let mut call = tonic::Request::new(request);
    call.set_timeout(shape.deadline);
    let started = Instant::now();
    let result = client.compute_target(call).await;
    let answered = Instant::now();
    drop(client);
    let (code, message) = match &result {
        Ok(_) => (Code::Ok, String::new()),
        // The client enforces the deadline too, and its timer may fire
        // before the server's DEADLINE_EXCEEDED arrives.
        Err(status) if status.code() == Code::Cancelled && answered - started >= shape.deadline => {
            (Code::DeadlineExceeded, format!("at the client: {}", status.message()))
        }
        Err(status) => (status.code(), status.message().to_string()),
    };
    drop(result);
    let from = if code == Code::DeadlineExceeded { started + shape.deadline } else { answered };
    let jobs_free_after = poller.zero_after(from, Duration::from_secs(30));
    let max_jobs = poller.max();
    poller.finish();
    let alive = server.healthy().await;
    let (peak_rss, rss_after, vm_peak) = server.memory();
    let log = server.log.clone();
    // The log lines after start-up: the abort message and the first frames.
    let death = server.stop().map(|status| {
        let log = log.lock().unwrap();
        let last: Vec<&str> = log.iter().filter(|l| !l.contains(" INFO ")).take(8).map(|l| l.trim()).collect();
        format!("{status}; it logged: {}", last.join(" / "))
    });
    Measurement {
        shape: shape.name,
        request_bytes,
        as_limit: limit,
        code,
        message,
        elapsed: answered - started,
        jobs_free_after,
        max_jobs,
        peak_rss,
        rss_after,
        vm_peak,
        alive: alive && death.is_none(),
        death,
    }
}

/// The measurements as a markdown table.
pub fn table(ms: &[Measurement]) -> String {
    let mut out = String::from(
        "| shape | request bytes | status | time | past deadline | peak RSS | peak RSS ÷ request | RSS after | VmPeak | prlimit --as |\n\
         | --- | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |\n",
    );
    for m in ms {
        let status = if m.message.is_empty() { format!("{:?}", m.code) } else { format!("{:?}: {}", m.code, m.message.chars().take(90).collect::<String>().replace('|', "\\|")) };
        let free = m.jobs_free_after.map_or("never".into(), |t| format!("{} ms", t.as_millis()));
        out += &format!(
            "| {} | {} | {} | {} ms | {} | {} MiB | {:.1} | {} MiB | {} MiB | {} MiB |\n",
            m.shape,
            m.request_bytes,
            status,
            m.elapsed.as_millis(),
            free,
            mib(m.peak_rss),
            m.rss_ratio(),
            mib(m.rss_after),
            mib(m.vm_peak),
            mib(m.as_limit)
        );
    }
    out
}
