//! SVG figures of the simulation's results, in the style of the paper:
//!
//! * [`box_plot_svg`]: one box per strategy (Fig. 5, exploration speed per
//!   strategy), every sample drawn over its box as a jittered dot;
//!   [`difference_box_plot_svg`] the same for paired differences, with a
//!   zero line;
//! * [`map_svg`]: a final occupancy grid with trajectories and marker
//!   points such as the ALC trigger locations (Fig. 3), optionally with
//!   another grid's walls drawn over it ([`WallOverlay`], e.g. the ground
//!   truth's, aligned, which shows a drifted map's doubled walls).
//!
//! Both give a standalone SVG 1.1 document: shapes, text and a small
//! stylesheet, no script, no raster image. Text is XML-escaped (and the
//! characters XML 1.0 forbids are dropped), and no non-finite number is
//! ever written: a non-finite sample or point is left out.
//!
//! The map-to-pixel frame, the escaping and the merging of grid cells into
//! rectangles are those of the decision renderer, from [`alc_svg`].

use alc_svg::{Esc, Frame, clamp_px, merged_runs};
use alc_core::Point2;
use alc_core::grid::OccupancyGrid;
use alc_wire::limits::MAX_COORDINATE;
use nalgebra::Isometry2;
use std::fmt::{self, Display, Write};

/// The fixed colour palette of the box plot (series `k` gets
/// `PALETTE[k % PALETTE.len()]`), usable for tracks too: the "deep" palette
/// of seaborn, distinguishable in print and for most colour-blind readers
/// in its first four entries.
pub const PALETTE: [&str; 8] = ["#4c72b0", "#dd8452", "#55a868", "#c44e52", "#8172b3", "#937860", "#da8bc3", "#8c8c8c"];

/// Occupancy (percent) from which a cell is drawn as an obstacle, as the
/// planner's default traversability and the CLI's decision renderer do.
const OCCUPIED_THRESHOLD: u8 = 65;
/// Fill of occupied cells (as `.occupied` in [`STYLE`]).
const OCCUPIED_FILL: &str = "#2b2b2b";
/// Walls are drawn at least this many pixels thick.
const MIN_WALL_PX: f64 = 1.3;
/// Blank space around a figure, pixels.
const MARGIN: f64 = 24.0;
/// Height of the title band, pixels.
const TITLE_HEIGHT: f64 = 40.0;
/// Estimated advance of a character of 13 px text, pixels (DejaVu Sans
/// averages about 0.58 em).
const CHAR_WIDTH: f64 = 7.6;

