//! How far a graph's poses disagree with its edges' measurements.
//!
//! The planner takes the client's poses as the SLAM's estimate. A graph
//! that was never optimized (a file holding its initial guess: odometry
//! chained, loop closures added but not applied) has loop closures whose
//! measurements contradict the poses by metres, and every distance the
//! planner computes from those poses is then off by as much. This module
//! measures it, in O(edges) with no allocation beyond one residual per edge.
//!
//! **Definition.** The residual of an edge `(i, j, Z)` is the error pose
//! `E = Z⁻¹ (p_i⁻¹ p_j)`, in SE(2) and SE(3) alike, reported as
//! its translation `‖t_E‖` (metres) and its rotation angle `∠R_E`
//! (radians, in `[0, π]`: `|θ_E|` wrapped in 2D, the angle of the rotation
//! in 3D). Priors and edges without a measurement (which mean "as the poses
//! say": zero residual by definition) are left out.

use crate::cancel::Cancel;
use crate::graph::{EdgeKind, Pose, PoseGraph};

/// The residual of one edge.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EdgeResidual {
    /// Index of the edge in [`PoseGraph::edges`].
    pub edge: usize,
    /// `‖t_E‖`, metres.
    pub translation: f64,
    /// `∠R_E`, radians in `[0, π]`.
    pub rotation: f64,
}

/// Residual statistics of one kind of edge.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ResidualStats {
    /// Edges of this kind with a measurement.
    pub count: usize,
    /// Median of `‖t_E‖`, metres (for an even count, the mean of the two
    /// middle values); 0 without edges.
    pub median_translation: f64,
    /// Largest `‖t_E‖`, metres; 0 without edges.
    pub max_translation: f64,
    /// Median of `∠R_E`, radians; 0 without edges.
    pub median_rotation: f64,
    /// Largest `∠R_E`, radians; 0 without edges.
    pub max_rotation: f64,
}

/// Consistency of a whole graph.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Consistency {
    /// Over the loop-closure edges.
    pub loop_closures: ResidualStats,
    /// Over the odometry edges.
    pub odometry: ResidualStats,
    /// The edge (either kind) with the largest translation residual, ties
    /// to the first; `None` when no edge has a measurement.
    pub worst: Option<EdgeResidual>,
}

/// The residual of edge `(from, to, measurement)`; `None` when the poses'
/// kinds differ (validated graphs never mix them).
pub fn residual(from: &Pose, to: &Pose, measurement: &Pose) -> Option<(f64, f64)> {
    match (from, to, measurement) {
        (Pose::Planar(a), Pose::Planar(b), Pose::Planar(z)) => {
            let e = z.inverse() * (a.inverse() * b);
            Some((e.translation.vector.norm(), e.rotation.angle().abs()))
        }
        (Pose::Spatial(a), Pose::Spatial(b), Pose::Spatial(z)) => {
            let e = z.inverse() * (a.inverse() * b);
            Some((e.translation.vector.norm(), e.rotation.angle()))
        }
        _ => None,
    }
}

/// Edges between two cancel checks.
const CHECK_EVERY: usize = 1 << 16;

/// The median of `v` (reordered), 0 when empty. O(len).
fn median(v: &mut [f64]) -> f64 {
    let n = v.len();
    if n == 0 {
        return 0.0;
    }
    let (lower, mid, _) = v.select_nth_unstable_by(n / 2, f64::total_cmp);
    let mid = *mid;
    if n % 2 == 1 {
        mid
    } else {
        let below = lower.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        0.5 * (below + mid)
    }
}

fn stats(translations: &mut [f64], rotations: &mut [f64]) -> ResidualStats {
    ResidualStats {
        count: translations.len(),
        median_translation: median(translations),
        max_translation: translations.iter().copied().fold(0.0, f64::max),
        median_rotation: median(rotations),
        max_rotation: rotations.iter().copied().fold(0.0, f64::max),
    }
}

/// [`consistency_cancellable`] without a cancel token.
pub fn consistency(graph: &PoseGraph) -> Consistency {
    consistency_cancellable(graph, &Cancel::new()).unwrap_or_default()
}

/// The residuals of every odometry and loop-closure edge with a
/// measurement, summarized; `None` when `cancel` was set (looked at every
/// 65,536 edges). O(edges) time, two `f64` per such edge of memory.
pub fn consistency_cancellable(graph: &PoseGraph, cancel: &Cancel) -> Option<Consistency> {
    let kfs = graph.keyframes();
    let edges = graph.edges().iter().map(|e| {
        let ends = kfs.get(e.from).zip(kfs.get(e.to)).map(|(a, b)| (&a.pose, &b.pose));
        (e.kind, ends, e.measurement.as_ref())
    });
    summarize(edges, cancel)
}

