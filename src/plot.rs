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
//! Text is rendered with the DejaVu Sans font embedded in the binary (`assets/DejaVuSans.ttf`,
//! license in `assets/LICENSE-DejaVu.txt`), so no system font library is needed.

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::sync::atomic::{AtomicUsize, Ordering};

use plotters::coord::Shift;
use plotters::coord::ranged1d::{DefaultFormatting, KeyPointHint, ValueFormatter};
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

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

/// At most this many points of one series are drawn; longer series are decimated.
const MAX_POINTS_PER_SERIES: usize = 4000;
/// Opacity of [`LineStyle::Thin`] lines.
const THIN_ALPHA: f64 = 0.35;
/// Fraction of the data span added on each side of an axis (of the decades on a log axis).
const RANGE_MARGIN: f64 = 0.03;
/// Values of larger magnitude are treated as non-finite (their span would overflow).
const MAX_MAGNITUDE: f64 = 1e300;
/// Values below this are treated as non-positive on a log axis (their logarithm would underflow).
const MIN_LOG_VALUE: f64 = 1e-300;
/// Largest image drawn, in pixels (the RGB buffer of 2^27 pixels takes 384 MiB).
const MAX_PIXELS: u64 = 1 << 27;
/// The family name the embedded font is registered under.
const FONT_FAMILY: &str = "sans-serif";
/// The embedded font.
const FONT_BYTES: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");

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

/// How a [`Series`] is drawn; the number is an index into [`PALETTE`] (taken modulo its length).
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
    /// The colour this style selects from the palette.
    fn color(self) -> RGBColor {
        let index = match self {
            LineStyle::Solid(i) | LineStyle::Dashed(i) | LineStyle::Thin(i) => i,
        };
        let (r, g, b) = PALETTE[index % PALETTE.len()];
        RGBColor(r, g, b)
    }
}

/// One chart of a figure: a title, axis labels and scales, its series and whether to show a
/// legend.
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
    let sizes = Sizes::new(width_px, panel_height_px);
    let prepared = panels
        .iter()
        .map(|panel| prepare(panel, &sizes))
        .collect::<Result<Vec<_>, _>>()?;
    register_embedded_font().map_err(|()| draw_error("the embedded font is invalid".into()))?;

    let io_error = |source: std::io::Error| PlotError::Io {
        path: path.to_path_buf(),
        source,
    };
    let tmp = temporary_path(path).map_err(io_error)?;
    // Creating the file first reports a missing folder or a permission problem as an I/O
    // error; the backend only reports an opaque encoder error.
    std::fs::File::create(&tmp).map_err(io_error)?;
    let drawn = render(&tmp, panels, &prepared, &sizes, (width_px, total_height));
    let result = drawn
        .map_err(draw_error)
        .and_then(|()| std::fs::rename(&tmp, path).map_err(io_error));
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Registers the embedded font under [`FONT_FAMILY`], once per process.
fn register_embedded_font() -> Result<(), ()> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok =
        *REGISTERED.get_or_init(|| plotters::style::register_font(FONT_FAMILY, FontStyle::Normal, FONT_BYTES).is_ok());
    if ok { Ok(()) } else { Err(()) }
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

/// Text sizes, line widths and margins for one panel size.
#[derive(Debug, Clone, Copy)]
struct Sizes {
    /// Text sizes in pixels: title, axis descriptions, tick labels, legend.
    title: f64,
    desc: f64,
    tick: f64,
    legend: f64,
    /// Margin around a chart.
    margin: u32,
    /// Tick mark length.
    tick_len: u32,
    /// Width of solid and dashed lines; dash length and gap.
    line: u32,
    dash: u32,
    gap: u32,
    /// About how many labelled ticks each axis gets.
    x_ticks: usize,
    y_ticks: usize,
    /// Plot width, for spacing the x tick labels.
    width: u32,
}

impl Sizes {
    /// Sizes scaled from the reference panel of 1200 × 400 px.
    fn new(width_px: u32, panel_height_px: u32) -> Self {
        let scale = (f64::from(panel_height_px) / 400.0)
            .min(f64::from(width_px) / 1000.0)
            .clamp(0.5, 4.0);
        let px = |v: f64| (v * scale).round().max(1.0) as u32;
        Sizes {
            title: 22.0 * scale,
            desc: 17.0 * scale,
            tick: 15.0 * scale,
            legend: 15.0 * scale,
            margin: px(12.0),
            tick_len: px(5.0),
            line: px(2.0),
            dash: px(9.0),
            gap: px(6.0),
            x_ticks: ((f64::from(width_px) / (110.0 * scale)) as usize).clamp(3, 12),
            y_ticks: ((f64::from(panel_height_px) / (70.0 * scale)) as usize).clamp(3, 8),
            width: width_px,
        }
    }
}

/// A panel's data made ready to draw: axes and the decimated usable points of each series.
struct Prepared {
    x: Axis,
    y: Axis,
    series: Vec<Vec<(f64, f64)>>,
}

/// Checks a panel, computes its axes and decimates its series.
fn prepare(panel: &Panel, sizes: &Sizes) -> Result<Prepared, PlotError> {
    let mut any_finite = false;
    let usable: Vec<Vec<(f64, f64)>> = panel
        .series
        .iter()
        .map(|series| {
            series
                .points
                .iter()
                .copied()
                .filter(|&(x, y)| {
                    let finite = plottable(x) && plottable(y);
                    any_finite |= finite;
                    finite && (!panel.log_x || log_plottable(x)) && (!panel.log_y || log_plottable(y))
                })
                .collect()
        })
        .collect();
    if !any_finite {
        return Err(PlotError::EmptyPanel {
            title: panel.title.clone(),
        });
    }
    let points = || usable.iter().flatten();
    let range_error = |_| PlotError::NonPositiveOnLogAxis {
        title: panel.title.clone(),
    };
    let x_range = axis_range(points().map(|p| p.0), panel.log_x).map_err(range_error)?;
    let y_range = axis_range(points().map(|p| p.1), panel.log_y).map_err(range_error)?;
    // Fewer x ticks if their labels (estimated at 0.62 em a character) would crowd the axis.
    let room = f64::from(sizes.width) * 0.8;
    let x = (2..=sizes.x_ticks)
        .rev()
        .map(|target| Axis::new(x_range, panel.log_x, target))
        .find(|axis| {
            let chars: usize = axis.bold.iter().map(|v| axis.label(*v).chars().count()).sum();
            (chars as f64 * 0.62 + axis.bold.len() as f64 * 2.0) * sizes.tick <= room
        })
        .unwrap_or_else(|| Axis::new(x_range, panel.log_x, 2));
    let y = Axis::new(y_range, panel.log_y, sizes.y_ticks);
    let series = usable
        .iter()
        .map(|points| decimate(points, MAX_POINTS_PER_SERIES, panel.log_x))
        .collect();
    Ok(Prepared { x, y, series })
}

