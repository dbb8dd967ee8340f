//! Requests built from the files robots already have: a pose graph (g2o
//! 2D/3D or TORO, see [`crate::read_graph`]), a ROS map (YAML + image, see
//! [`crate::ros_map`]), and two small optional text files, plus
//! parameters as proto3 JSON.
//!
//! **Lighthouses** (`Lighthouse` of the proto, Sec. V-A): one per line, the
//! lighthouse's id and then the ids of the keyframes of its 360° rotation:
//!
//! ```text
//! # lighthouse_id keyframe_id...
//! 0 40 41 42 43 44 45
//! 1 212 213 214 215 216 217
//! ```
//!
//! **View scores** (`s_v` of Eq. 9, in [0, 1]): one keyframe per line, its
//! id and its score. Keyframes not listed get [`RequestFiles::default_view_score`].
//!
//! ```text
//! # keyframe_id view_score
//! 0 0.82
//! 1 0.64
//! ```
//!
//! In both, `#` starts a comment to the end of the line and blank lines are
//! skipped; fields are separated by spaces or tabs. Every error names the
//! file and the line.

use crate::{GraphFile, GraphFileError, ros_map::RosMapError};
use alc_wire as proto;
use std::collections::{HashMap, HashSet};
use std::fmt;
use std::path::{Path, PathBuf};

/// Why a request could not be built from files. Displays as
/// `file:line: message` (or `file: message`).
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum FileError {
    /// The pose graph file.
    #[error(transparent)]
    Graph(#[from] GraphFileError),
    /// The ROS map (its YAML or image).
    #[error(transparent)]
    Map(#[from] RosMapError),
    /// A lighthouse, view score or JSON file, or a robot keyframe that the
    /// graph lacks.
    #[error("{0}")]
    Other(Located),
}

/// A message about a place in a file.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Located {
    /// The file, as given.
    pub file: String,
    /// 1-based line, when one line is to blame.
    pub line: Option<usize>,
    /// What is wrong.
    pub message: String,
}

impl fmt::Display for Located {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.line {
            Some(line) => write!(f, "{}:{}: {}", self.file, line, self.message),
            None => write!(f, "{}: {}", self.file, self.message),
        }
    }
}

fn at(file: &str, line: Option<usize>, message: impl Into<String>) -> FileError {
    FileError::Other(Located { file: file.to_owned(), line, message: message.into() })
}

fn read_text(path: &Path) -> Result<String, FileError> {
    let name = path.display().to_string();
    std::fs::read_to_string(path).map_err(|e| at(&name, None, format!("cannot read: {e}")))
}

/// The records of a small text file: `(line number, fields)` of every line
/// that is not blank or a comment.
fn records(text: &str) -> impl Iterator<Item = (usize, Vec<&str>)> {
    text.lines().enumerate().filter_map(|(i, line)| {
        let content = line.split('#').next().unwrap_or("");
        let fields: Vec<&str> = content.split_whitespace().collect();
        (!fields.is_empty()).then_some((i + 1, fields))
    })
}

fn id(file: &str, line: usize, what: &str, token: &str) -> Result<u64, FileError> {
    token.parse().map_err(|_| at(file, Some(line), format!("{what} {token:?} is not a non-negative integer")))
}

/// Marks a record's id as taken; fails if an earlier record took it.
type Claim<'a> = dyn FnMut(u64) -> Result<(), FileError> + 'a;

/// Reads the [`records`] of a file in which each record has an id, each
/// with `parse(line, fields, claim)`. `parse` calls `claim(id)` where a
/// repeated id is to be blamed (before or after checking the rest of the
/// line, as the file's format has it); the claim fails with
/// `duplicate(id, first_line)`, the line of the earlier record with that
/// id. Stops at the first error.
fn keyed_records<T>(
    text: &str,
    name: &str,
    duplicate: impl Fn(u64, usize) -> String,
    mut parse: impl FnMut(usize, &[&str], &mut Claim) -> Result<T, FileError>,
) -> Result<Vec<T>, FileError> {
    let mut first_lines: HashMap<u64, usize> = HashMap::new();
    records(text)
        .map(|(line, fields)| {
            let mut claim = |key| match first_lines.get(&key) {
                Some(&first) => Err(at(name, Some(line), duplicate(key, first))),
                None => {
                    first_lines.insert(key, line);
                    Ok(())
                }
            };
            parse(line, &fields, &mut claim)
        })
        .collect()
}

