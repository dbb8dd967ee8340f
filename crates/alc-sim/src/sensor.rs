//! The simulated robot's eyes: a narrow-field-of-view depth sensor ray-cast
//! against the ground-truth map, and the view score `s_v` of a pose
//! (paper Sec. V-A: "the number of detected visual features at a certain
//! pose normalized by the regions of non-maximal suppression", in
//! `[0, 1]`, correlating with the probability of a loop closure there).
//!
//! # Ray casting
//!
//! Rays are traced through the grid cell by cell with Amanatides & Woo's
//! exact traversal ("A fast voxel traversal algorithm for ray tracing",
//! 1987): every cell the ray passes through is visited, in order, and the
//! reported distance is where the ray *enters* the first blocked cell (so a
//! robot at x = 1.05 m facing a wall whose cells start at x = 3.0 m measures
//! 1.95 m). A ray passing exactly through a cell corner (within 1e-9 cells)
//! also touches the two cells beside the corner: it cannot slip between two
//! diagonally adjacent obstacle cells, and a robot cannot cut a corner.
//!
//! # Features and the view score
//!
//! The visual features of the simulation are the corners of the obstacles
//! of the true map ([`Features`]): an *obstacle cell* (known, occupancy >=
//! the occupied threshold) is a **corner cell** when, for one of its four
//! diagonal quadrants `(sx, sy)` (sx, sy = ±1), either
//!
//! * **convex**: its two orthogonal neighbours on that side, `(x+sx, y)` and
//!   `(x, y+sy)` (which are adjacent to each other), are both free — the
//!   cell sticks out into free space there (the end of a wall, the corner of
//!   a shelf or a pillar); or
//! * **concave**: those two neighbours are both non-free (obstacle, unknown,
//!   or outside the grid) while the diagonal cell `(x+sx, y+sy)` between
//!   them is free — the inside corner of an L-shaped wall seen from the
//!   free side.
//!
//! Free means known and below the occupied threshold; unknown cells (the
//! inside of a shelf, the outside of a building) are never seen and so
//! never count as the free side of a corner. A straight wall has no corner
//! cells; a bump, a door frame, a pillar has several, a few cells apart, and
//! a wall not aligned with the grid has a pixel staircase whose steps all
//! count (a slanted wall looks textured).
//!
//! Corner cells a few cells apart are one physical feature, so they are
//! merged by greedy **non-maximal suppression**: in row-major order, each
//! corner cell joins the nearest feature whose first cell (its centre) lies
//! within [`DEFAULT_FEATURE_RADIUS`] (0.25 m), or else starts a new feature.
//! The view score of a pose is the number of distinct features with a corner
//! cell within one cell (8-neighbourhood) of a cell some ray hits, divided by
//! [`DepthSensor::saturation`] and clipped to 1: 0 facing open space or a
//! blank wall, 1 facing a scene with `saturation` or more distinct corners.

use alc_core::Point2;
use alc_core::grid::{OccupancyGrid, Traversal, UNKNOWN};
use nalgebra::Isometry2;
use std::ops::ControlFlow;

/// Default field of view, radians: 87°, the depth field of view of an
/// Intel RealSense D435.
pub const DEFAULT_FOV: f64 = 87.0 * std::f64::consts::PI / 180.0;

/// Default radius of the non-maximal suppression of corner cells, metres.
pub const DEFAULT_FEATURE_RADIUS: f64 = 0.25;

/// Default occupied threshold, percent (map_server's `occupied_thresh` of
/// 0.65, and [`alc_core::Traversability`]'s default).
pub const DEFAULT_OCCUPIED_THRESHOLD: u8 = 65;

/// A narrow-field-of-view depth sensor (e.g. a depth camera), ray-cast
/// against the true map.
#[derive(Clone, Debug)]
pub struct DepthSensor {
    /// Horizontal field of view, radians (default 87°, a RealSense D435).
    pub fov: f64,
    /// Maximum range, metres (default 4.0).
    pub range: f64,
    /// Rays per scan, spread evenly over the field of view (default 64).
    pub rays: usize,
    /// Cells with occupancy >= this percent are obstacles (default 65);
    /// unknown cells always are.
    pub occupied_threshold: u8,
    /// Distinct features in view for a view score of 1 (default 10; see
    /// the module documentation). On the repository's maps, from 2000
    /// random free poses, the number in view has quartiles 0 / 1 / 3 and a
    /// 90th percentile of 6 (warehouse), 2 / 4 / 8 and 12 (depot).
    pub saturation: usize,
}

impl Default for DepthSensor {
    fn default() -> Self {
        Self { fov: DEFAULT_FOV, range: 4.0, rays: 64, occupied_threshold: DEFAULT_OCCUPIED_THRESHOLD, saturation: 10 }
    }
}

/// One scan.
#[derive(Clone, Debug, PartialEq)]
pub struct Scan {
    /// Bearing of each ray in the sensor frame, radians, counter-clockwise
    /// from the heading, increasing (right to left), centred on 0.
    pub bearings: Vec<f64>,
    /// Range to the first obstacle along each ray, metres, or `None` when
    /// nothing is hit within `max_range` (or the ray leaves the map).
    pub ranges: Vec<Option<f64>>,
    /// The sensor's range when the scan was taken, metres.
    pub max_range: f64,
}