/// Whether a value can be placed on a linear axis.
fn plottable(v: f64) -> bool {
    v.is_finite() && v.abs() <= MAX_MAGNITUDE
}

/// Whether a plottable value can be placed on a logarithmic axis.
fn log_plottable(v: f64) -> bool {
    v >= MIN_LOG_VALUE
}

/// Why an axis range could not be computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum RangeIssue {
    /// No finite value.
    NoFinite,
    /// Finite values, but none positive on a log axis.
    NoPositive,
}

/// The axis range `(low, high)` covering the values, with a margin of [`RANGE_MARGIN`] on each
/// side (in decades on a log axis). Non-finite values are ignored, so are non-positive values
/// on a log axis; a degenerate range (all values equal) is widened by 10 % of the value (±1
/// around zero; half a decade on a log axis).
fn axis_range(values: impl IntoIterator<Item = f64>, log: bool) -> Result<(f64, f64), RangeIssue> {
    let mut any_finite = false;
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values {
        if !plottable(v) {
            continue;
        }
        any_finite = true;
        if log && !log_plottable(v) {
            continue;
        }
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if lo > hi {
        return Err(if any_finite {
            RangeIssue::NoPositive
        } else {
            RangeIssue::NoFinite
        });
    }
    if log {
        let (a, b) = (lo.log10(), hi.log10());
        let (a, b) = if b - a < 1e-9 {
            (a - 0.5, b + 0.5)
        } else {
            let m = (b - a) * RANGE_MARGIN;
            (a - m, b + m)
        };
        Ok((10f64.powf(a), 10f64.powf(b)))
    } else {
        let span = hi - lo;
        let scale = lo.abs().max(hi.abs());
        if span <= scale * 1e-12 {
            let w = if scale > 0.0 { scale * 0.1 } else { 1.0 };
            Ok((lo - w, hi + w))
        } else {
            let m = span * RANGE_MARGIN;
            Ok((lo - m, hi + m))
        }
    }
}

/// How an axis formats its tick labels.
#[derive(Debug, Clone, Copy, PartialEq)]
enum LabelFormat {
    /// Each value on its own, by [`format_tick`] (log axes: 1e-6 … 0.01 … 100 … 1e5).
    PerValue,
    /// All values alike (linear axes): scientific or fixed, with `digits` decimals (trailing
    /// zeros trimmed); values within `zero` of 0 print as 0.
    Uniform { sci: bool, digits: usize, zero: f64 },
}

/// One axis of a panel: its range, scale, tick marks and label format.
#[derive(Debug, Clone)]
struct Axis {
    lo: f64,
    hi: f64,
    log: bool,
    /// Labelled ticks (and bold grid lines).
    bold: Vec<f64>,
    /// Unlabelled light grid lines.
    light: Vec<f64>,
    format: LabelFormat,
}

impl Axis {
    /// An axis over `(lo, hi)` with about `target` labelled ticks.
    fn new((lo, hi): (f64, f64), log: bool, target: usize) -> Self {
        let (bold, light, format) = if log {
            log_ticks(lo, hi, target)
        } else {
            linear_ticks(lo, hi, target)
        };
        Axis {
            lo,
            hi,
            log,
            bold,
            light,
            format,
        }
    }

    /// The tick label of a value on this axis.
    fn label(&self, v: f64) -> String {
        match self.format {
            LabelFormat::PerValue => format_tick(v),
            LabelFormat::Uniform { sci, digits, zero } => {
                format_number(if v.abs() < zero { 0.0 } else { v }, sci, digits)
            }
        }
    }

    /// The linear coordinate of this axis, with its ticks.
    fn linear(&self) -> Ticked<RangedCoordf64> {
        self.ticked((self.lo..self.hi).into())
    }

    /// The logarithmic coordinate of this axis, with its ticks.
    fn logarithmic(&self) -> Ticked<LogCoord<f64>> {
        self.ticked((self.lo..self.hi).log_scale().into())
    }

    /// A coordinate with this axis's ticks.
    fn ticked<R: Ranged<ValueType = f64>>(&self, inner: R) -> Ticked<R> {
        Ticked {
            inner,
            bold: self.bold.clone(),
            light: self.light.clone(),
        }
    }
}

/// A coordinate whose tick marks (bold) and light grid lines are given, and whose labels come
/// from the mesh's label formatter.
struct Ticked<R> {
    inner: R,
    bold: Vec<f64>,
    light: Vec<f64>,
}

impl<R: Ranged<ValueType = f64>> Ranged for Ticked<R> {
    type FormatOption = DefaultFormatting;
    type ValueType = f64;

    fn map(&self, value: &f64, limit: (i32, i32)) -> i32 {
        self.inner.map(value, limit)
    }

    fn key_points<Hint: KeyPointHint>(&self, hint: Hint) -> Vec<f64> {
        if hint.weight().allow_light_points() {
            self.light.clone()
        } else {
            self.bold.clone()
        }
    }

    fn range(&self) -> std::ops::Range<f64> {
        self.inner.range()
    }

    fn axis_pixel_range(&self, limit: (i32, i32)) -> std::ops::Range<i32> {
        self.inner.axis_pixel_range(limit)
    }
}

/// "Nice" ticks (1, 2 or 5 × 10^k apart, about `target` of them) of a linear axis, light
/// grid lines between them and a uniform label format suited to their step.
fn linear_ticks(lo: f64, hi: f64, target: usize) -> (Vec<f64>, Vec<f64>, LabelFormat) {
    let raw = (hi - lo) / target.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let norm = raw / mag;
    // The nice step nearest to the raw one (thresholds at the geometric means).
    let (mult, minor_div) = if norm < 2f64.sqrt() {
        (1.0, 5.0)
    } else if norm < 10f64.sqrt() {
        (2.0, 4.0)
    } else if norm < 50f64.sqrt() {
        (5.0, 5.0)
    } else {
        (10.0, 5.0)
    };
    let step = mult * mag;
    let multiples = |step: f64| -> Vec<f64> {
        let (k0, k1) = ((lo / step).ceil(), (hi / step).floor());
        if !(step > 0.0 && k0.is_finite() && k1.is_finite() && k1 - k0 < 1000.0) {
            return Vec::new();
        }
        let zero = step * 1e-6;
        (0..=(k1 - k0).max(-1.0) as i64)
            .map(|i| (k0 + i as f64) * step)
            .map(|v| if v.abs() < zero { 0.0 } else { v })
            .collect()
    };
    let bold = multiples(step);
    let minor = step / minor_div;
    let light = multiples(minor)
        .into_iter()
        .filter(|v| {
            let r = (v / step).round() * step;
            (v - r).abs() > minor * 1e-3
        })
        .collect();
    let largest = bold.iter().fold(0f64, |m, v| m.max(v.abs()));
    let largest = if largest > 0.0 { largest } else { lo.abs().max(hi.abs()) };
    let sci = !(1e-3..=1e4).contains(&largest);
    let digits = if sci {
        (largest.log10().floor() - step.log10().floor()).clamp(3.0, 12.0) as usize
    } else {
        (-step.log10()).ceil().clamp(3.0, 12.0) as usize
    };
    let format = LabelFormat::Uniform {
        sci,
        digits,
        zero: step * 1e-6,
    };
    (bold, light, format)
}

/// Ticks of a logarithmic axis: powers of ten (every n-th decade if there are more than
/// `target + 2`), with 2…9 × 10^k as light lines; over less than two decades, 1, 2 and 5 × 10^k;
/// over less than a factor of about 2.5, linear ticks.
fn log_ticks(lo: f64, hi: f64, target: usize) -> (Vec<f64>, Vec<f64>, LabelFormat) {
    let inside = |v: &f64| *v >= lo * (1.0 - 1e-9) && *v <= hi * (1.0 + 1e-9);
    let e0 = (lo.log10() - 1e-9).ceil() as i32;
    let e1 = (hi.log10() + 1e-9).floor() as i32;
    let decades = e1 - e0 + 1;
    if decades >= 2 {
        let every = (decades as usize).div_ceil(target + 2).max(1) as i32;
        let bold: Vec<f64> = (e0..=e1)
            .filter(|e| (e - e0) % every == 0)
            .map(|e| 10f64.powi(e))
            .collect();
        let light: Vec<f64> = if every == 1 {
            ((e0 - 1)..=e1)
                .flat_map(|e| (2..=9).map(move |m| f64::from(m) * 10f64.powi(e)))
                .filter(inside)
                .collect()
        } else {
            (e0..=e1)
                .filter(|e| (e - e0) % every != 0)
                .map(|e| 10f64.powi(e))
                .collect()
        };
        return (bold, light, LabelFormat::PerValue);
    }
    let candidates = |mantissas: &'static [u32]| -> Vec<f64> {
        ((e0 - 1)..=(e1 + 1))
            .flat_map(|e| mantissas.iter().map(move |&m| f64::from(m) * 10f64.powi(e)))
            .filter(inside)
            .collect()
    };
    let bold = candidates(&[1, 2, 5]);
    if bold.len() >= 2 {
        let light = candidates(&[3, 4, 6, 7, 8, 9]);
        return (bold, light, LabelFormat::PerValue);
    }
    linear_ticks(lo, hi, target.min(5))
}

