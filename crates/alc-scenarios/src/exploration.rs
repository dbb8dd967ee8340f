//! A deterministic exploration run through any occupancy grid: the pose
//! graph, lighthouses and seen map a SLAM system would hand the planner
//! while a frontier explorer covers the map's free space.
//!
//! [`Exploration::generate`] simulates the run from a `u64` seed:
//!
//! 1. The map is reduced to a coarser *planning grid* (cells of about
//!    [`ExplorationConfig::planning_resolution`]): a planning cell is free
//!    when every map cell in it is traversable for the service's default
//!    robot ([`Traversability::default`]: radius 0.2 m), and opaque to the
//!    sensor when any map cell in it is occupied or unknown. The robot starts
//!    at a seeded free cell of the largest 4-connected free region; that
//!    region is what it can reach.
//! 2. A range sensor ([`ExplorationConfig::sensor_range`], line of sight
//!    through opaque cells) marks cells as seen at every keyframe and at the
//!    end of every leg. The robot repeatedly drives the shortest 8-connected
//!    grid path (Dijkstra, no corner cutting, pulled taut by line-of-sight
//!    shortcuts) to the nearest *frontier*, a reachable seen cell next to a
//!    reachable unseen one, and plans again as soon as that goal stops being
//!    a frontier. When no frontier is left every reachable cell has been
//!    seen; if more keyframes are wanted the robot keeps going to seeded
//!    random far goals (A*), a second sweep.
//! 3. Along the route it records a keyframe every
//!    [`ExplorationConfig::keyframe_spacing`] metres, heading along the
//!    direction of travel, with a view score from how much structure the
//!    sensor sees in the camera's field of view, chained by odometry edges;
//!    a lighthouse (an in-place 360° rotation recording a few keyframes)
//!    every [`ExplorationConfig::lighthouse_spacing`] metres at a
//!    feature-rich spot; and a loop closure edge when it comes back within
//!    [`ExplorationConfig::revisit_radius`] of a keyframe recorded much
//!    earlier along the route, at most one per
//!    [`ExplorationConfig::loop_closure_interval`] metres.
//!
//! The run stops when [`ExplorationConfig::target_keyframes`] keyframes
//! exist. [`Exploration::request_at`] replays it: the request as it was when
//! the robot had recorded its first `k` keyframes.
//!
//! Three streams of one seeded ChaCha8 generator keep the parts apart: the
//! route (start cell, far goals), the sensor (view score jitter, loop
//! closure detection) and the measurement noise, so turning the noise off
//! changes nothing but the measurements.

use alc_core::grid::{self, OccupancyGrid, TraversableGrid, Traversability, Traversal, UNKNOWN};
use alc_wire as proto;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::cmp::Reverse;
use std::collections::BinaryHeap;
use std::f64::consts::{FRAC_PI_2, PI, TAU};
use std::ops::ControlFlow;

/// How the exploration is simulated. Every field has a default
/// ([`ExplorationConfig::default`]); lengths are metres, angles radians.
#[derive(Clone, Debug, PartialEq)]
pub struct ExplorationConfig {
    /// The run stops as soon as this many keyframes exist (lighthouse
    /// keyframes included). >= 1, default 2000.
    pub target_keyframes: usize,
    /// Travel between consecutive keyframes along the route, metres. > 0,
    /// default 0.3.
    pub keyframe_spacing: f64,
    /// Range of the sensor that marks cells as seen and whose returns give
    /// the view score, metres. > 0, default 4.
    pub sensor_range: f64,
    /// Horizontal field of view of the camera whose view the view score
    /// rates, radians. In (0, 2π], default π/2 (90°).
    pub field_of_view: f64,
    /// Amplitude of the uniform seeded jitter added to each view score
    /// (before clamping to [0, 1]). In [0, 1], default 0.1.
    pub view_score_jitter: f64,
    /// Edge length of a planning-grid cell, metres; rounded to a whole number
    /// of map cells, at least one. > 0, default 0.1.
    pub planning_resolution: f64,
    /// Travel between lighthouses, metres: a lighthouse is made at the first
    /// keyframe this far past the previous one (or the start) whose view
    /// score reaches `lighthouse_min_view_score`, and at the latest after
    /// twice this distance. > 0 (infinity: no lighthouses), default 8.
    pub lighthouse_spacing: f64,
    /// View score at which a spot is feature-rich enough for a lighthouse.
    /// In [0, 1], default 0.5.
    pub lighthouse_min_view_score: f64,
    /// Keyframes recorded during a lighthouse rotation, at headings
    /// `yaw + 360°·i/n` for `i = 1..=n` (the last faces the way the robot
    /// goes on). >= 1, default 6.
    pub lighthouse_keyframes: usize,
    /// A loop closure joins a new keyframe to an earlier one within this
    /// distance, metres. >= 0, default 1.
    pub revisit_radius: f64,
    /// ... and at least this much earlier along the route, metres (so a
    /// robot merely driving on does not close loops with itself). >= 0,
    /// default 10.
    pub min_loop_separation: f64,
    /// ... and with headings differing by at most this much, radians (the
    /// camera must see the same side of the place). In [0, π], default π/2.
    pub max_loop_yaw_difference: f64,
    /// Travel between loop closures at least, metres. A loop closure is
    /// detected with probability the mean view score of its two keyframes.
    /// >= 0, default 2.
    pub loop_closure_interval: f64,
    /// Whether edge measurements carry seeded Gaussian noise with the sigmas
    /// below (otherwise they are the exact relative poses). Default true.
    pub measurement_noise: bool,
    /// Odometry sigma per translation axis, metres. The information is
    /// diagonal, `1/σ²`. > 0, default 0.02.
    pub odometry_sigma_translation: f64,
    /// Odometry sigma of the heading, radians. > 0, default 0.01.
    pub odometry_sigma_rotation: f64,
    /// Loop closure sigma per translation axis, metres. > 0, default 0.05.
    pub loop_closure_sigma_translation: f64,
    /// Loop closure sigma of the heading, radians. > 0, default 0.02.
    pub loop_closure_sigma_rotation: f64,
}

impl Default for ExplorationConfig {
    fn default() -> Self {
        Self {
            target_keyframes: 2000,
            keyframe_spacing: 0.3,
            sensor_range: 4.0,
            field_of_view: FRAC_PI_2,
            view_score_jitter: 0.1,
            planning_resolution: 0.1,
            lighthouse_spacing: 8.0,
            lighthouse_min_view_score: 0.5,
            lighthouse_keyframes: 6,
            revisit_radius: 1.0,
            min_loop_separation: 10.0,
            max_loop_yaw_difference: FRAC_PI_2,
            loop_closure_interval: 2.0,
            measurement_noise: true,
            odometry_sigma_translation: 0.02,
            odometry_sigma_rotation: 0.01,
            loop_closure_sigma_translation: 0.05,
            loop_closure_sigma_rotation: 0.02,
        }
    }
}

/// Why no exploration could be generated.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum ExplorationError {
    /// A configuration field is out of its documented range.
    #[error("config.{field}: {problem}")]
    InvalidConfig {
        /// The field's name.
        field: &'static str,
        /// What is wrong with it.
        problem: String,
    },
    /// The grid itself is malformed.
    #[error("map: {0}")]
    InvalidMap(String),
    /// No planning cell is traversable for the robot.
    #[error("map has no free space the robot (radius 0.2 m) fits in")]
    NoFreeSpace,
    /// The largest free region leaves the robot no room to travel.
    #[error("the largest free region is {cells} planning cell(s) of {cell_size} m: too small to travel in")]
    TooSmall {
        /// Planning cells in the largest free region.
        cells: usize,
        /// Edge length of a planning cell, metres.
        cell_size: f64,
    },
}

/// A generated exploration run: every keyframe, edge and lighthouse, in the
/// order they were recorded, so that any prefix of the run is the graph as
/// it was at that time.
#[derive(Clone, Debug)]
pub struct Exploration {
    keyframes: Vec<proto::Keyframe>,
    /// Route distance of each keyframe from the start, metres.
    route: Vec<f64>,
    /// Edges in creation order; every edge is created with its later
    /// keyframe, so those among the first `k` keyframes are a prefix.
    edges: Vec<proto::Edge>,
    /// `edges[..edge_end[i]]` are the edges among keyframes `0..=i`.
    edge_end: Vec<usize>,
    /// Lighthouses in creation order (by their last keyframe).
    lighthouses: Vec<proto::Lighthouse>,
    loop_closures: usize,
    covered_at: Option<usize>,
    seen_fraction: f64,
    /// For each planning cell, the index of the keyframe at (or just before)
    /// whose scan it was first seen; `u32::MAX` when never seen.
    first_seen: Vec<u32>,
    plan_width: usize,
    factor: usize,
    map_size: (usize, usize),
}

