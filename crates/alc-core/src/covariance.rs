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

use crate::cancel::Cancel;
use crate::graph::{EdgeKind, Information, Pose, PoseGraph};
use faer::sparse::linalg::cholesky::{
    self as sp_cholesky, LltRef, SymbolicCholesky, SymbolicCholeskyRaw, simplicial, supernodal,
};
use faer::sparse::{SparseColMat, Triplet};
use faer::{Conj, MatMut, Par, Side};
use faer::dyn_stack::{MemBuffer, MemStack};
use nalgebra::{DMatrix, Isometry2, Isometry3, Matrix2, Matrix3, Matrix6, SMatrix, UnitQuaternion, Vector3};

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
}

/// Dimension of the tangent space of a pose kind.
fn tangent_dim(pose: &Pose) -> usize {
    match pose {
        Pose::Planar(_) => 3,
        Pose::Spatial(_) => 6,
    }
}

/// `[v]×`, the cross-product matrix.
fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Inverse right Jacobian of SO(3) at `θ`:
/// `J_r⁻¹(θ) = I + ½[θ]× + (1/|θ|² − (1 + cos|θ|)/(2|θ| sin|θ|)) [θ]×²`.
pub fn so3_right_jacobian_inverse(theta: &Vector3<f64>) -> Matrix3<f64> {
    let a = theta.norm();
    let k = skew(theta);
    let c = if a < 1e-5 {
        // Series: 1/12 + a²/720 + …
        1.0 / 12.0 + a * a / 720.0
    } else {
        1.0 / (a * a) - (1.0 + a.cos()) / (2.0 * a * a.sin())
    };
    Matrix3::identity() + 0.5 * k + c * k * k
}

/// A linearized relative-pose residual: `∂e/∂δ_i` and `∂e/∂δ_j`.
#[derive(Clone, Debug, PartialEq)]
pub struct BetweenJacobians {
    /// `∂e/∂δ_i`.
    pub from: DMatrix<f64>,
    /// `∂e/∂δ_j`.
    pub to: DMatrix<f64>,
}

/// Jacobians of the between-factor residual `e = split(Z⁻¹ X_i⁻¹ X_j)` with
/// respect to right perturbations of `X_i` and `X_j`, at the current
/// estimate. `measurement = None` means `Z = X_i⁻¹ X_j` (zero residual).
pub fn between_jacobians(xi: &Pose, xj: &Pose, measurement: Option<&Pose>) -> BetweenJacobians {
    match (xi, xj) {
        (Pose::Planar(a), Pose::Planar(b)) => {
            let ri = a.rotation.to_rotation_matrix().into_inner();
            let rj = b.rotation.to_rotation_matrix().into_inner();
            let dt = ri.transpose() * (b.translation.vector - a.translation.vector);
            let rz = match measurement {
                Some(Pose::Planar(z)) => z.rotation.to_rotation_matrix().into_inner(),
                _ => ri.transpose() * rj,
            };
            let rzt = rz.transpose();
            // J = [[0, -1], [1, 0]]: ∂(R(φ)ᵀ v)/∂φ = -J v.
            let jdt = Matrix2::new(0.0, -1.0, 1.0, 0.0) * dt;
            let mut from = DMatrix::zeros(3, 3);
            from.view_mut((0, 0), (2, 2)).copy_from(&(-rzt));
            from.view_mut((0, 2), (2, 1)).copy_from(&(-rzt * jdt));
            from[(2, 2)] = -1.0;
            let mut to = DMatrix::zeros(3, 3);
            to.view_mut((0, 0), (2, 2)).copy_from(&(rzt * ri.transpose() * rj));
            to[(2, 2)] = 1.0;
            BetweenJacobians { from, to }
        }
        (Pose::Spatial(a), Pose::Spatial(b)) => {
            let ri = a.rotation.to_rotation_matrix().into_inner();
            let rj = b.rotation.to_rotation_matrix().into_inner();
            let dt = ri.transpose() * (b.translation.vector - a.translation.vector);
            let qz = match measurement {
                Some(Pose::Spatial(z)) => z.rotation,
                _ => a.rotation.inverse() * b.rotation,
            };
            let rzt = qz.to_rotation_matrix().into_inner().transpose();
            let re: UnitQuaternion<f64> = qz.inverse() * a.rotation.inverse() * b.rotation;
            let jinv = so3_right_jacobian_inverse(&re.scaled_axis());
            let mut from = DMatrix::zeros(6, 6);
            from.view_mut((0, 0), (3, 3)).copy_from(&(-rzt));
            from.view_mut((0, 3), (3, 3)).copy_from(&(rzt * skew(&dt)));
            from.view_mut((3, 3), (3, 3)).copy_from(&(-jinv * rj.transpose() * ri));
            let mut to = DMatrix::zeros(6, 6);
            to.view_mut((0, 0), (3, 3)).copy_from(&(rzt * ri.transpose() * rj));
            to.view_mut((3, 3), (3, 3)).copy_from(&jinv);
            BetweenJacobians { from, to }
        }
        // Validated graphs never mix kinds; answer something harmless.
        _ => BetweenJacobians { from: DMatrix::zeros(3, 3), to: DMatrix::zeros(3, 3) },
    }
}

/// Jacobian of a prior's residual `e = split(Z⁻¹ X_i)` with respect to a
/// right perturbation of `X_i`.
pub fn prior_jacobian(xi: &Pose, measurement: Option<&Pose>) -> DMatrix<f64> {
    match xi {
        Pose::Planar(a) => {
            let ri = a.rotation.to_rotation_matrix().into_inner();
            let rz = match measurement {
                Some(Pose::Planar(z)) => z.rotation.to_rotation_matrix().into_inner(),
                _ => ri,
            };
            let mut j = DMatrix::zeros(3, 3);
            j.view_mut((0, 0), (2, 2)).copy_from(&(rz.transpose() * ri));
            j[(2, 2)] = 1.0;
            j
        }
        Pose::Spatial(a) => {
            let qz = match measurement {
                Some(Pose::Spatial(z)) => z.rotation,
                _ => a.rotation,
            };
            let ri = a.rotation.to_rotation_matrix().into_inner();
            let re = qz.inverse() * a.rotation;
            let mut j = DMatrix::zeros(6, 6);
            j.view_mut((0, 0), (3, 3)).copy_from(&(qz.to_rotation_matrix().into_inner().transpose() * ri));
            j.view_mut((3, 3), (3, 3)).copy_from(&so3_right_jacobian_inverse(&re.scaled_axis()));
            j
        }
    }
}

/// The information matrix over this module's tangent coordinates: as is in
/// 2D; in 3D the g2o quaternion-vector rows and columns are halved.
pub fn tangent_information(info: &Information) -> DMatrix<f64> {
    match info {
        Information::Planar(m) => DMatrix::from_column_slice(3, 3, m.as_slice()),
        Information::Spatial(m) => {
            let mut d = DMatrix::from_column_slice(6, 6, m.as_slice());
            for k in 3..6 {
                d.row_mut(k).scale_mut(0.5);
                d.column_mut(k).scale_mut(0.5);
            }
            d
        }
    }
}

/// `J` of the relative pose `T = X_r⁻¹ X_v` with respect to `δ_r`
/// (`∂T/∂δ_v = I`): `-Ad(T⁻¹)` in `(ρ, φ)` coordinates,
/// `[[-R_Tᵀ, R_Tᵀ [t_T]×], [0, -R_Tᵀ]]` (2D: `[t]×φ` becomes `-φ J t`).
pub fn relative_jacobian(xr: &Pose, xv: &Pose) -> DMatrix<f64> {
    match (xr, xv) {
        (Pose::Planar(a), Pose::Planar(b)) => {
            let j = relative_jacobian_planar(a, b);
            DMatrix::from_column_slice(3, 3, j.as_slice())
        }
        (Pose::Spatial(a), Pose::Spatial(b)) => {
            let j = relative_jacobian_spatial(a, b);
            DMatrix::from_column_slice(6, 6, j.as_slice())
        }
        _ => DMatrix::zeros(3, 3),
    }
}

/// [`relative_jacobian`] for planar poses, as a fixed-size matrix.
pub fn relative_jacobian_planar(a: &Isometry2<f64>, b: &Isometry2<f64>) -> Matrix3<f64> {
    let t = a.inverse() * b;
    let rt = t.rotation.to_rotation_matrix().into_inner().transpose();
    let jt = Matrix2::new(0.0, -1.0, 1.0, 0.0) * t.translation.vector;
    let mut j = Matrix3::zeros();
    j.fixed_view_mut::<2, 2>(0, 0).copy_from(&(-rt));
    j.fixed_view_mut::<2, 1>(0, 2).copy_from(&(-rt * jt));
    j[(2, 2)] = -1.0;
    j
}

/// [`relative_jacobian`] for spatial poses, as a fixed-size matrix.
pub fn relative_jacobian_spatial(a: &Isometry3<f64>, b: &Isometry3<f64>) -> Matrix6<f64> {
    let t = a.inverse() * b;
    let rt = t.rotation.to_rotation_matrix().into_inner().transpose();
    let mut j = Matrix6::zeros();
    j.fixed_view_mut::<3, 3>(0, 0).copy_from(&(-rt));
    j.fixed_view_mut::<3, 3>(0, 3).copy_from(&(rt * skew(&t.translation.vector)));
    j.fixed_view_mut::<3, 3>(3, 3).copy_from(&(-rt));
    j
}

/// The symbolic analysis of a sparse Cholesky factorization (faer's AMD
/// ordering, elimination tree and column counts, simplicial or supernodal
/// as faer chooses) together with the pattern it was made for. It is a
/// function of the pattern only, so a matrix with the same pattern and other
/// values (poses moved, `λ` changed) is factored with it exactly as it
/// would be with a fresh analysis, bit for bit, without the analysis's cost
/// (≈ 2 ms of 3.4 ms at 2,000 planar poses; see `alc-sim`'s optimizer).
pub struct CholeskyAnalysis {
    col_ptr: Vec<usize>,
    row_idx: Vec<usize>,
    symbolic: SymbolicCholesky<usize>,
}

