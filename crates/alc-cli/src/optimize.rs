//! `alc optimize` and `--optimize`: the core's pose-graph optimizer
//! ([`alc_core::optimize`], Levenberg–Marquardt on SE(2) or SE(3)) run on a
//! graph file, and the file written back in its own format.
//!
//! The gauge is the first `FIX`ed vertex, or the vertex with the lowest id.
//! g2o information is over `(x, y, θ)` in 2D, as the optimizer's; in 3D it
//! is over `(x, y, z, qx, qy, qz)` and is mapped onto the rotation vector by
//! [`information_from_g2o`](alc_core::optimize::se3::information_from_g2o).
//!
//! Writing ([`rewrite`]) changes only the numbers of the vertex records:
//! every other line (edges, `FIX`, `EQUIV`, comments, blank lines) is copied
//! byte for byte, and a vertex record keeps its tag, id and trailing
//! comment. Vertices the file had no record for (derived by chaining edges)
//! get a record, in the file's vertex tag, before the first edge.

use alc_core::Pose;
use alc_core::optimize::{OptimizeOptions, OptimizeReport, se2, se3};
use alc_formats::{GraphFile, PoseKind};
use nalgebra::{Isometry2, Isometry3, Matrix3, Matrix6};
use std::collections::HashMap;
use std::fmt::Write;
use std::time::{Duration, Instant};

/// What an optimization did.
#[derive(Clone, Debug)]
pub struct Summary {
    /// The optimizer's report.
    pub report: OptimizeReport,
    /// Wall time of the optimization.
    pub elapsed: Duration,
    /// Id of the vertex held fixed.
    pub fixed_id: u64,
}

/// The symmetric matrix from its upper triangle, row by row.
fn symmetric<const D: usize>(upper: &[f64]) -> nalgebra::SMatrix<f64, D, D> {
    let mut m = nalgebra::SMatrix::<f64, D, D>::zeros();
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
    let ends = |e: &alc_formats::FileEdge| -> Result<(usize, usize), String> {
        match (index.get(&e.from), index.get(&e.to)) {
            (Some(&a), Some(&b)) => Ok((a, b)),
            _ => Err(format!("{name}:{}: the edge names a vertex without a pose", e.line)),
        }
    };
    let explain = |e: alc_core::optimize::OptimizeError| -> String {
        use alc_core::optimize::OptimizeError as E;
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
    let start = Instant::now();
    let report = match graph.kind {
        PoseKind::Planar => {
            let mut poses: Vec<Isometry2<f64>> = Vec::with_capacity(graph.vertices.len());
            for v in &graph.vertices {
                match v.pose {
                    Pose::Planar(p) => poses.push(p),
                    Pose::Spatial(_) => return Err(format!("{name}: vertex {} is SE(3) in an SE(2) graph", v.id)),
                }
            }
            let mut constraints = Vec::with_capacity(graph.edges.len());
            for e in &graph.edges {
                let (from, to) = ends(e)?;
                let Pose::Planar(measurement) = e.measurement else {
                    return Err(format!("{name}:{}: an SE(3) edge in an SE(2) graph", e.line));
                };
                let information: Matrix3<f64> = symmetric::<3>(&e.information_upper);
                constraints.push(se2::Constraint { from, to, measurement, information });
            }
            let report = se2::optimize(&mut poses, &constraints, fixed, options).map_err(explain)?;
            for (v, p) in graph.vertices.iter_mut().zip(poses) {
                v.pose = Pose::Planar(p);
            }
            report
        }
        PoseKind::Spatial => {
            let mut poses: Vec<Isometry3<f64>> = Vec::with_capacity(graph.vertices.len());
            for v in &graph.vertices {
                match v.pose {
                    Pose::Spatial(p) => poses.push(p),
                    Pose::Planar(_) => return Err(format!("{name}: vertex {} is SE(2) in an SE(3) graph", v.id)),
                }
            }
            let mut constraints = Vec::with_capacity(graph.edges.len());
            for e in &graph.edges {
                let (from, to) = ends(e)?;
                let Pose::Spatial(measurement) = e.measurement else {
                    return Err(format!("{name}:{}: an SE(2) edge in an SE(3) graph", e.line));
                };
                let information: Matrix6<f64> = se3::information_from_g2o(&symmetric::<6>(&e.information_upper));
                constraints.push(se3::Constraint { from, to, measurement, information });
            }
            let mut report = se3::optimize(&mut poses, &constraints, fixed, options).map_err(explain)?;
            // Report g2o's χ² (quaternion-vector error), comparable with
            // g2o's and published values.
            let before: Vec<Isometry3<f64>> = graph
                .vertices
                .iter()
                .map(|v| match v.pose {
                    Pose::Spatial(p) => p,
                    Pose::Planar(_) => Isometry3::identity(),
                })
                .collect();
            report.initial_chi2 = se3::g2o_chi2(&before, &constraints);
            report.final_chi2 = se3::g2o_chi2(&poses, &constraints);
            for (v, p) in graph.vertices.iter_mut().zip(poses) {
                v.pose = Pose::Spatial(p);
            }
            report
        }
    };
    Ok(Summary { report, elapsed: start.elapsed(), fixed_id })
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

/// A one-line account of an optimization, for stderr.
pub fn describe(name: &str, s: &Summary) -> String {
    let r = &s.report;
    format!(
        "{name}: optimized in {} iteration{} ({:.0} ms{}), chi2 {:.6e} -> {:.6e}, vertex {} fixed",
        r.iterations,
        if r.iterations == 1 { "" } else { "s" },
        s.elapsed.as_secs_f64() * 1e3,
        if r.converged { "" } else { ", stopped at the iteration limit before converging" },
        r.initial_chi2,
        r.final_chi2,
        s.fixed_id
    )
}
