//! ROS `map_server` maps: a YAML file beside an image, read into an
//! [`OccupancyGrid`] ([`read_ros_map`], [`parse_ros_map`]) and written
//! from one ([`write_ros_map`], [`format_ros_map`]: trinary, P5 PGM).
//!
//! The YAML keys are those of ROS 1 `map_server` and Nav2
//! `nav2_map_server`:
//!
//! | key | required | meaning |
//! | --- | --- | --- |
//! | `image` | yes | image file, relative to the YAML file's directory unless absolute |
//! | `resolution` | yes | cell edge length, metres (finite, > 0) |
//! | `origin` | yes | `[x, y, yaw]`: map-frame pose of the lower-left corner of the lower-left pixel, metres and radians |
//! | `negate` | yes | integer (non-zero is true) or boolean: whether white means occupied |
//! | `occupied_thresh` | yes | occupancy probability above which a cell is occupied, in [0, 1] |
//! | `free_thresh` | yes | occupancy probability below which a cell is free, in [0, 1], <= `occupied_thresh` |
//! | `mode` | no | `trinary` (default), `scale` or `raw`, in any letter case |
//!
//! Other keys are ignored, as map_server ignores them. Neither loader checks
//! the thresholds; the bounds above are those Nav2's `map_saver` enforces,
//! relaxed to allow equal thresholds where that is well defined.
//!
//! # Pixels to cells
//!
//! The image may be any PNM (binary or ASCII PGM/PPM/PBM, PAM), PNG, BMP,
//! JPEG, GIF or TIFF the `image` crate decodes (the formats map_server,
//! through GraphicsMagick, loads that it has decoders for; the format is
//! told from the bytes, not the name), 8 or 16 bits per channel, or float
//! (TIFF), taken at 16 bits. For each pixel, with the
//! channels scaled to [0, 1] by their full-scale value:
//!
//! * `shade` is the mean of red, green and blue (a grey pixel counts its
//!   level three times, so this is just the level). In `trinary` mode an
//!   image that has an alpha channel also averages the alpha in (opaque = 1):
//!   both ROS 1 and Nav2 do this "to preserve existing behavior", so an opaque
//!   black RGBA pixel has `occ` 0.75, not 1. **Except** when the alpha
//!   channel is fully opaque over the whole image (an RGBA or grey+alpha
//!   PNG saved by an editor that always writes alpha): then it is ignored,
//!   as if the image had none. Averaged in, the opaque alpha would move every
//!   grey towards white, and map_saver's unknown grey 205 (occ 50/255 ≈
//!   0.196, just above `free_thresh` 0.196) to occ 150/1020 ≈ 0.147: free.
//!   A real SLAM map stored that way (uos_maps' `cic.png`) would then be
//!   free all around the building. This is a deliberate departure from
//!   ROS 1's SDL loader, which averages any alpha channel in.
//! * `occ = 1 - shade`, or `occ = shade` when `negate` is set. It is computed
//!   as ROS 1 does, `(full - sum) / full` from the integer channel sum, so a
//!   pixel whose occupancy equals a threshold's decimal value (grey 204 is
//!   exactly 0.2) compares equal to it; Nav2's `1.0 - shade` can be an ulp
//!   off there and put such a pixel on either side.
//! * `trinary`: `occ > occupied_thresh` → 100, else `occ < free_thresh` → 0,
//!   else unknown. A value exactly on a threshold is therefore neither.
//! * `scale` (Nav2's rules): a pixel that is not fully opaque → unknown;
//!   otherwise 100 and 0 as in `trinary`, and in between
//!   `rint((occ - free_thresh) / (occupied_thresh - free_thresh) * 100)`,
//!   rounding half to even, so a value exactly on `free_thresh` is 0 and one
//!   on `occupied_thresh` is 100. ROS 1 instead gives `1 + 98 · ratio`
//!   truncated (1..=99) and only treats fully transparent pixels as unknown.
//!   `scale` needs `free_thresh < occupied_thresh`.
//! * `raw` (Nav2's rules): `round(shade · 255)` is the cell value itself,
//!   with alpha and `negate` playing no part (ROS 1 applies `negate` here).
//!   0..=100 is an occupancy, 255 (the byte of int8 -1) is unknown, anything
//!   else is an error naming the pixel: Nav2 would silently make such pixels
//!   unknown and ROS 1 would store them as out-of-range int8 values, and
//!   neither is a map a planner should trust.
//!
//! The image's top row is the grid's last row: grid row 0 is the bottom of
//! the image, so cell (0, 0) is the lower-left pixel, at `origin`.
//!
//! Samples whose maxval is 255 or 65535 (what `map_saver`, GIMP and most
//! tools write) are used exactly. PNM files with another maxval are rescaled
//! by the `image` crate to the full 8-bit (maxval < 256) or 16-bit range with
//! rounding, much as GraphicsMagick rescales them to its 16-bit quantum for
//! Nav2, so a sample lying exactly on a threshold may land on either side.

use alc_core::grid::{OccupancyGrid, UNKNOWN};
use image::{DynamicImage, ImageReader};
use serde_yaml_ng::Value;
use std::io::Cursor;
use std::path::{Path, PathBuf};

/// How pixel values become cells (the YAML key `mode`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub enum MapMode {
    /// Occupied (100), free (0) or unknown.
    #[default]
    Trinary,
    /// Occupied, free, unknown, or a percentage between the thresholds.
    Scale,
    /// The pixel value is the cell value.
    Raw,
}

/// The contents of a map_server YAML file, validated.
#[derive(Clone, Debug, PartialEq)]
pub struct RosMapMetadata {
    /// The `image` key as written: relative to the YAML file's directory
    /// unless absolute (see [`RosMapMetadata::image_path`]).
    pub image: PathBuf,
    /// Cell edge length, metres; finite and > 0.
    pub resolution: f64,
    /// Map-frame pose `[x, y, yaw]` of the lower-left corner of the
    /// lower-left pixel, metres, metres, radians; all finite.
    pub origin: [f64; 3],
    /// Whether white pixels are occupied and black ones free.
    pub negate: bool,
    /// Occupancy probability (0..=1) above which a cell is occupied.
    pub occupied_thresh: f64,
    /// Occupancy probability (0..=1) below which a cell is free; at most
    /// `occupied_thresh` (strictly below it in [`MapMode::Scale`]).
    pub free_thresh: f64,
    /// How pixels become cells; [`MapMode::Trinary`] when the key is absent.
    pub mode: MapMode,
}

/// Why a map could not be read. Every message starts with the file it is
/// about: the path as given (or resolved, for the image) when reading from
/// disk, or `map YAML` and the YAML's `image` value for [`parse_ros_map`].
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum RosMapError {
    /// The YAML or image file could not be read from disk.
    #[error("{file}: cannot read: {reason}")]
    Read {
        /// The path.
        file: String,
        /// The operating system's reason.
        reason: String,
    },
    /// The YAML is not well-formed, or its top level is not a mapping.
    #[error("{file}: malformed YAML: {reason}")]
    Yaml {
        /// The YAML file.
        file: String,
        /// The parser's reason, with line and column where it knows them.
        reason: String,
    },
    /// A required key is absent.
    #[error("{file}: missing key `{key}`")]
    MissingKey {
        /// The YAML file.
        file: String,
        /// The key.
        key: &'static str,
    },
    /// A key has a value of the wrong type or out of range.
    #[error("{file}: key `{key}`: {reason}")]
    InvalidValue {
        /// The YAML file.
        file: String,
        /// The key.
        key: &'static str,
        /// What is wrong with its value.
        reason: String,
    },
    /// The image is not a PNM, PNG, BMP, JPEG, GIF or TIFF the `image`
    /// crate can decode (unknown format, truncated, corrupt).
    #[error("{file}: cannot decode image: {reason}")]
    Image {
        /// The image file.
        file: String,
        /// The decoder's reason.
        reason: String,
    },
    /// The image has no pixels.
    #[error("{file}: image is {width} × {height} pixels; a map needs at least one")]
    EmptyImage {
        /// The image file.
        file: String,
        /// Columns, pixels.
        width: u32,
        /// Rows, pixels.
        height: u32,
    },
    /// In `raw` mode, a pixel's value is neither an occupancy (0..=100) nor
    /// unknown (255).
    #[error(
        "{file}: pixel at column {column}, row {row} (from the image's top left): raw value {value} \
         is neither an occupancy 0..=100 nor 255 (unknown)"
    )]
    RawValueOutOfRange {
        /// The image file.
        file: String,
        /// Pixel column, from the left.
        column: u32,
        /// Pixel row, from the top of the image (grid row `height - 1 - row`).
        row: u32,
        /// `round(shade · 255)`.
        value: u8,
    },
}

