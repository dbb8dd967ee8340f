//! `alc-sim`: seeded 2D exploration of a ground-truth ROS map with drifting
//! odometry, a narrow depth sensor, pose-graph SLAM, frontier exploration
//! and active loop closure, with the alc service in the loop over gRPC.

use alc_client::{Client, ClientConfig, Compression};
use alc_sim::experiment::{self, LineStyle, Row};
use alc_sim::explore::{Planner, RunResult, SimConfig, Simulation, Strategy, Threshold};
use alc_sim::robot::{Drift, RobotKind};
use alc_sim::slam_style::{SlamStyleOptions, slam_style_with_stats};
use alc_sim::world::{World, WorldOptions};
use alc_sim::{SessionPlanner, Traffic};
use clap::{Args, Parser, Subcommand, ValueEnum};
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
        /// no-alc, alcv1 (60 s), alcv1-Ns (every N s), alcv2-distance,
        /// alcv2-neighbor (the paper's ALCv2), alcv2-rule-distance or
        /// alcv2-rule-neighbor (our rule-based extension).
        #[arg(long, default_value = "alcv2-distance", value_parser = strategy)]
        strategy: Strategy,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Write the final map with the trajectories (Fig. 3 style) here.
        #[arg(long, value_name = "FILE")]
        svg: Option<PathBuf>,
        /// Write the run's active loop-closure attempts to the service's
        /// targets here, as the JSON Lines log `alc calibrate` reads.
        #[arg(long, value_name = "FILE")]
        attempts: Option<PathBuf>,
        #[command(flatten)]
        common: Common,
    },
    /// Every strategy for N seeds on each map, for each robot and drift
    /// level: CSV, SVG plots (Fig. 5 and Fig. 3 style), a summary table
    /// and the paired comparisons. The defaults are the main experiment;
    /// the sweeps are the same command with `--robots`, `--drifts` or
    /// `--strategies` changed.
    Experiment {
        /// Ground-truth ROS maps (YAML), comma-separated.
        #[arg(long, value_delimiter = ',', default_value = EXPERIMENT_MAPS)]
        maps: Vec<PathBuf>,
        /// Seeds 1..=N.
        #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..=10_000))]
        seeds: u64,
        /// Strategies, comma-separated.
        #[arg(long, value_delimiter = ',', default_value = MAIN_STRATEGIES, value_parser = strategy)]
        strategies: Vec<Strategy>,
        /// Robots (`visual`, `laser`), comma-separated; each is its own world.
        #[arg(long, value_delimiter = ',', default_value = "visual", value_parser = robot)]
        robots: Vec<RobotKind>,
        /// Heading drift levels, rad/√m, comma-separated (translation drift in
        /// the Intel lab's ratio, see --drift); each is its own world.
        #[arg(long, value_delimiter = ',', default_value = "0.006")]
        drifts: Vec<f64>,
        /// Directory for results.csv and the SVG plots.
        #[arg(long, default_value = "sim-results")]
        out: PathBuf,
        /// Runs at a time. Default: the number of CPUs.
        #[arg(long)]
        jobs: Option<usize>,
        #[command(flatten)]
        common: Common,
    },
    /// Robots that learn P_LC from their own attempts against the same
    /// robots with the service's defaults, paired by map and seed: on each
    /// map the seeds run in order, the learning robot pooling the attempts
    /// of its earlier runs there and refitting every 10 of its own; each
    /// trip is replayed to estimate the world's probability of a loop
    /// closure. Writes summary.md (Brier scores, paired differences),
    /// attempts.csv, learning.jsonl (the pooled attempt log) and the runs
    /// of both arms as CSV.
    Calibration {
        /// Ground-truth ROS maps (YAML), comma-separated.
        #[arg(long, value_delimiter = ',', default_value = CALIBRATION_MAPS)]
        maps: Vec<PathBuf>,
        /// Seeds 1..=N on every map, in order.
        #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..=10_000))]
        seeds: u64,
        #[arg(long, default_value = "alcv2-distance", value_parser = strategy)]
        strategy: Strategy,
        /// Replays of each trip of the learning robot (at least 2).
        #[arg(long, default_value_t = 8, value_parser = clap::value_parser!(u64).range(2..=1_000))]
        replays: u64,
        #[arg(long, default_value = "sim-calibration")]
        out: PathBuf,
        /// Maps at a time. Default: the number of CPUs.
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
    /// Bytes per ShouldTrigger call of one exploration on each map, in four
    /// modes side by side: full (no compression), full + gzip, full + zstd,
    /// references + zstd (--protocol and --compression are not used). The
    /// wire bytes of compressed requests are the in-process server's
    /// counters; with --server they are not known.
    Bytes {
        /// Ground-truth ROS maps (YAML), comma-separated.
        #[arg(long = "map", visible_alias = "maps", value_delimiter = ',', default_value = "data/maps/warehouse.yaml,data/maps/depot.yaml")]
        maps: Vec<PathBuf>,
        #[arg(long, default_value = "alcv2-distance", value_parser = strategy)]
        strategy: Strategy,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[command(flatten)]
        common: Common,
    },
    /// A SLAM-style variant of a ground-truth map (walls as unknown borders
    /// with scattered hits, speckle, free space leaking through doors and
    /// windows), written as a map_server YAML with a PGM of the same stem
    /// beside it.
    SlamStyle {
        /// Ground-truth ROS map (YAML).
        #[arg(long)]
        map: PathBuf,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// The variant's YAML; the PGM goes beside it (`x.yaml` → `x.pgm`).
        /// Its directory is created if missing.
        #[arg(long, value_name = "FILE")]
        out: PathBuf,
        #[command(flatten)]
        options: SlamFlags,
    },
}

