//! alc's server: probabilistic active loop closure planning as a gRPC
//! service. The planning itself is `alc-core`; the messages are
//! `alc-wire`. This package holds what only a server needs:
//!
//! * [`api`] — the protobuf adapter: validation, conversion into the
//!   core's types, responses, and the tonic service with its limits.
//! * [`server`] — the transport stack: layers, reflection, health, TLS,
//!   shutdown.
//! * [`metrics`] — Prometheus metrics and their HTTP endpoint.
//!
//! Clients link `alc-client` instead; nothing here is needed to call the
//! service. The server must not depend on the client, the file formats,
//! the scenario generator, the simulator or the renderer (`tests/layering.rs`
//! checks the resolved dependency graph); its tests use them.

pub mod api;
pub mod metrics;
pub mod server;

/// The wire types (`alc-wire`), under the name the server's code uses.
pub use alc_wire as proto;
