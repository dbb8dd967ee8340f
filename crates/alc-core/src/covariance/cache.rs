//! The linearization and factorization of one graph, kept across requests
//! on it, and seeded from the graph state it was updated from: a state
//! made by appending keyframes and edges extends its base's factorization
//! ([`super::incremental`]), one whose poses moved is factored again with
//! the factors of the edges that did not move.

use super::CovarianceError;
use super::factored::{Factored, factored, factored_reusing};
use super::incremental::{Extended, Refactor};
use super::linearize::Linearization;
use crate::cancel::Cancel;
use crate::graph::PoseGraph;
use std::sync::Arc;

/// A graph's factorization as a cache holds it: its own, or an extension
/// of an earlier graph's ([`Extended`]).
#[derive(Clone, Debug)]
pub enum Factorization {
    /// Linearized and factored for this graph.
    Full(Arc<Factored>),
    /// The factorization of the graph it was appended to, extended by the
    /// appended keyframes and edges.
    Extended(Arc<Extended>),
}

impl Factorization {
    fn in_component(&self) -> &[bool] {
        match self {
            Factorization::Full(f) => &f.in_component,
            Factorization::Extended(x) => &x.in_component,
        }
    }

    /// Bytes it holds (an extension counts its root's).
    pub fn bytes(&self) -> usize {
        match self {
            Factorization::Full(f) => f.bytes(),
            Factorization::Extended(x) => x.bytes(),
        }
    }

    /// The linearization it holds and how many of the graph's first edges
    /// it covers, at the graph's poses: a full factorization's own (every
    /// edge), an extension's root's (the edges the root had).
    pub fn linearization(&self) -> (&Linearization, usize) {
        match self {
            Factorization::Full(f) => (&f.lin, f.lin.edge_factor.len()),
            Factorization::Extended(x) => (&x.root.lin, x.root_edges.min(x.root.lin.edge_factor.len())),
        }
    }

    /// Tangent dimension, 3 or 6.
    pub fn dim(&self) -> usize {
        match self {
            Factorization::Full(f) => f.lin.dim,
            Factorization::Extended(x) => x.dim(),
        }
    }

    /// [`Linearization::scale_exponent`] of the system.
    pub fn scale_exponent(&self) -> i32 {
        match self {
            Factorization::Full(f) => f.lin.scale_exponent,
            Factorization::Extended(x) => x.scale_exponent(),
        }
    }

    /// The extension, when it is one.
    pub fn extended(&self) -> Option<&Arc<Extended>> {
        match self {
            Factorization::Extended(x) => Some(x),
            Factorization::Full(_) => None,
        }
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
    held: std::sync::Mutex<Option<Factorization>>,
    seed: Option<Seed>,
}

/// What a graph made by an update of another can take from the other's
/// factorization, through the last graph that was factored in full (the
/// *root*: the base itself, or the root the base's extension extends):
/// an extension of the root's factorization when the update only
/// appended, else the factors of the root's edges whose ends did not move.
/// Weak: it never keeps the root's factorization alive once the caches
/// holding it let it go.
struct Seed {
    root: std::sync::Weak<Factored>,
    /// The root's keyframes (by index, the same in the new graph) whose
    /// pose changed.
    moved: Vec<bool>,
    /// The root's edges: the new graph's first ones.
    edges: usize,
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
    ///
    /// When the update only appended keyframes and edges, the new graph's
    /// factorization extends the base's (or, when the base's is itself an
    /// extension, its root's) instead of factoring again, unless
    /// [`Extended::new`] says otherwise (a moved keyframe of the root's
    /// component, a new prior, too many appended blocks, conditioning).
    pub fn updated_from(max_bytes: usize, base: &FactorCache, moved: Vec<bool>, base_edges: usize) -> Self {
        let held = base.held.lock().unwrap_or_else(|e| e.into_inner()).clone();
        let seed = held.map(|h| match h {
            Factorization::Full(f) => Seed { root: Arc::downgrade(&f), moved, edges: base_edges },
            Factorization::Extended(x) => {
                // No keyframe of the root's component moved up to the base
                // (or the base would have been factored afresh).
                let mut moved = moved;
                moved.truncate(x.root_keyframes);
                Seed { root: Arc::downgrade(&x.root), moved, edges: x.root_edges }
            }
        });
        Self { max_bytes, held: std::sync::Mutex::new(None), seed }
    }

