//! `alc-server`: the active loop closure planning service over gRPC.

use clap::Parser;

#[cfg(all(feature = "jemalloc", feature = "mimalloc"))]
compile_error!("choose one global allocator: feature `jemalloc` or `mimalloc`");

#[cfg(feature = "jemalloc")]
#[global_allocator]
static ALLOCATOR: tikv_jemallocator::Jemalloc = tikv_jemallocator::Jemalloc;

#[cfg(feature = "mimalloc")]
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;
use std::net::SocketAddr;
use std::process::ExitCode;
use std::time::Duration;

/// Serves alc.v1.ActiveLoopClosure (ComputeTarget, ShouldTrigger) with gRPC
/// health checking and reflection.
#[derive(Debug, Parser)]
#[command(name = "alc-server", version, about)]
struct Args {
    /// Address to listen on; port 0 picks a free port.
    #[arg(long, env = "ALC_LISTEN", default_value = "[::]:50051")]
    listen: SocketAddr,

    /// Seconds to let in-flight requests finish after SIGINT/SIGTERM before
    /// exiting anyway.
    #[arg(long, env = "ALC_GRACE_PERIOD", default_value_t = 10.0, value_parser = parse_seconds)]
    grace_period: f64,

    /// Threads of the async runtime (network, protocol); planning runs on
    /// separate blocking threads. Default: the number of CPUs.
    #[arg(long, env = "ALC_WORKER_THREADS", value_parser = clap::value_parser!(u32).range(1..=1024))]
    worker_threads: Option<u32>,

    /// Planning requests computed at once. Default: the number of CPUs.
    #[arg(long, env = "ALC_MAX_JOBS", value_parser = clap::value_parser!(u32).range(1..=4096))]
    max_jobs: Option<u32>,

    /// Planning requests that may wait for a free job slot; when the queue
    /// is full, requests are refused at once with RESOURCE_EXHAUSTED.
    /// Default: twice --max-jobs. 0: never wait.
    #[arg(long, env = "ALC_QUEUE", value_parser = clap::value_parser!(u32).range(0..=1_000_000))]
    queue: Option<u32>,

