//! Pose-graph optimization on SE(2) for the simulator: Levenberg–Marquardt
//! over the same sparse Cholesky (`faer`, AMD ordering) the service uses for
//! covariance recovery ([`SparseCholesky`]).
//!
//! # Conventions
//!
//! * **Constraint.** A [`Constraint`] says `Z ≈ X_i⁻¹ X_j` with `i = from`,
//!   `j = to`: `Z` is the pose of `j` seen from `i`.
//! * **Error** (g2o; Grisetti, Kümmerle, Stachniss, Burgard, "A Tutorial on
//!   Graph-Based SLAM", IEEE ITS Magazine 2010):
//!   `e_ij = t2v(Z⁻¹ X_i⁻¹ X_j) = (x, y, θ)`, the translation and the angle
//!   of the error pose taken separately (not the SE(2) logarithm, whose
//!   translation part is `V(θ)⁻¹ t`), with `θ` wrapped to `(−π, π]`.
//!   Written out, with `R_k = R(θ_k)`:
//!   `e_xy = R_Zᵀ (R_iᵀ (t_j − t_i) − t_Z)`, `e_θ = wrap(θ_j − θ_i − θ_Z)`.
//! * **Objective.** `χ² = Σ e_ijᵀ Ω_ij e_ij` ([`chi2`]), with no factor ½.
//!   `Ω` is over `(x, y, θ)` of the error, i.e. in `from`'s frame rotated by
//!   the measurement; only its symmetric part matters.
//! * **Update** (a right, body-frame perturbation, the convention of
//!   `alc_core::covariance`): `X ⊕ (ρ, φ) = (R Exp(φ), t + R ρ)`, which
//!   is exactly `X · v2t(ρ, φ)` ([`retract`]). The Jacobians below are
//!   derivatives with respect to this `δ = (ρ_x, ρ_y, φ)` at `δ = 0`.
//! * **Jacobians** (from [`between_jacobians`], the service's; tested against
//!   finite differences here). With `Δt = R_iᵀ (t_j − t_i)`,
//!   `J = [[0, −1], [1, 0]]` (the generator of SO(2)):
//!   ```text
//!   ∂e/∂δ_i = [ −R_Zᵀ   −R_Zᵀ J Δt ]      ∂e/∂δ_j = [ R_Zᵀ R_iᵀ R_j   0 ]
//!             [  0 0       −1      ]                [  0 0           1 ]
//!   ```
//!   (`R_Zᵀ R_iᵀ R_j = R(θ_j − θ_i − θ_Z)`, identity at a zero error.)
//! * **Gauge.** `poses[fixed]` is not a variable; every other pose must be
//!   connected to it through constraints, or [`optimize`] refuses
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
//!
//! # Cost
//!
//! On 2,000 poses and 2,533 constraints (the ignored test
//! `timing_2000_poses`, release), one iteration is ≈ 4.5 ms: linearization
//! 0.8 ms, factorization 3.4 ms (of which ≈ 2 ms was the symbolic AMD
//! analysis, which is now made once per solve and reused by every later
//! factorization: [`CholeskyAnalysis`]), solve and `χ²` the rest. A warm re-solve takes
//! 1 iteration (≈ 5 ms), adding 100 odometry-chained poses with their
//! closures 4 (≈ 19 ms).

use alc_core::covariance::{CholeskyAnalysis, FactorError, SparseCholesky, between_jacobians};
use alc_core::graph::Pose;
use faer::Mat;
use faer::sparse::{SparseColMat, SymbolicSparseColMat};
use nalgebra::{Isometry2, Matrix3, Vector2, Vector3};
use std::f64::consts::PI;

