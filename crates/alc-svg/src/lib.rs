//! SVG helpers shared by the decision renderer (the `alc-cli` crate's
//! `render` module) and the simulator's figures (the `alc-sim` crate's
//! `plots` module):
//!
//! * [`Frame`], the map-frame-to-pixel transform of a map area, north up,
//!   with pixel positions clamped to ±[`MAX_PX`] ([`clamp_px`]);
//! * [`Esc`], text written XML-escaped;
//! * [`merged_runs`], the cells of an occupancy grid of one class merged
//!   into few rectangles, in cell units, for drawing under the grid's
//!   [`Frame::grid_matrix`]: one per horizontal run of such cells, and a
//!   run repeated unchanged on the following rows is one taller rectangle.
//!   The renderer writes them as `<rect>`s, the simulator as path data.

use alc_wire::limits::MAX_COORDINATE;
use std::collections::VecDeque;
use std::fmt::{self, Display, Write};

/// A point of the map frame, metres, or of the picture, pixels.
pub type Xy = (f64, f64);

/// Pixel coordinates are clamped to ±this, so a far-away point stays a
/// short number.
pub const MAX_PX: f64 = 1e7;

/// `v` clamped to ±[`MAX_PX`] (NaN stays NaN).
#[must_use]
pub fn clamp_px(v: f64) -> f64 {
    v.clamp(-MAX_PX, MAX_PX)
}

/// The map-frame-to-pixel transform of a map area (north up: the map
/// frame's y axis is flipped onto the SVG's downward y).
#[derive(Clone, Debug)]
pub struct Frame {
    /// Smallest map-frame x of the area, metres.
    pub min_x: f64,
    /// Largest map-frame y of the area, metres.
    pub max_y: f64,
    /// Pixels per metre.
    pub scale: f64,
    /// Pixel position of the map area's top-left corner.
    pub left: f64,
    /// See `left`.
    pub top: f64,
    /// Size of the map area, pixels.
    pub width: f64,
    /// See `width`.
    pub height: f64,
}

impl Frame {
    /// The frame that fits `points` (those within ±[`MAX_COORDINATE`]) in a
    /// map area whose longer side is `side` pixels, with its top-left
    /// corner at (`left`, `top`). Without such a point, the area shows the
    /// unit square.
    pub fn fit(points: impl IntoIterator<Item = Xy>, side: f64, left: f64, top: f64) -> Self {
        let (mut min_x, mut min_y, mut max_x, mut max_y) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        for (x, y) in points {
            if x.abs() <= MAX_COORDINATE && y.abs() <= MAX_COORDINATE {
                (min_x, min_y, max_x, max_y) = (min_x.min(x), min_y.min(y), max_x.max(x), max_y.max(y));
            }
        }
        if min_x > max_x {
            (min_x, min_y, max_x, max_y) = (0.0, 0.0, 1.0, 1.0);
        }
        let longest = (max_x - min_x).max(max_y - min_y).max(1e-9);
        let scale = side / longest;
        Self { min_x, max_y, scale, left, top, width: (max_x - min_x) * scale, height: (max_y - min_y) * scale }
    }

    /// The pixel position of a map-frame point, clamped to ±[`MAX_PX`];
    /// `None` when it is not finite.
    #[must_use]
    pub fn px(&self, (x, y): Xy) -> Option<Xy> {
        let px = self.left + (x - self.min_x) * self.scale;
        let py = self.top + (self.max_y - y) * self.scale;
        (px.is_finite() && py.is_finite()).then(|| (clamp_px(px), clamp_px(py)))
    }

    /// The SVG `matrix(a b c d e f)` taking grid coordinates (cells) of a
    /// grid with this origin (map frame, metres and radians) and
    /// resolution to pixels.
    #[must_use]
    pub fn grid_matrix(&self, (ox, oy, yaw): (f64, f64, f64), resolution: f64) -> [f64; 6] {
        let (s, c) = yaw.sin_cos();
        let k = self.scale * resolution;
        [k * c, -k * s, -k * s, -k * c, self.left + (ox - self.min_x) * self.scale, self.top + (self.max_y - oy) * self.scale]
    }
}

/// Text written XML-escaped, without the characters XML 1.0 forbids.
#[derive(Debug)]
pub struct Esc<'a>(pub &'a str);

