//! The simulator's integration tests, in one binary: exploration runs with
//! the service in the loop (`sim`), the same run sent in full and by
//! reference (`references`), the SLAM-style maps it derives
//! (`slam_style`), and the W100 graph (`w100`).

mod references;
mod sim;
mod slam_style;
mod w100;