impl Scan {
    /// The hit points, sensor frame (x forward, y left), m.
    pub fn hit_points(&self) -> Vec<Point2> {
        self.bearings
            .iter()
            .zip(&self.ranges)
            .filter_map(|(b, r)| r.map(|r| Point2::new(r * b.cos(), r * b.sin())))
            .collect()
    }
}

impl DepthSensor {
    /// Bearing of ray `k` of `rays`: the centres of `rays` equal sectors of
    /// the field of view (ray 0 on the right), so a single ray looks straight
    /// ahead and a 360° sensor has no duplicate ray.
    pub fn bearing(&self, k: usize) -> f64 {
        self.fov * ((k as f64 + 0.5) / self.rays as f64 - 0.5)
    }

    /// Ray-casts from `pose` in `truth`: exact grid traversal (Amanatides &
    /// Woo), a cell is an obstacle when its occupancy is >=
    /// [`DepthSensor::occupied_threshold`] or it is unknown (the outside of
    /// a building); rays leaving the grid stop there (no hit), and so do all
    /// rays of a pose outside the grid.
    pub fn scan(&self, truth: &OccupancyGrid, pose: &Isometry2<f64>) -> Scan {
        let from = Point2::from(pose.translation.vector);
        let heading = pose.rotation.angle();
        let blocked = self.blocked();
        let bearings: Vec<f64> = (0..self.rays).map(|k| self.bearing(k)).collect();
        let ranges = bearings.iter().map(|b| cast_ray(truth, from, heading + b, self.range, blocked)).collect();
        Scan { bearings, ranges, max_range: self.range }
    }

    /// View score in `[0, 1]` of `pose` (see the module documentation).
    /// Finds the map's features first, a pass over the whole map (a few ms
    /// on a 1000 × 1700 map): when scoring many poses, build [`Features`]
    /// once and call [`DepthSensor::view_score_with`].
    pub fn view_score(&self, truth: &OccupancyGrid, pose: &Isometry2<f64>) -> f64 {
        let features = Features::with_params(truth, self.occupied_threshold, DEFAULT_FEATURE_RADIUS);
        self.view_score_with(truth, &features, pose)
    }

    /// View score in `[0, 1]` of `pose` with the features of `truth`
    /// precomputed: casts the rays (as [`DepthSensor::scan`]) and counts the
    /// distinct features within a cell of the cells they hit. Cost of a
    /// scan.
    pub fn view_score_with(&self, truth: &OccupancyGrid, features: &Features, pose: &Isometry2<f64>) -> f64 {
        // The same arithmetic as `scan` (through `cast_ray`), so both see
        // the same cells.
        let (gx, gy) = truth.to_grid(Point2::from(pose.translation.vector));
        let heading = pose.rotation.angle();
        let blocked = self.blocked();
        let max_t = self.range / truth.resolution;
        let mut seen = Vec::new();
        for k in 0..self.rays {
            let (dy, dx) = (heading + self.bearing(k) - truth.origin_yaw).sin_cos();
            let end = traverse(truth, (gx, gy), (dx, dy), max_t, |idx, _, _| blocked(truth.cells[idx]));
            if let End::Stopped((idx, _)) = end {
                features.collect_near(idx, &mut seen);
            }
        }
        self.score_of(&mut seen)
    }

    /// View score in `[0, 1]` of a scan already taken at `pose` (the same
    /// count as [`DepthSensor::view_score_with`], from the scan's hit points
    /// instead of casting again; `pose` must be the pose the scan was taken
    /// at, in the frame of the map `features` was built on).
    pub fn view_score_of_scan(&self, features: &Features, pose: &Isometry2<f64>, scan: &Scan) -> f64 {
        self.score_of_features(&self.features_of_scan(features, pose, scan))
    }

    /// The distinct ids (sorted) of the features a scan taken at `pose`
    /// sees: those with a corner cell within one cell of a cell some ray
    /// hit.
    pub fn features_of_scan(&self, features: &Features, pose: &Isometry2<f64>, scan: &Scan) -> Vec<u32> {
        let from = Point2::from(pose.translation.vector);
        let heading = pose.rotation.angle();
        let mut seen = Vec::new();
        for (b, r) in scan.bearings.iter().zip(&scan.ranges) {
            let Some(r) = r else { continue };
            let (s, c) = (heading + b).sin_cos();
            // Just past the entry point: inside the cell the ray hit.
            let d = r + 1e-6 * features.frame.resolution;
            let (gx, gy) = features.frame.to_grid(Point2::new(from.x + c * d, from.y + s * d));
            if let Some(idx) = cell_index(&features.frame, gx.floor() as i64, gy.floor() as i64) {
                features.collect_near(idx, &mut seen);
            }
        }
        seen.sort_unstable();
        seen.dedup();
        seen
    }

    /// The view score of the distinct features `ids` in view: their count
    /// over [`DepthSensor::saturation`], clipped to 1.
    pub fn score_of_features(&self, ids: &[u32]) -> f64 {
        (ids.len() as f64 / self.saturation.max(1) as f64).min(1.0)
    }