/// The file name [`parse_ros_map`] and [`RosMapMetadata::from_yaml`] use in
/// errors, as they are given text rather than a path.
const YAML_NAME: &str = "map YAML";

/// Reads a map_server map: the YAML file at `yaml_path` and the image it
/// names. Errors name the YAML path as given and the image path as resolved.
pub fn read_ros_map(yaml_path: &Path) -> Result<OccupancyGrid, RosMapError> {
    let yaml_name = yaml_path.display().to_string();
    let bytes = std::fs::read(yaml_path)
        .map_err(|e| RosMapError::Read { file: yaml_name.clone(), reason: e.to_string() })?;
    let text = std::str::from_utf8(&bytes).map_err(|e| RosMapError::Yaml {
        file: yaml_name.clone(),
        reason: format!("not valid UTF-8 text ({e})"),
    })?;
    let meta = RosMapMetadata::parse_named(text, &yaml_name)?;
    let image_path = meta.image_path(yaml_path);
    let image_name = image_path.display().to_string();
    let image = std::fs::read(&image_path)
        .map_err(|e| RosMapError::Read { file: image_name.clone(), reason: e.to_string() })?;
    meta.grid_from_image(&image, &image_name)
}

/// Builds a map from the text of its YAML file and the bytes of its image
/// (already loaded, so the YAML's `image` key only names the image in
/// errors).
pub fn parse_ros_map(yaml: &str, image: &[u8]) -> Result<OccupancyGrid, RosMapError> {
    let meta = RosMapMetadata::from_yaml(yaml)?;
    let image_name = meta.image.display().to_string();
    meta.grid_from_image(image, &image_name)
}

impl RosMapMetadata {
    /// Parses and validates the text of a map_server YAML file.
    pub fn from_yaml(yaml: &str) -> Result<Self, RosMapError> {
        Self::parse_named(yaml, YAML_NAME)
    }

    /// The image file: [`RosMapMetadata::image`] if absolute, else that path
    /// in the directory of `yaml_path` (as map_server does with `dirname`).
    pub fn image_path(&self, yaml_path: &Path) -> PathBuf {
        if self.image.is_absolute() {
            return self.image.clone();
        }
        match yaml_path.parent() {
            Some(dir) => dir.join(&self.image),
            None => self.image.clone(),
        }
    }

    fn parse_named(yaml: &str, file: &str) -> Result<Self, RosMapError> {
        let doc: Value = serde_yaml_ng::from_str(yaml)
            .map_err(|e| RosMapError::Yaml { file: file.to_owned(), reason: e.to_string() })?;
        let Some(map) = doc.as_mapping() else {
            return Err(RosMapError::Yaml {
                file: file.to_owned(),
                reason: "the top level is not a mapping of keys to values".to_owned(),
            });
        };
        let keys = Keys { map, file };

        let image = keys.required("image")?;
        let image = match image.as_str() {
            Some(s) if !s.is_empty() => PathBuf::from(s),
            Some(_) => return Err(keys.invalid("image", "is empty")),
            None => return Err(keys.invalid("image", "must be a file name")),
        };

        let resolution = keys.number("resolution")?;
        if !(resolution.is_finite() && resolution > 0.0) {
            return Err(keys.invalid("resolution", format!("{resolution} m is not a finite length > 0")));
        }

        let origin = keys.required("origin")?;
        let Some(items) = origin.as_sequence().filter(|s| s.len() == 3) else {
            return Err(keys.invalid("origin", "must be a list of three numbers [x, y, yaw]"));
        };
        let mut xyz = [0.0; 3];
        for ((slot, item), name) in xyz.iter_mut().zip(items).zip(["x", "y", "yaw"]) {
            match item.as_f64() {
                Some(v) if v.is_finite() => *slot = v,
                _ => return Err(keys.invalid("origin", format!("{name} is not a finite number"))),
            }
        }

        let negate = keys.required("negate")?;
        // map_server reads `negate` as an int and falls back to a bool; C++
        // turns any non-zero int into true.
        let negate = match (negate.as_i64(), negate.as_bool()) {
            (Some(n), _) => n != 0,
            (None, Some(b)) => b,
            _ => return Err(keys.invalid("negate", "must be an integer (0 or 1) or a boolean")),
        };

        let occupied_thresh = keys.probability("occupied_thresh")?;
        let free_thresh = keys.probability("free_thresh")?;
        if free_thresh > occupied_thresh {
            return Err(keys.invalid(
                "free_thresh",
                format!("{free_thresh} is above occupied_thresh {occupied_thresh}"),
            ));
        }

        let mode = match map.get("mode") {
            None => MapMode::Trinary,
            // Nav2 lower-cases the mode before matching it.
            Some(v) => match v.as_str().map(str::to_ascii_lowercase).as_deref() {
                Some("trinary") => MapMode::Trinary,
                Some("scale") => MapMode::Scale,
                Some("raw") => MapMode::Raw,
                _ => {
                    return Err(
                        keys.invalid("mode", format!("{} is not one of trinary, scale, raw", describe(v)))
                    );
                }
            },
        };
        // Between equal thresholds Nav2's linear map divides zero by zero.
        if mode == MapMode::Scale && free_thresh == occupied_thresh {
            return Err(keys.invalid(
                "free_thresh",
                format!("{free_thresh} equals occupied_thresh; scale mode needs it to be smaller"),
            ));
        }

        Ok(Self { image, resolution, origin: xyz, negate, occupied_thresh, free_thresh, mode })
    }

    fn grid_from_image(&self, bytes: &[u8], file: &str) -> Result<OccupancyGrid, RosMapError> {
        let image_error = |reason: String| RosMapError::Image { file: file.to_owned(), reason };
        // The default limits cap the decoder's allocation (512 MiB), so a
        // header that claims a huge image fails instead of exhausting memory.
        let img = ImageReader::new(Cursor::new(bytes))
            .with_guessed_format()
            .map_err(|e| image_error(e.to_string()))?
            .decode()
            .map_err(|e| image_error(e.to_string()))?;
        let (width, height) = (img.width(), img.height());
        if width == 0 || height == 0 {
            return Err(RosMapError::EmptyImage { file: file.to_owned(), width, height });
        }
        let cells = self.cells(&img, file)?;
        Ok(OccupancyGrid {
            resolution: self.resolution,
            origin_x: self.origin[0],
            origin_y: self.origin[1],
            origin_yaw: self.origin[2],
            width: width as usize,
            height: height as usize,
            cells,
        })
    }

