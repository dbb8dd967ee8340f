//! The occupancy grid `M` (nav_msgs/OccupancyGrid semantics), the
//! traversable-cell mask the A* searches run on, and the walk over the
//! cells a segment crosses ([`traverse`]).

use crate::Point2;
use std::sync::{Arc, Mutex, OnceLock};
use std::ops::ControlFlow;

/// Value of an unknown cell in the int8 encoding (-1 as a byte).
pub const UNKNOWN: u8 = 0xFF;

/// An occupancy grid. Cells are kept as the bytes the client sent (int8 in
/// two's complement: 0xFF unknown, 0..=100 percent), so the map is never
/// copied on the way in.
///
/// It is built from its fields, as a `nav_msgs/OccupancyGrid` is:
///
/// ```
/// use alc_core::grid::UNKNOWN;
/// use alc_core::{OccupancyGrid, Point2};
///
/// // 4 m × 2 m of 0.5 m cells with its corner at (-1, 0): free, but
/// // for an obstacle at cell (1, 0) and an unknown cell (3, 1).
/// let mut cells = vec![0u8; 8 * 4];
/// cells[1] = 100;
/// cells[8 + 3] = UNKNOWN;
/// let grid = OccupancyGrid { resolution: 0.5, origin_x: -1.0, origin_y: 0.0, origin_yaw: 0.0, width: 8, height: 4, cells };
/// // Cell 1 is the second of the first row: centre (-0.25, 0.25).
/// assert_eq!(grid.cell_centre(1), Point2::new(-0.25, 0.25));
/// assert_eq!(grid.to_grid(Point2::new(0.0, 1.0)), (2.0, 2.0));
/// ```
#[derive(Clone, Debug)]
pub struct OccupancyGrid {
    /// Cell edge length, metres.
    pub resolution: f64,
    /// Map-frame position of the corner of cell (0, 0), metres.
    pub origin_x: f64,
    /// Map-frame position of the corner of cell (0, 0), metres.
    pub origin_y: f64,
    /// Heading of the grid x axis in the map frame, radians.
    pub origin_yaw: f64,
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// `width * height` cells, row-major from cell (0, 0).
    pub cells: Vec<u8>,
}

/// Which cells the robot may cross.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Traversability {
    /// Cells with occupancy >= this, percent, are obstacles.
    pub occupied_threshold: u8,
    /// Whether unknown cells may be crossed.
    pub allow_unknown: bool,
    /// Obstacles are inflated by this radius, metres.
    pub robot_radius: f64,
    /// Blocked start and goal cells snap to a free cell within this
    /// distance, metres.
    pub snap_radius: f64,
}

impl Default for Traversability {
    fn default() -> Self {
        Self { occupied_threshold: 65, allow_unknown: false, robot_radius: 0.2, snap_radius: 0.5 }
    }
}

impl OccupancyGrid {
    /// Continuous grid coordinates (in cells, cell (i, j) spans
    /// `[i, i+1) × [j, j+1)`) of a map-frame point.
    pub fn to_grid(&self, p: Point2) -> (f64, f64) {
        let (s, c) = self.origin_yaw.sin_cos();
        let dx = p.x - self.origin_x;
        let dy = p.y - self.origin_y;
        ((c * dx + s * dy) / self.resolution, (-s * dx + c * dy) / self.resolution)
    }

    /// Map-frame point of continuous grid coordinates.
    pub fn to_world(&self, gx: f64, gy: f64) -> Point2 {
        let (s, c) = self.origin_yaw.sin_cos();
        let (lx, ly) = (gx * self.resolution, gy * self.resolution);
        Point2::new(self.origin_x + c * lx - s * ly, self.origin_y + s * lx + c * ly)
    }

    /// Map-frame centre of the cell with linear index `idx`.
    pub fn cell_centre(&self, idx: usize) -> Point2 {
        let (i, j) = (idx % self.width, idx / self.width);
        self.to_world(i as f64 + 0.5, j as f64 + 0.5)
    }
}

/// One cell visited by [`traverse`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CellVisit {
    /// Column.
    pub i: usize,
    /// Row.
    pub j: usize,
    /// Linear index, `j * width + i`.
    pub index: usize,
    /// Where the path enters the cell: at the point `start + t * dir`
    /// (0 for the start cell).
    pub t: f64,
    /// Whether this is one of the two cells beside a cell corner that the
    /// path passes exactly through: the path only touches it at that
    /// corner, on its way to the diagonal cell.
    pub corner: bool,
}

/// How a [`traverse`] ended.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Traversal<B> {
    /// The visitor stopped it, with this value.
    Stopped(B),
    /// The path left the grid (the first cell outside it is not visited),
    /// or started outside it, or the input was not finite.
    LeftGrid,
    /// The path ends before its next cell boundary (beyond `max_t`).
    Reached,
}

/// Relative tolerance under which the path's next crossings of a column
/// boundary and of a row boundary count as one: it passes through a cell
/// corner.
const CORNER_TOLERANCE: f64 = 1e-9;

