//! `alc-sim`: seeded 2D exploration of a ground-truth ROS map with drifting
//! odometry, a narrow depth sensor, pose-graph SLAM, frontier exploration
//! and active loop closure, with the alc service in the loop over gRPC.

use alc_client::{Client, ClientConfig};
use alc_sim::experiment::{self, LineStyle, Row};
use alc_sim::explore::{Planner, SimConfig, Simulation, Strategy};
use alc_sim::GrpcPlanner;
use clap::{Args, Parser, Subcommand};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

#[derive(Debug, Parser)]
#[command(name = "alc-sim", version, about = "Simulated exploration with active loop closure, the alc service in the loop")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// One exploration: prints its measures and draws its final map.
    Run {
        /// Ground-truth ROS map (YAML).
        #[arg(long, default_value = "data/maps/depot.yaml")]
        map: PathBuf,
        /// no-alc, alcv1, alcv2-distance or alcv2-neighbor.
        #[arg(long, default_value = "alcv2-distance", value_parser = strategy)]
        strategy: Strategy,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Write the final map with the trajectories (Fig. 3 style) here.
        #[arg(long, value_name = "FILE")]
        svg: Option<PathBuf>,
        #[command(flatten)]
        common: Common,
    },
    /// Every strategy for N seeds on each map: CSV, SVG plots (Fig. 5 and
    /// Fig. 3 style) and a summary table.
    Experiment {
        /// Ground-truth ROS maps (YAML), comma-separated.
        #[arg(long, value_delimiter = ',', default_value = "data/maps/warehouse.yaml,data/maps/depot.yaml")]
        maps: Vec<PathBuf>,
        /// Seeds 1..=N.
        #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u64).range(1..=10_000))]
        seeds: u64,
        /// Strategies, comma-separated.
        #[arg(long, value_delimiter = ',', default_value = "no-alc,alcv1,alcv2-distance,alcv2-neighbor", value_parser = strategy)]
        strategies: Vec<Strategy>,
        /// Directory for results.csv and the SVG plots.
        #[arg(long, default_value = "sim-results")]
        out: PathBuf,
        /// Runs at a time. Default: the number of CPUs.
        #[arg(long)]
        jobs: Option<usize>,
        #[command(flatten)]
        common: Common,
    },
    /// Several robots at once, each in its own copy of the world, against
    /// one server: the service under a fleet's load.
    Fleet {
        #[arg(long, default_value = "data/maps/warehouse.yaml")]
        map: PathBuf,
        /// Robots (seeds 1..=N), all running at once.
        #[arg(long, default_value_t = 4, value_parser = clap::value_parser!(u64).range(1..=256))]
        robots: u64,
        #[arg(long, default_value = "alcv2-distance", value_parser = strategy)]
        strategy: Strategy,
        #[command(flatten)]
        common: Common,
    },
}

#[derive(Debug, Args)]
struct Common {
    /// The alc server. Default: one started in this process on loopback
    /// (still called over gRPC).
    #[arg(long, env = "ALC_SERVER")]
    server: Option<String>,
    /// Simulated seconds before a run stops.
    #[arg(long, default_value_t = SimConfig::default().time_budget)]
    budget: f64,
    /// Heading drift: odometry heading standard deviation per metre, rad.
    #[arg(long, default_value_t = SimConfig::default().odometry_sigma[2])]
    heading_noise: f64,
    /// Robot radius, metres.
    #[arg(long, default_value_t = SimConfig::default().robot_radius)]
    radius: f64,
    /// Robot speed, metres per second.
    #[arg(long, default_value_t = SimConfig::default().speed)]
    speed: f64,
    /// Sensor field of view, degrees.
    #[arg(long, default_value_t = SimConfig::default().sensor.fov.to_degrees())]
    fov: f64,
    /// Sensor range, metres.
    #[arg(long, default_value_t = SimConfig::default().sensor.range)]
    range: f64,
}

fn strategy(s: &str) -> Result<Strategy, String> {
    Strategy::from_name(s).ok_or_else(|| {
        let names: Vec<&str> = Strategy::ALL.iter().map(|s| s.name()).collect();
        format!("unknown strategy {s:?}; one of {}", names.join(", "))
    })
}

impl Common {
    fn config(&self) -> Result<SimConfig, String> {
        let mut c = SimConfig { time_budget: self.budget, ..SimConfig::default() };
        if !(self.fov > 0.0 && self.fov <= 360.0) {
            return Err(format!("--fov must be in (0, 360] degrees, got {}", self.fov));
        }
        if !(self.range > 0.0 && self.range.is_finite()) {
            return Err(format!("--range must be > 0 m, got {}", self.range));
        }
        if !(self.heading_noise >= 0.0 && self.heading_noise.is_finite()) {
            return Err(format!("--heading-noise must be >= 0, got {}", self.heading_noise));
        }
        for (flag, v) in [("--radius", self.radius), ("--speed", self.speed)] {
            if !(v > 0.0 && v.is_finite()) {
                return Err(format!("{flag} must be > 0, got {v}"));
            }
        }
        c.robot_radius = self.radius;
        c.speed = self.speed;
        c.sensor.fov = self.fov.to_radians();
        c.sensor.range = self.range;
        c.odometry_sigma[2] = self.heading_noise;
        Ok(c)
    }
}

/// A server to talk to: the one given, or one started here on loopback.
struct Service {
    url: String,
    _local: Option<(tokio::sync::oneshot::Sender<()>, tokio::task::JoinHandle<()>)>,
}

