//! Forward solves `Y = L⁻¹ P E` for a few unit columns, restricted to the
//! paths from those columns to the root of the factor's elimination tree:
//! the only rows where `Y` can be non-zero.

use super::cholesky::SparseCholesky;
use faer::sparse::linalg::cholesky::{SymbolicCholeskyRaw, simplicial, supernodal};
use faer::{MatMut, Par};
use nalgebra::DMatrix;

/// The elimination tree of a factor over its (super)nodes: a simplicial
/// factor's nodes are its columns.
pub struct EliminationTree {
    /// The node of each (permuted) column.
    node_of: Vec<usize>,
    /// Each node's parent; `usize::MAX` for a root.
    pub(super) parent: Vec<usize>,
}

impl std::fmt::Debug for EliminationTree {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EliminationTree").field("nodes", &self.parent.len()).finish_non_exhaustive()
    }
}

/// Reusable scratch of [`SparseCholesky::forward_columns`].
pub struct ForwardWorkspace {
    /// Position of each permuted row in the current solution, or
    /// `usize::MAX`.
    pub(super) position: Vec<usize>,
    mark: Vec<bool>,
    tmp: Vec<f64>,
}

impl std::fmt::Debug for ForwardWorkspace {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ForwardWorkspace").field("n", &self.position.len()).finish_non_exhaustive()
    }
}

impl ForwardWorkspace {
    /// Scratch for a factor of dimension `n`.
    pub fn new(n: usize) -> Self {
        Self { position: vec![usize::MAX; n], mark: Vec::new(), tmp: Vec::new() }
    }
}

/// `Y = L⁻¹ P E` for a few unit columns `E`, kept only on the rows where it
/// can be non-zero.
#[derive(Clone, Debug, PartialEq)]
pub struct SparseColumns {
    /// The permuted rows held, ascending.
    pub rows: Vec<usize>,
    /// `rows.len() × k` values, column-major.
    pub values: Vec<f64>,
    /// Number of columns `k`.
    pub ncols: usize,
}

impl SparseColumns {
    /// `Yᵀ Y`.
    pub fn gram(&self) -> DMatrix<f64> {
        let len = self.rows.len();
        let col = |a: usize| &self.values[a * len..(a + 1) * len];
        let mut g = DMatrix::zeros(self.ncols, self.ncols);
        for a in 0..self.ncols {
            for b in 0..=a {
                let dot: f64 = col(a).iter().zip(col(b)).map(|(x, y)| x * y).sum();
                g[(a, b)] = dot;
                g[(b, a)] = dot;
            }
        }
        g
    }
}

impl SparseCholesky {
    /// The elimination tree of `L` over its (super)nodes: the parent of a
    /// node is the node of the first row below its diagonal block.
    pub fn elimination_tree(&self) -> EliminationTree {
        let n = self.analysis.symbolic.nrows();
        match self.analysis.symbolic.raw() {
            SymbolicCholeskyRaw::Simplicial(s) => {
                let (col_ptr, row_idx) = (s.col_ptr(), s.row_idx());
                let parent = (0..n)
                    .map(|j| row_idx[col_ptr[j]..col_ptr[j + 1]].iter().copied().filter(|&i| i > j).min().unwrap_or(usize::MAX))
                    .collect();
                EliminationTree { node_of: (0..n).collect(), parent }
            }
            SymbolicCholeskyRaw::Supernodal(s) => {
                let mut node_of = vec![0; n];
                for k in 0..s.n_supernodes() {
                    node_of[s.supernode_begin()[k]..s.supernode_end()[k]].fill(k);
                }
                let parent = (0..s.n_supernodes())
                    .map(|k| s.supernode(k).pattern().iter().min().map_or(usize::MAX, |&i| node_of[i]))
                    .collect();
                EliminationTree { node_of, parent }
            }
        }
    }

