//! Target search at map scale: every selection strategy on generated
//! explorations of the real warehouse and depot maps, measured side by side
//! in one run, and a replay of an exploration step by step like the paper's
//! Fig. 4.
//!
//! ```text
//! cargo bench --bench map_scale                      # the table
//! cargo bench --bench map_scale -- --seeds 1,2,3     # more scenarios
//! cargo bench --bench map_scale -- --replay          # Fig. 4 replay
//! ```
//!
//! **Table.** For each map, keyframe count and seed, the scenario comes
//! from `Exploration::generate` (deterministic) and is converted once; each
//! strategy then plans it `--runs` times (exhaustive search fewer times: it
//! is the slow reference). Columns: `N_τ`, A* calls, grid cells expanded,
//! cells walked by straight-path tests (`line`, incremental only: a free
//! straight octile path is a shortest path, found without a search),
//! median wall time of the whole planning core (`total`) and of the target
//! search alone (`search`: anchors, searches and the obstacle inflation of
//! the map tiles they touch — the part where the strategies differ), and
//! each strategy's ratio to branch and bound. The chosen target is asserted
//! equal across strategies, bit for bit in `R` and `l_M`.
//!
//! The floors checked (warehouse, 2,000 keyframes): incremental branch and
//! bound expands ≤ 0.5× the cells of branch and bound and takes ≤ 0.5× its
//! median search time; branch and bound makes ≥ 4× fewer A* calls than
//! exhaustive search. Each is printed as `holds` or `FAILS`; nothing is
//! tuned to make them hold.
//!
//! **Replay.** One exploration (`--replay-map`, `--replay-keyframes`) is
//! replayed every `--replay-step` keyframes: the graph as it was, the robot
//! at its latest keyframe, and the map as the robot had seen it so far.
//! Per step: `N_τ`, A* calls and cells for branch and bound and the
//! incremental variant; then the averages, the paper's Fig. 4 figures
//! (13.70 candidates, 2.36 A* calls on average for branch and bound).

use alc_core::planner::{Decision, PlanningProblem, compute_target};
use alc_core::selection::SelectionStrategy;
use alc_scenarios::exploration::{Exploration, ExplorationConfig};
use clap::Parser;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Parser, Debug)]
#[command(about = "Selection strategies on generated explorations of real maps")]
struct Args {
    /// Maps to run (ROS map_server YAML).
    #[arg(long, value_delimiter = ',', default_values = ["data/maps/warehouse.yaml", "data/maps/depot.yaml"])]
    maps: Vec<PathBuf>,
    /// Keyframe counts of the generated explorations.
    #[arg(long, value_delimiter = ',', default_values_t = [500, 2000, 10000])]
    sizes: Vec<usize>,
    /// Scenario seeds.
    #[arg(long, value_delimiter = ',', default_values_t = [1])]
    seeds: Vec<u64>,
    /// Timed runs per strategy (the median is reported).
    #[arg(long, default_value_t = 7)]
    runs: usize,
    /// Timed runs of the exhaustive reference.
    #[arg(long, default_value_t = 1)]
    exhaustive_runs: usize,
    /// Run the Fig. 4 replay instead of the table.
    #[arg(long)]
    replay: bool,
    /// Map of the replay.
    #[arg(long, default_value = "data/maps/warehouse.yaml")]
    replay_map: PathBuf,
    /// Keyframes of the replayed exploration.
    #[arg(long, default_value_t = 2000)]
    replay_keyframes: usize,
    /// Keyframes between replay steps.
    #[arg(long, default_value_t = 20)]
    replay_step: usize,
    /// Print every replay step, not only the averages.
    #[arg(long)]
    per_step: bool,
    /// Passed by `cargo bench`; ignored.
    #[arg(long, hide = true)]
    bench: bool,
}

const STRATEGIES: [(SelectionStrategy, &str); 4] = [
    (SelectionStrategy::BranchAndBound, "branch and bound"),
    (SelectionStrategy::IncrementalBranchAndBound, "incremental B&B"),
    (SelectionStrategy::DijkstraSweep, "Dijkstra sweep"),
    (SelectionStrategy::Exhaustive, "exhaustive"),
];

