//! What changed between two states of a robot's map and graph, as the
//! [`MapUpdate`](proto::MapUpdate) and [`GraphUpdate`](proto::GraphUpdate)
//! of the proto: pure functions, no I/O. [`Session`](crate::Session) uses
//! them; a client that keeps its own state can call them directly.
//!
//! An update reconstructs the new state exactly, bit for bit: the server
//! plans on the same map and graph, and computes the same digest, as if
//! the new state had been sent in full. Whenever that cannot be promised
//! the functions answer `None` and the caller sends the full state.

use crate::proto;

/// Rows of a band of the map diff: changed cells are gathered band by
/// band, and a patch never spans two bands. A choice of the client's
/// diff, independent of how the server hashes maps.
pub const DIFF_BAND_ROWS: usize = 16;

/// Two neighbouring rectangles of changed cells in a band become one patch
/// when that adds fewer than this many unchanged cells: about the encoded
/// size of a patch's header, so one patch is no larger than two.
pub const MERGE_CELLS: usize = 32;

/// How far from a whole number of cells, in cells, the offset between the
/// base's and the new map's origins may be. Tighter than the server's
/// 1e-6, so that an offset this side accepts the server accepts as well,
/// whatever the rounding of its own arithmetic.
const OFFSET_TOLERANCE: f64 = 1e-7;

/// Cells of a chunk compared as one slice before looking at its cells one
/// by one; also the length of [`UNKNOWN`].
const CHUNK: usize = 64;

/// A chunk of unknown cells (-1), what a grown map starts with.
const UNKNOWN: [u8; CHUNK] = [0xFF; CHUNK];

/// Marks a column with no changed row in the current band.
const NO_ROW: u8 = u8::MAX;

/// The map `new` as an update of `base`, whose digest (the `map_digest` of
/// the response that planned on it) is `base_digest`: grown if its extent
/// differs, then patched where its cells differ.
///
/// `None` when `new` is no such update of `base`, and the caller then sends
/// it in full: the resolutions or the origins' headings differ (compared
/// bit for bit), the new map does not contain the base at a whole-cell
/// offset (it shrank, or moved by a fraction of a cell), either map has no
/// cells or a `data` length other than `width * height`, or the geometry
/// is not finite. An unset origin is (0, 0, 0), as the proto says.
///
/// The update has a `resize` when the width, the height or the origin
/// differ (the origin bit for bit: the reconstructed map takes the new
/// origin as given). Its patches cover every cell that differs from the
/// (resized) base and no other band: rows are taken [`DIFF_BAND_ROWS`] at a
/// time, the changed columns of a band are grouped in runs, neighbouring
/// runs are merged while that adds fewer than [`MERGE_CELLS`] unchanged
/// cells, and each run becomes one rectangle spanning the rows of the band
/// where its columns changed. Identical maps give an update with no resize
/// and no patches, which the server reads as "the base map itself".
///
/// Runs in O(cells of `new`): rows are compared as slices, and cells one by
/// one only within chunks of 64 that differ.
pub fn map_update(base: &proto::OccupancyGrid, base_digest: &str, new: &proto::OccupancyGrid) -> Option<proto::MapUpdate> {
    if base.resolution.to_bits() != new.resolution.to_bits() || !(base.resolution.is_finite() && base.resolution > 0.0) {
        return None;
    }
    let (bo, no) = (base.origin.unwrap_or_default(), new.origin.unwrap_or_default());
    if bo.yaw.to_bits() != no.yaw.to_bits() || ![bo.x, bo.y, bo.yaw, no.x, no.y].iter().all(|v| v.is_finite()) {
        return None;
    }
    let (bw, bh) = (base.width as usize, base.height as usize);
    let (nw, nh) = (new.width as usize, new.height as usize);
    if bw == 0 || bh == 0 || nw == 0 || nh == 0 || base.data.len() != bw.checked_mul(bh)? || new.data.len() != nw.checked_mul(nh)? {
        return None;
    }
    let same_geometry = bw == nw && bh == nh && bo.x.to_bits() == no.x.to_bits() && bo.y.to_bits() == no.y.to_bits();
    let (dx, dy, resize) = if same_geometry {
        (0, 0, None)
    } else {
        let (dx, dy) = cell_offset(&bo, &no, base.resolution)?;
        if dx.checked_add(bw)? > nw || dy.checked_add(bh)? > nh {
            return None;
        }
        (dx, dy, Some(proto::MapResize { origin: Some(no), width: new.width, height: new.height }))
    };
    let layout = Layout { base: &base.data, bw, bh, dx, dy, new: &new.data, nw, nh };
    Some(proto::MapUpdate { base_digest: base_digest.to_owned(), resize, patches: layout.patches() })
}

/// The base's origin in the new grid's frame, in whole cells: `None` unless
/// both coordinates are non-negative and within [`OFFSET_TOLERANCE`] of a
/// whole number.
fn cell_offset(base: &proto::Pose2D, new: &proto::Pose2D, resolution: f64) -> Option<(usize, usize)> {
    let (sin, cos) = new.yaw.sin_cos();
    let (ex, ey) = (base.x - new.x, base.y - new.y);
    let cells = |v: f64| -> Option<usize> {
        let whole = v.round();
        ((v - whole).abs() <= OFFSET_TOLERANCE && whole >= 0.0 && whole <= u32::MAX as f64).then_some(whole as usize)
    };
    Some((cells((cos * ex + sin * ey) / resolution)?, cells((cos * ey - sin * ex) / resolution)?))
}

