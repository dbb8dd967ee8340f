//! Completing a graph: poses of vertices without a record, derived by
//! chaining edge measurements.

use super::records::Records;
use super::{GraphFile, GraphFileError, PoseKind, Vertex};
use alc_core::Pose;
use nalgebra::{Isometry2, Isometry3};
use std::collections::{BTreeMap, HashMap, VecDeque};

/// The identity pose of a kind.
fn identity(kind: PoseKind) -> Pose {
    match kind {
        PoseKind::Planar => Pose::Planar(Isometry2::identity()),
        PoseKind::Spatial => Pose::Spatial(Isometry3::identity()),
    }
}

/// `base · m` when `forward` (the pose of the edge's `to` from its `from`),
/// `base · m⁻¹` otherwise. `None` when the kinds differ (never, in a parsed
/// file) or the result is not finite.
pub(super) fn compose(base: &Pose, m: &Pose, forward: bool) -> Option<Pose> {
    let pose = match (base, m) {
        (Pose::Planar(b), Pose::Planar(m)) => Pose::Planar(if forward { b * m } else { b * m.inverse() }),
        (Pose::Spatial(b), Pose::Spatial(m)) => Pose::Spatial(if forward { b * m } else { b * m.inverse() }),
        _ => return None,
    };
    let finite = match &pose {
        Pose::Planar(p) => {
            p.translation.vector.iter().all(|v| v.is_finite()) && p.rotation.re.is_finite() && p.rotation.im.is_finite()
        }
        Pose::Spatial(p) => {
            p.translation.vector.iter().all(|v| v.is_finite()) && p.rotation.coords.iter().all(|v| v.is_finite())
        }
    };
    finite.then_some(pose)
}

/// Lists ids for a message, at most a few of them.
fn list_ids(ids: &[u64]) -> String {
    const SHOWN: usize = 10;
    let mut out = ids.iter().take(SHOWN).map(u64::to_string).collect::<Vec<_>>().join(", ");
    if ids.len() > SHOWN {
        out.push_str(&format!(" and {} more", ids.len() - SHOWN));
    }
    out
}

/// Derives the vertices that edges name but that have no record, checks the
/// `FIX` ids, and sorts.
///
/// In a file with vertex records, an edge naming a vertex without one is an
/// error at that edge's line (a typo in an id must not invent a keyframe).
/// Only a file of edges alone is chained: the lowest edge id is placed at
/// the identity, and a breadth-first
/// search over the edges, in either direction, gives every other vertex the
/// pose of the vertex it was reached from composed with the measurement
/// (inverted when the edge is traversed from `to` to `from`).
pub(super) fn assemble(records: Records, file: &str) -> Result<GraphFile, GraphFileError> {
    let Records { kind, vertices, edges, fixed, tags: (vertex_tag, edge_tag) } = records;

    // Every id in the graph, with its pose if it has one.
    let mut poses: BTreeMap<u64, Option<Pose>> = vertices.iter().map(|v| (v.id, Some(v.pose))).collect();
    let mut first_mention: HashMap<u64, usize> = HashMap::new();
    for e in &edges {
        for id in [e.from, e.to] {
            poses.entry(id).or_insert_with(|| {
                first_mention.insert(id, e.line);
                None
            });
        }
    }
    let mut derived = Vec::new();

    if !vertices.is_empty()
        && let Some((&id, &line)) = first_mention.iter().min_by_key(|&(&id, &line)| (line, id))
    {
        return Err(GraphFileError::at(file, line, format!("`{edge_tag}` names vertex {id}, which has no `{vertex_tag}` record")));
    }

    if !first_mention.is_empty() {
        let index: HashMap<u64, usize> = poses.keys().enumerate().map(|(i, &id)| (id, i)).collect();
        let ids: Vec<u64> = poses.keys().copied().collect();
        let mut known: Vec<Option<Pose>> = poses.values().copied().collect();
        let mut adjacency: Vec<Vec<(usize, bool)>> = vec![Vec::new(); ids.len()];
        for (k, e) in edges.iter().enumerate() {
            if let (Some(&a), Some(&b)) = (index.get(&e.from), index.get(&e.to)) {
                adjacency[a].push((k, true));
                adjacency[b].push((k, false));
            }
        }
        // No vertex records at all (else the check above failed): the
        // lowest id anchors the chain.
        known[0] = Some(identity(kind));
        let mut queue = VecDeque::from([0]);
        while let Some(u) = queue.pop_front() {
            let Some(base) = known[u] else { continue };
            for &(k, forward) in &adjacency[u] {
                let e = &edges[k];
                let Some(&v) = index.get(if forward { &e.to } else { &e.from }) else { continue };
                if known[v].is_some() {
                    continue;
                }
                let Some(pose) = compose(&base, &e.measurement, forward) else {
                    return Err(GraphFileError::at(
                        file,
                        e.line,
                        format!("the pose of vertex {} chained along this edge is not finite", ids[v]),
                    ));
                };
                known[v] = Some(pose);
                queue.push_back(v);
            }
        }

        let unreached: Vec<u64> = (0..ids.len()).filter(|&i| known[i].is_none()).map(|i| ids[i]).collect();
        if !unreached.is_empty() {
            let line = unreached.iter().filter_map(|id| first_mention.get(id)).min().copied().unwrap_or(0);
            let plural = if unreached.len() == 1 { "vertex" } else { "vertices" };
            // Only files without vertex records get here (see above).
            let message = format!(
                "{plural} {} named by edges cannot be placed: the file has no vertex records and no chain of \
                 edges joins them to vertex {}, where chaining starts",
                list_ids(&unreached),
                ids[0]
            );
            return Err(GraphFileError::at(file, line, message));
        }
        for (i, id) in ids.iter().enumerate() {
            if first_mention.contains_key(id) {
                derived.push(Vertex { id: *id, pose: known[i].unwrap_or(identity(kind)), line: None });
            }
        }
    }

    for &(id, line) in &fixed {
        if !poses.contains_key(&id) {
            return Err(GraphFileError::at(file, line, format!("`FIX` names vertex {id}, which is not in the graph")));
        }
    }
    let mut fixed: Vec<u64> = fixed.into_iter().map(|(id, _)| id).collect();
    fixed.sort_unstable();
    fixed.dedup();

    let mut vertices = vertices;
    vertices.extend(derived);
    vertices.sort_by_key(|v| v.id);
    Ok(GraphFile { kind, vertices, edges, fixed })
}