    /// Distinct feature ids in `seen` over the saturation count, clipped.
    fn score_of(&self, seen: &mut Vec<u32>) -> f64 {
        seen.sort_unstable();
        seen.dedup();
        (seen.len() as f64 / self.saturation.max(1) as f64).min(1.0)
    }

    /// The obstacle test of this sensor: occupancy >= threshold, or unknown.
    fn blocked(&self) -> impl Fn(u8) -> bool + Copy {
        let threshold = self.occupied_threshold;
        move |c: u8| c == UNKNOWN || c >= threshold
    }
}

/// No feature at a cell.
const NO_FEATURE: u32 = u32::MAX;

/// The corner features of a map (see the module documentation), found once
/// so that view scores cost one scan each.
#[derive(Clone, Debug)]
pub struct Features {
    /// The map's geometry (no cells).
    frame: OccupancyGrid,
    /// Feature id of each corner cell, [`NO_FEATURE`] elsewhere; row-major.
    labels: Vec<u32>,
    /// Linear index of the first corner cell (the suppression centre) of
    /// each feature.
    centres: Vec<usize>,
    /// Number of corner cells.
    corner_cells: usize,
}

impl Features {
    /// Features of `truth` with the default occupied threshold (65 %) and
    /// suppression radius ([`DEFAULT_FEATURE_RADIUS`]).
    pub fn new(truth: &OccupancyGrid) -> Self {
        Self::with_params(truth, DEFAULT_OCCUPIED_THRESHOLD, DEFAULT_FEATURE_RADIUS)
    }

    /// Features of `truth`: obstacles are known cells with occupancy >=
    /// `occupied_threshold`; corner cells within `radius` metres of a
    /// feature's first cell join it. One pass over the map plus a small
    /// search per corner cell.
    pub fn with_params(truth: &OccupancyGrid, occupied_threshold: u8, radius: f64) -> Self {
        let (w, h) = (truth.width, truth.height);
        let cells = &truth.cells;
        let at = |i: i64, j: i64| cell_index(truth, i, j).map(|idx| cells[idx]);
        let obstacle = |c: u8| c != UNKNOWN && c >= occupied_threshold;
        let free = |i: i64, j: i64| at(i, j).is_some_and(|c| c != UNKNOWN && c < occupied_threshold);
        let radius_cells = (radius / truth.resolution).max(0.0);
        let r2 = radius_cells * radius_cells;
        // Suppression centres bucketed by squares of the radius, so a corner
        // cell only looks at the 3 × 3 buckets around its own.
        let bucket = (radius_cells.ceil() as usize).max(1);
        let (bw, bh) = (w.div_ceil(bucket).max(1), h.div_ceil(bucket).max(1));
        let mut buckets: Vec<Vec<u32>> = vec![Vec::new(); bw * bh];
        let mut labels = vec![NO_FEATURE; w * h];
        let mut centres = Vec::new();
        let mut corner_cells = 0;
        for j in 0..h {
            for i in 0..w {
                let idx = j * w + i;
                if !obstacle(cells[idx]) {
                    continue;
                }
                let (x, y) = (i as i64, j as i64);
                let corner = [(1, 1), (1, -1), (-1, 1), (-1, -1)].iter().any(|&(sx, sy)| {
                    let (a, b) = (free(x + sx, y), free(x, y + sy));
                    (a && b) || (!a && !b && free(x + sx, y + sy))
                });
                if !corner {
                    continue;
                }
                corner_cells += 1;
                let (bi, bj) = (i / bucket, j / bucket);
                let mut best: Option<(f64, u32)> = None;
                for nj in bj.saturating_sub(1)..=(bj + 1).min(bh - 1) {
                    for ni in bi.saturating_sub(1)..=(bi + 1).min(bw - 1) {
                        for &id in &buckets[nj * bw + ni] {
                            let c = centres[id as usize];
                            let (ci, cj) = ((c % w) as f64, (c / w) as f64);
                            let d2 = (ci - i as f64).powi(2) + (cj - j as f64).powi(2);
                            if d2 <= r2 && best.is_none_or(|(bd, _)| d2 < bd) {
                                best = Some((d2, id));
                            }
                        }
                    }
                }
                labels[idx] = match best {
                    Some((_, id)) => id,
                    None => {
                        let id = centres.len() as u32;
                        centres.push(idx);
                        buckets[bj * bw + bi].push(id);
                        id
                    }
                };
            }
        }
        Self { frame: geometry(truth), labels, centres, corner_cells }
    }

    /// Number of distinct features.
    pub fn len(&self) -> usize {
        self.centres.len()
    }

    /// Whether the map has no corner at all.
    pub fn is_empty(&self) -> bool {
        self.centres.is_empty()
    }

    /// Number of corner cells (before suppression).
    pub fn corner_cells(&self) -> usize {
        self.corner_cells
    }

    /// The feature the cell with linear index `idx` is a corner of, if any.
    pub fn feature_of(&self, idx: usize) -> Option<u32> {
        self.labels.get(idx).copied().filter(|&l| l != NO_FEATURE)
    }

    /// Map-frame centre of the first corner cell of feature `id`.
    pub fn centre(&self, id: u32) -> Point2 {
        let c = self.centres[id as usize];
        self.frame.to_world((c % self.frame.width) as f64 + 0.5, (c / self.frame.width) as f64 + 0.5)
    }

