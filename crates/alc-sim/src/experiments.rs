//! The paper's Sec. VII-A experiment on a pose graph without a map (w100):
//! for every source keyframe `r`, the target `v ≠ r` with the largest
//! uncertainty reduction, with `c_t = 0`, `P_LC = 1` and the travel `l`
//! taken as the Euclidean distance `d(p_r, p_v)` — by Neighbor
//! D-optimality (Eq. 6) and by full-graph D-optimality (Eq. 11), the latter
//! both the paper's dense way and the exact sparse way.

use alc_core::{Pose, PoseGraph};
use alc_core::covariance::{
    ClosureNoise, CovarianceError, Linearization, SparseCholesky, ldexp, log_reduction_fixed, relative_from_blocks_fixed,
    relative_jacobian_planar, relative_jacobian_spatial,
};
use alc_core::d_optimality::{closure_factor, dense_information, log_det_gain_sparse, posterior_d_optimality_dense};
use nalgebra::{Matrix3, Matrix6, SMatrix};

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

/// Neighbor D-optimality for all sources: one factorization, the whole
/// covariance `Λ⁻¹` once ([`SparseCholesky::inverse`]), then per pair a
/// fixed-size 3×3 (or 6×6) `Σ_-` and its determinant, without allocation.
pub fn neighbor_targets(graph: &PoseGraph, noise: &ClosureNoise, sources: &[usize]) -> Result<Vec<usize>, CovarianceError> {
    let (lin, factor) = linearize(graph)?;
    let sigma = factor.inverse();
    let kfs = graph.keyframes();
    match lin.dim {
        3 => neighbor_fixed::<3>(graph, &lin, &sigma, noise, sources, |r, v| match (&kfs[r].pose, &kfs[v].pose) {
            (Pose::Planar(a), Pose::Planar(b)) => relative_jacobian_planar(a, b),
            _ => Matrix3::zeros(),
        }),
        _ => neighbor_fixed::<6>(graph, &lin, &sigma, noise, sources, |r, v| match (&kfs[r].pose, &kfs[v].pose) {
            (Pose::Spatial(a), Pose::Spatial(b)) => relative_jacobian_spatial(a, b),
            _ => Matrix6::zeros(),
        }),
    }
}

