//! Property tests of the planning core over randomized planning scenarios.
//!
//! Every scenario is a small occupancy grid (5-60 cells a side, 0.1-0.25 m;
//! mostly free, sometimes unknown or occupied background; random rectangles
//! of occupied, noisy, unknown and free cells; scattered unknown cells), a
//! random walk of 10-150 keyframes (anywhere or through free cells only,
//! sometimes on cell centres, sometimes SE(3) with z) with odometry edges,
//! a few loop closures and priors, sometimes disconnected keyframes, 0-3
//! lighthouses (sometimes a duplicate) and random planner and traversability
//! parameters within their valid ranges.
//!
//! Properties (96 cases each, a few seconds in a debug build; set
//! `PROPTEST_CASES` for a longer soak):
//!
//! 1. Branch and bound and exhaustive search agree: same candidates and
//!    bounds, same target or reason, bit-identical target evaluation and
//!    path, every branch-and-bound evaluation equal to the exhaustive one,
//!    pruned only when `R_ub < R(τ*)`, and A* calls exactly one per visited
//!    candidate with an anchored goal (so never more than exhaustive). Alg. 2
//!    alone is also checked on tie-heavy random bounds and rewards.
//! 2. For every candidate: `R_ub >= R`, `l_M >= d`, `P_LC` in [0, 1] and
//!    `ΔU >= 0` at `d` and at `l_M`, all finite, the numbers equal to Eq. 9
//!    and Eq. 10 evaluated from scratch, `l_M` equal to a brute-force grid
//!    Dijkstra, reachability as the reference says, τ* the arg max of `R`.
//! 3. Candidates are those of a brute-force Alg. 1; members connected with
//!    the reference graph distances; no disconnected keyframe is a member or
//!    representative.
//! 4. The path starts at the robot, ends at the target, has the length
//!    `l_M` (to rounding), and runs through free cells without cutting
//!    corners between its anchors.
//! 5. The traversable mask and anchoring match brute-force references.
//!
//! Properties 1 and 2 also run (48 cases each) with Neighbor D-optimality
//! (Eqs. 5-6) as `ΔU`, on the same scenarios with random positive-definite
//! information on every edge (3×3 for SE(2), 6×6 over g2o's
//! `(x, y, z, qx, qy, qz)` for SE(3)), measurements sometimes off the
//! current estimate, priors with and without information, information
//! sometimes absent outside the robot's component, the robot sometimes on a
//! detached keyframe, and random closure noise `Σ_{r,v}(l)`. Planning must
//! succeed. Eq. 8 does not apply; instead `ΔU >= 1`, `ΔU(l_M) <= ΔU(d)`
//! (strictly where `Σ_l` grows enough to show; this and `R <= R_ub` to a
//! relative 1e-12, as the log-determinants round), `ΔU` equal to
//! `det(I + Σ_l^{-1/2} Σ_- Σ_l^{-1/2})` by eigenvalues from the recovered
//! `Σ_-` (finite, symmetric, positive semidefinite) with `Σ_l` from the
//! documented noise model, `ΔU = 1` for the robot's own keyframe, and (for a
//! few candidates) `log ΔU` equal to the full-graph gain
//! `log det(Λ + ΔΛ) − log det Λ` by a second factorization.
//!
//! Plus a hand-built case where branch and bound saves A* calls.
//!
//! The references are written here from the documented semantics: graph
//! distances (Dijkstra over an adjacency matrix), Alg. 1 (no bucketing),
//! the traversable mask (no distance transform), anchoring (scan of the
//! whole grid) and map distances (one Dijkstra over the grid from the
//! robot's cell).

use alc_core::covariance::{ClosureNoise, Linearization};
use alc_core::d_optimality::{closure_factor, log_det_gain_sparse};
use alc_core::planner::{CandidateReport, Decision, Evaluated};
use alc_core::grid::TraversableGrid;
use alc_core::map_distance::MapDistance;
use alc_core::reward::Score;
use alc_core::selection::{Evaluation, select};
use alc_core::params::MarginalPolicy;
use alc_core::uncertainty::{DOptScale, MetricKind, NeighborDOptimality};
use alc_core::*;
use nalgebra::{
    DMatrix, Isometry2, Isometry3, Matrix3, Matrix6, Translation3, UnitQuaternion, Vector2, Vector3,
};
use proptest::prelude::*;
use proptest::sample::Index;
use proptest::test_runner::TestCaseError;
use std::cmp::Ordering;
use std::collections::BinaryHeap;
use std::f64::consts::{PI, SQRT_2};

// ---------------------------------------------------------------------------
// Scenario generation
// ---------------------------------------------------------------------------

/// A rectangle of cells, position and size as fractions of the grid.
#[derive(Clone, Debug)]
struct Rect {
    x: f64,
    y: f64,
    w: f64,
    h: f64,
    value: u8,
}

/// One random-walk step: heading change, length (m), view score, id key,
/// z fraction (for spatial poses).
type Step = (f64, f64, f64, u16, f64);

#[derive(Clone, Debug)]
struct Spec {
    width: usize,
    height: usize,
    resolution: f64,
    origin: (f64, f64, f64),
    /// Value of the cells no rectangle covers: mostly free; sometimes
    /// unknown or occupied, with free rectangles carved in (many snapped
    /// anchors and unreachable candidates).
    background: u8,
    rects: Vec<Rect>,
    unknown: Vec<(f64, f64)>,
    start: (f64, f64),
    steps: Vec<Step>,
    through_free: bool,
    /// Move every keyframe of the walk to the centre of its cell: exact
    /// straight-line map distances (`R = R_ub`), repeated positions and
    /// waypoints that coincide with cell centres.
    quantize: bool,
    spatial: Option<f64>,
    ascending_ids: bool,
    loops: Vec<(Index, Index)>,
    /// Keyframes with no edge to the trajectory: position fractions, view
    /// score, id key.
    detached: Vec<(f64, f64, f64, u16)>,
    /// Link the first two detached keyframes with an odometry edge.
    link_detached: bool,
    priors: bool,
    /// `None`: the robot is the last keyframe of the walk.
    robot: Option<Index>,
    lighthouses: Vec<(u64, Vec<Index>)>,
    /// Append a copy (new id) of the first lighthouse: two identical
    /// candidates, so an exact tie with `R(τ*)`.
    duplicate_lighthouse: bool,
    params: PlannerParams,
    traversability: Traversability,
}

fn score_strategy() -> impl Strategy<Value = f64> {
    prop_oneof![1 => Just(0.0), 1 => Just(1.0), 6 => 0.0f64..=1.0]
}

fn rect_strategy() -> impl Strategy<Value = Rect> {
    (
        0.0f64..1.0,
        0.0f64..1.0,
        0.0f64..0.4,
        0.0f64..0.4,
        prop_oneof![5 => Just(100u8), 2 => 0u8..=100, 1 => Just(0xFFu8), 2 => Just(0u8)],
    )
        .prop_map(|(x, y, w, h, value)| Rect { x, y, w, h, value })
}

fn params_strategy() -> impl Strategy<Value = (PlannerParams, Traversability)> {
    let planner = (
        1.0001f64..30.0,
        prop_oneof![1 => Just(0.0), 4 => 0.0f64..=10.0],
        prop_oneof![1 => Just(0.0), 4 => 0.0f64..=1.0],
        1usize..=6,
        prop_oneof![1 => Just(0.0), 4 => 0.0f64..=2.0],
        0.1001f64..5.0,
        1.0001f64..50.0,
        prop_oneof![1 => Just(0.0), 4 => 0.0f64..=1.0],
    );
    let trav = (
        prop_oneof![3 => Just(65u8), 1 => 1u8..=100],
        any::<bool>(),
        prop_oneof![1 => Just(0.0), 4 => 0.0f64..=0.4],
        prop_oneof![1 => Just(0.0), 4 => 0.0f64..=1.0],
    );
    (planner, trav).prop_map(|((c_e, c_g, c_s, stride, radius, c_v, c_l, c_t), (thr, unk, rr, snap))| {
        (
            PlannerParams {
                max_euclidean_range: c_e,
                min_graph_distance: c_g,
                min_view_score: c_s,
                downsample_stride: stride,
                cluster_radius: radius,
                view_score_gain: c_v,
                loop_closure_length_scale: c_l,
                travel_cost_weight: c_t,
                // The references are one level: the height filter has its
                // own tests (tests/floors.rs).
                max_height_difference: f64::INFINITY,
                ..PlannerParams::default()
            },
            Traversability { occupied_threshold: thr, allow_unknown: unk, robot_radius: rr, snap_radius: snap },
        )
    })
}

fn spec_strategy() -> impl Strategy<Value = Spec> {
    let grid = (
        5usize..=60,
        5usize..=60,
        // Dyadic resolutions and origins make cell centres exact, so that
        // exact ties (snapping, R = R_ub) occur.
        prop_oneof![1 => Just(0.125), 1 => Just(0.25), 3 => 0.1f64..=0.25],
        prop_oneof![
            1 => Just((0.0, 0.0, 0.0)),
            1 => (-8i32..8, -8i32..8).prop_map(|(x, y)| (x as f64 * 0.25, y as f64 * 0.25, 0.0)),
            3 => (-3.0f64..3.0, -3.0f64..3.0, prop_oneof![3 => Just(0.0), 1 => -PI..PI]),
        ],
        prop_oneof![6 => Just(0u8), 1 => Just(0xFFu8), 1 => Just(100u8)],
        prop::collection::vec(rect_strategy(), 0..8),
        prop::collection::vec((0.0f64..1.0, 0.0f64..1.0), 0..10),
    );
    let walk = (
        (-0.1f64..1.1, -0.1f64..1.1),
        prop::collection::vec((-1.5f64..1.5, 0.0f64..0.5, score_strategy(), 0u16..8, 0.0f64..1.0), 9..150),
        any::<bool>(),
        prop::bool::weighted(0.25),
        prop_oneof![3 => Just(None), 1 => (0.0f64..2.0).prop_map(Some)],
        any::<bool>(),
    );
    let topology = (
        prop::collection::vec((any::<Index>(), any::<Index>()), 0..5),
        prop::collection::vec((-0.1f64..1.1, -0.1f64..1.1, score_strategy(), 0u16..8), 0..3),
        any::<bool>(),
        any::<bool>(),
        prop_oneof![3 => Just(None), 1 => any::<Index>().prop_map(Some)],
        prop::collection::vec((0u64..100, prop::collection::vec(any::<Index>(), 1..6)), 0..=3),
        prop::bool::weighted(0.3),
    );
    (grid, walk, topology, params_strategy()).prop_map(
        |(
            (width, height, resolution, origin, background, rects, unknown),
            (start, steps, through_free, quantize, spatial, ascending_ids),
            (loops, detached, link_detached, priors, robot, lighthouses, duplicate_lighthouse),
            (params, traversability),
        )| Spec {
            width,
            height,
            resolution,
            origin,
            background,
            rects,
            unknown,
            start,
            steps,
            through_free,
            quantize,
            spatial,
            ascending_ids,
            loops,
            detached,
            link_detached,
            priors,
            robot,
            lighthouses,
            duplicate_lighthouse,
            params,
            traversability,
        },
    )
}

