//! Covariance recovery on graphs that do not constrain every keyframe.

use alc_core::covariance::{CovarianceError, Linearization};
use alc_core::{EdgeKind, GraphEdge, Information, Keyframe, Pose, PoseGraph};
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

/// A loop of 5 keyframes (odometry and one loop closure, information with
/// off-diagonal terms, measurements slightly off the estimate), planar or
/// 3D; the robot is the last keyframe and the oldest is anchored.
fn ring(spatial: bool) -> PoseGraph {
    use nalgebra::{Isometry3, Matrix6, Translation3, UnitQuaternion};
    let n = 5;
    let pose = |k: usize| {
        let a = k as f64 * 1.2;
        let (x, y) = (4.0 * a.cos(), 3.0 * a.sin());
        if spatial {
            let q = UnitQuaternion::from_euler_angles(0.1 * k as f64, -0.05 * k as f64, a + 1.5);
            Pose::Spatial(Isometry3::from_parts(Translation3::new(x, y, 0.2 * k as f64), q))
        } else {
            Pose::Planar(Isometry2::new(Vector2::new(x, y), a + 1.5))
        }
    };
    let kfs: Vec<Keyframe> = (0..n).map(|k| Keyframe { id: 10 + k as u64, pose: pose(k), view_score: 1.0 }).collect();
    let edges = (0..n)
        .map(|k| {
            let w = 50.0 + 20.0 * k as f64;
            let mut e = GraphEdge::new(k, (k + 1) % n, if k == n - 1 { EdgeKind::LoopClosure } else { EdgeKind::Odometry });
            e.information = Some(if spatial {
                let mut m = Matrix6::from_diagonal(&nalgebra::Vector6::new(w, 1.5 * w, 2.0 * w, 300.0, 400.0, 500.0));
                m[(0, 1)] = 3.0;
                m[(1, 0)] = 3.0;
                m[(2, 5)] = 1.0;
                m[(5, 2)] = 1.0;
                Information::Spatial(Box::new(m))
            } else {
                Information::Planar(Matrix3::new(w, 2.0, 0.5, 2.0, 1.5 * w, 1.0, 0.5, 1.0, 300.0))
            });
            // The estimate's own relative pose, nudged, as the measurement.
            let (a, b) = (&kfs[k].pose, &kfs[(k + 1) % n].pose);
            e.measurement = Some(match (a, b) {
                (Pose::Planar(a), Pose::Planar(b)) => {
                    let z = a.inverse() * b;
                    Pose::Planar(Isometry2::new(z.translation.vector * 1.01, z.rotation.angle() + 0.01))
                }
                (Pose::Spatial(a), Pose::Spatial(b)) => {
                    let z = a.inverse() * b;
                    Pose::Spatial(Isometry3::from_parts(
                        Translation3::from(z.translation.vector * 1.01),
                        z.rotation * UnitQuaternion::from_euler_angles(0.01, 0.0, -0.01),
                    ))
                }
                _ => unreachable!(),
            });
            e
        })
        .collect();
    PoseGraph::new(kfs, edges, n - 1).unwrap()
}

/// The graph with every information matrix multiplied by `s`.
fn scaled(g: &PoseGraph, s: f64) -> PoseGraph {
    let mut edges = g.edges().to_vec();
    for e in &mut edges {
        e.information = e.information.take().map(|i| match i {
            Information::Planar(m) => Information::Planar(m * s),
            Information::Spatial(m) => Information::Spatial(Box::new(*m * s)),
        });
    }
    PoseGraph::new(g.keyframes().to_vec(), edges, g.robot()).unwrap()
}

/// `Σ_-` of the unscaled graph for each keyframe, independently of the
/// sparse factorization: the dense inverse of `Λ` (nalgebra) and the
/// relative pose's Jacobian `[J, I]` over `(δ_r, δ_v)`.
fn dense_relative_covariances(g: &PoseGraph) -> Vec<nalgebra::DMatrix<f64>> {
    use alc_core::covariance::relative_jacobian;
    use alc_core::d_optimality::dense_information;
    use nalgebra::DMatrix;
    let n = g.keyframes().len();
    let lin = Linearization::new(g, &vec![true; n]).unwrap();
    assert_eq!(lin.scale_exponent, 0, "the reference graph is factored unscaled");
    let cov = dense_information(&lin).cholesky().unwrap().inverse();
    let d = lin.dim;
    let block = |a: Option<usize>, b: Option<usize>| match (a, b) {
        (Some(a), Some(b)) => cov.view((a * d, b * d), (d, d)).into_owned(),
        _ => DMatrix::zeros(d, d),
    };
    let r = g.robot();
    (0..n)
        .map(|v| {
            let j = relative_jacobian(&g.keyframes()[r].pose, &g.keyframes()[v].pose);
            let (a, b) = (lin.variable[r], lin.variable[v]);
            let s = &j * block(a, a) * j.transpose() + &j * block(a, b) + block(b, a) * j.transpose() + block(b, b);
            (&s + s.transpose()) * 0.5
        })
        .collect()
}

