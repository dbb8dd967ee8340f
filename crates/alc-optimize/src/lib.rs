//! Pose-graph optimization on SE(2) ([`se2`]) and SE(3) ([`se3`]):
//! Levenberg–Marquardt over the same sparse Cholesky (`faer`, AMD
//! ordering) the service uses for covariance recovery ([`SparseCholesky`]),
//! with the symbolic analysis made once per solve and reused by every later
//! factorization ([`CholeskyAnalysis`]).
//!
//! It is a crate of its own on top of the core's Jacobians and
//! factorization ([`alc_core::covariance`]), so that both the simulator
//! (`alc-sim`) and the command line (`alc optimize`, `--optimize`) run the
//! same code without the command line depending on the simulator, and the
//! planning core holds only what planning uses.
//!
//! # Conventions (both groups)
//!
//! * **Constraint.** A [`Constraint`] says `Z ≈ X_i⁻¹ X_j` with `i = from`,
//!   `j = to`: `Z` is the pose of `j` seen from `i`.
//! * **Error** (g2o; Grisetti, Kümmerle, Stachniss, Burgard, "A Tutorial on
//!   Graph-Based SLAM", IEEE ITS Magazine 2010): `e_ij = split(Z⁻¹ X_i⁻¹ X_j)`,
//!   the translation and the rotation of the error pose taken separately,
//!   translation first: `(x, y, θ)` in 2D, `(x, y, z, Log R)` in 3D (the
//!   rotation vector). g2o's `EDGE_SE3:QUAT` writes the rotation error as the
//!   quaternion's vector part, half the rotation vector to first order; its
//!   information is mapped onto `Log R` by
//!   [`tangent_information`](alc_core::covariance::tangent_information).
//! * **Objective.** `χ² = Σ e_ijᵀ Ω_ij e_ij` ([`chi2`]), with no factor ½.
//! * **Update** (a right, body-frame perturbation, the convention of
//!   [`alc_core::covariance`]): `X ⊕ (ρ, φ) = (R Exp(φ), t + R ρ)`.
//!   The Jacobians are [`between_jacobians`](alc_core::covariance::between_jacobians),
//!   the service's, tested against finite differences in [`se2`] and [`se3`].
//! * **Gauge.** `poses[fixed]` is not a variable; every other pose must be
//!   connected to it through constraints, or the optimizer refuses
//!   ([`OptimizeError::Disconnected`]).
//!
//! # Algorithm
//!
//! Each iteration linearizes every constraint at the current estimate,
//! `e(δ) ≈ e + A δ`, and accumulates the normal equations
//! `H = Σ Aᵀ Ω A`, `b = Σ Aᵀ Ω e` (Grisetti et al.) into the upper
//! triangle of a sparse matrix whose pattern is built once per call. The
//! damped system `(H + λ D) Δ = −b` with Marquardt's scaling
//! `D = diag(H)` (Marquardt 1963) is factored by [`SparseCholesky`] and
//! the step `X ← X ⊕ Δ` is accepted when `χ²` decreases. `λ` follows
//! Nielsen's rule (Madsen, Nielsen, Tingleff, "Methods for Non-Linear Least
//! Squares Problems", 2004, Sec. 3.2): with the gain ratio
//! `ρ = (χ²(X) − χ²(X ⊕ Δ)) / (Δᵀ (λ D Δ − b))` (actual over predicted
//! decrease of the quadratic model `χ² + 2 bᵀ Δ + Δᵀ H Δ`), an accepted step
//! sets `λ ← λ · max(⅓, 1 − (2ρ − 1)³)`, `ν ← 2`; a rejected one
//! `λ ← λ ν`, `ν ← 2ν`. It stops when an accepted step decreases `χ²` by less
//! than `tolerance` relative, when `χ² = 0`, when the step becomes
//! negligible (`‖Δ‖∞ < 1e-12`), when a rejected first trial step had a
//! predicted decrease below `tolerance · χ²` (χ² at its rounding floor), or
//! when no damping up to `λ = 1e16` finds a decrease (a minimum to machine
//! precision) — all reported as converged — or after `max_iterations`
//! linearizations.
//!
//! [`alc_core::covariance::assemble`] is not used: it rebuilds `H` from
//! triplets (a sort) and whitens each factor by a Cholesky of `Ω` on every
//! call, while LM re-factors `H + λ D` for each trial `λ`; here the pattern is
//! fixed and values are written in place.