    /// The cells of a decoded image, grid row 0 being the image's bottom row.
    fn cells(&self, img: &DynamicImage, file: &str) -> Result<Vec<u8>, RosMapError> {
        // An alpha channel that is opaque everywhere says nothing, and is
        // not averaged in (see the module documentation).
        let has_alpha = img.color().has_alpha() && !fully_opaque(img);
        let (w, h) = (img.width(), img.height());
        // Each pixel is handed on as (sum of R, G and B, alpha) in the
        // image's own depth, so 8-bit images are neither copied nor widened.
        let fill = |max: u32, pixels: &mut dyn Iterator<Item = (u32, u32)>| {
            self.fill(w, h, max, has_alpha, pixels, file)
        };
        match img {
            DynamicImage::ImageLuma8(b) => {
                fill(255, &mut b.as_raw().iter().map(|&v| (3 * u32::from(v), 255)))
            }
            DynamicImage::ImageLumaA8(b) => {
                fill(255, &mut b.as_raw().chunks_exact(2).map(|p| (3 * u32::from(p[0]), u32::from(p[1]))))
            }
            DynamicImage::ImageRgb8(b) => fill(
                255,
                &mut b.as_raw().chunks_exact(3).map(|p| (p.iter().map(|&c| u32::from(c)).sum(), 255)),
            ),
            DynamicImage::ImageRgba8(b) => fill(
                255,
                &mut b
                    .as_raw()
                    .chunks_exact(4)
                    .map(|p| (p[..3].iter().map(|&c| u32::from(c)).sum(), u32::from(p[3]))),
            ),
            DynamicImage::ImageLuma16(b) => {
                fill(65535, &mut b.as_raw().iter().map(|&v| (3 * u32::from(v), 65535)))
            }
            DynamicImage::ImageLumaA16(b) => {
                fill(65535, &mut b.as_raw().chunks_exact(2).map(|p| (3 * u32::from(p[0]), u32::from(p[1]))))
            }
            DynamicImage::ImageRgb16(b) => fill(
                65535,
                &mut b.as_raw().chunks_exact(3).map(|p| (p.iter().map(|&c| u32::from(c)).sum(), 65535)),
            ),
            // RGBA16 and the float layouts (float TIFF), at 16 bits.
            other => {
                let b = other.to_rgba16();
                fill(
                    65535,
                    &mut b
                        .as_raw()
                        .chunks_exact(4)
                        .map(|p| (p[..3].iter().map(|&c| u32::from(c)).sum(), u32::from(p[3]))),
                )
            }
        }
    }

    /// Classifies `pixels` (image order, top row first) into a grid.
    fn fill(
        &self,
        width: u32,
        height: u32,
        max: u32,
        has_alpha: bool,
        pixels: &mut dyn Iterator<Item = (u32, u32)>,
        file: &str,
    ) -> Result<Vec<u8>, RosMapError> {
        let (w, h) = (width as usize, height as usize);
        let mut cells = vec![UNKNOWN; w * h];
        for (i, (rgb_sum, alpha)) in pixels.take(w * h).enumerate() {
            let (x, y) = (i % w, i / w);
            let cell = self.classify(rgb_sum, alpha, has_alpha, max).map_err(|value| {
                RosMapError::RawValueOutOfRange {
                    file: file.to_owned(),
                    column: x as u32,
                    row: y as u32,
                    value,
                }
            })?;
            cells[(h - 1 - y) * w + x] = cell;
        }
        Ok(cells)
    }

    /// One pixel's cell (int8 byte). `rgb_sum` is R + G + B and `alpha` the
    /// alpha, each channel in 0..=`max`. The error is the out-of-range raw
    /// value.
    fn classify(&self, rgb_sum: u32, alpha: u32, has_alpha: bool, max: u32) -> Result<u8, u8> {
        if self.mode == MapMode::Raw {
            // No tie can occur: sum · 255 / (3 · max) is never k + ½ for
            // max 255 or 65535, so round-half-away (C++ std::round) is moot.
            let value = (f64::from(rgb_sum) * 255.0 / f64::from(3 * max)).round() as u8;
            return match value {
                0..=100 => Ok(value),
                255 => Ok(UNKNOWN),
                _ => Err(value),
            };
        }
        if self.mode == MapMode::Scale && has_alpha && alpha != max {
            return Ok(UNKNOWN);
        }
        let (sum, n) =
            if self.mode == MapMode::Trinary && has_alpha { (rgb_sum + alpha, 4) } else { (rgb_sum, 3) };
        // One division of exact integers rounds the true ratio only once, so
        // occupancies that equal a threshold compare equal (see module doc).
        let full = n * max;
        let occ = if self.negate {
            f64::from(sum) / f64::from(full)
        } else {
            f64::from(full - sum) / f64::from(full)
        };
        Ok(if occ > self.occupied_thresh {
            100
        } else if occ < self.free_thresh {
            0
        } else if self.mode == MapMode::Trinary {
            UNKNOWN
        } else {
            // Nav2's std::rint, whose default rounding is half to even. The
            // ratio lies in [0, 1] here, so the cast cannot saturate.
            ((occ - self.free_thresh) / (self.occupied_thresh - self.free_thresh) * 100.0).round_ties_even()
                as u8
        })
    }
}

/// Whether every pixel of `img` is fully opaque (true for an image without
/// alpha).
fn fully_opaque(img: &DynamicImage) -> bool {
    match img {
        DynamicImage::ImageLumaA8(b) => b.as_raw().chunks_exact(2).all(|p| p[1] == u8::MAX),
        DynamicImage::ImageRgba8(b) => b.as_raw().chunks_exact(4).all(|p| p[3] == u8::MAX),
        DynamicImage::ImageLumaA16(b) => b.as_raw().chunks_exact(2).all(|p| p[1] == u16::MAX),
        DynamicImage::ImageRgba16(b) => b.as_raw().chunks_exact(4).all(|p| p[3] == u16::MAX),
        other if other.color().has_alpha() => other.to_rgba16().as_raw().chunks_exact(4).all(|p| p[3] == u16::MAX),
        _ => true,
    }
}

/// Grey level [`format_ros_map`] writes for a free cell.
pub const FREE_LEVEL: u8 = 254;
/// Grey level [`format_ros_map`] writes for an occupied cell.
pub const OCCUPIED_LEVEL: u8 = 0;
/// Grey level [`format_ros_map`] writes for an unknown cell.
pub const UNKNOWN_LEVEL: u8 = 205;

/// Occupancy, percent, at and above which [`format_ros_map`] writes a cell
/// as occupied: the written `occupied_thresh` (0.65) as a percentage.
pub const WRITE_OCCUPIED_PERCENT: u8 = 65;
/// Occupancy, percent, at and below which [`format_ros_map`] writes a cell
/// as free: the written `free_thresh` (0.196) as a percentage, rounded down.
pub const WRITE_FREE_PERCENT: u8 = 19;

/// Why a grid cannot be written as a map_server map.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum WriteRosMapError {
    /// The grid is not a map a reader could load back: no cells, cells
    /// that do not match its size, or a resolution or origin that is not a
    /// finite number (resolution > 0).
    #[error("cannot write the map: {0}")]
    InvalidGrid(String),
    /// A file could not be written.
    #[error("{file}: cannot write: {reason}")]
    Write {
        /// The path.
        file: String,
        /// The operating system's reason.
        reason: String,
    },
}

/// A map_server map as text and bytes, what [`format_ros_map`] returns.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RosMapFiles {
    /// The YAML file's text.
    pub yaml: String,
    /// The image: a binary PGM (P5, maxval 255).
    pub pgm: Vec<u8>,
}

