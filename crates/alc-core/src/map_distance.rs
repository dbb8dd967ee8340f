//! Map distances `l(p_r, p_τ, M)`: shortest paths on the 8-connected grid by
//! A* from the `pathfinding` crate (Sec. III).

use crate::Point2;
use crate::cancel::Cancel;
use crate::grid::{OccupancyGrid, TraversableGrid};
use std::cell::Cell;
use std::cmp::Reverse;
use std::collections::BinaryHeap;

/// A point of the map attached to a free grid cell.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Anchor {
    /// The exact map-frame point (robot or candidate position).
    pub point: Point2,
    /// Linear index of the free cell the search starts or ends in.
    pub cell: usize,
    /// Distance from `point` to that cell's centre, metres.
    pub offset: f64,
}

/// A path found by A*.
#[derive(Clone, Debug, PartialEq)]
pub struct GridPath {
    /// Path length in metres: start offset + cell-centre path + goal offset.
    /// Never shorter than the straight line between the two points, which is
    /// what keeps `R_ub >= R` (Sec. V-D.1).
    pub length: f64,
    /// Cost of the cell-centre path in [`STEP_STRAIGHT`] units.
    pub cost: u64,
    /// Linear cell indices from start to goal.
    pub cells: Vec<usize>,
}

/// Cost of a straight step between cell centres: 2³² units per cell.
///
/// Path costs are integers so that a path's cost does not depend on the
/// order its steps were summed in: A* to one goal, a Dijkstra sweep and a
/// brute-force reference all give the same cost, and so bit-identical `l_M`
/// and rewards, which is what lets every selection strategy choose exactly
/// the same target. 2³² units leave room for 4·10⁹ cells of path in a `u64`
/// while rounding √2 by less than 10⁻¹⁰ of a step.
pub const STEP_STRAIGHT: u64 = 1 << 32;

/// Cost of a diagonal step: √2 · [`STEP_STRAIGHT`], rounded to the nearest
/// integer (√2 · 2³² = 6 074 000 999.95).
pub const STEP_DIAGONAL: u64 = 6_074_001_000;

/// Metres of a path of `cost` units on cells of `resolution` metres.
pub fn cost_to_metres(cost: u64, resolution: f64) -> f64 {
    cost as f64 * (resolution / STEP_STRAIGHT as f64)
}

/// The free 8-neighbours of cell `n` with their step costs. No diagonal
/// step cuts the corner of a blocked cell. Returns a fixed-size iterator, so
/// no search loop allocates per expansion.
#[inline]
fn neighbours<'f>(free: &'f TraversableGrid<'_>, n: usize) -> impl Iterator<Item = (usize, u64)> + 'f {
    let w = free.width;
    neighbours_at(free, n % w, n / w).map(move |(ni, nj, cost)| (nj * w + ni, cost))
}

/// [`neighbours`] by coordinates: (column, row, step cost).
#[inline]
fn neighbours_at<'f>(free: &'f TraversableGrid<'_>, i: usize, j: usize) -> impl Iterator<Item = (usize, usize, u64)> + 'f {
    let (i, j) = (i as i64, j as i64);
    MOVES.iter().filter_map(move |&(di, dj)| {
        let (ni, nj) = (i + di, j + dj);
        if !free.is_free(ni, nj) {
            return None;
        }
        let diagonal = di != 0 && dj != 0;
        if diagonal && !(free.is_free(i + di, j) && free.is_free(i, j + dj)) {
            return None;
        }
        let cost = if diagonal { STEP_DIAGONAL } else { STEP_STRAIGHT };
        Some((ni as usize, nj as usize, cost))
    })
}

/// What [`MapDistance::reach`] found.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Reach {
    /// The goal's exact grid cost.
    Found(u64),
    /// Every cell reachable from the start is closed; the goal is not.
    Unreachable,
    /// The caller's bound refuted the goal before it was reached.
    Refuted,
}

/// A* state rooted at one start cell, kept across goals.
///
/// Per-cell state lives in pages of 32 × 32 cells, allocated when the
/// search first writes to one, so a request pays for the part of the map
/// it searches (zeroing a dense array over a large map would cost more
/// than a search near the robot), and no expansion allocates except the
/// first touch of a page.
pub struct SearchTree {
    width: usize,
    pages_x: usize,
    /// Per page: cost + 1 of the best path found to each cell (0 = not
    /// reached), then parent cell + 1 (0 = none), then closed bits.
    pages: Vec<Option<Box<[u64]>>>,
    /// Open list: (g + h, larger g first, cell), h for `goal`.
    heap: BinaryHeap<Reverse<(u64, Reverse<u64>, usize)>>,
    goal: Option<usize>,
    root: usize,
    /// Goals reached by a straight path instead of the search, with it.
    straight: Vec<(usize, Vec<usize>)>,
}

impl std::fmt::Debug for SearchTree {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SearchTree").field("root", &self.root).field("goal", &self.goal).field("open", &self.heap.len()).finish_non_exhaustive()
    }
}

/// Edge of a page of [`SearchTree`], cells.
const PAGE: usize = 32;
const PAGE_CELLS: usize = PAGE * PAGE;
const PARENTS: usize = PAGE_CELLS;
const CLOSED: usize = 2 * PAGE_CELLS;
const PAGE_WORDS: usize = 2 * PAGE_CELLS + PAGE_CELLS / 64;

