//! Maps and graph states by reference: their digests, the updates that
//! change them, and the server's cache of recent ones.
//!
//! A digest is BLAKE3 over a canonical encoding of the validated content,
//! as a two-level tree so that an update rehashes only what it touched:
//!
//! * a map: the leaves hash bands of 32 rows (the cells as sent, one
//!   contiguous run per band); the root hashes `"alc.v1.map"`, the
//!   resolution, the origin (x, y, yaw, as IEEE 754 bits), width, height
//!   and the leaves in row order;
//! * a graph state: the leaves hash runs of 256 keyframes (id, pose kind,
//!   the position and the rotation as sent: yaw, or quaternion x, y, z, w
//!   before normalization; view score), of 256 edges (the ids of
//!   their ends, kind, measurement, the information's upper triangle) and
//!   of 64 lighthouses (id, keyframe ids); the root hashes `"alc.v1.graph"`
//!   with each list's length and leaves. The robot's keyframe is not part
//!   of it.
//!
//! The same content has the same digest however it reached the server (in
//! full, or as any chain of updates), on every replica. Digests are never
//! taken from a client: a client names a base by a digest the server
//! returned, and the server looks it up.
//!
//! BLAKE3 rather than SHA-256: both are collision resistant, and BLAKE3
//! hashes a contiguous band several times faster than SHA-256, even with
//! SHA-NI, which every full map pays once (`benches/references.rs`
//! measures it).

use crate::metrics::Metrics;
use crate::api::convert::{self, IdIndex};
use crate::api::error::{Checked, FieldError, finite, stopped};
use crate::proto;
use alc_core::cancel::Cancel;
use alc_core::covariance::FactorCache;
use alc_core::grid::{OccupancyGrid, TileCache};
use alc_core::{GraphEdge, Information, Keyframe, Lighthouse, Pose, PoseGraph};
use std::collections::HashMap;
use std::collections::hash_map::Entry;
use std::sync::{Arc, Mutex};

use blake3::Hasher;

/// A content digest: BLAKE3, 256 bits.
#[derive(Clone, Copy, Debug, Hash, PartialEq, Eq)]
pub struct Digest(pub [u8; 32]);

impl std::fmt::Display for Digest {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("blake3:")?;
        for b in self.0 {
            write!(f, "{b:02x}")?;
        }
        Ok(())
    }
}

impl Digest {
    /// Parses `blake3:` and 64 lowercase hex digits, naming `field` when it
    /// is not that.
    pub fn parse(field: &str, s: &str) -> Checked<Self> {
        let bad = || {
            FieldError::new(field, format!("must be a digest from an earlier response (\"blake3:\" and 64 lowercase hex digits), got {:?}", Truncated(s)))
        };
        let hex = s.strip_prefix("blake3:").ok_or_else(bad)?;
        if hex.len() != 64 {
            return Err(bad());
        }
        let mut out = [0u8; 32];
        for (i, pair) in hex.as_bytes().chunks(2).enumerate() {
            let digit = |c: u8| match c {
                b'0'..=b'9' => Some(c - b'0'),
                b'a'..=b'f' => Some(c - b'a' + 10),
                _ => None,
            };
            out[i] = digit(pair[0]).zip(digit(pair[1])).map(|(h, l)| h << 4 | l).ok_or_else(bad)?;
        }
        Ok(Self(out))
    }
}

/// A client's string in an error message, cut to 80 characters.
struct Truncated<'a>(&'a str);

impl std::fmt::Debug for Truncated<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.0.char_indices().nth(80) {
            Some((end, _)) => write!(f, "{:?}…", &self.0[..end]),
            None => write!(f, "{:?}", self.0),
        }
    }
}

fn root(domain: &[u8], parts: &[(&[u8], &[[u8; 32]])]) -> Digest {
    let mut h = Hasher::new();
    h.update(domain);
    h.update(&[0]);
    for (header, leaves) in parts {
        h.update(header);
        h.update(&(leaves.len() as u64).to_le_bytes());
        for l in *leaves {
            h.update(l);
        }
    }
    Digest(*h.finalize().as_bytes())
}

/// Who may use a cache entry: a hash of the caller's credentials (bearer
/// token, client certificate), or [`Tenant::ANONYMOUS`] without any. One
/// tenant never reads or builds on another's entries, even knowing their
/// digests.
#[derive(Clone, Copy, Debug, Hash, PartialEq, Eq, Default)]
pub struct Tenant([u8; 32]);

impl Tenant {
    /// A caller without credentials.
    pub const ANONYMOUS: Tenant = Tenant([0; 32]);

    /// The tenant of a caller presenting this bearer token and this client
    /// certificate (DER), either optional.
    pub fn of(token: Option<&[u8]>, certificate: Option<&[u8]>) -> Self {
        if token.is_none() && certificate.is_none() {
            return Self::ANONYMOUS;
        }
        let mut h = Hasher::new();
        h.update(b"alc.v1.tenant\0");
        for part in [token, certificate] {
            match part {
                Some(p) => {
                    h.update(&[1]);
                    h.update(&(p.len() as u64).to_le_bytes());
                    h.update(p);
                }
                None => {
                    h.update(&[0]);
                }
            }
        }
        Self(*h.finalize().as_bytes())
    }
}

// ---------------------------------------------------------------- maps

/// Rows of a map hashed as one leaf of its digest (part of the digest's
/// definition; independent of how a client diffs maps).
const DIGEST_BAND_ROWS: usize = 32;

/// A validated map with its digest and the inflated tiles derived from it.
#[derive(Debug)]
pub struct MapState {
    /// The grid.
    pub grid: Arc<OccupancyGrid>,
    /// Obstacle inflation kept across calls on this map.
    pub tiles: Arc<TileCache>,
    leaves: Vec<[u8; 32]>,
    /// Content digest.
    pub digest: Digest,
}

fn map_bands(height: usize) -> usize {
    height.div_ceil(DIGEST_BAND_ROWS)
}

fn map_leaf(g: &OccupancyGrid, band: usize) -> [u8; 32] {
    let j0 = band * DIGEST_BAND_ROWS;
    let j1 = (j0 + DIGEST_BAND_ROWS).min(g.height);
    *blake3::hash(&g.cells[j0 * g.width..j1 * g.width]).as_bytes()
}

fn map_root(g: &OccupancyGrid, leaves: &[[u8; 32]]) -> Digest {
    let mut header = Vec::with_capacity(48);
    for v in [g.resolution, g.origin_x, g.origin_y, g.origin_yaw] {
        header.extend_from_slice(&v.to_bits().to_le_bytes());
    }
    header.extend_from_slice(&(g.width as u64).to_le_bytes());
    header.extend_from_slice(&(g.height as u64).to_le_bytes());
    root(b"alc.v1.map", &[(&header, leaves)])
}

impl MapState {
    /// The state of a validated grid: hashes every tile.
    pub fn new(grid: OccupancyGrid) -> Self {
        let leaves: Vec<[u8; 32]> = (0..map_bands(grid.height)).map(|b| map_leaf(&grid, b)).collect();
        let digest = map_root(&grid, &leaves);
        Self { grid: Arc::new(grid), tiles: Arc::default(), leaves, digest }
    }

    /// Bytes it holds, as the cache counts them: the cells, one byte per
    /// cell for each set of inflated tiles it may keep
    /// ([`TileCache::MAX_SETS`]), and the leaves.
    pub fn bytes(&self) -> u64 {
        let cells = self.grid.cells.len() as u64;
        cells * (1 + TileCache::MAX_SETS as u64) + 32 * self.leaves.len() as u64 + 1024
    }

    /// Cells after `update` (resized or not): what the limits look at.
    pub fn updated_size(&self, u: &proto::MapUpdate) -> (u32, u32) {
        match &u.resize {
            Some(r) => (r.width, r.height),
            None => (self.grid.width as u32, self.grid.height as u32),
        }
    }

    /// The map `update` makes of this one, validated; errors name fields
    /// under `map_update`. This state is left as it was.
    pub fn update(&self, u: &proto::MapUpdate, cancel: &Cancel) -> Checked<MapState> {
        self.apply(u, cancel).map_err(|e| e.within("map_update"))
    }

