//! SLAM-style variants of a ground-truth map: what gmapping, slam_toolbox
//! or Cartographer would have written for the same building.
//!
//! [`slam_style`] turns a ground-truth [`OccupancyGrid`] (walls as occupied
//! cells) into the kind of map a laser SLAM leaves, seeded and
//! deterministic, in four steps, in this order:
//!
//! 1. **Walls to unknown borders.** Every wall cell (occupancy at or above
//!    [`OCCUPIED_PERCENT`]) becomes unknown, so walls are where free space
//!    meets unknown, except [`SlamStyleOptions::wall_hit_fraction`] of the
//!    wall cells on the free side (those with a free 4-neighbour), kept
//!    occupied in short runs along the wall: the scattered hits a laser
//!    leaves.
//! 2. **Door and window leaks.** Fans of thin rays from a free cell next to
//!    a wall, pointing out of the room (within
//!    [`SlamStyleOptions::leak_tilt`] of the wall's normal), *through* the
//!    wall and on into the unknown beyond: the cells a ray crosses in the
//!    wall and beyond it become free, up to the ray's length or the next
//!    wall. This is what a laser seeing through a window or an open door
//!    leaves: free space the robot cannot drive to. A ray that meets
//!    unknown before a wall, or a wall thicker than
//!    [`SlamStyleOptions::leak_max_wall`], leaves nothing, and a fan is only
//!    placed where one of its rays gets well into the truth's unknown (else
//!    another start is drawn, up to [`LEAK_ATTEMPTS`] times).
//! 3. **Speckle.** Small unknown blobs (never-observed cells, as behind
//!    chair legs) inside free space.
//! 4. **Clutter.** Single occupied cells inside free space.
//!
//! Nothing else changes: the grid's resolution, origin and size are the
//! truth's, free cells stay free unless speckle or clutter lands on them,
//! and unknown cells stay unknown unless a leak crosses them. Every length
//! and density is in metres, so maps of any resolution get the same
//! physical treatment.
//!
//! All cell work is in grid coordinates; the origin's pose plays no part.

use alc_core::grid::{CellVisit, OccupancyGrid, UNKNOWN, traverse};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::ops::ControlFlow;

/// Known cells at and above this occupancy, percent, are walls; known cells
/// below it are free. (The service's default obstacle threshold, and the
/// map_server `occupied_thresh` of 0.65.)
pub const OCCUPIED_PERCENT: u8 = 65;

/// Start cells [`slam_style`] draws for one leak fan before it gives the
/// fan up: a fan is placed only where one of its rays gets half the
/// shortest fan length ([`SlamStyleOptions::leak_min_length`] / 2, at least
/// one cell) into the truth's unknown beyond a wall (a leak into known free
/// space would not show, nor one into a chair's unknown middle).
pub const LEAK_ATTEMPTS: usize = 32;

/// Most rays one leak fan may have: larger [`SlamStyleOptions::leak_rays`]
/// are taken as this.
pub const MAX_LEAK_RAYS: u32 = 360;