impl Display for Esc<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for ch in self.0.chars() {
            match ch {
                '&' => f.write_str("&amp;")?,
                '<' => f.write_str("&lt;")?,
                '>' => f.write_str("&gt;")?,
                '"' => f.write_str("&quot;")?,
                '\'' => f.write_str("&apos;")?,
                '\t' | '\n' | '\r' => f.write_char(ch)?,
                '\u{0}'..='\u{1f}' | '\u{fffe}' | '\u{ffff}' => {}
                _ => f.write_char(ch)?,
            }
        }
        Ok(())
    }
}

/// A rectangle of grid cells: columns `x..x + width` of rows
/// `y..y + height` (row `y` is the grid's row `y`, `cells[y * columns..]`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct CellRect {
    /// First column.
    pub x: usize,
    /// First row.
    pub y: usize,
    /// Columns, at least 1.
    pub width: usize,
    /// Rows, at least 1.
    pub height: usize,
}

/// The cells of a grid for which `is` holds, as disjoint rectangles that
/// cover exactly them: one per maximal horizontal run of such cells, and a
/// run repeated unchanged (same columns) on the following rows is one
/// rectangle over all of those rows. `cells` holds the grid row by row,
/// `width` cells a row; cells after the last whole row are ignored, and a
/// grid 0 cells wide has no rectangle.
///
/// The rectangles come in the order their last row is passed: row by row,
/// and within a row from left to right; those reaching the last row come
/// at the end, left to right. The iterator holds one row's runs at a time,
/// not the whole answer.
pub fn merged_runs<F: Fn(u8) -> bool>(cells: &[u8], width: usize, is: F) -> MergedRuns<'_, F> {
    // An empty `rows` for a grid with no column: no rectangle.
    let rows = if width == 0 { [].chunks_exact(1) } else { cells.chunks_exact(width) };
    MergedRuns { rows, is, row: 0, open: Vec::new(), next: Vec::new(), done: VecDeque::new(), finished: false }
}

/// The rectangles of [`merged_runs`].
pub struct MergedRuns<'a, F> {
    rows: std::slice::ChunksExact<'a, u8>,
    is: F,
    /// The index of the next row.
    row: usize,
    /// Runs still open, each a rectangle from its row to the previous row,
    /// sorted by start and disjoint, as the runs of a row are.
    open: Vec<Run>,
    /// The open runs of the row being merged.
    next: Vec<Run>,
    /// Rectangles closed and not yet returned, in order.
    done: VecDeque<CellRect>,
    /// Whether the open runs have been closed after the last row.
    finished: bool,
}

impl<F> std::fmt::Debug for MergedRuns<'_, F> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MergedRuns").finish_non_exhaustive()
    }
}

/// An open run of cells: columns `start..end` from row `row` on.
#[derive(Clone, Copy)]
struct Run {
    start: usize,
    end: usize,
    row: usize,
}

impl Run {
    /// The rectangle of this run from its row up to, not including,
    /// `row_end`.
    fn close(self, row_end: usize) -> CellRect {
        CellRect { x: self.start, y: self.row, width: self.end - self.start, height: row_end - self.row }
    }
}

impl<F: Fn(u8) -> bool> MergedRuns<'_, F> {
    /// Merges the runs of `cells`, row `self.row`, into the open ones:
    /// an open run with the same columns continues, any other closes.
    fn merge_row(&mut self, cells: &[u8]) {
        let j = self.row;
        let mut k = 0;
        for (start, end) in row_runs(cells, &self.is) {
            // Open runs starting left of this one cannot continue: the
            // rest of this row starts further right.
            while k < self.open.len() && self.open[k].start < start {
                self.done.push_back(self.open[k].close(j));
                k += 1;
            }
            if k < self.open.len() && self.open[k].start == start {
                let r = self.open[k];
                k += 1;
                if r.end == end {
                    self.next.push(r);
                    continue;
                }
                self.done.push_back(r.close(j));
            }
            self.next.push(Run { start, end, row: j });
        }
        self.done.extend(self.open[k..].iter().map(|r| r.close(j)));
        std::mem::swap(&mut self.open, &mut self.next);
        self.next.clear();
        self.row += 1;
    }
}

impl<F: Fn(u8) -> bool> Iterator for MergedRuns<'_, F> {
    type Item = CellRect;

    fn next(&mut self) -> Option<CellRect> {
        loop {
            if let Some(r) = self.done.pop_front() {
                return Some(r);
            }
            if self.finished {
                return None;
            }
            match self.rows.next() {
                Some(cells) => self.merge_row(cells),
                None => {
                    let rows = self.row;
                    self.done.extend(self.open.drain(..).map(|r| r.close(rows)));
                    self.finished = true;
                }
            }
        }
    }
}