    /// Largest request or response, bytes.
    #[arg(long, env = "ALC_MAX_MESSAGE_BYTES", default_value_t = alc::server::MAX_MESSAGE_BYTES as u64,
          value_parser = clap::value_parser!(u64).range(1024..=(1u64 << 31)))]
    max_message_bytes: u64,

    /// Most grid cells (width × height) per request; larger maps get
    /// RESOURCE_EXHAUSTED before any work.
    #[arg(long, env = "ALC_MAX_GRID_CELLS", default_value_t = alc::api::Limits::default().max_grid_cells)]
    max_grid_cells: u64,

    /// Most keyframes per request; larger graphs get RESOURCE_EXHAUSTED
    /// before any work.
    #[arg(long, env = "ALC_MAX_KEYFRAMES", default_value_t = alc::api::Limits::default().max_keyframes)]
    max_keyframes: usize,

    /// Most edges per request; more get RESOURCE_EXHAUSTED before any work.
    #[arg(long, env = "ALC_MAX_EDGES", default_value_t = alc::api::Limits::default().max_edges)]
    max_edges: usize,

    /// Most lighthouses per request; more get RESOURCE_EXHAUSTED before any
    /// work.
    #[arg(long, env = "ALC_MAX_LIGHTHOUSES", default_value_t = alc::api::Limits::default().max_lighthouses)]
    max_lighthouses: usize,

    /// Most keyframe ids one lighthouse may name; more get
    /// RESOURCE_EXHAUSTED before any work.
    #[arg(long, env = "ALC_MAX_LIGHTHOUSE_KEYFRAMES", default_value_t = alc::api::Limits::default().max_lighthouse_keyframes)]
    max_lighthouse_keyframes: usize,

    /// Most candidates (lighthouses plus qualifying seeds) per request;
    /// more get RESOURCE_EXHAUSTED after the graph distances, before any
    /// cluster is built.
    #[arg(long, env = "ALC_MAX_CANDIDATES", default_value_t = alc::api::Limits::default().max_candidates)]
    max_candidates: usize,

    /// Most cluster members over all candidates of a request (4 bytes
    /// each); construction stops with RESOURCE_EXHAUSTED as soon as the
    /// count passes it, before any search.
    #[arg(long, env = "ALC_MAX_CLUSTER_MEMBERS", default_value_t = alc::api::Limits::default().max_cluster_members)]
    max_cluster_members: usize,

    /// Member keyframe ids listed per candidate in a response
    /// (`member_count` always gives the full count).
    #[arg(long, env = "ALC_MAX_MEMBER_IDS", default_value_t = alc::api::Limits::default().max_member_ids)]
    max_member_ids: usize,

    /// Most attempts a CalibrateLoopClosure request may carry; more is
    /// refused (RESOURCE_EXHAUSTED) before any work.
    #[arg(long, env = "ALC_MAX_ATTEMPTS", default_value_t = alc::api::Limits::default().max_attempts)]
    max_attempts: usize,

    /// Most members over all attempts of a CalibrateLoopClosure request
    /// (each costs one term in every step of the fit).
    #[arg(long, env = "ALC_MAX_ATTEMPT_MEMBERS", default_value_t = alc::api::Limits::default().max_attempt_members)]
    max_attempt_members: usize,

    /// Working memory that the requests in flight may reserve together
    /// (bytes, or with a KiB/MiB/GiB suffix). A request waits while others
    /// hold the budget, and is refused (RESOURCE_EXHAUSTED) if its estimate
    /// alone is larger. Default: 3/4 of the cgroup memory limit, or of the
    /// machine's memory.
    #[arg(long, env = "ALC_MAX_MEMORY", value_parser = parse_bytes)]
    max_memory: Option<u64>,

    /// Bytes of recent maps kept for requests that refer to them by digest
    /// (map_update), least recently used first out; each map counts 3 bytes
    /// per cell (its cells and up to two sets of inflated tiles). 0 keeps
    /// none: every reference is answered FAILED_PRECONDITION (MAP_NOT_FOUND)
    /// and clients send full maps. Default: 256 MiB, or 1/16 of the cgroup
    /// memory limit (else of the machine's memory) when less.
    #[arg(long, env = "ALC_MAP_CACHE_BYTES", value_parser = parse_bytes_or_zero)]
    map_cache_bytes: Option<u64>,

    /// Bytes of recent graph states (keyframes, edges, lighthouses) kept
    /// likewise for graph_update. Same default.
    #[arg(long, env = "ALC_GRAPH_CACHE_BYTES", value_parser = parse_bytes_or_zero)]
    graph_cache_bytes: Option<u64>,

    /// Most rectangles one map_update may carry; more get
    /// RESOURCE_EXHAUSTED before any work.
    #[arg(long, env = "ALC_MAX_MAP_PATCHES", default_value_t = alc::api::Limits::default().max_map_patches)]
    max_map_patches: usize,

    /// Instead of serving: ask the server at --health-listen, or else at
    /// --listen (a wildcard address means this host), whether it is
    /// SERVING, by the gRPC health protocol in plaintext, and exit 0 if so,
    /// 1 if not. For container health checks.
    #[arg(long)]
    health_check: bool,

    /// Also serve the gRPC health service alone on this address, always in
    /// plaintext, for probes that cannot speak TLS (Kubernetes' gRPC
    /// probes). Default: health only on --listen.
    #[arg(long, env = "ALC_HEALTH_LISTEN")]
    health_listen: Option<SocketAddr>,

    /// PEM certificate chain: serve TLS (needs --tls-key).
    #[arg(long, env = "ALC_TLS_CERT", requires = "tls_key")]
    tls_cert: Option<std::path::PathBuf>,

    /// PEM private key of --tls-cert.
    #[arg(long, env = "ALC_TLS_KEY", requires = "tls_cert")]
    tls_key: Option<std::path::PathBuf>,

    /// PEM CA certificate: mutual TLS, clients must present a certificate
    /// it signed (needs --tls-cert).
    #[arg(long, env = "ALC_TLS_CLIENT_CA", requires = "tls_cert")]
    tls_client_ca: Option<std::path::PathBuf>,

    /// File holding a bearer token: planning calls must send
    /// `authorization: Bearer <token>` (health and reflection stay open).
    /// Leading and trailing whitespace in the file is ignored. Several
    /// tokens, one per line, admit several tenants: each token's cached
    /// maps and graphs are its own.
    #[arg(long, env = "ALC_AUTH_TOKEN_FILE")]
    auth_token_file: Option<std::path::PathBuf>,

    /// Serve Prometheus metrics (`GET /metrics`, plain HTTP) on this
    /// address. Default: no metrics endpoint.
    #[arg(long, env = "ALC_METRICS_LISTEN")]
    metrics_listen: Option<SocketAddr>,

    /// Log format on stderr: `text` for people, `json` (one object per
    /// line, with the request span's fields) for log collectors.
    #[arg(long, env = "ALC_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text)]
    log_format: LogFormat,

    /// Deadline, seconds, of requests whose client sets none (a shorter
    /// client deadline wins). 0: none.
    #[arg(long, env = "ALC_DEFAULT_DEADLINE", default_value_t = 60.0, value_parser = parse_seconds)]
    default_deadline: f64,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
