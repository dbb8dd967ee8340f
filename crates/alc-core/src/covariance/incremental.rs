//! A held factorization extended by appended keyframes and edges, without
//! factoring again: what a robot's next call costs after its SLAM added a
//! keyframe or a loop closure.
//!
//! **The system.** The base (the *root*) is `Λ₀ = L Lᵀ` over its variable
//! blocks `o`. The update appends variable blocks `n` (new keyframes) and
//! whitened factors with stacked rows `A = [A_o A_n]` (`m` rows; `A_o` over
//! the base blocks `T` they touch). The new information is
//! `Λ = [[Λ₀ + A_oᵀA_o, A_oᵀA_n], [A_nᵀA_o, A_nᵀA_n]]`. With
//! `C = A_nᵀA_n` (positive definite when every new keyframe is tied to the
//! base by new factors), eliminating `n` first gives the marginal
//! information of `o`, `S = Λ₀ + A_oᵀ Q A_o` with the projector
//! `Q = I − A_n C⁻¹ A_nᵀ`. With `H = AᵀA` over `(T, n)`,
//! `A_oᵀ Q A_o = H_oo − H_on C⁻¹ H_no` (a `|T| d` square, never a matrix
//! with a row per appended factor), positive semidefinite, of rank at most
//! `m − dim n`: `S = Λ₀ + WᵀW` with `W = diag(√λ) Vᵀ` over its positive
//! eigenvalues. A keyframe appended with only its odometry gives `W`
//! empty: the base's marginals do not change. Each loop closure adds at
//! most `d` rows to `W`. Then, with
//! `Z = Λ₀⁻¹` (solved from the root's factor, never formed):
//!
//! * `Σ_oo = S⁻¹ = Z − Z Wᵀ K⁻¹ W Z`, `K = I + W Z Wᵀ` (Woodbury; `K` is
//!   `w × w`, symmetric positive definite);
//! * `Σ_no = G Σ_oo` with `G = −C⁻¹ A_nᵀ A_o` (the new keyframes' mean
//!   given the old ones), and `Σ_nn = C⁻¹ + G Σ_oo Gᵀ`.
//!
//! `Z` is never formed, nor any of its columns: with `P Λ₀ Pᵀ = L Lᵀ`,
//! `Z_ab = Y_aᵀ Y_b` for `Y_a = L⁻¹ P E_a`, whose non-zeros lie on the
//! path from `a`'s columns to the root of the elimination tree (as in
//! [`super::RelativeSolver`]). The extension solves `Y_T` once; each
//! keyframe asked for costs its own `Y_v` and dot products with `Y_T`.
//!
//! **Exactness.** The result is the fresh factorization's up to rounding:
//! the Woodbury correction cancels at most a factor `κ = λ_max(K)` of `Z`
//! (`S⁻¹ ⪰ Z / κ`), so its relative rounding error is about `κ` times the
//! unit roundoff. [`MAX_CAPACITANCE`] bounds `κ`; beyond it, as beyond
//! [`MAX_EXTENSION_BLOCKS`] new blocks or [`MAX_TOUCHED_BLOCKS`] touched
//! ones, the graph is factored afresh and becomes the next root. Every
//! extension is computed from its root, never from another extension, so
//! errors do not accumulate along a sequence of updates.

use super::CovarianceError;
use super::factored::Factored;
use super::forward::{EliminationTree, ForwardWorkspace, SparseColumns};
use super::lie::{between_jacobians, tangent_dim, tangent_information};
use super::scale::{UNSCALED_INFORMATION, scale_exponent, whitener};
use crate::cancel::Cancel;
use crate::graph::{EdgeKind, PoseGraph};
use nalgebra::DMatrix;
use std::sync::Arc;

/// Most variable blocks an extension appends to its root (keyframes added
/// since the last factorization); beyond, the graph is factored afresh.
/// The extension's dense algebra costs `O((MAX_EXTENSION_BLOCKS · d)³)`.
pub const MAX_EXTENSION_BLOCKS: usize = 64;

/// Most base blocks the appended factors may touch: each keyframe's
/// marginal costs dot products with the `|T| · d` columns of `Y_T`.
pub const MAX_TOUCHED_BLOCKS: usize = 16;

