//! The API adapter: the only code that knows protobuf. Requests are
//! validated and converted into core types ([`convert`], [`resolve`]),
//! decisions into responses ([`response`]); [`service`] is the tonic
//! service, which only delegates.
//!
//! | module | concern |
//! | --- | --- |
//! | [`limits`] | the per-request limits and the counts they look at |
//! | [`admission`] | the memory budget, the job slots, the job on the blocking pool |
//! | [`call`] | one call's span, `finished` line and tenant |
//! | [`status`] | errors as gRPC statuses |
//! | [`state`] | maps and graph states by reference: digests, updates, the cache |
//! | [`resolve`] | from a request to a planning problem: the one path |
//! | [`convert`] | validation of every field, and conversion into core types |
//! | [`response`] | decisions as responses, and their size bound |
//! | [`calibrate`] | `CalibrateLoopClosure`: attempts in, the fitted `P_LC` out |
//! | [`service`] | the tonic service |

pub mod admission;
pub mod calibrate;
pub mod call;
pub mod convert;
pub mod error;
pub mod limits;
pub mod resolve;
pub mod response;
pub mod service;
pub mod state;
pub mod status;

pub use admission::MemoryBudget;
pub use error::FieldError;
pub use limits::{Limits, RequestCounts};
pub use resolve::{Parts, Rpc, compute_target_problem, should_trigger_problem};
pub use service::AlcService;
