//! Linearization of the pose graph at the current estimate: one whitened
//! factor per edge of the robot's component, the gauge fixed by its priors
//! (or its oldest keyframe), and the assembly of `Λ = Σ Aᵀ A`.

use super::CovarianceError;
use super::cholesky::{CholeskyAnalysis, FactorError, SparseCholesky};
use super::lie::{
    between_jacobians_planar, between_jacobians_spatial, prior_jacobian_planar, prior_jacobian_spatial, tangent_dim,
    tangent_information_spatial,
};
use super::metis::{self, NESTED_DISSECTION_FROM_BLOCKS};
use super::pace::{Pace, Step};
use super::scale::{scale_exponent, whitener_fixed};
use crate::cancel::Cancel;
use crate::graph::{EdgeKind, GraphEdge, Information, Pose, PoseGraph};
use faer::sparse::{SparseColMat, SymbolicSparseColMat};
use nalgebra::{DMatrix, SMatrix};
use std::time::Instant;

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
    /// lies outside [`UNSCALED_INFORMATION`](super::UNSCALED_INFORMATION). Differences of
    /// log-determinants (a hypothetical edge scaled alike,
    /// [`closure_factor`](crate::d_optimality::closure_factor)) and
    /// ratios of covariances do not depend on it.
    pub scale_exponent: i32,
}

impl std::fmt::Debug for Linearization {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Linearization")
            .field("dim", &self.dim)
            .field("blocks", &self.blocks)
            .field("factors", &self.factors.len())
            .field("scale_exponent", &self.scale_exponent)
            .finish_non_exhaustive()
    }
}

impl Linearization {
    /// A nested-dissection ordering of `Λ` by METIS on the graph of its
    /// variable blocks, expanded to their `dim` columns: `(forward,
    /// inverse)` with `forward[new] = old`. `None` when METIS fails or the
    /// graph is too large for its 32-bit indices.
    pub fn nested_dissection(&self) -> Option<(Vec<usize>, Vec<usize>)> {
        metis::nested_dissection(self.blocks, self.dim, self.block_neighbours())
    }