impl Exploration {
    /// Simulates the exploration of `grid` (see the module docs). The same
    /// grid, config and seed always give the same run.
    pub fn generate(grid: &OccupancyGrid, config: &ExplorationConfig, seed: u64) -> Result<Self, ExplorationError> {
        validate(config)?;
        validate_map(grid)?;
        let plan = PlanGrid::new(grid, config.planning_resolution);
        let (component, reachable) = largest_component(&plan).ok_or(ExplorationError::NoFreeSpace)?;
        if component.len() < 2 {
            return Err(ExplorationError::TooSmall { cells: component.len(), cell_size: plan.cell });
        }
        let mut route_rng = ChaCha8Rng::seed_from_u64(seed);
        let mut sensor_rng = ChaCha8Rng::seed_from_u64(seed);
        sensor_rng.set_stream(1);
        let mut noise_rng = ChaCha8Rng::seed_from_u64(seed);
        noise_rng.set_stream(2);
        let start = component[route_rng.random_range(0..component.len())];
        let rngs = [route_rng, sensor_rng, noise_rng];
        let mut ex = Explorer::new(grid, &plan, config, component, reachable, rngs, start);
        ex.run()?;
        Ok(ex.finish())
    }

    /// Keyframes recorded, ids `0..keyframe_count()` in recording order.
    pub fn keyframe_count(&self) -> usize {
        self.keyframes.len()
    }

    /// Every keyframe, in recording order; keyframe `i` has id `i`.
    pub fn keyframes(&self) -> &[proto::Keyframe] {
        &self.keyframes
    }

    /// Every edge, in creation order (an edge is created with its later
    /// keyframe).
    pub fn edges(&self) -> &[proto::Edge] {
        &self.edges
    }

    /// Every lighthouse, in creation order.
    pub fn lighthouses(&self) -> &[proto::Lighthouse] {
        &self.lighthouses
    }

    /// Route distance from the start to keyframe `i`, metres. Keyframes of a
    /// lighthouse rotation share the distance of the keyframe before them.
    pub fn route_distance(&self, i: usize) -> f64 {
        self.route[i]
    }

    /// Length of the whole route, metres.
    pub fn route_length(&self) -> f64 {
        self.route.last().copied().unwrap_or(0.0)
    }

    /// Number of loop closure edges.
    pub fn loop_closure_count(&self) -> usize {
        self.loop_closures
    }

    /// How many keyframes existed when every reachable planning cell had
    /// been seen (the end of the covering route); `None` when the run
    /// stopped before that.
    pub fn coverage_keyframes(&self) -> Option<usize> {
        self.covered_at
    }

    /// Fraction of the reachable planning cells seen by the end of the run,
    /// in [0, 1].
    pub fn seen_fraction(&self) -> f64 {
        self.seen_fraction
    }

    /// The pose graph after the first `keyframes` keyframes: those
    /// keyframes, the edges among them, the robot at keyframe
    /// `keyframes - 1`.
    ///
    /// # Panics
    /// If `keyframes` is 0 or more than [`Exploration::keyframe_count`].
    pub fn graph_at(&self, keyframes: usize) -> proto::PoseGraph {
        self.check_prefix(keyframes);
        proto::PoseGraph {
            keyframes: self.keyframes[..keyframes].to_vec(),
            edges: self.edges[..self.edge_end[keyframes - 1]].to_vec(),
            robot_keyframe_id: Some(keyframes as u64 - 1),
        }
    }

    /// The lighthouses completed within the first `keyframes` keyframes.
    pub fn lighthouses_at(&self, keyframes: usize) -> Vec<proto::Lighthouse> {
        // Lighthouses are in creation order, so by ascending last keyframe.
        let n = self
            .lighthouses
            .partition_point(|l| l.keyframe_ids.last().is_some_and(|&id| (id as usize) < keyframes));
        self.lighthouses[..n].to_vec()
    }

    /// The ComputeTarget request after the first `keyframes` keyframes
    /// ([`Exploration::graph_at`], [`Exploration::lighthouses_at`]) with
    /// `map` (taken by value so a caller done with it gives it up instead of
    /// copying it; e.g. `alc_formats::grid_to_proto(&grid)` or
    /// [`Exploration::seen_map_at`]). Traversability and parameters are left
    /// at their defaults.
    ///
    /// # Panics
    /// If `keyframes` is 0 or more than [`Exploration::keyframe_count`].
    pub fn request_at(&self, map: proto::OccupancyGrid, keyframes: usize) -> proto::ComputeTargetRequest {
        proto::ComputeTargetRequest {
            graph: Some(self.graph_at(keyframes)),
            map: Some(map),
            traversability: None,
            lighthouses: self.lighthouses_at(keyframes),
            parameters: None,
            ..Default::default()
        }
    }

    /// The ComputeTarget request of the whole run, robot at the last
    /// keyframe.
    pub fn request(&self, map: proto::OccupancyGrid) -> proto::ComputeTargetRequest {
        self.request_at(map, self.keyframe_count())
    }

    /// `grid` as the robot knew it after the first `keyframes` keyframes:
    /// cells of planning cells not yet seen by then are unknown (-1). `grid`
    /// must be the grid the run was generated on. Once the covering route is
    /// complete the sensor casts only the camera's field of view, so after
    /// that the map grows only where the camera looked.
    ///
    /// With this map in [`Exploration::request_at`] the robot stands in
    /// known free space and the planner's paths stay in space it has seen.
    ///
    /// # Panics
    /// If `grid` has another size than the generating grid.
    pub fn seen_map_at(&self, grid: &OccupancyGrid, keyframes: usize) -> proto::OccupancyGrid {
        assert_eq!((grid.width, grid.height), self.map_size, "seen_map_at needs the grid the run was generated on");
        let limit = u32::try_from(keyframes).unwrap_or(u32::MAX);
        let f = self.factor;
        let mut data = grid.cells.clone();
        for (j, row) in data.chunks_mut(grid.width).enumerate() {
            let seen_row = &self.first_seen[(j / f) * self.plan_width..];
            for (i, c) in row.iter_mut().enumerate() {
                if seen_row[i / f] >= limit {
                    *c = UNKNOWN;
                }
            }
        }
        proto::OccupancyGrid {
            resolution: grid.resolution,
            origin: Some(proto::Pose2D { x: grid.origin_x, y: grid.origin_y, yaw: grid.origin_yaw }),
            width: grid.width as u32,
            height: grid.height as u32,
            data,
        }
    }

    fn check_prefix(&self, keyframes: usize) {
        assert!(
            (1..=self.keyframes.len()).contains(&keyframes),
            "keyframes must be in 1..={}, got {keyframes}",
            self.keyframes.len()
        );
    }
}

fn invalid(field: &'static str, problem: impl Into<String>) -> ExplorationError {
    ExplorationError::InvalidConfig { field, problem: problem.into() }
}

fn check(field: &'static str, v: f64, expect: &str, ok: impl Fn(f64) -> bool) -> Result<(), ExplorationError> {
    if v.is_nan() || !ok(v) {
        return Err(invalid(field, format!("must be {expect}, got {v}")));
    }
    Ok(())
}