/// The options of `alc-sim slam-style` (see `alc_sim::slam_style`).
#[derive(Debug, Args)]
struct SlamFlags {
    /// Fraction (0..=1) of the free-side wall cells kept occupied.
    #[arg(long, default_value_t = SlamStyleOptions::default().wall_hit_fraction)]
    wall_hit_fraction: f64,
    /// Longest run of kept wall hits along a wall, metres.
    #[arg(long, default_value_t = SlamStyleOptions::default().wall_hit_run)]
    wall_hit_run: f64,
    /// Unknown speckle blobs per m² of free area.
    #[arg(long, default_value_t = SlamStyleOptions::default().speckle_density)]
    speckle_density: f64,
    /// Largest extent of a speckle blob, metres.
    #[arg(long, default_value_t = SlamStyleOptions::default().speckle_size)]
    speckle_size: f64,
    /// Single occupied cells per m² of free area.
    #[arg(long, default_value_t = SlamStyleOptions::default().clutter_density)]
    clutter_density: f64,
    /// Door/window leak fans per 100 m² of free area.
    #[arg(long, default_value_t = SlamStyleOptions::default().leak_density)]
    leak_density: f64,
    /// Rays per leak fan.
    #[arg(long, default_value_t = SlamStyleOptions::default().leak_rays)]
    leak_rays: u32,
    /// Angle between a fan's outermost rays, degrees.
    #[arg(long, default_value_t = SlamStyleOptions::default().leak_spread)]
    leak_spread: f64,
    /// Largest angle between a fan and the wall's normal, degrees.
    #[arg(long, default_value_t = SlamStyleOptions::default().leak_tilt)]
    leak_tilt: f64,
    /// Shortest leak fan, metres.
    #[arg(long, default_value_t = SlamStyleOptions::default().leak_min_length)]
    leak_min_length: f64,
    /// Longest leak fan, metres.
    #[arg(long, default_value_t = SlamStyleOptions::default().leak_max_length)]
    leak_max_length: f64,
    /// Thickest wall a leak ray goes through, metres.
    #[arg(long, default_value_t = SlamStyleOptions::default().leak_max_wall)]
    leak_max_wall: f64,
}

impl SlamFlags {
    fn options(&self) -> SlamStyleOptions {
        SlamStyleOptions {
            wall_hit_fraction: self.wall_hit_fraction,
            wall_hit_run: self.wall_hit_run,
            speckle_density: self.speckle_density,
            speckle_size: self.speckle_size,
            clutter_density: self.clutter_density,
            leak_density: self.leak_density,
            leak_rays: self.leak_rays,
            leak_spread: self.leak_spread,
            leak_tilt: self.leak_tilt,
            leak_min_length: self.leak_min_length,
            leak_max_length: self.leak_max_length,
            leak_max_wall: self.leak_max_wall,
        }
    }
}

/// How requests carry the map and the pose graph.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum Protocol {
    /// Every request in full.
    Full,
    /// By reference to the state the server last answered on, plus what
    /// changed (in full again after a miss).
    References,
}

/// How requests are compressed on the wire.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum Codec {
    Zstd,
    Gzip,
    None,
}

impl Codec {
    fn compression(self) -> Option<Compression> {
        match self {
            Codec::Zstd => Some(Compression::Zstd),
            Codec::Gzip => Some(Compression::Gzip),
            Codec::None => None,
        }
    }

    fn name(self) -> &'static str {
        match self {
            Codec::Zstd => "zstd",
            Codec::Gzip => "gzip",
            Codec::None => "none",
        }
    }

    /// The in-process server's count of compressed request bytes received
    /// with this encoding so far (None without compression).
    fn wire_counter(self, metrics: &alc::metrics::Metrics) -> Option<u64> {
        match self {
            Codec::None => None,
            c => Some(metrics.compressed_request_bytes(c.name())),
        }
    }
}

