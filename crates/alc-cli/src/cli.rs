//! `alc`: the robot-side command line. Builds requests from the files a
//! robot already has (a g2o or TORO pose graph, a ROS map, optional
//! lighthouse and view score files), asks an alc server (or plans in this
//! process with `--local`), and prints the decision, writes the request
//! for grpcurl, or draws the decision as SVG.
//!
//! The binary (`src/main.rs`) is [`main`]; its flags, commands and
//! their unit tests live here, in the library, so that they are tested in
//! the library's test harness.

use alc_client::{Client, ClientConfig, ClientTls, RetryPolicy};
use alc_formats::{RequestFiles, requests as files};
use alc_wire::{self as proto, json};
use clap::{Args, Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

#[derive(Debug, Parser)]
#[command(name = "alc", version, about = "Active loop closure from the command line: ask an alc server where and when to close a loop")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Ask for the loop-closure target (ComputeTarget) and print it.
    Target {
        #[command(flatten)]
        inputs: Inputs,
        #[command(flatten)]
        server: Server,
        #[command(flatten)]
        output: Output,
    },
    /// Ask whether to go for a loop closure now (ShouldTrigger) and print
    /// the decision.
    Trigger {
        #[command(flatten)]
        inputs: Inputs,
        /// Seconds since the last loop closure (the trigger threshold falls
        /// with it, Sec. VI-A).
        #[arg(long, value_name = "SECONDS", value_parser = non_negative)]
        since: f64,
        #[command(flatten)]
        server: Server,
        #[command(flatten)]
        output: Output,
    },
    /// Write the request as proto3 JSON instead of sending it, for
    /// `grpcurl -d @ ... < FILE`.
    Request {
        #[command(flatten)]
        inputs: Inputs,
        /// Write a ShouldTriggerRequest with this many seconds since the
        /// last loop closure, instead of a ComputeTargetRequest.
        #[arg(long, value_name = "SECONDS", value_parser = non_negative)]
        since: Option<f64>,
        /// Where to write; stdout when omitted.
        #[arg(long, short, value_name = "FILE")]
        output: Option<PathBuf>,
    },
    /// Ask for the target and draw the decision as SVG or PNG (the paper's Fig. 2):
    /// map, pose graph, lighthouses, every candidate by reward, the target
    /// and its A* path.
    Render {
        #[command(flatten)]
        inputs: Inputs,
        #[command(flatten)]
        server: Server,
        /// The file to write: SVG, or PNG when it ends in `.png` (or with
        /// `--format png`).
        #[arg(long, short, value_name = "FILE")]
        output: PathBuf,
        /// Picture format. Default: from the extension of --output (`.png`
        /// is PNG, anything else SVG).
        #[arg(long, value_enum)]
        format: Option<PictureFormat>,
        /// Title printed above the picture.
        #[arg(long)]
        title: Option<String>,
        /// Longest side of the picture, pixels.
        #[arg(long, default_value_t = crate::render::RenderOptions::default().max_side_px)]
        size: u32,
    },
    /// Fit P_LC's parameters (c_v, c_l of Sec. V-B) to a robot's log of
    /// active loop-closure attempts (JSON Lines, see docs/calibration.md),
    /// print them with their intervals and diagnostics, and optionally draw
    /// the reliability diagram.
    Calibrate {
        /// The attempt log: one `{"members": [{"view_score": …, "l_minus": …}, …], "closed": …}` per line.
        attempts: PathBuf,
        /// The prior's centre for c_v (the parameters in use; the
        /// service's default).
        #[arg(long, default_value_t = 2.0)]
        view_score_gain: f64,
        /// The prior's centre for c_l, metres.
        #[arg(long, default_value_t = 30.0)]
        length_scale: f64,
        /// The prior's standard deviation of ln c_v and ln c_l.
        #[arg(long, default_value_t = 1.0)]
        log_sd: f64,
        /// Write the reliability diagram here (SVG, or PNG by the `.png`
        /// extension).
        #[arg(long)]
        plot: Option<PathBuf>,
    },
    /// Optimize a pose graph file (Levenberg–Marquardt on SE(2) or SE(3),
    /// the first FIXed or lowest-id vertex held fixed) and write it in the
    /// same format: only the vertices' poses change.
    Optimize {
        /// Pose graph: g2o (SE(2) or SE(3)) or TORO.
        #[arg(long, value_name = "FILE")]
        graph: PathBuf,
        /// Where to write the optimized graph; stdout when omitted.
        #[arg(long, short, value_name = "FILE")]
        output: Option<PathBuf>,
        /// Most Levenberg–Marquardt iterations.
        #[arg(long, default_value_t = OPTIMIZE_ITERATIONS, value_parser = clap::value_parser!(u32).range(1..=10_000))]
        max_iterations: u32,
    },
}

