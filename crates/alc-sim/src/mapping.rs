//! The robot's map: an occupancy grid built from depth scans at the
//! *estimated* keyframe poses, so odometry drift distorts it the way the
//! paper's Fig. 3b shows (doubled walls, walls across corridors), and
//! measures of how good such a map is against the ground truth.
//!
//! # Log-odds
//!
//! Each cell holds the log-odds `L = ln(p / (1 - p))` of being occupied, in
//! fixed point (hundredths): a ray's hit cell gains [`LOG_ODDS_HIT`] (+0.85,
//! p = 0.70 for one hit), every cell the ray crosses before it loses
//! [`LOG_ODDS_MISS`] (0.40, p = 0.40 for one miss). The mapper keeps the
//! *unclamped* integer sum per cell (and how many rays ended or passed in
//! it), so that integration is exact and order-independent and a scan can
//! be taken out again exactly ([`GridMapper::remove`]); `L` is clamped to
//! `LOG_ODDS_MIN ..= LOG_ODDS_MAX` = -2.0 ..= +3.5 (p in 0.12 ..= 0.97)
//! only when read ([`GridMapper::log_odds`]).
//!
//! As a grid ([`GridMapper::grid`]) a cell follows Karto's occupancy grid
//! (slam_toolbox's mapper, `OccupancyGrid::UpdateCell`): it is **unknown**
//! ([`UNKNOWN`]) until more than [`MIN_PASS_THROUGH`] rays reached it (here
//! none: one ray makes it known), then
//! **occupied** (100) when more than [`OCCUPANCY_THRESHOLD`] of them ended
//! in it and **free** (0) otherwise. The hit count follows from the sum and
//! the ray count exactly. A corridor cell a drifted wall is drawn across a
//! few times becomes occupied however often it was seen free before, as in
//! the paper's Fig. 3b.
//!
//! # Render poses
//!
//! A scan is drawn at its pose quantised to [`RenderPose`] (a tenth of a
//! cell, 1e-4 rad), so that whether a keyframe moved under an
//! optimization is well defined: [`GridMapper::rerender`] draws again only
//! the scans whose quantised pose changed, and gives exactly the grid a
//! [`GridMapper::rebuild`] at the new poses gives.

use alc_core::Point2;
use alc_core::grid::{OccupancyGrid, UNKNOWN};
use crate::sensor::{End, Scan, geometry, traverse};
use nalgebra::Isometry2;
use pathfinding::prelude::astar;

/// Log-odds gained by a ray's hit cell, hundredths (+0.85).
pub const LOG_ODDS_HIT: i16 = 85;
/// Log-odds lost by a cell a ray crosses, hundredths (0.40).
pub const LOG_ODDS_MISS: i16 = 40;
/// Lower clamp of the log-odds when read, hundredths (-2.0).
pub const LOG_ODDS_MIN: i16 = -200;
/// Upper clamp of the log-odds when read, hundredths (+3.5).
pub const LOG_ODDS_MAX: i16 = 350;

/// A cell is known once more than this many rays have ended in or crossed
/// it. Karto's `MinPassThrough` is 2 (`OccupancyGrid::UpdateCell` in
/// slam_toolbox's `lib/karto_sdk/include/karto_sdk/Karto.h`), counting a
/// laser's samples; a simulated camera ray stands for about ten of the
/// D435's 640 depth columns, so here one ray makes a cell known (0). With
/// Karto's 2 the robot's first turn left doorways seen at a grazing angle
/// unknown, and a robot could end its exploration 12 s after the start.
pub const MIN_PASS_THROUGH: u32 = 0;

/// A known cell is occupied when more than this share of the rays that
/// reached it ended in it: Karto's `OccupancyThreshold` (default 0.1).
pub const OCCUPANCY_THRESHOLD: f64 = 0.1;

/// The grid value of a cell reached by `n` rays with log-odds sum `sum`:
/// Karto's rule on its hit and pass counts. The sum of `h` hits and `m`
/// misses is `85 h − 40 m` with `n = h + m`, so `h = (sum + 40 n) / 125`
/// exactly: unknown while `n <= MIN_PASS_THROUGH`, occupied (100) when
/// `h / n > OCCUPANCY_THRESHOLD`, free (0) otherwise. Order-independent:
/// the counts are sums.
// Karto's rule as written, whatever MIN_PASS_THROUGH is set to.
#[allow(clippy::absurd_extreme_comparisons)]
fn cell_value(n: u32, sum: i32) -> u8 {
    if n <= MIN_PASS_THROUGH {
        return UNKNOWN;
    }
    let hits = (sum + i32::from(LOG_ODDS_MISS) * n as i32) / i32::from(LOG_ODDS_HIT + LOG_ODDS_MISS);
    if f64::from(hits) > OCCUPANCY_THRESHOLD * f64::from(n) { 100 } else { 0 }
}

/// Cells with occupancy >= this percent are obstacles in
/// [`map_agreement`] and [`sealed_passages`] (map_server's 0.65).
pub const OCCUPIED_THRESHOLD: u8 = 65;

/// Slack, cells (a millionth of a cell), added to a hit's range so that a
/// hit reported exactly at a cell boundary of the true map lands in the
/// cell beyond that boundary here too, despite rounding in range /
/// resolution.
const HIT_TOLERANCE: f64 = 1e-6;

/// Render poses are quantised to this fraction of a cell.
const POSE_STEPS_PER_CELL: f64 = 10.0;
/// Render headings are quantised to this step, rad.
const HEADING_STEP: f64 = 1e-4;

/// A keyframe pose as the mapper draws its scan: quantised to a tenth of a
/// cell and 1e-4 rad (see the module documentation). Two poses render the
/// same scan identically exactly when their `RenderPose`s are equal.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct RenderPose {
    x: i64,
    y: i64,
    heading: i64,
}

impl RenderPose {
    /// `pose` quantised for a grid of `resolution` metres.
    pub fn new(pose: &Isometry2<f64>, resolution: f64) -> Self {
        let step = resolution / POSE_STEPS_PER_CELL;
        let q = |v: f64, step: f64| (v / step).round() as i64;
        Self { x: q(pose.translation.x, step), y: q(pose.translation.y, step), heading: q(pose.rotation.angle(), HEADING_STEP) }
    }

    /// The quantised pose.
    pub fn pose(&self, resolution: f64) -> Isometry2<f64> {
        let step = resolution / POSE_STEPS_PER_CELL;
        Isometry2::new(nalgebra::Vector2::new(self.x as f64 * step, self.y as f64 * step), self.heading as f64 * HEADING_STEP)
    }
}

/// The robot's occupancy grid, built from scans at estimated keyframe
/// poses: log-odds per cell (see the module documentation) on a fixed grid
/// given at construction, and the grid they give ([`GridMapper::cells`]),
/// kept up to date cell by cell with a list of the cells whose value
/// changed ([`GridMapper::take_changed`]).
#[derive(Clone, Debug)]
pub struct GridMapper {
    /// Geometry of the grid (no cells).
    frame: OccupancyGrid,
    /// Unclamped log-odds sum per cell, hundredths, row-major.
    sum: Vec<i32>,
    /// Rays that ended in or crossed each cell (0: never observed).
    count: Vec<u32>,
    /// The grid value of each cell (100, 0 or [`UNKNOWN`]).
    cells: Vec<u8>,
    /// Cells whose grid value changed since the last
    /// [`GridMapper::take_changed`] (each once, flagged in `in_changed`;
    /// a cell may have changed back).
    changed: Vec<usize>,
    in_changed: Vec<bool>,
    /// Cells observed at least once.
    observed: usize,
}

