//! The core's integration tests, in one binary: its properties (invariants
//! of Eqs. 5–10 and Algs. 1–3 as property tests) and the covariance
//! recovery's errors.

mod covariance_errors;
mod properties;
