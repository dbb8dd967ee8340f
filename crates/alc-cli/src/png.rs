//! SVG documents rasterised to PNG with `resvg` (pure Rust: `usvg` parses
//! the document and lays out its text, `tiny-skia` paints it), for the
//! pictures people paste into reports and chats.
//!
//! Text needs fonts: [`Rasterizer::with_system_fonts`] loads the fonts
//! installed on the machine. The renderer asks for `DejaVu Sans`, then
//! `Arial`, then `sans-serif`; when the machine has none of those, the
//! generic `sans-serif` is mapped to the first font family found, and when
//! it has no font at all the PNG is still written, with the map, the graph
//! and every mark but without text ([`Rasterizer::font_count`] is then 0,
//! for the caller to warn).

use resvg::{tiny_skia, usvg};

/// The longest side a PNG may have, pixels: 16384² RGBA pixels would be
/// 1 GiB of memory.
pub const MAX_PNG_SIDE: u32 = 8192;

/// Why an SVG document could not be turned into a PNG.
#[derive(Debug, thiserror::Error)]
pub enum PngError {
    /// `usvg` rejected the document.
    #[error("the SVG cannot be read: {0}")]
    Svg(#[from] usvg::Error),
    /// The document's size is zero or beyond [`MAX_PNG_SIDE`].
    #[error("the picture is {width} × {height} pixels; a PNG has 1 to {max} pixels a side (use a smaller --size)", max = MAX_PNG_SIDE)]
    Size {
        /// Width, pixels.
        width: u32,
        /// Height, pixels.
        height: u32,
    },
    /// The PNG encoder failed.
    #[error("encoding the PNG failed: {0}")]
    Encode(String),
}

/// Turns SVG documents into PNG files, with one font database for all.
pub struct Rasterizer {
    options: usvg::Options<'static>,
}

impl std::fmt::Debug for Rasterizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Rasterizer").finish_non_exhaustive()
    }
}

impl Rasterizer {
    /// A rasterizer with the machine's fonts (none found is not an error:
    /// see the [module documentation](self)).
    #[must_use]
    pub fn with_system_fonts() -> Self {
        let mut options = usvg::Options::default();
        let db = options.fontdb_mut();
        db.load_system_fonts();
        let has = |family: &str| db.faces().any(|f| f.families.iter().any(|(name, _)| name == family));
        let fallback = ["DejaVu Sans", "Arial", "Liberation Sans", "Noto Sans", "Helvetica"]
            .into_iter()
            .find(|f| has(f))
            .map(str::to_owned)
            .or_else(|| db.faces().find_map(|f| f.families.first().map(|(name, _)| name.clone())));
        if let Some(family) = fallback {
            db.set_sans_serif_family(family.clone());
            options.font_family = family;
        }
        Self { options }
    }

    /// How many font faces were found.
    #[must_use]
    pub fn font_count(&self) -> usize {
        self.options.fontdb.len()
    }

    /// `svg` drawn at its own size (one pixel per SVG pixel), as a PNG file.
    ///
    /// # Errors
    /// When `svg` is not a document `usvg` can read, or its size is not 1
    /// to [`MAX_PNG_SIDE`] pixels a side.
    pub fn png(&self, svg: &str) -> Result<Vec<u8>, PngError> {
        let tree = usvg::Tree::from_str(svg, &self.options)?;
        let size = tree.size().to_int_size();
        let (width, height) = (size.width(), size.height());
        if width > MAX_PNG_SIDE || height > MAX_PNG_SIDE {
            return Err(PngError::Size { width, height });
        }
        let mut pixmap = tiny_skia::Pixmap::new(width, height).ok_or(PngError::Size { width, height })?;
        // The document paints its own white background; transparent
        // pixels would only show where it does not.
        pixmap.fill(tiny_skia::Color::WHITE);
        resvg::render(&tree, tiny_skia::Transform::default(), &mut pixmap.as_mut());
        pixmap.encode_png().map_err(|e| PngError::Encode(e.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_small_document_becomes_a_png() {
        let svg = r##"<svg xmlns="http://www.w3.org/2000/svg" width="20" height="10"><rect x="10" width="10" height="10" fill="#f00"/></svg>"##;
        let png = Rasterizer::with_system_fonts().png(svg).unwrap();
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    }

    #[test]
    fn bad_documents_are_errors() {
        let r = Rasterizer::with_system_fonts();
        assert!(matches!(r.png("<svg"), Err(PngError::Svg(_))));
        let huge = r#"<svg xmlns="http://www.w3.org/2000/svg" width="9000" height="10"/>"#;
        let e = r.png(huge).unwrap_err();
        assert!(matches!(e, PngError::Size { width: 9000, height: 10 }), "{e}");
    }
}