/// Largest `κ = λ_max(I + W Z Wᵀ)` an extension accepts: `2^20`, so that
/// the Woodbury correction keeps a relative error near `2^20` unit
/// roundoffs (about `2e-10`).
pub const MAX_CAPACITANCE: f64 = 1048576.0;

/// The factorization of a graph made from its root's by appending keyframes
/// and edges (see the module's documentation).
pub struct Extended {
    pub(super) root: Arc<Factored>,
    pub(super) in_component: Vec<bool>,
    /// The root's keyframes and edges: the first ones of this graph.
    pub(super) root_keyframes: usize,
    pub(super) root_edges: usize,
    dim: usize,
    scale_exponent: i32,
    /// Variable block of each keyframe: the root's, then the new ones from
    /// `root_blocks` on.
    variable: Vec<Option<usize>>,
    root_blocks: usize,
    new_blocks: usize,
    /// `T`, ascending, and each base block's position in it.
    touched: Vec<usize>,
    position: std::collections::HashMap<usize, usize>,
    /// `Y_T = L⁻¹ P E_T` on its rows.
    y_t: Indexed,
    /// The root's elimination tree.
    tree: std::sync::Arc<EliminationTree>,
    /// `Z_TT`, `W` (`w × |T|d`), `P = W Z_TT`, `K⁻¹`.
    z_tt: DMatrix<f64>,
    w: DMatrix<f64>,
    p: DMatrix<f64>,
    k_inv: DMatrix<f64>,
    /// `Σ_TT = S⁻¹` on `T`.
    s_tt: DMatrix<f64>,
    /// `G` (`new·d × |T|d`) and `C⁻¹`.
    g: DMatrix<f64>,
    c_inv: DMatrix<f64>,
    capacitance: f64,
}

impl std::fmt::Debug for Extended {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Extended")
            .field("root_blocks", &self.root_blocks)
            .field("new_blocks", &self.new_blocks)
            .field("touched", &self.touched.len())
            .field("rank", &self.w.nrows())
            .field("capacitance", &self.capacitance)
            .finish_non_exhaustive()
    }
}

/// Why a graph cannot be an extension of a root: it is factored afresh.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Refactor {
    /// A keyframe of the root's component moved (relinearization), or the
    /// component of the root's keyframes changed.
    Relinearized,
    /// The gauge changed: a new prior, or another anchored keyframe.
    Gauge,
    /// The information's scale moved out of the root's
    /// ([`super::Linearization::scale_exponent`]).
    Scale,
    /// More than [`MAX_EXTENSION_BLOCKS`] new blocks or
    /// [`MAX_TOUCHED_BLOCKS`] touched ones.
    Size,
    /// A new keyframe is not tied to the base by the new factors
    /// (`C` singular), or an edge lacks information.
    Unconstrained,
    /// `κ` above [`MAX_CAPACITANCE`].
    Conditioning,
}

impl Extended {
    /// Bytes it holds: its root's factorization (kept alive by it), the
    /// solved columns and the dense blocks.
    pub fn bytes(&self) -> usize {
        let dense = [&self.z_tt, &self.w, &self.p, &self.k_inv, &self.s_tt, &self.g, &self.c_inv];
        self.root.bytes()
            + dense.iter().map(|m| 8 * m.len()).sum::<usize>()
            + self.y_t.bytes()
            + 16 * self.tree.parent.len()
            + 16 * self.variable.len()
            + 8 * self.in_component.len()
    }

    /// Tangent dimension, 3 or 6.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// The root's [`super::Linearization::scale_exponent`], which is this
    /// graph's too.
    pub fn scale_exponent(&self) -> i32 {
        self.scale_exponent
    }

    /// Blocks appended since the root was factored.
    pub fn new_blocks(&self) -> usize {
        self.new_blocks
    }

    /// Rows of `W`: `d` per appended factor beyond those that tie the new
    /// keyframes (each loop closure's).
    pub fn rank(&self) -> usize {
        self.w.nrows()
    }