/// How [`slam_style`] degrades a map. Lengths in metres, angles in degrees,
/// densities per square metre (or per 100 m²) of the truth's free area.
/// Negative or non-finite values are taken as 0, fractions are clamped to
/// [0, 1], and a maximum below its minimum is taken as the minimum.
#[derive(Clone, Debug, PartialEq)]
pub struct SlamStyleOptions {
    /// Fraction (0..=1) of the free-side wall cells (wall cells with a free
    /// 4-neighbour) that stay occupied; every other wall cell becomes
    /// unknown. Default 0.15.
    pub wall_hit_fraction: f64,
    /// Longest run of kept wall hits along a wall, metres; each run's length
    /// is drawn uniformly from one cell to this. Default 0.3 m.
    pub wall_hit_run: f64,
    /// Unknown speckle blobs per square metre of free area. Default 0.3.
    pub speckle_density: f64,
    /// Largest extent of a speckle blob, metres: a blob lies in a square of
    /// side 1 cell to `max(1, floor(speckle_size / resolution))` cells
    /// (drawn uniformly), each of whose cells is unknown with probability
    /// 0.6 (its first always). Default 0.1 m.
    pub speckle_size: f64,
    /// Single occupied cells per square metre of free area. Default 0.1.
    pub clutter_density: f64,
    /// Door and window leak fans per 100 m² of free area. Default 3.
    pub leak_density: f64,
    /// Rays per leak fan, at most [`MAX_LEAK_RAYS`]. Default 7.
    pub leak_rays: u32,
    /// Angle between a fan's outermost rays, degrees. Default 10°.
    pub leak_spread: f64,
    /// Largest angle between a fan's middle ray and the wall's outward
    /// normal, degrees (drawn uniformly in ± this). Default 35°.
    pub leak_tilt: f64,
    /// Shortest fan length, metres, from its start cell. Default 1 m.
    pub leak_min_length: f64,
    /// Longest fan length, metres; a fan's length is drawn uniformly
    /// between the two, and each of its rays is 0.4 to 1 times that.
    /// Default 6 m.
    pub leak_max_length: f64,
    /// Thickest wall a leak ray goes through, metres along the ray.
    /// Default 0.5 m.
    pub leak_max_wall: f64,
}

impl Default for SlamStyleOptions {
    fn default() -> Self {
        Self {
            wall_hit_fraction: 0.15,
            wall_hit_run: 0.3,
            speckle_density: 0.3,
            speckle_size: 0.1,
            clutter_density: 0.1,
            leak_density: 3.0,
            leak_rays: 7,
            leak_spread: 10.0,
            leak_tilt: 35.0,
            leak_min_length: 1.0,
            leak_max_length: 6.0,
            leak_max_wall: 0.5,
        }
    }
}

/// What [`slam_style_with_stats`] did, in cells (multiply by the squared
/// resolution for square metres).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct SlamStyleStats {
    /// Wall cells of the truth (occupancy >= [`OCCUPIED_PERCENT`]).
    pub wall_cells: usize,
    /// Of those, the free-side ones (with a free 4-neighbour).
    pub free_side_wall_cells: usize,
    /// Wall cells still occupied in the result (kept hits that no leak
    /// crossed).
    pub wall_cells_kept: usize,
    /// Free cells of the truth.
    pub free_cells_before: usize,
    /// Free cells of the result.
    pub free_cells_after: usize,
    /// Leak fans asked for (the density times the free area).
    pub leaks_tried: usize,
    /// Leak fans placed: with a ray through a wall well into the truth's
    /// unknown (see [`LEAK_ATTEMPTS`]).
    pub leaks: usize,
    /// Rays through a wall, over all fans.
    pub leak_rays: usize,
    /// Cells not free in the truth that leaks made free.
    pub leak_cells: usize,
    /// Speckle blobs placed.
    pub speckles: usize,
    /// Free cells the speckle made unknown.
    pub speckle_cells: usize,
    /// Free cells made occupied (clutter).
    pub clutter_cells: usize,
}

/// A SLAM-style variant of `truth` (see the module documentation), the
/// same for the same `truth`, `seed` and `options`. A grid whose cells do
/// not match its size, or whose resolution is not a finite length > 0, is
/// returned unchanged.
pub fn slam_style(truth: &OccupancyGrid, seed: u64, options: &SlamStyleOptions) -> OccupancyGrid {
    slam_style_with_stats(truth, seed, options).0
}

