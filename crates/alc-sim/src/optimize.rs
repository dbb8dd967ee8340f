//! SE(2) pose-graph optimization for the simulator: the shared
//! Levenberg–Marquardt ([`alc_optimize::se2`]), which the command line
//! (`alc optimize`, `--optimize`) runs too.

pub use alc_optimize::se2::*;