fn build(spec: &Spec, strategy: SelectionStrategy) -> PlanningProblem {
    let (w, h, res) = (spec.width, spec.height, spec.resolution);
    let mut cells = vec![spec.background; w * h];
    for r in &spec.rects {
        let x0 = (r.x * w as f64) as usize;
        let y0 = (r.y * h as f64) as usize;
        let x1 = (x0 + (r.w * w as f64).ceil() as usize).min(w);
        let y1 = (y0 + (r.h * h as f64).ceil() as usize).min(h);
        for j in y0..y1 {
            for i in x0..x1 {
                cells[j * w + i] = r.value;
            }
        }
    }
    for &(fx, fy) in &spec.unknown {
        let (i, j) = ((fx * w as f64) as usize, (fy * h as f64) as usize);
        cells[j * w + i] = 0xFF;
    }
    let grid = OccupancyGrid {
        resolution: res,
        origin_x: spec.origin.0,
        origin_y: spec.origin.1,
        origin_yaw: spec.origin.2,
        width: w,
        height: h,
        cells,
    };

    // The walk runs in the grid's metric frame and is mapped to the world.
    let (ext_x, ext_y) = (w as f64 * res, h as f64 * res);
    let raw_free = |x: f64, y: f64| {
        let (i, j) = ((x / res).floor(), (y / res).floor());
        if i < 0.0 || j < 0.0 || i >= w as f64 || j >= h as f64 {
            return false;
        }
        let c = grid.cells[j as usize * w + i as usize];
        c != 0xFF && c < spec.traversability.occupied_threshold
    };
    let clamp = |x: f64, y: f64| (x.clamp(-0.3, ext_x + 0.3), y.clamp(-0.3, ext_y + 0.3));
    let mut p = (spec.start.0 * ext_x, spec.start.1 * ext_y);
    let mut heading = 0.0f64;
    let mut local: Vec<(f64, f64)> = vec![p];
    for &(turn, len, ..) in &spec.steps {
        heading += turn;
        let mut next = p;
        for k in 0..4 {
            let a = heading + k as f64 * PI / 2.0;
            let q = clamp(p.0 + len * a.cos(), p.1 + len * a.sin());
            if !spec.through_free || raw_free(q.0, q.1) {
                next = q;
                heading = a;
                break;
            }
        }
        p = next;
        local.push(p);
    }
    let n = local.len();
    let key_of = |k: usize| if k == 0 { 0 } else { spec.steps[k - 1].3 };
    let score_of = |k: usize| if k == 0 { 0.7 } else { spec.steps[k - 1].2 };
    let z_of = |k: usize| if k == 0 { 0.0 } else { spec.steps[k - 1].4 };
    let id = |k: usize, key: u16| if spec.ascending_ids { 100 + k as u64 } else { key as u64 * 1000 + k as u64 };
    // Positions are passed in grid coordinates (cells).
    let pose = |gx: f64, gy: f64, yaw: f64, zf: f64| {
        let wp = grid.to_world(gx, gy);
        match spec.spatial {
            None => Pose::Planar(Isometry2::new(Vector2::new(wp.x, wp.y), yaw)),
            Some(amp) => Pose::Spatial(Isometry3::from_parts(
                Translation3::new(wp.x, wp.y, amp * zf),
                UnitQuaternion::from_euler_angles(0.2 * zf, -0.1 * zf, yaw),
            )),
        }
    };
    let mut keyframes: Vec<Keyframe> = (0..n)
        .map(|k| Keyframe {
            id: id(k, key_of(k)),
            pose: {
                let (gx, gy) = (local[k].0 / res, local[k].1 / res);
                let (gx, gy) = if spec.quantize { (gx.floor() + 0.5, gy.floor() + 0.5) } else { (gx, gy) };
                pose(gx, gy, 0.3 * k as f64, z_of(k))
            },
            view_score: score_of(k),
        })
        .collect();
    for (d, &(fx, fy, s, key)) in spec.detached.iter().enumerate() {
        keyframes.push(Keyframe {
            id: id(n + d, key),
            pose: pose(fx * w as f64, fy * h as f64, 1.0, 0.5),
            view_score: s,
        });
    }
    let total = keyframes.len();
    let mut edges: Vec<GraphEdge> =
        (1..n).map(|k| GraphEdge::new(k - 1, k, EdgeKind::Odometry)).collect();
    for (a, b) in &spec.loops {
        edges.push(GraphEdge::new(a.index(n), b.index(n), EdgeKind::LoopClosure));
    }
    if spec.priors {
        edges.push(GraphEdge::new(0, 0, EdgeKind::Prior));
        edges.push(GraphEdge::new(n - 1, 0, EdgeKind::Prior));
    }
    if spec.link_detached && spec.detached.len() >= 2 {
        edges.push(GraphEdge::new(n, n + 1, EdgeKind::Odometry));
    }
    let robot = spec.robot.as_ref().map_or(n - 1, |i| i.index(total));
    let mut lighthouses: Vec<Lighthouse> = spec
        .lighthouses
        .iter()
        .map(|(lid, kfs)| Lighthouse { id: *lid, keyframes: kfs.iter().map(|i| i.index(total)).collect() })
        .collect();
    if spec.duplicate_lighthouse && !lighthouses.is_empty() {
        lighthouses.push(Lighthouse { id: lighthouses[0].id + 1000, ..lighthouses[0].clone() });
    }
    let graph = PoseGraph::new(keyframes, edges, robot).expect("indices are in range");
    PlanningProblem {
        graph,
        grid: Some(grid.into()),
        tiles: None,
        factors: None,
        traversability: spec.traversability,
        lighthouses,
        params: PlannerParams { strategy, ..spec.params },
        excluded: Vec::new(),
    }
}

// ---------------------------------------------------------------------------
// Scenarios for the covariance metric (Neighbor D-optimality)
// ---------------------------------------------------------------------------

/// A random information matrix `Ω = s L Lᵀ`: `L` lower triangular with the
/// diagonal `diag` and (unless `diagonal`) the strict lower part `lower`,
/// row by row. The leading 3×3 block is used for SE(2), the whole for SE(3),
/// over g2o's error coordinates `(x, y, θ)` and `(x, y, z, qx, qy, qz)`.
#[derive(Clone, Debug)]
struct InfoSeed {
    diag: [f64; 6],
    lower: [f64; 15],
    diagonal: bool,
    scale: f64,
}

impl InfoSeed {
    fn matrix(&self, dim: usize) -> DMatrix<f64> {
        let mut l = DMatrix::<f64>::zeros(dim, dim);
        let mut k = 0;
        for r in 0..dim {
            for c in 0..r {
                if !self.diagonal {
                    l[(r, c)] = self.lower[k];
                }
                k += 1;
            }
            l[(r, r)] = self.diag[r];
        }
        let m = &l * l.transpose() * self.scale;
        (&m + m.transpose()) * 0.5
    }

    fn information(&self, spatial: bool) -> Information {
        if spatial {
            Information::Spatial(Box::new(Matrix6::from_iterator(self.matrix(6).iter().copied())))
        } else {
            Information::Planar(Matrix3::from_iterator(self.matrix(3).iter().copied()))
        }
    }
}

/// Turns a scenario into one for Neighbor D-optimality: every non-prior
/// edge gets an information matrix, measurements are sometimes off the
/// estimate, priors carry information or not, and `Σ_{r,v}(l)` is random.
#[derive(Clone, Debug)]
struct CovSpec {
    noise: ClosureNoise,
    /// Cycled over the edges.
    information: Vec<InfoSeed>,
    /// Cycled over the edges: the measurement as the estimate composed with
    /// this tangent offset `(x, y, z | θ, rx, ry, rz)`, or (`None`) no
    /// measurement (the estimate itself).
    offsets: Vec<Option<[f64; 6]>>,
    /// Whether the first and the second prior carry information (without,
    /// the prior anchors its keyframe).
    prior_information: [bool; 2],
    /// Drop the information of the edges outside the robot's component,
    /// which the metric must not need.
    strip_outside: bool,
    /// Move the robot to the first detached keyframe, if there is one:
    /// components of one or two keyframes.
    robot_detached: bool,
    /// Add a lighthouse at the robot's keyframe: a candidate with
    /// `Σ_- = 0` (ΔU = 1 exactly, up to rounding).
    robot_lighthouse: bool,
}

fn info_seed_strategy() -> impl Strategy<Value = InfoSeed> {
    (
        prop::array::uniform6(prop_oneof![1 => Just(1.0), 4 => 0.3f64..6.0]),
        prop::array::uniform15(-1.5f64..1.5),
        prop::bool::weighted(0.3),
        prop_oneof![1 => Just(1.0), 1 => 5.0f64..50.0, 1 => 50.0f64..2000.0],
    )
        .prop_map(|(diag, lower, diagonal, scale)| InfoSeed { diag, lower, diagonal, scale })
}

fn closure_noise_strategy() -> impl Strategy<Value = ClosureNoise> {
    let variance = || prop_oneof![1 => Just(0.0025), 4 => (-4.0f64..0.0).prop_map(|e| 10f64.powf(e))];
    let rate = || prop_oneof![1 => Just(0.0), 4 => (-5.0f64..-1.0).prop_map(|e| 10f64.powf(e))];
    (variance(), variance(), rate(), rate()).prop_map(|(t, r, tm, rm)| ClosureNoise {
        translation_variance: t,
        rotation_variance: r,
        translation_variance_per_metre: tm,
        rotation_variance_per_metre: rm,
    })
}

fn cov_strategy() -> impl Strategy<Value = CovSpec> {
    (
        closure_noise_strategy(),
        prop::collection::vec(info_seed_strategy(), 1..6),
        prop_oneof![
            1 => Just(vec![None]),
            3 => prop::collection::vec(
                prop_oneof![1 => Just(None), 3 => prop::array::uniform6(-0.08f64..0.08).prop_map(Some)],
                1..6,
            ),
        ],
        any::<[bool; 2]>(),
        any::<bool>(),
        prop::bool::weighted(0.15),
        prop::bool::weighted(0.3),
    )
        .prop_map(
            |(noise, information, offsets, prior_information, strip_outside, robot_detached, robot_lighthouse)| CovSpec {
                noise,
                information,
                offsets,
                prior_information,
                strip_outside,
                robot_detached,
                robot_lighthouse,
            },
        )
}

/// A planning scenario: the base one, and its decoration for the covariance
/// metric (`None`: the distance metric, edges without information).
#[derive(Clone, Debug)]
struct Scenario {
    spec: Spec,
    cov: Option<CovSpec>,
}

fn neighbor_scenario_strategy() -> impl Strategy<Value = Scenario> {
    (spec_strategy(), cov_strategy()).prop_map(|(spec, cov)| Scenario { spec, cov: Some(cov) })
}

/// `X · Exp(offset)` (to first order).
fn perturbed(x: &Pose, o: &[f64; 6]) -> Pose {
    match x {
        Pose::Planar(p) => Pose::Planar(p * Isometry2::new(Vector2::new(o[0], o[1]), o[3])),
        Pose::Spatial(p) => Pose::Spatial(
            p * Isometry3::from_parts(
                Translation3::new(o[0], o[1], o[2]),
                UnitQuaternion::from_scaled_axis(Vector3::new(o[3], o[4], o[5])),
            ),
        ),
    }
}

fn relative(a: &Pose, b: &Pose) -> Pose {
    match (a, b) {
        (Pose::Planar(a), Pose::Planar(b)) => Pose::Planar(a.inverse() * b),
        (Pose::Spatial(a), Pose::Spatial(b)) => Pose::Spatial(a.inverse() * b),
        _ => unreachable!("the generator never mixes pose kinds"),
    }
}

