//! alc's wire types: what travels between a robot and the server.
//!
//! * The prost messages and the tonic client and server stubs generated
//!   from `proto/alc/v1/alc.proto`, at the crate root (`ComputeTargetRequest`,
//!   `active_loop_closure_client`, …), and the encoded descriptor set
//!   ([`FILE_DESCRIPTOR_SET`]) for gRPC reflection.
//! * Their canonical proto3 JSON mapping, as grpcurl reads and writes it
//!   (`json`, with the feature of that name).
//! * The protocol's constants that both sides need: the bounds the server
//!   validates against ([`limits`]), and how a status says why it was
//!   refused and whether to retry ([`status`]).
//!
//! It must not depend on the planning core, on a transport (tonic's
//! channel or server), on tokio, or on anything of the server: a robot's
//! client links it.

#[allow(missing_docs, clippy::all, clippy::pedantic)]
mod generated {
    tonic::include_proto!("alc.v1");
}
pub use generated::*;

#[cfg(feature = "json")]
pub mod json;

/// Encoded descriptor set of the proto, served by gRPC reflection and read
/// by the `json` mapping.
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("alc_descriptor");

/// The gRPC service name of the planning API.
pub const SERVICE_NAME: &str = "alc.v1.ActiveLoopClosure";

/// Largest message, bytes, that the server accepts and sends by default
/// (64 MiB); a client that receives responses of such a request needs the
/// same limit.
pub const MAX_MESSAGE_BYTES: usize = 64 * 1024 * 1024;

/// Bounds of the protocol that the server validates, for clients that want
/// to check before they send (the CLI's renderer does).
pub mod limits {
    /// Largest absolute coordinate (metres) of any pose, map origin or
    /// lighthouse: far beyond any building, small enough that squared
    /// distances stay exact to well below a millimetre.
    pub const MAX_COORDINATE: f64 = 1e9;

    /// Largest map resolution, metres per cell.
    pub const MAX_RESOLUTION: f64 = 100.0;

    /// Most `excluded` areas one request may carry.
    pub const MAX_EXCLUDED_AREAS: usize = 1024;
}

/// How the server says why it refused a call, beyond the status code: a
/// `google.rpc.ErrorInfo` in the status details (`grpc-status-details-bin`)
/// with [`ERROR_DOMAIN`](status::ERROR_DOMAIN) and one of the reasons
/// below, and a `google.rpc.RetryInfo` with the delay to wait when a retry
/// is worth it. Clients decide on these, never on the message text.
pub mod status {
    /// The `domain` of every `ErrorInfo` the server attaches.
    pub const ERROR_DOMAIN: &str = "alc.v1";

    /// `RESOURCE_EXHAUSTED`: every planning worker is busy and the queue is
    /// full. Retry with backoff, here or on another replica. (A request
    /// over a size limit is also `RESOURCE_EXHAUSTED`, but carries no such
    /// reason, and retrying it would fail again.)
    pub const REASON_OVERLOADED: &str = "OVERLOADED";

    /// `UNAVAILABLE`: the server is draining before it stops. Retry on
    /// another replica.
    pub const REASON_SHUTTING_DOWN: &str = "SHUTTING_DOWN";

    /// `FAILED_PRECONDITION`: the request refers to a map (by
    /// `map_update.base_digest`) that this server does not hold: evicted
    /// from its cache, never sent to this replica, or lost in a restart.
    /// The ErrorInfo's metadata names the `field` and the `digest`. Send the
    /// full map.
    pub const REASON_MAP_NOT_FOUND: &str = "MAP_NOT_FOUND";

    /// `FAILED_PRECONDITION`: as [`REASON_MAP_NOT_FOUND`], for a graph state
    /// (`graph_update.base_digest`). Send the full graph and lighthouses.
    pub const REASON_GRAPH_NOT_FOUND: &str = "GRAPH_NOT_FOUND";
}

impl ComputeTargetRequest {
    /// A `ShouldTrigger` request with the inputs of this one and the given
    /// seconds since the last active loop closure.
    pub fn should_trigger_request(&self, seconds_since_last_loop_closure: f64) -> ShouldTriggerRequest {
        ShouldTriggerRequest {
            graph: self.graph.clone(),
            map: self.map.clone(),
            traversability: self.traversability,
            lighthouses: self.lighthouses.clone(),
            parameters: self.parameters,
            seconds_since_last_loop_closure,
            graph_update: self.graph_update.clone(),
            graph_only: self.graph_only,
            map_update: self.map_update.clone(),
            excluded: self.excluded.clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_should_trigger_request_carries_the_inputs_and_the_time() {
        let base = ComputeTargetRequest {
            graph: Some(PoseGraph { robot_keyframe_id: Some(7), ..Default::default() }),
            map: Some(OccupancyGrid { width: 3, height: 2, resolution: 0.5, ..Default::default() }),
            lighthouses: vec![Lighthouse { id: 4, keyframe_ids: vec![1, 2] }],
            ..Default::default()
        };
        let t = base.should_trigger_request(12.5);
        assert_eq!(t.graph, base.graph);
        assert_eq!(t.map, base.map);
        assert_eq!(t.lighthouses, base.lighthouses);
        assert_eq!(t.seconds_since_last_loop_closure, 12.5);
    }
}
