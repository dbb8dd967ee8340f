//! Requests to planning problems: every field checked, every rejection
//! naming its field path. Nothing below this module sees a proto type.

use alc_core::cancel::Cancel;
use crate::api::error::{Checked, FieldError, finite, num, param, stopped};
use alc_core::{
    ExcludedArea, Point2, EdgeKind, GraphEdge, Information, Keyframe, Lighthouse, OccupancyGrid, PlannerParams, Pose,
    PoseGraph, SelectionStrategy, ThresholdSchedule, ThresholdShape, Traversability,
};
use alc_core::covariance::{ClosureNoise, equilibrated_cholesky};
use alc_core::uncertainty::{DOptScale, MetricKind};
use crate::proto;
use nalgebra::{DMatrix, Isometry2, Isometry3, Quaternion, Translation3, UnitQuaternion, Vector2};
use std::collections::HashMap;
use std::collections::hash_map::Entry;

/// How far from 1 a quaternion's norm may be.
pub const QUATERNION_NORM_TOLERANCE: f64 = 1e-5;

/// Largest accepted magnitude of a position coordinate, metres, and
/// largest accepted cell size, metres per cell: the protocol's bounds,
/// shared with clients through the wire crate.
pub use alc_wire::limits::{MAX_COORDINATE, MAX_EXCLUDED_AREAS, MAX_RESOLUTION};

/// A finite coordinate within ±[`MAX_COORDINATE`].
pub(crate) fn coordinate(field: &str, v: f64) -> Checked<f64> {
    let v = finite(field, v)?;
    if v.abs() > MAX_COORDINATE {
        return Err(FieldError::new(field, format!("must be within ±{MAX_COORDINATE:e} m, got {}", num(v))));
    }
    Ok(v)
}

/// The request's `excluded` areas: at most [`MAX_EXCLUDED_AREAS`], each
/// with a centre within ±[`MAX_COORDINATE`] and a finite radius >= 0.
pub(crate) fn excluded_areas(areas: &[proto::ExcludedArea]) -> Checked<Vec<ExcludedArea>> {
    if areas.len() > MAX_EXCLUDED_AREAS {
        return Err(FieldError::new("excluded", format!("at most {MAX_EXCLUDED_AREAS} areas, got {}", areas.len())));
    }
    areas
        .iter()
        .enumerate()
        .map(|(i, a)| {
            let at = |e: FieldError| e.within(format_args!("excluded[{i}]"));
            let c = a.center.ok_or_else(|| at(FieldError::new("center", "required")))?;
            let center = Point2::new(coordinate("x", c.x).map_err(|e| at(e.within("center")))?, coordinate("y", c.y).map_err(|e| at(e.within("center")))?);
            let radius = coordinate("radius", a.radius).map_err(at)?;
            if radius < 0.0 {
                return Err(at(FieldError::new("radius", format!("must be >= 0, got {}", num(radius)))));
            }
            Ok(ExcludedArea { center, radius })
        })
        .collect()
}

/// The robot's keyframe must lie in the level the request gives
/// (`parameters.level`): the map is its floor.
pub(crate) fn level_holds_robot(graph: &PoseGraph, robot: usize, params: &PlannerParams) -> Checked<()> {
    if let Some((lo, hi)) = params.height_band {
        let z = graph.keyframes()[robot].pose.position().z;
        if !(lo..=hi).contains(&z) {
            return Err(FieldError::new(
                "parameters.level",
                format!("the robot's keyframe {} is at z = {} m, outside the band [{}, {}] m", graph.keyframes()[robot].id, num(z), num(lo), num(hi)),
            ));
        }
    }
    Ok(())
}

