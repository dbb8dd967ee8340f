//! Untrusted bytes, as a client could send them, through everything the
//! service does before planning: protobuf decoding of both request types
//! and the adapter's validation. Nothing may panic; whatever validates must
//! also plan without panicking (on small inputs, to keep runs fast).
//!
//!     cargo +nightly fuzz run decode_and_validate fuzz/corpus/decode_and_validate fuzz/seeds -- -max_total_time=600
//!
//! `fuzz/seeds/` holds the Fig. 1 scenario on a 0.5 m grid as both request
//! types, binary-encoded, so the fuzzer starts from requests that validate.
#![no_main]

use alc::proto;
use libfuzzer_sys::fuzz_target;
use prost::Message;

fuzz_target!(|data: &[u8]| {
    if let Ok(r) = proto::ComputeTargetRequest::decode(data)
        && let Ok(problem) = alc::api::compute_target_problem(r)
        && problem.grid.cells.len() <= 1 << 16
        && problem.graph.keyframes().len() <= 256
    {
        let _ = alc_core::compute_target(&problem);
    }
    if let Ok(r) = proto::ShouldTriggerRequest::decode(data)
        && let Ok((problem, seconds)) = alc::api::should_trigger_problem(r)
        && problem.grid.cells.len() <= 1 << 16
        && problem.graph.keyframes().len() <= 256
    {
        let _ = alc_core::should_trigger(&problem, seconds);
    }
});