pub mod se2;
pub mod se3;

use alc_core::Cancel;
use alc_core::covariance::{CholeskyAnalysis, FactorError, SparseCholesky};
use faer::Mat;
use faer::sparse::{SparseColMat, SymbolicSparseColMat};
use nalgebra::{SMatrix, SVector};

/// A pose group the optimizer works on, with tangent dimension `D`.
pub trait PoseGroup<const D: usize>: Clone + std::fmt::Debug {
    /// `e = split(Z⁻¹ X_i⁻¹ X_j)`, translation first.
    fn residual(from: &Self, to: &Self, measurement: &Self) -> SVector<f64, D>;
    /// `(∂e/∂δ_i, ∂e/∂δ_j)` for right perturbations ([`PoseGroup::retract`]).
    fn jacobians(from: &Self, to: &Self, measurement: &Self) -> (SMatrix<f64, D, D>, SMatrix<f64, D, D>);
    /// `X ⊕ δ = (R Exp(φ), t + R ρ)` for `δ = (ρ, φ)`.
    fn retract(&self, delta: &SVector<f64, D>) -> Self;
    /// Whether every component is finite.
    fn is_finite(&self) -> bool;
}

/// A relative-pose constraint: `measurement` ≈ `poses[from]⁻¹ · poses[to]`.
#[derive(Clone, Debug)]
pub struct Constraint<P, const D: usize> {
    /// Index of the pose the measurement is expressed in (`i`).
    pub from: usize,
    /// Index of the observed pose (`j`).
    pub to: usize,
    /// `Z`: the pose of `to` in the frame of `from`.
    pub measurement: P,
    /// `Ω`, over the error's coordinates (translation, then rotation; see
    /// the module docs). Positive (semi-)definite; only its symmetric part
    /// is used.
    pub information: SMatrix<f64, D, D>,
}

/// Stopping rules and damping of the optimizer.
#[derive(Clone, Debug)]
pub struct OptimizeOptions {
    /// Maximum number of linearizations (outer iterations). Default 30.
    pub max_iterations: usize,
    /// Stop when an accepted step decreases `χ²` by less than this fraction
    /// of `χ²`. Default `1e-9`.
    pub tolerance: f64,
    /// Initial Marquardt damping `λ` (relative: `H + λ diag(H)`). Default
    /// `1e-8`: Gauss–Newton until a step fails to decrease `χ²`. Pose graphs
    /// have soft modes (a long chain swinging about its base) whose
    /// curvature is far below `diag(H)`, so a larger start damps exactly the
    /// corrections a loop closure needs: on the 2,000-pose timing graph of
    /// [`se2`], `1e-4` took 9 iterations where `1e-8` takes 3. Zero or
    /// negative: plain Gauss–Newton, with damping `1e-6` introduced on the
    /// first failure.
    pub initial_lambda: f64,
}

impl Default for OptimizeOptions {
    fn default() -> Self {
        Self { max_iterations: 30, tolerance: 1e-9, initial_lambda: 1e-8 }
    }
}

/// What the optimizer did.
#[derive(Clone, Debug, PartialEq)]
pub struct OptimizeReport {
    /// Number of linearizations (outer iterations) performed.
    pub iterations: usize,
    /// `χ²` of the initial guess.
    pub initial_chi2: f64,
    /// `χ²` of the returned poses.
    pub final_chi2: f64,
    /// Whether a stopping rule other than `max_iterations` was met.
    pub converged: bool,
}