    /// The graph of the variable blocks: for each, the blocks a factor
    /// shares with it (with repeats). Empty (no list at all, which METIS's
    /// wrapper refuses) when it is too large for METIS's 32-bit indices.
    pub(super) fn block_neighbours(&self) -> Vec<Vec<i32>> {
        let n = self.blocks;
        if n >= i32::MAX as usize / 2 {
            return Vec::new();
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
        neighbours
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
        Self::new_cancellable(graph, in_component, previous, &Cancel::new())
    }

    /// [`Linearization::new_reusing`] that stops with
    /// [`CovarianceError::Cancelled`] when `cancel` is set, checked every
    /// [`EDGES_PER_CHECK`] edges.
    pub fn new_cancellable(
        graph: &PoseGraph,
        in_component: &[bool],
        previous: Option<(&Linearization, &dyn Fn(usize) -> bool)>,
        cancel: &Cancel,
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
            .map(max_tangent_diagonal)
            .fold(0.0f64, f64::max);
        let scale_exponent = scale_exponent(max_diag);
        let previous = previous.filter(|(p, _)| p.scale_exponent == scale_exponent && p.dim == dim);
        let mut factors = Vec::with_capacity(graph.edges().len());
        let mut edge_factor = vec![None; graph.edges().len()];
        for (k, e) in graph.edges().iter().enumerate() {
            if k.is_multiple_of(EDGES_PER_CHECK) && cancel.is_cancelled() {
                return Err(CovarianceError::Cancelled);
            }
            if !in_component[e.from] || !in_component[e.to] {
                continue;
            }
            if let Some((p, unchanged)) = &previous
                && let Some(Some(f)) = p.edge_factor.get(k)
                && unchanged(k)
            {
                let old = &p.factors[*f];
                let ends = [Some(variable[e.from]), (e.kind != EdgeKind::Prior).then_some(variable[e.to])];
                let same_blocks = old.blocks.iter().map(|(b, _)| *b).eq(ends.into_iter().flatten().flatten());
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
            let (from, to) = (variable[e.from], if e.kind == EdgeKind::Prior { None } else { variable[e.to] });
            if from.is_none() && to.is_none() {
                continue;
            }
            let white = Whitened::of(e, info, &kfs[e.from].pose, &kfs[e.to].pose, scale_exponent / 2);
            let mut touched = Vec::with_capacity(usize::from(from.is_some()) + usize::from(to.is_some()));
            if let Some(a) = from {
                touched.push((a, white.stored(0, dim)));
            }
            if let Some(b) = to {
                touched.push((b, white.stored(1, dim)));
            }
            edge_factor[k] = Some(factors.len());
            factors.push(LinearFactor { blocks: touched });
        }
        let upper = assemble(dim, blocks, &factors)?;
        Ok(Self { dim, variable, blocks, factors, edge_factor, upper, scale_exponent })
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
    /// When `cancel` carries a deadline, a step that the process's
    /// [`Pace`] predicts would not end before it is not started:
    /// [`CovarianceError::WouldOverrun`]. Before the numeric
    /// factorization, the factor's bytes
    /// ([`CholeskyAnalysis::numeric_bytes`]) are reserved through
    /// [`Cancel::reserve`]: [`CovarianceError::OutOfMemory`] when refused.
    pub fn factor_cancellable(
        &self,
        analysis: Option<std::sync::Arc<CholeskyAnalysis>>,
        cancel: &Cancel,
    ) -> Result<SparseCholesky, CovarianceError> {
        self.factor_paced(analysis, cancel, Pace::global())
    }

    /// [`Linearization::factor_cancellable`] predicting with, and teaching,
    /// `pace`.
    pub fn factor_paced(
        &self,
        analysis: Option<std::sync::Arc<CholeskyAnalysis>>,
        cancel: &Cancel,
        pace: &Pace,
    ) -> Result<SparseCholesky, CovarianceError> {
        let admit = |step, units| {
            if cancel.is_cancelled() {
                return Err(CovarianceError::Cancelled);
            }
            pace.admit(step, units, cancel.time_left()).map_err(|o| CovarianceError::WouldOverrun {
                step: o.step,
                predicted: o.predicted,
                left: o.left,
                variables: self.upper.ncols(),
            })
        };
        let timed = |step, units, start: Instant| pace.observe(step, units, start.elapsed());
        let analysis = match analysis.filter(|a| a.fits(&self.upper)) {
            Some(a) => a,
            None => {
                let analysis_units = Step::analysis_units(self.upper.compute_nnz(), self.upper.ncols());
                let ordered = if self.blocks >= NESTED_DISSECTION_FROM_BLOCKS {
                    let neighbours = self.block_neighbours();
                    let ordering_units = Step::ordering_units(self.blocks, neighbours.iter().map(Vec::len).sum());
                    admit(Step::Ordering, ordering_units)?;
                    let start = Instant::now();
                    let ordering = metis::nested_dissection(self.blocks, self.dim, neighbours);
                    timed(Step::Ordering, ordering_units, start);
                    admit(Step::Analysis, analysis_units)?;
                    let start = Instant::now();
                    let a = ordering.and_then(|(forward, inverse)| CholeskyAnalysis::with_ordering(&self.upper, &forward, &inverse).ok());
                    if a.is_some() {
                        timed(Step::Analysis, analysis_units, start);
                    }
                    a
                } else {
                    None
                };
                let a = match ordered {
                    Some(a) => a,
                    None => {
                        // faer's AMD ordering and its analysis: the same
                        // units, at about the same pace.
                        admit(Step::Analysis, analysis_units)?;
                        let start = Instant::now();
                        let a = CholeskyAnalysis::new(&self.upper).map_err(|e| self.factor_error(e))?;
                        timed(Step::Analysis, analysis_units, start);
                        a
                    }
                };
                std::sync::Arc::new(a)
            }
        };
        let (numeric, numeric_units) = Step::numeric(&analysis.cost());
        admit(numeric, numeric_units)?;
        // The factor's size is known now: reserved from the caller's budget
        // before it is allocated.
        let start = Instant::now();
        let factor = SparseCholesky::factor_reserving(&self.upper, analysis, &|bytes| cancel.reserve(bytes))
            .map_err(|e| self.factor_error(e))?;
        timed(numeric, numeric_units, start);
        Ok(factor)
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
            FactorError::Refused(s) => CovarianceError::OutOfMemory(s),
            FactorError::Other(s) => CovarianceError::Factorization(s),
        }
    }
}

/// Edges [`Linearization::new_cancellable`] linearizes between two checks
/// of its cancel token.
pub(super) const EDGES_PER_CHECK: usize = 4096;

/// The largest diagonal entry of an edge's information in tangent
/// coordinates ([`tangent_information`](super::tangent_information)'s).
fn max_tangent_diagonal(info: &Information) -> f64 {
    match info {
        Information::Planar(m) => m.diagonal().iter().fold(0.0f64, |m, &x| m.max(x)),
        // The diagonal of `tangent_information_spatial(m)`, whose rotation
        // rows and then columns are halved.
        Information::Spatial(m) => {
            (0..6).map(|k| if k < 3 { m[(k, k)] } else { m[(k, k)] * 0.5 * 0.5 }).fold(0.0f64, |m, x| m.max(x))
        }
    }
}

/// An edge's whitened Jacobians `A = W J` at the current poses, on the
/// stack: `[A_from, A_to]` (a prior's in `A_from`), with `W = 2^h Cᵀ` its
/// whitener ([`whitener`](super::whitener)).
#[allow(clippy::large_enum_variant, reason = "one per edge, short-lived on the stack: no allocation is the point")]
enum Whitened {
    Planar([SMatrix<f64, 3, 3>; 2]),
    Spatial([SMatrix<f64, 6, 6>; 2]),
    /// Kinds that do not match (validated graphs never have them): blocks
    /// of zeros, which constrain nothing.
    Mismatched,
}

impl Whitened {
    fn of(e: &GraphEdge, info: &Information, xi: &Pose, xj: &Pose, half_exponent: i32) -> Self {
        let prior = e.kind == EdgeKind::Prior;
        match (info, xi, xj, e.measurement.as_ref()) {
            (Information::Planar(omega), Pose::Planar(a), Pose::Planar(b), z) => {
                let z = match z {
                    Some(Pose::Planar(z)) => Some(z),
                    _ => None,
                };
                let w = whitener_fixed(omega, half_exponent);
                if prior {
                    Self::Planar([w * prior_jacobian_planar(a, z), SMatrix::zeros()])
                } else {
                    let j = between_jacobians_planar(a, b, z);
                    Self::Planar([w * j.from, w * j.to])
                }
            }
            (Information::Spatial(omega), Pose::Spatial(a), Pose::Spatial(b), z) => {
                let z = match z {
                    Some(Pose::Spatial(z)) => Some(z),
                    _ => None,
                };
                let w = whitener_fixed(&tangent_information_spatial(omega), half_exponent);
                if prior {
                    Self::Spatial([w * prior_jacobian_spatial(a, z), SMatrix::zeros()])
                } else {
                    let j = between_jacobians_spatial(a, b, z);
                    Self::Spatial([w * j.from, w * j.to])
                }
            }
            _ => Self::Mismatched,
        }
    }

    /// Block `k` as the stored `DMatrix` (the only heap allocation per
    /// block); a mismatched edge's is `dim × dim` zeros.
    fn stored(&self, k: usize, dim: usize) -> DMatrix<f64> {
        match self {
            Self::Planar(m) => DMatrix::from_column_slice(3, 3, m[k].as_slice()),
            Self::Spatial(m) => DMatrix::from_column_slice(6, 6, m[k].as_slice()),
            Self::Mismatched => DMatrix::zeros(dim, dim),
        }
    }
}

/// A between or prior edge's whitened Jacobians `[A_from, A_to]` as `D × D`
/// matrices on the stack (a prior's in `A_from`): those of the
/// linearization's factor, bit for bit. `None` when the edge's kind is not
/// of dimension `D`.
pub(crate) fn whitened_blocks<const D: usize>(
    e: &GraphEdge,
    info: &Information,
    xi: &Pose,
    xj: &Pose,
    half_exponent: i32,
) -> Option<[SMatrix<f64, D, D>; 2]> {
    match Whitened::of(e, info, xi, xj, half_exponent) {
        Whitened::Planar(m) if D == 3 => Some(m.map(|b| SMatrix::from_column_slice(b.as_slice()))),
        Whitened::Spatial(m) if D == 6 => Some(m.map(|b| SMatrix::from_column_slice(b.as_slice()))),
        _ => None,
    }
}

/// `Aᵀ B` of two column-major `rows × dim` blocks into `out` (column-major
/// `dim × dim`): entry `(r, c)` is `Σ_k A[k, r] B[k, c]` summed in order of
/// `k`, as nalgebra's product of small matrices sums it.
fn tr_mul_into(a: &[f64], b: &[f64], rows: usize, dim: usize, out: &mut [f64]) {
    #[inline(always)]
    fn kernel(a: &[f64], b: &[f64], rows: usize, dim: usize, out: &mut [f64]) {
        for c in 0..dim {
            let bc = &b[c * rows..(c + 1) * rows];
            for r in 0..dim {
                let ar = &a[r * rows..(r + 1) * rows];
                let mut s = if rows == 0 { 0.0 } else { ar[0] * bc[0] };
                for k in 1..rows {
                    s += ar[k] * bc[k];
                }
                out[c * dim + r] = s;
            }
        }
    }
    // Constant sizes for the two tangent dimensions, so that the loops
    // unroll.
    match (rows, dim) {
        (3, 3) => kernel(a, b, 3, 3, out),
        (6, 6) => kernel(a, b, 6, 6, out),
        _ => kernel(a, b, rows, dim, out),
    }
}

/// [`assemble`]'s pattern of `Λ`'s upper triangle: block rows by block
/// column, and the scalar columns' starts.
struct Pattern<'a> {
    dim: usize,
    block_ptr: &'a [usize],
    block_row: &'a [usize],
    col_ptr: &'a [usize],
}

impl Pattern<'_> {
    /// The values of `Σ Aᵀ A` in this pattern, each factor's products added
    /// in the order of `factors`. `D` is the block size when it is a
    /// constant (3 or 6, so that the loops unroll), 0 for `self.dim`.
    fn values<const D: usize>(&self, factors: &[LinearFactor], nnz: usize) -> Vec<f64> {
        let dim = if D == 0 { self.dim } else { D };
        let mut values = vec![0.0f64; nnz];
        let mut m = vec![0.0f64; dim * dim];
        let mut m2 = vec![0.0f64; dim * dim];
        for f in factors {
            let rows = f.blocks.first().map_or(0, |(_, a)| a.nrows());
            for (x, (a, ja)) in f.blocks.iter().enumerate() {
                for (y, (b, jb)) in f.blocks.iter().enumerate().skip(x) {
                    // Keep the upper triangle: the block at (min, max). A
                    // factor touching one block twice contributes both cross
                    // products to that diagonal block.
                    let (lo, hi) = if a <= b { (*a, *b) } else { (*b, *a) };
                    if x != y && a == b {
                        tr_mul_into(ja.as_slice(), jb.as_slice(), rows, dim, &mut m);
                        tr_mul_into(jb.as_slice(), ja.as_slice(), rows, dim, &mut m2);
                        for (u, v) in m.iter_mut().zip(&m2) {
                            *u += *v;
                        }
                    } else if a <= b {
                        tr_mul_into(ja.as_slice(), jb.as_slice(), rows, dim, &mut m);
                    } else {
                        tr_mul_into(jb.as_slice(), ja.as_slice(), rows, dim, &mut m);
                    }
                    let column = &self.block_row[self.block_ptr[hi]..self.block_ptr[hi + 1]];
                    let p = column.binary_search(&lo).expect("the block is in the pattern");
                    for c in 0..dim {
                        let base = self.col_ptr[hi * dim + c] + p * dim;
                        let len = if lo == hi { c + 1 } else { dim };
                        for (v, &x) in values[base..base + len].iter_mut().zip(&m[c * dim..c * dim + len]) {
                            *v += x;
                        }
                    }
                }
            }
        }
        values
    }
}

