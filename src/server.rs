//! The gRPC server: the planning service with the standard health and
//! reflection services, and a clean shutdown.

use crate::api::AlcService;
use crate::proto::{self, active_loop_closure_server::ActiveLoopClosureServer};
use std::future::Future;
use std::net::SocketAddr;
use tokio::net::TcpListener;
use tonic_health::ServingStatus;

/// Largest request or response accepted, bytes: room for a 4,000 × 4,000
/// grid (16 MB of cells) plus a large pose graph.
pub const MAX_MESSAGE_BYTES: usize = 64 * 1024 * 1024;

/// HTTP/2 flow-control window per stream and per connection, bytes.
pub const MAX_WINDOW_BYTES: u32 = 8 * 1024 * 1024;

/// Largest HTTP/2 frame the server accepts, bytes (HTTP/2 allows up to
/// 16 MiB − 1; the default is 16 KiB).
pub const MAX_FRAME_BYTES: u32 = 1024 * 1024;

/// Fully qualified name of the planning service, as health checks name it.
pub const SERVICE_NAME: &str = "alc.v1.ActiveLoopClosure";

/// Errors that stop the server.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    /// The reflection service could not be built from the descriptors.
    #[error("reflection: {0}")]
    Reflection(#[from] tonic_reflection::server::Error),
    /// The transport failed.
    #[error("transport: {0}")]
    Transport(#[from] tonic::transport::Error),
    /// Binding or reading the listener failed.
    #[error("listener: {0}")]
    Io(#[from] std::io::Error),
}

/// Binds `addr` (port 0 picks a free port) and returns the listener with
/// the address it got.
pub async fn bind(addr: SocketAddr) -> Result<(TcpListener, SocketAddr), ServerError> {
    let listener = TcpListener::bind(addr).await?;
    let local = listener.local_addr()?;
    Ok((listener, local))
}

/// Serves `alc.v1.ActiveLoopClosure`, `grpc.health.v1.Health` and gRPC
/// reflection (v1 and v1alpha) on `listener` until `shutdown` completes.
/// Health reports SERVING while the server runs and NOT_SERVING once
/// shutdown begins; in-flight requests are let finish.
pub async fn serve(listener: TcpListener, shutdown: impl Future<Output = ()> + Send) -> Result<(), ServerError> {
    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<ActiveLoopClosureServer<AlcService>>().await;
    let reflection_v1 = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()?;
    let reflection_v1alpha = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1alpha()?;
    let planner = ActiveLoopClosureServer::new(AlcService)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let shutdown = async move {
        shutdown.await;
        tracing::info!("shutting down: health NOT_SERVING, draining in-flight requests");
        health.set_service_status("", ServingStatus::NotServing).await;
        health.set_not_serving::<ActiveLoopClosureServer<AlcService>>().await;
    };
    // TCP_NODELAY must be set on the accepted sockets themselves: the
    // builder's `tcp_nodelay` is ignored for a caller-supplied incoming
    // stream, and without it Nagle's algorithm holds the small response
    // frames until the client's delayed ACK, ~40 ms per call on Linux.
    let incoming = tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true));
    tonic::transport::Server::builder()
        // Requests carry whole maps (megabytes); HTTP/2's default 64 KiB
        // windows would make the client wait for a window update every
        // 64 KiB.
        .initial_stream_window_size(Some(MAX_WINDOW_BYTES))
        .initial_connection_window_size(Some(MAX_WINDOW_BYTES))
        // And larger frames: fewer headers and wake-ups per megabyte.
        .max_frame_size(Some(MAX_FRAME_BYTES))
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(planner)
        .serve_with_incoming_shutdown(incoming, shutdown)
        .await?;
    Ok(())
}

/// Completes on SIGINT or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        if let Err(e) = tokio::signal::ctrl_c().await {
            tracing::error!(error = %e, "cannot listen for SIGINT");
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(e) => {
                tracing::error!(error = %e, "cannot listen for SIGTERM");
                std::future::pending::<()>().await;
            }
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => tracing::info!("SIGINT received"),
        _ = term => tracing::info!("SIGTERM received"),
    }
}
