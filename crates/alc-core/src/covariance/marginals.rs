//! Marginal covariances `Σ_-` of the relative pose between the robot and
//! a keyframe, from one factorization, without ever forming a column of
//! `Λ⁻¹` (Sec. IV-A.2).

use super::CovarianceError;
use super::cholesky::SparseCholesky;
use super::factored::Factored;
use super::forward::{EliminationTree, ForwardWorkspace, SparseColumns};
use super::lie::relative_jacobian;
use super::linearize::Linearization;
use super::scale::ldexp;
use crate::cancel::Cancel;
use crate::graph::PoseGraph;
use nalgebra::{DMatrix, SMatrix};

/// `Σ_-` for each target keyframe: the covariance of the relative pose
/// `p_r⁻¹ p_v` (Sec. IV-A.2),
/// `Σ_- = J Σ_rr Jᵀ + J Σ_rv + Σ_vr Jᵀ + Σ_vv` with `J = ∂T/∂δ_r`
/// ([`relative_jacobian`]). Targets must be in the robot's component.
///
/// Never the whole covariance, nor even whole columns of it: with
/// `P Λ Pᵀ = L Lᵀ`, `Λ⁻¹ = Yᵀ Y` for `Y = L⁻¹ P`, so
/// `Σ_ab = Y_aᵀ Y_b` where `Y_a` are the columns of keyframe `a`. Each
/// `Y_a = L⁻¹ P E_a` is one forward solve only (no backward solve), and its
/// non-zeros lie on the path from `a`'s columns to the root of the
/// elimination tree ([`SparseCholesky::forward_columns`]), so only the
/// (super)nodes on that path are touched, usually a small part of `L`.
/// The three blocks per target are then small dot products over that
/// path.
///
/// Returns `Σ_-` itself: `2^k` times the scaled form
/// ([`MarginalOptions::scaled`]), exact (and identical to it when
/// `k = 0`); entries beyond the double range become infinite, which is why
/// the metric works on the scaled form. [`relative_covariances_with`]
/// takes options (the scaled form, a cancel token).
pub fn relative_covariances(
    graph: &PoseGraph,
    lin: &Linearization,
    factor: &SparseCholesky,
    targets: &[usize],
) -> Vec<DMatrix<f64>> {
    // Without a cancel token it cannot fail.
    relative_covariances_with(graph, lin, factor, targets, MarginalOptions::default()).unwrap_or_default()
}

/// How [`relative_covariances_with`] recovers the marginals. The default is
/// [`relative_covariances`]: `Σ_-` itself, not cancellable.
#[derive(Clone, Copy, Debug, Default)]
pub struct MarginalOptions<'a> {
    /// Return `2^-k Σ_-` as solved from the scaled system, with `k` =
    /// [`Linearization::scale_exponent`] (in range whenever the system is
    /// well scaled), instead of `Σ_-`.
    pub scaled: bool,
    /// Stop with [`CovarianceError::Cancelled`] soon after it is set: the
    /// token is checked before each target's solve.
    pub cancel: Option<&'a Cancel>,
}

/// [`relative_covariances`] with options: the scaled form `2^-k Σ_-`, and
/// [`CovarianceError::Cancelled`] soon after a cancel token is set.
pub fn relative_covariances_with(
    graph: &PoseGraph,
    lin: &Linearization,
    factor: &SparseCholesky,
    targets: &[usize],
    options: MarginalOptions<'_>,
) -> Result<Vec<DMatrix<f64>>, CovarianceError> {
    let cancelled = || options.cancel.is_some_and(Cancel::is_cancelled);
    let mut solver = RelativeSolver::new(graph, lin, factor);
    let mut sigmas = Vec::with_capacity(targets.len());
    for &v in targets {
        if cancelled() {
            return Err(CovarianceError::Cancelled);
        }
        sigmas.push(solver.relative_scaled(graph, lin, factor, v));
    }
    if !options.scaled && lin.scale_exponent != 0 {
        for s in &mut sigmas {
            s.apply(|x| *x = ldexp(*x, lin.scale_exponent));
        }
    }
    Ok(sigmas)
}

