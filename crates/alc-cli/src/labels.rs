//! Greedy placement of the picture's text labels, so that no two overlap.
//!
//! Each label is tried at a few positions around its anchor (upper right
//! first, then right, lower right, upper left, left, lower left, above,
//! below; next to the mark, then one label height further out, clear of
//! a larger mark on the same spot such as the target ring); the first
//! position whose box stays inside the map area and
//! overlaps neither a label placed before nor an obstacle (a mark that
//! must stay readable: a lighthouse star, the robot, the target ring) is
//! taken. A label with no free position is left off; the caller keeps its
//! text in a tooltip. Boxes are kept in a uniform grid of buckets, so
//! placing `n` labels costs about `n` box tests each, not `n²`.

use std::collections::HashMap;

/// Font size of a label, pixels (the stylesheet's `.label`).
pub const LABEL_FONT_PX: f64 = 11.0;
/// Estimated advance of one character of a label (bold DejaVu Sans digits
/// and capitals are about 0.7 em), pixels.
pub const LABEL_CHAR_PX: f64 = 0.7 * LABEL_FONT_PX;
/// Height of a label's box, pixels: ascent and descent.
pub const LABEL_HEIGHT_PX: f64 = 13.0;
/// Distance from the box's top to the text's baseline, pixels.
pub const LABEL_BASELINE_PX: f64 = 10.0;
/// Side of a bucket of the box index, pixels.
const BUCKET_PX: f64 = 32.0;

/// An axis-aligned box, pixels: `x0 ≤ x1`, `y0 ≤ y1`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LabelBox {
    /// Left.
    pub x0: f64,
    /// Top.
    pub y0: f64,
    /// Right.
    pub x1: f64,
    /// Bottom.
    pub y1: f64,
}

impl LabelBox {
    /// The box of half-size `r` around `(x, y)`.
    #[must_use]
    pub fn around((x, y): (f64, f64), r: f64) -> Self {
        Self { x0: x - r, y0: y - r, x1: x + r, y1: y + r }
    }

    /// Whether the two boxes share interior points.
    #[must_use]
    pub fn overlaps(&self, other: &Self) -> bool {
        self.x0 < other.x1 && other.x0 < self.x1 && self.y0 < other.y1 && other.y0 < self.y1
    }

    fn inside(&self, area: &Self) -> bool {
        self.x0 >= area.x0 && self.x1 <= area.x1 && self.y0 >= area.y0 && self.y1 <= area.y1
    }
}

/// The box a label's text takes when written with its start at `x` and its
/// baseline at `baseline` (the estimate the placement uses).
#[must_use]
pub fn label_box(text: &str, x: f64, baseline: f64) -> LabelBox {
    let width = text.chars().count() as f64 * LABEL_CHAR_PX + 2.0;
    let y0 = baseline - LABEL_BASELINE_PX;
    LabelBox { x0: x - 1.0, y0, x1: x - 1.0 + width, y1: y0 + LABEL_HEIGHT_PX }
}

/// A placed label: its text starts at `x` with its baseline at `baseline`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Placed {
    /// Start of the text, pixels.
    pub x: f64,
    /// Baseline, pixels.
    pub baseline: f64,
}

/// The labels placed so far and the obstacles, indexed by bucket.
pub struct Placer {
    area: LabelBox,
    boxes: Vec<LabelBox>,
    buckets: HashMap<(i64, i64), Vec<usize>>,
}

impl std::fmt::Debug for Placer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Placer").finish_non_exhaustive()
    }
}

impl Placer {
    /// An empty placer whose labels must stay inside `area`.
    #[must_use]
    pub fn new(area: LabelBox) -> Self {
        Self { area, boxes: Vec::new(), buckets: HashMap::new() }
    }

    fn bucket_range(b: &LabelBox) -> impl Iterator<Item = (i64, i64)> {
        let cell = |v: f64| (v / BUCKET_PX).floor().clamp(-1e6, 1e6) as i64;
        let (i0, i1, j0, j1) = (cell(b.x0), cell(b.x1), cell(b.y0), cell(b.y1));
        (i0..=i1).flat_map(move |i| (j0..=j1).map(move |j| (i, j)))
    }

    /// Marks `b` as taken (an obstacle, or a placed label).
    pub fn block(&mut self, b: LabelBox) {
        if !(b.x0.is_finite() && b.y0.is_finite() && b.x1.is_finite() && b.y1.is_finite()) {
            return;
        }
        // A box beyond the area cannot collide with a label inside it; an
        // obstacle far away would otherwise cost many buckets.
        if !b.overlaps(&self.area) {
            return;
        }
        let k = self.boxes.len();
        self.boxes.push(b);
        for key in Self::bucket_range(&b) {
            self.buckets.entry(key).or_default().push(k);
        }
    }

