//! Line-by-line parsing of TORO and g2o records.

use super::{FileEdge, GraphFileError, PoseKind, Vertex};
use alc_core::Pose;
use nalgebra::{Isometry2, Isometry3, Quaternion, Translation3, UnitQuaternion, Vector2};
use std::collections::HashMap;

/// How far a file's quaternion norm may be from 1 before it is rejected.
pub(super) const QUATERNION_NORM_TOLERANCE: f64 = 1e-3;

const SUPPORTED: &str = "VERTEX2, EDGE2, EQUIV (TORO); \
     VERTEX_SE2, EDGE_SE2, VERTEX_SE3:QUAT, EDGE_SE3:QUAT, FIX (g2o)";

const VERTEX2_FIELDS: &str = "id x y theta";
const EDGE2_FIELDS: &str = "i j dx dy dtheta I11 I12 I22 I33 I13 I23";
const VERTEX_SE2_FIELDS: &str = "id x y theta";
const EDGE_SE2_FIELDS: &str = "i j dx dy dtheta I11 I12 I13 I22 I23 I33";
const VERTEX_SE3_FIELDS: &str = "id x y z qx qy qz qw";
const EDGE_SE3_FIELDS: &str = "i j x y z qx qy qz qw \
     I11 I12 I13 I14 I15 I16 I22 I23 I24 I25 I26 I33 I34 I35 I36 I44 I45 I46 I55 I56 I66";

/// The two file dialects; a file uses one.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Dialect {
    Toro,
    G2o,
}

impl Dialect {
    fn name(self) -> &'static str {
        match self {
            Dialect::Toro => "TORO",
            Dialect::G2o => "g2o",
        }
    }
}

fn kind_name(kind: PoseKind) -> &'static str {
    match kind {
        PoseKind::Planar => "SE(2)",
        PoseKind::Spatial => "SE(3)",
    }
}

/// The records of a file, before missing vertices are derived.
#[derive(Debug)]
pub(super) struct Records {
    pub kind: PoseKind,
    /// Vertices with a record, in file order, ids unique.
    pub vertices: Vec<Vertex>,
    pub edges: Vec<FileEdge>,
    /// `(id, line)` of every id named by a `FIX` record.
    pub fixed: Vec<(u64, usize)>,
    /// The file's vertex and edge tags (`VERTEX_SE2`, `EDGE_SE2`, …), for
    /// messages.
    pub tags: (&'static str, &'static str),
}

/// A token for an error message: escaped and cut to a readable length.
pub(super) fn quote(token: &str) -> String {
    const MAX: usize = 32;
    let mut out: String = token.chars().take(MAX).collect::<String>().escape_debug().collect();
    if token.chars().nth(MAX).is_some() {
        out.push('…');
    }
    format!("`{out}`")
}

/// One non-empty line split into its tag and fields.
struct Line<'a> {
    file: &'a str,
    number: usize,
    tag: &'a str,
    fields: Vec<&'a str>,
}