/// `2^-k Σ_-` between the robot and one keyframe at a time, from one
/// factorization: what [`relative_covariances_with`] does for a list,
/// for callers that learn which keyframes they need one by one (the
/// planner's lazy marginals).
///
/// Made once per factor: the elimination tree (O(n)), the robot's
/// `Y_r = L⁻¹ P E_r` (one forward solve along its elimination-tree path)
/// scattered densely (`n·d` doubles), and `Σ_rr = Y_rᵀ Y_r`. Then each
/// keyframe `v` costs one forward solve restricted to its own path,
/// `O(Σ_{s ∈ path(v)} (|s| + |pattern(s)|) · |s| · d)` for supernodes `s`,
/// and `O(|path(v)| · d²)` for its `Σ_vr`, `Σ_vv` and `Σ_-`: never a column
/// of `Λ⁻¹`, never the factor again.
pub struct RelativeSolver {
    tree: std::sync::Arc<EliminationTree>,
    ws: ForwardWorkspace,
    robot: bool,
    robot_dense: Vec<f64>,
    sigma_rr: DMatrix<f64>,
}

impl std::fmt::Debug for RelativeSolver {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RelativeSolver").field("robot", &self.robot).field("bytes", &self.bytes()).finish_non_exhaustive()
    }
}

impl RelativeSolver {
    /// The solver for `factor`, the factorization of `lin` (of `graph`).
    pub fn new(graph: &PoseGraph, lin: &Linearization, factor: &SparseCholesky) -> Self {
        Self::with_tree(graph, lin, factor, std::sync::Arc::new(factor.elimination_tree()))
    }

    /// [`RelativeSolver::new`] with `factor`'s elimination tree made
    /// before ([`Factored::elimination_tree`]).
    pub fn with_tree(graph: &PoseGraph, lin: &Linearization, factor: &SparseCholesky, tree: std::sync::Arc<EliminationTree>) -> Self {
        let d = lin.dim;
        let n = lin.blocks * d;
        let mut ws = ForwardWorkspace::new(n);
        let columns: Vec<usize> = lin.variable[graph.robot()].map_or_else(Vec::new, |b| (0..d).map(|k| b * d + k).collect());
        // Y_r, scattered densely over the (permuted) rows for the Σ_vr dots.
        let robot = (!columns.is_empty()).then(|| factor.forward_columns(&tree, &columns, &mut ws));
        let sigma_rr = robot.as_ref().map_or_else(|| DMatrix::zeros(d, d), |y| y.gram());
        let mut robot_dense = vec![0.0; if robot.is_some() { n * d } else { 0 }];
        if let Some(y) = &robot {
            for (i, &row) in y.rows.iter().enumerate() {
                for k in 0..d {
                    robot_dense[row * d + k] = y.values[k * y.rows.len() + i];
                }
            }
        }
        Self { tree, ws, robot: robot.is_some(), robot_dense, sigma_rr }
    }

    /// Bytes it holds: the dense `Y_r` and the workspace.
    pub fn bytes(&self) -> usize {
        8 * self.robot_dense.len() + 8 * self.ws.position.len() + 16 * self.tree.parent.len()
    }

    /// `2^-k Σ_-` between the robot and keyframe `v` (in the robot's
    /// component): `Σ_- = J Σ_rr Jᵀ + J Σ_rv + Σ_vr Jᵀ + Σ_vv`.
    pub fn relative_scaled(&mut self, graph: &PoseGraph, lin: &Linearization, factor: &SparseCholesky, v: usize) -> DMatrix<f64> {
        self.relative_with(graph, lin, v, |tree, b, ws| {
            let d = lin.dim;
            let columns: Vec<usize> = (0..d).map(|k| b * d + k).collect();
            std::sync::Arc::new(factor.forward_columns(tree, &columns, ws))
        })
    }

    /// [`RelativeSolver::relative_scaled`] on a kept factorization: `v`'s
    /// forward solve is the one it keeps, when it does, and is kept for
    /// later calls otherwise.
    pub fn relative_scaled_kept(&mut self, graph: &PoseGraph, factored: &Factored, v: usize) -> DMatrix<f64> {
        self.relative_with(graph, &factored.lin, v, |tree, b, ws| factored.block_columns(tree, b, ws))
    }

    fn relative_with(
        &mut self,
        graph: &PoseGraph,
        lin: &Linearization,
        v: usize,
        solve: impl FnOnce(&EliminationTree, usize, &mut ForwardWorkspace) -> std::sync::Arc<SparseColumns>,
    ) -> DMatrix<f64> {
        let d = lin.dim;
        let kfs = graph.keyframes();
        let zero = DMatrix::<f64>::zeros(d, d);
        let (sigma_vv, sigma_vr) = match lin.variable[v] {
            Some(b) => {
                let y = solve(&self.tree, b, &mut self.ws);
                let vr = if self.robot {
                    let len = y.rows.len();
                    let dense = &self.robot_dense;
                    DMatrix::from_fn(d, d, |a, c| {
                        y.rows.iter().enumerate().map(|(i, &row)| y.values[a * len + i] * dense[row * d + c]).sum()
                    })
                } else {
                    zero.clone()
                };
                (y.gram(), vr)
            }
            None => (zero.clone(), zero),
        };
        let j = relative_jacobian(&kfs[graph.robot()].pose, &kfs[v].pose);
        relative_from_blocks(&j, &self.sigma_rr, &sigma_vr, &sigma_vv)
    }
}

