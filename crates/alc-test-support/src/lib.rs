//! Fixtures the alc crates' tests and benches share (a dev-dependency
//! only; never published):
//!
//! * [`TestServer`] — the real server on `127.0.0.1:0`, with its own
//!   metrics registry, and a connected generated client;
//! * [`call_raw`], [`framed`] — request bytes no tonic client would send;
//! * [`adversarial`] — request shapes built to blow one phase up, and a
//!   runner of the `alc-server` binary under `prlimit --as`;
//! * [`exploration`] — exploration-like request sequences for maps and
//!   graphs by reference;
//! * [`apply`] — the reference semantics of `MapUpdate` and `GraphUpdate`;
//! * [`load`] — a bounded load generator;
//! * [`tolerance`] — answers by update against full ones when a held
//!   factorization was extended;
//! * [`venv`] — the Python venvs with grpcio and real grpcurl.

pub mod adversarial;
pub mod apply;
pub mod exploration;
pub mod framed;
pub mod load;
pub mod tolerance;
pub mod venv;

use alc::proto::{self, active_loop_closure_client::ActiveLoopClosureClient, compute_target_response::Outcome};
use std::net::SocketAddr;
use tokio::sync::oneshot;
use tonic::transport::Channel;

/// The repository's top level (for its data files).
pub const ROOT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../..");

/// A file of the repository by its path from the top level.
pub fn repo_path(relative: &str) -> std::path::PathBuf {
    std::path::Path::new(ROOT).join(relative)
}

/// A server running in this process, stopped when dropped.
#[derive(Debug)]
pub struct TestServer {
    /// Where it listens.
    pub addr: SocketAddr,
    /// The registry it counts in (its own: servers in one process count
    /// apart).
    pub metrics: alc::metrics::Metrics,
    stop: Option<oneshot::Sender<()>>,
    task: Option<tokio::task::JoinHandle<()>>,
}

impl TestServer {
    /// A server with the default configuration.
    pub async fn start() -> Self {
        Self::start_with(alc::server::ServerConfig::default()).await
    }

    /// A server with `config`.
    pub async fn start_with(config: alc::server::ServerConfig) -> Self {
        let (listener, addr) = alc::server::bind("127.0.0.1:0".parse().unwrap()).await.expect("bind");
        let metrics = config.metrics.clone();
        let (tx, rx) = oneshot::channel();
        let task = tokio::spawn(async move {
            alc::server::serve_with(listener, &config, async {
                let _ = rx.await;
            })
            .await
            .expect("server");
        });
        Self { addr, metrics, stop: Some(tx), task: Some(task) }
    }

    /// A plaintext channel to it.
    pub async fn channel(&self) -> Channel {
        Channel::from_shared(format!("http://{}", self.addr)).unwrap().connect().await.expect("connect")
    }

    /// The generated client on a new channel, with the server's message
    /// limits.
    pub async fn client(&self) -> ActiveLoopClosureClient<Channel> {
        ActiveLoopClosureClient::new(self.channel().await)
            .max_decoding_message_size(alc::server::MAX_MESSAGE_BYTES)
            .max_encoding_message_size(alc::server::MAX_MESSAGE_BYTES)
    }

    /// Stops the server and waits until it has exited.
    pub async fn stop(mut self) {
        let _ = self.stop.take().unwrap().send(());
        self.task.take().unwrap().await.expect("server task");
    }
}

impl Drop for TestServer {
    fn drop(&mut self) {
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
    }
}

/// The response's target; panics with the reason when there is none.
pub fn target(r: &proto::ComputeTargetResponse) -> &proto::Candidate {
    match r.outcome.as_ref().expect("outcome") {
        Outcome::Target(t) => t,
        Outcome::NoTargetReason(reason) => panic!("no target: {:?}", proto::NoTargetReason::try_from(*reason)),
    }
}

