//! The files robots already have, read into the core's and the wire's
//! types: pose graphs (TORO 2D `.graph`, g2o 2D/3D `.g2o`; this page),
//! ROS `map_server` occupancy maps (YAML + image, [`ros_map`]), lighthouse
//! and view-score files and whole requests built from them ([`requests`]),
//! and g2o written back ([`write_g2o`]).
//!
//! It must not depend on a transport, tokio or anything of the server.
//!
//!
//! [`read_graph`] and [`parse_graph`] turn a file into a [`GraphFile`]; the
//! format is recognised by the record tags, not by the file name:
//!
//! | tag | dialect | fields after the tag |
//! | --- | --- | --- |
//! | `VERTEX2` | TORO | `id x y θ` |
//! | `EDGE2` | TORO | `i j dx dy dθ I11 I12 I22 I33 I13 I23` |
//! | `EQUIV` | TORO | ignored |
//! | `VERTEX_SE2` | g2o | `id x y θ` |
//! | `EDGE_SE2` | g2o | `i j dx dy dθ I11 I12 I13 I22 I23 I33` |
//! | `VERTEX_SE3:QUAT` | g2o | `id x y z qx qy qz qw` |
//! | `EDGE_SE3:QUAT` | g2o | `i j x y z qx qy qz qw` + 21 information entries |
//! | `FIX` | g2o | one or more vertex ids |
//!
//! Blank lines and `#` comments (to the end of the line) are skipped; any
//! other tag is an error. A file uses one dialect and one pose kind.
//!
//! An edge's measurement is the pose of `j` in the frame of `i`
//! (`x_i⁻¹ · x_j`). Its information is kept as the upper triangle in g2o
//! order (row by row), which is also the proto's: TORO's entries are
//! reordered.
//!
//! In a file with vertex records, an edge that names a vertex without one
//! is an error naming the file and the edge's line (`graph.g2o:17:
//! `EDGE_SE2` names vertex 9999, which has no `VERTEX_SE2` record`): a typo
//! in an id must not invent a keyframe. A file of edges alone (no vertex
//! records) gets its poses by chaining the measurements from the lowest id,
//! placed at the identity; see [`Vertex::line`].

mod chain;
mod wire;
pub use wire::{grid_from_proto, grid_to_proto};
pub mod requests;
pub use requests::{FileError, RequestFiles, format_lighthouses, format_view_scores, parse_lighthouses, parse_view_scores, read_json};
mod records;
pub mod ros_map;
mod write;
pub use write::{WriteG2oError, write_g2o};
#[cfg(test)]
mod tests;

use alc_core::Pose;
use std::fmt;
use std::path::Path;

/// Whether a graph is planar (SE(2)) or spatial (SE(3)).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum PoseKind {
    /// SE(2): TORO `VERTEX2`/`EDGE2`, g2o `VERTEX_SE2`/`EDGE_SE2`.
    Planar,
    /// SE(3): g2o `VERTEX_SE3:QUAT`/`EDGE_SE3:QUAT`.
    Spatial,
}

/// A pose graph read from a file.
#[derive(Clone, Debug, PartialEq)]
pub struct GraphFile {
    /// The kind of every pose in the file.
    pub kind: PoseKind,
    /// All vertices, sorted by id: those with a record in the file and those
    /// derived by chaining edges.
    pub vertices: Vec<Vertex>,
    /// The edges, in file order.
    pub edges: Vec<FileEdge>,
    /// Ids of the vertices named by `FIX` records, sorted, without repeats.
    pub fixed: Vec<u64>,
}

/// A vertex (keyframe) of a [`GraphFile`].
#[derive(Clone, Debug, PartialEq)]
pub struct Vertex {
    /// The file's vertex id.
    pub id: u64,
    /// Pose in the map frame; quaternions are normalised.
    pub pose: Pose,
    /// 1-based line of the vertex record; `None` when the file has no record
    /// for this vertex and its pose was derived by chaining edges.
    pub line: Option<usize>,
}

/// An edge (relative-pose measurement) of a [`GraphFile`].
#[derive(Clone, Debug, PartialEq)]
pub struct FileEdge {
    /// Vertex id `i`.
    pub from: u64,
    /// Vertex id `j`.
    pub to: u64,
    /// Pose of `to` in the frame of `from`; quaternions are normalised.
    pub measurement: Pose,
    /// Information matrix as its upper triangle, row by row, in g2o order:
    /// 6 values `I11 I12 I13 I22 I23 I33` over `(x, y, θ)` for SE(2), 21 over
    /// `(x, y, z, qx, qy, qz)` for SE(3). TORO's entries are reordered into
    /// this order.
    pub information_upper: Vec<f64>,
    /// 1-based line of the edge record.
    pub line: usize,
}

/// Why a pose-graph file could not be read. Displays as `file:line: message`
/// (or `file: message` when no single line is to blame, e.g. an I/O error).
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub struct GraphFileError {
    /// The file name (the path given to [`read_graph`], or the name given to
    /// [`parse_graph`]).
    pub file: String,
    /// 1-based line number, when the error is about one line.
    pub line: Option<usize>,
    /// What is wrong.
    pub message: String,
}

impl GraphFileError {
    pub(crate) fn at(file: &str, line: usize, message: impl Into<String>) -> Self {
        Self { file: file.to_owned(), line: Some(line), message: message.into() }
    }

    pub(crate) fn whole(file: &str, message: impl Into<String>) -> Self {
        Self { file: file.to_owned(), line: None, message: message.into() }
    }
}

impl fmt::Display for GraphFileError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.line {
            Some(line) => write!(f, "{}:{}: {}", self.file, line, self.message),
            None => write!(f, "{}: {}", self.file, self.message),
        }
    }
}

/// Reads a TORO or g2o pose-graph file; the format is recognised by its
/// record tags. Errors name the path as given.
pub fn read_graph(path: &Path) -> Result<GraphFile, GraphFileError> {
    let name = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|e| GraphFileError::whole(&name, format!("cannot read: {e}")))?;
    let text = match std::str::from_utf8(&bytes) {
        Ok(text) => text,
        Err(e) => {
            let good = &bytes[..e.valid_up_to()];
            let line = 1 + good.iter().filter(|&&b| b == b'\n').count();
            return Err(GraphFileError::at(&name, line, "not valid UTF-8 text"));
        }
    };
    parse_graph(text, &name)
}

/// Parses the text of a TORO or g2o pose-graph file; `name` is used in
/// errors.
pub fn parse_graph(text: &str, name: &str) -> Result<GraphFile, GraphFileError> {
    let parsed = records::parse_records(text, name)?;
    chain::assemble(parsed, name)
}