    fn apply(&self, u: &proto::MapUpdate, cancel: &Cancel) -> Checked<MapState> {
        let base = &*self.grid;
        let mut grid;
        // Which leaves must be hashed again; all of them after a resize.
        let mut dirty;
        match &u.resize {
            None => {
                grid = base.clone();
                dirty = vec![false; map_bands(base.height)];
            }
            Some(r) => {
                let at = |e: FieldError| e.within("resize");
                let o = r.origin.unwrap_or_default();
                let x = convert::coordinate("origin.x", o.x).map_err(at)?;
                let y = convert::coordinate("origin.y", o.y).map_err(at)?;
                let yaw = finite("origin.yaw", o.yaw).map_err(at)?;
                if yaw.to_bits() != base.origin_yaw.to_bits() {
                    return Err(at(FieldError::new(
                        "origin.yaw",
                        format!("must equal the base map's heading ({}): a resize does not rotate the map, got {yaw}", base.origin_yaw),
                    )));
                }
                if r.width == 0 {
                    return Err(at(FieldError::new("width", "must be > 0")));
                }
                if r.height == 0 {
                    return Err(at(FieldError::new("height", "must be > 0")));
                }
                // The base's corner in cells of the new grid.
                let (s, c) = yaw.sin_cos();
                let (dx, dy) = (base.origin_x - x, base.origin_y - y);
                let gx = (c * dx + s * dy) / base.resolution;
                let gy = (-s * dx + c * dy) / base.resolution;
                let (ix, iy) = (gx.round(), gy.round());
                if (gx - ix).abs() > 1e-6 || (gy - iy).abs() > 1e-6 {
                    return Err(at(FieldError::new(
                        "origin",
                        format!("the base map's corner lies at ({gx:.6}, {gy:.6}) cells of the new grid: it must be a whole number of cells"),
                    )));
                }
                let (w, h) = (r.width as usize, r.height as usize);
                if ix < 0.0 || iy < 0.0 || ix + base.width as f64 > w as f64 || iy + base.height as f64 > h as f64 {
                    return Err(at(FieldError::new(
                        "",
                        format!(
                            "a {w} × {h} map with this origin does not contain the base map ({} × {} cells with its corner at cell ({ix}, {iy})): a resize may only grow the map",
                            base.width, base.height
                        ),
                    )));
                }
                let (ix, iy) = (ix as usize, iy as usize);
                let mut cells = vec![alc_core::grid::UNKNOWN; w * h];
                for j in 0..base.height {
                    if j.is_multiple_of(4096) && cancel.is_cancelled() {
                        return Err(stopped());
                    }
                    let row = (iy + j) * w + ix;
                    cells[row..row + base.width].copy_from_slice(&base.cells[j * base.width..(j + 1) * base.width]);
                }
                grid = OccupancyGrid { resolution: base.resolution, origin_x: x, origin_y: y, origin_yaw: yaw, width: w, height: h, cells };
                dirty = vec![true; map_bands(h)];
            }
        }
        for (k, p) in u.patches.iter().enumerate() {
            if cancel.is_cancelled() {
                return Err(stopped());
            }
            patch(&mut grid, p, &mut dirty).map_err(|e| e.within(format_args!("patches[{k}]")))?;
        }
        let leaves = if u.resize.is_some() {
            (0..dirty.len()).map(|b| map_leaf(&grid, b)).collect()
        } else {
            let mut leaves = self.leaves.clone();
            for (b, _) in dirty.iter().enumerate().filter(|(_, d)| **d) {
                leaves[b] = map_leaf(&grid, b);
            }
            leaves
        };
        let digest = map_root(&grid, &leaves);
        Ok(MapState { grid: Arc::new(grid), tiles: Arc::default(), leaves, digest })
    }
}

fn patch(grid: &mut OccupancyGrid, p: &proto::MapPatch, dirty: &mut [bool]) -> Checked<()> {
    let (w, h) = (grid.width as u64, grid.height as u64);
    if p.width == 0 {
        return Err(FieldError::new("width", "must be > 0"));
    }
    if p.height == 0 {
        return Err(FieldError::new("height", "must be > 0"));
    }
    if u64::from(p.x) + u64::from(p.width) > w {
        return Err(FieldError::new("x", format!("x + width = {} + {} is more than the map's width ({w})", p.x, p.width)));
    }
    if u64::from(p.y) + u64::from(p.height) > h {
        return Err(FieldError::new("y", format!("y + height = {} + {} is more than the map's height ({h})", p.y, p.height)));
    }
    let cells = u64::from(p.width) * u64::from(p.height);
    if p.data.len() as u64 != cells {
        return Err(FieldError::new(
            "data",
            format!("must hold width * height = {} * {} = {cells} cells, got {}", p.width, p.height, p.data.len()),
        ));
    }
    convert::cells_valid(&p.data)?;
    let (x, y, pw) = (p.x as usize, p.y as usize, p.width as usize);
    for (r, row) in p.data.chunks_exact(pw).enumerate() {
        let at = (y + r) * grid.width + x;
        grid.cells[at..at + pw].copy_from_slice(row);
    }
    for d in &mut dirty[y / DIGEST_BAND_ROWS..=(y + p.height as usize - 1) / DIGEST_BAND_ROWS] {
        *d = true;
    }
    Ok(())
}

// ---------------------------------------------------------------- graphs

/// Keyframes and edges hashed as one leaf.
const GRAPH_CHUNK: usize = 256;
/// Lighthouses hashed as one leaf.
const LIGHTHOUSE_CHUNK: usize = 64;

/// A validated pose graph with its lighthouses and their digest.
#[derive(Debug)]
pub struct GraphState {
    /// The graph, with the robot keyframe of the call that made it; calls
    /// take it with their own ([`PoseGraph::with_robot`], no copy).
    pub graph: PoseGraph,
    ids: IdIndex,
    /// Each keyframe's rotation as it was sent: what the digest hashes and
    /// what `moved_planar` and `moved_spatial` XOR.
    rotations: SentRotations,
    /// The lighthouses.
    pub lighthouses: Vec<Lighthouse>,
    lighthouse_ids: HashMap<u64, usize>,
    leaves: [Vec<[u8; 32]>; 3],
    /// Content digest.
    pub digest: Digest,
    /// The linearization and factorization kept for Neighbor
    /// D-optimality calls on this state, once a call made them: counted in
    /// [`GraphState::bytes`] from then on (the cache weighs the state again,
    /// [`ByteBoundedLru::reweigh`]).
    pub factors: Arc<FactorCache>,
}

// The canonical encoding of a chunk is written to a buffer and hashed at
// once: BLAKE3 hashes a contiguous buffer many times faster than it takes
// thousands of 8-byte updates.

fn put(buf: &mut Vec<u8>, v: f64) {
    buf.extend_from_slice(&v.to_bits().to_le_bytes());
}

fn put_pose(buf: &mut Vec<u8>, p: &Pose) {
    match p {
        Pose::Planar(p) => {
            buf.push(1);
            for v in [p.translation.x, p.translation.y, p.rotation.re, p.rotation.im] {
                put(buf, v);
            }
        }
        Pose::Spatial(p) => {
            buf.push(2);
            let q = p.rotation.quaternion();
            for v in [p.translation.x, p.translation.y, p.translation.z, q.i, q.j, q.k, q.w] {
                put(buf, v);
            }
        }
    }
}

/// The rotations of a state's keyframes as they were sent. A pose keeps
/// its rotation normalized (cos and sin of the yaw, a unit quaternion), so
/// these are kept beside it: the bits a move XORs, and the ones the digest
/// covers, so that one digest names one set of sent bits. A graph's
/// keyframes are all of one kind (validation checks it before any entry is
/// set or pushed), so one list holds them.
#[derive(Clone, Debug)]
enum SentRotations {
    /// A planar graph's yaws.
    Yaws(Vec<f64>),
    /// A spatial graph's quaternions (x, y, z, w), not normalized.
    Quaternions(Vec<[f64; 4]>),
}

impl SentRotations {
    /// The rotations of `kfs` as sent (NaN where a keyframe has none of
    /// the first one's kind: such a graph fails validation).
    fn of(kfs: &[proto::Keyframe]) -> Self {
        let mut s = if kfs.first().is_some_and(is_spatial) {
            Self::Quaternions(Vec::with_capacity(kfs.len()))
        } else {
            Self::Yaws(Vec::with_capacity(kfs.len()))
        };
        for k in kfs {
            s.push(k);
        }
        s
    }

    /// Appends `kf`'s rotation; an empty list takes its kind.
    fn push(&mut self, kf: &proto::Keyframe) {
        match self {
            Self::Yaws(v) if v.is_empty() && is_spatial(kf) => *self = Self::Quaternions(Vec::new()),
            Self::Quaternions(v) if v.is_empty() && !is_spatial(kf) => *self = Self::Yaws(Vec::new()),
            _ => {}
        }
        match self {
            Self::Yaws(v) => v.push(sent_yaw(kf)),
            Self::Quaternions(v) => v.push(sent_quaternion(kf)),
        }
    }

    /// Keyframe `k` is now `kf` (validated, of the graph's kind).
    fn set(&mut self, k: usize, kf: &proto::Keyframe) {
        match self {
            Self::Yaws(v) => v[k] = sent_yaw(kf),
            Self::Quaternions(v) => v[k] = sent_quaternion(kf),
        }
    }

    /// Keyframe `k`'s yaw as sent (NaN in a spatial graph).
    fn yaw(&self, k: usize) -> f64 {
        match self {
            Self::Yaws(v) => v[k],
            Self::Quaternions(_) => f64::NAN,
        }
    }

    /// Keyframe `k`'s quaternion as sent (NaN in a planar graph).
    fn quaternion(&self, k: usize) -> [f64; 4] {
        match self {
            Self::Yaws(_) => [f64::NAN; 4],
            Self::Quaternions(v) => v[k],
        }
    }