    /// `κ = λ_max(I + W Z Wᵀ)`, 1 when `W` is empty.
    pub fn capacitance(&self) -> f64 {
        self.capacitance
    }

    /// `graph`, made from `root`'s graph (its first `root_keyframes`
    /// keyframes and `root_edges` edges, none of them moved within the
    /// root's component) by appending keyframes and edges, as an
    /// extension of `root`'s factorization; `Err(Ok(why))` when it must be
    /// factored afresh, `Err(Err(Cancelled))` when `cancel` is set.
    /// Costs `O(K + E)` checks, the forward solve of `Y_T` along its
    /// elimination-tree path, and dense algebra in the appended rows and
    /// blocks.
    pub fn new(
        root: &Arc<Factored>,
        root_keyframes: usize,
        root_edges: usize,
        graph: &PoseGraph,
        in_component: &[bool],
        cancel: &Cancel,
    ) -> Result<Self, Result<Refactor, CovarianceError>> {
        let lin = &root.lin;
        let d = lin.dim;
        let kfs = graph.keyframes();
        let edges = graph.edges();
        if kfs.len() < root_keyframes
            || edges.len() < root_edges
            || in_component.len() != kfs.len()
            || in_component[..root_keyframes] != root.in_component[..]
            || tangent_dim(&kfs[graph.robot()].pose) != d
        {
            return Err(Ok(Refactor::Relinearized));
        }
        // The gauge, by Linearization's rule: the priors of the component,
        // else its oldest keyframe.
        let mut anchored = vec![false; kfs.len()];
        let mut has_prior = false;
        for (k, e) in edges.iter().enumerate() {
            if e.kind == EdgeKind::Prior && in_component[e.from] {
                if k >= root_edges {
                    return Err(Ok(Refactor::Gauge));
                }
                has_prior = true;
                if e.information.is_none() {
                    anchored[e.from] = true;
                }
            }
        }
        if !has_prior && let Some(i) = (0..kfs.len()).filter(|&i| in_component[i]).min_by_key(|&i| kfs[i].id) {
            anchored[i] = true;
        }
        if (0..root_keyframes).any(|i| in_component[i] && anchored[i] != lin.variable[i].is_none())
            || (root_keyframes..kfs.len()).any(|i| in_component[i] && anchored[i])
        {
            return Err(Ok(Refactor::Gauge));
        }
        let mut variable = lin.variable.clone();
        let root_blocks = lin.blocks;
        let mut new_blocks = 0;
        for &c in &in_component[root_keyframes..] {
            variable.push(c.then(|| {
                new_blocks += 1;
                root_blocks + new_blocks - 1
            }));
        }
        if new_blocks > MAX_EXTENSION_BLOCKS {
            return Err(Ok(Refactor::Size));
        }
        // The appended factors, whitened at the root's scale.
        let half = lin.scale_exponent / 2;
        let mut factors: Vec<Vec<(usize, DMatrix<f64>)>> = Vec::new();
        let mut new_max = 0.0f64;
        for e in &edges[root_edges..] {
            if !in_component[e.from] || !in_component[e.to] {
                continue;
            }
            let Some(info) = &e.information else { return Err(Ok(Refactor::Unconstrained)) };
            let omega = tangent_information(info);
            new_max = omega.diagonal().iter().fold(new_max, |m, &x| m.max(x));
            let white = whitener(&omega, half);
            let jac = between_jacobians(&kfs[e.from].pose, &kfs[e.to].pose, e.measurement.as_ref());
            let mut blocks = Vec::with_capacity(2);
            if let Some(a) = variable[e.from] {
                blocks.push((a, &white * jac.from));
            }
            if let Some(b) = variable[e.to] {
                blocks.push((b, &white * jac.to));
            }
            if !blocks.is_empty() {
                factors.push(blocks);
            }
        }
        // The scale is the largest information's: unchanged when the root
        // was unscaled and no new edge is above the band, else recomputed.
        let unchanged_scale = if lin.scale_exponent == 0 && new_max <= *UNSCALED_INFORMATION.end() {
            true
        } else {
            let all = edges
                .iter()
                .filter(|e| in_component[e.from] && in_component[e.to])
                .filter_map(|e| e.information.as_ref())
                .map(|info| tangent_information(info).diagonal().iter().fold(0.0f64, |m, &x| m.max(x)))
                .fold(0.0f64, f64::max);
            scale_exponent(all) == lin.scale_exponent
        };
        if !unchanged_scale {
            return Err(Ok(Refactor::Scale));
        }
        let mut touched: Vec<usize> = factors.iter().flatten().map(|(b, _)| *b).filter(|&b| b < root_blocks).collect();
        touched.sort_unstable();
        touched.dedup();
        if touched.len() > MAX_TOUCHED_BLOCKS {
            return Err(Ok(Refactor::Size));
        }
        if cancel.is_cancelled() {
            return Err(Err(CovarianceError::Cancelled));
        }
        let position: std::collections::HashMap<usize, usize> = touched.iter().enumerate().map(|(i, &b)| (b, i)).collect();
        let td = touched.len() * d;
        let nd = new_blocks * d;
        // X = Z E_T, one solve.
        let tree = root.elimination_tree();
        let mut ws = ForwardWorkspace::new(root.lin.blocks * d);
        let y_t = Indexed::new(root.factor.forward_columns(&tree, &block_columns(&touched, d), &mut ws), root.lin.blocks * d);
        let z_tt = y_t.y.gram();
        // H = AᵀA over (T, n), from each factor's blocks: O(factors · d³),
        // never a matrix with a row per appended factor.
        let size = td + nd;
        let column = |b: usize| if b < root_blocks { position[&b] * d } else { td + (b - root_blocks) * d };
        let mut h = DMatrix::<f64>::zeros(size, size);
        for blocks in &factors {
            for (a, ja) in blocks {
                for (b, jb) in blocks {
                    let mut target = h.view_mut((column(*a), column(*b)), (d, d));
                    target += ja.transpose() * jb;
                }
            }
        }
        let h = symmetric(h);
        let (h_oo, h_on, c) = (h.view((0, 0), (td, td)), h.view((0, td), (td, nd)), h.view((td, td), (nd, nd)).into_owned());
        let c_inv = if nd == 0 {
            DMatrix::zeros(0, 0)
        } else {
            let Some(c_chol) = c.cholesky() else { return Err(Ok(Refactor::Unconstrained)) };
            symmetric(c_chol.inverse())
        };
        let g = -(&c_inv * h_on.transpose());
        // S − Λ₀ = A_oᵀ Q A_o = H_oo − H_on C⁻¹ H_no, positive semidefinite,
        // = WᵀW with W = diag(√λ) Vᵀ over its positive eigenvalues (zero,
        // up to rounding, for keyframes appended with their odometry only).
        let schur = symmetric(h_oo + h_on * &g);
        let scale = h_oo.abs().max();
        let eig = schur.symmetric_eigen();
        let kept: Vec<usize> = (0..td).filter(|&i| eig.eigenvalues[i] > 1e-13 * scale).collect();
        let mut w = DMatrix::zeros(kept.len(), td);
        for (r, &i) in kept.iter().enumerate() {
            let root_lambda = eig.eigenvalues[i].sqrt();
            for c in 0..td {
                w[(r, c)] = root_lambda * eig.eigenvectors[(c, i)];
            }
        }
        let p = &w * &z_tt;
        let k = DMatrix::identity(w.nrows(), w.nrows()) + &p * w.transpose();
        let k = (&k + k.transpose()) * 0.5;
        let capacitance = if k.nrows() == 0 { 1.0 } else { k.clone().symmetric_eigenvalues().max() };
        if capacitance.is_nan() || capacitance > MAX_CAPACITANCE {
            return Err(Ok(Refactor::Conditioning));
        }
        let Some(k_chol) = k.cholesky() else { return Err(Ok(Refactor::Conditioning)) };
        let k_inv = k_chol.inverse();
        let k_inv = (&k_inv + k_inv.transpose()) * 0.5;
        let s_tt = &z_tt - p.transpose() * &k_inv * &p;
        let s_tt = (&s_tt + s_tt.transpose()) * 0.5;
        Ok(Self {
            root: root.clone(),
            in_component: in_component.to_vec(),
            root_keyframes,
            root_edges,
            dim: d,
            scale_exponent: lin.scale_exponent,
            variable,
            root_blocks,
            new_blocks,
            touched,
            position,
            y_t,
            tree,
            z_tt,
            w,
            p,
            k_inv,
            s_tt,
            g,
            c_inv,
            capacitance,
        })
    }
}

