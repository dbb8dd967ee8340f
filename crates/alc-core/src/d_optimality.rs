//! Full-graph D-optimality (Eq. 11), the reference Neighbor D-optimality is
//! measured against (Sec. VII-A), computed two ways:
//!
//! * (a) the paper's: the dense posterior covariance of the whole graph with
//!   the hypothetical loop closure added, its eigenvalues, and
//!   `D_opt = exp(mean log λ)`;
//! * (b) exact and sparse: `log det(Λ + ΔΛ) − log det Λ` from faer Cholesky
//!   factorizations of the information matrix with and without the
//!   hypothetical edge.
//!
//! [`NeighborDOptimality`](crate::uncertainty::NeighborDOptimality)
//! explains why Neighbor D-optimality ranks candidates exactly as these do.

use crate::covariance::{
    CovarianceError, LinearFactor, Linearization, SparseCholesky, assemble, ldexp, relative_jacobian,
};
use crate::graph::PoseGraph;
use nalgebra::DMatrix;

/// Eq. 11: `D_opt(Σ) = exp((1/ℓ) Σ_k log λ_k)` over the eigenvalues of the
/// covariance `Σ`.
pub fn d_optimality(covariance: &DMatrix<f64>) -> f64 {
    let eig = covariance.clone().symmetric_eigen();
    let n = eig.eigenvalues.len() as f64;
    (eig.eigenvalues.iter().map(|l| l.ln()).sum::<f64>() / n).exp()
}

/// The hypothetical loop closure between keyframes `r` and `v` with noise
/// `Σ_l = diag(noise)`, as a whitened factor: its residual is the relative
/// pose `p_r⁻¹ p_v` against a measurement equal to the current estimate,
/// with Jacobians `J` ([`relative_jacobian`]) and `I`. Scaled as the
/// linearization is (its information times `2^k`,
/// [`Linearization::scale_exponent`]), so that it adds `2^k ΔΛ` to `2^k Λ`
/// and log-determinant differences are those of the unscaled graph.
pub fn closure_factor(graph: &PoseGraph, lin: &Linearization, r: usize, v: usize, noise: &[f64]) -> LinearFactor {
    let kfs = graph.keyframes();
    let half = lin.scale_exponent / 2;
    let white = DMatrix::from_diagonal(&nalgebra::DVector::from_iterator(
        noise.len(),
        noise.iter().map(|s| ldexp(1.0 / s.sqrt(), half)),
    ));
    let mut blocks = Vec::with_capacity(2);
    if let Some(a) = lin.variable[r] {
        blocks.push((a, &white * relative_jacobian(&kfs[r].pose, &kfs[v].pose)));
    }
    if let Some(b) = lin.variable[v] {
        blocks.push((b, white.clone()));
    }
    LinearFactor { blocks }
}

/// The dense information matrix `Λ` of a linearization.
pub fn dense_information(lin: &Linearization) -> DMatrix<f64> {
    let n = lin.blocks * lin.dim;
    let mut m = DMatrix::zeros(n, n);
    add_factor(&mut m, lin.dim, lin.factors.iter());
    m
}

fn add_factor<'a>(m: &mut DMatrix<f64>, dim: usize, factors: impl Iterator<Item = &'a LinearFactor>) {
    for f in factors {
        for (a, ja) in &f.blocks {
            for (b, jb) in &f.blocks {
                let block = ja.transpose() * jb;
                let mut view = m.view_mut((a * dim, b * dim), (dim, dim));
                view += block;
            }
        }
    }
}

/// (a) The paper's way: `D_opt` (Eq. 11) of the dense posterior covariance
/// `(Λ + ΔΛ)⁻¹` of the whole graph with `closure` added. `None` if the
/// posterior information is not positive definite.
pub fn posterior_d_optimality_dense(lin: &Linearization, lambda: &DMatrix<f64>, closure: &LinearFactor) -> Option<f64> {
    let mut posterior = lambda.clone();
    add_factor(&mut posterior, lin.dim, std::iter::once(closure));
    let covariance = posterior.cholesky()?.inverse();
    Some(d_optimality(&covariance))
}