enum LogFormat {
    Text,
    Json,
}

fn parse_seconds(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v >= 0.0 => Ok(v),
        _ => Err(format!("expected a number of seconds >= 0, got {s:?}")),
    }
}

/// Bytes, optionally with a binary suffix: `1048576`, `512MiB`, `2GiB`.
fn parse_bytes(s: &str) -> Result<u64, String> {
    match parse_bytes_or_zero(s)? {
        0 => Err(format!("expected bytes > 0 such as 1048576, 512MiB or 2GiB, got {s:?}")),
        v => Ok(v),
    }
}

/// [`parse_bytes`] that also takes 0 (a cache that keeps nothing).
fn parse_bytes_or_zero(s: &str) -> Result<u64, String> {
    let t = s.trim();
    let (digits, unit) = match t.find(|c: char| !c.is_ascii_digit()) {
        Some(i) => t.split_at(i),
        None => (t, ""),
    };
    let scale: u64 = match unit.trim() {
        "" | "B" => 1,
        "KiB" | "K" => 1 << 10,
        "MiB" | "M" => 1 << 20,
        "GiB" | "G" => 1 << 30,
        "TiB" | "T" => 1 << 40,
        _ => return Err(format!("expected bytes such as 1048576, 512MiB or 2GiB, got {s:?}")),
    };
    digits
        .parse::<u64>()
        .ok()
        .and_then(|v| v.checked_mul(scale))
        .ok_or_else(|| format!("expected bytes such as 1048576, 512MiB or 2GiB, got {s:?}"))
}

