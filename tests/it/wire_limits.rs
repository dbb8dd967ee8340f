//! The per-request limits are checked on the wire bytes, before prost
//! decodes the request: a request over one is refused with the same
//! RESOURCE_EXHAUSTED (field and flag) as the service's own check, and a
//! request whose decoding alone would take more memory than the process
//! may have (8,390,000 edges: a 2 GiB `Vec<Edge>`) is refused without the
//! server aborting.

use alc_test_support as support;
use alc_test_support::adversarial;

use alc::api::AlcService;
use alc::api::Limits;
use alc::proto::{self, active_loop_closure_server::ActiveLoopClosure};
use alc::server::ServerConfig;
use support::TestServer;
use prost::Message;
use std::time::{Duration, Instant};
use tonic::Code;

/// Fig. 1 with one lighthouse of three ids.
fn base() -> proto::ComputeTargetRequest {
    let mut r = alc_scenarios::fig1_loop();
    let ids = r.graph.as_ref().unwrap().keyframes.iter().take(3).map(|k| k.id).collect();
    r.lighthouses = vec![proto::Lighthouse { id: 1, keyframe_ids: ids }];
    r
}

/// Limits that `base()` meets exactly: one more of anything passes one.
fn tight(r: &proto::ComputeTargetRequest) -> Limits {
    let g = r.graph.as_ref().unwrap();
    Limits {
        max_grid_cells: r.map.as_ref().unwrap().data.len() as u64,
        max_keyframes: g.keyframes.len(),
        max_edges: g.edges.len(),
        max_lighthouses: 1,
        max_lighthouse_keyframes: 3,
        ..Limits::default()
    }
}

/// `base()` one past each limit, with the field and the flag it must name.
fn over_each_limit() -> Vec<(proto::ComputeTargetRequest, &'static str, &'static str)> {
    let b = base();
    let mut map = b.clone();
    map.map.as_mut().unwrap().data.push(0);
    let mut keyframes = b.clone();
    let g = keyframes.graph.as_mut().unwrap();
    let mut extra = g.keyframes[0];
    extra.id = g.keyframes.iter().map(|k| k.id).max().unwrap() + 1;
    g.keyframes.push(extra);
    let mut edges = b.clone();
    let g = edges.graph.as_mut().unwrap();
    g.edges.push(g.edges[0].clone());
    let mut lighthouses = b.clone();
    lighthouses.lighthouses.push(proto::Lighthouse { id: 2, keyframe_ids: vec![] });
    let mut ids = b.clone();
    let first = ids.lighthouses[0].keyframe_ids[0];
    ids.lighthouses[0].keyframe_ids.push(first);
    vec![
        (map, "map: ", "--max-grid-cells"),
        (keyframes, "graph.keyframes: ", "--max-keyframes"),
        (edges, "graph.edges: ", "--max-edges"),
        (lighthouses, "lighthouses: ", "--max-lighthouses"),
        (ids, "lighthouses[0].keyframe_ids: ", "--max-lighthouse-keyframes"),
    ]
}

fn refused(status: &tonic::Status, field: &str, flag: &str) {
    assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
    assert!(status.message().starts_with(field), "expected the field {field}: {}", status.message());
    assert!(status.message().contains(flag), "expected the flag {flag}: {}", status.message());
}

fn err<T>(r: Result<tonic::Response<T>, tonic::Status>) -> tonic::Status {
    match r {
        Ok(_) => panic!("expected the call to be refused, it was answered"),
        Err(s) => s,
    }
}

/// Over each limit, both planning calls from the generated client are
/// refused naming the field and the flag, with exactly the message that
/// the service's own check gives an in-process caller; at the limits both
/// are answered.
#[tokio::test]
async fn each_limit_is_refused_with_the_services_own_message() {
    let b = base();
    let limits = tight(&b);
    let server = TestServer::start_with(ServerConfig { limits, ..Default::default() }).await;
    let mut client = server.client().await;
    let in_process = AlcService::new(limits);

    client.compute_target(b.clone()).await.expect("ComputeTarget at the limits");
    client.should_trigger(b.should_trigger_request(1.0)).await.expect("ShouldTrigger at the limits");

    for (request, field, flag) in over_each_limit() {
        let status = err(client.compute_target(request.clone()).await);
        refused(&status, field, flag);
        let own = err(in_process.compute_target(tonic::Request::new(request.clone())).await);
        assert_eq!(status.message(), own.message(), "the two checks word {field} differently");
        let trigger = request.should_trigger_request(1.0);
        let status = err(client.should_trigger(trigger).await);
        refused(&status, field, flag);
        assert_eq!(status.message(), own.message());
    }
    server.stop().await;
}

/// The refusal comes before decoding: an over-limit request followed by
/// bytes prost cannot decode is still refused for its size (decoding would
/// have allocated the over-limit part before failing), while undecodable
/// bytes within the limits get tonic's INTERNAL as before.
#[tokio::test]
async fn the_refusal_comes_before_decoding() {
    let b = base();
    let server = TestServer::start_with(ServerConfig { limits: tight(&b), ..Default::default() }).await;
    for (request, field, flag) in over_each_limit() {
        let mut bytes = request.encode_to_vec();
        bytes.extend(support::GARBAGE);
        let status = support::call_raw(server.channel().await, &bytes).await.expect_err("over a limit");
        refused(&status, field, flag);
    }
    let mut within = b.encode_to_vec();
    within.extend(support::GARBAGE);
    for bytes in [support::GARBAGE, &within[..]] {
        let status = support::call_raw(server.channel().await, bytes).await.expect_err("undecodable");
        assert_eq!(status.code(), Code::Internal, "{status:?}");
        assert!(status.message().contains("decode"), "{}", status.message());
    }
    server.stop().await;
}