impl GridMapper {
    /// An empty map with the geometry of `frame` (resolution, origin,
    /// size; its cells are not read).
    pub fn new(frame: &OccupancyGrid) -> Self {
        let n = frame.width * frame.height;
        Self {
            frame: geometry(frame),
            sum: vec![0; n],
            count: vec![0; n],
            cells: vec![UNKNOWN; n],
            changed: Vec::new(),
            in_changed: vec![false; n],
            observed: 0,
        }
    }

    /// Adds one scan taken at `pose` (map frame), drawn at its
    /// [`RenderPose`]: for each ray, the cells it crosses up to its hit
    /// (or, without a hit, up to `scan.max_range`) become more likely free,
    /// the cell containing the hit point more likely occupied. The hit cell
    /// is the cell the ray enters at its measured range; parts of rays
    /// outside the grid are dropped. Cost: one grid traversal per ray.
    pub fn integrate(&mut self, pose: &Isometry2<f64>, scan: &Scan) {
        let at = RenderPose::new(pose, self.frame.resolution);
        self.draw(at, scan, 1);
    }

    /// Takes out a scan [`GridMapper::integrate`]d at `pose` before,
    /// exactly: the map is as if it had never been added.
    pub fn remove(&mut self, pose: &Isometry2<f64>, scan: &Scan) {
        let at = RenderPose::new(pose, self.frame.resolution);
        self.draw(at, scan, -1);
    }

    /// Adds (`sign` 1) or takes out (-1) `scan` drawn at `at`.
    fn draw(&mut self, at: RenderPose, scan: &Scan, sign: i32) {
        let pose = at.pose(self.frame.resolution);
        let frame = &self.frame;
        let start = frame.to_grid(Point2::from(pose.translation.vector));
        let heading = pose.rotation.angle();
        let (sum, count, cells) = (&mut self.sum, &mut self.count, &mut self.cells);
        let (changed, in_changed, observed) = (&mut self.changed, &mut self.in_changed, &mut self.observed);
        let mut update = |idx: usize, delta: i16| {
            let (s, n) = (&mut sum[idx], &mut count[idx]);
            let known = *n > MIN_PASS_THROUGH;
            *s += sign * i32::from(delta);
            if sign > 0 {
                *n += 1;
            } else {
                *n -= 1;
            }
            match (known, *n > MIN_PASS_THROUGH) {
                (false, true) => *observed += 1,
                (true, false) => *observed -= 1,
                _ => {}
            }
            let v = cell_value(*n, *s);
            if cells[idx] != v {
                cells[idx] = v;
                if !in_changed[idx] {
                    in_changed[idx] = true;
                    changed.push(idx);
                }
            }
        };
        for (bearing, range) in scan.bearings.iter().zip(&scan.ranges) {
            let (dy, dx) = (heading + bearing - frame.origin_yaw).sin_cos();
            let (reach, hit) = match range {
                Some(r) => (r / frame.resolution + HIT_TOLERANCE, true),
                None => (scan.max_range / frame.resolution, false),
            };
            if !reach.is_finite() {
                continue;
            }
            // Each cell is marked free when the ray moves past it; the
            // last one, which holds the end point, is decided at the end.
            let mut last = None;
            let end = traverse(frame, start, (dx, dy), reach, |idx, _, side| {
                if !side && let Some(prev) = last.replace(idx) {
                    update(prev, -LOG_ODDS_MISS);
                }
                false
            });
            if let Some(last) = last {
                let hit_here = hit && end == End::Reached;
                update(last, if hit_here { LOG_ODDS_HIT } else { -LOG_ODDS_MISS });
            }
        }
    }

    /// Forgets everything and integrates all `(pose, scan)` pairs, as after
    /// a pose-graph optimization moved the poses. Equal to a fresh mapper
    /// integrating them (in any order).
    pub fn rebuild<'a>(&mut self, keyframes: impl IntoIterator<Item = (&'a Isometry2<f64>, &'a Scan)>) {
        self.clear();
        for (pose, scan) in keyframes {
            self.integrate(pose, scan);
        }
    }

    /// Moves scans integrated before: for each `(old, new, scan)`, where
    /// `scan` was integrated at `old`, it is taken out and added at `new`
    /// if their [`RenderPose`]s differ (and left as it is if not). The map
    /// is then exactly a [`GridMapper::rebuild`] at the new poses. Returns
    /// how many scans were drawn again.
    pub fn rerender<'a>(&mut self, moves: impl IntoIterator<Item = (&'a Isometry2<f64>, &'a Isometry2<f64>, &'a Scan)>) -> usize {
        moves.into_iter().filter(|&(old, new, scan)| self.redraw(old, new, scan)).count()
    }

    /// Takes `scan` out at `old` and adds it at `new` when their
    /// [`RenderPose`]s differ; whether it did.
    fn redraw(&mut self, old: &Isometry2<f64>, new: &Isometry2<f64>, scan: &Scan) -> bool {
        let res = self.frame.resolution;
        let (from, to) = (RenderPose::new(old, res), RenderPose::new(new, res));
        if from != to {
            self.draw(from, scan, -1);
            self.draw(to, scan, 1);
        }
        from != to
    }

    /// Moves scans integrated before, each only when it moved by more than
    /// `tolerance` cells: for each `(drawn, new, scan)`, where `scan` is
    /// drawn at `drawn`, it is taken out and added at `new`, and `drawn`
    /// becomes `new`, when `|Δt| + |Δθ| · scan.max_range` exceeds
    /// `tolerance` times the resolution (no end of a ray moves farther) and
    /// their [`RenderPose`]s differ. The map is then exactly a
    /// [`GridMapper::rebuild`] at the `drawn` poses, each of which puts
    /// every ray's end within `tolerance` cells of where `new` puts it; a
    /// tolerance of 0 is [`GridMapper::rerender`]. Returns how many scans
    /// were drawn again.
    pub fn rerender_within<'a>(
        &mut self,
        moves: impl IntoIterator<Item = (&'a mut Isometry2<f64>, &'a Isometry2<f64>, &'a Scan)>,
        tolerance: f64,
    ) -> usize {
        let bound = tolerance * self.frame.resolution;
        let mut moved = 0;
        for (drawn, new, scan) in moves {
            use std::f64::consts::{PI, TAU};
            let turn = (new.rotation.angle() - drawn.rotation.angle() + PI).rem_euclid(TAU) - PI;
            let shift = (new.translation.vector - drawn.translation.vector).norm() + turn.abs() * scan.max_range;
            if shift <= bound {
                continue;
            }
            moved += usize::from(self.redraw(drawn, new, scan));
            *drawn = *new;
        }
        moved
    }

    /// Forgets everything (every known cell is reported changed).
    pub fn clear(&mut self) {
        for idx in 0..self.cells.len() {
            if self.cells[idx] != UNKNOWN && !self.in_changed[idx] {
                self.in_changed[idx] = true;
                self.changed.push(idx);
            }
        }
        self.sum.fill(0);
        self.count.fill(0);
        self.cells.fill(UNKNOWN);
        self.observed = 0;
    }

    /// As an occupancy grid with the mapper's geometry: 100 where the
    /// log-odds are positive (p > 0.5), 0 where they are not, [`UNKNOWN`]
    /// where no ray ever reached. A copy of [`GridMapper::cells`].
    pub fn grid(&self) -> OccupancyGrid {
        OccupancyGrid { cells: self.cells.clone(), ..geometry(&self.frame) }
    }

    /// The cells of [`GridMapper::grid`], without a copy.
    pub fn cells(&self) -> &[u8] {
        &self.cells
    }

    /// The cells whose value in [`GridMapper::cells`] changed since the
    /// last call (or since the mapper was made), each once, in no
    /// particular order; some may have changed back.
    pub fn take_changed(&mut self) -> Vec<usize> {
        for &c in &self.changed {
            self.in_changed[c] = false;
        }
        std::mem::take(&mut self.changed)
    }

    /// Reports `cells` as changed at the next [`GridMapper::take_changed`]
    /// (for a copy of the grid that was edited by hand, so that it is made
    /// equal to the mapper's again there).
    pub fn mark_changed(&mut self, cells: impl IntoIterator<Item = usize>) {
        for c in cells {
            if !self.in_changed[c] {
                self.in_changed[c] = true;
                self.changed.push(c);
            }
        }
    }

    /// Log-odds of the cell with linear index `idx` (natural units),
    /// clamped to `LOG_ODDS_MIN ..= LOG_ODDS_MAX`, `None` if it was never
    /// observed.
    pub fn log_odds(&self, idx: usize) -> Option<f64> {
        let n = *self.count.get(idx)?;
        (n > 0).then(|| f64::from(self.sum[idx].clamp(i32::from(LOG_ODDS_MIN), i32::from(LOG_ODDS_MAX))) / 100.0)
    }

    /// Explored (observed, free or occupied) area, m².
    pub fn known_area(&self) -> f64 {
        self.observed as f64 * self.frame.resolution * self.frame.resolution
    }

    /// The grid geometry (resolution, origin, size; no cells).
    pub fn frame(&self) -> &OccupancyGrid {
        &self.frame
    }
}