fn validate(c: &ExplorationConfig) -> Result<(), ExplorationError> {
    let positive = |v: f64| v.is_finite() && v > 0.0;
    let non_negative = |v: f64| v.is_finite() && v >= 0.0;
    let unit = |v: f64| (0.0..=1.0).contains(&v);
    // Keyframe indices are kept as u32 in the seen mask.
    if c.target_keyframes == 0 || c.target_keyframes >= u32::MAX as usize {
        return Err(invalid("target_keyframes", format!("must be in 1..{}, got {}", u32::MAX, c.target_keyframes)));
    }
    if c.lighthouse_keyframes == 0 {
        return Err(invalid("lighthouse_keyframes", "must be >= 1, got 0"));
    }
    check("keyframe_spacing", c.keyframe_spacing, "finite and > 0", positive)?;
    check("sensor_range", c.sensor_range, "finite and > 0", positive)?;
    check("field_of_view", c.field_of_view, "in (0, 2π]", |v| v > 0.0 && v <= TAU)?;
    check("view_score_jitter", c.view_score_jitter, "in [0, 1]", unit)?;
    check("planning_resolution", c.planning_resolution, "finite and > 0", positive)?;
    check("lighthouse_spacing", c.lighthouse_spacing, "> 0", |v| v > 0.0)?;
    check("lighthouse_min_view_score", c.lighthouse_min_view_score, "in [0, 1]", unit)?;
    check("revisit_radius", c.revisit_radius, "finite and >= 0", non_negative)?;
    check("min_loop_separation", c.min_loop_separation, "finite and >= 0", non_negative)?;
    check("max_loop_yaw_difference", c.max_loop_yaw_difference, "in [0, π]", |v| (0.0..=PI).contains(&v))?;
    check("loop_closure_interval", c.loop_closure_interval, "finite and >= 0", non_negative)?;
    check("odometry_sigma_translation", c.odometry_sigma_translation, "finite and > 0", positive)?;
    check("odometry_sigma_rotation", c.odometry_sigma_rotation, "finite and > 0", positive)?;
    check("loop_closure_sigma_translation", c.loop_closure_sigma_translation, "finite and > 0", positive)?;
    check("loop_closure_sigma_rotation", c.loop_closure_sigma_rotation, "finite and > 0", positive)?;
    Ok(())
}

fn validate_map(g: &OccupancyGrid) -> Result<(), ExplorationError> {
    if !(g.resolution.is_finite() && g.resolution > 0.0) {
        return Err(ExplorationError::InvalidMap(format!("resolution must be finite and > 0, got {}", g.resolution)));
    }
    if ![g.origin_x, g.origin_y, g.origin_yaw].iter().all(|v| v.is_finite()) {
        return Err(ExplorationError::InvalidMap("origin must be finite".into()));
    }
    if g.width == 0 || g.height == 0 {
        return Err(ExplorationError::InvalidMap(format!("size must be > 0, got {} x {}", g.width, g.height)));
    }
    if g.width.checked_mul(g.height) != Some(g.cells.len()) {
        return Err(ExplorationError::InvalidMap(format!(
            "{} cells for a {} x {} grid",
            g.cells.len(),
            g.width,
            g.height
        )));
    }
    Ok(())
}

/// Wraps an angle to (-π, π].
fn wrap(a: f64) -> f64 {
    let r = a.rem_euclid(TAU);
    if r > PI { r - TAU } else { r }
}

/// The coarse grid the explorer plans and senses on. Coordinates are
/// continuous planning-cell units: cell `(i, j)` spans `[i, i+1) × [j, j+1)`
/// and covers map cells `[i·f, (i+1)·f) × [j·f, (j+1)·f)`.
struct PlanGrid {
    width: usize,
    height: usize,
    /// Map cells per planning cell edge.
    factor: usize,
    /// Planning cell edge, metres.
    cell: f64,
    /// Every map cell inside is traversable (so every point inside is).
    free: Vec<bool>,
    /// Some map cell inside is occupied or unknown: it stops sensor rays.
    opaque: Vec<bool>,
}

impl PlanGrid {
    fn new(grid: &OccupancyGrid, planning_resolution: f64) -> Self {
        let traversability = Traversability::default();
        let traversable = TraversableGrid::new(grid, &traversability);
        let factor = ((planning_resolution / grid.resolution).round().max(1.0) as usize).min(grid.width.max(grid.height));
        let width = grid.width.div_ceil(factor);
        let height = grid.height.div_ceil(factor);
        let mut free = vec![true; width * height];
        let mut opaque = vec![false; width * height];
        for j in 0..grid.height {
            let row = (j / factor) * width;
            for i in 0..grid.width {
                let idx = j * grid.width + i;
                let c = row + i / factor;
                if traversable.is_blocked(idx) {
                    free[c] = false;
                }
                let v = grid.cells[idx];
                if v == UNKNOWN || v >= traversability.occupied_threshold {
                    opaque[c] = true;
                }
            }
        }
        // Planning cells hanging over the map's far edges are partly off the
        // map, so not entirely traversable.
        if !grid.width.is_multiple_of(factor) {
            (0..height).for_each(|j| free[j * width + width - 1] = false);
        }
        if !grid.height.is_multiple_of(factor) {
            (0..width).for_each(|i| free[(height - 1) * width + i] = false);
        }
        Self { width, height, factor, cell: factor as f64 * grid.resolution, free, opaque }
    }

    #[inline]
    fn index(&self, i: i64, j: i64) -> Option<usize> {
        (i >= 0 && j >= 0 && (i as usize) < self.width && (j as usize) < self.height)
            .then(|| j as usize * self.width + i as usize)
    }

    fn cell_of(&self, p: (f64, f64)) -> usize {
        let i = (p.0.floor() as i64).clamp(0, self.width as i64 - 1);
        let j = (p.1.floor() as i64).clamp(0, self.height as i64 - 1);
        j as usize * self.width + i as usize
    }

    fn centre(&self, c: usize) -> (f64, f64) {
        ((c % self.width) as f64 + 0.5, (c / self.width) as f64 + 0.5)
    }
}

/// The largest 4-connected region of free planning cells (ties: the one
/// holding the lowest cell index), as its cells in ascending order and a
/// membership mask. 4-connectivity is what 8-connected moves without corner
/// cutting can reach.
fn largest_component(plan: &PlanGrid) -> Option<(Vec<usize>, Vec<bool>)> {
    let n = plan.width * plan.height;
    let mut label = vec![u32::MAX; n];
    let mut best: Option<(usize, u32)> = None;
    let mut queue = Vec::new();
    let mut next = 0u32;
    for s in 0..n {
        if !plan.free[s] || label[s] != u32::MAX {
            continue;
        }
        label[s] = next;
        queue.clear();
        queue.push(s);
        let mut head = 0;
        while head < queue.len() {
            let c = queue[head];
            head += 1;
            let (i, j) = ((c % plan.width) as i64, (c / plan.width) as i64);
            for (di, dj) in [(1, 0), (-1, 0), (0, 1), (0, -1)] {
                if let Some(m) = plan.index(i + di, j + dj)
                    && plan.free[m] && label[m] == u32::MAX
                {
                    label[m] = next;
                    queue.push(m);
                }
            }
        }
        if best.is_none_or(|(size, _)| queue.len() > size) {
            best = Some((queue.len(), next));
        }
        next += 1;
    }
    let (_, id) = best?;
    let mask: Vec<bool> = label.iter().map(|&l| l == id).collect();
    let cells = (0..n).filter(|&c| mask[c]).collect();
    Some((cells, mask))
}

/// Step costs of the grid searches: octile, in thousandths of a cell, so
/// that ties (and thus paths) are exact and reproducible.
const ORTHOGONAL: u64 = 1000;
const DIAGONAL: u64 = 1414;

const NEIGHBOURS: [(i64, i64); 8] = [(1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1)];

/// Reusable buffers of the grid searches; stamps spare clearing the whole
/// grid before each search.
struct Search {
    cost: Vec<u64>,
    parent: Vec<u32>,
    /// `stamp[c] == current`: `cost[c]` and `parent[c]` belong to this search.
    stamp: Vec<u32>,
    closed: Vec<u32>,
    current: u32,
    heap: BinaryHeap<Reverse<(u64, u32)>>,
}

impl Search {
    fn new(n: usize) -> Self {
        Self { cost: vec![0; n], parent: vec![0; n], stamp: vec![0; n], closed: vec![0; n], current: 0, heap: BinaryHeap::new() }
    }