/// Iterations of `alc optimize` and `--optimize` unless told: the public
/// graphs' initial guesses converge in at most 20 (README).
const OPTIMIZE_ITERATIONS: u32 = 100;
/// `alc render --format`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum PictureFormat {
    /// SVG 1.1, with tooltips and element ids.
    Svg,
    /// PNG, rasterised from the SVG (text needs a system font).
    Png,
}

/// The files a request is built from.
#[derive(Debug, Args)]
struct Inputs {
    /// Pose graph: g2o (VERTEX_SE2/EDGE_SE2 or VERTEX_SE3:QUAT/EDGE_SE3:QUAT)
    /// or TORO (VERTEX2/EDGE2). Edges between consecutive ids are odometry,
    /// others loop closures.
    #[arg(long, value_name = "FILE")]
    graph: PathBuf,
    /// ROS map_server YAML (its image, PGM or PNG, is found relative to it).
    /// Without one, the plan is made on the graph alone: the travel cost
    /// l_M is the straight-line distance d (the paper's w100 experiment)
    /// and no path is returned.
    #[arg(long, value_name = "FILE")]
    map: Option<PathBuf>,
    /// Lighthouse file: one per line, `lighthouse_id keyframe_id...`.
    #[arg(long, value_name = "FILE")]
    lighthouses: Option<PathBuf>,
    /// View score file: one keyframe per line, `keyframe_id score` with the
    /// score in [0, 1].
    #[arg(long, value_name = "FILE")]
    view_scores: Option<PathBuf>,
    /// View score of keyframes the view score file does not list.
    #[arg(long, default_value_t = 1.0, value_parser = unit_interval)]
    view_score: f64,
    /// The robot's keyframe id. Default: the highest id that has a vertex
    /// record in the graph file (never a vertex chained from edges);
    /// required for a file of edges only.
    #[arg(long, value_name = "ID")]
    robot: Option<u64>,
    /// Planner parameters as proto3 JSON (alc.v1.PlannerParameters, e.g.
    /// `{"travelCostWeight": 0.5}`); the flags below override it.
    #[arg(long, value_name = "FILE")]
    params: Option<PathBuf>,
    /// Target search.
    #[arg(long, value_enum)]
    strategy: Option<Strategy>,
    /// Uncertainty measure ΔU.
    #[arg(long, value_enum)]
    metric: Option<Metric>,
    /// Robot radius, metres: obstacles are inflated by it for A*.
    #[arg(long, value_name = "METRES", value_parser = non_negative)]
    robot_radius: Option<f64>,
    /// Let paths cross unknown cells.
    #[arg(long)]
    allow_unknown: bool,
    /// Optimize the pose graph (as `alc optimize`) before planning on it.
    #[arg(long)]
    optimize: bool,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum Strategy {
    /// Incremental branch and bound on one shared search tree (default).
    Incremental,
    /// The paper's branch and bound (Alg. 2).
    BranchAndBound,
    /// A* to every candidate.
    Exhaustive,
    /// One Dijkstra sweep from the robot.
    DijkstraSweep,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum Metric {
    /// Graph distance (Sec. V-C).
    Distance,
    /// Neighbor D-optimality (covariance recovery).
    NeighborDOpt,
}

/// Where the request goes.
#[derive(Debug, Args)]
struct Server {
    /// The alc server: host:port or http://host:port (plaintext), or
    /// https://host:port for TLS.
    #[arg(long, env = "ALC_SERVER", default_value = alc_client::DEFAULT_SERVER)]
    server: String,
    /// Plan in this process instead of asking a server, within the limits
    /// below (the --max-* flags, the defaults of alc-server's).
    #[arg(long, conflicts_with_all = ["ca", "cert", "token_file"])]
    local: bool,
    #[command(flatten)]
    limits: LocalLimits,
    /// PEM CA certificate the server's certificate must be signed by.
    #[arg(long, env = "ALC_CA", value_name = "FILE")]
    ca: Option<PathBuf>,
    /// PEM client certificate, for mutual TLS (needs --key).
    #[arg(long, env = "ALC_CERT", value_name = "FILE", requires = "key")]
    cert: Option<PathBuf>,
    /// PEM key of --cert.
    #[arg(long, env = "ALC_KEY", value_name = "FILE", requires = "cert")]
    key: Option<PathBuf>,
    /// File holding the server's bearer token.
    #[arg(long, env = "ALC_TOKEN_FILE", value_name = "FILE")]
    token_file: Option<PathBuf>,
    /// Deadline of each try, seconds.
    #[arg(long, default_value_t = 60.0, value_parser = positive)]
    timeout: f64,
    /// Tries in all when the server is unavailable or overloaded (1: no
    /// retry); waits 10 ms, doubling, at most 1 s between tries.
    #[arg(long, default_value_t = RetryPolicy::default().max_attempts, value_parser = clap::value_parser!(u32).range(1..=100))]
    attempts: u32,
    /// How the request is compressed on the wire (the response comes back
    /// the same way).
    #[arg(long, env = "ALC_COMPRESSION", value_enum, default_value_t = WireCompression::Zstd)]
    compression: WireCompression,
}

/// What `--local` plans, by the names and defaults of alc-server's flags
/// so that a refusal names a flag of `alc`. Nothing goes over a wire, so
/// there is no message size limit.
#[derive(Debug, Args)]
struct LocalLimits {
    /// With --local: most map cells (width × height).
    #[arg(long, requires = "local", default_value_t = server_limits().max_grid_cells)]
    max_grid_cells: u64,
    /// With --local: most keyframes in the graph.
    #[arg(long, requires = "local", default_value_t = server_limits().max_keyframes)]
    max_keyframes: usize,
    /// With --local: most edges in the graph.
    #[arg(long, requires = "local", default_value_t = server_limits().max_edges)]
    max_edges: usize,
    /// With --local: most lighthouses.
    #[arg(long, requires = "local", default_value_t = server_limits().max_lighthouses)]
    max_lighthouses: usize,
    /// With --local: most keyframe ids of one lighthouse.
    #[arg(long, requires = "local", default_value_t = server_limits().max_lighthouse_keyframes)]
    max_lighthouse_keyframes: usize,
    /// With --local: most candidates that pass the filters of Alg. 1.
    #[arg(long, requires = "local", default_value_t = server_limits().max_candidates)]
    max_candidates: usize,
    /// With --local: most cluster members over all candidates.
    #[arg(long, requires = "local", default_value_t = server_limits().max_cluster_members)]
    max_cluster_members: usize,
    /// With --local: member ids listed per candidate.
    #[arg(long, requires = "local", default_value_t = server_limits().max_member_ids)]
    max_member_ids: usize,
    /// With --local: working memory for planning, bytes or with a
    /// KiB/MiB/GiB suffix. Default: 3/4 of the cgroup memory limit, or of
    /// the machine's memory.
    #[arg(long, requires = "local", value_parser = bytes)]
    max_memory: Option<u64>,
}

/// alc-server's default limits.
fn server_limits() -> alc::api::Limits {
    alc::api::Limits::default()
}

impl LocalLimits {
    /// The in-process service these limits bound.
    fn service(&self) -> alc::api::AlcService {
        let limits = alc::api::Limits {
            max_grid_cells: self.max_grid_cells,
            max_keyframes: self.max_keyframes,
            max_edges: self.max_edges,
            max_lighthouses: self.max_lighthouses,
            max_lighthouse_keyframes: self.max_lighthouse_keyframes,
            max_candidates: self.max_candidates,
            max_cluster_members: self.max_cluster_members,
            max_member_ids: self.max_member_ids,
            max_response_bytes: usize::MAX,
            ..server_limits()
        };
        let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
        let memory = self.max_memory.unwrap_or_else(alc::api::MemoryBudget::default_bytes);
        alc::api::AlcService::with_resources(limits, cpus, memory)
    }
}

/// `--compression`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum WireCompression {
    /// zstd (default): the best ratio for maps and pose graphs.
    Zstd,
    /// gzip, for servers or proxies without zstd.
    Gzip,
    /// Uncompressed.
    None,
}

#[derive(Debug, Args)]
struct Output {
    /// Print the response as proto3 JSON instead of a table: canonical
    /// names (lowerCamelCase, as grpcurl prints them), fields without
    /// presence also at their defaults.
    #[arg(long)]
    json: bool,
    /// List every candidate, not only the ten best.
    #[arg(long)]
    all: bool,
}

fn parse_f64(s: &str) -> Result<f64, String> {
    s.parse::<f64>().ok().filter(|v| v.is_finite()).ok_or_else(|| format!("expected a number, got {s:?}"))
}

fn non_negative(s: &str) -> Result<f64, String> {
    parse_f64(s).and_then(|v| if v >= 0.0 { Ok(v) } else { Err(format!("expected a number >= 0, got {s}")) })
}

fn positive(s: &str) -> Result<f64, String> {
    parse_f64(s).and_then(|v| if v > 0.0 { Ok(v) } else { Err(format!("expected a number > 0, got {s}")) })
}

fn unit_interval(s: &str) -> Result<f64, String> {
    parse_f64(s).and_then(|v| if (0.0..=1.0).contains(&v) { Ok(v) } else { Err(format!("expected a number in [0, 1], got {s}")) })
}

/// A byte count: digits with an optional B, KiB, MiB, GiB or TiB suffix.
fn bytes(s: &str) -> Result<u64, String> {
    let split = s.find(|c: char| !c.is_ascii_digit()).unwrap_or(s.len());
    let (digits, unit) = s.split_at(split);
    let shift = match unit {
        "" | "B" => 0,
        "KiB" => 10,
        "MiB" => 20,
        "GiB" => 30,
        "TiB" => 40,
        _ => return Err(format!("expected bytes such as 1048576, 512MiB or 2GiB, got {s:?}")),
    };
    digits
        .parse::<u64>()
        .ok()
        .and_then(|v| v.checked_mul(1 << shift))
        .filter(|&v| v > 0)
        .ok_or_else(|| format!("expected bytes > 0 such as 1048576, 512MiB or 2GiB, got {s:?}"))
}

/// The `alc` command line: parses the arguments and runs the command.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    let runtime = match tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build() {
        Ok(r) => r,
        Err(e) => {
            eprintln!("alc: cannot start the runtime: {e}");
            return ExitCode::FAILURE;
        }
    };
    match runtime.block_on(run(cli.command)) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("alc: {e}");
            ExitCode::FAILURE
        }
    }
}

