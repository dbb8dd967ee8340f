//! Upper bounds on the relative covariance `Σ_-` (Sec. IV-A) without a
//! factorization: the covariance along one path of the graph.
//!
//! **The bound.** Let `Λ` be the (gauge-fixed) information of the whole
//! linearized graph and `Λ_T ≤ Λ` the information of a subset `T` of its
//! between factors that still connects the robot `r` to `v`. For any
//! direction `u`, with `J` the relative-pose Jacobian (`T ≈ J δ_r + δ_v`),
//!
//! ```text
//! uᵀ Σ_- u = uᵀ J Λ⁻¹ Jᵀ u = max_x 2 uᵀ J x − xᵀ Λ x
//!          ≤ max_x 2 uᵀ J x − xᵀ Λ_T x          (Λ ≥ Λ_T)
//! ```
//!
//! Both the between factors and `J δ_r + δ_v` are invariant under the
//! gauge (`δ_i = Ad(x_i⁻¹) ξ`, a common motion of every pose), so the
//! second maximum may be taken with `δ_r = 0`. When `T` is a spanning tree,
//! each `δ_c` is then fixed by its parent's and its own edge's noise: with
//! the edge's whitened residual `A δ_p + B δ_c = n` (`n ~ N(0, I)`, the
//! factor of the same scaled system the planner factors), `δ_c = B⁻¹(n − A
//! δ_p)`, and the maximum is exactly
//!
//! ```text
//! P_r = 0,   P_c = M P_p Mᵀ + B⁻¹ B⁻ᵀ,   M = B⁻¹ A,
//! ```
//!
//! the covariance composed along the tree path, so `Σ_- ≤ P_v` in the
//! Loewner order (an edge stored `c → p` swaps `A` and `B`). Fewer factors,
//! less information, more covariance. It costs `O(d³)` per edge, with no
//! factorization and no fill: `O(E log K + E d³)` time for every keyframe
//! at once, and `O(K d²)` memory.
//!
//! **The tree.** Any spanning tree gives a valid bound; the tightest one per
//! keyframe is the path of least composed covariance. The tree here is
//! grown from the robot in the order of `tr P` (a Dijkstra whose cost is
//! the composed covariance itself, not a sum of edge weights, hence written
//! here rather than with `pathfinding`): each keyframe hangs from the
//! settled neighbour that gives it the smallest `tr P`, so loop closures
//! shorten the paths where they help.
//!
//! **Why it is enough.** `ΔU = det(I + Σ_- Σ_l⁻¹)` (Eq. 6) is monotone in
//! `Σ_-` in the Loewner order, and `R = −c_t l + P_LC ΔU` (Eq. 10) in `ΔU`,
//! so `P_v` bounds `ΔU` and `R_ub` of every candidate before any marginal
//! is computed ([`crate::uncertainty::NeighborDOptimality::new_lazy`]).

use crate::cancel::Cancel;
use crate::covariance::{CovarianceError, Linearization, whitened_blocks};
use crate::graph::{EdgeKind, PoseGraph};
use nalgebra::{DMatrix, SMatrix};
use std::cmp::Reverse;
use std::collections::BinaryHeap;

/// `P_v` of every keyframe (the scaled `2^-k` units of the planner's
/// system, [`Linearization::scale_exponent`]), `None` for keyframes the tree
/// does not reach with a finite covariance (outside the component, or only
/// through edges whose Jacobian cannot be inverted). `None` as a whole soon
/// after `cancel` is set (checked every 1,024 keyframes settled).
pub fn path_covariances(graph: &PoseGraph, lin: &Linearization, in_component: &[bool], cancel: &Cancel) -> Option<Vec<Option<DMatrix<f64>>>> {
    let all: Vec<usize> = (0..graph.keyframes().len()).collect();
    path_covariances_reusing(graph, lin, lin.edge_factor.len(), in_component, &all, cancel)
}

