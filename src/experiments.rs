//! The paper's Sec. VII-A experiment on a pose graph without a map (w100):
//! for every source keyframe `r`, the target `v ≠ r` with the largest
//! uncertainty reduction, with `c_t = 0`, `P_LC = 1` and the travel `l`
//! taken as the Euclidean distance `d(p_r, p_v)` — by Neighbor
//! D-optimality (Eq. 6) and by full-graph D-optimality (Eq. 11), the latter
//! both the paper's dense way and the exact sparse way.

use crate::core::PoseGraph;
use crate::core::covariance::{
    ClosureNoise, CovarianceError, Linearization, SparseCholesky, log_reduction, relative_from_blocks,
    relative_jacobian,
};
use crate::core::d_optimality::{closure_factor, dense_information, log_det_gain_sparse, posterior_d_optimality_dense};
use nalgebra::DMatrix;

/// Every keyframe is a source; returns, per source, the chosen target's
/// index (the lowest index among equal scores) by `score(r, v)`, largest
/// wins.
fn choose(n: usize, sources: &[usize], mut score: impl FnMut(usize, usize) -> Result<f64, CovarianceError>) -> Result<Vec<usize>, CovarianceError> {
    sources
        .iter()
        .map(|&r| {
            let mut best = (f64::NEG_INFINITY, usize::MAX);
            for v in (0..n).filter(|&v| v != r) {
                let s = score(r, v)?;
                if s > best.0 {
                    best = (s, v);
                }
            }
            Ok(best.1)
        })
        .collect()
}

fn travel(graph: &PoseGraph, r: usize, v: usize) -> f64 {
    let kfs = graph.keyframes();
    (kfs[r].pose.planar_position() - kfs[v].pose.planar_position()).norm()
}

/// The graph linearized over all its keyframes (it must be connected) and
/// factored.
pub fn linearize(graph: &PoseGraph) -> Result<(Linearization, SparseCholesky), CovarianceError> {
    let lin = Linearization::new(graph, &vec![true; graph.keyframes().len()])?;
    let factor = lin.factor()?;
    Ok((lin, factor))
}

/// Neighbor D-optimality for all sources: one factorization, the
/// covariance columns of every keyframe once, then a 3×3 (or 6×6)
/// determinant per pair.
pub fn neighbor_targets(graph: &PoseGraph, noise: &ClosureNoise, sources: &[usize]) -> Result<Vec<usize>, CovarianceError> {
    let (lin, factor) = linearize(graph)?;
    let d = lin.dim;
    let n = lin.blocks * d;
    let mut x = faer::Mat::<f64>::identity(n, n);
    factor.solve_in_place(x.as_mut());
    let block = |a: usize, b: usize| match (lin.variable[a], lin.variable[b]) {
        (Some(a), Some(b)) => DMatrix::from_fn(d, d, |i, j| x[(a * d + i, b * d + j)]),
        _ => DMatrix::zeros(d, d),
    };
    let kfs = graph.keyframes();
    choose(kfs.len(), sources, |r, v| {
        let j = relative_jacobian(&kfs[r].pose, &kfs[v].pose);
        let sigma = relative_from_blocks(&j, &block(r, r), &block(v, r), &block(v, v));
        Ok(log_reduction(&sigma, &noise.diagonal(d, travel(graph, r, v))))
    })
}

/// Full-graph D-optimality, exact sparse way: the log-determinant gain of
/// the information matrix with the hypothetical edge, one sparse Cholesky
/// per pair.
pub fn full_graph_targets_sparse(graph: &PoseGraph, noise: &ClosureNoise, sources: &[usize]) -> Result<Vec<usize>, CovarianceError> {
    let (lin, factor) = linearize(graph)?;
    let log_det = factor.log_det();
    choose(graph.keyframes().len(), sources, |r, v| {
        let closure = closure_factor(graph, &lin, r, v, &noise.diagonal(lin.dim, travel(graph, r, v)));
        log_det_gain_sparse(&lin, log_det, &closure)
    })
}

/// Full-graph D-optimality, the paper's way: the dense posterior covariance
/// of the whole graph per pair, its eigenvalues, Eq. 11; the target is the
/// one with the smallest posterior D-optimality.
pub fn full_graph_targets_dense(graph: &PoseGraph, noise: &ClosureNoise, sources: &[usize]) -> Result<Vec<usize>, CovarianceError> {
    let (lin, _) = linearize(graph)?;
    let lambda = dense_information(&lin);
    choose(graph.keyframes().len(), sources, |r, v| {
        let closure = closure_factor(graph, &lin, r, v, &noise.diagonal(lin.dim, travel(graph, r, v)));
        let d_opt = posterior_d_optimality_dense(&lin, &lambda, &closure)
            .ok_or_else(|| CovarianceError::Factorization("posterior information not positive definite".into()))?;
        Ok(-d_opt)
    })
}
