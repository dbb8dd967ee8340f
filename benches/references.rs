//! What a call by reference saves on the server, in process (no transport):
//! `ShouldTrigger` with `NEIGHBOR_D_OPT`, robot at the last keyframe, on two
//! graphs: `data/graphs/sphere2500.g2o` (3D, 2,500 keyframes, 4,949 edges
//! with information) over an all-free map, and a 10,000-keyframe
//! exploration of `data/maps/warehouse.yaml` (2D, [`Exploration`], cut at
//! its last keyframe with a loop closure) over that map. The ways to send
//! the same state:
//!
//! * full, to a server that has not seen the state;
//! * +1 keyframe: an update of the state without the last keyframe (which
//!   the server holds, with its factorization) adding that keyframe with
//!   its odometry edge only, or with its odometry and its loop closure to
//!   the previous ring: a new state whose factorization extends the
//!   base's (answers within the tolerance of an extension);
//! * full, to a server that holds the state (it is recognized by its
//!   digest, with the linearization and factorization a call kept);
//! * reference: the held state by digest;
//! * 800 keyframes moved by 1 mm along x (what a SLAM's re-optimization sends, no
//!   new edge): a new state whose `Λ` keeps its pattern, so the base's
//!   symbolic analysis of the Cholesky factorization is reused with the
//!   factors of the edges that did not move (its answer is checked against
//!   a fresh server's answer to the moved state in full).
//!
//! **ISAM2 column.** For the two +1 keyframe rows, the bench also runs
//! `scripts/gtsam_isam2.py` on the same graph (written as g2o): GTSAM's
//! ISAM2 holding the base, timed over one `update` adding the keyframe and
//! its edges and `marginalCovariance` of it, with relinearization off and
//! with GTSAM's defaults (see the script). It uses `ALC_PYTHON`, else
//! `target/gtsam-venv/bin/python` (which `scripts/bench-marginals.sh`
//! makes), else `python3`; without gtsam the column says why it is empty.
//! `ALC_BENCH_SKIP_GTSAM=1` skips it. `ALC_BENCH_CASE=sphere` (or
//! `warehouse`) runs one graph, `ALC_BENCH_ROWS=1,2` some rows (for a
//! profile).
//!
//! The `exact Σ` column is the call's `exact_marginals` out of its
//! `candidate_count` (the candidates whose exact `Σ_-` it recovered).
//! Each is timed as the median of N calls (`ALC_BENCH_RUNS`, default 21)
//! of the service's handler, from the decoded request to the response;
//! the responses must agree (the bench panics otherwise). Nothing is
//! asserted about time.
//!
//! ```sh
//! cargo bench --bench references
//! ```

use alc::api::AlcService;
use alc_scenarios::exploration::{Exploration, ExplorationConfig};
use alc::proto::{self, active_loop_closure_server::ActiveLoopClosure};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

fn python() -> PathBuf {
    if let Some(p) = std::env::var_os("ALC_PYTHON") {
        return p.into();
    }
    let venv = Path::new(env!("CARGO_MANIFEST_DIR")).join("target/gtsam-venv/bin/python");
    if venv.exists() { venv } else { "python3".into() }
}

/// ISAM2's times for the graph `graph` (robot at `last`, odometry from
/// `from`): `key → seconds` as the script prints them, or why not.
fn isam2(graph: &proto::PoseGraph, last: u64, from: u64) -> Result<std::collections::HashMap<String, String>, String> {
    if std::env::var_os("ALC_BENCH_SKIP_GTSAM").is_some() {
        return Err("skipped (ALC_BENCH_SKIP_GTSAM)".into());
    }
    let text = alc_formats::write_g2o(graph).map_err(|e| format!("g2o: {e}"))?;
    let path = std::env::temp_dir().join(format!("alc-references-{}-{last}.g2o", std::process::id()));
    std::fs::write(&path, text).map_err(|e| format!("cannot write {}: {e}", path.display()))?;
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/gtsam_isam2.py");
    let py = python();
    let out = Command::new(&py)
        .arg(&script)
        .arg(&path)
        .args(["--last", &last.to_string(), "--odometry-from", &from.to_string(), "--repeats", "5"])
        .output();
    let _ = std::fs::remove_file(&path);
    let out = out.map_err(|e| format!("cannot run {}: {e}", py.display()))?;
    if !out.status.success() {
        return Err(format!("{} failed: {}", script.display(), String::from_utf8_lossy(&out.stderr).trim()));
    }
    Ok(String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| l.split_once(' '))
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect())
}

fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(f64::total_cmp);
    xs[xs.len() / 2]
}

/// The answer with its wall times zeroed and, against `expected`, its
/// `ΔU` and rewards taken where they agree within the tolerance an
/// extended factorization keeps (every other field must be equal).
fn agreeing(expected: &proto::ShouldTriggerResponse, got: proto::ShouldTriggerResponse) -> proto::ShouldTriggerResponse {
    alc_test_support::tolerance::trigger_within(expected, untimed(got), alc_test_support::tolerance::EXTENDED_FACTORIZATION)
}

fn untimed(mut r: proto::ShouldTriggerResponse) -> proto::ShouldTriggerResponse {
    if let Some(s) = r.plan.as_mut().and_then(|p| p.statistics.as_mut()) {
        s.compute_seconds = 0.0;
        s.search_seconds = 0.0;
    }
    r
}

/// One graph's rows: `full` is the state with the robot at its last
/// keyframe `last`, whose edges come last in `full`'s edge list.
struct Case {
    name: String,
    full: proto::ShouldTriggerRequest,
    last: u64,
}

/// `request` with its edges touching `last` moved to the end.
fn edges_of_last_at_the_end(mut request: proto::ShouldTriggerRequest, last: u64) -> proto::ShouldTriggerRequest {
    let graph = request.graph.as_mut().unwrap();
    let (mut edges, touching): (Vec<_>, Vec<_>) = graph.edges.drain(..).partition(|e| e.from_id != last && e.to_id != last);
    edges.extend(touching);
    graph.edges = edges;
    graph.robot_keyframe_id = Some(last);
    request
}

fn sphere(root: &std::path::Path, parameters: Option<proto::PlannerParameters>) -> Case {
    let file = alc_formats::read_graph(&root.join("data/graphs/sphere2500.g2o")).expect("sphere2500");
    let last = file.vertices.iter().map(|v| v.id).max().expect("vertices");
    let graph = file.to_proto_graph(last, |_| 0.5);
    let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
    for k in &graph.keyframes {
        if let Some(proto::keyframe::Pose::Spatial(p)) = &k.pose {
            let t = p.position.as_ref().unwrap();
            (x0, y0, x1, y1) = (x0.min(t.x), y0.min(t.y), x1.max(t.x), y1.max(t.y));
        }
    }
    let resolution = 0.25;
    let (w, h) = (((x1 - x0) / resolution) as u32 + 20, ((y1 - y0) / resolution) as u32 + 20);
    let map = proto::OccupancyGrid {
        resolution,
        origin: Some(proto::Pose2D { x: x0 - 10.0 * resolution, y: y0 - 10.0 * resolution, yaw: 0.0 }),
        width: w,
        height: h,
        data: vec![0; (w * h) as usize],
    };
    let full = proto::ShouldTriggerRequest { graph: Some(graph), map: Some(map), parameters, seconds_since_last_loop_closure: 60.0, ..Default::default() };
    Case { name: "sphere2500 (3D, 2,500 keyframes)".into(), full: edges_of_last_at_the_end(full, last), last }
}