    /// Bytes of the factorization held, if any.
    pub fn held_bytes(&self) -> Option<usize> {
        self.held.lock().unwrap_or_else(|e| e.into_inner()).as_ref().map(|f| f.bytes())
    }

    /// The factorization held, if any.
    pub fn held(&self) -> Option<Factorization> {
        self.held.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }

    /// The factorization for `in_component`: the held one when it was made
    /// for the same component, else computed (and kept when small enough;
    /// two calls that miss at once both compute, and the later one is
    /// kept): an extension of the seed's root when the graph only appends
    /// to it, else factored with what the root's linearization gives.
    /// `cancel` is checked between the steps.
    pub fn get_or_compute(
        &self,
        graph: &PoseGraph,
        in_component: &[bool],
        cancel: &Cancel,
    ) -> Result<Factorization, CovarianceError> {
        let held = self.held.lock().unwrap_or_else(|e| e.into_inner()).clone();
        if let Some(f) = held.filter(|f| f.in_component() == in_component) {
            return Ok(f);
        }
        let root = self.seed.as_ref().and_then(|s| s.root.upgrade().map(|r| (s, r)));
        let f = match &root {
            Some((seed, r)) => match extend(seed, r, graph, in_component, cancel) {
                Ok(x) => Factorization::Extended(Arc::new(x)),
                Err(Err(e)) => return Err(e),
                Err(Ok(_)) => {
                    let edges = graph.edges();
                    let unchanged = |k: usize| k < seed.edges && !seed.moved[edges[k].from] && !seed.moved[edges[k].to];
                    Factorization::Full(Arc::new(factored_reusing(graph, in_component, Some((&r.lin, &unchanged, &r.factor)), cancel)?))
                }
            },
            None => Factorization::Full(Arc::new(factored(graph, in_component, cancel)?)),
        };
        if f.bytes() <= self.max_bytes {
            *self.held.lock().unwrap_or_else(|e| e.into_inner()) = Some(f.clone());
        }
        Ok(f)
    }
}

/// [`Extended::new`] from the seed's root, unless a keyframe of the root's
/// component moved.
fn extend(
    seed: &Seed,
    root: &Arc<Factored>,
    graph: &PoseGraph,
    in_component: &[bool],
    cancel: &Cancel,
) -> Result<Extended, Result<Refactor, CovarianceError>> {
    if seed.moved.iter().zip(&root.in_component).any(|(&m, &c)| m && c) {
        return Err(Ok(Refactor::Relinearized));
    }
    Extended::new(root, seed.moved.len(), seed.edges, graph, in_component, cancel)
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
        let full = |f: Factorization| match f {
            Factorization::Full(f) => f,
            Factorization::Extended(x) => panic!("an extension: {x:?}"),
        };
        let held = full(base.get_or_compute(&g, &[true; 4], &cancel).unwrap());
        let mut kfs = g.keyframes().to_vec();
        kfs[2] = planar(12, 2.2, 1.9, 3.0);
        let moved = PoseGraph::new(kfs.clone(), g.edges().to_vec(), 2).unwrap();
        let mut which = vec![false; 4];
        which[2] = true;
        let update = FactorCache::updated_from(usize::MAX, &base, which.clone(), 4);
        let got = full(update.get_or_compute(&moved, &[true; 4], &cancel).unwrap());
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
        let got = full(update.get_or_compute(&closed, &[true; 4], &cancel).unwrap());
        assert!(!std::sync::Arc::ptr_eq(got.factor.analysis(), held.factor.analysis()));
        assert_eq!(got.factor.values, factored(&closed, &[true; 4], &cancel).unwrap().factor.values);
    }
}