fn build_scenario(s: &Scenario, strategy: SelectionStrategy) -> PlanningProblem {
    let mut p = build(&s.spec, strategy);
    let Some(cov) = &s.cov else { return p };
    let kfs = p.graph.keyframes().to_vec();
    let spatial = matches!(kfs[0].pose, Pose::Spatial(_));
    let walk = s.spec.steps.len() + 1;
    let robot = if cov.robot_detached && kfs.len() > walk { walk } else { p.graph.robot() };
    let mut edges = p.graph.edges().to_vec();
    let mut priors = 0;
    for (k, e) in edges.iter_mut().enumerate() {
        let informed = if e.kind == EdgeKind::Prior {
            priors += 1;
            cov.prior_information[(priors - 1).min(1)]
        } else {
            true
        };
        if informed {
            e.information = Some(cov.information[k % cov.information.len()].information(spatial));
        }
        if let Some(o) = &cov.offsets[k % cov.offsets.len()] {
            let (xi, xj) = (&kfs[e.from].pose, &kfs[e.to].pose);
            let estimate = if e.kind == EdgeKind::Prior { *xi } else { relative(xi, xj) };
            e.measurement = Some(perturbed(&estimate, o));
        }
    }
    let mut graph = PoseGraph::new(kfs.clone(), edges.clone(), robot).expect("indices are in range");
    if cov.strip_outside {
        let dist = reference_graph_distances(&graph);
        for e in edges.iter_mut().filter(|e| dist[e.from].is_infinite()) {
            e.information = None;
        }
        graph = PoseGraph::new(kfs, edges, robot).expect("indices are in range");
    }
    p.graph = graph;
    if cov.robot_lighthouse {
        p.lighthouses.push(Lighthouse { id: 10_000, keyframes: vec![robot] });
    }
    p.params.metric = MetricKind::NeighborDOptimality;
    // These graphs are small: make the marginals lazy anyway, which the
    // default does from 5,000 keyframes on.
    p.params.marginals = MarginalPolicy::Lazy;
    // The references compute the paper's ratio (Eq. 6).
    p.params.d_optimality_scale = DOptScale::Ratio;
    p.params.closure_noise = cov.noise;
    p
}

// ---------------------------------------------------------------------------
// Independent references
// ---------------------------------------------------------------------------

#[derive(Clone, Copy, PartialEq)]
struct Key(f64, usize);
impl Eq for Key {}
impl Ord for Key {
    fn cmp(&self, other: &Self) -> Ordering {
        // Min-heap on the distance.
        other.0.total_cmp(&self.0).then(other.1.cmp(&self.1))
    }
}
impl PartialOrd for Key {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

/// `l(v_r, v, G)` by O(V²) Dijkstra over the non-prior edges, lengths
/// between 3D positions.
fn reference_graph_distances(g: &PoseGraph) -> Vec<f64> {
    let kfs = g.keyframes();
    let n = kfs.len();
    let mut adj = vec![vec![f64::INFINITY; n]; n];
    for e in g.edges() {
        if e.kind == EdgeKind::Prior || e.from == e.to {
            continue;
        }
        let l = (kfs[e.from].pose.position() - kfs[e.to].pose.position()).norm();
        adj[e.from][e.to] = adj[e.from][e.to].min(l);
        adj[e.to][e.from] = adj[e.to][e.from].min(l);
    }
    let mut dist = vec![f64::INFINITY; n];
    let mut done = vec![false; n];
    dist[g.robot()] = 0.0;
    while let Some(u) =
        (0..n).filter(|&i| !done[i] && dist[i].is_finite()).min_by(|&a, &b| dist[a].total_cmp(&dist[b]))
    {
        done[u] = true;
        for v in 0..n {
            if adj[u][v].is_finite() && dist[u] + adj[u][v] < dist[v] {
                dist[v] = dist[u] + adj[u][v];
            }
        }
    }
    dist
}

/// A candidate as Alg. 1 defines it: source, representative, member indices.
#[derive(Clone, Debug, PartialEq)]
struct RefCandidate {
    source: CandidateSource,
    representative: usize,
    members: Vec<usize>,
}

/// Alg. 1 by brute force: lighthouses (connected keyframes, deduplicated, in
/// order), then every stride-th keyframe in id order that passes line 7,
/// with all connected keyframes within the cluster radius, in id order.
fn reference_candidates(p: &PlanningProblem, dist: &[f64]) -> (Vec<RefCandidate>, Vec<u64>) {
    let kfs = p.graph.keyframes();
    let robot = kfs[p.graph.robot()].pose.planar_position();
    let mut out = Vec::new();
    let mut disconnected = Vec::new();
    for lh in &p.lighthouses {
        let mut members: Vec<usize> = Vec::new();
        for &k in &lh.keyframes {
            if dist[k].is_finite() && !members.contains(&k) {
                members.push(k);
            }
        }
        if members.is_empty() {
            disconnected.push(lh.id);
        } else {
            out.push(RefCandidate { source: CandidateSource::Lighthouse(lh.id), representative: members[0], members });
        }
    }
    let mut order: Vec<usize> = (0..kfs.len()).collect();
    order.sort_by_key(|&i| kfs[i].id);
    let pr = &p.params;
    for (rank, &i) in order.iter().enumerate() {
        if rank % pr.downsample_stride != 0 {
            continue;
        }
        let pi = kfs[i].pose.planar_position();
        if !(dist[i].is_finite()
            && (pi - robot).norm() <= pr.max_euclidean_range
            && kfs[i].view_score >= pr.min_view_score
            && dist[i] >= pr.min_graph_distance)
        {
            continue;
        }
        let members: Vec<usize> = order
            .iter()
            .copied()
            .filter(|&m| dist[m].is_finite() && (kfs[m].pose.planar_position() - pi).norm() <= pr.cluster_radius)
            .collect();
        out.push(RefCandidate { source: CandidateSource::Cluster { seed: i }, representative: i, members });
    }
    (out, disconnected)
}

/// The traversable mask by brute force: obstacles, inflated (when the
/// radius is at least one cell) by every obstacle whose centre is within the
/// radius, and unknown cells unless allowed.
fn reference_blocked(grid: &OccupancyGrid, t: &Traversability) -> Vec<bool> {
    let (w, h) = (grid.width as i64, grid.height as i64);
    let obstacle: Vec<bool> = grid.cells.iter().map(|&c| c != 0xFF && c >= t.occupied_threshold).collect();
    let rc = t.robot_radius / grid.resolution;
    let limit = rc * rc * (1.0 + 1e-9);
    let reach = rc.ceil() as i64 + 1;
    (0..w * h)
        .map(|c| {
            let (i, j) = (c % w, c / w);
            let inflated = if rc >= 1.0 {
                let mut hit = false;
                for dj in -reach..=reach {
                    for di in -reach..=reach {
                        let (a, b) = (i + di, j + dj);
                        if a >= 0 && b >= 0 && a < w && b < h && obstacle[(b * w + a) as usize] {
                            hit |= ((di * di + dj * dj) as f64) <= limit;
                        }
                    }
                }
                hit
            } else {
                obstacle[c as usize]
            };
            inflated || (grid.cells[c as usize] == 0xFF && !t.allow_unknown)
        })
        .collect()
}

/// The anchor by scanning the whole grid: `(cell, offset)`.
fn reference_anchor(grid: &OccupancyGrid, blocked: &[bool], snap: f64, p: Point2) -> Option<(usize, f64)> {
    let (gx, gy) = grid.to_grid(p);
    let (ci, cj) = (gx.floor(), gy.floor());
    if ci >= 0.0 && cj >= 0.0 && ci < grid.width as f64 && cj < grid.height as f64 {
        let c = cj as usize * grid.width + ci as usize;
        if !blocked[c] {
            return Some((c, (grid.cell_centre(c) - p).norm()));
        }
    }
    let r = snap / grid.resolution;
    let mut best: Option<(f64, usize)> = None;
    for (c, _) in blocked.iter().enumerate().filter(|(_, b)| !**b) {
        let (i, j) = ((c % grid.width) as f64, (c / grid.width) as f64);
        let d2 = (i + 0.5 - gx).powi(2) + (j + 0.5 - gy).powi(2);
        if d2 <= r * r && best.is_none_or(|(b, _)| d2 < b) {
            best = Some((d2, c));
        }
    }
    best.map(|(d2, c)| (c, d2.sqrt() * grid.resolution))
}

const MOVES: [(i64, i64); 8] = [(1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1)];

fn free_at(grid: &OccupancyGrid, blocked: &[bool], i: i64, j: i64) -> bool {
    i >= 0
        && j >= 0
        && (i as usize) < grid.width
        && (j as usize) < grid.height
        && !blocked[j as usize * grid.width + i as usize]
}

/// Cell-centre distances from `start` over the 8-connected free cells, no
/// corner cutting, by Dijkstra.
fn reference_grid_distances(grid: &OccupancyGrid, blocked: &[bool], start: usize) -> Vec<f64> {
    let w = grid.width;
    let res = grid.resolution;
    let mut dist = vec![f64::INFINITY; blocked.len()];
    let mut heap = BinaryHeap::new();
    dist[start] = 0.0;
    heap.push(Key(0.0, start));
    while let Some(Key(d, u)) = heap.pop() {
        if d > dist[u] {
            continue;
        }
        let (i, j) = ((u % w) as i64, (u / w) as i64);
        for (di, dj) in MOVES {
            let (a, b) = (i + di, j + dj);
            if !free_at(grid, blocked, a, b) {
                continue;
            }
            let diagonal = di != 0 && dj != 0;
            if diagonal && !(free_at(grid, blocked, i + di, j) && free_at(grid, blocked, i, j + dj)) {
                continue;
            }
            let nd = d + if diagonal { SQRT_2 * res } else { res };
            let v = b as usize * w + a as usize;
            if nd < dist[v] {
                dist[v] = nd;
                heap.push(Key(nd, v));
            }
        }
    }
    dist
}

/// What the references say about one problem.
struct Reference {
    graph_distance: Vec<f64>,
    candidates: Vec<RefCandidate>,
    disconnected_lighthouses: Vec<u64>,
    blocked: Vec<bool>,
    /// `None` when the robot cannot be anchored.
    robot_anchor: Option<(usize, f64)>,
    /// Per candidate: goal anchor, and the unclamped map distance when a
    /// path exists.
    goal_anchor: Vec<Option<(usize, f64)>>,
    map_length: Vec<Option<f64>>,
}

fn reference(p: &PlanningProblem) -> Reference {
    let graph_distance = reference_graph_distances(&p.graph);
    let (candidates, disconnected_lighthouses) = reference_candidates(p, &graph_distance);
    let blocked = reference_blocked(p.grid.as_deref().expect("a map"), &p.traversability);
    let snap = p.traversability.snap_radius;
    let kfs = p.graph.keyframes();
    let robot_anchor = reference_anchor(p.grid.as_deref().expect("a map"), &blocked, snap, kfs[p.graph.robot()].pose.planar_position());
    let grid_distance = robot_anchor.map(|(c, _)| reference_grid_distances(p.grid.as_deref().expect("a map"), &blocked, c));
    let goal_anchor: Vec<_> = candidates
        .iter()
        .map(|c| reference_anchor(p.grid.as_deref().expect("a map"), &blocked, snap, kfs[c.representative].pose.planar_position()))
        .collect();
    let map_length = goal_anchor
        .iter()
        .map(|g| {
            let (_, s_off) = robot_anchor?;
            let (g_cell, g_off) = (*g)?;
            let d = grid_distance.as_ref()?[g_cell];
            d.is_finite().then_some(s_off + d + g_off)
        })
        .collect();
    Reference { graph_distance, candidates, disconnected_lighthouses, blocked, robot_anchor, goal_anchor, map_length }
}

// ---------------------------------------------------------------------------
// Helpers
// ---------------------------------------------------------------------------

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-9 * (1.0 + a.abs().max(b.abs()))
}