impl SearchTree {
    fn new(start: usize, width: usize, height: usize) -> Self {
        let pages_x = width.div_ceil(PAGE);
        let mut t = Self {
            width,
            pages_x,
            pages: vec![None; pages_x * height.div_ceil(PAGE)],
            heap: BinaryHeap::new(),
            goal: None,
            root: start,
            straight: Vec::new(),
        };
        let (page, k) = t.locate(start);
        t.page_mut(page)[k] = 1;
        t.heap.push(Reverse((0, Reverse(0), start)));
        t
    }

    /// Page and offset of cell `n`.
    #[inline]
    fn locate(&self, n: usize) -> (usize, usize) {
        self.locate_at(n % self.width, n / self.width)
    }

    /// Page and offset of column `i`, row `j`: shifts and masks only.
    #[inline]
    fn locate_at(&self, i: usize, j: usize) -> (usize, usize) {
        ((j / PAGE) * self.pages_x + i / PAGE, (j % PAGE) * PAGE + i % PAGE)
    }

    /// Closed bit at a located cell.
    #[inline]
    fn closed_at(&self, (page, k): (usize, usize)) -> bool {
        self.word(page, CLOSED + k / 64) & (1 << (k % 64)) != 0
    }

    /// Records a path of cost `g` via `from` at a located cell if it is the
    /// best yet.
    #[inline]
    fn offer_at(&mut self, (page, k): (usize, usize), g: u64, from: usize) -> bool {
        let known = self.word(page, k);
        if known == 0 || g < known - 1 {
            let p = self.page_mut(page);
            p[k] = g + 1;
            p[PARENTS + k] = from as u64 + 1;
            true
        } else {
            false
        }
    }

    /// Settles the open cell `n` of cost `g` and offers its neighbours,
    /// pushing each improved one with its cost plus `h`. The inner loop of
    /// both the A* and the sweep: one division per expansion, none per
    /// neighbour.
    #[inline]
    fn expand(&mut self, free: &TraversableGrid<'_>, n: usize, g: u64, h: impl Fn(usize, usize) -> u64) {
        let w = self.width;
        let (i, j) = (n % w, n / w);
        let here = self.locate_at(i, j);
        self.page_mut(here.0)[CLOSED + here.1 / 64] |= 1 << (here.1 % 64);
        for (mi, mj, step) in neighbours_at(free, i, j) {
            let at = self.locate_at(mi, mj);
            let gm = g + step;
            if !self.closed_at(at) && self.offer_at(at, gm, n) {
                self.heap.push(Reverse((gm + h(mi, mj), Reverse(gm), mj * w + mi)));
            }
        }
    }

    #[inline]
    fn page_mut(&mut self, page: usize) -> &mut [u64] {
        self.pages[page].get_or_insert_with(|| vec![0; PAGE_WORDS].into_boxed_slice())
    }

    #[inline]
    fn word(&self, page: usize, k: usize) -> u64 {
        self.pages[page].as_ref().map_or(0, |p| p[k])
    }

    #[inline]
    fn is_closed(&self, n: usize) -> bool {
        let (page, k) = self.locate(n);
        self.word(page, CLOSED + k / 64) & (1 << (k % 64)) != 0
    }

    /// The cost of the best path found to `n` (final once `n` is closed).
    #[inline]
    fn cost(&self, n: usize) -> u64 {
        let (page, k) = self.locate(n);
        self.word(page, k).wrapping_sub(1)
    }

    fn parent(&self, n: usize) -> Option<usize> {
        let (page, k) = self.locate(n);
        let p = self.word(page, PARENTS + k);
        (p != 0).then(|| (p - 1) as usize)
    }

    /// Rebuilds the open list with heuristic `h`, dropping stale entries.
    fn rekey(&mut self, h: impl Fn(usize) -> u64) {
        let mut entries = std::mem::take(&mut self.heap).into_vec();
        entries.retain(|&Reverse((_, Reverse(g), n))| !self.is_closed(n) && g == self.cost(n));
        entries.sort_unstable_by_key(|&Reverse((_, _, n))| n);
        entries.dedup_by_key(|&mut Reverse((_, _, n))| n);
        for Reverse((f, Reverse(g), n)) in &mut entries {
            *f = *g + h(*n);
        }
        self.heap = BinaryHeap::from(entries);
    }

    /// Cells from the start to `goal`, a cell [`MapDistance::reach`] found.
    pub fn path(&self, goal: usize) -> Vec<usize> {
        if !self.is_closed(goal)
            && let Some((_, cells)) = self.straight.iter().find(|(g, _)| *g == goal)
        {
            return cells.clone();
        }
        let mut cells = vec![goal];
        let mut n = goal;
        while let Some(p) = self.parent(n) {
            n = p;
            cells.push(n);
        }
        cells.reverse();
        cells
    }
}

/// The 8 neighbour offsets: 4 straight moves then 4 diagonals.
const MOVES: [(i64, i64); 8] = [(1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1)];

