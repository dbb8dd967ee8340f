//! The linearization and factorization of one graph, kept across requests
//! on it, and seeded from the graph state it was updated from.

use super::CovarianceError;
use super::cholesky::SparseCholesky;
use super::linearize::Linearization;
use crate::cancel::Cancel;
use crate::graph::PoseGraph;

/// The linearization of a graph and its factorization, for the component
/// they were made for.
pub struct Factored {
    in_component: Vec<bool>,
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

/// A previous linearization, which of its edges are unchanged, and its
/// factor.
type Previous<'a> = (&'a Linearization, &'a dyn Fn(usize) -> bool, &'a SparseCholesky);

/// [`factored`] with [`Linearization::new_reusing`].
/// When `previous` is given, its unchanged edges' factors are copied and,
/// when `Λ` keeps its pattern, its factor's analysis is reused.
fn factored_reusing(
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

#[cfg(test)]
mod tests {
    use super::*;
    use super::super::test_support::{planar, square};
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
}