/// Visits, in order, the cells of a `width` × `height` grid that the path
/// `start + t * dir`, `0 <= t <= max_t`, passes through: Amanatides & Woo's
/// traversal, in continuous grid coordinates (cell `(i, j)` spans
/// `[i, i+1) × [j, j+1)`, as [`OccupancyGrid::to_grid`] gives them).
///
/// `visit` gets the start cell first (`t` = 0), then every cell the path
/// enters, with the `t` at which it enters it, while that `t <= max_t`.
/// `dir` need not be a unit vector: for a unit `dir`, `t` is a distance in
/// cells; with `dir = b - start` and `max_t` = 1 the path is the closed
/// segment from `start` to `b`. `max_t` may be infinite; the traversal then
/// runs until `visit` stops it or the path leaves the grid.
///
/// Corner rule: where the path passes exactly through a cell corner (its
/// next column and row boundary crossings, `tx` and `ty`, agree to
/// `|tx - ty| <= 1e-9 · (1 + t)`), the two cells beside the corner are
/// visited first (`corner` = true, the same `t`, those inside the grid:
/// first the one across the column boundary, then the one across the row
/// boundary), then the diagonal cell. So every cell whose closed square the
/// path crosses or touches at a corner is visited, and a path cannot slip
/// between two cells that meet only at a corner. (A path starting on, or
/// running exactly along, a cell boundary is in the cell whose half-open
/// square holds it: its cells across that boundary are not visited.)
///
/// Ends with [`Traversal::Stopped`] as soon as `visit` breaks (nothing
/// after that cell is visited); [`Traversal::Reached`] when the next cell
/// boundary lies beyond `max_t` (tested before the grid's edge: a path that
/// ends inside the grid has reached, however close to the edge), or for a
/// zero `dir` after the start cell; [`Traversal::LeftGrid`] when the next
/// cell is outside the grid. A start outside the grid, a non-finite `start`
/// or `dir`, or a NaN `max_t` visits nothing and is `LeftGrid`.
///
/// Cost: O(1) per cell visited, so O(cells crossed): from cell `(i, j)` to
/// cell `(i + Δi, j + Δj)`, `1 + |Δi| + |Δj|` cells, one more per corner
/// passed through. No allocation.
pub fn traverse<B>(
    width: usize,
    height: usize,
    start: (f64, f64),
    dir: (f64, f64),
    max_t: f64,
    mut visit: impl FnMut(CellVisit) -> ControlFlow<B>,
) -> Traversal<B> {
    let (gx, gy) = start;
    let (dx, dy) = dir;
    if !(gx.is_finite() && gy.is_finite() && dx.is_finite() && dy.is_finite()) || max_t.is_nan() {
        return Traversal::LeftGrid;
    }
    let cell = |i: i64, j: i64, t: f64, corner: bool| {
        (i >= 0 && j >= 0 && (i as u64) < width as u64 && (j as u64) < height as u64).then(|| {
            let (i, j) = (i as usize, j as usize);
            CellVisit { i, j, index: j * width + i, t, corner }
        })
    };
    let (mut i, mut j) = (gx.floor() as i64, gy.floor() as i64);
    let Some(mut here) = cell(i, j, 0.0, false) else { return Traversal::LeftGrid };
    let (si, sj) = (if dx > 0.0 { 1 } else { -1 }, if dy > 0.0 { 1 } else { -1 });
    // Parameter between consecutive column (row) boundaries, and up to the
    // first one.
    let delta = |d: f64| if d != 0.0 { 1.0 / d.abs() } else { f64::INFINITY };
    let first = |p: f64, d: f64| {
        if d > 0.0 {
            (p.floor() + 1.0 - p) / d
        } else if d < 0.0 {
            (p - p.floor()) / -d
        } else {
            f64::INFINITY
        }
    };
    let (tdx, tdy) = (delta(dx), delta(dy));
    let (mut tx, mut ty) = (first(gx, dx), first(gy, dy));
    loop {
        if let ControlFlow::Break(b) = visit(here) {
            return Traversal::Stopped(b);
        }
        let next = tx.min(ty);
        if next > max_t || next == f64::INFINITY {
            return Traversal::Reached;
        }
        if (tx - ty).abs() <= CORNER_TOLERANCE * (1.0 + next) {
            for (ci, cj) in [(i + si, j), (i, j + sj)] {
                if let Some(side) = cell(ci, cj, next, true)
                    && let ControlFlow::Break(b) = visit(side)
                {
                    return Traversal::Stopped(b);
                }
            }
            i += si;
            j += sj;
            tx += tdx;
            ty += tdy;
        } else if tx < ty {
            i += si;
            tx += tdx;
        } else {
            j += sj;
            ty += tdy;
        }
        match cell(i, j, next, false) {
            Some(c) => here = c,
            None => return Traversal::LeftGrid,
        }
    }
}

/// Smallest edge length of an inflation tile, cells (log2).
const MIN_TILE_SHIFT: u32 = 5;

/// The grid reduced to what the searches need: which cells are blocked
/// after inflation. Built once per request, and lazily: the map is cut into
/// 32 × 32 tiles, and a tile is inflated (over the tile plus a margin of the
/// robot radius) the first time a search asks about one of its cells (an exact Euclidean distance
/// transform in two linear passes: along the columns, then the lower
/// envelope of parabolas along the rows). A search that stays near the
/// robot, which is what branch and bound is for, then pays for the part of
/// the map it touches, not for the whole map (inflating a building's map in
/// full costs more than most searches). The answer for every cell is the same as
/// inflating the whole map at once: a cell's nearest obstacle within the
/// radius always lies inside its tile's margin.
///
/// Borrows the grid; nothing of it is copied. The inflated tiles may be
/// kept across requests on the same grid in a [`TileCache`]
/// ([`TraversableGrid::with_cache`]).
#[derive(Clone, Debug)]
pub struct TraversableGrid<'g> {
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// Cell edge length, metres.
    pub resolution: f64,
    grid: &'g OccupancyGrid,
    traversability: Traversability,
    /// Squared inflation radius in cells², with a tolerance; `None` when the
    /// radius is below one cell and inflates nothing.
    inflate_limit: Option<f64>,
    /// Cells of margin around a tile that can hold an obstacle within the
    /// radius of one of its cells.
    margin: usize,
    /// Tiles are `2^tile_shift` cells on a side.
    tile_shift: u32,
    tiles_x: usize,
    tiles: Tiles,
}

/// The tiles of one grid for one traversability, each inflated at most
/// once, by whichever search reaches it first (searches of concurrent
/// requests may share them).
type Tiles = Arc<[OnceLock<Box<[bool]>>]>;