    /// Pushes the features with a corner cell in the 3 × 3 cells around
    /// cell `idx` onto `out`.
    fn collect_near(&self, idx: usize, out: &mut Vec<u32>) {
        let w = self.frame.width;
        let (i, j) = (idx % w, idx / w);
        for nj in j.saturating_sub(1)..=(j + 1).min(self.frame.height - 1) {
            for ni in i.saturating_sub(1)..=(i + 1).min(w - 1) {
                let l = self.labels[nj * w + ni];
                if l != NO_FEATURE {
                    out.push(l);
                }
            }
        }
    }
}

/// The geometry of a grid (resolution, origin, size), without its cells.
pub(crate) fn geometry(g: &OccupancyGrid) -> OccupancyGrid {
    OccupancyGrid {
        resolution: g.resolution,
        origin_x: g.origin_x,
        origin_y: g.origin_y,
        origin_yaw: g.origin_yaw,
        width: g.width,
        height: g.height,
        cells: Vec::new(),
    }
}

/// Linear index of column `i`, row `j`, if inside the grid.
#[inline]
pub(crate) fn cell_index(grid: &OccupancyGrid, i: i64, j: i64) -> Option<usize> {
    (i >= 0 && j >= 0 && (i as u64) < grid.width as u64 && (j as u64) < grid.height as u64)
        .then(|| j as usize * grid.width + i as usize)
}

/// Distance, metres, from `from` (map frame) along the map-frame direction
/// `angle` (radians) to where the ray enters the first cell whose value is
/// `blocked`, if that is within `range` metres; `None` when there is no
/// such cell within range, when the ray leaves the grid first, or when
/// `from` is outside the grid. `Some(0.0)` when `from`'s own cell is
/// blocked. A ray through a cell corner is blocked by either cell beside
/// the corner.
pub fn cast_ray(grid: &OccupancyGrid, from: Point2, angle: f64, range: f64, blocked: impl Fn(u8) -> bool) -> Option<f64> {
    if range.is_nan() || range < 0.0 || !angle.is_finite() {
        return None;
    }
    let start = grid.to_grid(from);
    let (dy, dx) = (angle - grid.origin_yaw).sin_cos();
    match traverse(grid, start, (dx, dy), range / grid.resolution, |idx, _, _| blocked(grid.cells[idx])) {
        End::Stopped((_, t)) => Some((t * grid.resolution).min(range)),
        End::LeftGrid | End::Reached => None,
    }
}

/// Whether the straight segment from `a` to `b` (map frame) crosses no
/// `blocked` cell: every cell it passes through, both end cells included,
/// and both cells beside any cell corner it passes exactly through, must be
/// inside the grid and not blocked. A motion along the segment then never
/// enters an obstacle cell (for a robot of non-zero size, test against an
/// inflated grid).
pub fn line_of_sight(grid: &OccupancyGrid, a: Point2, b: Point2, blocked: impl Fn(u8) -> bool) -> bool {
    let start = grid.to_grid(a);
    let end = grid.to_grid(b);
    let (ex, ey) = (end.0 - start.0, end.1 - start.1);
    let len = ex.hypot(ey);
    if !len.is_finite() {
        return false;
    }
    let dir = if len > 0.0 { (ex / len, ey / len) } else { (1.0, 0.0) };
    match traverse(grid, start, dir, len, |idx, _, _| blocked(grid.cells[idx])) {
        End::Reached => true,
        End::Stopped(..) | End::LeftGrid => false,
    }
}

/// How a traversal ended: stopped at a cell (linear index), entered at
/// this distance (cells); left the grid; or reached the maximum distance.
pub(crate) type End = Traversal<(usize, f64)>;

