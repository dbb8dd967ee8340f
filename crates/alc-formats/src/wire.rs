//! Conversion of a [`GraphFile`] into the wire [`PoseGraph`](alc_wire::PoseGraph).

use super::GraphFile;
use alc_core::Pose;
use alc_wire as proto;

fn pose2d(p: &nalgebra::Isometry2<f64>) -> proto::Pose2D {
    proto::Pose2D { x: p.translation.x, y: p.translation.y, yaw: p.rotation.angle() }
}

fn pose3d(p: &nalgebra::Isometry3<f64>) -> proto::Pose3D {
    let t = &p.translation.vector;
    let q = p.rotation.quaternion();
    proto::Pose3D {
        position: Some(proto::Vector3 { x: t.x, y: t.y, z: t.z }),
        orientation: Some(proto::Quaternion { x: q.i, y: q.j, z: q.k, w: q.w }),
    }
}

fn keyframe_pose(pose: &Pose) -> proto::keyframe::Pose {
    match pose {
        Pose::Planar(p) => proto::keyframe::Pose::Planar(pose2d(p)),
        Pose::Spatial(p) => proto::keyframe::Pose::Spatial(pose3d(p)),
    }
}

fn measurement(pose: &Pose) -> proto::edge::Measurement {
    match pose {
        Pose::Planar(p) => proto::edge::Measurement::PlanarMeasurement(pose2d(p)),
        Pose::Spatial(p) => proto::edge::Measurement::SpatialMeasurement(pose3d(p)),
    }
}

impl GraphFile {
    /// The graph as the service receives it.
    ///
    /// * One keyframe per vertex, in id order, with its pose (quaternion
    ///   `x, y, z, w`) and `view_score(id)` as `s_v`.
    /// * One edge per file edge, `from_id`/`to_id` as in the file, kind
    ///   `ODOMETRY` when the ids are consecutive (`|i − j| = 1`) and
    ///   `LOOP_CLOSURE` otherwise, with the measurement and the information
    ///   upper triangle as read (g2o order, the proto's).
    /// * One `PRIOR` edge (`from_id == to_id`) per `FIX`ed vertex, with the
    ///   vertex pose as measurement and no information.
    ///
    /// `robot_keyframe_id` is copied as is; the service checks that it names
    /// a keyframe.
    pub fn to_proto_graph(&self, robot_keyframe_id: u64, view_score: impl Fn(u64) -> f64) -> proto::PoseGraph {
        let keyframes = self
            .vertices
            .iter()
            .map(|v| proto::Keyframe { id: v.id, view_score: view_score(v.id), pose: Some(keyframe_pose(&v.pose)) })
            .collect();
        let mut edges: Vec<proto::Edge> = self
            .edges
            .iter()
            .map(|e| {
                let kind =
                    if e.from.abs_diff(e.to) == 1 { proto::EdgeKind::Odometry } else { proto::EdgeKind::LoopClosure };
                proto::Edge {
                    from_id: e.from,
                    to_id: e.to,
                    kind: kind as i32,
                    information: e.information_upper.clone(),
                    measurement: Some(measurement(&e.measurement)),
                }
            })
            .collect();
        for &id in &self.fixed {
            let Some(vertex) = self.vertices.iter().find(|v| v.id == id) else { continue };
            edges.push(proto::Edge {
                from_id: id,
                to_id: id,
                kind: proto::EdgeKind::Prior as i32,
                information: Vec::new(),
                measurement: Some(measurement(&vertex.pose)),
            });
        }
        proto::PoseGraph { keyframes, edges, robot_keyframe_id: Some(robot_keyframe_id) }
    }
}

/// The grid as the service receives it: `OccupancyGrid` with the same cells
/// (row-major from cell (0, 0), int8 bytes).
pub fn grid_to_proto(grid: &alc_core::grid::OccupancyGrid) -> proto::OccupancyGrid {
    proto::OccupancyGrid {
        resolution: grid.resolution,
        origin: Some(proto::Pose2D { x: grid.origin_x, y: grid.origin_y, yaw: grid.origin_yaw }),
        width: grid.width as u32,
        height: grid.height as u32,
        data: grid.cells.clone(),
    }
}

/// The inverse of [`grid_to_proto`], unchecked: for grids this program
/// made (the service validates what clients send).
pub fn grid_from_proto(p: proto::OccupancyGrid) -> alc_core::grid::OccupancyGrid {
    let o = p.origin.unwrap_or_default();
    alc_core::grid::OccupancyGrid {
        resolution: p.resolution,
        origin_x: o.x,
        origin_y: o.y,
        origin_yaw: o.yaw,
        width: p.width as usize,
        height: p.height as usize,
        cells: p.data,
    }
}