/// The columns of variable blocks `blocks`.
fn block_columns(blocks: &[usize], d: usize) -> Vec<usize> {
    blocks.iter().flat_map(|&b| (0..d).map(move |k| b * d + k)).collect()
}

/// Forward-solved columns with the position of each of their rows, for dot
/// products with other columns of the same factor.
struct Indexed {
    y: SparseColumns,
    /// Index in `y.rows` of each permuted row, or `u32::MAX`.
    at: Vec<u32>,
}

impl Indexed {
    fn new(y: SparseColumns, n: usize) -> Self {
        let mut at = vec![u32::MAX; n];
        for (i, &r) in y.rows.iter().enumerate() {
            at[r] = i as u32;
        }
        Self { y, at }
    }

    fn bytes(&self) -> usize {
        8 * (self.y.rows.len() + self.y.values.len()) + 4 * self.at.len()
    }

    /// `xᵀ Y` (`x.ncols × y.ncols`): `Z` between `x`'s columns and these.
    fn dots(&self, x: &SparseColumns) -> DMatrix<f64> {
        let (lx, ly) = (x.rows.len(), self.y.rows.len());
        let mut out = DMatrix::zeros(x.ncols, self.y.ncols);
        for (i, &r) in x.rows.iter().enumerate() {
            let j = self.at[r];
            if j == u32::MAX {
                continue;
            }
            let j = j as usize;
            for c in 0..self.y.ncols {
                let yc = self.y.values[c * ly + j];
                if yc != 0.0 {
                    for a in 0..x.ncols {
                        out[(a, c)] += x.values[a * lx + i] * yc;
                    }
                }
            }
        }
        out
    }
}