async fn service(server: &Option<String>) -> Result<Service, String> {
    if let Some(url) = server {
        return Ok(Service { url: url.clone(), _local: None });
    }
    let (listener, addr) = alc::server::bind("127.0.0.1:0".parse().expect("an address")).await.map_err(|e| e.to_string())?;
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let task = tokio::spawn(async move {
        let config = alc::server::ServerConfig::default();
        if let Err(e) = alc::server::serve_with(listener, &config, async {
            let _ = stopped.await;
        })
        .await
        {
            eprintln!("alc-sim: the in-process server failed: {e}");
        }
    });
    Ok(Service { url: format!("http://{addr}"), _local: Some((stop, task)) })
}

fn read_map(path: &Path) -> Result<alc_core::grid::OccupancyGrid, String> {
    alc_formats::ros_map::read_ros_map(path).map_err(|e| e.to_string())
}

fn map_name(path: &Path) -> String {
    path.file_stem().map_or_else(|| path.display().to_string(), |s| s.to_string_lossy().into_owned())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let runtime = match tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build() {
        Ok(r) => r,
        Err(e) => {
            eprintln!("alc-sim: cannot start the runtime: {e}");
            return ExitCode::FAILURE;
        }
    };
    match run(cli.command, &runtime) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("alc-sim: {e}");
            ExitCode::FAILURE
        }
    }
}

fn planner_factory(runtime: &tokio::runtime::Runtime, url: &str) -> Result<impl Fn() -> Box<dyn Planner + Send> + Sync, String> {
    let client = runtime.block_on(Client::connect(ClientConfig::new(url))).map_err(|e| e.to_string())?;
    let handle = runtime.handle().clone();
    Ok(move || Box::new(GrpcPlanner::new(handle.clone(), client.clone())) as Box<dyn Planner + Send>)
}

fn print_run(row: &Row) {
    println!("{}", row.line(LineStyle::Words));
}

fn run(command: Command, runtime: &tokio::runtime::Runtime) -> Result<(), String> {
    match command {
        Command::Run { map, strategy, seed, svg, common } => {
            let config = common.config()?;
            let truth = read_map(&map)?;
            let service = runtime.block_on(service(&common.server))?;
            let factory = planner_factory(runtime, &service.url)?;
            let mut planner = factory();
            let result = Simulation::new(&truth, config, strategy, seed).map_err(|e| e.to_string())?.run(planner.as_mut()).map_err(|e| e.to_string())?;
            let row = Row { map: map_name(&map), result };
            print_run(&row);
            if let Some(path) = svg {
                std::fs::write(&path, experiment::map_picture(&row.map, &row.result)).map_err(|e| format!("{}: {e}", path.display()))?;
                eprintln!("alc-sim: wrote {}", path.display());
            }
            Ok(())
        }
        Command::Experiment { maps, seeds, strategies, out, jobs, common } => {
            let config = common.config()?;
            std::fs::create_dir_all(&out).map_err(|e| format!("{}: {e}", out.display()))?;
            let service = runtime.block_on(service(&common.server))?;
            let factory = planner_factory(runtime, &service.url)?;
            let jobs = jobs.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
            let seeds: Vec<u64> = (1..=seeds).collect();
            let mut rows: Vec<Row> = Vec::new();
            for path in &maps {
                let truth = read_map(path)?;
                let name = map_name(path);
                let progress = |row: &Row| print_run(row);
                rows.extend(experiment::run_all(&name, &truth, &config, experiment::Runs { strategies: &strategies, seeds: &seeds, jobs }, &factory, &progress).map_err(|e| e.to_string())?);
            }
            let csv = out.join("results.csv");
            std::fs::write(&csv, experiment::csv(&rows)).map_err(|e| format!("{}: {e}", csv.display()))?;
            let plots = experiment::write_plots(&rows, &out).map_err(|e| format!("{}: {e}", out.display()))?;
            println!("\n{}", experiment::summary(&rows));
            println!("wrote {} and {} plots in {}", csv.display(), plots.len(), out.display());
            Ok(())
        }
        Command::Fleet { map, robots, strategy, common } => {
            let config = common.config()?;
            let truth = read_map(&map)?;
            let service = runtime.block_on(service(&common.server))?;
            let factory = planner_factory(runtime, &service.url)?;
            let seeds: Vec<u64> = (1..=robots).collect();
            let started = std::time::Instant::now();
            let name = map_name(&map);
            let progress = |row: &Row| print_run(row);
            let rows = experiment::run_all(&name, &truth, &config, experiment::Runs { strategies: &[strategy], seeds: &seeds, jobs: robots as usize }, &factory, &progress).map_err(|e| e.to_string())?;
            let mut latencies: Vec<f64> = rows.iter().flat_map(|r| r.result.service_latencies.iter().copied()).collect();
            latencies.sort_by(f64::total_cmp);
            let q = |p: f64| latencies.get(((latencies.len().max(1) - 1) as f64 * p).round() as usize).map_or(f64::NAN, |v| v * 1e3);
            println!(
                "\nfleet of {robots} on {name}: {} ShouldTrigger calls in {:.1} s wall, latency p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms",
                latencies.len(),
                started.elapsed().as_secs_f64(),
                q(0.5),
                q(0.99),
                q(1.0)
            );
            println!("{}", experiment::summary(&rows));
            Ok(())
        }
    }
}
