//! Writes the example requests in `examples/requests/` as proto3 JSON, the
//! form grpcurl and other JSON clients send:
//!
//! ```text
//! cargo run --example make_requests
//! ```
//!
//! The scenario is the paper's Fig. 1 situation (see
//! `alc_scenarios::fig1_loop`) on a 0.25 m grid. The calibration request
//! holds the first 30 attempts of `docs/design/calibration-example.jsonl`
//! (drawn from the paper's family at `c_v` = 0.8, `c_l` = 12 m).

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
    let log = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/design/calibration-example.jsonl")).unwrap();
    let calibrate = proto::CalibrateLoopClosureRequest { attempts: log.lines().take(30).map(attempt).collect(), ..Default::default() };
    std::fs::write(dir.join("calibrate.json"), to_json_pretty(&calibrate, "alc.v1.CalibrateLoopClosureRequest")).unwrap();
    println!("wrote {}", dir.display());
}

/// One line of an attempt log (`alc calibrate`'s format) as the request's
/// attempt.
fn attempt(line: &str) -> proto::LoopClosureAttempt {
    let v: serde_json::Value = serde_json::from_str(line).unwrap();
    let number = |m: &serde_json::Value, name: &str| m[name].as_f64().unwrap_or_else(|| panic!("{name}: {line}"));
    proto::LoopClosureAttempt {
        members: v["members"]
            .as_array()
            .unwrap()
            .iter()
            .map(|m| proto::AttemptMember { view_score: number(m, "view_score"), l_minus: number(m, "l_minus") })
            .collect(),
        closed: v["closed"].as_bool().unwrap(),
    }
}