    /// `Y = L⁻¹ P E` for the unit columns `E` of the original (unpermuted)
    /// indices `columns`, by a forward solve restricted to the ancestors of
    /// those columns in the elimination tree (the only rows where `Y` can
    /// be non-zero).
    pub fn forward_columns(&self, tree: &EliminationTree, columns: &[usize], ws: &mut ForwardWorkspace) -> SparseColumns {
        let m = columns.len();
        let permuted: Vec<usize> = match self.analysis.symbolic.perm() {
            Some(p) => columns.iter().map(|&c| p.arrays().1[c]).collect(),
            None => columns.to_vec(),
        };
        // The nodes on the paths to the root, ascending (parents come
        // after their children).
        ws.mark.resize(tree.parent.len(), false);
        let mut nodes = Vec::new();
        for &c in &permuted {
            let mut k = tree.node_of[c];
            while k != usize::MAX && !ws.mark[k] {
                ws.mark[k] = true;
                nodes.push(k);
                k = tree.parent[k];
            }
        }
        nodes.sort_unstable();
        for &k in &nodes {
            ws.mark[k] = false;
        }
        let node_range = |k: usize| match self.analysis.symbolic.raw() {
            SymbolicCholeskyRaw::Simplicial(_) => k..k + 1,
            SymbolicCholeskyRaw::Supernodal(s) => s.supernode_begin()[k]..s.supernode_end()[k],
        };
        let mut rows = Vec::new();
        for &k in &nodes {
            rows.extend(node_range(k));
        }
        let len = rows.len();
        for (i, &row) in rows.iter().enumerate() {
            ws.position[row] = i;
        }
        let mut values = vec![0.0; len * m];
        for (k, &c) in permuted.iter().enumerate() {
            values[k * len + ws.position[c]] = 1.0;
        }
        let position = &ws.position;
        let scatter_position = |row: usize| {
            let p = position[row];
            assert!(p != usize::MAX, "row {row} off the elimination-tree path");
            p
        };
        match self.analysis.symbolic.raw() {
            SymbolicCholeskyRaw::Simplicial(s) => {
                let l = simplicial::SimplicialLltRef::<'_, usize, f64>::new(s, &self.values);
                let (col_ptr, row_idx, lv) = (s.col_ptr(), s.row_idx(), l.values());
                let mut x = vec![0.0; m];
                for &j in &nodes {
                    let pj = position[j];
                    let range = col_ptr[j]..col_ptr[j + 1];
                    let ljj = range.clone().find(|&p| row_idx[p] == j).map_or(1.0, |p| lv[p]);
                    for (k, xk) in x.iter_mut().enumerate() {
                        values[k * len + pj] /= ljj;
                        *xk = values[k * len + pj];
                    }
                    if x.iter().all(|&xk| xk == 0.0) {
                        continue;
                    }
                    for p in range {
                        let i = row_idx[p];
                        if i > j {
                            let pi = scatter_position(i);
                            for (k, &xk) in x.iter().enumerate() {
                                values[k * len + pi] -= lv[p] * xk;
                            }
                        }
                    }
                }
            }
            SymbolicCholeskyRaw::Supernodal(s) => {
                let l = supernodal::SupernodalLltRef::<'_, usize, f64>::new(s, &self.values);
                for &k in &nodes {
                    let sn = l.supernode(k);
                    let size = sn.val().ncols();
                    let (top, bottom) = sn.val().split_at_row(size);
                    let offset = position[sn.start()];
                    let pattern = sn.pattern();
                    ws.tmp.resize(pattern.len() * m, 0.0);
                    {
                        let y = MatMut::from_column_major_slice_mut(&mut values, len, m);
                        let mut y_top = y.subrows_mut(offset, size);
                        faer::linalg::triangular_solve::solve_lower_triangular_in_place(top, y_top.as_mut(), Par::Seq);
                        let tmp = MatMut::from_column_major_slice_mut(&mut ws.tmp, pattern.len(), m);
                        faer::linalg::matmul::matmul(tmp, faer::Accum::Replace, bottom, y_top.as_ref(), 1.0, Par::Seq);
                    }
                    let plen = pattern.len();
                    for (idx, &i) in pattern.iter().enumerate() {
                        let pi = scatter_position(i);
                        for c in 0..m {
                            values[c * len + pi] -= ws.tmp[c * plen + idx];
                        }
                    }
                }
            }
        }
        for &row in &rows {
            ws.position[row] = usize::MAX;
        }
        SparseColumns { rows, values, ncols: m }
    }
}
