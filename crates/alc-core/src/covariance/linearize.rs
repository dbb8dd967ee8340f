//! Linearization of the pose graph at the current estimate: one whitened
//! factor per edge of the robot's component, the gauge fixed by its priors
//! (or its oldest keyframe), and the assembly of `Λ = Σ Aᵀ A`.

use super::CovarianceError;
use super::cholesky::{CholeskyAnalysis, FactorError, SparseCholesky};
use super::lie::{between_jacobians, prior_jacobian, tangent_dim, tangent_information};
use super::metis::{self, NESTED_DISSECTION_FROM_BLOCKS};
use super::scale::{scale_exponent, whitener};
use crate::cancel::Cancel;
use crate::graph::{EdgeKind, PoseGraph};
use faer::sparse::{SparseColMat, Triplet};
use nalgebra::DMatrix;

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
        metis::nested_dissection(n, self.dim, neighbours)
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
    /// Before the numeric factorization, the factor's bytes
    /// ([`CholeskyAnalysis::numeric_bytes`]) are reserved through
    /// [`Cancel::reserve`]: [`CovarianceError::OutOfMemory`] when refused.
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
        // The factor's size is known now: reserved from the caller's budget
        // before it is allocated.
        SparseCholesky::factor_reserving(&self.upper, analysis, &|bytes| cancel.reserve(bytes)).map_err(|e| self.factor_error(e))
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

    #[test]
    fn missing_information_is_reported() {
        let kfs = vec![planar(1, 0.0, 0.0, 0.0), planar(2, 1.0, 0.0, 0.0)];
        let g = PoseGraph::new(kfs, vec![GraphEdge::new(0, 1, EdgeKind::Odometry)], 1).unwrap();
        assert_eq!(Linearization::new(&g, &[true, true]).err(), Some(CovarianceError::MissingInformation { edge: 0 }));
    }
}