/// A* searches on one traversable grid, counting the cells they expand.
pub struct MapDistance<'a> {
    grid: &'a OccupancyGrid,
    free: &'a TraversableGrid<'a>,
    snap_radius: f64,
    expanded: Cell<u64>,
    calls: u32,
    calls_shared: Cell<u32>,
    line_checked: Cell<u64>,
    cancel: Option<Cancel>,
    /// Free cells per tile, summed, for snapping far (built on first need).
    free_index: std::cell::OnceCell<Option<FreeIndex>>,
}

impl std::fmt::Debug for MapDistance<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MapDistance")
            .field("snap_radius", &self.snap_radius)
            .field("astar_calls", &self.astar_calls())
            .field("cells_expanded", &self.cells_expanded())
            .finish_non_exhaustive()
    }
}

/// Snap discs with at most this many cells in their bounding box are
/// scanned cell by cell; larger ones search the [`FreeIndex`].
const DIRECT_SNAP_CELLS: f64 = 4096.0;

/// A summed-area table of the free cells per tile of a [`TraversableGrid`]:
/// whether a rectangle of tiles holds a free cell costs four look-ups. It
/// lets a snap search skip blocked regions whole, so snapping a point in a
/// large blocked area costs O(log tiles) look-ups plus the tiles that hold
/// its answer, instead of every cell of its disc. Building it inflates the
/// whole map once: O(cells), shared by every snap of the request.
struct FreeIndex {
    tiles_x: usize,
    tiles_y: usize,
    shift: u32,
    /// `(tiles_x + 1) × (tiles_y + 1)` prefix sums of free cells.
    sums: Vec<u64>,
}

impl FreeIndex {
    /// `None` when `cancel` was set while the tiles were inflated.
    fn new(free: &TraversableGrid<'_>, cancel: Option<&Cancel>) -> Option<Self> {
        let (tiles_x, tiles_y) = free.tile_counts();
        let mut sums = vec![0u64; (tiles_x + 1) * (tiles_y + 1)];
        let w = tiles_x + 1;
        for tj in 0..tiles_y {
            if cancel.is_some_and(Cancel::is_cancelled) {
                return None;
            }
            let mut row = 0u64;
            for ti in 0..tiles_x {
                row += free.free_in_tile(ti, tj) as u64;
                sums[(tj + 1) * w + ti + 1] = sums[tj * w + ti + 1] + row;
            }
        }
        Some(Self { tiles_x, tiles_y, shift: free.tile_shift(), sums })
    }

    /// Free cells in tiles `ti0..ti1` × `tj0..tj1` (half-open).
    fn count(&self, ti0: usize, ti1: usize, tj0: usize, tj1: usize) -> u64 {
        let w = self.tiles_x + 1;
        self.sums[tj1 * w + ti1] + self.sums[tj0 * w + ti0] - self.sums[tj0 * w + ti1] - self.sums[tj1 * w + ti0]
    }
}

impl<'a> MapDistance<'a> {
    /// Searches on `free`, a traversable view of `grid`; blocked endpoints
    /// snap to a free cell within `snap_radius` metres.
    pub fn new(grid: &'a OccupancyGrid, free: &'a TraversableGrid<'a>, snap_radius: f64) -> Self {
        Self { grid, free, snap_radius, expanded: Cell::new(0), calls: 0, calls_shared: Cell::new(0), line_checked: Cell::new(0), cancel: None, free_index: std::cell::OnceCell::new() }
    }

    /// Grid cells expanded so far over all searches.
    pub fn cells_expanded(&self) -> u64 {
        self.expanded.get()
    }

    /// Stops every search at its next expansion once `cancel` is set: a
    /// stopped search reports its goal unreachable, and the caller, who
    /// knows it cancelled, discards the result.
    pub fn with_cancel(mut self, cancel: Cancel) -> Self {
        self.cancel = Some(cancel);
        self
    }

    /// Whether the searches were told to stop.
    #[inline]
    pub fn cancelled(&self) -> bool {
        self.cancel.as_ref().is_some_and(Cancel::is_cancelled)
    }

    /// Cells of the grid.
    pub fn cell_count(&self) -> usize {
        self.free.width * self.free.height
    }

    /// A* searches run so far (on a shared tree or not).
    pub fn astar_calls(&self) -> u32 {
        self.calls + self.calls_shared.get()
    }

    /// The free cell for a map point: its own cell if free, otherwise the
    /// free cell whose centre is nearest to the point within the snap radius
    /// (ties: lowest index). `None` when there is none.
    pub fn anchor(&self, point: Point2) -> Option<Anchor> {
        let (gx, gy) = self.grid.to_grid(point);
        let (ci, cj) = (gx.floor(), gy.floor());
        let res = self.grid.resolution;
        if ci.is_finite() && cj.is_finite() && self.free.is_free(ci as i64, cj as i64) {
            let cell = cj as usize * self.free.width + ci as usize;
            let offset = (self.grid.cell_centre(cell) - point).norm();
            return Some(Anchor { point, cell, offset });
        }
        let r = self.snap_radius / res;
        let lo_i = (gx - r).floor().max(0.0);
        let hi_i = (gx + r).ceil().min(self.free.width as f64 - 1.0);
        let lo_j = (gy - r).floor().max(0.0);
        let hi_j = (gy + r).ceil().min(self.free.height as f64 - 1.0);
        if !(lo_i <= hi_i && lo_j <= hi_j) {
            return None;
        }
        let bbox = (lo_i as usize, hi_i as usize, lo_j as usize, hi_j as usize);
        let best = if (hi_i - lo_i + 1.0) * (hi_j - lo_j + 1.0) <= DIRECT_SNAP_CELLS {
            let mut best = None;
            self.snap_scan(gx, gy, r, bbox, &mut best);
            best
        } else {
            self.snap_indexed(gx, gy, r, bbox)
        };
        best.map(|(d2, cell)| Anchor { point, cell, offset: d2.sqrt() * res })
    }

