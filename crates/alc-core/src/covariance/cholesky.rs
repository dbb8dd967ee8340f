//! The sparse Cholesky factorization of `Λ` (faer) and its symbolic
//! analysis, kept apart so that a matrix of the same pattern is factored
//! again without it; solves, the dense inverse and the log-determinant.

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::sparse::SparseColMat;
use faer::sparse::linalg::cholesky::{
    self as sp_cholesky, LltRef, SymbolicCholesky, SymbolicCholeskyRaw, simplicial, supernodal,
};
use faer::{Conj, MatMut, Par, Side};

/// The symbolic analysis of a sparse Cholesky factorization (faer's AMD
/// ordering, elimination tree and column counts, simplicial or supernodal
/// as faer chooses) together with the pattern it was made for. It is a
/// function of the pattern only, so a matrix with the same pattern and other
/// values (poses moved, `λ` changed) is factored with it exactly as it
/// would be with a fresh analysis, bit for bit, without the analysis's cost
/// (a large part of a factorization's: the pose-graph optimizer of
/// `alc-optimize` re-factors with one analysis at every iteration).
pub struct CholeskyAnalysis {
    col_ptr: Vec<usize>,
    row_idx: Vec<usize>,
    pub(super) symbolic: SymbolicCholesky<usize>,
}

impl std::fmt::Debug for CholeskyAnalysis {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CholeskyAnalysis").field("nrows", &self.symbolic.nrows()).field("factor_values", &self.symbolic.len_val()).finish_non_exhaustive()
    }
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

    /// Bytes a numeric factorization with it allocates: the factor's values
    /// and faer's scratch.
    pub fn numeric_bytes(&self) -> u64 {
        let scratch = self.symbolic.factorize_numeric_llt_scratch::<f64>(Par::Seq, Default::default());
        8 * self.symbolic.len_val() as u64 + scratch.size_bytes() as u64
    }

    /// What a numeric factorization with it costs, counted from the
    /// factor's pattern ([`FactorCost`]).
    pub fn cost(&self) -> FactorCost {
        match self.symbolic.raw() {
            SymbolicCholeskyRaw::Simplicial(s) => FactorCost {
                values: s.len_val(),
                flops: s.col_ptr().windows(2).map(|w| ((w[1] - w[0]) as f64).powi(2)).sum(),
                supernodes: s.ncols(),
                supernodal: false,
            },
            SymbolicCholeskyRaw::Supernodal(s) => FactorCost {
                values: s.len_val(),
                flops: (0..s.n_supernodes())
                    .map(|k| {
                        let w = (s.supernode_end()[k] - s.supernode_begin()[k]) as f64;
                        let r = s.supernode(k).pattern().len() as f64;
                        w * w * w / 3.0 + w * w * r + w * r * r
                    })
                    .sum(),
                supernodes: s.n_supernodes(),
                supernodal: true,
            },
        }
    }

    /// Bytes it holds: the pattern, twice the permutation and at most as
    /// many row indices as the factor has values.
    pub fn bytes(&self) -> usize {
        8 * (self.col_ptr.len() + self.row_idx.len() + 2 * self.symbolic.nrows() + self.symbolic.len_val())
    }
}

/// The size of a numeric factorization, from its symbolic analysis: what
/// its time is predicted from ([`pace`](super::pace)).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FactorCost {
    /// Values of the factor `L`.
    pub values: usize,
    /// Floating-point multiply-adds: for a simplicial factor `Σ_j c_j²`
    /// over its columns' counts `c_j` (the diagonal included); for a
    /// supernodal one `Σ_s (w³/3 + w² r + w r²)` over its supernodes of
    /// `w` columns and `r` rows below their diagonal block (the dense
    /// Cholesky of the diagonal block, the triangular solve below it, the
    /// update it sends to its ancestors).
    pub flops: f64,
    /// Supernodes (columns, for a simplicial factor).
    pub supernodes: usize,
    /// Whether faer factors it by supernodes (dense kernels) rather than
    /// column by column.
    pub supernodal: bool,
}

/// A sparse symmetric positive definite matrix factored as `P Λ Pᵀ = L Lᵀ`
/// by faer (AMD ordering, simplicial or supernodal as faer chooses).
pub struct SparseCholesky {
    pub(super) analysis: std::sync::Arc<CholeskyAnalysis>,
    pub(super) values: Vec<f64>,
}

impl std::fmt::Debug for SparseCholesky {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SparseCholesky").field("analysis", &self.analysis).field("bytes", &self.bytes()).finish_non_exhaustive()
    }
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
        Self::factor_reserving(upper, analysis, &|_| Ok(()))
    }

    /// [`SparseCholesky::factor_with`] that first asks `reserve` for the
    /// bytes the numeric factorization allocates (its values and scratch,
    /// [`CholeskyAnalysis::numeric_bytes`]): [`FactorError::Refused`] when
    /// it refuses.
    pub fn factor_reserving(
        upper: &SparseColMat<usize, f64>,
        analysis: std::sync::Arc<CholeskyAnalysis>,
        reserve: &dyn Fn(u64) -> Result<(), String>,
    ) -> Result<Self, FactorError> {
        let analysis = if analysis.fits(upper) { analysis } else { std::sync::Arc::new(CholeskyAnalysis::new(upper)?) };
        reserve(analysis.numeric_bytes()).map_err(FactorError::Refused)?;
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
    /// The caller's memory budget refused the factor's memory.
    Refused(String),
    /// Anything else (memory).
    Other(String),
}
