//! `write_g2o` on the graphs the scenario generator makes: what it writes
//! reads back as the same graph. And the JSON `alc-scenario` writes reads
//! back as the same request.

use alc_formats::write_g2o;
use alc_wire::{self as proto, edge::Measurement, keyframe::Pose};

#[test]
fn a_written_planar_graph_reads_back_the_same() {
    let grid = alc_formats::grid_from_proto(alc_scenarios::walled_grid(12.0, 8.0, 0.1, &[]));
    let config = alc_scenarios::exploration::ExplorationConfig { target_keyframes: 300, ..Default::default() };
    let exploration = alc_scenarios::exploration::Exploration::generate(&grid, &config, 3).unwrap();
    let mut graph = exploration.graph_at(300);
    for kf in &mut graph.keyframes {
        kf.view_score = 0.5;
    }
    assert!(graph.edges.iter().any(|e| e.kind() == proto::EdgeKind::LoopClosure), "the test wants a loop closure");
    let text = write_g2o(&graph).unwrap();
    let back = alc_formats::parse_graph(&text, "fig1.g2o").unwrap();
    let robot = graph.robot_keyframe_id.unwrap();
    let read = back.to_proto_graph(robot, |_| 0.5);
    // Positions exactly; headings to the last bit or two (the reader
    // keeps them as unit complex numbers).
    let pose = |k: &proto::Keyframe| match k.pose { Some(Pose::Planar(ref p)) => (k.id, p.x, p.y, p.yaw), _ => panic!() };
    assert_eq!(read.keyframes.len(), graph.keyframes.len());
    for (a, b) in read.keyframes.iter().zip(&graph.keyframes) {
        let (a, b) = (pose(a), pose(b));
        assert_eq!((a.0, a.1, a.2), (b.0, b.1, b.2));
        assert!((a.3 - b.3).abs() < 1e-14, "{a:?} vs {b:?}");
    }
    assert_eq!(read.edges.len(), graph.edges.len());
    for (a, b) in read.edges.iter().zip(&graph.edges) {
        assert_eq!((a.from_id, a.to_id, a.kind), (b.from_id, b.to_id, b.kind));
        let (Some(Measurement::PlanarMeasurement(ma)), Some(Measurement::PlanarMeasurement(mb))) = (&a.measurement, &b.measurement) else { panic!() };
        assert_eq!((ma.x, ma.y), (mb.x, mb.y));
        assert!((ma.yaw - mb.yaw).abs() < 1e-14);
        assert_eq!(a.information, b.information);
    }
}

#[test]
fn a_missing_measurement_is_the_keyframes_relative_pose() {
    let mut graph = alc_scenarios::fig1_loop().graph.unwrap();
    assert!(graph.edges[0].measurement.is_none());
    let text = write_g2o(&graph).unwrap();
    let read = alc_formats::parse_graph(&text, "fig1.g2o").unwrap().to_proto_graph(0, |_| 1.0);
    // Chaining the derived measurements from the first pose gives the
    // same poses back.
    let pose = |k: &proto::Keyframe| match k.pose { Some(Pose::Planar(ref p)) => (p.x, p.y, p.yaw), _ => panic!() };
    for (a, b) in read.keyframes.iter().zip(&graph.keyframes) {
        let (pa, pb) = (pose(a), pose(b));
        assert!((pa.0 - pb.0).abs() < 1e-9 && (pa.1 - pb.1).abs() < 1e-9, "{pa:?} vs {pb:?}");
    }
    graph.keyframes.clear();
    assert!(write_g2o(&graph).unwrap_err().to_string().contains("no poses to derive one"));
}

#[test]
fn unrepresentable_graphs_name_the_element() {
    let mut graph = alc_scenarios::fig1_loop().graph.unwrap();
    graph.edges[1].information = vec![1.0; 4];
    assert_eq!(write_g2o(&graph).unwrap_err().to_string(), "edges[1].information: has 4 entries, expected 6");
    graph.keyframes[2].pose = None;
    assert_eq!(write_g2o(&graph).unwrap_err().to_string(), "keyframes[2]: has no pose");
}

/// What `alc-scenario` writes: a generated exploration's request as proto3
/// JSON.
#[test]
fn json_reads_back_as_the_same_request() {
    use alc_wire::json;
    let map = alc_scenarios::walled_grid(8.0, 5.0, 0.05, &[(3.9, 0.0, 4.1, 3.0)]);
    let grid = alc_formats::grid_from_proto(map.clone());
    let config = alc_scenarios::exploration::ExplorationConfig { target_keyframes: 300, ..Default::default() };
    let request = alc_scenarios::exploration::Exploration::generate(&grid, &config, 3).unwrap().request(map);
    let json = json::to_json(&request, "alc.v1.ComputeTargetRequest");
    assert!(json.contains("\"robotKeyframeId\":\"299\"") && json.contains("EDGE_KIND_ODOMETRY"));
    let back: alc_wire::ComputeTargetRequest = alc_formats::requests::from_json(&json, "alc.v1.ComputeTargetRequest", "r.json").unwrap();
    // Exact, floats too: serde_json is built with `float_roundtrip`.
    assert_eq!(back, request);
}