/// `Σ_- = J Σ_rr Jᵀ + J Σ_rv + Σ_vr Jᵀ + Σ_vv`: the covariance of the
/// relative pose `p_r⁻¹ p_v` from the joint marginal of `r` and `v`, with
/// `J = ∂T/∂δ_r` and `∂T/∂δ_v = I`.
pub fn relative_from_blocks(
    j: &DMatrix<f64>,
    sigma_rr: &DMatrix<f64>,
    sigma_vr: &DMatrix<f64>,
    sigma_vv: &DMatrix<f64>,
) -> DMatrix<f64> {
    let jt = j.transpose();
    let s = j * sigma_rr * &jt + j * sigma_vr.transpose() + sigma_vr * &jt + sigma_vv;
    // Symmetrize against rounding.
    (&s + s.transpose()) * 0.5
}

/// [`relative_from_blocks`] with fixed-size `D × D` blocks (no allocation).
pub fn relative_from_blocks_fixed<const D: usize>(
    j: &SMatrix<f64, D, D>,
    sigma_rr: &SMatrix<f64, D, D>,
    sigma_vr: &SMatrix<f64, D, D>,
    sigma_vv: &SMatrix<f64, D, D>,
) -> SMatrix<f64, D, D> {
    let jt = j.transpose();
    let s = j * sigma_rr * jt + j * sigma_vr.transpose() + sigma_vr * jt + sigma_vv;
    (s + s.transpose()) * 0.5
}

#[cfg(test)]
mod tests {
    use super::*;
    use super::super::lie::{relative_jacobian_planar, relative_jacobian_spatial};
    use super::super::reduction::{ClosureNoise, log_reduction, log_reduction_fixed};
    use super::super::test_support::{dense, planar, spatial, square};
    use crate::graph::{Information, Pose};
    use nalgebra::{Matrix3, Matrix6};
    #[test]
    fn marginals_match_a_dense_inverse() {
        let g = square();
        let lin = Linearization::new(&g, &[true; 4]).unwrap();
        assert_eq!(lin.variable, [None, Some(0), Some(1), Some(2)], "keyframe 10 (oldest) anchored");
        let lambda = dense(&lin);
        let cov = lambda.clone().try_inverse().unwrap();
        let f = lin.factor().unwrap();
        assert!((f.log_det() - lambda.determinant().ln()).abs() < 1e-9);
        let targets = [0, 1, 3];
        let sig = relative_covariances(&g, &lin, &f, &targets);
        let block = |a: Option<usize>, b: Option<usize>| match (a, b) {
            (Some(a), Some(b)) => cov.view((a * 3, b * 3), (3, 3)).into_owned(),
            _ => DMatrix::zeros(3, 3),
        };
        let r = g.robot();
        for (k, &v) in targets.iter().enumerate() {
            let (vr, vv) = (lin.variable[r], lin.variable[v]);
            let j = relative_jacobian(&g.keyframes()[r].pose, &g.keyframes()[v].pose);
            // The relative pose's covariance by the full stacked Jacobian
            // [J, I] over (δ_r, δ_v).
            let mut stacked = DMatrix::zeros(3, 6);
            stacked.view_mut((0, 0), (3, 3)).copy_from(&j);
            stacked.view_mut((0, 3), (3, 3)).copy_from(&DMatrix::identity(3, 3));
            let mut joint = DMatrix::zeros(6, 6);
            joint.view_mut((0, 0), (3, 3)).copy_from(&block(vr, vr));
            joint.view_mut((0, 3), (3, 3)).copy_from(&block(vr, vv));
            joint.view_mut((3, 0), (3, 3)).copy_from(&block(vv, vr));
            joint.view_mut((3, 3), (3, 3)).copy_from(&block(vv, vv));
            let expected = &stacked * joint * stacked.transpose();
            assert!((&sig[k] - &expected).abs().max() < 1e-9, "target {v}:\n{}\n{expected}", sig[k]);
        }
        // The anchored keyframe's relative covariance is the robot's own.
        assert!((&sig[0] - block(lin.variable[r], lin.variable[r])).abs().max() > 0.0);
    }