struct Measured {
    decision: Decision,
    total_ms: f64,
    search_ms: f64,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) }
}

fn measure(problem: &PlanningProblem, strategy: SelectionStrategy, runs: usize) -> Measured {
    let mut p = problem.clone();
    p.params.strategy = strategy;
    let mut totals = Vec::new();
    let mut searches = Vec::new();
    let mut decision = None;
    for _ in 0..runs.max(1) {
        let started = Instant::now();
        let d = compute_target(&p).expect("planning");
        totals.push(started.elapsed().as_secs_f64() * 1e3);
        searches.push(d.statistics.search_seconds * 1e3);
        decision = Some(d);
    }
    Measured { decision: decision.unwrap(), total_ms: median(totals), search_ms: median(searches) }
}

/// Target index and the bits of its reward and map distance.
fn target_bits(d: &Decision) -> Option<(usize, u64, u64)> {
    let i = *d.target.as_ref().ok()?;
    let (_, e) = d.target()?;
    Some((i, e.score.reward.to_bits(), e.map_distance.to_bits()))
}

fn generate(map: &std::path::Path, keyframes: usize, seed: u64) -> (alc_core::grid::OccupancyGrid, Exploration) {
    let grid = alc_formats::ros_map::read_ros_map(map).unwrap_or_else(|e| panic!("{e}"));
    let config = ExplorationConfig { target_keyframes: keyframes, ..Default::default() };
    let exploration = Exploration::generate(&grid, &config, seed).unwrap_or_else(|e| panic!("{e}"));
    (grid, exploration)
}

fn table(args: &Args) {
    println!(
        "{:<10} {:>6} {:>4}  {:<17} {:>5} {:>6} {:>10} {:>7} {:>10} {:>10}  {:>7} {:>7} {:>7} {:>7}",
        "map", "kf", "seed", "strategy", "N_τ", "A*", "cells", "line", "total ms", "search ms", "A*/BnB", "cell/BnB", "srch/BnB", "tot/BnB"
    );
    let mut floors = Vec::new();
    for map in &args.maps {
        let name = map.file_stem().and_then(|s| s.to_str()).unwrap_or("?").to_string();
        for &size in &args.sizes {
            for &seed in &args.seeds {
                let (grid, exploration) = generate(map, size, seed);
                let request = exploration.request(alc_formats::grid_to_proto(&grid));
                let problem = alc::api::compute_target_problem(request).expect("valid scenario");
                let mut rows: Vec<(&str, SelectionStrategy, Measured)> = Vec::new();
                for &(strategy, label) in &STRATEGIES {
                    let runs = if strategy == SelectionStrategy::Exhaustive { args.exhaustive_runs } else { args.runs };
                    rows.push((label, strategy, measure(&problem, strategy, runs)));
                }
                let reference = target_bits(&rows[0].2.decision);
                for (label, _, m) in &rows {
                    assert_eq!(target_bits(&m.decision), reference, "{label} chose another target on {name}@{size} seed {seed}");
                }
                let bnb = &rows[0].2;
                let ratio = |a: f64, b: f64| if b > 0.0 { a / b } else { f64::NAN };
                for (label, _, m) in &rows {
                    let s = &m.decision.statistics;
                    let b = &bnb.decision.statistics;
                    println!(
                        "{:<10} {:>6} {:>4}  {:<17} {:>5} {:>6} {:>10} {:>7} {:>10.2} {:>10.2}  {:>7.2} {:>7.3} {:>7.3} {:>7.3}",
                        name,
                        exploration.keyframe_count(),
                        seed,
                        label,
                        s.candidate_count,
                        s.astar_calls,
                        s.cells_expanded,
                        s.cells_line_checked,
                        m.total_ms,
                        m.search_ms,
                        ratio(s.astar_calls as f64, b.astar_calls as f64),
                        ratio(s.cells_expanded as f64, b.cells_expanded as f64),
                        ratio(m.search_ms, bnb.search_ms),
                        ratio(m.total_ms, bnb.total_ms),
                    );
                }
                println!();
                if name == "warehouse" && size == 2000 {
                    let inc = &rows[1].2;
                    let exh = &rows[3].2;
                    let (b, i, e) = (&bnb.decision.statistics, &inc.decision.statistics, &exh.decision.statistics);
                    floors.push(format!(
                        "warehouse@2000 seed {seed}: cells {:.3}x (<= 0.5: {}), search time {:.3}x (<= 0.5: {}), total time {:.3}x, \
                         exhaustive/BnB A* calls {:.1}x (>= 4: {})",
                        ratio(i.cells_expanded as f64, b.cells_expanded as f64),
                        verdict(i.cells_expanded as f64 <= 0.5 * b.cells_expanded as f64),
                        ratio(inc.search_ms, bnb.search_ms),
                        verdict(inc.search_ms <= 0.5 * bnb.search_ms),
                        ratio(inc.total_ms, bnb.total_ms),
                        ratio(e.astar_calls as f64, b.astar_calls as f64),
                        verdict(e.astar_calls >= 4 * b.astar_calls),
                    ));
                }
            }
        }
    }
    for f in floors {
        println!("{f}");
    }
}