fn main() -> ExitCode {
    let args = Args::parse();
    let mut runtime = tokio::runtime::Builder::new_multi_thread();
    runtime.enable_all();
    if let Some(n) = args.worker_threads {
        runtime.worker_threads(n as usize);
    }
    let defaults = alc::server::ServerConfig::default();
    let jobs = args.max_jobs.map_or(defaults.max_concurrent_jobs, |n| n as usize);
    // Planning runs on the blocking pool; the job limit bounds it, and a
    // few more threads leave room for the runtime's own blocking work.
    runtime.max_blocking_threads(jobs + 4);
    let runtime = match runtime.build() {
        Ok(r) => r,
        Err(e) => {
            eprintln!("alc-server: cannot start the runtime: {e}");
            return ExitCode::FAILURE;
        }
    };
    let read = |what: &str, path: &std::path::Path| {
        std::fs::read(path).map_err(|e| format!("alc-server: cannot read the {what} {}: {e}", path.display()))
    };
    let secrets = (|| -> Result<_, String> {
        let tls = match (&args.tls_cert, &args.tls_key) {
            (Some(cert), Some(key)) => Some(alc::server::TlsFiles {
                cert: read("TLS certificate", cert)?,
                key: read("TLS key", key)?,
                client_ca: args.tls_client_ca.as_deref().map(|p| read("client CA", p)).transpose()?,
            }),
            _ => None,
        };
        let token = match &args.auth_token_file {
            Some(p) => {
                let t = String::from_utf8(read("auth token file", p)?)
                    .map_err(|_| format!("alc-server: the auth token file {} is not UTF-8", p.display()))?;
                let t = t.trim().to_string();
                if t.is_empty() {
                    return Err(format!("alc-server: the auth token file {} is empty", p.display()));
                }
                Some(t)
            }
            None => None,
        };
        Ok((tls, token))
    })();
    let (tls, auth_token) = match secrets {
        Ok(s) => s,
        Err(e) => {
            eprintln!("{e}");
            return ExitCode::FAILURE;
        }
    };
    let config = alc::server::ServerConfig {
        tls,
        auth_token,
        max_concurrent_jobs: jobs,
        queue: args.queue.map_or(2 * jobs, |n| n as usize),
        max_message_bytes: args.max_message_bytes as usize,
        default_deadline: (args.default_deadline > 0.0).then(|| Duration::from_secs_f64(args.default_deadline)),
        limits: alc::api::Limits {
            max_grid_cells: args.max_grid_cells,
            max_keyframes: args.max_keyframes,
            max_edges: args.max_edges,
            max_lighthouses: args.max_lighthouses,
            max_map_patches: args.max_map_patches,
            max_lighthouse_keyframes: args.max_lighthouse_keyframes,
            max_candidates: args.max_candidates,
            max_cluster_members: args.max_cluster_members,
            max_member_ids: args.max_member_ids,
            max_response_bytes: args.max_message_bytes as usize,
            max_attempts: args.max_attempts,
            max_attempt_members: args.max_attempt_members,
        },
        max_memory: args.max_memory.unwrap_or_else(alc::api::MemoryBudget::default_bytes),
        map_cache_bytes: args.map_cache_bytes.unwrap_or_else(alc::api::state::StateCache::default_bytes),
        graph_cache_bytes: args.graph_cache_bytes.unwrap_or_else(alc::api::state::StateCache::default_bytes),
        metrics: alc::metrics::Metrics::new(),
    };
    if args.health_check {
        return runtime.block_on(health_check(args.health_listen.unwrap_or(args.listen), args.health_listen.is_none() && args.tls_cert.is_some()));
    }
    // This machine's pace of the factorization steps that cannot be
    // interrupted, timed before the server listens (a fraction of a
    // second), so that a step which would end after its call's deadline is
    // refused before it starts, from the first call on.
    {
        use alc_core::covariance::{pace::Pace, pace_calibration};
        pace_calibration::calibrate(Pace::global());
    }
    runtime.block_on(run(args, config))
}

async fn health_check(listen: SocketAddr, tls_only: bool) -> ExitCode {
    use tonic_health::pb::{HealthCheckRequest, health_check_response::ServingStatus, health_client::HealthClient};
    let mut addr = listen;
    if addr.ip().is_unspecified() {
        addr.set_ip(if addr.is_ipv6() { std::net::Ipv6Addr::LOCALHOST.into() } else { std::net::Ipv4Addr::LOCALHOST.into() });
    }
    let check = async {
        let channel = tonic::transport::Endpoint::from_shared(format!("http://{addr}"))?.connect().await?;
        let request = HealthCheckRequest { service: alc::server::SERVICE_NAME.into() };
        let status = HealthClient::new(channel).check(request).await?.into_inner().status;
        Ok::<bool, Box<dyn std::error::Error>>(status == ServingStatus::Serving as i32)
    };
    match tokio::time::timeout(Duration::from_secs(3), check).await {
        Ok(Ok(true)) => ExitCode::SUCCESS,
        Ok(Ok(false)) => {
            eprintln!("alc-server at {addr} is not serving");
            ExitCode::FAILURE
        }
        Ok(Err(e)) => {
            eprintln!("alc-server at {addr}: health check failed: {e}");
            if tls_only {
                eprintln!("the server serves TLS there and --health-check speaks plaintext: set --health-listen (ALC_HEALTH_LISTEN) on both");
            }
            ExitCode::FAILURE
        }
        Err(_) => {
            eprintln!("alc-server at {addr}: no answer within 3 s");
            ExitCode::FAILURE
        }
    }
}