/// With Neighbor D-optimality every edge but a prior needs its
/// information: the first one without is named by `field(index)`.
pub(crate) fn information_required(graph: &PoseGraph, params: &PlannerParams, field: impl Fn(usize) -> String) -> Checked<()> {
    if params.metric == MetricKind::NeighborDOptimality
        && let Some(k) = graph.edges().iter().position(|e| e.kind != EdgeKind::Prior && e.information.is_none())
    {
        return Err(FieldError::new(field(k), "required when parameters.metric is UNCERTAINTY_METRIC_NEIGHBOR_D_OPT"));
    }
    Ok(())
}

/// Validates a pose graph on its own (as `graph` of a request).
pub fn pose_graph_from_proto(g: proto::PoseGraph) -> Checked<PoseGraph> {
    pose_graph(g, &Cancel::new()).map(|(graph, _)| graph).map_err(|e| e.within("graph"))
}

/// Keyframe ids to their indices.
pub(crate) type IdIndex = HashMap<u64, usize>;

/// One keyframe's pose and view score, checked (its id is the caller's
/// to check).
pub(crate) fn keyframe(kf: &proto::Keyframe) -> Checked<Keyframe> {
    let pose = match &kf.pose {
        None => return Err(FieldError::new("pose", "required: set planar or spatial")),
        Some(proto::keyframe::Pose::Planar(p)) => Pose::Planar(pose2(p).map_err(|e| e.within("planar"))?),
        Some(proto::keyframe::Pose::Spatial(p)) => Pose::Spatial(pose3(p).map_err(|e| e.within("spatial"))?),
    };
    let s = finite("view_score", kf.view_score)?;
    if !(0.0..=1.0).contains(&s) {
        return Err(FieldError::new("view_score", format!("must be in [0, 1], got {}", num(s))));
    }
    Ok(Keyframe { id: kf.id, pose, view_score: s })
}

pub(crate) fn pose_graph(mut g: proto::PoseGraph, cancel: &Cancel) -> Checked<(PoseGraph, IdIndex)> {
    let mut ids: IdIndex = HashMap::with_capacity(g.keyframes.len());
    let mut keyframes = Vec::with_capacity(g.keyframes.len());
    let mut spatial_graph: Option<bool> = None;
    for (i, kf) in g.keyframes.iter().enumerate() {
        if i.is_multiple_of(4096) && cancel.is_cancelled() {
            return Err(stopped());
        }
        let at = |e: FieldError| e.within(format_args!("keyframes[{i}]"));
        match ids.entry(kf.id) {
            Entry::Occupied(o) => {
                return Err(at(FieldError::new("id", format!("duplicate id {} (also keyframes[{}])", kf.id, o.get()))));
            }
            Entry::Vacant(v) => {
                v.insert(i);
            }
        }
        let k = keyframe(kf).map_err(at)?;
        let spatial = matches!(k.pose, Pose::Spatial(_));
        match spatial_graph {
            None => spatial_graph = Some(spatial),
            Some(s) if s != spatial => {
                let (this, first) = if spatial { ("spatial", "planar") } else { ("planar", "spatial") };
                return Err(at(FieldError::new(this, format!("all keyframes must use the same pose kind; keyframes[0] is {first}"))));
            }
            Some(_) => {}
        }
        keyframes.push(k);
    }
    let spatial_graph = spatial_graph.unwrap_or(false);

    let edges = edges(std::mem::take(&mut g.edges), &ids, spatial_graph, cancel)?;
    let robot_id = g.robot_keyframe_id.ok_or_else(|| FieldError::new("robot_keyframe_id", "required"))?;
    let robot = *ids
        .get(&robot_id)
        .ok_or_else(|| FieldError::new("robot_keyframe_id", format!("unknown keyframe {robot_id}")))?;
    let graph = PoseGraph::new(keyframes, edges, robot)
        .map_err(|e| FieldError::new("", format!("inconsistent graph: {e}")))?;
    Ok((graph, ids))
}