/// A spinner on stderr while a long step runs; drawn only on a terminal.
fn step(message: String) -> ProgressBar {
    let bar = ProgressBar::new_spinner().with_message(message);
    bar.set_style(ProgressStyle::with_template("{spinner} {msg} {elapsed}").unwrap_or_else(|_| ProgressStyle::default_spinner()));
    bar.enable_steady_tick(Duration::from_millis(100));
    bar
}

impl Inputs {
    fn request_files(&self) -> Result<RequestFiles, String> {
        let mut parameters: Option<proto::PlannerParameters> = match &self.params {
            Some(p) => Some(files::read_json(p, "alc.v1.PlannerParameters").map_err(|e| e.to_string())?),
            None => None,
        };
        if let Some(s) = self.strategy {
            parameters.get_or_insert_with(Default::default).strategy = match s {
                Strategy::Incremental => proto::SelectionStrategy::IncrementalBranchAndBound,
                Strategy::BranchAndBound => proto::SelectionStrategy::BranchAndBound,
                Strategy::Exhaustive => proto::SelectionStrategy::Exhaustive,
                Strategy::DijkstraSweep => proto::SelectionStrategy::DijkstraSweep,
            } as i32;
        }
        if let Some(m) = self.metric {
            parameters.get_or_insert_with(Default::default).metric = match m {
                Metric::Distance => proto::UncertaintyMetric::Distance,
                Metric::NeighborDOpt => proto::UncertaintyMetric::NeighborDOpt,
            } as i32;
        }
        let traversability = (self.robot_radius.is_some() || self.allow_unknown).then(|| proto::Traversability {
            robot_radius: self.robot_radius,
            allow_unknown: self.allow_unknown.then_some(true),
            ..Default::default()
        });
        Ok(RequestFiles {
            graph: self.graph.clone(),
            map: self.map.clone(),
            lighthouses: self.lighthouses.clone(),
            view_scores: self.view_scores.clone(),
            default_view_score: self.view_score,
            robot_keyframe: self.robot,
            traversability,
            parameters,
        })
    }