/// The stylesheet shared by both figures.
const STYLE: &str = "\
text{font-family:'DejaVu Sans',Arial,Helvetica,sans-serif;font-size:13px;fill:#222}
#title{font-size:17px;font-weight:bold}
.axis-label{font-size:14px}
.tick-label{font-size:12px;fill:#444;text-anchor:end}
.series-label{text-anchor:middle}
.count{font-size:11px;fill:#666;text-anchor:middle}
.no-data{font-size:13px;fill:#888;font-style:italic;text-anchor:middle}
.axis{stroke:#444;stroke-width:1;fill:none}
.grid-line{stroke:#e3e3e3;stroke-width:1}
.zero-line{stroke:#555;stroke-width:1.4;stroke-dasharray:6 3}
.body{stroke-width:1.6}
.whisker{stroke:#333;stroke-width:1.3;fill:none}
.median{stroke:#111;stroke-width:2.6}
.dot{stroke:#fff;stroke-width:0.6;fill-opacity:0.8}
.outlier{fill:#fff;stroke-width:1.6}
.unknown{fill:#d4d4d4}
.free{fill:#fff}
.occupied{fill:#2b2b2b}
.map-frame{fill:none;stroke:#888;stroke-width:1}
.swatch{stroke:#777;stroke-width:0.6}
.track{fill:none;stroke-width:2.2;stroke-linejoin:round;stroke-linecap:round;stroke-opacity:0.92}
.dashed{stroke-dasharray:7 4;stroke-linecap:butt}
.marker-mark{stroke:#fff;stroke-width:1.3}
.halo{fill:none;stroke:#fff;stroke-width:5.5;stroke-linecap:round}
.ring{fill:none;stroke-width:2.6;stroke-linecap:round}
.walls{fill:none;stroke-linecap:square}
.ring-count{font-size:13px;font-weight:bold;stroke:#fff;stroke-width:3;paint-order:stroke}
.legend-box{fill:#fff;stroke:#999;stroke-width:1}
.legend-heading{font-weight:bold}
.scale-bar{stroke:#222;stroke-width:2;fill:none}
";

/// One box of a box plot: a label and its samples.
#[derive(Clone, Copy, Debug)]
pub struct Series<'a> {
    /// Written under the box (e.g. the strategy's name).
    pub label: &'a str,
    /// The samples; non-finite ones are ignored.
    pub values: &'a [f64],
}

/// Five-number summary (Tukey): median, quartiles (linear interpolation,
/// like numpy's default), whiskers at the most extreme samples within 1.5
/// IQR, outliers beyond. Ignores non-finite values.
#[derive(Clone, Debug, PartialEq)]
pub struct BoxStats {
    /// The smallest sample ≥ `q1 − 1.5 IQR`.
    pub min_whisker: f64,
    /// First quartile.
    pub q1: f64,
    /// Median.
    pub median: f64,
    /// Third quartile.
    pub q3: f64,
    /// The largest sample ≤ `q3 + 1.5 IQR`.
    pub max_whisker: f64,
    /// The samples beyond the whiskers, ascending.
    pub outliers: Vec<f64>,
    /// Number of finite samples.
    pub n: usize,
}

/// The summary of the finite `values`; `None` when there is none.
#[must_use]
pub fn box_stats(values: &[f64]) -> Option<BoxStats> {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let (q1, median, q3) = (quantile(&v, 0.25), quantile(&v, 0.5), quantile(&v, 0.75));
    // Infinite for samples near ±f64::MAX: then every sample is within.
    let iqr = q3 - q1;
    let (low, high) = (q1 - 1.5 * iqr, q3 + 1.5 * iqr);
    let min_whisker = v.iter().copied().find(|&x| x >= low).unwrap_or(q1);
    let max_whisker = v.iter().rev().copied().find(|&x| x <= high).unwrap_or(q3);
    let outliers = v.iter().copied().filter(|&x| x < low || x > high).collect();
    Some(BoxStats { min_whisker, q1, median, q3, max_whisker, outliers, n: v.len() })
}

/// The `p`-quantile of the sorted, finite, non-empty `v`, interpolated
/// linearly between the order statistics at `(n − 1) p` (numpy's
/// `method="linear"`).
fn quantile(v: &[f64], p: f64) -> f64 {
    let h = (v.len() - 1) as f64 * p;
    let k = h.floor() as usize;
    let f = h - k as f64;
    if f == 0.0 || k + 1 >= v.len() {
        return v[k];
    }
    let (a, b) = (v[k], v[k + 1]);
    let x = a + f * (b - a);
    // `b − a` overflows for samples of opposite sign near ±f64::MAX.
    if x.is_finite() { x } else { a * (1.0 - f) + b * f }
}

/// A y axis: the value range drawn and its ticks.
#[derive(Clone, Debug, PartialEq)]
struct Axis {
    lo: f64,
    hi: f64,
    /// Tick values, ascending, multiples of `step`.
    ticks: Vec<f64>,
    step: f64,
}

impl Axis {
    /// A "nice" axis covering `[min, max]`: ticks at multiples of a 1-2-5
    /// step (about five intervals), the ends rounded out to ticks.
    ///
    /// Zero is included when the data lie on one side of it and no further
    /// from it than their own range (`0 ≤ min ≤ max − min`, or the mirror
    /// case): the boxes still get at least half of the height, and a
    /// reader compares speeds against a zero baseline. Data further from
    /// zero get an axis that hugs them.
    fn nice(min: f64, max: f64) -> Self {
        let (mut lo, mut hi) = if min.is_finite() && max.is_finite() && min <= max {
            (min.clamp(-1e300, 1e300), max.clamp(-1e300, 1e300))
        } else {
            (0.0, 1.0)
        };
        if lo >= 0.0 && lo <= hi - lo {
            lo = 0.0;
        } else if hi <= 0.0 && -hi <= hi - lo {
            hi = 0.0;
        }
        if hi - lo <= 1e-12 * lo.abs().max(hi.abs()) || hi - lo < 1e-250 {
            let pad = if hi.abs() > 1e-250 { hi.abs() * 0.1 } else { 1.0 };
            (lo, hi) = (hi - pad, hi + pad);
            if lo < 0.0 && hi - pad >= 0.0 {
                lo = 0.0;
            }
        }
        let step = nice_step((hi - lo) / 5.0);
        let (k_lo, k_hi) = ((lo / step + 1e-9).floor(), (hi / step - 1e-9).ceil());
        let ticks = (0..=((k_hi - k_lo) as usize).min(100)).map(|k| (k_lo + k as f64) * step + 0.0).collect();
        Self { lo: k_lo * step, hi: k_hi * step, ticks, step }
    }

    /// The label of tick `v`: as many decimals as the step needs, or
    /// scientific notation for very large or small steps.
    fn label(&self, v: f64) -> String {
        let e = self.step.log10().floor();
        if !(-4.0..6.0).contains(&e) {
            return format!("{:e}", v + 0.0);
        }
        let decimals = (-e).max(0.0) as usize;
        format!("{:.*}", decimals, v + 0.0)
    }
}

/// The 1-2-5 number (times a power of ten) nearest above `raw` in the
/// sense of the usual "nice numbers" rule.
fn nice_step(raw: f64) -> f64 {
    let raw = if raw.is_finite() && raw > 0.0 { raw } else { 1.0 };
    let mag = 10f64.powf(raw.log10().floor());
    let norm = raw / mag;
    let nice = if norm < 1.5 {
        1.0
    } else if norm < 3.0 {
        2.0
    } else if norm < 7.0 {
        5.0
    } else {
        10.0
    };
    nice * mag
}

/// A pixel coordinate with one decimal, clamped to
/// ±[`MAX_PX`](alc_svg::MAX_PX); `0` in place of NaN (never reached:
/// callers skip non-finite points).
#[derive(Clone, Copy)]
struct P(f64);

impl Display for P {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let v = if self.0.is_nan() { 0.0 } else { clamp_px(self.0) };
        // `+ 0.0` turns -0 into 0.
        write!(f, "{:.1}", (v * 10.0).round() / 10.0 + 0.0)
    }
}

/// Opens the document: XML declaration, `<svg>`, `<title>`, stylesheet and
/// a white background.
fn write_header(out: &mut String, width: f64, height: f64, title: &str) -> fmt::Result {
    let (w, h) = (width.ceil(), height.ceil());
    writeln!(out, r#"<?xml version="1.0" encoding="UTF-8" standalone="no"?>"#)?;
    writeln!(
        out,
        r#"<svg xmlns="http://www.w3.org/2000/svg" version="1.1" width="{w}" height="{h}" viewBox="0 0 {w} {h}">"#
    )?;
    writeln!(out, "<title>{}</title>", Esc(title))?;
    writeln!(out, "<style type=\"text/css\"><![CDATA[\n{STYLE}]]></style>")?;
    writeln!(out, r##"<rect width="100%" height="100%" fill="#fff"/>"##)?;
    writeln!(out, r#"<text id="title" x="{MARGIN}" y="{}">{}</text>"#, MARGIN + 14.0, Esc(title))
}

/// Estimated width of 13 px text, pixels.
fn text_width(s: &str) -> f64 {
    s.chars().count() as f64 * CHAR_WIDTH
}

/// `s` on one line, or on two split at the space nearest its middle when
/// it is wider than `width` pixels and has a space.
fn wrap(s: &str, width: f64) -> Vec<&str> {
    if text_width(s) <= width {
        return vec![s];
    }
    let middle = s.len() / 2;
    match s.match_indices(' ').map(|(i, _)| i).min_by_key(|&i| i.abs_diff(middle)) {
        Some(i) => vec![&s[..i], &s[i + 1..]],
        None => vec![s],
    }
}

/// Deterministic jitter of sample `k`, in [−0.5, 0.5): the fractional part
/// of `k` times the golden ratio, which spreads any number of samples
/// evenly.
fn jitter(k: usize) -> f64 {
    let x = (k as f64 + 0.5) * 0.618_033_988_749_895;
    x - x.floor() - 0.5
}

/// Box-plot layout, pixels.
const PLOT_LEFT: f64 = 96.0;
const PLOT_HEIGHT: f64 = 340.0;
const PLOT_MIN_WIDTH: f64 = 440.0;
const SLOT_MIN_WIDTH: f64 = 130.0;
const BOTTOM_BAND: f64 = 66.0;

/// A box plot (SVG 1.1 standalone document): one box per series, y axis
/// with nice ticks and `y_label`, title, every sample drawn as a jittered
/// dot (deterministic jitter) over its box, series labels under the boxes.
///
/// Series `k` is drawn in [`PALETTE`]`[k % 8]`. A series without finite
/// samples gets an empty slot reading "no data". The y axis covers every
/// finite sample, on 1-2-5 ticks, and includes zero when the data lie on
/// one side of it no further than their range (see `Axis::nice`). Samples
/// beyond the whiskers are drawn as rings, the others as filled dots.
///
/// # Elements
/// * `g#boxes` holds a `g.box` per series, in order, with `data-label`,
///   `data-n` and, when it has samples, `data-median`, `data-q1`,
///   `data-q3` (Rust's shortest round-trip form). An empty series' group
///   has classes `box empty`;
/// * `g#y-axis`: axis line, ticks, tick labels (`text.tick-label`) and
///   the axis label;
/// * `text#title`.
#[must_use]
pub fn box_plot_svg(title: &str, y_label: &str, series: &[Series]) -> String {
    box_plot(title, y_label, series, false)
}

/// A box plot of differences ([`box_plot_svg`]'s), whose y axis always
/// includes zero, with a zero line (`path#zero-line`) drawn over the grid
/// and under the boxes: a box wholly on one side of it is a difference of
/// one sign.
#[must_use]
pub fn difference_box_plot_svg(title: &str, y_label: &str, series: &[Series]) -> String {
    box_plot(title, y_label, series, true)
}

fn box_plot(title: &str, y_label: &str, series: &[Series], zero_line: bool) -> String {
    let stats: Vec<Option<BoxStats>> = series.iter().map(|s| box_stats(s.values)).collect();
    let (mut min, mut max) = stats
        .iter()
        .flatten()
        .flat_map(|s| [s.min_whisker, s.max_whisker].into_iter().chain(s.outliers.iter().copied()))
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
    if zero_line && min <= max {
        (min, max) = (min.min(0.0), max.max(0.0));
    }
    let axis = if min <= max { Axis::nice(min, max) } else { Axis::nice(0.0, 1.0) };
    let mut out = String::with_capacity(8 * 1024);
    // Writing into a String cannot fail.
    let _ = write_box_plot(&mut out, title, y_label, series, &stats, &axis, zero_line);
    out
}

fn write_box_plot(
    out: &mut String,
    title: &str,
    y_label: &str,
    series: &[Series],
    stats: &[Option<BoxStats>],
    axis: &Axis,
    zero_line: bool,
) -> fmt::Result {
    let slots = series.len().max(1);
    // Wide enough for the widest label once wrapped, so that neighbouring
    // labels never run into each other.
    let label_width = series
        .iter()
        .flat_map(|s| wrap(s.label, SLOT_MIN_WIDTH - 12.0))
        .map(text_width)
        .fold(0.0, f64::max);
    let slot = SLOT_MIN_WIDTH.max(PLOT_MIN_WIDTH / slots as f64).max(label_width + 16.0);
    let plot_width = slot * slots as f64;
    let top = MARGIN + TITLE_HEIGHT;
    let bottom = top + PLOT_HEIGHT;
    let right = PLOT_LEFT + plot_width;
    let width = right + MARGIN;
    let height = bottom + BOTTOM_BAND + MARGIN * 0.5;
    let span = axis.hi - axis.lo;
    let y = |v: f64| bottom - (v - axis.lo) / span * PLOT_HEIGHT;
    write_header(out, width, height, title)?;

    // Horizontal grid lines, under everything.
    writeln!(out, r#"<g id="grid">"#)?;
    for &t in &axis.ticks {
        writeln!(out, r#"<path class="grid-line" d="M{},{}H{}"/>"#, P(PLOT_LEFT), P(y(t)), P(right))?;
    }
    writeln!(out, "</g>")?;
    if zero_line {
        writeln!(out, r#"<path id="zero-line" class="zero-line" d="M{},{}H{}"/>"#, P(PLOT_LEFT), P(y(0.0)), P(right))?;
    }

    writeln!(out, r#"<g id="y-axis">"#)?;
    writeln!(out, r#"<path class="axis" d="M{},{}V{}H{}"/>"#, P(PLOT_LEFT), P(top - 6.0), P(bottom), P(right))?;
    for &t in &axis.ticks {
        let ty = y(t);
        writeln!(
            out,
            r#"<path class="axis" d="M{},{}h-5"/><text class="tick-label" x="{}" y="{}">{}</text>"#,
            P(PLOT_LEFT),
            P(ty),
            P(PLOT_LEFT - 8.0),
            P(ty + 4.0),
            Esc(&axis.label(t))
        )?;
    }
    let (lx, ly) = (MARGIN + 6.0, top + PLOT_HEIGHT / 2.0);
    writeln!(
        out,
        r#"<text class="axis-label" text-anchor="middle" transform="translate({} {}) rotate(-90)">{}</text>"#,
        P(lx),
        P(ly),
        Esc(y_label)
    )?;
    writeln!(out, "</g>")?;

    writeln!(out, r#"<g id="boxes">"#)?;
    let box_width = (slot * 0.46).min(64.0);
    for (k, (s, st)) in series.iter().zip(stats).enumerate() {
        let cx = PLOT_LEFT + slot * (k as f64 + 0.5);
        let colour = PALETTE[k % PALETTE.len()];
        match st {
            Some(st) => {
                write!(
                    out,
                    r#"<g class="box" data-label="{}" data-n="{}" data-median="{}" data-q1="{}" data-q3="{}">"#,
                    Esc(s.label),
                    st.n,
                    st.median,
                    st.q1,
                    st.q3
                )?;
                writeln!(
                    out,
                    "<title>{}: n = {}, median {}, quartiles {} – {}</title>",
                    Esc(s.label),
                    st.n,
                    short(st.median),
                    short(st.q1),
                    short(st.q3)
                )?;
                write_box(out, st, s.values, cx, box_width, colour, &y)?;
            }
            None => {
                writeln!(out, r#"<g class="box empty" data-label="{}" data-n="0">"#, Esc(s.label))?;
                writeln!(
                    out,
                    r#"<text class="no-data" x="{}" y="{}">no data</text>"#,
                    P(cx),
                    P(top + PLOT_HEIGHT / 2.0)
                )?;
            }
        }
        // The label under the slot, wrapped on two lines when too wide,
        // and the sample count.
        let lines = wrap(s.label, slot - 12.0);
        let mut ty = bottom + 20.0;
        for line in &lines {
            writeln!(out, r#"<text class="series-label" x="{}" y="{}">{}</text>"#, P(cx), P(ty), Esc(line))?;
            ty += 16.0;
        }
        let n = st.as_ref().map_or(0, |st| st.n);
        writeln!(out, r#"<text class="count" x="{}" y="{}">n = {n}</text>"#, P(cx), P(ty))?;
        writeln!(out, "</g>")?;
    }
    if series.is_empty() {
        let cx = PLOT_LEFT + plot_width / 2.0;
        writeln!(out, r#"<text class="no-data" x="{}" y="{}">no data</text>"#, P(cx), P(top + PLOT_HEIGHT / 2.0))?;
    }
    writeln!(out, "</g>")?;
    out.write_str("</svg>\n")
}

/// A number for reading: four significant digits.
fn short(v: f64) -> String {
    if v != 0.0 && !(1e-3..1e6).contains(&v.abs()) {
        format!("{v:.3e}")
    } else {
        let decimals = (3.0 - v.abs().max(1e-3).log10().floor()).clamp(0.0, 6.0) as usize;
        format!("{v:.decimals$}")
    }
}

/// One box centred at `cx`: body, whiskers with caps,
/// the median, the samples on top as jittered dots (outliers as rings).
fn write_box(
    out: &mut String,
    st: &BoxStats,
    values: &[f64],
    cx: f64,
    width: f64,
    colour: &str,
    y: &impl Fn(f64) -> f64,
) -> fmt::Result {
    let (left, half) = (cx - width / 2.0, width / 2.0);
    let (y1, y3) = (y(st.q1), y(st.q3));
    // At least a hairline when the quartiles coincide.
    let (body_top, body_height) = (y3.min(y1 - 1.0), (y1 - y3).max(1.0));
    writeln!(
        out,
        r#"<path class="whisker" d="M{cx},{}V{}M{cx},{}V{}M{},{}h{}M{},{}h{}"/>"#,
        P(y3),
        P(y(st.max_whisker)),
        P(y1),
        P(y(st.min_whisker)),
        P(cx - half / 2.0),
        P(y(st.max_whisker)),
        P(half),
        P(cx - half / 2.0),
        P(y(st.min_whisker)),
        P(half),
        cx = P(cx),
    )?;
    writeln!(
        out,
        r#"<rect class="body" x="{}" y="{}" width="{}" height="{}" fill="{colour}" fill-opacity="0.22" stroke="{colour}"/>"#,
        P(left),
        P(body_top),
        P(width),
        P(body_height)
    )?;
    writeln!(out, r#"<path class="median" d="M{},{}h{}"/>"#, P(left), P(y(st.median)), P(width))?;
    let is_outlier = |v: f64| v < st.min_whisker || v > st.max_whisker;
    for (k, &v) in values.iter().filter(|v| v.is_finite()).enumerate() {
        let (x, vy) = (cx + jitter(k) * width * 0.8, y(v));
        if is_outlier(v) {
            writeln!(out, r#"<circle class="outlier" cx="{}" cy="{}" r="3.4" stroke="{colour}"/>"#, P(x), P(vy))?;
        } else {
            writeln!(out, r#"<circle class="dot" cx="{}" cy="{}" r="3.2" fill="{colour}"/>"#, P(x), P(vy))?;
        }
    }
    Ok(())
}

/// A polyline in the map frame, drawn with a legend entry.
#[derive(Clone, Copy, Debug)]
pub struct Track<'a> {
    /// Legend text, e.g. "estimated trajectory".
    pub label: &'a str,
    /// Map-frame points, metres; non-finite ones are left out.
    pub points: &'a [Point2],
    /// Any SVG colour, e.g. `#4c72b0` (empty: [`PALETTE`] by position).
    pub colour: &'a str,
    /// Dashed instead of solid.
    pub dashed: bool,
}

/// Marker points in the map frame, drawn with a legend entry.
#[derive(Clone, Copy, Debug)]
pub struct Marker<'a> {
    /// Legend text, e.g. "ALC triggered".
    pub label: &'a str,
    /// Map-frame points, metres; non-finite ones are left out.
    pub points: &'a [Point2],
    /// Any SVG colour (empty: [`PALETTE`] by position, after the tracks).
    pub colour: &'a str,
    /// How each point is drawn; `None`: by the set's position among the
    /// markers, cycling circle, square, triangle, diamond.
    pub shape: Option<Shape>,
}

/// A marker's shape.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Shape {
    /// A filled circle, 10 px across.
    Circle,
    /// A filled square, 9 px.
    Square,
    /// A filled triangle, point up.
    Triangle,
    /// A filled diamond.
    Diamond,
    /// A ring 18 px across with a cross in it, on a white halo: stands out
    /// on walls and tracks, e.g. for a problem found at a place (a sealed
    /// passage). Each point is a `g.crossed-ring`, except that points
    /// within [`RING_MERGE_PX`] pixels of an earlier one of the set are
    /// drawn with it, as one ring with their count beside it (`×2`, in
    /// `text.ring-count`; `data-count` on the group).
    CrossedRing,
}

impl Shape {
    /// The shape of marker set `k` without one of its own.
    fn cycling(k: usize) -> Self {
        [Self::Circle, Self::Square, Self::Triangle, Self::Diamond][k % 4]
    }
}

/// Points of a [`Shape::CrossedRing`] set closer than this, pixels, are
/// one ring: the ring's diameter, so that rings never overlap.
pub const RING_MERGE_PX: f64 = 18.0;

/// The marker set's points, pixels, each with the number of points drawn
/// there: [`Shape::CrossedRing`] points within [`RING_MERGE_PX`] of an
/// earlier one join it, others are one each.
fn marker_places(points: impl Iterator<Item = (f64, f64)>, shape: Shape) -> Vec<((f64, f64), usize)> {
    if shape != Shape::CrossedRing {
        return points.map(|at| (at, 1)).collect();
    }
    let mut places: Vec<((f64, f64), usize)> = Vec::new();
    for at in points {
        let near = |(p, _): &&mut ((f64, f64), usize)| (p.0 - at.0).hypot(p.1 - at.1) < RING_MERGE_PX;
        match places.iter_mut().find(near) {
            Some(place) => place.1 += 1,
            None => places.push((at, 1)),
        }
    }
    places
}

/// One marker of `shape` in `colour` at pixel `(x, y)`; the filled shapes
/// take their fill from the enclosing group.
fn marker_shape(out: &mut String, shape: Shape, colour: &str, (x, y): (f64, f64), count: usize) -> fmt::Result {
    match shape {
        Shape::Circle => write!(out, r#"<circle cx="{}" cy="{}" r="5"/>"#, P(x), P(y)),
        Shape::Square => write!(out, r#"<path d="M{},{}h9v9h-9Z"/>"#, P(x - 4.5), P(y - 4.5)),
        Shape::Triangle => write!(out, r#"<path d="M{},{}l5.5,9.5h-11Z"/>"#, P(x), P(y - 6.0)),
        Shape::Diamond => write!(out, r#"<path d="M{},{}l6,6l-6,6l-6,-6Z"/>"#, P(x), P(y - 6.0)),
        Shape::CrossedRing => {
            let cross = format!("M{},{}l10,10m0,-10l-10,10", P(x - 5.0), P(y - 5.0));
            if count > 1 {
                write!(out, r#"<g class="crossed-ring" data-count="{count}">"#)?;
            } else {
                out.write_str(r#"<g class="crossed-ring">"#)?;
            }
            write!(
                out,
                r#"<circle class="halo" cx="{x}" cy="{y}" r="9"/><path class="halo" d="{cross}"/><circle class="ring" stroke="{colour}" cx="{x}" cy="{y}" r="9"/><path class="ring" stroke="{colour}" d="{cross}"/>"#,
                x = P(x),
                y = P(y),
            )?;
            if count > 1 {
                write!(out, r#"<text class="ring-count" x="{}" y="{}" style="fill:{colour}">×{count}</text>"#, P(x + 12.0), P(y - 6.0))?;
            }
            out.write_str("</g>")
        }
    }
}

/// Another grid's walls drawn over the map, in the map's frame: the
/// boundaries of its free space (where a free cell, occupancy < 65 %, meets
/// an occupied or unknown cell or the edge of the grid) as thin
/// semi-transparent lines, with a legend entry. Over an estimated map, the
/// ground truth brought into the estimate's frame shows drift at a glance:
/// a drifted map's walls are doubled against these.
#[derive(Clone, Copy, Debug)]
pub struct WallOverlay<'a> {
    /// Legend text, e.g. "true walls (aligned)".
    pub label: &'a str,
    /// The grid whose walls are drawn.
    pub grid: &'a OccupancyGrid,
    /// From `grid`'s map frame to the drawn map's: a point `p` of `grid`'s
    /// frame is drawn at `to_map * p`.
    pub to_map: Isometry2<f64>,
    /// Any SVG colour (empty: a cyan that stands out from dark walls and
    /// the palette).
    pub colour: &'a str,
}

/// Colour of a [`WallOverlay`] without one of its own.
const OVERLAY_COLOUR: &str = "#00a5d6";
/// Width of an overlay's lines, pixels, and their opacity.
const OVERLAY_PX: f64 = 1.5;
const OVERLAY_OPACITY: f64 = 0.7;

impl WallOverlay<'_> {
    /// The grid's origin in the drawn map's frame: `(x, y, yaw)`.
    fn origin(&self) -> (f64, f64, f64) {
        let g = self.grid;
        let pose = self.to_map * Isometry2::new(nalgebra::Vector2::new(g.origin_x, g.origin_y), g.origin_yaw);
        (pose.translation.x, pose.translation.y, pose.rotation.angle())
    }
}

/// A map with trajectories (Fig. 3 style): the occupancy grid (unknown
/// light grey, free white, occupied, i.e. ≥ 65 %, dark; north up), an
/// optional [`WallOverlay`] over it, any number of polylines in the map
/// frame, optional marker points (e.g. ALC trigger locations), a legend
/// with a scale bar beside the map, and a title. The map area's longer side
/// is `max_side_px` pixels (clamped to 200..=16384) and fits the grid and
/// every finite point; the overlay is clipped to the map area.
///
/// The grid is drawn as rectangles in cell units under one `matrix`
/// transform (walls are outlined to stay at least 1.3 px thick when a cell
/// is smaller than that): one per horizontal run of equal cells, a run repeated
/// unchanged on the following rows grown into one taller rectangle. A grid
/// whose resolution or origin is not finite, or that has no cells, is left
/// out; a grid with fewer cells than `width × height` is drawn as far as its
/// whole rows go.
///
/// # Elements
/// * `g#map`: `rect.unknown` (the whole grid), then `path.free` and
///   `path.occupied`, a rectangle subpath per merged run;
/// * `g#overlay` (with an overlay whose grid can be drawn), with
///   `data-label` and a clip to the map area, holding a `g` with a
///   `matrix` transform from the overlay grid's cells to pixels and in it one `path.walls` of horizontal (`Mi jhn`) and
///   vertical (`Mi jvn`) segments in cell units, each a maximal run of
///   boundary edges, so its size grows with the length of the walls, not
///   with the number of cells;
/// * `g#tracks`: one `polyline.track` per track, in order, with
///   `data-label` and a point per finite point (none for a track without
///   one);
/// * `g#markers`: a `g.marker` per marker set with `data-label`, an
///   element per finite point;
/// * `g#legend`, `text#title`.
#[must_use]
pub fn map_svg(
    title: &str,
    grid: &OccupancyGrid,
    overlay: Option<&WallOverlay>,
    tracks: &[Track],
    markers: &[Marker],
    max_side_px: u32,
) -> String {
    let mut out = String::with_capacity(64 * 1024);
    // Writing into a String cannot fail.
    let _ = write_map_svg(&mut out, title, grid, overlay, tracks, markers, max_side_px);
    out
}

/// Whether the grid can be drawn, and how many whole rows it has.
fn drawable_rows(grid: &OccupancyGrid) -> usize {
    let ok = grid.resolution.is_finite()
        && grid.resolution > 0.0
        && [grid.origin_x, grid.origin_y].iter().all(|v| v.is_finite() && v.abs() <= MAX_COORDINATE)
        && grid.origin_yaw.is_finite()
        && grid.width > 0;
    if ok { grid.height.min(grid.cells.len() / grid.width) } else { 0 }
}

/// Legend layout, pixels.
const LEGEND_GAP: f64 = 24.0;
const LEGEND_ROW: f64 = 24.0;
const LEGEND_HEADING: f64 = 30.0;

fn write_map_svg(
    out: &mut String,
    title: &str,
    grid: &OccupancyGrid,
    overlay: Option<&WallOverlay>,
    tracks: &[Track],
    markers: &[Marker],
    max_side_px: u32,
) -> fmt::Result {
    let rows = drawable_rows(grid);
    let corners = if rows > 0 {
        let (w, h) = (grid.width as f64, rows as f64);
        [(0.0, 0.0), (w, 0.0), (0.0, h), (w, h)].map(|(i, j)| grid.to_world(i, j)).to_vec()
    } else {
        Vec::new()
    };
    let points = corners
        .iter()
        .chain(tracks.iter().flat_map(|t| t.points))
        .chain(markers.iter().flat_map(|m| m.points))
        .map(|p| (p.x, p.y))
        .filter(|(x, y)| x.is_finite() && y.is_finite());
    let side = f64::from(max_side_px.clamp(200, 16384));
    let frame = Frame::fit(points, side, MARGIN, MARGIN + TITLE_HEIGHT);

    // Legend: three swatches, the tracks, the markers, the scale bar.
    let labels = ["unknown", "free", "occupied (≥ 65 %)"]
        .into_iter()
        .chain(overlay.map(|o| o.label))
        .chain(tracks.iter().map(|t| t.label))
        .chain(markers.iter().map(|m| m.label));
    let longest = labels.map(text_width).fold(0.0, f64::max);
    let legend_width = (56.0 + longest + 16.0).max(180.0);
    let legend_rows = 3 + usize::from(overlay.is_some()) + tracks.len() + markers.len() + 1;
    let legend_height = LEGEND_HEADING + LEGEND_ROW * legend_rows as f64 + 4.0;
    let legend_x = frame.left + frame.width + LEGEND_GAP;
    let width = (legend_x + legend_width + MARGIN).max(MARGIN + text_width(title) * 1.35 + MARGIN);
    let height = (frame.top + frame.height).max(frame.top + legend_height) + MARGIN;
    write_header(out, width, height, title)?;

    write_grid(out, grid, rows, &frame)?;
    if let Some(o) = overlay {
        write_overlay(out, o, &frame)?;
    }

    let pick = |given: &str, k: usize| -> String {
        if given.trim().is_empty() { PALETTE[k % PALETTE.len()].to_owned() } else { Esc(given).to_string() }
    };

    writeln!(out, r#"<g id="tracks">"#)?;
    for (k, t) in tracks.iter().enumerate() {
        let class = if t.dashed { "track dashed" } else { "track" };
        write!(
            out,
            r#"<polyline class="{class}" data-label="{}" stroke="{}" points=""#,
            Esc(t.label),
            pick(t.colour, k)
        )?;
        let mut first = true;
        for at in t.points.iter().filter_map(|p| frame.px((p.x, p.y))) {
            write!(out, "{}{},{}", if first { "" } else { " " }, P(at.0), P(at.1))?;
            first = false;
        }
        writeln!(out, r#""/>"#)?;
    }
    writeln!(out, "</g>")?;

    writeln!(out, r#"<g id="markers">"#)?;
    for (k, m) in markers.iter().enumerate() {
        write!(
            out,
            r#"<g class="marker" data-label="{}" fill="{}"><g class="marker-mark">"#,
            Esc(m.label),
            pick(m.colour, tracks.len() + k)
        )?;
        let (shape, colour) = (m.shape.unwrap_or(Shape::cycling(k)), pick(m.colour, tracks.len() + k));
        for (at, count) in marker_places(m.points.iter().filter_map(|p| frame.px((p.x, p.y))), shape) {
            marker_shape(out, shape, &colour, at, count)?;
        }
        writeln!(out, "</g></g>")?;
    }
    writeln!(out, "</g>")?;

    // The legend.
    writeln!(out, r#"<g id="legend" transform="translate({} {})">"#, P(legend_x), P(frame.top))?;
    writeln!(out, r#"<rect class="legend-box" width="{}" height="{}" rx="4"/>"#, P(legend_width), P(legend_height))?;
    writeln!(out, r#"<text class="legend-heading" x="12" y="20">Legend</text>"#)?;
    let mut y = LEGEND_HEADING + LEGEND_ROW / 2.0;
    let text =
        |out: &mut String, y: f64, s: &str| writeln!(out, r#"<text x="50" y="{}">{}</text>"#, P(y + 4.5), Esc(s));
    for (class, label) in [("unknown", "unknown"), ("free", "free"), ("occupied", "occupied (≥ 65 %)")] {
        writeln!(out, r#"<rect class="{class} swatch" x="14" y="{}" width="24" height="14"/>"#, P(y - 7.0))?;
        text(out, y, label)?;
        y += LEGEND_ROW;
    }
    if let Some(o) = overlay {
        writeln!(
            out,
            r#"<path class="walls" stroke="{}" stroke-opacity="{OVERLAY_OPACITY}" stroke-width="2" d="M14,{}h24M14,{}h24"/>"#,
            overlay_colour(o),
            P(y - 3.0),
            P(y + 3.0)
        )?;
        text(out, y, o.label)?;
        y += LEGEND_ROW;
    }
    for (k, t) in tracks.iter().enumerate() {
        let class = if t.dashed { "track dashed" } else { "track" };
        writeln!(out, r#"<path class="{class}" stroke="{}" d="M12,{}h28"/>"#, pick(t.colour, k), P(y))?;
        text(out, y, t.label)?;
        y += LEGEND_ROW;
    }
    for (k, m) in markers.iter().enumerate() {
        let colour = pick(m.colour, tracks.len() + k);
        write!(out, r#"<g class="marker-mark" fill="{colour}">"#)?;
        marker_shape(out, m.shape.unwrap_or(Shape::cycling(k)), &colour, (26.0, y), 1)?;
        writeln!(out, "</g>")?;
        text(out, y, m.label)?;
        y += LEGEND_ROW;
    }
    // A scale bar of a 1-2-5 length at most 100 pixels long.
    let metres = nice_floor(100.0 / frame.scale);
    let bar = metres * frame.scale;
    if bar.is_finite() && bar > 0.0 {
        writeln!(out, r#"<path class="scale-bar" d="M12,{}v-5v5h{}v-5"/>"#, P(y + 4.0), P(bar))?;
        writeln!(out, r#"<text x="{}" y="{}">{} m</text>"#, P(20.0 + bar), P(y + 4.5), Esc(&short_len(metres)))?;
    }
    writeln!(out, "</g>")?;
    out.write_str("</svg>\n")
}

/// The largest 1-2-5 number (times a power of ten) ≤ `v`.
fn nice_floor(v: f64) -> f64 {
    if !(v.is_finite() && v > 0.0) {
        return 0.0;
    }
    let mag = 10f64.powf(v.log10().floor());
    let norm = v / mag;
    let nice = if norm >= 5.0 {
        5.0
    } else if norm >= 2.0 {
        2.0
    } else {
        1.0
    };
    nice * mag
}

/// A scale-bar length without trailing zeros.
fn short_len(v: f64) -> String {
    let s = format!("{v:.6}");
    s.trim_end_matches('0').trim_end_matches('.').to_owned()
}

/// The grid's `rows` rows, in cell units under the grid-to-pixel matrix.
fn write_grid(out: &mut String, grid: &OccupancyGrid, rows: usize, frame: &Frame) -> fmt::Result {
    if rows == 0 {
        return writeln!(out, r#"<g id="map"/>"#);
    }
    let m = frame.grid_matrix((grid.origin_x, grid.origin_y, grid.origin_yaw), grid.resolution);
    // Pixels per cell.
    let k = frame.scale * grid.resolution;
    if m.iter().any(|v| !v.is_finite()) {
        return writeln!(out, r#"<g id="map"/>"#);
    }
    writeln!(out, r#"<g id="map" transform="matrix({} {} {} {} {} {})">"#, m[0], m[1], m[2], m[3], m[4], m[5])?;
    writeln!(out, r#"<rect class="unknown" width="{}" height="{rows}"/>"#, grid.width)?;
    let cells = &grid.cells[..grid.width * rows];
    let free = |b: u8| b < OCCUPIED_THRESHOLD;
    let occupied = |b: u8| (OCCUPIED_THRESHOLD..=100).contains(&b);
    out.write_str(r#"<path class="free" shape-rendering="crispEdges" d=""#)?;
    write_runs(out, cells, grid.width, free)?;
    writeln!(out, r#""/>"#)?;
    // Below MIN_WALL_PX pixels per cell, walls one cell thick would fade
    // out: the occupied rectangles get an outline that widens them to it.
    let outline = if k < MIN_WALL_PX {
        format!(r#" stroke="{OCCUPIED_FILL}" stroke-width="{:.3}""#, (MIN_WALL_PX - k) / k)
    } else {
        String::new()
    };
    write!(out, r#"<path class="occupied" shape-rendering="crispEdges"{outline} d=""#)?;
    write_runs(out, cells, grid.width, occupied)?;
    writeln!(out, "\"/>\n</g>")?;
    // A frame around the grid, in pixels.
    let corner = |i: f64, j: f64| (m[0] * i + m[2] * j + m[4], m[1] * i + m[3] * j + m[5]);
    let (w, h) = (grid.width as f64, rows as f64);
    let [a, b, c, d] = [corner(0.0, 0.0), corner(w, 0.0), corner(w, h), corner(0.0, h)];
    writeln!(
        out,
        r#"<path class="map-frame" d="M{},{}L{},{}L{},{}L{},{}Z"/>"#,
        P(a.0),
        P(a.1),
        P(b.0),
        P(b.1),
        P(c.0),
        P(c.1),
        P(d.0),
        P(d.1)
    )
}

/// The overlay's colour, escaped.
fn overlay_colour(o: &WallOverlay) -> String {
    if o.colour.trim().is_empty() { OVERLAY_COLOUR.to_owned() } else { Esc(o.colour).to_string() }
}

/// The overlay's walls: its grid's free-space boundaries as one path in
/// cell units under the overlay grid's cell-to-pixel matrix, the line width
/// given in cell units so that it is [`OVERLAY_PX`] pixels.
fn write_overlay(out: &mut String, o: &WallOverlay, frame: &Frame) -> fmt::Result {
    let g = o.grid;
    let rows = drawable_rows(g);
    let m = frame.grid_matrix(o.origin(), g.resolution);
    let k = frame.scale * g.resolution;
    if rows == 0 || m.iter().any(|v| !v.is_finite()) || !(k.is_finite() && k > 0.0) {
        return Ok(());
    }
    writeln!(
        out,
        r#"<clipPath id="overlay-clip"><rect x="{}" y="{}" width="{}" height="{}"/></clipPath>"#,
        P(frame.left),
        P(frame.top),
        P(frame.width),
        P(frame.height)
    )?;
    writeln!(
        out,
        r#"<g id="overlay" data-label="{}" clip-path="url(#overlay-clip)"><g transform="matrix({} {} {} {} {} {})">"#,
        Esc(o.label),
        m[0],
        m[1],
        m[2],
        m[3],
        m[4],
        m[5]
    )?;
    write!(
        out,
        r#"<path class="walls" stroke="{}" stroke-opacity="{OVERLAY_OPACITY}" stroke-width="{:.4}" d=""#,
        overlay_colour(o),
        OVERLAY_PX / k
    )?;
    write_boundaries(out, &g.cells[..g.width * rows], g.width)?;
    writeln!(out, "\"/>\n</g></g>")
}

/// The boundaries of the free space (cells below [`OCCUPIED_THRESHOLD`];
/// outside the grid is not free) of the `width`-wide `cells` as path data
/// in cell units: first the horizontal segments, row line by row line
/// (`Mi jhn`: from corner `(i, j)` over `n` cells), then the vertical ones,
/// column line by column line (`Mi jvn`), each a maximal run of edges
/// between a free and a non-free cell.
fn write_boundaries(out: &mut String, cells: &[u8], width: usize) -> fmt::Result {
    let rows = cells.len() / width.max(1);
    let free = |i: usize, j: usize| cells[j * width + i] < OCCUPIED_THRESHOLD;
    // Edge `k` of a line of `n` edges lies between the cells `before(k)`
    // and `after(k)`: runs of edges where exactly one of them is free.
    let mut runs = |n: usize, edge: &dyn Fn(usize) -> bool, at: &dyn Fn(usize) -> (usize, usize), dir: char| -> fmt::Result {
        let mut k = 0;
        while k < n {
            if !edge(k) {
                k += 1;
                continue;
            }
            let start = k;
            while k < n && edge(k) {
                k += 1;
            }
            let (i, j) = at(start);
            write!(out, "M{i} {j}{dir}{}", k - start)?;
        }
        Ok(())
    };
    for j in 0..=rows {
        let below = |i: usize| j > 0 && free(i, j - 1);
        let above = |i: usize| j < rows && free(i, j);
        runs(width, &|i| below(i) != above(i), &|i| (i, j), 'h')?;
    }
    for i in 0..=width {
        let left = |j: usize| i > 0 && free(i - 1, j);
        let right = |j: usize| i < width && free(i, j);
        runs(rows, &|j| left(j) != right(j), &|j| (i, j), 'v')?;
    }
    Ok(())
}

/// The cells for which `is` holds as path data of rectangles in cell units
/// (`Mx yhwvhh-wz`), the rectangles of [`merged_runs`]: written as one path
/// rather than `<rect>`s, about a third of the bytes.
fn write_runs(out: &mut String, cells: &[u8], width: usize, is: impl Fn(u8) -> bool) -> fmt::Result {
    for r in merged_runs(cells, width, is) {
        let w = r.width;
        write!(out, "M{} {}h{w}v{}h-{w}z", r.x, r.y, r.height)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn doc(svg: &str) -> roxmltree::Document<'_> {
        roxmltree::Document::parse(svg).unwrap_or_else(|e| panic!("not well-formed: {e}\n{svg}"))
    }

    fn has_class(n: &roxmltree::Node, class: &str) -> bool {
        n.attribute("class").is_some_and(|c| c.split_whitespace().any(|c| c == class))
    }

    fn by_id<'a, 'i>(d: &'a roxmltree::Document<'i>, id: &str) -> roxmltree::Node<'a, 'i> {
        d.descendants().find(|n| n.attribute("id") == Some(id)).unwrap_or_else(|| panic!("no #{id}"))
    }

    fn assert_finite_numbers(svg: &str) {
        for bad in ["NaN", "inf"] {
            assert!(!svg.contains(bad), "{bad} written");
        }
    }

    #[test]
    fn box_stats_of_a_hand_worked_sample() {
        // Sorted, n = 10, quantile p at position h = (n − 1) p = 9 p
        // (0-based), interpolated linearly:
        //   q1:     h = 2.25 → x[2] + 0.25 (x[3] − x[2]) = 3 + 0.25 = 3.25
        //   median: h = 4.5  → x[4] + 0.5  (x[5] − x[4]) = 5 + 0.5  = 5.5
        //   q3:     h = 6.75 → x[6] + 0.75 (x[7] − x[6]) = 7 + 0.75 = 7.75
        // IQR = 4.5, fences 3.25 − 6.75 = −3.5 and 7.75 + 6.75 = 14.5:
        // whiskers at 1 and 9, 100 an outlier.
        let v = [5.0, 2.0, 100.0, 1.0, 9.0, 3.0, 4.0, 7.0, 6.0, 8.0];
        let s = box_stats(&v).unwrap();
        assert_eq!(
            s,
            BoxStats {
                min_whisker: 1.0,
                q1: 3.25,
                median: 5.5,
                q3: 7.75,
                max_whisker: 9.0,
                outliers: vec![100.0],
                n: 10
            }
        );
    }

    #[test]
    fn box_stats_of_one_value_none_and_non_finite() {
        let one = box_stats(&[2.5]).unwrap();
        assert_eq!((one.min_whisker, one.q1, one.median, one.q3, one.max_whisker), (2.5, 2.5, 2.5, 2.5, 2.5));
        assert!(one.outliers.is_empty());
        assert_eq!(one.n, 1);
        assert_eq!(box_stats(&[]), None);
        assert_eq!(box_stats(&[f64::NAN, f64::INFINITY]), None);
        let with_nan = box_stats(&[f64::NAN, 3.0, f64::NEG_INFINITY, 1.0, 2.0, f64::INFINITY]).unwrap();
        assert_eq!(with_nan, box_stats(&[1.0, 2.0, 3.0]).unwrap());
        assert_eq!((with_nan.q1, with_nan.median, with_nan.q3, with_nan.n), (1.5, 2.0, 2.5, 3));
        // Samples of opposite sign near ±f64::MAX: no overflow to inf.
        let huge = box_stats(&[-f64::MAX, f64::MAX]).unwrap();
        assert!(huge.median.is_finite() && huge.q1.is_finite() && huge.q3.is_finite());
        assert!(huge.outliers.is_empty());
    }

    #[test]
    fn nice_axis_covers_the_data_on_1_2_5_steps() {
        let a = Axis::nice(0.13, 0.87);
        assert_eq!((a.lo, a.hi, a.step), (0.0, 1.0, 0.2));
        assert_eq!(a.label(0.6000000000000001), "0.6");
        // Far from zero: the axis hugs the data.
        let a = Axis::nice(103.0, 117.0);
        assert_eq!((a.lo, a.hi, a.step), (102.0, 118.0, 2.0));
        assert_eq!(a.ticks.len(), 9);
        let a = Axis::nice(-3.0, -1.5);
        assert_eq!((a.lo, a.hi), (-3.0, 0.0));
        let a = Axis::nice(-3.0, -2.0);
        assert_eq!((a.lo, a.hi), (-3.0, -2.0));
        let a = Axis::nice(5.0, 5.0);
        assert!(a.lo <= 5.0 && a.hi >= 5.0 && a.lo < a.hi);
        for (lo, hi) in [(-f64::MAX, f64::MAX), (0.0, 5e-324), (1e-300, 2e-300), (-7.0, 31.0)] {
            let a = Axis::nice(lo, hi);
            assert!(a.lo.is_finite() && a.hi.is_finite() && a.lo < a.hi, "{lo} {hi}: {a:?}");
            assert!(!a.ticks.is_empty() && a.ticks.len() <= 101);
            let m = a.step / 10f64.powf(a.step.log10().floor());
            assert!([1.0, 2.0, 5.0].iter().any(|n| (m - n).abs() < 1e-9), "{a:?}");
        }
    }

    #[test]
    fn box_plot_has_a_box_per_series_with_its_median() {
        let a = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 100.0];
        let b = [0.5, f64::NAN, 0.75, 0.25];
        let series = [
            Series { label: "no ALC", values: &a },
            Series { label: "<&> \"odd\" 'name'", values: &b },
            Series { label: "empty", values: &[f64::NAN] },
        ];
        let svg = box_plot_svg("Speed & <more>", "speed [m²/s]", &series);
        assert_finite_numbers(&svg);
        assert!(svg.contains("&lt;&amp;&gt; &quot;odd&quot; &apos;name&apos;"));
        let d = doc(&svg);
        let boxes: Vec<_> = by_id(&d, "boxes").children().filter(|n| has_class(n, "box")).collect();
        assert_eq!(boxes.len(), 3);
        assert_eq!(boxes[0].attribute("data-label"), Some("no ALC"));
        assert_eq!(boxes[0].attribute("data-median"), Some("5.5"));
        assert_eq!(boxes[1].attribute("data-label"), Some("<&> \"odd\" 'name'"));
        assert_eq!(boxes[1].attribute("data-median"), Some("0.5"));
        assert!(has_class(&boxes[2], "empty") && boxes[2].attribute("data-median").is_none());
        assert!(boxes[2].descendants().any(|n| n.text() == Some("no data")));
        // A dot per finite sample; the outlier as a ring.
        let circles = |n: &roxmltree::Node| n.descendants().filter(|c| c.has_tag_name("circle")).count();
        assert_eq!((circles(&boxes[0]), circles(&boxes[1]), circles(&boxes[2])), (10, 3, 0));
        assert_eq!(boxes[0].descendants().filter(|c| has_class(c, "outlier")).count(), 1);
        assert_eq!(by_id(&d, "title").text(), Some("Speed & <more>"));
        let y_axis = by_id(&d, "y-axis");
        assert!(y_axis.descendants().any(|n| n.text() == Some("speed [m²/s]")));
        let ticks: Vec<&str> =
            y_axis.descendants().filter(|n| has_class(n, "tick-label")).filter_map(|n| n.text()).collect();
        assert_eq!(ticks, ["0", "20", "40", "60", "80", "100"]);
    }

    #[test]
    fn box_plot_of_nothing_and_of_extremes_is_well_formed() {
        for series in [
            vec![],
            vec![Series { label: "", values: &[] }],
            vec![Series { label: "huge", values: &[f64::MAX, -f64::MAX, 0.0] }],
            vec![Series { label: "tiny", values: &[5e-324, 0.0] }],
        ] {
            let svg = box_plot_svg("t", "y", &series);
            assert_finite_numbers(&svg);
            let d = doc(&svg);
            assert_eq!(by_id(&d, "boxes").children().filter(|n| has_class(n, "box")).count(), series.len());
        }
    }

    fn small_grid() -> OccupancyGrid {
        // 4 × 3, row 0 at the bottom: a wall along the top row.
        #[rustfmt::skip]
        let cells = vec![
            0, 0, 0xFF, 0xFF,
            0, 0, 0, 0xFF,
            100, 100, 100, 100,
        ];
        OccupancyGrid { resolution: 0.5, origin_x: -1.0, origin_y: 2.0, origin_yaw: 0.0, width: 4, height: 3, cells }
    }

    #[test]
    fn map_has_its_tracks_markers_and_legend() {
        let grid = small_grid();
        let est = [Point2::new(-0.75, 2.25), Point2::new(0.0, 2.5), Point2::new(0.5, 2.8)];
        let truth = [
            Point2::new(-0.7, 2.2),
            Point2::new(f64::NAN, 2.5),
            Point2::new(0.6, f64::INFINITY),
            Point2::new(0.4, 3.0),
        ];
        let triggers = [Point2::new(0.0, 2.5), Point2::new(f64::NEG_INFINITY, 0.0)];
        let tracks = [
            Track { label: "estimated trajectory", points: &est, colour: "#4c72b0", dashed: false },
            Track { label: "true trajectory <aligned>", points: &truth, colour: "", dashed: true },
            Track { label: "none", points: &[], colour: "red\"", dashed: false },
        ];
        let markers = [Marker { label: "ALC triggered", points: &triggers, colour: "#c44e52", shape: None }];
        let svg = map_svg("Map & trajectory", &grid, None, &tracks, &markers, 600);
        assert_finite_numbers(&svg);
        let d = doc(&svg);
        let lines: Vec<_> = by_id(&d, "tracks").children().filter(|n| n.has_tag_name("polyline")).collect();
        assert_eq!(lines.len(), 3);
        let count = |n: &roxmltree::Node| n.attribute("points").unwrap().split_whitespace().count();
        assert_eq!((count(&lines[0]), count(&lines[1]), count(&lines[2])), (3, 2, 0));
        assert_eq!(lines[1].attribute("data-label"), Some("true trajectory <aligned>"));
        assert!(has_class(&lines[1], "dashed"));
        assert_eq!(lines[1].attribute("stroke"), Some(PALETTE[1]));
        assert_eq!(lines[2].attribute("stroke"), Some("red\""));
        let marker = by_id(&d, "markers").children().find(|n| has_class(n, "marker")).unwrap();
        assert_eq!(marker.descendants().filter(|n| n.has_tag_name("circle")).count(), 1);
        let legend = by_id(&d, "legend");
        for label in ["estimated trajectory", "true trajectory <aligned>", "ALC triggered", "free"] {
            assert!(legend.descendants().any(|n| n.text() == Some(label)), "{label} not in the legend");
        }
        // The map: unknown background, free and occupied runs as path
        // data (the wall row is one rectangle).
        let map = by_id(&d, "map");
        let rects = |class: &str| map.children().find(|n| has_class(n, class)).unwrap().attribute("d").unwrap();
        assert!(map.children().any(|n| has_class(&n, "unknown")));
        assert_eq!(rects("free"), "M0 0h2v1h-2zM0 1h3v1h-3z");
        assert_eq!(rects("occupied"), "M0 2h4v1h-4z");
        assert_eq!(by_id(&d, "title").text(), Some("Map & trajectory"));
    }

    /// The six numbers of an element's `matrix(...)` transform.
    fn matrix(n: &roxmltree::Node) -> [f64; 6] {
        let t = n.attribute("transform").unwrap();
        let inner = t.strip_prefix("matrix(").and_then(|t| t.strip_suffix(')')).unwrap();
        let v: Vec<f64> = inner.split_whitespace().map(|x| x.parse().unwrap()).collect();
        v.try_into().unwrap()
    }

    fn apply(m: &[f64; 6], (x, y): (f64, f64)) -> (f64, f64) {
        (m[0] * x + m[2] * y + m[4], m[1] * x + m[3] * y + m[5])
    }

    #[test]
    fn boundaries_are_merged_runs_between_free_and_the_rest() {
        // 3 × 2, row 0 first: free, unknown, occupied / free, free,
        // occupied; outside the grid is not free.
        let cells = [0, 0xFF, 100, 0, 0, 100];
        let mut out = String::new();
        write_boundaries(&mut out, &cells, 3).unwrap();
        assert_eq!(out, "M0 0h1M1 1h1M0 2h2M0 0v2M1 0v1M2 1v1");
        // No free cell, no boundary; all free: the outline only.
        out.clear();
        write_boundaries(&mut out, &[100, 0xFF, 100, 100], 2).unwrap();
        assert_eq!(out, "");
        write_boundaries(&mut out, &[0; 6], 3).unwrap();
        assert_eq!(out, "M0 0h3M0 2h3M0 0v2M3 0v2");
    }

    #[test]
    fn overlay_draws_the_other_grids_walls_moved_into_the_map_frame() {
        // The map: x -1 ..= 1 m, y 2 ..= 3.5 m; 600 px for its 2 m width:
        // 300 px/m, top-left corner of the map area at (24, 64), so
        // (x, y) is drawn at (24 + 300 (x + 1), 64 + 300 (3.5 − y)).
        let grid = small_grid();
        // The other grid: 3 × 3 at 0.5 m, one free cell in the middle
        // (its walls: the square from corner (1, 1) to (2, 2)).
        let truth = OccupancyGrid {
            resolution: 0.5,
            origin_x: 0.0,
            origin_y: 0.0,
            origin_yaw: 0.0,
            width: 3,
            height: 3,
            cells: vec![100, 100, 100, 100, 0, 100, 100, 100, 100],
        };
        // Turned by 90° and moved by (0.5, 2.5): its corner (1, 1), at
        // (0.5, 0.5) m, lands at (0, 3) m, pixel (324, 214); corner (2, 1),
        // (1, 0.5) m, at (0, 3.5) m, pixel (324, 64).
        let to_map = Isometry2::new(nalgebra::Vector2::new(0.5, 2.5), std::f64::consts::FRAC_PI_2);
        let overlay = WallOverlay { label: "true walls (aligned)", grid: &truth, to_map, colour: "" };
        let svg = map_svg("t", &grid, Some(&overlay), &[], &[], 600);
        assert_finite_numbers(&svg);
        let d = doc(&svg);
        let group = by_id(&d, "overlay");
        assert_eq!(group.attribute("data-label"), Some("true walls (aligned)"));
        assert_eq!(group.attribute("clip-path"), Some("url(#overlay-clip)"));
        let inner = group.children().find(|n| n.has_tag_name("g")).unwrap();
        let path = inner.children().find(|n| has_class(n, "walls")).unwrap();
        assert_eq!(path.attribute("d"), Some("M1 1h1M1 2h1M1 1v1M2 1v1"));
        assert_eq!(path.attribute("stroke"), Some(OVERLAY_COLOUR));
        // 1.5 px at 150 px per cell.
        assert_eq!(path.attribute("stroke-width"), Some("0.0100"));
        let m = matrix(&inner);
        let close = |(x, y): (f64, f64), (ex, ey): (f64, f64)| (x - ex).abs() < 1e-9 && (y - ey).abs() < 1e-9;
        let (a, b) = (apply(&m, (1.0, 1.0)), apply(&m, (2.0, 1.0)));
        assert!(close(a, (324.0, 214.0)) && close(b, (324.0, 64.0)), "{a:?} {b:?}");
        // Every corner where the map's own matrix puts the same point.
        let own = matrix(&by_id(&d, "map"));
        for (i, j) in [(1.0, 1.0), (2.0, 1.0), (2.0, 2.0), (1.0, 2.0)] {
            let at = grid.to_grid(to_map * truth.to_world(i, j));
            assert!(close(apply(&m, (i, j)), apply(&own, at)), "corner {i} {j}");
        }
        let legend = by_id(&d, "legend");
        assert!(legend.descendants().any(|n| n.text() == Some("true walls (aligned)")));
        assert!(legend.descendants().any(|n| has_class(&n, "walls")));
        // Without an overlay, none.
        let plain = map_svg("t", &grid, None, &[], &[], 600);
        assert!(!plain.contains("overlay") && !plain.contains("true walls"));
    }

    #[test]
    fn crossed_rings_merge_points_at_one_place() {
        let grid = small_grid();
        let sealed = [Point2::new(0.0, 2.5), Point2::new(0.01, 2.5), Point2::new(-0.5, 3.0), Point2::new(f64::NAN, 3.0)];
        let triggers = [Point2::new(0.0, 2.5), Point2::new(0.0, 2.5)];
        let markers = [
            Marker { label: "triggers", points: &triggers, colour: "", shape: None },
            Marker { label: "sealed passage", points: &sealed, colour: "#d4007f", shape: Some(Shape::CrossedRing) },
        ];
        let svg = map_svg("t", &grid, None, &[], &markers, 600);
        assert_finite_numbers(&svg);
        let d = doc(&svg);
        let sets: Vec<_> = by_id(&d, "markers").children().filter(|n| has_class(n, "marker")).collect();
        // Other shapes are drawn once per point.
        assert_eq!(sets[0].descendants().filter(|n| n.has_tag_name("circle")).count(), 2);
        assert_eq!(sets[1].attribute("data-label"), Some("sealed passage"));
        let rings: Vec<_> = sets[1].descendants().filter(|n| has_class(n, "crossed-ring")).collect();
        assert_eq!(rings.len(), 2);
        assert_eq!(rings[0].attribute("data-count"), Some("2"));
        assert!(rings[0].descendants().any(|n| has_class(&n, "ring-count") && n.text() == Some("×2")));
        assert_eq!(rings[1].attribute("data-count"), None);
        // Ring at (0, 2.5) m: pixel (324, 364).
        let ring = rings[0].children().find(|n| has_class(n, "ring") && n.has_tag_name("circle")).unwrap();
        assert_eq!((ring.attribute("cx"), ring.attribute("cy"), ring.attribute("stroke")), (Some("324.0"), Some("364.0"), Some("#d4007f")));
        let legend = by_id(&d, "legend");
        assert!(legend.descendants().any(|n| n.text() == Some("sealed passage")));
        assert_eq!(legend.descendants().filter(|n| has_class(n, "crossed-ring")).count(), 1);
    }

    #[test]
    fn map_runs_merge_repeated_rows() {
        let cells = [0, 0, 100, 0, 0, 100, 0, 0, 100, 100, 0, 100];
        let mut out = String::new();
        write_runs(&mut out, &cells, 3, |b| b == 0).unwrap();
        // Columns 0..2 free on rows 0..3 (one rectangle), column 1 on row 3.
        assert_eq!(out, "M0 0h2v3h-2zM1 3h1v1h-1z");
    }

    #[test]
    fn map_without_a_drawable_grid_is_well_formed() {
        let mut grid = small_grid();
        grid.resolution = f64::NAN;
        let pts = [Point2::new(1.0, 1.0), Point2::new(2.0, 3.0)];
        let tracks = [Track { label: "t", points: &pts, colour: "", dashed: false }];
        let svg = map_svg("t", &grid, None, &tracks, &[], 300);
        assert_finite_numbers(&svg);
        let d = doc(&svg);
        assert_eq!(by_id(&d, "map").children().count(), 0);
        grid = small_grid();
        grid.cells.truncate(7);
        let d2 = map_svg("t", &grid, None, &[], &[], 300);
        let d2 = doc(&d2);
        assert_eq!(by_id(&d2, "map").children().filter(|n| has_class(n, "unknown")).count(), 1);
    }

    /// Writes the example figures to the temp directory (run with
    /// `--ignored` and look at them; `rsvg-convert -w 900` makes PNGs).
    #[test]
    #[ignore]
    fn write_example_figures() {
        use std::path::Path;
        let dir = std::env::temp_dir();
        let speeds: [Vec<f64>; 4] = [
            (0..20).map(|k| 0.61 + 0.09 * jitter(k * 7 + 1)).collect(),
            (0..20).map(|k| 0.74 + 0.12 * jitter(k * 5 + 2)).chain([1.21]).collect(),
            (0..20).map(|k| 0.83 + 0.10 * jitter(k * 3 + 3)).collect(),
            (0..20).map(|k| 0.88 + 0.08 * jitter(k * 11 + 4)).chain([0.52]).collect(),
        ];
        let names = ["no ALC", "ALCv1", "ALCv2 distance", "ALCv2 neighbor D-opt"];
        let series: Vec<Series> = names.iter().zip(&speeds).map(|(&label, v)| Series { label, values: v }).collect();
        let svg = box_plot_svg("Exploration speed per strategy (20 runs)", "exploration speed [m²/s]", &series);
        std::fs::write(dir.join("alc_box_plot.svg"), &svg).unwrap();
        let sparse = [Series { label: "no ALC", values: &[3.0] }, Series { label: "ALCv1", values: &[] }];
        std::fs::write(dir.join("alc_box_plot_sparse.svg"), box_plot_svg("Sparse", "y", &sparse)).unwrap();

        let grid = alc_formats::ros_map::read_ros_map(Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../data/maps/warehouse.yaml"
        )))
        .unwrap();
        // A made-up lawnmower trajectory inside the map, its "truth" a
        // slowly drifting copy, triggers every so often.
        let c = grid.to_world(grid.width as f64 / 2.0, grid.height as f64 / 2.0);
        let (w, h) = (grid.width as f64 * grid.resolution * 0.35, grid.height as f64 * grid.resolution * 0.38);
        let est: Vec<Point2> = (0..=400)
            .map(|k| {
                let t = k as f64 / 400.0;
                let lane = (t * 6.0).floor().min(5.0);
                let u = t * 6.0 - lane;
                let x = if (lane as usize).is_multiple_of(2) { -w + 2.0 * w * u } else { w - 2.0 * w * u };
                Point2::new(c.x + x, c.y - h + 2.0 * h * (lane + u.powi(8)) / 6.0)
            })
            .collect();
        let truth: Vec<Point2> =
            est.iter().enumerate().map(|(k, p)| Point2::new(p.x + 0.004 * k as f64, p.y - 0.003 * k as f64)).collect();
        let triggers: Vec<Point2> = est.iter().step_by(67).skip(1).copied().collect();
        let tracks = [
            Track { label: "estimated trajectory", points: &est, colour: PALETTE[0], dashed: false },
            Track { label: "true trajectory aligned", points: &truth, colour: PALETTE[1], dashed: true },
        ];
        let markers = [Marker { label: "ALC triggered", points: &triggers, colour: PALETTE[3], shape: None }];
        let svg = map_svg("warehouse: ALCv2 distance, run 1", &grid, None, &tracks, &markers, 900);
        std::fs::write(dir.join("alc_map.svg"), &svg).unwrap();
    }
}
