//! Loop closure candidates `T_alc` (Sec. V-A, Alg. 1).

use crate::core::Point2;
use crate::core::graph::PoseGraph;
use crate::core::params::PlannerParams;
use std::collections::HashMap;

/// A lighthouse `L_i`: the keyframes recorded during a 360° rotation.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Lighthouse {
    /// The client's id of the lighthouse.
    pub id: u64,
    /// Indices of its keyframes in the pose graph, in the client's order.
    pub keyframes: Vec<usize>,
}

/// Where a candidate comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CandidateSource {
    /// Made from the lighthouse with this id (Alg. 1 lines 1-4).
    Lighthouse(u64),
    /// Made from a keyframe cluster seeded by this keyframe index
    /// (Alg. 1 lines 5-14).
    Cluster {
        /// Index of the downsampled seed keyframe `v_i`.
        seed: usize,
    },
}

/// A keyframe of a candidate's cluster `V(τ)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Member {
    /// Index in the pose graph.
    pub keyframe: usize,
    /// View score `s_v`.
    pub view_score: f64,
    /// `l(p_r, p_v, G)`, metres (finite: members are connected to `v_r`).
    pub graph_distance: f64,
}

/// An ALC candidate `τ` with the attributes of Sec. V-A that do not depend on
/// the map search.
#[derive(Clone, Debug, PartialEq)]
pub struct Candidate {
    /// Where it comes from.
    pub source: CandidateSource,
    /// Index of the keyframe whose pose is `p_τ`.
    pub representative: usize,
    /// `p_τ` on the grid plane, metres.
    pub position: Point2,
    /// Heading of `p_τ`, radians.
    pub yaw: f64,
    /// `V(τ)` with view scores and graph distances.
    pub members: Vec<Member>,
    /// `l(p_r, p_τ, G)`, metres.
    pub graph_distance: f64,
    /// `d(p_r, p_τ)` on the grid plane, metres.
    pub euclidean_distance: f64,
}

/// The output of Alg. 1.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CandidateSet {
    /// `T_alc`: lighthouses first, then keyframe clusters in seed order.
    pub candidates: Vec<Candidate>,
    /// Lighthouses none of whose keyframes is connected to `v_r`; they
    /// cannot be candidates.
    pub disconnected_lighthouses: Vec<u64>,
}

/// Alg. 1: builds the candidates from the lighthouses and from every
/// `downsample_stride`-th keyframe (in ascending id order) that passes the
/// filters of line 7, each grouped with the keyframes within
/// `cluster_radius`. `graph_distance[i]` is `l(p_r, p_{v_i}, G)`
/// (infinite for keyframes not connected to `v_r`, which never become
/// candidates or members).
pub fn construct_candidates(
    graph: &PoseGraph,
    graph_distance: &[f64],
    lighthouses: &[Lighthouse],
    params: &PlannerParams,
) -> CandidateSet {
    let kfs = graph.keyframes();
    let robot = kfs[graph.robot()].pose.planar_position();
    let connected = |i: usize| graph_distance[i].is_finite();
    let member = |i: usize| Member {
        keyframe: i,
        view_score: kfs[i].view_score,
        graph_distance: graph_distance[i],
    };
    let make = |source, rep: usize, members: Vec<Member>| {
        let position = kfs[rep].pose.planar_position();
        Candidate {
            source,
            representative: rep,
            position,
            yaw: kfs[rep].pose.yaw(),
            members,
            graph_distance: graph_distance[rep],
            euclidean_distance: (position - robot).norm(),
        }
    };

    let mut out = CandidateSet::default();
    // Alg. 1 lines 1-4: every lighthouse is a candidate. Its keyframes that
    // are not connected to v_r cannot close a loop the graph knows about.
    for lh in lighthouses {
        let mut members: Vec<usize> = Vec::with_capacity(lh.keyframes.len());
        for &k in &lh.keyframes {
            if connected(k) && !members.contains(&k) {
                members.push(k);
            }
        }
        match members.first() {
            Some(&rep) => {
                out.candidates.push(make(CandidateSource::Lighthouse(lh.id), rep, members.into_iter().map(member).collect()))
            }
            None => out.disconnected_lighthouses.push(lh.id),
        }
    }

    // Alg. 1 lines 5-14.
    let mut order: Vec<usize> = (0..kfs.len()).collect();
    order.sort_unstable_by_key(|&i| kfs[i].id);
    let stride = params.downsample_stride.max(1);
    let seeds: Vec<usize> = order
        .iter()
        .step_by(stride)
        .copied()
        .filter(|&i| {
            // Line 7: d > c_E, s_v < c_s or l_G < c_G disqualify a seed.
            connected(i)
                && (kfs[i].pose.planar_position() - robot).norm() <= params.max_euclidean_range
                && kfs[i].view_score >= params.min_view_score
                && graph_distance[i] >= params.min_graph_distance
        })
        .collect();
    if seeds.is_empty() {
        return out;
    }
    let neighbourhood = Neighbourhood::new(graph, graph_distance, params.cluster_radius);
    for seed in seeds {
        // Line 11: V(τ) ← keyframes in the neighbourhood of v_i.
        let members = neighbourhood.within(kfs[seed].pose.planar_position()).into_iter().map(member).collect();
        out.candidates.push(make(CandidateSource::Cluster { seed }, seed, members));
    }
    out
}

