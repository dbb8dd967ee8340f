//! Sends a proto3 JSON `ComputeTargetRequest` (the files grpcurl reads) to a
//! server and prints the outcome; a stand-in for grpcurl where there is
//! none (the container script uses it):
//!
//! ```text
//! cargo run --release --example call -- 127.0.0.1:50051 examples/requests/compute_target.json
//! ```

use alc::proto::{self, active_loop_closure_client::ActiveLoopClosureClient, compute_target_response::Outcome};
use std::process::ExitCode;

#[tokio::main(flavor = "current_thread")]
async fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().collect();
    let [_, addr, file] = &args[..] else {
        eprintln!("usage: call ADDRESS REQUEST.json");
        return ExitCode::FAILURE;
    };
    let text = match std::fs::read_to_string(file) {
        Ok(t) => t,
        Err(e) => {
            eprintln!("{file}: {e}");
            return ExitCode::FAILURE;
        }
    };
    let request = match alc_wire::json::from_json::<proto::ComputeTargetRequest>(&text, "alc.v1.ComputeTargetRequest") {
        Ok(r) => r,
        Err(e) => {
            eprintln!("{file}: {e}");
            return ExitCode::FAILURE;
        }
    };
    let channel = match tonic::transport::Endpoint::from_shared(format!("http://{addr}")).map(|e| e.connect_lazy()) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("{addr}: {e}");
            return ExitCode::FAILURE;
        }
    };
    let mut client = ActiveLoopClosureClient::new(channel).max_decoding_message_size(alc::server::MAX_MESSAGE_BYTES);
    match client.compute_target(request).await {
        Ok(r) => {
            let r = r.into_inner();
            match r.outcome {
                Some(Outcome::Target(t)) => println!(
                    "target: candidate {} at keyframe {}, l_M {:.2} m, reward {:.3}",
                    t.index,
                    t.representative_keyframe_id,
                    t.map_distance.unwrap_or(f64::NAN),
                    t.reward.unwrap_or(f64::NAN)
                ),
                other => println!("no target: {other:?}"),
            }
            ExitCode::SUCCESS
        }
        Err(s) => {
            eprintln!("{:?}: {}", s.code(), s.message());
            ExitCode::FAILURE
        }
    }
}