    /// Reads the files, with a spinner for big ones.
    async fn compute_target_request(&self) -> Result<proto::ComputeTargetRequest, String> {
        let files = self.request_files()?;
        let bar = step(match &self.map {
            Some(map) => format!("reading {} and {}", self.graph.display(), map.display()),
            None => format!("reading {}", self.graph.display()),
        });
        let optimize = self.optimize;
        let request = tokio::task::spawn_blocking(move || {
            if optimize { optimized_request(&files) } else { files.compute_target_request().map_err(|e| e.to_string()) }
        })
        .await
        .map_err(|e| format!("reading the files failed: {e}"))?;
        bar.finish_and_clear();
        request
    }
}

/// `--optimize`: the request from the files, with the graph optimized.
fn optimized_request(files: &RequestFiles) -> Result<proto::ComputeTargetRequest, String> {
    let name = files.graph.display().to_string();
    let mut graph = alc_formats::read_graph(&files.graph).map_err(|e| e.to_string())?;
    let options = alc_optimize::OptimizeOptions { max_iterations: OPTIMIZE_ITERATIONS as usize, ..Default::default() };
    let summary = crate::optimize::optimize_graph(&mut graph, &name, &options)?;
    eprintln!("alc: {}", crate::optimize::describe(&name, &summary));
    let grid = files.map.as_deref().map(alc_formats::ros_map::read_ros_map).transpose().map_err(|e| e.to_string())?;
    files.request_from(&graph, grid.as_ref()).map_err(|e| e.to_string())
}