/// What a cell says, for comparing maps.
#[derive(Clone, Copy, PartialEq)]
enum Class {
    Free,
    Occupied,
    Unknown,
}

fn class(c: u8) -> Class {
    match c {
        UNKNOWN => Class::Unknown,
        c if c >= OCCUPIED_THRESHOLD => Class::Occupied,
        _ => Class::Free,
    }
}

/// Map agreement: the fraction of the cells known in both maps that agree.
/// Every known cell of `estimate` (free: occupancy < 65 %, occupied: >=
/// 65 %) is moved by `to_truth` (a rigid transform from the estimate's map
/// frame to the truth's, e.g. from trajectory alignment; identity when both
/// share a frame) from its centre into the truth, and compared with the
/// truth cell there (nearest-cell lookup) if that is inside the truth and
/// known. `NaN` when no cell is known in both. Mostly free cells in a
/// building map, so small distortions show as small drops; one pass over
/// the estimate.
pub fn map_agreement(estimate: &OccupancyGrid, truth: &OccupancyGrid, to_truth: &Isometry2<f64>) -> f64 {
    // Estimate cell (i, j) -> truth grid coordinates is affine:
    // origin + i * step_i + j * step_j, for cell centres.
    let at = |gx: f64, gy: f64| {
        let p = to_truth * estimate.to_world(gx, gy);
        truth.to_grid(p)
    };
    let o = at(0.5, 0.5);
    let ei = at(1.5, 0.5);
    let ej = at(0.5, 1.5);
    let (step_i, step_j) = ((ei.0 - o.0, ei.1 - o.1), (ej.0 - o.0, ej.1 - o.1));
    let (tw, th) = (truth.width as f64, truth.height as f64);
    let (mut compared, mut agree) = (0usize, 0usize);
    for j in 0..estimate.height {
        let row = &estimate.cells[j * estimate.width..(j + 1) * estimate.width];
        let (rx, ry) = (o.0 + j as f64 * step_j.0, o.1 + j as f64 * step_j.1);
        for (i, &c) in row.iter().enumerate() {
            let ce = class(c);
            if ce == Class::Unknown {
                continue;
            }
            let (x, y) = (rx + i as f64 * step_i.0, ry + i as f64 * step_i.1);
            if !(x >= 0.0 && y >= 0.0 && x < tw && y < th) {
                continue;
            }
            let ct = class(truth.cells[y as usize * truth.width + x as usize]);
            if ct == Class::Unknown {
                continue;
            }
            compared += 1;
            agree += usize::from(ce == ct);
        }
    }
    if compared == 0 { f64::NAN } else { agree as f64 / compared as f64 }
}

/// Cost of an orthogonal step in [`sealed_passages`]' A*, per cell.
const STEP: u32 = 100;
/// Cost of a diagonal step (√2, rounded down: the octile heuristic stays
/// exact for these costs, hence admissible).
const DIAGONAL: u32 = 141;
/// Start and goal cells snap to a free cell within this many cells.
const SNAP_CELLS: i64 = 2;

/// Sealed passages: the number of places where the robot drove between two
/// consecutive `trajectory` points (its estimated keyframe positions, in the
/// estimate's map frame) that the final `estimate` does not connect —
/// the walls drift draws across corridors the robot drove through.
///
/// A pair of points is connected when an 8-connected path through free
/// cells (occupancy < 65 %; unknown counts as free, the robot may have
/// driven where it did not look) joins their cells with length at most
/// `3 × |a - b| + 1 m` (between cell centres; diagonal steps only between
/// two free orthogonal neighbours, so no wall is crossed at a pixel
/// corner). A point in an obstacle cell snaps to the nearest free cell
/// within 2 cells; if there is none the pair is sealed. Pairs with a point
/// outside the grid are not judged (not sealed). Consecutive sealed pairs
/// are one sealed place: the result is the number of runs of sealed pairs.
///
/// The A* search (pathfinding's `astar`) is confined to the ellipse of
/// cells whose distance to both ends sums to at most the allowed length, so
/// a sealed pair costs a search over that ellipse and a connected one
/// little more than its path.
///
/// The number of [`sealed_points`], which says where the places are.
pub fn sealed_passages(estimate: &OccupancyGrid, trajectory: &[Point2]) -> usize {
    sealed_points(estimate, trajectory).len()
}

/// Where the sealed passages of [`sealed_passages`] are: one point per run
/// of consecutive sealed pairs, in order along `trajectory` (estimate's map
/// frame, metres), so `sealed_points(..).len() == sealed_passages(..)`.
///
/// The point is the centre of the blocking cell (occupancy ≥ 65 %) nearest
/// to the segment between the run's first sealed pair of points, the one
/// nearest to the segment's midpoint among equally near ones, searched
/// within 1 m of the segment's bounding box (in cells); the segment's
/// midpoint if there is no blocking cell there.
pub fn sealed_points(estimate: &OccupancyGrid, trajectory: &[Point2]) -> Vec<Point2> {
    let mut points = Vec::new();
    let mut in_run = false;
    for pair in trajectory.windows(2) {
        let sealed = pair_sealed(estimate, pair[0], pair[1]);
        if sealed && !in_run {
            points.push(blocking_cell(estimate, pair[0], pair[1]));
        }
        in_run = sealed;
    }
    points
}