/// [`alc_core::grid::traverse`] over `grid`, from continuous grid
/// coordinates `start` along the unit direction `dir` (grid frame) up to
/// the distance `max_t` (cells): calls `visit(idx, t, side)` for every cell
/// the ray passes through, in order, with the distance `t` at which the ray
/// enters it (0 for the start cell; `side` for the cells beside a corner it
/// passes through, before the diagonal cell), and stops at the cell where
/// `visit` returns true.
pub(crate) fn traverse(
    grid: &OccupancyGrid,
    start: (f64, f64),
    dir: (f64, f64),
    max_t: f64,
    mut visit: impl FnMut(usize, f64, bool) -> bool,
) -> End {
    alc_core::grid::traverse(grid.width, grid.height, start, dir, max_t, |c| {
        if visit(c.index, c.t, c.corner) { ControlFlow::Break((c.index, c.t)) } else { ControlFlow::Continue(()) }
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use alc_formats::ros_map::read_ros_map;
    use proptest::prelude::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use std::f64::consts::{FRAC_PI_2, PI};

    const WAREHOUSE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../data/maps/warehouse.yaml");
    const DEPOT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../data/maps/depot.yaml");

    pub(crate) fn grid(width: usize, height: usize, resolution: f64) -> OccupancyGrid {
        OccupancyGrid { resolution, origin_x: 0.0, origin_y: 0.0, origin_yaw: 0.0, width, height, cells: vec![0; width * height] }
    }

    pub(crate) fn set(g: &mut OccupancyGrid, i: usize, j: usize, v: u8) {
        let w = g.width;
        g.cells[j * w + i] = v;
    }

    /// A 0.1 m grid, 5 m × 4 m, walls on the border and a wall whose cells
    /// start at x = 3.0 m (column 30).
    fn box_grid() -> OccupancyGrid {
        let mut g = grid(50, 40, 0.1);
        for j in 0..40 {
            for i in 0..50 {
                if i == 0 || j == 0 || i == 49 || j == 39 || i == 30 {
                    set(&mut g, i, j, 100);
                }
            }
        }
        g
    }

    fn pose(x: f64, y: f64, yaw: f64) -> Isometry2<f64> {
        Isometry2::new(nalgebra::Vector2::new(x, y), yaw)
    }

    fn occupied(c: u8) -> bool {
        c == UNKNOWN || c >= 65
    }

    fn close(a: Option<f64>, b: f64) -> bool {
        a.is_some_and(|a| (a - b).abs() < 1e-9)
    }

    #[test]
    fn rays_hit_walls_at_the_exact_distance() {
        let g = box_grid();
        let from = Point2::new(1.05, 1.05);
        // +x: the wall at x = 3.0; -x: the border wall's cells end at 0.1.
        assert!(close(cast_ray(&g, from, 0.0, 10.0, occupied), 1.95));
        assert!(close(cast_ray(&g, from, PI, 10.0, occupied), 0.95));
        // +y: the top border row starts at y = 3.9; -y: row 0 ends at 0.1.
        assert!(close(cast_ray(&g, from, FRAC_PI_2, 10.0, occupied), 2.85));
        assert!(close(cast_ray(&g, from, -FRAC_PI_2, 10.0, occupied), 0.95));
        // 45°: the top wall (y = 3.9) is 2.85 m up, the x = 3.0 wall 1.95 m
        // right: the wall at x = 3.0 first, after 1.95·√2.
        assert!(close(cast_ray(&g, from, PI / 4.0, 10.0, occupied), 1.95 * 2f64.sqrt()));
        // A slanted ray: atan2(1, 2), x = 3.0 reached after 1.95 / cos.
        let a = 0.5f64.atan();
        assert!(close(cast_ray(&g, from, a, 10.0, occupied), 1.95 / a.cos()));
        // Out of range: nothing.
        assert_eq!(cast_ray(&g, from, 0.0, 1.9, occupied), None);
        assert!(close(cast_ray(&g, from, 0.0, 1.951, occupied), 1.95));
        // Inside a wall cell: distance 0.
        assert!(close(cast_ray(&g, Point2::new(3.05, 1.0), 0.0, 1.0, occupied), 0.0));
        // The sensor reports the same distances.
        let sensor = DepthSensor { rays: 1, ..Default::default() };
        let scan = sensor.scan(&g, &pose(1.05, 1.05, 0.0));
        assert_eq!(scan.bearings, vec![0.0]);
        assert!(close(scan.ranges[0], 1.95));
        assert_eq!(scan.max_range, 4.0);
    }

    #[test]
    fn rotated_and_offset_grids_measure_in_the_map_frame() {
        // The box grid with its origin at (10, -5) and rotated 90°: grid +x
        // is map +y. The robot at grid point (1.05, 1.05) facing grid +x.
        let mut g = box_grid();
        g.origin_x = 10.0;
        g.origin_y = -5.0;
        g.origin_yaw = FRAC_PI_2;
        let from = g.to_world(10.5, 10.5);
        assert!(close(cast_ray(&g, from, FRAC_PI_2, 10.0, occupied), 1.95));
        let scan = DepthSensor { rays: 1, ..Default::default() }.scan(&g, &pose(from.x, from.y, FRAC_PI_2));
        assert!(close(scan.ranges[0], 1.95));
    }

    #[test]
    fn rays_leaving_the_grid_return_none() {
        // An empty grid: every ray leaves it.
        let g = grid(20, 10, 0.1);
        for k in 0..16 {
            let a = k as f64 * PI / 8.0;
            assert_eq!(cast_ray(&g, Point2::new(1.0, 0.5), a, 100.0, occupied), None, "angle {a}");
        }
        // From outside the grid: nothing, even facing a wall.
        let b = box_grid();
        assert_eq!(cast_ray(&b, Point2::new(-1.0, 1.0), 0.0, 10.0, occupied), None);
        // NaN inputs: nothing.
        assert_eq!(cast_ray(&b, Point2::new(f64::NAN, 1.0), 0.0, 10.0, occupied), None);
        assert_eq!(cast_ray(&b, Point2::new(1.0, 1.0), f64::NAN, 10.0, occupied), None);
        let scan = DepthSensor::default().scan(&g, &pose(1.0, 0.5, 0.3));
        assert!(scan.ranges.iter().all(Option::is_none));
        assert_eq!(scan.ranges.len(), 64);
    }

    #[test]
    fn rays_cannot_slip_between_diagonal_obstacles() {
        // Two obstacle cells touching at a corner; a 45° ray through that
        // corner point is blocked, where the entry into the corner point is.
        let mut g = grid(10, 10, 1.0);
        set(&mut g, 5, 4, 100);
        set(&mut g, 4, 5, 100);
        let d = cast_ray(&g, Point2::new(2.5, 2.5), PI / 4.0, 20.0, occupied);
        assert!(close(d, 2.5 * 2f64.sqrt()), "{d:?}");
        assert!(!line_of_sight(&g, Point2::new(2.5, 2.5), Point2::new(7.5, 7.5), occupied));
        // With one of them gone the ray is still blocked by the other...
        set(&mut g, 4, 5, 0);
        assert!(!line_of_sight(&g, Point2::new(2.5, 2.5), Point2::new(7.5, 7.5), occupied));
        // ...and with both gone it passes.
        set(&mut g, 5, 4, 0);
        assert!(line_of_sight(&g, Point2::new(2.5, 2.5), Point2::new(7.5, 7.5), occupied));
    }

    #[test]
    fn line_of_sight_checks_the_closed_segment() {
        let g = box_grid();
        let a = Point2::new(1.05, 1.05);
        assert!(line_of_sight(&g, a, Point2::new(2.95, 3.5), occupied));
        assert!(line_of_sight(&g, a, a, occupied));
        // Ending inside the wall, or beyond it.
        assert!(!line_of_sight(&g, a, Point2::new(3.05, 1.05), occupied));
        assert!(!line_of_sight(&g, a, Point2::new(4.0, 1.05), occupied));
        // Ending outside the grid.
        assert!(!line_of_sight(&grid(10, 10, 0.1), Point2::new(0.5, 0.5), Point2::new(1.5, 0.5), occupied));
        assert!(line_of_sight(&grid(10, 10, 0.1), Point2::new(0.5, 0.5), Point2::new(0.95, 0.05), occupied));
    }

    #[test]
    fn the_sensor_sees_nothing_behind_itself() {
        // A wall ahead (x = 3.0) and open space behind... the border wall
        // behind at x = 0.1 is removed: facing -x the robot sees the wall
        // only if its field of view reaches behind.
        let mut g = box_grid();
        for j in 1..39 {
            set(&mut g, 0, j, 0);
        }
        let sensor = DepthSensor::default();
        let p = pose(1.55, 2.0, PI);
        // Facing -x: nothing within 4 m in view (the wall at x = 3 is
        // behind, the border top/bottom walls are outside the 87° cone
        // within 4 m, rays leave the grid on the left).
        let scan = sensor.scan(&g, &p);
        assert!(scan.ranges.iter().all(Option::is_none), "{:?}", scan.ranges);
        // Bearings stay within ±fov/2.
        assert!(scan.bearings.iter().all(|b| b.abs() < sensor.fov / 2.0));
        assert!(scan.bearings.windows(2).all(|w| w[0] < w[1]));
        // Facing +x: every ray hits the wall at x = 3.0, 1.45 m ahead.
        let scan = sensor.scan(&g, &pose(1.55, 2.0, 0.0));
        for (b, r) in scan.bearings.iter().zip(&scan.ranges) {
            assert!(close(*r, 1.45 / b.cos()), "bearing {b}: {r:?}");
        }
    }

    /// Exact reference: entry distance of the ray into the axis-aligned
    /// cell box, if the ray (t >= 0) meets it (touching counts).
    fn slab(start: (f64, f64), dir: (f64, f64), lo: (f64, f64), hi: (f64, f64)) -> Option<f64> {
        let mut t0: f64 = 0.0;
        let mut t1 = f64::INFINITY;
        for (p, d, l, h) in [(start.0, dir.0, lo.0, hi.0), (start.1, dir.1, lo.1, hi.1)] {
            if d == 0.0 {
                if p < l || p > h {
                    return None;
                }
            } else {
                let (a, b) = ((l - p) / d, (h - p) / d);
                t0 = t0.max(a.min(b));
                t1 = t1.min(a.max(b));
            }
        }
        (t0 <= t1).then_some(t0)
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(400))]

        /// The traversal visits every cell a fine-step sampler finds along
        /// the ray (no diagonal cell is skipped), and the cast distance is
        /// the exact entry distance into the nearest blocked cell the ray
        /// meets, by a slab test against every cell.
        #[test]
        fn dda_never_skips_a_cell(seed in any::<u64>(), w in 2usize..24, h in 2usize..24, density in 0.0f64..0.4,
                                  sx in 0.0f64..1.0, sy in 0.0f64..1.0, angle in -PI..PI, range in 0.0f64..30.0) {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut g = grid(w, h, 0.1);
            for c in g.cells.iter_mut() {
                *c = if rng.random::<f64>() < density { 100 } else { 0 };
            }
            let start = (sx * w as f64, sy * h as f64);
            let dir = (angle.cos(), angle.sin());
            let max_t = range;

            // Every cell entered, without stopping.
            let mut visited = Vec::new();
            let end = traverse(&g, start, dir, max_t, |idx, _, side| {
                if !side {
                    visited.push(idx);
                }
                false
            });
            prop_assert!(!matches!(end, End::Stopped(..)));
            // Consecutive cells are 4- or 8-neighbours.
            for p in visited.windows(2) {
                let (a, b) = ((p[0] % w) as i64 - (p[1] % w) as i64, (p[0] / w) as i64 - (p[1] / w) as i64);
                prop_assert!(a.abs() <= 1 && b.abs() <= 1 && (a, b) != (0, 0));
            }
            // The sampler, 1/1000 of a cell per step, up to the range or
            // the grid's edge.
            let steps = (max_t * 1000.0) as usize;
            for k in 0..=steps {
                let t = k as f64 / 1000.0;
                let (x, y) = (start.0 + t * dir.0, start.1 + t * dir.1);
                let Some(idx) = cell_index(&g, x.floor() as i64, y.floor() as i64) else { break };
                prop_assert!(visited.contains(&idx), "cell {} at t {} skipped", idx, t);
            }

            // The exact first hit, against the grid's exit.
            // Where the ray leaves the grid.
            let leave = |p: f64, d: f64, n: usize| if d > 0.0 { (n as f64 - p) / d } else if d < 0.0 { -p / d } else { f64::INFINITY };
            let exit = leave(start.0, dir.0, w).min(leave(start.1, dir.1, h));
            let mut best: Option<f64> = None;
            for idx in 0..w * h {
                if g.cells[idx] < 65 {
                    continue;
                }
                let (i, j) = ((idx % w) as f64, (idx / w) as f64);
                if let Some(t) = slab(start, dir, (i, j), (i + 1.0, j + 1.0))
                    && t < exit && best.is_none_or(|b| t < b) {
                    best = Some(t);
                }
            }
            let expected = best.filter(|&t| t <= max_t).map(|t| t * g.resolution);
            let from = g.to_world(start.0, start.1);
            let got = cast_ray(&g, from, angle, range * g.resolution, occupied);
            match (got, expected) {
                (Some(a), Some(b)) => prop_assert!((a - b).abs() < 1e-9, "got {} expected {}", a, b),
                (None, None) => {}
                // A hit exactly at the range limit may round either way.
                (Some(a), None) | (None, Some(a)) => {
                    prop_assert!((a - range * g.resolution).abs() < 1e-9, "got {:?} expected {:?}", got, expected)
                }
            }
        }
    }

    /// A 0.05 m grid, 10 m × 6 m, walls on the border (a blank wall at
    /// x = 9.95 m), and in the lower left six 0.2 m pillars in two rows.
    fn scene() -> OccupancyGrid {
        let mut g = grid(200, 120, 0.05);
        for j in 0..120 {
            for i in 0..200 {
                if i == 0 || j == 0 || i == 199 || j == 119 {
                    set(&mut g, i, j, 100);
                }
            }
        }
        for (ci, cj) in [(40, 20), (55, 20), (70, 20), (40, 40), (55, 40), (70, 40)] {
            for j in cj..cj + 4 {
                for i in ci..ci + 4 {
                    set(&mut g, i, j, 100);
                }
            }
        }
        g
    }

    #[test]
    fn corners_are_found_and_suppressed() {
        let g = scene();
        let f = Features::new(&g);
        // Each 4 × 4 pillar has 4 convex corner cells, at most 0.21 m
        // apart: one feature each with the 0.25 m radius; the border has 4
        // concave corners.
        assert_eq!(f.corner_cells(), 6 * 4 + 4);
        assert_eq!(f.len(), 6 + 4);
        assert!(f.feature_of(20 * 200 + 40).is_some());
        assert_eq!(f.feature_of(23 * 200 + 43), f.feature_of(20 * 200 + 40));
        assert!(f.feature_of(22 * 200 + 40).is_none(), "a flat side is no corner");
        assert!(f.feature_of(20 * 200 + 42).is_none(), "a flat side is no corner");
        assert!(f.feature_of(21 * 200 + 41).is_none(), "inside a pillar");
        // Feature centres are corner cells.
        let c = f.centre(0);
        assert!((c.x - 0.025).abs() < 1e-9 && (c.y - 0.025).abs() < 1e-9);
        // A 10 cm radius keeps every corner cell a feature of its own.
        assert_eq!(Features::with_params(&g, 65, 0.1).len(), 28);
        // Concave corner and a wall end: an L wall in the open.
        let mut l = grid(20, 20, 0.1);
        for i in 5..15 {
            set(&mut l, i, 5, 100);
        }
        for j in 5..15 {
            set(&mut l, 5, j, 100);
        }
        let f = Features::with_params(&l, 65, 0.0);
        let corners: Vec<(usize, usize)> =
            (0..400).filter(|&c| f.feature_of(c).is_some()).map(|c| (c % 20, c / 20)).collect();
        // The elbow (convex outside, concave inside) and the two wall ends.
        assert_eq!(corners, vec![(5, 5), (14, 5), (5, 14)]);
        // An obstacle cell next to unknown cells only has no free side.
        let mut u = grid(5, 5, 0.1);
        u.cells.fill(UNKNOWN);
        set(&mut u, 2, 2, 100);
        assert!(Features::new(&u).is_empty());
    }

    #[test]
    fn view_score_prefers_corners_over_a_blank_wall() {
        let g = scene();
        let f = Features::new(&g);
        let sensor = DepthSensor::default();
        // Facing the pillars from 1.5 m: all six in view.
        let pillars = pose(0.75, 1.5, 0.0);
        // Facing the blank wall at x = 10 m, from 2 m, mid-height: no
        // corner within the cone (it covers y = 3 ± 1.9 m).
        let wall = pose(8.0, 3.0, 0.0);
        // Facing open space: the walls are 2.95 m and more away, beyond the
        // cone or the range.
        let open = pose(4.0, 3.0, 0.0);
        let sp = sensor.view_score_with(&g, &f, &pillars);
        let sw = sensor.view_score_with(&g, &f, &wall);
        let so = sensor.view_score_with(&g, &f, &open);
        assert!(sp > sw, "pillars {sp} wall {sw}");
        assert_eq!(sw, 0.0);
        assert_eq!(so, 0.0);
        assert!((0.0..=1.0).contains(&sp));
        // At least the two nearest pillars and one behind them are in view
        // (of 10 for saturation).
        println!("view score facing the pillars: {sp}");
        assert!(sp >= 0.3, "pillars {sp}");
        // The same from a scan, and without precomputed features.
        let scan = sensor.scan(&g, &pillars);
        assert_eq!(sensor.view_score_of_scan(&f, &pillars, &scan), sp);
        assert_eq!(sensor.view_score(&g, &pillars), sp);
        // Saturation clips to 1.
        let eager = DepthSensor { saturation: 1, ..Default::default() };
        assert_eq!(eager.view_score_with(&g, &f, &pillars), 1.0);
        assert_eq!(eager.view_score_with(&g, &f, &open), 0.0);
    }

    #[test]
    fn view_scores_on_the_real_maps_are_in_range_and_spread() {
        for path in [WAREHOUSE, DEPOT] {
            let g = read_ros_map(std::path::Path::new(path)).unwrap();
            let t = std::time::Instant::now();
            let f = Features::new(&g);
            let features_ms = t.elapsed().as_secs_f64() * 1e3;
            let sensor = DepthSensor::default();
            let mut rng = ChaCha8Rng::seed_from_u64(7);
            let counter = DepthSensor { saturation: 1 << 20, ..Default::default() };
            let mut counts = Vec::new();
            let mut scores = Vec::new();
            while scores.len() < 2000 {
                let idx = rng.random_range(0..g.cells.len());
                if g.cells[idx] != 0 {
                    continue;
                }
                let c = g.cell_centre(idx);
                let p = pose(c.x, c.y, rng.random_range(-PI..PI));
                let s = sensor.view_score_with(&g, &f, &p);
                assert!((0.0..=1.0).contains(&s));
                let scan = sensor.scan(&g, &p);
                assert_eq!(sensor.view_score_of_scan(&f, &p, &scan), s);
                scores.push(s);
                counts.push((counter.view_score_with(&g, &f, &p) * f64::from(1 << 20)).round() as usize);
            }
            counts.sort_unstable();
            let cq = |x: f64| counts[((counts.len() - 1) as f64 * x) as usize];
            scores.sort_by(f64::total_cmp);
            let q = |x: f64| scores[((scores.len() - 1) as f64 * x) as usize];
            let zero = scores.iter().filter(|&&s| s == 0.0).count() as f64 / scores.len() as f64;
            let full = scores.iter().filter(|&&s| s == 1.0).count() as f64 / scores.len() as f64;
            println!(
                "{path}: {} corner cells, {} features ({features_ms:.1} ms); view scores of 2000 free poses: \
                 zero {:.0} %, quartiles {:.2} {:.2} {:.2}, 90 % {:.2}, saturated {:.0} %; \
                 features in view: quartiles {} {} {}, 90 % {}, max {}",
                f.corner_cells(), f.len(), 100.0 * zero, q(0.25), q(0.5), q(0.75), q(0.9), 100.0 * full,
                cq(0.25), cq(0.5), cq(0.75), cq(0.9), cq(1.0)
            );
            // Some poses see nothing, some see plenty.
            assert!(scores[0] == 0.0 && q(0.9) > 0.3);
        }
    }

    #[test]
    fn warehouse_scan_timing() {
        let g = read_ros_map(std::path::Path::new(WAREHOUSE)).unwrap();
        let f = Features::new(&g);
        let sensor = DepthSensor::default();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut poses = Vec::new();
        while poses.len() < 2000 {
            let idx = rng.random_range(0..g.cells.len());
            if g.cells[idx] == 0 {
                let c = g.cell_centre(idx);
                poses.push(pose(c.x, c.y, rng.random_range(-PI..PI)));
            }
        }
        let t = std::time::Instant::now();
        let mut hits = 0;
        for p in &poses {
            hits += sensor.scan(&g, p).ranges.iter().filter(|r| r.is_some()).count();
        }
        let scan_us = t.elapsed().as_secs_f64() * 1e6 / poses.len() as f64;
        let t = std::time::Instant::now();
        let mut total = 0.0;
        for p in &poses {
            total += sensor.view_score_with(&g, &f, p);
        }
        let score_us = t.elapsed().as_secs_f64() * 1e6 / poses.len() as f64;
        println!(
            "warehouse {}x{} @ {} m: scan ({} rays, {} m) {scan_us:.1} µs, view_score_with {score_us:.1} µs \
             ({hits} hits, mean score {:.2})",
            g.width, g.height, g.resolution, sensor.rays, sensor.range, total / poses.len() as f64
        );
        assert!(hits > 0);
    }
}
