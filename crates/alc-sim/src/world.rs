//! The world a simulated robot lives in, made from a ground-truth map as
//! robots actually produce them.
//!
//! # Unknown is solid
//!
//! A map written by gmapping, slam_toolbox or Cartographer often has no
//! occupied wall cells at all: walls are where free space meets unknown.
//! In the world, every cell that is not known free (occupancy below
//! [`OCCUPIED_THRESHOLD`] percent) is an **obstacle**: nothing is seen
//! through it, nothing drives into it, and the robot's radius is kept from
//! it exactly as from an occupied cell (the same inflation). The world's
//! grid ([`World::grid`]) therefore has two values only: 0 (free) and 100
//! (obstacle), so the sensor, the view score's corner features, motion and
//! line of sight all read one and the same thing.
//!
//! # The edge of the map is a wall
//!
//! A cropped map (or one whose image ends where the laser stopped seeing)
//! can have free cells on its outermost rows and columns. Nothing is known
//! beyond them, so the world is closed there: every cell of the grid's
//! outer ring is an obstacle ([`Cleaning::edge_cells`] counts the free ones
//! closed). Otherwise a ray leaving the grid would report no hit, the
//! robot's map would fill with free space up to the sensor's range beyond
//! the edge, and the robot would chase frontiers off the map that it can
//! never reach (the truth stops it at the edge).
//!
//! # Cleaning
//!
//! Two artefacts of laser SLAM would otherwise become walls that are not
//! there, or windows that are. [`World::new`] cleans them, as a user looking
//! at the map would (both are counted in [`Cleaning`], and both can be
//! turned off in [`WorldOptions`]):
//!
//! * **Speckle**: a connected patch (8-connected) of non-free cells whose
//!   area is at most [`WorldOptions::speckle_area`] (default 0.1 m²) and
//!   that does not touch the map's border is a place the laser did not
//!   observe well, inside a room. Its *unknown* cells become free; its
//!   occupied cells (a chair leg, a pillar the laser hit) stay obstacles.
//! * **One-cell gaps**: a free cell whose two neighbours left and right, or
//!   above and below, are both non-free is a gap in a wall (or a one-cell
//!   ray of free space a laser left through a door or window): it becomes
//!   an obstacle. No robot drives through a one-cell gap, and a sensor
//!   should not see through one. Judged on the map after the speckle pass,
//!   in one pass (a closed gap does not close its neighbours).
//!
//! # Where the robot can be, and what it should see
//!
//! The robot's **region** is the largest 4-connected set of cells where its
//! centre may be (free, at least the robot radius from every obstacle cell's
//! centre); runs start at a seeded cell of it with room around (at least
//! [`START_ROOM`] from every obstacle, when there is such a cell). The **reachable free area** is
//! every free cell within [`WorldOptions::coverage_margin`] (default 0.5 m),
//! along free cells, of the region: the floor the robot can drive over plus
//! the strip along walls and furniture its body keeps it from. Thin fans of
//! free space a laser left beyond a doorway the robot does not fit through
//! are not in it. Coverage ([`World::coverage`]) is the fraction of it that
//! the sensor's rays crossed, cast from the *true* poses: what the robot
//! actually saw, whatever its drifting map says.

use crate::sensor::Features;
use alc_core::grid::{OccupancyGrid, Traversability, TraversableGrid, UNKNOWN};
use rand::Rng;
use std::collections::{BinaryHeap, VecDeque};

/// Cells with occupancy at or above this percent are obstacles (map_server's
/// `occupied_thresh` of 0.65), as in the robot's own map measures.
pub use crate::mapping::OCCUPIED_THRESHOLD;

/// A run starts at least this far from every obstacle when the region has
/// such a cell, m.
pub const START_ROOM: f64 = 0.6;