/// How far around a sealed pair's segment [`sealed_points`] looks for the
/// blocking cell, m.
const BLOCK_SEARCH: f64 = 1.0;

/// The centre of the blocking cell nearest to the segment `a`–`b` (see
/// [`sealed_points`]), or the segment's midpoint.
fn blocking_cell(grid: &OccupancyGrid, a: Point2, b: Point2) -> Point2 {
    let mid = Point2::from((a.coords + b.coords) / 2.0);
    let ((ax, ay), (bx, by)) = (grid.to_grid(a), grid.to_grid(b));
    let margin = BLOCK_SEARCH / grid.resolution;
    // Cell index bounds, clamped to the grid (NaN clamps to 0).
    let bound = |v: f64, n: usize| v.clamp(0.0, n as f64) as usize;
    let (i0, i1) = (bound((ax.min(bx) - margin).floor(), grid.width), bound((ax.max(bx) + margin).ceil(), grid.width));
    let (j0, j1) = (bound((ay.min(by) - margin).floor(), grid.height), bound((ay.max(by) + margin).ceil(), grid.height));
    let ab = b - a;
    let to_segment = |p: Point2| {
        let t = if ab.norm_squared() > 0.0 { ((p - a).dot(&ab) / ab.norm_squared()).clamp(0.0, 1.0) } else { 0.0 };
        (p - (a + ab * t)).norm()
    };
    let mut best: Option<((f64, f64), Point2)> = None;
    for j in j0..j1 {
        for i in i0..i1 {
            let idx = j * grid.width + i;
            let c = grid.cells.get(idx).copied().unwrap_or(UNKNOWN);
            if c == UNKNOWN || c < OCCUPIED_THRESHOLD {
                continue;
            }
            let p = grid.cell_centre(idx);
            let key = (to_segment(p), (p - mid).norm());
            if best.is_none_or(|(k, _)| key < k) {
                best = Some((key, p));
            }
        }
    }
    best.map_or(mid, |(_, p)| p)
}

/// Whether the pair `a`, `b` is sealed (see [`sealed_passages`]).
fn pair_sealed(grid: &OccupancyGrid, a: Point2, b: Point2) -> bool {
    let (w, h) = (grid.width as i64, grid.height as i64);
    let cell = |p: Point2| {
        let (gx, gy) = grid.to_grid(p);
        let (i, j) = (gx.floor(), gy.floor());
        (i >= 0.0 && j >= 0.0 && i < w as f64 && j < h as f64).then_some((i as i64, j as i64))
    };
    let free = |(i, j): (i64, i64)| {
        i >= 0 && j >= 0 && i < w && j < h && {
            let c = grid.cells[(j * w + i) as usize];
            c == UNKNOWN || c < OCCUPIED_THRESHOLD
        }
    };
    let (Some(ca), Some(cb)) = (cell(a), cell(b)) else { return false };
    let snap = |c: (i64, i64)| -> Option<(i64, i64)> {
        if free(c) {
            return Some(c);
        }
        let mut best: Option<(i64, (i64, i64))> = None;
        for dj in -SNAP_CELLS..=SNAP_CELLS {
            for di in -SNAP_CELLS..=SNAP_CELLS {
                let n = (c.0 + di, c.1 + dj);
                let d2 = di * di + dj * dj;
                if d2 <= SNAP_CELLS * SNAP_CELLS * 2 && free(n) && best.is_none_or(|(bd, _)| d2 < bd) {
                    best = Some((d2, n));
                }
            }
        }
        best.map(|(_, n)| n)
    };
    let (Some(start), Some(goal)) = (snap(ca), snap(cb)) else { return true };
    if start == goal {
        return false;
    }
    let limit_cells = (3.0 * (b - a).norm() + 1.0) / grid.resolution;
    let limit = (limit_cells * f64::from(STEP)).floor() as u32;
    // A path through a cell is at least as long as the straight lines to
    // both ends (in steps of length 1 and 1.41 ≥ 0.997 · Euclidean).
    let dist = |p: (i64, i64), q: (i64, i64)| (((p.0 - q.0).pow(2) + (p.1 - q.1).pow(2)) as f64).sqrt();
    let within = |c: (i64, i64)| 0.997 * (dist(start, c) + dist(c, goal)) <= limit_cells;
    let octile = |p: (i64, i64)| {
        let (dx, dy) = ((p.0 - goal.0).unsigned_abs() as u32, (p.1 - goal.1).unsigned_abs() as u32);
        let (lo, hi) = (dx.min(dy), dx.max(dy));
        DIAGONAL * lo + STEP * (hi - lo)
    };
    if octile(start) > limit {
        return true;
    }
    let result = astar(
        &start,
        |&(i, j)| {
            // Orthogonal neighbours first: a diagonal step needs both of
            // the orthogonal ones it passes between.
            let side = [(1, 0), (-1, 0), (0, 1), (0, -1)].map(|(di, dj)| free((i + di, j + dj)));
            let orthogonal = [(1, 0, 0), (-1, 0, 1), (0, 1, 2), (0, -1, 3)]
                .map(|(di, dj, k)| (side[k] && within((i + di, j + dj))).then_some(((i + di, j + dj), STEP)));
            let diagonal = [(1, 1, 0, 2), (1, -1, 0, 3), (-1, 1, 1, 2), (-1, -1, 1, 3)].map(|(di, dj, a, b)| {
                let n = (i + di, j + dj);
                (side[a] && side[b] && free(n) && within(n)).then_some((n, DIAGONAL))
            });
            orthogonal.into_iter().chain(diagonal).flatten()
        },
        |&c| octile(c),
        |&c| c == goal,
    );
    result.is_none_or(|(_, cost)| cost > limit)
}

#[cfg(test)]
mod tests {
    use super::*;
    use alc_formats::ros_map::read_ros_map;
    use crate::sensor::DepthSensor;
    use nalgebra::Vector2;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use std::f64::consts::PI;

    const WAREHOUSE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../data/maps/warehouse.yaml");
    const DEPOT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../data/maps/depot.yaml");

    use crate::sensor::tests::{grid, set};

    fn pose(x: f64, y: f64, yaw: f64) -> Isometry2<f64> {
        Isometry2::new(Vector2::new(x, y), yaw)
    }

    /// A room of `w × h` cells whose border cells are walls.
    fn room(w: usize, h: usize, resolution: f64) -> OccupancyGrid {
        let mut g = grid(w, h, resolution);
        for j in 0..h {
            for i in 0..w {
                if i == 0 || j == 0 || i == w - 1 || j == h - 1 {
                    set(&mut g, i, j, 100);
                }
            }
        }
        g
    }