fn score_bits(s: &Score) -> [u64; 4] {
    [s.travel.to_bits(), s.probability.to_bits(), s.reduction.to_bits(), s.reward.to_bits()]
}

/// `R_ub` of one candidate against the exhaustive search's (which recovers
/// every exact marginal): bit-identical where the strategy knew the exact
/// bound too — always for the distance metric, and for every candidate it
/// evaluated — and otherwise (Neighbor D-optimality's lazy marginals: a
/// path bound) at least as large, to rounding.
fn check_reported_bound(p: &PlanningProblem, i: usize, a: &CandidateReport, e: &CandidateReport) -> Result<(), TestCaseError> {
    let lazy = p.params.metric == MetricKind::NeighborDOptimality && p.params.marginals != MarginalPolicy::All;
    if !lazy || matches!(a.outcome, CandidateOutcome::Evaluated(_)) {
        prop_assert_eq!(score_bits(&a.upper_bound), score_bits(&e.upper_bound), "candidate {}", i);
    } else {
        let (x, y) = (&a.upper_bound, &e.upper_bound);
        prop_assert_eq!(x.travel.to_bits(), y.travel.to_bits(), "candidate {}: travel {:?} vs {:?}", i, x, y);
        prop_assert_eq!(x.probability.to_bits(), y.probability.to_bits(), "candidate {}: P_LC {:?} vs {:?}", i, x, y);
        prop_assert!(x.reduction >= y.reduction * (1.0 - 1e-9), "candidate {}: path-bound ΔU {} below the exact {}", i, x.reduction, y.reduction);
        prop_assert!(x.reward >= y.reward - 1e-9 * y.reward.abs().max(1.0), "candidate {}: path-bound R_ub {} below the exact {}", i, x.reward, y.reward);
    }
    Ok(())
}

fn evaluated_bits(e: &Evaluated) -> ([u64; 4], u64) {
    (score_bits(&e.score), e.map_distance.to_bits())
}

fn evaluated(r: &CandidateReport) -> Option<&Evaluated> {
    match &r.outcome {
        CandidateOutcome::Evaluated(e) => Some(e),
        _ => None,
    }
}

/// Eq. 9 from scratch: `P_LC` of a candidate at travel `t`.
fn reference_probability(p: &PlanningProblem, c: &Candidate, t: f64) -> f64 {
    let pr = &p.params;
    let miss: f64 = c
        .members
        .iter()
        .map(|m| {
            let l = m.graph_distance + t;
            1.0 - (pr.view_score_gain * m.view_score).tanh() * (-(l * l) / (pr.loop_closure_length_scale.powi(2))).exp()
        })
        .product();
    1.0 - miss
}

/// Eq. 10 from scratch.
fn reference_reward(p: &PlanningProblem, t: f64, probability: f64, reduction: f64) -> f64 {
    -p.params.travel_cost_weight * t + probability * reduction
}

/// Eq. 4 from its documented semantics: `Σ_{r,v}(l)` is diagonal over the
/// tangent `(ρ, φ)`, the closure's own variance plus a rate per metre, on
/// the 2 (SE(2)) or 3 (SE(3)) translation axes and the 1 or 3 rotation axes.
fn reference_closure_noise(n: &ClosureNoise, dim: usize, t: f64) -> Vec<f64> {
    let (translation, rotation) = if dim == 3 { (2, 1) } else { (3, 3) };
    let mut d = vec![n.translation_variance + n.translation_variance_per_metre * t; translation];
    d.extend(std::iter::repeat_n(n.rotation_variance + n.rotation_variance_per_metre * t, rotation));
    d
}

/// Eqs. 5-6 from `Σ_-`, by eigenvalues rather than determinants:
/// `ΔU = det Σ_- / det Σ_+ = det(I + Σ_l^{-1/2} Σ_- Σ_l^{-1/2}) = Π (1 + λ_k)`.
/// Returns `log ΔU` and the smallest `λ_k` relative to the largest (which
/// must not be negative beyond rounding: `Σ_-` is a covariance).
fn reference_neighbor_log_reduction(sigma: &DMatrix<f64>, noise: &[f64]) -> (f64, f64) {
    let dim = sigma.nrows();
    let m = DMatrix::from_fn(dim, dim, |a, b| sigma[(a, b)] / (noise[a] * noise[b]).sqrt());
    let m = (&m + m.transpose()) * 0.5;
    let eig = m.symmetric_eigen().eigenvalues;
    let (lo, hi) = (eig.min(), eig.max());
    (eig.iter().map(|l| l.ln_1p()).sum(), lo / (1.0 + hi.abs()))
}

/// What Neighbor D-optimality is measured against, for one problem: the
/// recovered `Σ_-` of every representative (their relative covariances
/// through the public API) and, independently of them, the linearized
/// graph for the full-graph determinant ratio
/// `log det(Λ + ΔΛ) − log det Λ`, which equals `log ΔU` exactly (matrix
/// determinant lemma, as `uncertainty.rs` documents).
struct NeighborReference<'g> {
    metric: NeighborDOptimality<'g>,
    lin: Linearization,
    log_det: f64,
    noise: ClosureNoise,
}

impl<'g> NeighborReference<'g> {
    fn new(p: &'g PlanningProblem, reference: &Reference, d: &Decision) -> Result<Self, TestCaseError> {
        let in_component: Vec<bool> = reference.graph_distance.iter().map(|l| l.is_finite()).collect();
        let reps: Vec<usize> = d.candidates.iter().map(|c| c.candidate.representative).collect();
        let noise = p.params.closure_noise;
        let fail = |what: &str, e: &dyn std::fmt::Debug| TestCaseError::fail(format!("{what}: {e:?}"));
        let metric = NeighborDOptimality::new(&p.graph, &in_component, &reps, noise).map_err(|e| fail("Σ_-", &e))?;
        let lin = Linearization::new(&p.graph, &in_component).map_err(|e| fail("linearization", &e))?;
        let log_det = lin.factor().map_err(|e| fail("factor", &e))?.log_det();
        Ok(Self { metric, lin, log_det, noise })
    }

    /// `Σ_-` of a representative, checked symmetric and positive
    /// semidefinite, and `log ΔU` from it at travel `t`.
    fn log_reduction(&self, v: usize, t: f64) -> Result<f64, TestCaseError> {
        let sigma = self.metric.relative_covariance(v);
        prop_assert!(sigma.is_some(), "Σ_- of representative {} not recovered", v);
        let sigma = sigma.unwrap();
        prop_assert!(sigma.iter().all(|x| x.is_finite()), "Σ_- of {} not finite: {}", v, sigma);
        prop_assert_eq!(sigma, &sigma.transpose(), "Σ_- of {} not symmetric", v);
        let noise = reference_closure_noise(&self.noise, sigma.nrows(), t);
        let (log, lowest) = reference_neighbor_log_reduction(sigma, &noise);
        prop_assert!(lowest >= -1e-6, "Σ_- of {} not PSD (relative eigenvalue {}): {}", v, lowest, sigma);
        Ok(log.max(0.0))
    }

    /// `log det(Λ + ΔΛ) − log det Λ` for the hypothetical closure between
    /// the robot and `v` at travel `t`, by a second sparse factorization.
    fn full_graph_log_gain(&self, p: &PlanningProblem, v: usize, t: f64) -> Result<f64, TestCaseError> {
        let noise = reference_closure_noise(&self.noise, self.lin.dim, t);
        let closure = closure_factor(&p.graph, &self.lin, p.graph.robot(), v, &noise);
        log_det_gain_sparse(&self.lin, self.log_det, &closure)
            .map_err(|e| TestCaseError::fail(format!("full-graph factorization: {e:?}")))
    }
}

/// `|a - b|` within `tol` relative to `1 + max(|a|, |b|)`.
fn near(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * (1.0 + a.abs().max(b.abs()))
}

/// One score (`R_ub` at `d` or `R` at `l_M`) against Eq. 9, Eq. 10 and the
/// metric's own reference: Eq. 8 for the distance metric; for Neighbor
/// D-optimality `ΔU >= 1` and Eqs. 5-6 from `Σ_-`.
fn check_score(
    p: &PlanningProblem,
    neighbor: Option<&NeighborReference>,
    i: usize,
    c: &Candidate,
    s: &Score,
) -> Result<(), TestCaseError> {
    let prob = reference_probability(p, c, s.travel);
    prop_assert!(close(s.probability, prob), "candidate {}: P_LC {:?} vs Eq. 9 {}", i, s, prob);
    let du = match neighbor {
        None => {
            let du = (c.graph_distance - s.travel).max(0.0);
            prop_assert!(close(s.reduction, du), "candidate {}: ΔU {:?} vs Eq. 8 {}", i, s, du);
            du
        }
        Some(n) => {
            prop_assert!(s.reduction >= 1.0, "candidate {}: ΔU = {} < 1 at {} m", i, s.reduction, s.travel);
            let want = n.log_reduction(c.representative, s.travel)?;
            if s.reduction < f64::MAX {
                prop_assert!(near(s.reduction.ln(), want, 1e-7),
                    "candidate {}: log ΔU {} vs Eqs. 5-6 {} at {} m", i, s.reduction.ln(), want, s.travel);
            } else {
                prop_assert!(want >= f64::MAX.ln() * (1.0 - 1e-7), "candidate {}: ΔU saturated, log ΔU = {}", i, want);
            }
            s.reduction
        }
    };
    let r = reference_reward(p, s.travel, prob, du);
    prop_assert!(close(s.reward, r), "candidate {}: R {:?} vs Eq. 10 {}", i, s, r);
    Ok(())
}

/// Builds and plans; planning must not fail (with the covariance metric,
/// every edge in the robot's component carries information).
fn run(s: &Scenario, strategy: SelectionStrategy) -> Result<(PlanningProblem, Decision), TestCaseError> {
    let p = build_scenario(s, strategy);
    match compute_target(&p) {
        Ok(d) => Ok((p, d)),
        Err(e) => Err(TestCaseError::fail(format!("compute_target failed ({:?}): {e} ({e:?})", p.params.metric))),
    }
}

/// `cases` per property unless `PROPTEST_CASES` is set (for longer soaks).
fn config(cases: u32) -> ProptestConfig {
    let base = ProptestConfig::default();
    let cases = if std::env::var_os("PROPTEST_CASES").is_some() { base.cases } else { cases };
    // No regression files: this suite owns only this one source file.
    ProptestConfig { cases, failure_persistence: None, max_shrink_iters: 4096, ..base }
}

// ---------------------------------------------------------------------------
// Properties
// ---------------------------------------------------------------------------