/// [`path_covariances_of`] in the system of `lin`, a linearization of this
/// graph's first `lin_edges` edges at the graph's poses (the whole graph's,
/// or the root of an extension that appended the rest): those edges'
/// whitened Jacobians are read from `lin`'s factors rather than computed
/// again (the same bits: both come from the linearization's fixed-size
/// code), the others computed.
pub fn path_covariances_reusing(
    graph: &PoseGraph,
    lin: &Linearization,
    lin_edges: usize,
    in_component: &[bool],
    targets: &[usize],
    cancel: &Cancel,
) -> Option<Vec<Option<DMatrix<f64>>>> {
    paths(graph, lin.dim, lin.scale_exponent, Some((lin, lin_edges)), in_component, targets, cancel)
}

/// [`path_covariances`] of `targets` only (in that order), for a system of
/// tangent dimension `dim` scaled by `2^scale_exponent`
/// ([`Linearization::scale_exponent`]). Memory: the
/// adjacency (`32` bytes per between edge), `21` bytes per keyframe, and one
/// `d × d` matrix per target and per keyframe on the search's frontier (a
/// settled keyframe that is no target gives its matrix back).
pub fn path_covariances_of(
    graph: &PoseGraph,
    dim: usize,
    scale_exponent: i32,
    in_component: &[bool],
    targets: &[usize],
    cancel: &Cancel,
) -> Option<Vec<Option<DMatrix<f64>>>> {
    paths(graph, dim, scale_exponent, None, in_component, targets, cancel)
}

fn paths(
    graph: &PoseGraph,
    dim: usize,
    scale_exponent: i32,
    held: Option<(&Linearization, usize)>,
    in_component: &[bool],
    targets: &[usize],
    cancel: &Cancel,
) -> Option<Vec<Option<DMatrix<f64>>>> {
    fn pick<const D: usize>(tree: Tree<D>, targets: &[usize]) -> Vec<Option<DMatrix<f64>>> {
        targets
            .iter()
            .map(|&v| tree.get(v).map(|m| DMatrix::from_column_slice(D, D, m.as_slice())))
            .collect()
    }
    let mut keep = vec![false; graph.keyframes().len()];
    for &v in targets {
        if let Some(k) = keep.get_mut(v) {
            *k = true;
        }
    }
    match dim {
        3 => tree::<3>(graph, scale_exponent / 2, held, in_component, &keep, cancel).map(|t| pick(t, targets)),
        6 => tree::<6>(graph, scale_exponent / 2, held, in_component, &keep, cancel).map(|t| pick(t, targets)),
        _ => Some(vec![None; targets.len()]),
    }
}

const NONE: u32 = u32::MAX;

/// The composed covariances kept: `slot[v]` indexes `arena`, or is
/// [`NONE`].
struct Tree<const D: usize> {
    slot: Vec<u32>,
    arena: Vec<SMatrix<f64, D, D>>,
}

impl<const D: usize> Tree<D> {
    fn get(&self, v: usize) -> Option<&SMatrix<f64, D, D>> {
        let s = *self.slot.get(v)?;
        (s != NONE).then(|| &self.arena[s as usize])
    }
}

/// The whitened Jacobians `[A_from, A_to]` of edge `k` held in `lin`'s
/// factors (`k` among its first `lin_edges` edges), when both ends are
/// variables of a system of dimension `D` whitened at half-exponent `half`.
fn held_blocks<const D: usize>(held: Option<(&Linearization, usize)>, half: i32, k: usize) -> Option<[SMatrix<f64, D, D>; 2]> {
    let (lin, lin_edges) = held?;
    if k >= lin_edges || lin.dim != D || lin.scale_exponent / 2 != half {
        return None;
    }
    let f = (*lin.edge_factor.get(k)?)?;
    match lin.factors.get(f)?.blocks.as_slice() {
        [(_, a), (_, b)] if a.len() == D * D && b.len() == D * D => {
            Some([SMatrix::from_column_slice(a.as_slice()), SMatrix::from_column_slice(b.as_slice())])
        }
        _ => None,
    }
}