    /// The nearest free cell to grid point (`gx`, `gy`) within `r` cells
    /// among columns `lo_i..=hi_i`, rows `lo_j..=hi_j`, folded into `best`
    /// as (squared distance, index): the smaller distance wins, ties the
    /// lower index, so the answer does not depend on the order cells are
    /// visited in.
    fn snap_scan(&self, gx: f64, gy: f64, r: f64, (lo_i, hi_i, lo_j, hi_j): (usize, usize, usize, usize), best: &mut Option<(f64, usize)>) {
        let w = self.free.width;
        for j in lo_j..=hi_j {
            for i in lo_i..=hi_i {
                if self.free.is_blocked_at(i, j) {
                    continue;
                }
                let d2 = (i as f64 + 0.5 - gx).powi(2) + (j as f64 + 0.5 - gy).powi(2);
                let cell = j * w + i;
                if d2 <= r * r && best.is_none_or(|(b, c)| d2 < b || (d2 == b && cell < c)) {
                    *best = Some((d2, cell));
                }
            }
        }
    }

    /// [`MapDistance::snap_scan`] over a large disc: branch and bound over
    /// rectangles of tiles, skipping those with no free cell (one
    /// [`FreeIndex`] query) or farther than the best cell found. Stops with
    /// no answer once the cancel token is set.
    fn snap_indexed(&self, gx: f64, gy: f64, r: f64, bbox: (usize, usize, usize, usize)) -> Option<(f64, usize)> {
        let index = self.free_index.get_or_init(|| FreeIndex::new(self.free, self.cancel.as_ref())).as_ref()?;
        let (lo_i, hi_i, lo_j, hi_j) = bbox;
        let sh = index.shift;
        let (ti0, ti1, tj0, tj1) = (lo_i >> sh, (hi_i >> sh) + 1, lo_j >> sh, (hi_j >> sh) + 1);
        let mut best: Option<(f64, usize)> = None;
        // Lower bound on the squared distance from the point to a cell
        // centre of the tile rectangle, by the same arithmetic as a cell's
        // own distance, so it never exceeds one.
        let bound = |a: (usize, usize, usize, usize)| {
            let (i0, i1) = ((a.0 << sh).max(lo_i), ((a.1 << sh) - 1).min(hi_i));
            let (j0, j1) = ((a.2 << sh).max(lo_j), ((a.3 << sh) - 1).min(hi_j));
            let dx = if gx < i0 as f64 + 0.5 { i0 as f64 + 0.5 - gx } else if gx > i1 as f64 + 0.5 { gx - (i1 as f64 + 0.5) } else { 0.0 };
            let dy = if gy < j0 as f64 + 0.5 { j0 as f64 + 0.5 - gy } else if gy > j1 as f64 + 0.5 { gy - (j1 as f64 + 0.5) } else { 0.0 };
            dx.powi(2) + dy.powi(2)
        };
        let mut stack = vec![(ti0, ti1.min(index.tiles_x), tj0, tj1.min(index.tiles_y))];
        while let Some(a) = stack.pop() {
            if self.cancelled() {
                return None;
            }
            let (a0, a1, b0, b1) = a;
            if a0 >= a1 || b0 >= b1 || index.count(a0, a1, b0, b1) == 0 {
                continue;
            }
            let lb = bound(a);
            if lb > r * r || best.is_some_and(|(b, _)| lb > b) {
                continue;
            }
            if a1 - a0 == 1 && b1 - b0 == 1 {
                let cells = ((a0 << sh).max(lo_i), ((a1 << sh) - 1).min(hi_i), (b0 << sh).max(lo_j), ((b1 << sh) - 1).min(hi_j));
                self.snap_scan(gx, gy, r, cells, &mut best);
                continue;
            }
            // Split the longer side; visit the nearer half first (pushed
            // last), so the best found so far prunes the farther one.
            let halves = if a1 - a0 >= b1 - b0 {
                let m = (a0 + a1) / 2;
                [(a0, m, b0, b1), (m, a1, b0, b1)]
            } else {
                let m = (b0 + b1) / 2;
                [(a0, a1, b0, m), (a0, a1, m, b1)]
            };
            let (near, far) = if bound(halves[0]) <= bound(halves[1]) { (halves[0], halves[1]) } else { (halves[1], halves[0]) };
            stack.push(far);
            stack.push(near);
        }
        best
    }

