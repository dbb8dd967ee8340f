//! The pose graph `G = (V, E)` and shortest graph distances `l(v_r, ·, G)`
//! (Sec. III).

use crate::cancel::Cancel;
use crate::Point2;
use nalgebra::{Isometry2, Isometry3, Matrix3, Matrix6, Point3};

/// A keyframe pose `p_v` in the map frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Pose {
    /// SE(2): `x, y` in metres, yaw in radians.
    Planar(Isometry2<f64>),
    /// SE(3); map distances use its projection on the grid plane `z = 0`.
    Spatial(Isometry3<f64>),
}

impl Pose {
    /// The position in 3D (`z = 0` for planar poses), metres. Graph edge
    /// lengths are measured between these.
    pub fn position(&self) -> Point3<f64> {
        match self {
            Pose::Planar(p) => Point3::new(p.translation.x, p.translation.y, 0.0),
            Pose::Spatial(p) => Point3::from(p.translation.vector),
        }
    }

    /// The position projected on the grid plane, metres.
    pub fn planar_position(&self) -> Point2 {
        let p = self.position();
        Point2::new(p.x, p.y)
    }

    /// Heading about +z, radians in (-π, π]. For a 3D pose, the yaw of its
    /// x axis projected on the grid plane.
    pub fn yaw(&self) -> f64 {
        match self {
            Pose::Planar(p) => p.rotation.angle(),
            Pose::Spatial(p) => {
                let x_axis = p.rotation * nalgebra::Vector3::x();
                x_axis.y.atan2(x_axis.x)
            }
        }
    }
}

/// A pose graph node `v` with its keyframe.
#[derive(Clone, Debug, PartialEq)]
pub struct Keyframe {
    /// The client's id of the node.
    pub id: u64,
    /// Pose `p_v`.
    pub pose: Pose,
    /// View score `s_v` in [0, 1] (Sec. V-A).
    pub view_score: f64,
}

/// What an edge stands for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EdgeKind {
    /// Consecutive keyframes linked by odometry.
    Odometry,
    /// A loop closure found by the SLAM.
    LoopClosure,
    /// A unary prior on one keyframe.
    Prior,
}

/// The information matrix of an edge, over the coordinates of g2o's error:
/// `(x, y, θ)` for SE(2), `(x, y, z, qx, qy, qz)` for SE(3) (the vector part
/// of the error quaternion, which is half the rotation vector to first
/// order).
// The 6×6 matrix is boxed: inline, it made every edge 384 bytes (a
// million-edge request then needed 384 MB for its edges alone, ~60× its
// wire size); boxed, an edge is 168 bytes and SE(3) information costs an
// allocation only where it is sent.
#[derive(Clone, Debug, PartialEq)]
pub enum Information {
    /// 3×3, SE(2).
    Planar(Matrix3<f64>),
    /// 6×6, SE(3).
    Spatial(Box<Matrix6<f64>>),
}

/// An edge between two keyframes, by their indices in [`PoseGraph::keyframes`].
#[derive(Clone, Debug, PartialEq)]
pub struct GraphEdge {
    /// Index of the first keyframe.
    pub from: usize,
    /// Index of the second keyframe (equal to `from` for a prior).
    pub to: usize,
    /// What the edge stands for.
    pub kind: EdgeKind,
    /// Measured pose of `to` in the frame of `from` (for a prior: the
    /// absolute pose); `None` means "as the current estimate says".
    pub measurement: Option<Pose>,
    /// Information of the measurement; `None` when the client sent none.
    pub information: Option<Information>,
}

impl GraphEdge {
    /// An edge without measurement or information.
    ///
    /// ```
    /// use alc_core::{EdgeKind, GraphEdge, Information};
    /// use nalgebra::Matrix3;
    ///
    /// let mut edge = GraphEdge::new(0, 1, EdgeKind::Odometry);
    /// assert_eq!((edge.measurement, edge.information.as_ref()), (None, None));
    /// // Neighbor D-optimality needs the information of every edge.
    /// edge.information = Some(Information::Planar(Matrix3::from_diagonal_element(100.0)));
    /// ```
    pub fn new(from: usize, to: usize, kind: EdgeKind) -> Self {
        Self { from, to, kind, measurement: None, information: None }
    }
}