/// Why the optimizer refused or failed. The poses are left untouched.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum OptimizeError {
    /// The fixed (gauge) index is not a pose.
    #[error("fixed pose index {fixed} is out of range for {len} poses")]
    FixedOutOfRange {
        /// The requested fixed index.
        fixed: usize,
        /// Number of poses.
        len: usize,
    },
    /// A constraint refers to a pose that does not exist.
    #[error("constraint {constraint} refers to pose {index}, out of range for {len} poses")]
    IndexOutOfRange {
        /// Index of the constraint.
        constraint: usize,
        /// The offending pose index.
        index: usize,
        /// Number of poses.
        len: usize,
    },
    /// A pose has a NaN or infinite component.
    #[error("pose {index} is not finite")]
    NonFinitePose {
        /// Index of the pose.
        index: usize,
    },
    /// A constraint's measurement or information has a NaN or infinite
    /// component.
    #[error("constraint {constraint} has a non-finite measurement or information matrix")]
    NonFiniteConstraint {
        /// Index of the constraint.
        constraint: usize,
    },
    /// No chain of constraints links this pose to the fixed one: its
    /// position is undetermined.
    #[error("pose {pose} is not connected to the fixed pose {fixed} by any chain of constraints")]
    Disconnected {
        /// The first such pose.
        pose: usize,
        /// The fixed pose.
        fixed: usize,
    },
    /// The damped normal equations were not positive definite at this pose
    /// (an information matrix is indefinite, or zero along some direction
    /// of the pose).
    #[error("the normal equations are not positive definite at pose {pose} (indefinite or degenerate information)")]
    NotPositiveDefinite {
        /// The pose whose block failed to factor.
        pose: usize,
    },
    /// The sparse factorization failed for another reason (memory).
    #[error("sparse factorization failed: {0}")]
    Factorization(String),
    /// The cancel token was set between two iterations.
    #[error("cancelled")]
    Cancelled,
}

/// `χ² = Σ eᵀ Ω e` ([`PoseGroup::residual`]). NaN if a constraint refers to
/// a pose out of range.
pub fn chi2<P: PoseGroup<D>, const D: usize>(poses: &[P], constraints: &[Constraint<P, D>]) -> f64 {
    let mut sum = 0.0;
    for c in constraints {
        let (Some(a), Some(b)) = (poses.get(c.from), poses.get(c.to)) else {
            return f64::NAN;
        };
        let e = P::residual(a, b, &c.measurement);
        sum += e.dot(&(c.information * e));
    }
    sum
}

/// Where a constraint writes into `H`: its variable blocks and the slot of
/// each `(row block, column block)` pair in the block column's row list.
#[derive(Clone, Copy, Debug)]
enum Slots {
    /// Both ends fixed, or `from == to`: constant error, no variables.
    None,
    /// One end is a variable (the other is the fixed pose).
    One {
        /// Which end: `false` for `from`, `true` for `to`.
        to: bool,
        /// Its block.
        block: usize,
    },
    /// Both ends are variables.
    Two {
        /// Block of `from`.
        a: usize,
        /// Block of `to`.
        b: usize,
        /// Position of `min(a, b)` in the row list of block column
        /// `max(a, b)`.
        cross: usize,
    },
}

/// The normal equations with a fixed sparsity pattern: the upper triangle
/// of `H` (`D × D` blocks), `b`, and where each constraint adds to them.
struct NormalEquations<const D: usize> {
    /// Pose of each variable block.
    owner: Vec<usize>,
    /// `H` (upper triangle); values rewritten every linearization.
    upper: SparseColMat<usize, f64>,
    /// Column pointers of `upper` (a copy, for writing values).
    col_ptr: Vec<usize>,
    /// Number of block rows above and including the diagonal in each block
    /// column; the diagonal block is the last.
    rows_in_block_col: Vec<usize>,
    /// Index into the values of each scalar diagonal entry.
    diagonal: Vec<usize>,
    /// Per constraint.
    slots: Vec<Slots>,
    /// `b = Σ Aᵀ Ω e`.
    gradient: Vec<f64>,
    /// `diag(H)`, undamped, of the last linearization.
    h_diagonal: Vec<f64>,
    /// The symbolic analysis of `upper`'s pattern, made by the first
    /// factorization and reused by every later one (the pattern is fixed).
    analysis: Option<std::sync::Arc<CholeskyAnalysis>>,
}