/// The pair loop of [`neighbor_targets`] for tangent dimension `D`, given
/// the covariance `sigma` and the relative Jacobian `jacobian(r, v)`.
fn neighbor_fixed<const D: usize>(
    graph: &PoseGraph,
    lin: &Linearization,
    sigma: &faer::Mat<f64>,
    noise: &ClosureNoise,
    sources: &[usize],
    jacobian: impl Fn(usize, usize) -> SMatrix<f64, D, D>,
) -> Result<Vec<usize>, CovarianceError> {
    let block = |a: usize, b: usize| match (lin.variable[a], lin.variable[b]) {
        (Some(a), Some(b)) => SMatrix::<f64, D, D>::from_fn(|i, j| sigma[(a * D + i, b * D + j)]),
        _ => SMatrix::zeros(),
    };
    let diagonal: Vec<SMatrix<f64, D, D>> = (0..graph.keyframes().len()).map(|v| block(v, v)).collect();
    choose(graph.keyframes().len(), sources, |r, v| {
        let s = relative_from_blocks_fixed(&jacobian(r, v), &diagonal[r], &block(v, r), &diagonal[v]);
        // `sigma` is `2^-k Σ` for the linearization's scale `k`; the noise
        // is scaled alike, which leaves the determinant ratio unchanged.
        let diag = noise.diagonal_fixed::<D>(travel(graph, r, v)).map(|x| ldexp(x, -lin.scale_exponent));
        Ok(log_reduction_fixed(&s, &diag))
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

#[cfg(test)]
mod tests {
    use super::*;
    use alc_core::covariance::{
        Linearization, SparseCholesky, log_reduction, relative_covariances, relative_from_blocks, relative_jacobian,
    };
    use nalgebra::DMatrix;

    /// [`neighbor_targets`] as first written: the covariance by solving
    /// `Λ X = I`, heap matrices per pair.
    fn neighbor_targets_reference(graph: &PoseGraph, noise: &ClosureNoise, sources: &[usize]) -> Vec<usize> {
        let (lin, factor) = linearize(graph).unwrap();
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
        .unwrap()
    }

    /// How many candidates' columns are solved for at once: bounds the dense
    /// right-hand side to `n × dim × CHUNK`.
    const CHUNK: usize = 64;

    /// `Σ_-` for each target keyframe: the covariance of the relative pose
    /// `p_r⁻¹ p_v` (Sec. IV-A.2),
    /// `Σ_- = J Σ_rr Jᵀ + J Σ_rv + Σ_vr Jᵀ + Σ_vv` with `J = ∂T/∂δ_r`
    /// ([`relative_jacobian`]). Only the columns of `Λ⁻¹` belonging to `r` and
    /// to the targets are computed (one sparse solve per column), never the
    /// whole covariance. Targets must be in the robot's component.
    fn relative_covariances_by_solving(
        graph: &PoseGraph,
        lin: &Linearization,
        factor: &SparseCholesky,
        targets: &[usize],
    ) -> Vec<DMatrix<f64>> {
        let d = lin.dim;
        let n = lin.blocks * d;
        let kfs = graph.keyframes();
        let r = graph.robot();
        // Columns of Λ⁻¹ for the robot: Σ_{·r} for every keyframe.
        let robot_cols = lin.variable[r].map(|b| {
            let mut x = faer::Mat::<f64>::zeros(n, d);
            for k in 0..d {
                x[(b * d + k, k)] = 1.0;
            }
            factor.solve_in_place(x.as_mut());
            x
        });
        let block_of = |x: &faer::Mat<f64>, row_block: usize, col0: usize| {
            DMatrix::from_fn(d, d, |a, b| x[(row_block * d + a, col0 + b)])
        };
        let zero = DMatrix::<f64>::zeros(d, d);
        let sigma_rr = match (&robot_cols, lin.variable[r]) {
            (Some(x), Some(b)) => block_of(x, b, 0),
            _ => zero.clone(),
        };
        let mut out = Vec::with_capacity(targets.len());
        for chunk in targets.chunks(CHUNK) {
            let vars: Vec<Option<usize>> = chunk.iter().map(|&v| lin.variable[v]).collect();
            let cols = vars.iter().flatten().count();
            let mut x = faer::Mat::<f64>::zeros(n, cols * d);
            let mut col_of = vec![None; chunk.len()];
            let mut next = 0;
            for (k, v) in vars.iter().enumerate() {
                if let Some(b) = v {
                    for a in 0..d {
                        x[(b * d + a, next * d + a)] = 1.0;
                    }
                    col_of[k] = Some(next);
                    next += 1;
                }
            }
            if cols > 0 {
                factor.solve_in_place(x.as_mut());
            }
            for (k, &v) in chunk.iter().enumerate() {
                let sigma_vv = match (col_of[k], vars[k]) {
                    (Some(c), Some(b)) => block_of(&x, b, c * d),
                    _ => zero.clone(),
                };
                // Σ_vr: rows of v in the robot's columns.
                let sigma_vr = match (&robot_cols, vars[k]) {
                    (Some(xr), Some(b)) => block_of(xr, b, 0),
                    _ => zero.clone(),
                };
                let j = relative_jacobian(&kfs[r].pose, &kfs[v].pose);
                out.push(relative_from_blocks(&j, &sigma_rr, &sigma_vr, &sigma_vv));
            }
        }
        out
    }

    #[test]
    fn relative_covariances_match_solving_for_whole_columns() {
        // w100 and intel factor simplicially, sphere2500 supernodally.
        for name in ["w100.graph", "intel.g2o", "sphere2500.g2o"] {
            let g = graph(name, usize::MAX);
            let (lin, factor) = linearize(&g).unwrap();
            let n = g.keyframes().len();
            // Every 37th keyframe, the anchored one and the robot itself.
            let targets: Vec<usize> = (0..n).step_by(37).chain([n - 1]).collect();
            let fast = relative_covariances(&g, &lin, &factor, &targets);
            let slow = relative_covariances_by_solving(&g, &lin, &factor, &targets);
            for (k, (a, b)) in fast.iter().zip(&slow).enumerate() {
                let err = (a - b).abs().max();
                assert!(err <= 1e-9 * b.abs().max(), "{name}, target {}: {err}\n{a}\n{b}", targets[k]);
            }
            // The robot's own relative covariance vanishes.
            assert!(fast.last().unwrap().abs().max() <= 1e-9 * fast[1].abs().max(), "{name}");
        }
    }

    fn graph(name: &str, sources: usize) -> PoseGraph {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/graphs").join(name);
        let file = alc_formats::read_graph(&path).unwrap();
        let robot = file.vertices[sources.min(file.vertices.len()) - 1].id;
        let mut proto = file.to_proto_graph(robot, |_| 1.0);
        // The first `sources` keyframes and the edges among them.
        let keep: std::collections::HashSet<u64> = proto.keyframes.iter().take(sources).map(|k| k.id).collect();
        proto.keyframes.retain(|k| keep.contains(&k.id));
        proto.edges.retain(|e| keep.contains(&e.from_id) && keep.contains(&e.to_id));
        alc::api::convert::pose_graph_from_proto(proto).unwrap()
    }

    #[test]
    fn inverse_matches_solving_for_the_identity() {
        for (name, n) in [("w100.graph", 100), ("sphere2500.g2o", 40)] {
            let g = graph(name, n);
            let (lin, factor) = linearize(&g).unwrap();
            let m = lin.blocks * lin.dim;
            let inv = factor.inverse();
            let mut x = faer::Mat::<f64>::identity(m, m);
            factor.solve_in_place(x.as_mut());
            let scale = (0..m).map(|i| x[(i, i)].abs()).fold(0.0, f64::max);
            let err = (0..m).flat_map(|i| (0..m).map(move |j| (i, j))).map(|(i, j)| (inv[(i, j)] - x[(i, j)]).abs()).fold(0.0, f64::max);
            assert!(err <= 1e-10 * scale, "{name}: {err} vs {scale}");
        }
    }

    #[test]
    fn neighbor_targets_match_the_reference_implementation() {
        let noise = ClosureNoise::default();
        for (name, n) in [("w100.graph", 100), ("sphere2500.g2o", 40)] {
            let g = graph(name, n);
            let sources: Vec<usize> = (0..g.keyframes().len()).collect();
            assert_eq!(neighbor_targets(&g, &noise, &sources).unwrap(), neighbor_targets_reference(&g, &noise, &sources), "{name}");
        }
    }
}
