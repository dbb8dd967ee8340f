//! [`Session`]: a [`Client`] that sends the map and the graph by reference
//! to the state the server last answered on, plus what changed.

use crate::diff::{graph_update, map_update};
use crate::{Client, proto, reason};
use prost::Message;
use std::future::Future;
use tonic::{Code, Status};

/// What a [`Session`] has sent and received so far.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SessionStats {
    /// Planning calls made through the session.
    pub calls: u64,
    /// Calls first sent with the map by reference (a `map_update`), hit or
    /// miss.
    pub map_references: u64,
    /// Calls first sent with the graph by reference (a `graph_update`),
    /// hit or miss.
    pub graph_references: u64,
    /// Calls the server refused for want of a referenced state
    /// (`MAP_NOT_FOUND` or `GRAPH_NOT_FOUND`), then sent again in full.
    pub misses: u64,
    /// Encoded size (`prost::Message::encoded_len`, before compression) of
    /// every request sent, full resends included, bytes. A request the
    /// client's retry policy repeats counts once.
    pub request_bytes: u64,
    /// Encoded size of every response received, bytes.
    pub response_bytes: u64,
}

/// The map the server last planned on, as sent, and its digest.
struct HeldMap {
    map: proto::OccupancyGrid,
    digest: String,
}

/// The graph and lighthouses the server last planned on, and their digest.
struct HeldGraph {
    graph: proto::PoseGraph,
    lighthouses: Vec<proto::Lighthouse>,
    digest: String,
}

/// A [`Client`] that remembers the map and the graph (with its
/// lighthouses) the server last planned on, and sends each later request
/// as an update of them: the map's changed cells and growth
/// ([`map_update`]), the graph's new and moved keyframes, new edges and
/// new lighthouses ([`graph_update`]). A robot keeps one session and
/// gives it every full request:
///
/// ```
/// # #[tokio::main(flavor = "current_thread")]
/// # async fn main() -> Result<(), Box<dyn std::error::Error>> {
/// # let server = alc_test_support::TestServer::start().await;
/// # let url = format!("http://{}", server.addr);
/// # let requests = vec![alc_scenarios::fig1_loop(); 3];
/// use alc_client::{Client, ClientConfig, Session};
/// let mut session = Session::new(Client::connect(ClientConfig::new(url)).await?);
/// for request in requests {
///     // The full map, graph and lighthouses, as for Client::compute_target.
///     let response = session.compute_target(request).await?;
///     assert!(response.outcome.is_some());
/// }
/// // The first call went in full, the next two by reference.
/// assert_eq!(session.stats().graph_references, 2);
/// # Ok(()) }
/// ```
///
/// The held copies cost the size of the map and of the graph in the
/// robot's memory. The answers are those of full requests: the server
/// rebuilds the same state, bit for bit, and a server that no longer holds
/// the referenced state (evicted, restarted, or another replica behind a
/// balancer) refuses with `FAILED_PRECONDITION`; the session then forgets
/// what it holds and sends the full request once more, so a miss costs one
/// round trip and one full request.
pub struct Session {
    client: Client,
    references: bool,
    map: Option<HeldMap>,
    graph: Option<HeldGraph>,
    stats: SessionStats,
}

impl std::fmt::Debug for Session {
    /// The counters and what is held, never the map or the graph.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Session")
            .field("references", &self.references)
            .field("map_digest", &self.map.as_ref().map(|m| &m.digest))
            .field("graph_digest", &self.graph.as_ref().map(|g| &g.digest))
            .field("stats", &self.stats)
            .finish()
    }
}

/// The fields of a planning request that may go by reference (a borrowed
/// view of the wire request; the server has its own `Parts`).
struct StateFields<'a> {
    map: &'a mut Option<proto::OccupancyGrid>,
    map_update: &'a mut Option<proto::MapUpdate>,
    graph: &'a mut Option<proto::PoseGraph>,
    lighthouses: &'a mut Vec<proto::Lighthouse>,
    graph_update: &'a mut Option<proto::GraphUpdate>,
}

/// A planning RPC a session can make: its request's state parts, how to
/// send it, and where its response says which state it planned on.
trait Rpc: Message + Sized {
    type Response: Message;
    fn parts(&mut self) -> StateFields<'_>;
    fn send<'a>(client: &'a mut Client, request: &'a Self) -> impl Future<Output = Result<Self::Response, Status>> + 'a;
    /// `map_digest` and `graph_digest` of the response.
    fn digests(response: &Self::Response) -> (&str, &str);
}

macro_rules! parts {
    ($r:expr) => {
        StateFields {
            map: &mut $r.map,
            map_update: &mut $r.map_update,
            graph: &mut $r.graph,
            lighthouses: &mut $r.lighthouses,
            graph_update: &mut $r.graph_update,
        }
    };
}

impl Rpc for proto::ComputeTargetRequest {
    type Response = proto::ComputeTargetResponse;
    fn parts(&mut self) -> StateFields<'_> {
        parts!(self)
    }
    fn send<'a>(client: &'a mut Client, request: &'a Self) -> impl Future<Output = Result<Self::Response, Status>> + 'a {
        client.compute_target_ref(request)
    }
    fn digests(response: &Self::Response) -> (&str, &str) {
        (&response.map_digest, &response.graph_digest)
    }
}

impl Rpc for proto::ShouldTriggerRequest {
    type Response = proto::ShouldTriggerResponse;
    fn parts(&mut self) -> StateFields<'_> {
        parts!(self)
    }
    fn send<'a>(client: &'a mut Client, request: &'a Self) -> impl Future<Output = Result<Self::Response, Status>> + 'a {
        client.should_trigger_ref(request)
    }
    fn digests(response: &Self::Response) -> (&str, &str) {
        response.plan.as_ref().map_or(("", ""), |p| (&p.map_digest, &p.graph_digest))
    }
}

