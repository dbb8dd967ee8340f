//! Covariance recovery on graphs that do not constrain every keyframe.

use alc::core::covariance::{CovarianceError, Linearization};
use alc::core::{EdgeKind, GraphEdge, Information, Keyframe, Pose, PoseGraph};
use nalgebra::{Isometry2, Matrix3, Vector2};

fn kf(id: u64, x: f64) -> Keyframe {
    Keyframe { id, pose: Pose::Planar(Isometry2::new(Vector2::new(x, 0.0), 0.0)), view_score: 1.0 }
}

fn edge(from: usize, to: usize, info: Matrix3<f64>) -> GraphEdge {
    let mut e = GraphEdge::new(from, to, EdgeKind::Odometry);
    e.information = Some(Information::Planar(info));
    e
}

#[test]
fn an_unconstrained_direction_is_reported_with_its_keyframe() {
    // Keyframe 3's heading is constrained by nothing (zero rotation
    // information on its only edge): the information matrix is singular
    // there, and the error names keyframe index 2 (id 3).
    let kfs = vec![kf(1, 0.0), kf(2, 1.0), kf(3, 2.0)];
    let full = Matrix3::from_diagonal(&nalgebra::Vector3::new(100.0, 100.0, 100.0));
    let no_heading = Matrix3::from_diagonal(&nalgebra::Vector3::new(100.0, 100.0, 0.0));
    let g = PoseGraph::new(kfs, vec![edge(0, 1, full), edge(1, 2, no_heading)], 1).unwrap();
    let lin = Linearization::new(&g, &[true, true, true]).unwrap();
    match lin.factor() {
        Err(CovarianceError::Singular { keyframes }) => assert_eq!(keyframes, [2]),
        other => panic!("expected a singular-information error, got {:?}", other.err()),
    }
}

#[test]
fn keyframes_outside_the_robots_component_are_left_out() {
    // Keyframes 3 and 4 form their own component with no prior: they would
    // make Λ singular, so the linearization excludes them.
    let kfs = vec![kf(1, 0.0), kf(2, 1.0), kf(3, 5.0), kf(4, 6.0)];
    let full = Matrix3::identity() * 50.0;
    let g = PoseGraph::new(kfs, vec![edge(0, 1, full), edge(2, 3, full)], 1).unwrap();
    let in_component: Vec<bool> = g.distances_from_robot().iter().map(|d| d.is_finite()).collect();
    let lin = Linearization::new(&g, &in_component).unwrap();
    assert_eq!(lin.variable, [None, Some(0), None, None]);
    assert!(lin.factor().is_ok());
}