/// [`slam_style`], with counts of what it did.
pub fn slam_style_with_stats(
    truth: &OccupancyGrid,
    seed: u64,
    options: &SlamStyleOptions,
) -> (OccupancyGrid, SlamStyleStats) {
    let (w, h) = (truth.width, truth.height);
    let valid = w.checked_mul(h) == Some(truth.cells.len()) && truth.resolution.is_finite() && truth.resolution > 0.0;
    if !valid || truth.cells.is_empty() {
        let stats = if valid { count(truth, &truth.cells) } else { SlamStyleStats::default() };
        return (truth.clone(), stats);
    }
    let o = Sanitized::of(options);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut stats = count(truth, &truth.cells);
    let mut variant = Variant { truth, res: truth.resolution, cells: truth.cells.clone() };

    let free: Vec<usize> = (0..truth.cells.len()).filter(|&k| is_free(truth.cells[k])).collect();
    let free_area = free.len() as f64 * variant.res * variant.res;

    variant.walls(&o, &mut rng);
    let (tried, leaks, rays) = variant.leaks(&o, free_area, free.len(), &mut rng);
    let (speckles, speckle_cells) = variant.speckle(&o, &free, free_area, &mut rng);
    let clutter = variant.clutter(&o, &free, free_area, &mut rng);

    let after = count(truth, &variant.cells);
    stats.wall_cells_kept = after.wall_cells_kept;
    stats.free_cells_after = after.free_cells_after;
    stats.leak_cells = after.leak_cells;
    stats.leaks_tried = tried;
    stats.leaks = leaks;
    stats.leak_rays = rays;
    stats.speckles = speckles;
    stats.speckle_cells = speckle_cells;
    stats.clutter_cells = clutter;
    (OccupancyGrid { cells: variant.cells, ..truth.clone() }, stats)
}

/// Whether a cell is free: known and below [`OCCUPIED_PERCENT`].
fn is_free(c: u8) -> bool {
    c != UNKNOWN && c < OCCUPIED_PERCENT
}

/// Whether a cell is a wall: known and at or above [`OCCUPIED_PERCENT`].
fn is_wall(c: u8) -> bool {
    c != UNKNOWN && c >= OCCUPIED_PERCENT
}

/// The counts that compare `cells` with the truth's.
fn count(truth: &OccupancyGrid, cells: &[u8]) -> SlamStyleStats {
    let mut s = SlamStyleStats::default();
    for (k, (&t, &c)) in truth.cells.iter().zip(cells).enumerate() {
        if is_wall(t) {
            s.wall_cells += 1;
            s.free_side_wall_cells += usize::from(neighbours4(truth.width, truth.height, k).any(|n| is_free(truth.cells[n])));
            s.wall_cells_kept += usize::from(is_wall(c));
        }
        s.free_cells_before += usize::from(is_free(t));
        s.free_cells_after += usize::from(is_free(c));
        s.leak_cells += usize::from(!is_free(t) && is_free(c));
    }
    s
}

/// The 4-neighbours of cell `k` inside a `w` × `h` grid.
fn neighbours4(w: usize, h: usize, k: usize) -> impl Iterator<Item = usize> {
    let (i, j) = (k % w, k / w);
    [(i > 0).then(|| k - 1), (i + 1 < w).then(|| k + 1), (j > 0).then(|| k - w), (j + 1 < h).then(|| k + w)]
        .into_iter()
        .flatten()
}

/// The 8-neighbours of cell `k` inside a `w` × `h` grid.
fn neighbours8(w: usize, h: usize, k: usize) -> impl Iterator<Item = usize> {
    let (i, j) = ((k % w) as i64, (k / w) as i64);
    (-1..=1_i64)
        .flat_map(move |dj| (-1..=1_i64).map(move |di| (i + di, j + dj)))
        .filter(move |&(x, y)| (x, y) != (i, j) && x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h)
        .map(move |(x, y)| y as usize * w + x as usize)
}

/// A number drawn uniformly from `[lo, hi)` (`lo` when they are equal).
fn uniform(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * rng.random::<f64>()
}

/// The options with every value in range.
struct Sanitized {
    hit_fraction: f64,
    hit_run: f64,
    speckle_density: f64,
    speckle_size: f64,
    clutter_density: f64,
    leak_density: f64,
    leak_rays: u32,
    leak_spread: f64,
    leak_tilt: f64,
    leak_min: f64,
    leak_max: f64,
    leak_max_wall: f64,
}

