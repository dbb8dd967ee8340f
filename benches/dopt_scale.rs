//! Neighbor D-optimality at fleet scale: one `ComputeTarget` planning core
//! per metric on generated explorations of the warehouse, from 2,000 to
//! 200,000 keyframes.
//!
//! ```text
//! cargo bench --bench dopt_scale                               # the table
//! cargo bench --bench dopt_scale -- --sizes 2000,10000         # fewer rows
//! cargo bench --bench dopt_scale -- --address-space-mib 6144   # the limit
//! ```
//!
//! Each row runs in a child process of its own (this binary with `--row`),
//! started under `prlimit --as` (the address-space limit, 6 GiB by default),
//! so a row that grows beyond it fails instead of exhausting the machine,
//! and its peak RSS is its own: the child resets the kernel's peak counter
//! (`/proc/self/clear_refs`) before each call and reads `VmHWM` after it.
//!
//! Per row, on the same request: the DISTANCE core, the NEIGHBOR_D_OPT core
//! with the marginals the planner uses by default (`MarginalPolicy::Auto`:
//! lazy from 5,000 keyframes), and
//! the same with every candidate's marginal computed before the search
//! (`MarginalPolicy::All`, what the planner did before the bounds), side by
//! side; the count of exact marginals. "core" is the decision's
//! `compute_seconds`, as the service reports it; RSS is the call's peak, MiB.
//! The two policies' targets, `l_M`, `ΔU`, `P_LC` and `R` are asserted
//! bit-identical (up to `--reference-up-to` keyframes: the reference is the
//! slow side).
//!
//! Then the split of a lazy call, each part timed on its own: `lin`
//! (linearization) and `factor` (AMD analysis and numeric Cholesky), what
//! any exact method pays once; `path` (the path bound of every candidate),
//! `local` (the local subgraph's factor and solves, `path_bound::local_size`
//! keyframes), `setup` (elimination tree and the robot's column) and
//! `ms/marg` (one exact marginal, the mean of up to 64).
//!
//! Floors (issue 17): NEIGHBOR_D_OPT at 100,000 keyframes within 5× the
//! DISTANCE core time on the same request, and its growth from 50,000 to
//! 100,000 keyframes at most 2.5×. The bench prints both verdicts; it
//! asserts nothing about time.

use alc_core::cancel::Cancel;
use alc_core::covariance::{Linearization, RelativeSolver, factored};
use alc_core::path_bound::{local_covariances_of, local_size, path_covariances_of};
use alc_core::params::MarginalPolicy;
use alc_core::planner::{Decision, Planner, PlanningProblem, compute_target};
use alc_core::uncertainty::MetricKind;
use alc_scenarios::exploration::{Exploration, ExplorationConfig};
use clap::Parser;
use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

#[derive(Parser, Debug)]
#[command(about = "Neighbor D-optimality against the distance metric, 2k to 200k keyframes")]
struct Args {
    /// Map of the generated explorations (ROS map_server YAML).
    #[arg(long, default_value = "data/maps/warehouse.yaml")]
    map: PathBuf,
    /// Keyframe counts.
    #[arg(long, value_delimiter = ',', default_values_t = [2000, 10000, 50000, 100000, 200000])]
    sizes: Vec<usize>,
    /// Scenario seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Timed runs per call (the median is reported).
    #[arg(long, default_value_t = 1)]
    runs: usize,
    /// Address-space limit of each row's process, MiB.
    #[arg(long, default_value_t = 6144)]
    address_space_mib: u64,
    /// Skip the MarginalPolicy::All reference (it is the slow one).
    #[arg(long)]
    no_reference: bool,
    /// Run the reference only on rows of at most this many keyframes.
    #[arg(long, default_value_t = 100_000)]
    reference_up_to: usize,
    /// Run one row in this process (used by the parent).
    #[arg(long, hide = true)]
    row: Option<usize>,
    /// Passed by `cargo bench`; ignored.
    #[arg(long, hide = true)]
    bench: bool,
}

