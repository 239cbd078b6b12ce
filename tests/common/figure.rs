//! Pixel checks on the figures the binary writes: decoded with the `png` dev-dependency (the
//! version plotters' encoder uses), so a figure counts as drawn only by what is in it, never by
//! its file size (a blank 1000×640 PNG compresses to about 3 kB, more than the 1 000 bytes the
//! size checks asked for). Included with `#[path = "common/figure.rs"] mod figure;` by the test
//! binaries that use it, beside (not inside) `common/mod.rs`.
#![allow(dead_code)]

use std::path::Path;

/// A decoded 8-bit RGB image.
pub struct Image {
    pub width: usize,
    pub height: usize,
    rgb: Vec<u8>,
}

/// A pixel counts as coloured, i.e. part of a data series, when its channels differ by at least
/// this much. The frame, grid, ticks and text are grey (channels equal); every palette colour
/// but the dark grey of index 7 differs by ≥ 65 (`vrwcal::plot::PALETTE`), and the thin
/// semi-transparent run lines of `s_v_error.png`, blended with white, by 40–60 in places (at 60
/// their panels' coloured columns fell from 85 % to 68 %; at 40 and at 20 they are 85 %).
pub const COLOURED: u8 = 40;

impl Image {
    /// Decodes an 8-bit RGB PNG; fails with the path on anything else.
    pub fn read(path: &Path) -> Image {
        let file = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let mut reader = png::Decoder::new(file)
            .read_info()
            .unwrap_or_else(|e| panic!("{}: not a PNG: {e}", path.display()));
        let mut rgb = vec![0; reader.output_buffer_size()];
        let info = reader
            .next_frame(&mut rgb)
            .unwrap_or_else(|e| panic!("{}: no PNG frame: {e}", path.display()));
        assert_eq!(
            (info.color_type, info.bit_depth),
            (png::ColorType::Rgb, png::BitDepth::Eight),
            "{}: the figures are 8-bit RGB",
            path.display()
        );
        rgb.truncate(info.buffer_size());
        Image {
            width: info.width as usize,
            height: info.height as usize,
            rgb,
        }
    }

    pub fn pixel(&self, x: usize, y: usize) -> (u8, u8, u8) {
        let i = 3 * (y * self.width + x);
        (self.rgb[i], self.rgb[i + 1], self.rgb[i + 2])
    }

    /// The most frequent colour.
    pub fn background(&self) -> (u8, u8, u8) {
        let mut counts = std::collections::HashMap::new();
        for p in self.rgb.chunks_exact(3) {
            *counts.entry((p[0], p[1], p[2])).or_insert(0usize) += 1;
        }
        counts
            .into_iter()
            .max_by_key(|&(_, n)| n)
            .map(|(c, _)| c)
            .expect("pixels")
    }

    /// The fraction of pixels that are not the background colour.
    pub fn drawn_fraction(&self) -> f64 {
        let bg = self.background();
        let drawn = (0..self.height)
            .flat_map(|y| (0..self.width).map(move |x| (x, y)))
            .filter(|&(x, y)| self.pixel(x, y) != bg)
            .count();
        drawn as f64 / (self.width * self.height) as f64
    }

    /// Whether a pixel is coloured (see [`COLOURED`]).
    pub fn is_coloured(&self, x: usize, y: usize) -> bool {
        let (r, g, b) = self.pixel(x, y);
        r.max(g).max(b) - r.min(g).min(b) >= COLOURED
    }

    /// The fraction of the image's columns with a coloured pixel in rows `rows`: a curve across
    /// a panel's plot area covers most of them, text and a frame none.
    pub fn coloured_column_fraction(&self, rows: std::ops::Range<usize>) -> f64 {
        let columns = (0..self.width)
            .filter(|&x| rows.clone().any(|y| self.is_coloured(x, y)))
            .count();
        columns as f64 / self.width as f64
    }
}

/// Fails unless the figure at `path` has `panels` panels stacked vertically (equal heights, as
/// `vrwcal::plot::draw_png` draws them) that each hold a data curve across at least half the
/// image's width, and at least `min_drawn` of its pixels differ from the background. The
/// thresholds sit well below what the figures have (curves across 85 % of the width, 7–19 % of
/// the pixels drawn, measured on `simulate` and `accuracy` outputs) and far above what a blank
/// image (0, 0) or a frame with axes, grid and titles but no data (no coloured column) has.
pub fn assert_drawn(path: &Path, panels: usize, min_drawn: f64) {
    let image = Image::read(path);
    let name = path.file_name().unwrap_or_default().to_string_lossy();
    let drawn = image.drawn_fraction();
    assert!(
        drawn >= min_drawn,
        "{name}: {:.2} % of the pixels drawn (at least {:.2} % expected): the figure is blank",
        100.0 * drawn,
        100.0 * min_drawn
    );
    let band = image.height / panels;
    for p in 0..panels {
        let columns = image.coloured_column_fraction(p * band..(p + 1) * band);
        assert!(
            columns >= 0.5,
            "{name}: panel {p} has coloured pixels in {:.0} % of the columns (at least 50 % \
             expected): no curve is drawn",
            100.0 * columns
        );
    }
}