impl CholeskyAnalysis {
    /// Analyzes the pattern of `upper`, the upper triangle of a symmetric
    /// matrix.
    pub fn new(upper: &SparseColMat<usize, f64>) -> Result<Self, FactorError> {
        let symbolic = sp_cholesky::factorize_symbolic_cholesky(
            upper.symbolic(),
            Side::Upper,
            Default::default(),
            Default::default(),
        )
        .map_err(|e| FactorError::Other(format!("{e:?}")))?;
        Ok(Self { col_ptr: upper.symbolic().col_ptr().to_vec(), row_idx: upper.symbolic().row_idx().to_vec(), symbolic })
    }

    /// [`CholeskyAnalysis::new`] with a fill-reducing permutation given by
    /// the caller: `forward[new] = old` (and `inverse` its inverse).
    pub fn with_ordering(upper: &SparseColMat<usize, f64>, forward: &[usize], inverse: &[usize]) -> Result<Self, FactorError> {
        let n = upper.nrows();
        let perm = faer::perm::PermRef::new_checked(forward, inverse, n);
        let symbolic = sp_cholesky::factorize_symbolic_cholesky(
            upper.symbolic(),
            Side::Upper,
            sp_cholesky::SymmetricOrdering::Custom(perm),
            Default::default(),
        )
        .map_err(|e| FactorError::Other(format!("{e:?}")))?;
        Ok(Self { col_ptr: upper.symbolic().col_ptr().to_vec(), row_idx: upper.symbolic().row_idx().to_vec(), symbolic })
    }

    /// Whether `upper` has exactly the pattern this analysis was made for.
    pub fn fits(&self, upper: &SparseColMat<usize, f64>) -> bool {
        let s = upper.symbolic();
        s.nrows() == self.symbolic.nrows()
            && s.col_nnz().is_none()
            && s.col_ptr() == self.col_ptr.as_slice()
            && s.row_idx() == self.row_idx.as_slice()
    }

    /// Bytes it holds: the pattern, twice the permutation and at most as
    /// many row indices as the factor has values.
    pub fn bytes(&self) -> usize {
        8 * (self.col_ptr.len() + self.row_idx.len() + 2 * self.symbolic.nrows() + self.symbolic.len_val())
    }
}

/// A sparse symmetric positive definite matrix factored as `P Λ Pᵀ = L Lᵀ`
/// by faer (AMD ordering, simplicial or supernodal as faer chooses).
pub struct SparseCholesky {
    analysis: std::sync::Arc<CholeskyAnalysis>,
    values: Vec<f64>,
}

impl SparseCholesky {
    /// Factors `upper`, the upper triangle of a symmetric matrix. On a
    /// non-positive pivot, returns the index of the failing column in the
    /// original (unpermuted) numbering.
    pub fn factor(upper: &SparseColMat<usize, f64>) -> Result<Self, FactorError> {
        Self::factor_with(upper, std::sync::Arc::new(CholeskyAnalysis::new(upper)?))
    }

    /// [`SparseCholesky::factor`] with an analysis made before: the given
    /// one when `upper` has its pattern ([`CholeskyAnalysis::fits`]), else a
    /// new one. The factor is the same either way.
    pub fn factor_with(upper: &SparseColMat<usize, f64>, analysis: std::sync::Arc<CholeskyAnalysis>) -> Result<Self, FactorError> {
        let analysis = if analysis.fits(upper) { analysis } else { std::sync::Arc::new(CholeskyAnalysis::new(upper)?) };
        let symbolic = &analysis.symbolic;
        let mut values = vec![0.0; symbolic.len_val()];
        let par = Par::Seq;
        let mut mem = MemBuffer::try_new(symbolic.factorize_numeric_llt_scratch::<f64>(par, Default::default()))
            .map_err(|e| FactorError::Other(format!("{e:?}")))?;
        let result = symbolic.factorize_numeric_llt::<f64>(
            &mut values,
            upper.as_ref(),
            Side::Upper,
            Default::default(),
            par,
            MemStack::new(&mut mem),
            Default::default(),
        );
        match result {
            Ok(_) => {}
            Err(faer::linalg::solvers::LltError::NonPositivePivot { index }) => {
                let original = symbolic.perm().map(|p| p.arrays().0[index]).unwrap_or(index);
                return Err(FactorError::NotPositiveDefinite { column: original });
            }
        }
        Ok(Self { analysis, values })
    }

    /// The analysis it was factored with, to factor another matrix of the
    /// same pattern.
    pub fn analysis(&self) -> &std::sync::Arc<CholeskyAnalysis> {
        &self.analysis
    }

    /// Bytes the factor holds, an upper estimate: its values and its
    /// analysis (counted in full by each factor that shares it).
    pub fn bytes(&self) -> usize {
        8 * self.values.len() + self.analysis.bytes()
    }

    /// Solves `Λ X = B` in place for every column of `rhs`.
    pub fn solve_in_place(&self, rhs: MatMut<'_, f64>) {
        let par = Par::Seq;
        let mut mem = MemBuffer::new(self.analysis.symbolic.solve_in_place_scratch::<f64>(rhs.ncols(), par));
        LltRef::<'_, usize, f64>::new(&self.analysis.symbolic, &self.values).solve_in_place_with_conj(
            Conj::No,
            rhs,
            par,
            MemStack::new(&mut mem),
        );
    }

    /// The whole covariance `Λ⁻¹`, dense, in the original ordering.
    ///
    /// For a simplicial factor it runs the recurrence of `Lᵀ Z = L⁻¹`
    /// (`Z = (P Λ Pᵀ)⁻¹`, upper triangular right side with diagonal
    /// `1/L_jj`) from the last column to the first:
    /// `Z_ij = −(1/L_jj) Σ_{k>j} L_kj Z_ki` for `i > j` and
    /// `Z_jj = (1/L_jj − Σ_{k>j} L_kj Z_kj) / L_jj`, one contiguous axpy of
    /// a column of `Z` per non-zero of `L`: `nnz(L) · n` multiply-adds,
    /// against `4 nnz(L) · n` for solving `Λ X = I`. A supernodal factor
    /// solves `Λ X = I` (dense blocks, BLAS-3).
    pub fn inverse(&self) -> faer::Mat<f64> {
        let n = self.analysis.symbolic.nrows();
        let SymbolicCholeskyRaw::Simplicial(s) = self.analysis.symbolic.raw() else {
            let mut x = faer::Mat::<f64>::identity(n, n);
            self.solve_in_place(x.as_mut());
            return x;
        };
        let l = simplicial::SimplicialLltRef::<'_, usize, f64>::new(s, &self.values);
        let (col_ptr, row_idx, values) = (s.col_ptr(), s.row_idx(), l.values());
        // Z, column-major, kept symmetric in full.
        let mut z = vec![0.0; n * n];
        let mut acc = vec![0.0; n];
        for j in (0..n).rev() {
            let mut ljj = 1.0;
            acc[j + 1..].fill(0.0);
            for p in col_ptr[j]..col_ptr[j + 1] {
                let k = row_idx[p];
                if k == j {
                    ljj = values[p];
                } else if k > j {
                    let lkj = values[p];
                    let zk = &z[k * n + j + 1..(k + 1) * n];
                    for (a, &zi) in acc[j + 1..].iter_mut().zip(zk) {
                        *a += lkj * zi;
                    }
                }
            }
            let inv = 1.0 / ljj;
            // Column j below the diagonal, and by symmetry row j.
            let mut diag = inv;
            for p in col_ptr[j]..col_ptr[j + 1] {
                let k = row_idx[p];
                if k > j {
                    diag -= values[p] * (-inv * acc[k]);
                }
            }
            for i in j + 1..n {
                let zij = -inv * acc[i];
                z[j * n + i] = zij;
                z[i * n + j] = zij;
            }
            z[j * n + j] = diag * inv;
        }
        match self.analysis.symbolic.perm() {
            // Σ_ab = Z_{inv[a], inv[b]}.
            Some(p) => {
                let inv = p.arrays().1;
                faer::Mat::from_fn(n, n, |a, b| z[inv[b] * n + inv[a]])
            }
            None => faer::Mat::from_fn(n, n, |a, b| z[b * n + a]),
        }
    }

    /// `log det Λ = 2 Σ log L_kk`.
    pub fn log_det(&self) -> f64 {
        let mut sum = 0.0;
        match self.analysis.symbolic.raw() {
            SymbolicCholeskyRaw::Simplicial(s) => {
                let l = simplicial::SimplicialLltRef::<'_, usize, f64>::new(s, &self.values);
                let (col_ptr, row_idx) = (s.col_ptr(), s.row_idx());
                let values = l.values();
                for j in 0..s.ncols() {
                    let range = col_ptr[j]..col_ptr[j + 1];
                    for (&row, &value) in row_idx[range.clone()].iter().zip(&values[range]) {
                        if row == j {
                            sum += value.ln();
                        }
                    }
                }
            }
            SymbolicCholeskyRaw::Supernodal(s) => {
                let l = supernodal::SupernodalLltRef::<'_, usize, f64>::new(s, &self.values);
                for k in 0..s.n_supernodes() {
                    let m = l.supernode(k).val();
                    for d in 0..m.ncols() {
                        sum += m[(d, d)].ln();
                    }
                }
            }
        }
        2.0 * sum
    }
}

/// Why a factorization failed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FactorError {
    /// A pivot was not positive at this (original) column.
    NotPositiveDefinite {
        /// Column of the matrix.
        column: usize,
    },
    /// Anything else (memory).
    Other(String),
}

/// One linearized, whitened factor: its residual is `Σ_k A_k δ_k` over the
/// variable blocks it touches, and it adds `Aᵀ A` to `Λ`. `A_k = Cᵀ J_k`
/// with `Ω = C Cᵀ`.
#[derive(Clone, Debug, PartialEq)]
pub struct LinearFactor {
    /// `(variable block, A_k)` for each block the factor touches.
    pub blocks: Vec<(usize, DMatrix<f64>)>,
}

/// The linearized pose graph restricted to the robot's connected component,
/// with the gauge fixed.
pub struct Linearization {
    /// Tangent dimension, 3 or 6.
    pub dim: usize,
    /// Variable block of each keyframe; `None` for keyframes outside the
    /// robot's component and for the anchored ones (zero covariance).
    pub variable: Vec<Option<usize>>,
    /// Number of variable blocks.
    pub blocks: usize,
    /// The whitened factors, one per edge that touches a variable.
    pub factors: Vec<LinearFactor>,
    /// For each edge of the graph, its factor's index in `factors`.
    pub edge_factor: Vec<Option<usize>>,
    /// Upper triangle of `Λ = Σ Aᵀ A`.
    pub upper: SparseColMat<usize, f64>,
    /// `k`, even: `factors`, `upper` and every factorization of them are
    /// those of `2^k Λ`, so covariances solved from them are `2^-k Σ` and
    /// log-determinants are `log det Λ + n k ln 2`. 0 unless the information
    /// lies outside [`UNSCALED_INFORMATION`]. Differences of
    /// log-determinants (a hypothetical edge scaled alike,
    /// [`closure_factor`](crate::d_optimality::closure_factor)) and
    /// ratios of covariances do not depend on it.
    pub scale_exponent: i32,
}