fn tree<const D: usize>(
    graph: &PoseGraph,
    half: i32,
    held: Option<(&Linearization, usize)>,
    in_component: &[bool],
    keep: &[bool],
    cancel: &Cancel,
) -> Option<Tree<D>> {
    let kfs = graph.keyframes();
    let n = kfs.len();
    let edges = graph.edges();
    if n >= NONE as usize || edges.len() >= NONE as usize {
        // Beyond any request's size; no bound (every candidate refined).
        return Some(Tree { slot: vec![NONE; n], arena: Vec::new() });
    }
    // Adjacency over the between edges inside the component (CSR).
    let usable = |e: &crate::graph::GraphEdge| {
        e.kind != EdgeKind::Prior && e.from != e.to && in_component[e.from] && in_component[e.to] && e.information.is_some()
    };
    let mut offsets = vec![0usize; n + 1];
    for e in edges.iter().filter(|e| usable(e)) {
        offsets[e.from + 1] += 1;
        offsets[e.to + 1] += 1;
    }
    for i in 0..n {
        offsets[i + 1] += offsets[i];
    }
    let mut adjacency = vec![(0u32, 0u32); offsets[n]];
    {
        let mut fill = offsets.clone();
        for (k, e) in edges.iter().enumerate().filter(|(_, e)| usable(e)) {
            adjacency[fill[e.from]] = (e.to as u32, k as u32);
            fill[e.from] += 1;
            adjacency[fill[e.to]] = (e.from as u32, k as u32);
            fill[e.to] += 1;
        }
    }

    let mut tree = Tree::<D> { slot: vec![NONE; n], arena: Vec::new() };
    let mut free: Vec<u32> = Vec::new();
    let mut key = vec![f64::INFINITY; n];
    let mut done = vec![false; n];
    let mut heap = BinaryHeap::new();
    let r = graph.robot();
    if !in_component.get(r).copied().unwrap_or(false) {
        return Some(tree);
    }
    tree.slot[r] = 0;
    tree.arena.push(SMatrix::zeros());
    key[r] = 0.0;
    // Traces are >= 0, and the bits of non-negative doubles sort as the
    // doubles do.
    heap.push(Reverse((0u64, r as u32)));
    let mut settled = 0usize;
    while let Some(Reverse((bits, p))) = heap.pop() {
        let p = p as usize;
        if done[p] || bits != key[p].to_bits() {
            continue;
        }
        done[p] = true;
        settled += 1;
        if settled.is_multiple_of(1024) && cancel.is_cancelled() {
            return None;
        }
        let pp = tree.arena[tree.slot[p] as usize];
        for &(c, k) in &adjacency[offsets[p]..offsets[p + 1]] {
            let (c, e) = (c as usize, &edges[k as usize]);
            if done[c] {
                continue;
            }
            let Some(info) = &e.information else { continue };
            // `W J` of both ends, on the stack: the held factor's blocks,
            // else computed by the same code.
            let blocks = held_blocks::<D>(held, half, k as usize)
                .or_else(|| whitened_blocks::<D>(e, info, &kfs[e.from].pose, &kfs[e.to].pose, half));
            let Some([wf, wt]) = blocks else { continue };
            let (a, b) = if e.from == p { (wf, wt) } else { (wt, wf) };
            let Some(b_inv) = b.try_inverse() else { continue };
            let m = b_inv * a;
            let pc = m * pp * m.transpose() + b_inv * b_inv.transpose();
            // Symmetrize against rounding, as the exact Σ_- is.
            let pc = (pc + pc.transpose()) * 0.5;
            if !pc.iter().all(|x| x.is_finite()) {
                continue;
            }
            let t = pc.trace();
            if t < key[c] {
                key[c] = t;
                if tree.slot[c] == NONE {
                    tree.slot[c] = match free.pop() {
                        Some(s) => s,
                        None => {
                            tree.arena.push(SMatrix::zeros());
                            (tree.arena.len() - 1) as u32
                        }
                    };
                }
                tree.arena[tree.slot[c] as usize] = pc;
                heap.push(Reverse((t.to_bits(), c as u32)));
            }
        }
        // Its neighbours have what they need from it.
        if !keep[p] {
            free.push(tree.slot[p]);
            tree.slot[p] = NONE;
        }
    }
    Some(tree)
}

