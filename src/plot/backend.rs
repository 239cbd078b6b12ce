//! The drawing backend of the figures: plotters' bitmap backend with two of its primitives
//! replaced, so every plotters element (mesh, captions, legend, line and dashed series) draws
//! well without being re-implemented here.
//!
//! - **Text** goes through [`Typeface`] (`ab_glyph` outlines placed with their side bearings;
//!   see the [`text`](super::text) module for why plotters' own `ab_glyph` drawing is not used).
//! - **Paths wider than one pixel** are stroked as copies of a 1 px path shifted over a round
//!   brush. Plotters turns a wide path into one polygon whose corners are mitred; on noisy data
//!   (a turn at almost every point) the mitres spike far off the line.
//!
//! Everything else is the bitmap backend's own.

use plotters::prelude::{BitMapBackend, DrawingBackend};
use plotters_backend::{BackendColor, BackendCoord, BackendStyle, BackendTextStyle, DrawingErrorKind};

use super::text::Typeface;

/// Plotters' bitmap backend with text drawn by [`Typeface`] and wide paths by a round brush.
pub(crate) struct FigureBackend<'a> {
    inner: BitMapBackend<'a>,
    face: &'static Typeface,
}

impl<'a> FigureBackend<'a> {
    /// Wraps a bitmap backend; texts use `face`.
    pub(crate) fn new(inner: BitMapBackend<'a>, face: &'static Typeface) -> Self {
        FigureBackend { inner, face }
    }
}

/// A style of one pixel width in a colour: what each stroke of the brush is drawn with.
struct Hairline(BackendColor);

impl BackendStyle for Hairline {
    fn color(&self) -> BackendColor {
        self.0
    }
}

/// The pixel offsets of a round brush `width` pixels across (a plus sign for 2 px).
pub(crate) fn brush(width: u32) -> Vec<(i32, i32)> {
    match width {
        0 | 1 => vec![(0, 0)],
        2 => vec![(0, 0), (1, 0), (0, 1)],
        w => {
            let w = w.min(64) as i32;
            let c = f64::from(w - 1) / 2.0;
            let r2 = (f64::from(w) / 2.0).powi(2);
            (0..w)
                .flat_map(|i| (0..w).map(move |j| (i, j)))
                .filter(|&(i, j)| (f64::from(i) - c).powi(2) + (f64::from(j) - c).powi(2) <= r2)
                .map(|(i, j)| (i - w / 2, j - w / 2))
                .collect()
        }
    }
}

impl<'a> DrawingBackend for FigureBackend<'a> {
    type ErrorType = <BitMapBackend<'a> as DrawingBackend>::ErrorType;

    fn get_size(&self) -> (u32, u32) {
        self.inner.get_size()
    }

    fn ensure_prepared(&mut self) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.ensure_prepared()
    }

    fn present(&mut self) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.present()
    }

    fn draw_pixel(
        &mut self,
        point: BackendCoord,
        color: BackendColor,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.draw_pixel(point, color)
    }

    fn draw_line<S: BackendStyle>(
        &mut self,
        from: BackendCoord,
        to: BackendCoord,
        style: &S,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.draw_line(from, to, style)
    }

    fn draw_rect<S: BackendStyle>(
        &mut self,
        upper_left: BackendCoord,
        bottom_right: BackendCoord,
        style: &S,
        fill: bool,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.draw_rect(upper_left, bottom_right, style, fill)
    }

    /// Strokes a path: 1 px paths as the bitmap backend does, wider ones with a round brush.
    fn draw_path<S: BackendStyle, I: IntoIterator<Item = BackendCoord>>(
        &mut self,
        path: I,
        style: &S,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        let mut pixels: Vec<BackendCoord> = path.into_iter().collect();
        pixels.dedup();
        if style.stroke_width() <= 1 {
            return self.inner.draw_path(pixels, style);
        }
        let hairline = Hairline(style.color());
        for (dx, dy) in brush(style.stroke_width()) {
            let shifted = pixels.iter().map(|&(x, y)| (x + dx, y + dy));
            self.inner.draw_path(shifted, &hairline)?;
        }
        Ok(())
    }

    fn draw_circle<S: BackendStyle>(
        &mut self,
        center: BackendCoord,
        radius: u32,
        style: &S,
        fill: bool,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.draw_circle(center, radius, style, fill)
    }

    fn fill_polygon<S: BackendStyle, I: IntoIterator<Item = BackendCoord>>(
        &mut self,
        vert: I,
        style: &S,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.fill_polygon(vert, style)
    }

    /// Draws a text with [`Typeface::draw`], anchored and rotated as its style says.
    fn draw_text<T: BackendTextStyle>(
        &mut self,
        text: &str,
        style: &T,
        pos: BackendCoord,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        let color = style.color();
        if color.alpha == 0.0 || text.is_empty() {
            return Ok(());
        }
        let anchor = style.anchor();
        let transform = style.transform();
        let inner = &mut self.inner;
        let mut result = Ok(());
        self.face
            .draw(text, style.size(), (anchor.h_pos, anchor.v_pos), |x, y, coverage| {
                let (x, y) = transform.transform(x, y);
                let pixel = BackendColor {
                    alpha: color.alpha * f64::from(coverage),
                    rgb: color.rgb,
                };
                if result.is_ok() {
                    result = inner.draw_pixel((pos.0 + x, pos.1 + y), pixel);
                }
            });
        result
    }

    /// The layout box of a text, as [`Typeface::box_size`] measures it.
    fn estimate_text_size<T: BackendTextStyle>(
        &self,
        text: &str,
        style: &T,
    ) -> Result<(u32, u32), DrawingErrorKind<Self::ErrorType>> {
        Ok(self.face.box_size(text, style.size()))
    }

    fn blit_bitmap(
        &mut self,
        pos: BackendCoord,
        size: (u32, u32),
        src: &[u8],
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.blit_bitmap(pos, size, src)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn brushes_are_round_and_centred() {
        assert_eq!(brush(1), vec![(0, 0)]);
        assert_eq!(brush(2).len(), 3);
        let b4 = brush(4);
        assert_eq!(b4.len(), 12, "{b4:?}");
        assert!(b4.iter().all(|&(x, y)| (-2..=1).contains(&x) && (-2..=1).contains(&y)));
        let b5 = brush(5);
        assert!(
            b5.contains(&(0, 0)) && b5.contains(&(2, 0)) && !b5.contains(&(2, 2)),
            "{b5:?}"
        );
    }
}