    #[test]
    fn a_scan_marks_ray_cells_free_and_the_hit_occupied() {
        // A 0.1 m room 2 m × 1 m; one ray along +x from (0.55, 0.55): it
        // crosses columns 5..=18 of row 5 and hits the wall, column 19.
        let truth = room(20, 10, 0.1);
        let sensor = DepthSensor { rays: 1, ..Default::default() };
        let p = pose(0.55, 0.55, 0.0);
        let scan = sensor.scan(&truth, &p);
        assert!((scan.ranges[0].unwrap() - 1.35).abs() < 1e-9);
        let mut m = GridMapper::new(&truth);
        assert_eq!(m.known_area(), 0.0);
        assert!(m.grid().cells.iter().all(|&c| c == UNKNOWN));
        // One ray makes a cell known (MIN_PASS_THROUGH 0).
        m.integrate(&p, &scan);
        m.integrate(&p, &scan);
        m.integrate(&p, &scan);
        let g = m.grid();
        for i in 0..20 {
            let expected = match i {
                5..=18 => 0,
                19 => 100,
                _ => UNKNOWN,
            };
            assert_eq!(g.cells[5 * 20 + i], expected, "column {i}");
        }
        assert_eq!(g.cells.iter().filter(|&&c| c != UNKNOWN).count(), 15);
        assert!((m.known_area() - 15.0 * 0.01).abs() < 1e-12);
        assert_eq!(m.log_odds(5 * 20 + 19), Some(2.55));
        assert_eq!(m.log_odds(5 * 20 + 7), Some(-1.2));
        assert_eq!(m.log_odds(0), None);
        // A ray without a hit: free up to the range, nothing occupied.
        let short = DepthSensor { rays: 1, range: 0.5, ..Default::default() };
        let scan = short.scan(&truth, &p);
        assert_eq!(scan.ranges[0], None);
        let mut m = GridMapper::new(&truth);
        for _ in 0..3 {
            m.integrate(&p, &scan);
        }
        let g = m.grid();
        // (0.55 .. 1.05): columns 5..=10, the last entered at 1.0.
        let known: Vec<usize> = (0..200).filter(|&c| g.cells[c] != UNKNOWN).collect();
        assert_eq!(known, (5..=10).map(|i| 5 * 20 + i).collect::<Vec<_>>());
        assert!(known.iter().all(|&c| g.cells[c] == 0));
        // Repeated hits saturate at the clamp; misses pull it down.
        let mut m = GridMapper::new(&truth);
        let scan = sensor.scan(&truth, &p);
        for _ in 0..10 {
            m.integrate(&p, &scan);
        }
        assert_eq!(m.log_odds(5 * 20 + 19), Some(3.5));
        assert_eq!(m.log_odds(5 * 20 + 10), Some(-2.0));
    }

    #[test]
    fn scans_at_a_drifted_pose_draw_drifted_walls() {
        // A wall at x = 2.0 m (column 20), seen from 1.45 m; the scan
        // integrated at a pose 0.3 m further along x draws it at 2.3 m.
        let mut truth = room(30, 10, 0.1);
        for j in 1..9 {
            set(&mut truth, 20, j, 100);
        }
        let sensor = DepthSensor { rays: 1, ..Default::default() };
        let scan = sensor.scan(&truth, &pose(0.55, 0.55, 0.0));
        assert!((scan.ranges[0].unwrap() - 1.45).abs() < 1e-9);
        let mut m = GridMapper::new(&truth);
        for _ in 0..3 {
            m.integrate(&pose(0.85, 0.55, 0.0), &scan);
        }
        let g = m.grid();
        assert_eq!(g.cells[5 * 30 + 23], 100);
        assert_eq!(g.cells[5 * 30 + 22], 0);
        assert_eq!(g.cells[5 * 30 + 20], 0);
        assert_eq!(g.cells[5 * 30 + 24], UNKNOWN);
        // And a hit beyond the grid marks nothing occupied.
        let mut m = GridMapper::new(&truth);
        for _ in 0..3 {
            m.integrate(&pose(1.85, 0.55, 0.0), &scan);
        }
        assert!(m.grid().cells.iter().all(|&c| c != 100));
    }

    #[test]
    fn karto_s_rule_a_tenth_of_the_rays_ending_makes_a_cell_occupied() {
        // Known when a ray reached a cell; occupied when more than 0.1 of
        // the rays ended in it (Karto's rule). 20 misses and 2 hits: 2/22 =
        // 0.091, free; a third hit: 3/23 = 0.130, occupied, however often
        // the cell was seen free before (a drifted wall across a corridor).
        let (hit, miss) = (i32::from(LOG_ODDS_HIT), i32::from(LOG_ODDS_MISS));
        assert_eq!(cell_value(0, 0), UNKNOWN);
        assert_eq!(cell_value(1, hit), 100);
        assert_eq!(cell_value(1, -miss), 0);
        assert_eq!(cell_value(3, 3 * hit), 100);
        assert_eq!(cell_value(3, -3 * miss), 0);
        assert_eq!(cell_value(22, 2 * hit - 20 * miss), 0);
        assert_eq!(cell_value(23, 3 * hit - 20 * miss), 100);
        // Exactly a tenth is not more than a tenth: 1 hit of 10.
        assert_eq!(cell_value(10, hit - 9 * miss), 0);
        assert_eq!(cell_value(9, hit - 8 * miss), 100);
        // 100 misses then 11 hits: 11/111 = 0.099, free; 12/112, occupied.
        assert_eq!(cell_value(111, 11 * hit - 100 * miss), 0);
        assert_eq!(cell_value(112, 12 * hit - 100 * miss), 100);
    }

    /// `n` scans on `truth` along a random walk over free cells, with the
    /// poses they were taken at, and the poses perturbed by `noise` metres.
    fn scans(truth: &OccupancyGrid, n: usize, seed: u64) -> Vec<(Isometry2<f64>, Scan)> {
        let sensor = DepthSensor::default();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut out = Vec::new();
        while out.len() < n {
            let idx = rng.random_range(0..truth.cells.len());
            if truth.cells[idx] != 0 {
                continue;
            }
            let c = truth.cell_centre(idx);
            let p = pose(c.x, c.y, rng.random_range(-PI..PI));
            out.push((p, sensor.scan(truth, &p)));
        }
        out
    }

    #[test]
    fn rebuild_equals_incremental_integration() {
        let truth = read_ros_map(std::path::Path::new(DEPOT)).unwrap();
        let kfs = scans(&truth, 300, 1);
        let mut incremental = GridMapper::new(&truth);
        for (p, s) in &kfs {
            incremental.integrate(p, s);
        }
        // A mapper that saw other things first, then rebuilt.
        let mut rebuilt = GridMapper::new(&truth);
        for (p, s) in scans(&truth, 50, 2).iter() {
            rebuilt.integrate(&pose(p.translation.x + 0.3, p.translation.y, 0.2), s);
        }
        rebuilt.rebuild(kfs.iter().map(|(p, s)| (p, s)));
        assert_eq!(rebuilt.grid().cells, incremental.grid().cells);
        assert_eq!(rebuilt.sum, incremental.sum);
        assert_eq!(rebuilt.count, incremental.count);
        assert_eq!(rebuilt.known_area(), incremental.known_area());
        // In another order: the same map (the sums are not clamped).
        let mut reversed = GridMapper::new(&truth);
        for (p, s) in kfs.iter().rev() {
            reversed.integrate(p, s);
        }
        assert_eq!(reversed.sum, incremental.sum);
        assert_eq!(reversed.cells, incremental.cells);
        // Scans at the true poses map the truth: the known cells agree.
        let agreement = map_agreement(&incremental.grid(), &truth, &Isometry2::identity());
        println!("depot, 300 random true-pose scans: agreement {agreement:.4}, known {:.1} m²", incremental.known_area());
        assert!(agreement > 0.97, "{agreement}");
    }