/// Property 1: branch and bound and exhaustive search agree.
fn check_strategies_agree(s: &Scenario) -> Result<(), TestCaseError> {
    let (problem, bnb) = run(s, SelectionStrategy::BranchAndBound)?;
    let (_, exh) = run(s, SelectionStrategy::Exhaustive)?;
    let reference = reference(&problem);

    prop_assert_eq!(bnb.target, exh.target, "different targets");
    prop_assert_eq!(bnb.candidates.len(), exh.candidates.len());
    for (i, (b, e)) in bnb.candidates.iter().zip(&exh.candidates).enumerate() {
        prop_assert_eq!(&b.candidate, &e.candidate);
        check_reported_bound(&problem, i, b, e)?;
    }
    prop_assert_eq!(&bnb.path, &exh.path);
    prop_assert_eq!(&bnb.disconnected_keyframes, &exh.disconnected_keyframes);
    prop_assert_eq!(&bnb.disconnected_lighthouses, &exh.disconnected_lighthouses);
    prop_assert_eq!(bnb.statistics.candidate_count, exh.candidates.len());
    prop_assert_eq!(exh.statistics.candidate_count, exh.candidates.len());

    // The target's reward and map distance are bit-identical.
    match (bnb.target(), exh.target()) {
        (Some((_, b)), Some((_, e))) => prop_assert_eq!(evaluated_bits(b), evaluated_bits(e)),
        (None, None) => prop_assert!(bnb.target.is_err(), "a target index without an evaluation"),
        _ => prop_assert!(false, "one strategy has an evaluated target, the other not"),
    }

    // Outcome by outcome: what branch and bound evaluated equals the
    // exhaustive evaluation; what it pruned could not have won.
    let best = exh.target().map(|(_, e)| e.score.reward);
    for (i, (b, e)) in bnb.candidates.iter().zip(&exh.candidates).enumerate() {
        match &b.outcome {
            CandidateOutcome::Evaluated(be) => {
                let ee = evaluated(e);
                prop_assert!(ee.is_some(), "candidate {} evaluated only by branch and bound", i);
                prop_assert_eq!(evaluated_bits(be), evaluated_bits(ee.unwrap()));
            }
            CandidateOutcome::Unreachable => {
                prop_assert_eq!(&e.outcome, &CandidateOutcome::Unreachable, "candidate {}", i);
            }
            CandidateOutcome::Excluded => prop_assert!(false, "candidate {} excluded without an exclusion", i),
            CandidateOutcome::Pruned => {
                let r = best.expect("pruning needs a best reward");
                prop_assert!(b.upper_bound.reward < r, "candidate {} pruned with R_ub {} >= R* {}", i, b.upper_bound.reward, r);
            }
        }
        if let Some(r) = best
            && b.upper_bound.reward >= r
        {
            prop_assert!(b.outcome != CandidateOutcome::Pruned, "candidate {} could tie but was pruned", i);
        }
    }

    // A* calls: one per visited candidate whose goal anchors, none when the
    // robot itself cannot be anchored.
    let expected_calls = |d: &Decision| -> u32 {
        if reference.robot_anchor.is_none() {
            return 0;
        }
        d.candidates
            .iter()
            .zip(&reference.goal_anchor)
            .filter(|(c, g)| c.outcome != CandidateOutcome::Pruned && g.is_some())
            .count() as u32
    };
    prop_assert_eq!(exh.statistics.astar_calls, expected_calls(&exh), "exhaustive A* calls");
    prop_assert_eq!(bnb.statistics.astar_calls, expected_calls(&bnb), "branch and bound A* calls");
    prop_assert!(bnb.statistics.astar_calls <= exh.statistics.astar_calls);
    prop_assert!(bnb.statistics.cells_expanded <= exh.statistics.cells_expanded);
    Ok(())
}

/// Property 1b: the Dijkstra sweep and incremental branch and bound choose
/// exactly what exhaustive search chooses, with bit-identical numbers, and
/// whatever they left unevaluated could not have won.
fn check_sweep_agrees(s: &Scenario) -> Result<(), TestCaseError> {
    check_agrees_with_exhaustive(s, SelectionStrategy::DijkstraSweep)?;
    check_agrees_with_exhaustive(s, SelectionStrategy::IncrementalBranchAndBound)
}

fn check_agrees_with_exhaustive(s: &Scenario, strategy: SelectionStrategy) -> Result<(), TestCaseError> {
    let (problem, sweep) = run(s, strategy)?;
    let (_, exh) = run(s, SelectionStrategy::Exhaustive)?;
    prop_assert_eq!(sweep.target, exh.target, "different targets");
    match (sweep.target(), exh.target()) {
        (Some((_, a)), Some((_, e))) => prop_assert_eq!(evaluated_bits(a), evaluated_bits(e)),
        (None, None) => prop_assert!(sweep.target.is_err(), "a target index without an evaluation"),
        _ => prop_assert!(false, "one strategy has an evaluated target, the other not"),
    }
    // Equally short paths may differ (the shared tree breaks ties its own
    // way); their lengths may not.
    let polyline = |p: &[Point2]| p.windows(2).map(|w| (w[1] - w[0]).norm()).sum::<f64>();
    prop_assert!(
        sweep.path == exh.path || (polyline(&sweep.path) - polyline(&exh.path)).abs() <= 1e-9 * polyline(&exh.path).max(1.0),
        "paths {:?} vs {:?}", sweep.path, exh.path
    );
    prop_assert_eq!(sweep.path.first(), exh.path.first());
    prop_assert_eq!(sweep.path.last(), exh.path.last());
    let best = exh.target.ok().and_then(|i| evaluated(&exh.candidates[i]).map(|e| (i, e.score.reward)));
    for (i, (a, e)) in sweep.candidates.iter().zip(&exh.candidates).enumerate() {
        prop_assert_eq!(&a.candidate, &e.candidate);
        check_reported_bound(&problem, i, a, e)?;
        match &a.outcome {
            CandidateOutcome::Evaluated(ae) => {
                let ee = evaluated(e);
                prop_assert!(ee.is_some(), "candidate {} reached only by the sweep", i);
                prop_assert_eq!(evaluated_bits(ae), evaluated_bits(ee.unwrap()), "candidate {}", i);
            }
            CandidateOutcome::Unreachable => {
                prop_assert_eq!(&e.outcome, &CandidateOutcome::Unreachable, "candidate {}", i);
            }
            CandidateOutcome::Excluded => prop_assert!(false, "candidate {} excluded without an exclusion", i),
            CandidateOutcome::Pruned => {
                let (b, r) = best.expect("stopping early needs a best reward");
                if let Some(ee) = evaluated(e) {
                    let r_i = ee.score.reward;
                    prop_assert!(r_i < r || (r_i == r && i > b), "candidate {} left unreached with R {} vs R* {}", i, r_i, r);
                }
            }
        }
    }
    if strategy == SelectionStrategy::DijkstraSweep {
        // No A* at all: the sweep's own parents give the path.
        prop_assert_eq!(sweep.statistics.astar_calls, 0);
    } else {
        // The same candidates as branch and bound are probed, or fewer.
        let (_, bnb) = run(s, SelectionStrategy::BranchAndBound)?;
        prop_assert!(sweep.statistics.astar_calls <= bnb.statistics.astar_calls);
    }
    Ok(())
}

/// Property 2: every evaluated candidate obeys the bound and the ranges, and
/// its numbers are those of Eq. 9 / Eq. 10 at the reference map distance.
fn check_candidate_scores(s: &Scenario) -> Result<(), TestCaseError> {
    // Every marginal up front: every candidate's R_ub is then the exact one
    // the paper's equations give (lazily, a candidate that no search needed
    // keeps its path bound, checked in `check_reported_bound`).
    let mut problem = build_scenario(s, SelectionStrategy::Exhaustive);
    problem.params.marginals = MarginalPolicy::All;
    let exh = compute_target(&problem)
        .map_err(|e| TestCaseError::fail(format!("compute_target failed ({:?}): {e} ({e:?})", problem.params.metric)))?;
    let reference = reference(&problem);
    prop_assert_eq!(exh.candidates.len(), reference.candidates.len());

    match exh.target {
        Err(NoTargetReason::NoCandidates) => prop_assert!(exh.candidates.is_empty()),
        Err(NoTargetReason::RobotBlocked) => {
            prop_assert!(!exh.candidates.is_empty());
            prop_assert!(reference.robot_anchor.is_none(), "robot reported blocked but anchors");
        }
        _ => {
            prop_assert!(!exh.candidates.is_empty());
            prop_assert!(reference.robot_anchor.is_some(), "robot cannot be anchored, yet searches ran");
        }
    }

    // The covariance metric's references (nothing to score without
    // candidates: then the planner never builds the metric).
    let neighbor = match problem.params.metric {
        MetricKind::NeighborDOptimality if !exh.candidates.is_empty() => {
            Some(NeighborReference::new(&problem, &reference, &exh)?)
        }
        _ => None,
    };

    // The distance metric keeps `ΔU(l_M) <= ΔU(d)` and `R <= R_ub` exactly
    // (l_M is clamped to d). Neighbor D-optimality's ΔU comes from
    // log-determinants, which rounding does not keep monotone in travel
    // (ΔU(d) = 1 exactly beside ΔU(l_M) = 1 + 2 ulp when Σ_- vanishes, or
    // an l_M 1 ulp above d giving a ΔU a few ulps above ΔU(d)), so there
    // these two inequalities hold to a relative 1e-12.
    let slack = if neighbor.is_some() { 1e-12 } else { 0.0 };

    let mut best: Option<(usize, f64)> = None;
    for (i, report) in exh.candidates.iter().enumerate() {
        let c = &report.candidate;
        let ub = &report.upper_bound;
        for x in [ub.travel, ub.probability, ub.reduction, ub.reward, c.euclidean_distance, c.graph_distance] {
            prop_assert!(x.is_finite(), "candidate {}: non-finite bound {:?}", i, ub);
        }
        prop_assert_eq!(ub.travel.to_bits(), c.euclidean_distance.to_bits());
        prop_assert!((0.0..=1.0).contains(&ub.probability), "candidate {}: P_LC(d) = {}", i, ub.probability);
        prop_assert!(ub.reduction >= 0.0, "candidate {}: ΔU(d) = {}", i, ub.reduction);
        check_score(&problem, neighbor.as_ref(), i, c, ub)?;
        if let Some(n) = &neighbor {
            if c.representative == problem.graph.robot() {
                // A closure of the robot with itself constrains nothing:
                // Σ_- = 0, ΔU = 1 (up to the rounding of Σ_-).
                prop_assert!(ub.reduction.ln() <= 1e-6, "candidate {} at the robot: ΔU(d) = {}", i, ub.reduction);
            } else if ub.reduction < f64::MAX && (i == 0 || i + 1 == exh.candidates.len() || exh.target == Ok(i)) {
                // ΔU is the full-graph determinant ratio (the relative
                // covariance enters only through it; travel only through
                // Σ_l, checked above). One sparse factorization each, so
                // only for the first and last candidates and τ*.
                let gain = n.full_graph_log_gain(&problem, c.representative, ub.travel)?;
                prop_assert!(near(ub.reduction.ln(), gain, 1e-6),
                    "candidate {}: log ΔU(d) {} vs full-graph log det ratio {}", i, ub.reduction.ln(), gain);
            }
        }

        match (&report.outcome, reference.map_length[i]) {
            (CandidateOutcome::Pruned, _) => prop_assert!(false, "exhaustive search pruned candidate {}", i),
            (CandidateOutcome::Excluded, _) => prop_assert!(false, "candidate {} excluded without an exclusion", i),
            (CandidateOutcome::Unreachable, None) => {}
            (CandidateOutcome::Unreachable, Some(l)) => {
                prop_assert!(false, "candidate {} unreachable, reference path of {} m", i, l)
            }
            (CandidateOutcome::Evaluated(e), None) => {
                prop_assert!(false, "candidate {} evaluated at {} m, reference has no path", i, e.map_distance)
            }
            (CandidateOutcome::Evaluated(e), Some(l)) => {
                let s = &e.score;
                for x in [e.map_distance, s.travel, s.probability, s.reduction, s.reward] {
                    prop_assert!(x.is_finite(), "candidate {}: non-finite evaluation {:?}", i, e);
                }
                prop_assert!(ub.reward >= s.reward - slack * ub.reward.abs().max(s.reward.abs()),
                    "candidate {}: R_ub {} < R {}", i, ub.reward, s.reward);
                prop_assert!(e.map_distance >= c.euclidean_distance, "candidate {}: l_M < d", i);
                // The unclamped path is never shorter than the straight line
                // (beyond rounding), so the clamp only absorbs rounding.
                prop_assert!(l >= c.euclidean_distance * (1.0 - 1e-12) - 1e-12,
                    "candidate {}: reference path {} shorter than d {}", i, l, c.euclidean_distance);
                prop_assert!(close(e.map_distance, l.max(c.euclidean_distance)),
                    "candidate {}: l_M {} vs reference {}", i, e.map_distance, l);
                prop_assert_eq!(s.travel.to_bits(), e.map_distance.to_bits());
                prop_assert!((0.0..=1.0).contains(&s.probability), "candidate {}: P_LC(l_M) = {}", i, s.probability);
                prop_assert!(s.reduction >= 0.0, "candidate {}: ΔU(l_M) = {}", i, s.reduction);
                // Both factors of P_LC ΔU are non-increasing in travel.
                prop_assert!(s.probability <= ub.probability,
                    "candidate {}: P_LC(l_M) {} > P_LC(d) {}", i, s.probability, ub.probability);
                prop_assert!(s.reduction <= ub.reduction * (1.0 + slack),
                    "candidate {}: ΔU(l_M) {} > ΔU(d) {} (l_M {} >= d {})",
                    i, s.reduction, ub.reduction, e.map_distance, c.euclidean_distance);
                check_score(&problem, neighbor.as_ref(), i, c, s)?;
                if let Some(n) = &neighbor {
                    // Where Σ_l grows enough over the extra travel to change
                    // ΔU visibly, ΔU falls strictly.
                    let (at_d, at_l) = (
                        n.log_reduction(c.representative, ub.travel)?,
                        n.log_reduction(c.representative, s.travel)?,
                    );
                    if at_d - at_l > 1e-8 * (1.0 + at_d) {
                        prop_assert!(s.reduction < ub.reduction,
                            "candidate {}: ΔU(l_M) {} not below ΔU(d) {} (expected log ΔU {} -> {})",
                            i, s.reduction, ub.reduction, at_d, at_l);
                    }
                }
                if best.is_none_or(|(_, b)| s.reward > b) {
                    best = Some((i, s.reward));
                }
            }
        }
    }
    // τ* is the arg max of R, ties to the lowest index.
    match best {
        Some((i, _)) => prop_assert_eq!(exh.target, Ok(i)),
        None => prop_assert!(exh.target.is_err()),
    }
    if exh.target == Err(NoTargetReason::NoneReachable) {
        prop_assert!(best.is_none());
    }
    Ok(())
}