/// The upper triangle of `Σ Aᵀ A` over `blocks` variable blocks of size
/// `dim`, as a sparse matrix (duplicate entries are summed).
///
/// Built in place, without triplets: the pattern is that of the variable
/// blocks (every entry of an off-diagonal block `(lo, hi)`, `lo < hi`, and
/// the upper triangle of a diagonal one), rows sorted within each column,
/// and each factor's products `A_aᵀ A_b` are added into it in the order of
/// `factors`. The only allocations are the matrix's own and the block
/// pattern's.
pub fn assemble(dim: usize, blocks: usize, factors: &[LinearFactor]) -> Result<SparseColMat<usize, f64>, CovarianceError> {
    let n = blocks * dim;
    let bad = |what: String| Err(CovarianceError::Factorization(what));
    // The block pattern: for each block column `hi`, the block rows
    // `lo <= hi` some factor couples it with, sorted and unique.
    let mut block_ptr = vec![0usize; blocks + 1];
    for f in factors {
        let rows = f.blocks.first().map_or(0, |(_, a)| a.nrows());
        for (a, ja) in &f.blocks {
            if *a >= blocks {
                return bad(format!("factor block {a} out of range for {blocks} blocks"));
            }
            if ja.nrows() != rows || ja.ncols() != dim {
                return bad(format!("factor block of shape {:?}, not {rows}×{dim}", ja.shape()));
            }
        }
        for (x, (a, _)) in f.blocks.iter().enumerate() {
            for (b, _) in &f.blocks[x..] {
                block_ptr[(*a).max(*b) + 1] += 1;
            }
        }
    }
    for k in 0..blocks {
        block_ptr[k + 1] += block_ptr[k];
    }
    let mut block_row = vec![0usize; block_ptr[blocks]];
    let mut next = block_ptr.clone();
    for f in factors {
        for (x, (a, _)) in f.blocks.iter().enumerate() {
            for (b, _) in &f.blocks[x..] {
                let (lo, hi) = if a <= b { (*a, *b) } else { (*b, *a) };
                block_row[next[hi]] = lo;
                next[hi] += 1;
            }
        }
    }
    // Sort and deduplicate each block column in place, compacting.
    let mut unique = 0;
    for hi in 0..blocks {
        let (start, end) = (block_ptr[hi], block_ptr[hi + 1]);
        block_row[start..end].sort_unstable();
        block_ptr[hi] = unique;
        let mut last = None;
        for k in start..end {
            let lo = block_row[k];
            if last != Some(lo) {
                block_row[unique] = lo;
                unique += 1;
                last = Some(lo);
            }
        }
    }
    block_ptr[blocks] = unique;
    block_row.truncate(unique);
    // The scalar pattern: column `hi·dim + c` holds, for each block row
    // `lo < hi`, rows `lo·dim ..< lo·dim + dim`, then, if the diagonal block
    // is there, rows `hi·dim ..= hi·dim + c`.
    let mut col_ptr = Vec::with_capacity(n + 1);
    col_ptr.push(0usize);
    let mut nnz = 0usize;
    for hi in 0..blocks {
        let rows = &block_row[block_ptr[hi]..block_ptr[hi + 1]];
        let diag = rows.last() == Some(&hi);
        let off = rows.len() - usize::from(diag);
        for c in 0..dim {
            nnz += off * dim + if diag { c + 1 } else { 0 };
            col_ptr.push(nnz);
        }
    }
    let mut row_idx = Vec::with_capacity(nnz);
    for hi in 0..blocks {
        let rows = &block_row[block_ptr[hi]..block_ptr[hi + 1]];
        for c in 0..dim {
            for &lo in rows {
                let len = if lo == hi { c + 1 } else { dim };
                row_idx.extend(lo * dim..lo * dim + len);
            }
        }
    }
    // The values, each factor's products added where they belong.
    let pattern = Pattern { dim, block_ptr: &block_ptr, block_row: &block_row, col_ptr: &col_ptr };
    let values = match dim {
        3 => pattern.values::<3>(factors, nnz),
        6 => pattern.values::<6>(factors, nnz),
        _ => pattern.values::<0>(factors, nnz),
    };
    let symbolic = SymbolicSparseColMat::new_checked(n, n, col_ptr, None, row_idx);
    Ok(SparseColMat::new(symbolic, values))
}

