//! Nav2's own map_io unit tests (`nav2_map_server/test/unit/test_map_io.cpp`)
//! on its fixtures (`tests/fixtures/nav2/`, Apache-2.0, see the README
//! there): the 10 × 10 test map loads as the grid of `test_constants.cpp`
//! from PNG, BMP and PGM, in trinary and scale mode, as map_saver's raw
//! output, and inverted with `negate`; an image that does not exist is an
//! error. Also the AWS RoboMaker maps in `data/maps/` (MIT-0).

use alc_core::grid::{OccupancyGrid, UNKNOWN};
use alc_formats::ros_map::{RosMapMetadata, parse_ros_map, read_ros_map};
use std::path::{Path, PathBuf};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/nav2").join(name)
}

/// `g_valid_image_content` of Nav2's `test_constants.cpp`: row-major, the
/// lower-left cell first (as map_server's grid, and ours, store it).
const VALID_IMAGE_CONTENT: [u8; 100] = [
    0, 0, 0, 0, 0, 0, 0, 0, 0, 0, //
    100, 100, 100, 100, 0, 0, 100, 100, 100, 0, //
    100, 100, 100, 100, 0, 0, 100, 100, 100, 0, //
    100, 0, 0, 0, 0, 0, 0, 0, 0, 0, //
    100, 0, 0, 0, 0, 0, 0, 0, 0, 0, //
    100, 0, 0, 0, 0, 0, 100, 100, 0, 0, //
    100, 0, 0, 0, 0, 0, 100, 100, 0, 0, //
    100, 0, 0, 0, 0, 0, 100, 100, 0, 0, //
    100, 0, 0, 0, 0, 0, 100, 100, 0, 0, //
    100, 0, 0, 0, 0, 0, 0, 0, 0, 0, //
];

/// `verifyMapMsg`: the test map's size, resolution and cells (and the
/// origin of `g_valid_origin`).
fn verify(grid: &OccupancyGrid, cells: &[u8; 100], what: &str) {
    assert_eq!((grid.width, grid.height), (10, 10), "{what}");
    assert_eq!(grid.resolution, 0.1, "{what}");
    assert_eq!((grid.origin_x, grid.origin_y, grid.origin_yaw), (2.0, 3.0, 1.0), "{what}");
    assert_eq!(grid.cells, cells, "{what}");
}

/// `testmap.yaml` with its `image`, and `mode` and `negate` replaced.
fn yaml(image: &str, mode: &str, negate: &str) -> String {
    let text = std::fs::read_to_string(fixture("testmap.yaml")).unwrap();
    assert!(text.contains("image: \"testmap.png\"") && text.contains("mode: \"trinary\"") && text.contains("negate: 0"), "{text}");
    text.replace("image: \"testmap.png\"", &format!("image: \"{image}\""))
        .replace("mode: \"trinary\"", &format!("mode: \"{mode}\""))
        .replace("negate: 0", &format!("negate: {negate}"))
}

/// loadValidYAML, loadSaveValidPNG, loadSaveValidBMP, loadSaveValidPGM
/// (their load halves): the YAML's metadata, and the same grid from each
/// image format.
#[test]
fn the_test_map_loads_as_nav2_expects_from_png_bmp_and_pgm() {
    let meta = RosMapMetadata::from_yaml(&std::fs::read_to_string(fixture("testmap.yaml")).unwrap()).unwrap();
    assert_eq!((meta.resolution, meta.origin, meta.negate), (0.1, [2.0, 3.0, 1.0], false));
    assert_eq!((meta.occupied_thresh, meta.free_thresh), (0.65, 0.196));
    verify(&read_ros_map(&fixture("testmap.yaml")).unwrap(), &VALID_IMAGE_CONTENT, "testmap.yaml");
    for image in ["testmap.png", "testmap.bmp", "testmap.pgm"] {
        let bytes = std::fs::read(fixture(image)).unwrap();
        let grid = parse_ros_map(&yaml(image, "trinary", "0"), &bytes).unwrap_or_else(|e| panic!("{image}: {e}"));
        verify(&grid, &VALID_IMAGE_CONTENT, image);
    }
}

/// loadSaveMapModes, scale half: the map in scale mode is the same grid
/// (its pixels are black and near-white only, beyond both thresholds).
#[test]
fn scale_mode_gives_the_same_grid() {
    for image in ["testmap.png", "testmap.bmp", "testmap.pgm"] {
        let grid = parse_ros_map(&yaml(image, "scale", "0"), &std::fs::read(fixture(image)).unwrap()).unwrap();
        verify(&grid, &VALID_IMAGE_CONTENT, image);
    }
}

/// loadSaveMapModes, raw half: map_saver in raw mode writes each cell's
/// value as the pixel's grey level (unknown as 255), top row first; loaded
/// in raw mode, that image is the grid again. The test map's own pixels
/// (254) are no occupancy values: raw mode refuses them.
#[test]
fn raw_mode_reads_map_saver_s_raw_image_back() {
    let mut cells = VALID_IMAGE_CONTENT;
    cells[5] = UNKNOWN; // one unknown cell, bottom row
    let mut pgm = b"P5\n10 10\n255\n".to_vec();
    for row in cells.chunks(10).rev() {
        pgm.extend(row.iter().map(|&c| if c == UNKNOWN { 255 } else { c }));
    }
    let grid = parse_ros_map(&yaml("raw.pgm", "raw", "0"), &pgm).unwrap();
    verify(&grid, &cells, "raw");
    assert!(parse_ros_map(&yaml("testmap.pgm", "raw", "0"), &std::fs::read(fixture("testmap.pgm")).unwrap()).is_err());
}

/// `negate: 1` (or `true`): white is occupied, black free.
#[test]
fn negate_inverts_the_test_map() {
    let inverted = VALID_IMAGE_CONTENT.map(|c| 100 - c);
    for negate in ["1", "true"] {
        for image in ["testmap.png", "testmap.bmp"] {
            let grid = parse_ros_map(&yaml(image, "trinary", negate), &std::fs::read(fixture(image)).unwrap()).unwrap();
            verify(&grid, &inverted, &format!("{image} negate {negate}"));
        }
    }
}

/// loadInvalidFile: metadata naming an image that does not exist is an
/// error that names it.
#[test]
fn a_missing_image_is_an_error() {
    let e = read_ros_map(&fixture("invalid_image.yaml")).unwrap_err().to_string();
    assert!(e.contains("invalid.png"), "{e}");
    assert!(read_ros_map(&fixture("no-such-map.yaml")).is_err());
}

/// The AWS RoboMaker small house and bookstore maps (SLAM output of
/// simulated worlds) load with the cells their pixel levels give: 0 is
/// occupied, 205 unknown (occupancy 50/255 is above `free_thresh` 0.196),
/// 254 free.
#[test]
fn the_robomaker_maps_load() {
    let maps = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/maps");
    for (name, size, origin, occupied, free, unknown) in [
        ("small_house", (500, 500), (-12.5, -12.5), 3_442, 63_021, 183_537),
        ("bookstore", (384, 384), (-10.0, -10.0), 4_954, 61_884, 80_618),
    ] {
        let grid = read_ros_map(&maps.join(format!("{name}.yaml"))).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!((grid.width, grid.height), size, "{name}");
        assert_eq!((grid.resolution, grid.origin_x, grid.origin_y, grid.origin_yaw), (0.05, origin.0, origin.1, 0.0), "{name}");
        let count = |v: u8| grid.cells.iter().filter(|&&c| c == v).count();
        assert_eq!((count(100), count(0), count(UNKNOWN)), (occupied, free, unknown), "{name}");
    }
}