/// What one row's child prints, one `key=value` per field.
#[derive(Default, Debug)]
struct Row {
    keyframes: usize,
    request_mb: f64,
    candidates: usize,
    distance_ms: f64,
    distance_rss_mb: f64,
    lazy_ms: f64,
    lazy_rss_mb: f64,
    exact: u64,
    all_ms: f64,
    all_rss_mb: f64,
    linearize_ms: f64,
    factor_ms: f64,
    path_ms: f64,
    local_ms: f64,
    solver_ms: f64,
    marginal_ms: f64,
}

fn reset_peak() {
    // "5" resets the peak RSS (VmHWM) to the current RSS (Linux >= 4.0).
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

fn peak_mb() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Median core time (ms) and peak RSS (MiB) of `runs` calls, and the last
/// decision.
fn measure(problem: &PlanningProblem, runs: usize) -> (f64, f64, Decision) {
    let mut times = Vec::new();
    let mut peak = 0.0f64;
    let mut last = None;
    for _ in 0..runs.max(1) {
        reset_peak();
        let d = compute_target(problem).expect("planning");
        peak = peak.max(peak_mb());
        times.push(d.statistics.compute_seconds * 1e3);
        last = Some(d);
    }
    (median(times), peak, last.expect("a run"))
}

/// Target index and the bits of `l_M`, `ΔU`, `P_LC` and `R`.
fn target_bits(d: &Decision) -> Option<(usize, [u64; 4])> {
    let i = *d.target.as_ref().ok()?;
    let (_, e) = d.target()?;
    let s = e.score;
    Some((i, [e.map_distance.to_bits(), s.reduction.to_bits(), s.probability.to_bits(), s.reward.to_bits()]))
}

fn run_row(args: &Args, size: usize) -> Row {
    let grid = alc_formats::ros_map::read_ros_map(&args.map).unwrap_or_else(|e| panic!("{e}"));
    let config = ExplorationConfig { target_keyframes: size, ..Default::default() };
    let exploration = Exploration::generate(&grid, &config, args.seed).unwrap_or_else(|e| panic!("{e}"));
    let request = exploration.request(alc_formats::grid_to_proto(&grid));
    let request_mb = prost::Message::encoded_len(&request) as f64 / 1e6;
    let mut problem = alc::api::compute_target_problem(request).expect("valid scenario");
    let mut row = Row { keyframes: problem.graph.keyframes().len(), request_mb, ..Default::default() };

    problem.params.metric = MetricKind::Distance;
    let (ms, rss, d) = measure(&problem, args.runs);
    (row.distance_ms, row.distance_rss_mb, row.candidates) = (ms, rss, d.statistics.candidate_count);

    problem.params.metric = MetricKind::NeighborDOptimality;
    problem.params.marginals = MarginalPolicy::Auto;
    let (ms, rss, lazy) = measure(&problem, args.runs);
    (row.lazy_ms, row.lazy_rss_mb, row.exact) = (ms, rss, lazy.statistics.exact_marginals);

    if !args.no_reference {
        problem.params.marginals = MarginalPolicy::All;
        let (ms, rss, all) = measure(&problem, args.runs);
        (row.all_ms, row.all_rss_mb) = (ms, rss);
        assert_eq!(target_bits(&lazy), target_bits(&all), "the lazy marginals changed the target at {size} keyframes");
        assert_eq!(all.statistics.exact_marginals as usize, all.statistics.candidate_count);
    }

    // What any exact method pays once: linearize and factor Λ (the
    // symbolic analysis, AMD, and the numeric factorization).
    let in_component: Vec<bool> = problem.graph.distances_from_robot().iter().map(|d| d.is_finite()).collect();
    let (mut lins, mut factors) = (Vec::new(), Vec::new());
    for _ in 0..args.runs.max(1) {
        let t = Instant::now();
        let lin = Linearization::new(&problem.graph, &in_component).expect("linearize");
        lins.push(t.elapsed().as_secs_f64() * 1e3);
        let t = Instant::now();
        let f = lin.factor().expect("factor");
        factors.push(t.elapsed().as_secs_f64() * 1e3);
        drop(f);
    }
    (row.linearize_ms, row.factor_ms) = (median(lins), median(factors));

    // The rest of the split, on that factor: the cheap bounds of every
    // representative (the path tree, and the local subgraph's factor and
    // solves), the solver's set-up (elimination tree, the robot's column),
    // and one exact marginal (mean over up to 64 representatives spread
    // over the candidates).
    let f = factored(&problem.graph, &in_component, &Cancel::new()).expect("factor");
    let prepared = Planner::new(&problem).prepare().expect("candidates");
    let (graph_distance, set) = (prepared.graph_distance, prepared.candidates);
    let mut reps: Vec<usize> = set.candidates.iter().map(|c| c.representative).collect();
    reps.sort_unstable();
    reps.dedup();
    let t = Instant::now();
    let paths = path_covariances_of(&problem.graph, f.lin.dim, f.lin.scale_exponent, &in_component, &reps, &Cancel::new());
    row.path_ms = t.elapsed().as_secs_f64() * 1e3;
    drop(paths);
    let component = in_component.iter().filter(|&&c| c).count();
    let t = Instant::now();
    let local = local_covariances_of(&problem.graph, &graph_distance, &reps, local_size(component), f.lin.scale_exponent, &Cancel::new());
    row.local_ms = t.elapsed().as_secs_f64() * 1e3;
    drop(local);
    let t = Instant::now();
    let mut solver = RelativeSolver::new(&problem.graph, &f.lin, &f.factor);
    row.solver_ms = t.elapsed().as_secs_f64() * 1e3;
    let take = reps.len().min(64);
    let sample: Vec<usize> = (0..take).map(|k| reps[k * reps.len() / take]).collect();
    let t = Instant::now();
    for &v in &sample {
        std::hint::black_box(solver.relative_scaled(&problem.graph, &f.lin, &f.factor, v));
    }
    row.marginal_ms = t.elapsed().as_secs_f64() * 1e3 / take.max(1) as f64;
    row
}

fn print_row(r: &Row) {
    println!(
        "row keyframes={} request_mb={:.2} candidates={} distance_ms={:.1} distance_rss_mb={:.0} lazy_ms={:.1} lazy_rss_mb={:.0} \
         exact={} all_ms={:.1} all_rss_mb={:.0} linearize_ms={:.1} factor_ms={:.1} path_ms={:.2} local_ms={:.2} solver_ms={:.2} \
         marginal_ms={:.3}",
        r.keyframes, r.request_mb, r.candidates, r.distance_ms, r.distance_rss_mb, r.lazy_ms, r.lazy_rss_mb, r.exact, r.all_ms,
        r.all_rss_mb, r.linearize_ms, r.factor_ms, r.path_ms, r.local_ms, r.solver_ms, r.marginal_ms
    );
}

fn parse_row(line: &str) -> Option<Row> {
    let rest = line.strip_prefix("row ")?;
    let mut r = Row::default();
    for kv in rest.split_whitespace() {
        let (k, v) = kv.split_once('=')?;
        let f: f64 = v.parse().ok()?;
        match k {
            "keyframes" => r.keyframes = f as usize,
            "request_mb" => r.request_mb = f,
            "candidates" => r.candidates = f as usize,
            "distance_ms" => r.distance_ms = f,
            "distance_rss_mb" => r.distance_rss_mb = f,
            "lazy_ms" => r.lazy_ms = f,
            "lazy_rss_mb" => r.lazy_rss_mb = f,
            "exact" => r.exact = f as u64,
            "all_ms" => r.all_ms = f,
            "all_rss_mb" => r.all_rss_mb = f,
            "linearize_ms" => r.linearize_ms = f,
            "factor_ms" => r.factor_ms = f,
            "local_ms" => r.local_ms = f,
            "path_ms" => r.path_ms = f,
            "solver_ms" => r.solver_ms = f,
            "marginal_ms" => r.marginal_ms = f,
            _ => {}
        }
    }
    Some(r)
}

fn main() {
    let args = Args::parse();
    if let Some(size) = args.row {
        print_row(&run_row(&args, size));
        return;
    }
    let exe = std::env::current_exe().expect("own path");
    println!(
        "{:>7} {:>6} {:>5} | {:>8} {:>6} | {:>8} {:>6} {:>5} {:>6} | {:>8} {:>6} {:>6} | {:>6} {:>6} {:>6} {:>6} {:>6} {:>7}",
        "kf", "req MB", "N_τ", "DIST ms", "RSS", "D-opt ms", "RSS", "exact", "/DIST", "all ms", "RSS", "/DIST", "lin", "factor",
        "path", "local", "setup", "ms/marg"
    );
    let mut rows: Vec<Row> = Vec::new();
    for &size in &args.sizes {
        let mut cmd = Command::new("prlimit");
        cmd.arg(format!("--as={}", args.address_space_mib << 20)).arg("--").arg(&exe);
        cmd.arg("--row").arg(size.to_string()).arg("--map").arg(&args.map).arg("--seed").arg(args.seed.to_string());
        cmd.arg("--runs").arg(args.runs.to_string());
        if args.no_reference || size > args.reference_up_to {
            cmd.arg("--no-reference");
        }
        let out = cmd.output().expect("run prlimit (util-linux)");
        let text = String::from_utf8_lossy(&out.stdout);
        let Some(r) = text.lines().find_map(parse_row).filter(|_| out.status.success()) else {
            println!(
                "{size:>8}  failed under --as={} MiB ({}): {}",
                args.address_space_mib,
                out.status,
                String::from_utf8_lossy(&out.stderr).lines().last().unwrap_or("")
            );
            continue;
        };
        let ratio = |a: f64, b: f64| if b > 0.0 { a / b } else { f64::NAN };
        println!(
            "{:>7} {:>6.2} {:>5} | {:>8.1} {:>6.0} | {:>8.1} {:>6.0} {:>5} {:>6.2} | {:>8.1} {:>6.0} {:>6.2} | {:>6.1} {:>6.1} {:>6.1} {:>6.1} {:>6.1} {:>7.3}",
            r.keyframes,
            r.request_mb,
            r.candidates,
            r.distance_ms,
            r.distance_rss_mb,
            r.lazy_ms,
            r.lazy_rss_mb,
            r.exact,
            ratio(r.lazy_ms, r.distance_ms),
            r.all_ms,
            r.all_rss_mb,
            ratio(r.all_ms, r.distance_ms),
            r.linearize_ms,
            r.factor_ms,
            r.path_ms,
            r.local_ms,
            r.solver_ms,
            r.marginal_ms,
        );
        rows.push(r);
    }
    let find = |kf: usize| rows.iter().find(|r| r.keyframes == kf);
    if let Some(r) = find(100_000) {
        let x = r.lazy_ms / r.distance_ms;
        println!("floor: NEIGHBOR_D_OPT / DISTANCE at 100,000 keyframes = {x:.2}x (<= 5: {})", if x <= 5.0 { "holds" } else { "FAILS" });
    }
    if let (Some(a), Some(b)) = (find(50_000), find(100_000)) {
        let x = b.lazy_ms / a.lazy_ms;
        println!("floor: NEIGHBOR_D_OPT growth 50,000 -> 100,000 keyframes = {x:.2}x (<= 2.5: {})", if x <= 2.5 { "holds" } else { "FAILS" });
        if a.all_ms > 0.0 && b.all_ms > 0.0 {
            println!("       (every marginal up front: {:.2}x)", b.all_ms / a.all_ms);
        }
        let x = (b.linearize_ms + b.factor_ms) / (a.linearize_ms + a.factor_ms);
        println!("       (linearization and factorization alone: {x:.2}x)");
    }
}