/// Formats a number with `digits` decimals, in scientific notation (`1.5e-6`) if `sci`,
/// trimming trailing zeros; zero prints as `0`.
fn format_number(v: f64, sci: bool, digits: usize) -> String {
    if v == 0.0 {
        return "0".into();
    }
    let trim = |s: &str| -> String {
        let s = if s.contains('.') {
            s.trim_end_matches('0').trim_end_matches('.')
        } else {
            s
        };
        if s == "-0" { "0".into() } else { s.into() }
    };
    if sci {
        let s = format!("{v:.digits$e}");
        match s.split_once('e') {
            Some((mantissa, exponent)) => format!("{}e{exponent}", trim(mantissa)),
            None => s,
        }
    } else {
        trim(&format!("{v:.digits$}"))
    }
}

/// The label of a tick value on its own: `{:.3e}` when |v| < 1e-3 or |v| > 1e4, else `{:.3}`,
/// trailing zeros trimmed (`1e-6`, `2.5e5`, `0.01`, `100`).
fn format_tick(v: f64) -> String {
    let a = v.abs();
    format_number(v, v != 0.0 && !(1e-3..=1e4).contains(&a), 3)
}

/// Reduces a series to at most `max_points` (at least 4) points, keeping the first and last
/// points and, in each bucket, the points of minimum and maximum y (in their order), so spikes
/// survive. Buckets are equal intervals of x (of ln x if `log_x`) when x is monotonic, else
/// equal runs of indices.
fn decimate(points: &[(f64, f64)], max_points: usize, log_x: bool) -> Vec<(f64, f64)> {
    let max_points = max_points.max(4);
    let n = points.len();
    if n <= max_points {
        return points.to_vec();
    }
    let buckets = (max_points - 2) / 2;
    let increasing = points.windows(2).all(|w| w[0].0 <= w[1].0);
    let decreasing = points.windows(2).all(|w| w[0].0 >= w[1].0);
    let t = |x: f64| if log_x { x.ln() } else { x };
    let (t0, t1) = (t(points[0].0), t(points[n - 1].0));
    let by_x = (increasing || decreasing) && (t1 - t0).abs() > 0.0 && (t1 - t0).is_finite();
    let bucket_of = |i: usize| -> usize {
        if by_x {
            let f = (t(points[i].0) - t0) / (t1 - t0);
            ((f * buckets as f64) as usize).min(buckets - 1)
        } else {
            i * buckets / n
        }
    };
    let mut keep = Vec::with_capacity(max_points);
    keep.push(0);
    let flush = |keep: &mut Vec<usize>, imin: usize, imax: usize| {
        keep.push(imin.min(imax));
        keep.push(imin.max(imax));
    };
    let (mut bucket, mut imin, mut imax) = (bucket_of(0), 0, 0);
    for i in 1..n {
        let b = bucket_of(i);
        if b != bucket {
            flush(&mut keep, imin, imax);
            (bucket, imin, imax) = (b, i, i);
        } else {
            if points[i].1 < points[imin].1 {
                imin = i;
            }
            if points[i].1 > points[imax].1 {
                imax = i;
            }
        }
    }
    flush(&mut keep, imin, imax);
    keep.push(n - 1);
    keep.dedup();
    keep.into_iter().map(|i| points[i]).collect()
}

/// Draws every panel into a PNG at `tmp` (whose name ends in `.png`).
fn render(tmp: &Path, panels: &[Panel], prepared: &[Prepared], sizes: &Sizes, size: (u32, u32)) -> Result<(), String> {
    let root = BitMapBackend::new(tmp, size).into_drawing_area();
    root.fill(&WHITE).map_err(|e| e.to_string())?;
    let areas = root.split_evenly((panels.len(), 1));
    for ((area, panel), prep) in areas.iter().zip(panels).zip(prepared) {
        let (x, y) = (&prep.x, &prep.y);
        let drawn = match (x.log, y.log) {
            (false, false) => draw_chart(area, panel, prep, sizes, x.linear(), y.linear()),
            (false, true) => draw_chart(area, panel, prep, sizes, x.linear(), y.logarithmic()),
            (true, false) => draw_chart(area, panel, prep, sizes, x.logarithmic(), y.linear()),
            (true, true) => draw_chart(area, panel, prep, sizes, x.logarithmic(), y.logarithmic()),
        };
        drawn.map_err(|e| format!("panel \"{}\": {e}", panel.title))?;
    }
    root.present().map_err(|e| e.to_string())
}