/// What inflation depends on besides the grid: the threshold, whether
/// unknown cells block, and the radius (its bits).
type TileKey = (u8, bool, u64);

/// Inflated tiles of one grid, kept across requests on it: the server's
/// map cache holds one per map, so a second call on the same map finds the
/// tiles the first one inflated. One set of tiles per traversability, up
/// to [`TileCache::MAX_SETS`] (a request with yet another traversability
/// inflates tiles of its own, as without a cache). A set holds at most one
/// byte per cell (plus a box per tile); the cache's owner accounts for
/// `MAX_SETS` bytes per cell.
///
/// The cache must only ever be used with the grid it was made for: the
/// tiles are the inflation of that grid's cells.
#[derive(Debug, Default)]
pub struct TileCache {
    sets: Mutex<Vec<(TileKey, Tiles)>>,
}

impl TileCache {
    /// Traversabilities kept per grid.
    pub const MAX_SETS: usize = 2;

    /// Tiles inflated so far, over all sets.
    pub fn tiles_prepared(&self) -> usize {
        let sets = self.sets.lock().unwrap_or_else(|e| e.into_inner());
        sets.iter().map(|(_, t)| t.iter().filter(|t| t.get().is_some()).count()).sum()
    }

    /// The set for `key` of `count` tiles: the kept one, a new kept one, or
    /// (all sets taken by other keys) a new one that is not kept.
    fn tiles(&self, key: TileKey, count: usize) -> Tiles {
        let mut sets = self.sets.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((_, t)) = sets.iter().find(|(k, t)| *k == key && t.len() == count) {
            return t.clone();
        }
        let t = new_tiles(count);
        if sets.len() < Self::MAX_SETS {
            sets.push((key, t.clone()));
        }
        t
    }
}

fn new_tiles(count: usize) -> Tiles {
    (0..count).map(|_| OnceLock::new()).collect()
}

impl<'g> TraversableGrid<'g> {
    /// Marks obstacles (`occupancy >= occupied_threshold`), unknown cells
    /// unless allowed, and every cell whose centre lies within
    /// `robot_radius` of an obstacle cell's centre. O(1) here; the work is
    /// done per tile on first use.
    pub fn new(grid: &'g OccupancyGrid, t: &Traversability) -> Self {
        Self::build(grid, t, None)
    }

    /// [`TraversableGrid::new`] whose tiles are kept in `cache` for later
    /// requests on the same grid (and taken from it when an earlier request
    /// inflated them). The blocked cells are the same as without a cache.
    pub fn with_cache(grid: &'g OccupancyGrid, t: &Traversability, cache: &TileCache) -> Self {
        Self::build(grid, t, Some(cache))
    }

    fn build(grid: &'g OccupancyGrid, t: &Traversability, cache: Option<&TileCache>) -> Self {
        let radius_cells = t.robot_radius / grid.resolution;
        // Distinct cell centres are at least one cell apart, so a radius
        // below one cell inflates nothing. A small tolerance keeps cells at
        // exactly the radius blocked despite rounding in radius / resolution.
        let inflate_limit = (radius_cells >= 1.0).then_some(radius_cells * radius_cells * (1.0 + 1e-9));
        // Saturating: an absurd radius makes the whole map one tile, never
        // an overflow.
        let margin = inflate_limit.map_or(0, |l| (l.sqrt().floor() as usize).saturating_add(1));
        // Tiles at least twice the margin, so that inflating a tile never
        // reads more than ~4 times its area, whatever the radius: the whole
        // map then costs O(cells), as one transform over it would.
        let mut tile_shift = MIN_TILE_SHIFT;
        while (1usize << tile_shift) < margin.saturating_mul(2) && tile_shift < usize::BITS - 2 {
            tile_shift += 1;
        }
        let tile = 1usize << tile_shift;
        let tiles_x = grid.width.div_ceil(tile);
        let tiles_y = grid.height.div_ceil(tile);
        let count = tiles_x * tiles_y;
        let key = (t.occupied_threshold, t.allow_unknown, t.robot_radius.to_bits());
        let tiles = cache.map_or_else(|| new_tiles(count), |c| c.tiles(key, count));
        Self {
            width: grid.width,
            height: grid.height,
            resolution: grid.resolution,
            grid,
            traversability: *t,
            inflate_limit,
            margin,
            tile_shift,
            tiles_x,
            tiles,
        }
    }

    /// Whether the cell with linear index `idx` is blocked.
    #[inline]
    pub fn is_blocked(&self, idx: usize) -> bool {
        self.is_blocked_at(idx % self.width, idx / self.width)
    }

    /// Whether column `i`, row `j` (inside the grid) is blocked. Searches
    /// call this with coordinates they already have: the tile arithmetic is
    /// shifts and masks, no division.
    #[inline]
    pub fn is_blocked_at(&self, i: usize, j: usize) -> bool {
        let sh = self.tile_shift;
        let (ti, tj) = (i >> sh, j >> sh);
        let tile = self.tiles[tj * self.tiles_x + ti].get_or_init(|| self.inflate_tile(ti, tj));
        // Tiles on the map's right edge are narrower than the rest.
        let x0 = ti << sh;
        let tw = (self.width - x0).min(1 << sh);
        tile[(j - (tj << sh)) * tw + i - x0]
    }

    /// Whether column `i`, row `j` is inside the grid and free.
    #[inline]
    pub fn is_free(&self, i: i64, j: i64) -> bool {
        i >= 0 && j >= 0 && (i as usize) < self.width && (j as usize) < self.height && !self.is_blocked_at(i as usize, j as usize)
    }

    /// Tiles are `2^tile_shift()` cells on a side.
    pub fn tile_shift(&self) -> u32 {
        self.tile_shift
    }

