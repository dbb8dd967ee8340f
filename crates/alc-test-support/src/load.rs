//! The load driver shared by the bounded load test (`tests/load.rs`) and
//! the load bench (`benches/load.rs`): concurrent clients, each on its own
//! connection, call `ComputeTarget` for a fixed time and back off on
//! shedding as the README's retry policy says.

use alc::proto::{self, active_loop_closure_client::ActiveLoopClosureClient};
use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// What a load run saw.
#[derive(Debug)]
pub struct LoadReport {
    /// Calls answered with a plan (or a no-target outcome).
    pub served: u64,
    /// Calls refused with RESOURCE_EXHAUSTED.
    pub shed: u64,
    /// Calls that failed any other way (each also printed to stderr).
    pub errors: u64,
    /// Latency of every served call, milliseconds, sorted.
    pub latencies_ms: Vec<f64>,
    /// How long the load ran, seconds.
    pub seconds: f64,
}

impl LoadReport {
    /// The `p` quantile (0..=1) of served-call latency, ms; NaN if none.
    pub fn percentile(&self, p: f64) -> f64 {
        let s = &self.latencies_ms;
        if s.is_empty() {
            return f64::NAN;
        }
        s[((s.len() - 1) as f64 * p).round() as usize]
    }

    /// One line: throughput, shed and errors, p50 and p99.
    pub fn summary(&self) -> String {
        format!(
            "served {} ({:.1}/s), shed {}, other errors {}; latency of served calls p50 {:.2} ms, p99 {:.2} ms",
            self.served,
            self.served as f64 / self.seconds,
            self.shed,
            self.errors,
            self.percentile(0.5),
            self.percentile(0.99)
        )
    }
}

/// Peak resident memory of this process, from /proc (Linux), MiB.
pub fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

/// `clients` clients call the server at `addr` for `seconds`; client `k`
/// sends `requests[k % requests.len()]` over and over.
pub async fn run_load(addr: SocketAddr, requests: &[proto::ComputeTargetRequest], clients: usize, seconds: f64) -> LoadReport {
    let served = Arc::new(AtomicU64::new(0));
    let shed = Arc::new(AtomicU64::new(0));
    let errors = Arc::new(AtomicU64::new(0));
    let end = Instant::now() + Duration::from_secs_f64(seconds);
    let mut tasks = Vec::new();
    for k in 0..clients {
        let request = requests[k % requests.len()].clone();
        let (served, shed, errors) = (served.clone(), shed.clone(), errors.clone());
        tasks.push(tokio::spawn(async move {
            let channel = tonic::transport::Channel::from_shared(format!("http://{addr}")).unwrap().connect().await.expect("connect");
            let mut client = ActiveLoopClosureClient::new(channel)
                .max_decoding_message_size(alc::server::MAX_MESSAGE_BYTES)
                .max_encoding_message_size(alc::server::MAX_MESSAGE_BYTES);
            let mut latencies = Vec::new();
            let mut backoff = Duration::from_millis(1);
            while Instant::now() < end {
                let started = Instant::now();
                match client.compute_target(request.clone()).await {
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
    let mut latencies_ms = Vec::new();
    for t in tasks {
        latencies_ms.extend(t.await.expect("client"));
    }
    latencies_ms.sort_by(f64::total_cmp);
    LoadReport {
        served: served.load(Ordering::Relaxed),
        shed: shed.load(Ordering::Relaxed),
        errors: errors.load(Ordering::Relaxed),
        latencies_ms,
        seconds,
    }
}