impl<const D: usize> NormalEquations<D> {
    fn new<P>(len: usize, fixed: usize, constraints: &[Constraint<P, D>]) -> Self {
        let mut block = vec![None; len];
        let mut owner = Vec::with_capacity(len.saturating_sub(1));
        for (i, b) in block.iter_mut().enumerate() {
            if i != fixed {
                *b = Some(owner.len());
                owner.push(i);
            }
        }
        let blocks = owner.len();
        // Block rows above the diagonal of each block column.
        let mut above: Vec<Vec<usize>> = vec![Vec::new(); blocks];
        for c in constraints {
            if let (Some(a), Some(b)) = (block[c.from], block[c.to])
                && a != b
            {
                above[a.max(b)].push(a.min(b));
            }
        }
        for rows in &mut above {
            rows.sort_unstable();
            rows.dedup();
        }
        let n = D * blocks;
        let mut col_ptr = Vec::with_capacity(n + 1);
        let mut row_idx = Vec::new();
        let mut diagonal = Vec::with_capacity(n);
        let mut rows_in_block_col = Vec::with_capacity(blocks);
        col_ptr.push(0);
        for (c, rows) in above.iter().enumerate() {
            rows_in_block_col.push(rows.len() + 1);
            for k in 0..D {
                for &r in rows {
                    row_idx.extend((0..D).map(|l| D * r + l));
                }
                row_idx.extend((0..=k).map(|l| D * c + l));
                diagonal.push(row_idx.len() - 1);
                col_ptr.push(row_idx.len());
            }
        }
        let slots = constraints
            .iter()
            .map(|c| match (block[c.from], block[c.to]) {
                (Some(a), Some(b)) if a != b => {
                    let (lo, hi) = (a.min(b), a.max(b));
                    let cross = above[hi].binary_search(&lo).unwrap_or(0);
                    Slots::Two { a, b, cross }
                }
                (Some(a), None) => Slots::One { to: false, block: a },
                (None, Some(b)) => Slots::One { to: true, block: b },
                _ => Slots::None,
            })
            .collect();
        let nnz = row_idx.len();
        let symbolic = SymbolicSparseColMat::new_checked(n, n, col_ptr.clone(), None, row_idx);
        let upper = SparseColMat::new(symbolic, vec![0.0; nnz]);
        Self {
            owner,
            upper,
            col_ptr,
            rows_in_block_col,
            diagonal,
            slots,
            gradient: vec![0.0; n],
            h_diagonal: vec![0.0; n],
            analysis: None,
        }
    }

    /// Adds the `D × D` block `m` at block row `r`, block column `c`
    /// (`r ≤ c`), which sits at position `slot` of the column's row list.
    fn add_block(&mut self, c: usize, slot: usize, diagonal: bool, m: &SMatrix<f64, D, D>) {
        let vals = self.upper.val_mut();
        for k in 0..D {
            let start = self.col_ptr[D * c + k] + D * slot;
            let rows = if diagonal { k + 1 } else { D };
            for l in 0..rows {
                vals[start + l] += m[(l, k)];
            }
        }
    }

