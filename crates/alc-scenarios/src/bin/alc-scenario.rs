//! `alc-scenario`: generates a ComputeTarget request from a simulated
//! exploration of a ROS map and writes it as proto3 JSON, ready for
//! `grpcurl -d @ ... alc.v1.ActiveLoopClosure/ComputeTarget < FILE`.

use alc_scenarios::exploration::{Exploration, ExplorationConfig};
use clap::Parser;
use alc_formats::requests as files;
use alc_wire::json;
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

/// Simulates a frontier explorer covering a map's free space (keyframes,
/// odometry and loop closure edges, lighthouses) and writes the resulting
/// ComputeTargetRequest as proto3 JSON. The same map, options and seed
/// always give the same request. A one-line summary goes to stderr.
#[derive(Debug, Parser)]
#[command(name = "alc-scenario", version, about)]
struct Args {
    /// ROS map_server YAML file (its image is found relative to it).
    #[arg(long)]
    map: PathBuf,

    /// Keyframes in the request (the run stops when this many exist).
    #[arg(long, default_value_t = ExplorationConfig::default().target_keyframes)]
    keyframes: usize,

    /// Seed of the start cell, far goals, view scores and noise.
    #[arg(long, default_value_t = 1)]
    seed: u64,

    /// Where to write the JSON; stdout when omitted.
    #[arg(long)]
    output: Option<PathBuf>,

    /// Travel between keyframes, metres.
    #[arg(long, default_value_t = ExplorationConfig::default().keyframe_spacing)]
    spacing: f64,

    /// Sensor range, metres.
    #[arg(long, default_value_t = ExplorationConfig::default().sensor_range)]
    sensor_range: f64,

    /// Travel between lighthouses, metres.
    #[arg(long, default_value_t = ExplorationConfig::default().lighthouse_spacing)]
    lighthouse_spacing: f64,

    /// Send only the part of the map the robot has seen (the rest unknown)
    /// instead of the whole map.
    #[arg(long)]
    seen_map: bool,

    /// Also write the pose graph as a g2o file (for `alc target --graph`).
    #[arg(long, value_name = "FILE")]
    write_g2o: Option<PathBuf>,

    /// Also write the lighthouses as an alc lighthouse file
    /// (`alc target --lighthouses`).
    #[arg(long, value_name = "FILE")]
    write_lighthouses: Option<PathBuf>,

    /// Also write the keyframes' view scores as an alc view score file
    /// (`alc target --view-scores`).
    #[arg(long, value_name = "FILE")]
    write_view_scores: Option<PathBuf>,
}

fn main() -> ExitCode {
    let args = Args::parse();
    match run(&args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("alc-scenario: {e}");
            ExitCode::FAILURE
        }
    }
}

fn write_file(path: &std::path::Path, text: &str) -> Result<(), String> {
    std::fs::write(path, text).map_err(|e| format!("{}: {e}", path.display()))
}

fn run(args: &Args) -> Result<(), String> {
    let grid = alc_formats::ros_map::read_ros_map(&args.map).map_err(|e| e.to_string())?;
    let config = ExplorationConfig {
        target_keyframes: args.keyframes,
        keyframe_spacing: args.spacing,
        sensor_range: args.sensor_range,
        lighthouse_spacing: args.lighthouse_spacing,
        ..ExplorationConfig::default()
    };
    let started = Instant::now();
    let exploration = Exploration::generate(&grid, &config, args.seed).map_err(|e| e.to_string())?;
    let seconds = started.elapsed().as_secs_f64();
    let map = if args.seen_map {
        exploration.seen_map_at(&grid, exploration.keyframe_count())
    } else {
        alc_formats::grid_to_proto(&grid)
    };
    drop(grid);
    let request = exploration.request(map);

    let graph = request.graph.as_ref().expect("a generated request has a graph");
    if let Some(path) = &args.write_g2o {
        write_file(path, &alc_formats::write_g2o(graph).map_err(|e| e.to_string())?)?;
    }
    if let Some(path) = &args.write_lighthouses {
        write_file(path, &files::format_lighthouses(&request.lighthouses))?;
    }
    if let Some(path) = &args.write_view_scores {
        write_file(path, &files::format_view_scores(graph))?;
    }
    let json = json::to_json(&request, "alc.v1.ComputeTargetRequest");
    let write = |out: &mut dyn Write| -> std::io::Result<()> {
        out.write_all(json.as_bytes())?;
        out.write_all(b"\n")?;
        out.flush()
    };
    match &args.output {
        Some(path) => {
            let file = std::fs::File::create(path).map_err(|e| format!("{}: {e}", path.display()))?;
            write(&mut std::io::BufWriter::new(file)).map_err(|e| format!("{}: {e}", path.display()))?;
        }
        None => write(&mut std::io::BufWriter::new(std::io::stdout().lock())).map_err(|e| format!("stdout: {e}"))?,
    }

    let coverage = match exploration.coverage_keyframes() {
        Some(k) => format!("covered after {k} keyframes"),
        None => "not yet covered".to_owned(),
    };
    eprintln!(
        "alc-scenario: {} keyframes, {} edges ({} loop closures), {} lighthouses, route {:.1} m, seen {:.1}% ({coverage}), generated in {:.3} s",
        exploration.keyframe_count(),
        exploration.edges().len(),
        exploration.loop_closure_count(),
        exploration.lighthouses().len(),
        exploration.route_length(),
        100.0 * exploration.seen_fraction(),
        seconds,
    );
    Ok(())
}