/// Property 3: candidates are Alg. 1's, their members are connected, and no
/// disconnected keyframe takes part.
fn check_candidates(s: &Scenario) -> Result<(), TestCaseError> {
    let (problem, d) = run(s, SelectionStrategy::BranchAndBound)?;
    let reference = reference(&problem);
    let kfs = problem.graph.keyframes();
    let robot = kfs[problem.graph.robot()].pose.planar_position();
    let disconnected: Vec<usize> =
        (0..kfs.len()).filter(|&i| reference.graph_distance[i].is_infinite()).collect();
    prop_assert_eq!(&d.disconnected_keyframes, &disconnected);
    prop_assert_eq!(&d.disconnected_lighthouses, &reference.disconnected_lighthouses);

    let got: Vec<RefCandidate> = d
        .candidates
        .iter()
        .map(|r| RefCandidate {
            source: r.candidate.source,
            representative: r.candidate.representative,
            members: r.candidate.members.iter().map(|m| m.keyframe).collect(),
        })
        .collect();
    prop_assert_eq!(&got, &reference.candidates, "Alg. 1 differs from the brute-force reference");

    for (i, r) in d.candidates.iter().enumerate() {
        let c = &r.candidate;
        let rep = c.representative;
        prop_assert!(rep < kfs.len());
        prop_assert!(!disconnected.contains(&rep), "candidate {}: disconnected representative {}", i, rep);
        prop_assert!(c.graph_distance.is_finite());
        prop_assert!(close(c.graph_distance, reference.graph_distance[rep]),
            "candidate {}: l_G {} vs reference {}", i, c.graph_distance, reference.graph_distance[rep]);
        prop_assert_eq!(c.position, kfs[rep].pose.planar_position());
        prop_assert_eq!(c.yaw.to_bits(), kfs[rep].pose.yaw().to_bits());
        prop_assert!(close(c.euclidean_distance, (c.position - robot).norm()));
        prop_assert!(!c.members.is_empty(), "candidate {} has no members", i);
        prop_assert!(c.members.iter().any(|m| m.keyframe == rep), "candidate {}: representative not a member", i);
        for m in &c.members {
            prop_assert!(m.graph_distance.is_finite(), "candidate {}: member {} not connected", i, m.keyframe);
            prop_assert!(!disconnected.contains(&m.keyframe));
            prop_assert!(close(m.graph_distance, reference.graph_distance[m.keyframe]),
                "member {}: l_G {} vs reference {}", m.keyframe, m.graph_distance, reference.graph_distance[m.keyframe]);
            prop_assert_eq!(m.view_score.to_bits(), kfs[m.keyframe].view_score.to_bits());
        }
        if let CandidateSource::Cluster { seed } = c.source {
            prop_assert_eq!(seed, rep);
            for m in &c.members {
                let dm = (kfs[m.keyframe].pose.planar_position() - c.position).norm();
                prop_assert!(dm <= problem.params.cluster_radius);
            }
        }
    }
    Ok(())
}

/// Property: excluding the discs around some candidates (the target's,
/// and every third one's) gives, under every strategy, the target the
/// exhaustive plan without exclusions ranks best among the others (its
/// evaluation bit for bit, ties to the lower index), marks exactly the
/// candidates inside the discs excluded, and keeps every other candidate's
/// bound.
fn check_exclusion(s: &Scenario, strategy: SelectionStrategy) -> Result<(), TestCaseError> {
    let (mut problem, exh) = run(s, SelectionStrategy::Exhaustive)?;
    let Ok(target) = exh.target else { return Ok(()) };
    let radius = 0.25;
    let mut areas = vec![ExcludedArea { center: exh.candidates[target].candidate.position, radius }];
    areas.extend(exh.candidates.iter().step_by(3).map(|c| ExcludedArea { center: c.candidate.position, radius }));
    let inside = |c: &CandidateReport| areas.iter().any(|a| a.contains(c.candidate.position));
    let expected = exh
        .candidates
        .iter()
        .enumerate()
        .filter(|(_, c)| !inside(c))
        .filter_map(|(i, c)| evaluated(c).map(|e| (i, e)))
        .fold(None::<(usize, &Evaluated)>, |best, (i, e)| match best {
            Some((_, b)) if b.score.reward >= e.score.reward => best,
            _ => Some((i, e)),
        });
    problem.params.strategy = strategy;
    problem.excluded = areas.clone();
    let d = compute_target(&problem).map_err(|e| TestCaseError::fail(format!("{e}")))?;
    prop_assert_eq!(d.candidates.len(), exh.candidates.len());
    prop_assert_eq!(d.statistics.candidate_count, exh.candidates.len());
    for (i, (a, e)) in d.candidates.iter().zip(&exh.candidates).enumerate() {
        prop_assert_eq!(&a.candidate, &e.candidate);
        prop_assert_eq!(score_bits(&a.upper_bound), score_bits(&e.upper_bound), "candidate {}", i);
        prop_assert_eq!(a.outcome == CandidateOutcome::Excluded, inside(e), "candidate {}", i);
    }
    match expected {
        Some((i, e)) => {
            prop_assert_eq!(d.target, Ok(i));
            let (_, got) = d.target().expect("an evaluated target");
            prop_assert_eq!(evaluated_bits(got), evaluated_bits(e));
        }
        None if exh.candidates.iter().all(inside) => prop_assert_eq!(d.target, Err(NoTargetReason::AllExcluded)),
        None => prop_assert_eq!(d.target, Err(NoTargetReason::NoneReachable)),
    }
    Ok(())
}

/// Property 4: the path runs from the robot to the target along free cells,
/// and its length is the target's map distance.
fn check_path(s: &Scenario) -> Result<(), TestCaseError> {
    let (problem, d) = run(s, SelectionStrategy::BranchAndBound)?;
    let reference = reference(&problem);
    let Some((report, e)) = d.target() else {
        prop_assert!(d.path.is_empty(), "a path without a target");
        prop_assert!(d.target.is_err());
        return Ok(());
    };
    let grid = problem.grid.as_deref().expect("a map");
    let robot = problem.graph.keyframes()[problem.graph.robot()].pose.planar_position();
    let path = &d.path;
    prop_assert!(path.len() >= 2 || (path.len() == 1 && robot == report.candidate.position));
    prop_assert_eq!(path[0], robot, "path does not start at the robot");
    prop_assert_eq!(*path.last().unwrap(), report.candidate.position, "path does not end at the target");
    prop_assert!(path.windows(2).all(|w| w[0] != w[1]), "repeated waypoint");
    if path.len() == 1 {
        // Robot and target at the same point: nothing to travel.
        prop_assert!(close(e.map_distance, 0.0), "single waypoint but l_M = {}", e.map_distance);
        return Ok(());
    }

    let length: f64 = path.windows(2).map(|w| (w[1] - w[0]).norm()).sum();
    prop_assert!(length <= e.map_distance + 1e-9, "polyline {} m longer than l_M {} m", length, e.map_distance);
    prop_assert!(close(length, e.map_distance), "polyline {} m vs l_M {} m", length, e.map_distance);

    // The first and last segments join the exact points to their anchor
    // cells; everything between is cell centres joined by straight or
    // diagonal runs through free cells, never cutting a blocked corner.
    let (s_cell, _) = reference.robot_anchor.expect("a target implies an anchored robot");
    let target_index = d.target.unwrap();
    let (g_cell, _) = reference.goal_anchor[target_index].expect("a target implies an anchored goal");
    // The robot or goal point is dropped from the cell chain unless it
    // coincides with its anchor's centre (then the waypoints were
    // deduplicated and the point stands for the centre).
    let centre = |c: usize| ((c % grid.width) as i64, (c / grid.width) as i64);
    let mut inner: &[Point2] = path;
    if inner[0] != grid.cell_centre(s_cell) {
        inner = &inner[1..];
    }
    if inner.last() != Some(&grid.cell_centre(g_cell)) {
        prop_assert!(!inner.is_empty());
        inner = &inner[..inner.len() - 1];
    }
    let mut chain: Vec<(i64, i64)> = Vec::new();
    for q in inner {
        let (gx, gy) = grid.to_grid(*q);
        let (i, j) = ((gx - 0.5).round(), (gy - 0.5).round());
        prop_assert!((gx - 0.5 - i).abs() < 1e-6 && (gy - 0.5 - j).abs() < 1e-6, "waypoint {:?} is no cell centre", q);
        chain.push((i as i64, j as i64));
    }
    prop_assert_eq!(chain.first().copied(), Some(centre(s_cell)), "first cell is not the robot's anchor");
    prop_assert_eq!(chain.last().copied(), Some(centre(g_cell)), "last cell is not the goal's anchor");
    for w in chain.windows(2) {
        let ((i0, j0), (i1, j1)) = (w[0], w[1]);
        let (di, dj) = (i1 - i0, j1 - j0);
        prop_assert!(di == 0 || dj == 0 || di.abs() == dj.abs(), "segment {:?} is not a grid run", w);
        let steps = di.abs().max(dj.abs());
        let (si, sj) = (di.signum(), dj.signum());
        for k in 0..=steps {
            let (i, j) = (i0 + k * si, j0 + k * sj);
            prop_assert!(free_at(grid, &reference.blocked, i, j), "path crosses blocked cell ({}, {})", i, j);
            if k < steps && si != 0 && sj != 0 {
                prop_assert!(
                    free_at(grid, &reference.blocked, i + si, j) && free_at(grid, &reference.blocked, i, j + sj),
                    "path cuts a corner at ({}, {})",
                    i,
                    j
                );
            }
        }
    }
    Ok(())
}

