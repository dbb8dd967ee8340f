//! The per-request limits (`--max-grid-cells`, `--max-keyframes`, …) and
//! the counts they look at, taken from a decoded request or from its wire
//! bytes (`crate::server::wire`), so that both refuse the same requests
//! with the same words.

use crate::api::resolve::{CachedBases, Parts};
use crate::proto;
use alc_core::candidates::WorkLimits;

/// Per-request limits, checked before the work they bound. Each is a flag
/// and an environment variable of `alc-server`; a request past one gets
/// `RESOURCE_EXHAUSTED` naming the field and the flag.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Limits {
    /// Most grid cells (`width × height`) a request may carry.
    pub max_grid_cells: u64,
    /// Most keyframes a request's graph may carry.
    pub max_keyframes: usize,
    /// Most edges a request's graph may carry.
    pub max_edges: usize,
    /// Most lighthouses a request may carry.
    pub max_lighthouses: usize,
    /// Most rectangles a map update may carry.
    pub max_map_patches: usize,
    /// Most keyframe ids one lighthouse may name.
    pub max_lighthouse_keyframes: usize,
    /// Most candidates `N_τ` (checked after the graph distances, before any
    /// cluster is built).
    pub max_candidates: usize,
    /// Most cluster members `Σ |V(τ)|` over all candidates (construction
    /// stops as soon as the count passes it).
    pub max_cluster_members: usize,
    /// Member keyframe ids reported per candidate (`member_count` always
    /// gives the full count).
    pub max_member_ids: usize,
    /// Largest response, bytes: a request whose response could be larger
    /// is refused before the search.
    pub max_response_bytes: usize,
    /// Most attempts a `CalibrateLoopClosure` request may carry.
    pub max_attempts: usize,
    /// Most members over all of its attempts: each costs one term in every
    /// evaluation of the fit.
    pub max_attempt_members: usize,
}

impl Default for Limits {
    /// 4096 × 4096 cells, 200,000 keyframes, 1,000,000 edges, 10,000
    /// lighthouses of up to 1,000 keyframes, 100,000 map update
    /// rectangles, 100,000 candidates holding
    /// 16,777,216 members, 1,000 member ids per candidate, 64 MiB responses,
    /// 20,000 calibration attempts holding 500,000 members:
    /// far beyond a building, well within the default message size.
    fn default() -> Self {
        let work = WorkLimits::default();
        Self {
            max_grid_cells: 4096 * 4096,
            max_keyframes: 200_000,
            max_edges: 1_000_000,
            max_lighthouses: 10_000,
            max_map_patches: 100_000,
            max_lighthouse_keyframes: 1_000,
            max_candidates: work.max_candidates,
            max_cluster_members: work.max_cluster_members,
            max_member_ids: 1_000,
            max_response_bytes: alc_wire::MAX_MESSAGE_BYTES,
            max_attempts: 20_000,
            max_attempt_members: 500_000,
        }
    }
}

impl Limits {
    /// Why a `CalibrateLoopClosure` request of `attempts` attempts holding
    /// `members` members in all is refused (`RESOURCE_EXHAUSTED`, naming
    /// the field and the flag), or `None`.
    pub fn attempts_refusal(&self, attempts: usize, members: usize) -> Option<String> {
        if attempts > self.max_attempts {
            return Some(format!(
                "attempts: {attempts} attempts is more than this server accepts ({}, set by --max-attempts)",
                self.max_attempts
            ));
        }
        if members > self.max_attempt_members {
            return Some(format!(
                "attempts: {members} members in all is more than this server accepts ({}, set by --max-attempt-members)",
                self.max_attempt_members
            ));
        }
        None
    }

    /// The limits of candidate construction.
    pub fn work(&self) -> WorkLimits {
        WorkLimits { max_candidates: self.max_candidates, max_cluster_members: self.max_cluster_members }
    }
}

/// What the per-request limits look at, counted either on a decoded
/// request or on its undecoded wire bytes, so that both refuse the same
/// requests with the same message ([`Limits::refusal`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RequestCounts {
    /// The map's `width`, `height` and the cells actually sent (the length
    /// of `data`), when the request has a map.
    pub map: Option<(u32, u32, u64)>,
    /// Keyframes of the request's `graph`.
    pub keyframes: usize,
    /// Edges of the request's `graph`.
    pub edges: usize,
    /// Keyframe entries of the request's `graph_update`: added, updated
    /// and moved. A valid update names each base keyframe at most once,
    /// so they are at most the keyframes of the state it makes.
    pub update_keyframes: usize,
    /// Edges the request's `graph_update` adds.
    pub update_edges: usize,
    /// The graph a `graph_update` makes with its base, once the base is
    /// known ([`RequestCounts::of_state`]).
    pub updated: Option<UpdatedGraph>,
    /// Lighthouses.
    pub lighthouses: usize,
    /// The first lighthouse naming more than
    /// [`Limits::max_lighthouse_keyframes`] ids: its index and its count.
    pub long_lighthouse: Option<(usize, usize)>,
    /// Rectangles of a map update.
    pub patches: usize,
}