/// A message over `max_message_bytes` keeps tonic's own OUT_OF_RANGE.
#[tokio::test]
async fn a_message_over_the_size_limit_keeps_tonics_answer() {
    let b = base();
    let len = b.encoded_len();
    let server = TestServer::start_with(ServerConfig { max_message_bytes: len - 1, ..Default::default() }).await;
    let status = err(server.client().await.compute_target(b).await);
    assert_eq!(status.code(), Code::OutOfRange, "{status:?}");
    assert!(status.message().contains("too large"), "{}", status.message());
    server.stop().await;
}

/// `field` (a length-delimited field number) holding `payload`.
fn field(number: u8, payload: &[u8]) -> Vec<u8> {
    let mut out = vec![(number << 3) | 2];
    prost::encoding::encode_varint(payload.len() as u64, &mut out);
    out.extend(payload);
    out
}

/// The real binary under a 1 GiB address space, with the default limits:
/// requests of about 50 MB whose decoded form alone would need more than
/// that (8,390,000 edges: a `Vec<Edge>` of 2 GiB; 25,000,000 empty
/// keyframes or lighthouses) are refused naming their field and flag, the
/// server stays up, and a request within the limits is still answered,
/// on both planning calls.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_request_whose_decoding_would_exhaust_memory_is_refused_and_the_server_stays_up() {
    let mut server = adversarial::Server::start(&[], Some(1 << 30));
    let mut client = server.client().await;

    let edges = adversarial::too_many_edges(1.0);
    assert_eq!(edges.graph.as_ref().unwrap().edges.len(), 8_390_000);
    let bytes = edges.encoded_len();
    assert!(bytes > 50_000_000 && bytes < alc::server::MAX_MESSAGE_BYTES, "{bytes} bytes");
    let started = Instant::now();
    let status = err(client.compute_target(edges).await);
    eprintln!("8,390,000 edges ({bytes} bytes): {:?} in {} ms: {}", status.code(), started.elapsed().as_millis(), status.message());
    refused(&status, "graph.edges: 8390000 edges", "--max-edges");
    assert!(server.healthy().await, "the server died: {:?}", server.log.lock().unwrap());

    let n = 25_000_000;
    let keyframes = field(1, &[0x0a, 0x00].repeat(n));
    let lighthouses = [0x22, 0x00].repeat(n);
    let addr = format!("http://{}", server.addr);
    let channel = || tonic::transport::Channel::from_shared(addr.clone()).unwrap().connect_lazy();
    for (bytes, name, flag) in [(keyframes, "graph.keyframes: 25000000 keyframes", "--max-keyframes"), (lighthouses, "lighthouses: 25000000", "--max-lighthouses")] {
        let status = support::call_raw(channel(), &bytes).await.expect_err("over a limit");
        refused(&status, name, flag);
        assert!(server.healthy().await, "the server died on {name}: {:?}", server.log.lock().unwrap());
    }

    let b = base();
    client.compute_target(b.clone()).await.expect("ComputeTarget within the limits after the refusals");
    client.should_trigger(b.should_trigger_request(1.0)).await.expect("ShouldTrigger within the limits");
    assert!(server.stop().is_none(), "the server died");
}

/// What the scan and the gathering of the body cost, next to prost
/// decoding the same bytes: a 16 MB map request (4096 × 4096 cells) and
/// the 50 MB request of 8,390,000 edges. Printed for the record
/// (`--ignored --nocapture`). A measurement, not a check: ignored so
/// that the test command does not spend its seconds.
#[test]
#[ignore = "a measurement that checks nothing: run with --ignored --nocapture"]
fn the_cost_of_the_scan() {
    let mut map = base();
    let side = 4096;
    let m = map.map.as_mut().unwrap();
    (m.width, m.height, m.data) = (side, side, vec![0; (side * side) as usize]);
    let edges = adversarial::too_many_edges(1.0);
    let limits = Limits::default();
    for (name, bytes) in [("16 MB map", map.encode_to_vec()), ("8,390,000 edges", edges.encode_to_vec())] {
        let scan = best_of(5, || alc::server::wire::scan(&bytes, limits.max_lighthouse_keyframes));
        // The layer also gathers the body's frames into one buffer: one
        // copy of the message.
        let copy = best_of(5, || {
            let mut gathered = Vec::with_capacity(bytes.len());
            for chunk in bytes.chunks(alc::server::MAX_FRAME_BYTES as usize) {
                gathered.extend_from_slice(chunk);
            }
            gathered
        });
        let decode = best_of(3, || proto::ComputeTargetRequest::decode(&bytes[..]).unwrap());
        eprintln!(
            "{name}: {} bytes, scan {:.2} ms, gathering copy {:.2} ms, prost decode {:.2} ms",
            bytes.len(),
            ms(scan),
            ms(copy),
            ms(decode)
        );
    }
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// The shortest of `n` runs of `f`.
fn best_of<T>(n: usize, mut f: impl FnMut() -> T) -> Duration {
    (0..n)
        .map(|_| {
            let t = Instant::now();
            std::hint::black_box(f());
            t.elapsed()
        })
        .min()
        .unwrap()
}