    fn is_free(&self, b: &LabelBox) -> bool {
        b.inside(&self.area)
            && Self::bucket_range(b).all(|key| {
                self.buckets.get(&key).is_none_or(|ks| ks.iter().all(|&k| !self.boxes[k].overlaps(b)))
            })
    }

    /// Places `text` next to the mark at `anchor` whose half-size is `gap`:
    /// the first free position of the sixteen, which is then taken; `None`
    /// when none is free.
    pub fn place(&mut self, text: &str, anchor: (f64, f64), gap: f64) -> Option<Placed> {
        if !(anchor.0.is_finite() && anchor.1.is_finite()) {
            return None;
        }
        let probe = label_box(text, 0.0, 0.0);
        let (w, h) = (probe.x1 - probe.x0, probe.y1 - probe.y0);
        let (x, y) = anchor;
        // Top-left corners of the box, in order of preference: next to the
        // mark, then one label height further out.
        for gap in [gap, gap + LABEL_HEIGHT_PX] {
            let corners = [
                (x + gap, y - gap - h),
                (x + gap + 2.0, y - h / 2.0),
                (x + gap, y + gap),
                (x - gap - w, y - gap - h),
                (x - gap - 2.0 - w, y - h / 2.0),
                (x - gap - w, y + gap),
                (x - w / 2.0, y - gap - 2.0 - h),
                (x - w / 2.0, y + gap + 2.0),
            ];
            for (x0, y0) in corners {
                let placed = Placed { x: x0 + 1.0, baseline: y0 + LABEL_BASELINE_PX };
                let b = label_box(text, placed.x, placed.baseline);
                if self.is_free(&b) {
                    self.block(b);
                    return Some(placed);
                }
            }
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const AREA: LabelBox = LabelBox { x0: 0.0, y0: 0.0, x1: 400.0, y1: 300.0 };

    #[test]
    fn a_lone_label_goes_upper_right() {
        let mut p = Placer::new(AREA);
        let placed = p.place("L1", (100.0, 100.0), 10.0).unwrap();
        let b = label_box("L1", placed.x, placed.baseline);
        assert!(b.x0 >= 110.0 - 1e-9 && b.y1 <= 90.0 + 1e-9, "{b:?}");
    }

    #[test]
    fn labels_of_a_cluster_never_overlap_and_the_rest_are_left_off() {
        let mut p = Placer::new(AREA);
        let mut boxes = Vec::new();
        let mut left_off = 0;
        // 50 anchors within 20 px of each other.
        for k in 0..50 {
            let anchor = (200.0 + f64::from(k % 5) * 4.0, 150.0 + f64::from(k / 5) * 2.0);
            let text = format!("L{k}");
            match p.place(&text, anchor, 9.0) {
                Some(at) => boxes.push(label_box(&text, at.x, at.baseline)),
                None => left_off += 1,
            }
        }
        assert!(boxes.len() >= 4, "only {} placed", boxes.len());
        assert!(left_off > 0);
        for (i, a) in boxes.iter().enumerate() {
            assert!(a.inside(&AREA));
            for b in &boxes[i + 1..] {
                assert!(!a.overlaps(b), "{a:?} overlaps {b:?}");
            }
        }
    }

    #[test]
    fn obstacles_and_the_area_edge_push_labels_around() {
        let mut p = Placer::new(AREA);
        // At the right edge: the label goes left.
        let placed = p.place("L123", (395.0, 150.0), 5.0).unwrap();
        assert!(placed.x < 395.0);
        // An obstacle upper right of the anchor: the next position is used.
        p.block(LabelBox { x0: 100.0, y0: 50.0, x1: 160.0, y1: 95.0 });
        let placed = p.place("L2", (100.0, 100.0), 5.0).unwrap();
        let b = label_box("L2", placed.x, placed.baseline);
        assert!(!b.overlaps(&LabelBox { x0: 100.0, y0: 50.0, x1: 160.0, y1: 95.0 }));
        assert_eq!(p.place("x", (f64::NAN, 1.0), 5.0), None);
        // A mark under a larger one (a star under the target ring): the
        // label goes one ring further out.
        let ring = LabelBox::around((300.0, 200.0), 14.0);
        p.block(ring);
        let placed = p.place("L4", (300.0, 200.0), 10.0).expect("room further out");
        assert!(!label_box("L4", placed.x, placed.baseline).overlaps(&ring));
    }
}