/// How a ground-truth map becomes a world (see the module documentation).
#[derive(Clone, Debug, PartialEq)]
pub struct WorldOptions {
    /// Patches of non-free cells up to this area (m²) inside free space are
    /// speckle: their unknown cells become free. 0 turns the pass off.
    pub speckle_area: f64,
    /// Whether one-cell gaps (a free cell between two non-free cells,
    /// left–right or up–down) become obstacles.
    pub close_gaps: bool,
    /// Free cells within this distance (m, along free cells) of the robot's
    /// region count as reachable free area.
    pub coverage_margin: f64,
}

impl Default for WorldOptions {
    fn default() -> Self {
        Self { speckle_area: 0.1, close_gaps: true, coverage_margin: 0.5 }
    }
}

/// What the cleaning changed.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Cleaning {
    /// Speckle patches found.
    pub speckles: usize,
    /// Unknown cells of those patches made free.
    pub speckle_cells: usize,
    /// Free cells closed as one-cell gaps.
    pub gap_cells: usize,
    /// Free cells of the grid's outer ring closed (see the module
    /// documentation).
    pub edge_cells: usize,
}

/// Why a world could not be made.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum WorldError {
    /// Options out of range.
    #[error("world options: {0}")]
    Options(String),
    /// No cell of the map has room for the robot.
    #[error("the map has no free cell far enough from obstacles for a robot of radius {0} m")]
    NoRoom(f64),
}

/// A ground-truth map as the robot's world: solid obstacles, the robot's
/// region and the reachable free area (see the module documentation).
#[derive(Clone, Debug)]
pub struct World {
    /// The cleaned truth: 0 free, 100 obstacle; same geometry as the map.
    pub grid: OccupancyGrid,
    /// The corner features of [`World::grid`], for view scores.
    pub features: Features,
    /// The robot radius the region was computed for, m.
    pub robot_radius: f64,
    /// What cleaning changed.
    pub cleaning: Cleaning,
    /// Free cells of the map before cleaning (known, below the threshold).
    pub raw_free_cells: usize,
    /// Cells of the robot's region, in increasing index order.
    region: Vec<u32>,
    /// Cells of the region with room to start: at least [`START_ROOM`]
    /// from every obstacle (all of the region when none has).
    starts: Vec<u32>,
    /// Whether each cell is reachable free area.
    reachable: Vec<bool>,
    reachable_cells: usize,
}