/// Connected keyframes bucketed in square cells of the cluster radius, so a
/// radius query looks at 3×3 buckets instead of the whole graph.
struct Neighbourhood<'a> {
    graph: &'a PoseGraph,
    radius: f64,
    cell: f64,
    buckets: HashMap<(i64, i64), Vec<usize>>,
}

impl<'a> Neighbourhood<'a> {
    fn new(graph: &'a PoseGraph, graph_distance: &[f64], radius: f64) -> Self {
        // A zero radius still needs a positive bucket size.
        let cell = radius.max(1e-3);
        let mut buckets: HashMap<(i64, i64), Vec<usize>> = HashMap::new();
        for (i, kf) in graph.keyframes().iter().enumerate() {
            if graph_distance[i].is_finite() {
                let p = kf.pose.planar_position();
                buckets.entry(Self::key(p, cell)).or_default().push(i);
            }
        }
        Self { graph, radius, cell, buckets }
    }

    fn key(p: Point2, cell: f64) -> (i64, i64) {
        ((p.x / cell).floor() as i64, (p.y / cell).floor() as i64)
    }

    /// Connected keyframes within the radius of `p`, in ascending id order.
    fn within(&self, p: Point2) -> Vec<usize> {
        let (bx, by) = Self::key(p, self.cell);
        let kfs = self.graph.keyframes();
        let mut found = Vec::new();
        for dx in -1..=1 {
            for dy in -1..=1 {
                let Some(bucket) = self.buckets.get(&(bx.saturating_add(dx), by.saturating_add(dy))) else {
                    continue;
                };
                found.extend(
                    bucket.iter().copied().filter(|&i| (kfs[i].pose.planar_position() - p).norm() <= self.radius),
                );
            }
        }
        found.sort_unstable_by_key(|&i| kfs[i].id);
        found
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::core::graph::tests::{odom, planar};

    /// A bare candidate for metric tests: graph distance, Euclidean distance
    /// and members as `(view score, graph distance)`.
    pub(crate) fn candidate(graph_distance: f64, euclidean: f64, members: &[(f64, f64)]) -> Candidate {
        Candidate {
            source: CandidateSource::Cluster { seed: 0 },
            representative: 0,
            position: Point2::new(euclidean, 0.0),
            yaw: 0.0,
            members: members
                .iter()
                .enumerate()
                .map(|(k, &(s, l))| Member { keyframe: k, view_score: s, graph_distance: l })
                .collect(),
            graph_distance,
            euclidean_distance: euclidean,
        }
    }

    /// A straight corridor of keyframes 1 m apart along x, ids 100.., robot at
    /// the last one, plus one keyframe with no edge.
    fn corridor(n: usize) -> PoseGraph {
        let mut kfs: Vec<_> = (0..n).map(|i| planar(100 + i as u64, i as f64, 0.0, 0.8)).collect();
        kfs.push(planar(999, 0.0, 0.5, 1.0));
        let edges = (1..n).map(|i| odom(i - 1, i)).collect();
        PoseGraph::new(kfs, edges, n - 1).unwrap()
    }

    #[test]
    fn alg1_filters_and_clusters() {
        let g = corridor(20);
        let d = g.distances_from_robot();
        let params = PlannerParams {
            max_euclidean_range: 15.5,
            min_graph_distance: 5.0,
            min_view_score: 0.5,
            downsample_stride: 4,
            cluster_radius: 1.0,
            ..Default::default()
        };
        let lh = [Lighthouse { id: 7, keyframes: vec![20, 3, 4, 3] }];
        let set = construct_candidates(&g, &d, &lh, &params);
        // The lighthouse: keyframe 999 (index 20) is disconnected, so the
        // representative is index 3; the duplicate 3 is dropped.
        let c0 = &set.candidates[0];
        assert_eq!(c0.source, CandidateSource::Lighthouse(7));
        assert_eq!(c0.representative, 3);
        assert_eq!(c0.members.iter().map(|m| m.keyframe).collect::<Vec<_>>(), [3, 4]);
        // Seeds: sorted ids 100..119, 999 → positions 0, 4, 8, 12, 16, 20 →
        // indices 0, 4, 8, 12, 16 and 20 (id 999, disconnected). Robot at
        // x = 19: d(0) = 19 > 15.5 is out; l_G(16) = 3 < 5 is out.
        let seeds: Vec<usize> = set.candidates[1..]
            .iter()
            .map(|c| match c.source {
                CandidateSource::Cluster { seed } => seed,
                _ => unreachable!(),
            })
            .collect();
        assert_eq!(seeds, [4, 8, 12]);
        let c = &set.candidates[1];
        assert_eq!(c.members.iter().map(|m| m.keyframe).collect::<Vec<_>>(), [3, 4, 5]);
        assert_eq!(c.graph_distance, 15.0);
        assert_eq!(c.euclidean_distance, 15.0);
        assert!(set.disconnected_lighthouses.is_empty());
    }

    #[test]
    fn view_score_filter_and_disconnected_lighthouse() {
        let g = corridor(10);
        let d = g.distances_from_robot();
        let params = PlannerParams { min_view_score: 0.9, min_graph_distance: 0.0, downsample_stride: 1, ..Default::default() };
        let set = construct_candidates(&g, &d, &[Lighthouse { id: 1, keyframes: vec![10] }], &params);
        // All corridor keyframes score 0.8 < 0.9; 999 scores 1.0 but is not
        // connected.
        assert!(set.candidates.is_empty());
        assert_eq!(set.disconnected_lighthouses, [1]);
    }
}
