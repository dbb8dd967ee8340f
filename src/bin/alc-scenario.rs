//! `alc-scenario`: generates a ComputeTarget request from a simulated
//! exploration of a ROS map and writes it as proto3 JSON, ready for
//! `grpcurl -d @ ... alc.v1.ActiveLoopClosure/ComputeTarget < FILE`.

use alc::scenarios::exploration::{Exploration, ExplorationConfig};
use clap::Parser;
use prost::Message;
use prost_reflect::{DescriptorPool, DynamicMessage};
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

/// The request as a reflective message, whose serde serialization is the
/// canonical proto3 JSON mapping (camelCase names, uint64 as strings, bytes
/// as base64, defaults left out) that grpcurl reads.
fn to_dynamic(request: &alc::proto::ComputeTargetRequest) -> Result<DynamicMessage, String> {
    let pool = DescriptorPool::decode(alc::proto::FILE_DESCRIPTOR_SET).map_err(|e| e.to_string())?;
    let descriptor = pool
        .get_message_by_name("alc.v1.ComputeTargetRequest")
        .ok_or("alc.v1.ComputeTargetRequest missing from the descriptor set")?;
    DynamicMessage::decode(descriptor, request.encode_to_vec().as_slice()).map_err(|e| e.to_string())
}

fn run(args: &Args) -> Result<(), String> {
    let grid = alc::io::ros_map::read_ros_map(&args.map).map_err(|e| e.to_string())?;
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
        alc::io::grid_to_proto(&grid)
    };
    drop(grid);
    let request = exploration.request(map);

    let dynamic = to_dynamic(&request)?;
    let write = |out: &mut dyn Write| -> std::io::Result<()> {
        serde_json::to_writer(&mut *out, &dynamic)?;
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

#[cfg(test)]
mod tests {
    use super::*;
    use alc::core::grid::OccupancyGrid;
    use alc::proto::edge::Measurement::PlanarMeasurement;
    use alc::proto::keyframe::Pose;

    #[test]
    fn json_reads_back_as_the_same_request() {
        let map = alc::scenarios::walled_grid(8.0, 5.0, 0.05, &[(3.9, 0.0, 4.1, 3.0)]);
        let grid = OccupancyGrid {
            resolution: map.resolution,
            origin_x: 0.0,
            origin_y: 0.0,
            origin_yaw: 0.0,
            width: map.width as usize,
            height: map.height as usize,
            cells: map.data.clone(),
        };
        let config = ExplorationConfig { target_keyframes: 300, ..ExplorationConfig::default() };
        let request = Exploration::generate(&grid, &config, 3).unwrap().request(map);
        let json = serde_json::to_string(&to_dynamic(&request).unwrap()).unwrap();
        assert!(json.contains("\"robotKeyframeId\":\"299\"") && json.contains("EDGE_KIND_ODOMETRY"));
        let descriptor = DescriptorPool::decode(alc::proto::FILE_DESCRIPTOR_SET)
            .unwrap()
            .get_message_by_name("alc.v1.ComputeTargetRequest")
            .unwrap();
        let mut de = serde_json::Deserializer::from_str(&json);
        let back: alc::proto::ComputeTargetRequest =
            DynamicMessage::deserialize(descriptor, &mut de).unwrap().transcode_to().unwrap();
        // serde_json's default float parser may miss the last bit (it is
        // not built with `float_roundtrip`); grpcurl's is exact. So floats
        // are compared to a relative 1e-15, everything else exactly.
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-15 * a.abs().max(1.0);
        let (g, h) = (request.graph.as_ref().unwrap(), back.graph.as_ref().unwrap());
        assert_eq!(g.robot_keyframe_id, h.robot_keyframe_id);
        assert_eq!(g.keyframes.len(), h.keyframes.len());
        for (a, b) in g.keyframes.iter().zip(&h.keyframes) {
            let (Some(Pose::Planar(p)), Some(Pose::Planar(q))) = (a.pose, b.pose) else { panic!("planar poses") };
            assert_eq!(a.id, b.id);
            assert!(close(a.view_score, b.view_score) && close(p.x, q.x) && close(p.y, q.y) && close(p.yaw, q.yaw));
        }
        assert_eq!(g.edges.len(), h.edges.len());
        for (a, b) in g.edges.iter().zip(&h.edges) {
            let (Some(PlanarMeasurement(p)), Some(PlanarMeasurement(q))) = (a.measurement, b.measurement) else {
                panic!("planar measurements")
            };
            assert_eq!((a.from_id, a.to_id, a.kind), (b.from_id, b.to_id, b.kind));
            assert!(close(p.x, q.x) && close(p.y, q.y) && close(p.yaw, q.yaw));
            assert!(a.information.iter().zip(&b.information).all(|(&x, &y)| close(x, y)));
        }
        assert_eq!(back.map, request.map);
        assert_eq!(back.lighthouses, request.lighthouses);
        assert_eq!((back.traversability, back.parameters), (None, None));
    }
}