/// (b) The exact sparse way: `log det(Λ + ΔΛ) − log det Λ`, where
/// `log_det_lambda` is `log det Λ` ([`SparseCholesky::log_det`]).
pub fn log_det_gain_sparse(
    lin: &Linearization,
    log_det_lambda: f64,
    closure: &LinearFactor,
) -> Result<f64, CovarianceError> {
    let mut factors = lin.factors.clone();
    factors.push(closure.clone());
    let upper = assemble(lin.dim, lin.blocks, &factors)?;
    let factor = SparseCholesky::factor(&upper).map_err(|e| CovarianceError::Factorization(format!("{e:?}")))?;
    Ok(factor.log_det() - log_det_lambda)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::covariance::{ClosureNoise, log_reduction, relative_covariances};
    use crate::graph::{EdgeKind, GraphEdge, Information, Keyframe, Pose};
    use nalgebra::{Isometry2, Matrix3, Vector2};

    #[test]
    fn eq11_by_hand() {
        // Eigenvalues 1, 4, 16: exp((0 + ln 4 + ln 16) / 3) = exp(ln 64 / 3) = 4.
        let s = DMatrix::from_diagonal(&nalgebra::DVector::from_vec(vec![1.0, 4.0, 16.0]));
        assert!((d_optimality(&s) - 4.0).abs() < 1e-12);
    }

    /// A loop of 6 keyframes with odometry, one loop closure and distinct
    /// information matrices, measurements slightly off the estimate.
    fn ring() -> PoseGraph {
        let kfs: Vec<Keyframe> = (0..6)
            .map(|k| {
                let a = k as f64 * std::f64::consts::PI / 3.0;
                Keyframe {
                    id: 100 + k as u64,
                    pose: Pose::Planar(Isometry2::new(Vector2::new(3.0 * a.cos(), 3.0 * a.sin()), a + 1.6)),
                    view_score: 1.0,
                }
            })
            .collect();
        let mut edges = Vec::new();
        for k in 0..6 {
            let mut e = GraphEdge::new(k, (k + 1) % 6, if k == 5 { EdgeKind::LoopClosure } else { EdgeKind::Odometry });
            let w = 20.0 + 7.0 * k as f64;
            e.information = Some(Information::Planar(Matrix3::new(w, 2.0, 0.5, 2.0, 2.0 * w, 1.0, 0.5, 1.0, 300.0)));
            e.measurement = Some(Pose::Planar(Isometry2::new(Vector2::new(0.1, 3.05 - 0.02 * k as f64), 1.04)));
            edges.push(e);
        }
        PoseGraph::new(kfs, edges, 3).unwrap()
    }

    #[test]
    fn neighbor_d_opt_equals_full_graph_determinant_ratio() {
        // Matrix determinant lemma: det(Λ + Jᵀ Σ_l⁻¹ J) / det Λ
        // = det(Σ_- + Σ_l) / det Σ_l = ΔU, for every candidate v.
        let g = ring();
        let lin = Linearization::new(&g, &[true; 6]).unwrap();
        let f = lin.factor().unwrap();
        let lambda = dense_information(&lin);
        let log_det = f.log_det();
        let prior_d_opt = d_optimality(&lambda.clone().cholesky().unwrap().inverse());
        let noise = ClosureNoise::default();
        let targets = [0, 1, 2, 4, 5];
        let sigmas = relative_covariances(&g, &lin, &f, &targets);
        let n = (lin.blocks * lin.dim) as f64;
        for (k, &v) in targets.iter().enumerate() {
            let travel = 1.0 + k as f64;
            let diag = noise.diagonal(3, travel);
            let neighbor = log_reduction(&sigmas[k], &diag);
            let closure = closure_factor(&g, &lin, g.robot(), v, &diag);
            let sparse = log_det_gain_sparse(&lin, log_det, &closure).unwrap();
            assert!((neighbor - sparse).abs() < 1e-9, "v = {v}: {neighbor} vs {sparse}");
            // Eq. 11 falls by exactly ΔU^(1/N).
            let posterior = posterior_d_optimality_dense(&lin, &lambda, &closure).unwrap();
            assert!(((prior_d_opt / posterior).ln() - neighbor / n).abs() < 1e-9);
        }
    }
}
