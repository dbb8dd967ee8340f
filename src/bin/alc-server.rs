//! `alc-server`: the active loop closure planning service over gRPC.

use clap::Parser;
use std::net::SocketAddr;
use std::process::ExitCode;
use std::time::Duration;

/// Serves alc.v1.ActiveLoopClosure (ComputeTarget, ShouldTrigger) with gRPC
/// health checking and reflection.
#[derive(Debug, Parser)]
#[command(name = "alc-server", version, about)]
struct Args {
    /// Address to listen on; port 0 picks a free port.
    #[arg(long, env = "ALC_LISTEN", default_value = "[::]:50051")]
    listen: SocketAddr,

    /// Seconds to let in-flight requests finish after SIGINT/SIGTERM before
    /// exiting anyway.
    #[arg(long, env = "ALC_GRACE_PERIOD", default_value_t = 10.0, value_parser = parse_seconds)]
    grace_period: f64,
}

fn parse_seconds(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v >= 0.0 => Ok(v),
        _ => Err(format!("expected a number of seconds >= 0, got {s:?}")),
    }
}

#[tokio::main]
async fn main() -> ExitCode {
    let args = Args::parse();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("ALC_LOG").unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    let (listener, addr) = match alc::server::bind(args.listen).await {
        Ok(bound) => bound,
        Err(e) => {
            tracing::error!("cannot listen on {}: {e}", args.listen);
            return ExitCode::FAILURE;
        }
    };
    tracing::info!("alc-server listening on {addr}");
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let mut server = tokio::spawn(alc::server::serve(listener, async {
        let _ = stopped.await;
    }));
    let finished = tokio::select! {
        r = &mut server => Some(r),
        () = alc::server::shutdown_signal() => None,
    };
    let result = match finished {
        Some(r) => r,
        None => {
            let _ = stop.send(());
            match tokio::time::timeout(Duration::from_secs_f64(args.grace_period), &mut server).await {
                Ok(r) => r,
                Err(_) => {
                    tracing::warn!("grace period of {} s over; exiting with requests still open", args.grace_period);
                    return ExitCode::SUCCESS;
                }
            }
        }
    };
    match result {
        Ok(Ok(())) => {
            tracing::info!("alc-server stopped");
            ExitCode::SUCCESS
        }
        Ok(Err(e)) => {
            tracing::error!("alc-server failed: {e}");
            ExitCode::FAILURE
        }
        Err(e) => {
            tracing::error!("alc-server task failed: {e}");
            ExitCode::FAILURE
        }
    }
}
