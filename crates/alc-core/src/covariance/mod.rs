//! Covariance recovery from the pose graph (Sec. IV-A): the graph is
//! linearized at the client's current estimate, its information matrix
//! `Λ = Σ Jᵀ Ω J` is factored by a sparse Cholesky with a fill-reducing
//! (AMD) ordering from `faer`, and exactly the marginal blocks the metric
//! needs are recovered: `Σ_rr`, `Σ_vv` and `Σ_rv` for the robot `r` and each
//! candidate `v`, and from them the covariance `Σ_-` of the relative pose
//! `p_r⁻¹ p_v`.
//!
//! Tangent coordinates are `(ρ, φ)`: translation first, then rotation
//! (`φ = θ` in 2D, a rotation vector in 3D), with right perturbations
//! `X ⊕ (ρ, φ) = (R Exp(φ), t + R ρ)`, to first order the same as
//! `X · Exp(ρ, φ)`.
//!
//! Residuals follow g2o: `e = (t_E, Log R_E)` of `E = Z⁻¹ X_i⁻¹ X_j`, whose
//! translation and rotation parts are taken separately. g2o writes the 3D
//! rotation error as the quaternion's vector part, half the rotation vector,
//! so its information is mapped onto `Log R_E` by `Ω = S Ω_g2o S`,
//! `S = diag(1, 1, 1, ½, ½, ½)`.
//!
//! **Scale.** Information matrices may hold any positive definite values,
//! from subnormal to near the largest double, and `ΔU` (Eqs. 5-6) depends on
//! their scale. Every rescaling here is by a power of two, which is exact in
//! floating point, so it changes no digit of any result that was
//! representable without it:
//!
//! * each edge's information is factored equilibrated (unit diagonal up to a
//!   power of two, [`equilibrated_cholesky`]), so its Cholesky neither
//!   underflows nor overflows;
//! * when the graph's largest information is far from 1 (outside
//!   [`UNSCALED_INFORMATION`]), the whole system is multiplied by `2^k`
//!   before `Λ` is formed ([`Linearization::scale_exponent`]), and the
//!   covariances solved from it are `2^-k Σ`;
//! * `log ΔU` takes that `2^k` back in log space
//!   ([`log_reduction_scaled`]), so `Σ_-` itself never has to be
//!   representable, only `ΔU`.
//!
//! **Layout.** Everything public is re-exported here; the files hold one
//! step each: `lie` (the Jacobians above), `scale` (the powers of two),
//! `linearize` (the factors and `Λ`), `metis` (the nested-dissection
//! ordering of large systems), `cholesky` (the sparse factorization and its
//! reusable analysis), `forward` (forward solves along the elimination
//! tree), `marginals` (`Σ_-` from those solves), `reduction` (`ΔU`),
//! `cache` (a graph's factorization kept across requests) and
//! `incremental` (a kept factorization extended by appended keyframes and
//! edges).

mod cache;
mod cholesky;
mod factored;
mod forward;
pub mod incremental;
#[cfg(test)]
mod incremental_tests;
mod lie;
mod linearize;
mod marginals;
mod metis;
pub mod pace;
pub mod pace_calibration;
mod reduction;
mod scale;
#[cfg(test)]
mod test_support;

pub use cache::{FactorCache, Factorization};
pub use factored::{Factored, factored};
pub use incremental::{Extended, ExtendedSolver, Refactor};
pub use cholesky::{CholeskyAnalysis, FactorCost, FactorError, SparseCholesky};
pub use forward::{EliminationTree, ForwardWorkspace, SparseColumns};
pub use lie::{
    BetweenJacobians, between_jacobians, prior_jacobian, relative_jacobian, relative_jacobian_planar,
    relative_jacobian_spatial, so3_right_jacobian_inverse, tangent_information,
};
pub use linearize::{LinearFactor, Linearization, assemble};
pub(crate) use linearize::whitened_blocks;
pub use marginals::{
    MarginalOptions, RelativeSolver, relative_covariances, relative_covariances_with, relative_from_blocks,
    relative_from_blocks_fixed,
};
pub use metis::NESTED_DISSECTION_FROM_BLOCKS;
pub use reduction::{ClosureNoise, log_reduction, log_reduction_fixed, log_reduction_scaled};
pub use scale::{UNSCALED_INFORMATION, equilibrated_cholesky, ldexp};

/// Why covariances could not be recovered.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CovarianceError {
    /// An edge inside the robot's connected component has no information
    /// matrix.
    #[error("edge {edge} carries no information matrix, which the covariance metric needs")]
    MissingInformation {
        /// Index of the edge.
        edge: usize,
    },
    /// The information matrix is not positive definite: these keyframes are
    /// not constrained (numerically).
    #[error("the information matrix is singular at keyframes {keyframes:?}")]
    Singular {
        /// Indices of the keyframes whose block failed to factor.
        keyframes: Vec<usize>,
    },
    /// The sparse factorization failed for a reason other than the values
    /// (memory).
    #[error("sparse factorization failed: {0}")]
    Factorization(String),
    /// `ΔU` between the robot and a keyframe is beyond the double range
    /// (`Σ_-` not finite, or `ΔU(0) > f64::MAX`): the graph constrains
    /// their relative pose negligibly next to the loop closure's noise.
    #[error("ΔU between keyframes {keyframes:?} is beyond the double range")]
    Unrepresentable {
        /// The robot and the keyframe (the robot alone for itself).
        keyframes: Vec<usize>,
    },
    /// The cancel token was set between two steps of the recovery.
    #[error("cancelled")]
    Cancelled,
    /// A step of the factorization that cannot be interrupted was not
    /// started: the process's [`pace::Pace`] predicted it would end after
    /// the caller's deadline ([`crate::Cancel::time_left`]).
    #[error("{} of Λ ({variables} variables) would take about {predicted:?}, more than the {left:?} left before the deadline", step.name())]
    WouldOverrun {
        /// The step not started.
        step: pace::Step,
        /// Its predicted time.
        predicted: std::time::Duration,
        /// The time left when it was predicted.
        left: std::time::Duration,
        /// Columns of `Λ`.
        variables: usize,
    },
    /// The caller's memory budget ([`crate::Cancel::reserve`]) refused the
    /// factor's memory, known once its symbolic analysis is done.
    #[error("the sparse factor's working memory was refused: {0}")]
    OutOfMemory(String),
}