/// Most keyframes of the local subgraph of [`local_covariances_of`].
pub const LOCAL_KEYFRAMES: usize = 16384;

/// How many keyframes the local subgraph takes in a component of
/// `component` keyframes: a quarter of it, at most [`LOCAL_KEYFRAMES`], and
/// none below 16,384 keyframes, where the exact marginals are cheap enough
/// that a second factorization would cost more than the marginals it
/// saves.
pub fn local_size(component: usize) -> usize {
    if component < 16384 { 0 } else { (component / 4).min(LOCAL_KEYFRAMES) }
}

/// The same bound with a richer subset of factors: every factor among the
/// `max_keyframes` keyframes nearest the robot in graph distance (`N`), loop
/// closures included (priors left out). `Λ_N ≤ Λ` (fewer factors), and
/// `Λ_N` is gauge-free, so with its gauge fixed at the robot
/// `J Λ_N⁺ Jᵀ ≥ Σ_-` for every keyframe of `N` connected to the robot
/// within `N`, by the argument of this module's documentation. Unlike one path,
/// it keeps the loops near the robot, which is where the loop-closure
/// probability (Eq. 9) is not negligible.
///
/// Costs one sparse factorization of at most `max_keyframes · d` unknowns
/// and one forward solve on it per target in `N`: bounded by
/// `max_keyframes`, whatever the graph's size. Returned in the scaled
/// units `2^-k` of the whole graph's system (`k = scale_exponent`);
/// `None` for targets outside `N`, and for all when `N`'s system cannot be
/// factored (then only the path bound applies). `None` as a whole when
/// `cancel` is set.
pub fn local_covariances_of(
    graph: &PoseGraph,
    graph_distance: &[f64],
    targets: &[usize],
    max_keyframes: usize,
    scale_exponent: i32,
    cancel: &Cancel,
) -> Option<Vec<Option<DMatrix<f64>>>> {
    let Some(local) = LocalSubgraph::new(graph, graph_distance, max_keyframes, cancel)? else {
        return Some(vec![None; targets.len()]);
    };
    let mut out = Vec::with_capacity(targets.len());
    for (k, &v) in targets.iter().enumerate() {
        if k.is_multiple_of(256) && cancel.is_cancelled() {
            return None;
        }
        out.push(local.covariance(v, scale_exponent));
    }
    Some(out)
}

/// The factored local subgraph of [`local_covariances_of`], to bound one
/// keyframe at a time: made once (`O(max_keyframes + e)` to copy, one
/// factorization of at most `max_keyframes · d` unknowns), then one
/// forward solve on its small factor per keyframe.
pub struct LocalSubgraph {
    sub: PoseGraph,
    /// Index in `sub` of each keyframe of the graph, or `usize::MAX`.
    index: Vec<usize>,
    connected: Vec<bool>,
    lin: Linearization,
    factor: crate::covariance::SparseCholesky,
    solver: std::sync::Mutex<crate::covariance::RelativeSolver>,
}

impl std::fmt::Debug for LocalSubgraph {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LocalSubgraph").field("keyframes", &self.sub.keyframes().len()).field("lin", &self.lin).finish_non_exhaustive()
    }
}