    /// Shortest path from `start` to `goal` through free cells, or `None`
    /// when the goal cannot be reached. 8-connected with octile step costs
    /// (one cell straight, √2 cells diagonal, see [`STEP_STRAIGHT`]); a
    /// diagonal step may not cut the corner of a blocked cell. The heuristic
    /// is the octile distance in the same integer units, which is admissible
    /// and consistent for these costs.
    pub fn shortest_path(&mut self, start: &Anchor, goal: &Anchor) -> Option<GridPath> {
        self.calls += 1;
        let w = self.free.width;
        let (gi, gj) = ((goal.cell % w) as i64, (goal.cell / w) as i64);
        let free = self.free;
        let expanded = &self.expanded;
        let cancel = self.cancel.as_ref();
        let successors = |&n: &usize| {
            expanded.set(expanded.get() + 1);
            // A cancelled search expands into nothing and so ends at once.
            let stop = cancel.is_some_and(Cancel::is_cancelled);
            neighbours(free, n).filter(move |_| !stop)
        };
        let heuristic = |&n: &usize| {
            let dx = ((n % w) as i64 - gi).unsigned_abs();
            let dy = ((n / w) as i64 - gj).unsigned_abs();
            STEP_STRAIGHT * (dx.max(dy) - dx.min(dy)) + STEP_DIAGONAL * dx.min(dy)
        };
        let (cells, cost) =
            pathfinding::directed::astar::astar(&start.cell, successors, heuristic, |&n| n == goal.cell)?;
        Some(GridPath { length: self.length(start, cost, goal), cost, cells })
    }

    /// The octile grid cost between two anchors' cells: a lower bound on
    /// the cost of every grid path between them.
    pub fn octile(&self, start: &Anchor, goal: &Anchor) -> u64 {
        let w = self.free.width;
        let dx = ((start.cell % w) as i64 - (goal.cell % w) as i64).unsigned_abs();
        let dy = ((start.cell / w) as i64 - (goal.cell / w) as i64).unsigned_abs();
        STEP_STRAIGHT * (dx.max(dy) - dx.min(dy)) + STEP_DIAGONAL * dx.min(dy)
    }

    /// `l_M` in metres for a grid path of `cost` (in [`STEP_STRAIGHT`]
    /// units) between two anchors: start offset + cell-centre path + goal
    /// offset. Every strategy computes lengths here, so the same cost gives
    /// the same bits whichever search found it, and a lower bound on the
    /// cost gives a lower bound on the length that holds in floating point
    /// too (IEEE addition and multiplication are monotone).
    pub fn length(&self, start: &Anchor, cost: u64, goal: &Anchor) -> f64 {
        start.offset + cost_to_metres(cost, self.free.resolution) + goal.offset
    }

    /// Dijkstra on `tree` (a fresh one, from [`MapDistance::tree`]) over
    /// the same graph as [`MapDistance::shortest_path`]: every reachable
    /// free cell with its grid cost, in non-decreasing order of cost,
    /// computed lazily so that a caller can stop the sweep at any radius.
    /// Settled cells count as expanded, and keep their parents for
    /// [`SearchTree::path`].
    pub fn sweep<'s>(&'s self, tree: &'s mut SearchTree) -> impl Iterator<Item = (usize, u64)> + 's {
        // A zero heuristic: the tree's A* order is Dijkstra's.
        tree.goal = None;
        tree.rekey(|_| 0);
        std::iter::from_fn(move || {
            while let Some(Reverse((_, Reverse(g), n))) = tree.heap.pop() {
                if self.cancelled() {
                    return None;
                }
                if tree.is_closed(n) || g != tree.cost(n) {
                    continue;
                }
                self.expanded.set(self.expanded.get() + 1);
                tree.expand(self.free, n, g, |_, _| 0);
                return Some((n, g));
            }
            None
        })
    }

    /// The cells of a straight octile path from `from` to `to` — the
    /// diagonal steps first or the straight steps first — when one is free
    /// (no blocked cell, no cut corner), else `None`. Such a path costs the
    /// octile distance, the least any grid path can.
    pub fn straight_path(&self, from: usize, to: usize) -> Option<Vec<usize>> {
        let w = self.free.width as i64;
        let (fi, fj) = (from as i64 % w, from as i64 / w);
        let (ti, tj) = (to as i64 % w, to as i64 / w);
        let (dx, dy) = (ti - fi, tj - fj);
        let (sx, sy) = (dx.signum(), dy.signum());
        let diagonals = dx.abs().min(dy.abs());
        let straights = dx.abs().max(dy.abs()) - diagonals;
        let straight = if dx.abs() > dy.abs() { (sx, 0) } else { (0, sy) };
        let free = self.free;
        let walk = |first: (i64, i64), n_first: i64, second: (i64, i64), n_second: i64| {
            let mut cells = Vec::with_capacity((n_first + n_second + 1) as usize);
            let (mut i, mut j) = (fi, fj);
            cells.push(from);
            for (d, n) in [(first, n_first), (second, n_second)] {
                for _ in 0..n {
                    let (ni, nj) = (i + d.0, j + d.1);
                    let diagonal = d.0 != 0 && d.1 != 0;
                    if !free.is_free(ni, nj) || (diagonal && !(free.is_free(ni, j) && free.is_free(i, nj))) {
                        return None;
                    }
                    (i, j) = (ni, nj);
                    cells.push((j * w + i) as usize);
                }
            }
            Some(cells)
        };
        walk((sx, sy), diagonals, straight, straights).or_else(|| walk(straight, straights, (sx, sy), diagonals))
    }