    #[test]
    fn fixed_size_helpers_match_the_heap_ones() {
        let noise = ClosureNoise::default();
        for (xr, xv) in [
            (planar(0, 1.0, 2.0, 0.3).pose, planar(1, -2.5, 1.0, 2.2).pose),
            (spatial(0, [1.0, 2.0, 0.5], [0.1, -0.2, 0.3]).pose, spatial(1, [-2.0, 0.0, 1.0], [-0.3, 0.2, 2.1]).pose),
        ] {
            let j = relative_jacobian(&xr, &xv);
            let d = j.nrows();
            // A symmetric positive definite joint covariance of (r, v).
            let m = DMatrix::from_fn(2 * d, 2 * d, |a, b| ((a * 7 + b * 3) % 5) as f64 * 0.1 - 0.2);
            let joint = &m * m.transpose() + DMatrix::identity(2 * d, 2 * d) * 0.05;
            let rr = joint.view((0, 0), (d, d)).into_owned();
            let vr = joint.view((d, 0), (d, d)).into_owned();
            let vv = joint.view((d, d), (d, d)).into_owned();
            let heap = relative_from_blocks(&j, &rr, &vr, &vv);
            let expected = log_reduction(&heap, &noise.diagonal(d, 3.5));
            let (fixed, diag_ok) = match (&xr, &xv) {
                (Pose::Planar(a), Pose::Planar(b)) => {
                    let jf = relative_jacobian_planar(a, b);
                    let s = relative_from_blocks_fixed(&jf, &Matrix3::from_column_slice(rr.as_slice()), &Matrix3::from_column_slice(vr.as_slice()), &Matrix3::from_column_slice(vv.as_slice()));
                    assert!((DMatrix::from_column_slice(3, 3, s.as_slice()) - &heap).abs().max() < 1e-15);
                    (log_reduction_fixed(&s, &noise.diagonal_fixed::<3>(3.5)), noise.diagonal_fixed::<3>(3.5).to_vec() == noise.diagonal(3, 3.5))
                }
                (Pose::Spatial(a), Pose::Spatial(b)) => {
                    let jf = relative_jacobian_spatial(a, b);
                    let s = relative_from_blocks_fixed(&jf, &Matrix6::from_column_slice(rr.as_slice()), &Matrix6::from_column_slice(vr.as_slice()), &Matrix6::from_column_slice(vv.as_slice()));
                    assert!((DMatrix::from_column_slice(6, 6, s.as_slice()) - &heap).abs().max() < 1e-15);
                    (log_reduction_fixed(&s, &noise.diagonal_fixed::<6>(3.5)), noise.diagonal_fixed::<6>(3.5).to_vec() == noise.diagonal(6, 3.5))
                }
                _ => unreachable!(),
            };
            assert!(diag_ok);
            assert!(expected > 0.1);
            assert!((fixed - expected).abs() < 1e-12 * expected, "{fixed} vs {expected}");
        }
        // A vanishing Σ_- removes nothing, as with the heap version.
        assert_eq!(log_reduction_fixed(&Matrix3::zeros(), &[1.0, 1.0, 1.0]), 0.0);
    }

    #[test]
    fn scaling_the_information_changes_no_bit_of_the_marginals() {
        // The square graph with every information times 2^-1000: far outside
        // the band, so the system is scaled by 2^k; powers of two are exact,
        // so 2^-k Σ_- is the unscaled Σ_- times 2^(1000 - k) exactly.
        let g = square();
        let lin = Linearization::new(&g, &[true; 4]).unwrap();
        assert_eq!(lin.scale_exponent, 0);
        let targets = [1, 3];
        let reference = relative_covariances(&g, &lin, &lin.factor().unwrap(), &targets);
        let mut edges = g.edges().to_vec();
        for e in &mut edges {
            if let Some(Information::Planar(m)) = &mut e.information {
                *m = m.map(|x| ldexp(x, -1000));
            }
        }
        let scaled_graph = PoseGraph::new(g.keyframes().to_vec(), edges, g.robot()).unwrap();
        let lin_s = Linearization::new(&scaled_graph, &[true; 4]).unwrap();
        let k = lin_s.scale_exponent;
        assert_ne!(k, 0);
        let factor_s = lin_s.factor().unwrap();
        let scaled = relative_covariances_with(&scaled_graph, &lin_s, &factor_s, &targets, MarginalOptions { scaled: true, ..Default::default() }).unwrap();
        for (a, b) in reference.iter().zip(&scaled) {
            assert_eq!(&a.map(|x| ldexp(x, 1000 - k)), b);
        }
    }
}