/// Whether `s` says the server does not hold a state the request refers
/// to.
fn is_miss(s: &Status) -> bool {
    s.code() == Code::FailedPrecondition
        && reason(s).is_some_and(|r| r == proto::status::REASON_MAP_NOT_FOUND || r == proto::status::REASON_GRAPH_NOT_FOUND)
}

impl Session {
    /// A session over `client` that sends references once the server has
    /// answered a first full request.
    pub fn new(client: Client) -> Self {
        Self::with_references(client, true)
    }

    /// A session over `client` that sends references when `references` is
    /// true (as [`Session::new`]), and every request in full, holding
    /// nothing, when false; the counters are kept either way, to compare
    /// the two.
    pub fn with_references(client: Client, references: bool) -> Self {
        Self { client, references, map: None, graph: None, stats: SessionStats::default() }
    }

    /// The client the session sends through, e.g. for a call that should
    /// not go by reference.
    pub fn client(&mut self) -> &mut Client {
        &mut self.client
    }

    /// The counters so far.
    pub fn stats(&self) -> SessionStats {
        self.stats
    }

    /// Drops the held map and graph: the next request goes in full. For a
    /// robot whose SLAM restarted, or that switches servers.
    pub fn forget(&mut self) {
        self.map = None;
        self.graph = None;
    }

    /// `ComputeTarget` with the state of `full` (its map, graph and
    /// lighthouses in full, no updates): sent by reference where it is an
    /// update of the state the server last answered on, in full again after
    /// a miss. The answer is the one `full` gets.
    ///
    /// On success the session holds the state of `full` with the digests
    /// of the response (a part whose digest is empty, from a server that
    /// does not keep states, is not held). On an error other than a miss
    /// the held state stays as it was. A part already sent as an update in
    /// `full` (`map_update` or `graph_update` set) goes as it is and is not
    /// held.
    pub async fn compute_target(&mut self, full: proto::ComputeTargetRequest) -> Result<proto::ComputeTargetResponse, Status> {
        self.call(full).await
    }

    /// `ShouldTrigger`, as [`Session::compute_target`]; the digests are
    /// those of the response's `plan`.
    pub async fn should_trigger(&mut self, full: proto::ShouldTriggerRequest) -> Result<proto::ShouldTriggerResponse, Status> {
        self.call(full).await
    }

    /// `CalibrateLoopClosure` through the session's client, as
    /// [`Client::calibrate_loop_closure`]: it carries no state, so nothing
    /// goes by reference, and it is not counted in [`Session::stats`]
    /// (which counts planning calls).
    pub async fn calibrate_loop_closure(
        &mut self,
        request: proto::CalibrateLoopClosureRequest,
    ) -> Result<proto::CalibrateLoopClosureResponse, Status> {
        self.client.calibrate_loop_closure(request).await
    }

    async fn call<R: Rpc>(&mut self, mut request: R) -> Result<R::Response, Status> {
        self.stats.calls += 1;
        // The full parts replaced by updates, kept for a resend and then
        // held.
        let mut full_map = None;
        let mut full_graph = None;
        if self.references {
            let parts = request.parts();
            if let (Some(held), Some(map), None) = (&self.map, parts.map.as_ref(), parts.map_update.as_ref())
                && let Some(update) = map_update(&held.map, &held.digest, map)
            {
                *parts.map_update = Some(update);
                full_map = parts.map.take();
                self.stats.map_references += 1;
            }
            if let (Some(held), Some(graph), None) = (&self.graph, parts.graph.as_ref(), parts.graph_update.as_ref())
                && let Some(update) = graph_update(&held.graph, &held.lighthouses, &held.digest, graph, parts.lighthouses)
            {
                *parts.graph_update = Some(update);
                full_graph = Some((parts.graph.take(), std::mem::take(parts.lighthouses)));
                self.stats.graph_references += 1;
            }
        }
        let mut result = self.send(&request).await;
        if let Err(s) = &result
            && is_miss(s)
            && (full_map.is_some() || full_graph.is_some())
        {
            tracing::debug!(reason = ?reason(s), "the server does not hold the referenced state; sending it in full: {}", s.message());
            self.stats.misses += 1;
            self.forget();
            let parts = request.parts();
            if let Some(map) = full_map.take() {
                *parts.map = Some(map);
                *parts.map_update = None;
            }
            if let Some((graph, lighthouses)) = full_graph.take() {
                *parts.graph = graph;
                *parts.lighthouses = lighthouses;
                *parts.graph_update = None;
            }
            result = self.send(&request).await;
        }
        let response = result?;
        if self.references {
            let (map_digest, graph_digest) = R::digests(&response);
            let parts = request.parts();
            let map = full_map.or_else(|| parts.map.take());
            self.map = map.filter(|_| !map_digest.is_empty()).map(|map| HeldMap { map, digest: map_digest.to_owned() });
            let graph = match full_graph {
                Some((graph, lighthouses)) => graph.map(|g| (g, lighthouses)),
                None => parts.graph.take().map(|g| (g, std::mem::take(parts.lighthouses))),
            };
            self.graph = graph
                .filter(|_| !graph_digest.is_empty())
                .map(|(graph, lighthouses)| HeldGraph { graph, lighthouses, digest: graph_digest.to_owned() });
        }
        Ok(response)
    }

    /// Sends `request` once (with the client's retries), counting bytes.
    async fn send<R: Rpc>(&mut self, request: &R) -> Result<R::Response, Status> {
        self.stats.request_bytes += request.encoded_len() as u64;
        let response = R::send(&mut self.client, request).await?;
        self.stats.response_bytes += response.encoded_len() as u64;
        Ok(response)
    }
}
