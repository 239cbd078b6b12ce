//! PNG figures from plain data: the plots of the published figures (x position error with its
//! ±3σ bounds, the S_v estimation error of many Monte Carlo runs, the accuracy of each method on
//! log–log axes).
//!
//! The caller describes a figure as [`Panel`]s of [`Series`] (plain numbers, no other module's
//! types) and [`draw_png`] stacks the panels vertically into one PNG file. Axis ranges, tick
//! marks and tick labels are computed from the data; non-finite points are skipped, and so are
//! non-positive values on a logarithmic axis. Long series are decimated (min and max per
//! bucket, so spikes survive) to keep drawing fast.
//!
//! # What a panel can show
//! - lines: [`Series`], solid, dashed (±3σ bounds) or thin and translucent (many Monte Carlo
//!   runs), see [`LineStyle`];
//! - log–log or semi-log axes: [`Panel::log_x`], [`Panel::log_y`] (an Allan-deviation plot is
//!   `log_x: true, log_y: true` with τ on x);
//! - a shaded band such as mean ± σ: a [`Band`] in [`Panel::bands`], drawn under the lines;
//! - vertical markers such as the times a parameter was written: [`VerticalMarker`]s in
//!   [`Panel::markers`], drawn across the whole plot height.
//!
//! ```no_run
//! use vrwcal::plot::{Band, LineStyle, Panel, Series, VerticalMarker, draw_png};
//! let t: Vec<f64> = (0..100).map(f64::from).collect();
//! let panel = Panel {
//!     title: "Ŝ_v ± σ".into(),
//!     x_label: "time (s)".into(),
//!     y_label: "Ŝ_v (m²/s³)".into(),
//!     series: vec![Series {
//!         label: "Ŝ_v".into(),
//!         points: t.iter().map(|&t| (t, 1e-3)).collect(),
//!         style: LineStyle::Solid(0),
//!     }],
//!     bands: vec![Band {
//!         label: "±σ".into(),
//!         points: t.iter().map(|&t| (t, 0.8e-3, 1.2e-3)).collect(),
//!         color: 0,
//!     }],
//!     markers: vec![VerticalMarker { label: "parameter written".into(), x: 60.0, style: LineStyle::Dashed(3) }],
//!     legend: true,
//!     ..Panel::default()
//! };
//! draw_png(std::path::Path::new("estimate.png"), &[panel], 1000, 400)?;
//! # Ok::<(), vrwcal::plot::PlotError>(())
//! ```
//!
//! # Layout
//! - [`allan`]: the Allan-deviation figure of an at-rest calibration (`allan.png`).
//!
//! Plotters draws everything (grid, axes, tick marks and labels, captions, legend, series):
//! - `axes`: data ranges, tick choice and tick label format (better than plotters' own for
//!   short log ranges and mixed magnitudes; see there);
//! - `data`: the checks and decimation that turn a [`Panel`] into what is drawn;
//! - `draw`: one panel with plotters' chart, mesh, series and legend;
//! - `backend`: plotters' bitmap backend with its text drawing and wide strokes replaced;
//! - `text`: the embedded DejaVu Sans font (`assets/DejaVuSans.ttf`, licence in
//!   `assets/LICENSE-DejaVu.txt`), laid out and rasterised with `ab_glyph`, so no system font
//!   library is needed.

pub mod allan;
mod axes;
mod backend;
mod data;
mod draw;
mod text;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::sync::atomic::{AtomicUsize, Ordering};

use plotters::prelude::{BitMapBackend, IntoDrawingArea, RGBColor, WHITE};
use plotters::style::FontStyle;

use backend::FigureBackend;
use data::Sizes;

/// The line colours, as `(red, green, blue)`, that a [`LineStyle`] palette index selects
/// (modulo 8): blue, orange, green, red, purple, brown, pink, dark grey.
pub const PALETTE: [(u8, u8, u8); 8] = [
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (64, 64, 64),
];

/// Largest image drawn, in pixels (the RGB buffer of 2^27 pixels takes 384 MiB).
const MAX_PIXELS: u64 = 1 << 27;
/// The family name the embedded font is registered under with plotters.
const FONT_FAMILY: &str = "sans-serif";