#[derive(Debug, Args)]
struct Common {
    /// The alc server. Default: one started in this process on loopback
    /// (still called over gRPC).
    #[arg(long, env = "ALC_SERVER")]
    server: Option<String>,
    /// Calls the in-process server lets wait for a worker before it sheds
    /// (RESOURCE_EXHAUSTED). Default: the server's (2 per CPU); `fleet`
    /// makes it at least one per robot.
    #[arg(long)]
    queue: Option<usize>,
    /// Simulated seconds before a run stops.
    #[arg(long, visible_alias = "duration", default_value_t = SimConfig::default().time_budget)]
    budget: f64,
    /// How ShouldTrigger requests carry the map and the pose graph (each
    /// robot has its own alc_client::Session).
    #[arg(long, value_enum, default_value_t = Protocol::References)]
    protocol: Protocol,
    /// Compression of the requests on the wire.
    #[arg(long, value_enum, default_value_t = Codec::Zstd)]
    compression: Codec,
    /// Which robot the world copies: `visual` (a narrow depth camera,
    /// ORB-SLAM2's loop closures) or `laser` (a 360° scanner,
    /// slam_toolbox's). `experiment` takes --robots instead.
    #[arg(long, default_value = "visual", value_parser = robot)]
    robot: RobotKind,
    /// Odometry drift: heading standard deviation per √metre, rad (0.006:
    /// the Intel Research Lab's laser odometry); x and y drift
    /// 0.04/0.006 m per rad of it (the same data). `experiment` takes
    /// --drifts instead.
    #[arg(long, visible_alias = "heading-noise", default_value_t = Drift::INTEL_LAB.heading)]
    drift: f64,
    /// Robot radius, metres.
    #[arg(long, default_value_t = SimConfig::default().planning_radius())]
    radius: f64,
    /// Robot speed, metres per second.
    #[arg(long, default_value_t = SimConfig::default().speed)]
    speed: f64,
    /// Sensor field of view, degrees. Default: the robot's (87° visual,
    /// 360° laser).
    #[arg(long)]
    fov: Option<f64>,
    /// Sensor range, metres. Default: the robot's (4 m visual, 3.5 m laser).
    #[arg(long)]
    range: Option<f64>,
    /// The paper's ALCv2-distance's trigger threshold θ(t) (Sec. VI-A):
    /// `service` (the default: the service's schedule, 10 m falling to 2 m
    /// with a time constant of 120 s since the last active loop closure),
    /// `rule` (our extension's constant threshold, as alcv2-rule-distance),
    /// or an exponential schedule `initial,floor,time_constant` (metres,
    /// metres, seconds).
    #[arg(long, default_value = "service", value_parser = schedule)]
    threshold_distance: Threshold,
    /// ALCv2-neighbor's, in nats per degree of freedom: `service` (the
    /// default: 1.25 falling to 0.5 in 120 s), `rule`, or
    /// `initial,floor,time_constant`.
    #[arg(long, default_value = "service", value_parser = schedule)]
    threshold_neighbor: Threshold,
    /// Seconds of exploring per m² of the map's reachable free area; the
    /// budget is the larger of --budget and this times the area over
    /// (1 − --going-back-share).
    #[arg(long, default_value_t = SimConfig::default().time_per_area)]
    time_per_area: f64,
    /// The largest fraction of its time a strategy may spend going back.
    #[arg(long, default_value_t = SimConfig::default().going_back_share)]
    going_back_share: f64,
    /// The trigger rule's acceptance level (default 0.99): ALCv2 goes back
    /// once a loop closure over the odometry it would remove would be
    /// accepted with this probability or less.
    #[arg(long, default_value_t = SimConfig::default().rule_acceptance)]
    rule_acceptance: f64,
    /// Under the rule, ALCv2-distance goes back only when ΔU (m) is at
    /// least this times the travel to the target (default 2: there and
    /// back); 0 turns the check off.
    #[arg(long, default_value_t = SimConfig::default().trip_cost_factor)]
    trip_cost_factor: f64,
    /// The acceptance level past which a loop closure is overdue (default
    /// 0.5, 14 m of odometry): from there ALCv2-distance takes any trip the
    /// service proposes.
    #[arg(long, default_value_t = SimConfig::default().overdue_acceptance)]
    overdue_acceptance: f64,
    /// After a loop closure a scan is drawn again in the robot's grid only
    /// when the end of one of its rays moved by more than this many cells
    /// (default ½); 0 draws again every scan that moved at all, exactly
    /// what rebuilding the grid from every scan gives, and is slower.
    #[arg(long, default_value_t = SimConfig::default().render_tolerance)]
    render_tolerance: f64,
}

/// The main experiment's strategies ([`Strategy::MAIN`]).
const MAIN_STRATEGIES: &str = "no-alc,alcv1,alcv2-distance,alcv2-neighbor,alcv2-rule-distance";

/// The calibration experiment's maps: the main experiment's without the
/// two Willow maps (each takes longer than the other eight together).
const CALIBRATION_MAPS: &str = "data/maps/warehouse.yaml,data/maps/depot.yaml,data/maps/small_house.yaml,data/maps/bookstore.yaml,\
data/maps/slam/warehouse_slam.yaml,data/maps/slam/depot_slam.yaml,data/maps/slam/small_house_slam.yaml,data/maps/slam/bookstore_slam.yaml";

fn robot(s: &str) -> Result<RobotKind, String> {
    RobotKind::from_name(s).ok_or_else(|| format!("unknown robot {s:?}; one of visual, laser"))
}

/// Every map in `data/maps` and its SLAM-style variant in `data/maps/slam`.
const EXPERIMENT_MAPS: &str = "data/maps/warehouse.yaml,data/maps/depot.yaml,data/maps/small_house.yaml,data/maps/bookstore.yaml,\
data/maps/willow.yaml,data/maps/slam/warehouse_slam.yaml,data/maps/slam/depot_slam.yaml,data/maps/slam/small_house_slam.yaml,\
data/maps/slam/bookstore_slam.yaml,data/maps/slam/willow_slam.yaml";

fn schedule(s: &str) -> Result<Threshold, String> {
    match s {
        "service" => return Ok(Threshold::Service),
        "rule" => return Ok(Threshold::Rule),
        _ => {}
    }
    let v: Vec<f64> = s.split(',').map(|x| x.trim().parse::<f64>().map_err(|e| format!("{x:?}: {e}"))).collect::<Result<_, _>>()?;
    match v[..] {
        [initial, floor, tau] if initial.is_finite() && floor.is_finite() && tau > 0.0 && tau.is_finite() && floor <= initial => {
            Ok(Threshold::Schedule(initial, floor, tau))
        }
        _ => Err(format!("expected `rule`, `service` or initial,floor,time_constant with floor <= initial and time_constant > 0, got {s:?}")),
    }
}

fn strategy(s: &str) -> Result<Strategy, String> {
    Strategy::from_name(s).ok_or_else(|| {
        let names: Vec<String> = Strategy::ALL.iter().map(|s| s.name()).collect();
        format!("unknown strategy {s:?}; one of {}", names.join(", "))
    })
}

impl Common {
    /// The configuration of the robot and drift level the flags give.
    fn config(&self) -> Result<SimConfig, String> {
        self.config_of(self.robot, self.drift)
    }

