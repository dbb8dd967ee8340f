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

use alc::proto::{self, active_loop_closure_client::ActiveLoopClosureClient};
use alc::scenarios::exploration::{Exploration, ExplorationConfig};
use clap::Parser;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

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

/// Peak resident memory of this process, from /proc (Linux), MiB.
fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

fn main() {
    let args = Args::parse();
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build().expect("runtime");
    runtime.block_on(run(args));
}

async fn run(args: Args) {
    let grid = alc::io::ros_map::read_ros_map(std::path::Path::new("data/maps/warehouse.yaml")).expect("map");
    let exploration =
        Exploration::generate(&grid, &ExplorationConfig { target_keyframes: 2000, ..Default::default() }, 1).expect("scenario");
    let warehouse = exploration.request(alc::io::grid_to_proto(&grid));
    let fig1 = alc::scenarios::fig1_loop();
    let rss_before = peak_rss_mib();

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

    let served = Arc::new(AtomicU64::new(0));
    let shed = Arc::new(AtomicU64::new(0));
    let errors = Arc::new(AtomicU64::new(0));
    let end = Instant::now() + Duration::from_secs_f64(args.seconds);
    let mut tasks = Vec::new();
    for k in 0..args.clients {
        let request: proto::ComputeTargetRequest = if k % 2 == 0 { fig1.clone() } else { warehouse.clone() };
        let (served, shed, errors) = (served.clone(), shed.clone(), errors.clone());
        tasks.push(tokio::spawn(async move {
            let channel = tonic::transport::Channel::from_shared(format!("http://{addr}")).unwrap().connect().await.expect("connect");
            let mut client = ActiveLoopClosureClient::new(channel)
                .max_decoding_message_size(alc::server::MAX_MESSAGE_BYTES)
                .max_encoding_message_size(alc::server::MAX_MESSAGE_BYTES);
            let mut latencies = Vec::new();
            let mut backoff = Duration::from_millis(1);
            while Instant::now() < end {
                let r = request.clone();
                let started = Instant::now();
                match client.compute_target(r).await {
                    Ok(_) => {
                        latencies.push(started.elapsed().as_secs_f64() * 1e3);
                        served.fetch_add(1, Ordering::Relaxed);
                        backoff = Duration::from_millis(1);
                    }
                    Err(s) if s.code() == tonic::Code::ResourceExhausted => {
                        shed.fetch_add(1, Ordering::Relaxed);
                        // The README's policy: back off, doubling, capped.
                        tokio::time::sleep(backoff).await;
                        backoff = (backoff * 2).min(Duration::from_millis(50));
                    }
                    Err(s) => {
                        eprintln!("error: {s:?}");
                        errors.fetch_add(1, Ordering::Relaxed);
                    }
                }
            }
            latencies
        }));
    }
    let mut latencies = Vec::new();
    for t in tasks {
        latencies.extend(t.await.expect("client"));
    }
    let _ = stop.send(());
    let _ = server.await;
    latencies.sort_by(f64::total_cmp);
    let (served, shed, errors) = (served.load(Ordering::Relaxed), shed.load(Ordering::Relaxed), errors.load(Ordering::Relaxed));
    println!(
        "load: {} clients for {:.0} s, server jobs {} queue {}",
        args.clients, args.seconds, args.jobs, args.queue
    );
    println!(
        "served {served} ({:.1}/s), shed {shed}, other errors {errors}; latency of served calls p50 {:.2} ms, p99 {:.2} ms",
        served as f64 / args.seconds,
        percentile(&latencies, 0.5),
        percentile(&latencies, 0.99)
    );
    println!(
        "peak memory: {:.0} MiB (after loading the scenario: {:.0} MiB)",
        peak_rss_mib().unwrap_or(f64::NAN),
        rss_before.unwrap_or(f64::NAN)
    );
    assert_eq!(errors, 0, "calls failed with errors other than shedding");
}