/// The summary of edges given as `(kind, Some((p_i, p_j)), Some(Z))`, for
/// graphs held in another form than [`PoseGraph`] (a file's); the index of
/// [`Consistency::worst`] is the position in `edges`. Edges without both
/// poses or without a measurement, priors, and edges whose poses' kinds
/// differ are skipped. `None` when `cancel` was set. O(edges).
pub fn summarize<'a>(
    edges: impl IntoIterator<Item = (EdgeKind, Option<(&'a Pose, &'a Pose)>, Option<&'a Pose>)>,
    cancel: &Cancel,
) -> Option<Consistency> {
    let mut lc = (Vec::new(), Vec::new());
    let mut odo = (Vec::new(), Vec::new());
    let mut worst: Option<EdgeResidual> = None;
    for (k, (kind, ends, measurement)) in edges.into_iter().enumerate() {
        if k % CHECK_EVERY == 0 && cancel.is_cancelled() {
            return None;
        }
        let bucket = match kind {
            EdgeKind::LoopClosure => &mut lc,
            EdgeKind::Odometry => &mut odo,
            EdgeKind::Prior => continue,
        };
        let (Some((a, b)), Some(z)) = (ends, measurement) else { continue };
        let Some((t, r)) = residual(a, b, z) else { continue };
        bucket.0.push(t);
        bucket.1.push(r);
        if worst.is_none_or(|w| t > w.translation) {
            worst = Some(EdgeResidual { edge: k, translation: t, rotation: r });
        }
    }
    Some(Consistency { loop_closures: stats(&mut lc.0, &mut lc.1), odometry: stats(&mut odo.0, &mut odo.1), worst })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::{GraphEdge, Keyframe};
    use nalgebra::{Isometry2, Isometry3, Translation3, UnitQuaternion, Vector2};
    use std::f64::consts::FRAC_PI_2;

    fn planar(x: f64, y: f64, t: f64) -> Pose {
        Pose::Planar(Isometry2::new(Vector2::new(x, y), t))
    }

    fn spatial(x: f64, y: f64, z: f64, yaw: f64) -> Pose {
        Pose::Spatial(Isometry3::from_parts(Translation3::new(x, y, z), UnitQuaternion::from_euler_angles(0.0, 0.0, yaw)))
    }

    /// The unit square walked counter-clockwise (left turns of π/2), its
    /// three odometry edges exact, and a loop closure from keyframe 3 to 0
    /// that says 0 is `ahead` metres ahead of 3, turned by π/2 + `turn`.
    fn square(pose: fn(f64, f64, f64) -> Pose, ahead: f64, turn: f64) -> PoseGraph {
        let poses = [pose(0.0, 0.0, 0.0), pose(1.0, 0.0, FRAC_PI_2), pose(1.0, 1.0, 2.0 * FRAC_PI_2), pose(0.0, 1.0, 3.0 * FRAC_PI_2)];
        let keyframes: Vec<Keyframe> =
            poses.iter().enumerate().map(|(i, p)| Keyframe { id: 10 + i as u64, pose: *p, view_score: 1.0 }).collect();
        let mut edges: Vec<GraphEdge> = (0..3)
            .map(|i| GraphEdge { measurement: Some(pose(1.0, 0.0, FRAC_PI_2)), ..GraphEdge::new(i, i + 1, EdgeKind::Odometry) })
            .collect();
        edges.push(GraphEdge { measurement: Some(pose(ahead, 0.0, FRAC_PI_2 + turn)), ..GraphEdge::new(3, 0, EdgeKind::LoopClosure) });
        // An edge without a measurement and a prior count for nothing.
        edges.push(GraphEdge::new(0, 2, EdgeKind::LoopClosure));
        edges.push(GraphEdge { measurement: Some(pose(5.0, 5.0, 0.0)), ..GraphEdge::new(1, 1, EdgeKind::Prior) });
        PoseGraph::new(keyframes, edges, 3).unwrap()
    }

    fn planar3(x: f64, y: f64, t: f64) -> Pose {
        planar(x, y, t)
    }

    fn spatial3(x: f64, y: f64, t: f64) -> Pose {
        spatial(x, y, 0.0, t)
    }

    #[test]
    fn a_perturbed_loop_closure_on_a_square() {
        for pose in [planar3 as fn(f64, f64, f64) -> Pose, spatial3] {
            // Seen from p3 = (0, 1, 3π/2), p0 is 1 m ahead, turned by π/2.
            // Measured 1.3 m and π/2 + 0.1: E = Z⁻¹ p3⁻¹ p0 has
            // ‖t_E‖ = ‖R_Zᵀ (1 − 1.3, 0)‖ = 0.3 m and ∠R_E = 0.1 rad.
            let c = consistency(&square(pose, 1.3, 0.1));
            assert_eq!(c.loop_closures.count, 1);
            assert!((c.loop_closures.median_translation - 0.3).abs() < 1e-12, "{c:?}");
            assert!((c.loop_closures.max_translation - 0.3).abs() < 1e-12);
            assert!((c.loop_closures.median_rotation - 0.1).abs() < 1e-12, "{c:?}");
            assert!((c.loop_closures.max_rotation - 0.1).abs() < 1e-12);
            assert_eq!(c.odometry.count, 3);
            assert!(c.odometry.max_translation < 1e-12 && c.odometry.max_rotation < 1e-12, "{c:?}");
            let w = c.worst.unwrap();
            assert_eq!(w.edge, 3);
            // Exact: all zero.
            let c = consistency(&square(pose, 1.0, 0.0));
            assert!(c.loop_closures.max_translation < 1e-12 && c.loop_closures.max_rotation < 1e-12, "{c:?}");
        }
        // A rotation residual of −0.1 is reported as 0.1 in 2D too.
        let c = consistency(&square(planar3, 1.0, -0.1));
        assert!((c.loop_closures.max_rotation - 0.1).abs() < 1e-12);
        assert!(c.loop_closures.max_translation < 1e-12);
    }

    #[test]
    fn medians_and_cancel() {
        assert_eq!(median(&mut []), 0.0);
        assert_eq!(median(&mut [3.0]), 3.0);
        assert_eq!(median(&mut [4.0, 1.0, 3.0, 2.0]), 2.5);
        assert_eq!(median(&mut [5.0, 1.0, 4.0]), 4.0);
        let cancel = Cancel::new();
        cancel.cancel();
        assert_eq!(consistency_cancellable(&square(planar3, 1.3, 0.1), &cancel), None);
    }
}