    /// Cells examined by straight-path tests so far (no search involved).
    pub fn cells_line_checked(&self) -> u64 {
        self.line_checked.get()
    }

    /// A search tree rooted at `start`, grown by [`MapDistance::reach`].
    pub fn tree(&self, start: &Anchor) -> SearchTree {
        SearchTree::new(start.cell, self.free.width, self.free.height)
    }

    /// A* toward `goal` on `tree`, reusing whatever earlier calls on the
    /// same tree settled: a cell A* closes has its exact cost whatever goal
    /// the heuristic pointed at, so a goal already closed costs no
    /// expansion, and the open list is only re-keyed for the new goal's
    /// octile heuristic. `refute(f)` is asked before every expansion with
    /// the smallest `g + h` on the open list, a lower bound on the grid cost
    /// to `goal`; when it returns true the search stops with
    /// [`Reach::Refuted`] and the tree stays valid for later goals.
    pub fn reach(&self, tree: &mut SearchTree, goal: &Anchor, mut refute: impl FnMut(u64) -> bool) -> Reach {
        self.calls_shared.set(self.calls_shared.get() + 1);
        if tree.is_closed(goal.cell) {
            return Reach::Found(tree.cost(goal.cell));
        }
        let w = self.free.width;
        let (gi, gj) = ((goal.cell % w) as i64, (goal.cell / w) as i64);
        let h_at = |i: usize, j: usize| {
            let dx = (i as i64 - gi).unsigned_abs();
            let dy = (j as i64 - gj).unsigned_abs();
            STEP_STRAIGHT * (dx.max(dy) - dx.min(dy)) + STEP_DIAGONAL * dx.min(dy)
        };
        let h = |n: usize| h_at(n % w, n / w);
        if tree.goal != Some(goal.cell) {
            tree.rekey(h);
            tree.goal = Some(goal.cell);
        }
        // Before searching: a refutation costs nothing, and then a free
        // straight octile path, when there is one, is a shortest path (the
        // octile distance bounds every grid path from below) found without
        // a heap. Either way the tree is left as it was.
        if let Some(&Reverse((f, _, _))) = tree.heap.peek()
            && refute(f)
        {
            return Reach::Refuted;
        }
        if let Some(cells) = self.straight_path(tree.root, goal.cell) {
            self.line_checked.set(self.line_checked.get() + cells.len() as u64);
            let cost = h(tree.root);
            tree.straight.push((goal.cell, cells));
            return Reach::Found(cost);
        }
        while let Some(&Reverse((f, Reverse(g), n))) = tree.heap.peek() {
            if tree.is_closed(n) || g != tree.cost(n) {
                tree.heap.pop();
                continue;
            }
            if refute(f) {
                return Reach::Refuted;
            }
            if self.cancelled() {
                return Reach::Unreachable;
            }
            tree.heap.pop();
            self.expanded.set(self.expanded.get() + 1);
            // Relax the goal's neighbours too: the tree's invariant (every
            // closed cell has offered its neighbours) is what makes its
            // costs exact for the goals that come later.
            tree.expand(self.free, n, g, h_at);
            if n == goal.cell {
                return Reach::Found(g);
            }
        }
        Reach::Unreachable
    }