    /// `mapper`'s cells, as kept cell by cell, equal those of its sums.
    fn assert_cells_consistent(m: &GridMapper) {
        for idx in 0..m.cells.len() {
            assert_eq!(m.cells[idx], cell_value(m.count[idx], m.sum[idx]), "cell {idx}");
        }
        assert_eq!(m.observed, m.count.iter().filter(|&&n| n > MIN_PASS_THROUGH).count());
    }

    #[test]
    fn rerender_equals_rebuild_at_the_new_poses() {
        let truth = read_ros_map(std::path::Path::new(DEPOT)).unwrap();
        for seed in 0..3u64 {
            let kfs = scans(&truth, 120, 10 + seed);
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut incremental = GridMapper::new(&truth);
            for (p, s) in &kfs {
                incremental.integrate(p, s);
            }
            let before = incremental.grid().cells;
            // Tracking the changed cells keeps a copy of the grid exact.
            let mut copy = before.clone();
            incremental.take_changed();
            // Move a random half of the poses, some by less than the
            // quantisation step (not drawn again), some by a lot.
            let moved: Vec<Isometry2<f64>> = kfs
                .iter()
                .map(|(p, _)| match rng.random_range(0..4) {
                    0 => *p,
                    1 => pose(p.translation.x + 1e-5, p.translation.y, p.rotation.angle() + 1e-6),
                    2 => pose(p.translation.x + rng.random_range(-0.3..0.3), p.translation.y + rng.random_range(-0.3..0.3), p.rotation.angle()),
                    _ => pose(p.translation.x, p.translation.y, p.rotation.angle() + rng.random_range(-0.1..0.1)),
                })
                .collect();
            let drawn = incremental.rerender(kfs.iter().zip(&moved).map(|((p, s), q)| (p, q, s)));
            assert!(drawn > 0 && drawn < kfs.len(), "{drawn}");
            for c in incremental.take_changed() {
                copy[c] = incremental.cells[c];
            }
            let mut rebuilt = GridMapper::new(&truth);
            rebuilt.rebuild(moved.iter().zip(&kfs).map(|(q, (_, s))| (q, s)));
            assert_eq!(incremental.sum, rebuilt.sum);
            assert_eq!(incremental.count, rebuilt.count);
            assert_eq!(incremental.cells, rebuilt.cells);
            assert_eq!(copy, rebuilt.cells);
            assert_ne!(before, rebuilt.cells);
            assert_eq!(incremental.known_area(), rebuilt.known_area());
            assert_cells_consistent(&incremental);
            // Taking every scan out again leaves nothing.
            incremental.rerender(std::iter::empty());
            for (q, (_, s)) in moved.iter().zip(&kfs) {
                incremental.remove(q, s);
            }
            assert!(incremental.cells.iter().all(|&c| c == UNKNOWN));
            assert!(incremental.sum.iter().all(|&s| s == 0));
            assert_eq!(incremental.known_area(), 0.0);
        }
    }

    #[test]
    fn rerender_within_a_tolerance_equals_rebuild_at_the_drawn_poses() {
        let truth = read_ros_map(std::path::Path::new(DEPOT)).unwrap();
        let res = truth.resolution;
        for seed in 0..3u64 {
            let kfs = scans(&truth, 120, 20 + seed);
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut mapper = GridMapper::new(&truth);
            for (p, s) in &kfs {
                mapper.integrate(p, s);
            }
            let mut drawn: Vec<Isometry2<f64>> = kfs.iter().map(|(p, _)| *p).collect();
            let tolerance = 0.5;
            let mut redrawn_total = 0;
            // Three optimizations in a row, each moving every pose by up to
            // about a cell: small moves pile up until they pass the
            // tolerance.
            for _ in 0..3 {
                let moved: Vec<Isometry2<f64>> = kfs
                    .iter()
                    .map(|(p, _)| {
                        pose(
                            p.translation.x + rng.random_range(-1.0..1.0) * res,
                            p.translation.y + rng.random_range(-1.0..1.0) * res,
                            p.rotation.angle() + rng.random_range(-0.01..0.01),
                        )
                    })
                    .collect();
                let redrawn = mapper.rerender_within(drawn.iter_mut().zip(&moved).zip(&kfs).map(|((d, q), (_, s))| (d, q, s)), tolerance);
                redrawn_total += redrawn;
                assert!(redrawn > 0 && redrawn < kfs.len(), "{redrawn}");
                let mut rebuilt = GridMapper::new(&truth);
                rebuilt.rebuild(drawn.iter().zip(&kfs).map(|(d, (_, s))| (d, s)));
                assert_eq!(mapper.sum, rebuilt.sum);
                assert_eq!(mapper.cells, rebuilt.cells);
                for ((d, q), (_, s)) in drawn.iter().zip(&moved).zip(&kfs) {
                    let turn = (q.rotation.angle() - d.rotation.angle()).abs();
                    let shift = (q.translation.vector - d.translation.vector).norm() + turn * s.max_range;
                    assert!(shift <= tolerance * res + 1e-12 || d == q, "{shift}");
                }
                assert_cells_consistent(&mapper);
            }
            assert!(redrawn_total > 0);
            // A tolerance of 0 is the exact re-render.
            let target: Vec<Isometry2<f64>> = kfs.iter().map(|(p, _)| pose(p.translation.x + 0.2, p.translation.y, p.rotation.angle())).collect();
            mapper.rerender_within(drawn.iter_mut().zip(&target).zip(&kfs).map(|((d, q), (_, s))| (d, q, s)), 0.0);
            let mut rebuilt = GridMapper::new(&truth);
            rebuilt.rebuild(target.iter().zip(&kfs).map(|(q, (_, s))| (q, s)));
            assert_eq!(mapper.cells, rebuilt.cells);
        }
    }

    #[test]
    fn render_poses_quantise_to_a_tenth_of_a_cell() {
        let a = RenderPose::new(&pose(1.234_567, -2.0, 0.123_456), 0.05);
        assert_eq!((a.x, a.y, a.heading), (247, -400, 1235));
        let p = a.pose(0.05);
        assert!((p.translation.x - 1.235).abs() < 1e-12 && (p.rotation.angle() - 0.1235).abs() < 1e-12);
        assert_eq!(RenderPose::new(&p, 0.05), a);
        assert_ne!(RenderPose::new(&pose(1.234_567 + 0.004, -2.0, 0.123_456), 0.05), a);
    }

    #[test]
    fn known_area_of_a_fully_observed_room() {
        // A 2 m × 1 m room (walls included) at 0.05 m, scanned by full turns
        // from a few places: every cell but the 4 corner cells of the wall
        // ring (rays cannot reach them) is observed.
        let truth = room(40, 20, 0.05);
        let sensor = DepthSensor { rays: 720, fov: 2.0 * PI, ..Default::default() };
        let mut m = GridMapper::new(&truth);
        for x in [0.3, 0.7, 1.0, 1.3, 1.7] {
            for y in [0.3, 0.5, 0.7] {
                let p = pose(x, y, 0.1);
                m.integrate(&p, &sensor.scan(&truth, &p));
            }
        }
        let area = m.known_area();
        println!("known area of the 2 m × 1 m room: {area} m²");
        assert!((area - (2.0 - 4.0 * 0.0025)).abs() < 1e-9, "{area}");
        let g = m.grid();
        assert_eq!(map_agreement(&g, &truth, &Isometry2::identity()), 1.0);
        assert_eq!(g.cells.iter().filter(|&&c| c == 100).count(), 2 * 40 + 2 * 18 - 4);
    }