impl Sanitized {
    fn of(o: &SlamStyleOptions) -> Self {
        let nonneg = |v: f64| if v.is_finite() && v > 0.0 { v } else { 0.0 };
        let leak_min = nonneg(o.leak_min_length);
        Self {
            hit_fraction: nonneg(o.wall_hit_fraction).min(1.0),
            hit_run: nonneg(o.wall_hit_run),
            speckle_density: nonneg(o.speckle_density),
            speckle_size: nonneg(o.speckle_size),
            clutter_density: nonneg(o.clutter_density),
            leak_density: nonneg(o.leak_density),
            leak_rays: o.leak_rays.min(MAX_LEAK_RAYS),
            leak_spread: nonneg(o.leak_spread).min(360.0).to_radians(),
            leak_tilt: nonneg(o.leak_tilt).min(180.0).to_radians(),
            leak_min,
            leak_max: nonneg(o.leak_max_length).max(leak_min),
            leak_max_wall: nonneg(o.leak_max_wall),
        }
    }
}

/// How many of something a density over an area asks for, at most `cap`.
fn how_many(density: f64, area: f64, cap: usize) -> usize {
    let n = (density * area).round();
    if n.is_finite() && n > 0.0 { n.min(cap as f64) as usize } else { 0 }
}

/// The map being made from the truth.
struct Variant<'t> {
    truth: &'t OccupancyGrid,
    /// Metres per cell.
    res: f64,
    cells: Vec<u8>,
}