    /// Tiles per row and per column.
    pub fn tile_counts(&self) -> (usize, usize) {
        (self.tiles_x, self.tiles.len() / self.tiles_x.max(1))
    }

    /// Free cells of tile (`ti`, `tj`), inflating it if it is not yet.
    pub fn free_in_tile(&self, ti: usize, tj: usize) -> usize {
        let tile = self.tiles[tj * self.tiles_x + ti].get_or_init(|| self.inflate_tile(ti, tj));
        tile.iter().filter(|&&b| !b).count()
    }

    /// Tiles inflated so far (of `ceil(width/T) * ceil(height/T)` for tiles
    /// of `T` = 32 cells, or more for radii beyond 16 cells).
    pub fn tiles_prepared(&self) -> usize {
        self.tiles.iter().filter(|t| t.get().is_some()).count()
    }

    /// The blocked flags of tile (`ti`, `tj`), row-major over the part of
    /// the tile inside the map.
    fn inflate_tile(&self, ti: usize, tj: usize) -> Box<[bool]> {
        let t = &self.traversability;
        let obstacle = |c: u8| c != UNKNOWN && c >= t.occupied_threshold;
        let tile = 1usize << self.tile_shift;
        let (x0, y0) = (ti * tile, tj * tile);
        let (x1, y1) = ((x0 + tile).min(self.width), (y0 + tile).min(self.height));
        let tw = x1 - x0;
        let mut out = vec![false; tw * (y1 - y0)].into_boxed_slice();
        let cells = &self.grid.cells;
        match self.inflate_limit {
            None => {
                for j in y0..y1 {
                    for i in x0..x1 {
                        out[(j - y0) * tw + i - x0] = obstacle(cells[j * self.width + i]);
                    }
                }
            }
            Some(limit) => {
                let m = self.margin;
                let (wx0, wy0) = (x0.saturating_sub(m), y0.saturating_sub(m));
                let (wx1, wy1) = (x1.saturating_add(m).min(self.width), y1.saturating_add(m).min(self.height));
                let (ww, wh) = (wx1 - wx0, wy1 - wy0);
                // Pass 1, down the columns: distance to the nearest
                // obstacle in the same column of the window (NONE if there
                // is none). Row-major, so it streams through memory.
                let mut vertical = vec![NONE; ww * wh];
                // Saturating steps keep NONE (i64::MAX) infinite without a
                // branch, so both loops vectorize.
                for j in 0..wh {
                    let cells_row = &cells[(wy0 + j) * self.width + wx0..(wy0 + j) * self.width + wx1];
                    let (done, rest) = vertical.split_at_mut(j * ww);
                    let above = if j > 0 { &done[(j - 1) * ww..] } else { &[][..] };
                    for (i, (v, &c)) in rest[..ww].iter_mut().zip(cells_row).enumerate() {
                        let from_above = above.get(i).map_or(NONE, |a| a.saturating_add(1));
                        *v = if obstacle(c) { 0 } else { from_above };
                    }
                }
                for j in (0..wh.saturating_sub(1)).rev() {
                    let (head, tail) = vertical.split_at_mut((j + 1) * ww);
                    for (v, b) in head[j * ww..].iter_mut().zip(&tail[..ww]) {
                        *v = (*v).min(b.saturating_add(1));
                    }
                }
                // Pass 2, along each row of the tile: the exact squared
                // distance, min over p of (q - p)² + vertical[p]², by the
                // lower envelope of parabolas (Meijster et al., integer).
                let far = i64::try_from(m).unwrap_or(i64::MAX);
                let mut f = vec![0i64; ww];
                let mut d = vec![0i64; ww];
                let mut s_ = vec![0usize; ww];
                let mut t_ = vec![0i64; ww];
                for j in y0..y1 {
                    let jw = j - wy0;
                    let row = &vertical[jw * ww..(jw + 1) * ww];
                    // Most rows of a building map have no obstacle within
                    // the margin of any column: then no cell of the row is
                    // within the radius (every distance is >= m > radius).
                    if row.iter().all(|&v| v >= far) {
                        continue;
                    }
                    for (fi, &v) in f.iter_mut().zip(row) {
                        *fi = if v == NONE { NONE } else { v * v };
                    }
                    lower_envelope(&f, &mut d, &mut s_, &mut t_);
                    for i in x0..x1 {
                        let di = d[i - wx0];
                        out[(j - y0) * tw + i - x0] = di != NONE && di as f64 <= limit;
                    }
                }
            }
        }
        if !t.allow_unknown {
            for j in y0..y1 {
                for i in x0..x1 {
                    out[(j - y0) * tw + i - x0] |= cells[j * self.width + i] == UNKNOWN;
                }
            }
        }
        out
    }
}

/// Exact squared Euclidean distance transform, in cells², from every cell's
/// centre to the nearest cell with `seed == true` (infinity where there is
/// none). Linear time: Felzenszwalb & Huttenlocher's lower envelope of
/// parabolas, run along columns and then along rows.
pub fn squared_distance_transform(seed: &[bool], width: usize, height: usize) -> Vec<f64> {
    let mut out: Vec<f64> =
        seed.iter().map(|&s| if s { 0.0 } else { f64::INFINITY }).collect();
    let n = width.max(height);
    let mut f = vec![0.0; n];
    let mut d = vec![0.0; n];
    let mut v = vec![0usize; n];
    let mut z = vec![0.0; n + 1];
    for i in 0..width {
        for j in 0..height {
            f[j] = out[j * width + i];
        }
        dt_1d(&f[..height], &mut d[..height], &mut v, &mut z);
        for j in 0..height {
            out[j * width + i] = d[j];
        }
    }
    for j in 0..height {
        let row = &mut out[j * width..(j + 1) * width];
        f[..width].copy_from_slice(row);
        dt_1d(&f[..width], &mut d[..width], &mut v, &mut z);
        row.copy_from_slice(&d[..width]);
    }
    out
}