/// The maximal runs `start..end` of a row's cells for which `is` holds.
fn row_runs<'a>(row: &'a [u8], is: &'a impl Fn(u8) -> bool) -> impl Iterator<Item = (usize, usize)> + 'a {
    let mut i = 0;
    std::iter::from_fn(move || {
        while i < row.len() && !is(row[i]) {
            i += 1;
        }
        let start = i;
        while i < row.len() && is(row[i]) {
            i += 1;
        }
        (start < i).then_some((start, i))
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn rect(x: usize, y: usize, width: usize, height: usize) -> CellRect {
        CellRect { x, y, width, height }
    }

    #[test]
    fn escapes_markup_and_drops_forbidden_characters() {
        assert_eq!(Esc("a<&>\"'\u{1}\u{fffe}\tb").to_string(), "a&lt;&amp;&gt;&quot;&apos;\tb");
    }

    #[test]
    fn pixels_are_clamped() {
        let frame = Frame::fit([(0.0, 0.0), (10.0, 5.0)], 100.0, 20.0, 30.0);
        assert_eq!((frame.scale, frame.width, frame.height), (10.0, 100.0, 50.0));
        assert_eq!(frame.px((0.0, 5.0)), Some((20.0, 30.0)));
        assert_eq!(frame.px((1e300, -1e300)), Some((MAX_PX, MAX_PX)));
        assert_eq!(frame.px((f64::NAN, 0.0)), None);
        assert_eq!(clamp_px(-1e9), -MAX_PX);
    }

    #[test]
    fn runs_of_an_l_shaped_wall() {
        // 4 × 3, row 0 first: a wall down column 1 that turns right along
        // row 2, an unknown cell left of it on row 1.
        #[rustfmt::skip]
        let cells = [
            0,    100, 0,   0,
            0xFF, 100, 0,   0,
            0,    100, 100, 100,
        ];
        let runs = |is: fn(u8) -> bool| merged_runs(&cells, 4, is).collect::<Vec<_>>();
        // Occupied: column 1 on rows 0..2 closes when row 2's run is wider;
        // row 2's run lasts to the end.
        assert_eq!(runs(|b| (65..=100).contains(&b)), [rect(1, 0, 1, 2), rect(1, 2, 3, 1)]);
        // Free: column 0 closes on row 1 (its run there starts further
        // right), columns 2..4 on row 2 (no run there starts at 2), and
        // column 0 of row 2 lasts to the end.
        assert_eq!(runs(|b| b < 65), [rect(0, 0, 1, 1), rect(2, 0, 2, 2), rect(0, 2, 1, 1)]);
        assert_eq!(runs(|b| b > 100), [rect(0, 1, 1, 1)]);
    }

    #[test]
    fn runs_of_no_cells() {
        assert_eq!(merged_runs(&[0, 0], 0, |_| true).count(), 0);
        assert_eq!(merged_runs(&[], 3, |_| true).count(), 0);
        // The partial last row is ignored.
        assert_eq!(merged_runs(&[1, 1, 1, 1, 1], 2, |b| b == 1).collect::<Vec<_>>(), [rect(0, 0, 2, 2)]);
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 256, failure_persistence: None, ..ProptestConfig::default() })]

        /// The rectangles cover exactly the cells of the class, each once,
        /// and no two of them could be one: a rectangle's row above holds
        /// no run of the same columns that ends there.
        #[test]
        fn runs_tile_the_cells_of_the_class(width in 1usize..9, bytes in proptest::collection::vec(0u8..3, 0..72)) {
            let rows = bytes.len() / width;
            let mut covered = vec![0u32; rows * width];
            let rects: Vec<CellRect> = merged_runs(&bytes, width, |b| b == 1).collect();
            for r in &rects {
                prop_assert!(r.width > 0 && r.height > 0 && r.x + r.width <= width && r.y + r.height <= rows);
                for j in r.y..r.y + r.height {
                    for i in r.x..r.x + r.width {
                        covered[j * width + i] += 1;
                    }
                }
                // Maximal runs: the cells left and right of each row are
                // not of the class.
                for j in r.y..r.y + r.height {
                    prop_assert!(r.x == 0 || bytes[j * width + r.x - 1] != 1);
                    prop_assert!(r.x + r.width == width || bytes[j * width + r.x + r.width] != 1);
                }
                prop_assert!(!rects.iter().any(|o| o.x == r.x && o.width == r.width && o.y + o.height == r.y));
            }
            for (k, &n) in covered.iter().enumerate() {
                prop_assert_eq!(n, u32::from(bytes[k] == 1), "cell {}", k);
            }
        }
    }
}