/// The two maps and where the base lies in the new one.
struct Layout<'a> {
    base: &'a [u8],
    bw: usize,
    bh: usize,
    /// Column of the new map where the base's column 0 lies.
    dx: usize,
    /// Row of the new map where the base's row 0 lies.
    dy: usize,
    new: &'a [u8],
    nw: usize,
    nh: usize,
}

/// The changed cells of one band, by column: the first and last row (from
/// the band's first row) where the column changed, `NO_ROW` when it did
/// not; and the range of columns that changed.
struct Band {
    first: Vec<u8>,
    last: Vec<u8>,
    from: usize,
    to: usize,
}

impl Band {
    fn new(width: usize) -> Self {
        Self { first: vec![NO_ROW; width], last: vec![NO_ROW; width], from: width, to: 0 }
    }

    /// Marks the cells of `new` (a row segment starting at column `x`, row
    /// `row` of the band) that differ from `old` (`None`: unknown cells).
    fn mark(&mut self, new: &[u8], old: Option<&[u8]>, x: usize, row: u8) {
        let unchanged = match old {
            Some(old) => new == old,
            None => new.chunks(CHUNK).all(|c| c == &UNKNOWN[..c.len()]),
        };
        if unchanged {
            return;
        }
        for (k, chunk) in new.chunks(CHUNK).enumerate() {
            let start = k * CHUNK;
            let reference = match old {
                Some(old) => &old[start..start + chunk.len()],
                None => &UNKNOWN[..chunk.len()],
            };
            if chunk == reference {
                continue;
            }
            for (i, (a, b)) in chunk.iter().zip(reference).enumerate() {
                if a != b {
                    let column = x + start + i;
                    if self.first[column] == NO_ROW {
                        self.first[column] = row;
                    }
                    self.last[column] = row;
                    self.from = self.from.min(column);
                    self.to = self.to.max(column + 1);
                }
            }
        }
    }

    /// The rectangles of the band's changed cells, as (first column, end
    /// column, first row, last row) with rows from the band's first row,
    /// merged as [`map_update`] says; clears the band for the next one.
    fn rectangles(&mut self, out: &mut Vec<(usize, usize, u8, u8)>) {
        let mut current: Option<(usize, usize, u8, u8)> = None;
        let mut column = self.from;
        while column < self.to {
            if self.first[column] == NO_ROW {
                column += 1;
                continue;
            }
            // A run of changed columns and the rows they changed in.
            let start = column;
            let (mut top, mut bottom) = (u8::MAX, 0);
            while column < self.to && self.first[column] != NO_ROW {
                top = top.min(self.first[column]);
                bottom = bottom.max(self.last[column]);
                self.first[column] = NO_ROW;
                self.last[column] = NO_ROW;
                column += 1;
            }
            let run = (start, column, top, bottom);
            current = Some(match current {
                None => run,
                Some(c) => {
                    let merged = (c.0, run.1, c.2.min(run.2), c.3.max(run.3));
                    if area(merged) < area(c) + area(run) + MERGE_CELLS {
                        merged
                    } else {
                        out.push(c);
                        run
                    }
                }
            });
        }
        out.extend(current);
        self.from = self.first.len();
        self.to = 0;
    }
}

fn area((x0, x1, y0, y1): (usize, usize, u8, u8)) -> usize {
    (x1 - x0) * (usize::from(y1 - y0) + 1)
}

impl Layout<'_> {
    /// The patches that turn the resized base into the new map.
    fn patches(&self) -> Vec<proto::MapPatch> {
        let mut band = Band::new(self.nw);
        let mut rectangles = Vec::new();
        let mut patches = Vec::new();
        for band_start in (0..self.nh).step_by(DIFF_BAND_ROWS) {
            let band_end = (band_start + DIFF_BAND_ROWS).min(self.nh);
            for y in band_start..band_end {
                let row = (y - band_start) as u8;
                let new_row = &self.new[y * self.nw..(y + 1) * self.nw];
                if (self.dy..self.dy + self.bh).contains(&y) {
                    let base_row = &self.base[(y - self.dy) * self.bw..(y - self.dy + 1) * self.bw];
                    let (left, rest) = new_row.split_at(self.dx);
                    let (middle, right) = rest.split_at(self.bw);
                    band.mark(left, None, 0, row);
                    band.mark(middle, Some(base_row), self.dx, row);
                    band.mark(right, None, self.dx + self.bw, row);
                } else {
                    band.mark(new_row, None, 0, row);
                }
            }
            band.rectangles(&mut rectangles);
            for (x0, x1, top, bottom) in rectangles.drain(..) {
                let (y0, y1) = (band_start + usize::from(top), band_start + usize::from(bottom) + 1);
                let mut data = Vec::with_capacity((x1 - x0) * (y1 - y0));
                for y in y0..y1 {
                    data.extend_from_slice(&self.new[y * self.nw + x0..y * self.nw + x1]);
                }
                patches.push(proto::MapPatch { x: x0 as u32, y: y0 as u32, width: (x1 - x0) as u32, height: (y1 - y0) as u32, data });
            }
        }
        patches
    }
}

