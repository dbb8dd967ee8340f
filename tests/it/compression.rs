//! Compressed calls: one server answers zstd, gzip and uncompressed clients
//! alike, compresses its answers when asked, scans compressed requests
//! against its limits like any other, and refuses a request that inflates
//! past `--max-message-bytes` as soon as it does. (The grpcio client with
//! gzip is `tests/python_client.rs`.)

use alc_test_support as support;

use alc::proto::{self, active_loop_closure_client::ActiveLoopClosureClient};
use alc::server::ServerConfig;
use alc_client::{Client, ClientConfig, Compression};
use support::{RawCodec, TestServer};

use alc_test_support::framed;
use tonic::Code;

/// The response without its timings, which differ between calls.
fn comparable(mut r: proto::ComputeTargetResponse) -> proto::ComputeTargetResponse {
    r.statistics = None;
    r
}

async fn client(server: &TestServer, compression: Option<Compression>) -> Client {
    let mut config = ClientConfig::new(format!("http://{}", server.addr));
    config.compression = compression;
    Client::connect(config).await.expect("client")
}

/// Everything that reads the process-wide compression counters is in this
/// one test, so no other call of this binary moves them meanwhile.
#[tokio::test]
async fn zstd_gzip_and_plain_clients_get_the_same_answers() {
    let server = TestServer::start().await;
    let request = alc_scenarios::fig1_loop();
    let plain = comparable(client(&server, None).await.compute_target(request.clone()).await.expect("plain"));
    assert!(plain.outcome.is_some());
    for (compression, name) in [(Compression::Zstd, "zstd"), (Compression::Gzip, "gzip")] {
        let before = server.metrics.compressed_requests(name);
        let got = client(&server, Some(compression)).await.compute_target(request.clone()).await.expect(name);
        assert_eq!(comparable(got), plain, "{name}");
        assert_eq!(server.metrics.compressed_requests(name), before + 1, "the {name} request did not arrive compressed");
    }
    // The default client compresses with zstd.
    let before = server.metrics.compressed_requests("zstd");
    let trigger = request.should_trigger_request(30.0);
    Client::connect(ClientConfig::new(format!("http://{}", server.addr))).await.unwrap().should_trigger(trigger).await.expect("trigger");
    assert_eq!(server.metrics.compressed_requests("zstd"), before + 1, "the default client does not send zstd");
    let (zstd, plain_before) = (server.metrics.compressed_requests("zstd"), server.metrics.compressed_requests("gzip"));
    client(&server, None).await.compute_target(request).await.expect("plain again");
    assert_eq!((server.metrics.compressed_requests("zstd"), server.metrics.compressed_requests("gzip")), (zstd, plain_before));
    let text = server.metrics.render();
    assert!(text.contains("alc_compressed_requests_total{encoding=\"zstd\"}"), "{text}");
    server.stop().await;
    compressed_requests_meet_the_same_limits().await;
}

/// Compressed requests meet the same limits, scanned before decoding.
async fn compressed_requests_meet_the_same_limits() {
    let limits = alc::api::Limits { max_keyframes: 50, ..Default::default() };
    let server = TestServer::start_with(ServerConfig { limits, ..Default::default() }).await;
    let request = alc_scenarios::fig1_loop();
    assert!(request.graph.as_ref().unwrap().keyframes.len() > 50);
    for compression in [Compression::Zstd, Compression::Gzip] {
        let status = client(&server, Some(compression)).await.compute_target(request.clone()).await.expect_err("over the limit");
        assert_eq!(status.code(), Code::ResourceExhausted, "{compression:?}: {status:?}");
        assert!(status.message().starts_with("graph.keyframes: "), "{compression:?}: {}", status.message());
    }
    server.stop().await;
}


#[tokio::test]
async fn answers_are_compressed_when_the_client_asks() {
    let server = TestServer::start().await;
    let request = alc_scenarios::fig1_loop();
    for (accept, want) in [(Some(Compression::Zstd), Some("zstd")), (Some(Compression::Gzip), Some("gzip")), (None, None)] {
        let mut c = ActiveLoopClosureClient::new(server.channel().await);
        if let Some(a) = accept {
            c = c.accept_compressed(a);
        }
        let response = c.compute_target(request.clone()).await.expect("answer");
        let encoding = response.metadata().get("grpc-encoding").map(|v| v.to_str().unwrap().to_string());
        assert_eq!(encoding.as_deref(), want, "asked {accept:?}");
        assert!(response.into_inner().outcome.is_some());
    }
    server.stop().await;
}

/// 64 MiB of zeros compress to a few kilobytes; the server stops inflating
/// at its 1 MiB message limit and says so.
#[tokio::test]
async fn a_request_that_inflates_past_the_message_limit_is_refused() {
    let max = 1 << 20;
    let server = TestServer::start_with(ServerConfig { max_message_bytes: max, ..Default::default() }).await;
    let bomb = vec![0u8; 64 << 20];
    for compression in [Compression::Zstd, Compression::Gzip] {
        let mut grpc = tonic::client::Grpc::new(server.channel().await).send_compressed(compression).max_encoding_message_size(usize::MAX);
        grpc.ready().await.unwrap();
        let path = http::uri::PathAndQuery::from_static("/alc.v1.ActiveLoopClosure/ComputeTarget");
        let status = grpc.unary(tonic::Request::new(bomb.clone()), path, RawCodec).await.expect_err("inflates too far");
        assert_eq!(status.code(), Code::ResourceExhausted, "{compression:?}: {status:?}");
        assert!(
            status.message().contains(&format!("more than {max} bytes once decompressed")) && status.message().contains("--max-message-bytes"),
            "{compression:?}: {}",
            status.message()
        );
    }
    // Corrupt data is INTERNAL, as tonic answers it, and the server goes on.
    let status = framed::compute_target_framed(&server.addr.to_string(), Some("zstd"), framed::frame(true, &[0xde, 0xad, 0xbe, 0xef, 1, 2, 3, 4])).await;
    assert_eq!(status.code(), Code::Internal, "{status:?}");
    assert!(status.message().contains("not valid zstd data"), "{}", status.message());
    let answer = ActiveLoopClosureClient::new(server.channel().await).compute_target(alc_scenarios::fig1_loop()).await;
    assert!(answer.is_ok(), "{answer:?}");
    server.stop().await;
}