    /// The configuration of `robot` at heading drift `drift` (rad/√m), with
    /// the other flags.
    fn config_of(&self, robot: RobotKind, drift: f64) -> Result<SimConfig, String> {
        if !(drift >= 0.0 && drift.is_finite()) {
            return Err(format!("--drift must be >= 0 rad/√m, got {drift}"));
        }
        let drift = Drift { heading: drift, translation: drift * Drift::INTEL_LAB.translation / Drift::INTEL_LAB.heading };
        let mut c = SimConfig { time_budget: self.budget, ..SimConfig::for_robot(robot, drift) };
        if let Some(fov) = self.fov {
            if !(fov > 0.0 && fov <= 360.0) {
                return Err(format!("--fov must be in (0, 360] degrees, got {fov}"));
            }
            c.sensor.fov = fov.to_radians();
        }
        if let Some(range) = self.range {
            if !(range > 0.0 && range.is_finite()) {
                return Err(format!("--range must be > 0 m, got {range}"));
            }
            c.sensor.range = range;
        }
        for (flag, v) in [("--radius", self.radius), ("--speed", self.speed)] {
            if !(v > 0.0 && v.is_finite()) {
                return Err(format!("{flag} must be > 0, got {v}"));
            }
        }
        c.robot_radius = self.radius;
        c.speed = self.speed;
        if !(self.time_per_area >= 0.0 && self.time_per_area.is_finite()) {
            return Err(format!("--time-per-area must be >= 0, got {}", self.time_per_area));
        }
        if !(0.0..=1.0).contains(&self.going_back_share) {
            return Err(format!("--going-back-share must be in [0, 1], got {}", self.going_back_share));
        }
        c.threshold_distance = self.threshold_distance;
        c.threshold_neighbor = self.threshold_neighbor;
        c.time_per_area = self.time_per_area;
        c.going_back_share = self.going_back_share;
        if !(self.rule_acceptance > 0.0 && self.rule_acceptance < 1.0) {
            return Err(format!("--rule-acceptance must be in (0, 1), got {}", self.rule_acceptance));
        }
        c.rule_acceptance = self.rule_acceptance;
        if !(self.trip_cost_factor >= 0.0 && self.trip_cost_factor.is_finite()) {
            return Err(format!("--trip-cost-factor must be >= 0, got {}", self.trip_cost_factor));
        }
        c.trip_cost_factor = self.trip_cost_factor;
        if !(self.overdue_acceptance > 0.0 && self.overdue_acceptance < 1.0) {
            return Err(format!("--overdue-acceptance must be in (0, 1), got {}", self.overdue_acceptance));
        }
        c.overdue_acceptance = self.overdue_acceptance;
        if !(self.render_tolerance >= 0.0 && self.render_tolerance.is_finite()) {
            return Err(format!("--render-tolerance must be >= 0 cells, got {}", self.render_tolerance));
        }
        c.render_tolerance = self.render_tolerance;
        Ok(c)
    }
}

/// A server to talk to: the one given, or one started here on loopback.
struct Service {
    url: String,
    /// The metrics of the server when it runs in this process (its byte
    /// counters are ours to read).
    local: Option<alc::metrics::Metrics>,
    _local: Option<(tokio::sync::oneshot::Sender<()>, tokio::task::JoinHandle<()>)>,
}

async fn service(server: &Option<String>, queue: Option<usize>) -> Result<Service, String> {
    if let Some(url) = server {
        return Ok(Service { url: url.clone(), local: None, _local: None });
    }
    let (listener, addr) = alc::server::bind("127.0.0.1:0".parse().expect("an address")).await.map_err(|e| e.to_string())?;
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let mut config = alc::server::ServerConfig::default();
    if let Some(queue) = queue {
        config.queue = queue;
    }
    let metrics = config.metrics.clone();
    let task = tokio::spawn(async move {
        if let Err(e) = alc::server::serve_with(listener, &config, async {
            let _ = stopped.await;
        })
        .await
        {
            eprintln!("alc-sim: the in-process server failed: {e}");
        }
    });
    Ok(Service { url: format!("http://{addr}"), local: Some(metrics), _local: Some((stop, task)) })
}

fn read_map(path: &Path) -> Result<alc_core::grid::OccupancyGrid, String> {
    alc_formats::ros_map::read_ros_map(path).map_err(|e| e.to_string())
}

/// The world of the map at `path` for the configured robot.
fn read_world(path: &Path, config: &SimConfig) -> Result<World, String> {
    let map = read_map(path)?;
    World::new(&map, config.planning_radius(), &WorldOptions::default()).map_err(|e| format!("{}: {e}", path.display()))
}

fn map_name(path: &Path) -> String {
    path.file_stem().map_or_else(|| path.display().to_string(), |s| s.to_string_lossy().into_owned())
}

