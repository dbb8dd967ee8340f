//! `alc optimize` and `--optimize`: the shared pose-graph optimizer
//! ([`alc_optimize`], Levenberg–Marquardt on SE(2) or SE(3)) run on a
//! graph file, and the file written back in its own format.
//!
//! The gauge is the first `FIX`ed vertex, or the vertex with the lowest id.
//! g2o information is over `(x, y, θ)` in 2D, as the optimizer's; in 3D it
//! is over `(x, y, z, qx, qy, qz)` and is mapped onto the rotation vector by
//! [`information_from_g2o`](alc_optimize::se3::information_from_g2o).
//!
//! Writing ([`rewrite`]) changes only the numbers of the vertex records:
//! every other line (edges, `FIX`, `EQUIV`, comments, blank lines) is copied
//! byte for byte, and a vertex record keeps its tag, id and trailing
//! comment. Vertices the file had no record for (derived by chaining edges)
//! get a record, in the file's vertex tag, before the first edge.

use alc_core::consistency::Consistency;
use alc_core::{Cancel, EdgeKind, Pose};
use alc_optimize::{Constraint, OptimizeOptions, OptimizeReport, PoseGroup, levenberg_marquardt, se3};
use alc_formats::{GraphFile, PoseKind};
use nalgebra::{Isometry2, Isometry3, SMatrix};
use std::collections::HashMap;
use std::fmt::Write;
use std::time::{Duration, Instant};

/// What an optimization did.
#[derive(Clone, Debug)]
pub struct Summary {
    /// The optimizer's report.
    pub report: OptimizeReport,
    /// The edge residuals of the poses before ([`file_consistency`]).
    pub before: Consistency,
    /// The edge residuals of the optimized poses.
    pub after: Consistency,
    /// Wall time of the optimization.
    pub elapsed: Duration,
    /// Id of the vertex held fixed.
    pub fixed_id: u64,
}

/// The edge residuals of a graph file ([`alc_core::consistency`]), with
/// the edge kinds the request gets
/// ([`GraphFile::to_proto_graph`]: consecutive ids are odometry, other
/// pairs loop closures), so that they match the server's `consistency`.
/// `FIX` priors are left out, as there. O(edges).
pub fn file_consistency(graph: &GraphFile) -> Consistency {
    let index: HashMap<u64, &Pose> = graph.vertices.iter().map(|v| (v.id, &v.pose)).collect();
    let edges = graph.edges.iter().map(|e| {
        let kind = if e.from.abs_diff(e.to) == 1 { EdgeKind::Odometry } else { EdgeKind::LoopClosure };
        let ends = index.get(&e.from).copied().zip(index.get(&e.to).copied());
        (kind, ends, Some(&e.measurement))
    });
    alc_core::consistency::summarize(edges, &Cancel::new()).unwrap_or_default()
}

/// The symmetric matrix from its upper triangle, row by row.
fn symmetric<const D: usize>(upper: &[f64]) -> SMatrix<f64, D, D> {
    let mut m = SMatrix::<f64, D, D>::zeros();
    let mut k = 0;
    for r in 0..D {
        for c in r..D {
            let v = upper.get(k).copied().unwrap_or(0.0);
            m[(r, c)] = v;
            m[(c, r)] = v;
            k += 1;
        }
    }
    m
}

