//! Loop closure candidates `T_alc` (Sec. V-A, Alg. 1).
//!
//! **Cost.** With `n` keyframes, `L` lighthouse keyframe ids and `M` cluster
//! members in all, construction takes O(n + L + M log M) time and
//! 4·(L + M) + 40·n bytes besides the candidates themselves: every member
//! list is a slice of one shared pool of `u32` keyframe indices, never a
//! copy per candidate, and `M` is refused past [`WorkLimits`] as soon as the
//! count passes it, so the work done before a refusal is bounded by the
//! limit. Neighbourhoods come from a spatial hash with cells of the cluster
//! radius (3×3 cells per query), and the loops check the cancel token every
//! few thousand members.

use crate::Point2;
use crate::cancel::Cancel;
use crate::graph::PoseGraph;
use std::collections::HashMap;
use std::sync::Arc;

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

/// Work limits of candidate construction. A request that would pass one is
/// refused ([`CandidateError`]) before the search starts.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct WorkLimits {
    /// Most candidates `N_τ` (lighthouses plus clusters).
    pub max_candidates: usize,
    /// Most cluster members `Σ |V(τ)|` over all candidates.
    pub max_cluster_members: usize,
}

impl WorkLimits {
    /// No limit but what memory allows (library use; the server sets its
    /// own).
    pub const UNLIMITED: Self = Self { max_candidates: usize::MAX, max_cluster_members: usize::MAX };
}

impl Default for WorkLimits {
    /// 100,000 candidates and 16,777,216 members (64 MiB of indices): far
    /// beyond what a building's exploration makes with the default
    /// parameters (thousands of candidates, a few hundred members each).
    fn default() -> Self {
        Self { max_candidates: 100_000, max_cluster_members: 1 << 24 }
    }
}

/// Why candidates could not be built.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum CandidateError {
    /// More candidates than [`WorkLimits::max_candidates`].
    #[error("{count} candidates pass the filters of Alg. 1, more than the limit of {limit}")]
    TooManyCandidates {
        /// Candidates counted (lighthouses plus qualifying seeds).
        count: usize,
        /// The limit.
        limit: usize,
    },
    /// More members than [`WorkLimits::max_cluster_members`].
    #[error("the clusters hold more than {limit} keyframes in all (counted {count} by candidate {candidates} of {total})")]
    TooManyMembers {
        /// Members counted when construction stopped.
        count: usize,
        /// The limit.
        limit: usize,
        /// Candidates built when construction stopped.
        candidates: usize,
        /// Candidates there would have been.
        total: usize,
    },
    /// The cancel token was set.
    #[error("cancelled")]
    Cancelled,
}

/// The member lists of every candidate: one flat array of keyframe indices
/// (a compressed sparse row layout) and the per-keyframe attributes a
/// member needs.
#[derive(Debug, Default, PartialEq)]
pub struct MemberPool {
    indices: Vec<u32>,
    view_score: Vec<f64>,
    graph_distance: Vec<f64>,
}

/// `V(τ)`: a slice of the shared [`MemberPool`]. Cloning is a reference
/// count increment, never a copy of the list.
#[derive(Clone)]
pub struct Members {
    pool: Arc<MemberPool>,
    start: usize,
    end: usize,
}

impl Members {
    /// A list of its own (tests, and metrics built without a graph).
    pub fn from_list(members: &[Member]) -> Self {
        let n = members.iter().map(|m| m.keyframe + 1).max().unwrap_or(0);
        let mut pool = MemberPool { indices: Vec::with_capacity(members.len()), view_score: vec![0.0; n], graph_distance: vec![0.0; n] };
        for m in members {
            pool.indices.push(m.keyframe as u32);
            pool.view_score[m.keyframe] = m.view_score;
            pool.graph_distance[m.keyframe] = m.graph_distance;
        }
        Self { pool: Arc::new(pool), start: 0, end: members.len() }
    }