/// The text [`records`] reads back: the comment line `# {header}`, then one
/// line per record with its fields separated by spaces.
fn format_records<R: IntoIterator<Item: fmt::Display>>(header: &str, records: impl IntoIterator<Item = R>) -> String {
    let mut out = format!("# {header}\n");
    for record in records {
        let mut separator = "";
        for field in record {
            out.push_str(separator);
            out.push_str(&field.to_string());
            separator = " ";
        }
        out.push('\n');
    }
    out
}

/// Parses a lighthouse file (see the module doc); `name` is used in errors.
pub fn parse_lighthouses(text: &str, name: &str) -> Result<Vec<proto::Lighthouse>, FileError> {
    let duplicate = |lighthouse, first| format!("lighthouse {lighthouse} is already defined on line {first}");
    keyed_records(text, name, duplicate, |line, fields, claim| {
        let lighthouse = id(name, line, "lighthouse id", fields[0])?;
        claim(lighthouse)?;
        if fields.len() < 2 {
            return Err(at(name, Some(line), format!("lighthouse {lighthouse} lists no keyframes (expected `id keyframe_id...`)")));
        }
        let keyframe_ids = fields[1..].iter().map(|t| id(name, line, "keyframe id", t)).collect::<Result<_, _>>()?;
        Ok(proto::Lighthouse { id: lighthouse, keyframe_ids })
    })
}

/// Parses a view score file (see the module doc); `name` is used in errors.
pub fn parse_view_scores(text: &str, name: &str) -> Result<HashMap<u64, f64>, FileError> {
    let duplicate = |keyframe, first| format!("keyframe {keyframe} already has a view score on line {first}");
    let scores = keyed_records(text, name, duplicate, |line, fields, claim| {
        if fields.len() != 2 {
            return Err(at(name, Some(line), format!("expected `keyframe_id view_score`, got {} fields", fields.len())));
        }
        let keyframe = id(name, line, "keyframe id", fields[0])?;
        let score: f64 = fields[1]
            .parse()
            .ok()
            .filter(|s: &f64| (0.0..=1.0).contains(s))
            .ok_or_else(|| at(name, Some(line), format!("view score {:?} is not a number in [0, 1]", fields[1])))?;
        claim(keyframe)?;
        Ok((keyframe, score))
    })?;
    Ok(scores.into_iter().collect())
}

/// The lighthouse file format of [`parse_lighthouses`].
pub fn format_lighthouses(lighthouses: &[proto::Lighthouse]) -> String {
    format_records("lighthouse_id keyframe_id...", lighthouses.iter().map(|l| std::iter::once(&l.id).chain(&l.keyframe_ids)))
}

/// The view score file format of [`parse_view_scores`], every keyframe of
/// `graph` in order.
pub fn format_view_scores(graph: &proto::PoseGraph) -> String {
    format_records("keyframe_id view_score", graph.keyframes.iter().map(|k| [k.id.to_string(), k.view_score.to_string()]))
}

/// Parses proto3 JSON text (see [`alc_wire::json`]) as the message
/// `full_name`; `name` is used in errors, which give the line.
pub fn from_json<M: prost::Message + Default>(text: &str, full_name: &str, name: &str) -> Result<M, FileError> {
    alc_wire::json::from_json(text, full_name).map_err(|e| at(name, e.line, e.message))
}

/// Reads a proto3 JSON file as the message `full_name`.
pub fn read_json<M: prost::Message + Default>(path: &Path, full_name: &str) -> Result<M, FileError> {
    from_json(&read_text(path)?, full_name, &path.display().to_string())
}

/// The files (and in-memory options) a request is built from.
#[derive(Clone, Debug)]
pub struct RequestFiles {
    /// Pose graph: g2o (SE(2) or SE(3)) or TORO.
    pub graph: PathBuf,
    /// ROS map_server YAML; its image is found relative to it. `None`:
    /// plan without a map (`graph_only`: `l_M` is the straight-line `d`).
    pub map: Option<PathBuf>,
    /// Optional lighthouse file.
    pub lighthouses: Option<PathBuf>,
    /// Optional view score file.
    pub view_scores: Option<PathBuf>,
    /// View score of keyframes the view score file does not list (or of
    /// all, without one). Default 1.0.
    pub default_view_score: f64,
    /// The robot's keyframe. Default: the highest id that has a vertex
    /// record in the graph file, never a vertex chained from edges; a file
    /// of edges alone has no default (an error asks for one).
    pub robot_keyframe: Option<u64>,
    /// Traversability options; `None`: the server's defaults.
    pub traversability: Option<proto::Traversability>,
    /// Planner parameters; `None`: the server's defaults.
    pub parameters: Option<proto::PlannerParameters>,
}