/// Optimizes the poses of `graph` in place (see the module docs); `name`
/// is the file's name for messages. Errors name the vertex or the edge's
/// line.
pub fn optimize_graph(graph: &mut GraphFile, name: &str, options: &OptimizeOptions) -> Result<Summary, String> {
    let index: HashMap<u64, usize> = graph.vertices.iter().enumerate().map(|(i, v)| (v.id, i)).collect();
    let Some(first) = graph.vertices.first() else {
        return Err(format!("{name}: the pose graph has no vertices"));
    };
    let fixed_id = graph.fixed.first().copied().unwrap_or(first.id);
    let fixed = index.get(&fixed_id).copied().ok_or_else(|| format!("{name}: the fixed vertex {fixed_id} has no pose"))?;
    let explain = |e: alc_optimize::OptimizeError| -> String {
        use alc_optimize::OptimizeError as E;
        match e {
            E::Disconnected { pose, .. } => format!(
                "{name}: vertex {} is not connected to the fixed vertex {fixed_id} by any chain of edges; \
                 its pose cannot be optimized",
                graph.vertices[pose].id
            ),
            E::NotPositiveDefinite { pose } => format!(
                "{name}: the normal equations are not positive definite at vertex {} \
                 (an information matrix is indefinite, or zero along some direction)",
                graph.vertices[pose].id
            ),
            E::NonFiniteConstraint { constraint } => {
                format!("{name}:{}: the edge's measurement or information is not finite", graph.edges[constraint].line)
            }
            E::NonFinitePose { index } => format!("{name}: vertex {} has a non-finite pose", graph.vertices[index].id),
            other => format!("{name}: {other}"),
        }
    };
    let before = file_consistency(graph);
    let cancel = Cancel::new();
    let start = Instant::now();
    let (report, optimized): (OptimizeReport, Vec<Pose>) = match graph.kind {
        PoseKind::Planar => {
            let planar = |p: &Pose| match p {
                Pose::Planar(p) => Some(*p),
                Pose::Spatial(_) => None,
            };
            let (mut poses, constraints) = problem::<Isometry2<f64>, 3>(graph, name, &index, planar, symmetric::<3>)?;
            let report = levenberg_marquardt(&mut poses, &constraints, fixed, options, &cancel).map_err(explain)?;
            (report, poses.into_iter().map(Pose::Planar).collect())
        }
        PoseKind::Spatial => {
            let spatial = |p: &Pose| match p {
                Pose::Spatial(p) => Some(*p),
                Pose::Planar(_) => None,
            };
            let information = |upper: &[f64]| se3::information_from_g2o(&symmetric::<6>(upper));
            let (mut poses, constraints) = problem::<Isometry3<f64>, 6>(graph, name, &index, spatial, information)?;
            // Report g2o's χ² (quaternion-vector error), comparable with
            // g2o's and published values.
            let initial_chi2 = se3::g2o_chi2(&poses, &constraints);
            let mut report = levenberg_marquardt(&mut poses, &constraints, fixed, options, &cancel).map_err(explain)?;
            report.initial_chi2 = initial_chi2;
            report.final_chi2 = se3::g2o_chi2(&poses, &constraints);
            (report, poses.into_iter().map(Pose::Spatial).collect())
        }
    };
    let elapsed = start.elapsed();
    for (v, p) in graph.vertices.iter_mut().zip(optimized) {
        v.pose = p;
    }
    Ok(Summary { report, before, after: file_consistency(graph), elapsed, fixed_id })
}

/// The poses and constraints of `graph` in the group `P`: `pose` takes a
/// pose of that kind (`None` for the other), `information` maps an edge's
/// g2o information triangle onto the optimizer's coordinates. Errors name
/// the vertex or the edge's line; an information matrix must be positive
/// definite.
fn problem<P: PoseGroup<D>, const D: usize>(
    graph: &GraphFile,
    name: &str,
    index: &HashMap<u64, usize>,
    pose: fn(&Pose) -> Option<P>,
    information: fn(&[f64]) -> SMatrix<f64, D, D>,
) -> Result<(Vec<P>, Vec<Constraint<P, D>>), String> {
    let group = if D == 3 { "SE(2)" } else { "SE(3)" };
    let poses = graph
        .vertices
        .iter()
        .map(|v| pose(&v.pose).ok_or_else(|| format!("{name}: vertex {} is not {group} as the graph is", v.id)))
        .collect::<Result<Vec<P>, String>>()?;
    let constraints = graph
        .edges
        .iter()
        .map(|e| {
            let (Some(&from), Some(&to)) = (index.get(&e.from), index.get(&e.to)) else {
                return Err(format!("{name}:{}: the edge names a vertex without a pose", e.line));
            };
            let measurement =
                pose(&e.measurement).ok_or_else(|| format!("{name}:{}: the edge is not {group} as the graph is", e.line))?;
            let information = information(&e.information_upper);
            // A semidefinite information leaves a direction without
            // curvature: refused here, by line, before the factorization.
            if information.iter().all(|v| v.is_finite()) && information.cholesky().is_none() {
                return Err(format!("{name}:{}: the edge's information matrix is not positive definite", e.line));
            }
            Ok(Constraint { from, to, measurement, information })
        })
        .collect::<Result<Vec<_>, String>>()?;
    Ok((poses, constraints))
}