/// One line of a [`Panel`]: its points in data coordinates, its legend label and its style.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    /// Legend label; an empty label gives no legend entry, and of several series with the same
    /// label and style only the first gets one (so 20 Monte Carlo runs can share one entry).
    pub label: String,
    /// The points `(x, y)`, in drawing order (usually sorted by x). Non-finite points, and
    /// non-positive values on a log axis, are skipped.
    pub points: Vec<(f64, f64)>,
    /// How the line is drawn.
    pub style: LineStyle,
}

/// How a [`Series`] (or a [`VerticalMarker`]) is drawn; the number is an index into
/// [`PALETTE`] (taken modulo its length).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum LineStyle {
    /// A solid line, 2 px at the reference size.
    Solid(usize),
    /// A dashed line, 2 px at the reference size: bounds such as ±3σ.
    Dashed(usize),
    /// A thin (1 px), semi-transparent line: for many overlaid Monte Carlo runs.
    Thin(usize),
}

impl LineStyle {
    /// The palette index of this style.
    fn index(self) -> usize {
        match self {
            LineStyle::Solid(i) | LineStyle::Dashed(i) | LineStyle::Thin(i) => i,
        }
    }

    /// The colour this style selects from the palette.
    fn color(self) -> RGBColor {
        palette(self.index())
    }
}

/// The palette colour of an index (modulo the palette's length).
fn palette(index: usize) -> RGBColor {
    let (r, g, b) = PALETTE[index % PALETTE.len()];
    RGBColor(r, g, b)
}

/// A shaded area between a lower and an upper curve, such as mean ± σ, drawn under the lines
/// of its panel in a light tint of its colour.
#[derive(Debug, Clone, PartialEq)]
pub struct Band {
    /// Legend label (empty: no entry; one entry per label and colour).
    pub label: String,
    /// The points `(x, lower, upper)`, sorted by x. Points with a non-finite value are
    /// skipped, and so are points with x ≤ 0 on a log x axis; on a log y axis a lower edge ≤ 0
    /// is drawn at the bottom of the axis (mean − σ often is below zero).
    pub points: Vec<(f64, f64, f64)>,
    /// Index into [`PALETTE`] (modulo its length): usually that of the line it surrounds.
    pub color: usize,
}

/// A vertical line across the whole height of a panel at one x, such as the time a
/// parameter was written to the vehicle.
#[derive(Debug, Clone, PartialEq)]
pub struct VerticalMarker {
    /// Legend label (empty: no entry; several markers with the same label and style share one).
    pub label: String,
    /// Where the line is, in data coordinates; the x axis range includes it. A non-finite x
    /// (or x ≤ 0 on a log x axis) is skipped.
    pub x: f64,
    /// How the line is drawn.
    pub style: LineStyle,
}

/// One chart of a figure: a title, axis labels and scales, its series (and bands and markers)
/// and whether to show a legend.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Panel {
    /// Title drawn above the chart.
    pub title: String,
    /// Label of the horizontal axis.
    pub x_label: String,
    /// Label of the vertical axis.
    pub y_label: String,
    /// Logarithmic horizontal axis (points with x ≤ 0 are skipped).
    pub log_x: bool,
    /// Logarithmic vertical axis (points with y ≤ 0 are skipped).
    pub log_y: bool,
    /// The lines, drawn in this order (later ones on top).
    pub series: Vec<Series>,
    /// Draw a legend in the top-right corner of the chart.
    pub legend: bool,
    /// Shaded bands, drawn under the markers and lines.
    pub bands: Vec<Band>,
    /// Vertical lines across the chart, drawn under the series.
    pub markers: Vec<VerticalMarker>,
}