/// The size of the graph a `graph_update` makes: its base's keyframes and
/// edges and those it adds. Updated and moved keyframes replace the base's
/// own, so the state has exactly `base + added` keyframes, as the same
/// graph sent in full has.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct UpdatedGraph {
    /// Keyframes of the base graph.
    pub base_keyframes: usize,
    /// Keyframes the update adds.
    pub added_keyframes: usize,
    /// Edges of the base graph.
    pub base_edges: usize,
    /// Edges the update adds.
    pub added_edges: usize,
}

impl Limits {
    /// Why a request of these counts is refused (the message of its
    /// `RESOURCE_EXHAUSTED`, naming the field the request carried and the
    /// flag), or `None` within the limits. The first limit passed, in a
    /// fixed order: map, keyframes (the graph's, the update's entries, the
    /// updated graph's), edges (likewise), lighthouses, one lighthouse's
    /// ids.
    pub fn refusal(&self, c: &RequestCounts) -> Option<String> {
        // The cells actually sent: a width × height that does not match
        // them is malformed, and validation says so (INVALID_ARGUMENT).
        if let Some((width, height, cells)) = c.map
            && cells > self.max_grid_cells
        {
            return Some(format!(
                "map: {width} × {height} = {cells} cells is more than this server accepts ({}, set by --max-grid-cells)",
                self.max_grid_cells
            ));
        }
        if c.keyframes > self.max_keyframes {
            return Some(format!(
                "graph.keyframes: {} keyframes is more than this server accepts ({}, set by --max-keyframes)",
                c.keyframes, self.max_keyframes
            ));
        }
        if c.update_keyframes > self.max_keyframes {
            return Some(format!(
                "graph_update: {} keyframes added, updated or moved is more than this server accepts ({}, set by --max-keyframes)",
                c.update_keyframes, self.max_keyframes
            ));
        }
        if let Some(u) = c.updated
            && u.base_keyframes + u.added_keyframes > self.max_keyframes
        {
            return Some(format!(
                "graph_update.added_keyframes: the graph this update makes has {} keyframes ({} of its base and {} added; \
                 updated and moved ones replace theirs), more than this server accepts ({}, set by --max-keyframes)",
                u.base_keyframes + u.added_keyframes,
                u.base_keyframes,
                u.added_keyframes,
                self.max_keyframes
            ));
        }
        if c.edges > self.max_edges {
            return Some(format!(
                "graph.edges: {} edges is more than this server accepts ({}, set by --max-edges)",
                c.edges, self.max_edges
            ));
        }
        if c.update_edges > self.max_edges {
            return Some(format!(
                "graph_update.added_edges: {} edges is more than this server accepts ({}, set by --max-edges)",
                c.update_edges, self.max_edges
            ));
        }
        if let Some(u) = c.updated
            && u.base_edges + u.added_edges > self.max_edges
        {
            return Some(format!(
                "graph_update.added_edges: the graph this update makes has {} edges ({} of its base and {} added), \
                 more than this server accepts ({}, set by --max-edges)",
                u.base_edges + u.added_edges,
                u.base_edges,
                u.added_edges,
                self.max_edges
            ));
        }
        if c.lighthouses > self.max_lighthouses {
            return Some(format!(
                "lighthouses: {} lighthouses is more than this server accepts ({}, set by --max-lighthouses)",
                c.lighthouses, self.max_lighthouses
            ));
        }
        if c.patches > self.max_map_patches {
            return Some(format!(
                "map_update.patches: {} rectangles is more than this server accepts ({}, set by --max-map-patches); send the full map",
                c.patches, self.max_map_patches
            ));
        }
        if let Some((i, ids)) = c.long_lighthouse
            && ids > self.max_lighthouse_keyframes
        {
            return Some(format!(
                "lighthouses[{i}].keyframe_ids: {ids} keyframes is more than this server accepts per lighthouse ({}, set by --max-lighthouse-keyframes)",
                self.max_lighthouse_keyframes
            ));
        }
        None
    }
}