/// The error of a drawing operation on the bitmap backend.
type DrawError = DrawingAreaErrorKind<<BitMapBackend<'static> as DrawingBackend>::ErrorType>;

/// A panel's drawing area (pixel coordinates relative to its top-left corner).
type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;

/// Colour of the frame, axes and tick marks.
const AXIS_COLOR: RGBColor = RGBColor(90, 90, 90);

/// Draws one panel into `area` with the given axis coordinates.
///
/// Plotters draws only the grid; the frame, tick marks, text and lines are drawn here in pixel
/// coordinates (text: see [`draw_text`]; thick lines: see [`stroke`], since plotters joins the
/// segments of a thick polyline with mitres that spike at the sharp turns of noisy data).
fn draw_chart<X, Y>(area: &Area<'_>, panel: &Panel, prep: &Prepared, sizes: &Sizes, x: X, y: Y) -> Result<(), DrawError>
where
    X: Ranged<ValueType = f64> + ValueFormatter<f64>,
    Y: Ranged<ValueType = f64> + ValueFormatter<f64>,
{
    let m = sizes.margin as i32;
    let gap = (sizes.tick * 0.4).round() as i32;
    let tick_len = sizes.tick_len as i32;
    let tick_h = cap_px(sizes.tick).round() as i32;
    let desc_h = cap_px(sizes.desc).round() as i32;
    let mut widest = 0;
    for v in &prep.y.bold {
        widest = widest.max(text_width(area, &prep.y.label(*v), sizes.tick)?);
    }
    // Below the plot: tick marks, tick labels, the axis description (and room for its
    // descenders); left of it: the same, with the description rotated.
    let descender = (sizes.desc * 0.3).round() as i32;
    let x_desc_h = if panel.x_label.is_empty() {
        0
    } else {
        2 * gap + desc_h + descender
    };
    let y_desc_h = if panel.y_label.is_empty() {
        0
    } else {
        2 * gap + desc_h + descender
    };
    let x_area = tick_len + gap + tick_h + x_desc_h + gap;
    let y_area = tick_len + gap + widest + y_desc_h + gap;
    let title_cap = cap_px(sizes.title).round() as i32;
    let title_h = if panel.title.is_empty() { 0 } else { 2 * title_cap };

    let mut chart = ChartBuilder::on(area)
        .margin(m as u32)
        .margin_top((m + title_h) as u32)
        .margin_right((2 * m) as u32)
        .x_label_area_size(x_area as u32)
        .y_label_area_size(y_area as u32)
        .build_cartesian_2d(x, y)?;
    // The mesh draws only the grid: frame, tick marks and text are drawn below.
    chart
        .configure_mesh()
        .disable_axes()
        .bold_line_style(RGBColor(215, 215, 215).stroke_width(1))
        .light_line_style(RGBColor(240, 240, 240).stroke_width(1))
        .draw()?;

    let base = area.get_base_pixel();
    let to_px = |p: (f64, f64)| {
        let (px, py) = chart.backend_coord(&p);
        (px - base.0, py - base.1)
    };
    let (xr, yr) = chart.plotting_area().get_pixel_range();
    let (left, right) = (xr.start - base.0, xr.end - base.0 - 1);
    let (top, bottom) = (yr.start - base.1, yr.end - base.1 - 1);

    for (series, points) in panel.series.iter().zip(&prep.series) {
        let mut pixels: Vec<(i32, i32)> = points.iter().map(|&p| to_px(p)).collect();
        pixels.dedup();
        draw_line(area, &pixels, series.style, sizes)?;
    }
    area.draw(&Rectangle::new(
        [(left, top), (right, bottom)],
        AXIS_COLOR.stroke_width(1),
    ))?;
    for v in &prep.x.bold {
        let px = to_px((*v, prep.y.lo)).0;
        let mark = vec![(px, bottom + 1), (px, bottom + tick_len)];
        area.draw(&PathElement::new(mark, AXIS_COLOR.stroke_width(1)))?;
    }
    for v in &prep.y.bold {
        let py = to_px((prep.x.lo, *v)).1;
        let mark = vec![(left - 1, py), (left - tick_len, py)];
        area.draw(&PathElement::new(mark, AXIS_COLOR.stroke_width(1)))?;
    }

    let black = RGBColor(20, 20, 20);
    let tick_y = bottom + tick_len + gap + tick_h / 2;
    for v in &prep.x.bold {
        let px = to_px((*v, prep.y.lo)).0;
        let at = (px, tick_y);
        draw_text(area, &prep.x.label(*v), at, sizes.tick, Align::Middle, false, black)?;
    }
    for v in &prep.y.bold {
        let py = to_px((prep.x.lo, *v)).1;
        let at = (left - tick_len - gap, py);
        draw_text(area, &prep.y.label(*v), at, sizes.tick, Align::End, false, black)?;
    }
    let at = ((left + right) / 2, tick_y + (tick_h + 1) / 2 + 2 * gap + desc_h / 2);
    draw_text(area, &panel.x_label, at, sizes.desc, Align::Middle, false, black)?;
    let at = (m, (top + bottom) / 2);
    draw_text(area, &panel.y_label, at, sizes.desc, Align::Middle, true, black)?;
    let at = ((left + right) / 2, m + title_cap / 2);
    draw_text(area, &panel.title, at, sizes.title, Align::Middle, false, black)?;

    if panel.legend {
        draw_legend(area, panel, (right, top), sizes)?;
    }
    Ok(())
}

/// Draws the legend box of a panel in the top-right corner `corner` of its plot area.
fn draw_legend(area: &Area<'_>, panel: &Panel, corner: (i32, i32), sizes: &Sizes) -> Result<(), DrawError> {
    let mut seen = HashSet::new();
    let entries: Vec<&Series> = panel
        .series
        .iter()
        .filter(|s| !s.label.is_empty() && seen.insert((s.label.as_str(), s.style)))
        .collect();
    if entries.is_empty() {
        return Ok(());
    }
    let fs = sizes.legend;
    let pad = (fs * 0.6).round() as i32;
    let row = (fs * 1.35).round() as i32;
    let marker = (fs * 2.0).round() as i32;
    let mut widest = 0;
    for s in &entries {
        widest = widest.max(text_width(area, &s.label, fs)?);
    }
    let inset = sizes.margin as i32;
    let x1 = corner.0 - inset;
    let x0 = x1 - (pad + marker + pad + widest + pad);
    let y0 = corner.1 + inset;
    let y1 = y0 + 2 * pad + row * entries.len() as i32 - (row - cap_px(fs).round() as i32) / 2;
    area.draw(&Rectangle::new([(x0, y0), (x1, y1)], WHITE.mix(0.9).filled()))?;
    area.draw(&Rectangle::new(
        [(x0, y0), (x1, y1)],
        RGBColor(175, 175, 175).stroke_width(1),
    ))?;
    for (i, s) in entries.iter().enumerate() {
        let cy = y0 + pad + row * i as i32 + row / 2 - (row - cap_px(fs).round() as i32) / 4;
        let line = [(x0 + pad, cy), (x0 + pad + marker, cy)];
        let style = match s.style {
            // A thin line at its real opacity is hard to see in a legend.
            LineStyle::Thin(i) => LineStyle::Solid(i),
            other => other,
        };
        let legend_sizes = Sizes {
            line: if matches!(s.style, LineStyle::Thin(_)) {
                1
            } else {
                sizes.line
            },
            dash: sizes.dash.min(marker as u32 / 3).max(1),
            gap: sizes.gap.min(marker as u32 / 4).max(1),
            ..*sizes
        };
        draw_line(area, &line, style, &legend_sizes)?;
        let at = (x0 + pad + marker + pad, cy);
        draw_text(area, &s.label, at, fs, Align::Start, false, RGBColor(20, 20, 20))?;
    }
    Ok(())
}

/// Draws a polyline in pixel coordinates in the given style.
fn draw_line(area: &Area<'_>, pixels: &[(i32, i32)], style: LineStyle, sizes: &Sizes) -> Result<(), DrawError> {
    let color = style.color();
    if let [point] = pixels {
        // A single point would draw nothing as a line: a dot instead.
        let radius = sizes.line.max(2);
        return area.draw(&Circle::new(*point, radius, color.filled()));
    }
    match style {
        LineStyle::Thin(_) => area.draw(&PathElement::new(
            pixels.to_vec(),
            color.mix(THIN_ALPHA).stroke_width(1),
        )),
        LineStyle::Solid(_) => stroke(area, pixels, color, sizes.line),
        LineStyle::Dashed(_) => {
            for dash in dash_polylines(pixels, f64::from(sizes.dash), f64::from(sizes.gap)) {
                stroke(area, &dash, color, sizes.line)?;
            }
            Ok(())
        }
    }
}

/// Strokes an opaque polyline `width` pixels wide, as copies of a 1 px polyline shifted over a
/// round brush (fast, and with no mitre spikes at the sharp turns of noisy data).
fn stroke(area: &Area<'_>, pixels: &[(i32, i32)], color: RGBColor, width: u32) -> Result<(), DrawError> {
    for (dx, dy) in brush(width) {
        let shifted: Vec<(i32, i32)> = pixels.iter().map(|&(x, y)| (x + dx, y + dy)).collect();
        area.draw(&PathElement::new(shifted, color.stroke_width(1)))?;
    }
    Ok(())
}

/// The pixel offsets of a round brush `width` pixels across (a plus sign for 2 px).
fn brush(width: u32) -> Vec<(i32, i32)> {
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

/// Splits a polyline into dashes `dash` pixels long separated by `gap` pixels, along its length.
fn dash_polylines(pixels: &[(i32, i32)], dash: f64, gap: f64) -> Vec<Vec<(i32, i32)>> {
    let (dash, gap) = (dash.max(1.0), gap.max(1.0));
    let mut out: Vec<Vec<(f64, f64)>> = Vec::new();
    let Some(&first) = pixels.first() else {
        return Vec::new();
    };
    let to_f = |p: (i32, i32)| (f64::from(p.0), f64::from(p.1));
    let mut current = vec![to_f(first)];
    let (mut on, mut left) = (true, dash);
    let mut p = to_f(first);
    for &q in &pixels[1..] {
        let q = to_f(q);
        let mut seg = (q.0 - p.0).hypot(q.1 - p.1);
        while seg > 0.0 {
            if seg < left {
                left -= seg;
                p = q;
                if on {
                    current.push(p);
                }
                seg = 0.0;
            } else {
                let t = left / seg;
                p = (p.0 + (q.0 - p.0) * t, p.1 + (q.1 - p.1) * t);
                seg -= left;
                if on {
                    current.push(p);
                    out.push(std::mem::take(&mut current));
                } else {
                    current = vec![p];
                }
                on = !on;
                left = if on { dash } else { gap };
            }
        }
    }
    if on && current.len() >= 2 {
        out.push(current);
    }
    out.into_iter()
        .map(|dash| {
            let mut px: Vec<(i32, i32)> = dash
                .into_iter()
                .map(|(x, y)| (x.round() as i32, y.round() as i32))
                .collect();
            px.dedup();
            px
        })
        .filter(|px| px.len() >= 2)
        .collect()
}

/// Horizontal alignment of a text on its anchor point (along the text, if rotated).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Align {
    /// The text starts at the anchor.
    Start,
    /// The text is centred on the anchor.
    Middle,
    /// The text ends at the anchor.
    End,
}

/// The height of capital letters of the embedded font, in pixels, at a text size.
fn cap_px(size: f64) -> f64 {
    size * CAP_HEIGHT_FRACTION
}

/// Cap height of DejaVu Sans (1493 units) over the height that a text size measures
/// (ascender 1901 − descender −483 units).
const CAP_HEIGHT_FRACTION: f64 = 1493.0 / 2384.0;

/// The advance width of a text in pixels.
fn text_width(area: &Area<'_>, text: &str, size: f64) -> Result<i32, DrawError> {
    if text.is_empty() {
        return Ok(0);
    }
    if let Some(metrics) = font_metrics() {
        return Ok(metrics.layout(text, size).1.round() as i32);
    }
    let style = TextStyle::from((FONT_FAMILY, size).into_font());
    Ok(area.estimate_text_size(text, &style)?.0 as i32)
}

/// Draws a text with its capital letters vertically centred on `at` (a rotated text reads
/// upwards and has the top of its capitals at `at.0`), aligned along the text by `align`.
///
/// Plotters 0.3.7 places each glyph of an `ab_glyph` text at its pen position without the
/// glyph's left bearing (so the spacing is uneven: "tim e"), and its baseline one pixel lower
/// for glyphs taller than half the text size. So the glyphs are drawn one by one here, each
/// placed from the font's own metrics ([`FontMetrics`]).
fn draw_text(
    area: &Area<'_>,
    text: &str,
    at: (i32, i32),
    size: f64,
    align: Align,
    rotated: bool,
    color: RGBColor,
) -> Result<(), DrawError> {
    if text.is_empty() {
        return Ok(());
    }
    let style = TextStyle::from((FONT_FAMILY, size).into_font()).color(&color);
    let style = if rotated {
        style.transform(FontTransform::Rotate270)
    } else {
        style
    };
    // The baseline, across the text from `at`.
    let baseline = if rotated { cap_px(size) } else { cap_px(size) / 2.0 }.round() as i32;
    let Some(metrics) = font_metrics() else {
        // The whole text through plotters (uneven spacing, but readable).
        let h = match align {
            Align::Start => HPos::Left,
            Align::Middle => HPos::Center,
            Align::End => HPos::Right,
        };
        let shift = baseline - (size * 0.8 / 1.24).round() as i32;
        let pos = if rotated {
            (at.0 + shift, at.1)
        } else {
            (at.0, at.1 + shift)
        };
        let style = style.pos(Pos::new(h, VPos::Top));
        return area.draw(&Text::new(text.to_string(), pos, style));
    };
    let style = style.pos(Pos::new(HPos::Left, VPos::Top));
    let (glyphs, width) = metrics.layout(text, size);
    let start = match align {
        Align::Start => 0.0,
        Align::Middle => -width / 2.0,
        Align::End => -width,
    };
    for (c, pen) in glyphs {
        let Some((x_min, y_min)) = metrics.pixel_bounds(c, size) else {
            continue; // no outline (a space)
        };
        // Where plotters puts the top row of the glyph below a top-anchored text position.
        let plotters_top = ((size as f32) / 2.0 + y_min as f32) as i32;
        let along = (start + pen).round() as i32 + x_min;
        let across = baseline + y_min - plotters_top;
        let pos = if rotated {
            (at.0 + across, at.1 - along)
        } else {
            (at.0 + along, at.1 + across)
        };
        let mut buf = [0u8; 4];
        area.draw(&Text::new(c.encode_utf8(&mut buf).to_string(), pos, style.clone()))?;
    }
    Ok(())
}

/// The metrics of the embedded font, parsed once (`None` if it cannot be parsed: texts are
/// then drawn by plotters alone).
fn font_metrics() -> Option<&'static FontMetrics> {
    static METRICS: OnceLock<Option<FontMetrics>> = OnceLock::new();
    METRICS.get_or_init(|| FontMetrics::parse(FONT_BYTES)).as_ref()
}