/// Why [`draw_png`] drew nothing.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// The PNG file could not be written.
    #[error("cannot write PNG {}: {source}", path.display())]
    Io {
        /// The PNG file asked for.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// Drawing failed, or the request cannot be drawn (no panel, zero or huge size).
    #[error("cannot draw PNG {}: {message}", path.display())]
    Draw {
        /// The PNG file asked for.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// A panel has no point with finite coordinates at all.
    #[error("panel \"{title}\" has no finite data point")]
    EmptyPanel {
        /// The panel's title.
        title: String,
    },
    /// A panel has finite points, but none that is positive on its logarithmic axis (or axes).
    #[error("panel \"{title}\" has no positive data point on its logarithmic axis")]
    NonPositiveOnLogAxis {
        /// The panel's title.
        title: String,
    },
}

/// Draws panels stacked vertically (one column) into a PNG at `path`, width × (height per panel).
///
/// The image is `width_px` wide and `panels.len() * panel_height_px` tall; text and line widths
/// scale with the panel size (reference: 1200 × 400 per panel). Every panel is checked before
/// anything is drawn, so an [`PlotError::EmptyPanel`] or [`PlotError::NonPositiveOnLogAxis`]
/// leaves no file behind; the PNG is written to a temporary file beside `path` and renamed
/// onto it, so `path` is never left half-written. Any file name works (the extension need not
/// be `.png`); the folder must exist.
pub fn draw_png(path: &Path, panels: &[Panel], width_px: u32, panel_height_px: u32) -> Result<(), PlotError> {
    let draw_error = |message: String| PlotError::Draw {
        path: path.to_path_buf(),
        message,
    };
    if panels.is_empty() {
        return Err(draw_error("no panel to draw".into()));
    }
    if width_px == 0 || panel_height_px == 0 {
        return Err(draw_error(format!(
            "image size {width_px} x {panel_height_px} per panel is empty"
        )));
    }
    let total_height = u64::from(panel_height_px) * panels.len() as u64;
    if total_height > u64::from(u32::MAX) || total_height * u64::from(width_px) > MAX_PIXELS {
        return Err(draw_error(format!(
            "image size {width_px} x {total_height} exceeds {MAX_PIXELS} pixels"
        )));
    }
    let total_height = total_height as u32;
    let face = embedded_font().ok_or_else(|| draw_error("the embedded font is invalid".into()))?;
    let sizes = Sizes::new(width_px, panel_height_px);
    let prepared = panels
        .iter()
        .map(|panel| data::prepare(panel, &sizes, face))
        .collect::<Result<Vec<_>, _>>()?;

    let io_error = |source: std::io::Error| PlotError::Io {
        path: path.to_path_buf(),
        source,
    };
    let tmp = temporary_path(path).map_err(io_error)?;
    // Creating the file first reports a missing folder or a permission problem as an I/O
    // error; the backend only reports an opaque encoder error.
    std::fs::File::create(&tmp).map_err(io_error)?;
    let backend = FigureBackend::new(BitMapBackend::new(&tmp, (width_px, total_height)), face);
    let drawn = render(backend, panels, &prepared, &sizes);
    let result = drawn
        .map_err(draw_error)
        .and_then(|()| std::fs::rename(&tmp, path).map_err(io_error));
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// The embedded font, also registered with plotters under [`FONT_FAMILY`] (plotters' legend
/// measures its rows with plotters' own font); `None` if it does not parse.
fn embedded_font() -> Option<&'static text::Typeface> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let registered = *REGISTERED
        .get_or_init(|| plotters::style::register_font(FONT_FAMILY, FontStyle::Normal, text::FONT_BYTES).is_ok());
    text::typeface().filter(|_| registered)
}

/// Draws every panel, one below the other, and writes the image.
fn render(
    backend: FigureBackend<'_>,
    panels: &[Panel],
    prepared: &[data::Prepared],
    sizes: &Sizes,
) -> Result<(), String> {
    let root = backend.into_drawing_area();
    root.fill(&WHITE).map_err(|e| e.to_string())?;
    let areas = root.split_evenly((panels.len(), 1));
    for ((area, panel), prep) in areas.iter().zip(panels).zip(prepared) {
        draw::panel(area, panel, prep, sizes).map_err(|e| format!("panel \"{}\": {e}", panel.title))?;
    }
    root.present().map_err(|e| e.to_string())
}

/// A temporary file name beside `path`, unique within this process, ending in `.png` (the
/// backend picks the encoder from the extension).
fn temporary_path(path: &Path) -> std::io::Result<PathBuf> {
    static COUNTER: AtomicUsize = AtomicUsize::new(0);
    let name = path
        .file_name()
        .ok_or_else(|| std::io::Error::new(std::io::ErrorKind::InvalidInput, "the path has no file name"))?;
    let name: String = name.to_string_lossy().chars().take(100).collect();
    let unique = format!(
        ".{name}.{}-{}.tmp.png",
        std::process::id(),
        COUNTER.fetch_add(1, Ordering::Relaxed)
    );
    Ok(path.with_file_name(unique))
}