impl Variant<'_> {
    fn neighbours4(&self, k: usize) -> impl Iterator<Item = usize> {
        neighbours4(self.truth.width, self.truth.height, k)
    }

    fn neighbours8(&self, k: usize) -> impl Iterator<Item = usize> {
        neighbours8(self.truth.width, self.truth.height, k)
    }

    /// Step 1: walls become unknown, but for runs of kept hits on the free
    /// side, `hit_fraction` of the free-side wall cells (rounded down).
    fn walls(&mut self, o: &Sanitized, rng: &mut ChaCha8Rng) {
        let truth = &self.truth.cells[..];
        let mut free_side = vec![false; truth.len()];
        let mut order = Vec::new();
        for k in 0..truth.len() {
            if is_wall(truth[k]) {
                self.cells[k] = UNKNOWN;
                if self.neighbours4(k).any(|n| is_free(truth[n])) {
                    free_side[k] = true;
                    order.push(k);
                }
            }
        }
        let mut budget = (o.hit_fraction * order.len() as f64).floor() as usize;
        // Fisher–Yates: the runs start at free-side cells in a random order.
        for a in (1..order.len()).rev() {
            order.swap(a, rng.random_range(0..=a));
        }
        let longest = ((o.hit_run / self.res).round() as usize).max(1);
        let mut next = Vec::with_capacity(8);
        for &start in &order {
            if budget == 0 {
                break;
            }
            if self.cells[start] != UNKNOWN {
                continue;
            }
            let mut k = start;
            for _ in 0..rng.random_range(1..=longest) {
                self.cells[k] = 100;
                budget -= 1;
                next.clear();
                next.extend(self.neighbours8(k).filter(|&n| free_side[n] && self.cells[n] == UNKNOWN));
                if budget == 0 || next.is_empty() {
                    break;
                }
                k = next[rng.random_range(0..next.len())];
            }
        }
    }

    /// Step 2: leak fans through walls. Returns (fans asked for, fans
    /// placed, their rays through a wall).
    fn leaks(&mut self, o: &Sanitized, free_area: f64, free_cells: usize, rng: &mut ChaCha8Rng) -> (usize, usize, usize) {
        let (w, h) = (self.truth.width, self.truth.height);
        let truth = &self.truth.cells;
        let starts: Vec<usize> = (0..truth.len())
            .filter(|&k| is_free(truth[k]) && self.neighbours4(k).any(|n| is_wall(truth[n])))
            .collect();
        let fans = how_many(o.leak_density / 100.0, free_area, free_cells);
        if starts.is_empty() || o.leak_rays == 0 || o.leak_max <= 0.0 {
            return (fans, 0, 0);
        }
        let (mut leaks, mut rays_through) = (0, 0);
        let max_wall_cells = (o.leak_max_wall / self.res).ceil() as usize + 1;
        // How far into the unknown one ray of a placed fan must get, cells.
        let deep = ((0.5 * o.leak_min / self.res).ceil() as usize).max(1);
        let (mut marks, mut fan) = (Vec::new(), Vec::new());
        for _ in 0..fans {
            for _ in 0..LEAK_ATTEMPTS {
                let s = starts[rng.random_range(0..starts.len())];
                let (si, sj) = ((s % w) as i64, (s / w) as i64);
                // The wall's outward normal: towards the walls around the start.
                let (mut nx, mut ny) = (0.0, 0.0);
                for dj in -2..=2_i64 {
                    for di in -2..=2_i64 {
                        let (x, y) = (si + di, sj + dj);
                        if x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h && is_wall(truth[y as usize * w + x as usize]) {
                            nx += di as f64;
                            ny += dj as f64;
                        }
                    }
                }
                let tilt = uniform(rng, -o.leak_tilt, o.leak_tilt);
                let length = uniform(rng, o.leak_min, o.leak_max);
                if nx == 0.0 && ny == 0.0 {
                    // Walls all round (a one-cell hole): no outside to point at.
                    continue;
                }
                let middle = ny.atan2(nx) + tilt;
                let start = ((si as f64) + 0.5, (sj as f64) + 0.5);
                let (mut through, mut outside) = (0, false);
                fan.clear();
                for r in 0..o.leak_rays {
                    let offset =
                        if o.leak_rays > 1 { o.leak_spread * (f64::from(r) / f64::from(o.leak_rays - 1) - 0.5) } else { 0.0 };
                    let reach = length * uniform(rng, 0.4, 1.0) / self.res;
                    let angle = middle + offset;
                    marks.clear();
                    if self.ray(start, (angle.cos(), angle.sin()), reach, max_wall_cells, &mut marks) {
                        through += 1;
                        outside |= marks.iter().filter(|&&k| truth[k] == UNKNOWN).count() >= deep;
                        fan.extend_from_slice(&marks);
                    }
                }
                if outside {
                    for &k in &fan {
                        self.cells[k] = 0;
                    }
                    leaks += 1;
                    rays_through += through;
                    break;
                }
            }
        }
        (fans, leaks, rays_through)
    }

    /// One leak ray from `start` (grid coordinates) along the unit `dir`
    /// for `reach` cells: collects into `marks` the cells it crosses in the
    /// first wall and beyond, and tells whether it went through a wall (so
    /// `marks` is to be made free). Cells it only touches at a corner are
    /// not crossed, so the ray is one cell wide.
    fn ray(&self, start: (f64, f64), dir: (f64, f64), reach: f64, max_wall_cells: usize, marks: &mut Vec<usize>) -> bool {
        let truth = &self.truth.cells;
        // 0: in the room; 1: in the wall (`wall` cells so far); 2: beyond.
        let (mut phase, mut wall) = (0, 0);
        let end = traverse(self.truth.width, self.truth.height, start, dir, reach, |v: CellVisit| {
            if v.corner {
                return ControlFlow::Continue(());
            }
            let c = truth[v.index];
            match phase {
                0 if is_free(c) => return ControlFlow::Continue(()),
                // Unknown before any wall: a gap, not a window.
                0 if !is_wall(c) => return ControlFlow::Break(false),
                0 | 1 if is_wall(c) => {
                    phase = 1;
                    wall += 1;
                    if wall > max_wall_cells {
                        return ControlFlow::Break(false);
                    }
                }
                // The next wall beyond stops the ray.
                _ if is_wall(c) => return ControlFlow::Break(true),
                _ => phase = 2,
            }
            if !is_free(self.cells[v.index]) || phase == 1 {
                marks.push(v.index);
            }
            ControlFlow::Continue(())
        });
        match end {
            alc_core::grid::Traversal::Stopped(through) => through && phase == 2,
            alc_core::grid::Traversal::LeftGrid | alc_core::grid::Traversal::Reached => phase == 2,
        }
    }

    /// Step 3: unknown blobs on free cells. Returns (blobs, cells made
    /// unknown).
    fn speckle(&mut self, o: &Sanitized, free: &[usize], free_area: f64, rng: &mut ChaCha8Rng) -> (usize, usize) {
        let (w, h) = (self.truth.width, self.truth.height);
        let blobs = how_many(o.speckle_density, free_area, free.len());
        let side = ((o.speckle_size / self.res + 1e-9).floor() as usize).max(1);
        let mut cells = 0;
        for _ in 0..blobs {
            let k = free[rng.random_range(0..free.len())];
            let n = rng.random_range(1..=side);
            let (i0, j0) = (k % w, k / w);
            for dj in 0..n {
                for di in 0..n {
                    let first = di == 0 && dj == 0;
                    let keep = first || rng.random::<f64>() < 0.6;
                    let (i, j) = (i0 + di, j0 + dj);
                    if !keep || i >= w || j >= h {
                        continue;
                    }
                    let c = j * w + i;
                    if is_free(self.truth.cells[c]) && is_free(self.cells[c]) {
                        self.cells[c] = UNKNOWN;
                        cells += 1;
                    }
                }
            }
        }
        (blobs, cells)
    }

    /// Step 4: single occupied cells on free cells. Returns the cells made
    /// occupied.
    fn clutter(&mut self, o: &Sanitized, free: &[usize], free_area: f64, rng: &mut ChaCha8Rng) -> usize {
        let mut made = 0;
        for _ in 0..how_many(o.clutter_density, free_area, free.len()) {
            let k = free[rng.random_range(0..free.len())];
            if is_free(self.cells[k]) {
                self.cells[k] = 100;
                made += 1;
            }
        }
        made
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A `room_w` × `room_h` m room (walls 2 cells thick, as
    /// `alc_scenarios::walled_grid` draws them but doubled) at 0.05 m in a
    /// grid with `margin` m of unknown all round.
    fn room(room_w: f64, room_h: f64, margin: f64) -> OccupancyGrid {
        let inner = alc_formats::grid_from_proto(alc_scenarios::walled_grid(room_w, room_h, 0.05, &[]));
        let m = (margin / 0.05).round() as usize;
        let (w, h) = (inner.width + 2 * m, inner.height + 2 * m);
        let mut cells = vec![UNKNOWN; w * h];
        for j in 0..inner.height {
            for i in 0..inner.width {
                let c = inner.cells[j * inner.width + i];
                let edge2 = i == 1 || j == 1 || i + 2 == inner.width || j + 2 == inner.height;
                cells[(j + m) * w + i + m] = if edge2 { 100 } else { c };
            }
        }
        OccupancyGrid { cells, width: w, height: h, ..inner }
    }

    /// Whether cell `k` of `g` lies outside the room drawn by [`room`].
    fn outside(g: &OccupancyGrid, k: usize, margin: f64) -> bool {
        let m = (margin / g.resolution).round() as usize;
        let (i, j) = (k % g.width, k / g.width);
        i < m || j < m || i >= g.width - m || j >= g.height - m
    }

    #[test]
    fn walls_become_unknown_but_for_the_kept_fraction() {
        let truth = room(12.0, 8.0, 3.0);
        let o = SlamStyleOptions::default();
        let (g, s) = slam_style_with_stats(&truth, 1, &o);
        let walls = truth.cells.iter().filter(|&&c| c == 100).count();
        assert_eq!(s.wall_cells, walls);
        // The inner layer of the walls: 2 × (236 + 156) = 784 cells.
        assert_eq!(s.free_side_wall_cells, 784);
        let kept = truth.cells.iter().zip(&g.cells).filter(|&(&t, &c)| t == 100 && c == 100).count();
        assert_eq!(kept, s.wall_cells_kept);
        assert!(kept as f64 <= o.wall_hit_fraction * s.free_side_wall_cells as f64, "{kept} kept of {}", s.free_side_wall_cells);
        // Leaks cross a few of them; the rest of the budget (117) stays.
        assert!(kept >= 100, "{kept}");
        // Every other wall cell is unknown or, where a leak went through, free.
        assert!(truth.cells.iter().zip(&g.cells).all(|(&t, &c)| t != 100 || c == 100 || c == UNKNOWN || c == 0));
        // Kept hits are on the free side only (the outer layer touches no free cell).
        for (k, (&t, &c)) in truth.cells.iter().zip(&g.cells).enumerate() {
            if t == 100 && c == 100 {
                assert!(neighbours4(g.width, g.height, k).any(|n| truth.cells[n] == 0), "kept hit {k} not on the free side");
            }
        }
        // The geometry is the truth's.
        assert_eq!((g.width, g.height, g.resolution, g.origin_x, g.origin_y), (truth.width, truth.height, 0.05, 0.0, 0.0));
    }

    #[test]
    fn free_area_changes_only_by_leaks_speckle_and_clutter_within_the_options() {
        let truth = room(12.0, 8.0, 3.0);
        let o = SlamStyleOptions::default();
        let (g, s) = slam_style_with_stats(&truth, 3, &o);
        let free_before = truth.cells.iter().filter(|&&c| c == 0).count();
        let free_area = free_before as f64 * 0.05 * 0.05;
        assert_eq!(s.free_cells_before, free_before);
        assert_eq!(free_before, 236 * 156);
        // Speckle: 0.3 per m² of the 92.04 m² → 28 blobs of at most 2 × 2
        // cells at 0.05 m; clutter 0.1 per m² → 9 cells (fewer if one
        // lands on another).
        assert_eq!(s.speckles, 28);
        assert!((8..=9).contains(&s.clutter_cells), "{s:?}");
        let lost = truth.cells.iter().zip(&g.cells).filter(|&(&t, &c)| t == 0 && c != 0).count();
        assert_eq!(lost, s.speckle_cells + s.clutter_cells);
        assert!(s.speckle_cells >= s.speckles && s.speckle_cells <= 4 * s.speckles, "{s:?}");
        let max_lost = (o.speckle_density * free_area).round() * 4.0 + (o.clutter_density * free_area).round();
        assert!(lost as f64 <= max_lost);
        // Leaks: 3 per 100 m² → 3 fans of 7 rays, each at most 6 m long,
        // so at most 2 · 120 + 2 cells each (a 4-connected walk).
        assert_eq!((s.leaks_tried, s.leaks), (3, 3));
        let gained = truth.cells.iter().zip(&g.cells).filter(|&(&t, &c)| t != 0 && c == 0).count();
        assert_eq!(gained, s.leak_cells);
        let per_ray = 2.0 * o.leak_max_length / 0.05 + 2.0;
        assert!(gained > 0 && gained as f64 <= f64::from(o.leak_rays) * s.leaks as f64 * per_ray, "{gained}");
        assert_eq!(s.free_cells_after, free_before - lost + gained);
        assert_eq!(g.cells.iter().filter(|&&c| c == 0).count(), s.free_cells_after);
        // No speckle or clutter without the options; the free area then only grows.
        let none = SlamStyleOptions { speckle_density: 0.0, clutter_density: 0.0, ..o };
        let (g, _) = slam_style_with_stats(&truth, 3, &none);
        assert!(truth.cells.iter().zip(&g.cells).all(|(&t, &c)| t != 0 || c == 0));
    }

    #[test]
    fn the_same_seed_gives_the_same_map_and_another_seed_another() {
        let truth = room(12.0, 8.0, 3.0);
        let o = SlamStyleOptions::default();
        let a = slam_style(&truth, 7, &o);
        assert_eq!(a.cells, slam_style(&truth, 7, &o).cells);
        let b = slam_style(&truth, 8, &o);
        let differ = a.cells.iter().zip(&b.cells).filter(|(x, y)| x != y).count();
        assert!(differ > 50, "{differ} cells differ");
    }

    #[test]
    fn leaks_cross_the_wall_into_the_unknown_outside() {
        let truth = room(12.0, 8.0, 3.0);
        // Many fans, so every one must behave.
        let o = SlamStyleOptions { leak_density: 20.0, ..SlamStyleOptions::default() };
        let (g, s) = slam_style_with_stats(&truth, 5, &o);
        assert_eq!(s.leaks_tried, 18);
        assert_eq!(s.leaks, 18, "{s:?}");
        let leaked: Vec<usize> = (0..g.cells.len()).filter(|&k| truth.cells[k] != 0 && g.cells[k] == 0).collect();
        assert_eq!(leaked.len(), s.leak_cells);
        let out: Vec<usize> = leaked.iter().copied().filter(|&k| outside(&g, k, 3.0)).collect();
        assert!(!out.is_empty());
        // Every leaked cell is in a wall or outside: none was free before.
        assert!(leaked.iter().all(|&k| truth.cells[k] == 100 || outside(&g, k, 3.0)));
        // Some reach more than 2 m (40 cells) beyond the room's walls, whose
        // outer face is 60 cells in from the grid's edge.
        let far = out.iter().filter(|&&k| {
            let (i, j) = (k % g.width, k / g.width);
            i.min(j).min(g.width - 1 - i).min(g.height - 1 - j) + 40 <= 60
        });
        assert!(far.count() > 0);
    }

    #[test]
    fn odd_grids_never_panic() {
        let o = SlamStyleOptions::default();
        let base = OccupancyGrid { resolution: 0.05, origin_x: 0.0, origin_y: 0.0, origin_yaw: 0.0, width: 0, height: 0, cells: vec![] };
        assert!(slam_style(&base, 1, &o).cells.is_empty());
        let unknown = OccupancyGrid { width: 30, height: 20, cells: vec![UNKNOWN; 600], ..base.clone() };
        assert_eq!(slam_style(&unknown, 1, &o).cells, unknown.cells);
        let open = OccupancyGrid { width: 300, height: 200, cells: vec![0; 60_000], ..base.clone() };
        let (g, s) = slam_style_with_stats(&open, 1, &o);
        assert_eq!((s.wall_cells, s.leaks_tried, s.leaks, s.leak_cells), (0, 5, 0, 0));
        assert!(s.speckles > 0 && g.cells.iter().all(|&c| c == 0 || c == 100 || c == UNKNOWN));
        let walls = OccupancyGrid { width: 5, height: 5, cells: vec![100; 25], ..base.clone() };
        assert_eq!(slam_style(&walls, 1, &o).cells, vec![UNKNOWN; 25]);
        let mismatched = OccupancyGrid { width: 5, height: 5, cells: vec![0; 3], ..base.clone() };
        assert_eq!(slam_style(&mismatched, 1, &o).cells, [0; 3]);
        let flat = OccupancyGrid { resolution: f64::NAN, ..room(2.0, 2.0, 0.5) };
        assert_eq!(slam_style(&flat, 1, &o).cells, flat.cells);
        // Wild options are taken in range.
        let wild = SlamStyleOptions {
            wall_hit_fraction: 7.0,
            wall_hit_run: f64::INFINITY,
            speckle_density: f64::NAN,
            speckle_size: -1.0,
            clutter_density: 1e300,
            leak_density: 1e300,
            leak_rays: u32::MAX,
            leak_spread: f64::NAN,
            leak_tilt: 1e9,
            leak_min_length: 5.0,
            leak_max_length: 1.0,
            leak_max_wall: f64::NAN,
        };
        let small = room(2.0, 1.5, 0.5);
        let (g, s) = slam_style_with_stats(&small, 2, &wild);
        assert_eq!(g.cells.len(), small.cells.len());
        // Every free-side wall cell kept; no ray gets through a wall of
        // zero thickness.
        assert_eq!((s.wall_cells_kept, s.leaks, s.leak_cells), (s.free_side_wall_cells, 0, 0));
        assert!(s.clutter_cells > 0);
    }
}
