//! The `alc` command line's library: decisions as readable tables
//! ([`table`]) and drawn as SVG in the style of the paper's Fig. 2
//! ([`render`]), with the SVG helpers the simulator's figures share
//! ([`svg`]: the map-to-pixel frame, escaping, grid cells merged into
//! rectangles), placed without overlapping labels ([`labels`]) and
//! rasterised to PNG ([`png`]); both write numbers with one formatter
//! ([`fmt_number`]). The binary (`src/main.rs`) builds requests from
//! files with `alc-formats`, asks a server through `alc-client`, or plans
//! in process with the server's service (`--local`).
//!
//! The renderer works on wire types alone: it must not depend on the
//! planning core, so that what it draws is what the server sent.

pub mod fmt_number;
pub mod labels;
pub mod png;
pub mod render;
pub mod svg;
pub mod table;
pub mod optimize;
