//! Compiles `proto/alc/v1/alc.proto` (at the workspace root) with protox, a
//! pure-Rust protobuf compiler, so no system `protoc` is needed, and
//! generates the prost messages and the tonic client and server stubs from
//! the descriptor set. The encoded descriptor set is kept for gRPC
//! reflection and for the JSON mapping.

use prost::Message;
use std::{env, fs, path::PathBuf};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let proto_root = PathBuf::from(env::var("CARGO_MANIFEST_DIR")?).join("../../proto");
    println!("cargo:rerun-if-changed={}", proto_root.display());
    let fds = protox::compile(["alc/v1/alc.proto"], [&proto_root])?;
    let out_dir = PathBuf::from(env::var("OUT_DIR")?);
    fs::write(out_dir.join("alc_descriptor.bin"), fds.encode_to_vec())?;
    // No `connect` helper on the client stub: it would need tonic's
    // transport here; `alc-client` builds the channel.
    tonic_prost_build::configure()
        .build_client(true)
        .build_server(true)
        .build_transport(false)
        .compile_fds(fds)?;
    Ok(())
}