/// The graph `new_graph` with lighthouses `new_lighthouses` as an update of
/// `base_graph` with `base_lighthouses`, whose digest (the `graph_digest`
/// of the response that planned on it) is `base_digest`.
///
/// `None` unless the new keyframes start with the base's, id for id in the
/// same order, the base's edges are a prefix of the new edges and the
/// base's lighthouses a prefix of the new ones (edges and lighthouses
/// compared exactly, numbers bit for bit), and the new graph names the
/// robot's keyframe; the caller then sends the full graph.
///
/// The update appends the keyframes, edges and lighthouses after those
/// prefixes and names every base keyframe whose pose (its kind or any
/// number of it, bit for bit: -0.0 is not 0.0) or view score changed, so
/// the state it reconstructs is the new one exactly: a keyframe that only
/// moved, keeping its kind and view score, goes in `moved_planar` or
/// `moved_spatial` as the XORs of its numbers' bits with the base's (a
/// quaternion's as given, not normalized); any other change goes whole in
/// `updated_keyframes` (so does a 3D pose without a position or an
/// orientation, which the server then refuses by name). The robot's
/// keyframe comes from `new_graph`; it is not part of the digest.
pub fn graph_update(
    base_graph: &proto::PoseGraph,
    base_lighthouses: &[proto::Lighthouse],
    base_digest: &str,
    new_graph: &proto::PoseGraph,
    new_lighthouses: &[proto::Lighthouse],
) -> Option<proto::GraphUpdate> {
    let robot_keyframe_id = new_graph.robot_keyframe_id?;
    let (base_keyframes, new_keyframes) = (&base_graph.keyframes, &new_graph.keyframes);
    let (base_edges, new_edges) = (&base_graph.edges, &new_graph.edges);
    if new_keyframes.len() < base_keyframes.len() || new_edges.len() < base_edges.len() || new_lighthouses.len() < base_lighthouses.len() {
        return None;
    }
    let mut updated_keyframes = Vec::new();
    let mut moves = proto::PlanarMoves::default();
    let mut spatial_moves = proto::SpatialMoves::default();
    for (old, new) in base_keyframes.iter().zip(new_keyframes) {
        if old.id != new.id {
            return None;
        }
        if !same_keyframe(old, new) {
            use proto::keyframe::Pose;
            match (&old.pose, &new.pose) {
                // A planar keyframe that only moved: as XORs of the bits.
                (Some(Pose::Planar(a)), Some(Pose::Planar(b))) if same_f64(old.view_score, new.view_score) => {
                    moves.ids.push(new.id);
                    moves.x_xor.push(a.x.to_bits() ^ b.x.to_bits());
                    moves.y_xor.push(a.y.to_bits() ^ b.y.to_bits());
                    moves.yaw_xor.push(a.yaw.to_bits() ^ b.yaw.to_bits());
                }
                // A spatial one likewise, its quaternion's bits as sent.
                (Some(Pose::Spatial(a)), Some(Pose::Spatial(b))) if same_f64(old.view_score, new.view_score) => {
                    let (Some(pa), Some(qa), Some(pb), Some(qb)) = (a.position, a.orientation, b.position, b.orientation) else {
                        updated_keyframes.push(*new);
                        continue;
                    };
                    let m = &mut spatial_moves;
                    m.ids.push(new.id);
                    m.x_xor.push(pa.x.to_bits() ^ pb.x.to_bits());
                    m.y_xor.push(pa.y.to_bits() ^ pb.y.to_bits());
                    m.z_xor.push(pa.z.to_bits() ^ pb.z.to_bits());
                    m.qx_xor.push(qa.x.to_bits() ^ qb.x.to_bits());
                    m.qy_xor.push(qa.y.to_bits() ^ qb.y.to_bits());
                    m.qz_xor.push(qa.z.to_bits() ^ qb.z.to_bits());
                    m.qw_xor.push(qa.w.to_bits() ^ qb.w.to_bits());
                }
                _ => updated_keyframes.push(*new),
            }
        }
    }
    if !base_edges.iter().zip(new_edges).all(|(a, b)| same_edge(a, b)) || base_lighthouses != &new_lighthouses[..base_lighthouses.len()] {
        return None;
    }
    Some(proto::GraphUpdate {
        base_digest: base_digest.to_owned(),
        added_keyframes: new_keyframes[base_keyframes.len()..].to_vec(),
        added_edges: new_edges[base_edges.len()..].to_vec(),
        updated_keyframes,
        added_lighthouses: new_lighthouses[base_lighthouses.len()..].to_vec(),
        robot_keyframe_id: Some(robot_keyframe_id),
        moved_planar: (!moves.ids.is_empty()).then_some(moves),
        moved_spatial: (!spatial_moves.ids.is_empty()).then_some(spatial_moves),
    })
}

fn same_f64(a: f64, b: f64) -> bool {
    a.to_bits() == b.to_bits()
}

