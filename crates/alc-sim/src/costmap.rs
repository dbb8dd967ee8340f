//! The robot's planning grid kept across plans: its grid with unknown
//! space and the bumps' cells solid, and that grid's inflation by the full
//! planning radius, recomputed only in the tiles around changed cells.
//!
//! The inflation is kept as a grid of its own (100 where the full-radius
//! [`TraversableGrid`] of the planning grid is blocked, 0 elsewhere), so
//! that a plan reads it through a [`TraversableGrid`] that inflates
//! nothing: the same blocked cells, without a distance transform per plan.
//!
//! The same machinery keeps the robot's clearance grid
//! ([`Costmap::clearance`]): its grid with unknown space *free*, inflated
//! by the robot's radius, the cells explore_lite's frontier search may
//! cross (`frontier_search.cpp` searches from the robot through the
//! costmap's cells of no cost, and unknown space has none).

use alc_core::grid::{OccupancyGrid, Traversability, TraversableGrid, UNKNOWN};

/// What the planner makes of a cell of the robot's grid: unknown space is
/// solid.
#[inline]
pub(crate) fn solid(c: u8) -> u8 {
    if c == UNKNOWN { 100 } else { c }
}

/// What the clearance grid makes of a cell: unknown space is free.
#[inline]
fn open(c: u8) -> u8 {
    if c == UNKNOWN { 0 } else { c }
}

/// The planning grid and its inflation, with dirty tiles.
#[derive(Clone, Debug)]
pub(crate) struct Costmap {
    /// The robot's grid, unknown as 100 ([`solid`]; as 0 for a clearance
    /// grid), each bump's cell 100.
    planning: OccupancyGrid,
    /// How a cell of the robot's grid becomes one of `planning`.
    value: fn(u8) -> u8,
    /// The cells set to 100 for bumps, sorted.
    bump_cells: Vec<usize>,
    /// 100 where the full-radius traversability of `planning` blocks, 0
    /// elsewhere (up to date outside the dirty tiles).
    inflated: OccupancyGrid,
    full: Traversability,
    /// Cells of `planning` around a cell that its change can affect.
    margin: usize,
    tile_shift: u32,
    tiles_x: usize,
    tiles_y: usize,
    dirty: Vec<bool>,
    dirty_list: Vec<usize>,
}

impl Costmap {
    /// For the robot's `grid`, inflated by `full` (whose `robot_radius` is
    /// the planning radius); no bumps.
    pub(crate) fn new(grid: &OccupancyGrid, full: Traversability) -> Self {
        Self::with(grid, full, solid)
    }

    /// The clearance grid of the robot's `grid`: unknown space free, the
    /// obstacles inflated by `radius` (metres), no bumps.
    pub(crate) fn clearance(grid: &OccupancyGrid, radius: f64) -> Self {
        Self::with(grid, Traversability { robot_radius: radius, ..Default::default() }, open)
    }

    fn with(grid: &OccupancyGrid, full: Traversability, value: fn(u8) -> u8) -> Self {
        let planning = OccupancyGrid { cells: grid.cells.iter().map(|&c| value(c)).collect(), ..crate::sensor::geometry(grid) };
        let tile_shift = TraversableGrid::new(&planning, &full).tile_shift();
        let tile = 1usize << tile_shift;
        let (tiles_x, tiles_y) = (grid.width.div_ceil(tile), grid.height.div_ceil(tile));
        let margin = (full.robot_radius / grid.resolution).ceil() as usize + 1;
        let inflated = OccupancyGrid { cells: vec![100; grid.cells.len()], ..crate::sensor::geometry(grid) };
        let mut costmap = Self {
            planning,
            value,
            bump_cells: Vec::new(),
            inflated,
            full,
            margin,
            tile_shift,
            tiles_x,
            tiles_y,
            dirty: vec![true; tiles_x * tiles_y],
            dirty_list: (0..tiles_x * tiles_y).collect(),
        };
        costmap.refresh();
        costmap
    }

    /// Marks the tiles whose inflation a change of cell `c` can affect.
    fn touch(&mut self, c: usize) {
        let w = self.planning.width;
        let (i, j) = (c % w, c / w);
        let m = self.margin;
        let sh = self.tile_shift;
        let (ti0, tj0) = (i.saturating_sub(m) >> sh, j.saturating_sub(m) >> sh);
        let (ti1, tj1) = (((i + m) >> sh).min(self.tiles_x - 1), ((j + m) >> sh).min(self.tiles_y - 1));
        for tj in tj0..=tj1 {
            for ti in ti0..=ti1 {
                let t = tj * self.tiles_x + ti;
                if !self.dirty[t] {
                    self.dirty[t] = true;
                    self.dirty_list.push(t);
                }
            }
        }
    }