/// No obstacle: an infinite squared distance.
const NONE: i64 = i64::MAX;

/// `d[q] = min_p (q - p)² + f[p]` for non-negative `f` where [`NONE`]
/// entries are infinite (and `d` is [`NONE`] where every entry is), in
/// linear time and exact integer arithmetic: the lower envelope of the
/// parabolas rooted at each finite `p` (Meijster, Roerdink & Hesselink
/// 2000, phase 2). `s` and `t` are scratch of `f`'s length.
fn lower_envelope(f: &[i64], d: &mut [i64], s: &mut [usize], t: &mut [i64]) {
    let n = f.len();
    let Some(first) = f.iter().position(|&x| x != NONE) else {
        d.fill(NONE);
        return;
    };
    let value = |x: i64, p: usize| (x - p as i64).pow(2) + f[p];
    // First x at which the parabola of u lies below that of p (p < u).
    let sep = |p: usize, u: usize| {
        let (pi, ui) = (p as i64, u as i64);
        (ui * ui - pi * pi + f[u] - f[p]).div_euclid(2 * (ui - pi))
    };
    let mut q: isize = 0;
    s[0] = first;
    t[0] = 0;
    #[allow(clippy::needless_range_loop)] // u indexes f, s and t, and is a coordinate
    for u in first + 1..n {
        if f[u] == NONE {
            continue;
        }
        while q >= 0 && value(t[q as usize], s[q as usize]) > value(t[q as usize], u) {
            q -= 1;
        }
        if q < 0 {
            q = 0;
            s[0] = u;
            t[0] = 0;
        } else {
            let w = 1 + sep(s[q as usize], u);
            if w < n as i64 {
                q += 1;
                s[q as usize] = u;
                t[q as usize] = w;
            }
        }
    }
    for u in (0..n).rev() {
        d[u] = value(u as i64, s[q as usize]);
        if u as i64 == t[q as usize] {
            q -= 1;
        }
    }
}

