//! The SLAM-style variants in `data/maps/slam/` are what the generator
//! makes today: each is regenerated in memory from its ground-truth map
//! (seed 1, the default options, as `data/maps/slam/README.md` says) and
//! must equal the committed file cell for cell, so the files never drift
//! from the generator.

use alc_core::grid::{OccupancyGrid, UNKNOWN};
use alc_formats::ros_map::read_ros_map;
use alc_sim::slam_style::{SlamStyleOptions, slam_style_with_stats};
use std::path::PathBuf;

fn maps() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../data/maps")
}

fn check(name: &str) {
    let truth = read_ros_map(&maps().join(format!("{name}.yaml"))).unwrap_or_else(|e| panic!("{e}"));
    let committed = read_ros_map(&maps().join(format!("slam/{name}_slam.yaml"))).unwrap_or_else(|e| panic!("{e}"));
    let (variant, stats) = slam_style_with_stats(&truth, 1, &SlamStyleOptions::default());
    let geometry = |g: &OccupancyGrid| (g.resolution, g.origin_x, g.origin_y, g.origin_yaw, g.width, g.height);
    assert_eq!(geometry(&committed), geometry(&truth), "{name}: geometry");
    assert_eq!(geometry(&variant), geometry(&truth), "{name}: geometry");
    let differ = variant.cells.iter().zip(&committed.cells).filter(|(a, b)| a != b).count();
    assert_eq!(differ, 0, "{name}: {differ} cells differ from data/maps/slam/{name}_slam.pgm; regenerate it (see the README there)");
    // What a variant must look like, whatever the seed.
    let occupied = |g: &OccupancyGrid| g.cells.iter().filter(|&&c| c != UNKNOWN && c >= 65).count();
    assert!(stats.wall_cells_kept as f64 <= 0.15 * stats.free_side_wall_cells as f64, "{name}: {stats:?}");
    assert_eq!(occupied(&committed), stats.wall_cells_kept + stats.clutter_cells, "{name}");
    assert!(committed.cells.iter().all(|&c| c == 0 || c == 100 || c == UNKNOWN), "{name}");
}

#[test]
fn warehouse_slam_matches_the_generator() {
    check("warehouse");
}

#[test]
fn depot_slam_matches_the_generator() {
    check("depot");
}

#[test]
fn small_house_slam_matches_the_generator() {
    check("small_house");
}

#[test]
fn bookstore_slam_matches_the_generator() {
    check("bookstore");
}

#[test]
fn willow_slam_matches_the_generator() {
    check("willow");
}