/// Prints the consistency warning, if any, to stderr.
fn warn_consistency(c: Option<&proto::GraphConsistency>) {
    if let Some(w) = crate::table::consistency_warning(c) {
        eprintln!("alc: {w}");
    }
}

fn read(what: &str, path: &Path) -> Result<Vec<u8>, String> {
    std::fs::read(path).map_err(|e| format!("{}: cannot read the {what}: {e}", path.display()))
}

impl Server {
    async fn client(&self) -> Result<Client, String> {
        let mut config = ClientConfig::new(self.server.clone());
        config.timeout = Some(Duration::from_secs_f64(self.timeout));
        config.retry.max_attempts = self.attempts;
        config.compression = match self.compression {
            WireCompression::Zstd => Some(alc_client::Compression::Zstd),
            WireCompression::Gzip => Some(alc_client::Compression::Gzip),
            WireCompression::None => None,
        };
        if self.ca.is_some() || self.cert.is_some() {
            config.tls = Some(ClientTls {
                ca: self.ca.as_deref().map(|p| read("CA certificate", p)).transpose()?,
                identity: match (&self.cert, &self.key) {
                    (Some(c), Some(k)) => Some((read("client certificate", c)?, read("client key", k)?)),
                    _ => None,
                },
                domain: None,
            });
        }
        if let Some(p) = &self.token_file {
            let token = String::from_utf8(read("token file", p)?).map_err(|_| format!("{}: the token file is not UTF-8", p.display()))?;
            config.token = Some(token.trim().to_string());
        }
        Client::connect(config).await.map_err(|e| e.to_string())
    }

    fn explain(&self, status: tonic::Status) -> String {
        let code = format!("{:?}", status.code());
        let hint = match status.code() {
            tonic::Code::Unavailable => format!(" (is alc-server running at {}? start it with `cargo run --release --bin alc-server`)", self.server),
            tonic::Code::Unauthenticated => " (pass the token with --token-file)".into(),
            _ => String::new(),
        };
        format!("server {}: {code}: {}{hint}", self.server, status.message())
    }

    /// One call: to the server, or with `--local` to the service in this
    /// process, with a spinner meanwhile.
    async fn ask<M, T>(
        &self,
        request: M,
        local: impl AsyncFnOnce(alc::api::AlcService, tonic::Request<M>) -> Result<tonic::Response<T>, tonic::Status>,
        remote: impl AsyncFnOnce(Client, M) -> Result<T, tonic::Status>,
    ) -> Result<T, String> {
        let bar = step(if self.local { "planning".into() } else { format!("asking {}", self.server) });
        let result = if self.local {
            local(self.limits.service(), tonic::Request::new(request)).await.map(|r| r.into_inner()).map_err(|s| format!("{:?}: {}", s.code(), s.message()))
        } else {
            remote(self.client().await?, request).await.map_err(|s| self.explain(s))
        };
        bar.finish_and_clear();
        result
    }

