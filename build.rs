//! Compiles `proto/alc/v1/alc.proto` with protox (a pure-Rust protobuf
//! compiler, so no system `protoc` is needed) and generates the prost
//! messages and tonic client/server from the descriptor set. The encoded
//! descriptor set is kept for gRPC reflection.

use prost::Message;
use std::{env, fs, path::PathBuf};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=proto");
    let fds = protox::compile(["alc/v1/alc.proto"], ["proto"])?;
    let out_dir = PathBuf::from(env::var("OUT_DIR")?);
    fs::write(out_dir.join("alc_descriptor.bin"), fds.encode_to_vec())?;
    tonic_prost_build::configure()
        .build_client(true)
        .build_server(true)
        .compile_fds(fds)?;
    Ok(())
}