impl RequestFiles {
    /// The graph and map, with every other option at its default.
    pub fn new(graph: impl Into<PathBuf>, map: impl Into<PathBuf>) -> Self {
        Self {
            graph: graph.into(),
            map: Some(map.into()),
            lighthouses: None,
            view_scores: None,
            default_view_score: 1.0,
            robot_keyframe: None,
            traversability: None,
            parameters: None,
        }
    }

    /// Reads the files into a `ComputeTargetRequest`. Checks what the files
    /// can be blamed for (a lighthouse or view score naming a keyframe the
    /// graph lacks, a robot keyframe not in it) here, with file and line;
    /// the server checks the rest.
    pub fn compute_target_request(&self) -> Result<proto::ComputeTargetRequest, FileError> {
        let graph = crate::read_graph(&self.graph)?;
        let grid = self.map.as_deref().map(crate::ros_map::read_ros_map).transpose()?;
        self.request_from(&graph, grid.as_ref())
    }

    /// [`Self::compute_target_request`] with the time since the last loop
    /// closure, as a `ShouldTriggerRequest`.
    pub fn should_trigger_request(&self, seconds_since_last_loop_closure: f64) -> Result<proto::ShouldTriggerRequest, FileError> {
        Ok(self.compute_target_request()?.should_trigger_request(seconds_since_last_loop_closure))
    }