/// What [`draw_text`] needs of a TrueType font, read straight from the font file: the
/// character map (`cmap` format 4), advance widths (`hmtx`), glyph bounding boxes (`loca`,
/// `glyf`) and kerning pairs (`kern` format 0), as `ab_glyph` uses them.
#[derive(Debug)]
struct FontMetrics {
    data: &'static [u8],
    /// Offset of the format 4 `cmap` subtable.
    cmap: usize,
    /// Offset of the `hmtx` table.
    hmtx: usize,
    /// `numberOfHMetrics` from `hhea`.
    long_metrics: usize,
    /// `numGlyphs` from `maxp`.
    glyphs: usize,
    /// Offsets of the `loca` and `glyf` tables, and whether `loca` holds 32-bit offsets.
    loca: usize,
    glyf: usize,
    long_loca: bool,
    /// Offset and pair count of the horizontal format 0 `kern` subtable, if any.
    kern: Option<(usize, usize)>,
    /// Ascender − descender from `hhea`: the height that a text size measures.
    height_units: f64,
}

impl FontMetrics {
    /// Parses the tables needed, or `None` if the font lacks one of them.
    fn parse(data: &'static [u8]) -> Option<Self> {
        let u16_at = |o: usize| Some(u16::from_be_bytes([*data.get(o)?, *data.get(o + 1)?]));
        let u32_at = |o: usize| Some((u32::from(u16_at(o)?) << 16) | u32::from(u16_at(o + 2)?));
        let tables = usize::from(u16_at(4)?);
        let table = |tag: &[u8; 4]| -> Option<usize> {
            (0..tables).find_map(|i| {
                let record = 12 + 16 * i;
                if data.get(record..record + 4)? == tag {
                    u32_at(record + 8).map(|o| o as usize)
                } else {
                    None
                }
            })
        };
        let head = table(b"head")?;
        let hhea = table(b"hhea")?;
        let maxp = table(b"maxp")?;
        let cmap_table = table(b"cmap")?;
        let ascender = f64::from(u16_at(hhea + 4)? as i16);
        let descender = f64::from(u16_at(hhea + 6)? as i16);
        let cmap = (0..usize::from(u16_at(cmap_table + 2)?)).find_map(|i| {
            let record = cmap_table + 4 + 8 * i;
            let (platform, encoding) = (u16_at(record)?, u16_at(record + 2)?);
            let offset = cmap_table + u32_at(record + 4)? as usize;
            let unicode = platform == 0 || (platform == 3 && encoding == 1);
            (unicode && u16_at(offset)? == 4).then_some(offset)
        })?;
        let kern = table(b"kern").and_then(|kern| {
            // Version 0 header; the first subtable, if horizontal format 0 kerning.
            let sub = kern + 4;
            let coverage = u16_at(sub + 4)?;
            (u16_at(kern)? == 0 && u16_at(kern + 2)? >= 1 && coverage & 0xff07 == 0x0001)
                .then(|| Some((sub + 14, usize::from(u16_at(sub + 6)?))))
                .flatten()
        });
        let metrics = FontMetrics {
            data,
            cmap,
            hmtx: table(b"hmtx")?,
            long_metrics: usize::from(u16_at(hhea + 34)?),
            glyphs: usize::from(u16_at(maxp + 4)?),
            loca: table(b"loca")?,
            glyf: table(b"glyf")?,
            long_loca: u16_at(head + 50)? == 1,
            kern,
            height_units: ascender - descender,
        };
        (metrics.height_units > 0.0 && metrics.long_metrics > 0).then_some(metrics)
    }