impl LocalSubgraph {
    /// The subgraph of the `max_keyframes` keyframes nearest the robot;
    /// `Some(None)` when there is none to factor (`max_keyframes` = 0, or
    /// its system cannot be factored), `None` when `cancel` is set.
    pub fn new(graph: &PoseGraph, graph_distance: &[f64], max_keyframes: usize, cancel: &Cancel) -> Option<Option<Self>> {
        if max_keyframes == 0 {
            return Some(None);
        }
        let mut near: Vec<usize> = (0..graph_distance.len()).filter(|&v| graph_distance[v].is_finite()).collect();
        if near.len() > max_keyframes {
            near.select_nth_unstable_by(max_keyframes - 1, |&a, &b| graph_distance[a].total_cmp(&graph_distance[b]).then(a.cmp(&b)));
            near.truncate(max_keyframes);
        }
        // The subgraph as a graph of its own: N's keyframes, the between
        // factors among them, and no prior but an exact anchor at the
        // robot. Dropping N's priors and anchors keeps fewer factors still
        // (a valid bound), and fixing the gauge at the robot makes
        // Σ_rr = Σ_vr = 0, so Σ_- = Σ_vv comes without the cancellation of
        // large absolute covariances that a weak prior would leave.
        let mut index = vec![usize::MAX; graph_distance.len()];
        for (k, &v) in near.iter().enumerate() {
            index[v] = k;
        }
        let Some(&robot) = index.get(graph.robot()).filter(|&&i| i != usize::MAX) else { return Some(None) };
        let kfs = graph.keyframes();
        let keyframes: Vec<crate::graph::Keyframe> = near.iter().map(|&v| kfs[v].clone()).collect();
        let mut edges: Vec<crate::graph::GraphEdge> = graph
            .edges()
            .iter()
            .filter(|e| e.kind != EdgeKind::Prior && e.information.is_some())
            .filter(|e| index[e.from] != usize::MAX && index[e.to] != usize::MAX)
            .map(|e| crate::graph::GraphEdge { from: index[e.from], to: index[e.to], ..e.clone() })
            .collect();
        edges.push(crate::graph::GraphEdge::new(robot, robot, EdgeKind::Prior));
        let Ok(sub) = PoseGraph::new(keyframes, edges, robot) else { return Some(None) };
        if cancel.is_cancelled() {
            return None;
        }
        let connected: Vec<bool> = sub.distances_from_robot().iter().map(|d| d.is_finite()).collect();
        let lin = match Linearization::new_cancellable(&sub, &connected, None, cancel) {
            Ok(lin) => lin,
            Err(CovarianceError::Cancelled) => return None,
            Err(_) => return Some(None),
        };
        // Under the call's deadline and memory budget like the whole
        // graph's: a factor that would end after the deadline, or that the
        // budget refuses, leaves the bounds without the local one (valid,
        // only looser).
        let factor = match lin.factor_cancellable(None, cancel) {
            Ok(f) => f,
            Err(CovarianceError::Cancelled) => return None,
            Err(_) => return Some(None),
        };
        let solver = std::sync::Mutex::new(crate::covariance::RelativeSolver::new(&sub, &lin, &factor));
        Some(Some(Self { sub, index, connected, lin, factor, solver }))
    }