/// Errors in building a [`PoseGraph`] from indices.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum GraphError {
    /// An edge or the robot refers to a keyframe index that does not exist.
    #[error("keyframe index {index} out of range (graph has {len} keyframes)")]
    IndexOutOfRange {
        /// The index given.
        index: usize,
        /// How many keyframes the graph has.
        len: usize,
    },
}

/// The pose graph with the robot's keyframe `v_r`.
///
/// The keyframes, edges and adjacency are shared between copies: the same
/// graph with another robot keyframe ([`PoseGraph::with_robot`]) costs no
/// copy, which is how a server answers many calls on one cached graph.
#[derive(Clone, Debug)]
pub struct PoseGraph {
    data: std::sync::Arc<GraphData>,
    robot: usize,
}

#[derive(Debug)]
struct GraphData {
    keyframes: Vec<Keyframe>,
    edges: Vec<GraphEdge>,
    /// Undirected adjacency (compressed rows): neighbours of keyframe `i` are
    /// `adjacency[offsets[i]..offsets[i + 1]]`, with the edge length.
    offsets: Vec<usize>,
    adjacency: Vec<(usize, f64)>,
    /// The distances from the last robot keyframe they were asked for:
    /// calls on one shared graph (a server's held state: ShouldTrigger,
    /// then ComputeTarget from the same keyframe) run Dijkstra once.
    distances: std::sync::Mutex<Option<(usize, std::sync::Arc<[f64]>)>>,
}

impl PoseGraph {
    /// Builds the graph. Edge lengths are the Euclidean distances between the
    /// keyframes' positions; priors carry no length and are left out of the
    /// adjacency.
    ///
    /// ```
    /// use alc_core::graph::GraphError;
    /// use alc_core::{EdgeKind, GraphEdge, Keyframe, Pose, PoseGraph};
    /// use nalgebra::{Isometry2, Vector2};
    ///
    /// let at = |id: u64, x: f64, y: f64| Keyframe { id, pose: Pose::Planar(Isometry2::new(Vector2::new(x, y), 0.0)), view_score: 1.0 };
    /// // Three keyframes, 3 m then 4 m apart; the robot at the last.
    /// let keyframes = vec![at(10, 0.0, 0.0), at(11, 3.0, 0.0), at(12, 3.0, 4.0)];
    /// let edges = vec![GraphEdge::new(0, 1, EdgeKind::Odometry), GraphEdge::new(1, 2, EdgeKind::Odometry)];
    /// let graph = PoseGraph::new(keyframes.clone(), edges, 2)?;
    /// assert_eq!(graph.robot(), 2);
    /// assert_eq!(graph.distances_from_robot(), [7.0, 4.0, 0.0]);
    ///
    /// // Indices must exist.
    /// let bad = PoseGraph::new(keyframes, vec![GraphEdge::new(0, 3, EdgeKind::LoopClosure)], 2);
    /// assert_eq!(bad.unwrap_err(), GraphError::IndexOutOfRange { index: 3, len: 3 });
    /// # Ok::<(), GraphError>(())
    /// ```
    pub fn new(
        keyframes: Vec<Keyframe>,
        edges: Vec<GraphEdge>,
        robot: usize,
    ) -> Result<Self, GraphError> {
        let len = keyframes.len();
        let check = |index: usize| {
            if index < len { Ok(()) } else { Err(GraphError::IndexOutOfRange { index, len }) }
        };
        check(robot)?;
        let mut degree = vec![0usize; len + 1];
        for e in &edges {
            check(e.from)?;
            check(e.to)?;
            if e.kind != EdgeKind::Prior && e.from != e.to {
                degree[e.from] += 1;
                degree[e.to] += 1;
            }
        }
        let mut offsets = Vec::with_capacity(len + 1);
        let mut acc = 0;
        for d in &degree[..len] {
            offsets.push(acc);
            acc += d;
        }
        offsets.push(acc);
        let mut fill = offsets.clone();
        let mut adjacency = vec![(0usize, 0.0f64); acc];
        for e in &edges {
            if e.kind == EdgeKind::Prior || e.from == e.to {
                continue;
            }
            let length = (keyframes[e.from].pose.position() - keyframes[e.to].pose.position()).norm();
            adjacency[fill[e.from]] = (e.to, length);
            fill[e.from] += 1;
            adjacency[fill[e.to]] = (e.from, length);
            fill[e.to] += 1;
        }
        Ok(Self { data: std::sync::Arc::new(GraphData { keyframes, edges, offsets, adjacency, distances: Default::default() }), robot })
    }

