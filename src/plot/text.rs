//! Text of the figures: the embedded DejaVu Sans font, laid out and rasterised with `ab_glyph`.
//!
//! Plotters 0.3.7 draws an `ab_glyph` text glyph by glyph at the pen position without the
//! glyph's left side bearing (uneven spacing: "tim e") and with a baseline that moves by a
//! pixel between tall and short glyphs, so [`FigureBackend`](super::backend::FigureBackend)
//! routes every text of a figure through [`Typeface::draw`] instead, which puts each outline
//! where the font says, at sub-pixel positions and with kerning.
//!
//! **Layout box.** A text of size `s` pixels (the ascender-to-descender height, which is what
//! `ab_glyph`'s `PxScale` and plotters' font size measure) has a box as wide as its advance and
//! `s / 1.24` tall: the height plotters' own `ab_glyph` layout reports, so the rows of plotters'
//! legend (laid out by plotters' font, drawn by ours) line up with their markers. The capitals
//! are vertically centred in the box, so a text anchored at its vertical centre has its
//! capitals centred on the anchor: tick labels on their tick, legend labels on their marker.

use std::sync::OnceLock;

use ab_glyph::{Font, FontRef, Glyph, PxScale, ScaleFont, point};
use plotters::style::text_anchor::{HPos, VPos};

/// The embedded font (licence: `assets/LICENSE-DejaVu.txt`).
pub(crate) const FONT_BYTES: &[u8] = include_bytes!("../../assets/DejaVuSans.ttf");

/// Height of a text's layout box over its size, as plotters' `ab_glyph` layout measures it
/// (`pixel_per_em = size / 1.24` in plotters 0.3.7 `style/font/ab_glyph.rs`).
const BOX_HEIGHT_PER_SIZE: f32 = 1.0 / 1.24;

/// Coverage below this (a 255th of full) is not drawn.
const MIN_COVERAGE: f32 = 1.0 / 255.0;

/// The embedded font with the one metric `ab_glyph` does not give directly: its cap height.
#[derive(Debug)]
pub(crate) struct Typeface {
    font: FontRef<'static>,
    /// Height of the capitals (of `H`) over the text size; 1493 / 2384 for DejaVu Sans.
    cap_per_size: f32,
}

/// The embedded font, parsed once; `None` if it does not parse (a broken build).
pub(crate) fn typeface() -> Option<&'static Typeface> {
    static TYPEFACE: OnceLock<Option<Typeface>> = OnceLock::new();
    TYPEFACE.get_or_init(|| Typeface::parse(FONT_BYTES)).as_ref()
}

impl Typeface {
    /// Parses a TrueType font and measures its cap height.
    fn parse(bytes: &'static [u8]) -> Option<Self> {
        let font = FontRef::try_from_slice(bytes).ok()?;
        // The top of `H` in font units (ab_glyph's outline bounds hold y_max in `min.y`) over
        // the ascender-to-descender height that a text size measures.
        let cap_units = font.outline(font.glyph_id('H'))?.bounds.min.y;
        let cap_per_size = cap_units / font.height_unscaled();
        (cap_per_size > 0.0 && cap_per_size < 1.0).then_some(Typeface { font, cap_per_size })
    }

    /// The layout box `(width, height)` in pixels of a text at a size (see the module doc).
    pub(crate) fn box_size(&self, text: &str, size: f64) -> (u32, u32) {
        let (_, width) = self.layout(text, size as f32);
        (width.ceil() as u32, (size as f32 * BOX_HEIGHT_PER_SIZE).round() as u32)
    }

    /// The glyphs of a text at a size, positioned on a baseline at y = 0 from x = 0 (advances
    /// and kerning from the font), and the text's advance width.
    fn layout(&self, text: &str, size: f32) -> (Vec<Glyph>, f32) {
        let scaled = self.font.as_scaled(PxScale::from(size));
        let mut pen = 0.0;
        let mut previous = None;
        let mut glyphs = Vec::with_capacity(text.len());
        for c in text.chars() {
            let id = scaled.glyph_id(c);
            if let Some(previous) = previous {
                pen += scaled.kern(previous, id);
            }
            glyphs.push(id.with_scale_and_position(size, point(pen, 0.0)));
            pen += scaled.h_advance(id);
            previous = Some(id);
        }
        (glyphs, pen)
    }