    /// `J Λ_N⁺ Jᵀ` for keyframe `v` of the graph, in the scaled units
    /// `2^-k` of the whole graph's system (`k = scale_exponent`); `None`
    /// outside `N` or when not finite.
    pub fn covariance(&self, v: usize, scale_exponent: i32) -> Option<DMatrix<f64>> {
        let &i = self.index.get(v).filter(|&&i| i != usize::MAX && self.connected[i])?;
        let s = {
            let mut solver = self.solver.lock().unwrap_or_else(|e| e.into_inner());
            solver.relative_scaled(&self.sub, &self.lin, &self.factor, i)
        };
        let shift = self.lin.scale_exponent - scale_exponent;
        let s = if shift == 0 { s } else { s.map(|x| crate::covariance::ldexp(x, shift)) };
        s.iter().all(|x| x.is_finite()).then_some(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::{GraphEdge, Information, Keyframe, Pose};
    use nalgebra::{Isometry2, Matrix3};

    fn kf(id: u64, x: f64, y: f64, theta: f64) -> Keyframe {
        Keyframe { id, pose: Pose::Planar(Isometry2::new(nalgebra::Vector2::new(x, y), theta)), view_score: 1.0 }
    }

    fn odo(from: usize, to: usize, info: [f64; 3]) -> GraphEdge {
        GraphEdge {
            from,
            to,
            kind: EdgeKind::Odometry,
            measurement: None,
            information: Some(Information::Planar(Matrix3::from_diagonal(&nalgebra::Vector3::from(info)))),
        }
    }

    #[test]
    fn composition_along_a_chain_by_hand() {
        // Three planar keyframes on the x axis, 0 → 1 → 2, 1 m apart, all
        // headings 0, zero residuals. Edge information diag(100, 100, 400):
        // covariance diag(0.01, 0.01, 0.0025) per edge. Robot at 0.
        //
        // One edge: B = W · I (the `to` Jacobian is the identity here), so
        // B⁻¹B⁻ᵀ = Ω⁻¹ and P_1 = diag(0.01, 0.01, 0.0025).
        //
        // Second edge: the `from` Jacobian at dt = (1, 0) is
        // [[-1, 0, 0], [0, -1, -1], [0, 0, -1]] (−Rᵀ and −Rᵀ J dt, J dt =
        // (0, 1)), so M = B⁻¹A = −[[1, 0, 0], [0, 1, 1], [0, 0, 1]] and
        // P_2 = M P_1 Mᵀ + Ω⁻¹:
        //   xx = 0.01 + 0.01                          = 0.02
        //   yy = 0.01 + 0.0025 + 0.01                 = 0.0225
        //   yθ = 0.0025,  θθ = 0.0025 + 0.0025        = 0.005
        // the heading uncertainty of the first edge becomes lateral
        // uncertainty over the second's lever arm of 1 m.
        let graph = PoseGraph::new(
            vec![kf(0, 0.0, 0.0, 0.0), kf(1, 1.0, 0.0, 0.0), kf(2, 2.0, 0.0, 0.0)],
            vec![odo(0, 1, [100.0, 100.0, 400.0]), odo(1, 2, [100.0, 100.0, 400.0])],
            0,
        )
        .unwrap();
        let in_component = vec![true; 3];
        let lin = Linearization::new(&graph, &in_component).unwrap();
        let p = path_covariances(&graph, &lin, &in_component, &Cancel::new()).unwrap();
        assert_eq!(p[0].as_ref().unwrap(), &DMatrix::zeros(3, 3));
        let p1 = p[1].as_ref().unwrap();
        let p2 = p[2].as_ref().unwrap();
        let close = |a: f64, b: f64| (a - b).abs() < 1e-15;
        assert!(close(p1[(0, 0)], 0.01) && close(p1[(1, 1)], 0.01) && close(p1[(2, 2)], 0.0025) && close(p1[(1, 2)], 0.0));
        assert!(close(p2[(0, 0)], 0.02), "{p2}");
        assert!(close(p2[(1, 1)], 0.0225), "{p2}");
        assert!(close(p2[(1, 2)], 0.0025) && close(p2[(2, 1)], 0.0025), "{p2}");
        assert!(close(p2[(2, 2)], 0.005), "{p2}");
        assert!(close(p2[(0, 1)], 0.0) && close(p2[(0, 2)], 0.0));
        // On a tree the bound is exact: Σ_- from the factorization agrees.
        let f = lin.factor().unwrap();
        let exact = crate::covariance::relative_covariances(&graph, &lin, &f, &[1, 2]);
        assert!((&exact[1] - p2).abs().max() < 1e-15, "{} vs {p2}", exact[1]);
    }

    #[test]
    fn a_loop_closure_gives_the_cheaper_path_and_still_bounds() {
        // A square 0-1-2-3 with a loop closure 3 → 0: keyframe 3 is one
        // edge from the robot through the closure, three along the
        // odometry. The tree takes the closure. Stored 3 → 0, it is solved
        // for its `from` end: at dt = R_3ᵀ(t_0 − t_3) = (0, −1), its `from`
        // Jacobian is F = −[[1, 0, 1], [0, 1, 0], [0, 0, 1]], and
        // P_3 = F⁻¹ Ω⁻¹ F⁻ᵀ with F⁻¹ = −[[1, 0, −1], [0, 1, 0], [0, 0, 1]]:
        // xx = 0.01 + 0.0025 = 0.0125, yy = 0.01, θθ = 0.0025,
        // xθ = −0.0025 (keyframe 3's heading swings the robot, 1 m away).
        let kfs = vec![kf(0, 0.0, 0.0, 0.0), kf(1, 1.0, 0.0, 0.0), kf(2, 1.0, 1.0, 0.0), kf(3, 0.0, 1.0, 0.0)];
        let mut closure = odo(3, 0, [100.0, 100.0, 400.0]);
        closure.kind = EdgeKind::LoopClosure;
        let edges = vec![odo(0, 1, [100.0, 100.0, 400.0]), odo(1, 2, [100.0, 100.0, 400.0]), odo(2, 3, [100.0, 100.0, 400.0]), closure];
        let graph = PoseGraph::new(kfs, edges, 0).unwrap();
        let in_component = vec![true; 4];
        let lin = Linearization::new(&graph, &in_component).unwrap();
        let p = path_covariances(&graph, &lin, &in_component, &Cancel::new()).unwrap();
        let p3 = p[3].as_ref().unwrap();
        let close = |a: f64, b: f64| (a - b).abs() < 1e-15;
        assert!(close(p3[(0, 0)], 0.0125) && close(p3[(1, 1)], 0.01) && close(p3[(2, 2)], 0.0025), "{p3}");
        assert!(close(p3[(0, 2)], -0.0025) && close(p3[(0, 1)], 0.0) && close(p3[(1, 2)], 0.0), "{p3}");
        // The loop makes the exact marginal smaller: P_v - Σ_- is PSD.
        let f = lin.factor().unwrap();
        let exact = crate::covariance::relative_covariances(&graph, &lin, &f, &[1, 2, 3]);
        for (k, v) in [1usize, 2, 3].into_iter().enumerate() {
            let gap = p[v].as_ref().unwrap() - &exact[k];
            let min_eig = gap.symmetric_eigen().eigenvalues.min();
            assert!(min_eig >= -1e-15, "keyframe {v}: P - Σ_- has eigenvalue {min_eig}");
        }
        assert!(exact[2].trace() < p[2].as_ref().unwrap().trace() - 1e-6, "the loop helps the far corner");
    }

    /// A random graph of `n` keyframes (a chain with a loop closure every
    /// 7th), planar or spatial, with random information; a prior with
    /// information on keyframe 0 when `prior`, else the oldest anchored.
    fn random_graph(seed: u64, n: usize, spatial: bool, prior: bool) -> PoseGraph {
        use nalgebra::{Isometry3, Matrix6, Translation3, UnitQuaternion};
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let kfs: Vec<Keyframe> = (0..n)
            .map(|i| {
                let (x, y, t) = (i as f64 + rng.random_range(-0.3..0.3), rng.random_range(-2.0..2.0), rng.random_range(-3.0..3.0));
                let pose = if spatial {
                    let q = UnitQuaternion::from_euler_angles(rng.random_range(-0.5..0.5), rng.random_range(-0.5..0.5), t);
                    Pose::Spatial(Isometry3::from_parts(Translation3::new(x, y, rng.random_range(-1.0..1.0)), q))
                } else {
                    Pose::Planar(Isometry2::new(nalgebra::Vector2::new(x, y), t))
                };
                Keyframe { id: i as u64, pose, view_score: 1.0 }
            })
            .collect();
        let info = |rng: &mut rand_chacha::ChaCha8Rng| {
            if spatial {
                let a = Matrix6::from_fn(|_, _| rng.random_range(-1.0..1.0));
                Information::Spatial(Box::new(a * a.transpose() + Matrix6::from_diagonal_element(rng.random_range(5.0..500.0))))
            } else {
                let a = Matrix3::from_fn(|_, _| rng.random_range(-1.0..1.0));
                Information::Planar(a * a.transpose() + Matrix3::from_diagonal_element(rng.random_range(5.0..500.0)))
            }
        };
        let mut edges = Vec::new();
        for i in 1..n {
            let mut e = GraphEdge::new(i - 1, i, EdgeKind::Odometry);
            e.information = Some(info(&mut rng));
            edges.push(e);
            if i % 7 == 0 {
                let mut c = GraphEdge::new(i, i / 2, EdgeKind::LoopClosure);
                c.information = Some(info(&mut rng));
                c.measurement = Some(kfs[i / 2].pose.clone());
                edges.push(c);
            }
        }
        if prior {
            let mut p = GraphEdge::new(0, 0, EdgeKind::Prior);
            p.information = Some(info(&mut rng));
            edges.push(p);
        }
        PoseGraph::new(kfs, edges, n - 1).unwrap()
    }

    /// The path bound that reads the held linearization's blocks is the
    /// one that computes them, bit for bit, in 2D and 3D, with the gauge
    /// fixed by a prior or by anchoring the oldest keyframe (whose edges'
    /// factors have one block: computed); an extension's root covers only
    /// the first edges (the others computed).
    #[test]
    fn the_held_blocks_give_the_computed_bound_bit_for_bit() {
        for (seed, spatial, prior) in [(1, false, false), (2, false, true), (3, true, false), (4, true, true)] {
            let graph = random_graph(seed, 60, spatial, prior);
            let in_component = vec![true; 60];
            let lin = Linearization::new(&graph, &in_component).unwrap();
            let all: Vec<usize> = (0..60).collect();
            let computed = path_covariances_of(&graph, lin.dim, lin.scale_exponent, &in_component, &all, &Cancel::new()).unwrap();
            let mut read = 0;
            for k in 0..graph.edges().len() {
                if let Some(b) = held_blocks::<3>(Some((&lin, graph.edges().len())), lin.scale_exponent / 2, k)
                    .map(|[a, b]| [a.as_slice().to_vec(), b.as_slice().to_vec()])
                    .or_else(|| {
                        held_blocks::<6>(Some((&lin, graph.edges().len())), lin.scale_exponent / 2, k)
                            .map(|[a, b]| [a.as_slice().to_vec(), b.as_slice().to_vec()])
                    })
                {
                    read += 1;
                    let e = &graph.edges()[k];
                    let (xi, xj) = (&graph.keyframes()[e.from].pose, &graph.keyframes()[e.to].pose);
                    let info = e.information.as_ref().unwrap();
                    let fresh = if spatial {
                        whitened_blocks::<6>(e, info, xi, xj, lin.scale_exponent / 2).map(|[a, b]| [a.as_slice().to_vec(), b.as_slice().to_vec()])
                    } else {
                        whitened_blocks::<3>(e, info, xi, xj, lin.scale_exponent / 2).map(|[a, b]| [a.as_slice().to_vec(), b.as_slice().to_vec()])
                    };
                    assert_eq!(Some(b), fresh, "seed {seed}, edge {k}");
                }
            }
            assert!(read > 60, "seed {seed}: the held blocks were read ({read})");
            for covered in [graph.edges().len(), graph.edges().len() / 2] {
                let held = path_covariances_reusing(&graph, &lin, covered, &in_component, &all, &Cancel::new()).unwrap();
                for v in 0..60 {
                    let (h, c) = (held[v].as_ref().map(|m| m.as_slice().to_vec()), computed[v].as_ref().map(|m| m.as_slice().to_vec()));
                    assert_eq!(h, c, "seed {seed}, {covered} edges held, keyframe {v}");
                }
                assert!(held.iter().filter(|p| p.is_some()).count() == 60, "seed {seed}: every keyframe bounded");
            }
        }
    }
}