    /// The same graph with `robot` as `v_r`, sharing its data: O(1).
    ///
    /// ```
    /// # use alc_core::{EdgeKind, GraphEdge, Keyframe, Pose, PoseGraph};
    /// # use nalgebra::{Isometry2, Vector2};
    /// # let at = |id: u64, x: f64| Keyframe { id, pose: Pose::Planar(Isometry2::new(Vector2::new(x, 0.0), 0.0)), view_score: 1.0 };
    /// let graph = PoseGraph::new(vec![at(1, 0.0), at(2, 2.0)], vec![GraphEdge::new(0, 1, EdgeKind::Odometry)], 1)?;
    /// let back = graph.with_robot(0)?;
    /// assert_eq!(back.distances_from_robot(), [0.0, 2.0]);
    /// assert!(graph.with_robot(2).is_err());
    /// # Ok::<(), alc_core::graph::GraphError>(())
    /// ```
    pub fn with_robot(&self, robot: usize) -> Result<Self, GraphError> {
        let len = self.data.keyframes.len();
        if robot >= len {
            return Err(GraphError::IndexOutOfRange { index: robot, len });
        }
        Ok(Self { data: self.data.clone(), robot })
    }

    /// All keyframes, in the order the client sent them.
    pub fn keyframes(&self) -> &[Keyframe] {
        &self.data.keyframes
    }

    /// All edges.
    pub fn edges(&self) -> &[GraphEdge] {
        &self.data.edges
    }

    /// Index of the robot's keyframe `v_r`.
    pub fn robot(&self) -> usize {
        self.robot
    }

    /// Neighbours of keyframe `i` with the edge lengths, metres.
    pub fn neighbours(&self, i: usize) -> &[(usize, f64)] {
        let d = &*self.data;
        &d.adjacency[d.offsets[i]..d.offsets[i + 1]]
    }

    /// Shortest graph distances `l(v_r, v, G)` from the robot's keyframe to
    /// every keyframe, metres, by Dijkstra over the edge lengths. Keyframes
    /// with no path to `v_r` get `f64::INFINITY`.
    pub fn distances_from_robot(&self) -> Vec<f64> {
        self.distances_from_robot_cancellable(&Cancel::new()).unwrap_or_default()
    }

    /// [`PoseGraph::distances_from_robot`], or `None` soon after `cancel` is
    /// set: O((n + e) log n) for `n` keyframes and `e` edges, the token
    /// checked every 1,024 settled keyframes.
    ///
    /// The graph remembers the distances from the last robot keyframe it
    /// was asked for (8 bytes per keyframe, shared by the copies that share
    /// the graph); asking again from that keyframe is a copy.
    pub fn distances_from_robot_cancellable(&self, cancel: &Cancel) -> Option<Vec<f64>> {
        let memo = self.data.distances.lock().unwrap_or_else(|e| e.into_inner()).clone();
        if let Some((_, d)) = memo.filter(|(r, _)| *r == self.robot) {
            return Some(d.to_vec());
        }
        let dist = self.dijkstra(cancel)?;
        *self.data.distances.lock().unwrap_or_else(|e| e.into_inner()) = Some((self.robot, dist.as_slice().into()));
        Some(dist)
    }