    /// Bytes held: 8 per planar keyframe, 32 per spatial one.
    fn bytes(&self) -> u64 {
        match self {
            Self::Yaws(v) => 8 * v.len() as u64,
            Self::Quaternions(v) => 32 * v.len() as u64,
        }
    }
}

fn is_spatial(kf: &proto::Keyframe) -> bool {
    matches!(kf.pose, Some(proto::keyframe::Pose::Spatial(_)))
}

/// A planar keyframe's yaw as sent (NaN for another one).
fn sent_yaw(kf: &proto::Keyframe) -> f64 {
    match &kf.pose {
        Some(proto::keyframe::Pose::Planar(p)) => p.yaw,
        _ => f64::NAN,
    }
}

/// A spatial keyframe's quaternion as sent (NaN for another one).
fn sent_quaternion(kf: &proto::Keyframe) -> [f64; 4] {
    match &kf.pose {
        Some(proto::keyframe::Pose::Spatial(proto::Pose3D { orientation: Some(q), .. })) => [q.x, q.y, q.z, q.w],
        _ => [f64::NAN; 4],
    }
}

/// Whether two poses are the same bit for bit (so that what was derived
/// from one holds for the other; `==` would take -0.0 for 0.0).
fn same_pose_bits(a: &Pose, b: &Pose) -> bool {
    let (mut x, mut y) = (Vec::with_capacity(64), Vec::with_capacity(64));
    put_pose(&mut x, a);
    put_pose(&mut y, b);
    x == y
}

/// The leaf of keyframes `kfs`, the first of which is the state's keyframe
/// `from`: each one's position and its rotation as sent (`rotations`).
fn keyframes_leaf(kfs: &[Keyframe], rotations: &SentRotations, from: usize) -> [u8; 32] {
    let mut buf = Vec::with_capacity(kfs.len() * 74);
    for (i, k) in kfs.iter().enumerate() {
        buf.extend_from_slice(&k.id.to_le_bytes());
        match &k.pose {
            Pose::Planar(p) => {
                buf.push(1);
                for v in [p.translation.x, p.translation.y, rotations.yaw(from + i)] {
                    put(&mut buf, v);
                }
            }
            Pose::Spatial(p) => {
                buf.push(2);
                for v in [p.translation.x, p.translation.y, p.translation.z] {
                    put(&mut buf, v);
                }
                for v in rotations.quaternion(from + i) {
                    put(&mut buf, v);
                }
            }
        }
        put(&mut buf, k.view_score);
    }
    *blake3::hash(&buf).as_bytes()
}

fn edges_leaf(edges: &[GraphEdge], kfs: &[Keyframe]) -> [u8; 32] {
    let mut buf = Vec::with_capacity(edges.len() * 80);
    for e in edges {
        buf.extend_from_slice(&kfs[e.from].id.to_le_bytes());
        buf.extend_from_slice(&kfs[e.to].id.to_le_bytes());
        buf.push(e.kind as u8);
        match &e.measurement {
            None => buf.push(0),
            Some(p) => put_pose(&mut buf, p),
        }
        match &e.information {
            None => buf.push(0),
            Some(Information::Planar(m)) => {
                buf.push(1);
                for r in 0..3 {
                    for c in r..3 {
                        put(&mut buf, m[(r, c)]);
                    }
                }
            }
            Some(Information::Spatial(m)) => {
                buf.push(2);
                for r in 0..6 {
                    for c in r..6 {
                        put(&mut buf, m[(r, c)]);
                    }
                }
            }
        }
    }
    *blake3::hash(&buf).as_bytes()
}

fn lighthouses_leaf(ls: &[Lighthouse], kfs: &[Keyframe]) -> [u8; 32] {
    let mut buf = Vec::new();
    for l in ls {
        buf.extend_from_slice(&l.id.to_le_bytes());
        buf.extend_from_slice(&(l.keyframes.len() as u64).to_le_bytes());
        for &k in &l.keyframes {
            buf.extend_from_slice(&kfs[k].id.to_le_bytes());
        }
    }
    *blake3::hash(&buf).as_bytes()
}

/// Leaves of `items` in chunks of `n`, those from chunk `from` on hashed
/// again (`leaf` gets a chunk and the index of its first item), those
/// before kept from `old`.
fn leaves_from<T>(old: &[[u8; 32]], items: &[T], n: usize, from: usize, leaf: impl Fn(&[T], usize) -> [u8; 32]) -> Vec<[u8; 32]> {
    let mut out: Vec<[u8; 32]> = old[..from.min(old.len())].to_vec();
    let kept = out.len();
    out.extend(items.chunks(n).enumerate().skip(kept).map(|(c, chunk)| leaf(chunk, c * n)));
    out
}

fn graph_root(leaves: &[Vec<[u8; 32]>; 3], counts: [usize; 3]) -> Digest {
    let header = |n: usize| (n as u64).to_le_bytes();
    let (a, b, c) = (header(counts[0]), header(counts[1]), header(counts[2]));
    root(b"alc.v1.graph", &[(&a, &leaves[0]), (&b, &leaves[1]), (&c, &leaves[2])])
}

/// The most a state keeps of its factorization: a quarter of the default
/// graph cache (sphere2500's factor is about 30 MB as counted).
const FACTOR_MAX_BYTES: usize = (StateCache::DEFAULT_BYTES / 4) as usize;

impl GraphState {
    /// The state of a full graph and its lighthouses, validated as a
    /// request's `graph` and `lighthouses` (errors name those fields).
    pub fn new(graph: proto::PoseGraph, lighthouses: &[proto::Lighthouse], cancel: &Cancel) -> Checked<Self> {
        let rotations = SentRotations::of(&graph.keyframes);
        let (graph, ids) = convert::pose_graph(graph, cancel).map_err(|e| e.within("graph"))?;
        let lighthouses = convert::lighthouses(lighthouses, &ids, cancel)?;
        let lighthouse_ids = lighthouses.iter().enumerate().map(|(i, l)| (l.id, i)).collect();
        let kfs = graph.keyframes();
        let leaves = [
            kfs.chunks(GRAPH_CHUNK).enumerate().map(|(c, chunk)| keyframes_leaf(chunk, &rotations, c * GRAPH_CHUNK)).collect(),
            graph.edges().chunks(GRAPH_CHUNK).map(|c| edges_leaf(c, kfs)).collect(),
            lighthouses.chunks(LIGHTHOUSE_CHUNK).map(|c| lighthouses_leaf(c, kfs)).collect(),
        ];
        let digest = graph_root(&leaves, [kfs.len(), graph.edges().len(), lighthouses.len()]);
        let factors = Arc::new(FactorCache::new(FACTOR_MAX_BYTES));
        Ok(Self { graph, ids, rotations, lighthouses, lighthouse_ids, leaves, digest, factors })
    }

    /// Bytes it holds, as the cache counts them (an upper estimate of the
    /// keyframes, their rotations as sent, edges with their information,
    /// adjacency, id index, remembered graph distances and lighthouses).
    pub fn bytes(&self) -> u64 {
        let kfs = self.graph.keyframes().len() as u64;
        let edges = self.graph.edges();
        let info: u64 = edges.iter().map(|e| if matches!(e.information, Some(Information::Spatial(_))) { 304 } else { 0 }).sum();
        let ids: u64 = self.lighthouses.iter().map(|l| 8 * l.keyframes.len() as u64 + 64).sum();
        let leaves: u64 = self.leaves.iter().map(|l| 32 * l.len() as u64).sum();
        1024 + kfs * (std::mem::size_of::<Keyframe>() as u64 + 8 + 8 + 48)
            + self.rotations.bytes()
            + edges.len() as u64 * (std::mem::size_of::<GraphEdge>() as u64 + 32)
            + info
            + ids
            + leaves
            + self.factors.held_bytes().unwrap_or(0) as u64
    }

    /// Keyframes, edges, lighthouses and their keyframe ids after `u`:
    /// what the limits look at.
    pub fn updated_counts(&self, u: &proto::GraphUpdate) -> (usize, usize, usize) {
        (
            self.graph.keyframes().len() + u.added_keyframes.len(),
            self.graph.edges().len() + u.added_edges.len(),
            self.lighthouses.len() + u.added_lighthouses.len(),
        )
    }

    /// Keyframe ids named by the base's lighthouses.
    pub fn lighthouse_keyframe_ids(&self) -> usize {
        self.lighthouses.iter().map(|l| l.keyframes.len()).sum()
    }

    /// Information values of the base's edges.
    pub fn information_values(&self) -> usize {
        self.graph
            .edges()
            .iter()
            .map(|e| match e.information {
                None => 0,
                Some(Information::Planar(_)) => 6,
                Some(Information::Spatial(_)) => 21,
            })
            .sum()
    }

    /// The index of keyframe `id`.
    pub fn index_of(&self, id: u64) -> Option<usize> {
        self.ids.get(&id).copied()
    }

