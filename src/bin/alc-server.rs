//! `alc-server`: the active loop closure planning service over gRPC.

use clap::Parser;
use std::net::SocketAddr;
use std::process::ExitCode;

/// Serves alc.v1.ActiveLoopClosure (ComputeTarget, ShouldTrigger) with gRPC
/// health checking and reflection.
#[derive(Debug, Parser)]
#[command(name = "alc-server", version, about)]
struct Args {
    /// Address to listen on; port 0 picks a free port.
    #[arg(long, env = "ALC_LISTEN", default_value = "[::]:50051")]
    listen: SocketAddr,
}

#[tokio::main]
async fn main() -> ExitCode {
    let args = Args::parse();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("ALC_LOG").unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let (listener, addr) = match alc::server::bind(args.listen).await {
        Ok(bound) => bound,
        Err(e) => {
            tracing::error!("cannot listen on {}: {e}", args.listen);
            return ExitCode::FAILURE;
        }
    };
    tracing::info!("alc-server listening on {addr}");
    match alc::server::serve(listener, alc::server::shutdown_signal()).await {
        Ok(()) => {
            tracing::info!("alc-server stopped");
            ExitCode::SUCCESS
        }
        Err(e) => {
            tracing::error!("alc-server failed: {e}");
            ExitCode::FAILURE
        }
    }
}
