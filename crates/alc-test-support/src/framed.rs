//! A planning call with the request body written byte for byte: gRPC
//! frames the tonic client would never send (compressed data made
//! elsewhere, corrupt data), to see the status the server answers.

/// Sends `frames` to `ComputeTarget` on `addr` with `grpc-encoding:
/// encoding` (when given) and reads the status of the answer.
pub async fn compute_target_framed(addr: &str, encoding: Option<&str>, frames: Vec<u8>) -> tonic::Status {
    use tower::ServiceExt;
    let channel = tonic::transport::Channel::from_shared(format!("http://{addr}")).unwrap().connect().await.expect("connect");
    let mut builder = http::Request::builder()
        .method("POST")
        .uri(format!("http://{addr}/alc.v1.ActiveLoopClosure/ComputeTarget"))
        .header("content-type", "application/grpc")
        .header("te", "trailers");
    if let Some(e) = encoding {
        builder = builder.header("grpc-encoding", e);
    }
    let request = builder.body(tonic::body::Body::new(http_body_util::Full::new(bytes::Bytes::from(frames)))).unwrap();
    let response = channel.oneshot(request).await.expect("HTTP/2 exchange");
    let (parts, body) = response.into_parts();
    if let Some(status) = tonic::Status::from_header_map(&parts.headers) {
        return status;
    }
    let collected = http_body_util::BodyExt::collect(body).await.expect("body");
    let trailers = collected.trailers().cloned().unwrap_or_default();
    tonic::Status::from_header_map(&trailers).unwrap_or_else(|| tonic::Status::ok("no status"))
}

/// One gRPC frame: the compressed flag, the length, the bytes.
pub fn frame(compressed: bool, message: &[u8]) -> Vec<u8> {
    let mut out = vec![u8::from(compressed)];
    out.extend_from_slice(&(message.len() as u32).to_be_bytes());
    out.extend_from_slice(message);
    out
}