    /// Shortest 8-connected path (no corner cutting) through `ok` cells from
    /// `start` to the first cell popped that satisfies `is_goal`: Dijkstra,
    /// or A* with the octile heuristic towards `towards` when given (then
    /// `is_goal` must accept only that cell). Returns the cells from `start`
    /// to the goal.
    fn run(
        &mut self,
        plan: &PlanGrid,
        ok: &[bool],
        start: usize,
        towards: Option<usize>,
        is_goal: impl Fn(usize) -> bool,
    ) -> Option<Vec<usize>> {
        self.current = self.current.wrapping_add(1);
        if self.current == 0 {
            // After 2^32 searches the stamps wrap; start afresh.
            self.stamp.fill(0);
            self.closed.fill(0);
            self.current = 1;
        }
        let cur = self.current;
        let w = plan.width;
        let heuristic = |c: usize| match towards {
            None => 0,
            Some(g) => {
                let dx = (c % w).abs_diff(g % w) as u64;
                let dy = (c / w).abs_diff(g / w) as u64;
                ORTHOGONAL * dx.max(dy) + (DIAGONAL - ORTHOGONAL) * dx.min(dy)
            }
        };
        self.heap.clear();
        self.cost[start] = 0;
        self.stamp[start] = cur;
        self.parent[start] = start as u32;
        self.heap.push(Reverse((heuristic(start), start as u32)));
        while let Some(Reverse((_, c))) = self.heap.pop() {
            let c = c as usize;
            if self.closed[c] == cur {
                continue;
            }
            self.closed[c] = cur;
            if is_goal(c) {
                let mut path = vec![c];
                let mut at = c;
                while at != start {
                    at = self.parent[at] as usize;
                    path.push(at);
                }
                path.reverse();
                return Some(path);
            }
            let (i, j) = ((c % w) as i64, (c / w) as i64);
            let passable = |di: i64, dj: i64| plan.index(i + di, j + dj).filter(|&m| ok[m]);
            for (di, dj) in NEIGHBOURS {
                let Some(m) = passable(di, dj) else { continue };
                let step = if di != 0 && dj != 0 {
                    // No corner cutting: both cells beside the diagonal free.
                    if passable(di, 0).is_none() || passable(0, dj).is_none() {
                        continue;
                    }
                    DIAGONAL
                } else {
                    ORTHOGONAL
                };
                if self.closed[m] == cur {
                    continue;
                }
                let g = self.cost[c] + step;
                if self.stamp[m] != cur || g < self.cost[m] {
                    self.stamp[m] = cur;
                    self.cost[m] = g;
                    self.parent[m] = c as u32;
                    self.heap.push(Reverse((g + heuristic(m), m as u32)));
                }
            }
        }
        None
    }
}

/// Whether the segment from `a` to `b` (planning-cell coordinates) crosses
/// only `ok` cells, counting a pass exactly through a cell corner as
/// touching all four cells there (so no corner is cut). Walks the cells
/// from `a` until the one holding `b`.
fn line_of_sight(plan: &PlanGrid, ok: &[bool], a: (f64, f64), b: (f64, f64)) -> bool {
    let end = (b.0.floor() as i64, b.1.floor() as i64);
    // Each step moves one cell closer in i or j; more steps than that means
    // rounding took us past the end.
    let mut budget = (end.0 - a.0.floor() as i64).abs() + (end.1 - a.1.floor() as i64).abs() + 2;
    let walk = grid::traverse(plan.width, plan.height, a, (b.0 - a.0, b.1 - a.1), f64::INFINITY, |c| {
        if !ok[c.index] {
            return ControlFlow::Break(false);
        }
        if c.corner {
            return ControlFlow::Continue(());
        }
        if (c.i as i64, c.j as i64) == end {
            return ControlFlow::Break(true);
        }
        budget -= 1;
        if budget < 0 { ControlFlow::Break(false) } else { ControlFlow::Continue(()) }
    });
    // Leaving the grid (or the walk not getting anywhere) blocks the sight.
    walk == Traversal::Stopped(true)
}

/// A recorded keyframe, as the simulation needs it.
struct Kf {
    /// Position, planning-cell coordinates.
    pos: (f64, f64),
    /// Heading in the grid frame, radians.
    yaw: f64,
    /// Map-frame pose `(x, y, yaw)`, metres and radians.
    world: (f64, f64, f64),
    view_score: f64,
    /// Route distance from the start, metres.
    route: f64,
}

/// The simulation state.
struct Explorer<'a> {
    grid: &'a OccupancyGrid,
    plan: &'a PlanGrid,
    cfg: &'a ExplorationConfig,
    component: Vec<usize>,
    reachable: Vec<bool>,
    first_seen: Vec<u32>,
    unseen_reachable: usize,
    route_rng: ChaCha8Rng,
    sensor_rng: ChaCha8Rng,
    noise_rng: ChaCha8Rng,
    search: Search,

    /// Sensor ray directions, evenly spaced from angle 0.
    rays: Vec<(f64, f64)>,
    /// Sensor range, planning cells.
    range: f64,
    /// Hit distance of each ray at `scan_pos`, planning cells (infinite:
    /// nothing within range).
    hits: Vec<f64>,
    scan_pos: Option<(f64, f64)>,

    /// Robot position, planning-cell coordinates.
    pos: (f64, f64),
    /// Route distance travelled, metres.
    travelled: f64,
    /// Keyframes recorded by travel (not rotation); the next one is due at
    /// `travel_keyframes · spacing` metres.
    travel_keyframes: usize,
    last_lighthouse: f64,
    last_loop_closure: f64,

    kfs: Vec<Kf>,
    edges: Vec<proto::Edge>,
    edge_end: Vec<usize>,
    lighthouses: Vec<proto::Lighthouse>,
    loop_closures: usize,
    covered_at: Option<usize>,

    /// Keyframe indices by square buckets of the revisit radius, for the
    /// loop closure search.
    buckets: Vec<Vec<u32>>,
    bucket_size: f64,
    bucket_width: usize,
}

/// Slack, metres, for a keyframe due right at the end of a segment: route
/// distances are sums of segment lengths and carry rounding.
const EPS: f64 = 1e-9;

impl<'a> Explorer<'a> {
    /// `rngs`: the route, sensor and noise streams.
    fn new(
        grid: &'a OccupancyGrid,
        plan: &'a PlanGrid,
        cfg: &'a ExplorationConfig,
        component: Vec<usize>,
        reachable: Vec<bool>,
        rngs: [ChaCha8Rng; 3],
        start: usize,
    ) -> Self {
        let [route_rng, sensor_rng, noise_rng] = rngs;
        let n = plan.width * plan.height;
        let range = cfg.sensor_range / plan.cell;
        // Rays at most ~0.7 cells apart at full range, so the scan leaves few
        // cells within range unvisited.
        let ray_count = ((TAU * range / 0.7).ceil() as usize).clamp(32, 4096);
        let rays = (0..ray_count)
            .map(|k| {
                let a = TAU * k as f64 / ray_count as f64;
                (a.cos(), a.sin())
            })
            .collect();
        let bucket_size = (cfg.revisit_radius / plan.cell).max(1.0);
        let bucket_width = (plan.width as f64 / bucket_size).ceil() as usize + 1;
        let bucket_height = (plan.height as f64 / bucket_size).ceil() as usize + 1;
        let unseen_reachable = component.len();
        Self {
            grid,
            plan,
            cfg,
            component,
            reachable,
            first_seen: vec![u32::MAX; n],
            unseen_reachable,
            route_rng,
            sensor_rng,
            noise_rng,
            search: Search::new(n),
            rays,
            range,
            hits: vec![f64::INFINITY; ray_count],
            scan_pos: None,
            pos: plan.centre(start),
            travelled: 0.0,
            travel_keyframes: 0,
            last_lighthouse: 0.0,
            last_loop_closure: f64::NEG_INFINITY,
            kfs: Vec::new(),
            edges: Vec::new(),
            edge_end: Vec::new(),
            lighthouses: Vec::new(),
            loop_closures: 0,
            covered_at: None,
            buckets: vec![Vec::new(); bucket_width * bucket_height],
            bucket_size,
            bucket_width,
        }
    }

    fn done(&self) -> bool {
        self.kfs.len() >= self.cfg.target_keyframes
    }

