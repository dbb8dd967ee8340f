//! The linearization and factorization of one graph for the component
//! they were made for, optionally reusing an earlier graph's.

use super::CovarianceError;
use super::cholesky::SparseCholesky;
use super::forward::{EliminationTree, ForwardWorkspace, SparseColumns};
use super::linearize::Linearization;
use crate::cancel::Cancel;
use crate::graph::PoseGraph;

/// The linearization of a graph and its factorization, for the component
/// they were made for.
pub struct Factored {
    pub(super) in_component: Vec<bool>,
    /// The linearized system.
    pub lin: Linearization,
    /// Its factor.
    pub factor: SparseCholesky,
    /// `Y_b = L⁻¹ P E_b` of the variable blocks solves needed, kept while
    /// they total at most [`Factored::column_budget`] bytes: later calls on
    /// this factorization, and on extensions of it, reuse them.
    columns: std::sync::Mutex<Columns>,
    /// The factor's elimination tree, made by the first call that needs it
    /// and shared by the later ones and by extensions.
    tree: std::sync::OnceLock<std::sync::Arc<EliminationTree>>,
}

#[derive(Default)]
struct Columns {
    held: std::collections::HashMap<usize, std::sync::Arc<SparseColumns>>,
    bytes: usize,
}

impl std::fmt::Debug for Factored {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Factored").field("lin", &self.lin).field("factor", &self.factor).finish_non_exhaustive()
    }
}

impl Factored {
    /// Bytes it holds, an upper bound: the factor, the linearization and
    /// the budget of its kept columns.
    pub fn bytes(&self) -> usize {
        // The elimination tree: two words per node at most.
        self.factor.bytes() + self.lin.bytes() + self.column_budget() + 16 * self.lin.blocks * self.lin.dim
    }

    /// The factor's elimination tree ([`SparseCholesky::elimination_tree`]),
    /// made once: `O(nnz(L))` the first time, a reference count after.
    pub fn elimination_tree(&self) -> std::sync::Arc<EliminationTree> {
        self.tree.get_or_init(|| std::sync::Arc::new(self.factor.elimination_tree())).clone()
    }

    /// Bytes of forward-solved columns it keeps at most: half the factor's.
    pub fn column_budget(&self) -> usize {
        self.factor.bytes() / 2
    }

    /// `Y_b = L⁻¹ P E_b` of variable block `b` (`tree` and `ws` of this
    /// factor): the kept one, else solved (and kept within the budget).
    pub(super) fn block_columns(&self, tree: &EliminationTree, b: usize, ws: &mut ForwardWorkspace) -> std::sync::Arc<SparseColumns> {
        if let Some(y) = self.columns.lock().unwrap_or_else(|e| e.into_inner()).held.get(&b) {
            return y.clone();
        }
        let d = self.lin.dim;
        let columns: Vec<usize> = (b * d..(b + 1) * d).collect();
        let y = std::sync::Arc::new(self.factor.forward_columns(tree, &columns, ws));
        let size = 8 * (y.rows.len() + y.values.len()) + 64;
        let mut kept = self.columns.lock().unwrap_or_else(|e| e.into_inner());
        if kept.bytes + size <= self.column_budget() && !kept.held.contains_key(&b) {
            kept.bytes += size;
            kept.held.insert(b, y.clone());
        }
        y
    }
}

/// Linearizes and factors, checking `cancel` in between.
pub fn factored(graph: &PoseGraph, in_component: &[bool], cancel: &Cancel) -> Result<Factored, CovarianceError> {
    factored_reusing(graph, in_component, None, cancel)
}

/// A previous linearization, which of its edges are unchanged, and its
/// factor.
pub(super) type Previous<'a> = (&'a Linearization, &'a dyn Fn(usize) -> bool, &'a SparseCholesky);

/// [`factored`] with [`Linearization::new_reusing`].
/// When `previous` is given, its unchanged edges' factors are copied and,
/// when `Λ` keeps its pattern, its factor's analysis is reused.
pub(super) fn factored_reusing(
    graph: &PoseGraph,
    in_component: &[bool],
    previous: Option<Previous<'_>>,
    cancel: &Cancel,
) -> Result<Factored, CovarianceError> {
    let lin = Linearization::new_cancellable(graph, in_component, previous.map(|(l, u, _)| (l, u)), cancel)?;
    if cancel.is_cancelled() {
        return Err(CovarianceError::Cancelled);
    }
    let factor = lin.factor_cancellable(previous.map(|(_, _, f)| f.analysis().clone()), cancel)?;
    Ok(Factored { in_component: in_component.to_vec(), lin, factor, columns: Default::default(), tree: Default::default() })
}
