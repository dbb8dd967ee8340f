//! The `alc` command line's library: decisions as readable tables
//! ([`table`]) and drawn as SVG in the style of the paper's Fig. 2
//! ([`render`]), with the SVG helpers the simulator's figures share
//! ([`svg`]: the map-to-pixel frame, escaping, grid cells merged into
//! rectangles), placed without overlapping labels ([`labels`]) and
//! rasterised to PNG ([`png`]); both write numbers with one formatter
//! ([`fmt_number`]). The command line ([`cli`], the binary's `main`) builds requests from
//! files with `alc-formats`, asks a server through `alc-client`, or plans
//! in process with the server's service (`--local`).
//!
//! The renderer works on wire types alone: it must not depend on the
//! planning core, so that what it draws is what the server sent.

pub mod calibrate;
pub mod cli;
pub mod fmt_number;
pub mod labels;
pub mod png;
pub mod render;
/// The SVG primitives, shared with the simulator's figures.
pub use alc_svg as svg;
pub mod table;
pub mod optimize;

/// `message` as `alc --json` prints it, and as the Python example's
/// `--json` does: the canonical proto3 JSON mapping (lowerCamelCase names,
/// the names grpcurl and every protobuf library print; 64-bit integers as
/// strings; enums by name), with every field that has no presence included
/// also at its default (`"index": 0`, `"trigger": false`) so that scripts
/// find every key; fields declared `optional` appear only when set.
/// `full_name` is the message's proto name, e.g.
/// `alc.v1.ComputeTargetResponse`.
pub fn to_json<M: prost::Message>(message: &M, full_name: &str) -> String {
    use prost_reflect::{DynamicMessage, SerializeOptions};
    let dynamic = DynamicMessage::decode(alc_wire::json::descriptor(full_name), message.encode_to_vec().as_slice())
        .expect("a message decodes under its own descriptor");
    let mut out = serde_json::Serializer::new(Vec::new());
    dynamic
        .serialize_with_options(&mut out, &SerializeOptions::new().skip_default_fields(false))
        .expect("a dynamic message serializes");
    String::from_utf8(out.into_inner()).expect("JSON is UTF-8")
}