    #[test]
    fn map_agreement_of_truth_and_shifted_truth() {
        let truth = read_ros_map(std::path::Path::new(WAREHOUSE)).unwrap();
        assert_eq!(map_agreement(&truth, &truth, &Isometry2::identity()), 1.0);
        for shift in [0.03, 0.1, 0.3, 1.0] {
            let a = map_agreement(&truth, &truth, &Isometry2::translation(shift, 0.0));
            println!("warehouse against itself shifted {shift} m: agreement {a:.4}");
            assert!(a < 0.995, "{shift}: {a}");
        }
        // A shifted copy of the grid (origin moved), aligned back by the
        // inverse shift, agrees exactly again.
        let mut moved = truth.clone();
        moved.origin_x += 2.0;
        assert!(map_agreement(&moved, &truth, &Isometry2::identity()) < 0.99);
        assert_eq!(map_agreement(&moved, &truth, &Isometry2::translation(-2.0, 0.0)), 1.0);
        // Rotated by 90° about the origin of a rotated copy: aligned back.
        let mut turned = truth.clone();
        turned.origin_yaw = PI / 2.0;
        turned.origin_x = 0.0;
        turned.origin_y = 0.0;
        let back = Isometry2::new(Vector2::new(truth.origin_x, truth.origin_y), -PI / 2.0);
        assert!(map_agreement(&turned, &truth, &back) > 0.9999);
        // Nothing known in common.
        let unknown = OccupancyGrid { cells: vec![UNKNOWN; truth.cells.len()], ..truth.clone() };
        assert!(map_agreement(&unknown, &truth, &Isometry2::identity()).is_nan());
        let t = std::time::Instant::now();
        for _ in 0..10 {
            map_agreement(&truth, &truth, &Isometry2::translation(0.3, 0.1));
        }
        println!("map_agreement on warehouse: {:.2} ms", t.elapsed().as_secs_f64() * 100.0);
    }

    /// A 0.1 m grid, 20 m × 3 m: a corridor between walls at rows 5 and
    /// 25, unknown outside.
    fn corridor() -> OccupancyGrid {
        let mut g = grid(200, 30, 0.1);
        for j in 0..30 {
            for i in 0..200 {
                let v = match j {
                    5 | 25 => 100,
                    6..=24 => 0,
                    _ => UNKNOWN,
                };
                set(&mut g, i, j, v);
            }
        }
        g
    }

    fn along(xs: &[f64]) -> Vec<Point2> {
        xs.iter().map(|&x| Point2::new(x, 1.55)).collect()
    }

    fn wall_across(g: &mut OccupancyGrid, i: usize) {
        for j in 5..=25 {
            set(g, i, j, 100);
        }
    }