    /// Dijkstra from the robot over the adjacency's edge lengths, with the
    /// distances in a `Vec` indexed by keyframe and a binary heap keyed by
    /// their bits (non-negative doubles sort as their bits do): each
    /// distance is the least `d(p) + w` over the neighbours settled before
    /// it, the value any correct Dijkstra finds. Written here rather than
    /// with `pathfinding`'s `dijkstra_reach`, which keeps its nodes in a
    /// hash map: most of its cost on a graph of integer nodes.
    fn dijkstra(&self, cancel: &Cancel) -> Option<Vec<f64>> {
        use std::cmp::Reverse;
        let n = self.data.keyframes.len();
        let mut dist = vec![f64::INFINITY; n];
        let mut done = vec![false; n];
        let mut heap = std::collections::BinaryHeap::new();
        dist[self.robot] = 0.0;
        heap.push(Reverse((0u64, self.robot)));
        let mut settled = 0usize;
        while let Some(Reverse((bits, p))) = heap.pop() {
            if done[p] || bits != dist[p].to_bits() {
                continue;
            }
            done[p] = true;
            if settled.is_multiple_of(1024) && cancel.is_cancelled() {
                return None;
            }
            settled += 1;
            for &(c, w) in self.neighbours(p) {
                let d = dist[p] + w;
                if d < dist[c] {
                    dist[c] = d;
                    heap.push(Reverse((d.to_bits(), c)));
                }
            }
        }
        Some(dist)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) fn planar(id: u64, x: f64, y: f64, s: f64) -> Keyframe {
        Keyframe { id, pose: Pose::Planar(Isometry2::new(nalgebra::Vector2::new(x, y), 0.0)), view_score: s }
    }

    pub(crate) fn odom(from: usize, to: usize) -> GraphEdge {
        GraphEdge::new(from, to, EdgeKind::Odometry)
    }

    /// Copies sharing one graph remember distances by robot keyframe: each
    /// gets its own robot's, whatever was asked before.
    #[test]
    fn remembered_distances_belong_to_the_robot_they_were_asked_for() {
        let kfs = vec![planar(10, 0., 0., 1.), planar(11, 3., 0., 1.), planar(12, 3., 4., 1.)];
        let g = PoseGraph::new(kfs, vec![odom(0, 1), odom(1, 2)], 2).unwrap();
        let from_2 = g.distances_from_robot();
        assert_eq!(from_2, [7.0, 4.0, 0.0]);
        let g0 = g.with_robot(0).unwrap();
        assert_eq!(g0.distances_from_robot(), [0.0, 3.0, 7.0]);
        assert_eq!(g.distances_from_robot(), from_2);
        assert_eq!(g.distances_from_robot(), from_2, "from the memo");
        let cancelled = Cancel::new();
        cancelled.cancel();
        assert_eq!(g.distances_from_robot_cancellable(&cancelled), Some(from_2), "a remembered answer needs no work");
    }

    #[test]
    fn graph_distance_follows_shortest_path_over_edge_lengths() {
        // A 3-4-5 triangle 0-1-2 plus a detour 0-3-2: 0 (0,0), 1 (3,0),
        // 2 (3,4), 3 (0,4). Edges 0-1 (3 m), 1-2 (4 m), 0-3 (4 m), 3-2 (3 m),
        // and a prior on 0 that must not count.
        let kfs = vec![planar(10, 0., 0., 1.), planar(11, 3., 0., 1.), planar(12, 3., 4., 1.), planar(13, 0., 4., 1.), planar(14, 9., 9., 1.)];
        let edges = vec![odom(0, 1), odom(1, 2), odom(0, 3), odom(3, 2), GraphEdge::new(0, 0, EdgeKind::Prior)];
        let g = PoseGraph::new(kfs, edges, 2).unwrap();
        let d = g.distances_from_robot();
        assert_eq!(d[2], 0.0);
        assert!((d[1] - 4.0).abs() < 1e-12);
        assert!((d[3] - 3.0).abs() < 1e-12);
        assert!((d[0] - 7.0).abs() < 1e-12);
        assert!(d[4].is_infinite(), "keyframe 14 has no edge");
    }

    #[test]
    fn out_of_range_indices_are_errors_not_panics() {
        let kfs = vec![planar(1, 0., 0., 1.)];
        assert_eq!(
            PoseGraph::new(kfs.clone(), vec![odom(0, 3)], 0).unwrap_err(),
            GraphError::IndexOutOfRange { index: 3, len: 1 }
        );
        assert!(PoseGraph::new(kfs, vec![], 1).is_err());
    }

    #[test]
    fn spatial_yaw_is_heading_of_projected_x_axis() {
        let rot = nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.0, 0.7);
        let p = Pose::Spatial(Isometry3::from_parts(nalgebra::Translation3::new(1.0, 2.0, 3.0), rot));
        assert!((p.yaw() - 0.7).abs() < 1e-12);
        assert_eq!(p.planar_position(), Point2::new(1.0, 2.0));
    }
}