impl Line<'_> {
    fn error(&self, message: impl Into<String>) -> GraphFileError {
        GraphFileError::at(self.file, self.number, message)
    }

    /// Checks that there are exactly as many fields as `names` lists.
    fn expect_fields(&self, names: &str) -> Result<(), GraphFileError> {
        let expected = names.split_ascii_whitespace().count();
        if self.fields.len() == expected {
            Ok(())
        } else {
            Err(self.error(format!("`{}` needs {expected} fields ({names}), found {}", self.tag, self.fields.len())))
        }
    }

    fn field_name(names: &str, k: usize) -> &str {
        names.split_ascii_whitespace().nth(k).unwrap_or("?")
    }

    fn id(&self, names: &str, k: usize) -> Result<u64, GraphFileError> {
        let token = self.fields.get(k).copied().unwrap_or("");
        token.parse::<u64>().map_err(|_| {
            self.error(format!(
                "`{}` field {}: {} is not a vertex id (a non-negative integer)",
                self.tag,
                Self::field_name(names, k),
                quote(token)
            ))
        })
    }

    fn number(&self, names: &str, k: usize) -> Result<f64, GraphFileError> {
        let token = self.fields.get(k).copied().unwrap_or("");
        let name = Self::field_name(names, k);
        match token.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            Ok(_) => Err(self.error(format!("`{}` field {name}: {} is not finite", self.tag, quote(token)))),
            Err(_) => Err(self.error(format!("`{}` field {name}: {} is not a number", self.tag, quote(token)))),
        }
    }

    fn numbers(&self, names: &str, range: std::ops::Range<usize>) -> Result<Vec<f64>, GraphFileError> {
        range.map(|k| self.number(names, k)).collect()
    }

    /// Fields `first..first + 3` as an SE(2) pose `x y θ`.
    fn planar(&self, names: &str, first: usize) -> Result<Pose, GraphFileError> {
        let v = self.numbers(names, first..first + 3)?;
        Ok(Pose::Planar(Isometry2::new(Vector2::new(v[0], v[1]), v[2])))
    }

    /// Fields `first..first + 7` as an SE(3) pose `x y z qx qy qz qw`.
    fn spatial(&self, names: &str, first: usize) -> Result<Pose, GraphFileError> {
        let v = self.numbers(names, first..first + 7)?;
        let q = Quaternion::new(v[6], v[3], v[4], v[5]);
        let norm = q.norm();
        if !norm.is_finite() || (norm - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
            return Err(self.error(format!(
                "`{}` quaternion (qx qy qz qw) has norm {norm}, not 1 (tolerance {QUATERNION_NORM_TOLERANCE})",
                self.tag
            )));
        }
        let rotation = UnitQuaternion::new_normalize(q);
        Ok(Pose::Spatial(Isometry3::from_parts(Translation3::new(v[0], v[1], v[2]), rotation)))
    }

    /// Fields `0, 1` as the edge's ends; an edge must join two vertices.
    fn ends(&self, names: &str) -> Result<(u64, u64), GraphFileError> {
        let from = self.id(names, 0)?;
        let to = self.id(names, 1)?;
        if from == to {
            return Err(self.error(format!("`{}` joins vertex {from} to itself", self.tag)));
        }
        Ok((from, to))
    }
}

/// What a parsed line adds to the graph.
enum Record {
    Vertex(Vertex),
    Edge(FileEdge),
    Fix(Vec<u64>),
    Ignored,
}

/// The dialect and pose kind of a tag, `None` when the tag is unknown.
fn classify(tag: &str) -> Option<(Dialect, Option<PoseKind>)> {
    Some(match tag {
        "VERTEX2" | "EDGE2" => (Dialect::Toro, Some(PoseKind::Planar)),
        "EQUIV" => (Dialect::Toro, None),
        "VERTEX_SE2" | "EDGE_SE2" => (Dialect::G2o, Some(PoseKind::Planar)),
        "VERTEX_SE3:QUAT" | "EDGE_SE3:QUAT" => (Dialect::G2o, Some(PoseKind::Spatial)),
        "FIX" => (Dialect::G2o, None),
        _ => return None,
    })
}

fn parse_record(line: &Line<'_>) -> Result<Record, GraphFileError> {
    let n = line.number;
    match line.tag {
        "VERTEX2" | "VERTEX_SE2" => {
            let names = if line.tag == "VERTEX2" { VERTEX2_FIELDS } else { VERTEX_SE2_FIELDS };
            line.expect_fields(names)?;
            let id = line.id(names, 0)?;
            let pose = line.planar(names, 1)?;
            Ok(Record::Vertex(Vertex { id, pose, line: Some(n) }))
        }
        "VERTEX_SE3:QUAT" => {
            let names = VERTEX_SE3_FIELDS;
            line.expect_fields(names)?;
            let id = line.id(names, 0)?;
            let pose = line.spatial(names, 1)?;
            Ok(Record::Vertex(Vertex { id, pose, line: Some(n) }))
        }
        "EDGE2" => {
            let names = EDGE2_FIELDS;
            line.expect_fields(names)?;
            let (from, to) = line.ends(names)?;
            let measurement = line.planar(names, 2)?;
            // TORO: I11 I12 I22 I33 I13 I23 -> g2o: I11 I12 I13 I22 I23 I33.
            let t = line.numbers(names, 5..11)?;
            let information_upper = vec![t[0], t[1], t[4], t[2], t[5], t[3]];
            Ok(Record::Edge(FileEdge { from, to, measurement, information_upper, line: n }))
        }
        "EDGE_SE2" => {
            let names = EDGE_SE2_FIELDS;
            line.expect_fields(names)?;
            let (from, to) = line.ends(names)?;
            let measurement = line.planar(names, 2)?;
            let information_upper = line.numbers(names, 5..11)?;
            Ok(Record::Edge(FileEdge { from, to, measurement, information_upper, line: n }))
        }
        "EDGE_SE3:QUAT" => {
            let names = EDGE_SE3_FIELDS;
            line.expect_fields(names)?;
            let (from, to) = line.ends(names)?;
            let measurement = line.spatial(names, 2)?;
            let information_upper = line.numbers(names, 9..30)?;
            Ok(Record::Edge(FileEdge { from, to, measurement, information_upper, line: n }))
        }
        "FIX" => {
            if line.fields.is_empty() {
                return Err(line.error("`FIX` needs at least one vertex id"));
            }
            let ids = (0..line.fields.len())
                .map(|k| {
                    let token = line.fields[k];
                    token.parse::<u64>().map_err(|_| {
                        line.error(format!("`FIX`: {} is not a vertex id (a non-negative integer)", quote(token)))
                    })
                })
                .collect::<Result<Vec<_>, _>>()?;
            Ok(Record::Fix(ids))
        }
        // EQUIV (TORO): declares two vertices the same place; ignored.
        _ => Ok(Record::Ignored),
    }
}