    fn run(&mut self) -> Result<(), ExplorationError> {
        self.scan();
        // The covering route: nearest frontier after nearest frontier. Every
        // leg reveals at least one reachable cell (arriving at a frontier
        // reveals its unseen neighbour; stopping early means the goal's were
        // revealed), so this ends.
        while !self.done() {
            let start = self.robot_cell();
            let (plan, seen, reachable) = (self.plan, &self.first_seen, &self.reachable);
            let frontier = |c: usize| is_frontier(plan, seen, reachable, c);
            let Some(path) = self.search.run(plan, reachable, start, None, frontier) else { break };
            if path.len() < 2 {
                // Standing on a frontier (only if a scan missed the cell
                // next to the robot): look around up close.
                self.mark_around(start);
                continue;
            }
            let goal = *path.last().expect("non-empty path");
            let line = self.smooth(&path);
            self.drive(&line, &|ex: &Self| is_frontier(ex.plan, &ex.first_seen, &ex.reachable, goal));
            self.scan();
        }
        if self.unseen_reachable == 0 {
            self.covered_at = Some(self.kfs.len());
        }
        // The second sweep: seeded far goals until enough keyframes exist.
        let mut idle_legs = 0usize;
        while !self.done() {
            let before = self.kfs.len();
            let here = self.robot_cell();
            // The farthest of a few uniform draws: mostly far, still random.
            let mut goal = here;
            let mut best = -1.0;
            for _ in 0..8 {
                let c = self.component[self.route_rng.random_range(0..self.component.len())];
                let (x, y) = self.plan.centre(c);
                let d = (x - self.pos.0).powi(2) + (y - self.pos.1).powi(2);
                if c != here && d > best {
                    best = d;
                    goal = c;
                }
            }
            if goal == here {
                continue;
            }
            // Both cells lie in the one region, so a path exists.
            if let Some(path) = self.search.run(self.plan, &self.reachable, here, Some(goal), |c| c == goal) {
                let line = self.smooth(&path);
                self.drive(&line, &|_: &Self| true);
            }
            idle_legs = if self.kfs.len() == before { idle_legs + 1 } else { 0 };
            if idle_legs > 100_000 {
                // Only when the region is far smaller than a keyframe spacing.
                return Err(ExplorationError::TooSmall { cells: self.component.len(), cell_size: self.plan.cell });
            }
        }
        Ok(())
    }

    /// The reachable cell the robot stands in. Its position lies on a segment
    /// checked to cross reachable cells only, so that is the cell it falls
    /// in, unless rounding put it a hair over the edge of one; then the
    /// nearest reachable cell around.
    fn robot_cell(&self) -> usize {
        let c = self.plan.cell_of(self.pos);
        if self.reachable[c] {
            return c;
        }
        let (i, j) = ((c % self.plan.width) as i64, (c / self.plan.width) as i64);
        let distance = |m: usize| {
            let (x, y) = self.plan.centre(m);
            (x - self.pos.0).powi(2) + (y - self.pos.1).powi(2)
        };
        NEIGHBOURS
            .iter()
            .filter_map(|&(di, dj)| self.plan.index(i + di, j + dj))
            .filter(|&m| self.reachable[m])
            .min_by(|&a, &b| distance(a).total_cmp(&distance(b)).then(a.cmp(&b)))
            .unwrap_or(c)
    }

    /// The path's cells pulled taut: from the robot's exact position, each
    /// waypoint is the farthest later cell centre still in line of sight of
    /// the previous waypoint.
    fn smooth(&self, path: &[usize]) -> Vec<(f64, f64)> {
        let point = |k: usize| if k == 0 { self.pos } else { self.plan.centre(path[k]) };
        let last = path.len() - 1;
        let mut out = vec![self.pos];
        let mut at = 0;
        while at < last {
            // Consecutive path cells always see each other (8-connected
            // moves without corner cutting), so the next one is the fallback.
            let mut to = at + 1;
            while to < last && line_of_sight(self.plan, &self.reachable, point(at), point(to + 1)) {
                to += 1;
            }
            out.push(point(to));
            at = to;
        }
        out
    }

    /// Drives along the polyline, recording keyframes on the way, until its
    /// end, the target keyframe count, or `keep_going` says stop (checked
    /// after each keyframe; the robot then stands at that keyframe).
    fn drive(&mut self, line: &[(f64, f64)], keep_going: &dyn Fn(&Self) -> bool) {
        for seg in line.windows(2) {
            let (a, b) = (seg[0], seg[1]);
            let length = ((b.0 - a.0).powi(2) + (b.1 - a.1).powi(2)).sqrt() * self.plan.cell;
            if length <= 0.0 {
                continue;
            }
            let yaw = (b.1 - a.1).atan2(b.0 - a.0);
            let from = self.travelled;
            loop {
                let due = self.travel_keyframes as f64 * self.cfg.keyframe_spacing;
                if due > from + length + EPS {
                    break;
                }
                let s = ((due - from) / length).clamp(0.0, 1.0);
                self.pos = (a.0 + s * (b.0 - a.0), a.1 + s * (b.1 - a.1));
                self.travelled = due.max(from);
                self.record_travel(yaw);
                if self.done() || !keep_going(self) {
                    return;
                }
            }
            self.pos = b;
            self.travelled = from + length;
        }
    }

    /// Scans from the robot's position unless it already did there: marks
    /// the cells the rays cross as seen and keeps the hit distances. Once
    /// every reachable cell has been seen the seen mask no longer matters
    /// for the route, so rays are then cast only when a view score asks for
    /// them ([`Explorer::hit`]); that is most of the time of a long second
    /// sweep saved.
    fn scan(&mut self) {
        if self.scan_pos == Some(self.pos) {
            return;
        }
        self.scan_pos = Some(self.pos);
        self.hits.fill(f64::NAN);
        if self.unseen_reachable > 0 {
            for k in 0..self.rays.len() {
                self.hits[k] = self.cast(k);
            }
        }
        let here = self.plan.cell_of(self.pos);
        self.mark_around(here);
    }

    /// Hit distance of ray `k` from the last scan position, planning cells
    /// (infinite: nothing within range); cast on first use.
    fn hit(&mut self, k: usize) -> f64 {
        if self.hits[k].is_nan() {
            self.hits[k] = self.cast(k);
        }
        self.hits[k]
    }

    /// Casts ray `k` from the robot's position through the planning grid
    /// (Amanatides & Woo), marking the cells it crosses as seen up to and
    /// including the first opaque one; returns the distance to that one,
    /// planning cells, or infinity when there is none within range.
    fn cast(&mut self, k: usize) -> f64 {
        let stamp = self.kfs.len() as u32;
        let plan = self.plan;
        let (x0, y0) = self.pos;
        let (dx, dy) = self.rays[k];
        let (mut i, mut j) = (x0.floor() as i64, y0.floor() as i64);
        let (si, sj) = (if dx > 0.0 { 1 } else { -1 }, if dy > 0.0 { 1 } else { -1 });
        let tdx = if dx != 0.0 { 1.0 / dx.abs() } else { f64::INFINITY };
        let tdy = if dy != 0.0 { 1.0 / dy.abs() } else { f64::INFINITY };
        let mut tx = if dx > 0.0 { (i as f64 + 1.0 - x0) * tdx } else if dx < 0.0 { (x0 - i as f64) * tdx } else { f64::INFINITY };
        let mut ty = if dy > 0.0 { (j as f64 + 1.0 - y0) * tdy } else if dy < 0.0 { (y0 - j as f64) * tdy } else { f64::INFINITY };
        let mut t = 0.0;
        while let Some(c) = plan.index(i, j) {
            if self.first_seen[c] == u32::MAX {
                self.first_seen[c] = stamp;
                if self.reachable[c] {
                    self.unseen_reachable -= 1;
                }
            }
            if plan.opaque[c] {
                return t;
            }
            if tx < ty {
                t = tx;
                tx += tdx;
                i += si;
            } else {
                t = ty;
                ty += tdy;
                j += sj;
            }
            if t > self.range {
                break;
            }
        }
        f64::INFINITY
    }

    /// Marks the 3 × 3 cells around `c` as seen: the robot always knows
    /// what touches it. This is what makes every frontier leg progress.
    fn mark_around(&mut self, c: usize) {
        let stamp = self.kfs.len() as u32;
        let (i, j) = ((c % self.plan.width) as i64, (c / self.plan.width) as i64);
        for dj in -1..=1 {
            for di in -1..=1 {
                if let Some(m) = self.plan.index(i + di, j + dj)
                    && self.first_seen[m] == u32::MAX
                {
                    self.first_seen[m] = stamp;
                    if self.reachable[m] {
                        self.unseen_reachable -= 1;
                    }
                }
            }
        }
    }