/// `x · 2^e`. Exact whenever the result is a normal number (a power of two
/// only changes the exponent); applied in steps so that no intermediate
/// power of two overflows, whatever `e`.
pub fn ldexp(mut x: f64, mut e: i32) -> f64 {
    // 2^k for k in [-1022, 1023], straight from the exponent bits.
    let pow2 = |k: i32| f64::from_bits(((k + 1023) as u64) << 52);
    while e > 1023 {
        x *= pow2(1023);
        e -= 1023;
    }
    while e < -1022 {
        x *= pow2(-1022);
        e += 1022;
    }
    x * pow2(e)
}

/// `⌊log₂ x⌋` for a finite `x > 0`, subnormals included (an off-by-one at
/// exact powers of two would only make an equilibration a factor 2 off).
fn log2_floor(x: f64) -> i32 {
    x.log2().floor() as i32
}

/// Cholesky of a symmetric matrix `M` after equilibration by powers of two:
/// returns `(L̃, e)` with `M = D L̃ L̃ᵀ D`, `D = diag(2^e_i)`, where
/// `D⁻¹ M D⁻¹` has its diagonal in `[1, 4)`. `None` when `M` is not
/// (numerically) positive definite.
///
/// Positive definiteness does not depend on scale, and neither does this
/// test: a matrix whose entries are all around `1e-308` (some subnormal) or
/// `1e300` is judged exactly as the same matrix around 1 would be, because
/// the scaling is exact and the factorization then sees entries of order 1.
/// Without a power-of-two scaling nothing changes either: Cholesky commutes
/// with it, so `D L̃` is bit for bit the unequilibrated factor whenever that
/// one neither underflows nor overflows.
pub fn equilibrated_cholesky(m: &DMatrix<f64>) -> Option<(DMatrix<f64>, Vec<i32>)> {
    let n = m.nrows();
    let mut e = Vec::with_capacity(n);
    for i in 0..n {
        let d = m[(i, i)];
        if !(d.is_finite() && d > 0.0) {
            return None;
        }
        // 2^(2 e_i) <= d < 2^(2 e_i + 2).
        e.push(log2_floor(d).div_euclid(2));
    }
    let scaled = DMatrix::from_fn(n, n, |r, c| ldexp(m[(r, c)], -e[r] - e[c]));
    let chol = scaled.cholesky()?;
    Some((chol.l(), e))
}

/// `2^h Cᵀ` with `Ω = C Cᵀ`: whitens a residual with information `4^h Ω`
/// (`h` is half of [`Linearization::scale_exponent`]). From the
/// equilibrated factor, `C = D L̃`, so `Cᵀ = L̃ᵀ D`: column `j` of `L̃ᵀ`
/// times `2^(e_j + h)`. A column may underflow to zero when this edge's
/// information is more than ~1e300 times weaker than the graph's strongest
/// in that direction; it then constrains nothing numerically, and a
/// keyframe constrained only by it is reported singular.
pub(crate) fn whitener(omega: &DMatrix<f64>, half_exponent: i32) -> DMatrix<f64> {
    match equilibrated_cholesky(omega) {
        Some((l, e)) => {
            let mut w = l.transpose();
            for (j, &ej) in e.iter().enumerate() {
                for x in w.column_mut(j).iter_mut() {
                    *x = ldexp(*x, ej + half_exponent);
                }
            }
            w
        }
        // Validated information passes the same test; keep the factor out
        // rather than fail if it somehow does not.
        None => DMatrix::zeros(omega.nrows(), omega.ncols()),
    }
}

/// Largest diagonal information (of any edge in the robot's component, in
/// tangent coordinates) for which the system is factored as is: `2^±256`
/// (about `1e±77`). Within it, `Λ` (information times squared Jacobians up
/// to ~1e19 from lever arms of 1e9 m, summed over edges) and the
/// covariances solved from it stay far inside the double range, and results
/// are bit for bit those of an unscaled computation. Beyond it the system is
/// scaled by `2^k` so that its largest diagonal information lies in `[1, 4)`.
pub const UNSCALED_INFORMATION: std::ops::RangeInclusive<f64> = 8.636168555094445e-78..=1.157920892373162e77;

/// The even exponent `k` that brings the largest information `max_diag`
/// into `[1, 4)` when it lies outside [`UNSCALED_INFORMATION`]; else 0.
fn scale_exponent(max_diag: f64) -> i32 {
    if !(max_diag.is_finite() && max_diag > 0.0) || UNSCALED_INFORMATION.contains(&max_diag) {
        0
    } else {
        -2 * log2_floor(max_diag).div_euclid(2)
    }
}

impl Linearization {
    /// Linearizes every edge with both ends in the component of the robot
    /// (`in_component[i]`) at the current poses. The gauge is fixed by the
    /// component's priors: one with an information matrix is a factor, one
    /// without anchors its keyframe exactly; with no prior at all, the
    /// keyframe with the lowest id is anchored.
    pub fn new(graph: &PoseGraph, in_component: &[bool]) -> Result<Self, CovarianceError> {
        Self::new_reusing(graph, in_component, None)
    }

    /// [`Linearization::new`] that copies the factor of every edge `k` for
    /// which `previous` says `unchanged(k)` (the same edge between the same
    /// poses, bit for bit) from the previous linearization instead of
    /// computing it again, when it was made with the same scale and the
    /// edge's ends are the same variable blocks. The result is the same as
    /// [`Linearization::new`]'s: a factor is a function of the edge and its
    /// ends' poses only.
    pub fn new_reusing(
        graph: &PoseGraph,
        in_component: &[bool],
        previous: Option<(&Linearization, &dyn Fn(usize) -> bool)>,
    ) -> Result<Self, CovarianceError> {
        let kfs = graph.keyframes();
        let dim = tangent_dim(&kfs[graph.robot()].pose);
        let mut anchored = vec![false; kfs.len()];
        let mut has_prior = false;
        for e in graph.edges() {
            if e.kind == EdgeKind::Prior && in_component[e.from] {
                has_prior = true;
                if e.information.is_none() {
                    anchored[e.from] = true;
                }
            }
        }
        if !has_prior {
            let oldest = (0..kfs.len()).filter(|&i| in_component[i]).min_by_key(|&i| kfs[i].id);
            if let Some(i) = oldest {
                anchored[i] = true;
            }
        }
        let mut variable = vec![None; kfs.len()];
        let mut blocks = 0;
        for i in 0..kfs.len() {
            if in_component[i] && !anchored[i] {
                variable[i] = Some(blocks);
                blocks += 1;
            }
        }
        // The largest diagonal information in the component decides the
        // scale of the whole system (a common factor, so that Λ = Σ Jᵀ Ω J
        // scales with it).
        let max_diag = graph
            .edges()
            .iter()
            .filter(|e| in_component[e.from] && in_component[e.to])
            .filter_map(|e| e.information.as_ref())
            .map(|info| tangent_information(info).diagonal().iter().fold(0.0f64, |m, &x| m.max(x)))
            .fold(0.0f64, f64::max);
        let scale_exponent = scale_exponent(max_diag);
        let previous = previous.filter(|(p, _)| p.scale_exponent == scale_exponent && p.dim == dim);
        let mut factors = Vec::with_capacity(graph.edges().len());
        let mut edge_factor = vec![None; graph.edges().len()];
        for (k, e) in graph.edges().iter().enumerate() {
            if !in_component[e.from] || !in_component[e.to] {
                continue;
            }
            if let Some((p, unchanged)) = &previous
                && let Some(Some(f)) = p.edge_factor.get(k)
                && unchanged(k)
            {
                let old = &p.factors[*f];
                let ends: Vec<Option<usize>> = if e.kind == EdgeKind::Prior { vec![variable[e.from]] } else { vec![variable[e.from], variable[e.to]] };
                let same_blocks = old.blocks.iter().map(|(b, _)| *b).eq(ends.iter().filter_map(|v| *v));
                if same_blocks {
                    edge_factor[k] = Some(factors.len());
                    factors.push(old.clone());
                    continue;
                }
            }
            let Some(info) = &e.information else {
                if e.kind == EdgeKind::Prior {
                    continue;
                }
                return Err(CovarianceError::MissingInformation { edge: k });
            };
            let white = whitener(&tangent_information(info), scale_exponent / 2);
            let mut touched = Vec::with_capacity(2);
            if e.kind == EdgeKind::Prior {
                if let Some(a) = variable[e.from] {
                    touched.push((a, &white * prior_jacobian(&kfs[e.from].pose, e.measurement.as_ref())));
                }
            } else {
                let jac = between_jacobians(&kfs[e.from].pose, &kfs[e.to].pose, e.measurement.as_ref());
                if let Some(a) = variable[e.from] {
                    touched.push((a, &white * jac.from));
                }
                if let Some(b) = variable[e.to] {
                    touched.push((b, &white * jac.to));
                }
            }
            if !touched.is_empty() {
                edge_factor[k] = Some(factors.len());
                factors.push(LinearFactor { blocks: touched });
            }
        }
        let upper = assemble(dim, blocks, &factors)?;
        Ok(Self { dim, variable, blocks, factors, edge_factor, upper, scale_exponent })
    }

