//! A planning decision drawn as SVG, in the style of the paper's Fig. 2.
//!
//! [`render_svg`] draws a ComputeTarget request together with the response
//! the planner gave it, as one standalone SVG 1.1 document. There is no
//! raster image and no script, just shapes, text and a small stylesheet
//! ([`crate::png`] rasterises it):
//!
//! * the occupancy grid `M`: unknown space light grey, free space white,
//!   obstacles (occupancy ≥ the request's `occupied_threshold`, default
//!   65 %) dark. Free and occupied cells are drawn as rectangles, one per
//!   horizontal run of equal cells, and a run that repeats unchanged on the
//!   rows above grows into one taller rectangle ([`merged_runs`]), so walls
//!   and corridors cost a few rectangles each even on a 2000 × 2000 grid;
//! * the pose graph `G`: odometry edges as thin blue polylines (a point
//!   within 1.5 px of the previous one is left out), loop closures as
//!   green lines, those drawn shorter than [`SHORT_LOOP_CLOSURE_PX`] with a
//!   green ring at their middle so that they show at any length, keyframes
//!   as dots (a 3D pose is drawn at its `x`, `y`). Loop closures with the
//!   same end pixels (3 px cells) are drawn once. Loop closures may cover
//!   at most [`LOOP_INK_FRACTION`] of the map area: past that they are
//!   drawn thin and translucent, and past that again an even sample of
//!   them (`thin_loop_closures`); the legend then says how many of how
//!   many;
//! * the lighthouses as yellow stars, at the mean position of their
//!   keyframes, labelled `L<id>`;
//! * every candidate τ at its representative pose: evaluated candidates as
//!   filled circles whose colour (pale yellow → dark red) and size grow with
//!   the reward `R`, normalised over the evaluated candidates; pruned ones
//!   as dashed grey rings; unreachable ones as red crosses. Each carries a
//!   `<title>` tooltip with its numbers;
//! * the target τ* as a hollow pink ring labelled `τ*`, and over it the A*
//!   path from the robot as a pink line on a white casing, with a dot at
//!   each end, so a path shorter than the ring still shows;
//! * the robot `v_r` (the graph's `robot_keyframe_id`, else its last
//!   keyframe) as a black arrowhead pointing along its heading;
//! * beside the map, a legend and the key numbers of τ* (`l_M`, `l_G`, `d`,
//!   `ΔU`, `P_LC`, `R`) with the work statistics, or why there is no target.
//!   Numbers have thousands separators and turn to scientific notation
//!   when they would not fit ([`crate::fmt_number`], the formatter of the
//!   CLI's tables too).
//!
//! North (map +y) is up: the map frame's y axis is flipped onto the SVG's
//! downward y. The map area is cropped to the bounding box of the known
//! (free or occupied) cells, the keyframes, the candidates and the path,
//! with [`CROP_PAD`] pixels around it so no mark is cut; the rest of the
//! grid is clipped. Its longer side is [`RenderOptions::max_side_px`]
//! pixels; the legend panel adds about 370 pixels on the right.
//!
//! Labels (`τ*`, `robot`, `L<id>`) are placed greedily around their marks
//! so that no two overlap and none covers a star, the robot or the ring
//! ([`crate::labels`]); a label with no room is left off, counted in the
//! legend, and its id stays in the star's tooltip.
//!
//! # Element ids and classes
//!
//! Every id below names a `<g>` group, present in every picture (empty when
//! there is nothing to draw):
//!
//! | id                   | contents |
//! |----------------------|----------|
//! | `map`                | the grid, in cell units under a `matrix` transform (inside a group clipped to the `map-area` clip path, the map area's rectangle): `rect.unknown` (the whole grid), `g.free` and `g.occupied` with one `<rect>` per merged run |
//! | `odometry-edges`     | one `<path>` with every odometry polyline |
//! | `keyframes`          | one `<path>` with a dot per keyframe |
//! | `lighthouses`        | a `g.lighthouse` per drawn lighthouse, with `data-id` and its keyframes in the tooltip |
//! | `loop-closure-edges` | class `loop-closure`, or `loop-closure-dense` when drawn thin: one `<path>` with every loop closure drawn, and a `path.loop-closure-ring` with the rings of the short ones; `data-drawn` and `data-total` count them |
//! | `candidates`         | a `g.candidate` per response candidate, in order, with a second class `evaluated`, `pruned`, `unreachable` or `unspecified`, and `data-index`, `data-x`, `data-y` (map frame, metres) |
//! | `target`             | τ*: a `circle.target-mark` at the target's position, with `data-index`, `data-x`, `data-y` |
//! | `path`               | two `<polyline>`s (the casing, then the line) with a point per point of the response's A* `path`, and `circle.path-start`, `circle.path-end` |
//! | `robot`              | the robot's marker, with `data-id` (its keyframe id) |
//! | `labels`             | a `text.label` per label placed, each with a `<title>` |
//! | `legend`             | the legend |
//! | `key-numbers`        | the numbers of τ* and the statistics |
//!
//! The groups come in that order, so the loop closures are drawn over the
//! run and the stars, and the path and the labels over the target ring and
//! the marks.
//!
//! Text from the request or options is XML-escaped, and non-finite numbers
//! are never written: a point with a non-finite coordinate is left out, a
//! number shows as `—`.

use crate::fmt_number;
use crate::labels::{LabelBox, Placed, Placer};
use crate::svg::{Esc, Frame, Xy, merged_runs};
use alc_wire::limits::{MAX_COORDINATE, MAX_RESOLUTION};
use alc_wire::{self as proto, compute_target_response::Outcome};
use std::collections::HashMap;
use std::fmt::{self, Display, Write};

/// How the picture is drawn.
#[derive(Clone, Debug)]
pub struct RenderOptions {
    /// Length in pixels of the longer side of the map area (the legend
    /// panel comes beside it). Clamped to 200..=16384. Default 1200.
    pub max_side_px: u32,
    /// A heading drawn above the map, also the document's `<title>`.
    pub title: Option<String>,
}

impl Default for RenderOptions {
    fn default() -> Self {
        Self { max_side_px: 1200, title: None }
    }
}

/// Why a request cannot be drawn.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum RenderError {
    /// The request has no occupancy grid.
    #[error("request.map is missing: there is no occupancy grid to draw")]
    MissingMap,
    /// The request has no pose graph.
    #[error("request.graph is missing: there is no pose graph to draw")]
    MissingGraph,
    /// The grid has no cells.
    #[error("request.map: the grid is empty ({width} × {height} cells)")]
    EmptyMap {
        /// Columns.
        width: u32,
        /// Rows.
        height: u32,
    },
    /// `width × height` does not match the cells sent.
    #[error("request.map: width × height = {width} × {height} = {cells} cells, but data holds {len} bytes")]
    MapSizeMismatch {
        /// Columns.
        width: u32,
        /// Rows.
        height: u32,
        /// `width × height`.
        cells: u64,
        /// Length of `data`.
        len: usize,
    },
    /// The cell size is not a number in (0, 100] metres.
    #[error("request.map.resolution: must be in (0, {max}] metres per cell, got {value}", max = MAX_RESOLUTION)]
    BadResolution {
        /// The resolution sent.
        value: f64,
    },
    /// The grid origin is not finite or lies beyond ±1e9 m.
    #[error("request.map.origin: must be finite and within ±{max:e} m, got ({x}, {y}, yaw {yaw})", max = MAX_COORDINATE)]
    BadOrigin {
        /// Origin x, metres.
        x: f64,
        /// Origin y, metres.
        y: f64,
        /// Origin heading, radians.
        yaw: f64,
    },
    /// Writing into the output string failed (never happens with `String`).
    #[error("writing the SVG failed")]
    Write(#[from] fmt::Error),
}

/// Renders the decision `response` made for `request` as an SVG document
/// (see the [module documentation](self) for what it shows and how to find
/// its parts).
///
/// # Errors
/// When the request has no map or graph, or the map is malformed (no cells,
/// `width × height ≠ data.len()`, a resolution outside (0, 100] m, an origin
/// that is not finite). Any other input, however inconsistent, gives a
/// well-formed document.
pub fn render_svg(
    request: &proto::ComputeTargetRequest,
    response: &proto::ComputeTargetResponse,
    options: &RenderOptions,
) -> Result<String, RenderError> {
    let graph = request.graph.as_ref().ok_or(RenderError::MissingGraph)?;
    let blank;
    let map = match (&request.map, request.graph_only) {
        (Some(map), _) => map,
        // Planned without a map: the graph on a free (white) sheet.
        (None, true) => {
            blank = blank_sheet(graph);
            &blank
        }
        (None, false) => return Err(RenderError::MissingMap),
    };
    let threshold = request.traversability.and_then(|t| t.occupied_threshold).unwrap_or(65);
    let grid = Grid::new(map, threshold)?;
    let scene = Scene::new(request, response, options, graph, grid);
    let mut out = String::with_capacity(64 * 1024);
    scene.write(&mut out)?;
    Ok(out)
}