    fn set(&mut self, c: usize, value: u8) {
        if self.planning.cells[c] != value {
            self.planning.cells[c] = value;
            self.touch(c);
        }
    }

    /// The robot's `grid` changed in the `changed` cells.
    pub(crate) fn cells_changed(&mut self, grid: &OccupancyGrid, changed: &[usize]) {
        for &c in changed {
            let v = if self.bump_cells.binary_search(&c).is_ok() { 100 } else { (self.value)(grid.cells[c]) };
            self.set(c, v);
        }
    }

    /// The bumps are now at `cells` (of the robot's `grid`).
    pub(crate) fn set_bumps(&mut self, grid: &OccupancyGrid, mut cells: Vec<usize>) {
        cells.sort_unstable();
        cells.dedup();
        if cells == self.bump_cells {
            return;
        }
        let old = std::mem::replace(&mut self.bump_cells, cells);
        for c in old {
            if self.bump_cells.binary_search(&c).is_err() {
                self.set(c, (self.value)(grid.cells[c]));
            }
        }
        for k in 0..self.bump_cells.len() {
            self.set(self.bump_cells[k], 100);
        }
    }

    /// Inflates the dirty tiles again.
    fn refresh(&mut self) {
        if self.dirty_list.is_empty() {
            return;
        }
        let fresh = TraversableGrid::new(&self.planning, &self.full);
        let (w, h) = (self.planning.width, self.planning.height);
        let tile = 1usize << self.tile_shift;
        for &t in &self.dirty_list {
            self.dirty[t] = false;
            let (ti, tj) = (t % self.tiles_x, t / self.tiles_x);
            for j in tj * tile..((tj + 1) * tile).min(h) {
                for i in ti * tile..((ti + 1) * tile).min(w) {
                    self.inflated.cells[j * w + i] = if fresh.is_blocked_at(i, j) { 100 } else { 0 };
                }
            }
        }
        self.dirty_list.clear();
    }

    /// The planning grid's traversability at the full radius, brought up to
    /// date: the cells [`TraversableGrid::new`] of the planning grid with
    /// the full traversability blocks.
    pub(crate) fn traversable(&mut self) -> TraversableGrid<'_> {
        self.refresh();
        TraversableGrid::new(&self.inflated, &Traversability { robot_radius: 0.0, ..self.full })
    }

    /// The planning grid (the robot's grid, unknown and bumps solid).
    #[cfg(test)]
    pub(crate) fn planning(&self) -> &OccupancyGrid {
        &self.planning
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn the_kept_traversability_equals_a_fresh_one_after_random_changes() {
        for seed in 0..4u64 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            // Not a multiple of the tile size, so edge tiles are narrow.
            let (w, h) = (150, 97);
            let mut grid = OccupancyGrid {
                resolution: 0.05,
                origin_x: -1.0,
                origin_y: 2.0,
                origin_yaw: 0.0,
                width: w,
                height: h,
                // Mostly free, as a building's map is: sparse obstacles and
                // unknown cells, so that inflation does not block everything.
                cells: (0..w * h).map(|_| match rng.random_range(0..100) { 0 => 100, 1 => UNKNOWN, _ => 0 }).collect(),
            };
            let radius = [0.25, 0.12, 1.7][seed as usize % 3];
            let full = Traversability { robot_radius: radius, ..Default::default() };
            let mut costmap = Costmap::new(&grid, full);
            for round in 0..30 {
                // A few clustered changes, and now and then bumps.
                let mut changed = Vec::new();
                let (ci, cj) = (rng.random_range(0..w), rng.random_range(0..h));
                for _ in 0..rng.random_range(1..20) {
                    let (i, j) = ((ci + rng.random_range(0..9)).min(w - 1), (cj + rng.random_range(0..9)).min(h - 1));
                    let c = j * w + i;
                    grid.cells[c] = [0, 0, 100, UNKNOWN][rng.random_range(0..4)];
                    changed.push(c);
                }
                costmap.cells_changed(&grid, &changed);
                let bumps: Vec<usize> = if round % 3 == 0 { (0..rng.random_range(0..5)).map(|_| rng.random_range(0..w * h)).collect() } else { costmap.bump_cells.clone() };
                costmap.set_bumps(&grid, bumps.clone());
                let mut expected_grid = OccupancyGrid { cells: grid.cells.iter().map(|&c| solid(c)).collect(), ..crate::sensor::geometry(&grid) };
                for &b in &bumps {
                    expected_grid.cells[b] = 100;
                }
                assert_eq!(costmap.planning().cells, expected_grid.cells);
                let expected = TraversableGrid::new(&expected_grid, &full);
                let kept = costmap.traversable();
                for c in 0..w * h {
                    assert_eq!(kept.is_blocked(c), expected.is_blocked(c), "seed {seed}, round {round}, cell {c}");
                }
            }
        }
    }
}
