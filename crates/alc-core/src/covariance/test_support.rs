//! Graphs and poses the unit tests of this module share.

use super::linearize::Linearization;
use crate::graph::{EdgeKind, GraphEdge, Information, Keyframe, Pose, PoseGraph};
use nalgebra::{DMatrix, Isometry2, Isometry3, Matrix3, Translation3, UnitQuaternion, Vector2};

pub(super) fn planar(id: u64, x: f64, y: f64, yaw: f64) -> Keyframe {
    Keyframe { id, pose: Pose::Planar(Isometry2::new(Vector2::new(x, y), yaw)), view_score: 1.0 }
}

pub(super) fn spatial(id: u64, t: [f64; 3], rpy: [f64; 3]) -> Keyframe {
    let q = UnitQuaternion::from_euler_angles(rpy[0], rpy[1], rpy[2]);
    Keyframe { id, pose: Pose::Spatial(Isometry3::from_parts(Translation3::new(t[0], t[1], t[2]), q)), view_score: 1.0 }
}

/// A small 2D graph: a square of 4 keyframes with odometry and one loop
/// closure, prior-free (so the oldest keyframe is anchored).
pub(super) fn square() -> PoseGraph {
    let kfs = vec![planar(10, 0.0, 0.0, 0.0), planar(11, 2.0, 0.1, 1.5), planar(12, 2.1, 2.0, 3.1), planar(13, 0.1, 2.1, -1.6)];
    let info = |a: f64, b: f64| Information::Planar(Matrix3::new(a, 0.1, 0.0, 0.1, a, 0.0, 0.0, 0.0, b));
    let mut edges = Vec::new();
    for (k, (i, j)) in [(0, 1), (1, 2), (2, 3), (3, 0)].into_iter().enumerate() {
        let mut e = GraphEdge::new(i, j, if k == 3 { EdgeKind::LoopClosure } else { EdgeKind::Odometry });
        e.information = Some(info(100.0 + 10.0 * k as f64, 400.0));
        // A measurement slightly off the estimate, so residuals are not 0.
        e.measurement = Some(Pose::Planar(Isometry2::new(Vector2::new(2.0, 0.05 * k as f64), 1.55)));
        edges.push(e);
    }
    PoseGraph::new(kfs, edges, 2).unwrap()
}

/// The dense Λ of a linearization.
pub(super) fn dense(lin: &Linearization) -> DMatrix<f64> {
    let n = lin.blocks * lin.dim;
    let mut m = DMatrix::zeros(n, n);
    for (c, col) in (0..n).map(|c| (c, lin.upper.col_range(c))) {
        let rows = lin.upper.row_idx_of_col_raw(c);
        let vals = lin.upper.val_of_col(c);
        let _ = col;
        for (&r, &v) in rows.iter().zip(vals) {
            m[(r, c)] += v;
            if r != c {
                m[(c, r)] += v;
            }
        }
    }
    m
}