    /// A nested-dissection ordering of `Λ` by METIS (`METIS_NodeND`) on
    /// the graph of its variable blocks, expanded to their `dim` columns:
    /// `(forward, inverse)` with `forward[new] = old`. `None` when METIS
    /// fails or the graph is too large for its 32-bit indices.
    pub fn nested_dissection(&self) -> Option<(Vec<usize>, Vec<usize>)> {
        let n = self.blocks;
        if n == 0 || n >= i32::MAX as usize / 2 {
            return None;
        }
        let mut neighbours: Vec<Vec<i32>> = vec![Vec::new(); n];
        for f in &self.factors {
            for (x, (a, _)) in f.blocks.iter().enumerate() {
                for (b, _) in &f.blocks[x + 1..] {
                    if a != b {
                        neighbours[*a].push(*b as i32);
                        neighbours[*b].push(*a as i32);
                    }
                }
            }
        }
        let mut xadj = Vec::with_capacity(n + 1);
        let mut adjncy = Vec::new();
        xadj.push(0i32);
        for list in &mut neighbours {
            list.sort_unstable();
            list.dedup();
            adjncy.extend_from_slice(list);
            xadj.push(i32::try_from(adjncy.len()).ok()?);
        }
        drop(neighbours);
        let mut nvtxs = n as i32;
        let mut perm = vec![0i32; n];
        let mut iperm = vec![0i32; n];
        // SAFETY: METIS_NodeND reads `nvtxs`, the CSR arrays `xadj`
        // (nvtxs + 1 entries) and `adjncy` (xadj[nvtxs] entries, symmetric,
        // no self loops), with no vertex weights and default options (null
        // pointers are its documented defaults), and writes `nvtxs` entries
        // to each of `perm` and `iperm`. All are live, correctly sized and
        // not aliased for the call; METIS keeps no pointer after it returns.
        let status = unsafe {
            metis_sys::METIS_NodeND(
                &mut nvtxs,
                xadj.as_mut_ptr(),
                adjncy.as_mut_ptr(),
                std::ptr::null_mut(),
                std::ptr::null_mut(),
                perm.as_mut_ptr(),
                iperm.as_mut_ptr(),
            )
        };
        if status != metis_sys::rstatus_et_METIS_OK {
            return None;
        }
        let d = self.dim;
        let mut forward = Vec::with_capacity(n * d);
        for &old in &perm {
            let old = usize::try_from(old).ok().filter(|&o| o < n)?;
            forward.extend((0..d).map(|k| old * d + k));
        }
        let mut inverse = vec![0; n * d];
        for (new, &old) in forward.iter().enumerate() {
            inverse[old] = new;
        }
        Some((forward, inverse))
    }

    /// Bytes it holds, an estimate: the factors' blocks and `Λ`'s entries.
    pub fn bytes(&self) -> usize {
        let blocks: usize = self.factors.iter().flat_map(|f| &f.blocks).map(|(_, a)| 8 * a.len() + 48).sum();
        blocks + 16 * self.upper.compute_nnz() + 8 * self.edge_factor.len()
    }

    /// Factors `Λ`, naming the keyframe whose block is singular on failure.
    pub fn factor(&self) -> Result<SparseCholesky, CovarianceError> {
        self.factor_with(None)
    }

    /// [`Linearization::factor`] with the analysis of an earlier factor,
    /// used when `Λ` has the pattern it was made for (the same edges
    /// between the same variable blocks: only poses moved).
    pub fn factor_with(&self, analysis: Option<std::sync::Arc<CholeskyAnalysis>>) -> Result<SparseCholesky, CovarianceError> {
        self.factor_cancellable(analysis, &Cancel::new())
    }

    /// [`Linearization::factor_with`] that stops with
    /// [`CovarianceError::Cancelled`] when `cancel` is set between its
    /// steps, none of which can be interrupted: the nested-dissection
    /// ordering (METIS), the symbolic analysis, the numeric factorization.
    pub fn factor_cancellable(
        &self,
        analysis: Option<std::sync::Arc<CholeskyAnalysis>>,
        cancel: &Cancel,
    ) -> Result<SparseCholesky, CovarianceError> {
        let stopped = || if cancel.is_cancelled() { Err(CovarianceError::Cancelled) } else { Ok(()) };
        let analysis = match analysis.filter(|a| a.fits(&self.upper)) {
            Some(a) => a,
            None => {
                let ordered = if self.blocks >= NESTED_DISSECTION_FROM_BLOCKS {
                    let ordering = self.nested_dissection();
                    stopped()?;
                    ordering.and_then(|(forward, inverse)| CholeskyAnalysis::with_ordering(&self.upper, &forward, &inverse).ok())
                } else {
                    None
                };
                let a = match ordered {
                    Some(a) => a,
                    None => CholeskyAnalysis::new(&self.upper).map_err(|e| self.factor_error(e))?,
                };
                stopped()?;
                std::sync::Arc::new(a)
            }
        };
        SparseCholesky::factor_with(&self.upper, analysis).map_err(|e| self.factor_error(e))
    }

    fn factor_error(&self, e: FactorError) -> CovarianceError {
        match e {
            FactorError::NotPositiveDefinite { column } => {
                let block = column / self.dim;
                let keyframes = self
                    .variable
                    .iter()
                    .enumerate()
                    .filter(|(_, v)| **v == Some(block))
                    .map(|(i, _)| i)
                    .collect();
                CovarianceError::Singular { keyframes }
            }
            FactorError::Other(s) => CovarianceError::Factorization(s),
        }
    }

}

/// Variable blocks from which `Λ` is ordered by nested dissection
/// ([`Linearization::nested_dissection`]) instead of AMD. Measured on
/// generated warehouse explorations (`cargo bench --bench dopt_scale`,
/// ordering + analysis + numeric factorization): at 200,000 planar
/// keyframes 3.4 s and 543 MB of factor against AMD's 10.7 s and 1,325 MB;
/// at 100,000, 0.9 s and 183 MB against 1.2 s and 350 MB; at 50,000
/// METIS's own time (0.16 s) makes it slower, 0.35 s against 0.25 s.
pub const NESTED_DISSECTION_FROM_BLOCKS: usize = 65_536;

/// The linearization of a graph and its factorization, for the component
/// they were made for.
pub struct Factored {
    in_component: Vec<bool>,
    /// The linearized system.
    pub lin: Linearization,
    /// Its factor.
    pub factor: SparseCholesky,
}

/// The linearization and factorization of one graph, kept across requests
/// on it (a server keeps one per cached graph state): a second Neighbor
/// D-optimality call on the same graph, whatever its robot keyframe within
/// the same component, skips both and only solves. The result is the same
/// as computing them again: the same computation on the same poses and
/// edges. Kept only when the factor is at most `max_bytes`.
///
/// The cache must only ever be used with the graph it was made for.
pub struct FactorCache {
    max_bytes: usize,
    held: std::sync::Mutex<Option<std::sync::Arc<Factored>>>,
    seed: Option<Seed>,
}

/// What a graph made by an update of another can take from the other's
/// linearization: the factors of the base's edges whose ends did not move.
/// Weak: it never keeps the base's factorization alive once the base's
/// cache lets it go.
struct Seed {
    base: std::sync::Weak<Factored>,
    /// The base's keyframes (by index, the same in the new graph) whose
    /// pose changed.
    moved: Vec<bool>,
    /// The base's edges: the new graph's first ones.
    edges: usize,
}

impl Factored {
    /// Bytes it holds: the factor and the linearization.
    pub fn bytes(&self) -> usize {
        self.factor.bytes() + self.lin.bytes()
    }
}

impl std::fmt::Debug for FactorCache {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FactorCache").field("max_bytes", &self.max_bytes).field("held", &self.held_bytes()).finish()
    }
}

impl FactorCache {
    /// A cache that keeps factorizations of at most `max_bytes`.
    pub fn new(max_bytes: usize) -> Self {
        Self { max_bytes, held: std::sync::Mutex::new(None), seed: None }
    }

    /// A cache for a graph made from `base`'s graph by moving the keyframes
    /// `moved` (indices of the base's keyframes) and appending keyframes
    /// and edges after the base's `base_edges`: its first linearization
    /// takes the unmoved edges' factors from the one `base` holds then, if
    /// any.
    pub fn updated_from(max_bytes: usize, base: &FactorCache, moved: Vec<bool>, base_edges: usize) -> Self {
        let held = base.held.lock().unwrap_or_else(|e| e.into_inner()).as_ref().map(std::sync::Arc::downgrade);
        let seed = held.map(|base| Seed { base, moved, edges: base_edges });
        Self { max_bytes, held: std::sync::Mutex::new(None), seed }
    }

    /// Bytes of the factorization held, if any.
    pub fn held_bytes(&self) -> Option<usize> {
        self.held.lock().unwrap_or_else(|e| e.into_inner()).as_ref().map(|f| f.bytes())
    }

    /// The factorization for `in_component`: the held one when it was made
    /// for the same component, else computed (and kept when small enough;
    /// two calls that miss at once both compute, and the later one is
    /// kept). `cancel` is checked between the linearization and the
    /// factorization.
    pub fn get_or_compute(
        &self,
        graph: &PoseGraph,
        in_component: &[bool],
        cancel: &Cancel,
    ) -> Result<std::sync::Arc<Factored>, CovarianceError> {
        let held = self.held.lock().unwrap_or_else(|e| e.into_inner()).clone();
        if let Some(f) = held.filter(|f| f.in_component == in_component) {
            return Ok(f);
        }
        let base = self.seed.as_ref().and_then(|s| s.base.upgrade().map(|b| (s, b)));
        let f = match &base {
            Some((seed, b)) => {
                let edges = graph.edges();
                let unchanged = |k: usize| k < seed.edges && !seed.moved[edges[k].from] && !seed.moved[edges[k].to];
                std::sync::Arc::new(factored_reusing(graph, in_component, Some((&b.lin, &unchanged, &b.factor)), cancel)?)
            }
            None => std::sync::Arc::new(factored(graph, in_component, cancel)?),
        };
        if f.bytes() <= self.max_bytes {
            *self.held.lock().unwrap_or_else(|e| e.into_inner()) = Some(f.clone());
        }
        Ok(f)
    }
}

/// Linearizes and factors, checking `cancel` in between.
pub fn factored(graph: &PoseGraph, in_component: &[bool], cancel: &Cancel) -> Result<Factored, CovarianceError> {
    factored_reusing(graph, in_component, None, cancel)
}

/// [`factored`] with [`Linearization::new_reusing`].
/// When `previous` is given, its unchanged edges' factors are copied and,
/// when `Λ` keeps its pattern, its factor's analysis is reused.
fn factored_reusing(
    graph: &PoseGraph,
    in_component: &[bool],
    previous: Option<(&Linearization, &dyn Fn(usize) -> bool, &SparseCholesky)>,
    cancel: &Cancel,
) -> Result<Factored, CovarianceError> {
    let lin = Linearization::new_reusing(graph, in_component, previous.map(|(l, u, _)| (l, u)))?;
    if cancel.is_cancelled() {
        return Err(CovarianceError::Cancelled);
    }
    let factor = lin.factor_cancellable(previous.map(|(_, _, f)| f.analysis().clone()), cancel)?;
    Ok(Factored { in_component: in_component.to_vec(), lin, factor })
}