/// One-dimensional squared distance transform `d[q] = min_p (q - p)² + f[p]`.
fn dt_1d(f: &[f64], d: &mut [f64], v: &mut [usize], z: &mut [f64]) {
    let n = f.len();
    // Parabolas rooted at infinite samples never win; skip them.
    let mut k: isize = -1;
    for q in 0..n {
        if !f[q].is_finite() {
            continue;
        }
        loop {
            if k < 0 {
                k = 0;
                v[0] = q;
                z[0] = f64::NEG_INFINITY;
                z[1] = f64::INFINITY;
                break;
            }
            let p = v[k as usize];
            let s = ((f[q] + (q * q) as f64) - (f[p] + (p * p) as f64)) / (2.0 * (q as f64 - p as f64));
            if s <= z[k as usize] {
                k -= 1;
                continue;
            }
            k += 1;
            v[k as usize] = q;
            z[k as usize] = s;
            z[k as usize + 1] = f64::INFINITY;
            break;
        }
    }
    if k < 0 {
        d.iter_mut().for_each(|x| *x = f64::INFINITY);
        return;
    }
    let mut k = 0usize;
    for (q, dq) in d.iter_mut().enumerate() {
        while z[k + 1] < q as f64 {
            k += 1;
        }
        let p = v[k];
        let diff = q as f64 - p as f64;
        *dq = diff * diff + f[p];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn brute_force(seed: &[bool], w: usize, h: usize) -> Vec<f64> {
        (0..w * h)
            .map(|c| {
                let (ci, cj) = ((c % w) as f64, (c / w) as f64);
                (0..w * h)
                    .filter(|&s| seed[s])
                    .map(|s| {
                        let (si, sj) = ((s % w) as f64, (s / w) as f64);
                        (ci - si).powi(2) + (cj - sj).powi(2)
                    })
                    .fold(f64::INFINITY, f64::min)
            })
            .collect()
    }

    #[test]
    fn distance_transform_matches_brute_force() {
        let (w, h) = (13, 7);
        let mut state = 12345u64;
        for _ in 0..20 {
            let seed: Vec<bool> = (0..w * h)
                .map(|_| {
                    state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                    (state >> 60) == 0
                })
                .collect();
            assert_eq!(squared_distance_transform(&seed, w, h), brute_force(&seed, w, h));
        }
        assert!(squared_distance_transform(&[false; 6], 3, 2).iter().all(|d| d.is_infinite()));
    }

    fn grid(width: usize, height: usize, cells: Vec<u8>) -> OccupancyGrid {
        OccupancyGrid { resolution: 0.1, origin_x: 0.0, origin_y: 0.0, origin_yaw: 0.0, width, height, cells }
    }

    #[test]
    fn inflation_blocks_cells_within_robot_radius() {
        // One obstacle in the middle of a 7x7 grid, radius 0.2 m = 2 cells:
        // blocked cells are those with (di² + dj²) <= 4, i.e. 13 cells.
        let mut cells = vec![0u8; 49];
        cells[3 * 7 + 3] = 100;
        let g = grid(7, 7, cells);
        let t = TraversableGrid::new(&g, &Traversability { robot_radius: 0.2, ..Default::default() });
        let blocked = (0..49).filter(|&c| t.is_blocked(c)).count();
        assert_eq!(blocked, 13);
        assert!(t.is_blocked(3 * 7 + 1) && !t.is_blocked(2 * 7 + 1));
    }

    #[test]
    fn tiled_inflation_matches_inflating_the_whole_map() {
        // Maps larger than a tile with random obstacles and unknown cells;
        // the reference inflates the whole map with one distance transform.
        let mut state = 99u64;
        let mut next = || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            state >> 33
        };
        // The last case has a 2.5 m radius = 25 cells: 64-cell tiles.
        for (w, h, radius) in [(70, 45, 0.35), (33, 97, 0.1), (64, 64, 0.05), (40, 40, 0.2), (150, 70, 2.5)] {
            let cells: Vec<u8> = (0..w * h)
                .map(|_| match next() % 50 {
                    0 => 100,
                    1 => UNKNOWN,
                    2 => 70,
                    _ => 10,
                })
                .collect();
            let g = grid(w, h, cells);
            for allow_unknown in [false, true] {
                let tr = Traversability { robot_radius: radius, allow_unknown, ..Default::default() };
                let obstacle: Vec<bool> = g.cells.iter().map(|&c| c != UNKNOWN && c >= 65).collect();
                let d2 = squared_distance_transform(&obstacle, w, h);
                let r = radius / g.resolution;
                let lazy = TraversableGrid::new(&g, &tr);
                assert_eq!(lazy.tiles_prepared(), 0, "nothing is inflated up front");
                for c in 0..w * h {
                    let inflated = if r >= 1.0 { d2[c] <= r * r * (1.0 + 1e-9) } else { obstacle[c] };
                    let expected = inflated || (g.cells[c] == UNKNOWN && !allow_unknown);
                    assert_eq!(lazy.is_blocked(c), expected, "{w}x{h} r {radius} cell {c}");
                }
                let tile = if radius > 1.6 { 64 } else { 32 };
                assert_eq!(lazy.tiles_prepared(), w.div_ceil(tile) * h.div_ceil(tile));
            }
        }
    }

    #[test]
    fn integer_lower_envelope_matches_brute_force() {
        let mut state = 5u64;
        for n in 1..40 {
            for _ in 0..20 {
                let f: Vec<i64> = (0..n)
                    .map(|_| {
                        state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                        let v = ((state >> 40) % 60) as i64;
                        if v >= 50 { NONE } else { v }
                    })
                    .collect();
                let (mut d, mut s, mut t) = (vec![0; n], vec![0; n], vec![0; n]);
                lower_envelope(&f, &mut d, &mut s, &mut t);
                for (q, &dq) in d.iter().enumerate() {
                    let expected = (0..n)
                        .filter(|&p| f[p] != NONE)
                        .map(|p| (q as i64 - p as i64).pow(2) + f[p])
                        .min()
                        .unwrap_or(NONE);
                    assert_eq!(dq, expected, "f {f:?} q {q}");
                }
            }
        }
    }

    #[test]
    fn absurd_radii_make_one_tile_not_an_overflow() {
        // One obstacle: with a radius larger than the map (or than any
        // number of cells), every cell is blocked; with no obstacle, none.
        let mut cells = vec![0u8; 50 * 40];
        cells[7] = 100;
        let g = grid(50, 40, cells);
        for radius in [1e3, 1e300, f64::MAX] {
            let t = TraversableGrid::new(&g, &Traversability { robot_radius: radius, ..Default::default() });
            assert!((0..50 * 40).all(|c| t.is_blocked(c)), "radius {radius}");
            assert_eq!(t.tiles_prepared(), 1);
        }
        let empty = grid(50, 40, vec![0; 2000]);
        let t = TraversableGrid::new(&empty, &Traversability { robot_radius: 1e300, ..Default::default() });
        assert!((0..2000).all(|c| !t.is_blocked(c)));
    }

    #[test]
    fn thresholds_and_unknown_cells() {
        let cells = vec![64, 65, UNKNOWN, 0];
        let g = grid(4, 1, cells);
        let strict = TraversableGrid::new(&g, &Traversability { robot_radius: 0.0, ..Default::default() });
        assert_eq!((0..4).map(|c| strict.is_blocked(c)).collect::<Vec<_>>(), [false, true, true, false]);
        let lenient = TraversableGrid::new(&g, &Traversability { robot_radius: 0.0, allow_unknown: true, ..Default::default() });
        assert!(!lenient.is_blocked(2));
    }

    #[test]
    fn world_grid_round_trip_with_rotated_origin() {
        let g = OccupancyGrid { resolution: 0.05, origin_x: 1.0, origin_y: -2.0, origin_yaw: std::f64::consts::FRAC_PI_2, width: 10, height: 10, cells: vec![0; 100] };
        // With the grid rotated +90°, grid +x points along map +y.
        let p = g.to_world(2.0, 0.0);
        assert!((p.x - 1.0).abs() < 1e-12 && (p.y - -1.9).abs() < 1e-12);
        let (gx, gy) = g.to_grid(Point2::new(0.7, -1.5));
        let back = g.to_world(gx, gy);
        assert!((back.x - 0.7).abs() < 1e-12 && (back.y - -1.5).abs() < 1e-12);
    }

    /// A visit as `(i, j, t, corner)`.
    type Visit = (usize, usize, f64, bool);

    /// Every visit of a traversal that is never stopped, and how it ended.
    fn walk(w: usize, h: usize, start: (f64, f64), dir: (f64, f64), max_t: f64) -> (Vec<Visit>, Traversal<()>) {
        let mut seen = Vec::new();
        let end = traverse(w, h, start, dir, max_t, |c| {
            assert_eq!(c.index, c.j * w + c.i);
            seen.push((c.i, c.j, c.t, c.corner));
            ControlFlow::Continue(())
        });
        (seen, end)
    }

    #[test]
    fn traverse_a_horizontal_ray() {
        // From (0.5, 2.5) along +x: the column boundaries x = 1, 2, 3 at
        // t = 0.5, 1.5, 2.5; x = 4 at t = 3.5 is beyond 3.2.
        let (seen, end) = walk(10, 5, (0.5, 2.5), (1.0, 0.0), 3.2);
        assert_eq!(seen, [(0, 2, 0.0, false), (1, 2, 0.5, false), (2, 2, 1.5, false), (3, 2, 2.5, false)]);
        assert_eq!(end, Traversal::Reached);
        // A boundary exactly at max_t is crossed.
        let (seen, end) = walk(10, 5, (0.5, 2.5), (1.0, 0.0), 1.5);
        assert_eq!(seen.last(), Some(&(2, 2, 1.5, false)));
        assert_eq!(end, Traversal::Reached);
        // Leftwards from x = 2.25: x = 2 at t = 0.25, x = 1 at t = 1.25.
        let (seen, end) = walk(10, 5, (2.25, 2.5), (-1.0, 0.0), 1.5);
        assert_eq!(seen, [(2, 2, 0.0, false), (1, 2, 0.25, false), (0, 2, 1.25, false)]);
        assert_eq!(end, Traversal::Reached);
        // `dir` is not normalized: t is in units of it. Up (0, 4) from
        // y = 0.5 to y = 4.5 (t = 1): rows 1..=4 at t = 1/8, 3/8, 5/8, 7/8.
        let (seen, end) = walk(10, 5, (3.5, 0.5), (0.0, 4.0), 1.0);
        assert_eq!(seen, [(3, 0, 0.0, false), (3, 1, 0.125, false), (3, 2, 0.375, false), (3, 3, 0.625, false), (3, 4, 0.875, false)]);
        assert_eq!(end, Traversal::Reached);
    }

    #[test]
    fn traverse_a_diagonal_through_corners() {
        // From the centre of (0, 0) along (1, 1): through the corners (1, 1)
        // at t = 0.5 and (2, 2) at t = 1.5. At each, the cell across the
        // column boundary, then the one across the row boundary (both
        // `corner`), then the diagonal cell.
        let (seen, end) = walk(10, 10, (0.5, 0.5), (1.0, 1.0), 2.0);
        assert_eq!(
            seen,
            [
                (0, 0, 0.0, false),
                (1, 0, 0.5, true),
                (0, 1, 0.5, true),
                (1, 1, 0.5, false),
                (2, 1, 1.5, true),
                (1, 2, 1.5, true),
                (2, 2, 1.5, false),
            ]
        );
        assert_eq!(end, Traversal::Reached);
        // Down and left along the unit diagonal (t in cells): the corner
        // (2, 2) at t = 0.5·√2; the next, (1, 1), at 1.5·√2 > 2.
        let d = std::f64::consts::FRAC_1_SQRT_2;
        let (seen, end) = walk(10, 10, (2.5, 2.5), (-d, -d), 2.0);
        let t = 0.5 / d;
        assert_eq!(seen, [(2, 2, 0.0, false), (1, 2, t, true), (2, 1, t, true), (1, 1, t, false)]);
        assert_eq!(end, Traversal::Reached);
        // Off the corner by 1e-6 of a cell, more than the tolerance: the
        // row boundary first, then the column boundary, no corner cells.
        let (seen, _) = walk(10, 10, (0.5, 0.500001), (1.0, 1.0), 0.9);
        let cells: Vec<_> = seen.iter().map(|&(i, j, _, c)| (i, j, c)).collect();
        assert_eq!(cells, [(0, 0, false), (0, 1, false), (1, 1, false)]);
        assert!((seen[1].2 - 0.499999).abs() < 1e-12 && seen[2].2 == 0.5);
        // Off by 1e-12, within it: a corner.
        let (seen, _) = walk(10, 10, (0.5, 0.5 + 1e-12), (1.0, 1.0), 0.9);
        let cells: Vec<_> = seen.iter().map(|&(i, j, _, c)| (i, j, c)).collect();
        assert_eq!(cells, [(0, 0, false), (1, 0, true), (0, 1, true), (1, 1, false)]);
    }

    #[test]
    fn traverse_stops_where_the_visitor_says() {
        // Stopping at a corner cell: nothing after it is visited.
        let mut seen = Vec::new();
        let end = traverse(10, 10, (0.5, 0.5), (1.0, 1.0), 5.0, |c| {
            seen.push((c.i, c.j));
            if (c.i, c.j) == (0, 1) { ControlFlow::Break(c.t) } else { ControlFlow::Continue(()) }
        });
        assert_eq!(end, Traversal::Stopped(0.5));
        assert_eq!(seen, [(0, 0), (1, 0), (0, 1)]);
        // Stopping at the start cell.
        let end = traverse(10, 10, (4.5, 4.5), (1.0, 0.0), 5.0, |c| ControlFlow::Break(c.index));
        assert_eq!(end, Traversal::Stopped(44));
    }

    #[test]
    fn traverse_within_one_cell() {
        // From (3.2, 1.7) to (3.8, 1.1): the next boundaries are at t = 4/3
        // (x = 4) and 7/6 (y = 1), both beyond the end.
        let (seen, end) = walk(10, 10, (3.2, 1.7), (0.6, -0.6), 1.0);
        assert_eq!(seen, [(3, 1, 0.0, false)]);
        assert_eq!(end, Traversal::Reached);
        // A zero direction, even with no end: the start cell only.
        for max_t in [0.0, 1.0, f64::INFINITY] {
            let (seen, end) = walk(10, 10, (3.2, 1.7), (0.0, 0.0), max_t);
            assert_eq!(seen, [(3, 1, 0.0, false)]);
            assert_eq!(end, Traversal::Reached);
        }
    }

    #[test]
    fn traverse_a_ray_leaving_the_grid() {
        // Along +x from (8.5, 1.5) in a 10-wide grid: x = 10 at t = 1.5.
        let (seen, end) = walk(10, 5, (8.5, 1.5), (1.0, 0.0), 5.0);
        assert_eq!(seen, [(8, 1, 0.0, false), (9, 1, 0.5, false)]);
        assert_eq!(end, Traversal::LeftGrid);
        // Ending just short of the edge is reaching, not leaving.
        let (seen, end) = walk(10, 5, (8.5, 1.5), (1.0, 0.0), 1.4);
        assert_eq!(seen.len(), 2);
        assert_eq!(end, Traversal::Reached);
        // Infinite: until the edge.
        let (seen, end) = walk(10, 5, (8.5, 1.5), (-1.0, 0.0), f64::INFINITY);
        assert_eq!(seen.len(), 9);
        assert_eq!(end, Traversal::LeftGrid);
        // Out through the grid's corner: the corner cells outside are not
        // visited.
        let (seen, end) = walk(10, 10, (8.5, 8.5), (1.0, 1.0), 5.0);
        assert_eq!(seen, [(8, 8, 0.0, false), (9, 8, 0.5, true), (8, 9, 0.5, true), (9, 9, 0.5, false)]);
        assert_eq!(end, Traversal::LeftGrid);
        // Through a corner on the bottom edge: the corner cell inside is.
        let (seen, end) = walk(10, 10, (8.5, 0.5), (1.0, -1.0), 5.0);
        assert_eq!(seen, [(8, 0, 0.0, false), (9, 0, 0.5, true)]);
        assert_eq!(end, Traversal::LeftGrid);
        // Starting outside (even towards the grid) or on bad input: nothing.
        for (start, dir, max_t) in [
            ((-0.5, 3.0), (1.0, 0.0), 5.0),
            ((3.0, 10.0), (0.0, -1.0), 5.0),
            ((f64::NAN, 3.0), (1.0, 0.0), 5.0),
            ((3.0, 3.0), (f64::INFINITY, 0.0), 5.0),
            ((3.0, 3.0), (1.0, 0.0), f64::NAN),
        ] {
            assert_eq!(walk(10, 10, start, dir, max_t), (vec![], Traversal::LeftGrid), "{start:?} {dir:?} {max_t}");
        }
        // An empty grid has no inside.
        assert_eq!(walk(0, 0, (0.0, 0.0), (1.0, 0.0), 5.0), (vec![], Traversal::LeftGrid));
    }

    /// Every cell of the grid whose closed square the segment
    /// `start + t·dir`, `0 <= t <= max_t`, meets, with the least such `t`
    /// (slab test), by linear index.
    fn squares_met(w: usize, h: usize, start: (f64, f64), dir: (f64, f64), max_t: f64) -> Vec<(usize, f64)> {
        let mut out = Vec::new();
        for idx in 0..w * h {
            let (lo_x, lo_y) = ((idx % w) as f64, (idx / w) as f64);
            let (mut t0, mut t1) = (0.0f64, max_t);
            for (p, d, lo) in [(start.0, dir.0, lo_x), (start.1, dir.1, lo_y)] {
                if d == 0.0 {
                    if p < lo || p > lo + 1.0 {
                        t0 = f64::INFINITY;
                    }
                } else {
                    let (a, b) = ((lo - p) / d, (lo + 1.0 - p) / d);
                    t0 = t0.max(a.min(b));
                    t1 = t1.min(a.max(b));
                }
            }
            if t0 <= t1 {
                out.push((idx, t0));
            }
        }
        out
    }

    /// The traversal's cells (by linear index, each once) are exactly the
    /// squares the segment meets, in the order it meets them, each with
    /// the `t` it meets it at.
    fn assert_traversal_is_squares_met(w: usize, h: usize, start: (f64, f64), dir: (f64, f64), max_t: f64) {
        let (seen, _) = walk(w, h, start, dir, max_t);
        let mut got: Vec<(usize, f64)> = seen.iter().map(|&(i, j, t, _)| (j * w + i, t)).collect();
        assert!(got.windows(2).all(|p| p[0].1 <= p[1].1), "t goes down: {got:?}");
        got.sort_by_key(|&(idx, _)| idx);
        let expected = squares_met(w, h, start, dir, max_t);
        let ids = |v: &[(usize, f64)]| v.iter().map(|&(idx, _)| idx).collect::<Vec<_>>();
        assert_eq!(ids(&got), ids(&expected), "{w}x{h} from {start:?} along {dir:?} to {max_t}");
        for (&(idx, a), &(_, b)) in got.iter().zip(&expected) {
            assert!((a - b).abs() <= 1e-9 * (1.0 + b), "cell {idx}: t {a} against {b}");
        }
    }

    #[test]
    fn traverse_visits_the_squares_a_random_segment_meets() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(17);
        for _ in 0..3000 {
            let (w, h) = (rng.random_range(1..30usize), rng.random_range(1..30usize));
            let start = (rng.random_range(0.0..w as f64), rng.random_range(0.0..h as f64));
            let angle = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
            // A unit direction (t in cells) or any length of one.
            let scale = if rng.random::<bool>() { 1.0 } else { rng.random_range(0.01..50.0) };
            let dir = (scale * angle.cos(), scale * angle.sin());
            let max_t = rng.random_range(0.0..40.0) / scale;
            assert_traversal_is_squares_met(w, h, start, dir, max_t);
        }
    }

    #[test]
    fn traverse_visits_the_squares_a_centre_to_centre_segment_meets() {
        // Whole-cell offsets between centres pass through corners exactly
        // (wherever the offset has a common odd factor, e.g. (3, 3) or
        // (1, 3)); the corner cells are the squares the segment touches
        // only there.
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(18);
        let mut corners = 0;
        for _ in 0..3000 {
            let (w, h) = (rng.random_range(1..20usize), rng.random_range(1..20usize));
            let start = (rng.random_range(0..w) as f64 + 0.5, rng.random_range(0..h) as f64 + 0.5);
            let dir = (rng.random_range(-25..=25) as f64, rng.random_range(-25..=25) as f64);
            let (seen, _) = walk(w, h, start, dir, 1.0);
            corners += seen.iter().filter(|v| v.3).count();
            assert_traversal_is_squares_met(w, h, start, dir, 1.0);
        }
        assert!(corners > 1000, "{corners} corner cells");
    }
}