    /// Number of members `|V(τ)|`.
    pub fn len(&self) -> usize {
        self.end - self.start
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.start == self.end
    }

    /// Keyframe indices of the members, in order.
    pub fn keyframes(&self) -> impl ExactSizeIterator<Item = usize> + '_ {
        self.pool.indices[self.start..self.end].iter().map(|&k| k as usize)
    }

    /// The members with their view scores and graph distances, in order.
    pub fn iter(&self) -> impl ExactSizeIterator<Item = Member> + '_ {
        let p = &*self.pool;
        p.indices[self.start..self.end].iter().map(move |&k| {
            let k = k as usize;
            Member { keyframe: k, view_score: p.view_score[k], graph_distance: p.graph_distance[k] }
        })
    }
}

impl<'a> IntoIterator for &'a Members {
    type Item = Member;
    type IntoIter = Box<dyn Iterator<Item = Member> + 'a>;
    fn into_iter(self) -> Self::IntoIter {
        Box::new(self.iter())
    }
}

impl PartialEq for Members {
    fn eq(&self, other: &Self) -> bool {
        self.len() == other.len() && self.iter().zip(other.iter()).all(|(a, b)| a == b)
    }
}

impl std::fmt::Debug for Members {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_list().entries(self.keyframes()).finish()
    }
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
    pub members: Members,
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
    /// Keyframes connected to `v_r` but outside the robot's level
    /// ([`ClusterParams::level`]): no candidates, no members.
    pub other_level_keyframes: usize,
    /// Lighthouses with keyframes connected to `v_r`, none of them on the
    /// robot's level; they are not candidates.
    pub other_level_lighthouses: Vec<u64>,
}

impl CandidateSet {
    /// `Σ |V(τ)|` over the candidates.
    pub fn member_count(&self) -> usize {
        self.candidates.iter().map(|c| c.members.len()).sum()
    }
}

/// The parameters of Alg. 1, a part of [`crate::PlannerParams`] (see
/// [`crate::PlannerParams::clustering`]); documented and defaulted there.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ClusterParams {
    /// `c_E`, metres: farthest a seed keyframe may be from the robot.
    pub max_euclidean_range: f64,
    /// `c_G`, metres: nearest a seed keyframe may be along the graph.
    pub min_graph_distance: f64,
    /// `c_s`, in [0, 1]: lowest view score of a seed keyframe.
    pub min_view_score: f64,
    /// Every how many keyframes one seeds a cluster.
    pub downsample_stride: usize,
    /// Neighbourhood radius of a cluster, metres.
    pub cluster_radius: f64,
    /// The robot's level: the band `[min, max]` of heights (map-frame z,
    /// metres) a keyframe must lie in to be a candidate or a member of
    /// one. `None`: every height (planar graphs).
    pub level: Option<(f64, f64)>,
}

/// Alg. 1 without limits or cancellation; see [`construct_candidates_limited`].
pub fn construct_candidates(
    graph: &PoseGraph,
    graph_distance: &[f64],
    lighthouses: &[Lighthouse],
    params: &ClusterParams,
) -> CandidateSet {
    construct_candidates_limited(graph, graph_distance, lighthouses, params, &WorkLimits::UNLIMITED, &Cancel::new())
        .unwrap_or_default()
}