impl World {
    /// The world of `map` for a round robot of `robot_radius` metres. Cost:
    /// a few passes over the map (connected components, one inflation, a
    /// bounded Dijkstra around the region).
    pub fn new(map: &OccupancyGrid, robot_radius: f64, options: &WorldOptions) -> Result<Self, WorldError> {
        if !(robot_radius.is_finite() && robot_radius > 0.0) {
            return Err(WorldError::Options(format!("robot radius must be > 0, got {robot_radius}")));
        }
        for (name, v) in [("speckle_area", options.speckle_area), ("coverage_margin", options.coverage_margin)] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(WorldError::Options(format!("{name} must be >= 0, got {v}")));
            }
        }
        let raw_free_cells = map.cells.iter().filter(|&&c| is_free_value(c)).count();
        let (grid, cleaning) = solidify(map, options);
        let features = Features::new(&grid);
        let traversability = Traversability { robot_radius, ..Default::default() };
        let drivable = TraversableGrid::new(&grid, &traversability);
        let region = largest_region(&grid, &drivable);
        if region.is_empty() {
            return Err(WorldError::NoRoom(robot_radius));
        }
        let reachable = within_margin(&grid, &region, options.coverage_margin);
        let reachable_cells = reachable.iter().filter(|&&r| r).count();
        let roomy = TraversableGrid::new(&grid, &Traversability { robot_radius: robot_radius.max(START_ROOM), ..Default::default() });
        let mut starts: Vec<u32> = region.iter().copied().filter(|&c| !roomy.is_blocked(c as usize)).collect();
        if starts.is_empty() {
            starts = region.clone();
        }
        Ok(Self { grid, features, robot_radius, cleaning, raw_free_cells, region, starts, reachable, reachable_cells })
    }

    /// Cells of the robot's region (where its centre may be), in increasing
    /// index order.
    pub fn region(&self) -> &[u32] {
        &self.region
    }

    /// A seeded cell of the robot's region with room to start (at least
    /// [`START_ROOM`] from every obstacle, so that the robot's first scans
    /// of clutter beside it, in its coarser grid, do not box it in), or of
    /// the whole region when no cell has that much room.
    pub fn start_cell(&self, rng: &mut impl Rng) -> usize {
        self.starts[rng.random_range(0..self.starts.len())] as usize
    }

    /// Whether cell `idx` is reachable free area.
    pub fn is_reachable(&self, idx: usize) -> bool {
        self.reachable.get(idx).copied().unwrap_or(false)
    }

    /// Reachable free area, m².
    pub fn reachable_area(&self) -> f64 {
        self.reachable_cells as f64 * self.grid.resolution * self.grid.resolution
    }

    /// Reachable free cells.
    pub fn reachable_cells(&self) -> usize {
        self.reachable_cells
    }

    /// The fraction of the reachable free area whose cells are marked in
    /// `seen` (indexed like [`World::grid`]); 1 when nothing is reachable.
    pub fn coverage(&self, seen: &[bool]) -> f64 {
        if self.reachable_cells == 0 {
            return 1.0;
        }
        let covered = self.reachable.iter().zip(seen).filter(|&(&r, &s)| r && s).count();
        covered as f64 / self.reachable_cells as f64
    }
}

/// Known and below the occupied threshold.
fn is_free_value(c: u8) -> bool {
    c != UNKNOWN && c < OCCUPIED_THRESHOLD
}

/// The cleaned two-valued grid of `map` (module documentation).
fn solidify(map: &OccupancyGrid, options: &WorldOptions) -> (OccupancyGrid, Cleaning) {
    let (w, h) = (map.width, map.height);
    let mut free: Vec<bool> = map.cells.iter().map(|&c| is_free_value(c)).collect();
    let mut cleaning = Cleaning::default();
    // The outer ring first, so that the passes below see it as the wall it
    // becomes.
    for j in 0..h {
        for i in 0..w {
            let c = j * w + i;
            if (i == 0 || j == 0 || i + 1 == w || j + 1 == h) && free[c] {
                free[c] = false;
                cleaning.edge_cells += 1;
            }
        }
    }
    let cell_area = map.resolution * map.resolution;
    let max_cells = if cell_area > 0.0 { (options.speckle_area / cell_area + 1e-9).floor() as usize } else { 0 };
    if max_cells > 0 {
        let mut seen = vec![false; w * h];
        let mut patch = Vec::new();
        for s in 0..w * h {
            if free[s] || seen[s] {
                continue;
            }
            // One 8-connected patch of non-free cells; stop collecting once
            // it is too big (it is a wall or the outside), but mark all of it.
            patch.clear();
            let mut size = 0usize;
            let mut border = false;
            let mut queue = VecDeque::from([s]);
            seen[s] = true;
            while let Some(c) = queue.pop_front() {
                size += 1;
                if size <= max_cells {
                    patch.push(c);
                }
                let (i, j) = (c % w, c / w);
                border |= i == 0 || j == 0 || i + 1 == w || j + 1 == h;
                for (di, dj) in NEIGHBOURS_8 {
                    let (ni, nj) = (i as i64 + di, j as i64 + dj);
                    if ni < 0 || nj < 0 || ni >= w as i64 || nj >= h as i64 {
                        continue;
                    }
                    let n = nj as usize * w + ni as usize;
                    if !free[n] && !seen[n] {
                        seen[n] = true;
                        queue.push_back(n);
                    }
                }
            }
            if size <= max_cells && !border {
                cleaning.speckles += 1;
                for &c in &patch {
                    if map.cells[c] == UNKNOWN {
                        free[c] = true;
                        cleaning.speckle_cells += 1;
                    }
                }
            }
        }
    }
    if options.close_gaps {
        let before = free.clone();
        let blocked = |i: i64, j: i64| i < 0 || j < 0 || i >= w as i64 || j >= h as i64 || !before[j as usize * w + i as usize];
        for j in 0..h as i64 {
            for i in 0..w as i64 {
                let c = j as usize * w + i as usize;
                if before[c] && ((blocked(i - 1, j) && blocked(i + 1, j)) || (blocked(i, j - 1) && blocked(i, j + 1))) {
                    free[c] = false;
                    cleaning.gap_cells += 1;
                }
            }
        }
    }
    let cells = free.iter().map(|&f| if f { 0 } else { 100 }).collect();
    (OccupancyGrid { cells, ..crate::sensor::geometry(map) }, cleaning)
}

