//! The paper's Sec. VII-A on w100, timed: for every one of the 100 source
//! keyframes, the loop-closure target with the largest uncertainty
//! reduction (`c_t = 0`, `P_LC = 1`, travel = Euclidean distance) by
//!
//! * Neighbor D-optimality (Eq. 6, [`neighbor_targets`]),
//! * full-graph D-optimality the paper's way (Eq. 11 on the dense posterior
//!   covariance, one eigen-decomposition per pair, [`full_graph_targets_dense`]),
//! * full-graph D-optimality the exact sparse way (log-det gain from one
//!   sparse Cholesky per pair, [`full_graph_targets_sparse`]).
//!
//! Run: `cargo bench --bench w100` (the dense way takes minutes: 9,900
//! dense 297×297 inversions and eigen-decompositions; the paper reports
//! 295 s). `ALC_BENCH_SKIP_DENSE=1 cargo bench --bench w100` skips it.
//! `ALC_BENCH_RUNS=N` sets how many timed runs of the Neighbor way the
//! median is taken over (default 20).
//!
//! Single-threaded throughout (faer runs with `Par::Seq`). Times are wall
//! clock on whatever machine runs it; nothing is asserted about them. What
//! is asserted is that all three ways make the same decision for all 100
//! sources.

use alc_core::PoseGraph;
use alc_core::covariance::ClosureNoise;
use alc_sim::experiments::{full_graph_targets_dense, full_graph_targets_sparse, neighbor_targets};
use std::path::Path;
use std::time::{Duration, Instant};

fn w100() -> PoseGraph {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/graphs/w100.graph");
    let file = alc_formats::read_graph(&path).expect("w100.graph");
    let last = file.vertices.last().expect("vertices").id;
    alc::api::convert::pose_graph_from_proto(file.to_proto_graph(last, |_| 1.0)).expect("valid graph")
}

fn env_flag(name: &str) -> bool {
    std::env::var(name).map(|v| !v.is_empty() && v != "0").unwrap_or(false)
}

fn median(mut xs: Vec<Duration>) -> Duration {
    xs.sort_unstable();
    let n = xs.len();
    if n % 2 == 1 { xs[n / 2] } else { (xs[n / 2 - 1] + xs[n / 2]) / 2 }
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// Times `f` once.
fn timed<T>(f: impl FnOnce() -> T) -> (T, Duration) {
    let t0 = Instant::now();
    let out = f();
    (out, t0.elapsed())
}

fn main() {
    let skip_dense = env_flag("ALC_BENCH_SKIP_DENSE");
    let runs: usize = std::env::var("ALC_BENCH_RUNS").ok().and_then(|s| s.parse().ok()).unwrap_or(20).max(1);
    let g = w100();
    let n = g.keyframes().len();
    assert_eq!(n, 100);
    let noise = ClosureNoise::default();
    let sources: Vec<usize> = (0..n).collect();
    let pairs = n * (n - 1);

    // Neighbor D-optimality: warm up once, then the median of `runs`.
    let neighbor = neighbor_targets(&g, &noise, &sources).expect("neighbor");
    let mut times = Vec::with_capacity(runs);
    for _ in 0..runs {
        let (out, t) = timed(|| neighbor_targets(&g, &noise, &sources).expect("neighbor"));
        assert_eq!(out, neighbor, "Neighbor decisions changed between runs");
        times.push(t);
    }
    let t_min = *times.iter().min().expect("runs");
    let t_max = *times.iter().max().expect("runs");
    let t_neighbor = median(times);

    eprintln!("w100: full-graph sparse, {pairs} pairs …");
    let (sparse, t_sparse) = timed(|| full_graph_targets_sparse(&g, &noise, &sources).expect("sparse"));
    let dense = if skip_dense {
        None
    } else {
        eprintln!("w100: full-graph dense (the paper's way), {pairs} pairs; this takes minutes …");
        Some(timed(|| full_graph_targets_dense(&g, &noise, &sources).expect("dense")))
    };

    let agree = |other: &[usize]| neighbor.iter().zip(other).filter(|(a, b)| a == b).count();
    let agree_sparse = agree(&sparse);
    let agree_dense = dense.as_ref().map(|(d, _)| agree(d));

    println!();
    println!("w100 (Sec. VII-A): {n} sources, {pairs} source/target pairs, single thread");
    println!();
    println!("| method | time for all {n} sources | per pair | vs Neighbor | agreement with Neighbor |");
    println!("| --- | ---: | ---: | ---: | ---: |");
    println!(
        "| Neighbor D-opt (Eq. 6), median of {runs} (min {:.3}, max {:.3} ms) | {:.3} ms | {:.3} µs | 1× | — |",
        ms(t_min),
        ms(t_max),
        ms(t_neighbor),
        t_neighbor.as_secs_f64() * 1e6 / pairs as f64
    );
    println!(
        "| full-graph D-opt, exact sparse log-det gain | {:.1} ms | {:.1} µs | {:.0}× | {agree_sparse}/{n} |",
        ms(t_sparse),
        t_sparse.as_secs_f64() * 1e6 / pairs as f64,
        t_sparse.as_secs_f64() / t_neighbor.as_secs_f64()
    );
    match (&dense, agree_dense) {
        (Some((_, t)), Some(a)) => println!(
            "| full-graph D-opt, dense eigenvalues (paper's way; paper: 295 s) | {:.1} s | {:.2} ms | {:.0}× | {a}/{n} |",
            t.as_secs_f64(),
            ms(*t) / pairs as f64,
            t.as_secs_f64() / t_neighbor.as_secs_f64()
        ),
        _ => println!("| full-graph D-opt, dense eigenvalues (paper's way) | skipped (ALC_BENCH_SKIP_DENSE) | | | |"),
    }
    println!();
    let floor = Duration::from_millis(5);
    println!(
        "team floor: Neighbor way for all {n} sources ≤ {} ms: {} ({:.3} ms); the paper: 48 ms",
        floor.as_millis(),
        if t_neighbor <= floor { "met" } else { "NOT met" },
        ms(t_neighbor)
    );

    assert_eq!(agree_sparse, n, "neighbor {neighbor:?}\nsparse {sparse:?}");
    if let Some(a) = agree_dense {
        assert_eq!(a, n, "neighbor {neighbor:?}\ndense {:?}", dense.map(|(d, _)| d));
    }
}