/// Alg. 1: builds the candidates from the lighthouses and from every
/// `downsample_stride`-th keyframe (in ascending id order) that passes the
/// filters of line 7, each grouped with the keyframes within
/// `cluster_radius`. `graph_distance[i]` is `l(p_r, p_{v_i}, G)`
/// (infinite for keyframes not connected to `v_r`, which never become
/// candidates or members). Refuses, before building any cluster, more
/// candidates than `limits` allow, and stops as soon as the members pass
/// their limit or `cancel` is set.
pub fn construct_candidates_limited(
    graph: &PoseGraph,
    graph_distance: &[f64],
    lighthouses: &[Lighthouse],
    params: &ClusterParams,
    limits: &WorkLimits,
    cancel: &Cancel,
) -> Result<CandidateSet, CandidateError> {
    let kfs = graph.keyframes();
    let robot = kfs[graph.robot()].pose.planar_position();
    let on_level = |i: usize| params.level.is_none_or(|(lo, hi)| (lo..=hi).contains(&kfs[i].pose.position().z));
    // Connected to v_r and on its level: the keyframes Alg. 1 may use.
    let connected = |i: usize| graph_distance[i].is_finite() && on_level(i);
    let other_level_keyframes = match params.level {
        None => 0,
        Some(_) => (0..kfs.len()).filter(|&i| graph_distance[i].is_finite() && !on_level(i)).count(),
    };

    // Alg. 1 lines 5-7: the seeds, known before any cluster is built so
    // that the candidate limit costs nothing to check.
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
    drop(order);
    let total = lighthouses.len().saturating_add(seeds.len());
    if total > limits.max_candidates {
        return Err(CandidateError::TooManyCandidates { count: total, limit: limits.max_candidates });
    }

    let mut indices: Vec<u32> = Vec::new();
    // Per candidate: source, representative, and its range in `indices`.
    let mut built: Vec<(CandidateSource, usize, usize, usize)> = Vec::with_capacity(total);
    let mut disconnected_lighthouses = Vec::new();
    let mut other_level_lighthouses = Vec::new();
    let too_many = |count: usize, built: usize| CandidateError::TooManyMembers {
        count,
        limit: limits.max_cluster_members,
        candidates: built,
        total,
    };

    // Alg. 1 lines 1-4: every lighthouse is a candidate. Its keyframes that
    // are not connected to v_r cannot close a loop the graph knows about.
    // A keyframe named twice counts once: `stamp` remembers, per keyframe,
    // the last lighthouse that took it, so de-duplication is O(1) per id.
    let mut stamp: Vec<u32> = Vec::new();
    if !lighthouses.is_empty() {
        stamp = vec![u32::MAX; kfs.len()];
    }
    for (l, lh) in lighthouses.iter().enumerate() {
        if cancel.is_cancelled() {
            return Err(CandidateError::Cancelled);
        }
        let start = indices.len();
        for &k in &lh.keyframes {
            if connected(k) && stamp[k] != l as u32 {
                stamp[k] = l as u32;
                indices.push(k as u32);
            }
        }
        if indices.len() > limits.max_cluster_members {
            return Err(too_many(indices.len(), built.len()));
        }
        match indices.get(start) {
            Some(&rep) => built.push((CandidateSource::Lighthouse(lh.id), rep as usize, start, indices.len())),
            None if lh.keyframes.iter().any(|&k| graph_distance[k].is_finite()) => other_level_lighthouses.push(lh.id),
            None => disconnected_lighthouses.push(lh.id),
        }
    }
    drop(stamp);

    // Alg. 1 lines 8-14.
    if !seeds.is_empty() {
        let neighbourhood = Neighbourhood::new(graph, &connected, params.cluster_radius);
        let mut found = Vec::new();
        for &seed in &seeds {
            if cancel.is_cancelled() {
                return Err(CandidateError::Cancelled);
            }
            // Line 11: V(τ) ← keyframes in the neighbourhood of v_i.
            neighbourhood.within(kfs[seed].pose.planar_position(), &mut found);
            if indices.len() + found.len() > limits.max_cluster_members {
                return Err(too_many(indices.len() + found.len(), built.len()));
            }
            let start = indices.len();
            indices.extend_from_slice(&found);
            built.push((CandidateSource::Cluster { seed }, seed, start, indices.len()));
        }
    }

    indices.shrink_to_fit();
    let pool = Arc::new(MemberPool {
        indices,
        view_score: kfs.iter().map(|k| k.view_score).collect(),
        graph_distance: graph_distance.to_vec(),
    });
    let candidates = built
        .into_iter()
        .map(|(source, rep, start, end)| {
            let position = kfs[rep].pose.planar_position();
            Candidate {
                source,
                representative: rep,
                position,
                yaw: kfs[rep].pose.yaw(),
                members: Members { pool: pool.clone(), start, end },
                graph_distance: graph_distance[rep],
                euclidean_distance: (position - robot).norm(),
            }
        })
        .collect();
    Ok(CandidateSet { candidates, disconnected_lighthouses, other_level_keyframes, other_level_lighthouses })
}