/// The numbers of a vertex record for `pose`, at full precision (`{}` on
/// f64 prints the shortest text that reads back as the same number).
fn values(pose: &Pose) -> String {
    let mut out = String::new();
    match pose {
        Pose::Planar(p) => {
            let _ = write!(out, "{} {} {}", p.translation.x, p.translation.y, p.rotation.angle());
        }
        Pose::Spatial(p) => {
            let (t, q) = (p.translation.vector, p.rotation.quaternion());
            let _ = write!(out, "{} {} {} {} {} {} {}", t.x, t.y, t.z, q.i, q.j, q.k, q.w);
        }
    }
    out
}

/// `original` (the text `optimized` was read from) with the vertex records'
/// poses replaced by `optimized`'s (see the module docs).
pub fn rewrite(original: &str, optimized: &GraphFile) -> String {
    let by_line: HashMap<usize, &alc_formats::Vertex> =
        optimized.vertices.iter().filter_map(|v| Some((v.line?, v))).collect();
    let first_edge = optimized.edges.iter().map(|e| e.line).min();
    let toro = original.lines().any(|l| l.split_whitespace().next() == Some("EDGE2"));
    let tag = match (optimized.kind, toro) {
        (PoseKind::Planar, true) => "VERTEX2",
        (PoseKind::Planar, false) => "VERTEX_SE2",
        (PoseKind::Spatial, _) => "VERTEX_SE3:QUAT",
    };
    let derived: Vec<&alc_formats::Vertex> = optimized.vertices.iter().filter(|v| v.line.is_none()).collect();
    let mut out = String::with_capacity(original.len() + 64 * derived.len());
    let write_derived = |out: &mut String| {
        for v in &derived {
            let _ = writeln!(out, "{tag} {} {}", v.id, values(&v.pose));
        }
    };
    for (i, line) in original.split_inclusive('\n').enumerate() {
        let number = i + 1;
        if Some(number) == first_edge {
            write_derived(&mut out);
        }
        match by_line.get(&number) {
            Some(v) => {
                let (content, ending) = match line.strip_suffix("\r\n") {
                    Some(c) => (c, "\r\n"),
                    None => line.strip_suffix('\n').map_or((line, ""), |c| (c, "\n")),
                };
                let (record, comment) = match content.find('#') {
                    Some(k) => (&content[..k], &content[k..]),
                    None => (content, ""),
                };
                let record_tag = record.split_whitespace().next().unwrap_or(tag);
                let _ = write!(out, "{record_tag} {} {}", v.id, values(&v.pose));
                if !comment.is_empty() {
                    let _ = write!(out, " {comment}");
                }
                out.push_str(ending);
            }
            None => out.push_str(line),
        }
    }
    if first_edge.is_none() {
        write_derived(&mut out);
    }
    out
}

/// `median m / max m over count` of one kind of edge's translation
/// residuals.
fn residuals(s: &alc_core::consistency::ResidualStats) -> String {
    format!("median {:.3} m, max {:.3} m over {}", s.median_translation, s.max_translation, s.count)
}

/// A two-line account of an optimization, for stderr: iterations, time,
/// χ², and the translation residuals of loop closures and odometry before
/// and after.
pub fn describe(name: &str, s: &Summary) -> String {
    let r = &s.report;
    format!(
        "{name}: optimized in {} iteration{} ({:.0} ms{}), chi2 {:.6e} -> {:.6e}, vertex {} fixed\n  \
         loop-closure residuals {} -> {}; odometry residuals {} -> {}",
        r.iterations,
        if r.iterations == 1 { "" } else { "s" },
        s.elapsed.as_secs_f64() * 1e3,
        if r.converged { "" } else { ", stopped at the iteration limit before converging" },
        r.initial_chi2,
        r.final_chi2,
        s.fixed_id,
        residuals(&s.before.loop_closures),
        residuals(&s.after.loop_closures),
        residuals(&s.before.odometry),
        residuals(&s.after.odometry),
    )
}
