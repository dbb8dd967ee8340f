//! Exploration-like request sequences for the tests of maps and graphs by
//! reference (`tests/references.rs`, `tests/replicas.rs`), in 2D and 3D.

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

/// The same robot in 3D: [`requests`] with every keyframe lifted to a 3D
/// pose (a height and a small roll and pitch that vary along the way, the
/// quaternion sent a little off unit length, as a float32 pipeline sends
/// it) and every edge to a 3D measurement with a 6 × 6 information. The
/// lift is a function of the planar pose, so a keyframe a loop closure
/// moves changes every number of its 3D pose, and one it does not move
/// keeps its bits.
pub fn spatial_requests(seed: u64, steps: usize, moves: bool) -> Vec<proto::ComputeTargetRequest> {
    let mut requests = requests(seed, steps, moves);
    for r in &mut requests {
        let g = r.graph.as_mut().expect("a graph");
        for kf in &mut g.keyframes {
            let Some(proto::keyframe::Pose::Planar(p)) = kf.pose else { panic!("planar keyframes") };
            let (roll, pitch) = (0.02 * (0.7 * p.y).sin(), 0.02 * (0.5 * p.x).cos());
            // Roll about x, then pitch about y, then yaw about z.
            let [(sr, cr), (sp, cp), (sy, cy)] = [roll, pitch, p.yaw].map(|a| (a / 2.0).sin_cos());
            // Off unit length by up to 4e-7, by keyframe (within the 1e-5
            // the service accepts): a move XORs against these bits.
            let scale = 1.0 + 2e-7 * ((kf.id % 5) as f64 - 2.0);
            let q = proto::Quaternion {
                x: (sr * cp * cy - cr * sp * sy) * scale,
                y: (cr * sp * cy + sr * cp * sy) * scale,
                z: (cr * cp * sy - sr * sp * cy) * scale,
                w: (cr * cp * cy + sr * sp * sy) * scale,
            };
            kf.pose = Some(proto::keyframe::Pose::Spatial(proto::Pose3D {
                position: Some(proto::Vector3 { x: p.x, y: p.y, z: 0.05 * (0.3 * p.x).sin() }),
                orientation: Some(q),
            }));
        }
        for e in &mut g.edges {
            if let Some(proto::edge::Measurement::PlanarMeasurement(m)) = e.measurement {
                let (s, c) = (m.yaw / 2.0).sin_cos();
                e.measurement = Some(proto::edge::Measurement::SpatialMeasurement(proto::Pose3D {
                    position: Some(proto::Vector3 { x: m.x, y: m.y, z: 0.0 }),
                    orientation: Some(proto::Quaternion { x: 0.0, y: 0.0, z: s, w: c }),
                }));
            }
            if e.information.len() == 6 {
                e.information = spatial_information(&e.information);
            }
        }
    }
    requests
}

/// A planar information's upper triangle (x, y, yaw) as a 3D one over (x,
/// y, z, qx, qy, qz): x and y as they were, z as x, yaw on qz (half the
/// angle: four times the information, twice its cross terms), roll and
/// pitch as yaw.
fn spatial_information(planar: &[f64]) -> Vec<f64> {
    let p = |r: usize, c: usize| {
        let (r, c) = (r.min(c), r.max(c));
        // Index of (r, c) in the 3 × 3 upper triangle, row by row.
        planar[r * 3 - r * (r + 1) / 2 + c]
    };
    let mut m = [[0.0; 6]; 6];
    for (i, a) in [(0, 0), (1, 1), (5, 2)] {
        for (j, b) in [(0, 0), (1, 1), (5, 2)] {
            let scale = if i == 5 && j == 5 { 4.0 } else if i == 5 || j == 5 { 2.0 } else { 1.0 };
            m[i][j] = scale * p(a, b);
        }
    }
    m[2][2] = p(0, 0);
    m[3][3] = 4.0 * p(2, 2);
    m[4][4] = 4.0 * p(2, 2);
    (0..6).flat_map(|r| (r..6).map(move |c| (r, c))).map(|(r, c)| m[r][c]).collect()
}