/// A free grid under the graph's keyframes with a 2 m margin, for a
/// graph-only request: at most 2,000 cells a side, at least 5 cm each.
fn blank_sheet(graph: &proto::PoseGraph) -> proto::OccupancyGrid {
    let points: Vec<(f64, f64)> = graph.keyframes.iter().filter_map(keyframe_pose).map(|p| (p.x, p.y)).collect();
    let (mut lo, mut hi) = ((f64::INFINITY, f64::INFINITY), (f64::NEG_INFINITY, f64::NEG_INFINITY));
    for &(x, y) in points.iter().filter(|(x, y)| x.abs() <= MAX_COORDINATE && y.abs() <= MAX_COORDINATE) {
        lo = (lo.0.min(x), lo.1.min(y));
        hi = (hi.0.max(x), hi.1.max(y));
    }
    if !lo.0.is_finite() {
        (lo, hi) = ((0.0, 0.0), (1.0, 1.0));
    }
    let (x0, y0) = (lo.0 - 2.0, lo.1 - 2.0);
    let extent = (hi.0 - lo.0).max(hi.1 - lo.1) + 4.0;
    let resolution = (extent / 2000.0).max(0.05);
    let cells = |d: f64| ((d + 4.0) / resolution).ceil().clamp(1.0, 2000.0) as u32;
    let (width, height) = (cells(hi.0 - lo.0), cells(hi.1 - lo.1));
    proto::OccupancyGrid {
        resolution,
        origin: Some(proto::Pose2D { x: x0, y: y0, yaw: 0.0 }),
        width,
        height,
        data: vec![0; width as usize * height as usize],
    }
}

/// Blank space around the map area, pixels.
const MARGIN: f64 = 24.0;
/// Height of the heading band above the map when there is a title, pixels.
const TITLE_HEIGHT: f64 = 32.0;
/// Gap between the map area and the panel, pixels.
const PANEL_GAP: f64 = 24.0;
/// Width of the legend and key-number boxes, pixels.
const PANEL_WIDTH: f64 = 320.0;
/// Space between the map area's edge and the outermost point it must
/// show, pixels: room for the marks around the points and their labels.
pub const CROP_PAD: f64 = 28.0;
/// The crop box is at least this many grid cells a side.
const MIN_CROP_CELLS: f64 = 40.0;
/// Height of a note line of the legend, pixels.
const NOTE_LINE: f64 = 17.0;
/// Longest note of the panel, characters (12 px text in the box).
const NOTE_CHARS: usize = 44;
/// Longest bold heading of the key-number box, characters.
const HEADING_CHARS: usize = 36;
/// An odometry polyline point closer than this to the last one written
/// is left out, pixels.
const ODOMETRY_STEP_PX: f64 = 1.5;
/// A loop closure drawn shorter than this gets a ring at its middle,
/// pixels.
pub const SHORT_LOOP_CLOSURE_PX: f64 = 12.0;
/// Radius of that ring, pixels.
const LOOP_RING_RADIUS: f64 = 4.5;
/// The loop closures drawn cover at most this part of the map area (the
/// sum of their lengths times their width; see `thin_loop_closures`).
pub const LOOP_INK_FRACTION: f64 = 0.2;
/// Width of a loop closure, pixels (the stylesheet's `.loop-closure`).
const LOOP_WIDTH: f64 = 2.2;
/// Width of a loop closure when they are dense, pixels
/// (`.loop-closure-dense`).
pub const LOOP_DENSE_WIDTH: f64 = 1.0;
/// Gap between the legend and the key-number box, pixels.
const BOX_GAP: f64 = 16.0;
/// Height of a box's heading, pixels.
const BOX_HEADING: f64 = 30.0;
/// Height of a legend row, pixels.
const LEGEND_ROW: f64 = 22.0;
/// Height of a key-number line, pixels.
const NUMBER_LINE: f64 = 19.0;
/// Reward colour ramp, low to high (ColorBrewer YlOrRd).
const RAMP: [(u8, u8, u8); 3] = [(0xfe, 0xd9, 0x76), (0xfd, 0x8d, 0x3c), (0xbd, 0x00, 0x26)];
/// Radius of an evaluated candidate: this plus [`CANDIDATE_RADIUS_GAIN`]
/// times its normalised reward, pixels.
const CANDIDATE_RADIUS: f64 = 4.0;
/// See [`CANDIDATE_RADIUS`].
const CANDIDATE_RADIUS_GAIN: f64 = 5.0;
/// Radius of the target ring, pixels.
const TARGET_RADIUS: f64 = 15.0;