fn same_pose2(a: &proto::Pose2D, b: &proto::Pose2D) -> bool {
    same_f64(a.x, b.x) && same_f64(a.y, b.y) && same_f64(a.yaw, b.yaw)
}

fn same_pose3(a: &proto::Pose3D, b: &proto::Pose3D) -> bool {
    let position = match (&a.position, &b.position) {
        (None, None) => true,
        (Some(p), Some(q)) => same_f64(p.x, q.x) && same_f64(p.y, q.y) && same_f64(p.z, q.z),
        _ => false,
    };
    let orientation = match (&a.orientation, &b.orientation) {
        (None, None) => true,
        (Some(p), Some(q)) => same_f64(p.x, q.x) && same_f64(p.y, q.y) && same_f64(p.z, q.z) && same_f64(p.w, q.w),
        _ => false,
    };
    position && orientation
}

/// Same pose (kind and numbers, bit for bit) and view score; ids are
/// compared by the caller.
fn same_keyframe(a: &proto::Keyframe, b: &proto::Keyframe) -> bool {
    use proto::keyframe::Pose;
    let pose = match (&a.pose, &b.pose) {
        (None, None) => true,
        (Some(Pose::Planar(p)), Some(Pose::Planar(q))) => same_pose2(p, q),
        (Some(Pose::Spatial(p)), Some(Pose::Spatial(q))) => same_pose3(p, q),
        _ => false,
    };
    pose && same_f64(a.view_score, b.view_score)
}

fn same_edge(a: &proto::Edge, b: &proto::Edge) -> bool {
    use proto::edge::Measurement;
    let measurement = match (&a.measurement, &b.measurement) {
        (None, None) => true,
        (Some(Measurement::PlanarMeasurement(p)), Some(Measurement::PlanarMeasurement(q))) => same_pose2(p, q),
        (Some(Measurement::SpatialMeasurement(p)), Some(Measurement::SpatialMeasurement(q))) => same_pose3(p, q),
        _ => false,
    };
    a.from_id == b.from_id
        && a.to_id == b.to_id
        && a.kind == b.kind
        && measurement
        && a.information.len() == b.information.len()
        && a.information.iter().zip(&b.information).all(|(x, y)| same_f64(*x, *y))
}

/// The reference semantics of the updates, as the server applies them.
#[cfg(test)]
use alc_test_support::apply as reference;

#[cfg(test)]
mod tests {
    use super::reference::{apply_graph_update, apply_map_update};
    use super::*;
    use prost::Message;
    use proptest::prelude::*;
    use proto::{Edge, Keyframe, Lighthouse, OccupancyGrid, PoseGraph, Pose2D};

    fn grid(width: u32, height: u32, origin: Pose2D, fill: impl Fn(usize, usize) -> u8) -> OccupancyGrid {
        let data = (0..height as usize).flat_map(|y| (0..width as usize).map(move |x| (x, y))).map(|(x, y)| fill(x, y)).collect();
        OccupancyGrid { resolution: 0.05, origin: Some(origin), width, height, data }
    }

    fn at(x: f64, y: f64, yaw: f64) -> Pose2D {
        Pose2D { x, y, yaw }
    }

    fn cell(x: usize, y: usize) -> u8 {
        [0xFF, 0, 100, 0, 0, 42][(x * 7 + y * 13) % 6]
    }

    /// `base` grown by `left`, `bottom`, `right`, `top` cells, the new
    /// cells filled with `fill`: the origin moves by whole cells along the
    /// grid's own axes.
    fn grown(base: &OccupancyGrid, [left, bottom, right, top]: [u32; 4], fill: impl Fn(usize, usize) -> u8) -> OccupancyGrid {
        let o = base.origin.unwrap();
        let (sin, cos) = o.yaw.sin_cos();
        let (ex, ey) = (f64::from(left) * base.resolution, f64::from(bottom) * base.resolution);
        let origin = at(o.x - (cos * ex - sin * ey), o.y - (sin * ex + cos * ey), o.yaw);
        let (w, h) = (base.width + left + right, base.height + bottom + top);
        let mut new = grid(w, h, origin, fill);
        new.resolution = base.resolution;
        for y in 0..base.height as usize {
            let row = &base.data[y * base.width as usize..][..base.width as usize];
            new.data[(y + bottom as usize) * w as usize + left as usize..][..base.width as usize].copy_from_slice(row);
        }
        new
    }

    fn reconstructs(base: &OccupancyGrid, new: &OccupancyGrid) -> proto::MapUpdate {
        let update = map_update(base, "blake3:base", new).expect("an update");
        assert_eq!(update.base_digest, "blake3:base");
        for p in &update.patches {
            assert!(p.width > 0 && p.height > 0 && p.x + p.width <= new.width && p.y + p.height <= new.height, "{p:?}");
            assert_eq!(p.data.len(), (p.width * p.height) as usize);
        }
        let applied = apply_map_update(base, &update).expect("the update applies");
        assert_eq!(applied.encode_to_vec(), new.encode_to_vec(), "the update reconstructs the new map byte for byte");
        update
    }