    /// The state `u` makes of this one, validated as a full graph would be;
    /// errors name fields under `graph_update`. This state is left as it
    /// was. The robot keyframe is the caller's to look up.
    pub fn update(&self, u: &proto::GraphUpdate, cancel: &Cancel) -> Checked<GraphState> {
        self.apply(u, cancel).map_err(|e| e.within("graph_update"))
    }

    fn apply(&self, u: &proto::GraphUpdate, cancel: &Cancel) -> Checked<GraphState> {
        let base = &self.graph;
        let mut keyframes = base.keyframes().to_vec();
        let n_base = keyframes.len();
        let spatial_of = |k: &Keyframe| matches!(k.pose, Pose::Spatial(_));
        let mut spatial = keyframes.first().map(spatial_of);
        let kind_error = |this: bool, graph: bool| {
            let name = |s: bool| if s { "spatial" } else { "planar" };
            FieldError::new(name(this), format!("all keyframes must use the same pose kind; the graph's are {}", name(graph)))
        };
        let mut dirty_chunk = usize::MAX;
        let mut moved = vec![false; n_base];
        let mut rotations = self.rotations.clone();
        let mut updated: HashMap<u64, usize> = HashMap::with_capacity(u.updated_keyframes.len());
        for (i, kf) in u.updated_keyframes.iter().enumerate() {
            if i.is_multiple_of(4096) && cancel.is_cancelled() {
                return Err(stopped());
            }
            let at = |e: FieldError| e.within(format_args!("updated_keyframes[{i}]"));
            let Some(&k) = self.ids.get(&kf.id) else {
                return Err(at(FieldError::new("id", format!("unknown keyframe {}: an update must name a keyframe of the base state", kf.id))));
            };
            if let Some(j) = updated.insert(kf.id, i) {
                return Err(at(FieldError::new("id", format!("keyframe {} is updated twice (also updated_keyframes[{j}])", kf.id))));
            }
            let new = convert::keyframe(kf).map_err(at)?;
            if spatial.is_some_and(|s| s != spatial_of(&new)) {
                return Err(at(kind_error(spatial_of(&new), spatial_of(&keyframes[0]))));
            }
            moved[k] = !same_pose_bits(&keyframes[k].pose, &new.pose);
            keyframes[k] = new;
            rotations.set(k, kf);
            dirty_chunk = dirty_chunk.min(k / GRAPH_CHUNK);
        }
        let xor = |v: f64, x: u64| f64::from_bits(v.to_bits() ^ x);
        let mut moved_planar: HashMap<u64, usize> = HashMap::new();
        if let Some(m) = &u.moved_planar {
            let at = |e: FieldError| e.within("moved_planar");
            let n = m.ids.len();
            for (name, len) in [("x_xor", m.x_xor.len()), ("y_xor", m.y_xor.len()), ("yaw_xor", m.yaw_xor.len())] {
                if len != n {
                    return Err(at(FieldError::new(name, format!("must have as many entries as ids ({n}), got {len}"))));
                }
            }
            let seen = &mut moved_planar;
            seen.reserve(n);
            for (i, &id) in m.ids.iter().enumerate() {
                if i.is_multiple_of(4096) && cancel.is_cancelled() {
                    return Err(stopped());
                }
                let field = || format!("ids[{i}]");
                let Some(&k) = self.ids.get(&id) else {
                    return Err(at(FieldError::new(field(), format!("unknown keyframe {id}: a move must name a keyframe of the base state"))));
                };
                if let Some(j) = updated.get(&id) {
                    return Err(at(FieldError::new(field(), format!("keyframe {id} is also in updated_keyframes[{j}]"))));
                }
                if let Some(j) = seen.insert(id, i) {
                    return Err(at(FieldError::new(field(), format!("keyframe {id} moves twice (also ids[{j}])"))));
                }
                let Pose::Planar(p) = &keyframes[k].pose else {
                    return Err(at(FieldError::new(field(), format!("keyframe {id} is spatial: send its move in moved_spatial"))));
                };
                let sent = proto::Keyframe {
                    id,
                    pose: Some(proto::keyframe::Pose::Planar(proto::Pose2D {
                        x: xor(p.translation.x, m.x_xor[i]),
                        y: xor(p.translation.y, m.y_xor[i]),
                        yaw: xor(rotations.yaw(k), m.yaw_xor[i]),
                    })),
                    view_score: keyframes[k].view_score,
                };
                // Checked as the same keyframe sent whole would be, the
                // error naming the column that made the bad coordinate.
                let new = convert::keyframe(&sent).map_err(|e| {
                    let column = match e.path.as_str() {
                        "planar.x" => "x_xor",
                        "planar.y" => "y_xor",
                        "planar.yaw" => "yaw_xor",
                        _ => "ids",
                    };
                    at(FieldError::new(format!("{column}[{i}]"), format!("the moved {}: {}", e.path.trim_start_matches("planar."), e.problem)))
                })?;
                moved[k] = !same_pose_bits(&keyframes[k].pose, &new.pose);
                rotations.set(k, &sent);
                keyframes[k] = new;
                dirty_chunk = dirty_chunk.min(k / GRAPH_CHUNK);
            }
        }
        if let Some(m) = &u.moved_spatial {
            let at = |e: FieldError| e.within("moved_spatial");
            let n = m.ids.len();
            let columns = [
                ("x_xor", &m.x_xor),
                ("y_xor", &m.y_xor),
                ("z_xor", &m.z_xor),
                ("qx_xor", &m.qx_xor),
                ("qy_xor", &m.qy_xor),
                ("qz_xor", &m.qz_xor),
                ("qw_xor", &m.qw_xor),
            ];
            for (name, column) in columns {
                if column.len() != n {
                    return Err(at(FieldError::new(name, format!("must have as many entries as ids ({n}), got {}", column.len()))));
                }
            }
            let mut seen: HashMap<u64, usize> = HashMap::with_capacity(n);
            for (i, &id) in m.ids.iter().enumerate() {
                if i.is_multiple_of(4096) && cancel.is_cancelled() {
                    return Err(stopped());
                }
                let field = || format!("ids[{i}]");
                let Some(&k) = self.ids.get(&id) else {
                    return Err(at(FieldError::new(field(), format!("unknown keyframe {id}: a move must name a keyframe of the base state"))));
                };
                if let Some(j) = updated.get(&id) {
                    return Err(at(FieldError::new(field(), format!("keyframe {id} is also in updated_keyframes[{j}]"))));
                }
                if let Some(j) = moved_planar.get(&id) {
                    return Err(at(FieldError::new(field(), format!("keyframe {id} is also in moved_planar.ids[{j}]"))));
                }
                if let Some(j) = seen.insert(id, i) {
                    return Err(at(FieldError::new(field(), format!("keyframe {id} moves twice (also ids[{j}])"))));
                }
                let Pose::Spatial(p) = &keyframes[k].pose else {
                    return Err(at(FieldError::new(field(), format!("keyframe {id} is planar: send its move in moved_planar"))));
                };
                let t = &p.translation;
                let q = rotations.quaternion(k);
                let sent = proto::Keyframe {
                    id,
                    pose: Some(proto::keyframe::Pose::Spatial(proto::Pose3D {
                        position: Some(proto::Vector3 { x: xor(t.x, m.x_xor[i]), y: xor(t.y, m.y_xor[i]), z: xor(t.z, m.z_xor[i]) }),
                        orientation: Some(proto::Quaternion {
                            x: xor(q[0], m.qx_xor[i]),
                            y: xor(q[1], m.qy_xor[i]),
                            z: xor(q[2], m.qz_xor[i]),
                            w: xor(q[3], m.qw_xor[i]),
                        }),
                    })),
                    view_score: keyframes[k].view_score,
                };
                // Checked as the same keyframe sent whole would be, the
                // error naming the column that made the bad value (a
                // quaternion that is not unit: qw_xor).
                let new = convert::keyframe(&sent).map_err(|e| {
                    let column = match e.path.as_str() {
                        "spatial.position.x" => "x_xor",
                        "spatial.position.y" => "y_xor",
                        "spatial.position.z" => "z_xor",
                        "spatial.orientation.x" => "qx_xor",
                        "spatial.orientation.y" => "qy_xor",
                        "spatial.orientation.z" => "qz_xor",
                        "spatial.orientation.w" | "spatial.orientation" => "qw_xor",
                        _ => "ids",
                    };
                    at(FieldError::new(format!("{column}[{i}]"), format!("the moved {}: {}", e.path.trim_start_matches("spatial."), e.problem)))
                })?;
                moved[k] = !same_pose_bits(&keyframes[k].pose, &new.pose);
                rotations.set(k, &sent);
                keyframes[k] = new;
                dirty_chunk = dirty_chunk.min(k / GRAPH_CHUNK);
            }
        }
        let mut ids = self.ids.clone();
        for (i, kf) in u.added_keyframes.iter().enumerate() {
            if i.is_multiple_of(4096) && cancel.is_cancelled() {
                return Err(stopped());
            }
            let at = |e: FieldError| e.within(format_args!("added_keyframes[{i}]"));
            match ids.entry(kf.id) {
                Entry::Occupied(o) => {
                    let (j, what) = if *o.get() < n_base { (*o.get(), "of the base state") } else { (*o.get() - n_base, "added as well") };
                    let place = if *o.get() < n_base { format!("keyframes[{j}]") } else { format!("added_keyframes[{j}]") };
                    return Err(at(FieldError::new("id", format!("keyframe {} already exists ({place}, {what})", kf.id))));
                }
                Entry::Vacant(v) => {
                    v.insert(keyframes.len());
                }
            }
            let new = convert::keyframe(kf).map_err(at)?;
            match spatial {
                None => spatial = Some(spatial_of(&new)),
                Some(s) if s != spatial_of(&new) => return Err(at(kind_error(spatial_of(&new), s))),
                Some(_) => {}
            }
            keyframes.push(new);
            rotations.push(kf);
        }
        let spatial = spatial.unwrap_or(false);
        let mut edges = base.edges().to_vec();
        let e_base = edges.len();
        edges.reserve(u.added_edges.len());
        for (i, e) in u.added_edges.iter().enumerate() {
            if i.is_multiple_of(4096) && cancel.is_cancelled() {
                return Err(stopped());
            }
            edges.push(convert::edge(e, &ids, spatial).map_err(|e| e.within(format_args!("added_edges[{i}]")))?);
        }
        let mut lighthouses = self.lighthouses.clone();
        let mut lighthouse_ids = self.lighthouse_ids.clone();
        let l_base = lighthouses.len();
        for (i, l) in u.added_lighthouses.iter().enumerate() {
            if cancel.is_cancelled() {
                return Err(stopped());
            }
            let at = |e: FieldError| e.within(format_args!("added_lighthouses[{i}]"));
            if let Some(&j) = lighthouse_ids.get(&l.id) {
                let place = if j < l_base { format!("lighthouses[{j}] of the base state") } else { format!("added_lighthouses[{}]", j - l_base) };
                return Err(at(FieldError::new("id", format!("duplicate id {} (also {place})", l.id))));
            }
            lighthouse_ids.insert(l.id, lighthouses.len());
            lighthouses.push(convert::lighthouse(l, &ids).map_err(at)?);
        }
        let robot_id = u.robot_keyframe_id.ok_or_else(|| FieldError::new("robot_keyframe_id", "required"))?;
        let robot = *ids.get(&robot_id).ok_or_else(|| FieldError::new("robot_keyframe_id", format!("unknown keyframe {robot_id}")))?;
        let graph = PoseGraph::new(keyframes, edges, robot).map_err(|e| FieldError::new("", format!("inconsistent graph: {e}")))?;
        let kfs = graph.keyframes();
        let leaves = [
            leaves_from(&self.leaves[0], kfs, GRAPH_CHUNK, dirty_chunk.min(n_base / GRAPH_CHUNK), |c, from| keyframes_leaf(c, &rotations, from)),
            leaves_from(&self.leaves[1], graph.edges(), GRAPH_CHUNK, e_base / GRAPH_CHUNK, |c, _| edges_leaf(c, kfs)),
            leaves_from(&self.leaves[2], &lighthouses, LIGHTHOUSE_CHUNK, l_base / LIGHTHOUSE_CHUNK, |c, _| lighthouses_leaf(c, kfs)),
        ];
        let digest = graph_root(&leaves, [kfs.len(), graph.edges().len(), lighthouses.len()]);
        let factors = Arc::new(FactorCache::updated_from(FACTOR_MAX_BYTES, &self.factors, moved, e_base));
        Ok(GraphState { graph, ids, rotations, lighthouses, lighthouse_ids, leaves, digest, factors })
    }
}