    /// Rebuilds `H` and `b` at `poses`.
    fn linearize<P: PoseGroup<D>>(&mut self, poses: &[P], constraints: &[Constraint<P, D>]) {
        self.upper.val_mut().fill(0.0);
        self.gradient.fill(0.0);
        for (c, slot) in constraints.iter().zip(self.slots.clone()) {
            if matches!(slot, Slots::None) {
                continue;
            }
            let (xi, xj) = (&poses[c.from], &poses[c.to]);
            let e = P::residual(xi, xj, &c.measurement);
            let omega = 0.5 * (c.information + c.information.transpose());
            let (ja, jb) = P::jacobians(xi, xj, &c.measurement);
            let mut add_gradient = |block: usize, g: SVector<f64, D>| {
                for k in 0..D {
                    self.gradient[D * block + k] += g[k];
                }
            };
            match slot {
                Slots::None => {}
                Slots::One { to, block } => {
                    let j = if to { jb } else { ja };
                    let jt_omega = j.transpose() * omega;
                    add_gradient(block, jt_omega * e);
                    let last = self.rows_in_block_col[block] - 1;
                    self.add_block(block, last, true, &(jt_omega * j));
                }
                Slots::Two { a, b, cross } => {
                    let (ja_omega, jb_omega) = (ja.transpose() * omega, jb.transpose() * omega);
                    add_gradient(a, ja_omega * e);
                    add_gradient(b, jb_omega * e);
                    let last_a = self.rows_in_block_col[a] - 1;
                    let last_b = self.rows_in_block_col[b] - 1;
                    self.add_block(a, last_a, true, &(ja_omega * ja));
                    self.add_block(b, last_b, true, &(jb_omega * jb));
                    if a < b {
                        // Block (a, b) = J_aᵀ Ω J_b.
                        self.add_block(b, cross, false, &(ja_omega * jb));
                    } else {
                        // Block (b, a) = J_bᵀ Ω J_a.
                        self.add_block(a, cross, false, &(jb_omega * ja));
                    }
                }
            }
        }
        let vals = self.upper.val();
        for (d, &p) in self.h_diagonal.iter_mut().zip(&self.diagonal) {
            *d = vals[p];
        }
    }

    /// Writes `diag(H)(1 + λ)` on the diagonal and factors.
    fn factor_damped(&mut self, lambda: f64) -> Result<SparseCholesky, OptimizeError> {
        let vals = self.upper.val_mut();
        for (&d, &p) in self.h_diagonal.iter().zip(&self.diagonal) {
            vals[p] = d * (1.0 + lambda);
        }
        let factored = match self.analysis.clone() {
            Some(a) => SparseCholesky::factor_with(&self.upper, a),
            None => SparseCholesky::factor(&self.upper),
        };
        if let Ok(f) = &factored {
            self.analysis = Some(f.analysis().clone());
        }
        factored.map_err(|e| match e {
            FactorError::NotPositiveDefinite { column } => {
                OptimizeError::NotPositiveDefinite { pose: self.owner.get(column / D).copied().unwrap_or(column / D) }
            }
            FactorError::Other(s) | FactorError::Refused(s) => OptimizeError::Factorization(s),
        })
    }
}

/// Checks indices, finiteness and connectivity to `fixed` (union–find over
/// the constraints).
fn validate<P: PoseGroup<D>, const D: usize>(poses: &[P], constraints: &[Constraint<P, D>], fixed: usize) -> Result<(), OptimizeError> {
    let len = poses.len();
    if fixed >= len {
        return Err(OptimizeError::FixedOutOfRange { fixed, len });
    }
    if let Some(index) = poses.iter().position(|p| !p.is_finite()) {
        return Err(OptimizeError::NonFinitePose { index });
    }
    let mut parent: Vec<usize> = (0..len).collect();
    fn root(parent: &mut [usize], mut i: usize) -> usize {
        while parent[i] != i {
            parent[i] = parent[parent[i]];
            i = parent[i];
        }
        i
    }
    for (k, c) in constraints.iter().enumerate() {
        for index in [c.from, c.to] {
            if index >= len {
                return Err(OptimizeError::IndexOutOfRange { constraint: k, index, len });
            }
        }
        if !c.measurement.is_finite() || c.information.iter().any(|v| !v.is_finite()) {
            return Err(OptimizeError::NonFiniteConstraint { constraint: k });
        }
        let (a, b) = (root(&mut parent, c.from), root(&mut parent, c.to));
        parent[a] = b;
    }
    let anchor = root(&mut parent, fixed);
    for pose in 0..len {
        if root(&mut parent, pose) != anchor {
            return Err(OptimizeError::Disconnected { pose, fixed });
        }
    }
    Ok(())
}