#[cfg(test)]
mod tests {
    use super::*;
    use super::super::test_support::{dense, planar, square};
    use crate::graph::GraphEdge;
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
    fn a_factor_touching_one_block_twice_assembles_both_cross_terms() {
        // Residual A δ − A δ = 0 on one block: Λ must be 0, not 4I.
        let a = DMatrix::identity(3, 3) * 2.0;
        let f = LinearFactor { blocks: vec![(0, a.clone()), (0, -a)] };
        let m = assemble(3, 1, &[f]).unwrap();
        let total: f64 = (0..3).map(|c| m.val_of_col(c).iter().map(|v| v.abs()).sum::<f64>()).sum();
        assert_eq!(total, 0.0);
    }

    /// The linearization as it was computed before the fixed-size path:
    /// heap Jacobians and whitener, their product as `DMatrix`es, and `Λ`
    /// from triplets. The reference of the tests below.
    mod former {
        use crate::covariance::lie::{so3_right_jacobian_inverse, tangent_dim};
        use crate::covariance::scale::whitener;
        use crate::covariance::{CovarianceError, LinearFactor};
        use crate::graph::{EdgeKind, GraphEdge, Information, Pose};
        use faer::sparse::{SparseColMat, Triplet};
        use nalgebra::{DMatrix, Matrix2, Matrix3, UnitQuaternion, Vector3};

        fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
            Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
        }

        pub(super) fn tangent_information(info: &Information) -> DMatrix<f64> {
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

        pub(super) fn between_jacobians(xi: &Pose, xj: &Pose, measurement: Option<&Pose>) -> (DMatrix<f64>, DMatrix<f64>) {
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
                    let jdt = Matrix2::new(0.0, -1.0, 1.0, 0.0) * dt;
                    let mut from = DMatrix::zeros(3, 3);
                    from.view_mut((0, 0), (2, 2)).copy_from(&(-rzt));
                    from.view_mut((0, 2), (2, 1)).copy_from(&(-rzt * jdt));
                    from[(2, 2)] = -1.0;
                    let mut to = DMatrix::zeros(3, 3);
                    to.view_mut((0, 0), (2, 2)).copy_from(&(rzt * ri.transpose() * rj));
                    to[(2, 2)] = 1.0;
                    (from, to)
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
                    (from, to)
                }
                _ => unreachable!(),
            }
        }

        pub(super) fn prior_jacobian(xi: &Pose, measurement: Option<&Pose>) -> DMatrix<f64> {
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

        /// `[W J_from, W J_to]` of an edge (a prior: `[W J]`).
        pub(super) fn whitened(e: &GraphEdge, xi: &Pose, xj: &Pose, half: i32) -> Vec<DMatrix<f64>> {
            let white = whitener(&tangent_information(e.information.as_ref().unwrap()), half);
            assert_eq!(white.nrows(), tangent_dim(xi));
            if e.kind == EdgeKind::Prior {
                vec![&white * prior_jacobian(xi, e.measurement.as_ref())]
            } else {
                let (from, to) = between_jacobians(xi, xj, e.measurement.as_ref());
                vec![&white * from, &white * to]
            }
        }

        pub(super) fn assemble(dim: usize, blocks: usize, factors: &[LinearFactor]) -> Result<SparseColMat<usize, f64>, CovarianceError> {
            let n = blocks * dim;
            let mut triplets: Vec<Triplet<usize, usize, f64>> = Vec::new();
            for f in factors {
                for (x, (a, ja)) in f.blocks.iter().enumerate() {
                    for (y, (b, jb)) in f.blocks.iter().enumerate().skip(x) {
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
    }

    use crate::graph::{Information, Keyframe};
    use nalgebra::{Isometry2, Isometry3, Matrix3, Matrix6, Translation3, UnitQuaternion, Vector2, Vector3};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_pose(rng: &mut ChaCha8Rng, spatial: bool) -> Pose {
        let mut t = || rng.random_range(-100.0..100.0);
        if spatial {
            let (x, y, z) = (t(), t(), t());
            let axis = Vector3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
            let angle = rng.random_range(0.0..std::f64::consts::PI);
            let q = UnitQuaternion::from_scaled_axis(axis.normalize() * angle);
            Pose::Spatial(Isometry3::from_parts(Translation3::new(x, y, z), q))
        } else {
            let (x, y) = (t(), t());
            Pose::Planar(Isometry2::new(Vector2::new(x, y), rng.random_range(-3.2..3.2)))
        }
    }

    /// A random positive definite information, of a random scale (from
    /// 1e-6 to 1e8, and at times outside the unscaled band).
    fn random_information(rng: &mut ChaCha8Rng, spatial: bool) -> Information {
        let n = if spatial { 6 } else { 3 };
        let b = DMatrix::from_fn(n, n, |_, _| rng.random_range(-1.0..1.0));
        let scale = if rng.random_bool(0.1) { 1e120 } else { 10f64.powf(rng.random_range(-6.0..8.0)) };
        let m = (b.transpose() * &b + DMatrix::identity(n, n) * 0.1) * scale;
        if spatial {
            Information::Spatial(Box::new(Matrix6::from_column_slice(m.as_slice())))
        } else {
            Information::Planar(Matrix3::from_column_slice(m.as_slice()))
        }
    }

    /// `‖a − b‖_max / ‖b‖_max`.
    fn rel(a: &DMatrix<f64>, b: &DMatrix<f64>) -> f64 {
        (a - b).abs().max() / b.abs().max()
    }

    /// The fixed-size path (tangent information, whitener, Jacobians, their
    /// products) against the former heap computation on random edges: the
    /// same bits everywhere in 2D; in 3D the same information, whitener and
    /// Jacobians, and products `W J` within 1e-15 (relative), since the
    /// heap product of 6×6 matrices went through `matrixmultiply`, whose
    /// kernels fuse multiply-adds on CPUs that have them.
    #[test]
    fn fixed_size_factors_are_the_former_heap_computation() {
        use super::super::lie::{
            between_jacobians_planar, between_jacobians_spatial, prior_jacobian_planar, prior_jacobian_spatial,
        };
        use super::super::scale::{whitener, whitener_fixed};
        let mut rng = ChaCha8Rng::seed_from_u64(2024);
        let mut worst = 0.0f64;
        for case in 0..4000 {
            let spatial = case % 2 == 1;
            let (xi, xj) = (random_pose(&mut rng, spatial), random_pose(&mut rng, spatial));
            let prior = case % 7 == 0;
            let mut e = GraphEdge::new(0, if prior { 0 } else { 1 }, if prior { EdgeKind::Prior } else { EdgeKind::LoopClosure });
            e.information = Some(random_information(&mut rng, spatial));
            // No measurement, one near the estimate, or an unrelated one.
            e.measurement = match case % 3 {
                0 => None,
                _ => Some(random_pose(&mut rng, spatial)),
            };
            let info = e.information.as_ref().unwrap();
            let half = [0, -57, 12][case % 3];
            let omega = former::tangent_information(info);
            assert_eq!(super::super::tangent_information(info), omega);
            let (jf, jt) = former::between_jacobians(&xi, &xj, e.measurement.as_ref());
            let jp = former::prior_jacobian(&xi, e.measurement.as_ref());
            match (&xi, &xj, info, e.measurement.as_ref()) {
                (Pose::Planar(a), Pose::Planar(b), Information::Planar(m), z) => {
                    let z = z.map(|z| match z {
                        Pose::Planar(z) => z,
                        Pose::Spatial(_) => unreachable!(),
                    });
                    let j = between_jacobians_planar(a, b, z);
                    assert_eq!((j.from.as_slice(), j.to.as_slice()), (jf.as_slice(), jt.as_slice()));
                    assert_eq!(prior_jacobian_planar(a, z).as_slice(), jp.as_slice());
                    assert_eq!(whitener_fixed(m, half).as_slice(), whitener(&omega, half).as_slice());
                }
                (Pose::Spatial(a), Pose::Spatial(b), Information::Spatial(m), z) => {
                    let z = z.map(|z| match z {
                        Pose::Spatial(z) => z,
                        Pose::Planar(_) => unreachable!(),
                    });
                    let j = between_jacobians_spatial(a, b, z);
                    assert_eq!((j.from.as_slice(), j.to.as_slice()), (jf.as_slice(), jt.as_slice()));
                    assert_eq!(prior_jacobian_spatial(a, z).as_slice(), jp.as_slice());
                    let w = whitener_fixed(&super::super::lie::tangent_information_spatial(m), half);
                    assert_eq!(w.as_slice(), whitener(&omega, half).as_slice());
                }
                _ => unreachable!(),
            }
            let dim = tangent_dim(&xi);
            let ours = Whitened::of(&e, info, &xi, &xj, half);
            for (k, theirs) in former::whitened(&e, &xi, &xj, half).iter().enumerate() {
                let a = ours.stored(k, dim);
                if spatial {
                    let r = rel(&a, theirs);
                    worst = worst.max(r);
                    assert!(r <= 1e-15, "case {case}, block {k}: {r:e}\n{a}\n{theirs}");
                } else {
                    assert_eq!(a.as_slice(), theirs.as_slice(), "case {case}, block {k}");
                }
            }
        }
        assert!(worst < 1e-15, "{worst:e}");
    }

    /// `assemble` against the former triplets on random factors of one, two
    /// and three blocks, some touching one block twice, over blocks some of
    /// which no factor touches: the same pattern, and each value within
    /// 1e-15 of the sum of its contributions' magnitudes (the two add an
    /// entry's contributions in different orders: the factors', and that
    /// of faer's sort of the triplets). In 2D, where the block products
    /// are nalgebra's bit for bit, every value is exactly the sum of the
    /// products `A_aᵀ A_b` taken in the order of the factors.
    #[test]
    fn assemble_is_the_former_triplet_assembly() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for case in 0..300 {
            let dim = [3, 6][case % 2];
            let blocks = rng.random_range(1..40usize);
            let factors: Vec<LinearFactor> = (0..rng.random_range(0..3 * blocks))
                .map(|_| {
                    let k = rng.random_range(1..4usize);
                    let scale = 10f64.powf(rng.random_range(-3.0..3.0));
                    let blocks = (0..k)
                        .map(|_| {
                            let b = rng.random_range(0..blocks);
                            (b, DMatrix::from_fn(dim, dim, |_, _| scale * rng.random_range(-1.0..1.0)))
                        })
                        .collect();
                    LinearFactor { blocks }
                })
                .collect();
            let ours = assemble(dim, blocks, &factors).unwrap();
            let theirs = former::assemble(dim, blocks, &factors).unwrap();
            assert_eq!(ours.col_ptr(), theirs.col_ptr(), "case {case}");
            assert_eq!(ours.row_idx(), theirs.row_idx(), "case {case}");
            let magnitudes: Vec<LinearFactor> = factors
                .iter()
                .map(|f| LinearFactor { blocks: f.blocks.iter().map(|(b, a)| (*b, a.abs())).collect() })
                .collect();
            let bound = former::assemble(dim, blocks, &magnitudes).unwrap();
            for (i, ((a, b), m)) in ours.val().iter().zip(theirs.val()).zip(bound.val()).enumerate() {
                assert!((a - b).abs() <= 1e-15 * m, "case {case}, entry {i}: {a} vs {b}");
            }
            if dim == 3 {
                // The dense sum in the factors' order.
                let n = blocks * dim;
                let mut dense = DMatrix::zeros(n, n);
                for f in &factors {
                    for (x, (a, ja)) in f.blocks.iter().enumerate() {
                        for (y, (b, jb)) in f.blocks.iter().enumerate().skip(x) {
                            let (lo, hi, m) = if x != y && a == b {
                                (*a, *b, ja.transpose() * jb + jb.transpose() * ja)
                            } else if a <= b {
                                (*a, *b, ja.transpose() * jb)
                            } else {
                                (*b, *a, jb.transpose() * ja)
                            };
                            let mut view = dense.view_mut((lo * dim, hi * dim), (dim, dim));
                            view += m;
                        }
                    }
                }
                for c in 0..n {
                    for (&r, &v) in ours.row_idx_of_col_raw(c).iter().zip(ours.val_of_col(c)) {
                        assert_eq!(v, dense[(r, c)], "case {case}, ({r}, {c})");
                    }
                }
            }
        }
    }

    /// A random graph (a chain with loop closures, in 2D and 3D, with and
    /// without priors) linearized by the fixed-size path against the
    /// former computation: factors as above, `Λ` within 1e-15 of its
    /// largest entry.
    #[test]
    fn random_graphs_linearize_as_before() {
        let mut rng = ChaCha8Rng::seed_from_u64(99);
        for case in 0..60 {
            let spatial = case % 2 == 1;
            let n = rng.random_range(2..30usize);
            let kfs: Vec<Keyframe> =
                (0..n).map(|i| Keyframe { id: i as u64, pose: random_pose(&mut rng, spatial), view_score: 1.0 }).collect();
            let mut edges = Vec::new();
            for i in 1..n {
                edges.push(GraphEdge::new(i - 1, i, EdgeKind::Odometry));
            }
            for _ in 0..n / 2 {
                edges.push(GraphEdge::new(rng.random_range(0..n), rng.random_range(0..n), EdgeKind::LoopClosure));
            }
            // Every third graph has two priors, the first of them (every
            // sixth graph) at times without information: an anchor.
            let mut anchor = None;
            if case % 3 == 0 {
                if case % 6 == 0 {
                    anchor = Some(edges.len());
                }
                edges.push(GraphEdge::new(0, 0, EdgeKind::Prior));
                let k = rng.random_range(0..n);
                edges.push(GraphEdge::new(k, k, EdgeKind::Prior));
            }
            for (k, e) in edges.iter_mut().enumerate() {
                if anchor != Some(k) {
                    e.information = Some(random_information(&mut rng, spatial));
                }
                if rng.random_bool(0.7) {
                    e.measurement = Some(random_pose(&mut rng, spatial));
                }
            }
            let g = PoseGraph::new(kfs.clone(), edges.clone(), n - 1).unwrap();
            let lin = Linearization::new(&g, &vec![true; n]).unwrap();
            let half = lin.scale_exponent / 2;
            let mut former_factors = Vec::new();
            for (k, e) in edges.iter().enumerate() {
                let Some(f) = lin.edge_factor[k] else { continue };
                let white = former::whitened(e, &kfs[e.from].pose, &kfs[e.to].pose, half);
                let ends = if e.kind == EdgeKind::Prior { vec![e.from] } else { vec![e.from, e.to] };
                let blocks: Vec<(usize, DMatrix<f64>)> = ends
                    .iter()
                    .zip(white)
                    .filter_map(|(&i, a)| lin.variable[i].map(|v| (v, a)))
                    .collect();
                let ours = &lin.factors[f];
                assert_eq!(ours.blocks.iter().map(|(b, _)| *b).collect::<Vec<_>>(), blocks.iter().map(|(b, _)| *b).collect::<Vec<_>>());
                for ((_, a), (_, b)) in ours.blocks.iter().zip(&blocks) {
                    if spatial {
                        assert!(rel(a, b) <= 1e-15, "case {case}, edge {k}: {:e}", rel(a, b));
                    } else {
                        assert_eq!(a, b, "case {case}, edge {k}");
                    }
                }
                assert_eq!(f, former_factors.len());
                former_factors.push(LinearFactor { blocks });
            }
            assert_eq!(former_factors.len(), lin.factors.len());
            let theirs = former::assemble(lin.dim, lin.blocks, &former_factors).unwrap();
            assert_eq!(lin.upper.col_ptr(), theirs.col_ptr());
            assert_eq!(lin.upper.row_idx(), theirs.row_idx());
            let max = theirs.val().iter().fold(0.0f64, |m, v| m.max(v.abs()));
            for (a, b) in lin.upper.val().iter().zip(theirs.val()) {
                assert!((a - b).abs() <= 1e-15 * max, "case {case}: {a} vs {b}");
            }
        }
    }

    #[test]
    fn missing_information_is_reported() {
        let kfs = vec![planar(1, 0.0, 0.0, 0.0), planar(2, 1.0, 0.0, 0.0)];
        let g = PoseGraph::new(kfs, vec![GraphEdge::new(0, 1, EdgeKind::Odometry)], 1).unwrap();
        assert_eq!(Linearization::new(&g, &[true, true]).err(), Some(CovarianceError::MissingInformation { edge: 0 }));
    }
}