    /// ComputeTarget on the server, or in this process with `--local`.
    async fn compute_target(&self, request: proto::ComputeTargetRequest) -> Result<proto::ComputeTargetResponse, String> {
        use proto::active_loop_closure_server::ActiveLoopClosure;
        self.ask(request, async |s, r| s.compute_target(r).await, async |mut c, r| c.compute_target(r).await).await
    }

    /// ShouldTrigger on the server, or in this process with `--local`.
    async fn should_trigger(&self, request: proto::ShouldTriggerRequest) -> Result<proto::ShouldTriggerResponse, String> {
        use proto::active_loop_closure_server::ActiveLoopClosure;
        self.ask(request, async |s, r| s.should_trigger(r).await, async |mut c, r| c.should_trigger(r).await).await
    }
}

fn write_output(path: Option<&Path>, text: &str) -> Result<(), String> {
    match path {
        Some(p) => std::fs::write(p, text).map_err(|e| format!("{}: cannot write: {e}", p.display())),
        None => {
            use std::io::Write;
            let mut out = std::io::stdout().lock();
            out.write_all(text.as_bytes()).and_then(|()| out.flush()).map_err(|e| format!("stdout: {e}"))
        }
    }
}

async fn run(command: Command) -> Result<(), String> {
    match command {
        Command::Target { inputs, server, output } => {
            let response = server.compute_target(inputs.compute_target_request().await?).await?;
            warn_consistency(response.consistency.as_ref());
            let text = if output.json {
                crate::to_json(&response, "alc.v1.ComputeTargetResponse") + "\n"
            } else {
                crate::table::target(&response, output.all)
            };
            write_output(None, &text)
        }
        Command::Trigger { inputs, since, server, output } => {
            let request = inputs.compute_target_request().await?.should_trigger_request(since);
            let response = server.should_trigger(request).await?;
            warn_consistency(response.plan.as_ref().and_then(|p| p.consistency.as_ref()));
            let text = if output.json {
                crate::to_json(&response, "alc.v1.ShouldTriggerResponse") + "\n"
            } else {
                crate::table::trigger(&response, output.all)
            };
            write_output(None, &text)
        }
        Command::Request { inputs, since, output } => {
            let request = inputs.compute_target_request().await?;
            let json = match since {
                Some(s) => json::to_json(&request.should_trigger_request(s), "alc.v1.ShouldTriggerRequest"),
                None => json::to_json(&request, "alc.v1.ComputeTargetRequest"),
            };
            write_output(output.as_deref(), &(json + "\n"))
        }
        Command::Render { inputs, server, output, format, title, size } => {
            let png = match format {
                Some(f) => f == PictureFormat::Png,
                None => output.extension().is_some_and(|e| e.eq_ignore_ascii_case("png")),
            };
            let request = inputs.compute_target_request().await?;
            let response = server.compute_target(request.clone()).await?;
            warn_consistency(response.consistency.as_ref());
            let bar = step(format!("drawing {}", output.display()));
            let options = crate::render::RenderOptions { max_side_px: size, title };
            let picture = crate::render::render_svg(&request, &response, &options).map_err(|e| e.to_string()).and_then(|svg| {
                if !png {
                    return Ok(svg.into_bytes());
                }
                let rasterizer = crate::png::Rasterizer::with_system_fonts();
                if rasterizer.font_count() == 0 {
                    eprintln!("alc: no system font found: the PNG has no text (install e.g. fonts-dejavu, or write SVG)");
                }
                rasterizer.png(&svg).map_err(|e| format!("{}: {e}", output.display()))
            });
            bar.finish_and_clear();
            std::fs::write(&output, picture?).map_err(|e| format!("{}: cannot write: {e}", output.display()))?;
            eprintln!("alc: wrote {}", output.display());
            Ok(())
        }
        Command::Calibrate { attempts, view_score_gain, length_scale, log_sd, plot } => {
            use crate::calibrate;
            let size = std::fs::metadata(&attempts).map_err(|e| format!("{}: {e}", attempts.display()))?.len();
            if size > calibrate::MAX_LOG_BYTES {
                return Err(format!("{}: {size} bytes, more than the {} an attempt log may have", attempts.display(), calibrate::MAX_LOG_BYTES));
            }
            let text = std::fs::read_to_string(&attempts).map_err(|e| format!("{}: {e}", attempts.display()))?;
            let log = calibrate::parse_attempts(&text).map_err(|e| format!("{}: {e}", attempts.display()))?;
            let prior = alc_core::calibration::Prior { view_score_gain, length_scale, log_sd };
            let calibration = alc_core::calibration::calibrate(&log, &prior, &alc_core::Cancel::new()).map_err(|e| match e {
                alc_core::calibration::CalibrationError::Invalid { field, message } => {
                    format!("--{}: {message}", field.trim_start_matches("prior.").replace('_', "-"))
                }
                other => other.to_string(),
            })?;
            print!("{}", calibrate::report(&log, &prior, &calibration));
            if let Some(out) = plot {
                let fit = &calibration.fit;
                let subtitle = format!("{} attempts; fitted c_v = {:.3}, c_l = {:.2} m", log.len(), fit.view_score_gain, fit.length_scale);
                let r = &calibration.recalibrated;
                let recalibrated = format!("recalibrated (a = {:.2}, b = {:.2}){}", r.recalibration.intercept, r.recalibration.slope, if calibration.model == alc_core::calibration::CalibrationModel::Recalibrated { ", chosen" } else { "" });
                let series: Vec<(&str, &[alc_core::calibration::ReliabilityBin])> = vec![("paper's family at the fit", &fit.reliability), (&recalibrated, &r.reliability)];
                let svg = calibrate::reliability_svg(&series, "P_LC reliability", &subtitle);
                let bytes = if out.extension().is_some_and(|e| e.eq_ignore_ascii_case("png")) {
                    crate::png::Rasterizer::with_system_fonts().png(&svg).map_err(|e| format!("{}: {e}", out.display()))?
                } else {
                    svg.into_bytes()
                };
                std::fs::write(&out, bytes).map_err(|e| format!("{}: cannot write: {e}", out.display()))?;
                eprintln!("alc: wrote {}", out.display());
            }
            Ok(())
        }
        Command::Optimize { graph, output, max_iterations } => {
            let name = graph.display().to_string();
            let bar = step(format!("optimizing {name}"));
            let done = tokio::task::spawn_blocking(move || -> Result<(String, String), String> {
                let text = String::from_utf8(read("pose graph", &graph)?).map_err(|_| format!("{name}: the pose graph is not UTF-8"))?;
                let mut file = alc_formats::parse_graph(&text, &name).map_err(|e| e.to_string())?;
                let options = alc_optimize::OptimizeOptions { max_iterations: max_iterations as usize, ..Default::default() };
                let summary = crate::optimize::optimize_graph(&mut file, &name, &options)?;
                Ok((crate::optimize::rewrite(&text, &file), crate::optimize::describe(&name, &summary)))
            })
            .await
            .map_err(|e| format!("optimizing failed: {e}"))?;
            bar.finish_and_clear();
            let (text, summary) = done?;
            eprintln!("alc: {summary}");
            write_output(output.as_deref(), &text)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    fn parse(args: &[&str]) -> Result<Cli, clap::Error> {
        let mut all = vec!["alc", "target", "--graph", "run.g2o", "--map", "map.yaml"];
        all.extend(args);
        Cli::try_parse_from(all)
    }

    fn server_of(args: &[&str]) -> Server {
        match parse(args).unwrap().command {
            Command::Target { server, .. } => server,
            other => panic!("{other:?}"),
        }
    }

    fn example<M: prost::Message + Default>(file: &str, name: &str) -> M {
        files::read_json(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/requests").join(file), name).unwrap()
    }

    /// Asserts that every `--max-…` flag `message` names is a flag of `alc target`.
    fn names_only_flags_of_alc(message: &str) {
        let cli = Cli::command();
        let target = cli.find_subcommand("target").unwrap();
        let named: Vec<&str> = message.split(|c: char| !(c.is_ascii_alphanumeric() || c == '-')).filter(|w| w.starts_with("--")).collect();
        assert!(!named.is_empty(), "the message names no flag: {message}");
        for flag in named {
            assert!(target.get_arguments().any(|a| a.get_long() == Some(&flag[2..])), "{flag} is not a flag of alc: {message}");
        }
    }

    #[tokio::test(flavor = "multi_thread")]
    async fn local_refuses_a_huge_site_naming_a_flag_alc_has() {
        // 250 m × 200 m at 5 cm: 5,000 × 4,000 = 20,000,000 cells, over
        // alc-server's default of 4096 × 4096.
        let mut request: proto::ComputeTargetRequest = example("compute_target.json", "alc.v1.ComputeTargetRequest");
        let map = request.map.as_mut().unwrap();
        (map.resolution, map.width, map.height) = (0.05, 5_000, 4_000);
        map.data = vec![0u8; 20_000_000];
        let e = server_of(&["--local"]).compute_target(request).await.unwrap_err();
        assert!(e.contains("20000000 cells") && e.contains("--max-grid-cells"), "{e}");
        names_only_flags_of_alc(&e);
        assert_eq!(server_of(&["--local"]).limits.max_grid_cells, server_limits().max_grid_cells, "the server's default");
    }

    #[tokio::test(flavor = "multi_thread")]
    async fn local_limits_are_alcs_flags_and_bound_the_local_plan() {
        let request: proto::ComputeTargetRequest = example("compute_target.json", "alc.v1.ComputeTargetRequest");
        assert!(server_of(&["--local"]).compute_target(request.clone()).await.is_ok(), "within the defaults");
        for (flag, value, says) in [
            ("--max-grid-cells", "100", "3840 cells"),
            ("--max-keyframes", "3", "keyframes is more than"),
            ("--max-edges", "3", "edges is more than"),
            ("--max-candidates", "1", "candidates pass the filters"),
            ("--max-cluster-members", "1", "cluster_radius"),
            ("--max-memory", "1KiB", "memory budget"),
        ] {
            let e = server_of(&["--local", flag, value]).compute_target(request.clone()).await.unwrap_err();
            assert!(e.contains("ResourceExhausted") && e.contains(says) && e.contains(flag), "{flag} {value}: {e}");
            names_only_flags_of_alc(&e);
        }
        let e = parse(&["--max-grid-cells", "100"]).unwrap_err();
        assert_eq!(e.kind(), clap::error::ErrorKind::MissingRequiredArgument, "a server's limits are its own: {e}");
        for bad in ["0", "12 MiB", "1.5GiB", "5PiB", "-1"] {
            assert!(bytes(bad).is_err(), "{bad}");
        }
        assert_eq!((bytes("512MiB"), bytes("1048576")), (Ok(512 << 20), Ok(1 << 20)));
    }

    #[tokio::test(flavor = "multi_thread")]
    async fn server_takes_host_port_and_urls_and_explains_nonsense() {
        let (listener, addr) = alc::server::bind("127.0.0.1:0".parse().unwrap()).await.unwrap();
        tokio::spawn(async move {
            let config = alc::server::ServerConfig::default();
            alc::server::serve_with(listener, &config, std::future::pending::<()>()).await
        });
        let request: proto::ShouldTriggerRequest = example("should_trigger.json", "alc.v1.ShouldTriggerRequest");
        for address in [addr.to_string(), format!("localhost:{}", addr.port()), format!("http://{addr}")] {
            let response = server_of(&["--server", &address]).should_trigger(request.clone()).await;
            assert!(response.is_ok(), "--server {address}: {response:?}");
        }
        for (address, says) in [("localhost", "no port"), ("ftp://localhost:50051", "unsupported scheme"), ("localhost:http", "port")] {
            let e = server_of(&["--server", address]).should_trigger(request.clone()).await.unwrap_err();
            assert!(e.contains(says) && e.contains("expected host:port"), "--server {address}: {e}");
        }
    }

    #[test]
    fn json_is_canonical_with_the_defaults() {
        let response = proto::ShouldTriggerResponse { trigger: false, threshold: 10.0, ..Default::default() };
        let json: serde_json::Value = serde_json::from_str(&crate::to_json(&response, "alc.v1.ShouldTriggerResponse")).unwrap();
        assert_eq!(json["trigger"], false, "a default is printed: {json}");
        assert!(json.get("uncertaintyReduction").is_none(), "an unset optional field is not: {json}");
        let target = proto::Candidate { representative_keyframe_id: 7, ..Default::default() };
        let json: serde_json::Value = serde_json::from_str(&crate::to_json(&target, "alc.v1.Candidate")).unwrap();
        assert_eq!((&json["representativeKeyframeId"], &json["index"]), (&"7".into(), &0.into()), "{json}");
    }
}
