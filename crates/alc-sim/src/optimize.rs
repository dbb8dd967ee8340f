//! SE(2) pose-graph optimization for the simulator: the core's
//! Levenberg–Marquardt ([`alc_core::optimize::se2`]), which the command line
//! (`alc optimize`, `--optimize`) runs too.

pub use alc_core::optimize::se2::*;
