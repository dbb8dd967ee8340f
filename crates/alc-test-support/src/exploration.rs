//! Exploration-like request sequences for the tests of maps and graphs by
//! reference (`tests/references.rs`, `tests/replicas.rs`).

use alc_wire as proto;
use alc_scenarios::exploration::{Exploration, ExplorationConfig};

/// The response with its timings zeroed: everything else must be equal bit
/// for bit between a full request and its reference.
pub fn untimed(mut r: proto::ComputeTargetResponse) -> proto::ComputeTargetResponse {
    if let Some(s) = r.statistics.as_mut() {
        s.compute_seconds = 0.0;
        s.search_seconds = 0.0;
    }
    r
}

/// A robot exploring a walled grid: its full requests over `steps` calls.
/// The graph grows at each call, the map grows in what was seen, every
/// other call changes a parameter, and (with `moves`) every third call a
/// loop closure moves the first half of the keyframes, as a SLAM back end
/// would.
pub fn requests(seed: u64, steps: usize, moves: bool) -> Vec<proto::ComputeTargetRequest> {
    let map = alc_scenarios::walled_grid(24.0, 16.0, 0.1, &[(6.0, 4.0, 8.0, 12.0), (14.0, 0.0, 16.0, 9.0)]);
    let grid = alc_formats::grid_from_proto(map);
    let config = ExplorationConfig { target_keyframes: 40 + 10 * steps, ..Default::default() };
    let e = Exploration::generate(&grid, &config, seed).expect("exploration");
    let n = e.keyframe_count();
    let mut shift = 0.0;
    (1..=steps)
        .map(|s| {
            let k = (n * s / steps).max(2);
            let mut r = e.request_at(e.seen_map_at(&grid, k), k);
            if moves && s % 3 == 0 {
                shift += 0.01 * (seed % 7 + 1) as f64;
            }
            if shift != 0.0 {
                for kf in r.graph.as_mut().unwrap().keyframes.iter_mut().take(k / 2) {
                    if let Some(proto::keyframe::Pose::Planar(p)) = kf.pose.as_mut() {
                        p.x += shift;
                        p.yaw += shift;
                    }
                }
            }
            if s % 2 == 0 {
                r.parameters = Some(proto::PlannerParameters { min_graph_distance: Some(2.0), ..Default::default() });
            }
            r
        })
        .collect()
}
