//! Requests through an [`alc_client::Session`] and what they cost: bytes
//! sent and received per call, the split between the map and the graph,
//! references and misses, round-trip times.

use super::explore;
use alc_client::{Session, SessionStats};
use alc_wire as proto;
use prost::Message;

/// What one `ShouldTrigger` call cost on the wire, as a
/// [`SessionPlanner`] measured it.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct CallTraffic {
    /// Encoded size of the request(s) sent (before compression), a full
    /// resend after a miss included, bytes.
    pub request_bytes: u64,
    /// Encoded size of the response, bytes.
    pub response_bytes: u64,
    /// Of the first request sent: the encoded size of its map part (the
    /// full map, or the map update when it went by reference), bytes.
    pub map_bytes: u64,
    /// The same for the graph part: the graph and the lighthouses, or the
    /// graph update.
    pub graph_bytes: u64,
    /// Cells in the patches of the map update (0 when the map went in
    /// full).
    pub patched_cells: u64,
    /// Keyframes the graph update moved (a SLAM optimization moves them
    /// all; 0 when the graph went in full).
    pub moved_keyframes: u64,
    /// Whether the map went by reference.
    pub map_reference: bool,
    /// Whether the graph went by reference.
    pub graph_reference: bool,
    /// Whether the server missed a referenced state (the request then went
    /// again in full).
    pub miss: bool,
    /// Wall time of the call through the session (the client's diff, the
    /// round trip, a resend), s.
    pub seconds: f64,
}

/// The sizes of a request's parts as the session sends them.
#[derive(Default)]
struct SentSizes {
    map_bytes: u64,
    graph_bytes: u64,
    patched_cells: u64,
    moved_keyframes: u64,
}

/// The state the server last answered on, as [`SessionPlanner`] keeps it
/// to size the updates the session sends.
struct Sent {
    map: Option<proto::OccupancyGrid>,
    map_digest: String,
    graph: Option<proto::PoseGraph>,
    lighthouses: Vec<proto::Lighthouse>,
    graph_digest: String,
}

/// [`explore::Planner`] through an [`alc_client::Session`]: every request
/// goes in full to the session, which sends it by reference (or in full,
/// with references off). One per robot; each call's cost is kept as a
/// [`CallTraffic`].
pub struct SessionPlanner {
    handle: tokio::runtime::Handle,
    session: Session,
    references: bool,
    sent: Option<Sent>,
    last: Option<CallTraffic>,
}

impl std::fmt::Debug for SessionPlanner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SessionPlanner").finish_non_exhaustive()
    }
}

impl SessionPlanner {
    /// Calls go through a session over `client` on the runtime of
    /// `handle`, by reference when `references` is true. The simulation must
    /// not run on that runtime's own threads (it blocks on each call).
    pub fn new(handle: tokio::runtime::Handle, client: alc_client::Client, references: bool) -> Self {
        Self { handle, session: Session::with_references(client, references), references, sent: None, last: None }
    }

    /// The session's counters since it was made.
    pub fn stats(&self) -> SessionStats {
        self.session.stats()
    }

    /// The encoded sizes of the map part and of the graph part of what the
    /// session sends for `request`, given what went by reference.
    fn part_bytes(&self, request: &proto::ShouldTriggerRequest, map_reference: bool, graph_reference: bool) -> SentSizes {
        let full_map = request.map.as_ref().map_or(0, |m| m.encoded_len());
        let full_graph = request.graph.as_ref().map_or(0, |g| g.encoded_len()) + request.lighthouses.iter().map(|l| l.encoded_len()).sum::<usize>();
        let sent = self.sent.as_ref();
        let mut parts = SentSizes { map_bytes: full_map as u64, graph_bytes: full_graph as u64, ..SentSizes::default() };
        if let (true, Some((base, digest)), Some(new)) = (map_reference, sent.and_then(|s| s.map.as_ref().map(|m| (m, &s.map_digest))), request.map.as_ref())
            && let Some(u) = alc_client::map_update(base, digest, new)
        {
            parts.map_bytes = u.encoded_len() as u64;
            parts.patched_cells = u.patches.iter().map(|p| u64::from(p.width) * u64::from(p.height)).sum();
        }
        if let (true, Some((base, lighthouses, digest)), Some(new)) =
            (graph_reference, sent.and_then(|s| s.graph.as_ref().map(|g| (g, &s.lighthouses, &s.graph_digest))), request.graph.as_ref())
            && let Some(u) = alc_client::graph_update(base, lighthouses, digest, new, &request.lighthouses)
        {
            parts.graph_bytes = u.encoded_len() as u64;
            let moved = u.moved_planar.as_ref().map_or(0, |m| m.ids.len()) + u.moved_spatial.as_ref().map_or(0, |m| m.ids.len());
            parts.moved_keyframes = (u.updated_keyframes.len() + moved) as u64;
        }
        parts
    }
}

