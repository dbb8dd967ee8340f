//! alc: probabilistic active loop closure planning as a gRPC service.
//!
//! * [`core`] — the planning core of the paper, plain synchronous Rust.
//! * [`api`] — the protobuf adapter: validation, conversion, the tonic
//!   service.
//! * [`server`] — the server: reflection, health, shutdown.
//! * [`client`] — a client for robot code and the `alc` CLI.
//! * [`render`] — a decision drawn as SVG (the paper's Fig. 2).

pub mod api;
pub mod client;
pub mod core;
pub mod experiments;
pub mod io;
pub mod metrics;
pub mod render;
pub mod scenarios;
pub mod server;
pub mod sim;

/// Generated protobuf messages and gRPC stubs of `proto/alc/v1/alc.proto`.
pub mod proto {
    #![allow(missing_docs, clippy::all)]
    tonic::include_proto!("alc.v1");

    /// Encoded descriptor set of the proto, served by gRPC reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("alc_descriptor");
}
