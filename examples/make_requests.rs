//! Writes the example requests in `examples/requests/` as proto3 JSON, the
//! form grpcurl and other JSON clients send:
//!
//! ```text
//! cargo run --example make_requests
//! ```
//!
//! The scenario is the paper's Fig. 1 situation (see
//! `alc::scenarios::fig1_loop`) on a 0.25 m grid.

use alc::proto;
use prost_reflect::{DescriptorPool, DynamicMessage, SerializeOptions};
use std::path::Path;

fn to_json<M: prost::Message>(pool: &DescriptorPool, name: &str, message: &M) -> String {
    let descriptor = pool.get_message_by_name(name).expect("message in descriptor set");
    let mut dynamic = DynamicMessage::new(descriptor);
    dynamic.transcode_from(message).expect("transcode");
    let mut out = serde_json::Serializer::pretty(Vec::new());
    dynamic
        .serialize_with_options(&mut out, &SerializeOptions::new().use_proto_field_name(true))
        .expect("serialize");
    String::from_utf8(out.into_inner()).unwrap() + "\n"
}

fn main() {
    let pool = DescriptorPool::decode(proto::FILE_DESCRIPTOR_SET).expect("descriptor set");
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/requests");
    std::fs::create_dir_all(&dir).unwrap();

    let mut target = alc::scenarios::fig1_loop_at(0.25);
    target.parameters = Some(proto::PlannerParameters {
        strategy: proto::SelectionStrategy::BranchAndBound.into(),
        travel_cost_weight: Some(0.1),
        ..Default::default()
    });
    std::fs::write(dir.join("compute_target.json"), to_json(&pool, "alc.v1.ComputeTargetRequest", &target)).unwrap();

    let trigger = alc::scenarios::should_trigger_request(&target, 90.0);
    std::fs::write(dir.join("should_trigger.json"), to_json(&pool, "alc.v1.ShouldTriggerRequest", &trigger)).unwrap();
    println!("wrote {}", dir.display());
}