    #[test]
    fn sealed_passages_counts_walls_across_the_corridor() {
        let mut g = corridor();
        let trajectory = along(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0]);
        assert_eq!(sealed_passages(&g, &trajectory), 0);
        assert_eq!(sealed_passages(&g, &[]), 0);
        assert_eq!(sealed_passages(&g, &trajectory[..1]), 0);
        // A wall at x = 4.5 m, between the 4th and 5th points.
        wall_across(&mut g, 45);
        assert_eq!(sealed_passages(&g, &trajectory), 1);
        // A second wall, at 7.05 m: two places.
        wall_across(&mut g, 70);
        assert_eq!(sealed_passages(&g, &trajectory), 2);
        // Two walls between the same keyframes... and pairs sealed in a row
        // (the trajectory goes back and forth through one wall): one place
        // per run of sealed pairs.
        let mut g = corridor();
        wall_across(&mut g, 45);
        assert_eq!(sealed_passages(&g, &along(&[4.0, 5.0, 4.0, 5.0, 6.0, 5.0])), 1);
        assert_eq!(sealed_passages(&g, &along(&[4.0, 5.0, 6.0, 5.0, 4.0])), 2);
    }

    #[test]
    fn sealed_points_are_at_the_walls_across_the_corridor() {
        let mut g = corridor();
        let trajectory = along(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0]);
        assert!(sealed_points(&g, &trajectory).is_empty());
        // A wall across at column 45 (x in 4.5 ..= 4.6 m): one point, the
        // wall's cell on the trajectory's row (15, y = 1.55 m).
        wall_across(&mut g, 45);
        let points = sealed_points(&g, &trajectory);
        assert_eq!(points.len(), 1);
        assert!((points[0] - Point2::new(4.55, 1.55)).norm() < 1e-9, "{:?}", points[0]);
        // A second wall at column 70: a second point, there, in order.
        wall_across(&mut g, 70);
        let points = sealed_points(&g, &trajectory);
        assert_eq!(points.len(), sealed_passages(&g, &trajectory));
        assert_eq!(points.len(), 2);
        assert!((points[1] - Point2::new(7.05, 1.55)).norm() < 1e-9, "{:?}", points[1]);
        // Back and forth through one wall: one run, one point, at the wall
        // between the run's first pair.
        let mut g = corridor();
        wall_across(&mut g, 45);
        let points = sealed_points(&g, &along(&[4.0, 5.0, 4.0, 5.0, 6.0]));
        assert_eq!(points.len(), 1);
        assert!((points[0] - Point2::new(4.55, 1.55)).norm() < 1e-9);
        // A wall across the trajectory off the corridor's middle row, on a
        // slant: the point is on the wall, next to the segment.
        let mut g = corridor();
        for j in 6..=24 {
            set(&mut g, 50 + (j - 6) / 4, j, 100);
        }
        let (a, b) = (Point2::new(4.5, 2.05), Point2::new(5.8, 2.05));
        let points = sealed_points(&g, &[a, b]);
        assert_eq!(points.len(), 1);
        let (gx, gy) = g.to_grid(points[0]);
        assert_eq!(g.cells[gy as usize * 200 + gx as usize], 100);
        assert!((points[0].y - 2.05).abs() <= 0.05 + 1e-9, "{:?}", points[0]);
    }

    #[test]
    fn sealed_passages_allows_short_detours_only() {
        // A wall across the corridor with a gap at its top: from 1 m either
        // side of it, just below the wall's middle, the detour is short.
        let mut g = corridor();
        wall_across(&mut g, 100);
        for j in 22..=24 {
            set(&mut g, 100, j, 0);
        }
        // 1 m either side, mid-corridor: about 2.4 m through the gap, of
        // 3 × 2 + 1 = 7 m allowed.
        assert_eq!(sealed_passages(&g, &along(&[9.0, 11.0])), 0);
        // 0.3 m either side: about 1.5 m, of 2.8 m allowed.
        assert_eq!(sealed_passages(&g, &along(&[9.7, 10.3])), 0);
        // On the bottom row of the corridor, 0.2 m apart: up 1.6 m to the
        // gap and down again, more than the 1.6 m allowed: sealed.
        let bottom = |x: f64| Point2::new(x, 0.65);
        assert_eq!(sealed_passages(&g, &[bottom(9.95), bottom(10.15)]), 1);
        // Without the gap nothing connects even 1 m either side.
        wall_across(&mut g, 100);
        assert_eq!(sealed_passages(&g, &along(&[9.0, 11.0])), 1);
    }

    #[test]
    fn sealed_passages_snaps_points_in_walls() {
        // The corridor with solid walls below it (rows 0..=5).
        let mut g = corridor();
        for j in 0..5 {
            for i in 0..200 {
                set(&mut g, i, j, 100);
            }
        }
        // A trajectory point in the wall's top row (row 5) snaps to row 6,
        // the nearest free cell; one 0.4 m deep (row 1) has no free cell
        // within 2 cells: sealed.
        assert_eq!(sealed_passages(&g, &[Point2::new(1.0, 0.55), Point2::new(3.0, 1.5)]), 0);
        assert_eq!(sealed_passages(&g, &[Point2::new(1.0, 0.15), Point2::new(3.0, 1.5)]), 1);
        // Points outside the grid are not judged.
        assert_eq!(sealed_passages(&g, &[Point2::new(-1.0, 1.5), Point2::new(3.0, 1.5)]), 0);
        // Unknown cells count as free: an unknown corridor is open.
        let open = OccupancyGrid { cells: vec![UNKNOWN; 200 * 30], ..corridor() };
        assert_eq!(sealed_passages(&open, &along(&[1.0, 5.0, 9.0])), 0);
    }

    #[test]
    fn diagonal_walls_are_not_crossed_at_pixel_corners() {
        // A one-cell staircase wall from the bottom to the top of a 0.1 m
        // box, 8-connected: an 8-connected search could slip through its
        // pixel corners, this one cannot.
        let mut g = grid(40, 40, 0.1);
        for k in 0..40 {
            set(&mut g, k, k, 100);
        }
        assert_eq!(sealed_passages(&g, &[Point2::new(3.05, 0.95), Point2::new(0.95, 3.05)]), 1);
        // With one pixel removed there is a real (orthogonal) gap: open.
        set(&mut g, 20, 20, 0);
        assert_eq!(sealed_passages(&g, &[Point2::new(2.55, 1.55), Point2::new(1.55, 2.55)]), 0);
    }

    #[test]
    fn mapping_timings() {
        let truth = read_ros_map(std::path::Path::new(WAREHOUSE)).unwrap();
        let kfs = scans(&truth, 1000, 5);
        let mut m = GridMapper::new(&truth);
        let t = std::time::Instant::now();
        for (p, s) in &kfs {
            m.integrate(p, s);
        }
        let integrate_us = t.elapsed().as_secs_f64() * 1e6 / kfs.len() as f64;
        let t = std::time::Instant::now();
        m.rebuild(kfs.iter().map(|(p, s)| (p, s)));
        let rebuild_ms = t.elapsed().as_secs_f64() * 1e3;
        let t = std::time::Instant::now();
        let g = m.grid();
        let grid_ms = t.elapsed().as_secs_f64() * 1e3;
        // A trajectory of 1000 short hops (0.3 m) through the free space of
        // the map, with some walls drawn across by a drifted rebuild.
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let start = loop {
            let idx = rng.random_range(0..truth.cells.len());
            if truth.cells[idx] == 0 {
                break truth.cell_centre(idx);
            }
        };
        let mut trajectory = vec![start];
        for _ in 0..1_000_000 {
            if trajectory.len() == 1000 {
                break;
            }
            let last = *trajectory.last().unwrap();
            let a: f64 = rng.random_range(-PI..PI);
            let next = Point2::new(last.x + 0.3 * a.cos(), last.y + 0.3 * a.sin());
            let (gx, gy) = truth.to_grid(next);
            if gx >= 0.0 && gy >= 0.0 && (gx as usize) < truth.width && (gy as usize) < truth.height {
                let c = truth.cells[gy as usize * truth.width + gx as usize];
                if c == 0 && crate::sensor::line_of_sight(&truth, last, next, |c| c == UNKNOWN || c >= 65) {
                    trajectory.push(next);
                }
            }
        }
        // Drift as a random walk over the keyframes (which are spread over
        // the whole map): walls everywhere, many passages sealed.
        let (mut dx, mut dy, mut da) = (0.0, 0.0, 0.0);
        let drifted: Vec<(Isometry2<f64>, Scan)> = kfs
            .iter()
            .map(|(p, s)| {
                dx += rng.random_range(-0.03..0.03);
                dy += rng.random_range(-0.03..0.03);
                da += rng.random_range(-0.003..0.003);
                (pose(p.translation.x + dx, p.translation.y + dy, p.rotation.angle() + da), s.clone())
            })
            .collect();
        let mut d = GridMapper::new(&truth);
        d.rebuild(drifted.iter().map(|(p, s)| (p, s)));
        let dg = d.grid();
        let t = std::time::Instant::now();
        let sealed_truth = sealed_passages(&truth, &trajectory);
        let sealed_truth_ms = t.elapsed().as_secs_f64() * 1e3;
        let t = std::time::Instant::now();
        let sealed_drifted = sealed_passages(&dg, &trajectory);
        let sealed_drifted_ms = t.elapsed().as_secs_f64() * 1e3;
        // Worst case: the truth moved by 0.45 m under the trajectory, so
        // the walls cut across it in many places.
        let mut moved = truth.clone();
        moved.origin_x += 0.45;
        moved.origin_y -= 0.2;
        let t = std::time::Instant::now();
        let sealed_moved = sealed_passages(&moved, &trajectory);
        let sealed_moved_ms = t.elapsed().as_secs_f64() * 1e3;
        let sealed_pairs = trajectory.windows(2).filter(|p| pair_sealed(&moved, p[0], p[1])).count();
        let t = std::time::Instant::now();
        let agreement = map_agreement(&dg, &truth, &Isometry2::identity());
        let agreement_ms = t.elapsed().as_secs_f64() * 1e3;
        println!(
            "warehouse {}x{}: integrate {integrate_us:.1} µs/scan, rebuild of 1000 scans {rebuild_ms:.1} ms, grid() {grid_ms:.2} ms, \
             known {:.0} m²; sealed_passages over 1000 points: truth {sealed_truth} in {sealed_truth_ms:.1} ms, \
             drifted map {sealed_drifted} in {sealed_drifted_ms:.1} ms, moved truth {sealed_moved} ({sealed_pairs} pairs) \
             in {sealed_moved_ms:.1} ms; \
             drifted agreement {agreement:.4} ({agreement_ms:.1} ms)",
            truth.width, truth.height, m.known_area()
        );
        assert_eq!(sealed_truth, 0);
        assert_eq!(g.cells.len(), truth.cells.len());

        // The worst case: every pair sealed, 0.5 m and 1 m apart across a
        // wall in a 500 × 600 open map at 0.05 m (each search fills its
        // ellipse).
        let mut open = grid(500, 600, 0.05);
        for i in 0..500 {
            set(&mut open, i, 300, 100);
        }
        for hop in [0.5, 1.0] {
            let zigzag: Vec<Point2> =
                (0..1000).map(|k| Point2::new(2.0 + 0.02 * k as f64, 15.025 + if k % 2 == 0 { -hop / 2.0 } else { hop / 2.0 })).collect();
            let t = std::time::Instant::now();
            let sealed = sealed_passages(&open, &zigzag);
            println!("sealed_passages, 999 sealed pairs {hop} m apart on a 500 × 600 map: {:.0} ms", t.elapsed().as_secs_f64() * 1e3);
            assert_eq!(sealed, 1);
        }
    }
}
