//! A bounded load test: many concurrent clients call `ComputeTarget` on an
//! in-process server over loopback for a fixed time, with a small job pool
//! and queue so that the server must shed. Reports throughput, p50/p99
//! latency of the served calls, the shed count and the peak memory of the
//! process, and fails if any call ends in an error other than shedding.
//!
//! ```text
//! cargo bench --bench load                       # 32 clients, 10 s, 2 jobs, queue 4
//! cargo bench --bench load -- --clients 64 --seconds 30 --jobs 2 --queue 8
//! ```
//!
//! Half the clients send the paper's Fig. 1 scenario (a 24,000-cell map),
//! half the warehouse exploration at 2,000 keyframes (a 1.95 MB request).

use alc_test_support::load;

use alc_scenarios::exploration::{Exploration, ExplorationConfig};
use clap::Parser;

#[derive(Parser, Debug)]
struct Args {
    /// Concurrent clients, each with its own connection.
    #[arg(long, default_value_t = 32)]
    clients: usize,
    /// How long the load runs, seconds.
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
    /// Server planning jobs.
    #[arg(long, default_value_t = 2)]
    jobs: usize,
    /// Server queue.
    #[arg(long, default_value_t = 4)]
    queue: usize,
    /// Passed by `cargo bench`; ignored.
    #[arg(long, hide = true)]
    bench: bool,
}

fn main() {
    let args = Args::parse();
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build().expect("runtime");
    runtime.block_on(run(args));
}

async fn run(args: Args) {
    let grid = alc_formats::ros_map::read_ros_map(std::path::Path::new("data/maps/warehouse.yaml")).expect("map");
    let exploration =
        Exploration::generate(&grid, &ExplorationConfig { target_keyframes: 2000, ..Default::default() }, 1).expect("scenario");
    let warehouse = exploration.request(alc_formats::grid_to_proto(&grid));
    let fig1 = alc_scenarios::fig1_loop();
    let rss_before = load::peak_rss_mib();

    let config = alc::server::ServerConfig {
        max_concurrent_jobs: args.jobs,
        queue: args.queue,
        ..Default::default()
    };
    let (listener, addr) = alc::server::bind("127.0.0.1:0".parse().unwrap()).await.expect("bind");
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(async move {
        alc::server::serve_with(listener, &config, async {
            let _ = stopped.await;
        })
        .await
    });

    let report = load::run_load(addr, &[fig1, warehouse], args.clients, args.seconds).await;
    let _ = stop.send(());
    let _ = server.await;
    println!(
        "load: {} clients for {:.0} s, server jobs {} queue {}",
        args.clients, args.seconds, args.jobs, args.queue
    );
    println!("{}", report.summary());
    println!(
        "peak memory: {:.0} MiB (after loading the scenario: {:.0} MiB)",
        load::peak_rss_mib().unwrap_or(f64::NAN),
        rss_before.unwrap_or(f64::NAN)
    );
    assert_eq!(report.errors, 0, "calls failed with errors other than shedding");
}