fn warehouse(root: &std::path::Path, parameters: Option<proto::PlannerParameters>) -> Case {
    let grid = alc_formats::ros_map::read_ros_map(&root.join("data/maps/warehouse.yaml")).expect("warehouse");
    let config = ExplorationConfig { target_keyframes: 10_000, ..Default::default() };
    let exploration = Exploration::generate(&grid, &config, 1).expect("exploration");
    let map = alc_formats::grid_to_proto(&grid);
    let whole = exploration.request(map.clone());
    let g = whole.graph.as_ref().unwrap();
    // The last keyframe with odometry and a loop closure to an older one.
    let index: std::collections::HashMap<u64, usize> = g.keyframes.iter().enumerate().map(|(i, k)| (k.id, i)).collect();
    let closes = |i: usize| {
        let id = g.keyframes[i].id;
        let touching: Vec<_> = g.edges.iter().filter(|e| e.from_id == id || e.to_id == id).filter(|e| index[&e.from_id].max(index[&e.to_id]) == i).collect();
        touching.len() >= 2 && touching.iter().any(|e| index[&e.from_id].min(index[&e.to_id]) + 1 == i)
    };
    let cut = (0..g.keyframes.len()).rev().find(|&i| closes(i)).expect("a loop closure");
    let request = exploration.request_at(map, cut + 1);
    let last = request.graph.as_ref().unwrap().keyframes[cut].id;
    let full = proto::ShouldTriggerRequest {
        graph: request.graph,
        map: request.map,
        lighthouses: request.lighthouses,
        parameters,
        seconds_since_last_loop_closure: 60.0,
        ..Default::default()
    };
    Case { name: format!("warehouse exploration (2D, {} keyframes)", cut + 1), full: edges_of_last_at_the_end(full, last), last }
}

fn main() {
    let runs: usize = std::env::var("ALC_BENCH_RUNS").ok().and_then(|v| v.parse().ok()).unwrap_or(21);
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let parameters = Some(proto::PlannerParameters { metric: proto::UncertaintyMetric::NeighborDOpt as i32, ..Default::default() });
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    // ALC_BENCH_CASE=sphere or warehouse runs one graph only.
    let only = std::env::var("ALC_BENCH_CASE").ok();
    let wanted = |name: &str| only.as_deref().is_none_or(|o| o == name);
    if wanted("sphere") {
        runtime.block_on(rows(sphere(root, parameters), runs));
    }
    if wanted("warehouse") {
        runtime.block_on(rows(warehouse(root, parameters), runs));
    }
}

/// `ALC_BENCH_ROWS=0,2` runs those rows only (0 is the first); the
/// shares are then of the first row when it ran.
fn wanted_row(row: usize) -> bool {
    std::env::var("ALC_BENCH_ROWS").map_or(true, |v| v.split(',').any(|r| r.trim().parse() == Ok(row)))
}