/// A relative-pose constraint: `measurement` ≈ `poses[from]⁻¹ · poses[to]`.
#[derive(Clone, Debug)]
pub struct Constraint {
    /// Index of the pose the measurement is expressed in (`i`).
    pub from: usize,
    /// Index of the observed pose (`j`).
    pub to: usize,
    /// `Z`: the pose of `to` in the frame of `from`.
    pub measurement: Isometry2<f64>,
    /// `Ω`, over the error's `(x, y, θ)` (in `from`'s frame, see the module
    /// docs). Positive (semi-)definite; only its symmetric part is used.
    pub information: Matrix3<f64>,
}

/// Stopping rules and damping of [`optimize`].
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
    /// corrections a loop closure needs: on the 2,000-pose timing graph, `1e-4`
    /// took 9 iterations where `1e-8` takes 3. Zero or negative: plain
    /// Gauss–Newton, with damping `1e-6` introduced on the first failure.
    pub initial_lambda: f64,
}

impl Default for OptimizeOptions {
    fn default() -> Self {
        Self { max_iterations: 30, tolerance: 1e-9, initial_lambda: 1e-8 }
    }
}

/// What [`optimize`] did.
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

/// Why [`optimize`] refused or failed. The poses are left untouched.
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
}

/// Wraps an angle to `(−π, π]`.
pub fn wrap_angle(theta: f64) -> f64 {
    let mut a = theta.sin().atan2(theta.cos());
    if a <= -PI {
        a += 2.0 * PI;
    }
    a
}

/// `t2v`: `(x, y, θ)` of a pose, `θ` in `(−π, π]`.
pub fn t2v(pose: &Isometry2<f64>) -> Vector3<f64> {
    Vector3::new(pose.translation.x, pose.translation.y, wrap_angle(pose.rotation.angle()))
}

/// `X ⊕ δ = X · v2t(δ) = (R Exp(φ), t + R ρ)` for `δ = (ρ_x, ρ_y, φ)`: the
/// right (body-frame) update the Jacobians are taken against.
pub fn retract(pose: &Isometry2<f64>, delta: &Vector3<f64>) -> Isometry2<f64> {
    pose * Isometry2::new(Vector2::new(delta.x, delta.y), delta.z)
}

/// The error `e = t2v(Z⁻¹ X_i⁻¹ X_j)` of a constraint `Z` between `X_i`
/// (`from`) and `X_j` (`to`).
pub fn residual(from: &Isometry2<f64>, to: &Isometry2<f64>, measurement: &Isometry2<f64>) -> Vector3<f64> {
    t2v(&(measurement.inverse() * (from.inverse() * to)))
}

/// `(∂e/∂δ_i, ∂e/∂δ_j)` of [`residual`] for right perturbations
/// `X ⊕ δ` ([`retract`]); see the module docs for the closed form. Computed
/// by the service's [`between_jacobians`], whose planar conventions are
/// these.
pub fn jacobians(from: &Isometry2<f64>, to: &Isometry2<f64>, measurement: &Isometry2<f64>) -> (Matrix3<f64>, Matrix3<f64>) {
    let j = between_jacobians(&Pose::Planar(*from), &Pose::Planar(*to), Some(&Pose::Planar(*measurement)));
    (Matrix3::from_column_slice(j.from.as_slice()), Matrix3::from_column_slice(j.to.as_slice()))
}