    /// View score of the camera looking along `yaw` (grid frame) from the
    /// last scan: how many rays in the field of view return, nearer returns
    /// counting more (features are resolved better up close), plus jitter.
    fn view_score(&mut self, yaw: f64) -> f64 {
        let n = self.rays.len() as f64;
        let centre = (yaw.rem_euclid(TAU) / TAU * n).round() as i64;
        let half = ((self.cfg.field_of_view / 2.0) / TAU * n).floor() as i64;
        let mut sum = 0.0;
        let mut count = 0.0;
        for k in centre - half..=centre + half {
            let hit = self.hit(k.rem_euclid(self.rays.len() as i64) as usize);
            if hit.is_finite() {
                sum += 1.0 - 0.5 * hit / self.range;
            }
            count += 1.0;
        }
        let structure = sum / count;
        let jitter = self.cfg.view_score_jitter * (2.0 * self.sensor_rng.random::<f64>() - 1.0);
        (0.05 + 0.9 * structure + jitter).clamp(0.0, 1.0)
    }

    /// A keyframe where the robot stands, heading `yaw`, after travel; and a
    /// lighthouse there when one is due.
    fn record_travel(&mut self, yaw: f64) {
        self.travel_keyframes += 1;
        self.scan();
        let score = self.record(yaw);
        let since = self.travelled - self.last_lighthouse;
        let n = self.cfg.lighthouse_keyframes;
        let due = since >= self.cfg.lighthouse_spacing
            && (score >= self.cfg.lighthouse_min_view_score || since >= 2.0 * self.cfg.lighthouse_spacing);
        // A rotation cut short by the end of the run would not be one.
        if due && self.kfs.len() + n <= self.cfg.target_keyframes {
            let first = self.kfs.len() as u64;
            for k in 1..=n {
                self.record(yaw + TAU * k as f64 / n as f64);
            }
            self.lighthouses.push(proto::Lighthouse {
                id: self.lighthouses.len() as u64,
                keyframe_ids: (first..first + n as u64).collect(),
            });
            self.last_lighthouse = self.travelled;
        }
    }

    /// Records a keyframe at the robot's position with heading `yaw` (grid
    /// frame), its odometry edge and maybe a loop closure; returns its view
    /// score.
    fn record(&mut self, yaw: f64) -> f64 {
        let yaw = wrap(yaw);
        let view_score = self.view_score(yaw);
        let f = self.plan.factor as f64;
        let p = self.grid.to_world(self.pos.0 * f, self.pos.1 * f);
        let world = (p.x, p.y, wrap(yaw + self.grid.origin_yaw));
        let id = self.kfs.len();
        self.kfs.push(Kf { pos: self.pos, yaw, world, view_score, route: self.travelled });
        if id > 0 {
            let (st, sr) = (self.cfg.odometry_sigma_translation, self.cfg.odometry_sigma_rotation);
            let edge = self.edge(id - 1, id, proto::EdgeKind::Odometry, st, sr);
            self.edges.push(edge);
        }
        self.detect_loop_closure(id);
        self.edge_end.push(self.edges.len());
        view_score
    }

    /// An edge `from → to` measuring the pose of `to` in the frame of
    /// `from`, with noise when configured and diagonal information.
    fn edge(&mut self, from: usize, to: usize, kind: proto::EdgeKind, sigma_t: f64, sigma_r: f64) -> proto::Edge {
        let (a, b) = (self.kfs[from].world, self.kfs[to].world);
        let (s, c) = a.2.sin_cos();
        let (ex, ey) = (b.0 - a.0, b.1 - a.1);
        let (mut dx, mut dy, mut dyaw) = (c * ex + s * ey, -s * ex + c * ey, wrap(b.2 - a.2));
        if self.cfg.measurement_noise {
            dx += sigma_t * gaussian(&mut self.noise_rng);
            dy += sigma_t * gaussian(&mut self.noise_rng);
            dyaw = wrap(dyaw + sigma_r * gaussian(&mut self.noise_rng));
        }
        let (it, ir) = (1.0 / (sigma_t * sigma_t), 1.0 / (sigma_r * sigma_r));
        proto::Edge {
            from_id: from as u64,
            to_id: to as u64,
            kind: kind.into(),
            measurement: Some(proto::edge::Measurement::PlanarMeasurement(proto::Pose2D { x: dx, y: dy, yaw: dyaw })),
            information: vec![it, 0.0, 0.0, it, 0.0, ir],
        }
    }

    /// Closes a loop from keyframe `k` to the nearest earlier keyframe that
    /// is within the revisit radius, far enough back along the route and
    /// facing a similar way, if the interval since the last loop closure
    /// has passed and the (seeded) detection succeeds. Then files `k` in its
    /// bucket.
    fn detect_loop_closure(&mut self, k: usize) {
        let radius = self.cfg.revisit_radius / self.plan.cell;
        let (x, y) = self.kfs[k].pos;
        let (bi, bj) = ((x / self.bucket_size) as i64, (y / self.bucket_size) as i64);
        let (bucket_width, bucket_height) = (self.bucket_width, (self.buckets.len() / self.bucket_width) as i64);
        let bucket = |i: i64, j: i64| {
            (i >= 0 && j >= 0 && (i as usize) < bucket_width && j < bucket_height)
                .then(|| j as usize * bucket_width + i as usize)
        };
        let kf = &self.kfs[k];
        if kf.route - self.last_loop_closure >= self.cfg.loop_closure_interval {
            let mut best: Option<(f64, usize)> = None;
            for dj in -1..=1 {
                for di in -1..=1 {
                    let Some(b) = bucket(bi + di, bj + dj) else { continue };
                    for &j in &self.buckets[b] {
                        let other = &self.kfs[j as usize];
                        if kf.route - other.route < self.cfg.min_loop_separation
                            || wrap(kf.yaw - other.yaw).abs() > self.cfg.max_loop_yaw_difference
                        {
                            continue;
                        }
                        let d = ((other.pos.0 - x).powi(2) + (other.pos.1 - y).powi(2)).sqrt();
                        if d <= radius && best.is_none_or(|(bd, bj)| (d, j as usize) < (bd, bj)) {
                            best = Some((d, j as usize));
                        }
                    }
                }
            }
            if let Some((_, j)) = best {
                let p = 0.5 * (kf.view_score + self.kfs[j].view_score);
                if self.sensor_rng.random::<f64>() < p {
                    let (st, sr) = (self.cfg.loop_closure_sigma_translation, self.cfg.loop_closure_sigma_rotation);
                    let edge = self.edge(j, k, proto::EdgeKind::LoopClosure, st, sr);
                    self.edges.push(edge);
                    self.loop_closures += 1;
                    self.last_loop_closure = self.kfs[k].route;
                }
            }
        }
        if let Some(b) = bucket(bi, bj) {
            self.buckets[b].push(k as u32);
        }
    }

    fn finish(self) -> Exploration {
        let reachable = self.component.len();
        Exploration {
            keyframes: self
                .kfs
                .iter()
                .enumerate()
                .map(|(i, k)| proto::Keyframe {
                    id: i as u64,
                    pose: Some(proto::keyframe::Pose::Planar(proto::Pose2D { x: k.world.0, y: k.world.1, yaw: k.world.2 })),
                    view_score: k.view_score,
                })
                .collect(),
            route: self.kfs.iter().map(|k| k.route).collect(),
            edges: self.edges,
            edge_end: self.edge_end,
            lighthouses: self.lighthouses,
            loop_closures: self.loop_closures,
            covered_at: self.covered_at,
            seen_fraction: (reachable - self.unseen_reachable) as f64 / reachable as f64,
            first_seen: self.first_seen,
            plan_width: self.plan.width,
            factor: self.plan.factor,
            map_size: (self.grid.width, self.grid.height),
        }
    }
}

/// A reachable seen cell with a reachable unseen 4-neighbour.
fn is_frontier(plan: &PlanGrid, seen: &[u32], reachable: &[bool], c: usize) -> bool {
    if seen[c] == u32::MAX {
        return false;
    }
    let (i, j) = ((c % plan.width) as i64, (c / plan.width) as i64);
    [(1, 0), (-1, 0), (0, 1), (0, -1)]
        .into_iter()
        .filter_map(|(di, dj)| plan.index(i + di, j + dj))
        .any(|m| reachable[m] && seen[m] == u32::MAX)
}