/// The edges, validated, in the request's order. The decoded edges are
/// consumed from the back and their buffer shrunk as it empties, so the
/// proto edges and the graph's edges are never both held whole: the peak is
/// about the larger of the two, not their sum (a million-edge request's
/// decoded edges are 128 MB). The error, if any, is the lowest-index one.
fn edges(mut proto_edges: Vec<proto::Edge>, ids: &IdIndex, spatial_graph: bool, cancel: &Cancel) -> Checked<Vec<GraphEdge>> {
    let mut out = Vec::new();
    let mut error: Option<FieldError> = None;
    while let Some(e) = proto_edges.pop() {
        let i = proto_edges.len();
        if i.is_multiple_of(4096) && cancel.is_cancelled() {
            return Err(stopped());
        }
        match edge(&e, ids, spatial_graph) {
            Ok(converted) if error.is_none() => out.push(converted),
            Ok(_) => {}
            Err(err) => error = Some(err.within(format_args!("edges[{i}]"))),
        }
        if error.is_none() && proto_edges.capacity() > 2 * proto_edges.len() + 1024 {
            proto_edges.shrink_to_fit();
        }
    }
    if let Some(e) = error {
        return Err(e);
    }
    out.reverse();
    Ok(out)
}

fn keyframe_index(field: &str, id: u64, ids: &IdIndex) -> Checked<usize> {
    ids.get(&id).copied().ok_or_else(|| FieldError::new(field, format!("unknown keyframe {id}")))
}

pub(crate) fn edge(e: &proto::Edge, ids: &IdIndex, spatial_graph: bool) -> Checked<GraphEdge> {
    let from = keyframe_index("from_id", e.from_id, ids)?;
    let to = keyframe_index("to_id", e.to_id, ids)?;
    let kind = match proto::EdgeKind::try_from(e.kind) {
        Ok(proto::EdgeKind::Odometry) => EdgeKind::Odometry,
        Ok(proto::EdgeKind::LoopClosure) => EdgeKind::LoopClosure,
        Ok(proto::EdgeKind::Prior) => EdgeKind::Prior,
        Ok(proto::EdgeKind::Unspecified) => {
            return Err(FieldError::new("kind", "required: EDGE_KIND_ODOMETRY, EDGE_KIND_LOOP_CLOSURE or EDGE_KIND_PRIOR"));
        }
        Err(_) => return Err(FieldError::new("kind", format!("unknown value {}", e.kind))),
    };
    match (kind, from == to) {
        (EdgeKind::Prior, false) => {
            return Err(FieldError::new("to_id", format!("a prior must have to_id == from_id ({}), got {}", e.from_id, e.to_id)));
        }
        (EdgeKind::Odometry | EdgeKind::LoopClosure, true) => {
            return Err(FieldError::new("to_id", format!("equals from_id ({}); only a prior may join a keyframe to itself", e.from_id)));
        }
        _ => {}
    }
    let measurement = match &e.measurement {
        None => None,
        Some(proto::edge::Measurement::PlanarMeasurement(p)) => {
            if spatial_graph {
                return Err(FieldError::new("planar_measurement", "the graph's keyframes are 3D; use spatial_measurement"));
            }
            Some(Pose::Planar(pose2(p).map_err(|err| err.within("planar_measurement"))?))
        }
        Some(proto::edge::Measurement::SpatialMeasurement(p)) => {
            if !spatial_graph {
                return Err(FieldError::new("spatial_measurement", "the graph's keyframes are planar; use planar_measurement"));
            }
            Some(Pose::Spatial(pose3(p).map_err(|err| err.within("spatial_measurement"))?))
        }
    };
    let information = if e.information.is_empty() {
        None
    } else {
        let m = information(&e.information, spatial_graph).map_err(|err| err.within("information"))?;
        Some(if spatial_graph {
            Information::Spatial(Box::new(nalgebra::Matrix6::from_iterator(m.iter().copied())))
        } else {
            Information::Planar(nalgebra::Matrix3::from_iterator(m.iter().copied()))
        })
    };
    Ok(GraphEdge { from, to, kind, measurement, information })
}