/// `alc-sim slam-style`: the variant, its files, and a line of what it did.
fn write_slam_style(map: &Path, seed: u64, out: &Path, options: &SlamStyleOptions) -> Result<(), String> {
    let truth = read_map(map)?;
    let (variant, s) = slam_style_with_stats(&truth, seed, options);
    let Some(stem) = out.file_stem().filter(|_| out.extension().is_some_and(|e| e == "yaml")) else {
        return Err(format!("--out {}: expected a file name ending in .yaml", out.display()));
    };
    let image = format!("{}.pgm", stem.to_string_lossy());
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    }
    alc_formats::ros_map::write_ros_map(&variant, out, &image).map_err(|e| e.to_string())?;
    let m2 = |cells: usize| cells as f64 * truth.resolution * truth.resolution;
    println!(
        "{}: free {:.1} m² → {:.1} m²; wall cells {} ({} on the free side), {} kept occupied ({:.1} %); \
         {} leak fans placed of {} asked for ({} rays, {:.1} m² made free); {} speckles ({:.2} m²); {} clutter cells",
        map_name(map),
        m2(s.free_cells_before),
        m2(s.free_cells_after),
        s.wall_cells,
        s.free_side_wall_cells,
        s.wall_cells_kept,
        100.0 * s.wall_cells_kept as f64 / s.free_side_wall_cells.max(1) as f64,
        s.leaks,
        s.leaks_tried,
        s.leak_rays,
        m2(s.leak_cells),
        s.speckles,
        m2(s.speckle_cells),
        s.clutter_cells,
    );
    eprintln!("alc-sim: wrote {} and {image}", out.display());
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    // Map work needs no runtime.
    if let Command::SlamStyle { map, seed, out, options } = &cli.command {
        return match write_slam_style(map, *seed, out, &options.options()) {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("alc-sim: {e}");
                ExitCode::FAILURE
            }
        };
    }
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

/// Planners that each send through their own session (one per robot) over
/// one connection to `url`.
fn planner_factory(
    runtime: &tokio::runtime::Runtime,
    url: &str,
    protocol: Protocol,
    codec: Codec,
) -> Result<impl Fn() -> Box<dyn Planner + Send> + Sync, String> {
    let config = ClientConfig { compression: codec.compression(), ..ClientConfig::new(url) };
    let client = runtime.block_on(Client::connect(config)).map_err(|e| e.to_string())?;
    let handle = runtime.handle().clone();
    let references = protocol == Protocol::References;
    Ok(move || Box::new(SessionPlanner::new(handle.clone(), client.clone(), references)) as Box<dyn Planner + Send>)
}

/// Wire bytes of compressed requests received by the in-process server
/// while `f` ran; None when not known (a remote server, no compression).
fn counting<T>(service: &Service, codec: Codec, f: impl FnOnce() -> T) -> (T, Option<u64>) {
    let Some(metrics) = &service.local else { return (f(), None) };
    let before = codec.wire_counter(metrics);
    let out = f();
    let wire = before.and_then(|b| codec.wire_counter(metrics).map(|a| a - b));
    (out, wire)
}

/// The traffic of a run or a fleet in words: calls, bytes per call, wire
/// bytes, misses, round trips.
fn traffic_line(t: &Traffic, protocol: Protocol, codec: Codec, wire: Option<u64>) -> String {
    let wire = match (wire, codec) {
        (Some(w), _) if t.calls > 0 => format!("{:.0} B/call on the wire ({})", w as f64 / t.calls as f64, codec.name()),
        (_, Codec::None) => "not compressed".to_string(),
        _ => "wire bytes unknown (remote server)".to_string(),
    };
    format!(
        "ShouldTrigger ({protocol:?}, {}): {} calls, {} misses, map by reference {} / graph by reference {}; \
         sent {:.0} B/call ({wire}; map part {:.0}, graph part {:.0}), received {:.0} B/call; round trip p50 {:.2} ms, p99 {:.2} ms",
        codec.name(),
        t.calls,
        t.misses,
        t.map_references,
        t.graph_references,
        t.request_per_call(),
        t.map_per_call(),
        t.graph_per_call(),
        t.response_per_call(),
        t.latency_ms(0.5),
        t.latency_ms(0.99),
    )
}

/// `[#####     ] 12/500 runs, 3m 05s, about 2h 05m left`.
fn progress_bar(done: usize, total: usize, seconds: f64) -> String {
    let width = 30;
    let filled = (done * width).checked_div(total).unwrap_or(width);
    let left = if done > 0 { seconds / done as f64 * (total - done.min(total)) as f64 } else { f64::NAN };
    let eta = if left.is_finite() { format!(", about {} left", minutes(left)) } else { String::new() };
    format!("[{}{}] {done}/{total} runs, {}{eta}", "#".repeat(filled), " ".repeat(width - filled), minutes(seconds))
}

/// `1h 02m`, `3m 05s`, `12s`.
fn minutes(seconds: f64) -> String {
    let s = seconds.max(0.0).round() as u64;
    match (s / 3600, s / 60 % 60, s % 60) {
        (0, 0, s) => format!("{s}s"),
        (0, m, s) => format!("{m}m {s:02}s"),
        (h, m, _) => format!("{h}h {m:02}m"),
    }
}

fn print_run(row: &Row) {
    println!("{}", row.line(LineStyle::Words));
}

