//! The server's integration tests, in one binary: each module starts the
//! real server (in this process on `127.0.0.1:0`, or the `alc-server`
//! binary) and calls it as clients do. Every in-process server counts in
//! its own metrics registry, so the modules run in parallel in one process;
//! what is logged is read from the binary's own log, so no test installs a
//! process-wide log subscriber.

mod adversarial;
mod binary;
mod calibrate;
mod compression;
mod deployment_files;
mod e2e;
mod e2e_neighbor;
mod errors;
mod example_requests;
mod floors;
mod grpcurl;
mod layering;
mod limits;
mod load;
mod metrics;
mod overload;
mod python_client;
mod references;
mod replicas;
mod request_id;
mod security;
mod wire_limits;