/// Property 1, on Alg. 2 alone: random bounds and rewards from a small set
/// of values, so that ties (between rewards, and between a bound and the
/// best reward) are common.
fn check_select(ub: &[i8], gap: &[Option<u8>]) -> Result<(), TestCaseError> {
    let bounds: Vec<f64> = ub.iter().map(|&u| u as f64 * 0.5).collect();
    let rewards: Vec<Option<f64>> = bounds.iter().zip(gap).map(|(&u, g)| g.map(|g| u - g as f64 * 0.5)).collect();
    let mut runs = Vec::new();
    for strategy in [SelectionStrategy::BranchAndBound, SelectionStrategy::Exhaustive] {
        let mut visited = Vec::new();
        let sel = select(strategy, &bounds, |i| {
            visited.push(i);
            rewards[i].map(|reward| Evaluation { reward, summary: reward, payload: i })
        });
        let mut once = visited.clone();
        once.sort_unstable();
        once.dedup();
        prop_assert_eq!(once.len(), visited.len(), "a candidate evaluated twice");
        if let Some((i, payload)) = &sel.best {
            prop_assert_eq!(i, payload, "payload of another candidate");
        }
        runs.push((sel, visited));
    }
    let (bnb, bnb_visited) = &runs[0];
    let (exh, exh_visited) = &runs[1];
    prop_assert_eq!(exh_visited, &(0..bounds.len()).collect::<Vec<_>>());
    prop_assert!(bnb_visited.len() <= exh_visited.len());
    let mut expected: Option<(usize, f64)> = None;
    for (i, r) in rewards.iter().enumerate() {
        if let Some(r) = *r
            && expected.is_none_or(|(_, b)| r > b)
        {
            expected = Some((i, r));
        }
    }
    prop_assert_eq!(bnb.best.as_ref().map(|b| b.0), expected.map(|e| e.0));
    prop_assert_eq!(exh.best.as_ref().map(|b| b.0), expected.map(|e| e.0));
    for i in 0..bounds.len() {
        let want = match rewards[i] {
            Some(r) => CandidateOutcome::Evaluated(r),
            None => CandidateOutcome::Unreachable,
        };
        prop_assert_eq!(&exh.outcomes[i], &want);
        match &bnb.outcomes[i] {
            CandidateOutcome::Pruned => {
                prop_assert!(!bnb_visited.contains(&i));
                let best = expected.expect("pruning needs a best reward").1;
                prop_assert!(bounds[i] < best, "pruned {} with R_ub {} >= R* {}", i, bounds[i], best);
            }
            other => {
                prop_assert!(bnb_visited.contains(&i));
                prop_assert_eq!(other, &want);
            }
        }
    }
    Ok(())
}

/// Property 5: the traversable mask and the anchors of random points (on
/// and off the grid) match the brute-force references.
fn check_mask_and_anchors(spec: &Spec, points: &[(f64, f64)]) -> Result<(), TestCaseError> {
    let problem = build(spec, SelectionStrategy::BranchAndBound);
    let (grid, t) = (problem.grid.as_deref().expect("a map"), &problem.traversability);
    let blocked = reference_blocked(grid, t);
    let free = TraversableGrid::new(grid, t);
    for (c, &b) in blocked.iter().enumerate() {
        prop_assert_eq!(free.is_blocked(c), b, "cell ({}, {})", c % grid.width, c / grid.width);
    }
    let search = MapDistance::new(grid, &free, t.snap_radius);
    let mut queries: Vec<Point2> =
        points.iter().map(|&(fx, fy)| grid.to_world(fx * grid.width as f64, fy * grid.height as f64)).collect();
    // Cell centres and corners are where ties and boundaries are exact.
    queries.extend(points.iter().flat_map(|&(fx, fy)| {
        let (i, j) = ((fx * grid.width as f64).floor(), (fy * grid.height as f64).floor());
        [grid.to_world(i + 0.5, j + 0.5), grid.to_world(i, j)]
    }));
    for q in queries {
        let got = search.anchor(q).map(|a| (a.cell, a.offset));
        let want = reference_anchor(grid, &blocked, t.snap_radius, q);
        match (got, want) {
            (Some((gc, go)), Some((wc, wo))) => {
                prop_assert_eq!(gc, wc, "anchor cell of {:?}", q);
                prop_assert!(close(go, wo), "anchor offset of {:?}: {} vs {}", q, go, wo);
                prop_assert!(!blocked[gc], "anchored to a blocked cell");
                // Its own cell (offset at most half a cell diagonal) or a
                // free cell within the snap radius.
                prop_assert!(go <= t.snap_radius.max(grid.resolution * SQRT_2 / 2.0) + 1e-9);
            }
            (None, None) => {}
            _ => prop_assert!(false, "anchor of {:?}: {:?} vs reference {:?}", q, got, want),
        }
    }
    Ok(())
}

proptest! {
    #![proptest_config(config(96))]

    #[test]
    fn alg2_agrees_with_exhaustive_under_ties(
        (ub, gap) in (0usize..12).prop_flat_map(|n| (
            prop::collection::vec(-3i8..=3, n),
            prop::collection::vec(prop_oneof![3 => Just(Some(0u8)), 2 => (1u8..4).prop_map(Some), 1 => Just(None)], n),
        ))
    ) {
        check_select(&ub, &gap)?;
    }

    #[test]
    fn traversable_mask_and_anchors_match_brute_force(
        spec in spec_strategy(),
        points in prop::collection::vec((-0.2f64..1.2, -0.2f64..1.2), 1..40),
    ) {
        check_mask_and_anchors(&spec, &points)?;
    }

    #[test]
    fn branch_and_bound_agrees_with_exhaustive(spec in spec_strategy()) {
        check_strategies_agree(&Scenario { spec, cov: None })?;
    }

    #[test]
    fn excluded_areas_give_the_best_candidate_outside_them(
        spec in spec_strategy(),
        strategy in prop_oneof![
            Just(SelectionStrategy::BranchAndBound),
            Just(SelectionStrategy::Exhaustive),
            Just(SelectionStrategy::IncrementalBranchAndBound),
            Just(SelectionStrategy::DijkstraSweep),
        ],
    ) {
        check_exclusion(&Scenario { spec, cov: None }, strategy)?;
    }

    #[test]
    fn sweep_and_incremental_agree_with_exhaustive(spec in spec_strategy()) {
        check_sweep_agrees(&Scenario { spec, cov: None })?;
    }

    #[test]
    fn candidate_scores_are_bounded_and_match_the_paper(spec in spec_strategy()) {
        check_candidate_scores(&Scenario { spec, cov: None })?;
    }

    #[test]
    fn candidates_follow_alg1_and_are_connected(spec in spec_strategy()) {
        check_candidates(&Scenario { spec, cov: None })?;
    }

    #[test]
    fn path_runs_from_robot_to_target_with_the_map_distance(spec in spec_strategy()) {
        check_path(&Scenario { spec, cov: None })?;
    }
}

// The same properties with Neighbor D-optimality (Eqs. 5-6) as `ΔU`: random
// positive-definite information on every edge (3×3 planar, 6×6 over g2o's
// `(x, y, z, qx, qy, qz)` for the SE(3) walks), measurements sometimes off
/// Property: Neighbor D-optimality's lazy marginals choose what recovering
/// every marginal up front chooses, bit for bit, with every strategy; and
/// they never recover more marginals than there are candidates.
fn check_lazy_marginals_agree(s: &Scenario) -> Result<(), TestCaseError> {
    for strategy in [
        SelectionStrategy::BranchAndBound,
        SelectionStrategy::IncrementalBranchAndBound,
        SelectionStrategy::DijkstraSweep,
        SelectionStrategy::Exhaustive,
    ] {
        let mut p = build_scenario(s, strategy);
        let fail = |e: &dyn std::fmt::Display| TestCaseError::fail(format!("{strategy:?}: {e}"));
        p.params.marginals = MarginalPolicy::All;
        let all = compute_target(&p).map_err(|e| fail(&e))?;
        p.params.marginals = MarginalPolicy::Lazy;
        let lazy = compute_target(&p).map_err(|e| fail(&e))?;
        prop_assert_eq!(lazy.target, all.target, "{:?}: different targets", strategy);
        prop_assert_eq!(lazy.candidates.len(), all.candidates.len());
        match (lazy.target(), all.target()) {
            (Some((_, a)), Some((_, b))) => prop_assert_eq!(evaluated_bits(a), evaluated_bits(b), "{:?}", strategy),
            (None, None) => {}
            _ => prop_assert!(false, "{:?}: one policy has an evaluated target, the other not", strategy),
        }
        // The shared search tree of incremental branch and bound and the
        // sweep may settle equally short paths differently when other
        // candidates were probed; their lengths and ends are the same.
        let polyline = |p: &[Point2]| p.windows(2).map(|w| (w[1] - w[0]).norm()).sum::<f64>();
        prop_assert!(
            lazy.path == all.path || (polyline(&lazy.path) - polyline(&all.path)).abs() <= 1e-9 * polyline(&all.path).max(1.0),
            "{:?}: paths {:?} vs {:?}", strategy, lazy.path, all.path
        );
        prop_assert_eq!(lazy.path.first(), all.path.first());
        prop_assert_eq!(lazy.path.last(), all.path.last());
        let n = lazy.candidates.len() as u64;
        prop_assert_eq!(all.statistics.exact_marginals, n, "{:?}: every marginal up front", strategy);
        prop_assert!(lazy.statistics.exact_marginals <= n);
        if strategy == SelectionStrategy::Exhaustive && p.grid.is_some() && lazy.target != Err(NoTargetReason::RobotBlocked) {
            prop_assert_eq!(lazy.statistics.exact_marginals, n, "exhaustive search needs every marginal");
        }
        for (i, (a, b)) in lazy.candidates.iter().zip(&all.candidates).enumerate() {
            if let (CandidateOutcome::Evaluated(x), Some(y)) = (&a.outcome, evaluated(b)) {
                prop_assert_eq!(evaluated_bits(x), evaluated_bits(y), "{:?}: candidate {}", strategy, i);
            }
            check_reported_bound(&p, i, a, b)?;
        }
    }
    Ok(())
}