    fn u16_at(&self, o: usize) -> Option<u16> {
        Some(u16::from_be_bytes([*self.data.get(o)?, *self.data.get(o + 1)?]))
    }

    fn i16_at(&self, o: usize) -> Option<i16> {
        self.u16_at(o).map(|v| v as i16)
    }

    /// The glyph of a character (basic multilingual plane only; 0, the missing glyph, else).
    fn glyph(&self, c: char) -> usize {
        self.lookup(c).unwrap_or(0)
    }

    fn lookup(&self, c: char) -> Option<usize> {
        let c = u16::try_from(u32::from(c)).ok()?;
        let segments = usize::from(self.u16_at(self.cmap + 6)? / 2);
        let ends = self.cmap + 14;
        let starts = ends + 2 * segments + 2;
        let deltas = starts + 2 * segments;
        let ranges = deltas + 2 * segments;
        let s = (0..segments).find(|&s| self.u16_at(ends + 2 * s).is_some_and(|end| c <= end))?;
        let start = self.u16_at(starts + 2 * s)?;
        if c < start {
            return None;
        }
        let delta = self.u16_at(deltas + 2 * s)?;
        let range = usize::from(self.u16_at(ranges + 2 * s)?);
        let glyph = if range == 0 {
            c.wrapping_add(delta)
        } else {
            let at = ranges + 2 * s + range + 2 * usize::from(c - start);
            match self.u16_at(at)? {
                0 => return None,
                g => g.wrapping_add(delta),
            }
        };
        let glyph = usize::from(glyph);
        (glyph < self.glyphs).then_some(glyph)
    }