fn verdict(holds: bool) -> &'static str {
    if holds { "holds" } else { "FAILS" }
}

fn replay(args: &Args) {
    let (grid, exploration) = generate(&args.replay_map, args.replay_keyframes, args.seeds[0]);
    let strategies = [
        (SelectionStrategy::BranchAndBound, "branch and bound"),
        (SelectionStrategy::IncrementalBranchAndBound, "incremental B&B"),
    ];
    let step = args.replay_step.max(1);
    let mut sums = [(0.0, 0.0, 0.0); 2];
    let mut n_tau_sum = 0.0;
    let mut steps = 0usize;
    if args.per_step {
        println!("{:>6} {:>5}  {:>8} {:>9}  {:>8} {:>9}", "kf", "N_τ", "BnB A*", "BnB cells", "inc A*", "inc cells");
    }
    for k in (step..=exploration.keyframe_count()).step_by(step) {
        let request = exploration.request_at(exploration.seen_map_at(&grid, k), k);
        let problem = alc::api::compute_target_problem(request).expect("valid replay step");
        let decisions: Vec<Decision> = strategies
            .iter()
            .map(|&(s, _)| {
                let mut p = problem.clone();
                p.params.strategy = s;
                compute_target(&p).expect("planning")
            })
            .collect();
        assert_eq!(target_bits(&decisions[0]), target_bits(&decisions[1]), "step {k}");
        let n_tau = decisions[0].statistics.candidate_count;
        n_tau_sum += n_tau as f64;
        for (sum, d) in sums.iter_mut().zip(&decisions) {
            sum.0 += d.statistics.astar_calls as f64;
            sum.1 += d.statistics.cells_expanded as f64;
            sum.2 += d.statistics.search_seconds * 1e3;
        }
        if args.per_step {
            println!(
                "{:>6} {:>5}  {:>8} {:>9}  {:>8} {:>9}",
                k,
                n_tau,
                decisions[0].statistics.astar_calls,
                decisions[0].statistics.cells_expanded,
                decisions[1].statistics.astar_calls,
                decisions[1].statistics.cells_expanded
            );
        }
        steps += 1;
    }
    let n = steps.max(1) as f64;
    println!(
        "replay of {} ({} keyframes, seed {}, every {step}): {steps} steps, mean N_τ {:.2}",
        args.replay_map.display(),
        exploration.keyframe_count(),
        args.seeds[0],
        n_tau_sum / n
    );
    for ((_, label), sum) in strategies.iter().zip(&sums) {
        println!(
            "  {label:<17} mean A* calls {:>6.2}   mean cells {:>10.0}   mean search {:>7.2} ms",
            sum.0 / n,
            sum.1 / n,
            sum.2 / n
        );
    }
    println!("  paper, Fig. 4 (branch and bound): mean N_τ 13.70, mean A* calls 2.36");
}

fn main() {
    let args = Args::parse();
    if args.replay { replay(&args) } else { table(&args) }
}
