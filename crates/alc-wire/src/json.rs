//! The canonical proto3 JSON mapping of the wire types (camelCase names,
//! 64-bit integers as strings, bytes as base64, defaults left out), the one
//! grpcurl and every protobuf library read and write. Messages are named by
//! their full proto name, e.g. `alc.v1.ComputeTargetRequest`.

use prost_reflect::{DescriptorPool, DynamicMessage, MessageDescriptor, SerializeOptions};
use std::sync::OnceLock;

/// Why JSON text is not the message it should be.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{message}")]
pub struct JsonError {
    /// 1-based line of the text, when the parser can tell.
    pub line: Option<usize>,
    /// What is wrong, naming the message.
    pub message: String,
}

fn pool() -> &'static DescriptorPool {
    static POOL: OnceLock<DescriptorPool> = OnceLock::new();
    POOL.get_or_init(|| DescriptorPool::decode(crate::FILE_DESCRIPTOR_SET).expect("the compiled-in descriptor set decodes"))
}

/// The descriptor of the message `full_name`.
///
/// # Panics
/// When `full_name` is not a message of `alc.proto` (a programming error).
pub fn descriptor(full_name: &str) -> MessageDescriptor {
    pool().get_message_by_name(full_name).unwrap_or_else(|| panic!("{full_name} is not in alc.proto"))
}

/// `message` as proto3 JSON; `full_name` is its proto name.
pub fn to_json<M: prost::Message>(message: &M, full_name: &str) -> String {
    let dynamic = DynamicMessage::decode(descriptor(full_name), message.encode_to_vec().as_slice())
        .expect("a message decodes under its own descriptor");
    serde_json::to_string(&dynamic).expect("a dynamic message serializes")
}

/// `message` as proto3 JSON for people to read and edit: indented, with
/// the `.proto` field names (`seconds_since_last_loop_closure`), which
/// every proto3 JSON parser, grpcurl's too, accepts as well as the
/// camelCase ones.
pub fn to_json_pretty<M: prost::Message>(message: &M, full_name: &str) -> String {
    let dynamic = DynamicMessage::decode(descriptor(full_name), message.encode_to_vec().as_slice())
        .expect("a message decodes under its own descriptor");
    let mut out = serde_json::Serializer::pretty(Vec::new());
    dynamic
        .serialize_with_options(&mut out, &SerializeOptions::new().use_proto_field_name(true))
        .expect("a dynamic message serializes");
    String::from_utf8(out.into_inner()).expect("JSON is UTF-8") + "\n"
}

/// Parses proto3 JSON text as the message `full_name`; errors give the
/// line.
pub fn from_json<M: prost::Message + Default>(text: &str, full_name: &str) -> Result<M, JsonError> {
    let mut de = serde_json::Deserializer::from_str(text);
    let dynamic = DynamicMessage::deserialize(descriptor(full_name), &mut de)
        .and_then(|d| de.end().map(|()| d))
        .map_err(|e| JsonError { line: Some(e.line()), message: format!("not a {full_name} in proto3 JSON: {e}") })?;
    dynamic.transcode_to().map_err(|e| JsonError { line: None, message: format!("not a {full_name}: {e}") })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Lighthouse, ShouldTriggerRequest};

    #[test]
    fn json_round_trips_and_uses_the_canonical_names() {
        let m = ShouldTriggerRequest {
            lighthouses: vec![Lighthouse { id: 3, keyframe_ids: vec![10, 11] }],
            seconds_since_last_loop_closure: 2.5,
            ..Default::default()
        };
        let text = to_json(&m, "alc.v1.ShouldTriggerRequest");
        assert!(text.contains("\"secondsSinceLastLoopClosure\":2.5"), "{text}");
        assert!(text.contains("\"keyframeIds\":[\"10\",\"11\"]"), "{text}");
        assert_eq!(from_json::<ShouldTriggerRequest>(&text, "alc.v1.ShouldTriggerRequest").unwrap(), m);
        let pretty = to_json_pretty(&m, "alc.v1.ShouldTriggerRequest");
        assert!(pretty.contains("\"seconds_since_last_loop_closure\": 2.5"), "{pretty}");
        assert_eq!(from_json::<ShouldTriggerRequest>(&pretty, "alc.v1.ShouldTriggerRequest").unwrap(), m);
    }

    #[test]
    fn bad_json_names_the_message_and_the_line() {
        let e = from_json::<ShouldTriggerRequest>("{\n\"nope\": 1}", "alc.v1.ShouldTriggerRequest").unwrap_err();
        assert_eq!(e.line, Some(2));
        assert!(e.message.contains("alc.v1.ShouldTriggerRequest"), "{e}");
    }
}