    /// The advance width of a glyph in font units.
    fn advance(&self, glyph: usize) -> f64 {
        let g = glyph.min(self.long_metrics - 1);
        f64::from(self.u16_at(self.hmtx + 4 * g).unwrap_or(0))
    }

    /// The kerning between two glyphs in font units.
    fn kerning(&self, left: usize, right: usize) -> f64 {
        let Some((pairs, count)) = self.kern else {
            return 0.0;
        };
        let key = |i: usize| -> Option<u32> {
            let o = pairs + 6 * i;
            Some((u32::from(self.u16_at(o)?) << 16) | u32::from(self.u16_at(o + 2)?))
        };
        let wanted = ((left as u32) << 16) | right as u32;
        let (mut lo, mut hi) = (0, count);
        while lo < hi {
            let mid = (lo + hi) / 2;
            match key(mid) {
                Some(k) if k == wanted => {
                    return f64::from(self.i16_at(pairs + 6 * mid + 4).unwrap_or(0));
                }
                Some(k) if k < wanted => lo = mid + 1,
                Some(_) => hi = mid,
                None => return 0.0,
            }
        }
        0.0
    }

    /// The pen position (pixels from the text's start) of every character of a text, and the
    /// text's advance width, at a text size.
    fn layout(&self, text: &str, size: f64) -> (Vec<(char, f64)>, f64) {
        let scale = size / self.height_units;
        let mut pen = 0.0;
        let mut previous = None;
        let mut glyphs = Vec::with_capacity(text.len());
        for c in text.chars() {
            let glyph = self.glyph(c);
            if let Some(previous) = previous {
                pen += self.kerning(previous, glyph) * scale;
            }
            glyphs.push((c, pen));
            pen += self.advance(glyph) * scale;
            previous = Some(glyph);
        }
        (glyphs, pen)
    }

