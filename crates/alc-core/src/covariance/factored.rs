//! The linearization and factorization of one graph for the component
//! they were made for, optionally reusing an earlier graph's.

use super::CovarianceError;
use super::cholesky::SparseCholesky;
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
}

impl std::fmt::Debug for Factored {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Factored").field("lin", &self.lin).field("factor", &self.factor).finish_non_exhaustive()
    }
}

impl Factored {
    /// Bytes it holds: the factor and the linearization.
    pub fn bytes(&self) -> usize {
        self.factor.bytes() + self.lin.bytes()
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
    let lin = Linearization::new_reusing(graph, in_component, previous.map(|(l, u, _)| (l, u)))?;
    if cancel.is_cancelled() {
        return Err(CovarianceError::Cancelled);
    }
    let factor = lin.factor_cancellable(previous.map(|(_, _, f)| f.analysis().clone()), cancel)?;
    Ok(Factored { in_component: in_component.to_vec(), lin, factor })
}
