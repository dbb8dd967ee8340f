//! Tests of the pose-graph readers on the repository's real data
//! (`data/graphs/`), on hand-made graphs, on malformed files and on garbage.

use super::*;
use alc_wire as proto;
use nalgebra::{Isometry2, Isometry3, Translation3, UnitQuaternion, Vector2, Vector3};
use std::collections::HashSet;
use std::path::PathBuf;

fn data(name: &str) -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../data/graphs")).join(name)
}

fn read(name: &str) -> GraphFile {
    read_graph(&data(name)).unwrap_or_else(|e| panic!("{e}"))
}

fn text(name: &str) -> String {
    std::fs::read_to_string(data(name)).unwrap()
}

fn planar(p: &Pose) -> Isometry2<f64> {
    match p {
        Pose::Planar(p) => *p,
        Pose::Spatial(_) => panic!("expected a planar pose"),
    }
}

fn spatial(p: &Pose) -> Isometry3<f64> {
    match p {
        Pose::Spatial(p) => *p,
        Pose::Planar(_) => panic!("expected a spatial pose"),
    }
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

/// Asserts `a ≈ b` as rigid transforms (translation and rotation angle).
fn assert_same_pose(a: &Pose, b: &Pose, tol: f64, what: &str) {
    match (a, b) {
        (Pose::Planar(a), Pose::Planar(b)) => {
            let d = a.inverse() * b;
            assert!(d.translation.vector.norm() < tol && d.rotation.angle().abs() < tol, "{what}: {a} vs {b}");
        }
        (Pose::Spatial(a), Pose::Spatial(b)) => {
            let d = a.inverse() * b;
            assert!(d.translation.vector.norm() < tol && d.rotation.angle() < tol, "{what}: {a} vs {b}");
        }
        _ => panic!("{what}: pose kinds differ"),
    }
}

// ---------------------------------------------------------------- real data

#[test]
fn w100_counts_and_spot_values() {
    let g = read("w100.graph");
    assert_eq!(g.kind, PoseKind::Planar);
    assert_eq!(g.vertices.len(), 100);
    // 300 EDGE2 lines; the 40 EQUIV lines (401-440) are ignored.
    assert_eq!(g.edges.len(), 300);
    assert!(g.fixed.is_empty());
    assert!(g.vertices.iter().enumerate().all(|(i, v)| v.id == i as u64 && v.line == Some(i + 1)));

    // Line 1: `VERTEX2 0 0 0 0`.
    assert_eq!(planar(&g.vertices[0].pose), Isometry2::identity());
    // Line 2: `VERTEX2 1 0.995595 0.0837204 0.0146728`.
    let v1 = planar(&g.vertices[1].pose);
    assert_eq!((v1.translation.x, v1.translation.y), (0.995595, 0.0837204));
    assert!(close(v1.rotation.angle(), 0.0146728, 1e-15));
    // Line 100: `VERTEX2 99 -1.32193 -0.941704 1.35348`.
    let v99 = planar(&g.vertices[99].pose);
    assert_eq!((v99.translation.x, v99.translation.y), (-1.32193, -0.941704));
    assert!(close(v99.rotation.angle(), 1.35348, 1e-15));

    // Line 101: `EDGE2 1 0 -0.99879 0.0417574 -0.00818381 1 0 1 1 0 0`:
    // TORO's I11 I12 I22 I33 I13 I23 = 1 0 1 1 0 0 is g2o's
    // I11 I12 I13 I22 I23 I33 = 1 0 0 1 0 1.
    let e = &g.edges[0];
    assert_eq!((e.from, e.to, e.line), (1, 0, 101));
    let m = planar(&e.measurement);
    assert_eq!((m.translation.x, m.translation.y), (-0.99879, 0.0417574));
    assert!(close(m.rotation.angle(), -0.00818381, 1e-15));
    assert_eq!(e.information_upper, vec![1.0, 0.0, 0.0, 1.0, 0.0, 1.0]);
    assert!(g.edges.iter().all(|e| e.information_upper == [1.0, 0.0, 0.0, 1.0, 0.0, 1.0]));

    // Line 399: `EDGE2 99 20 1.00089 0.0504254 -3.15355 ...`: the yaw lies
    // below -π and wraps.
    let e = &g.edges[298];
    assert_eq!((e.from, e.to, e.line), (99, 20, 399));
    assert!(close(planar(&e.measurement).rotation.angle(), -3.15355 + 2.0 * std::f64::consts::PI, 1e-12));
    // Line 400: `EDGE2 99 98 -1.00067 -0.053216 -0.0254751 1 0 1 1 0 0`.
    let e = &g.edges[299];
    assert_eq!((e.from, e.to, e.line), (99, 98, 400));
    let m = planar(&e.measurement);
    assert_eq!((m.translation.x, m.translation.y), (-1.00067, -0.053216));

    // Every w100 edge runs from the newer vertex to the older one.
    assert!(g.edges.iter().all(|e| e.from > e.to));
}

#[test]
fn toro_information_is_reordered_into_g2o_order() {
    let g = parse_graph("VERTEX2 0 0 0 0\nVERTEX2 1 1 0 0\nEDGE2 0 1 1 0 0 11 12 22 33 13 23\n", "t.graph").unwrap();
    assert_eq!(g.edges[0].information_upper, vec![11.0, 12.0, 13.0, 22.0, 23.0, 33.0]);
    let g =
        parse_graph("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nEDGE_SE2 0 1 1 0 0 11 12 13 22 23 33\n", "t.g2o").unwrap();
    assert_eq!(g.edges[0].information_upper, vec![11.0, 12.0, 13.0, 22.0, 23.0, 33.0]);
}

#[test]
fn intel_counts_and_spot_values() {
    let g = read("intel.g2o");
    assert_eq!(g.kind, PoseKind::Planar);
    assert_eq!(g.vertices.len(), 1728);
    assert_eq!(g.edges.len(), 2512);
    assert!(g.fixed.is_empty());
    assert!(g.vertices.iter().enumerate().all(|(i, v)| v.id == i as u64 && v.line == Some(i + 1)));

    // Line 1728: `VERTEX_SE2 1727 -0.690612 -0.0438735 -0.0291614`.
    let v = planar(&g.vertices[1727].pose);
    assert_eq!((v.translation.x, v.translation.y), (-0.690612, -0.0438735));
    assert!(close(v.rotation.angle(), -0.0291614, 1e-15));

    // Line 1729: `EDGE_SE2 0 1 0.144012 -0.004462 -0.017453 115.187 -9.86523
    // -7.085 347.418 185.36 224.616` (g2o order, copied as is).
    let e = &g.edges[0];
    assert_eq!((e.from, e.to, e.line), (0, 1, 1729));
    let m = planar(&e.measurement);
    assert_eq!((m.translation.x, m.translation.y), (0.144012, -0.004462));
    assert!(close(m.rotation.angle(), -0.017453, 1e-15));
    assert_eq!(e.information_upper, vec![115.187, -9.86523, -7.085, 347.418, 185.36, 224.616]);

    // Line 4240: `EDGE_SE2 1514 1702 0.000535 0.101042 -2.31277 136.087
    // -18.871 21.7699 129.504 -16.8313 140.379`.
    let e = &g.edges[2511];
    assert_eq!((e.from, e.to, e.line), (1514, 1702, 4240));
    assert!(close(planar(&e.measurement).rotation.angle(), -2.31277, 1e-15));
    assert_eq!(e.information_upper, vec![136.087, -18.871, 21.7699, 129.504, -16.8313, 140.379]);

    assert!(g.edges.iter().all(|e| e.from < e.to));
    assert_eq!(g.edges.iter().filter(|e| e.to - e.from == 1).count(), 1727);
}

#[test]
fn sphere2500_counts_and_spot_values() {
    let g = read("sphere2500.g2o");
    assert_eq!(g.kind, PoseKind::Spatial);
    assert_eq!(g.vertices.len(), 2500);
    assert_eq!(g.edges.len(), 4949);
    assert!(g.fixed.is_empty());
    assert!(g.vertices.iter().enumerate().all(|(i, v)| v.id == i as u64 && v.line == Some(i + 1)));

    // Line 1: `VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1 `.
    assert_eq!(spatial(&g.vertices[0].pose), Isometry3::identity());
    // Line 2500: `VERTEX_SE3:QUAT 2499 44.4728 49.3803 -86.238 0.487649
    // -0.504993 0.228516 -0.674508 ` (normalised, sign kept).
    let v = spatial(&g.vertices[2499].pose);
    assert_eq!(v.translation.vector, Vector3::new(44.4728, 49.3803, -86.238));
    let raw = [0.487649, -0.504993, 0.228516, -0.674508];
    let norm = raw.iter().map(|c| c * c).sum::<f64>().sqrt();
    let q = v.rotation.quaternion();
    for (got, want) in [q.i, q.j, q.k, q.w].into_iter().zip(raw) {
        assert!(close(got, want / norm, 1e-15), "{got} vs {want}");
    }
    assert!(close(v.rotation.norm(), 1.0, 1e-15));

    // Line 2501: `EDGE_SE3:QUAT 0 1 0.341895 -0.0416997 0.0330394 -0.00189341
    // 0.00395691 0.0899835 0.995934  10 0 0 0 0 0 10 0 0 0 0 10 0 0 0 400.021
    // 0.00193512 2.06612 399.993 0.496977 99.203`.
    let e = &g.edges[0];
    assert_eq!((e.from, e.to, e.line), (0, 1, 2501));
    let m = spatial(&e.measurement);
    assert_eq!(m.translation.vector, Vector3::new(0.341895, -0.0416997, 0.0330394));
    assert!(close(m.rotation.quaternion().k, 0.0899835, 1e-6));
    #[rustfmt::skip]
    let info = vec![
        10.0, 0.0, 0.0, 0.0, 0.0, 0.0,
        10.0, 0.0, 0.0, 0.0, 0.0,
        10.0, 0.0, 0.0, 0.0,
        400.021, 0.00193512, 2.06612,
        399.993, 0.496977,
        99.203,
    ];
    assert_eq!(e.information_upper, info);
    // Line 7449: `EDGE_SE3:QUAT 2449 2499 ...  399.661 -10.076 100.337 `.
    let e = &g.edges[4948];
    assert_eq!((e.from, e.to, e.line), (2449, 2499, 7449));
    assert_eq!(e.information_upper.len(), 21);
    assert_eq!(e.information_upper[18..], [399.661, -10.076, 100.337]);

    assert!(g.edges.iter().all(|e| e.from < e.to));
    assert_eq!(g.edges.iter().filter(|e| e.to - e.from == 1).count(), 2499);
}

#[test]
fn format_is_chosen_by_content_not_extension() {
    let a = parse_graph(&text("w100.graph"), "w100.g2o").unwrap();
    let b = parse_graph(&text("w100.graph"), "whatever").unwrap();
    assert_eq!(a, b);
    assert_eq!(a, read("w100.graph"));
}

#[test]
fn w100_to_proto_graph() {
    let g = read("w100.graph");
    let pg = g.to_proto_graph(99, |id| id as f64 / 100.0);
    assert_eq!(pg.robot_keyframe_id, Some(99));
    assert_eq!(pg.keyframes.len(), 100);
    assert_eq!(pg.edges.len(), 300);
    let ids: HashSet<u64> = pg.keyframes.iter().map(|k| k.id).collect();
    assert_eq!(ids.len(), 100);
    assert!(pg.edges.iter().all(|e| ids.contains(&e.from_id) && ids.contains(&e.to_id) && e.from_id != e.to_id));
    let count = |kind: proto::EdgeKind| pg.edges.iter().filter(|e| e.kind == kind as i32).count();
    assert_eq!(count(proto::EdgeKind::Odometry), 99);
    assert_eq!(count(proto::EdgeKind::LoopClosure), 201);
    assert_eq!(count(proto::EdgeKind::Prior), 0);
    assert!(pg.edges.iter().all(|e| e.information == [1.0, 0.0, 0.0, 1.0, 0.0, 1.0]));

    let k = &pg.keyframes[1];
    assert_eq!(k.view_score, 0.01);
    let Some(proto::keyframe::Pose::Planar(p)) = k.pose else { panic!("planar pose expected") };
    assert_eq!((p.x, p.y), (0.995595, 0.0837204));
    assert!(close(p.yaw, 0.0146728, 1e-15));
    let e = &pg.edges[0];
    assert_eq!((e.from_id, e.to_id), (1, 0));
    let Some(proto::edge::Measurement::PlanarMeasurement(m)) = e.measurement else { panic!("planar measurement") };
    assert_eq!((m.x, m.y), (-0.99879, 0.0417574));
    assert!(close(m.yaw, -0.00818381, 1e-15));
}

#[test]
fn sphere2500_to_proto_graph() {
    let g = read("sphere2500.g2o");
    let pg = g.to_proto_graph(2499, |_| 0.5);
    assert_eq!(pg.keyframes.len(), 2500);
    let count = |kind: proto::EdgeKind| pg.edges.iter().filter(|e| e.kind == kind as i32).count();
    assert_eq!(count(proto::EdgeKind::Odometry), 2499);
    assert_eq!(count(proto::EdgeKind::LoopClosure), 2450);
    assert!(pg.edges.iter().all(|e| e.information.len() == 21));
    let Some(proto::keyframe::Pose::Spatial(p)) = pg.keyframes[2499].pose else { panic!("spatial pose") };
    let (t, q) = (p.position.unwrap(), p.orientation.unwrap());
    assert_eq!((t.x, t.y, t.z), (44.4728, 49.3803, -86.238));
    assert!(close(q.w, -0.674508, 1e-6) && close(q.x, 0.487649, 1e-6));
    assert!(close((q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w).sqrt(), 1.0, 1e-12));
    let Some(proto::edge::Measurement::SpatialMeasurement(m)) = pg.edges[0].measurement else { panic!() };
    assert_eq!(m.position.unwrap().x, 0.341895);
}

#[test]
fn intel_to_proto_graph_splits_kinds() {
    let pg = read("intel.g2o").to_proto_graph(0, |_| 1.0);
    let odometry = pg.edges.iter().filter(|e| e.kind == proto::EdgeKind::Odometry as i32).count();
    assert_eq!((odometry, pg.edges.len() - odometry), (1727, 785));
}

#[test]
fn fixed_vertices_become_priors() {
    let text = "VERTEX_SE2 0 1 2 0.5\nVERTEX_SE2 1 2 2 0.5\nVERTEX_SE2 5 3 2 0.5\nFIX 5\nFIX 0 5\n\
                EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\nEDGE_SE2 1 5 1 0 0 1 0 0 1 0 1\n";
    let g = parse_graph(text, "fix.g2o").unwrap();
    assert_eq!(g.fixed, vec![0, 5]);
    let pg = g.to_proto_graph(5, |_| 0.0);
    assert_eq!(pg.edges.len(), 4);
    assert_eq!(pg.edges[0].kind, proto::EdgeKind::Odometry as i32);
    assert_eq!(pg.edges[1].kind, proto::EdgeKind::LoopClosure as i32);
    let priors: Vec<_> = pg.edges[2..].iter().collect();
    assert!(priors.iter().all(|e| e.kind == proto::EdgeKind::Prior as i32 && e.information.is_empty()));
    assert_eq!(priors.iter().map(|e| (e.from_id, e.to_id)).collect::<Vec<_>>(), vec![(0, 0), (5, 5)]);
    let Some(proto::edge::Measurement::PlanarMeasurement(m)) = priors[1].measurement else { panic!() };
    assert_eq!((m.x, m.y), (3.0, 2.0));
    assert!(close(m.yaw, 0.5, 1e-15));
}

// ---------------------------------------------------------------- chaining

/// Writes `x_i⁻¹ x_j` of `poses` for each `(i, j)` as an edge line.
fn planar_edges(poses: &[(u64, Isometry2<f64>)], pairs: &[(u64, u64)], toro: bool) -> String {
    let get = |id: u64| poses.iter().find(|p| p.0 == id).unwrap().1;
    let mut out = String::new();
    for &(i, j) in pairs {
        let m = get(i).inverse() * get(j);
        let (x, y, t) = (m.translation.x, m.translation.y, m.rotation.angle());
        if toro {
            out += &format!("EDGE2 {i} {j} {x} {y} {t} 1 0 1 1 0 0\n");
        } else {
            out += &format!("EDGE_SE2 {i} {j} {x} {y} {t} 1 0 0 1 0 1\n");
        }
    }
    out
}

fn hand_made_planar() -> Vec<(u64, Isometry2<f64>)> {
    vec![
        (3, Isometry2::identity()),
        (4, Isometry2::new(Vector2::new(1.0, 0.2), 0.3)),
        (5, Isometry2::new(Vector2::new(1.5, 1.4), 1.9)),
        (7, Isometry2::new(Vector2::new(-0.5, 2.5), 3.1)),
        (8, Isometry2::new(Vector2::new(-1.7, 0.9), -2.2)),
        (12, Isometry2::new(Vector2::new(-0.4, -0.6), -0.7)),
    ]
}

// Edges in both directions, a loop closure, ids not contiguous.
const PAIRS: &[(u64, u64)] = &[(3, 4), (5, 4), (5, 7), (8, 7), (8, 12), (12, 3), (7, 3)];

#[test]
fn chaining_planar_edges_only_reproduces_vertices() {
    let poses = hand_made_planar();
    for toro in [false, true] {
        let g = parse_graph(&planar_edges(&poses, PAIRS, toro), "edges-only").unwrap();
        assert_eq!(g.kind, PoseKind::Planar);
        assert_eq!(g.vertices.iter().map(|v| v.id).collect::<Vec<_>>(), vec![3, 4, 5, 7, 8, 12]);
        for (v, (id, p)) in g.vertices.iter().zip(&poses) {
            assert_eq!((v.id, v.line), (*id, None));
            assert_same_pose(&v.pose, &Pose::Planar(*p), 1e-9, &format!("vertex {id}"));
        }
        assert_eq!(g.edges.len(), PAIRS.len());
    }
}

#[test]
fn an_edge_naming_a_vertex_without_a_record_is_an_error_when_the_file_has_vertex_records() {
    // The issue's case: vertex records, and one edge with a typo in an id.
    let text = format!("{V0}{V1}EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\nEDGE_SE2 1 9999 1 0 0 1 0 0 1 0 1\n");
    let e = error(&text);
    assert_eq!(e.to_string(), "bad.g2o:4: `EDGE_SE2` names vertex 9999, which has no `VERTEX_SE2` record");
    // The first such edge is named, even when a later one names a lower id.
    let text = format!("{V0}{V1}EDGE_SE2 0 50 1 0 0 1 0 0 1 0 1\nEDGE_SE2 7 1 1 0 0 1 0 0 1 0 1\n");
    assert_error(&text, 3, "names vertex 50, which has no");
    // TORO and SE(3) name their own tags.
    let toro = "VERTEX2 0 0 0 0\nEDGE2 0 3 1 0 0 1 0 1 1 0 0\n";
    assert_eq!(error(toro).to_string(), "bad.g2o:2: `EDGE2` names vertex 3, which has no `VERTEX2` record");
    let se3 = format!("VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nEDGE_SE3:QUAT 0 5 1 0 0 0 0 0 1{}\n", " 1 0 0 0 0 0 1 0 0 0 0 1 0 0 0 1 0 0 1 0 1");
    assert_error(&se3, 2, "`EDGE_SE3:QUAT` names vertex 5, which has no `VERTEX_SE3:QUAT` record");
    // The real intel.g2o with one edge's id mistyped: refused at its line.
    let intel = std::fs::read_to_string(data("intel.g2o")).unwrap();
    let (n, edge) = intel.lines().enumerate().find(|(_, l)| l.starts_with("EDGE_SE2 100 101 ")).expect("edge 100-101");
    let typo = intel.replacen(edge, &edge.replacen("EDGE_SE2 100 101 ", "EDGE_SE2 100 9999 ", 1), 1);
    let e = parse_graph(&typo, "intel.g2o").unwrap_err();
    assert_eq!(e.to_string(), format!("intel.g2o:{}: `EDGE_SE2` names vertex 9999, which has no `VERTEX_SE2` record", n + 1));
}

#[test]
fn chaining_spatial_edges_only_reproduces_vertices() {
    let rot = |ax: f64, ay: f64, az: f64| UnitQuaternion::from_euler_angles(ax, ay, az);
    let poses = [
        (0u64, Isometry3::identity()),
        (1, Isometry3::from_parts(Translation3::new(1.0, 0.1, -0.2), rot(0.1, -0.2, 0.3))),
        (2, Isometry3::from_parts(Translation3::new(1.8, 1.2, 0.4), rot(-0.7, 0.4, 1.9))),
        (3, Isometry3::from_parts(Translation3::new(0.3, 2.2, 1.1), rot(2.5, -1.2, -2.8))),
        (6, Isometry3::from_parts(Translation3::new(-1.0, 0.5, 0.0), rot(0.0, 1.4, -0.9))),
    ];
    let get = |id: u64| poses.iter().find(|p| p.0 == id).unwrap().1;
    let mut text = String::new();
    for (i, j) in [(0, 1), (2, 1), (2, 3), (6, 3), (0, 6), (3, 0)] {
        let m = get(i).inverse() * get(j);
        let (t, q) = (m.translation.vector, m.rotation.quaternion());
        text += &format!("EDGE_SE3:QUAT {i} {j} {} {} {} {} {} {} {}", t.x, t.y, t.z, q.i, q.j, q.k, q.w);
        for r in 0..6 {
            for c in r..6 {
                text += if r == c { " 1" } else { " 0" };
            }
        }
        text += "\n";
    }
    let g = parse_graph(&text, "edges-only-3d").unwrap();
    assert_eq!(g.kind, PoseKind::Spatial);
    assert_eq!(g.vertices.len(), poses.len());
    for (v, (id, p)) in g.vertices.iter().zip(&poses) {
        assert_eq!((v.id, v.line), (*id, None));
        assert_same_pose(&v.pose, &Pose::Spatial(*p), 1e-9, &format!("vertex {id}"));
    }
    assert!(g.edges.iter().all(|e| e.information_upper.len() == 21));
}

#[test]
fn chaining_intel_without_vertices_gives_every_vertex() {
    // The real file with its vertex records removed: chaining follows the
    // odometry from vertex 0 (at the origin, as in the file).
    let edges_only: String =
        text("intel.g2o").lines().filter(|l| !l.starts_with("VERTEX")).map(|l| format!("{l}\n")).collect();
    let g = parse_graph(&edges_only, "intel-edges").unwrap();
    assert_eq!((g.vertices.len(), g.edges.len()), (1728, 2512));
    assert!(g.vertices.iter().all(|v| v.line.is_none()));
    let file = read("intel.g2o");
    assert_same_pose(&g.vertices[1].pose, &file.vertices[1].pose, 1e-6, "vertex 1");
}

// ---------------------------------------------------------------- errors

fn error(text: &str) -> GraphFileError {
    match parse_graph(text, "bad.g2o") {
        Ok(g) => panic!("expected an error, got {} vertices", g.vertices.len()),
        Err(e) => e,
    }
}

/// Asserts the error points at `line` and its message contains `needle`.
fn assert_error(text: &str, line: usize, needle: &str) {
    let e = error(text);
    assert_eq!(e.file, "bad.g2o");
    assert_eq!(e.line, Some(line), "{e}");
    assert!(e.message.contains(needle), "{e:?} should mention {needle:?}");
    assert!(e.to_string().starts_with(&format!("bad.g2o:{line}: ")), "{e}");
}

const V0: &str = "VERTEX_SE2 0 0 0 0\n";
const V1: &str = "VERTEX_SE2 1 1 0 0\n";

#[test]
fn malformed_records_name_file_and_line() {
    assert_error(&format!("{V0}VERTEX_SE2 1 1 zero 0\n"), 2, "field y: `zero` is not a number");
    assert_error(&format!("{V0}VERTEX_SE2 1 1 0\n"), 2, "needs 4 fields");
    assert_error(&format!("{V0}VERTEX_SE2 1 1 0 0 7\n"), 2, "found 5");
    assert_error(&format!("{V0}{V1}EDGE_SE2 0 1 1 0 0 1 0 0 1 0\n"), 3, "needs 11 fields");
    assert_error(&format!("{V0}{V1}EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1 1\n"), 3, "found 12");
    assert_error(&format!("{V0}VERTEX_SE2 1 NaN 0 0\n"), 2, "field x: `NaN` is not finite");
    assert_error(&format!("{V0}{V1}EDGE_SE2 0 1 1 0 0 inf 0 0 1 0 1\n"), 3, "field I11: `inf` is not finite");
    assert_error(&format!("{V0}VERTEX_SE2 1 1e999 0 0\n"), 2, "not finite");
    assert_error(&format!("{V0}VERTEX_SE2 -1 1 0 0\n"), 2, "field id: `-1` is not a vertex id");
    assert_error(&format!("{V0}VERTEX_SE2 1.0 1 0 0\n"), 2, "`1.0` is not a vertex id");
    assert_error(&format!("{V0}VERTEX_SE2 99999999999999999999999 1 0 0\n"), 2, "is not a vertex id");
    assert_error(&format!("{V0}{V1}EDGE_SE2 1 1 1 0 0 1 0 0 1 0 1\n"), 3, "joins vertex 1 to itself");
    assert_error("VERTEX2 0 0 0 0\nVERTEX2 1 1 0 0\nEDGE2 0 x 1 0 0 1 0 1 1 0 0\n", 3, "field j: `x`");
    assert_error("VERTEX2 0 0 0 0\nEDGE2 0 1 1 0 0 1 0 1 1 0\n", 2, "(i j dx dy dtheta I11 I12 I22 I33 I13 I23)");
}

#[test]
fn structural_errors_name_file_and_line() {
    assert_error(&format!("{V0}{V1}VERTEX_SE2 0 5 5 0\n"), 3, "vertex 0 is defined twice (first at line 1)");
    assert_error(&format!("{V0}VERTEX_SE3:QUAT 1 0 0 0 0 0 0 1\n"), 2, "SE(3) record, but this file is SE(2) (line 1");
    assert_error(
        &format!("VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\n\n{V1}"),
        3,
        "`VERTEX_SE2` is an SE(2) record, but this file is SE(3)",
    );
    assert_error(&format!("{V0}VERTEX2 1 1 0 0\n"), 2, "`VERTEX2` is a TORO record, but this file is g2o");
    assert_error(&format!("VERTEX2 0 0 0 0\n{V1}"), 2, "is a g2o record, but this file is TORO");
    assert_error("VERTEX2 0 0 0 0\nFIX 0\n", 2, "g2o record");
    assert_error(&format!("{V0}VERTEX_XY 1 1 0\n"), 2, "unknown record type `VERTEX_XY`");
    assert_error("PARAMS_SE3OFFSET 0 0 0 0 0 0 0 1\n", 1, "unknown record type `PARAMS_SE3OFFSET`");
    assert_error(&format!("{V0}vertex_se2 1 1 0 0\n"), 2, "unknown record type");
    assert_error(&format!("{V0}FIX\n"), 2, "`FIX` needs at least one vertex id");
    assert_error(&format!("{V0}FIX 0 x\n"), 2, "`x` is not a vertex id");
    assert_error(&format!("{V0}{V1}FIX 0\nFIX 4\n"), 4, "`FIX` names vertex 4, which is not in the graph");
    assert_error("VERTEX_SE3:QUAT 0 0 0 0 0 0 0 0.9\n", 1, "quaternion (qx qy qz qw) has norm 0.9");
    assert_error("VERTEX_SE3:QUAT 0 0 0 0 0 0 0 0\n", 1, "has norm 0");
    assert_error(
        "VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nVERTEX_SE3:QUAT 1 0 0 0 0 0 0 1\n\
         EDGE_SE3:QUAT 0 1 0 0 0 0 0 0 2 1 0 0 0 0 0 1 0 0 0 0 1 0 0 0 1 0 0 1 0 1\n",
        3,
        "has norm 2",
    );
}

#[test]
fn quaternions_near_unit_norm_are_normalised() {
    let g = parse_graph("VERTEX_SE3:QUAT 0 1 2 3 0 0 0.6 0.8005\n", "q").unwrap();
    assert!(close(spatial(&g.vertices[0].pose).rotation.norm(), 1.0, 1e-15));
}

#[test]
fn unplaceable_vertices_are_errors_naming_them() {
    // Vertices given, and an edge joins vertex 1 to vertex 9, which has no
    // record: an error, not a derived keyframe.
    let text = format!("{V0}{V1}EDGE_SE2 1 9 1 0 0 1 0 0 1 0 1\n");
    assert_error(&text, 3, "`EDGE_SE2` names vertex 9, which has no `VERTEX_SE2` record");
    // Edges only, two components: chaining starts at vertex 2.
    let text = "EDGE_SE2 2 3 1 0 0 1 0 0 1 0 1\nEDGE_SE2 10 11 1 0 0 1 0 0 1 0 1\nEDGE_SE2 11 12 1 0 0 1 0 0 1 0 1\n";
    assert_error(text, 2, "vertices 10, 11, 12 named by edges cannot be placed");
    assert!(error(text).message.contains("to vertex 2, where chaining starts"));
    // Many unplaceable vertices are listed briefly (edges only: chaining
    // starts at vertex 100 and reaches 101 alone).
    let mut text = String::new();
    for k in 0..30 {
        text += &format!("EDGE_SE2 {} {} 1 0 0 1 0 0 1 0 1\n", 100 + 2 * k, 101 + 2 * k);
    }
    assert_error(&text, 2, "and 48 more");
}

#[test]
fn files_without_graph_records_are_errors() {
    for text in ["", "\n\n", "# only a comment\n", "EQUIV 1 2\n", "FIX 1\n"] {
        let e = error(text);
        assert_eq!(e.line, None, "{e}");
        assert_eq!(e.to_string(), "bad.g2o: no vertex or edge records: not a pose graph file");
    }
}

#[test]
fn comments_blank_lines_and_crlf_are_accepted() {
    let text = "# header\r\nVERTEX_SE2 0 0 0 0 # origin\r\n\r\n   \t\r\nVERTEX_SE2 1 1 0 0\r\n\
                EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1   \r\n";
    let g = parse_graph(text, "crlf").unwrap();
    assert_eq!((g.vertices.len(), g.edges.len()), (2, 1));
    assert_eq!((g.vertices[1].line, g.edges[0].line), (Some(5), 6));
}

#[test]
fn read_graph_errors_name_the_path() {
    let missing = data("no-such-file.g2o");
    let e = read_graph(&missing).unwrap_err();
    assert_eq!(e.line, None);
    assert!(e.to_string().starts_with(&format!("{}: cannot read", missing.display())), "{e}");

    let dir = std::env::temp_dir().join(format!("alc-io-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("latin1.g2o");
    std::fs::write(&path, b"VERTEX_SE2 0 0 0 0\n# caf\xe9\nVERTEX_SE2 1 1 0 0\n").unwrap();
    let e = read_graph(&path).unwrap_err();
    let _ = std::fs::remove_dir_all(&dir);
    assert_eq!(e.line, Some(2), "{e}");
    assert_eq!(e.to_string(), format!("{}:2: not valid UTF-8 text", path.display()));
}

#[test]
fn long_garbage_tokens_are_cut_in_messages() {
    let long = "y".repeat(10_000);
    let e = error(&format!("VERTEX_SE2 0 {long} 0 0\n"));
    assert!(e.message.len() < 200, "{}", e.message);
    assert!(e.message.contains('…'));
}

// ---------------------------------------------------------------- robustness

/// A small deterministic generator (xorshift64*).
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

/// A few lines of each real file, plus a FIX line.
fn seeds() -> Vec<String> {
    let head = |name: &str, vertices: usize, edges: usize| {
        let t = text(name);
        let lines: Vec<&str> = t.lines().collect();
        let mut s: String = lines[..vertices].iter().map(|l| format!("{l}\n")).collect();
        // With vertex records, only edges between them (a dangling id is an
        // error); without, the first edges.
        let within = |l: &&&str| {
            vertices == 0 || l.split_whitespace().skip(1).take(2).all(|id| id.parse::<usize>().is_ok_and(|id| id < vertices))
        };
        let kept: Vec<&&str> = lines.iter().filter(|l| l.starts_with("EDGE")).filter(within).take(edges).collect();
        assert_eq!(kept.len(), edges, "{name}");
        s += &kept.iter().map(|l| format!("{l}\n")).collect::<String>();
        s
    };
    vec![
        head("w100.graph", 10, 8) + "EQUIV 21 1\n",
        head("intel.g2o", 10, 8) + "FIX 0\n",
        head("sphere2500.g2o", 10, 8) + "FIX 0 3\n",
        head("intel.g2o", 0, 8),
        head("sphere2500.g2o", 0, 8),
    ]
}

fn mutate(rng: &mut Rng, seed: &str) -> String {
    const PIECES: &[&str] = &[
        " ",
        "\n",
        "#",
        "-",
        ".",
        "e",
        "e999",
        "1",
        "0",
        "NaN",
        "inf",
        "-1",
        "18446744073709551616",
        "VERTEX_SE2",
        "EDGE_SE3:QUAT",
        "EDGE2",
        "FIX",
        "EQUIV",
        "\u{e9}",
        "\r",
        "\t",
        "1e-320",
        "99999",
    ];
    let mut bytes = seed.as_bytes().to_vec();
    for _ in 0..1 + rng.below(6) {
        let len = bytes.len();
        match rng.below(6) {
            0 => bytes.truncate(rng.below(len + 1)),
            1 if len > 0 => {
                let at = rng.below(len);
                bytes[at] = rng.next() as u8;
            }
            2 if len > 0 => {
                let at = rng.below(len);
                let n = rng.below(20).min(len - at);
                bytes.drain(at..at + n);
            }
            3 => {
                let at = rng.below(len + 1);
                let piece = PIECES[rng.below(PIECES.len())].as_bytes();
                bytes.splice(at..at, piece.iter().copied());
            }
            4 if len > 0 => {
                // Duplicate a slice (repeats whole lines or parts of them).
                let a = rng.below(len);
                let b = (a + rng.below(200)).min(len);
                let chunk = bytes[a..b].to_vec();
                let at = rng.below(len + 1);
                bytes.splice(at..at, chunk);
            }
            _ => {}
        }
    }
    String::from_utf8_lossy(&bytes).into_owned()
}

#[test]
fn mutated_and_random_inputs_never_panic() {
    let seeds = seeds();
    for s in &seeds {
        parse_graph(s, "seed").unwrap_or_else(|e| panic!("{e}"));
    }
    let mut rng = Rng(0x9e37_79b9_7f4a_7c15);
    let (mut ok, mut failed) = (0usize, 0usize);
    for round in 0..4000 {
        let input = if round % 10 == 9 {
            let bytes: Vec<u8> = (0..rng.below(400)).map(|_| rng.next() as u8).collect();
            String::from_utf8_lossy(&bytes).into_owned()
        } else {
            mutate(&mut rng, &seeds[round % seeds.len()])
        };
        match parse_graph(&input, "fuzz") {
            Ok(g) => {
                ok += 1;
                // Whatever parses is coherent.
                assert!(g.vertices.windows(2).all(|w| w[0].id < w[1].id));
                let ids: HashSet<u64> = g.vertices.iter().map(|v| v.id).collect();
                assert!(g.edges.iter().all(|e| ids.contains(&e.from) && ids.contains(&e.to)));
                assert!(g.fixed.iter().all(|id| ids.contains(id)));
                let _ = g.to_proto_graph(0, |_| 0.0);
            }
            Err(e) => {
                failed += 1;
                assert_eq!(e.file, "fuzz");
                assert!(!e.message.is_empty());
                if let Some(line) = e.line {
                    assert!(line >= 1 && line <= input.lines().count().max(1), "{e}");
                }
            }
        }
    }
    // The mutations exercise both outcomes.
    assert!(ok > 100 && failed > 100, "ok {ok}, failed {failed}");
}
