//! Writes the example requests in `examples/requests/` as proto3 JSON, the
//! form grpcurl and other JSON clients send:
//!
//! ```text
//! cargo run --example make_requests
//! ```
//!
//! The scenario is the paper's Fig. 1 situation (see
//! `alc_scenarios::fig1_loop`) on a 0.25 m grid.

use alc::proto;
use alc_wire::json::to_json_pretty;
use std::path::Path;

fn main() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/requests");
    std::fs::create_dir_all(&dir).unwrap();

    let mut target = alc_scenarios::fig1_loop_at(0.25);
    target.parameters = Some(proto::PlannerParameters {
        strategy: proto::SelectionStrategy::BranchAndBound.into(),
        travel_cost_weight: Some(0.1),
        ..Default::default()
    });
    std::fs::write(dir.join("compute_target.json"), to_json_pretty(&target, "alc.v1.ComputeTargetRequest")).unwrap();

    let trigger = target.should_trigger_request(90.0);
    std::fs::write(dir.join("should_trigger.json"), to_json_pretty(&trigger, "alc.v1.ShouldTriggerRequest")).unwrap();
    println!("wrote {}", dir.display());
}