    /// The pixel offsets, from the pen position on the baseline, of the left column and the
    /// top row of a character's outline at a text size (rounded down, as the rasteriser does);
    /// `None` for a glyph without outline.
    fn pixel_bounds(&self, c: char, size: f64) -> Option<(i32, i32)> {
        let g = self.glyph(c);
        let (start, end) = if self.long_loca {
            let at = |i: usize| {
                let o = self.loca + 4 * i;
                Some(((u32::from(self.u16_at(o)?) << 16) | u32::from(self.u16_at(o + 2)?)) as usize)
            };
            (at(g)?, at(g + 1)?)
        } else {
            let at = |i: usize| Some(2 * usize::from(self.u16_at(self.loca + 2 * i)?));
            (at(g)?, at(g + 1)?)
        };
        if end <= start {
            return None;
        }
        let header = self.glyf + start;
        let (x_min, y_max) = (self.i16_at(header + 2)?, self.i16_at(header + 8)?);
        let scale = (size as f32) / (self.height_units as f32);
        Some((
            (f32::from(x_min) * scale).floor() as i32,
            (f32::from(y_max) * -scale).floor() as i32,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decimation_keeps_spikes_and_bounds_length() {
        let n = 100_000;
        let mut points: Vec<(f64, f64)> = (0..n).map(|i| (i as f64 * 0.01, (i as f64 * 0.001).sin())).collect();
        points[54_321].1 = 1e3;
        points[77_777].1 = -5.0;
        let out = decimate(&points, 4000, false);
        assert!(out.len() <= 4000, "{} points", out.len());
        assert!(out.len() >= 3000, "too few points kept: {}", out.len());
        assert!(out.contains(&points[54_321]), "the spike was lost");
        assert!(out.contains(&points[77_777]), "the dip was lost");
        assert_eq!(out.first(), points.first());
        assert_eq!(out.last(), points.last());
        assert!(out.windows(2).all(|w| w[0].0 < w[1].0), "order was not kept");
        let max = out.iter().map(|p| p.1).fold(f64::MIN, f64::max);
        let min = out.iter().map(|p| p.1).fold(f64::MAX, f64::min);
        assert_eq!((min, max), (-5.0, 1e3));
    }

    #[test]
    fn decimation_of_unsorted_and_log_series() {
        // Unsorted x: buckets by index.
        let mut points: Vec<(f64, f64)> = (0..50_000).map(|i| (((i * 7919) % 50_000) as f64, 0.0)).collect();
        points[123].1 = 9.0;
        let out = decimate(&points, 1000, false);
        assert!(out.len() <= 1000 && out.contains(&points[123]));
        // Log x spanning many decades: buckets by ln x.
        let mut points: Vec<(f64, f64)> = (1..=20_000).map(|i| (i as f64, 1.0)).collect();
        points[5].1 = 7.0;
        points[19_000].1 = -7.0;
        let out = decimate(&points, 500, true);
        assert!(out.len() <= 500);
        assert!(out.contains(&points[5]) && out.contains(&points[19_000]));
        // Short series come back unchanged.
        let short = [(0.0, 1.0), (1.0, 2.0)];
        assert_eq!(decimate(&short, 4000, false), short.to_vec());
    }

    #[test]
    fn tick_formatter() {
        assert_eq!(format_tick(0.0), "0");
        assert_eq!(format_tick(-0.0), "0");
        assert_eq!(format_tick(1e-6), "1e-6");
        assert_eq!(format_tick(2.5e-7), "2.5e-7");
        assert_eq!(format_tick(-3.25e-5), "-3.25e-5");
        assert_eq!(format_tick(25_000.0), "2.5e4");
        assert_eq!(format_tick(1e5), "1e5");
        assert_eq!(format_tick(10_000.0), "10000");
        assert_eq!(format_tick(0.5), "0.5");
        assert_eq!(format_tick(0.001), "0.001");
        assert_eq!(format_tick(2.0), "2");
        assert_eq!(format_tick(-1.25), "-1.25");
        assert_eq!(format_tick(0.30000000000000004), "0.3");
        assert_eq!(format_tick(123.4567), "123.457");
        assert_eq!(format_number(-1e-9, false, 3), "0");
        assert_eq!(format_number(0.0005, false, 4), "0.0005");
    }

    #[test]
    fn linear_ticks_are_nice_and_labelled_alike() {
        let (bold, light, format) = linear_ticks(-0.1, 10.3, 5);
        assert_eq!(bold, vec![0.0, 2.0, 4.0, 6.0, 8.0, 10.0]);
        assert!(light.contains(&1.0) && !light.contains(&2.0));
        let axis = Axis {
            lo: -0.1,
            hi: 10.3,
            log: false,
            bold,
            light,
            format,
        };
        assert_eq!(axis.label(4.0), "4");
        // Tiny values: every label scientific, zero snapped.
        let (bold, _, format) = linear_ticks(-2.1e-6, 2.1e-6, 4);
        assert!(bold.contains(&0.0), "{bold:?}");
        let axis = Axis::new((-2.1e-6, 2.1e-6), false, 4);
        assert_eq!(axis.format, format);
        assert_eq!(axis.label(1e-6), "1e-6");
        assert_eq!(axis.label(1e-22), "0");
        // Large values: all scientific, not "10000" next to "2e4".
        let axis = Axis::new((0.0, 50_000.0), false, 5);
        assert_eq!(axis.label(10_000.0), "1e4");
        assert_eq!(axis.label(20_000.0), "2e4");
        // A step below 1e-3 on an axis of moderate values keeps enough decimals.
        let axis = Axis::new((0.001, 0.003), false, 4);
        assert_eq!(axis.label(0.0015), "0.0015");
    }

    #[test]
    fn log_ticks_cover_decades_and_short_ranges() {
        let (bold, light, format) = log_ticks(0.8e-6, 1.2e2, 8);
        assert_eq!(format, LabelFormat::PerValue);
        assert_eq!(bold.len(), 9);
        assert!(bold.iter().zip([1e-6, 1e-5]).all(|(a, b)| (a / b - 1.0).abs() < 1e-12));
        assert!(light.iter().any(|v| (v / 2e-6 - 1.0).abs() < 1e-12));
        // Too many decades: every other decade labelled.
        let (bold, _, _) = log_ticks(1e-12, 1e12, 8);
        assert!(bold.len() <= 9 && bold.len() >= 5, "{bold:?}");
        // Less than two decades: 1-2-5.
        let (bold, _, _) = log_ticks(1.5, 60.0, 8);
        assert_eq!(bold.len(), 5, "{bold:?}"); // 2, 5, 10, 20, 50
        // Narrow: linear ticks.
        let (bold, _, _) = log_ticks(3.1, 3.9, 8);
        assert!(bold.len() >= 2, "{bold:?}");
    }

    #[test]
    fn font_metrics_match_plotters_layout_and_read_bearings() {
        register_embedded_font().expect("the embedded font registers");
        let metrics = font_metrics().expect("the embedded font parses");
        let mut buffer = vec![0u8; 8 * 8 * 3];
        let area = BitMapBackend::with_buffer(&mut buffer, (8, 8)).into_drawing_area();
        for text in [
            "time [s]",
            "1e-6",
            "-0.25",
            "covariance matching",
            "AVATAR Tea",
            "±3σ m²",
        ] {
            for size in [9.0, 15.0, 40.0] {
                let style = TextStyle::from((FONT_FAMILY, size).into_font());
                let plotters = area.estimate_text_size(text, &style).expect("estimate").0;
                let ours = metrics.layout(text, size).1;
                assert!(
                    (ours - f64::from(plotters)).abs() <= 1.0,
                    "{text:?} at {size}: {ours} vs plotters {plotters}"
                );
            }
        }
        // Kerning is read: "AV" is narrower than "A" and "V" apart.
        let pair = metrics.layout("AV", 100.0).1;
        let apart = metrics.layout("A", 100.0).1 + metrics.layout("V", 100.0).1;
        assert!(pair < apart - 1.0, "{pair} vs {apart}");
        // Bearings: "i" starts right of its pen position, a space has no outline, capitals
        // reach up about the cap height.
        let (i_left, _) = metrics.pixel_bounds('i', 40.0).expect("i has an outline");
        assert!(i_left >= 2, "{i_left}");
        assert_eq!(metrics.pixel_bounds(' ', 40.0), None);
        let (_, t_top) = metrics.pixel_bounds('T', 100.0).expect("T has an outline");
        assert!((f64::from(-t_top) - cap_px(100.0)).abs() <= 1.0, "{t_top}");
        assert_eq!(metrics.glyph('\u{10FFFF}'), 0);
    }

    #[test]
    fn dashes_and_brushes() {
        let dashes = dash_polylines(&[(0, 0), (100, 0)], 10.0, 5.0);
        assert_eq!(dashes.len(), 7, "{dashes:?}");
        assert_eq!(dashes[0], vec![(0, 0), (10, 0)]);
        assert_eq!(dashes[1], vec![(15, 0), (25, 0)]);
        // A dash going round a corner keeps the corner.
        let dashes = dash_polylines(&[(0, 0), (6, 0), (6, 6)], 10.0, 5.0);
        assert_eq!(dashes[0], vec![(0, 0), (6, 0), (6, 4)]);
        assert!(dash_polylines(&[], 10.0, 5.0).is_empty());
        assert_eq!(brush(1), vec![(0, 0)]);
        assert_eq!(brush(2).len(), 3);
        let b4 = brush(4);
        assert_eq!(b4.len(), 12, "{b4:?}");
        assert!(b4.iter().all(|&(x, y)| (-2..=1).contains(&x) && (-2..=1).contains(&y)));
    }

    #[test]
    fn ranges_ignore_nan_widen_degenerate_and_skip_non_positive_on_log() {
        let (lo, hi) =
            axis_range([1.0, f64::NAN, 3.0, f64::INFINITY, f64::NEG_INFINITY], false).expect("finite values exist");
        assert!(lo < 1.0 && lo > 0.9, "{lo}");
        assert!(hi > 3.0 && hi < 3.1, "{hi}");
        assert_eq!(axis_range([f64::NAN], false), Err(RangeIssue::NoFinite));
        assert_eq!(axis_range([], true), Err(RangeIssue::NoFinite));
        // Degenerate ranges are widened.
        let (lo, hi) = axis_range([5.0, 5.0], false).expect("finite");
        assert!(lo < 5.0 && hi > 5.0);
        let (lo, hi) = axis_range([0.0], false).expect("finite");
        assert_eq!((lo, hi), (-1.0, 1.0));
        let (lo, hi) = axis_range([1e-9; 3], false).expect("finite");
        assert!(lo < 1e-9 && hi > 1e-9 && hi - lo < 1e-9);
        // Log: non-positive values skipped.
        let (lo, hi) = axis_range([-1.0, 0.0, 1e-3, 10.0], true).expect("positive values");
        assert!(lo < 1e-3 && lo > 0.5e-3, "{lo}");
        assert!(hi > 10.0 && hi < 20.0, "{hi}");
        assert_eq!(axis_range([-1.0, 0.0], true), Err(RangeIssue::NoPositive));
        let (lo, hi) = axis_range([2.0], true).expect("positive");
        assert!(lo < 2.0 && hi > 2.0 && lo > 0.0);
    }
}