/// Parses every line; checks that the file keeps to one dialect and one pose
/// kind and that vertex ids are unique.
pub(super) fn parse_records(text: &str, file: &str) -> Result<Records, GraphFileError> {
    let mut dialect: Option<(Dialect, usize, &str)> = None;
    let mut kind: Option<(PoseKind, usize, &str)> = None;
    let mut vertices = Vec::new();
    let mut vertex_lines: HashMap<u64, usize> = HashMap::new();
    let mut edges = Vec::new();
    let mut fixed = Vec::new();

    for (index, raw) in text.lines().enumerate() {
        let number = index + 1;
        let content = raw.split('#').next().unwrap_or("");
        let mut tokens = content.split_ascii_whitespace();
        let Some(tag) = tokens.next() else { continue };
        let line = Line { file, number, tag, fields: tokens.collect() };

        let Some((tag_dialect, tag_kind)) = classify(tag) else {
            return Err(line.error(format!("unknown record type {} (supported: {SUPPORTED})", quote(tag))));
        };
        match dialect {
            None => dialect = Some((tag_dialect, number, tag)),
            Some((d, first, first_tag)) if d != tag_dialect => {
                return Err(line.error(format!(
                    "`{tag}` is a {} record, but this file is {} (line {first} has `{first_tag}`)",
                    tag_dialect.name(),
                    d.name()
                )));
            }
            Some(_) => {}
        }
        if let Some(tag_kind) = tag_kind {
            match kind {
                None => kind = Some((tag_kind, number, tag)),
                Some((k, first, first_tag)) if k != tag_kind => {
                    return Err(line.error(format!(
                        "`{tag}` is an {} record, but this file is {} (line {first} has `{first_tag}`)",
                        kind_name(tag_kind),
                        kind_name(k)
                    )));
                }
                Some(_) => {}
            }
        }

        match parse_record(&line)? {
            Record::Vertex(v) => {
                if let Some(first) = vertex_lines.insert(v.id, number) {
                    return Err(line.error(format!("vertex {} is defined twice (first at line {first})", v.id)));
                }
                vertices.push(v);
            }
            Record::Edge(e) => edges.push(e),
            Record::Fix(ids) => fixed.extend(ids.into_iter().map(|id| (id, number))),
            Record::Ignored => {}
        }
    }

    let Some((kind, _, _)) = kind else {
        return Err(GraphFileError::whole(file, "no vertex or edge records: not a pose graph file"));
    };
    let tags = match (dialect.map(|(d, _, _)| d), kind) {
        (Some(Dialect::Toro), _) => ("VERTEX2", "EDGE2"),
        (_, PoseKind::Planar) => ("VERTEX_SE2", "EDGE_SE2"),
        (_, PoseKind::Spatial) => ("VERTEX_SE3:QUAT", "EDGE_SE3:QUAT"),
    };
    Ok(Records { kind, vertices, edges, fixed, tags })
}