fn run(command: Command, runtime: &tokio::runtime::Runtime) -> Result<(), String> {
    match command {
        Command::SlamStyle { map, seed, out, options } => write_slam_style(&map, seed, &out, &options.options()),
        Command::Run { map, strategy, seed, svg, attempts, common } => {
            let config = common.config()?;
            let truth = read_world(&map, &config)?;
            let service = runtime.block_on(service(&common.server, common.queue))?;
            let factory = planner_factory(runtime, &service.url, common.protocol, common.compression)?;
            let mut planner = factory();
            let sim = Simulation::new(&truth, config.clone(), strategy, seed).map_err(|e| e.to_string())?;
            let (result, wire) = counting(&service, common.compression, || sim.run(planner.as_mut()));
            let row = Row::of(&map_name(&map), &config, result.map_err(|e| e.to_string())?);
            print_run(&row);
            if strategy.uses_service() {
                println!("{}", traffic_line(&Traffic::of(&row.result.traffic), common.protocol, common.compression, wire));
            }
            if let Some(path) = svg {
                std::fs::write(&path, experiment::map_picture(&row.map, &row.result, &truth.grid)).map_err(|e| format!("{}: {e}", path.display()))?;
                eprintln!("alc-sim: wrote {}", path.display());
            }
            if let Some(path) = attempts {
                std::fs::write(&path, experiment::attempt_log(&row.result.attempts)).map_err(|e| format!("{}: {e}", path.display()))?;
                eprintln!("alc-sim: wrote {} ({} attempts)", path.display(), row.result.attempts.len());
            }
            Ok(())
        }
        Command::Experiment { maps, seeds, strategies, robots, drifts, out, jobs, common } => {
            let started = std::time::Instant::now();
            // Every map is read before the first run, so that a bad file
            // fails in a second rather than after the maps before it; and
            // no two maps share a name (the name, the file's stem, labels
            // a map's rows and plots).
            let mut names: Vec<String> = Vec::new();
            for path in &maps {
                read_map(path)?;
                let name = map_name(path);
                if names.contains(&name) {
                    return Err(format!(
                        "--maps: two maps are called {name:?} (a map's rows and plots are named after its file, without .yaml); rename one"
                    ));
                }
                names.push(name);
            }
            let worlds: Vec<SimConfig> = robots.iter().flat_map(|&r| drifts.iter().map(move |&d| (r, d))).map(|(r, d)| common.config_of(r, d)).collect::<Result<_, _>>()?;
            std::fs::create_dir_all(&out).map_err(|e| format!("{}: {e}", out.display()))?;
            let service = runtime.block_on(service(&common.server, common.queue))?;
            let factory = planner_factory(runtime, &service.url, common.protocol, common.compression)?;
            let jobs = jobs.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
            let seeds: Vec<u64> = (1..=seeds).collect();
            let total = worlds.len() * maps.len() * seeds.len() * strategies.len();
            let done = std::sync::atomic::AtomicUsize::new(0);
            let mut rows: Vec<Row> = Vec::new();
            let mut truths = Vec::new();
            for config in &worlds {
                for path in &maps {
                    let truth = read_world(path, config)?;
                    let name = map_name(path);
                    let progress = |row: &Row| {
                        let n = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
                        print_run(row);
                        eprintln!("{}", progress_bar(n, total, started.elapsed().as_secs_f64()));
                    };
                    rows.extend(experiment::run_all(&name, &truth, config, experiment::Runs { strategies: &strategies, seeds: &seeds, jobs }, &factory, &progress).map_err(|e| e.to_string())?);
                    if !truths.iter().any(|(n, _): &(String, World)| *n == name) {
                        truths.push((name, truth));
                    }
                }
            }
            let csv = out.join("results.csv");
            std::fs::write(&csv, experiment::csv(&rows)).map_err(|e| format!("{}: {e}", csv.display()))?;
            let plots = experiment::write_plots(&rows, &truths.iter().map(|(n, t): &(String, World)| (n.as_str(), &t.grid)).collect::<Vec<_>>(), &out).map_err(|e| format!("{}: {e}", out.display()))?;
            println!("\n{}", experiment::summary(&rows));
            println!("\n{}", experiment::paired_text(&rows));
            for (file, text) in [("summary.md", experiment::summary_markdown(&rows)), ("paired.md", experiment::paired_markdown(&rows))] {
                let path = out.join(file);
                std::fs::write(&path, text).map_err(|e| format!("{}: {e}", path.display()))?;
            }
            println!("wrote {}, summary.md, paired.md and {} plots in {}", csv.display(), plots.len(), out.display());
            println!("wall time {}", minutes(started.elapsed().as_secs_f64()));
            Ok(())
        }
        Command::Calibration { maps, seeds, strategy, replays, out, jobs, common } => {
            let started = std::time::Instant::now();
            let config = common.config()?;
            let mut worlds = Vec::new();
            for path in &maps {
                let name = map_name(path);
                if worlds.iter().any(|(n, _): &(String, World)| *n == name) {
                    return Err(format!("--maps: two maps are called {name:?}; rename one"));
                }
                worlds.push((name, read_world(path, &config)?));
            }
            std::fs::create_dir_all(&out).map_err(|e| format!("{}: {e}", out.display()))?;
            let service = runtime.block_on(service(&common.server, common.queue))?;
            let factory = planner_factory(runtime, &service.url, common.protocol, common.compression)?;
            let jobs = jobs.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
            let seeds: Vec<u64> = (1..=seeds).collect();
            let total = 2 * worlds.len() * seeds.len();
            let done = std::sync::atomic::AtomicUsize::new(0);
            let progress = |row: &Row| {
                let n = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
                print_run(row);
                eprintln!("{}", progress_bar(n, total, started.elapsed().as_secs_f64()));
            };
            let next = std::sync::atomic::AtomicUsize::new(0);
            let results = std::sync::Mutex::new(Vec::new());
            std::thread::scope(|scope| {
                for _ in 0..jobs.max(1).min(worlds.len()) {
                    scope.spawn(|| {
                        let mut planner = factory();
                        loop {
                            let k = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                            let Some((name, truth)) = worlds.get(k) else { break };
                            let pairs = alc_sim::learning::fleet(name, truth, &config, strategy, &seeds, replays as usize, planner.as_mut(), &progress);
                            results.lock().expect("no panics while holding the lock").push((k, pairs));
                        }
                    });
                }
            });
            let mut results = results.into_inner().expect("no panics while holding the lock");
            results.sort_by_key(|(k, _)| *k);
            let mut pairs = Vec::new();
            for (_, r) in results {
                pairs.extend(r.map_err(|e| e.to_string())?);
            }
            let table = alc_sim::learning::markdown(&pairs);
            let attempts_csv = alc_sim::learning::attempts_csv(&pairs);
            let log: Vec<alc_core::calibration::Attempt> = pairs.iter().flat_map(|p| p.learning.result.attempts.iter().cloned()).collect();
            let (defaults, learning): (Vec<Row>, Vec<Row>) = pairs.into_iter().map(|p| (p.defaults, p.learning)).unzip();
            for (file, text) in [
                ("summary.md", table.clone()),
                ("attempts.csv", attempts_csv),
                ("learning.jsonl", experiment::attempt_log(&log)),
                ("defaults.csv", experiment::csv(&defaults)),
                ("learning.csv", experiment::csv(&learning)),
            ] {
                let path = out.join(file);
                std::fs::write(&path, text).map_err(|e| format!("{}: {e}", path.display()))?;
            }
            println!("\n{table}");
            println!("wrote summary.md, attempts.csv, learning.jsonl, defaults.csv and learning.csv in {}", out.display());
            println!("wall time {}", minutes(started.elapsed().as_secs_f64()));
            Ok(())
        }
        Command::Fleet { map, robots, strategy, common } => {
            let config = common.config()?;
            let truth = read_world(&map, &config)?;
            // Each robot has at most one call in flight: a queue of one per
            // robot never sheds.
            let queue = common.queue.unwrap_or(0).max(alc::server::ServerConfig::default().queue).max(robots as usize);
            let service = runtime.block_on(service(&common.server, Some(queue)))?;
            let factory = planner_factory(runtime, &service.url, common.protocol, common.compression)?;
            let seeds: Vec<u64> = (1..=robots).collect();
            let started = std::time::Instant::now();
            let name = map_name(&map);
            let progress = |row: &Row| print_run(row);
            let (rows, wire) = counting(&service, common.compression, || {
                experiment::run_all(&name, &truth, &config, experiment::Runs { strategies: &[strategy], seeds: &seeds, jobs: robots as usize }, &factory, &progress)
            });
            let rows = rows.map_err(|e| e.to_string())?;
            let traffic = Traffic::of(rows.iter().flat_map(|r| r.result.traffic.iter()));
            // Each robot's bytes over its own simulated time, summed: the
            // fleet's rate while all robots run.
            let per_minute = |bytes: &dyn Fn(&RunResult) -> f64| -> f64 {
                rows.iter().filter(|r| r.result.duration > 0.0).map(|r| bytes(&r.result) / r.result.duration * 60.0).sum()
            };
            let sent = per_minute(&|r| r.traffic.iter().map(|t| t.request_bytes as f64).sum());
            let received = per_minute(&|r| r.traffic.iter().map(|t| t.response_bytes as f64).sum());
            let wire_rate = wire.map(|w| {
                let total: f64 = rows.iter().map(|r| r.result.traffic.iter().map(|t| t.request_bytes as f64).sum::<f64>()).sum();
                if total > 0.0 { sent * w as f64 / total } else { 0.0 }
            });
            println!("\n{}", traffic_line(&traffic, common.protocol, common.compression, wire));
            println!(
                "fleet of {robots}: {:.0} B sent + {:.0} B received per simulated minute ({:.0} B/min sent on the wire), {:.0} B in all over the run",
                sent,
                received,
                wire_rate.unwrap_or(f64::NAN),
                (traffic.request_bytes + traffic.response_bytes) as f64
            );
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
        Command::Bytes { maps, strategy, seed, common } => {
            if !strategy.uses_service() {
                return Err(format!("--strategy {} never asks the service; use alcv2-distance or alcv2-neighbor", strategy.name()));
            }
            let config = common.config()?;
            let service = runtime.block_on(service(&common.server, common.queue))?;
            for path in &maps {
                let truth = read_world(path, &config)?;
                let name = map_name(path);
                let mut runs = Vec::new();
                for (protocol, codec) in MODES {
                    let factory = planner_factory(runtime, &service.url, protocol, codec)?;
                    let mut planner = factory();
                    let sim = Simulation::new(&truth, config.clone(), strategy, seed).map_err(|e| e.to_string())?;
                    let (result, wire) = counting(&service, codec, || sim.run(planner.as_mut()));
                    runs.push(Mode { protocol, codec, result: result.map_err(|e| e.to_string())?, wire });
                }
                println!("{}", bytes_table(&name, strategy, seed, &runs));
            }
            Ok(())
        }
    }
}

/// The four modes of `alc-sim bytes`.
const MODES: [(Protocol, Codec); 4] =
    [(Protocol::Full, Codec::None), (Protocol::Full, Codec::Gzip), (Protocol::Full, Codec::Zstd), (Protocol::References, Codec::Zstd)];

/// One run of `alc-sim bytes`.
struct Mode {
    protocol: Protocol,
    codec: Codec,
    result: RunResult,
    /// Wire bytes of its compressed requests.
    wire: Option<u64>,
}

impl Mode {
    fn name(&self) -> String {
        let p = match self.protocol {
            Protocol::Full => "full",
            Protocol::References => "references",
        };
        match self.codec {
            Codec::None => p.to_string(),
            c => format!("{p}+{}", c.name()),
        }
    }

    /// Request bytes on the wire per call: the server's count when
    /// compressed, the encoded size plus the 5-byte gRPC message prefix
    /// when not.
    fn wire_per_call(&self, t: &Traffic) -> Option<f64> {
        match self.codec {
            Codec::None => Some(t.request_per_call() + 5.0),
            _ => self.wire.map(|w| w as f64 / t.calls as f64),
        }
    }
}

/// The table of `alc-sim bytes` for one map.
fn bytes_table(map: &str, strategy: Strategy, seed: u64, runs: &[Mode]) -> String {
    use std::fmt::Write;
    let base = &runs[0];
    let base_traffic = Traffic::of(&base.result.traffic);
    let full = base_traffic.request_per_call();
    let full_total = full + base_traffic.response_per_call();
    let pct = |v: f64, of: f64| format!("{:.2} %", 100.0 * v / of);
    let mut out = String::new();
    let _ = writeln!(
        out,
        "\n{map}, {} seed {seed}: {:.0} s simulated, {} keyframes at the end, {} ShouldTrigger calls",
        strategy.name(),
        base.result.duration,
        base.result.keyframes,
        base_traffic.calls
    );
    let _ = writeln!(
        out,
        "{:<16} {:>5} {:>12} {:>12} {:>13} {:>9} {:>9} {:>11} {:>6} {:>11} {:>11} {:>8} {:>8}  answers",
        "mode", "calls", "request B", "wire B", "response B", "req/full", "wire/full", "(req+resp)", "misses", "map part B", "graph part B", "p50 ms", "p99 ms"
    );
    for run in runs {
        let t = Traffic::of(&run.result.traffic);
        let wire = run.wire_per_call(&t);
        let same = if run.result.answers == base.result.answers && run.result.true_path == base.result.true_path {
            "same as full".to_string()
        } else {
            let k = run.result.answers.iter().zip(&base.result.answers).position(|(a, b)| a != b);
            format!("DIFFER (first at call {k:?})")
        };
        let _ = writeln!(
            out,
            "{:<16} {:>5} {:>12.0} {:>12} {:>13.0} {:>9} {:>9} {:>11} {:>6} {:>11.0} {:>11.0} {:>8.2} {:>8.2}  {}",
            run.name(),
            t.calls,
            t.request_per_call(),
            wire.map_or("?".to_string(), |w| format!("{w:.0}")),
            t.response_per_call(),
            pct(t.request_per_call(), full),
            wire.map_or("?".to_string(), |w| pct(w, full)),
            pct(t.request_per_call() + t.response_per_call(), full_total),
            t.misses,
            t.map_per_call(),
            t.graph_per_call(),
            t.latency_ms(0.5),
            t.latency_ms(0.99),
            same
        );
    }
    if let Some(r) = runs.iter().find(|r| r.protocol == Protocol::References) {
        let t = Traffic::of(&r.result.traffic);
        let ratio = t.request_per_call() / full;
        let _ = writeln!(
            out,
            "references: request {:.0} B/call = {} of full ({} the 1 % floor); map by reference on {} calls, graph on {}; \
             of a references request, map update {:.0} B/call ({}), graph update {:.0} B/call ({}), the rest {:.0} B/call",
            t.request_per_call(),
            pct(t.request_per_call(), full),
            if ratio <= 0.01 { "meets" } else { "misses" },
            t.map_references,
            t.graph_references,
            t.map_per_call(),
            pct(t.map_per_call(), t.request_per_call()),
            t.graph_per_call(),
            pct(t.graph_per_call(), t.request_per_call()),
            t.request_per_call() - t.map_per_call() - t.graph_per_call()
        );
        // Where the bytes go: calls by size.
        let mut sizes: Vec<&alc_sim::CallTraffic> = r.result.traffic.iter().collect();
        sizes.sort_by_key(|c| std::cmp::Reverse(c.request_bytes));
        let top: u64 = sizes.iter().take(sizes.len().div_ceil(10)).map(|c| c.request_bytes).sum();
        let first = r.result.traffic.first().map_or(0, |c| c.request_bytes);
        let _ = writeln!(
            out,
            "references: the first call (in full) {first} B = {} of the run's bytes; the largest 10 % of calls carry {}; median call {} B = {} of a full call",
            pct(first as f64, t.request_bytes as f64),
            pct(top as f64, t.request_bytes as f64),
            sizes.get(sizes.len() / 2).map_or(0, |c| c.request_bytes),
            pct(sizes.get(sizes.len() / 2).map_or(0, |c| c.request_bytes) as f64, full)
        );
        // Calls after a SLAM optimization (keyframes moved) against the rest.
        let later = &r.result.traffic[1.min(r.result.traffic.len())..];
        let (moved, steady): (Vec<&alc_sim::CallTraffic>, Vec<&alc_sim::CallTraffic>) = later.iter().partition(|c| c.moved_keyframes > 0);
        for (what, calls) in [("after an optimization (keyframes moved)", &moved), ("with no keyframe moved", &steady)] {
            let n = calls.len().max(1) as f64;
            let sum = |f: &dyn Fn(&alc_sim::CallTraffic) -> u64| calls.iter().map(|c| f(c)).sum::<u64>() as f64;
            let _ = writeln!(
                out,
                "references: {} calls {what}: {:.0} B/call ({} of full, {} of the run's bytes), map update {:.0} B/call ({:.0} patched cells), \
                 graph update {:.0} B/call ({:.0} keyframes moved)",
                calls.len(),
                sum(&|c| c.request_bytes) / n,
                pct(sum(&|c| c.request_bytes) / n, full),
                pct(sum(&|c| c.request_bytes), t.request_bytes as f64),
                sum(&|c| c.map_bytes) / n,
                sum(&|c| c.patched_cells) / n,
                sum(&|c| c.graph_bytes) / n,
                sum(&|c| c.moved_keyframes) / n,
            );
        }
    }
    out
}