async fn run(args: Args, config: alc::server::ServerConfig) -> ExitCode {
    let filter = tracing_subscriber::EnvFilter::try_from_env("ALC_LOG").unwrap_or_else(|_| "info".into());
    let logs = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr);
    match args.log_format {
        LogFormat::Text => logs.with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr())).init(),
        LogFormat::Json => logs.json().with_current_span(true).init(),
    }
    let (listener, addr) = match alc::server::bind(args.listen).await {
        Ok(bound) => bound,
        Err(e) => {
            tracing::error!("cannot listen on {}: {e}", args.listen);
            return ExitCode::FAILURE;
        }
    };
    tracing::info!(
        jobs = config.max_concurrent_jobs,
        queue = config.queue,
        max_message_bytes = config.max_message_bytes,
        max_grid_cells = config.limits.max_grid_cells,
        max_keyframes = config.limits.max_keyframes,
        default_deadline_seconds = config.default_deadline.map_or(0.0, |d| d.as_secs_f64()),
        "configuration"
    );
    // Alone on its line: scripts and tests read the address from it.
    tracing::info!("alc-server listening on {addr}");
    if let Some(metrics_addr) = args.metrics_listen {
        match tokio::net::TcpListener::bind(metrics_addr).await {
            Ok(l) => {
                let local = l.local_addr().map_or_else(|_| metrics_addr.to_string(), |a| a.to_string());
                tracing::info!("metrics on http://{local}/metrics");
                let metrics = config.metrics.clone();
                tokio::spawn(async move {
                    if let Err(e) = alc::metrics::serve(metrics, l, std::future::pending()).await {
                        tracing::error!("metrics endpoint failed: {e}");
                    }
                });
            }
            Err(e) => {
                tracing::error!("cannot listen for metrics on {metrics_addr}: {e}");
                return ExitCode::FAILURE;
            }
        }
    }
    let health_listener = match args.health_listen {
        Some(a) => match alc::server::bind(a).await {
            Ok((l, local)) => {
                tracing::info!("plaintext health service on {local}");
                Some(l)
            }
            Err(e) => {
                tracing::error!("cannot listen for health checks on {a}: {e}");
                return ExitCode::FAILURE;
            }
        },
        None => None,
    };
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let mut server = tokio::spawn(async move {
        alc::server::serve_with_health(listener, health_listener, &config, async {
            let _ = stopped.await;
        })
        .await
    });
    let finished = tokio::select! {
        r = &mut server => Some(r),
        () = alc::server::shutdown_signal() => None,
    };
    let result = match finished {
        Some(r) => r,
        None => {
            let _ = stop.send(());
            match tokio::time::timeout(Duration::from_secs_f64(args.grace_period), &mut server).await {
                Ok(r) => r,
                Err(_) => {
                    tracing::warn!("grace period of {} s over; exiting with requests still open", args.grace_period);
                    return ExitCode::SUCCESS;
                }
            }
        }
    };
    match result {
        Ok(Ok(())) => {
            tracing::info!("alc-server stopped");
            ExitCode::SUCCESS
        }
        Ok(Err(e)) => {
            tracing::error!("alc-server failed: {e}");
            ExitCode::FAILURE
        }
        Err(e) => {
            tracing::error!("alc-server task failed: {e}");
            ExitCode::FAILURE
        }
    }
}