/// The information matrix from its upper triangle in g2o order (row by row),
/// checked for finiteness and positive definiteness.
pub fn information(upper: &[f64], spatial: bool) -> Checked<DMatrix<f64>> {
    let n = if spatial { 6 } else { 3 };
    let expected = n * (n + 1) / 2;
    if upper.len() != expected {
        let kind = if spatial { "SE(3)" } else { "SE(2)" };
        return Err(FieldError::new("", format!("must hold {expected} values (upper triangle of {n}x{n} for {kind}), got {}", upper.len())));
    }
    let mut m = DMatrix::zeros(n, n);
    let mut k = 0;
    for r in 0..n {
        for c in r..n {
            let v = finite("", upper[k]).map_err(|e| FieldError::new(format!("[{k}]"), e.problem))?;
            m[(r, c)] = v;
            m[(c, r)] = v;
            k += 1;
        }
    }
    // Judged on the matrix equilibrated by powers of two (exact), so that
    // positive definiteness does not depend on the scale: a matrix of
    // entries around 1e-308 (some subnormal) or 1e300 is accepted exactly
    // when the same matrix around 1 would be. This is the test the
    // covariance recovery's whitening runs, so an accepted matrix always
    // whitens; whether the graph as a whole is then numerically
    // constrained is the planner's to report.
    if equilibrated_cholesky(&m).is_none() {
        return Err(FieldError::new("", "must be symmetric positive definite"));
    }
    Ok(m)
}

fn pose2(p: &proto::Pose2D) -> Checked<Isometry2<f64>> {
    let x = coordinate("x", p.x)?;
    let y = coordinate("y", p.y)?;
    let yaw = finite("yaw", p.yaw)?;
    Ok(Isometry2::new(Vector2::new(x, y), yaw))
}

fn pose3(p: &proto::Pose3D) -> Checked<Isometry3<f64>> {
    let t = p.position.as_ref().ok_or_else(|| FieldError::new("position", "required"))?;
    let t = Translation3::new(
        coordinate("position.x", t.x)?,
        coordinate("position.y", t.y)?,
        coordinate("position.z", t.z)?,
    );
    let q = p.orientation.as_ref().ok_or_else(|| FieldError::new("orientation", "required"))?;
    let q = Quaternion::new(
        finite("orientation.w", q.w)?,
        finite("orientation.x", q.x)?,
        finite("orientation.y", q.y)?,
        finite("orientation.z", q.z)?,
    );
    let norm = q.norm();
    if (norm - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
        return Err(FieldError::new("orientation", format!("must be a unit quaternion, norm is {norm}")));
    }
    Ok(Isometry3::from_parts(t, UnitQuaternion::from_quaternion(q)))
}

pub(crate) fn occupancy_grid(mut m: proto::OccupancyGrid) -> Checked<OccupancyGrid> {
    let resolution = finite("resolution", m.resolution)?;
    if resolution <= 0.0 || resolution > MAX_RESOLUTION {
        return Err(FieldError::new("resolution", format!("must be > 0 and <= {MAX_RESOLUTION}, got {}", num(resolution))));
    }
    let origin = m.origin.unwrap_or_default();
    let origin_x = coordinate("origin.x", origin.x)?;
    let origin_y = coordinate("origin.y", origin.y)?;
    let origin_yaw = finite("origin.yaw", origin.yaw)?;
    if m.width == 0 {
        return Err(FieldError::new("width", "must be > 0"));
    }
    if m.height == 0 {
        return Err(FieldError::new("height", "must be > 0"));
    }
    let cells = u64::from(m.width) * u64::from(m.height);
    if m.data.len() as u64 != cells {
        return Err(FieldError::new(
            "data",
            format!("must hold width * height = {} * {} = {cells} cells, got {}", m.width, m.height, m.data.len()),
        ));
    }
    cells_valid(&m.data)?;
    Ok(OccupancyGrid {
        resolution,
        origin_x,
        origin_y,
        origin_yaw,
        width: m.width as usize,
        height: m.height as usize,
        cells: std::mem::take(&mut m.data),
    })
}