/// Property: the path covariance bounds the exact relative marginal in the
/// Loewner order (`P_v − Σ_-` positive semidefinite) for every keyframe of
/// the robot's component, in 2D and 3D, with random information,
/// measurements off the estimate, priors with and without information, and
/// loop closures; and so the metric's `log ΔU` bound is at least the exact
/// `log ΔU`, at zero travel and beyond.
fn check_path_bound(s: &Scenario) -> Result<(), TestCaseError> {
    use alc_core::covariance::relative_covariances;
    use alc_core::path_bound::path_covariances;
    let p = build_scenario(s, SelectionStrategy::BranchAndBound);
    let dist = reference_graph_distances(&p.graph);
    let in_component: Vec<bool> = dist.iter().map(|d| d.is_finite()).collect();
    let fail = |what: &str, e: &dyn std::fmt::Debug| TestCaseError::fail(format!("{what}: {e:?}"));
    let lin = Linearization::new(&p.graph, &in_component).map_err(|e| fail("linearization", &e))?;
    let factor = lin.factor().map_err(|e| fail("factor", &e))?;
    let paths = path_covariances(&p.graph, &lin, &in_component, &Cancel::new()).expect("not cancelled");
    let members: Vec<usize> = (0..in_component.len()).filter(|&v| in_component[v]).collect();
    let exact = relative_covariances(&p.graph, &lin, &factor, &members);
    // Rounding is relative to the graph's covariances, not to one that
    // vanishes (the robot's own, Σ_- = 0 up to rounding).
    let scale = exact.iter().map(|s| s.abs().max()).fold(1e-300, f64::max);
    for (&v, sigma) in members.iter().zip(&exact) {
        let path = paths[v].as_ref();
        prop_assert!(path.is_some(), "keyframe {} in the component has no path bound", v);
        let bound = path.unwrap();
        let gap = (bound - sigma) / scale;
        let gap = (&gap + gap.transpose()) * 0.5;
        let lowest = gap.symmetric_eigen().eigenvalues.min();
        prop_assert!(lowest >= -1e-6, "keyframe {}: P_v − Σ_- has eigenvalue {} (relative)\nP_v = {}\nΣ_- = {}", v, lowest, bound, sigma);
    }
    // The local subgraph's bound, for subgraphs from the robot alone to the
    // whole component: J Λ_N⁻¹ Jᵀ − Σ_- is PSD for every keyframe of N.
    let component = members.len();
    for size in [1, 2, component.div_ceil(2), component] {
        let local = alc_core::path_bound::local_covariances_of(&p.graph, &dist, &members, size, lin.scale_exponent, &Cancel::new())
            .expect("not cancelled");
        for ((&v, sigma), l) in members.iter().zip(&exact).zip(&local) {
            let Some(bound) = l else { continue };
            let gap = (bound - sigma) / scale;
            let gap = (&gap + gap.transpose()) * 0.5;
            let lowest = gap.symmetric_eigen().eigenvalues.min();
            prop_assert!(lowest >= -1e-6, "keyframe {} (local subgraph of {}): J Λ_N⁻¹ Jᵀ − Σ_- has eigenvalue {}\nbound = {}\nΣ_- = {}", v, size, lowest, bound, sigma);
        }
    }
    let reps: Vec<usize> = members.clone();
    let metric = NeighborDOptimality::new_lazy(&p.graph, &in_component, &reps, p.params.closure_noise, &Cancel::new(), None)
        .map_err(|e| fail("lazy metric", &e))?;
    let reference = NeighborDOptimality::new(&p.graph, &in_component, &reps, p.params.closure_noise);
    // An exact ΔU beyond the double range is an error of the eager metric;
    // the bound must then be unbounded too.
    for &v in &reps {
        for travel in [0.0, 3.0, 40.0] {
            let bound = metric.bound_log_reduction(v, travel);
            if let Ok(r) = &reference {
                let exact = r.log_reduction(v, travel);
                prop_assert!(bound >= exact - 1e-9 * (1.0 + exact.abs()), "keyframe {} at {} m: log ΔU bound {} < exact {}", v, travel, bound, exact);
            }
        }
        prop_assert!(!metric.is_refined(v));
    }
    Ok(())
}

// the estimate, priors with and without information, random `Σ_{r,v}(l)`.
// The covariance path is heavier, so fewer cases.
proptest! {
    #![proptest_config(ProptestConfig { max_shrink_iters: 256, ..config(48) })]

    #[test]
    fn branch_and_bound_agrees_with_exhaustive_with_neighbor_d_opt(s in neighbor_scenario_strategy()) {
        check_strategies_agree(&s)?;
    }

    #[test]
    fn sweep_and_incremental_agree_with_exhaustive_with_neighbor_d_opt(s in neighbor_scenario_strategy()) {
        check_sweep_agrees(&s)?;
    }

    #[test]
    fn candidate_scores_are_bounded_with_neighbor_d_opt(s in neighbor_scenario_strategy()) {
        check_candidate_scores(&s)?;
    }

    #[test]
    fn lazy_marginals_choose_what_every_marginal_chooses(s in neighbor_scenario_strategy()) {
        check_lazy_marginals_agree(&s)?;
    }

    #[test]
    fn the_path_covariance_bounds_the_exact_marginal(s in neighbor_scenario_strategy()) {
        check_path_bound(&s)?;
    }
}

// ---------------------------------------------------------------------------
// A deterministic case
// ---------------------------------------------------------------------------

fn planar(id: u64, x: f64, y: f64, s: f64) -> Keyframe {
    Keyframe { id, pose: Pose::Planar(Isometry2::new(Vector2::new(x, y), 0.0)), view_score: s }
}

/// A square loop of keyframes in a free 10 m room with a wall in the
/// middle; the robot is back near the start. Three lighthouses: one at the
/// start (large graph distance, 1 m away), one just behind the robot (ΔU = 0
/// at d) and one in the far corner (small ΔU). Branch and bound evaluates the
/// first, whose reward beats both other bounds, and prunes the rest.
fn square_loop(strategy: SelectionStrategy) -> PlanningProblem {
    let (w, h, res) = (40, 40, 0.25);
    let mut cells = vec![0u8; w * h];
    for j in 10..30 {
        for i in 19..21 {
            cells[j * w + i] = 100;
        }
    }
    let grid = OccupancyGrid { resolution: res, origin_x: 0.0, origin_y: 0.0, origin_yaw: 0.0, width: w, height: h, cells };
    let mut pts = Vec::new();
    let mut push_line = |from: (f64, f64), to: (f64, f64)| {
        let n = 16;
        for k in 0..n {
            let t = k as f64 / n as f64;
            pts.push((from.0 + t * (to.0 - from.0), from.1 + t * (to.1 - from.1)));
        }
    };
    push_line((1.0, 1.0), (9.0, 1.0));
    push_line((9.0, 1.0), (9.0, 9.0));
    push_line((9.0, 9.0), (1.0, 9.0));
    push_line((1.0, 9.0), (1.0, 2.0));
    pts.push((1.0, 2.0));
    let n = pts.len();
    let kfs: Vec<Keyframe> = pts.iter().enumerate().map(|(k, &(x, y))| planar(k as u64, x, y, 0.5)).collect();
    let edges = (1..n).map(|k| GraphEdge::new(k - 1, k, EdgeKind::Odometry)).collect();
    let graph = PoseGraph::new(kfs, edges, n - 1).unwrap();
    PlanningProblem {
        graph,
        grid: Some(grid.into()),
        tiles: None,
        factors: None,
        traversability: Traversability { robot_radius: 0.2, snap_radius: 0.3, ..Default::default() },
        lighthouses: vec![
            Lighthouse { id: 1, keyframes: vec![n - 3] },
            Lighthouse { id: 2, keyframes: vec![32] },
            Lighthouse { id: 3, keyframes: vec![0, 1] },
        ],
        params: PlannerParams {
            // View scores 0.5 < c_s: no keyframe clusters, only lighthouses.
            min_view_score: 0.9,
            view_score_gain: 2.0,
            loop_closure_length_scale: 50.0,
            travel_cost_weight: 0.1,
            strategy,
            ..Default::default()
        },
        excluded: Vec::new(),
    }
}

#[test]
fn a_target_in_an_excluded_area_gives_way_to_the_next_best() {
    let mut problem = square_loop(SelectionStrategy::BranchAndBound);
    let first = compute_target(&problem).unwrap();
    assert_eq!(first.target, Ok(2), "the lighthouse at the start of the loop");
    let reward = |d: &Decision, i: usize| evaluated(&d.candidates[i]).map(|e| e.score.reward);
    let exh = compute_target(&square_loop(SelectionStrategy::Exhaustive)).unwrap();
    let (r0, r1) = (reward(&exh, 0).unwrap(), reward(&exh, 1).unwrap());
    let next = if r1 > r0 { 1 } else { 0 };
    // A 1 m disc around τ*: the next best is chosen, τ* is reported
    // excluded with its bound, and nothing else changes.
    problem.excluded = vec![ExcludedArea { center: first.candidates[2].candidate.position, radius: 1.0 }];
    let d = compute_target(&problem).unwrap();
    assert_eq!(d.target, Ok(next));
    assert_eq!(d.candidates[2].outcome, CandidateOutcome::Excluded);
    assert_eq!(d.candidates[2].upper_bound, first.candidates[2].upper_bound);
    assert_eq!(reward(&d, next), reward(&exh, next));
    assert_eq!(d.path.last().copied(), Some(d.candidates[next].candidate.position));
    // Every candidate excluded: no target, and the reason says so.
    problem.excluded = d.candidates.iter().map(|c| ExcludedArea { center: c.candidate.position, radius: 0.0 }).collect();
    let none = compute_target(&problem).unwrap();
    assert_eq!(none.target, Err(NoTargetReason::AllExcluded));
    assert!(none.path.is_empty());
    assert!(none.candidates.iter().all(|c| c.outcome == CandidateOutcome::Excluded));
}

#[test]
fn exhaustive_search_makes_more_astar_calls_than_branch_and_bound() {
    let bnb = compute_target(&square_loop(SelectionStrategy::BranchAndBound)).unwrap();
    let exh = compute_target(&square_loop(SelectionStrategy::Exhaustive)).unwrap();
    assert_eq!(bnb.candidates.len(), 3);
    assert!(bnb.candidates.iter().all(|c| matches!(c.candidate.source, CandidateSource::Lighthouse(_))));
    assert_eq!(bnb.target, Ok(2), "the lighthouse at the start of the loop");
    assert_eq!(exh.target, bnb.target);
    let (_, b) = bnb.target().unwrap();
    let (_, e) = exh.target().unwrap();
    assert_eq!(evaluated_bits(b), evaluated_bits(e));
    assert_eq!(bnb.statistics.astar_calls, 1);
    assert_eq!(exh.statistics.astar_calls, 3);
    assert!(bnb.statistics.astar_calls < exh.statistics.astar_calls);
    assert_eq!(bnb.candidates[0].outcome, CandidateOutcome::Pruned);
    assert_eq!(bnb.candidates[1].outcome, CandidateOutcome::Pruned);
    for c in &exh.candidates {
        assert!(matches!(c.outcome, CandidateOutcome::Evaluated(_)));
    }
    // The pruned bounds are below the target's reward, which is what made
    // pruning sound.
    assert!(bnb.candidates[0].upper_bound.reward < b.score.reward);
    assert!(bnb.candidates[1].upper_bound.reward < b.score.reward);
    assert_eq!(bnb.path, exh.path);
    assert_eq!(bnb.path.first().copied(), Some(Point2::new(1.0, 2.0)));
    assert_eq!(bnb.path.last().copied(), Some(Point2::new(1.0, 1.0)));
}