/// `2^-k Σ_-` between the robot and one keyframe at a time, from an
/// extension: [`super::RelativeSolver`]'s counterpart.
///
/// Made once per call: the robot's `Y_r` when it is a base keyframe
/// outside `T` (one forward solve along its path) and its blocks of `Σ`.
/// Then each base keyframe `v` costs one forward solve along its path, dot
/// products with `Y_T` over it, and `O((|T| d + w)² d)`; each appended
/// one `O((new · d)² d)`.
pub struct ExtendedSolver {
    ext: Arc<Extended>,
    robot: Robot,
    ws: ForwardWorkspace,
}

impl std::fmt::Debug for ExtendedSolver {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ExtendedSolver").field("ext", &self.ext).finish_non_exhaustive()
    }
}

enum Robot {
    /// Anchored or outside the component: zero covariance.
    Fixed,
    /// A base block: how `Z_{v r}` is found (its position in `T`, or its
    /// own `Y_r`), `Σ_rr`, `b_r = W Z_{T r}` and `Σ_{T r}`.
    Base { z: BaseColumns, sigma_rr: DMatrix<f64>, b: DMatrix<f64>, sigma_tr: DMatrix<f64> },
    /// An appended block `j` (from 0): its rows of `G`, and `Σ_rr`.
    New { j: usize, g: DMatrix<f64>, sigma_rr: DMatrix<f64> },
}

enum BaseColumns {
    /// The robot's block is the `i`-th of `T`.
    InT(usize),
    /// Its own forward solve.
    Own(Indexed),
}