async fn rows(case: Case, runs: usize) {
    let Case { name: graph_name, full, last } = case;
    let graph = full.graph.clone().unwrap();
    let touching: Vec<proto::Edge> = graph.edges.iter().filter(|e| e.from_id == last || e.to_id == last).cloned().collect();
    let added_edges = touching.clone();
    let index: std::collections::HashMap<u64, usize> = graph.keyframes.iter().enumerate().map(|(i, k)| (k.id, i)).collect();
    let at = index[&last];
    // The odometry edge alone (from the keyframe before), without the
    // loop closures.
    let odometry_only: Vec<_> = touching.iter().filter(|e| index[&e.from_id].min(index[&e.to_id]) + 1 == at).cloned().collect();
    assert!(odometry_only.len() == 1 && added_edges.len() >= 2, "{graph_name}: the last keyframe has odometry and a loop closure");
    let mut base = full.clone();
    let g = base.graph.as_mut().unwrap();
    let added_keyframe = g.keyframes.remove(at);
    g.edges.truncate(g.edges.len() - added_edges.len());
    g.robot_keyframe_id = Some(g.keyframes[at - 1].id);

    // The SLAM moved the first 800 keyframes by 1 mm along x.
    let mut moved_keyframes = full.graph.as_ref().unwrap().keyframes[..800].to_vec();
    for k in &mut moved_keyframes {
        match &mut k.pose {
            Some(proto::keyframe::Pose::Spatial(p)) => p.position.as_mut().unwrap().x += 1e-3,
            Some(proto::keyframe::Pose::Planar(p)) => p.x += 1e-3,
            None => {}
        }
    }
    let mut moved_full = full.clone();
    moved_full.graph.as_mut().unwrap().keyframes[..800].clone_from_slice(&moved_keyframes);

    let service = AlcService::default();
    let call = |r: proto::ShouldTriggerRequest| {
        let s = service.clone();
        async move {
            let t = Instant::now();
            let out = s.should_trigger(tonic::Request::new(r)).await.expect("ShouldTrigger").into_inner();
            (t.elapsed().as_secs_f64(), out)
        }
    };
    let (_, first) = call(full.clone()).await;
    let mut odometry_full = full.clone();
    odometry_full.graph.as_mut().unwrap().edges.retain(|e| !added_edges.contains(e) || odometry_only.contains(e));
    let odometry_answer = untimed(AlcService::default().should_trigger(tonic::Request::new(odometry_full)).await.expect("odometry only").into_inner());
    let moved_answer = untimed(AlcService::default().should_trigger(tonic::Request::new(moved_full.clone())).await.expect("moved").into_inner());
    let plan = first.plan.clone().unwrap();
    let held = service
        .cache()
        .graphs
        .get(alc::api::state::Tenant::ANONYMOUS, alc::api::state::Digest::parse("", &plan.graph_digest).unwrap())
        .expect("the state is held");
    println!("factorization kept with the state: {:?} bytes", held.factors.held_bytes());
    let reference = proto::ShouldTriggerRequest {
        graph: None,
        map: None,
        graph_update: Some(proto::GraphUpdate { base_digest: plan.graph_digest.clone(), robot_keyframe_id: Some(last), ..Default::default() }),
        map_update: Some(proto::MapUpdate { base_digest: plan.map_digest.clone(), ..Default::default() }),
        lighthouses: Vec::new(),
        ..full.clone()
    };
    let from = {
        let e = &odometry_only[0];
        if e.from_id == last { e.to_id } else { e.from_id }
    };
    let gtsam = isam2(&graph, last, from);
    println!("ShouldTrigger, NEIGHBOR_D_OPT, {graph_name}, {} edges, in process, median of {runs}", graph.edges.len());
    println!("{:<40} {:>10} {:>10} {:>10} {:>9}", "request", "bytes", "call ms", "core ms", "exact Σ");
    // Each row: a server holding what the row says, then the timed call.
    let rows: [(&str, u8); 6] = [
        ("full, state new to the server", 0),
        ("+1 keyframe, odometry (base held)", 5),
        ("+1 keyframe, odometry + loop closure", 1),
        ("full, state held", 2),
        ("reference, state held", 3),
        ("800 keyframes moved, new state (base held)", 4),
    ];
    // The rows take turns, run after run, so that whatever else the
    // machine does falls on all of them alike.
    let mut wall = vec![Vec::new(); rows.len()];
    let mut core = vec![Vec::new(); rows.len()];
    let mut bytes = vec![0; rows.len()];
    let mut exact = vec![(0, 0); rows.len()];
    for _ in 0..runs {
        for (row, (name, kind)) in rows.iter().copied().enumerate() {
            use prost::Message;
            if !wanted_row(row) {
                continue;
            }
            let fresh = AlcService::default();
            let request = match kind {
                0 => full.clone(),
                1 | 5 => {
                    let b = fresh.should_trigger(tonic::Request::new(base.clone())).await.expect("base").into_inner();
                    proto::ShouldTriggerRequest {
                        graph: None,
                        map: None,
                        lighthouses: Vec::new(),
                        graph_update: Some(proto::GraphUpdate {
                            base_digest: b.plan.as_ref().unwrap().graph_digest.clone(),
                            added_keyframes: vec![added_keyframe.clone()],
                            added_edges: if kind == 5 { odometry_only.clone() } else { added_edges.clone() },
                            robot_keyframe_id: Some(last),
                            ..Default::default()
                        }),
                        map_update: Some(proto::MapUpdate { base_digest: plan.map_digest.clone(), ..Default::default() }),
                        ..full.clone()
                    }
                }
                2 => full.clone(),
                3 => reference.clone(),
                _ => {
                    // The base is held with the factorization its call made.
                    fresh.should_trigger(tonic::Request::new(full.clone())).await.expect("base");
                    proto::ShouldTriggerRequest {
                        graph: None,
                        map: None,
                        lighthouses: Vec::new(),
                        graph_update: Some(proto::GraphUpdate {
                            base_digest: plan.graph_digest.clone(),
                            updated_keyframes: moved_keyframes.clone(),
                            robot_keyframe_id: Some(last),
                            ..Default::default()
                        }),
                        map_update: Some(proto::MapUpdate { base_digest: plan.map_digest.clone(), ..Default::default() }),
                        ..full.clone()
                    }
                }
            };
            let s = if kind == 2 || kind == 3 { service.clone() } else { fresh };
            bytes[row] = request.encoded_len();
            let t = Instant::now();
            let out = s.should_trigger(tonic::Request::new(request)).await.expect("ShouldTrigger").into_inner();
            wall[row].push(t.elapsed().as_secs_f64());
            let expected = match kind {
                4 => moved_answer.clone(),
                5 => odometry_answer.clone(),
                _ => untimed(first.clone()),
            };
            assert_eq!(agreeing(&expected, out.clone()), expected, "{name}: another answer");
            let stats = out.plan.unwrap().statistics.unwrap();
            core[row].push(stats.compute_seconds);
            exact[row] = (stats.exact_marginals, stats.candidate_count);
        }
    }
    let first_row = |v: &Vec<f64>| if v.is_empty() { f64::NAN } else { median(v.clone()) * 1e3 };
    let (cold, cold_core) = (first_row(&wall[0]), first_row(&core[0]));
    for (row, (name, _)) in rows.iter().enumerate().filter(|(row, _)| wall[*row].len() == runs) {
        let (w, c) = (median(wall[row].clone()) * 1e3, median(core[row].clone()) * 1e3);
        println!(
            "{name:<40} {:>10} {w:>10.2} {c:>10.2} {:>4}/{:<4}   {:.2}x faster than the first row, core {:.1} % of the first row's",
            bytes[row],
            exact[row].0,
            exact[row].1,
            cold / w,
            100.0 * c / cold_core
        );
    }
    match &gtsam {
        Ok(t) => {
            let ms = |k: &str| t.get(k).and_then(|s| s.parse::<f64>().ok()).map_or(f64::NAN, |s| s * 1e3);
            for (row, key) in [("+1 keyframe, odometry", "odometry"), ("+1 keyframe, odometry + loop closure", "closure")] {
                println!(
                    "ISAM2 {row:<36} update {:>7.2} ms + marginal {:>6.2} ms (relinearizing: {:.2} + {:.2} ms), {:.1}x ours",
                    ms(&format!("{key}_update_seconds")),
                    ms(&format!("{key}_marginal_seconds")),
                    ms(&format!("relinearizing_{key}_update_seconds")),
                    ms(&format!("relinearizing_{key}_marginal_seconds")),
                    (ms(&format!("{key}_update_seconds")) + ms(&format!("{key}_marginal_seconds")))
                        / first_row(&core[if key == "odometry" { 1 } else { 2 }]),
                );
            }
            println!("ISAM2: GTSAM {} (Python), one CPU, median of 5 fresh bases", t.get("gtsam_version").map_or("?", |v| v.as_str()));
        }
        Err(why) => println!("ISAM2 column: none ({why})"),
    }
    println!();
}