    /// Rasterises a text at a size, anchored by `(h, v)` on its layout box at the origin, and
    /// hands every covered pixel to `plot` as `(x, y, coverage in 0..=1)` in the text's own
    /// frame (x along the text, y down); the caller rotates and translates.
    pub(crate) fn draw(&self, text: &str, size: f64, (h, v): (HPos, VPos), mut plot: impl FnMut(i32, i32, f32)) {
        let size = size as f32;
        let (glyphs, width) = self.layout(text, size);
        let box_height = size * BOX_HEIGHT_PER_SIZE;
        let cap = size * self.cap_per_size;
        // The start of the text, rounded so repeated labels render alike.
        let start = match h {
            HPos::Left => 0.0,
            HPos::Center => (-width / 2.0).round(),
            HPos::Right => (-width).round(),
        };
        // The baseline: capitals centred in the box.
        let box_top = match v {
            VPos::Top => 0.0,
            VPos::Center => -box_height / 2.0,
            VPos::Bottom => -box_height,
        };
        let baseline = (box_top + box_height / 2.0 + cap / 2.0).round();
        for glyph in glyphs {
            let at = point(glyph.position.x + start, baseline);
            let Some(outline) = self.font.outline_glyph(Glyph { position: at, ..glyph }) else {
                continue; // no outline: a space
            };
            let corner = outline.px_bounds().min;
            let (x0, y0) = (corner.x as i32, corner.y as i32);
            outline.draw(|x, y, coverage| {
                if coverage >= MIN_COVERAGE {
                    plot(x0 + x as i32, y0 + y as i32, coverage.min(1.0));
                }
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The rows and columns a text covers, as (left, top, right, bottom) inclusive.
    fn ink(text: &str, size: f64, anchor: (HPos, VPos)) -> (i32, i32, i32, i32) {
        let mut bounds = (i32::MAX, i32::MAX, i32::MIN, i32::MIN);
        typeface().expect("font").draw(text, size, anchor, |x, y, c| {
            if c > 0.5 {
                bounds = (bounds.0.min(x), bounds.1.min(y), bounds.2.max(x), bounds.3.max(y));
            }
        });
        bounds
    }

    #[test]
    fn cap_height_is_the_fonts() {
        // DejaVu Sans: capitals 1493 units tall, ascender 1901, descender -483.
        let face = typeface().expect("the embedded font parses");
        assert!(
            (f64::from(face.cap_per_size) * 2384.0 - 1493.0).abs() < 1.5,
            "{}",
            f64::from(face.cap_per_size) * 2384.0
        );
    }

    #[test]
    fn box_width_follows_advances_and_kerning() {
        let face = typeface().expect("font");
        // DejaVu Sans advance widths (font units, of 2384 per size): 'H' 1540, space 651.
        let (w, h) = face.box_size("HH H", 2384.0);
        assert!((f64::from(w) - (3.0 * 1540.0 + 651.0)).abs() <= 1.0, "{w}");
        assert_eq!(h, (2384.0f32 / 1.24).round() as u32);
        // Kerning is applied: "AV" is narrower than "A" and "V" apart.
        let pair = face.box_size("AV", 100.0).0;
        let apart = face.box_size("A", 100.0).0 + face.box_size("V", 100.0).0;
        assert!(pair + 2 < apart, "{pair} vs {apart}");
    }

    #[test]
    fn boxes_agree_with_plotters_own_layout() {
        // Plotters' legend lays its rows out with plotters' font and we draw them: the two
        // measures must agree (plotters truncates where we round up and round).
        use plotters::style::{FontStyle, IntoFont, register_font};
        assert!(register_font("plot-text-test", FontStyle::Normal, FONT_BYTES).is_ok());
        let face = typeface().expect("font");
        for text in [
            "time (s)",
            "1e-6",
            "-0.25",
            "Cramér–Rao bound",
            "AVATAR Tea",
            "±3σ m²/s³",
        ] {
            for size in [9.0, 15.0, 40.0] {
                let theirs = ("plot-text-test", size)
                    .into_font()
                    .box_size(text)
                    .expect("plotters measures");
                let ours = face.box_size(text, size);
                assert!(
                    ours.0.abs_diff(theirs.0) <= 1,
                    "{text:?} at {size}: {ours:?} vs {theirs:?}"
                );
                assert!(
                    ours.1.abs_diff(theirs.1) <= 1,
                    "{text:?} at {size}: {ours:?} vs {theirs:?}"
                );
            }
        }
    }

    #[test]
    fn anchors_place_the_ink() {
        let size = 40.0;
        let cap = f64::from(typeface().expect("font").cap_per_size) * size;
        // Centre: capitals centred on the anchor, both ways.
        let (l, t, r, b) = ink("HEH", size, (HPos::Center, VPos::Center));
        assert!((l + r).abs() <= 2, "{l} {r}");
        assert!((t + b).abs() <= 2, "{t} {b}");
        assert!((f64::from(b - t + 1) - cap).abs() <= 1.5, "{t} {b} cap {cap}");
        // Left/top: ink starts right of the anchor by the side bearing, below it.
        let (l, t, _, _) = ink("H", size, (HPos::Left, VPos::Top));
        assert!((1..=6).contains(&l) && t > 0, "{l} {t}");
        // Right/bottom: ink ends left of and above the anchor (descender-free text).
        let (_, _, r, b) = ink("H", size, (HPos::Right, VPos::Bottom));
        assert!(r < 0 && b < 0, "{r} {b}");
        // The left side bearing is kept (plotters' own drawing puts the ink at the pen).
        let (li, ..) = ink("i", size, (HPos::Left, VPos::Top));
        let (lh, ..) = ink("l", size, (HPos::Left, VPos::Top));
        assert!(li >= 2 && lh >= 2, "{li} {lh}");
        // Nothing but coverage in 0..=1; a space draws nothing.
        let mut count = 0;
        typeface()
            .expect("font")
            .draw("  ", size, (HPos::Left, VPos::Top), |_, _, _| count += 1);
        assert_eq!(count, 0);
    }
}