impl RequestCounts {
    /// What `request` carries itself, as the limits count it: before any
    /// cached state it refers to is looked up. O(lighthouses).
    pub fn carried_by(request: &Parts, max_lighthouse_keyframes: usize) -> Self {
        let this = request;
        let g = this.graph.as_ref();
        let u = this.graph_update.as_ref();
        let added_lighthouses = u.map_or(&[][..], |u| &u.added_lighthouses[..]);
        let all_lighthouses = this.lighthouses.iter().chain(added_lighthouses);
        Self {
            map: this.map.as_ref().map(|m| (m.width, m.height, m.data.len() as u64)),
            keyframes: g.map_or(0, |g| g.keyframes.len()),
            edges: g.map_or(0, |g| g.edges.len()),
            update_keyframes: u.map_or(0, |u| u.added_keyframes.len() + u.updated_keyframes.len() + moves(u)),
            update_edges: u.map_or(0, |u| u.added_edges.len()),
            updated: None,
            lighthouses: this.lighthouses.len() + added_lighthouses.len(),
            long_lighthouse: all_lighthouses
                .enumerate()
                .find(|(_, lh)| lh.keyframe_ids.len() > max_lighthouse_keyframes)
                .map(|(i, lh)| (i, lh.keyframe_ids.len())),
            patches: this.map_update.as_ref().map_or(0, |m| m.patches.len()),
        }
    }

    /// The counts of the state the request makes with the cached states it
    /// builds on (`carried` are its own counts, [`RequestCounts::carried_by`]),
    /// and the working memory that state may need
    /// ([`crate::api::admission::estimate_memory_of`]).
    pub(crate) fn of_state(request: &Parts, bases: &CachedBases, carried: &RequestCounts) -> (RequestCounts, u64) {
        let p = request;
        let mut c = *carried;
        let mut cells = carried.map.map_or(0, |m| m.2);
        if let (Some(b), Some(u)) = (&bases.map, &p.map_update) {
            let (w, h) = b.updated_size(u);
            let total = u64::from(w) * u64::from(h);
            c.map = Some((w, h, total));
            cells = total + u.patches.iter().map(|p| p.data.len() as u64).sum::<u64>();
        }
        let mut ids: usize = p.lighthouses.iter().map(|l| l.keyframe_ids.len()).sum();
        let mut information: usize = p.graph.as_ref().map_or(0, |g| g.edges.iter().map(|e| e.information.len()).sum());
        // The keyframes and edges the working memory is for: the request's
        // graph, or the updated graph with the update's entries (decoded
        // beside it while the update is applied).
        let (mut keyframes, mut edges) = (carried.keyframes, carried.edges);
        if let (Some(b), Some(u)) = (&bases.graph, &p.graph_update) {
            let (k, e, l) = b.updated_counts(u);
            c.updated = Some(UpdatedGraph {
                base_keyframes: k - u.added_keyframes.len(),
                added_keyframes: u.added_keyframes.len(),
                base_edges: e - u.added_edges.len(),
                added_edges: u.added_edges.len(),
            });
            keyframes = k + u.updated_keyframes.len() + moves(u);
            edges = e;
            c.lighthouses = l;
            ids = b.lighthouse_keyframe_ids() + u.added_lighthouses.iter().map(|l| l.keyframe_ids.len()).sum::<usize>();
            information = b.information_values() + u.added_edges.iter().map(|e| e.information.len()).sum::<usize>();
        }
        let memory = crate::api::admission::estimate_memory_of(keyframes, edges, cells, ids, information);
        (c, memory)
    }
}

/// Entries of an update's `moved_planar` and `moved_spatial`: the longest
/// column of each (what decoding them costs per entry), added up.
fn moves(u: &proto::GraphUpdate) -> usize {
    let planar = u.moved_planar.as_ref().map_or(0, |m| [m.ids.len(), m.x_xor.len(), m.y_xor.len(), m.yaw_xor.len()].into_iter().max().unwrap_or(0));
    let spatial = u.moved_spatial.as_ref().map_or(0, |m| {
        [m.ids.len(), m.x_xor.len(), m.y_xor.len(), m.z_xor.len(), m.qx_xor.len(), m.qy_xor.len(), m.qz_xor.len(), m.qw_xor.len()]
            .into_iter()
            .max()
            .unwrap_or(0)
    });
    planar + spatial
}