impl explore::Planner for SessionPlanner {
    fn should_trigger(&mut self, request: proto::ShouldTriggerRequest) -> Result<proto::ShouldTriggerResponse, String> {
        let before = self.session.stats();
        let kept = request.clone();
        let started = std::time::Instant::now();
        let result = self.handle.block_on(self.session.should_trigger(request));
        let seconds = started.elapsed().as_secs_f64();
        let after = self.session.stats();
        let (map_reference, graph_reference) = (after.map_references > before.map_references, after.graph_references > before.graph_references);
        let SentSizes { map_bytes, graph_bytes, patched_cells, moved_keyframes } = self.part_bytes(&kept, map_reference, graph_reference);
        self.last = Some(CallTraffic {
            request_bytes: after.request_bytes - before.request_bytes,
            response_bytes: after.response_bytes - before.response_bytes,
            map_bytes,
            graph_bytes,
            patched_cells,
            moved_keyframes,
            map_reference,
            graph_reference,
            miss: after.misses > before.misses,
            seconds,
        });
        let response = result.map_err(|s| format!("ShouldTrigger: {:?}: {}", s.code(), s.message()))?;
        if self.references {
            let (map_digest, graph_digest) = response.plan.as_ref().map_or((String::new(), String::new()), |p| (p.map_digest.clone(), p.graph_digest.clone()));
            let proto::ShouldTriggerRequest { map, graph, lighthouses, .. } = kept;
            self.sent = Some(Sent { map, map_digest, graph, lighthouses, graph_digest });
        }
        Ok(response)
    }

    fn last_traffic(&self) -> Option<CallTraffic> {
        self.last
    }

    fn new_robot(&mut self) {
        self.session.forget();
        self.sent = None;
        self.last = None;
    }
}

/// The calls of one run or many, summed.
#[derive(Clone, Debug, Default)]
pub struct Traffic {
    /// Calls.
    pub calls: u64,
    /// Request bytes (encoded, before compression), resends included.
    pub request_bytes: u64,
    /// Response bytes (encoded).
    pub response_bytes: u64,
    /// Bytes of the map parts of the requests (full maps or updates).
    pub map_bytes: u64,
    /// Bytes of the graph parts (graphs and lighthouses, or updates).
    pub graph_bytes: u64,
    /// Calls whose map went by reference.
    pub map_references: u64,
    /// Calls whose graph went by reference.
    pub graph_references: u64,
    /// Calls the server missed a referenced state on.
    pub misses: u64,
    /// Round trip of every call, s, sorted.
    pub seconds: Vec<f64>,
}

impl Traffic {
    /// The sum of `calls`.
    pub fn of<'a>(calls: impl IntoIterator<Item = &'a CallTraffic>) -> Self {
        let mut t = Self::default();
        for c in calls {
            t.calls += 1;
            t.request_bytes += c.request_bytes;
            t.response_bytes += c.response_bytes;
            t.map_bytes += c.map_bytes;
            t.graph_bytes += c.graph_bytes;
            t.map_references += u64::from(c.map_reference);
            t.graph_references += u64::from(c.graph_reference);
            t.misses += u64::from(c.miss);
            t.seconds.push(c.seconds);
        }
        t.seconds.sort_by(f64::total_cmp);
        t
    }

    fn per_call(&self, bytes: u64) -> f64 {
        if self.calls == 0 { f64::NAN } else { bytes as f64 / self.calls as f64 }
    }

    /// Mean request bytes per call.
    pub fn request_per_call(&self) -> f64 {
        self.per_call(self.request_bytes)
    }

    /// Mean response bytes per call.
    pub fn response_per_call(&self) -> f64 {
        self.per_call(self.response_bytes)
    }

    /// Mean map-part bytes per call.
    pub fn map_per_call(&self) -> f64 {
        self.per_call(self.map_bytes)
    }

    /// Mean graph-part bytes per call.
    pub fn graph_per_call(&self) -> f64 {
        self.per_call(self.graph_bytes)
    }

    /// The `p` quantile (0..=1, nearest rank) of the round trips, ms; NaN
    /// without calls.
    pub fn latency_ms(&self, p: f64) -> f64 {
        let n = self.seconds.len();
        if n == 0 {
            return f64::NAN;
        }
        self.seconds[(((n - 1) as f64) * p).round() as usize] * 1e3
    }
}