/// Damping growth beyond which no step is looked for.
const MAX_LAMBDA: f64 = 1e16;
/// A step this small (`‖Δ‖∞`, metres or radians) ends the optimization.
const MIN_STEP: f64 = 1e-12;

/// Optimizes `poses` in place by Levenberg–Marquardt (module docs);
/// `poses[fixed]` stays where it is (gauge). `cancel` is looked at before
/// every factorization. On error the poses are not modified.
pub fn levenberg_marquardt<P: PoseGroup<D>, const D: usize>(
    poses: &mut [P],
    constraints: &[Constraint<P, D>],
    fixed: usize,
    options: &OptimizeOptions,
    cancel: &Cancel,
) -> Result<OptimizeReport, OptimizeError> {
    validate(poses, constraints, fixed)?;
    let initial_chi2 = chi2(poses, constraints);
    let mut report = OptimizeReport { iterations: 0, initial_chi2, final_chi2: initial_chi2, converged: false };
    if poses.len() < 2 || initial_chi2 == 0.0 {
        report.converged = true;
        return Ok(report);
    }
    let mut system = NormalEquations::<D>::new(poses.len(), fixed, constraints);
    let n = system.gradient.len();
    let mut x = poses.to_vec();
    let mut candidate = x.clone();
    let mut current = initial_chi2;
    let mut lambda = if options.initial_lambda.is_finite() && options.initial_lambda > 0.0 { options.initial_lambda } else { 0.0 };
    let mut nu = 2.0;
    let mut rhs = Mat::<f64>::zeros(n, 1);
    while report.iterations < options.max_iterations && !report.converged {
        report.iterations += 1;
        system.linearize(&x, constraints);
        let mut decreased = false;
        let mut first_try = true;
        while !decreased {
            if cancel.is_cancelled() {
                return Err(OptimizeError::Cancelled);
            }
            let factor = system.factor_damped(lambda)?;
            for (i, g) in system.gradient.iter().enumerate() {
                rhs[(i, 0)] = -g;
            }
            factor.solve_in_place(rhs.as_mut());
            let step_norm = (0..n).map(|i| rhs[(i, 0)].abs()).fold(0.0, f64::max);
            // Predicted decrease of the quadratic model: Δᵀ(λ D Δ − b).
            let predicted: f64 =
                (0..n).map(|i| rhs[(i, 0)] * (lambda * system.h_diagonal[i] * rhs[(i, 0)] - system.gradient[i])).sum();
            for (&pose, b) in system.owner.iter().zip(0..) {
                let d = SVector::<f64, D>::from_fn(|k, _| rhs[(D * b + k, 0)]);
                candidate[pose] = x[pose].retract(&d);
            }
            let next = chi2(&candidate, constraints);
            if next.is_finite() && next < current {
                decreased = true;
                let rho = if predicted > 0.0 { (current - next) / predicted } else { 1.0 };
                lambda *= (1.0 - (2.0 * rho - 1.0).powi(3)).max(1.0 / 3.0);
                nu = 2.0;
                let relative = (current - next) / current;
                std::mem::swap(&mut x, &mut candidate);
                current = next;
                if relative < options.tolerance || current == 0.0 || step_norm < MIN_STEP {
                    report.converged = true;
                }
            } else {
                // No decrease: more damping, unless the step is already
                // negligible (a minimum to machine precision), or the model
                // itself promised less than the tolerance at the damping that
                // just succeeded (χ² is at its rounding floor: escalating λ
                // would only re-factor a dozen times for nothing).
                let negligible = first_try && predicted <= options.tolerance * current;
                if negligible || step_norm < MIN_STEP || lambda > MAX_LAMBDA {
                    report.converged = true;
                    break;
                }
                lambda = if lambda > 0.0 { lambda * nu } else { 1e-6 };
                nu *= 2.0;
                first_try = false;
            }
        }
    }
    // Only the variables moved; the fixed pose is bit-identical.
    poses.clone_from_slice(&x);
    report.final_chi2 = current;
    Ok(report)
}