/// The upper triangle of `Σ Aᵀ A` over `blocks` variable blocks of size
/// `dim`, as a sparse matrix (duplicate entries are summed).
pub fn assemble(dim: usize, blocks: usize, factors: &[LinearFactor]) -> Result<SparseColMat<usize, f64>, CovarianceError> {
    let n = blocks * dim;
    let mut triplets: Vec<Triplet<usize, usize, f64>> = Vec::new();
    for f in factors {
        for (x, (a, ja)) in f.blocks.iter().enumerate() {
            for (y, (b, jb)) in f.blocks.iter().enumerate().skip(x) {
                // Keep the upper triangle: the block at (min, max). A factor
                // touching one block twice contributes both cross products
                // to that diagonal block.
                let (lo, hi, m) = if x != y && a == b {
                    (*a, *b, ja.transpose() * jb + jb.transpose() * ja)
                } else if a <= b {
                    (*a, *b, ja.transpose() * jb)
                } else {
                    (*b, *a, jb.transpose() * ja)
                };
                for r in 0..dim {
                    for c in 0..dim {
                        if lo != hi || r <= c {
                            triplets.push(Triplet::new(lo * dim + r, hi * dim + c, m[(r, c)]));
                        }
                    }
                }
            }
        }
    }
    SparseColMat::<usize, f64>::try_new_from_triplets(n, n, &triplets)
        .map_err(|e| CovarianceError::Factorization(format!("{e:?}")))
}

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
/// (super)nodes on that path are touched: on sphere2500, about a fifth of
/// `L`. The three blocks per target are then small dot products over that
/// path.
///
/// Returns `Σ_-` itself: `2^k` times [`relative_covariances_scaled`], exact
/// (and identical to it when `k = 0`); entries beyond the double range
/// become infinite, which is why the metric works on the scaled form.
pub fn relative_covariances(
    graph: &PoseGraph,
    lin: &Linearization,
    factor: &SparseCholesky,
    targets: &[usize],
) -> Vec<DMatrix<f64>> {
    let mut sigmas = relative_covariances_scaled(graph, lin, factor, targets);
    if lin.scale_exponent != 0 {
        for s in &mut sigmas {
            s.apply(|x| *x = ldexp(*x, lin.scale_exponent));
        }
    }
    sigmas
}

/// [`relative_covariances`] as solved from the scaled system: `2^-k Σ_-`
/// with `k` = [`Linearization::scale_exponent`], in range whenever the
/// system is well scaled.
pub fn relative_covariances_scaled(
    graph: &PoseGraph,
    lin: &Linearization,
    factor: &SparseCholesky,
    targets: &[usize],
) -> Vec<DMatrix<f64>> {
    relative_covariances_scaled_cancellable(graph, lin, factor, targets, &Cancel::new()).unwrap_or_default()
}

/// [`relative_covariances_scaled`], or `None` soon after `cancel` is set:
/// the token is checked before each target's solve.
pub fn relative_covariances_scaled_cancellable(
    graph: &PoseGraph,
    lin: &Linearization,
    factor: &SparseCholesky,
    targets: &[usize],
    cancel: &Cancel,
) -> Option<Vec<DMatrix<f64>>> {
    let mut solver = RelativeSolver::new(graph, lin, factor);
    targets
        .iter()
        .map(|&v| (!cancel.is_cancelled()).then(|| solver.relative_scaled(graph, lin, factor, v)))
        .collect()
}

/// `2^-k Σ_-` between the robot and one keyframe at a time, from one
/// factorization: what [`relative_covariances_scaled`] does for a list,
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
    tree: EliminationTree,
    ws: ForwardWorkspace,
    robot: bool,
    robot_dense: Vec<f64>,
    sigma_rr: DMatrix<f64>,
}