/// The stylesheet: every mark's look, shared by the map and the legend.
const STYLE: &str = "\
text{font-family:'DejaVu Sans',Arial,sans-serif;font-size:13px;fill:#222}
.heading{font-size:18px;font-weight:bold}
.box{fill:#fff;stroke:#999;stroke-width:1}
.box-heading{font-weight:bold}
.end{text-anchor:end}
.note{font-size:12px;fill:#555}
.label{font-size:11px;font-weight:bold;paint-order:stroke;stroke:#fff;stroke-width:3px;stroke-linejoin:round}
.unknown{fill:#d4d4d4}
.free{fill:#fff}
.occupied{fill:#2b2b2b}
.swatch{stroke:#777;stroke-width:0.5}
.odometry{fill:none;stroke:#2c7fd0;stroke-width:1.4;stroke-linejoin:round;stroke-linecap:round}
.loop-closure{fill:none;stroke:#0f9d3a;stroke-width:2.2;stroke-linecap:round;stroke-opacity:0.9}
.loop-closure-dense{fill:none;stroke:#0f9d3a;stroke-width:1;stroke-linecap:round;stroke-opacity:0.45}
.loop-closure-ring{fill:none;stroke:#0f9d3a;stroke-width:1.8}
.loop-closure-dense .loop-closure-ring{stroke-width:1}
.map-frame{fill:none;stroke:#999;stroke-width:1}
.keyframe{fill:none;stroke:#0b2a4a;stroke-width:2.6;stroke-linecap:round}
.lighthouse-mark{fill:#ffd92f;stroke:#333;stroke-width:1}
.evaluated-mark{stroke:#222;stroke-width:0.9}
.pruned-mark{fill:none;stroke:#444;stroke-width:1.5;stroke-dasharray:2.5 1.8}
.unreachable-mark{fill:none;stroke:#c51b2b;stroke-width:2;stroke-linecap:round}
.target-mark{fill:none;stroke:#e7298a;stroke-width:3.5}
.path-mark{fill:none;stroke:#e7298a;stroke-width:3;stroke-linejoin:round;stroke-linecap:round}
.path-casing{stroke:#fff;stroke-width:6}
.path-start{fill:#e7298a;stroke:#fff;stroke-width:1}
.path-end{fill:#e7298a;stroke:#fff;stroke-width:1.5}
.robot-mark{fill:#111;stroke:#fff;stroke-width:1.5;stroke-linejoin:round}
";

/// A keyframe's pose on the grid plane.
#[derive(Clone, Copy, Debug)]
struct Pose {
    x: f64,
    y: f64,
    yaw: f64,
}

/// The pose of a keyframe, `None` without one or with a non-finite
/// position. A 3D pose is projected on the plane; its heading is the yaw of
/// its quaternion.
fn keyframe_pose(k: &proto::Keyframe) -> Option<Pose> {
    let pose = match k.pose.as_ref()? {
        proto::keyframe::Pose::Planar(p) => Pose { x: p.x, y: p.y, yaw: p.yaw },
        proto::keyframe::Pose::Spatial(p) => {
            let position = p.position.unwrap_or_default();
            let yaw = p
                .orientation
                .map_or(0.0, |q| (2.0 * (q.w * q.z + q.x * q.y)).atan2(1.0 - 2.0 * (q.y * q.y + q.z * q.z)));
            Pose { x: position.x, y: position.y, yaw }
        }
    };
    (pose.x.is_finite() && pose.y.is_finite()).then_some(pose)
}

/// A finite point of the plane, from a proto `Pose2D`.
fn pose2d_point(p: Option<&proto::Pose2D>) -> Option<Xy> {
    p.map(|p| (p.x, p.y)).filter(|&(x, y)| x.is_finite() && y.is_finite())
}

/// What a cell is drawn as.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Cell {
    Unknown,
    Free,
    Occupied,
}

/// The checked occupancy grid.
struct Grid<'a> {
    width: usize,
    height: usize,
    resolution: f64,
    origin: Pose,
    cells: &'a [u8],
    occupied_threshold: u8,
}

impl<'a> Grid<'a> {
    /// Checks the geometry of `map`.
    fn new(map: &'a proto::OccupancyGrid, occupied_threshold: u32) -> Result<Self, RenderError> {
        let (width, height) = (map.width, map.height);
        if width == 0 || height == 0 {
            return Err(RenderError::EmptyMap { width, height });
        }
        let cells = u64::from(width) * u64::from(height);
        if cells != map.data.len() as u64 {
            return Err(RenderError::MapSizeMismatch { width, height, cells, len: map.data.len() });
        }
        let resolution = map.resolution;
        if !(resolution > 0.0 && resolution <= MAX_RESOLUTION) {
            return Err(RenderError::BadResolution { value: resolution });
        }
        let o = map.origin.unwrap_or_default();
        let in_range = |v: f64| v.is_finite() && v.abs() <= MAX_COORDINATE;
        if !(in_range(o.x) && in_range(o.y) && o.yaw.is_finite()) {
            return Err(RenderError::BadOrigin { x: o.x, y: o.y, yaw: o.yaw });
        }
        Ok(Self {
            width: width as usize,
            height: height as usize,
            resolution,
            origin: Pose { x: o.x, y: o.y, yaw: o.yaw },
            cells: &map.data,
            // 1..=100 as the proto documents; anything else is drawn as the
            // nearest valid threshold.
            occupied_threshold: occupied_threshold.clamp(1, 100) as u8,
        })
    }

    /// How a cell byte is drawn: 0xFF (-1) and bytes above 100 (invalid)
    /// are unknown.
    fn cell(&self, byte: u8) -> Cell {
        match byte {
            101.. => Cell::Unknown,
            b if b >= self.occupied_threshold => Cell::Occupied,
            _ => Cell::Free,
        }
    }

    /// The map-frame point at grid coordinates `(i, j)`, in cells.
    fn to_map(&self, (i, j): Xy) -> Xy {
        let (s, c) = self.origin.yaw.sin_cos();
        let (u, v) = (i * self.resolution, j * self.resolution);
        (self.origin.x + c * u - s * v, self.origin.y + s * u + c * v)
    }

    /// The bounds `(i0, j0, i1, j1)` of the known (free or occupied)
    /// cells: columns `i0..i1` of rows `j0..j1`; `None` when every cell is
    /// unknown.
    fn known_cells(&self) -> Option<(usize, usize, usize, usize)> {
        let known = |&b: &u8| self.cell(b) != Cell::Unknown;
        let mut bounds: Option<(usize, usize, usize, usize)> = None;
        for (j, row) in self.cells.chunks_exact(self.width).enumerate() {
            let Some(first) = row.iter().position(known) else { continue };
            let end = row.iter().rposition(known).map_or(first + 1, |k| k + 1);
            bounds = Some(match bounds {
                None => (first, j, end, j + 1),
                Some((i0, j0, i1, _)) => (i0.min(first), j0, i1.max(end), j + 1),
            });
        }
        bounds
    }

    /// The four corners of the grid, map frame.
    fn corners(&self) -> [Xy; 4] {
        let (w, h) = (self.width as f64, self.height as f64);
        [(0.0, 0.0), (w, 0.0), (0.0, h), (w, h)].map(|p| self.to_map(p))
    }
}

/// A pixel position written `x,y` with one decimal.
struct Px(Xy);

impl Display for Px {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:.1},{:.1}", self.0.0, self.0.1)
    }
}

/// `v` with `decimals` decimals and `unit`, or `—` when unset or not
/// finite, formatted by [`fmt_number::number`].
fn number(v: Option<f64>, decimals: usize, unit: &str) -> String {
    match v.filter(|v| v.is_finite()) {
        Some(v) => format!("{}{unit}", fmt_number::number(v, decimals)),
        None => "—".to_owned(),
    }
}

/// A colour of [`RAMP`] at `t` in [0, 1], as `#rrggbb`.
fn ramp(t: f64) -> String {
    let t = if t.is_finite() { t.clamp(0.0, 1.0) } else { 0.0 } * (RAMP.len() - 1) as f64;
    let k = (t.floor() as usize).min(RAMP.len() - 2);
    let f = t - k as f64;
    let mix = |a: u8, b: u8| (f64::from(a) + (f64::from(b) - f64::from(a)) * f).round() as u8;
    let ((r0, g0, b0), (r1, g1, b1)) = (RAMP[k], RAMP[k + 1]);
    format!("#{:02x}{:02x}{:02x}", mix(r0, r1), mix(g0, g1), mix(b0, b1))
}

/// The range of the evaluated candidates' rewards, to normalise them.
#[derive(Clone, Copy)]
struct RewardScale {
    min: f64,
    max: f64,
}

impl RewardScale {
    /// The range over the candidates with a finite reward; `None` when
    /// there is none.
    fn of(candidates: &[proto::Candidate]) -> Option<Self> {
        let rewards = candidates.iter().filter_map(|c| c.reward).filter(|r| r.is_finite());
        rewards.fold(None, |s: Option<Self>, r| {
            Some(s.map_or(Self { min: r, max: r }, |s| Self { min: s.min.min(r), max: s.max.max(r) }))
        })
    }

    /// `reward` mapped to [0, 1]; 1 when all rewards are equal, 0 when it is
    /// unknown.
    fn normalise(scale: Option<Self>, reward: Option<f64>) -> f64 {
        match (scale, reward.filter(|r| r.is_finite())) {
            (Some(s), Some(r)) if s.max > s.min => ((r - s.min) / (s.max - s.min)).clamp(0.0, 1.0),
            (Some(_), Some(_)) => 1.0,
            _ => 0.0,
        }
    }
}

/// How a candidate is drawn, by its status.
fn status_class(c: &proto::Candidate) -> &'static str {
    match proto::CandidateStatus::try_from(c.status) {
        Ok(proto::CandidateStatus::Evaluated) => "evaluated",
        Ok(proto::CandidateStatus::Pruned) => "pruned",
        Ok(proto::CandidateStatus::Unreachable) => "unreachable",
        _ => "unspecified",
    }
}

/// A mark of the map, drawn the same in the map and the legend.
#[derive(Clone, Copy)]
enum Mark {
    /// A square of map colour (class `unknown`, `free` or `occupied`).
    Swatch(&'static str),
    /// A line of an edge class.
    Line(&'static str),
    Keyframe,
    Lighthouse,
    /// An evaluated candidate with normalised reward `t`.
    Evaluated(f64),
    /// A pruned candidate (or one of unspecified status).
    Pruned,
    Unreachable,
    /// The target ring, of this radius (pixels).
    Target(f64),
    Path,
    /// The robot, heading `yaw` (radians, map frame).
    Robot(f64),
}

impl Mark {
    /// Writes the mark centred at pixel `(x, y)`.
    fn write(self, out: &mut String, (x, y): Xy) -> fmt::Result {
        match self {
            Mark::Swatch(class) => write!(
                out,
                r#"<rect class="{class} swatch" x="{:.1}" y="{:.1}" width="16" height="12"/>"#,
                x - 8.0,
                y - 6.0
            ),
            Mark::Line(class) => write!(out, r#"<path class="{class}" d="M{}h20"/>"#, Px((x - 10.0, y))),
            Mark::Path => write!(out, r#"<path class="path-mark" d="M{}h20"/>"#, Px((x - 10.0, y))),
            Mark::Keyframe => write!(out, r#"<path class="keyframe" d="M{}h0"/>"#, Px((x, y))),
            Mark::Lighthouse => {
                out.write_str(r#"<path class="lighthouse-mark" d=""#)?;
                for k in 0..10 {
                    let r = if k % 2 == 0 { 9.0 } else { 3.8 };
                    let a = std::f64::consts::PI * (0.5 + 0.2 * f64::from(k));
                    write!(out, "{}{}", if k == 0 { 'M' } else { 'L' }, Px((x + r * a.cos(), y - r * a.sin())))?;
                }
                out.write_str(r#"Z"/>"#)
            }
            Mark::Evaluated(t) => write!(
                out,
                r#"<circle class="evaluated-mark" cx="{x:.1}" cy="{y:.1}" r="{:.1}" fill="{}"/>"#,
                CANDIDATE_RADIUS + CANDIDATE_RADIUS_GAIN * t,
                ramp(t)
            ),
            Mark::Pruned => write!(out, r#"<circle class="pruned-mark" cx="{x:.1}" cy="{y:.1}" r="5.5"/>"#),
            Mark::Unreachable => {
                write!(out, r#"<path class="unreachable-mark" d="M{}l8,8m0,-8l-8,8"/>"#, Px((x - 4.0, y - 4.0)))
            }
            Mark::Target(r) => write!(out, r#"<circle class="target-mark" cx="{x:.1}" cy="{y:.1}" r="{r}"/>"#),
            Mark::Robot(yaw) => {
                let yaw = if yaw.is_finite() { yaw } else { 0.0 };
                // Pixel y grows downwards: heading (cos, sin) is (cos, -sin).
                let at = |r: f64, a: f64| Px((x + r * (yaw + a).cos(), y - r * (yaw + a).sin()));
                let back = 2.4;
                write!(
                    out,
                    r#"<path class="robot-mark" d="M{}L{}L{}L{}Z"/>"#,
                    at(11.0, 0.0),
                    at(8.0, back),
                    at(3.0, std::f64::consts::PI),
                    at(8.0, -back)
                )
            }
        }
    }
}

/// One line of the key-number box.
enum NumberLine {
    /// A bold line.
    Heading(String),
    /// A grey note.
    Note(String),
    /// A label on the left, its value on the right.
    Value(String, String),
}

/// Where the parts go, pixels.
struct Layout {
    frame: Frame,
    /// The map area: the crop drawn (the grid is clipped to it).
    area: LabelBox,
    panel_x: f64,
    legend_y: f64,
    legend_height: f64,
    numbers_y: f64,
    numbers_height: f64,
    width: f64,
    height: f64,
}

/// The map frame fitted to the crop box `(min, max)` and the map area
/// around it, [`CROP_PAD`] pixels wider on each side.
fn map_frame(options: &RenderOptions, (min, max): (Xy, Xy)) -> (Frame, LabelBox) {
    let top = MARGIN + if options.title.is_some() { TITLE_HEIGHT } else { 0.0 };
    let side = f64::from(options.max_side_px.clamp(200, 16384)) - 2.0 * CROP_PAD;
    let frame = Frame::fit([min, max], side, MARGIN + CROP_PAD, top + CROP_PAD);
    let area = LabelBox {
        x0: MARGIN,
        y0: top,
        x1: MARGIN + frame.width + 2.0 * CROP_PAD,
        y1: top + frame.height + 2.0 * CROP_PAD,
    };
    (frame, area)
}

impl Layout {
    /// The panel beside the map area, for a legend of `legend_rows` rows
    /// and `legend_notes` notes and `number_lines` key-number lines.
    fn new(frame: Frame, area: LabelBox, legend_rows: usize, legend_notes: usize, number_lines: usize) -> Self {
        let top = area.y0;
        let panel_x = area.x1 + PANEL_GAP;
        // One row more than the marks: the reward ramp.
        let legend_height = BOX_HEADING + LEGEND_ROW * (legend_rows as f64 + 1.0) + NOTE_LINE * legend_notes as f64;
        let numbers_y = top + legend_height + BOX_GAP;
        let numbers_height = BOX_HEADING + NUMBER_LINE * number_lines as f64;
        let width = panel_x + PANEL_WIDTH + MARGIN;
        let height = area.y1.max(numbers_y + numbers_height) + MARGIN;
        Self { frame, area, panel_x, legend_y: top, legend_height, numbers_y, numbers_height, width, height }
    }
}

/// The part of the map frame the picture shows, `(min, max)` corners in
/// metres: the bounding box of the known (free or occupied) cells, the
/// keyframes, the candidates, the A* path and the robot, at least
/// [`MIN_CROP_CELLS`] cells a side. With none of those, the whole grid.
/// Points beyond ±[`MAX_COORDINATE`] are left out.
fn crop_box(grid: &Grid, poses: &HashMap<u64, Pose>, response: &proto::ComputeTargetResponse) -> (Xy, Xy) {
    let keyframes = poses.values().map(|p| (p.x, p.y));
    let candidates = response.candidates.iter().filter_map(|c| pose2d_point(c.representative_pose.as_ref()));
    let path = response.path.iter().map(|p| (p.x, p.y));
    let known = grid.known_cells().map(|(i0, j0, i1, j1)| {
        [(i0, j0), (i1, j0), (i0, j1), (i1, j1)].map(|(i, j)| grid.to_map((i as f64, j as f64)))
    });
    let points = known.into_iter().flatten().chain(keyframes).chain(candidates).chain(path);
    let in_range = |&(x, y): &Xy| x.is_finite() && y.is_finite() && x.abs() <= MAX_COORDINATE && y.abs() <= MAX_COORDINATE;
    let bbox = points.filter(in_range).fold(None, |b: Option<(Xy, Xy)>, (x, y)| {
        Some(b.map_or(((x, y), (x, y)), |((x0, y0), (x1, y1))| ((x0.min(x), y0.min(y)), (x1.max(x), y1.max(y)))))
    });
    let ((x0, y0), (x1, y1)) = bbox.unwrap_or_else(|| {
        let c = grid.corners();
        let xs = c.map(|p| p.0);
        let ys = c.map(|p| p.1);
        let min = |v: [f64; 4]| v.into_iter().fold(f64::MAX, f64::min);
        let max = |v: [f64; 4]| v.into_iter().fold(f64::MIN, f64::max);
        ((min(xs), min(ys)), (max(xs), max(ys)))
    });
    // Grow a box thinner than MIN_CROP_CELLS about its centre.
    let least = MIN_CROP_CELLS * grid.resolution;
    let grow = |lo: f64, hi: f64| {
        let extra = (least - (hi - lo)).max(0.0) / 2.0;
        (lo - extra, hi + extra)
    };
    let ((x0, x1), (y0, y1)) = (grow(x0, x1), grow(y0, y1));
    ((x0, y0), (x1, y1))
}

/// The target τ*, if the response has one.
fn target(response: &proto::ComputeTargetResponse) -> Option<&proto::Candidate> {
    match &response.outcome {
        Some(Outcome::Target(t)) => Some(t),
        _ => None,
    }
}

/// The legend rows: a mark and what it means.
fn legend_rows(occupied_threshold: u8) -> Vec<(Mark, String)> {
    let occupied = format!("occupied (≥ {occupied_threshold} %)");
    let rows = [
        (Mark::Swatch("unknown"), "unknown space"),
        (Mark::Swatch("free"), "free space"),
        (Mark::Swatch("occupied"), occupied.as_str()),
        (Mark::Line("odometry"), "odometry edge"),
        (Mark::Line("loop-closure"), "loop closure (ringed if < 12 px)"),
        (Mark::Keyframe, "keyframe"),
        (Mark::Lighthouse, "lighthouse L_i"),
        (Mark::Robot(0.0), "robot v_r"),
        (Mark::Evaluated(0.6), "candidate τ, evaluated by A*"),
        (Mark::Pruned, "candidate pruned (R_ub < R(τ*))"),
        (Mark::Unreachable, "candidate unreachable"),
        (Mark::Target(7.0), "target τ*"),
        (Mark::Path, "A* path from the robot to τ*"),
    ];
    rows.into_iter().map(|(mark, label)| (mark, label.to_owned())).collect()
}

/// The key numbers of τ* (or why there is none) and the statistics.
fn number_lines(response: &proto::ComputeTargetResponse, delta_u_unit: &str) -> Vec<NumberLine> {
    use NumberLine::{Heading, Note, Value};
    let value = |label: &str, v: String| Value(label.to_owned(), v);
    let mut lines = Vec::new();
    match (target(response), &response.outcome) {
        (Some(t), _) => {
            lines.push(Heading(format!("Target τ* = candidate #{}", t.index)));
            lines.push(Note(source(t)));
            lines.push(value("l_M  map distance", number(t.map_distance, 2, " m")));
            lines.push(value("l_G  graph distance", number(Some(t.graph_distance), 2, " m")));
            lines.push(value("d  Euclidean distance", number(Some(t.euclidean_distance), 2, " m")));
            lines.push(value("ΔU  uncertainty reduction", number(t.uncertainty_reduction, 3, delta_u_unit)));
            lines.push(value("P_LC  loop closure prob.", number(t.loop_closure_probability, 3, "")));
            lines.push(value("R  reward", number(t.reward, 3, "")));
        }
        (None, Some(Outcome::NoTargetReason(r))) => {
            lines.push(Heading("No target τ*".to_owned()));
            lines.push(Note(no_target_reason(*r).to_owned()));
        }
        (None, _) => {
            lines.push(Heading("No target τ*".to_owned()));
            lines.push(Note("the response has no outcome".to_owned()));
        }
    }
    let count = |class: &str| response.candidates.iter().filter(|c| status_class(c) == class).count();
    let stats = response.statistics.unwrap_or_default();
    lines.push(Heading("Statistics".to_owned()));
    lines.push(value("candidates N_τ", fmt_number::count(u64::from(stats.candidate_count))));
    for class in ["evaluated", "pruned", "unreachable"] {
        lines.push(value(&format!("{class} candidates"), fmt_number::count(count(class) as u64)));
    }
    lines.push(value("A* calls", fmt_number::count(u64::from(stats.astar_calls))));
    lines.push(value("cells expanded", fmt_number::count(stats.cells_expanded)));
    lines.push(value("compute time", number(Some(stats.compute_seconds * 1e3), 1, " ms")));
    lines
}

/// Everything drawn, prepared.
struct Scene<'a> {
    response: &'a proto::ComputeTargetResponse,
    options: &'a RenderOptions,
    lighthouses: &'a [proto::Lighthouse],
    grid: Grid<'a>,
    /// The robot's keyframe id and pose.
    robot: Option<(u64, Pose)>,
    /// Pixel position of each lighthouse (the mean of its keyframes), in
    /// the request's order.
    lighthouse_px: Vec<Option<Xy>>,
    rewards: Option<RewardScale>,
    /// Unit of `ΔU`: metres for the distance metric, none (a ratio) for
    /// neighbor D-optimality.
    delta_u_unit: &'static str,
    edges: Edges,
    /// Pixel positions of the keyframe dots, one per pixel.
    keyframe_px: Vec<Xy>,
    labels: Vec<Label>,
    legend: Vec<(Mark, String)>,
    legend_notes: Vec<String>,
    numbers: Vec<NumberLine>,
    layout: Layout,
}

/// A label placed on the map.
struct Label {
    text: String,
    /// Its tooltip.
    title: String,
    at: Placed,
}

impl<'a> Scene<'a> {
    fn new(
        request: &'a proto::ComputeTargetRequest,
        response: &'a proto::ComputeTargetResponse,
        options: &'a RenderOptions,
        graph: &'a proto::PoseGraph,
        grid: Grid<'a>,
    ) -> Self {
        let poses: HashMap<u64, Pose> =
            graph.keyframes.iter().filter_map(|k| Some((k.id, keyframe_pose(k)?))).collect();
        let robot = graph
            .robot_keyframe_id
            .and_then(|id| Some((id, *poses.get(&id)?)))
            .or_else(|| graph.keyframes.last().and_then(|k| Some((k.id, keyframe_pose(k)?))));
        let metric = request.parameters.map(|p| p.metric());
        let delta_u_unit = if metric == Some(proto::UncertaintyMetric::NeighborDOpt) { "" } else { " m" };
        let rewards = RewardScale::of(&response.candidates);
        let (frame, area) = map_frame(options, crop_box(&grid, &poses, response));
        let at = |p: &Pose| frame.px((p.x, p.y));
        let edges = Edges::new(graph, &poses, &frame, &area);
        let keyframe_px = {
            let mut seen = std::collections::HashSet::new();
            let dots = graph.keyframes.iter().filter_map(keyframe_pose).filter_map(|p| at(&p));
            dots.filter(|&(x, y)| seen.insert(((x * 2.0).round() as i64, (y * 2.0).round() as i64))).collect()
        };
        let lighthouse_px: Vec<Option<Xy>> = request
            .lighthouses
            .iter()
            .map(|l| {
                let found: Vec<&Pose> = l.keyframe_ids.iter().filter_map(|id| poses.get(id)).collect();
                let n = found.len() as f64;
                frame.px((found.iter().map(|p| p.x).sum::<f64>() / n, found.iter().map(|p| p.y).sum::<f64>() / n))
            })
            .collect();
        let target_px = target(response).and_then(|t| pose2d_point(t.representative_pose.as_ref())).and_then(|p| frame.px(p));
        let robot_px = robot.and_then(|(_, p)| at(&p));
        let (labels, labels_left_off) =
            place_labels(&area, target_px, robot.zip(robot_px).map(|((id, _), px)| (id, px)), &request.lighthouses, &lighthouse_px);
        let legend = legend_rows(grid.occupied_threshold);
        let mut legend_notes = Vec::new();
        let (low, high) = rewards.map_or((None, None), |s| (Some(s.min), Some(s.max)));
        legend_notes.push(format!("R from {} to {}", number(low, 2, ""), number(high, 2, "")));
        if edges.loop_drawn < edges.loop_total {
            legend_notes.push(format!(
                "loop closures: {} of {} drawn",
                fmt_number::count(edges.loop_drawn as u64),
                fmt_number::count(edges.loop_total as u64)
            ));
            legend_notes.push(
                if edges.loop_drawn < edges.loop_distinct {
                    "(an even sample; overlapping ones merged)"
                } else {
                    "(the others overlap ones drawn)"
                }
                .to_owned(),
            );
        }
        if edges.loop_dense {
            legend_notes.push("loop closures thin: too dense for full width".to_owned());
        }
        if labels_left_off > 0 {
            let n = request.lighthouses.len();
            legend_notes.push(format!(
                "{} of {} lighthouse labels left off",
                fmt_number::count(labels_left_off as u64),
                fmt_number::count(n as u64)
            ));
            legend_notes.push("(no room; ids in the stars' tooltips)".to_owned());
        }
        let numbers = number_lines(response, delta_u_unit);
        let layout = Layout::new(frame, area, legend.len(), legend_notes.len(), numbers.len());
        Self {
            response,
            options,
            lighthouses: &request.lighthouses,
            grid,
            robot,
            lighthouse_px,
            rewards,
            delta_u_unit,
            edges,
            keyframe_px,
            labels,
            legend,
            legend_notes,
            numbers,
            layout,
        }
    }

    /// The target τ*, if the response has one.
    fn target(&self) -> Option<&'a proto::Candidate> {
        target(self.response)
    }

    /// Writes the whole document: the grid, the graph, the marks, the A*
    /// path over the target ring, the robot, then the labels on top.
    fn write(&self, out: &mut String) -> fmt::Result {
        self.write_header(out)?;
        self.write_map(out)?;
        self.write_odometry(out)?;
        self.write_keyframes(out)?;
        self.write_lighthouses(out)?;
        self.write_loop_closures(out)?;
        self.write_candidates(out)?;
        self.write_target(out)?;
        self.write_path(out)?;
        self.write_robot(out)?;
        self.write_labels(out)?;
        self.write_legend(out)?;
        self.write_numbers(out)?;
        out.write_str("</svg>\n")
    }

    fn write_header(&self, out: &mut String) -> fmt::Result {
        let Layout { width, height, area, .. } = self.layout;
        let title = self.options.title.as_deref().unwrap_or("Active loop closure decision");
        writeln!(out, r#"<?xml version="1.0" encoding="UTF-8" standalone="no"?>"#)?;
        writeln!(
            out,
            r#"<svg xmlns="http://www.w3.org/2000/svg" version="1.1" width="{width:.0}" height="{height:.0}" viewBox="0 0 {width:.0} {height:.0}">"#
        )?;
        writeln!(out, "<title>{}</title>", Esc(title))?;
        writeln!(out, "<style type=\"text/css\"><![CDATA[\n{STYLE}]]></style>")?;
        out.write_str(r#"<defs><linearGradient id="reward-ramp">"#)?;
        for k in 0..RAMP.len() {
            let t = k as f64 / (RAMP.len() - 1) as f64;
            write!(out, r#"<stop offset="{t}" stop-color="{}"/>"#, ramp(t))?;
        }
        out.write_str("</linearGradient>")?;
        writeln!(
            out,
            r#"<clipPath id="map-area"><rect x="{:.1}" y="{:.1}" width="{:.1}" height="{:.1}"/></clipPath></defs>"#,
            area.x0,
            area.y0,
            area.x1 - area.x0,
            area.y1 - area.y0
        )?;
        writeln!(out, r##"<rect width="100%" height="100%" fill="#fff"/>"##)?;
        if let Some(heading) = &self.options.title {
            writeln!(out, r#"<text class="heading" x="{MARGIN}" y="{:.1}">{}</text>"#, MARGIN + 18.0, Esc(heading))?;
        }
        Ok(())
    }

    /// The grid, in cell units and clipped to the map area: the unknown
    /// background, then the free and the occupied runs, and the area's
    /// outline.
    fn write_map(&self, out: &mut String) -> fmt::Result {
        let g = &self.grid;
        let a = &self.layout.area;
        let m = self.layout.frame.grid_matrix((g.origin.x, g.origin.y, g.origin.yaw), g.resolution);
        // Unknown space beyond the grid is unknown too.
        writeln!(
            out,
            r#"<rect class="unknown" x="{:.1}" y="{:.1}" width="{:.1}" height="{:.1}"/>"#,
            a.x0,
            a.y0,
            a.x1 - a.x0,
            a.y1 - a.y0
        )?;
        writeln!(out, r#"<g clip-path="url(#map-area)">"#)?;
        writeln!(out, r#"<g id="map" transform="matrix({} {} {} {} {} {})">"#, m[0], m[1], m[2], m[3], m[4], m[5])?;
        writeln!(out, r#"<rect class="unknown" width="{}" height="{}"/>"#, g.width, g.height)?;
        for (class, cell) in [("free", Cell::Free), ("occupied", Cell::Occupied)] {
            writeln!(out, r#"<g class="{class}" shape-rendering="crispEdges">"#)?;
            write_runs(out, g, cell)?;
            writeln!(out, "</g>")?;
        }
        writeln!(out, "</g></g>")?;
        writeln!(
            out,
            r#"<rect class="map-frame" x="{:.1}" y="{:.1}" width="{:.1}" height="{:.1}"/>"#,
            a.x0,
            a.y0,
            a.x1 - a.x0,
            a.y1 - a.y0
        )
    }

    /// The odometry edges as polylines.
    fn write_odometry(&self, out: &mut String) -> fmt::Result {
        write_group(out, "odometry-edges", "odometry", &self.edges.odometry, |out, d| write!(out, r#"<path d="{d}"/>"#))
    }

    /// The loop closures, each short one with a ring at its middle: over
    /// the run and the lighthouse stars, which sit where loop closures are
    /// and would hide the short ones.
    fn write_loop_closures(&self, out: &mut String) -> fmt::Result {
        let e = &self.edges;
        write!(
            out,
            r#"<g id="loop-closure-edges" class="{}" data-drawn="{}" data-total="{}">"#,
            if e.loop_dense { "loop-closure-dense" } else { "loop-closure" },
            e.loop_drawn,
            e.loop_total
        )?;
        if !e.loop_closures.is_empty() {
            write!(out, r#"<path d="{}"/>"#, e.loop_closures)?;
        }
        if !e.short_rings.is_empty() {
            write!(out, r#"<path class="loop-closure-ring" d="{}"/>"#, e.short_rings)?;
        }
        writeln!(out, "</g>")
    }

    /// A dot per keyframe (keyframes drawn on the same pixel share one).
    fn write_keyframes(&self, out: &mut String) -> fmt::Result {
        let mut d = String::new();
        for &at in &self.keyframe_px {
            write!(d, "M{}h0", Px(at))?;
        }
        write_group(out, "keyframes", "keyframe", &d, |out, d| write!(out, r#"<path d="{d}"/>"#))
    }

    /// The A* path from the robot to τ*, over the target ring: a white
    /// casing, the line, and a dot at each end.
    fn write_path(&self, out: &mut String) -> fmt::Result {
        let at: Vec<Xy> = self.response.path.iter().filter_map(|p| self.layout.frame.px((p.x, p.y))).collect();
        let mut points = String::new();
        for &p in &at {
            write!(points, "{}{}", if points.is_empty() { "" } else { " " }, Px(p))?;
        }
        write_group(out, "path", "path-mark", &points, |out, p| {
            write!(out, r#"<polyline class="path-casing" points="{p}"/><polyline points="{p}"/>"#)?;
            if let (Some(&(x0, y0)), Some(&(x1, y1))) = (at.first(), at.last()) {
                write!(out, r#"<circle class="path-start" cx="{x0:.1}" cy="{y0:.1}" r="2.5"/>"#)?;
                write!(out, r#"<circle class="path-end" cx="{x1:.1}" cy="{y1:.1}" r="3.5"/>"#)?;
            }
            Ok(())
        })
    }

    /// A star per lighthouse with its keyframes in the tooltip; the labels
    /// come with [`Scene::write_labels`].
    fn write_lighthouses(&self, out: &mut String) -> fmt::Result {
        writeln!(out, r#"<g id="lighthouses">"#)?;
        for (l, at) in self.lighthouses.iter().zip(&self.lighthouse_px) {
            let Some(at) = *at else { continue };
            write!(out, r#"<g class="lighthouse" data-id="{}"><title>lighthouse L{}: keyframes "#, l.id, l.id)?;
            write_list(out, &l.keyframe_ids)?;
            out.write_str("</title>")?;
            Mark::Lighthouse.write(out, at)?;
            writeln!(out, "</g>")?;
        }
        writeln!(out, "</g>")
    }

    fn write_candidates(&self, out: &mut String) -> fmt::Result {
        writeln!(out, r#"<g id="candidates">"#)?;
        for c in &self.response.candidates {
            let class = status_class(c);
            write!(out, r#"<g class="candidate {class}" data-index="{}"{}>"#, c.index, Position(c))?;
            write!(out, "<title>")?;
            self.write_tooltip(out, c, class)?;
            write!(out, "</title>")?;
            if let Some(at) = pose2d_point(c.representative_pose.as_ref()).and_then(|p| self.layout.frame.px(p)) {
                let mark = match class {
                    "evaluated" => Mark::Evaluated(RewardScale::normalise(self.rewards, c.reward)),
                    "unreachable" => Mark::Unreachable,
                    _ => Mark::Pruned,
                };
                mark.write(out, at)?;
            }
            writeln!(out, "</g>")?;
        }
        writeln!(out, "</g>")
    }

    /// A candidate's tooltip text (escaped by construction: only numbers
    /// and fixed words).
    fn write_tooltip(&self, out: &mut String, c: &proto::Candidate, class: &str) -> fmt::Result {
        let u = self.delta_u_unit;
        writeln!(out, "candidate #{} ({class}), {}", c.index, source(c))?;
        writeln!(
            out,
            "representative keyframe {}, {} members",
            c.representative_keyframe_id,
            // The full count: the ids listed may be capped by the server.
            (c.member_count as usize).max(c.member_keyframe_ids.len())
        )?;
        writeln!(
            out,
            "l_M = {}, l_G = {}, d = {}",
            number(c.map_distance, 2, " m"),
            number(Some(c.graph_distance), 2, " m"),
            number(Some(c.euclidean_distance), 2, " m")
        )?;
        writeln!(
            out,
            "P_LC = {}, ΔU = {}",
            number(c.loop_closure_probability, 3, ""),
            number(c.uncertainty_reduction, 3, u)
        )?;
        write!(out, "R = {}, R_ub = {}", number(c.reward, 3, ""), number(Some(c.reward_upper_bound), 3, ""))
    }

    fn write_target(&self, out: &mut String) -> fmt::Result {
        let Some(t) = self.target() else { return writeln!(out, r#"<g id="target"/>"#) };
        write!(
            out,
            r#"<g id="target" data-index="{}"{}><title>target τ*: candidate #{}</title>"#,
            t.index,
            Position(t),
            t.index
        )?;
        if let Some(at) = pose2d_point(t.representative_pose.as_ref()).and_then(|p| self.layout.frame.px(p)) {
            Mark::Target(TARGET_RADIUS).write(out, at)?;
        }
        writeln!(out, "</g>")
    }

    fn write_robot(&self, out: &mut String) -> fmt::Result {
        let Some((id, pose)) = self.robot else { return writeln!(out, r#"<g id="robot"/>"#) };
        write!(out, r#"<g id="robot" data-id="{id}"><title>robot v_r: keyframe {id}</title>"#)?;
        if let Some(at) = self.layout.frame.px((pose.x, pose.y)) {
            Mark::Robot(pose.yaw).write(out, at)?;
        }
        writeln!(out, "</g>")
    }

    /// The labels of τ*, the robot and the lighthouses, where
    /// [`place_labels`] found room, each with its tooltip.
    fn write_labels(&self, out: &mut String) -> fmt::Result {
        writeln!(out, r#"<g id="labels">"#)?;
        for l in &self.labels {
            writeln!(
                out,
                r#"<text class="label" x="{:.1}" y="{:.1}"><title>{}</title>{}</text>"#,
                l.at.x,
                l.at.baseline,
                Esc(&l.title),
                Esc(&l.text)
            )?;
        }
        writeln!(out, "</g>")
    }

    fn write_legend(&self, out: &mut String) -> fmt::Result {
        let l = &self.layout;
        writeln!(out, r#"<g id="legend" transform="translate({:.1} {:.1})">"#, l.panel_x, l.legend_y)?;
        write_box(out, "Legend", l.legend_height)?;
        let mut y = BOX_HEADING + LEGEND_ROW / 2.0;
        for (mark, label) in &self.legend {
            mark.write(out, (24.0, y))?;
            writeln!(out, r#"<text x="48" y="{:.1}">{}</text>"#, y + 4.5, Esc(label))?;
            y += LEGEND_ROW;
        }
        // The reward ramp of the evaluated candidates; its range is the
        // first note.
        writeln!(
            out,
            r#"<rect x="14" y="{:.1}" width="20" height="10" fill="url(#reward-ramp)" class="swatch"/><text x="48" y="{:.1}">colour, size: reward R</text>"#,
            y - 5.0,
            y + 4.5,
        )?;
        y += LEGEND_ROW / 2.0 + NOTE_LINE * 0.6;
        for note in &self.legend_notes {
            writeln!(out, r#"<text class="note" x="14" y="{y:.1}">{}</text>"#, Esc(&fit(note, NOTE_CHARS)))?;
            y += NOTE_LINE;
        }
        writeln!(out, "</g>")
    }

    fn write_numbers(&self, out: &mut String) -> fmt::Result {
        let l = &self.layout;
        writeln!(out, r#"<g id="key-numbers" transform="translate({:.1} {:.1})">"#, l.panel_x, l.numbers_y)?;
        write_box(out, "Key numbers", l.numbers_height)?;
        let mut y = BOX_HEADING + NUMBER_LINE * 0.7;
        for line in &self.numbers {
            match line {
                NumberLine::Heading(s) => {
                    writeln!(out, r#"<text class="box-heading" x="12" y="{y:.1}">{}</text>"#, Esc(&fit(s, HEADING_CHARS)))?
                }
                NumberLine::Note(s) => {
                    writeln!(out, r#"<text class="note" x="12" y="{y:.1}">{}</text>"#, Esc(&fit(s, NOTE_CHARS)))?
                }
                NumberLine::Value(label, value) => writeln!(
                    out,
                    r#"<text x="12" y="{y:.1}">{}</text><text class="end" x="{:.1}" y="{y:.1}">{}</text>"#,
                    Esc(label),
                    PANEL_WIDTH - 12.0,
                    Esc(value)
                )?,
            }
            y += NUMBER_LINE;
        }
        writeln!(out, "</g>")
    }
}

/// `s` cut to `max` characters, the last one `…` when cut.
fn fit(s: &str, max: usize) -> String {
    if s.chars().count() <= max {
        return s.to_owned();
    }
    let mut out: String = s.chars().take(max.saturating_sub(1)).collect();
    out.push('…');
    out
}

/// The labels of τ* (`τ*`), the robot (`robot`) and the lighthouses
/// (`L<id>`, by id), placed greedily in that order around their marks
/// (see [`crate::labels`]) so that none overlaps another or a star, the
/// robot or the ring; with the number of lighthouse labels left off.
fn place_labels(
    area: &LabelBox,
    target: Option<Xy>,
    robot: Option<(u64, Xy)>,
    lighthouses: &[proto::Lighthouse],
    lighthouse_px: &[Option<Xy>],
) -> (Vec<Label>, usize) {
    let mut placer = Placer::new(*area);
    if let Some(at) = target {
        placer.block(LabelBox::around(at, TARGET_RADIUS + 2.0));
    }
    if let Some((_, at)) = robot {
        placer.block(LabelBox::around(at, 11.0));
    }
    for at in lighthouse_px.iter().flatten() {
        placer.block(LabelBox::around(*at, 9.0));
    }
    let mut labels = Vec::new();
    if let Some(at) = target
        && let Some(placed) = placer.place("τ*", at, TARGET_RADIUS + 3.0)
    {
        labels.push(Label { text: "τ*".to_owned(), title: "target τ*".to_owned(), at: placed });
    }
    if let Some((id, at)) = robot
        && let Some(placed) = placer.place("robot", at, 12.0)
    {
        labels.push(Label { text: "robot".to_owned(), title: format!("robot v_r: keyframe {id}"), at: placed });
    }
    let mut order: Vec<(u64, Xy)> =
        lighthouses.iter().zip(lighthouse_px).filter_map(|(l, at)| Some((l.id, (*at)?))).collect();
    order.sort_by_key(|&(id, _)| id);
    let mut left_off = 0;
    for (id, at) in order {
        let text = format!("L{id}");
        match placer.place(&text, at, 10.0) {
            Some(placed) => labels.push(Label { text, title: format!("lighthouse L{id}"), at: placed }),
            None => left_off += 1,
        }
    }
    (labels, left_off)
}

/// The edges as drawn: odometry merged into polylines, loop closures
/// deduplicated and, past the ink budget, thinned.
struct Edges {
    /// Path data of the odometry polylines.
    odometry: String,
    /// Path data of the drawn loop closures.
    loop_closures: String,
    /// Path data of the rings marking loop closures shorter than
    /// [`SHORT_LOOP_CLOSURE_PX`].
    short_rings: String,
    /// Loop closures in the graph with both ends drawn.
    loop_total: usize,
    /// Loop closures with distinct end pixels (3 px cells).
    loop_distinct: usize,
    /// Loop closures drawn.
    loop_drawn: usize,
    /// The loop closures are drawn thin and translucent: too many for the
    /// full width.
    loop_dense: bool,
}

impl Edges {
    fn new(graph: &proto::PoseGraph, poses: &HashMap<u64, Pose>, frame: &Frame, area: &LabelBox) -> Self {
        let at = |id: u64| poses.get(&id).and_then(|p| frame.px((p.x, p.y)));
        // Odometry: an edge that starts where the previous one ended
        // continues its polyline; a point within a pixel and a half of
        // the last one written adds nothing visible and is left out.
        let mut odometry = String::new();
        let (mut last_id, mut last_px): (Option<u64>, Xy) = (None, (f64::NAN, f64::NAN));
        for e in graph.edges.iter().filter(|e| e.kind == proto::EdgeKind::Odometry as i32) {
            let (Some(from), Some(to)) = (at(e.from_id), at(e.to_id)) else { continue };
            if last_id != Some(e.from_id) {
                write!(odometry, "M{}", Px(from)).ok();
                last_px = from;
            }
            if (to.0 - last_px.0).hypot(to.1 - last_px.1) >= ODOMETRY_STEP_PX {
                write!(odometry, "L{}", Px(to)).ok();
                last_px = to;
            }
            last_id = Some(e.to_id);
        }
        // Loop closures: one per pair of end pixels (3 px cells), then
        // thinned to the ink budget.
        let mut seen = std::collections::HashSet::new();
        let q = |(x, y): Xy| ((x / 3.0).round() as i64, (y / 3.0).round() as i64);
        let mut total = 0;
        let mut segments = Vec::new();
        for e in graph.edges.iter().filter(|e| e.kind == proto::EdgeKind::LoopClosure as i32) {
            let (Some(from), Some(to)) = (at(e.from_id), at(e.to_id)) else { continue };
            total += 1;
            let (a, b) = (q(from), q(to));
            if seen.insert(if a <= b { (a, b) } else { (b, a) }) {
                segments.push((from, to));
            }
        }
        let thinned = thin_loop_closures(&segments, loop_ink_budget(area));
        let (mut loop_closures, mut short_rings) = (String::new(), String::new());
        for &k in &thinned.drawn {
            let (from, to) = segments[k];
            write!(loop_closures, "M{}L{}", Px(from), Px(to)).ok();
            if (to.0 - from.0).hypot(to.1 - from.1) < SHORT_LOOP_CLOSURE_PX {
                let (x, y) = ((from.0 + to.0) / 2.0, (from.1 + to.1) / 2.0);
                let r = LOOP_RING_RADIUS;
                write!(short_rings, "M{}a{r},{r} 0 1,0 {},0a{r},{r} 0 1,0 {},0", Px((x + r, y)), -2.0 * r, 2.0 * r).ok();
            }
        }
        let loop_drawn = thinned.drawn.len();
        let loop_distinct = segments.len();
        Self { odometry, loop_closures, short_rings, loop_total: total, loop_distinct, loop_drawn, loop_dense: thinned.dense }
    }
}

/// Which loop closures are drawn, and how.
#[derive(Debug, PartialEq)]
struct Thinned {
    /// Indices of the segments drawn, ascending.
    drawn: Vec<usize>,
    /// Drawn thin and translucent ([`LOOP_DENSE_WIDTH`]).
    dense: bool,
}

/// The ink of a loop closure from `from` to `to` drawn `width` pixels
/// wide, square pixels, with its ring when it is short.
fn loop_ink((from, to): (Xy, Xy), width: f64) -> f64 {
    let length = (to.0 - from.0).hypot(to.1 - from.1);
    let ring = if length < SHORT_LOOP_CLOSURE_PX { std::f64::consts::TAU * LOOP_RING_RADIUS } else { 0.0 };
    (length + ring + width) * width
}

/// At most how much ink the loop closures may use: [`LOOP_INK_FRACTION`]
/// of the map area, square pixels.
fn loop_ink_budget(area: &LabelBox) -> f64 {
    (area.x1 - area.x0) * (area.y1 - area.y0) * LOOP_INK_FRACTION
}

/// The loop closures drawn: all of them at full width when their ink fits
/// `budget`; else all of them thin and translucent when that fits; else,
/// thin, the longest prefix of an evenly spread order (segment `k` ranked
/// by the fractional part of `k·φ`, φ the golden ratio: every prefix is
/// spread over the whole list, so over the whole run, not its start)
/// whose ink fits. Deterministic: the same graph gives the same picture.
fn thin_loop_closures(segments: &[(Xy, Xy)], budget: f64) -> Thinned {
    let all = || (0..segments.len()).collect::<Vec<_>>();
    let ink = |width: f64| segments.iter().map(|&s| loop_ink(s, width)).sum::<f64>();
    if ink(LOOP_WIDTH) <= budget {
        return Thinned { drawn: all(), dense: false };
    }
    if ink(LOOP_DENSE_WIDTH) <= budget {
        return Thinned { drawn: all(), dense: true };
    }
    const PHI: f64 = 0.618_033_988_749_894_9;
    let mut order = all();
    order.sort_by(|&a, &b| ((a as f64 * PHI).fract()).total_cmp(&(b as f64 * PHI).fract()));
    let mut used = 0.0;
    let mut drawn: Vec<usize> = order
        .into_iter()
        .take_while(|&k| {
            used += loop_ink(segments[k], LOOP_DENSE_WIDTH);
            used <= budget
        })
        .collect();
    drawn.sort_unstable();
    Thinned { drawn, dense: true }
}

/// `data-x` and `data-y` of a candidate's representative pose, metres, when
/// finite.
struct Position<'a>(&'a proto::Candidate);

impl Display for Position<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match pose2d_point(self.0.representative_pose.as_ref()) {
            Some((x, y)) => write!(f, r#" data-x="{x:.3}" data-y="{y:.3}""#),
            None => Ok(()),
        }
    }
}

/// Where a candidate comes from, in words.
fn source(c: &proto::Candidate) -> String {
    match c.source {
        Some(proto::candidate::Source::LighthouseId(id)) => format!("from lighthouse L{id}"),
        Some(proto::candidate::Source::KeyframeCluster(k)) => {
            format!("from the keyframe cluster of seed {}", k.seed_keyframe_id)
        }
        None => "of unknown source".to_owned(),
    }
}

/// Why there is no target, in words.
fn no_target_reason(reason: i32) -> &'static str {
    match proto::NoTargetReason::try_from(reason) {
        Ok(proto::NoTargetReason::NoCandidates) => "NO_CANDIDATES: Alg. 1 built no candidate",
        Ok(proto::NoTargetReason::NoneReachable) => "NONE_REACHABLE: A* reaches no candidate",
        Ok(proto::NoTargetReason::RobotBlocked) => "ROBOT_BLOCKED: the robot's cell is blocked",
        Ok(proto::NoTargetReason::AllExcluded) => "ALL_EXCLUDED: every candidate lies in an excluded area",
        _ => "unspecified reason",
    }
}

/// A `<g id class>` around the element `inner` writes from `content`, the
/// group left empty when `content` is.
fn write_group(
    out: &mut String,
    id: &str,
    class: &str,
    content: &str,
    inner: impl FnOnce(&mut String, &str) -> fmt::Result,
) -> fmt::Result {
    write!(out, r#"<g id="{id}" class="{class}">"#)?;
    if !content.is_empty() {
        inner(out, content)?;
    }
    writeln!(out, "</g>")
}

/// A panel box `height` pixels high with a bold heading.
fn write_box(out: &mut String, heading: &str, height: f64) -> fmt::Result {
    writeln!(out, r#"<rect class="box" width="{PANEL_WIDTH}" height="{height:.1}" rx="4"/>"#)?;
    writeln!(out, r#"<text class="box-heading" x="12" y="20">{heading}</text>"#)
}

/// Ids separated by commas, at most 20 of them.
fn write_list(out: &mut String, ids: &[u64]) -> fmt::Result {
    for (k, id) in ids.iter().take(20).enumerate() {
        write!(out, "{}{id}", if k == 0 { "" } else { ", " })?;
    }
    if ids.len() > 20 {
        write!(out, ", … ({} in all)", ids.len())?;
    }
    Ok(())
}

/// The cells of `grid` drawn as `kind`, as `<rect>`s in cell units: the
/// rectangles of [`merged_runs`].
fn write_runs(out: &mut String, grid: &Grid, kind: Cell) -> fmt::Result {
    for r in merged_runs(grid.cells, grid.width, |b| grid.cell(b) == kind) {
        writeln!(out, r#"<rect x="{}" y="{}" width="{}" height="{}"/>"#, r.x, r.y, r.width, r.height)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ramp_ends_at_its_stops() {
        assert_eq!(ramp(0.0), "#fed976");
        assert_eq!(ramp(1.0), "#bd0026");
        assert_eq!(ramp(f64::NAN), "#fed976");
    }

    #[test]
    fn panel_numbers_carry_their_unit_and_notes_are_cut() {
        assert_eq!(number(Some(1e18), 3, " m"), "1.00e18 m");
        assert_eq!(number(Some(1234.5), 1, " ms"), "1,234.5 ms");
        assert_eq!(number(None, 3, " m"), "—");
        assert_eq!(number(Some(f64::NAN), 3, " m"), "—");
        assert_eq!(fit("abcdef", 4), "abc…");
        assert_eq!(fit("abc", 4), "abc");
    }

    #[test]
    fn the_crop_holds_the_known_cells_and_the_keyframes() {
        // 100 × 100 cells of 1 m, unknown but for a free block at columns
        // 10..20 of rows 30..35; a keyframe far right at (90, 50).
        let mut data = vec![255u8; 100 * 100];
        for j in 30..35 {
            for i in 10..20 {
                data[j * 100 + i] = 0;
            }
        }
        let map = proto::OccupancyGrid { resolution: 1.0, origin: None, width: 100, height: 100, data };
        let grid = Grid::new(&map, 65).unwrap();
        assert_eq!(grid.known_cells(), Some((10, 30, 20, 35)));
        let poses = HashMap::from([(1, Pose { x: 90.0, y: 50.0, yaw: 0.0 })]);
        let response = proto::ComputeTargetResponse::default();
        let ((x0, y0), (x1, y1)) = crop_box(&grid, &poses, &response);
        assert_eq!((x0, x1), (10.0, 90.0));
        // 20 m high, grown about its centre to 40 cells.
        assert_eq!((y0, y1), (20.0, 60.0));
        // Nothing known and no point: the whole grid.
        let empty = proto::OccupancyGrid { data: vec![255; 100 * 100], ..map.clone() };
        let grid = Grid::new(&empty, 65).unwrap();
        assert_eq!(grid.known_cells(), None);
        assert_eq!(crop_box(&grid, &HashMap::new(), &response), ((0.0, 0.0), (100.0, 100.0)));
    }

    #[test]
    fn loop_closures_are_thinned_to_the_ink_budget() {
        // 100 horizontal segments of 100 px: 100 × (100 + w) × w of ink.
        let segments: Vec<(Xy, Xy)> = (0..100).map(|k| ((0.0, f64::from(k)), (100.0, f64::from(k)))).collect();
        let full = 100.0 * (100.0 + LOOP_WIDTH) * LOOP_WIDTH;
        let thin = 100.0 * (100.0 + LOOP_DENSE_WIDTH) * LOOP_DENSE_WIDTH;
        let all: Vec<usize> = (0..100).collect();
        assert_eq!(thin_loop_closures(&segments, full + 1e-6), Thinned { drawn: all.clone(), dense: false });
        assert_eq!(thin_loop_closures(&segments, full - 1.0), Thinned { drawn: all, dense: true });
        // Room for 25 thin ones: 25, spread over the whole list.
        let t = thin_loop_closures(&segments, thin / 4.0 + 1.0);
        assert!(t.dense);
        assert_eq!(t.drawn.len(), 25);
        assert!(t.drawn.windows(2).all(|w| w[0] < w[1] && w[1] - w[0] <= 8), "{:?}", t.drawn);
        assert!(t.drawn[0] < 8 && t.drawn[24] > 91, "{:?}", t.drawn);
        assert_eq!(t, thin_loop_closures(&segments, thin / 4.0 + 1.0));
        // A segment of length zero still has ink (its ring and cap).
        assert!(loop_ink(((5.0, 5.0), (5.0, 5.0)), LOOP_WIDTH) > 60.0);
        assert!(thin_loop_closures(&[], 0.0).drawn.is_empty());
        let area = LabelBox { x0: 0.0, y0: 0.0, x1: 1000.0, y1: 500.0 };
        assert_eq!(loop_ink_budget(&area), 500_000.0 * LOOP_INK_FRACTION);
    }

    #[test]
    fn runs_merge_rows_that_repeat() {
        // 3 × 3: an occupied column, then a row fully occupied.
        let data = vec![100, 0, 0, 100, 0, 0, 100, 100, 100];
        let map = proto::OccupancyGrid { resolution: 1.0, origin: None, width: 3, height: 3, data };
        let grid = Grid::new(&map, 65).unwrap();
        let mut out = String::new();
        write_runs(&mut out, &grid, Cell::Occupied).unwrap();
        assert_eq!(
            out,
            "<rect x=\"0\" y=\"0\" width=\"1\" height=\"2\"/>\n<rect x=\"0\" y=\"2\" width=\"3\" height=\"1\"/>\n"
        );
    }
}
