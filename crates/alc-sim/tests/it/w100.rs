//! The paper's Sec. VII-A on w100: Neighbor D-optimality and full-graph
//! D-optimality choose the same loop-closure target for every source.

use alc_core::PoseGraph;
use alc_core::covariance::ClosureNoise;
use alc_sim::experiments::{full_graph_targets_dense, full_graph_targets_sparse, neighbor_targets};
use std::path::Path;

fn w100() -> PoseGraph {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/graphs/w100.graph");
    let file = alc_formats::read_graph(&path).expect("w100.graph");
    let last = file.vertices.last().unwrap().id;
    alc::api::convert::pose_graph_from_proto(file.to_proto_graph(last, |_| 1.0)).expect("valid graph")
}

#[test]
fn neighbor_and_full_graph_d_optimality_agree_on_all_100_sources() {
    let g = w100();
    assert_eq!(g.keyframes().len(), 100);
    let noise = ClosureNoise::default();
    let sources: Vec<usize> = (0..100).collect();
    let neighbor = neighbor_targets(&g, &noise, &sources).unwrap();
    let full = full_graph_targets_sparse(&g, &noise, &sources).unwrap();
    let agree = neighbor.iter().zip(&full).filter(|(a, b)| a == b).count();
    println!("w100: Neighbor D-opt and full-graph D-opt (sparse) agree on {agree}/100 sources");
    assert_eq!(agree, 100, "neighbor {neighbor:?}\nfull {full:?}");
    // The choice is not trivial: sources pick many different targets.
    let mut distinct = neighbor.clone();
    distinct.sort_unstable();
    distinct.dedup();
    assert!(distinct.len() > 5, "{distinct:?}");
}

#[test]
fn the_papers_dense_eigenvalue_way_agrees_too() {
    // Eq. 11 on the dense posterior covariance is O(n³) per candidate pair;
    // three sources here, all 100 in the bench.
    let g = w100();
    let noise = ClosureNoise::default();
    let sources = [0, 42, 99];
    let neighbor = neighbor_targets(&g, &noise, &sources).unwrap();
    let dense = full_graph_targets_dense(&g, &noise, &sources).unwrap();
    assert_eq!(neighbor, dense);
}