    /// The path as map-frame waypoints: the start point, the centres of the
    /// cells where the direction changes (and the first and last cell), and
    /// the goal point. Dropping collinear cells loses nothing of the polyline.
    pub fn waypoints(&self, start: Point2, path: &GridPath, goal: Point2) -> Vec<Point2> {
        let w = self.grid.width as i64;
        let mut out = vec![start];
        let cells = &path.cells;
        for (k, &c) in cells.iter().enumerate() {
            let keep = if k == 0 || k + 1 == cells.len() {
                true
            } else {
                let (a, b, n) = (cells[k - 1] as i64, c as i64, cells[k + 1] as i64);
                let d1 = (b % w - a % w, b / w - a / w);
                let d2 = (n % w - b % w, n / w - b / w);
                d1 != d2
            };
            if keep {
                out.push(self.grid.cell_centre(c));
            }
        }
        out.push(goal);
        out.dedup();
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::{Traversability, UNKNOWN};
    use std::f64::consts::SQRT_2;

    /// Builds a grid from rows written top row first, as a map is drawn:
    /// '#' occupied, '?' unknown, '.' free.
    pub(crate) fn grid_from_ascii(rows: &[&str], resolution: f64) -> OccupancyGrid {
        let height = rows.len();
        let width = rows[0].len();
        let mut cells = vec![0u8; width * height];
        for (r, row) in rows.iter().enumerate() {
            let j = height - 1 - r;
            for (i, ch) in row.chars().enumerate() {
                cells[j * width + i] = match ch {
                    '#' => 100,
                    '?' => UNKNOWN,
                    _ => 0,
                };
            }
        }
        OccupancyGrid { resolution, origin_x: 0.0, origin_y: 0.0, origin_yaw: 0.0, width, height, cells }
    }

    fn no_inflation() -> Traversability {
        Traversability { robot_radius: 0.0, ..Default::default() }
    }

    #[test]
    fn octile_length_on_open_grid() {
        // From cell (0,0) to cell (3,1) on free ground with 1 m cells: one
        // diagonal and two straight steps = √2 + 2 between cell centres.
        let g = grid_from_ascii(&["....", "...."], 1.0);
        let free = TraversableGrid::new(&g, &no_inflation());
        let mut md = MapDistance::new(&g, &free, 0.5);
        let s = md.anchor(Point2::new(0.5, 0.5)).unwrap();
        let t = md.anchor(Point2::new(3.5, 1.5)).unwrap();
        let p = md.shortest_path(&s, &t).unwrap();
        assert!((p.length - (SQRT_2 + 2.0)).abs() < 1e-10);
        assert_eq!(md.astar_calls(), 1);
        assert!(md.cells_expanded() >= 3);
    }

    #[test]
    fn detour_around_wall_and_no_corner_cutting() {
        // A wall with a gap at the top. From cell (0,0) to cell (2,0) the
        // path must climb through the gap; diagonals past the wall's top
        // cell (1,1) would cut its corner and are forbidden, so the shortest
        // path is 6 straight 1 m steps: up 2, across 2, down 2.
        let g = grid_from_ascii(&["...", ".#.", ".#."], 1.0);
        let free = TraversableGrid::new(&g, &no_inflation());
        let mut md = MapDistance::new(&g, &free, 0.0);
        let s = md.anchor(Point2::new(0.5, 0.5)).unwrap();
        let t = md.anchor(Point2::new(2.5, 0.5)).unwrap();
        let p = md.shortest_path(&s, &t).unwrap();
        assert!((p.length - 6.0).abs() < 1e-12, "{}", p.length);
        let wp = md.waypoints(s.point, &p, t.point);
        // start, first cell, turns at (0,2) and (2,2), last cell, goal.
        let expected = [(0.5, 0.5), (0.5, 2.5), (2.5, 2.5), (2.5, 0.5)];
        let got: Vec<(f64, f64)> = wp.iter().map(|p| (p.x, p.y)).collect();
        assert_eq!(got, expected);
    }

    #[test]
    fn diagonal_step_is_root_two_straight_steps() {
        let exact = SQRT_2 * STEP_STRAIGHT as f64;
        assert!((STEP_DIAGONAL as f64 - exact).abs() <= 0.5, "{exact}");
        // 0.05 m cells: a diagonal is 0.0707106781 m.
        assert!((cost_to_metres(STEP_DIAGONAL, 0.05) - 0.05 * SQRT_2).abs() < 1e-12);
    }

    #[test]
    fn sweep_settles_cells_in_order_of_the_a_star_cost() {
        // The wall-with-a-gap grid: the sweep from (0,0) must reach every
        // free cell, in non-decreasing cost, each with exactly the cost A*
        // finds to it.
        let g = grid_from_ascii(&["...", ".#.", ".#."], 1.0);
        let free = TraversableGrid::new(&g, &no_inflation());
        let md = MapDistance::new(&g, &free, 0.0);
        let s = md.anchor(Point2::new(0.5, 0.5)).unwrap();
        let mut tree = md.tree(&s);
        let swept: Vec<(usize, u64)> = md.sweep(&mut tree).collect();
        assert_eq!(tree.path(2), [0, 3, 6, 7, 8, 5, 2], "parents kept for the path");
        assert_eq!(swept.len(), 7, "every free cell once");
        assert!(swept.windows(2).all(|w| w[0].1 <= w[1].1));
        let mut astar = MapDistance::new(&g, &free, 0.0);
        for &(cell, cost) in &swept {
            let goal = astar.anchor(g.cell_centre(cell)).unwrap();
            assert_eq!(astar.shortest_path(&s, &goal).unwrap().cost, cost, "cell {cell}");
        }
        // Cell (2,0) is 6 straight steps away (up, across, down).
        assert_eq!(swept.last().unwrap(), &(2, 6 * STEP_STRAIGHT));
        assert_eq!(md.cells_expanded(), 7);
    }

    #[test]
    fn a_shared_tree_finds_the_a_star_cost_to_every_goal() {
        // Random walls; goals visited in a random order on one tree, some
        // refuted part-way: every goal reached gets A*'s exact cost, and
        // unreachable goals are reported so.
        let mut state = 7u64;
        let mut next = |m: u64| {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (state >> 33) % m
        };
        for _ in 0..40 {
            let (w, h) = (3 + next(20) as usize, 3 + next(20) as usize);
            let rows: Vec<String> =
                (0..h).map(|_| (0..w).map(|_| if next(4) == 0 { '#' } else { '.' }).collect()).collect();
            let rows: Vec<&str> = rows.iter().map(String::as_str).collect();
            let g = grid_from_ascii(&rows, 0.5);
            let free = TraversableGrid::new(&g, &no_inflation());
            let mut md = MapDistance::new(&g, &free, 0.0);
            let cells: Vec<usize> = (0..w * h).filter(|&c| !free.is_blocked(c)).collect();
            if cells.is_empty() {
                continue;
            }
            let start = md.anchor(g.cell_centre(cells[next(cells.len() as u64) as usize])).unwrap();
            let mut tree = md.tree(&start);
            for _ in 0..10 {
                let goal = md.anchor(g.cell_centre(cells[next(cells.len() as u64) as usize])).unwrap();
                let expected = md.shortest_path(&start, &goal).map(|p| p.cost);
                let give_up = next(3) == 0;
                let mut asked = 0;
                let got = md.reach(&mut tree, &goal, |f| {
                    asked += 1;
                    give_up && asked > 3 && expected.is_some_and(|e| f <= e)
                });
                match (got, expected) {
                    (Reach::Found(c), Some(e)) => assert_eq!(c, e, "{rows:?}"),
                    (Reach::Unreachable, None) | (Reach::Refuted, _) => {}
                    other => panic!("{other:?} {rows:?}"),
                }
                if let Reach::Found(_) = got {
                    let path = tree.path(goal.cell);
                    assert_eq!((path[0], *path.last().unwrap()), (start.cell, goal.cell));
                }
            }
        }
    }

    #[test]
    fn straight_paths_cost_the_octile_distance_or_are_refused() {
        // From (0,0) to (4,2): 2 diagonals and 2 straight steps. The wall
        // cell (1,1) blocks the diagonal-first path; the straight-first
        // path (right, right, then up-right twice) is free.
        let g = grid_from_ascii(&[".....", ".#...", "....."], 1.0);
        let free = TraversableGrid::new(&g, &no_inflation());
        let md = MapDistance::new(&g, &free, 0.0);
        let path = md.straight_path(0, 2 * 5 + 4).unwrap();
        assert_eq!(path, [0, 1, 2, 8, 14]);
        // From (0,0) to (2,2): the only octile path is the diagonal through
        // the wall.
        assert_eq!(md.straight_path(0, 2 * 5 + 2), None);
        assert_eq!(md.straight_path(3, 3), Some(vec![3]));
    }

    #[test]
    fn unreachable_goal_is_none() {
        let g = grid_from_ascii(&[".#.", ".#.", ".#."], 1.0);
        let free = TraversableGrid::new(&g, &no_inflation());
        let mut md = MapDistance::new(&g, &free, 0.0);
        let s = md.anchor(Point2::new(0.5, 0.5)).unwrap();
        let t = md.anchor(Point2::new(2.5, 0.5)).unwrap();
        assert!(md.shortest_path(&s, &t).is_none());
    }

    /// Snapping in a large disc searches the free-cell index; it must pick
    /// exactly the cell a scan of every cell of the disc picks (nearest,
    /// ties to the lowest index), on sparse, dense and empty maps.
    #[test]
    fn indexed_snapping_matches_a_scan_of_every_cell() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for (case, free_share) in [0.0, 0.0005, 0.01, 0.2].into_iter().enumerate() {
            let (width, height) = (203, 157);
            let cells = (0..width * height).map(|_| if rng.random::<f64>() < free_share { 0 } else { 100 }).collect();
            let g = OccupancyGrid { resolution: 0.1, origin_x: -3.0, origin_y: 2.0, origin_yaw: 0.0, width, height, cells };
            let free = TraversableGrid::new(&g, &no_inflation());
            for radius in [0.05, 2.0, 7.5, 1e9] {
                let search = MapDistance::new(&g, &free, radius);
                for _ in 0..40 {
                    let p = Point2::new(rng.random_range(-5.0..20.0), rng.random_range(0.0..20.0));
                    let (gx, gy) = g.to_grid(p);
                    let r = radius / g.resolution;
                    let mut brute: Option<(f64, usize)> = None;
                    for cell in 0..width * height {
                        let (i, j) = (cell % width, cell / width);
                        if free.is_blocked(cell) {
                            continue;
                        }
                        let d2 = (i as f64 + 0.5 - gx).powi(2) + (j as f64 + 0.5 - gy).powi(2);
                        if d2 <= r * r && brute.is_none_or(|(b, _)| d2 < b) {
                            brute = Some((d2, cell));
                        }
                    }
                    let own = {
                        let (ci, cj) = (gx.floor(), gy.floor());
                        (ci >= 0.0 && cj >= 0.0 && (ci as usize) < width && (cj as usize) < height)
                            .then(|| cj as usize * width + ci as usize)
                            .filter(|&c| !free.is_blocked(c))
                    };
                    let got = search.anchor(p).map(|a| a.cell);
                    let want = own.or(brute.map(|(_, c)| c));
                    assert_eq!(got, want, "case {case}, radius {radius}, point {p:?}");
                }
            }
        }
    }

    #[test]
    fn blocked_point_snaps_within_radius_only() {
        let g = grid_from_ascii(&["..#"], 1.0);
        let free = TraversableGrid::new(&g, &no_inflation());
        let near = MapDistance::new(&g, &free, 1.5);
        // The point (2.2, 0.5) is in the blocked cell 2; the free cell 1's
        // centre (1.5, 0.5) is 0.7 m away.
        let a = near.anchor(Point2::new(2.2, 0.5)).unwrap();
        assert_eq!(a.cell, 1);
        assert!((a.offset - 0.7).abs() < 1e-12);
        let far = MapDistance::new(&g, &free, 0.5);
        assert!(far.anchor(Point2::new(2.2, 0.5)).is_none());
        assert!(far.anchor(Point2::new(50.0, 0.5)).is_none(), "far off the map");
        assert!(far.anchor(Point2::new(f64::MAX, f64::MIN)).is_none());
    }
}