impl ExtendedSolver {
    /// The solver for `ext` with the robot of `graph`.
    pub fn new(ext: Arc<Extended>, graph: &PoseGraph) -> Self {
        let d = ext.dim;
        let mut ws = ForwardWorkspace::new(ext.root_blocks * d);
        let robot = match ext.variable[graph.robot()] {
            None => Robot::Fixed,
            Some(b) if b >= ext.root_blocks => {
                let j = b - ext.root_blocks;
                let g = ext.g.rows(j * d, d).into_owned();
                let sigma_rr = ext.c_inv.view((j * d, j * d), (d, d)) + &g * &ext.s_tt * g.transpose();
                Robot::New { j, g, sigma_rr: symmetric(sigma_rr) }
            }
            Some(b) => {
                let (z, z_rr, z_tr) = match ext.position.get(&b) {
                    Some(&i) => (BaseColumns::InT(i), ext.z_tt.view((i * d, i * d), (d, d)).into_owned(), ext.z_tt.columns(i * d, d).into_owned()),
                    None => {
                        let y = ext.root.factor.forward_columns(&ext.tree, &block_columns(&[b], d), &mut ws);
                        let z_tr = ext.y_t.dots(&y).transpose();
                        (BaseColumns::Own(Indexed::new(y.clone(), ext.root_blocks * d)), y.gram(), z_tr)
                    }
                };
                let bw = &ext.w * &z_tr;
                let sigma_rr = symmetric(z_rr - bw.transpose() * &ext.k_inv * &bw);
                let sigma_tr = &z_tr - ext.p.transpose() * &ext.k_inv * &bw;
                Robot::Base { z, sigma_rr, b: bw, sigma_tr }
            }
        };
        Self { ext, robot, ws }
    }

    /// Bytes it holds.
    pub fn bytes(&self) -> usize {
        let own = match &self.robot {
            Robot::Base { z: BaseColumns::Own(y), .. } => y.bytes(),
            _ => 0,
        };
        own + 8 * self.ws.position.len()
    }

    /// `2^-k Σ_-` between the robot and keyframe `v` of `graph` (in the
    /// robot's component).
    pub fn relative_scaled(&mut self, graph: &PoseGraph, v: usize) -> DMatrix<f64> {
        let ext = self.ext.clone();
        let d = ext.dim;
        let zero = || DMatrix::<f64>::zeros(d, d);
        let (sigma_vv, sigma_vr) = match ext.variable[v] {
            None => (zero(), zero()),
            Some(b) if b >= ext.root_blocks => {
                let j = b - ext.root_blocks;
                let gv = ext.g.rows(j * d, d);
                let vv = ext.c_inv.view((j * d, j * d), (d, d)) + gv * &ext.s_tt * gv.transpose();
                let vr = match &self.robot {
                    Robot::Fixed => zero(),
                    Robot::New { j: i, g, .. } => ext.c_inv.view((j * d, *i * d), (d, d)) + gv * &ext.s_tt * g.transpose(),
                    Robot::Base { sigma_tr, .. } => gv * sigma_tr,
                };
                (symmetric(vv), vr)
            }
            Some(b) => {
                let y = ext.root.block_columns(&ext.tree, b, &mut self.ws);
                // Z_vv and Z_{v T}.
                let z_vt = ext.y_t.dots(&y);
                let b_v = &ext.w * z_vt.transpose();
                let kb_v = &ext.k_inv * &b_v;
                let vv = symmetric(y.gram() - b_v.transpose() * &kb_v);
                let vr = match &self.robot {
                    Robot::Fixed => zero(),
                    Robot::New { g, .. } => (&z_vt - kb_v.transpose() * &ext.p) * g.transpose(),
                    Robot::Base { z, b: b_r, .. } => {
                        let z_vr = match z {
                            BaseColumns::InT(i) => z_vt.columns(i * d, d).into_owned(),
                            BaseColumns::Own(own) => own.dots(&y),
                        };
                        z_vr - kb_v.transpose() * b_r
                    }
                };
                (vv, vr)
            }
        };
        let sigma_rr = match &self.robot {
            Robot::Fixed => zero(),
            Robot::New { sigma_rr, .. } | Robot::Base { sigma_rr, .. } => sigma_rr.clone(),
        };
        let kfs = graph.keyframes();
        let j = super::lie::relative_jacobian(&kfs[graph.robot()].pose, &kfs[v].pose);
        super::marginals::relative_from_blocks(&j, &sigma_rr, &sigma_vr, &sigma_vv)
    }
}

fn symmetric(m: DMatrix<f64>) -> DMatrix<f64> {
    (&m + m.transpose()) * 0.5
}