impl RelativeSolver {
    /// The solver for `factor`, the factorization of `lin` (of `graph`).
    pub fn new(graph: &PoseGraph, lin: &Linearization, factor: &SparseCholesky) -> Self {
        let d = lin.dim;
        let n = lin.blocks * d;
        let tree = factor.elimination_tree();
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
        let d = lin.dim;
        let kfs = graph.keyframes();
        let zero = DMatrix::<f64>::zeros(d, d);
        let (sigma_vv, sigma_vr) = match lin.variable[v] {
            Some(b) => {
                let columns: Vec<usize> = (0..d).map(|k| b * d + k).collect();
                let y = factor.forward_columns(&self.tree, &columns, &mut self.ws);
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

/// The elimination tree of a factor over its (super)nodes: a simplicial
/// factor's nodes are its columns.
pub struct EliminationTree {
    /// The node of each (permuted) column.
    node_of: Vec<usize>,
    /// Each node's parent; `usize::MAX` for a root.
    parent: Vec<usize>,
}

/// Reusable scratch of [`SparseCholesky::forward_columns`].
pub struct ForwardWorkspace {
    /// Position of each permuted row in the current solution, or
    /// `usize::MAX`.
    position: Vec<usize>,
    mark: Vec<bool>,
    tmp: Vec<f64>,
}

impl ForwardWorkspace {
    /// Scratch for a factor of dimension `n`.
    pub fn new(n: usize) -> Self {
        Self { position: vec![usize::MAX; n], mark: Vec::new(), tmp: Vec::new() }
    }
}

/// `Y = L⁻¹ P E` for a few unit columns `E`, kept only on the rows where it
/// can be non-zero.
pub struct SparseColumns {
    /// The permuted rows held, ascending.
    pub rows: Vec<usize>,
    /// `rows.len() × k` values, column-major.
    pub values: Vec<f64>,
    /// Number of columns `k`.
    pub ncols: usize,
}

impl SparseColumns {
    /// `Yᵀ Y`.
    pub fn gram(&self) -> DMatrix<f64> {
        let len = self.rows.len();
        let col = |a: usize| &self.values[a * len..(a + 1) * len];
        let mut g = DMatrix::zeros(self.ncols, self.ncols);
        for a in 0..self.ncols {
            for b in 0..=a {
                let dot: f64 = col(a).iter().zip(col(b)).map(|(x, y)| x * y).sum();
                g[(a, b)] = dot;
                g[(b, a)] = dot;
            }
        }
        g
    }
}

impl SparseCholesky {
    /// The elimination tree of `L` over its (super)nodes: the parent of a
    /// node is the node of the first row below its diagonal block.
    pub fn elimination_tree(&self) -> EliminationTree {
        let n = self.analysis.symbolic.nrows();
        match self.analysis.symbolic.raw() {
            SymbolicCholeskyRaw::Simplicial(s) => {
                let (col_ptr, row_idx) = (s.col_ptr(), s.row_idx());
                let parent = (0..n)
                    .map(|j| row_idx[col_ptr[j]..col_ptr[j + 1]].iter().copied().filter(|&i| i > j).min().unwrap_or(usize::MAX))
                    .collect();
                EliminationTree { node_of: (0..n).collect(), parent }
            }
            SymbolicCholeskyRaw::Supernodal(s) => {
                let mut node_of = vec![0; n];
                for k in 0..s.n_supernodes() {
                    node_of[s.supernode_begin()[k]..s.supernode_end()[k]].fill(k);
                }
                let parent = (0..s.n_supernodes())
                    .map(|k| s.supernode(k).pattern().iter().min().map_or(usize::MAX, |&i| node_of[i]))
                    .collect();
                EliminationTree { node_of, parent }
            }
        }
    }

    /// `Y = L⁻¹ P E` for the unit columns `E` of the original (unpermuted)
    /// indices `columns`, by a forward solve restricted to the ancestors of
    /// those columns in the elimination tree (the only rows where `Y` can
    /// be non-zero).
    pub fn forward_columns(&self, tree: &EliminationTree, columns: &[usize], ws: &mut ForwardWorkspace) -> SparseColumns {
        let m = columns.len();
        let permuted: Vec<usize> = match self.analysis.symbolic.perm() {
            Some(p) => columns.iter().map(|&c| p.arrays().1[c]).collect(),
            None => columns.to_vec(),
        };
        // The nodes on the paths to the root, ascending (parents come
        // after their children).
        ws.mark.resize(tree.parent.len(), false);
        let mut nodes = Vec::new();
        for &c in &permuted {
            let mut k = tree.node_of[c];
            while k != usize::MAX && !ws.mark[k] {
                ws.mark[k] = true;
                nodes.push(k);
                k = tree.parent[k];
            }
        }
        nodes.sort_unstable();
        for &k in &nodes {
            ws.mark[k] = false;
        }
        let node_range = |k: usize| match self.analysis.symbolic.raw() {
            SymbolicCholeskyRaw::Simplicial(_) => k..k + 1,
            SymbolicCholeskyRaw::Supernodal(s) => s.supernode_begin()[k]..s.supernode_end()[k],
        };
        let mut rows = Vec::new();
        for &k in &nodes {
            rows.extend(node_range(k));
        }
        let len = rows.len();
        for (i, &row) in rows.iter().enumerate() {
            ws.position[row] = i;
        }
        let mut values = vec![0.0; len * m];
        for (k, &c) in permuted.iter().enumerate() {
            values[k * len + ws.position[c]] = 1.0;
        }
        let position = &ws.position;
        let scatter_position = |row: usize| {
            let p = position[row];
            assert!(p != usize::MAX, "row {row} off the elimination-tree path");
            p
        };
        match self.analysis.symbolic.raw() {
            SymbolicCholeskyRaw::Simplicial(s) => {
                let l = simplicial::SimplicialLltRef::<'_, usize, f64>::new(s, &self.values);
                let (col_ptr, row_idx, lv) = (s.col_ptr(), s.row_idx(), l.values());
                let mut x = vec![0.0; m];
                for &j in &nodes {
                    let pj = position[j];
                    let range = col_ptr[j]..col_ptr[j + 1];
                    let ljj = range.clone().find(|&p| row_idx[p] == j).map_or(1.0, |p| lv[p]);
                    for (k, xk) in x.iter_mut().enumerate() {
                        values[k * len + pj] /= ljj;
                        *xk = values[k * len + pj];
                    }
                    if x.iter().all(|&xk| xk == 0.0) {
                        continue;
                    }
                    for p in range {
                        let i = row_idx[p];
                        if i > j {
                            let pi = scatter_position(i);
                            for (k, &xk) in x.iter().enumerate() {
                                values[k * len + pi] -= lv[p] * xk;
                            }
                        }
                    }
                }
            }
            SymbolicCholeskyRaw::Supernodal(s) => {
                let l = supernodal::SupernodalLltRef::<'_, usize, f64>::new(s, &self.values);
                for &k in &nodes {
                    let sn = l.supernode(k);
                    let size = sn.val().ncols();
                    let (top, bottom) = sn.val().split_at_row(size);
                    let offset = position[sn.start()];
                    let pattern = sn.pattern();
                    ws.tmp.resize(pattern.len() * m, 0.0);
                    {
                        let y = MatMut::from_column_major_slice_mut(&mut values, len, m);
                        let mut y_top = y.subrows_mut(offset, size);
                        faer::linalg::triangular_solve::solve_lower_triangular_in_place(top, y_top.as_mut(), Par::Seq);
                        let tmp = MatMut::from_column_major_slice_mut(&mut ws.tmp, pattern.len(), m);
                        faer::linalg::matmul::matmul(tmp, faer::Accum::Replace, bottom, y_top.as_ref(), 1.0, Par::Seq);
                    }
                    let plen = pattern.len();
                    for (idx, &i) in pattern.iter().enumerate() {
                        let pi = scatter_position(i);
                        for c in 0..m {
                            values[c * len + pi] -= ws.tmp[c * plen + idx];
                        }
                    }
                }
            }
        }
        for &row in &rows {
            ws.position[row] = usize::MAX;
        }
        SparseColumns { rows, values, ncols: m }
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

/// The noise `Σ_{r,v}(l)` of a hypothetical loop closure reached after a
/// travel of `l` metres (Eq. 4): the closure's own measurement noise plus
/// odometry drift growing linearly with `l`, diagonal over `(ρ, φ)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ClosureNoise {
    /// Translation variance of the closure itself, m² per axis.
    pub translation_variance: f64,
    /// Rotation variance of the closure itself, rad² per axis.
    pub rotation_variance: f64,
    /// Translation variance added per metre travelled, m²/m per axis.
    pub translation_variance_per_metre: f64,
    /// Rotation variance added per metre travelled, rad²/m per axis.
    pub rotation_variance_per_metre: f64,
}

impl Default for ClosureNoise {
    fn default() -> Self {
        // σ = 5 cm and ≈1.1° for the closure; odometry drifting by σ = 5 cm
        // and ≈1° per √metre.
        Self {
            translation_variance: 0.0025,
            rotation_variance: 4e-4,
            translation_variance_per_metre: 0.0025,
            rotation_variance_per_metre: 3e-4,
        }
    }
}

impl ClosureNoise {
    /// Smallest accepted variance of the loop closure itself (m² or rad²):
    /// σ = 1 nm or 1 nrad, far below any sensor. `ΔU` grows as `Σ_l`
    /// shrinks (`ΔU ≈ det Σ_- / det Σ_l`), so with this bound a `ΔU` beyond
    /// the double range needs `Σ_-` above ~1e33 per axis in 3D (1e85 in 2D):
    /// a graph whose information leaves the relative pose unconstrained, not
    /// an overconfident closure.
    pub const MIN_VARIANCE: f64 = 1e-18;

    /// Largest accepted variance and variance per metre: with travel up to
    /// [`PlannerParams::MAX_DISTANCE`](crate::PlannerParams::MAX_DISTANCE)
    /// (1e30 m), `base + per_metre · l <= 1e270 + 1e300` is finite.
    pub const MAX_VARIANCE: f64 = 1e270;

    /// The diagonal of `Σ_{r,v}(l)` for tangent dimension `dim` (3 or 6).
    pub fn diagonal(&self, dim: usize, travel: f64) -> Vec<f64> {
        let t = self.translation_variance + self.translation_variance_per_metre * travel;
        let r = self.rotation_variance + self.rotation_variance_per_metre * travel;
        let translation_axes = if dim == 3 { 2 } else { 3 };
        (0..dim).map(|k| if k < translation_axes { t } else { r }).collect()
    }

    /// [`Self::diagonal`] for `D = dim` as a fixed-size array (no
    /// allocation).
    pub fn diagonal_fixed<const D: usize>(&self, travel: f64) -> [f64; D] {
        let t = self.translation_variance + self.translation_variance_per_metre * travel;
        let r = self.rotation_variance + self.rotation_variance_per_metre * travel;
        let translation_axes = if D == 3 { 2 } else { 3 };
        std::array::from_fn(|k| if k < translation_axes { t } else { r })
    }
}

/// `log ΔU` for Neighbor D-optimality (Eqs. 5-6):
/// `ΔU = det Σ_- / det Σ_+` with `Σ_+⁻¹ = Σ_-⁻¹ + Σ_{r,v}(l)⁻¹`, so
/// `ΔU = det Σ_- · det(Σ_-⁻¹ + Σ_l⁻¹) = det(Σ_- + Σ_l) / det Σ_l`,
/// which needs no inverse of `Σ_-` (it may be singular, e.g. for an
/// anchored keyframe) and is computed from two log-determinants.
///
/// [`log_reduction_scaled`] with no scale; `0` where it has no answer
/// (non-finite input), as always.
pub fn log_reduction(sigma_minus: &DMatrix<f64>, noise: &[f64]) -> f64 {
    let l = log_reduction_scaled(sigma_minus, 0, noise);
    if l.is_nan() { 0.0 } else { l }
}

/// `log ΔU` (Eqs. 5-6) for `Σ_- = 2^e S`, given `S`, without forming
/// `Σ_-`: `ΔU = det(2^e S + Σ_l) / det Σ_l`.
///
/// Both are multiplied by the same `2^f`, chosen so that the largest entry
/// of `2^f (2^e S + Σ_l)` is about 1 (`f = 0` when everything is within
/// `2^±500`, where this is exactly the unscaled formula):
/// `log ΔU = log det(2^(e+f) S + 2^f Σ_l) − Σ_k log(2^f σ_k)`, each
/// log-determinant from a Cholesky factor (`2 Σ log L_kk`). A ratio of
/// determinants is unchanged by a common factor, and the scaling is exact.
///
/// Returns `+∞` when `ΔU` certainly exceeds the largest double: for
/// positive semidefinite `Σ_-`,
/// `ΔU ≥ 1 + λ_max(Σ_l^{-½} Σ_- Σ_l^{-½}) ≥ 1 + max|Σ_-ij| / max σ_k`, so
/// once `log₂(max|Σ_-ij| / max σ_k) > 1025` no factorization is needed.
/// NaN when `S` or the noise is not finite (the caller reports it);
/// `0` (no reduction) where the factorization fails, which for a positive
/// semidefinite `Σ_-` plus a positive definite `Σ_l` only rounding on a
/// vanishing `Σ_-` can cause.
pub fn log_reduction_scaled(s: &DMatrix<f64>, e: i32, noise: &[f64]) -> f64 {
    if s.iter().any(|x| !x.is_finite()) || noise.iter().any(|x| !(x.is_finite() && *x > 0.0)) {
        return f64::NAN;
    }
    let s_max = s.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    let noise_max = noise.iter().fold(0.0f64, |m, &x| m.max(x));
    // log₂ of the largest entry of Σ_- and of Σ_l.
    let s_log2 = if s_max > 0.0 { f64::from(e) + s_max.log2() } else { f64::NEG_INFINITY };
    let noise_log2 = noise_max.log2();
    if s_log2 - noise_log2 > 1025.0 {
        return f64::INFINITY;
    }
    let top = s_log2.max(noise_log2);
    let f = if (-500.0..=500.0).contains(&top) { 0 } else { -(top.round() as i32) };
    let mut sum = DMatrix::from_fn(s.nrows(), s.ncols(), |r, c| ldexp(s[(r, c)], e + f));
    let mut log_det_noise = 0.0;
    for (k, &sigma) in noise.iter().enumerate() {
        let scaled = ldexp(sigma, f);
        sum[(k, k)] += scaled;
        // 2^f σ_k may be subnormal when σ is tiny next to Σ_-; its log is
        // then taken unscaled.
        log_det_noise += if scaled >= f64::MIN_POSITIVE { scaled.ln() } else { sigma.ln() + f64::from(f) * std::f64::consts::LN_2 };
    }
    let log_det_sum = match sum.cholesky() {
        Some(c) => 2.0 * c.l().diagonal().iter().map(|x| x.ln()).sum::<f64>(),
        // Σ_- is PSD and Σ_l PD, so this only happens through rounding on
        // a vanishing Σ_-: no reduction.
        None => return 0.0,
    };
    (log_det_sum - log_det_noise).max(0.0)
}

/// [`log_reduction`] with a fixed-size `Σ_-`, without allocation and
/// with one logarithm instead of `2D`: the pivots of Gaussian elimination
/// on the symmetric `Σ_- + Σ_l` are the squared diagonal of its Cholesky
/// factor, so `log ΔU = log Π_k (pivot_k / σ_k)`; equal to
/// [`log_reduction`] up to rounding, and `0` where a pivot is not positive
/// (where that one's Cholesky fails).
pub fn log_reduction_fixed<const D: usize>(sigma_minus: &SMatrix<f64, D, D>, noise: &[f64; D]) -> f64 {
    let mut a = *sigma_minus;
    for (k, &s) in noise.iter().enumerate() {
        a[(k, k)] += s;
    }
    // Each factor is about 1 + σ_-kk/σ_k: no overflow or underflow.
    let mut ratio = 1.0;
    for k in 0..D {
        let pivot = a[(k, k)];
        if pivot.is_nan() || pivot <= 0.0 {
            return 0.0;
        }
        ratio *= pivot / noise[k];
        // Lower triangle of the trailing block.
        for i in k + 1..D {
            let f = a[(i, k)] / pivot;
            for j in k + 1..=i {
                a[(i, j)] -= f * a[(j, k)];
            }
        }
    }
    ratio.ln().max(0.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::graph::{GraphEdge, Keyframe};
    use nalgebra::{Translation3, Vector2};

    fn planar(id: u64, x: f64, y: f64, yaw: f64) -> Keyframe {
        Keyframe { id, pose: Pose::Planar(Isometry2::new(Vector2::new(x, y), yaw)), view_score: 1.0 }
    }

    fn spatial(id: u64, t: [f64; 3], rpy: [f64; 3]) -> Keyframe {
        let q = UnitQuaternion::from_euler_angles(rpy[0], rpy[1], rpy[2]);
        Keyframe { id, pose: Pose::Spatial(Isometry3::from_parts(Translation3::new(t[0], t[1], t[2]), q)), view_score: 1.0 }
    }

    /// The split residual of `Z⁻¹ X_i⁻¹ X_j`, for finite differences.
    fn residual(xi: &Pose, xj: &Pose, z: &Pose) -> Vec<f64> {
        match (xi, xj, z) {
            (Pose::Planar(a), Pose::Planar(b), Pose::Planar(z)) => {
                let e = z.inverse() * a.inverse() * b;
                vec![e.translation.x, e.translation.y, e.rotation.angle()]
            }
            (Pose::Spatial(a), Pose::Spatial(b), Pose::Spatial(z)) => {
                let e = z.inverse() * a.inverse() * b;
                let r = e.rotation.scaled_axis();
                vec![e.translation.x, e.translation.y, e.translation.z, r.x, r.y, r.z]
            }
            _ => unreachable!(),
        }
    }

    fn perturb(x: &Pose, delta: &[f64]) -> Pose {
        match x {
            Pose::Planar(p) => {
                let d = Isometry2::new(Vector2::new(delta[0], delta[1]), delta[2]);
                // (R Exp(φ), t + R ρ) = X · (Exp(φ), ρ).
                Pose::Planar(p * d)
            }
            Pose::Spatial(p) => {
                let d = Isometry3::from_parts(
                    Translation3::new(delta[0], delta[1], delta[2]),
                    UnitQuaternion::from_scaled_axis(Vector3::new(delta[3], delta[4], delta[5])),
                );
                Pose::Spatial(p * d)
            }
        }
    }

    fn numeric_jacobian(f: impl Fn(&[f64]) -> Vec<f64>, dim: usize) -> DMatrix<f64> {
        let h = 1e-6;
        let mut j = DMatrix::zeros(dim, dim);
        for c in 0..dim {
            let mut plus = vec![0.0; dim];
            let mut minus = vec![0.0; dim];
            plus[c] = h;
            minus[c] = -h;
            let (fp, fm) = (f(&plus), f(&minus));
            for r in 0..dim {
                j[(r, c)] = (fp[r] - fm[r]) / (2.0 * h);
            }
        }
        j
    }

    #[test]
    fn between_jacobians_match_finite_differences_in_2d_and_3d() {
        let cases = [
            (planar(0, 1.0, 2.0, 0.3).pose, planar(1, 2.5, 1.0, -1.2).pose, planar(9, 1.4, -1.3, -1.4).pose),
            (
                spatial(0, [1.0, 2.0, 0.5], [0.1, -0.2, 0.3]).pose,
                spatial(1, [2.0, 0.0, 1.0], [-0.3, 0.2, 1.1]).pose,
                spatial(9, [0.9, -2.1, 0.4], [-0.35, 0.5, 0.7]).pose,
            ),
        ];
        for (xi, xj, z) in cases {
            let dim = tangent_dim(&xi);
            let jac = between_jacobians(&xi, &xj, Some(&z));
            let ni = numeric_jacobian(|d| residual(&perturb(&xi, d), &xj, &z), dim);
            let nj = numeric_jacobian(|d| residual(&xi, &perturb(&xj, d), &z), dim);
            assert!((&jac.from - &ni).abs().max() < 1e-6, "∂e/∂δ_i\n{}\n{}", jac.from, ni);
            assert!((&jac.to - &nj).abs().max() < 1e-6, "∂e/∂δ_j\n{}\n{}", jac.to, nj);
            let jp = prior_jacobian(&xi, Some(&z));
            let np = numeric_jacobian(
                |d| {
                    let identity = match &xi {
                        Pose::Planar(_) => Pose::Planar(Isometry2::identity()),
                        Pose::Spatial(_) => Pose::Spatial(Isometry3::identity()),
                    };
                    residual(&identity, &perturb(&xi, d), &z)
                },
                dim,
            );
            assert!((&jp - &np).abs().max() < 1e-6, "prior\n{jp}\n{np}");
        }
    }

    #[test]
    fn relative_jacobian_matches_finite_differences() {
        for (xr, xv) in [
            (planar(0, 1.0, 2.0, 0.3).pose, planar(1, -2.5, 1.0, 2.2).pose),
            (spatial(0, [1.0, 2.0, 0.5], [0.1, -0.2, 0.3]).pose, spatial(1, [-2.0, 0.0, 1.0], [-0.3, 0.2, 2.1]).pose),
        ] {
            let dim = tangent_dim(&xr);
            let identity = match &xr {
                Pose::Planar(_) => Pose::Planar(Isometry2::identity()),
                Pose::Spatial(_) => Pose::Spatial(Isometry3::identity()),
            };
            // The relative pose's perturbation: split(T₀⁻¹ T(δ_r)), with
            // T = X_r⁻¹ X_v.
            let rel = |a: &Pose, b: &Pose| match (a, b) {
                (Pose::Planar(a), Pose::Planar(b)) => Pose::Planar(a.inverse() * b),
                (Pose::Spatial(a), Pose::Spatial(b)) => Pose::Spatial(a.inverse() * b),
                _ => unreachable!(),
            };
            let t0 = rel(&xr, &xv);
            let n = numeric_jacobian(|d| residual(&identity, &rel(&perturb(&xr, d), &xv), &t0), dim);
            let j = relative_jacobian(&xr, &xv);
            assert!((&j - &n).abs().max() < 1e-6, "\n{j}\n{n}");
        }
    }

    #[test]
    fn so3_right_jacobian_inverse_small_and_large_angles() {
        // At zero it is the identity; it inverts the right Jacobian
        // J_r(θ) = I - (1 - cos a)/a² [θ]× + (a - sin a)/a³ [θ]×².
        assert!((so3_right_jacobian_inverse(&Vector3::zeros()) - Matrix3::identity()).norm() < 1e-15);
        for theta in [Vector3::new(1e-7, 0.0, 2e-7), Vector3::new(0.3, -1.2, 0.8), Vector3::new(0.0, 0.0, 3.0)] {
            let a = theta.norm();
            let k = skew(&theta);
            let jr = Matrix3::identity() - (1.0 - a.cos()) / (a * a) * k + (a - a.sin()) / (a * a * a) * k * k;
            let prod = so3_right_jacobian_inverse(&theta) * jr;
            assert!((prod - Matrix3::identity()).norm() < 1e-8, "{theta}");
        }
    }

    /// A small 2D graph: a square of 4 keyframes with odometry and one loop
    /// closure, prior-free (so the oldest keyframe is anchored).
    fn square() -> PoseGraph {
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
    fn dense(lin: &Linearization) -> DMatrix<f64> {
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

    /// A linearization that copies the unchanged edges' factors from the
    /// previous one is the linearization computed afresh, bit for bit;
    /// a moved keyframe's edges are computed again.
    #[test]
    fn reused_factors_are_the_fresh_linearization() {
        let g = square();
        let first = Linearization::new(&g, &[true; 4]).unwrap();
        // Keyframe 2 moves: edges 1 (1-2) and 2 (2-3) change.
        let mut kfs = g.keyframes().to_vec();
        kfs[2] = planar(12, 2.2, 1.9, 3.0);
        let moved = PoseGraph::new(kfs, g.edges().to_vec(), 2).unwrap();
        let unchanged = |k: usize| k == 0 || k == 3;
        let reused = Linearization::new_reusing(&moved, &[true; 4], Some((&first, &unchanged))).unwrap();
        let fresh = Linearization::new(&moved, &[true; 4]).unwrap();
        assert_eq!(reused.factors, fresh.factors);
        assert_eq!(reused.edge_factor, fresh.edge_factor);
        assert_eq!(dense(&reused), dense(&fresh));
        assert_ne!(reused.factors[1], first.factors[1], "the moved keyframe's edges were computed again");
        assert_eq!(reused.factors[0], first.factors[0]);
        // Claiming every edge unchanged copies stale factors: what the
        // caller's `unchanged` says is what is reused.
        let all = |_: usize| true;
        let stale = Linearization::new_reusing(&moved, &[true; 4], Some((&first, &all))).unwrap();
        assert_eq!(stale.factors, first.factors);
    }

    /// A graph state made from a held one by moving poses (no new edge)
    /// factors with the base's analysis and gets the fresh factor; one that
    /// appends an edge needs a new analysis.
    #[test]
    fn an_update_that_only_moves_poses_reuses_the_analysis() {
        let g = square();
        let cancel = Cancel::new();
        let base = FactorCache::new(usize::MAX);
        let held = base.get_or_compute(&g, &[true; 4], &cancel).unwrap();
        let mut kfs = g.keyframes().to_vec();
        kfs[2] = planar(12, 2.2, 1.9, 3.0);
        let moved = PoseGraph::new(kfs.clone(), g.edges().to_vec(), 2).unwrap();
        let mut which = vec![false; 4];
        which[2] = true;
        let update = FactorCache::updated_from(usize::MAX, &base, which.clone(), 4);
        let got = update.get_or_compute(&moved, &[true; 4], &cancel).unwrap();
        assert!(std::sync::Arc::ptr_eq(got.factor.analysis(), held.factor.analysis()));
        let fresh = factored(&moved, &[true; 4], &cancel).unwrap();
        assert_eq!(got.factor.values, fresh.factor.values);
        // A second loop closure 11-13 changes the pattern.
        let mut edges = g.edges().to_vec();
        let mut e = edges[3].clone();
        (e.from, e.to) = (1, 3);
        edges.push(e);
        let closed = PoseGraph::new(kfs, edges, 2).unwrap();
        let update = FactorCache::updated_from(usize::MAX, &base, which, 4);
        let got = update.get_or_compute(&closed, &[true; 4], &cancel).unwrap();
        assert!(!std::sync::Arc::ptr_eq(got.factor.analysis(), held.factor.analysis()));
        assert_eq!(got.factor.values, factored(&closed, &[true; 4], &cancel).unwrap().factor.values);
    }

    /// A factor made with the analysis of another matrix of the same
    /// pattern is the factor made afresh, bit for bit; an analysis of
    /// another pattern is not used (a new one is made).
    #[test]
    fn an_analysis_is_reused_only_for_its_own_pattern() {
        let g = square();
        let first = Linearization::new(&g, &[true; 4]).unwrap().factor().unwrap();
        let mut kfs = g.keyframes().to_vec();
        kfs[2] = planar(12, 2.2, 1.9, 3.0);
        let moved = Linearization::new(&PoseGraph::new(kfs, g.edges().to_vec(), 2).unwrap(), &[true; 4]).unwrap();
        let reused = moved.factor_with(Some(first.analysis().clone())).unwrap();
        let fresh = moved.factor().unwrap();
        assert!(std::sync::Arc::ptr_eq(reused.analysis(), first.analysis()));
        assert!(!std::sync::Arc::ptr_eq(fresh.analysis(), first.analysis()));
        assert_eq!(reused.values, fresh.values);
        assert_ne!(reused.values, first.values, "the values did change");
        // Without edge 1 (11-12) the pattern loses a block off the diagonal.
        let edges = [0, 2, 3].map(|k| g.edges()[k].clone()).to_vec();
        let open = PoseGraph::new(g.keyframes().to_vec(), edges, 2).unwrap();
        let open = Linearization::new(&open, &[true; 4]).unwrap();
        assert!(!first.analysis().fits(&open.upper));
        let other = open.factor_with(Some(first.analysis().clone())).unwrap();
        assert!(!std::sync::Arc::ptr_eq(other.analysis(), first.analysis()));
        assert_eq!(other.values, open.factor().unwrap().values);
    }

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
    fn a_factor_touching_one_block_twice_assembles_both_cross_terms() {
        // Residual A δ − A δ = 0 on one block: Λ must be 0, not 4I.
        let a = DMatrix::identity(3, 3) * 2.0;
        let f = LinearFactor { blocks: vec![(0, a.clone()), (0, -a)] };
        let m = assemble(3, 1, &[f]).unwrap();
        let total: f64 = (0..3).map(|c| m.val_of_col(c).iter().map(|v| v.abs()).sum::<f64>()).sum();
        assert_eq!(total, 0.0);
    }

    #[test]
    fn spatial_information_is_mapped_to_rotation_vectors() {
        let m = Matrix6::from_diagonal(&nalgebra::Vector6::new(1.0, 2.0, 3.0, 400.0, 400.0, 100.0));
        let t = tangent_information(&Information::Spatial(Box::new(m)));
        assert_eq!(t.diagonal().as_slice(), [1.0, 2.0, 3.0, 100.0, 100.0, 25.0]);
    }

    #[test]
    fn eq5_eq6_reduction_by_hand() {
        // Σ_- = diag(4, 1, 0.25), Σ_l = diag(1, 1, 0.25):
        // ΔU = det(Σ_- + Σ_l) / det Σ_l = (5 · 2 · 0.5) / (1 · 1 · 0.25) = 20.
        // Cross-check with Eq. 5: Σ_+ = (Σ_-⁻¹ + Σ_l⁻¹)⁻¹ = diag(0.8, 0.5, 0.125),
        // det Σ_- / det Σ_+ = 1 / 0.05 = 20.
        let s = DMatrix::from_diagonal(&nalgebra::DVector::from_vec(vec![4.0, 1.0, 0.25]));
        let lr = log_reduction(&s, &[1.0, 1.0, 0.25]);
        assert!((lr.exp() - 20.0).abs() < 1e-12);
        // A vanishing Σ_- removes nothing.
        assert_eq!(log_reduction(&DMatrix::zeros(3, 3), &[1.0, 1.0, 1.0]), 0.0);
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
    fn ldexp_is_exact_and_never_overflows_an_intermediate() {
        assert_eq!(ldexp(3.0, 4), 48.0);
        assert_eq!(ldexp(3.0, -2), 0.75);
        // 2^-1074 (the smallest subnormal) times 2^2000 = 2^926, in steps.
        assert_eq!(ldexp(f64::from_bits(1), 2000), 2f64.powi(926));
        assert_eq!(ldexp(2f64.powi(1000), -1500), 2f64.powi(-500));
        assert_eq!(ldexp(1.0, 1024), f64::INFINITY);
        assert_eq!(ldexp(1.0, -1075), 0.0);
    }

    #[test]
    fn equilibrated_cholesky_by_hand_at_any_scale() {
        // M = [[4, 2], [2, 5]] = L Lᵀ with L = [[2, 0], [1, 2]]. The diagonal
        // 4 and 5 lies in [4, 16): e = (1, 1), D = diag(2, 2), L̃ = L / 2.
        let m = DMatrix::from_row_slice(2, 2, &[4.0, 2.0, 2.0, 5.0]);
        let (l, e) = equilibrated_cholesky(&m).unwrap();
        assert_eq!(e, [1, 1]);
        assert_eq!(l, DMatrix::from_row_slice(2, 2, &[1.0, 0.0, 0.5, 1.0]));
        // The same matrix times 2^-1060 (every entry subnormal) and times
        // 2^1020 (5 · 2^1020 ≈ 5.6e307, a third of f64::MAX): the same L̃,
        // exponents shifted by -530 and +510.
        for (k, shift) in [(-1060, -530), (1020, 510)] {
            let scaled = m.map(|x| ldexp(x, k));
            let (ls, es) = equilibrated_cholesky(&scaled).unwrap();
            assert_eq!(ls, l);
            assert_eq!(es, [1 + shift, 1 + shift]);
        }
        // Rows of different magnitude: [[1e300, 2], [2, 1e-300]] has
        // determinant 1 - 4 < 0; with 0.5 off the diagonal, 1 - 0.25 > 0.
        assert!(equilibrated_cholesky(&DMatrix::from_row_slice(2, 2, &[1e300, 2.0, 2.0, 1e-300])).is_none());
        assert!(equilibrated_cholesky(&DMatrix::from_row_slice(2, 2, &[1e300, 0.5, 0.5, 1e-300])).is_some());
        // Indefinite stays rejected at every scale.
        let bad = DMatrix::from_row_slice(2, 2, &[1.0, 2.0, 2.0, 1.0]);
        for k in [-1070, 0, 1000] {
            assert!(equilibrated_cholesky(&bad.map(|x| ldexp(x, k))).is_none());
        }
    }

    #[test]
    fn scale_exponent_is_even_and_only_outside_the_band() {
        assert_eq!(scale_exponent(1e-3), 0);
        assert_eq!(scale_exponent(1e70), 0);
        // 1e-300 ≈ 2^-996.6: ⌊−996.6⌋ = −997, halved down to −499, k = 998,
        // and 1e-300 · 2^998 ≈ 2.67 in [1, 4).
        assert_eq!(scale_exponent(1e-300), 998);
        let k = scale_exponent(1e300);
        assert_eq!(k % 2, 0);
        assert!((1.0..4.0).contains(&ldexp(1e300, k)));
    }

    #[test]
    fn eq6_scaled_by_hand() {
        // Eq. 6 as eq5_eq6_reduction_by_hand, Σ_- = diag(4, 1, 0.25),
        // Σ_l = diag(1, 1, 0.25): ΔU = 20. Given as S = 2^-1000 Σ_- with
        // e = 1000, and with both Σ_- and Σ_l times 2^600 (the ratio of
        // determinants is unchanged; this takes the f ≠ 0 branch).
        let s = DMatrix::from_diagonal(&nalgebra::DVector::from_vec(vec![4.0, 1.0, 0.25]));
        let tiny = s.map(|x| ldexp(x, -1000));
        assert!((log_reduction_scaled(&tiny, 1000, &[1.0, 1.0, 0.25]) - 20f64.ln()).abs() < 1e-14);
        let big = s.map(|x| ldexp(x, -600));
        let noise = [1.0, 1.0, 0.25].map(|x| ldexp(x, 600));
        assert!((log_reduction_scaled(&big, 1200, &noise) - 20f64.ln()).abs() < 1e-12);
        // Σ_- = 2^300 I, Σ_l = I: ΔU = (1 + 2^300)³, log ΔU = 900 ln 2 to
        // double precision (2^-300 is lost next to 1), a double (< 709.78)
        // although Σ_- need not be formed.
        let i3 = DMatrix::<f64>::identity(3, 3);
        let l = log_reduction_scaled(&i3, 300, &[1.0; 3]);
        assert!((l - 900.0 * std::f64::consts::LN_2).abs() < 1e-12, "{l}");
        // Σ_- = 2^-1100 I: ΔU = (1 + 2^-1100)³ = 1 in doubles.
        assert_eq!(log_reduction_scaled(&i3, -1100, &[1.0; 3]), 0.0);
        // Σ_- = 2^1100 I next to Σ_l = I: ΔU ≥ 1 + 2^1100 > f64::MAX.
        assert_eq!(log_reduction_scaled(&i3, 1100, &[1.0; 3]), f64::INFINITY);
        // Non-finite input has no answer.
        assert!(log_reduction_scaled(&i3.map(|_| f64::INFINITY), 0, &[1.0; 3]).is_nan());
        // With no scale it is the unscaled formula, bit for bit.
        let noise = ClosureNoise::default().diagonal(3, 2.5);
        assert_eq!(log_reduction_scaled(&s, 0, &noise).to_bits(), log_reduction(&s, &noise).to_bits());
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
        let scaled = relative_covariances_scaled(&scaled_graph, &lin_s, &lin_s.factor().unwrap(), &targets);
        for (a, b) in reference.iter().zip(&scaled) {
            assert_eq!(&a.map(|x| ldexp(x, 1000 - k)), b);
        }
    }

    #[test]
    fn closure_noise_grows_linearly() {
        // 0.25 + 0.5 · 2 = 1.25 m²; 0.125 + 0.0625 · 2 = 0.25 rad².
        let n = ClosureNoise { translation_variance: 0.25, rotation_variance: 0.125, translation_variance_per_metre: 0.5, rotation_variance_per_metre: 0.0625 };
        assert_eq!(n.diagonal(3, 2.0), [1.25, 1.25, 0.25]);
        assert_eq!(n.diagonal(6, 0.0), [0.25, 0.25, 0.25, 0.125, 0.125, 0.125]);
    }

    #[test]
    fn missing_information_is_reported() {
        let kfs = vec![planar(1, 0.0, 0.0, 0.0), planar(2, 1.0, 0.0, 0.0)];
        let g = PoseGraph::new(kfs, vec![GraphEdge::new(0, 1, EdgeKind::Odometry)], 1).unwrap();
        assert_eq!(Linearization::new(&g, &[true, true]).err(), Some(CovarianceError::MissingInformation { edge: 0 }));
    }
}