    #[test]
    fn an_unchanged_map_gives_no_resize_and_no_patches() {
        let base = grid(300, 200, at(-3.0, 2.5, 0.3), cell);
        let update = reconstructs(&base, &base.clone());
        assert_eq!(update.resize, None);
        assert!(update.patches.is_empty());
    }

    #[test]
    fn a_one_cell_change_gives_one_one_cell_patch() {
        let base = grid(2000, 1500, at(-50.0, -37.5, 0.0), cell);
        let mut new = base.clone();
        new.data[700 * 2000 + 1234] = 77;
        let update = reconstructs(&base, &new);
        assert_eq!(update.resize, None);
        assert_eq!(update.patches, [proto::MapPatch { x: 1234, y: 700, width: 1, height: 1, data: vec![77] }]);
    }

    #[test]
    fn close_changes_share_a_patch_and_far_ones_do_not() {
        let base = grid(500, 100, at(0.0, 0.0, 0.0), |_, _| 0);
        let mut new = base.clone();
        for x in [10, 20, 40, 300] {
            new.data[50 * 500 + x] = 100;
        }
        let update = reconstructs(&base, &new);
        let spans: Vec<(u32, u32, u32, u32)> = update.patches.iter().map(|p| (p.x, p.y, p.width, p.height)).collect();
        assert_eq!(spans, [(10, 50, 31, 1), (300, 50, 1, 1)]);
    }

    #[test]
    fn a_changed_block_is_cut_into_bands() {
        let base = grid(100, 100, at(0.0, 0.0, 0.0), |_, _| 0xFF);
        let new = grid(100, 100, at(0.0, 0.0, 0.0), |x, y| if (20..60).contains(&x) && (10..45).contains(&y) { 0 } else { 0xFF });
        let update = reconstructs(&base, &new);
        let spans: Vec<(u32, u32, u32, u32)> = update.patches.iter().map(|p| (p.x, p.y, p.width, p.height)).collect();
        assert_eq!(spans, [(20, 10, 40, 6), (20, 16, 40, 16), (20, 32, 40, 13)]);
    }

    #[test]
    fn a_grown_map_gives_a_resize_and_patches_only_where_it_was_seen() {
        let base = grid(120, 80, at(4.0, -1.0, 0.7), cell);
        let new = grown(&base, [30, 5, 0, 12], |_, _| 0xFF);
        let update = reconstructs(&base, &new);
        assert_eq!(update.resize, Some(proto::MapResize { origin: new.origin, width: 150, height: 97 }));
        assert!(update.patches.is_empty(), "the new cells are unknown, as a resize leaves them");

        let mut explored = new.clone();
        explored.data[2 * 150 + 3] = 0;
        let update = reconstructs(&base, &explored);
        assert!(update.resize.is_some());
        assert_eq!(update.patches.len(), 1);
    }

    #[test]
    fn maps_that_are_no_update_of_the_base_give_none() {
        let base = grid(40, 30, at(1.0, 2.0, 0.5), cell);
        let none = |new: &OccupancyGrid, why: &str| assert_eq!(map_update(&base, "d", new), None, "{why}");

        let mut m = base.clone();
        m.resolution = 0.1;
        none(&m, "another resolution");
        let mut m = base.clone();
        m.resolution = f64::from_bits(0.05f64.to_bits() + 1);
        none(&m, "a resolution one ulp off");
        let mut m = base.clone();
        m.origin = Some(at(1.0, 2.0, 0.5000001));
        none(&m, "another heading");
        let zero_yaw = grid(40, 30, at(1.0, 2.0, 0.0), cell);
        let mut m = zero_yaw.clone();
        m.origin = Some(at(1.0, 2.0, -0.0));
        assert_eq!(map_update(&zero_yaw, "d", &m), None, "-0.0 is another heading");

        let mut m = grown(&base, [3, 0, 0, 0], cell);
        let o = m.origin.unwrap();
        m.origin = Some(at(o.x + 0.01, o.y, o.yaw));
        none(&m, "moved by a fifth of a cell");
        let m = grid(39, 30, base.origin.unwrap(), cell);
        none(&m, "shrunk");
        let m = grid(40, 40, grown(&base, [1, 0, 0, 0], cell).origin.unwrap(), cell);
        none(&m, "grown to the left and at the top, cut at the right");
        let m = grid(50, 30, grown(&base, [0, 1, 0, 0], cell).origin.unwrap(), cell);
        none(&m, "grown below and to the right, cut at the top");
        let mut m = base.clone();
        m.data.pop();
        none(&m, "short data");
        let mut m = base.clone();
        m.width = 0;
        m.height = 0;
        m.data.clear();
        none(&m, "no cells");
        let mut bad = base.clone();
        bad.data.push(0);
        assert_eq!(map_update(&bad, "d", &base), None, "a malformed base");
        let mut m = base.clone();
        m.origin = Some(at(f64::NAN, 2.0, 0.5));
        none(&m, "a NaN origin");
    }

    #[test]
    fn an_unset_origin_is_the_zero_pose() {
        let mut base = grid(10, 10, at(0.0, 0.0, 0.0), cell);
        let new = base.clone();
        base.origin = None;
        let update = map_update(&base, "d", &new).expect("an update");
        assert_eq!(update.resize, None);
        assert!(update.patches.is_empty());
    }