/// The request with every planar keyframe turned into the same pose in 3D
/// (a yaw-only quaternion) at height `z`.
pub fn to_spatial(mut r: proto::ComputeTargetRequest, z: f64) -> proto::ComputeTargetRequest {
    for kf in &mut r.graph.as_mut().unwrap().keyframes {
        let Some(proto::keyframe::Pose::Planar(p)) = kf.pose else { panic!("expected planar keyframes") };
        let (s, c) = (p.yaw / 2.0).sin_cos();
        kf.pose = Some(proto::keyframe::Pose::Spatial(proto::Pose3D {
            position: Some(proto::Vector3 { x: p.x, y: p.y, z }),
            orientation: Some(proto::Quaternion { x: 0.0, y: 0.0, z: s, w: c }),
        }));
    }
    r
}

/// A request that takes seconds to plan: exhaustive search (an A* to each
/// candidate) on the warehouse map at 6,000 keyframes. For calls that
/// deadlines or cancellation stop.
pub fn slow_request() -> proto::ComputeTargetRequest {
    exhaustive_warehouse(6000)
}

/// A request still planning a second after it started, which a test waits
/// for to complete (a shutdown's drain): [`slow_request`]'s at 2,000
/// keyframes.
pub fn in_flight_request() -> proto::ComputeTargetRequest {
    exhaustive_warehouse(2000)
}

fn exhaustive_warehouse(keyframes: usize) -> proto::ComputeTargetRequest {
    use alc_scenarios::exploration::{Exploration, ExplorationConfig};
    let grid = alc_formats::ros_map::read_ros_map(&repo_path("data/maps/warehouse.yaml")).expect("warehouse map");
    let config = ExplorationConfig { target_keyframes: keyframes, ..Default::default() };
    let exploration = Exploration::generate(&grid, &config, 1).expect("exploration");
    let mut request = exploration.request(alc_formats::grid_to_proto(&grid));
    request.parameters.get_or_insert_with(Default::default).strategy = proto::SelectionStrategy::Exhaustive.into();
    request
}

/// Polls `done` every 20 ms for up to `seconds`; whether it became true.
pub async fn eventually(seconds: f64, mut done: impl FnMut() -> bool) -> bool {
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs_f64(seconds);
    while std::time::Instant::now() < deadline {
        if done() {
            return true;
        }
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
    done()
}

/// A codec that sends and receives raw bytes: lets a test put anything in
/// a gRPC frame.
#[derive(Clone, Copy, Debug, Default)]
pub struct RawCodec;

impl tonic::codec::Codec for RawCodec {
    type Encode = Vec<u8>;
    type Decode = Vec<u8>;
    type Encoder = RawCodec;
    type Decoder = RawCodec;

    fn encoder(&mut self) -> RawCodec {
        RawCodec
    }

    fn decoder(&mut self) -> RawCodec {
        RawCodec
    }
}

impl tonic::codec::Encoder for RawCodec {
    type Item = Vec<u8>;
    type Error = tonic::Status;

    fn encode(&mut self, item: Vec<u8>, dst: &mut tonic::codec::EncodeBuf<'_>) -> Result<(), tonic::Status> {
        bytes::BufMut::put_slice(dst, &item);
        Ok(())
    }
}

impl tonic::codec::Decoder for RawCodec {
    type Item = Vec<u8>;
    type Error = tonic::Status;

    fn decode(&mut self, src: &mut tonic::codec::DecodeBuf<'_>) -> Result<Option<Vec<u8>>, tonic::Status> {
        let bytes = bytes::Buf::copy_to_bytes(src, bytes::Buf::remaining(src));
        Ok(Some(bytes.to_vec()))
    }
}

/// Bytes that are no protobuf message: field 1 with wire type 7, which
/// does not exist, then a varint that never ends.
pub const GARBAGE: &[u8] = &[0x0f, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff];

/// Calls `ComputeTarget` with `body` as the request message's bytes.
pub async fn call_raw(channel: Channel, body: &[u8]) -> Result<Vec<u8>, tonic::Status> {
    let mut grpc = tonic::client::Grpc::new(channel);
    grpc.ready().await.map_err(|e| tonic::Status::unavailable(e.to_string()))?;
    let path = http::uri::PathAndQuery::from_static("/alc.v1.ActiveLoopClosure/ComputeTarget");
    grpc.unary(tonic::Request::new(body.to_vec()), path, RawCodec).await.map(tonic::Response::into_inner)
}
