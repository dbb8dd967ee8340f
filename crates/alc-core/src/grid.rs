//! The occupancy grid `M` (nav_msgs/OccupancyGrid semantics) and the
//! traversable-cell mask the A* searches run on.

use crate::Point2;
use std::cell::OnceCell;

/// Value of an unknown cell in the int8 encoding (-1 as a byte).
pub const UNKNOWN: u8 = 0xFF;

/// An occupancy grid. Cells are kept as the bytes the client sent (int8 in
/// two's complement: 0xFF unknown, 0..=100 percent), so the map is never
/// copied on the way in.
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

/// Smallest edge length of an inflation tile, cells (log2).
const MIN_TILE_SHIFT: u32 = 5;

/// The grid reduced to what the searches need: which cells are blocked
/// after inflation. Built once per request, and lazily: the map is cut into
/// 32 × 32 tiles, and a tile is inflated (over the tile plus a margin of the
/// robot radius) the first time a search asks about one of its cells (an exact Euclidean distance
/// transform in two linear passes: along the columns, then the lower
/// envelope of parabolas along the rows). A search that stays near the
/// robot, which is what branch and bound is for, then pays for the part of
/// the map it touches, not for the whole map (a 1006 × 1674 map takes about
/// 60 ms to inflate in full). The answer for every cell is the same as
/// inflating the whole map at once: a cell's nearest obstacle within the
/// radius always lies inside its tile's margin.
///
/// Borrows the grid; nothing of it is copied.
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
    tiles: Vec<OnceCell<Box<[bool]>>>,
}

impl<'g> TraversableGrid<'g> {
    /// Marks obstacles (`occupancy >= occupied_threshold`), unknown cells
    /// unless allowed, and every cell whose centre lies within
    /// `robot_radius` of an obstacle cell's centre. O(1) here; the work is
    /// done per tile on first use.
    pub fn new(grid: &'g OccupancyGrid, t: &Traversability) -> Self {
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
            tiles: (0..tiles_x * tiles_y).map(|_| OnceCell::new()).collect(),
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
}