/// Connected keyframes bucketed in square cells of the cluster radius, so a
/// radius query looks at 3×3 buckets instead of the whole graph: a query
/// costs O(k log k) for the k keyframes in those buckets.
struct Neighbourhood<'a> {
    graph: &'a PoseGraph,
    radius: f64,
    cell: f64,
    buckets: HashMap<(i64, i64), Vec<u32>>,
}

impl<'a> Neighbourhood<'a> {
    /// Buckets the keyframes `usable` accepts.
    fn new(graph: &'a PoseGraph, usable: &dyn Fn(usize) -> bool, radius: f64) -> Self {
        // A zero radius still needs a positive bucket size.
        let cell = radius.max(1e-3);
        let mut buckets: HashMap<(i64, i64), Vec<u32>> = HashMap::new();
        for (i, kf) in graph.keyframes().iter().enumerate() {
            if usable(i) {
                let p = kf.pose.planar_position();
                buckets.entry(Self::key(p, cell)).or_default().push(i as u32);
            }
        }
        Self { graph, radius, cell, buckets }
    }

    fn key(p: Point2, cell: f64) -> (i64, i64) {
        ((p.x / cell).floor() as i64, (p.y / cell).floor() as i64)
    }

    /// Connected keyframes within the radius of `p`, in ascending id order,
    /// into `found` (cleared first).
    fn within(&self, p: Point2, found: &mut Vec<u32>) {
        found.clear();
        let (bx, by) = Self::key(p, self.cell);
        let kfs = self.graph.keyframes();
        for dx in -1..=1 {
            for dy in -1..=1 {
                let Some(bucket) = self.buckets.get(&(bx.saturating_add(dx), by.saturating_add(dy))) else {
                    continue;
                };
                found.extend(
                    bucket.iter().copied().filter(|&i| (kfs[i as usize].pose.planar_position() - p).norm() <= self.radius),
                );
            }
        }
        found.sort_unstable_by_key(|&i| kfs[i as usize].id);
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::graph::tests::{odom, planar};

    /// A bare candidate for metric tests: graph distance, Euclidean distance
    /// and members as `(view score, graph distance)`.
    pub(crate) fn candidate(graph_distance: f64, euclidean: f64, members: &[(f64, f64)]) -> Candidate {
        Candidate {
            source: CandidateSource::Cluster { seed: 0 },
            representative: 0,
            position: Point2::new(euclidean, 0.0),
            yaw: 0.0,
            members: Members::from_list(
                &members
                    .iter()
                    .enumerate()
                    .map(|(k, &(s, l))| Member { keyframe: k, view_score: s, graph_distance: l })
                    .collect::<Vec<_>>(),
            ),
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
        let params = ClusterParams {
            max_euclidean_range: 15.5,
            min_graph_distance: 5.0,
            min_view_score: 0.5,
            downsample_stride: 4,
            cluster_radius: 1.0,
            level: None,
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
        let params = ClusterParams { min_view_score: 0.9, min_graph_distance: 0.0, downsample_stride: 1, ..crate::PlannerParams::default().clustering() };
        let set = construct_candidates(&g, &d, &[Lighthouse { id: 1, keyframes: vec![10] }], &params);
        // All corridor keyframes score 0.8 < 0.9; 999 scores 1.0 but is not
        // connected.
        assert!(set.candidates.is_empty());
        assert_eq!(set.disconnected_lighthouses, [1]);
    }
}