// ---------------------------------------------------------------- cache

/// Bytes a cache entry holds, as its part of the cache counts them.
pub trait CacheWeight {
    /// Bytes, an upper estimate.
    fn weight(&self) -> u64;
}

impl CacheWeight for MapState {
    fn weight(&self) -> u64 {
        self.bytes()
    }
}

impl CacheWeight for GraphState {
    fn weight(&self) -> u64 {
        self.bytes()
    }
}

/// One kind of entry, least recently used first out, bounded in bytes.
#[derive(Debug)]
pub struct ByteBoundedLru<T> {
    budget: u64,
    kind: &'static str,
    metrics: Metrics,
    inner: Mutex<LruInner<T>>,
}

#[derive(Debug)]
struct LruInner<T> {
    /// Each entry with the weight it is counted at.
    lru: lru::LruCache<(Tenant, Digest), (Arc<T>, u64)>,
    bytes: u64,
}

impl<T: CacheWeight> ByteBoundedLru<T> {
    fn new(kind: &'static str, budget: u64, metrics: Metrics) -> Self {
        Self { budget, kind, metrics, inner: Mutex::new(LruInner { lru: lru::LruCache::unbounded(), bytes: 0 }) }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, LruInner<T>> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The entry, made the most recently used.
    pub fn get(&self, tenant: Tenant, digest: Digest) -> Option<Arc<T>> {
        let hit = self.lock().lru.get(&(tenant, digest)).map(|(v, _)| v.clone());
        self.metrics.cache_lookup(self.kind, hit.is_some());
        hit
    }

    /// Keeps `value` (unless it alone is over the budget), evicting the
    /// least recently used entries until it fits; returns the entry
    /// now held for its digest (an equal one already held wins, with what
    /// it derived). Evicted entries are freed after the lock is released.
    pub fn insert(&self, tenant: Tenant, digest: Digest, value: Arc<T>) -> Arc<T> {
        let weight = value.weight();
        let mut evicted = Vec::new();
        let held = {
            let mut s = self.lock();
            if let Some((held, _)) = s.lru.get(&(tenant, digest)) {
                return held.clone();
            }
            if weight <= self.budget {
                while s.bytes + weight > self.budget {
                    let Some((_, (old, w))) = s.lru.pop_lru() else { break };
                    s.bytes -= w;
                    evicted.push(old);
                }
                s.bytes += weight;
                s.lru.put((tenant, digest), (value.clone(), weight));
            }
            self.metrics.cache_size(self.kind, s.bytes, s.lru.len());
            value
        };
        self.metrics.cache_evicted(self.kind, evicted.len());
        drop(evicted);
        held
    }

    /// Counts the entry at what it weighs now (it grew: a call kept what it
    /// derived in it), evicting the least recently used others until the
    /// shelf fits; an entry that alone is over the budget is dropped.
    pub fn reweigh(&self, tenant: Tenant, digest: Digest) {
        let mut evicted = Vec::new();
        {
            let mut s = self.lock();
            let key = (tenant, digest);
            let Some((value, counted)) = s.lru.peek_mut(&key) else { return };
            let (old, new) = (*counted, value.weight());
            *counted = new;
            s.bytes = s.bytes - old + new;
            while s.bytes > self.budget {
                // The entry itself was just used: it is the most recent, so
                // it goes last.
                let Some((k, (v, w))) = s.lru.pop_lru() else { break };
                s.bytes -= w;
                evicted.push(v);
                if k == key {
                    break;
                }
            }
            self.metrics.cache_size(self.kind, s.bytes, s.lru.len());
        }
        self.metrics.cache_evicted(self.kind, evicted.len());
        drop(evicted);
    }

    /// Bytes held now.
    pub fn bytes(&self) -> u64 {
        self.lock().bytes
    }

    /// Entries held now.
    pub fn len(&self) -> usize {
        self.lock().lru.len()
    }

    /// Whether nothing is held.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The budget, bytes.
    pub fn budget(&self) -> u64 {
        self.budget
    }
}

/// The server's cache of recent maps and graph states, per tenant.
#[derive(Debug)]
pub struct StateCache {
    /// Maps (`--map-cache-bytes`).
    pub maps: ByteBoundedLru<MapState>,
    /// Graph states (`--graph-cache-bytes`).
    pub graphs: ByteBoundedLru<GraphState>,
}

impl StateCache {
    /// Largest default budget of each part: 256 MiB.
    pub const DEFAULT_BYTES: u64 = 256 << 20;

    /// The default budget of each part: 256 MiB, or 1/16 of the
    /// container's (else the machine's) memory when that is less, so that
    /// the two shelves and the default working memory budget (3/4) fit in
    /// the container together.
    pub fn default_bytes() -> u64 {
        Self::DEFAULT_BYTES.min(crate::api::admission::MemoryBudget::memory_limit() / 16)
    }

    /// A cache of `map_bytes` for maps and `graph_bytes` for graph states
    /// (0: nothing is kept, every reference misses), counting its lookups,
    /// size and evictions in a registry of its own (see
    /// [`StateCache::counted_in`]).
    pub fn new(map_bytes: u64, graph_bytes: u64) -> Self {
        Self::counted_in(map_bytes, graph_bytes, &Metrics::new())
    }