/// `χ² = Σ eᵀ Ω e` with `e = t2v(measurement⁻¹ · poses[from]⁻¹ · poses[to])`
/// as `(x, y, θ)`, `θ` wrapped to `(−π, π]`. NaN if a constraint refers to a
/// pose out of range.
pub fn chi2(poses: &[Isometry2<f64>], constraints: &[Constraint]) -> f64 {
    let mut sum = 0.0;
    for c in constraints {
        let (Some(a), Some(b)) = (poses.get(c.from), poses.get(c.to)) else {
            return f64::NAN;
        };
        let e = residual(a, b, &c.measurement);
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
/// of `H` (3 × 3 blocks), `b`, and where each constraint adds to them.
struct NormalEquations {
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

impl NormalEquations {
    fn new(len: usize, fixed: usize, constraints: &[Constraint]) -> Self {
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
        let n = 3 * blocks;
        let mut col_ptr = Vec::with_capacity(n + 1);
        let mut row_idx = Vec::new();
        let mut diagonal = Vec::with_capacity(n);
        let mut rows_in_block_col = Vec::with_capacity(blocks);
        col_ptr.push(0);
        for (c, rows) in above.iter().enumerate() {
            rows_in_block_col.push(rows.len() + 1);
            for k in 0..3 {
                for &r in rows {
                    row_idx.extend([3 * r, 3 * r + 1, 3 * r + 2]);
                }
                row_idx.extend((0..=k).map(|l| 3 * c + l));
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

    /// Adds the 3 × 3 block `m` at block row `r`, block column `c`
    /// (`r ≤ c`), which sits at position `slot` of the column's row list.
    fn add_block(&mut self, c: usize, slot: usize, diagonal: bool, m: &Matrix3<f64>) {
        let vals = self.upper.val_mut();
        for k in 0..3 {
            let start = self.col_ptr[3 * c + k] + 3 * slot;
            let rows = if diagonal { k + 1 } else { 3 };
            for l in 0..rows {
                vals[start + l] += m[(l, k)];
            }
        }
    }

    /// Rebuilds `H` and `b` at `poses`.
    fn linearize(&mut self, poses: &[Isometry2<f64>], constraints: &[Constraint]) {
        self.upper.val_mut().fill(0.0);
        self.gradient.fill(0.0);
        for (c, slot) in constraints.iter().zip(self.slots.clone()) {
            if matches!(slot, Slots::None) {
                continue;
            }
            let (xi, xj) = (&poses[c.from], &poses[c.to]);
            let e = residual(xi, xj, &c.measurement);
            let omega = 0.5 * (c.information + c.information.transpose());
            let (ja, jb) = jacobians(xi, xj, &c.measurement);
            let mut add_gradient = |block: usize, g: Vector3<f64>| {
                for k in 0..3 {
                    self.gradient[3 * block + k] += g[k];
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
                OptimizeError::NotPositiveDefinite { pose: self.owner.get(column / 3).copied().unwrap_or(column / 3) }
            }
            FactorError::Other(s) => OptimizeError::Factorization(s),
        })
    }
}

fn finite_pose(p: &Isometry2<f64>) -> bool {
    let q = p.rotation.complex();
    p.translation.x.is_finite() && p.translation.y.is_finite() && q.re.is_finite() && q.im.is_finite()
}

/// Checks indices, finiteness and connectivity to `fixed` (union–find over
/// the constraints).
fn validate(poses: &[Isometry2<f64>], constraints: &[Constraint], fixed: usize) -> Result<(), OptimizeError> {
    let len = poses.len();
    if fixed >= len {
        return Err(OptimizeError::FixedOutOfRange { fixed, len });
    }
    if let Some(index) = poses.iter().position(|p| !finite_pose(p)) {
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
        if !finite_pose(&c.measurement) || c.information.iter().any(|v| !v.is_finite()) {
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
/// `poses[fixed]` stays where it is (gauge). On error the poses are not
/// modified.
pub fn optimize(
    poses: &mut [Isometry2<f64>],
    constraints: &[Constraint],
    fixed: usize,
    options: &OptimizeOptions,
) -> Result<OptimizeReport, OptimizeError> {
    validate(poses, constraints, fixed)?;
    let initial_chi2 = chi2(poses, constraints);
    let mut report = OptimizeReport { iterations: 0, initial_chi2, final_chi2: initial_chi2, converged: false };
    if poses.len() < 2 || initial_chi2 == 0.0 {
        report.converged = true;
        return Ok(report);
    }
    let mut system = NormalEquations::new(poses.len(), fixed, constraints);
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
                let d = Vector3::new(rhs[(3 * b, 0)], rhs[(3 * b + 1, 0)], rhs[(3 * b + 2, 0)]);
                candidate[pose] = retract(&x[pose], &d);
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
    poses.copy_from_slice(&x);
    report.final_chi2 = current;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use std::f64::consts::FRAC_PI_2;

    fn pose(x: f64, y: f64, theta: f64) -> Isometry2<f64> {
        Isometry2::new(Vector2::new(x, y), theta)
    }

    /// One standard normal sample by Box–Muller.
    fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
        let u1: f64 = rng.random::<f64>().max(f64::MIN_POSITIVE);
        let u2: f64 = rng.random();
        (-2.0 * u1.ln()).sqrt() * (2.0 * PI * u2).cos()
    }

    #[test]
    fn hand_worked_error_and_chi2() {
        // X_i = (1, 0, π/2), X_j = (1, 2, π), Z = (1.5, 0.5, π/3).
        // X_i⁻¹ X_j: translation R(π/2)ᵀ (t_j − t_i) = R(π/2)ᵀ (0, 2) = (2, 0),
        //            angle π − π/2 = π/2.
        // Z⁻¹ (X_i⁻¹ X_j): translation R(π/3)ᵀ ((2, 0) − (1.5, 0.5))
        //   = [[½, √3/2], [−√3/2, ½]] (0.5, −0.5)
        //   = (¼ − √3/4, −√3/4 − ¼) = ((1 − √3)/4, −(1 + √3)/4)
        //   ≈ (−0.1830127, −0.6830127); angle π/2 − π/3 = π/6.
        let xi = pose(1.0, 0.0, FRAC_PI_2);
        let xj = pose(1.0, 2.0, PI);
        let z = pose(1.5, 0.5, PI / 3.0);
        let s3 = 3f64.sqrt();
        let e = residual(&xi, &xj, &z);
        let expected = Vector3::new((1.0 - s3) / 4.0, -(1.0 + s3) / 4.0, PI / 6.0);
        assert!((e - expected).abs().max() < 1e-15, "{e} vs {expected}");
        // Ω = [[4, 1, 0], [1, 1, 0], [0, 0, 9]]:
        // eᵀΩe = 4 e_x² + 2 e_x e_y + e_y² + 9 e_θ²
        //   4 e_x²    = 4 (4 − 2√3)/16 = 1 − √3/2
        //   2 e_x e_y = −2 (1 − √3)(1 + √3)/16 = −2 (−2)/16 = ¼
        //   e_y²      = (4 + 2√3)/16 = (2 + √3)/8
        //   9 e_θ²    = 9 π²/36 = π²/4
        // χ² = 1.5 − 3√3/8 + π²/4 ≈ 0.8504809 + 2.4674011 = 3.3178820.
        let omega = Matrix3::new(4.0, 1.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 9.0);
        let c = Constraint { from: 0, to: 1, measurement: z, information: omega };
        let poses = [xi, xj];
        let x2 = chi2(&poses, std::slice::from_ref(&c));
        assert!((x2 - (1.5 - 3.0 * s3 / 8.0 + PI * PI / 4.0)).abs() < 1e-14, "{x2}");
        assert!((x2 - 3.3178820).abs() < 1e-7);

        // Optimizing with pose 0 fixed puts X_j at X_i Z exactly:
        // X_i Z = (t_i + R(π/2)(1.5, 0.5), π/2 + π/3) = ((1 − 0.5, 0 + 1.5), 5π/6)
        //       = (0.5, 1.5, 5π/6), and χ² = 0.
        let mut poses = [xi, xj];
        let report = optimize(&mut poses, &[c], 0, &OptimizeOptions::default()).unwrap();
        assert_eq!(poses[0], xi, "the fixed pose does not move");
        assert!((t2v(&poses[1]) - Vector3::new(0.5, 1.5, 5.0 * PI / 6.0)).abs().max() < 1e-9, "{}", t2v(&poses[1]));
        assert!(report.converged && report.final_chi2 < 1e-18, "{report:?}");
        assert_eq!(report.initial_chi2, x2);
    }

    #[test]
    fn the_angle_error_is_wrapped() {
        // Relative angle 3, measured −3: 3 − (−3) = 6 → 6 − 2π ≈ −0.2832.
        let e = residual(&pose(0.0, 0.0, 0.0), &pose(0.0, 0.0, 3.0), &pose(0.0, 0.0, -3.0));
        assert!((e.z - (6.0 - 2.0 * PI)).abs() < 1e-12, "{e}");
        assert_eq!(wrap_angle(-PI), PI);
        assert_eq!(wrap_angle(PI), PI);
        assert!((wrap_angle(7.0) - (7.0 - 2.0 * PI)).abs() < 1e-15);
    }

    #[test]
    fn jacobians_match_finite_differences() {
        let h = 1e-6;
        let cases = [
            (pose(1.0, 2.0, 0.3), pose(2.5, 1.0, -1.2), pose(1.4, -1.3, -1.4)),
            (pose(-3.0, 0.5, 2.9), pose(4.0, -2.0, -2.9), pose(7.0, -1.0, 0.4)),
            (pose(0.0, 0.0, 0.0), pose(1.0, 0.0, 0.0), pose(1.0, 0.0, 0.0)),
        ];
        for (xi, xj, z) in cases {
            let (ja, jb) = jacobians(&xi, &xj, &z);
            let mut na = Matrix3::zeros();
            let mut nb = Matrix3::zeros();
            for k in 0..3 {
                let mut d = Vector3::zeros();
                d[k] = h;
                let diff = |a: Vector3<f64>, b: Vector3<f64>| {
                    let mut v = a - b;
                    v.z = wrap_angle(v.z);
                    v / (2.0 * h)
                };
                na.set_column(k, &diff(residual(&retract(&xi, &d), &xj, &z), residual(&retract(&xi, &-d), &xj, &z)));
                nb.set_column(k, &diff(residual(&xi, &retract(&xj, &d), &z), residual(&xi, &retract(&xj, &-d), &z)));
            }
            assert!((ja - na).abs().max() < 1e-8, "∂e/∂δ_i\n{ja}\n{na}");
            assert!((jb - nb).abs().max() < 1e-8, "∂e/∂δ_j\n{jb}\n{nb}");
        }
    }

    /// A 40-pose square loop (10 m sides, 1 m steps, left turns at the
    /// corners): ground truth, noisy odometry, and a drifted initial guess.
    fn drifted_square(seed: u64) -> (Vec<Isometry2<f64>>, Vec<Isometry2<f64>>, Vec<Constraint>) {
        let mut truth = Vec::new();
        let mut p = Isometry2::identity();
        for side in 0..4 {
            for step in 0..10 {
                truth.push(p);
                let turn = if step == 9 && side < 3 { FRAC_PI_2 } else { 0.0 };
                p *= pose(1.0, 0.0, turn);
            }
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (sigma_xy, sigma_theta) = (0.002, 0.0005);
        let info = Matrix3::from_diagonal(&Vector3::new(
            1.0 / (sigma_xy * sigma_xy),
            1.0 / (sigma_xy * sigma_xy),
            1.0 / (sigma_theta * sigma_theta),
        ));
        let mut constraints = Vec::new();
        let mut guess = vec![truth[0]];
        for i in 0..truth.len() - 1 {
            let rel = truth[i].inverse() * truth[i + 1];
            let noise = Vector3::new(sigma_xy * gaussian(&mut rng), sigma_xy * gaussian(&mut rng), sigma_theta * gaussian(&mut rng));
            let z = retract(&rel, &noise);
            constraints.push(Constraint { from: i, to: i + 1, measurement: z, information: info });
            // A heading bias of 0.03 rad per step: 1.2 rad after the loop.
            let drifted = z * pose(0.0, 0.0, 0.03);
            let last = *guess.last().unwrap();
            guess.push(last * drifted);
        }
        // The loop closure, with the true relative pose: seen from pose 39 (at
        // (0, 1), heading −π/2), pose 0 is 1 m straight ahead, turned by +π/2.
        let last = truth.len() - 1;
        constraints.push(Constraint { from: last, to: 0, measurement: truth[last].inverse() * truth[0], information: info });
        (truth, guess, constraints)
    }

    #[test]
    fn optimizing_a_drifted_loop_recovers_the_true_poses() {
        let (truth, mut poses, constraints) = drifted_square(7);
        let error = |poses: &[Isometry2<f64>]| {
            poses.iter().zip(&truth).map(|(p, t)| (p.translation.vector - t.translation.vector).norm()).fold(0.0, f64::max)
        };
        let before = error(&poses);
        assert!(before > 5.0, "the initial guess drifts far: {before}");
        let report = optimize(&mut poses, &constraints, 0, &OptimizeOptions::default()).unwrap();
        let after = error(&poses);
        assert!(report.converged, "{report:?}");
        assert!(report.final_chi2 < 1e-3 * report.initial_chi2, "{report:?}");
        // χ² at the optimum is that of the noise, about 3 (40 constraints × 3
        // residuals − 39 poses × 3 variables); allow generously.
        assert!(report.final_chi2 < 50.0, "{report:?}");
        assert!(after < 0.05, "max position error {after} m (before {before} m)");
        assert!(after < before / 100.0);
        for (p, t) in poses.iter().zip(&truth) {
            assert!(wrap_angle(p.rotation.angle() - t.rotation.angle()).abs() < 0.01);
        }
        assert_eq!(poses[0], truth[0]);
    }

    #[test]
    fn optimum_is_not_moved_and_chi2_never_increases() {
        let (truth, _, constraints) = drifted_square(3);
        // Starting from the truth, χ² only decreases, and a second run from the
        // optimum converges at once and leaves it in place.
        let mut poses = truth.clone();
        let first = optimize(&mut poses, &constraints, 0, &OptimizeOptions::default()).unwrap();
        assert!(first.final_chi2 <= first.initial_chi2);
        let optimum = poses.clone();
        let second = optimize(&mut poses, &constraints, 0, &OptimizeOptions::default()).unwrap();
        assert!(second.converged && second.iterations <= 2, "{second:?}");
        assert!(second.final_chi2 <= first.final_chi2 * (1.0 + 1e-9));
        for (a, b) in poses.iter().zip(&optimum) {
            assert!((t2v(a) - t2v(b)).abs().max() < 1e-9);
        }
    }

    #[test]
    fn another_fixed_pose_is_the_gauge() {
        let (truth, mut poses, constraints) = drifted_square(11);
        let fixed = 20;
        let before = poses[fixed];
        optimize(&mut poses, &constraints, fixed, &OptimizeOptions::default()).unwrap();
        assert_eq!(poses[fixed], before);
        // Up to the gauge, relative poses are recovered.
        for i in 0..truth.len() - 1 {
            let est = poses[i].inverse() * poses[i + 1];
            let tru = truth[i].inverse() * truth[i + 1];
            assert!((t2v(&est) - t2v(&tru)).abs().max() < 0.01);
        }
    }

    #[test]
    fn bad_input_is_an_error_not_a_panic() {
        let (_, poses, constraints) = drifted_square(1);
        let o = OptimizeOptions::default();
        let run = |poses: &[Isometry2<f64>], constraints: &[Constraint], fixed: usize| {
            let mut p = poses.to_vec();
            let r = optimize(&mut p, constraints, fixed, &o);
            if r.is_err() {
                // Compared by their printing: NaN ≠ NaN.
                assert_eq!(format!("{p:?}"), format!("{poses:?}"), "poses untouched on error");
            }
            r
        };
        let len = poses.len();
        assert_eq!(run(&poses, &constraints, len), Err(OptimizeError::FixedOutOfRange { fixed: len, len }));
        assert_eq!(run(&[], &[], 0), Err(OptimizeError::FixedOutOfRange { fixed: 0, len: 0 }));

        let mut bad = constraints.clone();
        bad[5].to = 99;
        assert_eq!(run(&poses, &bad, 0), Err(OptimizeError::IndexOutOfRange { constraint: 5, index: 99, len }));
        assert!(chi2(&poses, &bad).is_nan());

        let mut bad = constraints.clone();
        bad[3].information[(2, 2)] = f64::NAN;
        assert_eq!(run(&poses, &bad, 0), Err(OptimizeError::NonFiniteConstraint { constraint: 3 }));
        let mut bad = constraints.clone();
        bad[4].measurement.translation.x = f64::INFINITY;
        assert_eq!(run(&poses, &bad, 0), Err(OptimizeError::NonFiniteConstraint { constraint: 4 }));

        let mut nan_poses = poses.clone();
        nan_poses[7].translation.y = f64::NAN;
        assert_eq!(run(&nan_poses, &constraints, 0), Err(OptimizeError::NonFinitePose { index: 7 }));

        // Removing odometry 9 → 10 and the loop closure cuts poses 10..39 off
        // from pose 0.
        let cut: Vec<Constraint> = constraints.iter().filter(|c| c.from != 9 && c.to != 0).cloned().collect();
        assert_eq!(run(&poses, &cut, 0), Err(OptimizeError::Disconnected { pose: 10, fixed: 0 }));
        // A pose with no constraint at all.
        let mut extra = poses.clone();
        extra.push(pose(0.0, 0.0, 0.0));
        assert_eq!(run(&extra, &constraints, 0), Err(OptimizeError::Disconnected { pose: len, fixed: 0 }));

        // A connected pose whose only constraint carries no information.
        let mut zero = constraints.clone();
        zero.push(Constraint { from: 3, to: len, measurement: pose(1.0, 0.0, 0.0), information: Matrix3::zeros() });
        assert_eq!(run(&extra, &zero, 0), Err(OptimizeError::NotPositiveDefinite { pose: len }));
        // Indefinite information.
        let mut neg = constraints.clone();
        neg[10].information = -neg[10].information;
        assert!(matches!(run(&poses, &neg, 0), Err(OptimizeError::NotPositiveDefinite { .. })));

        // Degenerate but valid: one pose, or no constraints error-free.
        let mut single = [pose(1.0, 2.0, 3.0)];
        let r = optimize(&mut single, &[], 0, &o).unwrap();
        assert!(r.converged && r.iterations == 0 && r.final_chi2 == 0.0);
        // A self-loop constraint is a constant error and changes nothing.
        let mut two = [pose(0.0, 0.0, 0.0), pose(1.0, 0.0, 0.0)];
        let cs = [
            Constraint { from: 0, to: 1, measurement: pose(1.0, 0.0, 0.0), information: Matrix3::identity() },
            Constraint { from: 1, to: 1, measurement: pose(0.5, 0.0, 0.0), information: Matrix3::identity() },
        ];
        let r = optimize(&mut two, &cs, 0, &o).unwrap();
        assert!((r.final_chi2 - 0.25).abs() < 1e-12, "{r:?}");
    }

    /// Timing on a graph the size of a long simulation run: 2,000 poses on
    /// five laps of a 400-pose circle, odometry plus 534 loop closures to the
    /// previous lap (2,533 constraints), from a drifted guess, warm, and
    /// incrementally. Prints; asserts no time.
    /// `cargo test --release --lib sim::optimize::tests::timing -- --ignored --nocapture`
    #[test]
    #[ignore]
    fn timing_2000_poses() {
        let (n, lap) = (2000usize, 400usize);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let radius = 20.0;
        let step = 2.0 * PI / lap as f64;
        let truth: Vec<_> = (0..n)
            .map(|k| {
                let a = step * k as f64;
                let r = radius + 0.5 * (k / lap) as f64;
                pose(r * a.cos(), r * a.sin(), a + FRAC_PI_2)
            })
            .collect();
        let info = Matrix3::from_diagonal(&Vector3::new(1e4, 1e4, 1e5));
        let noisy = |rng: &mut ChaCha8Rng, rel: Isometry2<f64>| {
            retract(&rel, &Vector3::new(0.01 * gaussian(rng), 0.01 * gaussian(rng), 0.003 * gaussian(rng)))
        };
        let mut constraints = Vec::new();
        let mut guess = vec![truth[0]];
        for i in 0..n - 1 {
            let z = noisy(&mut rng, truth[i].inverse() * truth[i + 1]);
            constraints.push(Constraint { from: i, to: i + 1, measurement: z, information: info });
            let last = *guess.last().unwrap();
            guess.push(last * z * pose(0.0, 0.0, 0.002));
        }
        // A closure every third pose from the second lap on: 534.
        for i in (lap..n).step_by(3) {
            let j = i - lap + (i % 3);
            let z = noisy(&mut rng, truth[j].inverse() * truth[i]);
            constraints.push(Constraint { from: j, to: i, measurement: z, information: info });
        }
        println!("{} poses, {} constraints", n, constraints.len());
        let runs = 5;
        let mut best = std::time::Duration::MAX;
        for _ in 0..runs {
            let mut poses = guess.clone();
            let t = std::time::Instant::now();
            let report = optimize(&mut poses, &constraints, 0, &OptimizeOptions::default()).unwrap();
            best = best.min(t.elapsed());
            let err = poses.iter().zip(&truth).map(|(p, t)| (p.translation.vector - t.translation.vector).norm()).fold(0.0, f64::max);
            println!("cold: {:?}, {report:?}, max error {err:.3} m", t.elapsed());
        }
        println!("cold (4 rad of heading drift): best of {runs}: {best:?}");
        // Warm start (the simulator's case: re-optimizing after one more
        // closure from the previous optimum).
        let mut poses = guess.clone();
        optimize(&mut poses, &constraints, 0, &OptimizeOptions::default()).unwrap();
        let t = std::time::Instant::now();
        let report = optimize(&mut poses, &constraints, 0, &OptimizeOptions::default()).unwrap();
        println!("warm: {:?}, {report:?}", t.elapsed());
        // Incremental (the simulator's case): the optimum of the first 1,900
        // poses, then 100 more poses chained from biased odometry and their
        // loop closures.
        let head = 1900;
        let inside: Vec<_> = constraints.iter().filter(|c| c.from < head && c.to < head).cloned().collect();
        let mut poses = guess[..head].to_vec();
        optimize(&mut poses, &inside, 0, &OptimizeOptions::default()).unwrap();
        for c in constraints.iter().filter(|c| c.to == c.from + 1 && c.to >= head) {
            let last = *poses.last().unwrap();
            poses.push(last * c.measurement * pose(0.0, 0.0, 0.002));
        }
        let mut best = std::time::Duration::MAX;
        for _ in 0..runs {
            let mut p = poses.clone();
            let t = std::time::Instant::now();
            let report = optimize(&mut p, &constraints, 0, &OptimizeOptions::default()).unwrap();
            best = best.min(t.elapsed());
            println!("incremental (+100 poses): {:?}, {report:?}", t.elapsed());
        }
        println!("incremental: best of {runs}: {best:?}");
        let mut system = NormalEquations::new(n, 0, &constraints);
        let t = std::time::Instant::now();
        system.linearize(&poses, &constraints);
        let lin = t.elapsed();
        let t = std::time::Instant::now();
        let _f = system.factor_damped(1e-4).unwrap();
        println!("one linearization {lin:?}, one factorization {:?}", t.elapsed());
    }
}
