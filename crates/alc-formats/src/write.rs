//! Writing a wire pose graph as a g2o file, the inverse of
//! [`parse_graph`](super::parse_graph) followed by
//! [`GraphFile::to_proto_graph`](super::GraphFile::to_proto_graph): planar
//! graphs as `VERTEX_SE2`/`EDGE_SE2`, spatial ones as
//! `VERTEX_SE3:QUAT`/`EDGE_SE3:QUAT`, `PRIOR` edges as `FIX`. View scores,
//! edge kinds and the robot keyframe are not part of g2o: reading the file
//! back infers kinds from the ids (consecutive: odometry) and the caller
//! supplies the rest.

use alc_wire::{self as proto, edge::Measurement, keyframe::Pose};
use std::fmt::Write;

/// Why a graph cannot be written as g2o.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum WriteG2oError {
    /// A keyframe or edge has no pose, or mixes planar and spatial.
    #[error("{what}: {problem}")]
    Unrepresentable {
        /// `keyframes[i]` or `edges[i]`.
        what: String,
        /// Why.
        problem: String,
    },
}

fn bad(what: String, problem: &str) -> WriteG2oError {
    WriteG2oError::Unrepresentable { what, problem: problem.into() }
}

/// Full precision: `{}` on f64 prints the shortest text that reads back as
/// the same number.
fn numbers(out: &mut String, values: impl IntoIterator<Item = f64>) {
    for v in values {
        let _ = write!(out, " {v}");
    }
}

fn position(p: &proto::Pose3D) -> [f64; 7] {
    let t = p.position.unwrap_or_default();
    let q = p.orientation.unwrap_or(proto::Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 1.0 });
    [t.x, t.y, t.z, q.x, q.y, q.z, q.w]
}

/// The relative pose `x_i⁻¹ · x_j` of two keyframes' poses.
fn relative(from: &Pose, to: &Pose) -> Option<[f64; 7]> {
    match (from, to) {
        (Pose::Planar(a), Pose::Planar(b)) => {
            let iso = |p: &proto::Pose2D| nalgebra::Isometry2::new(nalgebra::Vector2::new(p.x, p.y), p.yaw);
            let d = iso(a).inv_mul(&iso(b));
            Some([d.translation.x, d.translation.y, d.rotation.angle(), 0.0, 0.0, 0.0, 0.0])
        }
        (Pose::Spatial(a), Pose::Spatial(b)) => {
            let iso = |p: &proto::Pose3D| {
                let [x, y, z, qx, qy, qz, qw] = position(p);
                nalgebra::Isometry3::from_parts(
                    nalgebra::Translation3::new(x, y, z),
                    nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(qw, qx, qy, qz)),
                )
            };
            let d = iso(a).inv_mul(&iso(b));
            let (t, q) = (d.translation.vector, d.rotation.quaternion());
            Some([t.x, t.y, t.z, q.i, q.j, q.k, q.w])
        }
        _ => None,
    }
}

/// The graph as g2o text. Edge information is written as given (6 or 21
/// upper-triangle entries); an edge without it gets the identity, which
/// g2o readers need and which the planner only uses for Neighbor D-opt.
/// An edge without a measurement gets the relative pose of its keyframes
/// (the service needs measurements only for covariance recovery).
pub fn write_g2o(graph: &proto::PoseGraph) -> Result<String, WriteG2oError> {
    let poses: std::collections::HashMap<u64, &Pose> = graph.keyframes.iter().filter_map(|k| Some((k.id, k.pose.as_ref()?))).collect();
    let spatial = matches!(graph.keyframes.first().and_then(|k| k.pose.as_ref()), Some(Pose::Spatial(_)));
    let mut out = String::with_capacity(64 * (graph.keyframes.len() + graph.edges.len()));
    for (i, kf) in graph.keyframes.iter().enumerate() {
        match (&kf.pose, spatial) {
            (Some(Pose::Planar(p)), false) => {
                let _ = write!(out, "VERTEX_SE2 {}", kf.id);
                numbers(&mut out, [p.x, p.y, p.yaw]);
            }
            (Some(Pose::Spatial(p)), true) => {
                let _ = write!(out, "VERTEX_SE3:QUAT {}", kf.id);
                numbers(&mut out, position(p));
            }
            (None, _) => return Err(bad(format!("keyframes[{i}]"), "has no pose")),
            _ => return Err(bad(format!("keyframes[{i}]"), "mixes planar and spatial poses")),
        }
        out.push('\n');
    }
    let (dim, tag) = if spatial { (6, "EDGE_SE3:QUAT") } else { (3, "EDGE_SE2") };
    let identity: Vec<f64> = (0..dim).flat_map(|r| (r..dim).map(move |c| if r == c { 1.0 } else { 0.0 })).collect();
    for (i, e) in graph.edges.iter().enumerate() {
        if e.kind() == proto::EdgeKind::Prior {
            let _ = writeln!(out, "FIX {}", e.from_id);
            continue;
        }
        let _ = write!(out, "{tag} {} {}", e.from_id, e.to_id);
        match (&e.measurement, spatial) {
            (Some(Measurement::PlanarMeasurement(p)), false) => numbers(&mut out, [p.x, p.y, p.yaw]),
            (Some(Measurement::SpatialMeasurement(p)), true) => numbers(&mut out, position(p)),
            (None, _) => {
                let derived = poses.get(&e.from_id).zip(poses.get(&e.to_id)).and_then(|(a, b)| relative(a, b));
                let Some(d) = derived else {
                    return Err(bad(format!("edges[{i}]"), "has no measurement, and its keyframes no poses to derive one"));
                };
                numbers(&mut out, d[..if spatial { 7 } else { 3 }].iter().copied());
            }
            _ => return Err(bad(format!("edges[{i}]"), "mixes planar and spatial poses")),
        }
        match e.information.len() {
            0 => numbers(&mut out, identity.iter().copied()),
            n if n == identity.len() => numbers(&mut out, e.information.iter().copied()),
            n => return Err(bad(format!("edges[{i}].information"), &format!("has {n} entries, expected {}", identity.len()))),
        }
        out.push('\n');
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_written_spatial_graph_with_a_prior_reads_back_the_same() {
        let q = proto::Quaternion { x: 0.0, y: 0.0, z: 0.6, w: 0.8 };
        let pose = |x: f64| proto::Pose3D { position: Some(proto::Vector3 { x, y: 2.0, z: 0.25 }), orientation: Some(q) };
        let graph = proto::PoseGraph {
            keyframes: (0..2).map(|i| proto::Keyframe { id: i, view_score: 1.0, pose: Some(Pose::Spatial(pose(i as f64))) }).collect(),
            edges: vec![
                proto::Edge {
                    from_id: 0,
                    to_id: 1,
                    kind: proto::EdgeKind::Odometry as i32,
                    information: (0..21).map(|k| k as f64 + 0.5).collect(),
                    measurement: Some(Measurement::SpatialMeasurement(pose(1.0))),
                },
                proto::Edge { from_id: 0, to_id: 0, kind: proto::EdgeKind::Prior as i32, information: vec![], measurement: Some(Measurement::SpatialMeasurement(pose(0.0))) },
            ],
            robot_keyframe_id: Some(1),
        };
        let text = write_g2o(&graph).unwrap();
        assert!(text.contains("FIX 0\n"), "{text}");
        let read = crate::parse_graph(&text, "s.g2o").unwrap().to_proto_graph(1, |_| 1.0);
        assert_eq!(read.keyframes, graph.keyframes);
        assert_eq!(read.edges, graph.edges);
    }

}