/// Formats a grid as a map_server map whose YAML names `image_file_name`
/// (relative to the YAML's directory): `resolution`, `origin` `[x, y, yaw]`
/// (metres, metres, radians), `negate: 0`, `occupied_thresh: 0.65`,
/// `free_thresh: 0.196`, `mode: trinary`, and a P5 PGM whose first row is
/// the grid's last (highest y), as [`parse_ros_map`] reads it.
///
/// Cells are written as three levels, as `map_saver` does with these
/// thresholds: occupancy 0..=19 % as free ([`FREE_LEVEL`], 254),
/// 65..=100 % as occupied ([`OCCUPIED_LEVEL`], 0), anything else —
/// unknown, 20..=64 %, or a byte above 100 that is not [`UNKNOWN`] — as
/// unknown ([`UNKNOWN_LEVEL`], 205). So a grid of 0, 100 and [`UNKNOWN`]
/// cells reads back exactly as it was; other occupancies read back as 0,
/// 100 or unknown. Numbers are written in full precision (the shortest
/// text that reads back as the same `f64`).
pub fn format_ros_map(grid: &OccupancyGrid, image_file_name: &str) -> Result<RosMapFiles, WriteRosMapError> {
    let invalid = |reason: String| Err(WriteRosMapError::InvalidGrid(reason));
    let (w, h) = (grid.width, grid.height);
    if w == 0 || h == 0 {
        return invalid(format!("the grid is {w} × {h} cells; a map needs at least one"));
    }
    if w.checked_mul(h) != Some(grid.cells.len()) {
        return invalid(format!("the grid is {w} × {h} cells but holds {} cells", grid.cells.len()));
    }
    if !(grid.resolution.is_finite() && grid.resolution > 0.0) {
        return invalid(format!("resolution {} m is not a finite length > 0", grid.resolution));
    }
    for (name, v) in [("x", grid.origin_x), ("y", grid.origin_y), ("yaw", grid.origin_yaw)] {
        if !v.is_finite() {
            return invalid(format!("origin {name} {v} is not a finite number"));
        }
    }
    if image_file_name.is_empty() || image_file_name.contains(['\n', '\r']) {
        return invalid(format!("{image_file_name:?} is not an image file name"));
    }
    let yaml = format!(
        "image: {}\nmode: trinary\nresolution: {}\norigin: [{}, {}, {}]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n",
        yaml_string(image_file_name),
        yaml_number(grid.resolution),
        yaml_number(grid.origin_x),
        yaml_number(grid.origin_y),
        yaml_number(grid.origin_yaw),
    );
    let mut pgm = format!("P5\n{w} {h}\n255\n").into_bytes();
    pgm.reserve(w * h);
    for row in grid.cells.chunks_exact(w).rev() {
        pgm.extend(row.iter().map(|&c| match c {
            0..=WRITE_FREE_PERCENT => FREE_LEVEL,
            WRITE_OCCUPIED_PERCENT..=100 => OCCUPIED_LEVEL,
            _ => UNKNOWN_LEVEL,
        }));
    }
    Ok(RosMapFiles { yaml, pgm })
}

/// Writes a grid as a map_server map: the YAML at `yaml_path` and the PGM
/// as `image_file_name` in the YAML's directory (see [`format_ros_map`]).
/// The directory must exist. Errors name the file that could not be
/// written.
pub fn write_ros_map(grid: &OccupancyGrid, yaml_path: &Path, image_file_name: &str) -> Result<(), WriteRosMapError> {
    let files = format_ros_map(grid, image_file_name)?;
    let image_path = match yaml_path.parent() {
        Some(dir) => dir.join(image_file_name),
        None => PathBuf::from(image_file_name),
    };
    let write = |path: &Path, bytes: &[u8]| {
        std::fs::write(path, bytes)
            .map_err(|e| WriteRosMapError::Write { file: path.display().to_string(), reason: e.to_string() })
    };
    write(&image_path, &files.pgm)?;
    write(yaml_path, files.yaml.as_bytes())
}

/// `{}` on f64 is the shortest decimal text that reads back as the same
/// number and never uses an exponent; a `.0` keeps integral values floats.
fn yaml_number(v: f64) -> String {
    let s = v.to_string();
    if s.contains('.') { s } else { s + ".0" }
}

/// A file name as a YAML scalar: plain when that reads back as the same
/// string, else double-quoted.
fn yaml_string(s: &str) -> String {
    let plain = s.chars().all(|c| c.is_ascii_alphanumeric() || "._-/".contains(c))
        && s.starts_with(|c: char| c.is_ascii_alphanumeric() || c == '_' || c == '/' || c == '.')
        && serde_yaml_ng::from_str::<Value>(s).ok().and_then(|v| v.as_str().map(str::to_owned)).as_deref() == Some(s);
    if plain {
        return s.to_owned();
    }
    let mut out = String::from("\"");
    for c in s.chars() {
        match c {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            c if c.is_control() => out.push_str(&format!("\\u{:04x}", c as u32)),
            c => out.push(c),
        }
    }
    out.push('"');
    out
}

/// Key lookup with errors that name the file and key.
struct Keys<'a> {
    map: &'a serde_yaml_ng::Mapping,
    file: &'a str,
}

impl Keys<'_> {
    fn required(&self, key: &'static str) -> Result<&Value, RosMapError> {
        self.map.get(key).ok_or_else(|| RosMapError::MissingKey { file: self.file.to_owned(), key })
    }

    fn invalid(&self, key: &'static str, reason: impl Into<String>) -> RosMapError {
        RosMapError::InvalidValue { file: self.file.to_owned(), key, reason: reason.into() }
    }

    fn number(&self, key: &'static str) -> Result<f64, RosMapError> {
        let v = self.required(key)?;
        v.as_f64().ok_or_else(|| self.invalid(key, format!("{} is not a number", describe(v))))
    }

    fn probability(&self, key: &'static str) -> Result<f64, RosMapError> {
        let p = self.number(key)?;
        if (0.0..=1.0).contains(&p) {
            Ok(p)
        } else {
            Err(self.invalid(key, format!("{p} is not a probability in [0, 1]")))
        }
    }
}