    /// [`StateCache::new`] counting in `metrics`.
    pub fn counted_in(map_bytes: u64, graph_bytes: u64, metrics: &Metrics) -> Self {
        Self { maps: ByteBoundedLru::new("map", map_bytes, metrics.clone()), graphs: ByteBoundedLru::new("graph", graph_bytes, metrics.clone()) }
    }
}

impl Default for StateCache {
    /// [`StateCache::default_bytes`] for each part.
    fn default() -> Self {
        Self::new(Self::default_bytes(), Self::default_bytes())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(w: usize, h: usize) -> OccupancyGrid {
        OccupancyGrid {
            resolution: 0.05,
            origin_x: 1.0,
            origin_y: -2.0,
            origin_yaw: 0.0,
            width: w,
            height: h,
            cells: (0..w * h).map(|i| [0u8, 100, 0xFF][i % 3]).collect(),
        }
    }

    #[test]
    fn digests_print_and_parse_back() {
        let d = MapState::new(grid(70, 130)).digest;
        let s = d.to_string();
        assert!(s.starts_with("blake3:") && s.len() == 71, "{s}");
        assert_eq!(Digest::parse("f", &s).unwrap(), d);
        for bad in ["", "blake3:", &s[..70], &s.to_uppercase(), &format!("{s}0"), "md5:00"] {
            let e = Digest::parse("map_update.base_digest", bad).unwrap_err();
            assert_eq!(e.path, "map_update.base_digest", "{bad}");
        }
    }

    #[test]
    fn a_patched_map_has_the_digest_of_the_same_map_sent_whole() {
        let base = MapState::new(grid(200, 150));
        let update = proto::MapUpdate {
            base_digest: base.digest.to_string(),
            resize: None,
            patches: vec![proto::MapPatch { x: 63, y: 64, width: 3, height: 2, data: vec![7; 6] }],
        };
        let patched = base.update(&update, &Cancel::new()).unwrap();
        let mut whole = grid(200, 150);
        for (j, i) in [(64, 63), (64, 64), (64, 65), (65, 63), (65, 64), (65, 65)] {
            whole.cells[j * 200 + i] = 7;
        }
        assert_eq!(patched.grid.cells, whole.cells);
        assert_eq!(patched.digest, MapState::new(whole).digest);
        assert_ne!(patched.digest, base.digest);
        // An empty update is the base itself.
        let same = base.update(&proto::MapUpdate { base_digest: String::new(), ..Default::default() }, &Cancel::new()).unwrap();
        assert_eq!(same.digest, base.digest);
    }

    #[test]
    fn a_grown_map_keeps_the_base_cells_at_their_place_and_its_digest_is_the_whole_maps() {
        let base = MapState::new(grid(10, 8));
        let resize = proto::MapResize { origin: Some(proto::Pose2D { x: 1.0 - 0.1, y: -2.0 - 0.15, yaw: 0.0 }), width: 15, height: 12 };
        let u = proto::MapUpdate { base_digest: String::new(), resize: Some(resize), patches: vec![] };
        let grown = base.update(&u, &Cancel::new()).unwrap();
        assert_eq!((grown.grid.width, grown.grid.height), (15, 12));
        for j in 0..12 {
            for i in 0..15 {
                let inside = (2..12).contains(&i) && (3..11).contains(&j);
                let want = if inside { base.grid.cells[(j - 3) * 10 + i - 2] } else { 0xFF };
                assert_eq!(grown.grid.cells[j * 15 + i], want, "cell ({i}, {j})");
            }
        }
        assert_eq!(grown.digest, MapState::new((*grown.grid).clone()).digest);
        // Not whole cells, or not containing the base: refused, by field.
        let mut off = u.clone();
        off.resize.as_mut().unwrap().origin.as_mut().unwrap().x += 0.01;
        assert_eq!(base.update(&off, &Cancel::new()).unwrap_err().path, "map_update.resize.origin");
        let mut small = u.clone();
        small.resize.as_mut().unwrap().width = 11;
        assert_eq!(base.update(&small, &Cancel::new()).unwrap_err().path, "map_update.resize");
        let mut turned = u;
        turned.resize.as_mut().unwrap().origin.as_mut().unwrap().yaw = 0.1;
        assert_eq!(base.update(&turned, &Cancel::new()).unwrap_err().path, "map_update.resize.origin.yaw");
    }

    #[test]
    fn patches_outside_the_map_or_of_the_wrong_size_are_refused_by_field() {
        let base = MapState::new(grid(20, 10));
        let try_patch = |p: proto::MapPatch| {
            let u = proto::MapUpdate { base_digest: String::new(), resize: None, patches: vec![proto::MapPatch::default(), p] };
            base.update(&u, &Cancel::new()).unwrap_err()
        };
        let ok = proto::MapPatch { x: 0, y: 0, width: 1, height: 1, data: vec![0] };
        assert_eq!(try_patch(proto::MapPatch { x: 20, ..ok.clone() }).path, "map_update.patches[0].width", "the first patch (empty) fails first");
        let u = |p: proto::MapPatch| proto::MapUpdate { base_digest: String::new(), resize: None, patches: vec![ok.clone(), p] };
        let err = |p| base.update(&u(p), &Cancel::new()).unwrap_err().path;
        assert_eq!(err(proto::MapPatch { x: 20, ..ok.clone() }), "map_update.patches[1].x");
        assert_eq!(err(proto::MapPatch { y: u32::MAX, ..ok.clone() }), "map_update.patches[1].y");
        assert_eq!(err(proto::MapPatch { data: vec![0, 0], ..ok.clone() }), "map_update.patches[1].data");
        assert_eq!(err(proto::MapPatch { data: vec![101], ..ok.clone() }), "map_update.patches[1].data[0]");
        assert_eq!(err(proto::MapPatch { height: 0, ..ok.clone() }), "map_update.patches[1].height");
    }

    fn kf(id: u64, x: f64) -> proto::Keyframe {
        proto::Keyframe { id, pose: Some(proto::keyframe::Pose::Planar(proto::Pose2D { x, y: 0.0, yaw: 0.0 })), view_score: 0.5 }
    }

    fn odom(a: u64, b: u64) -> proto::Edge {
        proto::Edge { from_id: a, to_id: b, kind: proto::EdgeKind::Odometry as i32, ..Default::default() }
    }

    fn chain(n: u64) -> proto::PoseGraph {
        proto::PoseGraph {
            keyframes: (0..n).map(|i| kf(i, i as f64)).collect(),
            edges: (1..n).map(|i| odom(i - 1, i)).collect(),
            robot_keyframe_id: Some(n - 1),
        }
    }

    #[test]
    fn an_updated_graph_has_the_digest_of_the_same_graph_sent_whole() {
        let lh = |id: u64, k: u64| proto::Lighthouse { id, keyframe_ids: vec![k] };
        let base = GraphState::new(chain(600), &[lh(1, 3)], &Cancel::new()).unwrap();
        let u = proto::GraphUpdate {
            base_digest: String::new(),
            added_keyframes: vec![kf(600, 600.0), kf(601, 601.0)],
            added_edges: vec![odom(599, 600), odom(600, 601), proto::Edge { kind: proto::EdgeKind::LoopClosure as i32, ..odom(601, 2) }],
            updated_keyframes: vec![kf(5, 5.5), kf(300, -1.0)],
            added_lighthouses: vec![lh(2, 601)],
            robot_keyframe_id: Some(601),
            moved_planar: None,
            moved_spatial: None,
        };
        let updated = base.update(&u, &Cancel::new()).unwrap();
        let mut whole = chain(602);
        whole.keyframes[5] = kf(5, 5.5);
        whole.keyframes[300] = kf(300, -1.0);
        whole.edges.push(proto::Edge { kind: proto::EdgeKind::LoopClosure as i32, ..odom(601, 2) });
        let sent = GraphState::new(whole, &[lh(1, 3), lh(2, 601)], &Cancel::new()).unwrap();
        assert!(updated.graph.keyframes() == sent.graph.keyframes());
        assert!(updated.graph.edges() == sent.graph.edges());
        assert_eq!(updated.digest, sent.digest);
        assert_ne!(updated.digest, base.digest);
        // The robot is no part of the digest.
        let mut other_robot = u.clone();
        other_robot.robot_keyframe_id = Some(0);
        assert_eq!(base.update(&other_robot, &Cancel::new()).unwrap().digest, updated.digest);
    }

    #[test]
    fn planar_moves_reconstruct_the_poses_bit_for_bit_and_bad_ones_are_refused() {
        let mut g = chain(300);
        if let Some(proto::keyframe::Pose::Planar(p)) = g.keyframes[7].pose.as_mut() {
            p.yaw = 0.25;
        }
        let base = GraphState::new(g.clone(), &[], &Cancel::new()).unwrap();
        let mut whole = g.clone();
        let (mut ids, mut xs, mut ys, mut yaws) = (vec![], vec![], vec![], vec![]);
        for k in [7usize, 100, 299] {
            let Some(proto::keyframe::Pose::Planar(p)) = whole.keyframes[k].pose.as_mut() else { unreachable!() };
            let old = *p;
            p.x += 1e-4;
            p.y = -0.0;
            p.yaw -= 3e-5;
            ids.push(k as u64);
            xs.push(old.x.to_bits() ^ p.x.to_bits());
            ys.push(old.y.to_bits() ^ p.y.to_bits());
            yaws.push(old.yaw.to_bits() ^ p.yaw.to_bits());
        }
        let moves = proto::PlanarMoves { ids, x_xor: xs, y_xor: ys, yaw_xor: yaws };
        let u = proto::GraphUpdate { moved_planar: Some(moves.clone()), robot_keyframe_id: Some(299), ..Default::default() };
        let moved = base.update(&u, &Cancel::new()).unwrap();
        let sent = GraphState::new(whole, &[], &Cancel::new()).unwrap();
        assert!(moved.graph.keyframes() == sent.graph.keyframes());
        assert_eq!(moved.digest, sent.digest);
        let yaws = |s: &GraphState| (0..300).map(|k| s.rotations.yaw(k).to_bits()).collect::<Vec<_>>();
        assert_eq!(yaws(&moved), yaws(&sent));
        // Moving again from the moved state XORs against the new yaws.
        let back = moved.update(&u, &Cancel::new()).unwrap();
        assert_eq!(back.digest, base.digest, "the same XORs again restore the base");
        let err = |m: proto::PlanarMoves| base.update(&proto::GraphUpdate { moved_planar: Some(m), ..u.clone() }, &Cancel::new()).unwrap_err().path;
        assert_eq!(err(proto::PlanarMoves { y_xor: vec![0], ..moves.clone() }), "graph_update.moved_planar.y_xor");
        assert_eq!(err(proto::PlanarMoves { ids: vec![7, 9999, 299], ..moves.clone() }), "graph_update.moved_planar.ids[1]");
        assert_eq!(err(proto::PlanarMoves { ids: vec![7, 7, 299], ..moves.clone() }), "graph_update.moved_planar.ids[1]");
        // A move to a non-finite coordinate is refused as the full pose would be.
        let nan = proto::PlanarMoves { x_xor: vec![0x7ff8_0000_0000_0000 ^ 7f64.to_bits(), 0, 0], ..moves.clone() };
        assert_eq!(err(nan), "graph_update.moved_planar.x_xor[0]");
        let both = proto::GraphUpdate { updated_keyframes: vec![kf(100, 1.0)], moved_planar: Some(moves), ..u };
        assert_eq!(base.update(&both, &Cancel::new()).unwrap_err().path, "graph_update.moved_planar.ids[1]");
    }

    /// A spatial keyframe at `x` whose quaternion is sent 3e-6 off unit
    /// length, as a robot's float32 pipeline might send it.
    fn kf3(id: u64, x: f64) -> proto::Keyframe {
        let q = nalgebra::UnitQuaternion::from_euler_angles(0.1, -0.2, 0.01 * x).into_inner() * (1.0 + 3e-6);
        proto::Keyframe {
            id,
            pose: Some(proto::keyframe::Pose::Spatial(proto::Pose3D {
                position: Some(proto::Vector3 { x, y: 0.5, z: 0.1 }),
                orientation: Some(proto::Quaternion { x: q.i, y: q.j, z: q.k, w: q.w }),
            })),
            view_score: 0.5,
        }
    }

    fn spatial_chain(n: u64) -> proto::PoseGraph {
        proto::PoseGraph { keyframes: (0..n).map(|i| kf3(i, i as f64)).collect(), ..chain(n) }
    }

    fn spatial_parts(kf: &mut proto::Keyframe) -> (&mut proto::Vector3, &mut proto::Quaternion) {
        let Some(proto::keyframe::Pose::Spatial(proto::Pose3D { position: Some(p), orientation: Some(q) })) = kf.pose.as_mut() else { unreachable!() };
        (p, q)
    }

    fn parts_of(kf: &proto::Keyframe) -> (proto::Vector3, proto::Quaternion) {
        let mut kf = *kf;
        let (p, q) = spatial_parts(&mut kf);
        (*p, *q)
    }

    /// The XORs that move `old` to `new`, as one row of `m`.
    fn push_move(m: &mut proto::SpatialMoves, id: u64, old: &mut proto::Keyframe, new: &mut proto::Keyframe) {
        let ((p, q), (np, nq)) = (spatial_parts(old), spatial_parts(new));
        m.ids.push(id);
        m.x_xor.push(p.x.to_bits() ^ np.x.to_bits());
        m.y_xor.push(p.y.to_bits() ^ np.y.to_bits());
        m.z_xor.push(p.z.to_bits() ^ np.z.to_bits());
        m.qx_xor.push(q.x.to_bits() ^ nq.x.to_bits());
        m.qy_xor.push(q.y.to_bits() ^ nq.y.to_bits());
        m.qz_xor.push(q.z.to_bits() ^ nq.z.to_bits());
        m.qw_xor.push(q.w.to_bits() ^ nq.w.to_bits());
    }

    #[test]
    fn spatial_moves_reconstruct_the_poses_bit_for_bit_and_bad_ones_are_refused() {
        let g = spatial_chain(300);
        let base = GraphState::new(g.clone(), &[], &Cancel::new()).unwrap();
        let mut whole = g.clone();
        let mut moves = proto::SpatialMoves::default();
        for k in [7usize, 100, 299] {
            let mut old = g.keyframes[k];
            let (p, q) = spatial_parts(&mut whole.keyframes[k]);
            p.x += 1e-4;
            p.z = -0.0;
            // Turned a little and scaled, still within 1e-5 of unit length.
            (q.x, q.y, q.z, q.w) = (q.x + 2e-6, q.y - 1e-6, q.z, q.w * (1.0 - 2e-6));
            push_move(&mut moves, k as u64, &mut old, &mut whole.keyframes[k]);
        }
        let u = proto::GraphUpdate { moved_spatial: Some(moves.clone()), robot_keyframe_id: Some(299), ..Default::default() };
        let moved = base.update(&u, &Cancel::new()).unwrap();
        let sent = GraphState::new(whole, &[], &Cancel::new()).unwrap();
        assert!(moved.graph.keyframes() == sent.graph.keyframes());
        assert_eq!(moved.digest, sent.digest);
        let quaternions = |s: &GraphState| (0..300).map(|k| s.rotations.quaternion(k).map(f64::to_bits)).collect::<Vec<_>>();
        assert_eq!(quaternions(&moved), quaternions(&sent), "the quaternions as sent, not normalized");
        assert_eq!(moved.bytes(), sent.bytes());
        assert_eq!(base.bytes(), GraphState::new(chain(300), &[], &Cancel::new()).unwrap().bytes() + 300 * 24, "32 bytes of rotation per keyframe, 8 for a yaw");
        // Moving again from the moved state XORs against the new bits.
        let back = moved.update(&u, &Cancel::new()).unwrap();
        assert_eq!(back.digest, base.digest, "the same XORs again restore the base");

        let err = |m: proto::SpatialMoves| base.update(&proto::GraphUpdate { moved_spatial: Some(m), ..u.clone() }, &Cancel::new()).unwrap_err();
        let path = |m: proto::SpatialMoves| err(m).path;
        assert_eq!(path(proto::SpatialMoves { qz_xor: vec![0], ..moves.clone() }), "graph_update.moved_spatial.qz_xor");
        assert_eq!(path(proto::SpatialMoves { ids: vec![7, 9999, 299], ..moves.clone() }), "graph_update.moved_spatial.ids[1]");
        assert_eq!(path(proto::SpatialMoves { ids: vec![7, 299, 299], ..moves.clone() }), "graph_update.moved_spatial.ids[2]");
        // Each bad value is refused as the full pose would be, naming its column.
        let at = |column: fn(&mut proto::SpatialMoves) -> &mut Vec<u64>, i: usize, to: f64, from: f64| {
            let mut m = moves.clone();
            column(&mut m)[i] = to.to_bits() ^ from.to_bits();
            err(m)
        };
        let (p0, q0) = parts_of(&g.keyframes[7]);
        assert_eq!(at(|m| &mut m.x_xor, 0, f64::NAN, p0.x).path, "graph_update.moved_spatial.x_xor[0]");
        assert_eq!(at(|m| &mut m.y_xor, 0, 2e9, p0.y).path, "graph_update.moved_spatial.y_xor[0]");
        assert_eq!(at(|m| &mut m.z_xor, 0, f64::INFINITY, p0.z).path, "graph_update.moved_spatial.z_xor[0]");
        assert_eq!(at(|m| &mut m.qx_xor, 0, f64::NAN, q0.x).path, "graph_update.moved_spatial.qx_xor[0]");
        assert_eq!(at(|m| &mut m.qy_xor, 0, f64::NEG_INFINITY, q0.y).path, "graph_update.moved_spatial.qy_xor[0]");
        assert_eq!(at(|m| &mut m.qz_xor, 0, f64::NAN, q0.z).path, "graph_update.moved_spatial.qz_xor[0]");
        let (_, q2) = parts_of(&g.keyframes[299]);
        assert_eq!(at(|m| &mut m.qw_xor, 2, f64::NAN, q2.w).path, "graph_update.moved_spatial.qw_xor[2]");
        let not_unit = at(|m| &mut m.qx_xor, 2, q2.x + 0.01, q2.x);
        assert_eq!(not_unit.path, "graph_update.moved_spatial.qw_xor[2]", "a quaternion that is not unit names qw_xor");
        assert!(not_unit.problem.starts_with("the moved orientation: must be a unit quaternion"), "{}", not_unit.problem);
        // Named elsewhere in the update, or of the other kind.
        let both = proto::GraphUpdate { updated_keyframes: vec![kf3(100, 1.0)], moved_spatial: Some(moves.clone()), ..u.clone() };
        assert_eq!(base.update(&both, &Cancel::new()).unwrap_err().path, "graph_update.moved_spatial.ids[1]");
        let planar = proto::PlanarMoves { ids: vec![100], x_xor: vec![1], y_xor: vec![0], yaw_xor: vec![0] };
        let e = base.update(&proto::GraphUpdate { moved_planar: Some(planar.clone()), ..u.clone() }, &Cancel::new()).unwrap_err();
        assert_eq!(e.path, "graph_update.moved_planar.ids[0]", "a spatial keyframe in moved_planar");
        assert!(e.problem.contains("moved_spatial"), "{}", e.problem);
        let planar_base = GraphState::new(chain(300), &[], &Cancel::new()).unwrap();
        let e = planar_base.update(&u, &Cancel::new()).unwrap_err();
        assert_eq!(e.path, "graph_update.moved_spatial.ids[0]", "a planar keyframe in moved_spatial");
        assert!(e.problem.contains("moved_planar"), "{}", e.problem);
        let twice = proto::GraphUpdate { moved_planar: Some(proto::PlanarMoves { ids: vec![7], ..planar }), ..u.clone() };
        let e = planar_base.update(&twice, &Cancel::new()).unwrap_err();
        assert_eq!(e.path, "graph_update.moved_spatial.ids[0]");
        assert!(e.problem.contains("also in moved_planar.ids[0]"), "{}", e.problem);
    }

    /// The digest covers the quaternions as sent: one that normalizes to
    /// the same unit quaternion but was sent otherwise is another state, so
    /// a held state never answers for bits a client's moves would XOR
    /// against wrongly.
    #[test]
    fn the_digest_covers_the_quaternions_as_sent() {
        let g = spatial_chain(4);
        let base = GraphState::new(g.clone(), &[], &Cancel::new()).unwrap();
        let (_, q) = parts_of(&g.keyframes[2]);
        let renormalized = (1..1000).find_map(|j| {
            let mut other = g.clone();
            let scale = 1.0 + f64::from(j) * f64::EPSILON;
            *spatial_parts(&mut other.keyframes[2]).1 = proto::Quaternion { x: q.x * scale, y: q.y * scale, z: q.z * scale, w: q.w * scale };
            let state = GraphState::new(other.clone(), &[], &Cancel::new()).unwrap();
            (state.graph.keyframes() == base.graph.keyframes()).then_some((other, state))
        });
        let (other, state) = renormalized.expect("a quaternion sent otherwise that normalizes to the same bits");
        assert_ne!(state.digest, base.digest);
        // Reached by a move, it is that state, bits as sent included.
        let mut m = proto::SpatialMoves::default();
        push_move(&mut m, 2, &mut g.keyframes[2].clone(), &mut other.keyframes[2].clone());
        let u = proto::GraphUpdate { moved_spatial: Some(m), robot_keyframe_id: Some(3), ..Default::default() };
        let moved = base.update(&u, &Cancel::new()).unwrap();
        assert_eq!(moved.digest, state.digest);
        assert_eq!(moved.rotations.quaternion(2).map(f64::to_bits), state.rotations.quaternion(2).map(f64::to_bits));
    }

    #[test]
    fn bad_graph_updates_are_refused_by_field() {
        let base = GraphState::new(chain(10), &[], &Cancel::new()).unwrap();
        let u = || proto::GraphUpdate { robot_keyframe_id: Some(9), ..Default::default() };
        let err = |u: proto::GraphUpdate| base.update(&u, &Cancel::new()).unwrap_err();
        let e = err(proto::GraphUpdate { added_keyframes: vec![kf(3, 0.0)], ..u() });
        assert_eq!(e.path, "graph_update.added_keyframes[0].id");
        assert!(e.problem.contains("already exists"), "{}", e.problem);
        assert_eq!(err(proto::GraphUpdate { added_edges: vec![odom(9, 77)], ..u() }).path, "graph_update.added_edges[0].to_id");
        assert_eq!(err(proto::GraphUpdate { updated_keyframes: vec![kf(77, 0.0)], ..u() }).path, "graph_update.updated_keyframes[0].id");
        assert_eq!(err(proto::GraphUpdate { updated_keyframes: vec![kf(1, 0.0), kf(1, 2.0)], ..u() }).path, "graph_update.updated_keyframes[1].id");
        assert_eq!(err(proto::GraphUpdate { robot_keyframe_id: Some(10), ..u() }).path, "graph_update.robot_keyframe_id");
        assert_eq!(err(proto::GraphUpdate { robot_keyframe_id: None, ..u() }).path, "graph_update.robot_keyframe_id");
        let spatial = proto::Keyframe {
            id: 20,
            pose: Some(proto::keyframe::Pose::Spatial(proto::Pose3D {
                position: Some(proto::Vector3::default()),
                orientation: Some(proto::Quaternion { w: 1.0, ..Default::default() }),
            })),
            view_score: 0.0,
        };
        assert_eq!(err(proto::GraphUpdate { added_keyframes: vec![spatial], ..u() }).path, "graph_update.added_keyframes[0].spatial");
        assert_eq!(
            err(proto::GraphUpdate { added_lighthouses: vec![proto::Lighthouse { id: 1, keyframe_ids: vec![] }], ..u() }).path,
            "graph_update.added_lighthouses[0].keyframe_ids"
        );
    }

    struct W(std::sync::atomic::AtomicU64);
    impl CacheWeight for W {
        fn weight(&self) -> u64 {
            self.0.load(std::sync::atomic::Ordering::Relaxed)
        }
    }
    fn w(weight: u64) -> Arc<W> {
        Arc::new(W(std::sync::atomic::AtomicU64::new(weight)))
    }

    #[test]
    fn an_entry_that_grows_is_counted_at_its_new_weight_and_evicts_older_ones() {
        let shelf: ByteBoundedLru<W> = ByteBoundedLru::new("test", 100, Metrics::new());
        let d = |i: u8| Digest([i; 32]);
        let t = Tenant::ANONYMOUS;
        for i in 0..3 {
            shelf.insert(t, d(i), w(30));
        }
        let grown = shelf.get(t, d(1)).unwrap();
        grown.0.store(60, std::sync::atomic::Ordering::Relaxed);
        shelf.reweigh(t, d(1));
        // 30 + 60 + 30 > 100: the least recently used (0) goes.
        assert_eq!(shelf.bytes(), 90);
        assert!(shelf.get(t, d(0)).is_none() && shelf.get(t, d(2)).is_some());
        // Grown past the whole budget: it goes too, and the count stays right.
        grown.0.store(200, std::sync::atomic::Ordering::Relaxed);
        shelf.reweigh(t, d(1));
        assert!(shelf.get(t, d(1)).is_none());
        assert!(shelf.bytes() <= 100, "{}", shelf.bytes());
        shelf.reweigh(t, d(7));
    }

    #[test]
    fn the_shelf_evicts_least_recently_used_first_and_never_exceeds_its_budget() {
        let shelf: ByteBoundedLru<W> = ByteBoundedLru::new("test", 100, Metrics::new());
        let d = |i: u8| Digest([i; 32]);
        let t = Tenant::ANONYMOUS;
        for i in 0..3 {
            shelf.insert(t, d(i), w(40));
            assert!(shelf.bytes() <= 100);
        }
        // 0 was evicted for 2; 1 and 2 remain.
        assert!(shelf.get(t, d(0)).is_none());
        assert!(shelf.get(t, d(1)).is_some());
        // 1 is now the most recent: 3 evicts 2.
        shelf.insert(t, d(3), w(40));
        assert!(shelf.get(t, d(2)).is_none());
        assert!(shelf.get(t, d(1)).is_some());
        // Too large alone: answered, not kept, nothing evicted.
        shelf.insert(t, d(9), w(101));
        assert!(shelf.get(t, d(9)).is_none());
        assert_eq!(shelf.len(), 2);
        // Another tenant does not see the entry.
        assert!(shelf.get(Tenant::of(Some(b"x"), None), d(1)).is_none());
        assert_ne!(Tenant::of(Some(b"x"), None), Tenant::of(None, Some(b"x")));
        let zero: ByteBoundedLru<W> = ByteBoundedLru::new("test", 0, Metrics::new());
        zero.insert(t, d(1), w(1));
        assert!(zero.is_empty());
    }
}