const NEIGHBOURS_8: [(i64, i64); 8] = [(1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1)];

/// The largest 4-connected set of cells free in `drivable`, in increasing
/// index order; ties to the one found first in row-major order.
fn largest_region(grid: &OccupancyGrid, drivable: &TraversableGrid) -> Vec<u32> {
    let (w, h) = (grid.width, grid.height);
    let mut component = vec![u32::MAX; w * h];
    let mut best: (usize, u32) = (0, u32::MAX);
    let mut id = 0;
    for s in 0..w * h {
        if component[s] != u32::MAX || drivable.is_blocked(s) {
            continue;
        }
        let mut size = 0;
        let mut queue = VecDeque::from([s]);
        component[s] = id;
        while let Some(c) = queue.pop_front() {
            size += 1;
            let (i, j) = ((c % w) as i64, (c / w) as i64);
            for (di, dj) in [(1, 0), (-1, 0), (0, 1), (0, -1)] {
                if drivable.is_free(i + di, j + dj) {
                    let n = (j + dj) as usize * w + (i + di) as usize;
                    if component[n] == u32::MAX {
                        component[n] = id;
                        queue.push_back(n);
                    }
                }
            }
        }
        if size > best.0 {
            best = (size, id);
        }
        id += 1;
    }
    if best.1 == u32::MAX {
        return Vec::new();
    }
    component.iter().enumerate().filter(|&(_, &c)| c == best.1).map(|(i, _)| i as u32).collect()
}