/// `data[k]: …` for the first cell that is neither -1 nor 0..100.
pub(crate) fn cells_valid(data: &[u8]) -> Checked<()> {
    // A branch-free scan first (it vectorizes: -1 → 0, 0..=100 → 1..=101),
    // then the slow search for the first bad cell only when there is one.
    let bad = |c: u8| c.wrapping_add(1) > 101;
    let any_bad = data.chunks(4096).any(|chunk| chunk.iter().fold(false, |acc, &c| acc | bad(c)));
    if any_bad && let Some(k) = data.iter().position(|&c| bad(c)) {
        return Err(FieldError::new(format!("data[{k}]"), format!("must be -1 (unknown) or 0..100, got {}", data[k] as i8)));
    }
    Ok(())
}

pub(crate) fn traversability(t: proto::Traversability) -> Checked<Traversability> {
    let d = Traversability::default();
    let occupied_threshold = match t.occupied_threshold {
        None => d.occupied_threshold,
        Some(v @ 1..=100) => v as u8,
        Some(v) => return Err(FieldError::new("occupied_threshold", format!("must be in 1..100, got {v}"))),
    };
    Ok(Traversability {
        occupied_threshold,
        allow_unknown: t.allow_unknown.unwrap_or(d.allow_unknown),
        robot_radius: param("robot_radius", t.robot_radius, d.robot_radius, ">= 0", |v| v >= 0.0)?,
        snap_radius: param("snap_radius", t.snap_radius, d.snap_radius, ">= 0", |v| v >= 0.0)?,
    })
}

pub(crate) fn lighthouses(ls: &[proto::Lighthouse], ids: &IdIndex, cancel: &Cancel) -> Checked<Vec<Lighthouse>> {
    let mut seen: HashMap<u64, usize> = HashMap::with_capacity(ls.len());
    let mut out = Vec::with_capacity(ls.len());
    for (i, l) in ls.iter().enumerate() {
        if cancel.is_cancelled() {
            return Err(stopped());
        }
        let at = |e: FieldError| e.within(format_args!("lighthouses[{i}]"));
        if let Some(j) = seen.insert(l.id, i) {
            return Err(at(FieldError::new("id", format!("duplicate id {} (also lighthouses[{j}])", l.id))));
        }
        out.push(lighthouse(l, ids).map_err(at)?);
    }
    Ok(out)
}

/// One lighthouse's keyframes, checked (its id is the caller's to check).
pub(crate) fn lighthouse(l: &proto::Lighthouse, ids: &IdIndex) -> Checked<Lighthouse> {
    if l.keyframe_ids.is_empty() {
        return Err(FieldError::new("keyframe_ids", "must name at least one keyframe"));
    }
    // The field path is formatted only for the id that fails: a string per
    // id would cost more than the look-ups.
    let mut keyframes = Vec::with_capacity(l.keyframe_ids.len());
    for (k, &id) in l.keyframe_ids.iter().enumerate() {
        match ids.get(&id) {
            Some(&i) => keyframes.push(i),
            None => return Err(FieldError::new(format!("keyframe_ids[{k}]"), format!("unknown keyframe {id}"))),
        }
    }
    Ok(Lighthouse { id: l.id, keyframes })
}