/// The exact `log ΔU` (Eqs. 5-6) of the graph with information times `s`:
/// its `Σ_-` is `Σ_-(1) / s`, so
/// `log ΔU = log det(Σ_-(1)/s + Σ_l) − log det Σ_l
///         = log det(Σ_-(1) + s Σ_l) − D log s − log det Σ_l`,
/// the second form representable for every `s` used here.
fn reference_log_reduction(sigma1: &nalgebra::DMatrix<f64>, s: f64, noise: &[f64]) -> f64 {
    let d = noise.len();
    let m = sigma1 + nalgebra::DMatrix::from_diagonal(&nalgebra::DVector::from_iterator(d, noise.iter().map(|x| s * x)));
    let log_det = 2.0 * m.cholesky().unwrap().l().diagonal().iter().map(|x| x.ln()).sum::<f64>();
    log_det - d as f64 * s.ln() - noise.iter().map(|x| x.ln()).sum::<f64>()
}

#[test]
fn neighbor_d_opt_is_exact_or_an_error_at_every_information_scale() {
    use alc_core::covariance::ClosureNoise;
    use alc_core::uncertainty::{MAX_LOG_REDUCTION, NeighborDOptimality};
    let noise = ClosureNoise::default();
    for spatial in [false, true] {
        let g = ring(spatial);
        let n = g.keyframes().len();
        let r = g.robot();
        let dim = if spatial { 6 } else { 3 };
        let sigma1 = dense_relative_covariances(&g);
        let reps: Vec<usize> = (0..n).filter(|&v| v != r).collect();
        let (mut ok, mut err) = (0, 0);
        for k in -308..=300 {
            let s = 10f64.powi(k);
            let g_s = scaled(&g, s);
            let got = NeighborDOptimality::new(&g_s, &vec![true; n], &reps, noise);
            let want = |v: usize, t: f64| reference_log_reduction(&sigma1[v], s, &noise.diagonal(dim, t));
            let largest = reps.iter().map(|&v| want(v, 0.0)).fold(f64::NEG_INFINITY, f64::max);
            let table = [-308, -300, -200, -150, -100, -50, -20, 0, 20, 50, 100, 200, 300].contains(&k);
            match got {
                Ok(metric) => {
                    assert!(largest < MAX_LOG_REDUCTION + 1e-9, "spatial {spatial}, s = 1e{k}: ΔU = e^{largest} answered");
                    for &v in &reps {
                        for t in [0.0, 4.0] {
                            let (a, b) = (metric.log_reduction(v, t), want(v, t).max(0.0));
                            assert!((a - b).abs() <= 1e-9 * (1.0 + b), "spatial {spatial}, s = 1e{k}, v = {v}, t = {t}: log ΔU {a} vs {b}");
                        }
                    }
                    if table {
                        let best = reps.iter().map(|&v| metric.log_reduction(v, 0.0)).fold(0.0, f64::max);
                        eprintln!("{}D s = 1e{k}: max ΔU = {:e} (log {best:.6}; reference log {largest:.6})", if spatial { 3 } else { 2 }, best.exp());
                    }
                    ok += 1;
                }
                Err(CovarianceError::Unrepresentable { keyframes, .. }) => {
                    assert!(largest > MAX_LOG_REDUCTION - 1e-9, "spatial {spatial}, s = 1e{k}: ΔU = e^{largest} is a double, yet an error");
                    assert!(keyframes.contains(&r), "{keyframes:?}");
                    if table {
                        eprintln!("{}D s = 1e{k}: error, singular at {keyframes:?} (reference log ΔU {largest:.1} > {MAX_LOG_REDUCTION:.1})", if spatial { 3 } else { 2 });
                    }
                    err += 1;
                }
                Err(e) => panic!("spatial {spatial}, s = 1e{k}: {e:?}"),
            }
        }
        // Both outcomes occur: tiny information makes ΔU unrepresentable,
        // large information makes it 1.
        assert!(ok > 300 && err > 50, "{ok} answered, {err} errors");
    }
}