    fn map_case() -> impl Strategy<Value = (OccupancyGrid, OccupancyGrid)> {
        let yaw = prop_oneof![Just(0.0), Just(0.3), Just(-2.0), Just(std::f64::consts::FRAC_PI_2), Just(3.0)];
        let cells = prop_oneof![Just(0xFFu8), Just(0), Just(100), 0u8..=100];
        (1u32..130, 1u32..60, yaw, -50.0f64..50.0, -50.0f64..50.0, prop_oneof![Just(0.05), Just(0.1), Just(0.025)])
            .prop_flat_map(move |(w, h, yaw, x, y, resolution)| {
                let grow = prop_oneof![2 => Just([0u32; 4]), 3 => proptest::array::uniform4(0u32..40)];
                let base = proptest::collection::vec(cells.clone(), (w * h) as usize);
                let edits = proptest::collection::vec((any::<prop::sample::Index>(), any::<prop::sample::Index>(), 1usize..40, 1usize..30, cells.clone()), 0..6);
                let dots = proptest::collection::vec((any::<prop::sample::Index>(), cells.clone()), 0..40);
                (Just((w, h, at(x, y, yaw), resolution)), base, grow, edits, dots)
            })
            .prop_map(|((w, h, origin, resolution), data, grow, edits, dots)| {
                let base = OccupancyGrid { resolution, origin: Some(origin), width: w, height: h, data };
                let mut new = grown(&base, grow, |_, _| 0xFF);
                let (nw, nh) = (new.width as usize, new.height as usize);
                for (x, y, ew, eh, v) in edits {
                    let (x, y) = (x.index(nw), y.index(nh));
                    for yy in y..(y + eh).min(nh) {
                        for xx in x..(x + ew).min(nw) {
                            new.data[yy * nw + xx] = v;
                        }
                    }
                }
                for (i, v) in dots {
                    let i = i.index(new.data.len());
                    new.data[i] = v;
                }
                (base, new)
            })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(400))]

        #[test]
        fn a_map_update_reconstructs_the_new_map((base, new) in map_case()) {
            let update = reconstructs(&base, &new);
            prop_assert_eq!(update.resize.is_some(), base.width != new.width || base.height != new.height);
            // Patches never overlap: a cell belongs to one band and, in it,
            // to one run.
            let mut covered = vec![false; new.data.len()];
            for p in &update.patches {
                for y in p.y..p.y + p.height {
                    for x in p.x..p.x + p.width {
                        let i = (y * new.width + x) as usize;
                        prop_assert!(!covered[i], "cell ({}, {}) patched twice", x, y);
                        covered[i] = true;
                    }
                }
                prop_assert!(p.y as usize / DIFF_BAND_ROWS == (p.y + p.height - 1) as usize / DIFF_BAND_ROWS, "a patch within a band");
            }
        }
    }

    fn keyframe(id: u64, spatial: bool, v: [f64; 4]) -> Keyframe {
        use proto::keyframe::Pose;
        let pose = if spatial {
            Pose::Spatial(proto::Pose3D {
                position: Some(proto::Vector3 { x: v[0], y: v[1], z: v[2] }),
                orientation: Some(proto::Quaternion { x: 0.0, y: 0.0, z: v[3].sin(), w: v[3].cos() }),
            })
        } else {
            Pose::Planar(at(v[0], v[1], v[2]))
        };
        Keyframe { id, pose: Some(pose), view_score: v[3].abs().min(1.0) }
    }

    fn edge(from_id: u64, to_id: u64, info: f64) -> Edge {
        Edge {
            from_id,
            to_id,
            kind: proto::EdgeKind::Odometry as i32,
            measurement: Some(proto::edge::Measurement::PlanarMeasurement(at(1.0, 0.0, info))),
            information: vec![info, 0.0, 0.0, info, 0.0, info],
        }
    }

    fn state_bytes(graph: &PoseGraph, lighthouses: &[Lighthouse]) -> (Vec<u8>, Vec<Vec<u8>>) {
        (graph.encode_to_vec(), lighthouses.iter().map(Message::encode_to_vec).collect())
    }

    fn small_graph() -> (PoseGraph, Vec<Lighthouse>) {
        let keyframes: Vec<Keyframe> = (0..5).map(|i| keyframe(i * 10, false, [i as f64, 0.0, 0.0, 0.5])).collect();
        let edges = (0..4).map(|i| edge(i * 10, i * 10 + 10, 100.0)).collect();
        let graph = PoseGraph { keyframes, edges, robot_keyframe_id: Some(40) };
        (graph, vec![Lighthouse { id: 1, keyframe_ids: vec![0, 10] }])
    }

    #[test]
    fn an_appended_keyframe_and_a_moved_one_make_a_small_update() {
        let (base, lighthouses) = small_graph();
        let mut new = base.clone();
        new.keyframes[2] = keyframe(20, false, [2.0, 0.0, -0.0, 0.5]); // yaw 0.0 -> -0.0
        new.keyframes.push(keyframe(50, false, [5.0, 0.0, 0.0, 0.5]));
        new.edges.push(edge(40, 50, 100.0));
        new.robot_keyframe_id = Some(50);
        let update = graph_update(&base, &lighthouses, "blake3:g", &new, &lighthouses).expect("an update");
        assert_eq!(update.base_digest, "blake3:g");
        // A planar keyframe that only moved goes as XORs of its bits.
        assert!(update.updated_keyframes.is_empty());
        let moves = update.moved_planar.clone().expect("a move");
        assert_eq!(moves.ids, [20], "-0.0 is a change");
        assert_eq!((moves.x_xor[0], moves.y_xor[0], moves.yaw_xor[0]), (0, 0, 1 << 63), "only the sign bit of yaw");
        // A changed view score goes whole.
        let mut rescored = base.clone();
        rescored.keyframes[1].view_score = 0.75;
        let u = graph_update(&base, &lighthouses, "blake3:g", &rescored, &lighthouses).expect("an update");
        assert_eq!(u.updated_keyframes, [rescored.keyframes[1]]);
        assert!(u.moved_planar.is_none());
        assert_eq!(update.added_keyframes, [new.keyframes[5]]);
        assert_eq!(update.added_edges, [new.edges[4].clone()]);
        assert!(update.added_lighthouses.is_empty());
        assert_eq!(update.robot_keyframe_id, Some(50));
        let (graph, lh) = apply_graph_update(&base, &lighthouses, &update).expect("applies");
        assert_eq!(state_bytes(&graph, &lh), state_bytes(&new, &lighthouses));
    }

    #[test]
    fn a_moved_spatial_keyframe_goes_as_xors_of_its_bits() {
        let keyframes: Vec<Keyframe> = (0..4).map(|i| keyframe(i, true, [i as f64, 1.0, 0.5, 0.25])).collect();
        let base = PoseGraph { keyframes, edges: vec![], robot_keyframe_id: Some(3) };
        let mut new = base.clone();
        let Some(proto::keyframe::Pose::Spatial(old)) = base.keyframes[1].pose else { unreachable!() };
        let (mut position, mut q) = (old.position.unwrap(), old.orientation.unwrap());
        position.z = -0.5;
        q.w *= 1.0 + 1e-6; // not unit, as a client may send it
        let moved = proto::Pose3D { position: Some(position), orientation: Some(q) };
        new.keyframes[1].pose = Some(proto::keyframe::Pose::Spatial(moved));
        new.keyframes[2].pose = Some(proto::keyframe::Pose::Spatial(proto::Pose3D { orientation: None, ..old }));
        let update = graph_update(&base, &[], "d", &new, &[]).expect("an update");
        let m = update.moved_spatial.clone().expect("a spatial move");
        assert_eq!(m.ids, [1]);
        assert_eq!((m.x_xor[0], m.y_xor[0], m.z_xor[0]), (0, 0, 1 << 63), "only the sign bit of z");
        let w = old.orientation.unwrap().w;
        assert_eq!((m.qx_xor[0], m.qy_xor[0], m.qz_xor[0], m.qw_xor[0]), (0, 0, 0, w.to_bits() ^ q.w.to_bits()));
        assert_eq!(update.updated_keyframes, [new.keyframes[2]], "a pose without an orientation goes whole");
        assert!(update.moved_planar.is_none());
        let (graph, _) = apply_graph_update(&base, &[], &update).expect("applies");
        assert_eq!(graph.encode_to_vec(), new.encode_to_vec());
    }

    #[test]
    fn graphs_that_are_no_update_of_the_base_give_none() {
        let (base, lighthouses) = small_graph();
        let none = |graph: &PoseGraph, lh: &[Lighthouse], why: &str| assert_eq!(graph_update(&base, &lighthouses, "d", graph, lh), None, "{why}");
        let mut g = base.clone();
        g.keyframes.swap(1, 2);
        none(&g, &lighthouses, "reordered keyframes");
        let mut g = base.clone();
        g.keyframes.remove(4);
        none(&g, &lighthouses, "a keyframe removed");
        let mut g = base.clone();
        g.keyframes[0].id = 1;
        none(&g, &lighthouses, "a keyframe renamed");
        let mut g = base.clone();
        g.edges[1].information[1] = -0.0;
        none(&g, &lighthouses, "an edge's information 0.0 -> -0.0");
        let mut g = base.clone();
        g.edges[3].kind = proto::EdgeKind::LoopClosure as i32;
        none(&g, &lighthouses, "an edge's kind");
        let mut g = base.clone();
        g.edges[0].measurement = None;
        none(&g, &lighthouses, "an edge's measurement dropped");
        let mut g = base.clone();
        g.edges.remove(0);
        none(&g, &lighthouses, "an edge removed");
        let mut g = base.clone();
        g.edges.insert(0, edge(0, 20, 1.0));
        none(&g, &lighthouses, "an edge inserted before the base's");
        none(&base, &[], "a lighthouse removed");
        none(&base, &[Lighthouse { id: 1, keyframe_ids: vec![0] }], "a lighthouse changed");
        let mut g = base.clone();
        g.robot_keyframe_id = None;
        none(&g, &lighthouses, "no robot keyframe");
    }

    #[test]
    fn a_pose_of_another_kind_is_an_update() {
        let (base, lighthouses) = small_graph();
        let mut new = base.clone();
        new.keyframes[1] = keyframe(10, true, [1.0, 0.0, 0.0, 0.5]);
        new.keyframes[3].pose = None;
        let update = graph_update(&base, &lighthouses, "d", &new, &lighthouses).expect("an update");
        assert_eq!(update.updated_keyframes, [new.keyframes[1], new.keyframes[3]]);
        let unchanged = graph_update(&base, &lighthouses, "d", &base, &lighthouses).expect("an update");
        assert!(unchanged.updated_keyframes.is_empty() && unchanged.added_keyframes.is_empty() && unchanged.added_edges.is_empty());
    }

    fn value() -> impl Strategy<Value = f64> {
        prop_oneof![Just(0.0), Just(-0.0), Just(1.0), -10.0f64..10.0]
    }

    fn graph_case() -> impl Strategy<Value = ((PoseGraph, Vec<Lighthouse>), (PoseGraph, Vec<Lighthouse>))> {
        let kf = || (any::<bool>(), proptest::array::uniform4(value()));
        (0usize..15, any::<bool>(), proptest::collection::vec(value(), 0..20), 0usize..4)
            .prop_flat_map(move |(n, spatial, edge_infos, lighthouse_count)| {
                (
                    Just((n, spatial, edge_infos, lighthouse_count)),
                    proptest::collection::vec(kf(), n),
                    proptest::collection::vec(proptest::option::of(kf()), n),
                    proptest::collection::vec(kf(), 0..6),
                    proptest::collection::vec(value(), 0..8),
                    0usize..3,
                )
            })
            .prop_map(move |((n, spatial, edge_infos, lighthouse_count), poses, moves, added, added_edges, added_lighthouses)| {
                let id = |i: usize| (i as u64) * 7 + 3;
                let keyframes: Vec<Keyframe> = poses.iter().enumerate().map(|(i, (_, v))| keyframe(id(i), spatial, *v)).collect();
                let edges: Vec<Edge> = edge_infos.iter().enumerate().map(|(i, v)| edge(id(i % n.max(1)), id((i + 1) % n.max(1)), *v)).collect();
                let lighthouses: Vec<Lighthouse> = (0..lighthouse_count as u64).map(|i| Lighthouse { id: i, keyframe_ids: vec![id(i as usize)] }).collect();
                let base = PoseGraph { keyframes, edges, robot_keyframe_id: Some(id(0)) };
                let mut new = base.clone();
                for (k, m) in new.keyframes.iter_mut().zip(moves) {
                    if let Some((other_kind, v)) = m {
                        let score = k.view_score;
                        *k = keyframe(k.id, spatial ^ other_kind, v);
                        // Half the poses of the same kind only move.
                        if !other_kind && v[1] > 0.0 {
                            k.view_score = score;
                        }
                    }
                }
                for (j, (_, v)) in added.iter().enumerate() {
                    new.keyframes.push(keyframe(id(n + j), spatial, *v));
                }
                let total = n + added.len();
                for (j, v) in added_edges.iter().enumerate() {
                    new.edges.push(edge(id(j % total.max(1)), id((j + 3) % total.max(1)), *v));
                }
                let mut new_lighthouses = lighthouses.clone();
                for j in 0..added_lighthouses as u64 {
                    new_lighthouses.push(Lighthouse { id: 100 + j, keyframe_ids: vec![id(0), id(j as usize)] });
                }
                new.robot_keyframe_id = Some(id(total.saturating_sub(1)));
                ((base, lighthouses), (new, new_lighthouses))
            })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(400))]

        #[test]
        fn a_graph_update_reconstructs_the_new_graph(((base, base_lh), (new, new_lh)) in graph_case()) {
            let update = graph_update(&base, &base_lh, "d", &new, &new_lh).expect("an update");
            let (graph, lh) = apply_graph_update(&base, &base_lh, &update).expect("the update applies");
            prop_assert_eq!(state_bytes(&graph, &lh), state_bytes(&new, &new_lh));
            // Only what changed is listed, and what only moved as a move.
            let old = |id: u64| base.keyframes.iter().find(|b| b.id == id).unwrap();
            for k in &update.updated_keyframes {
                prop_assert!(!same_keyframe(old(k.id), k));
                let new = new.keyframes.iter().find(|n| n.id == k.id).unwrap();
                let same_kind = old(k.id).pose.as_ref().map(std::mem::discriminant) == new.pose.as_ref().map(std::mem::discriminant);
                prop_assert!(!same_kind || !same_f64(old(k.id).view_score, new.view_score), "a move sent whole");
            }
            let planar = update.moved_planar.iter().flat_map(|m| m.ids.clone());
            let spatial = update.moved_spatial.iter().flat_map(|m| m.ids.clone());
            for (id, is_spatial) in planar.map(|id| (id, false)).chain(spatial.map(|id| (id, true))) {
                prop_assert_eq!(matches!(old(id).pose, Some(proto::keyframe::Pose::Spatial(_))), is_spatial);
            }
            prop_assert_eq!(update.added_keyframes.len(), new.keyframes.len() - base.keyframes.len());
        }
    }
}