pub(crate) fn parameters(p: proto::PlannerParameters) -> Checked<PlannerParams> {
    let strategy = match proto::SelectionStrategy::try_from(p.strategy) {
        Ok(proto::SelectionStrategy::Unspecified) => SelectionStrategy::default(),
        Ok(proto::SelectionStrategy::BranchAndBound) => SelectionStrategy::BranchAndBound,
        Ok(proto::SelectionStrategy::Exhaustive) => SelectionStrategy::Exhaustive,
        Ok(proto::SelectionStrategy::DijkstraSweep) => SelectionStrategy::DijkstraSweep,
        Ok(proto::SelectionStrategy::IncrementalBranchAndBound) => SelectionStrategy::IncrementalBranchAndBound,
        Err(_) => return Err(FieldError::new("strategy", format!("unknown value {}", p.strategy))),
    };
    let metric = match proto::UncertaintyMetric::try_from(p.metric) {
        Ok(proto::UncertaintyMetric::Unspecified | proto::UncertaintyMetric::Distance) => MetricKind::Distance,
        Ok(proto::UncertaintyMetric::NeighborDOpt) => MetricKind::NeighborDOptimality,
        Err(_) => return Err(FieldError::new("metric", format!("unknown value {}", p.metric))),
    };
    let d_optimality_scale = match proto::DOptimalityScale::try_from(p.d_optimality_scale) {
        Ok(proto::DOptimalityScale::Unspecified | proto::DOptimalityScale::LogPerDof) => DOptScale::LogPerDof,
        Ok(proto::DOptimalityScale::Ratio) => DOptScale::Ratio,
        Err(_) => return Err(FieldError::new("d_optimality_scale", format!("unknown value {}", p.d_optimality_scale))),
    };
    // The defaults of c_t and the schedule follow the metric's units.
    let d = PlannerParams::defaults_for(metric, d_optimality_scale);
    let height_band = match &p.level {
        None => None,
        Some(b) => {
            let lo = coordinate("level.min_z", b.min_z)?;
            let hi = coordinate("level.max_z", b.max_z)?;
            if hi < lo {
                return Err(FieldError::new("level.max_z", format!("must be >= level.min_z ({}), got {}", num(lo), num(hi))));
            }
            Some((lo, hi))
        }
    };
    let downsample_stride = match p.downsample_stride {
        None => d.downsample_stride,
        Some(0) => return Err(FieldError::new("downsample_stride", "must be >= 1, got 0")),
        Some(v) => v as usize,
    };
    let max_cluster = PlannerParams::MAX_CLUSTER_RADIUS;
    Ok(PlannerParams {
        max_euclidean_range: param("max_euclidean_range", p.max_euclidean_range, d.max_euclidean_range, "> 0", |v| v > 0.0)?,
        min_graph_distance: param("min_graph_distance", p.min_graph_distance, d.min_graph_distance, ">= 0", |v| v >= 0.0)?,
        min_view_score: param("min_view_score", p.min_view_score, d.min_view_score, "in [0, 1]", |v| (0.0..=1.0).contains(&v))?,
        downsample_stride,
        cluster_radius: param("cluster_radius", p.cluster_radius, d.cluster_radius, &format!("in [0, {max_cluster}]"), |v| {
            (0.0..=max_cluster).contains(&v)
        })?,
        view_score_gain: param("view_score_gain", p.view_score_gain, d.view_score_gain, "> 0", |v| v > 0.0)?,
        loop_closure_length_scale: param(
            "loop_closure_length_scale",
            p.loop_closure_length_scale,
            d.loop_closure_length_scale,
            "> 0",
            |v| v > 0.0,
        )?,
        loop_closure_recalibration: p.loop_closure_recalibration.map(|r| recalibration(&r)).transpose().map_err(|e| e.within("loop_closure_recalibration"))?,
        travel_cost_weight: param(
            "travel_cost_weight",
            p.travel_cost_weight,
            d.travel_cost_weight,
            &format!("in [0, {:e}]", PlannerParams::MAX_TRAVEL_COST_WEIGHT),
            |v| (0.0..=PlannerParams::MAX_TRAVEL_COST_WEIGHT).contains(&v),
        )?,
        strategy,
        trigger_schedule: schedule(p.trigger_schedule.unwrap_or_default(), &d.trigger_schedule).map_err(|e| e.within("trigger_schedule"))?,
        metric,
        d_optimality_scale,
        max_height_difference: match param("max_height_difference", p.max_height_difference, d.max_height_difference, "> 0", |v| v > 0.0)? {
            // Beyond every height a valid request can hold: no filter.
            v if v > 2e9 => f64::INFINITY,
            v => v,
        },
        height_band,
        closure_noise: closure_noise(p.closure_noise.unwrap_or_default()).map_err(|e| e.within("closure_noise"))?,
        marginals: alc_core::params::MarginalPolicy::Auto,
    })
}