/// A short rendering of a YAML value for error messages.
fn describe(v: &Value) -> String {
    match v {
        Value::String(s) => format!("{s:?}"),
        Value::Number(n) => n.to_string(),
        Value::Bool(b) => b.to_string(),
        Value::Null => "null".to_owned(),
        Value::Sequence(_) => "a list".to_owned(),
        Value::Mapping(_) => "a mapping".to_owned(),
        Value::Tagged(t) => format!("a value tagged {}", t.tag),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const U: u8 = UNKNOWN;

    /// A binary PGM (P5) with maxval 255 from rows of levels, top row first.
    fn p5(rows: &[&[u8]]) -> Vec<u8> {
        let mut out = format!("P5\n# made by hand\n{} {}\n255\n", rows[0].len(), rows.len()).into_bytes();
        rows.iter().for_each(|r| out.extend_from_slice(r));
        out
    }

    /// An ASCII PGM (P2) from rows of levels, top row first.
    fn p2(maxval: u32, rows: &[&[u32]]) -> Vec<u8> {
        let mut out = format!("P2\n{} {}\n{maxval}\n", rows[0].len(), rows.len());
        for r in rows {
            let line: Vec<String> = r.iter().map(u32::to_string).collect();
            out += &line.join(" ");
            out += "\n";
        }
        out.into_bytes()
    }

    /// A binary 16-bit PGM (P5, big-endian samples).
    fn p5_16(maxval: u16, rows: &[&[u16]]) -> Vec<u8> {
        let mut out = format!("P5\n{} {}\n{maxval}\n", rows[0].len(), rows.len()).into_bytes();
        rows.iter().flat_map(|r| r.iter()).for_each(|v| out.extend_from_slice(&v.to_be_bytes()));
        out
    }

    fn png(img: DynamicImage) -> Vec<u8> {
        let mut out = Cursor::new(Vec::new());
        img.write_to(&mut out, image::ImageFormat::Png).unwrap();
        out.into_inner()
    }

    fn yaml(mode: &str, negate: &str, occ: f64, free: f64) -> String {
        format!(
            "image: test.pgm\nmode: {mode}\nresolution: 0.1\norigin: [1.5, -2, 0.25]\n\
             negate: {negate}\noccupied_thresh: {occ}\nfree_thresh: {free}\n"
        )
    }

    fn cells(yaml: &str, image: &[u8]) -> Vec<u8> {
        parse_ros_map(yaml, image).unwrap_or_else(|e| panic!("{e}")).cells
    }

    fn err(yaml: &str, image: &[u8]) -> RosMapError {
        match parse_ros_map(yaml, image) {
            Ok(_) => panic!("expected an error"),
            Err(e) => e,
        }
    }

    /// A 3 × 2 image whose rows hold: 0 → occ 1 (occupied); 254 → 1/255
    /// (free); 205 → 50/255 ≈ 0.196078, just above 0.196 (unknown); 255 → 0
    /// (free); 100 → 155/255 ≈ 0.61 (unknown); 128 → 127/255 ≈ 0.498
    /// (unknown).
    const TOP: [u8; 3] = [0, 254, 205];
    const BOTTOM: [u8; 3] = [255, 100, 128];

    /// The fields of a grid, to compare two grids exactly.
    fn fields(g: &OccupancyGrid) -> (f64, f64, f64, f64, usize, usize, &[u8]) {
        (g.resolution, g.origin_x, g.origin_y, g.origin_yaw, g.width, g.height, &g.cells)
    }

    fn round_trip(g: &OccupancyGrid, image: &str) -> OccupancyGrid {
        let files = format_ros_map(g, image).unwrap();
        let meta = RosMapMetadata::from_yaml(&files.yaml).unwrap();
        assert_eq!(meta.image, PathBuf::from(image));
        assert_eq!((meta.negate, meta.occupied_thresh, meta.free_thresh, meta.mode), (false, 0.65, 0.196, MapMode::Trinary));
        parse_ros_map(&files.yaml, &files.pgm).unwrap()
    }

    #[test]
    fn written_maps_read_back_exactly() {
        // All three classes, every row different, so a flip would show.
        let g = OccupancyGrid {
            resolution: 0.05,
            origin_x: -15.1,
            origin_y: 0.0,
            origin_yaw: 0.1 + 0.2,
            width: 3,
            height: 3,
            cells: vec![0, 100, U, U, 0, 0, 100, 100, U],
        };
        let files = format_ros_map(&g, "room.pgm").unwrap();
        assert_eq!(
            files.yaml,
            "image: room.pgm\nmode: trinary\nresolution: 0.05\norigin: [-15.1, 0.0, 0.30000000000000004]\nnegate: 0\n\
             occupied_thresh: 0.65\nfree_thresh: 0.196\n"
        );
        // Image row 0 is the grid's top row (highest y).
        assert_eq!(files.pgm, [b"P5\n3 3\n255\n".as_slice(), &[0, 0, 205, 205, 254, 254, 254, 0, 205]].concat());
        assert_eq!(fields(&round_trip(&g, "room.pgm")), fields(&g));

        // Non-square, both ways round, with a 1-cell-wide and a 1-cell-high grid.
        for (w, h) in [(5, 2), (2, 7), (1, 4), (6, 1)] {
            let cells = (0..w * h).map(|k| [0, 100, U][(k * 7 + k / 3) % 3]).collect();
            let g = OccupancyGrid { resolution: 0.03, origin_x: 1.5, origin_y: -25.0, origin_yaw: 0.0, width: w, height: h, cells };
            assert_eq!(fields(&round_trip(&g, "maps/x_slam.pgm")), fields(&g), "{w} × {h}");
        }
    }

    #[test]
    fn written_levels_follow_map_saver_and_odd_names_are_quoted() {
        let g = OccupancyGrid {
            resolution: 1.0,
            origin_x: 0.0,
            origin_y: 0.0,
            origin_yaw: 0.0,
            width: 8,
            height: 1,
            cells: vec![0, 19, 20, 64, 65, 100, 101, U],
        };
        let files = format_ros_map(&g, "a map: #1.pgm").unwrap();
        assert_eq!(&files.pgm[11..], [254, 254, 205, 205, 0, 0, 205, 205]);
        assert_eq!(cells(&files.yaml, &files.pgm), [0, 0, U, U, 100, 100, U, U]);
        assert_eq!(RosMapMetadata::from_yaml(&files.yaml).unwrap().image, PathBuf::from("a map: #1.pgm"));
        for name in ["true", "1.5", "null", "~", "-x.pgm", "x\"y\\z.pgm"] {
            let files = format_ros_map(&g, name).unwrap();
            assert_eq!(RosMapMetadata::from_yaml(&files.yaml).unwrap().image, PathBuf::from(name), "{}", files.yaml);
        }
    }

    #[test]
    fn unwritable_grids_are_errors() {
        let good = OccupancyGrid {
            resolution: 0.05,
            origin_x: 0.0,
            origin_y: 0.0,
            origin_yaw: 0.0,
            width: 2,
            height: 2,
            cells: vec![0; 4],
        };
        let bad = [
            OccupancyGrid { width: 0, height: 0, cells: vec![], ..good.clone() },
            OccupancyGrid { cells: vec![0; 3], ..good.clone() },
            OccupancyGrid { resolution: 0.0, ..good.clone() },
            OccupancyGrid { resolution: f64::NAN, ..good.clone() },
            OccupancyGrid { origin_yaw: f64::INFINITY, ..good.clone() },
        ];
        for g in &bad {
            assert!(matches!(format_ros_map(g, "m.pgm"), Err(WriteRosMapError::InvalidGrid(_))), "{g:?}");
        }
        assert!(matches!(format_ros_map(&good, ""), Err(WriteRosMapError::InvalidGrid(_))));
        let missing = Path::new("no/such/dir/m.yaml");
        let e = write_ros_map(&good, missing, "m.pgm").unwrap_err();
        assert!(matches!(&e, WriteRosMapError::Write { file, .. } if file.ends_with("m.pgm")), "{e}");
    }

    #[test]
    fn trinary_p5_with_row_flip_and_geometry() {
        let g = parse_ros_map(&yaml("trinary", "0", 0.65, 0.196), &p5(&[&TOP, &BOTTOM])).unwrap();
        assert_eq!((g.width, g.height), (3, 2));
        assert_eq!((g.resolution, g.origin_x, g.origin_y, g.origin_yaw), (0.1, 1.5, -2.0, 0.25));
        // Grid row 0 is the image's bottom row.
        assert_eq!(g.cells, [0, U, U, 100, 0, U]);
    }

    #[test]
    fn ascii_p2_matches_binary_p5() {
        let rows: [&[u32]; 2] = [&[0, 254, 205], &[255, 100, 128]];
        assert_eq!(cells(&yaml("trinary", "0", 0.65, 0.196), &p2(255, &rows)), [0, U, U, 100, 0, U]);
        // maxval 100: 100 is white (free), 0 black (occupied), 50 mid-grey.
        let rows: [&[u32]; 1] = [&[100, 0, 50]];
        assert_eq!(cells(&yaml("trinary", "0", 0.65, 0.196), &p2(100, &rows)), [0, 100, U]);
    }

    #[test]
    fn mode_defaults_to_trinary_and_ignores_case() {
        let no_mode = yaml("trinary", "0", 0.65, 0.196).replace("mode: trinary\n", "");
        assert_eq!(RosMapMetadata::from_yaml(&no_mode).unwrap().mode, MapMode::Trinary);
        assert_eq!(cells(&no_mode, &p5(&[&TOP, &BOTTOM])), [0, U, U, 100, 0, U]);
        assert_eq!(RosMapMetadata::from_yaml(&yaml("Scale", "0", 0.65, 0.196)).unwrap().mode, MapMode::Scale);
        assert_eq!(RosMapMetadata::from_yaml(&yaml("RAW", "0", 0.65, 0.196)).unwrap().mode, MapMode::Raw);
    }

    #[test]
    fn negate_inverts_as_int_or_bool() {
        // occ = level / 255: 0 → 0 (free), 254 → 0.996, 205 → 0.804 and
        // 255 → 1 (occupied), 100 → 0.39 and 128 → 0.50 (unknown).
        let expected = [100, U, U, 0, 100, 100];
        for negate in ["1", "true", "-3"] {
            assert_eq!(
                cells(&yaml("trinary", negate, 0.65, 0.196), &p5(&[&TOP, &BOTTOM])),
                expected,
                "{negate}"
            );
        }
        assert!(!RosMapMetadata::from_yaml(&yaml("trinary", "false", 0.65, 0.196)).unwrap().negate);
    }

    #[test]
    fn values_exactly_on_a_threshold_are_neither_free_nor_occupied() {
        // Level 204 has occ 51/255 = 0.2 and level 51 has 204/255 = 0.8
        // exactly; the comparisons are strict, so both are unknown, while
        // their neighbours 205 and 50 fall on the far sides.
        let img = p5(&[&[204, 51, 205, 50]]);
        assert_eq!(cells(&yaml("trinary", "0", 0.8, 0.2), &img), [U, U, 0, 100]);
        // With thresholds 0 and 1 nothing is strictly beyond them.
        assert_eq!(cells(&yaml("trinary", "0", 1.0, 0.0), &p5(&[&[0, 255, 128]])), [U, U, U]);
        // Equal thresholds leave only the exact value unknown.
        assert_eq!(cells(&yaml("trinary", "0", 0.2, 0.2), &img), [U, 100, 0, 100]);
    }

    #[test]
    fn scale_is_linear_between_thresholds_with_nav2_rounding() {
        // Thresholds 0.2 / 0.8: the percentage is (204 - level) / 153 · 100.
        // 204 → exactly 0.2 → 0; 51 → exactly 0.8 → 100; 128 → 49.67 → 50;
        // 166 → 24.84 → 25; 205 → free; 50 → occupied.
        let img = p5(&[&[204, 51, 128, 166, 205, 50]]);
        assert_eq!(cells(&yaml("scale", "0", 0.8, 0.2), &img), [0, 100, 50, 25, 0, 100]);
        // Thresholds 0.06 / 0.86 put levels 51, 102, 153, 204 at exactly
        // 92.5, 67.5, 42.5 and 17.5 %: std::rint rounds ties to even.
        let img = p5(&[&[51, 102, 153, 204]]);
        assert_eq!(cells(&yaml("scale", "0", 0.86, 0.06), &img), [92, 68, 42, 18]);
    }

    #[test]
    fn alpha_counts_in_trinary_and_makes_scale_unknown() {
        use image::{Rgba, RgbaImage};
        let rgba = RgbaImage::from_fn(4, 1, |x, _| match x {
            0 => Rgba([0, 0, 0, 255]),       // opaque black
            1 => Rgba([255, 255, 255, 255]), // opaque white
            2 => Rgba([255, 255, 255, 0]),   // transparent white
            _ => Rgba([0, 0, 0, 254]),       // nearly opaque black
        });
        let img = png(DynamicImage::ImageRgba8(rgba));
        // Trinary averages alpha in: occ = (4·255 - R - G - B - A) / (4·255):
        // 0.75 (occupied at 0.65, unknown at 0.8), 0 (free), 0.25 (unknown),
        // 0.751 (occupied).
        assert_eq!(cells(&yaml("trinary", "0", 0.65, 0.196), &img), [100, 0, U, 100]);
        assert_eq!(cells(&yaml("trinary", "0", 0.8, 0.196), &img), [U, 0, U, U]);
        // Scale ignores alpha in the average but makes every pixel that is
        // not fully opaque unknown.
        assert_eq!(cells(&yaml("scale", "0", 0.65, 0.196), &img), [100, 0, U, U]);
    }

    #[test]
    fn unknown_grey_stays_unknown_in_rgb_rgba_and_grey_alpha_pngs() {
        use image::{GrayAlphaImage, ImageBuffer, LumaA, Rgb, RgbImage, Rgba, RgbaImage};
        // map_saver's levels: 254 free, 205 unknown (occ 50/255 = 0.19608,
        // just above free_thresh 0.196), 0 occupied; in every layout with
        // equal channels and an opaque alpha, the cells are the same.
        let y = yaml("trinary", "0", 0.65, 0.196);
        let levels = [254u8, 205, 0, 206];
        let want = [0, U, 100, 0];
        assert_eq!(cells(&y, &p5(&[&levels])), want);
        let rgb = RgbImage::from_fn(4, 1, |x, _| Rgb([levels[x as usize]; 3]));
        assert_eq!(cells(&y, &png(DynamicImage::ImageRgb8(rgb))), want);
        let rgba = RgbaImage::from_fn(4, 1, |x, _| {
            let v = levels[x as usize];
            Rgba([v, v, v, 255])
        });
        assert_eq!(cells(&y, &png(DynamicImage::ImageRgba8(rgba))), want, "opaque RGBA");
        let la = GrayAlphaImage::from_fn(4, 1, |x, _| LumaA([levels[x as usize], 255]));
        assert_eq!(cells(&y, &png(DynamicImage::ImageLumaA8(la))), want, "opaque grey+alpha");
        let la16: ImageBuffer<LumaA<u16>, Vec<u16>> =
            ImageBuffer::from_fn(4, 1, |x, _| LumaA([u16::from(levels[x as usize]) * 257, u16::MAX]));
        assert_eq!(cells(&y, &png(DynamicImage::ImageLumaA16(la16))), want, "opaque 16-bit grey+alpha");
        // One pixel not opaque: the alpha channel means something, and is
        // averaged in as map_server does (205 with alpha 255 → occ 0.147,
        // free; the transparent pixel → occ (1020 - 3·255) / 1020 = 0.25).
        let mixed = RgbaImage::from_fn(5, 1, |x, _| match x {
            4 => Rgba([255, 255, 255, 0]),
            _ => {
                let v = levels[x as usize];
                Rgba([v, v, v, 255])
            }
        });
        assert_eq!(cells(&y, &png(DynamicImage::ImageRgba8(mixed))), [0, 0, 100, 0, U]);
        // Scale and raw modes are unchanged by an opaque alpha.
        let rgba = RgbaImage::from_fn(4, 1, |x, _| {
            let v = levels[x as usize];
            Rgba([v, v, v, 255])
        });
        let img = png(DynamicImage::ImageRgba8(rgba));
        assert_eq!(cells(&yaml("scale", "0", 0.65, 0.196), &img), [0, 0, 100, 0]);
        let raw = RgbaImage::from_fn(3, 1, |x, _| {
            let v = [0, 100, 255][x as usize];
            Rgba([v, v, v, 255])
        });
        assert_eq!(cells(&yaml("raw", "0", 0.65, 0.196), &png(DynamicImage::ImageRgba8(raw))), [0, 100, U]);
    }

    #[test]
    fn png_grey_rgb_and_sixteen_bit() {
        use image::{GrayImage, ImageBuffer, Luma, Rgb, RgbImage};
        let grey = GrayImage::from_raw(3, 2, [TOP, BOTTOM].concat()).unwrap();
        let y = yaml("trinary", "0", 0.65, 0.196);
        assert_eq!(cells(&y, &png(DynamicImage::ImageLuma8(grey))), [0, U, U, 100, 0, U]);
        // RGB averages the channels: (0 + 0 + 255) / 3 = 85 → occ 0.667.
        let rgb = RgbImage::from_fn(2, 1, |x, _| if x == 0 { Rgb([0, 0, 255]) } else { Rgb([255, 255, 0]) });
        assert_eq!(cells(&y, &png(DynamicImage::ImageRgb8(rgb))), [100, U]);
        let g16: ImageBuffer<Luma<u16>, Vec<u16>> =
            ImageBuffer::from_raw(3, 1, vec![0, 65535, 52428]).unwrap();
        assert_eq!(
            cells(&yaml("trinary", "0", 0.65, 0.2), &png(DynamicImage::ImageLuma16(g16))),
            [100, 0, U]
        );
    }

    #[test]
    fn sixteen_bit_pgm_is_normalised_by_maxval() {
        // maxval 65535: 52428 has occ 13107/65535 = 0.2 exactly (unknown),
        // 52429 is just below it (free); 32768 is mid-grey.
        let img = p5_16(65535, &[&[0, 65535], &[52428, 52429], &[32768, 13107]]);
        assert_eq!(cells(&yaml("trinary", "0", 0.65, 0.2), &img), [U, 100, U, 0, 100, 0]);
        // maxval 1000: 900 is occ 0.1 (free), 500 mid-grey, 100 occ 0.9.
        let img = p5_16(1000, &[&[900, 500, 100, 1000, 0]]);
        assert_eq!(cells(&yaml("trinary", "0", 0.65, 0.196), &img), [0, U, 100, 0, 100]);
        // Raw mode scales to 0..255: 200/1000 → 51.
        let img = p5_16(1000, &[&[200, 0, 1000]]);
        assert_eq!(cells(&yaml("raw", "0", 0.65, 0.196), &img), [51, 0, U]);
    }

    #[test]
    fn raw_uses_the_level_itself_and_ignores_negate() {
        let img = p5(&[&[0, 50, 100, 255]]);
        assert_eq!(cells(&yaml("raw", "0", 0.65, 0.196), &img), [0, 50, 100, U]);
        assert_eq!(cells(&yaml("raw", "1", 0.65, 0.196), &img), [0, 50, 100, U]);
        // The out-of-range pixel is at column 1 of the image's top row.
        let e = err(&yaml("raw", "0", 0.65, 0.196), &p5(&[&[0, 101], &[0, 0]]));
        assert_eq!(
            e,
            RosMapError::RawValueOutOfRange { file: "test.pgm".into(), column: 1, row: 0, value: 101 }
        );
        assert!(e.to_string().contains("test.pgm") && e.to_string().contains("column 1, row 0"), "{e}");
        let e = err(&yaml("raw", "0", 0.65, 0.196), &p5(&[&[0, 0], &[254, 0]]));
        assert!(matches!(e, RosMapError::RawValueOutOfRange { column: 0, row: 1, value: 254, .. }), "{e}");
    }

    #[test]
    fn missing_keys_are_named() {
        let full = yaml("trinary", "0", 0.65, 0.196);
        for key in ["image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh"] {
            let text: String =
                full.lines().filter(|l| !l.starts_with(key)).map(|l| format!("{l}\n")).collect();
            let e = RosMapMetadata::from_yaml(&text).unwrap_err();
            assert_eq!(e, RosMapError::MissingKey { file: YAML_NAME.into(), key }, "{text}");
            assert!(e.to_string().contains(key));
        }
    }

    fn invalid_key(text: &str) -> &'static str {
        match RosMapMetadata::from_yaml(text) {
            Err(RosMapError::InvalidValue { key, .. }) => key,
            other => panic!("expected an invalid value, got {other:?} for\n{text}"),
        }
    }

    #[test]
    fn bad_values_are_named() {
        let full = yaml("trinary", "0", 0.65, 0.196);
        let with = |from: &str, to: &str| {
            assert!(full.contains(from));
            full.replace(from, to)
        };
        assert_eq!(invalid_key(&with("mode: trinary", "mode: ternary")), "mode");
        assert_eq!(invalid_key(&with("mode: trinary", "mode: 3")), "mode");
        let e = RosMapMetadata::from_yaml(&with("mode: trinary", "mode: ternary")).unwrap_err();
        assert!(e.to_string().contains("`mode`") && e.to_string().contains("ternary"), "{e}");
        assert_eq!(invalid_key(&yaml("trinary", "0", 0.5, 0.6)), "free_thresh");
        assert_eq!(invalid_key(&yaml("trinary", "0", 1.5, 0.196)), "occupied_thresh");
        assert_eq!(invalid_key(&yaml("trinary", "0", 0.65, -0.1)), "free_thresh");
        assert_eq!(invalid_key(&with("free_thresh: 0.196", "free_thresh: .nan")), "free_thresh");
        assert_eq!(invalid_key(&with("free_thresh: 0.196", "free_thresh: low")), "free_thresh");
        assert_eq!(invalid_key(&yaml("scale", "0", 0.5, 0.5)), "free_thresh");
        assert_eq!(invalid_key(&with("resolution: 0.1", "resolution: 0")), "resolution");
        assert_eq!(invalid_key(&with("resolution: 0.1", "resolution: -0.05")), "resolution");
        assert_eq!(invalid_key(&with("resolution: 0.1", "resolution: .inf")), "resolution");
        assert_eq!(invalid_key(&with("[1.5, -2, 0.25]", "[1.5, -2]")), "origin");
        assert_eq!(invalid_key(&with("[1.5, -2, 0.25]", "[1.5, -2, 0, 0]")), "origin");
        assert_eq!(invalid_key(&with("[1.5, -2, 0.25]", "[1.5, x, 0]")), "origin");
        assert_eq!(invalid_key(&with("[1.5, -2, 0.25]", "[1.5, .nan, 0]")), "origin");
        assert_eq!(invalid_key(&with("[1.5, -2, 0.25]", "1.5")), "origin");
        assert_eq!(invalid_key(&with("negate: 0", "negate: maybe")), "negate");
        assert_eq!(invalid_key(&with("image: test.pgm", "image: ''")), "image");
        assert_eq!(invalid_key(&with("image: test.pgm", "image: [a]")), "image");
        // Threshold bounds are inclusive.
        assert!(RosMapMetadata::from_yaml(&yaml("trinary", "0", 1.0, 0.0)).is_ok());
    }

    #[test]
    fn malformed_yaml_is_an_error() {
        for text in ["image: [unclosed\nresolution: 0.1\n", "just a string", "- a\n- list\n", "", "a: b: c\n"]
        {
            let e = RosMapMetadata::from_yaml(text).unwrap_err();
            assert!(matches!(e, RosMapError::Yaml { .. }), "{text:?}: {e:?}");
            assert!(e.to_string().starts_with(YAML_NAME), "{e}");
        }
    }

    #[test]
    fn bad_images_are_errors_naming_the_image() {
        let y = yaml("trinary", "0", 0.65, 0.196);
        // Header promises 3 × 2 = 6 samples, the file holds 4.
        let mut truncated = p5(&[&TOP, &BOTTOM]);
        truncated.truncate(truncated.len() - 2);
        let mut truncated_ascii = p2(255, &[&[0, 1, 2], &[3, 4, 5]]);
        truncated_ascii.truncate(truncated_ascii.len() - 4);
        for image in [truncated, truncated_ascii, b"P5\n3 2\n".to_vec(), b"not an image".to_vec(), Vec::new()]
        {
            let e = err(&y, &image);
            assert!(matches!(&e, RosMapError::Image { file, .. } if file == "test.pgm"), "{e:?}");
        }
        for image in [b"P5\n0 2\n255\n".to_vec(), b"P5\n2 0\n255\n".to_vec()] {
            let e = err(&y, &image);
            assert!(matches!(&e, RosMapError::EmptyImage { .. }), "{e:?}");
            assert!(e.to_string().starts_with("test.pgm"), "{e}");
        }
    }

    #[test]
    fn garbage_never_panics() {
        let y = yaml("trinary", "0", 0.65, 0.196);
        let base = p5(&[&TOP, &BOTTOM]);
        let mut state = 0x9e3779b97f4a7c15u64;
        for _ in 0..2000 {
            let mut img = base.clone();
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            let at = (state >> 33) as usize % img.len();
            img[at] = (state >> 13) as u8;
            img.truncate(at + (state >> 50) as usize % (img.len() - at + 1));
            let _ = parse_ros_map(&y, &img);
            let _ = RosMapMetadata::from_yaml(&y[..at.min(y.len())]);
        }
    }

    /// A fresh directory under the system temp dir, removed on drop.
    struct TempDir(PathBuf);

    impl TempDir {
        fn new(tag: &str) -> Self {
            let nanos = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_nanos());
            let dir = std::env::temp_dir().join(format!("alc-ros-map-{tag}-{}-{nanos}", std::process::id()));
            std::fs::create_dir_all(&dir).unwrap();
            Self(dir)
        }
    }

    impl Drop for TempDir {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    #[test]
    fn write_ros_map_writes_both_files_beside_each_other() {
        let tmp = TempDir::new("write");
        let g = OccupancyGrid {
            resolution: 0.1,
            origin_x: -1.0,
            origin_y: 2.5,
            origin_yaw: 0.0,
            width: 4,
            height: 3,
            cells: vec![U, 0, 100, 0, 0, 0, U, 100, 100, U, 0, 0],
        };
        let yaml = tmp.0.join("out.yaml");
        write_ros_map(&g, &yaml, "out.pgm").unwrap();
        assert!(tmp.0.join("out.pgm").is_file());
        assert_eq!(fields(&read_ros_map(&yaml).unwrap()), fields(&g));
    }

    #[test]
    fn image_path_is_relative_to_the_yaml_directory() {
        let tmp = TempDir::new("paths");
        std::fs::create_dir_all(tmp.0.join("maps/images")).unwrap();
        std::fs::write(tmp.0.join("maps/images/m.pgm"), p5(&[&TOP, &BOTTOM])).unwrap();
        let relative = yaml("trinary", "0", 0.65, 0.196).replace("test.pgm", "images/m.pgm");
        std::fs::write(tmp.0.join("maps/m.yaml"), &relative).unwrap();
        let g = read_ros_map(&tmp.0.join("maps/m.yaml")).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(g.cells, [0, U, U, 100, 0, U]);

        let absolute = tmp.0.join("maps/images/m.pgm");
        let text = yaml("trinary", "0", 0.65, 0.196).replace("test.pgm", absolute.to_str().unwrap());
        std::fs::write(tmp.0.join("abs.yaml"), text).unwrap();
        assert_eq!(read_ros_map(&tmp.0.join("abs.yaml")).unwrap().cells, [0, U, U, 100, 0, U]);

        let missing = yaml("trinary", "0", 0.65, 0.196).replace("test.pgm", "nowhere.pgm");
        std::fs::write(tmp.0.join("maps/missing.yaml"), missing).unwrap();
        let e = read_ros_map(&tmp.0.join("maps/missing.yaml")).unwrap_err();
        let want = tmp.0.join("maps/nowhere.pgm").display().to_string();
        assert!(matches!(&e, RosMapError::Read { file, .. } if *file == want), "{e:?}");
        assert!(e.to_string().starts_with(&want), "{e}");

        let e = read_ros_map(&tmp.0.join("no.yaml")).unwrap_err();
        assert!(matches!(&e, RosMapError::Read { file, .. } if file.ends_with("no.yaml")), "{e:?}");

        // Errors from a file on disk name that file, not `map YAML`.
        std::fs::write(tmp.0.join("bad.yaml"), "image: m.pgm\n").unwrap();
        let e = read_ros_map(&tmp.0.join("bad.yaml")).unwrap_err();
        assert!(
            matches!(&e, RosMapError::MissingKey { file, key: "resolution" } if file.ends_with("bad.yaml")),
            "{e:?}"
        );
    }

    fn real(name: &str) -> PathBuf {
        PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../data/maps")).join(name)
    }

    /// The reference decoding of a binary 8-bit PGM, written independently
    /// of the `image` crate: (width, height, samples in file order).
    fn raw_p5(bytes: &[u8]) -> (usize, usize, &[u8]) {
        assert_eq!(&bytes[..2], b"P5");
        let mut fields = Vec::new();
        let mut i = 2;
        while fields.len() < 3 {
            match bytes[i] {
                b'#' => {
                    while bytes[i] != b'\n' {
                        i += 1;
                    }
                }
                c if c.is_ascii_whitespace() => i += 1,
                _ => {
                    let start = i;
                    while bytes[i].is_ascii_digit() {
                        i += 1;
                    }
                    fields.push(std::str::from_utf8(&bytes[start..i]).unwrap().parse::<usize>().unwrap());
                }
            }
        }
        assert_eq!(fields[2], 255, "reference decoder handles maxval 255 only");
        // Exactly one whitespace byte separates maxval from the raster.
        let raster = &bytes[i + 1..];
        assert_eq!(raster.len(), fields[0] * fields[1]);
        (fields[0], fields[1], raster)
    }

    /// Checks a real trinary map against the reference decoding: every cell
    /// is free, occupied or unknown, and each class has as many cells as
    /// the raw levels put in it by `(255 - v) / 255` against the thresholds.
    fn check_real(stem: &str, free: f64, occ: f64) -> OccupancyGrid {
        let g = read_ros_map(&real(&format!("{stem}.yaml"))).unwrap_or_else(|e| panic!("{e}"));
        let bytes = std::fs::read(real(&format!("{stem}.pgm"))).unwrap();
        let (w, h, raster) = raw_p5(&bytes);
        assert_eq!((g.width, g.height, g.cells.len()), (w, h, w * h));
        let mut expected = [0usize; 3];
        for &v in raster {
            expected[match reference_cell(v, free, occ) {
                0 => 0,
                100 => 1,
                _ => 2,
            }] += 1;
        }
        let count = |c: u8| g.cells.iter().filter(|&&x| x == c).count();
        assert_eq!(count(0) + count(100) + count(U), w * h, "{stem}: cells other than 0, 100, unknown");
        assert_eq!([count(0), count(100), count(U)], expected, "{stem}: free, occupied, unknown");
        // The image's bottom row is grid row 0, its top row the last.
        let cells_of = |row: &[u8]| row.iter().map(|&v| reference_cell(v, free, occ)).collect::<Vec<_>>();
        assert_eq!(g.cells[..w], cells_of(&raster[(h - 1) * w..]), "{stem}: bottom row");
        assert_eq!(g.cells[(h - 1) * w..], cells_of(&raster[..w]), "{stem}: top row");
        g
    }

    /// map_server's trinary rule for an 8-bit grey level, as ROS 1 writes it.
    fn reference_cell(v: u8, free: f64, occ: f64) -> u8 {
        let o = (255.0 - f64::from(v)) / 255.0;
        if o > occ {
            100
        } else if o < free {
            0
        } else {
            U
        }
    }

    #[test]
    fn warehouse_map() {
        let g = check_real("warehouse", 0.1, 0.65);
        let count = |c: u8| g.cells.iter().filter(|&&x| x == c).count();
        // The counts data/README.md states.
        assert_eq!([count(0), count(100), count(U)], [1_422_292, 30_951, 230_801]);
        assert_eq!((g.width, g.height), (1006, 1674));
        assert_eq!((g.resolution, g.origin_x, g.origin_y, g.origin_yaw), (0.03, -15.1, -25.0, 0.0));
        // The image's first raster bytes are nine 205s (unknown) and a 0
        // (occupied): pixel (9, 0) of the top row is grid cell (9, 1673).
        let bytes = std::fs::read(real("warehouse.pgm")).unwrap();
        let (w, h, raster) = raw_p5(&bytes);
        assert_eq!((raster[8], raster[9]), (205, 0));
        assert_eq!(g.cells[(h - 1) * w + 9], 100);
        assert_eq!(g.cells[(h - 1) * w + 8], U);
    }

    #[test]
    fn depot_map() {
        let g = check_real("depot", 0.25, 0.65);
        let count = |c: u8| g.cells.iter().filter(|&&x| x == c).count();
        // With free_thresh 0.25, depot's grey level 205 (occ 0.196) is free,
        // so the map has no unknown cells at all (see data/README.md).
        assert_eq!([count(0), count(100), count(U)], [179_481, 5_947, 0]);
        assert_eq!((g.width, g.height), (604, 307));
        assert_eq!((g.resolution, g.origin_x, g.origin_y, g.origin_yaw), (0.05, 0.0, 0.0, 0.0));
    }
}