/// Free cells of `grid` within `margin` metres of `region` along free cells
/// (8-connected, octile step lengths, no corner cutting past an obstacle).
fn within_margin(grid: &OccupancyGrid, region: &[u32], margin: f64) -> Vec<bool> {
    let (w, h) = (grid.width, grid.height);
    let free = |i: i64, j: i64| i >= 0 && j >= 0 && i < w as i64 && j < h as i64 && grid.cells[j as usize * w + i as usize] == 0;
    // Integer costs: 1000 per orthogonal step, 1414 per diagonal.
    let limit = (margin / grid.resolution * 1000.0).floor() as u64;
    let mut dist = vec![u64::MAX; w * h];
    let mut heap = BinaryHeap::new();
    for &c in region {
        dist[c as usize] = 0;
        heap.push(std::cmp::Reverse((0u64, c as usize)));
    }
    while let Some(std::cmp::Reverse((d, c))) = heap.pop() {
        if d > dist[c] {
            continue;
        }
        let (i, j) = ((c % w) as i64, (c / w) as i64);
        for (di, dj) in NEIGHBOURS_8 {
            let (ni, nj) = (i + di, j + dj);
            if !free(ni, nj) || (di != 0 && dj != 0 && (!free(i + di, j) || !free(i, j + dj))) {
                continue;
            }
            let nd = d + if di != 0 && dj != 0 { 1414 } else { 1000 };
            let n = nj as usize * w + ni as usize;
            if nd <= limit && nd < dist[n] {
                dist[n] = nd;
                heap.push(std::cmp::Reverse((nd, n)));
            }
        }
    }
    dist.iter().map(|&d| d != u64::MAX).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A `w × h` grid at 0.1 m from rows of characters, top row first:
    /// `.` free, `#` occupied, `?` unknown.
    fn grid(rows: &[&str]) -> OccupancyGrid {
        let h = rows.len();
        let w = rows[0].len();
        let mut cells = vec![0; w * h];
        for (r, row) in rows.iter().enumerate() {
            let j = h - 1 - r;
            for (i, ch) in row.chars().enumerate() {
                cells[j * w + i] = match ch {
                    '.' => 0,
                    '#' => 100,
                    _ => UNKNOWN,
                };
            }
        }
        OccupancyGrid { resolution: 0.1, origin_x: 0.0, origin_y: 0.0, origin_yaw: 0.0, width: w, height: h, cells }
    }

    fn render(g: &OccupancyGrid) -> Vec<String> {
        (0..g.height).rev().map(|j| (0..g.width).map(|i| if g.cells[j * g.width + i] == 0 { '.' } else { '#' }).collect()).collect()
    }

    #[test]
    fn unknown_becomes_solid_and_speckle_and_gaps_are_cleaned() {
        let map = grid(&[
            "??????????",
            "?........?",
            "?..?.....?",
            "?...#?...?",
            "?........?",
            "?...???..?",
            "?...???..?",
            "?........?",
            "?...?....?",
            "??????????",
        ]);
        // Speckle at 0.1 m cells: up to 0.1 m² = 10 cells. The 3 × 2 patch
        // (6 cells) and the single `?` go; the `#?` pair keeps its `#`.
        let (g, cleaning) = solidify(&map, &WorldOptions::default());
        assert_eq!(
            render(&g),
            [
                "##########",
                "#........#",
                "#........#",
                "#...#....#",
                "#........#",
                "#........#",
                "#........#",
                "#........#",
                "#...#....#",
                "##########",
            ]
        );
        // The `?` at the bottom touches the outside wall (diagonally): it is
        // part of the border's patch, not speckle.
        // The single `?` and the `#?` pair touch diagonally: one patch of 3
        // cells; the 3 × 2 patch is the other.
        assert_eq!(cleaning.speckles, 2);
        assert_eq!(cleaning.speckle_cells, 1 + 1 + 6);
        assert_eq!(cleaning.gap_cells, 0);
        // Without cleaning every unknown cell is an obstacle.
        let off = WorldOptions { speckle_area: 0.0, close_gaps: false, ..Default::default() };
        let (g, cleaning) = solidify(&map, &off);
        assert_eq!(cleaning, Cleaning::default());
        assert_eq!(render(&g)[2], "#..#.....#");
        assert_eq!(render(&g)[5], "#...###..#");
    }

    #[test]
    fn one_cell_gaps_close_and_two_cell_gaps_stay() {
        let map = grid(&[
            "??????????????",
            "?............?",
            "?............?",
            "?????.???..???",
            "?????.???..???",
            "??????????????",
        ]);
        let options = WorldOptions { speckle_area: 0.0, ..Default::default() };
        let (g, cleaning) = solidify(&map, &options);
        // The one-cell ray of free space into the wall closes; the two-cell
        // opening stays.
        assert_eq!(render(&g)[3], "#########..###");
        assert_eq!(render(&g)[4], "#########..###");
        assert_eq!(cleaning.gap_cells, 2);
    }

    #[test]
    fn the_region_keeps_the_radius_from_unknown_walls_and_coverage_counts_the_margin() {
        // A 3 m × 2 m room whose walls are unknown, at 0.1 m.
        let mut rows = vec!["?".repeat(32)];
        for _ in 0..20 {
            rows.push(format!("?{}?", ".".repeat(30)));
        }
        rows.push("?".repeat(32));
        let rows: Vec<&str> = rows.iter().map(String::as_str).collect();
        let map = grid(&rows);
        let world = World::new(&map, 0.2, &WorldOptions::default()).unwrap();
        // A cell is drivable when its centre is more than 0.2 m from every
        // obstacle cell's centre: 2 cells off each wall are out, so the
        // region is 26 × 16 cells.
        assert_eq!(world.region().len(), 26 * 16);
        // Starts keep 0.6 m from the walls: a cell centre 6 cells from a
        // wall cell's centre is blocked, 7 is not, so columns 7..=24 and
        // rows 7..=14.
        let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(1);
        for _ in 0..200 {
            let c = world.start_cell(&mut rng);
            let (i, j) = (c % map.width, c / map.width);
            assert!((7..=24).contains(&i) && (7..=14).contains(&j), "start at ({i}, {j})");
        }
        // Every free cell is within 0.5 m of the region.
        assert_eq!(world.reachable_cells(), 30 * 20);
        assert!((world.reachable_area() - 6.0).abs() < 1e-9);
        let mut seen = vec![false; map.width * map.height];
        for (k, s) in seen.iter_mut().enumerate() {
            *s = k % map.width < 16;
        }
        // Columns 1..=15 of 30 free ones are seen.
        assert!((world.coverage(&seen) - 0.5).abs() < 1e-12);
    }

    #[test]
    fn a_narrow_doorway_leaves_the_room_beyond_out_of_the_reachable_area() {
        // Two rooms joined by a 0.2 m opening: the robot (radius 0.2 m)
        // does not fit, and the far room is more than 0.5 m away.
        let mut rows = vec!["#".repeat(42)];
        for r in 0..20 {
            let wall = if r == 10 || r == 11 { ".." } else { "##" };
            rows.push(format!("#{}{}{}#", ".".repeat(24), wall, ".".repeat(14)));
        }
        rows.push("#".repeat(42));
        let rows: Vec<&str> = rows.iter().map(String::as_str).collect();
        let map = grid(&rows);
        let world = World::new(&map, 0.2, &WorldOptions::default()).unwrap();
        let column = |idx: usize| idx % map.width;
        // The big room is the region.
        assert!(world.region().iter().all(|&c| column(c as usize) <= 24));
        let far = (0..map.width * map.height).filter(|&c| world.is_reachable(c) && column(c) > 26).count();
        let far_room = (0..map.width * map.height).filter(|&c| column(c) > 26 && map.cells[c] == 0).count();
        assert!(far > 0 && far < far_room / 4, "{far} of {far_room} cells beyond the doorway");
    }

    /// A 4 m × 2 m room at 0.1 m whose left, top and bottom walls are
    /// unknown (a SLAM map's) and whose free floor runs out of the right
    /// edge of the image (a cropped map).
    fn open_to_the_right() -> OccupancyGrid {
        let mut rows = vec![format!("{}", "?".repeat(41))];
        for _ in 0..20 {
            rows.push(format!("?{}", ".".repeat(40)));
        }
        rows.push("?".repeat(41));
        let rows: Vec<&str> = rows.iter().map(String::as_str).collect();
        grid(&rows)
    }

    #[test]
    fn the_edge_of_the_map_is_a_wall_for_the_sensor_and_the_robot() {
        let map = open_to_the_right();
        let world = World::new(&map, 0.2, &WorldOptions::default()).unwrap();
        let (w, h) = (map.width, map.height);
        // The 20 free cells of the last column are closed.
        assert_eq!(world.cleaning.edge_cells, 20);
        for j in 0..h {
            assert_eq!(world.grid.cells[j * w + w - 1], 100, "row {j}");
        }
        // A ray towards the edge hits it (the sensor reports a wall), where
        // it would otherwise leave the grid with no hit and the robot would
        // map free space beyond the map, out to the sensor's range.
        let blocked = |c: u8| c == UNKNOWN || c >= OCCUPIED_THRESHOLD;
        let from = alc_core::Point2::new(3.55, 1.05);
        let hit = crate::sensor::cast_ray(&world.grid, from, 0.0, 4.0, blocked);
        assert!(hit.is_some_and(|r| (r - 0.45).abs() < 1e-9), "{hit:?}");
        // The robot's centre keeps its radius from the edge as from a wall.
        assert!(world.region().iter().all(|&c| (c as usize) % w + 1 < w - 2), "region touches the edge");
        // 40 - 1 columns of 20 free cells are the reachable area.
        assert_eq!(world.reachable_cells(), 39 * 20);
    }

    #[test]
    fn a_rotated_origin_changes_no_cell_of_the_world() {
        // The world is made in grid cells: the same image with origin yaw
        // 0, π/2 or 3.14 (as map_server YAMLs have) is the same world, and a
        // map-frame pose and ray that are the same in grid terms see the
        // same wall.
        let base = open_to_the_right();
        let reference = World::new(&base, 0.2, &WorldOptions::default()).unwrap();
        // 3.14 as the YAMLs write it, not π.
        #[allow(clippy::approx_constant)]
        for yaw in [std::f64::consts::FRAC_PI_2, 3.14, -2.0] {
            let map = OccupancyGrid { origin_x: 5.0, origin_y: -3.0, origin_yaw: yaw, ..base.clone() };
            let world = World::new(&map, 0.2, &WorldOptions::default()).unwrap();
            assert_eq!(world.grid.cells, reference.grid.cells, "yaw {yaw}");
            assert_eq!(world.grid.origin_yaw, yaw);
            assert_eq!((world.grid.origin_x, world.grid.origin_y), (5.0, -3.0));
            assert_eq!(world.region(), reference.region(), "yaw {yaw}");
            assert_eq!(world.reachable_cells(), reference.reachable_cells(), "yaw {yaw}");
            // Grid point (35.5, 10.5) looking along the grid's +x axis: the
            // map-frame heading is the origin's yaw.
            let from = map.to_world(35.5, 10.5);
            let blocked = |c: u8| c == UNKNOWN || c >= OCCUPIED_THRESHOLD;
            let hit = crate::sensor::cast_ray(&world.grid, from, yaw, 4.0, blocked);
            assert!(hit.is_some_and(|r| (r - 0.45).abs() < 1e-9), "yaw {yaw}: {hit:?}");
            // Along the grid's +y axis the wall is 1.05 m away.
            let up = crate::sensor::cast_ray(&world.grid, from, yaw + std::f64::consts::FRAC_PI_2, 4.0, blocked);
            assert!(up.is_some_and(|r| (r - 1.05).abs() < 1e-9), "yaw {yaw}: {up:?}");
            // Cell centres of the region lie where the rotated origin puts
            // them.
            let c = world.region()[0] as usize;
            let p = world.grid.cell_centre(c);
            let (gx, gy) = map.to_grid(p);
            assert!((gx - ((c % map.width) as f64 + 0.5)).abs() < 1e-9 && (gy - ((c / map.width) as f64 + 0.5)).abs() < 1e-9);
        }
    }

    #[test]
    fn bad_options_and_a_map_without_room_are_errors() {
        let map = grid(&["???", "?.?", "???"]);
        assert_eq!(World::new(&map, 0.2, &WorldOptions::default()).unwrap_err(), WorldError::NoRoom(0.2));
        assert!(matches!(World::new(&map, -1.0, &WorldOptions::default()), Err(WorldError::Options(_))));
        let bad = WorldOptions { coverage_margin: f64::NAN, ..Default::default() };
        assert!(matches!(World::new(&map, 0.2, &bad), Err(WorldError::Options(_))));
    }
}