/// A recalibration of Eq. 9: intercept in [-100, 100], slope in (0, 100]
/// (a slope of 0 would make `P_LC` constant, losing Sec. V-B's
/// monotonicity in the members).
pub(crate) fn recalibration(r: &proto::LoopClosureRecalibration) -> Checked<alc_core::probability::Recalibration> {
    let intercept = finite("intercept", r.intercept)?;
    if !(-100.0..=100.0).contains(&intercept) {
        return Err(FieldError::new("intercept", format!("must be in [-100, 100] (log-odds), got {}", num(intercept))));
    }
    let slope = finite("slope", r.slope)?;
    if !(slope > 0.0 && slope <= 100.0) {
        return Err(FieldError::new("slope", format!("must be in (0, 100], got {}", num(slope))));
    }
    Ok(alc_core::probability::Recalibration { intercept, slope })
}

/// The closure noise of Eq. 4, each variance bounded so that
/// `base + per_metre · l` is finite for every travel `l` (below
/// [`PlannerParams::MAX_DISTANCE`]) and, from below, so that `ΔU` overflows
/// only for an unconstrained graph ([`ClosureNoise::MIN_VARIANCE`]).
fn closure_noise(n: proto::ClosureNoise) -> Checked<ClosureNoise> {
    let d = ClosureNoise::default();
    let (lo, hi) = (ClosureNoise::MIN_VARIANCE, ClosureNoise::MAX_VARIANCE);
    let base = format!("in [{lo:e}, {hi:e}]");
    let rate = format!("in [0, {hi:e}]");
    let base_ok = |v: f64| (lo..=hi).contains(&v);
    let rate_ok = |v: f64| (0.0..=hi).contains(&v);
    Ok(ClosureNoise {
        translation_variance: param("translation_variance", n.translation_variance, d.translation_variance, &base, base_ok)?,
        rotation_variance: param("rotation_variance", n.rotation_variance, d.rotation_variance, &base, base_ok)?,
        translation_variance_per_metre: param(
            "translation_variance_per_metre",
            n.translation_variance_per_metre,
            d.translation_variance_per_metre,
            &rate,
            rate_ok,
        )?,
        rotation_variance_per_metre: param(
            "rotation_variance_per_metre",
            n.rotation_variance_per_metre,
            d.rotation_variance_per_metre,
            &rate,
            rate_ok,
        )?,
    })
}

fn schedule(s: proto::ThresholdSchedule, d: &ThresholdSchedule) -> Checked<ThresholdSchedule> {
    let shape = match proto::ThresholdShape::try_from(s.shape) {
        Ok(proto::ThresholdShape::Unspecified | proto::ThresholdShape::Exponential) => ThresholdShape::Exponential,
        Ok(proto::ThresholdShape::Linear) => ThresholdShape::Linear,
        Err(_) => return Err(FieldError::new("shape", format!("unknown value {}", s.shape))),
    };
    let floor = param("floor", s.floor, d.floor, ">= 0", |v| v >= 0.0)?;
    let initial = param("initial", s.initial, d.initial.max(floor), &format!(">= floor ({floor})"), |v| v >= floor)?;
    let time_constant = param("time_constant", s.time_constant, d.time_constant, "> 0", |v| v > 0.0)?;
    Ok(ThresholdSchedule { shape, initial, floor, time_constant })
}
