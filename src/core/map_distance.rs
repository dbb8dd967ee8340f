//! Map distances `l(p_r, p_τ, M)`: shortest paths on the 8-connected grid by
//! A* from the `pathfinding` crate (Sec. III).

use crate::core::Point2;
use crate::core::grid::{OccupancyGrid, TraversableGrid};
use std::cell::Cell;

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
fn neighbours(free: &TraversableGrid, n: usize) -> impl Iterator<Item = (usize, u64)> + '_ {
    let w = free.width;
    let (i, j) = ((n % w) as i64, (n / w) as i64);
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
        Some((nj as usize * w + ni as usize, cost))
    })
}

/// The 8 neighbour offsets: 4 straight moves then 4 diagonals.
const MOVES: [(i64, i64); 8] = [(1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1)];

/// A* searches on one traversable grid, counting the cells they expand.
pub struct MapDistance<'a> {
    grid: &'a OccupancyGrid,
    free: &'a TraversableGrid,
    snap_radius: f64,
    expanded: Cell<u64>,
    calls: u32,
}

impl<'a> MapDistance<'a> {
    /// Searches on `free`, a traversable view of `grid`; blocked endpoints
    /// snap to a free cell within `snap_radius` metres.
    pub fn new(grid: &'a OccupancyGrid, free: &'a TraversableGrid, snap_radius: f64) -> Self {
        Self { grid, free, snap_radius, expanded: Cell::new(0), calls: 0 }
    }

    /// Grid cells expanded so far over all searches.
    pub fn cells_expanded(&self) -> u64 {
        self.expanded.get()
    }

    /// Cells of the grid.
    pub fn cell_count(&self) -> usize {
        self.free.width * self.free.height
    }

    /// A* searches run so far.
    pub fn astar_calls(&self) -> u32 {
        self.calls
    }

    /// The free cell for a map point: its own cell if free, otherwise the
    /// free cell whose centre is nearest to the point within the snap radius
    /// (ties: lowest index). `None` when there is none.
    pub fn anchor(&self, point: Point2) -> Option<Anchor> {
        let (gx, gy) = self.grid.to_grid(point);
        let (ci, cj) = (gx.floor(), gy.floor());
        let res = self.grid.resolution;
        let w = self.free.width as i64;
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
        let mut best: Option<(f64, usize)> = None;
        for j in lo_j as i64..=hi_j as i64 {
            for i in lo_i as i64..=hi_i as i64 {
                if !self.free.is_free(i, j) {
                    continue;
                }
                let d2 = (i as f64 + 0.5 - gx).powi(2) + (j as f64 + 0.5 - gy).powi(2);
                if d2 <= r * r && best.is_none_or(|(b, _)| d2 < b) {
                    best = Some((d2, (j * w + i) as usize));
                }
            }
        }
        best.map(|(d2, cell)| Anchor { point, cell, offset: d2.sqrt() * res })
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
        let successors = |&n: &usize| {
            expanded.set(expanded.get() + 1);
            neighbours(free, n)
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

    /// `l_M` in metres for a grid path of `cost` (in [`STEP_STRAIGHT`]
    /// units) between two anchors: start offset + cell-centre path + goal
    /// offset. Every strategy computes lengths here, so the same cost gives
    /// the same bits whichever search found it, and a lower bound on the
    /// cost gives a lower bound on the length that holds in floating point
    /// too (IEEE addition and multiplication are monotone).
    pub fn length(&self, start: &Anchor, cost: u64, goal: &Anchor) -> f64 {
        start.offset + cost_to_metres(cost, self.free.resolution) + goal.offset
    }

    /// Dijkstra from `start` over the same graph as
    /// [`MapDistance::shortest_path`]: every reachable free cell with its
    /// grid cost, in non-decreasing order of cost, computed lazily so that a
    /// caller can stop the sweep at any radius. Settled cells count as
    /// expanded.
    pub fn sweep<'s>(&'s self, start: &Anchor) -> impl Iterator<Item = (usize, u64)> + 's {
        let free = self.free;
        let expanded = &self.expanded;
        pathfinding::directed::dijkstra::dijkstra_reach(&start.cell, move |&n: &usize| {
            expanded.set(expanded.get() + 1);
            neighbours(free, n)
        })
        .map(|item| (item.node, item.total_cost))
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
    use crate::core::grid::{Traversability, UNKNOWN};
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
        let swept: Vec<(usize, u64)> = md.sweep(&s).collect();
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
    fn unreachable_goal_is_none() {
        let g = grid_from_ascii(&[".#.", ".#.", ".#."], 1.0);
        let free = TraversableGrid::new(&g, &no_inflation());
        let mut md = MapDistance::new(&g, &free, 0.0);
        let s = md.anchor(Point2::new(0.5, 0.5)).unwrap();
        let t = md.anchor(Point2::new(2.5, 0.5)).unwrap();
        assert!(md.shortest_path(&s, &t).is_none());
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
