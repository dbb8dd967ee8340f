//! The `alc` command line's integration tests, in one binary: the CLI end
//! to end against a live server (`cli`), the pose-graph optimisation and
//! consistency commands (`optimize`), the pictures it draws (`render`),
//! and the calibration of `P_LC` from an attempt log (`calibrate`).

mod calibrate;
mod cli;
mod optimize;
mod render;