/// A standard normal draw (Box–Muller).
fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    // 1 - u lies in (0, 1], so the logarithm is finite.
    let u1 = 1.0 - rng.random::<f64>();
    let u2 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (TAU * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;
    use alc::api::compute_target_problem;
    use alc_core::Point2;
    use alc_core::planner::compute_target;
    use crate::walled_grid;
    use prost::Message;

    use alc_formats::grid_from_proto as core_grid;

    /// Two 6 m × 6 m rooms joined by a 1 m door, a pillar in the left one,
    /// at 0.05 m per cell.
    fn two_rooms() -> OccupancyGrid {
        core_grid(walled_grid(12.0, 6.0, 0.05, &[(5.9, 0.0, 6.1, 2.5), (5.9, 3.5, 6.1, 6.0), (2.0, 2.0, 3.0, 3.0)]))
    }

    fn config(target: usize) -> ExplorationConfig {
        ExplorationConfig { target_keyframes: target, ..Default::default() }
    }

    fn planar(k: &proto::Keyframe) -> proto::Pose2D {
        match k.pose {
            Some(proto::keyframe::Pose::Planar(p)) => p,
            _ => panic!("planar keyframes only"),
        }
    }

    fn distance(a: &proto::Keyframe, b: &proto::Keyframe) -> f64 {
        let (a, b) = (planar(a), planar(b));
        (a.x - b.x).hypot(a.y - b.y)
    }

    fn rotation_keyframes(ex: &Exploration) -> Vec<bool> {
        let mut rotation = vec![false; ex.keyframe_count()];
        for l in ex.lighthouses() {
            l.keyframe_ids.iter().for_each(|&id| rotation[id as usize] = true);
        }
        rotation
    }

    #[test]
    fn the_seed_alone_decides_the_run() {
        let grid = two_rooms();
        let bytes = |seed| {
            let ex = Exploration::generate(&grid, &config(600), seed).unwrap();
            ex.request(alc_formats::grid_to_proto(&grid)).encode_to_vec()
        };
        assert_eq!(bytes(7), bytes(7));
        assert_ne!(bytes(7), bytes(8));
    }

    #[test]
    fn noise_does_not_move_the_route() {
        let grid = two_rooms();
        let noisy = Exploration::generate(&grid, &config(400), 3).unwrap();
        let exact = Exploration::generate(&grid, &ExplorationConfig { measurement_noise: false, ..config(400) }, 3).unwrap();
        assert!(noisy.keyframes() == exact.keyframes(), "same keyframes");
        assert!(noisy.lighthouses() == exact.lighthouses(), "same lighthouses");
        let ends = |ex: &Exploration| ex.edges().iter().map(|e| (e.from_id, e.to_id, e.kind)).collect::<Vec<_>>();
        assert!(ends(&noisy) == ends(&exact), "same edges");
        assert!(noisy.edges() != exact.edges(), "different measurements");
        // Without noise the measurements are the exact relative poses.
        for e in exact.edges() {
            let (a, b) = (planar(&exact.keyframes()[e.from_id as usize]), planar(&exact.keyframes()[e.to_id as usize]));
            let Some(proto::edge::Measurement::PlanarMeasurement(m)) = e.measurement else { panic!() };
            let (s, c) = a.yaw.sin_cos();
            let (dx, dy) = (b.x - a.x, b.y - a.y);
            assert!((m.x - (c * dx + s * dy)).abs() < 1e-9 && (m.y - (-s * dx + c * dy)).abs() < 1e-9);
            assert!(wrap(m.yaw - (b.yaw - a.yaw)).abs() < 1e-9);
        }
    }

    #[test]
    fn keyframes_are_spaced_along_the_route_and_face_along_it() {
        let grid = two_rooms();
        let cfg = config(800);
        let ex = Exploration::generate(&grid, &cfg, 1).unwrap();
        assert_eq!(ex.keyframe_count(), 800);
        let rotation = rotation_keyframes(&ex);
        let kfs = ex.keyframes();
        let mut straight = 0;
        for i in 1..kfs.len() {
            let d = distance(&kfs[i - 1], &kfs[i]);
            if rotation[i] {
                assert_eq!(ex.route_distance(i), ex.route_distance(i - 1));
                assert!(d < 1e-12, "rotation keyframe {i} moved {d} m");
                continue;
            }
            let step = ex.route_distance(i) - ex.route_distance(i - 1);
            assert!((step - cfg.keyframe_spacing).abs() < 1e-9, "keyframe {i}: {step} m of route");
            assert!(d <= cfg.keyframe_spacing + 1e-9, "keyframe {i}: {d} m from the previous one");
            if (d - cfg.keyframe_spacing).abs() < 1e-9 {
                // Both on one straight segment: the heading is along it.
                straight += 1;
                let (a, b) = (planar(&kfs[i - 1]), planar(&kfs[i]));
                assert!(wrap(b.yaw - (b.y - a.y).atan2(b.x - a.x)).abs() < 1e-6, "keyframe {i} heading");
            }
        }
        assert!(straight > kfs.len() / 2, "{straight} straight steps");
        assert!((ex.route_length() - ex.route_distance(kfs.len() - 1)).abs() < 1e-12);
    }

    fn assert_in_free_space(grid: &OccupancyGrid, ex: &Exploration) {
        let t = TraversableGrid::new(grid, &Traversability::default());
        for k in ex.keyframes() {
            let p = planar(k);
            let (gx, gy) = grid.to_grid(Point2::new(p.x, p.y));
            assert!(t.is_free(gx.floor() as i64, gy.floor() as i64), "keyframe {} at ({}, {}) is blocked", k.id, p.x, p.y);
        }
    }

    #[test]
    fn keyframes_lie_in_free_space() {
        let grid = two_rooms();
        assert_in_free_space(&grid, &Exploration::generate(&grid, &config(1500), 2).unwrap());
        // The same on a grid turned and shifted in the map frame, planning on
        // the map's own cells.
        let mut turned = two_rooms();
        (turned.origin_x, turned.origin_y, turned.origin_yaw) = (-3.0, 4.5, 0.7);
        let cfg = ExplorationConfig { planning_resolution: 0.05, ..config(600) };
        let ex = Exploration::generate(&turned, &cfg, 2).unwrap();
        assert_in_free_space(&turned, &ex);
        assert!(ex.coverage_keyframes().is_some());
    }

    #[test]
    fn the_covering_route_sees_everything_reachable() {
        let grid = two_rooms();
        let ex = Exploration::generate(&grid, &config(1500), 4).unwrap();
        let covered = ex.coverage_keyframes().expect("covered within 1500 keyframes");
        assert!(covered < 1500, "a second sweep follows");
        assert_eq!(ex.seen_fraction(), 1.0);
        // Independently: on the map as seen at the end of the covering
        // route, (almost) every traversable cell is known. A few map cells
        // of planning cells the robot does not fit in may stay unseen.
        let t = TraversableGrid::new(&grid, &Traversability::default());
        let seen = ex.seen_map_at(&grid, covered);
        let free = (0..grid.cells.len()).filter(|&c| !t.is_blocked(c));
        let (known, total) = free.fold((0, 0), |(k, n), c| (k + usize::from(seen.data[c] != UNKNOWN), n + 1));
        assert!(known as f64 >= 0.99 * total as f64, "{known} of {total} free cells seen");
        // Before that, less was seen; the seen map only grows.
        let early = ex.seen_map_at(&grid, covered / 4);
        let known_early = early.data.iter().filter(|&&c| c != UNKNOWN).count();
        let known_late = seen.data.iter().filter(|&&c| c != UNKNOWN).count();
        assert!(known_early < known_late);
        assert!(early.data.iter().zip(&seen.data).all(|(&e, &l)| e == UNKNOWN || e == l));
    }

    #[test]
    fn loop_closures_join_revisits_and_are_rate_limited() {
        let grid = two_rooms();
        let cfg = config(3000);
        let ex = Exploration::generate(&grid, &cfg, 5).unwrap();
        let kfs = ex.keyframes();
        let loops: Vec<&proto::Edge> =
            ex.edges().iter().filter(|e| e.kind == proto::EdgeKind::LoopClosure as i32).collect();
        assert_eq!(loops.len(), ex.loop_closure_count());
        assert!(loops.len() >= 10, "{} loop closures", loops.len());
        assert!(loops.len() * 5 < kfs.len(), "{} loop closures", loops.len());
        let mut previous: Option<f64> = None;
        for e in &loops {
            let (i, j) = (e.from_id as usize, e.to_id as usize);
            assert!(i < j);
            assert!(distance(&kfs[i], &kfs[j]) <= cfg.revisit_radius + 1e-9);
            assert!(ex.route_distance(j) - ex.route_distance(i) >= cfg.min_loop_separation);
            assert!(wrap(planar(&kfs[j]).yaw - planar(&kfs[i]).yaw).abs() <= cfg.max_loop_yaw_difference + 1e-9);
            if let Some(p) = previous {
                assert!(ex.route_distance(j) - p >= cfg.loop_closure_interval);
            }
            previous = Some(ex.route_distance(j));
            assert_eq!(e.information.len(), 6);
        }
        // Odometry chains every keyframe to the next.
        let odometry: Vec<(u64, u64)> = ex
            .edges()
            .iter()
            .filter(|e| e.kind == proto::EdgeKind::Odometry as i32)
            .map(|e| (e.from_id, e.to_id))
            .collect();
        assert_eq!(odometry, (1..kfs.len() as u64).map(|k| (k - 1, k)).collect::<Vec<_>>());
    }

    #[test]
    fn lighthouses_are_full_rotations_every_few_metres() {
        let grid = two_rooms();
        let cfg = config(1500);
        let ex = Exploration::generate(&grid, &cfg, 6).unwrap();
        let kfs = ex.keyframes();
        let n = cfg.lighthouse_keyframes;
        assert!(ex.lighthouses().len() >= 5, "{} lighthouses", ex.lighthouses().len());
        let mut previous_route = 0.0;
        for (i, l) in ex.lighthouses().iter().enumerate() {
            assert_eq!(l.id, i as u64);
            assert_eq!(l.keyframe_ids.len(), n);
            let first = l.keyframe_ids[0] as usize;
            assert!(first > 0);
            assert_eq!(l.keyframe_ids, (first as u64..(first + n) as u64).collect::<Vec<_>>());
            // Recorded in place where the robot stood, turning 360°/n at a
            // time and ending facing the way it came.
            let before = planar(&kfs[first - 1]);
            for (k, &id) in l.keyframe_ids.iter().enumerate() {
                let p = planar(&kfs[id as usize]);
                assert!((p.x, p.y) == (before.x, before.y));
                let expected = before.yaw + TAU * (k + 1) as f64 / n as f64;
                assert!(wrap(p.yaw - expected).abs() < 1e-9);
            }
            let route = ex.route_distance(first);
            assert!(route - previous_route >= cfg.lighthouse_spacing - 1e-9);
            assert!(route - previous_route <= 2.0 * cfg.lighthouse_spacing + cfg.keyframe_spacing + 1e-9);
            previous_route = route;
        }
    }

    #[test]
    fn requests_validate_and_the_planner_finds_a_target() {
        let grid = two_rooms();
        let ex = Exploration::generate(&grid, &config(1200), 9).unwrap();
        let map = alc_formats::grid_to_proto(&grid);
        let problem = compute_target_problem(ex.request(map.clone())).expect("valid request");
        assert_eq!(problem.graph.robot(), ex.keyframe_count() - 1);
        let decision = compute_target(&problem).unwrap();
        assert!(decision.target.is_ok(), "{:?}", decision.target);
        assert!(decision.disconnected_keyframes.is_empty());
        // The replay: every prefix is the graph as it was then.
        for k in [1, 2, 37, 300, 777, ex.keyframe_count()] {
            let request = ex.request_at(map.clone(), k);
            let graph = request.graph.as_ref().unwrap();
            assert_eq!(graph.keyframes.len(), k);
            assert_eq!(graph.robot_keyframe_id, Some(k as u64 - 1));
            let among = ex.edges().iter().filter(|e| e.from_id.max(e.to_id) < k as u64).count();
            assert_eq!(graph.edges.len(), among);
            assert!(request.lighthouses.iter().all(|l| l.keyframe_ids.iter().all(|&id| id < k as u64)));
            let complete = ex.lighthouses().iter().filter(|l| l.keyframe_ids.iter().all(|&id| id < k as u64)).count();
            assert_eq!(request.lighthouses.len(), complete);
            compute_target_problem(request).unwrap_or_else(|e| panic!("prefix {k}: {e:?}"));
            // On the map as seen by then, the robot stands in known free
            // space.
            let seen = compute_target_problem(ex.request_at(ex.seen_map_at(&grid, k), k)).unwrap();
            let decision = compute_target(&seen).unwrap();
            assert_ne!(decision.target, Err(alc_core::NoTargetReason::RobotBlocked), "prefix {k}");
        }
    }

    #[test]
    fn bad_maps_and_configs_are_errors() {
        let grid = two_rooms();
        let run = |g: &OccupancyGrid, c: &ExplorationConfig| Exploration::generate(g, c, 0).map(|_| ());
        let occupied = OccupancyGrid { cells: vec![100; grid.cells.len()], ..grid.clone() };
        assert_eq!(run(&occupied, &config(10)), Err(ExplorationError::NoFreeSpace));
        let unknown = OccupancyGrid { cells: vec![UNKNOWN; grid.cells.len()], ..grid.clone() };
        assert_eq!(run(&unknown, &config(10)), Err(ExplorationError::NoFreeSpace));
        let short = OccupancyGrid { cells: vec![0; 10], ..grid.clone() };
        assert!(matches!(run(&short, &config(10)), Err(ExplorationError::InvalidMap(_))));
        let flat = OccupancyGrid { resolution: 0.0, ..grid.clone() };
        assert!(matches!(run(&flat, &config(10)), Err(ExplorationError::InvalidMap(_))));
        // 7 × 7 cells of 0.1 m with an occupied border: only the centre is
        // farther than the robot radius from the walls.
        let cell = core_grid(walled_grid(0.7, 0.7, 0.1, &[]));
        assert!(matches!(run(&cell, &config(10)), Err(ExplorationError::TooSmall { cells: 1, .. })));
        for (field, c) in [
            ("target_keyframes", ExplorationConfig { target_keyframes: 0, ..config(1) }),
            ("keyframe_spacing", ExplorationConfig { keyframe_spacing: 0.0, ..config(10) }),
            ("sensor_range", ExplorationConfig { sensor_range: f64::NAN, ..config(10) }),
            ("field_of_view", ExplorationConfig { field_of_view: 7.0, ..config(10) }),
            ("lighthouse_keyframes", ExplorationConfig { lighthouse_keyframes: 0, ..config(10) }),
            ("revisit_radius", ExplorationConfig { revisit_radius: -1.0, ..config(10) }),
            ("odometry_sigma_rotation", ExplorationConfig { odometry_sigma_rotation: 0.0, ..config(10) }),
        ] {
            match run(&grid, &c) {
                Err(ExplorationError::InvalidConfig { field: f, .. }) => assert_eq!(f, field),
                other => panic!("{field}: {other:?}"),
            }
        }
        // Infinite spacing turns lighthouses off.
        let no_lighthouses = ExplorationConfig { lighthouse_spacing: f64::INFINITY, ..config(300) };
        assert!(Exploration::generate(&grid, &no_lighthouses, 0).unwrap().lighthouses().is_empty());
    }

    #[test]
    fn the_start_is_in_the_largest_free_region() {
        // A large room and a small closet with no door between them.
        let grid = core_grid(walled_grid(10.0, 4.0, 0.05, &[(7.9, 0.0, 8.1, 4.0)]));
        for seed in 0..8 {
            let ex = Exploration::generate(&grid, &config(50), seed).unwrap();
            assert!(ex.keyframes().iter().all(|k| planar(k).x < 7.9), "seed {seed}");
        }
    }

    #[test]
    fn depot_map_gives_a_valid_request() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/maps/depot.yaml");
        let grid = alc_formats::ros_map::read_ros_map(&path).unwrap();
        let ex = Exploration::generate(&grid, &config(500), 1).unwrap();
        assert_eq!(ex.keyframe_count(), 500);
        assert_in_free_space(&grid, &ex);
        let problem = compute_target_problem(ex.request(alc_formats::grid_to_proto(&grid))).expect("valid request");
        assert!(compute_target(&problem).unwrap().target.is_ok());
    }
}