    /// The request from a graph and grid already in memory, with this
    /// struct's lighthouse and view score files and options; without a
    /// grid, a `graph_only` request.
    pub fn request_from(&self, graph: &GraphFile, grid: Option<&alc_core::grid::OccupancyGrid>) -> Result<proto::ComputeTargetRequest, FileError> {
        let graph_name = self.graph.display().to_string();
        let ids: HashSet<u64> = graph.vertices.iter().map(|v| v.id).collect();
        let robot = match self.robot_keyframe {
            Some(r) if ids.contains(&r) => r,
            Some(r) => return Err(at(&graph_name, None, format!("the robot keyframe {r} is not in the pose graph"))),
            // Never a vertex whose pose was chained from edges: in a file
            // with vertex records there are none (a dangling edge id is an
            // error), and a file of edges alone has no recorded vertex to
            // default to.
            None => graph.vertices.iter().filter(|v| v.line.is_some()).map(|v| v.id).max().ok_or_else(|| {
                at(
                    &graph_name,
                    None,
                    "the pose graph has no vertex records (its poses are chained from its edges), so there is no default \
                     robot keyframe: name one",
                )
            })?,
        };
        let check = |file: &Path, text: &str, what: &str, keyframes: &mut dyn Iterator<Item = u64>| -> Result<(), FileError> {
            for k in keyframes {
                if !ids.contains(&k) {
                    // Find the line naming it, for the message.
                    let line = records(text).find(|(_, f)| f.iter().any(|t| t.parse() == Ok(k))).map(|(n, _)| n);
                    return Err(at(&file.display().to_string(), line, format!("{what} names keyframe {k}, which is not in {graph_name}")));
                }
            }
            Ok(())
        };
        let lighthouses = match &self.lighthouses {
            Some(path) => {
                let text = read_text(path)?;
                let lighthouses = parse_lighthouses(&text, &path.display().to_string())?;
                check(path, &text, "a lighthouse", &mut lighthouses.iter().flat_map(|l| l.keyframe_ids.iter().copied()))?;
                lighthouses
            }
            None => Vec::new(),
        };
        let scores = match &self.view_scores {
            Some(path) => {
                let text = read_text(path)?;
                let scores = parse_view_scores(&text, &path.display().to_string())?;
                let mut listed: Vec<u64> = scores.keys().copied().collect();
                listed.sort_unstable();
                check(path, &text, "a view score", &mut listed.into_iter())?;
                scores
            }
            None => HashMap::new(),
        };
        let default = self.default_view_score;
        Ok(proto::ComputeTargetRequest {
            graph: Some(graph.to_proto_graph(robot, |id| scores.get(&id).copied().unwrap_or(default))),
            map: grid.map(crate::grid_to_proto),
            graph_only: grid.is_none(),
            traversability: self.traversability,
            lighthouses,
            parameters: self.parameters,
            ..Default::default()
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lighthouses_parse_with_comments_and_blank_lines() {
        let text = "# lighthouses\n\n0 4 5 6  # first\n\t7\t8 9\n";
        let l = parse_lighthouses(text, "l.txt").unwrap();
        assert_eq!(l, vec![proto::Lighthouse { id: 0, keyframe_ids: vec![4, 5, 6] }, proto::Lighthouse { id: 7, keyframe_ids: vec![8, 9] }]);
        assert_eq!(parse_lighthouses(&format_lighthouses(&l), "again").unwrap(), l);
    }

    #[test]
    fn lighthouse_errors_name_file_and_line() {
        let cases = [
            ("0 1 2\n\n3\n", "l.txt:3: lighthouse 3 lists no keyframes (expected `id keyframe_id...`)"),
            ("0 1 2\n0 3\n", "l.txt:2: lighthouse 0 is already defined on line 1"),
            ("# x\n0 1 -2\n", "l.txt:2: keyframe id \"-2\" is not a non-negative integer"),
            ("x 1\n", "l.txt:1: lighthouse id \"x\" is not a non-negative integer"),
        ];
        for (text, message) in cases {
            assert_eq!(parse_lighthouses(text, "l.txt").unwrap_err().to_string(), message, "{text:?}");
        }
    }

    #[test]
    fn view_scores_parse_and_errors_name_file_and_line() {
        let s = parse_view_scores("0 0.5\n# c\n3 1\n", "v.txt").unwrap();
        assert_eq!((s[&0], s[&3], s.len()), (0.5, 1.0, 2));
        let cases = [
            ("0 1.5\n", "v.txt:1: view score \"1.5\" is not a number in [0, 1]"),
            ("0 NaN\n", "v.txt:1: view score \"NaN\" is not a number in [0, 1]"),
            ("\n0 0.5 1\n", "v.txt:2: expected `keyframe_id view_score`, got 3 fields"),
            ("1 0.5\n1 0.6\n", "v.txt:2: keyframe 1 already has a view score on line 1"),
        ];
        for (text, message) in cases {
            assert_eq!(parse_view_scores(text, "v.txt").unwrap_err().to_string(), message, "{text:?}");
        }
    }

    #[test]
    fn files_are_written_exactly() {
        let lighthouses = [
            proto::Lighthouse { id: 0, keyframe_ids: vec![4, 5, 6] },
            proto::Lighthouse { id: 7, keyframe_ids: vec![8] },
            proto::Lighthouse { id: 9, keyframe_ids: vec![] },
        ];
        assert_eq!(format_lighthouses(&lighthouses), "# lighthouse_id keyframe_id...\n0 4 5 6\n7 8\n9\n");
        assert_eq!(format_lighthouses(&[]), "# lighthouse_id keyframe_id...\n");
        let keyframe = |id, view_score| proto::Keyframe { id, view_score, pose: None };
        let graph = proto::PoseGraph { keyframes: vec![keyframe(3, 0.5), keyframe(1, 1.0), keyframe(2, 0.125), keyframe(0, 0.0)], ..Default::default() };
        let text = format_view_scores(&graph);
        assert_eq!(text, "# keyframe_id view_score\n3 0.5\n1 1\n2 0.125\n0 0\n");
        assert_eq!(parse_view_scores(&text, "v.txt").unwrap(), HashMap::from([(3, 0.5), (1, 1.0), (2, 0.125), (0, 0.0)]));
    }

    #[test]
    fn each_file_checks_a_line_in_its_own_order() {
        // A repeated lighthouse id is blamed before the rest of its line...
        assert_eq!(parse_lighthouses("0 1\n0\n", "l.txt").unwrap_err().to_string(), "l.txt:2: lighthouse 0 is already defined on line 1");
        assert_eq!(parse_lighthouses("0 1\n0 x\n", "l.txt").unwrap_err().to_string(), "l.txt:2: lighthouse 0 is already defined on line 1");
        // ...a repeated keyframe of a view score file after it.
        assert_eq!(parse_view_scores("1 0.5\n1\n", "v.txt").unwrap_err().to_string(), "v.txt:2: expected `keyframe_id view_score`, got 1 fields");
        assert_eq!(parse_view_scores("1 0.5\n1 2\n", "v.txt").unwrap_err().to_string(), "v.txt:2: view score \"2\" is not a number in [0, 1]");
        // The first error in the file wins.
        assert_eq!(parse_lighthouses("0 1\n0 2\n0 3\n", "l.txt").unwrap_err().to_string(), "l.txt:2: lighthouse 0 is already defined on line 1");
    }

    #[test]
    fn json_errors_name_the_file_and_the_line() {
        let e = from_json::<proto::PlannerParameters>("{\n  \"travelCostWeight\": 1,\n  \"nope\": 2\n}", "alc.v1.PlannerParameters", "p.json")
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("p.json:3: not a alc.v1.PlannerParameters in proto3 JSON"), "{e}");
    }
}
