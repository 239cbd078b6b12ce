//! Axes of a panel: the range covering its data, the ticks and grid lines, the tick labels.
//!
//! Plotters' own key points are not used: on a logarithmic axis spanning less than a decade
//! plotters 0.3.7 gives one tick or none (its `LogCoord` labels only powers of the base), and
//! its default labels print floating-point noise and mix notations on one axis. Here a linear
//! axis gets 1-2-5 steps with one label format for all its ticks ([`linear_ticks`]); a log axis
//! gets decades, every n-th decade, 1-2-5 mantissas or linear ticks as its span requires
//! ([`log_ticks`]). [`Ticked`] hands these ticks to plotters' mesh, which draws them.

use plotters::coord::ranged1d::{DefaultFormatting, KeyPointHint};
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::{IntoLogRange, LogCoord, Ranged};

/// Fraction of the data span added on each side of an axis (of the decades on a log axis).
const RANGE_MARGIN: f64 = 0.03;
/// Values of larger magnitude are treated as non-finite (their span would overflow).
const MAX_MAGNITUDE: f64 = 1e300;
/// Values below this are treated as non-positive on a log axis (their logarithm would underflow).
const MIN_LOG_VALUE: f64 = 1e-300;

/// Whether a value can be placed on a linear axis.
pub(crate) fn plottable(v: f64) -> bool {
    v.is_finite() && v.abs() <= MAX_MAGNITUDE
}

/// Whether a plottable value can be placed on a logarithmic axis.
pub(crate) fn log_plottable(v: f64) -> bool {
    v >= MIN_LOG_VALUE
}

/// Why an axis range could not be computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum RangeIssue {
    /// No finite value.
    NoFinite,
    /// Finite values, but none positive on a log axis.
    NoPositive,
}

/// The axis range `(low, high)` covering the values, with a margin of [`RANGE_MARGIN`] on each
/// side (in decades on a log axis). Non-finite values are ignored, so are non-positive values
/// on a log axis; a degenerate range (all values equal) is widened by 10 % of the value (±1
/// around zero; half a decade on a log axis).
pub(crate) fn axis_range(values: impl IntoIterator<Item = f64>, log: bool) -> Result<(f64, f64), RangeIssue> {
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
pub(crate) struct Axis {
    /// Lower end of the axis range.
    pub(crate) lo: f64,
    /// Upper end of the axis range.
    pub(crate) hi: f64,
    /// Logarithmic scale.
    pub(crate) log: bool,
    /// Labelled ticks (and bold grid lines).
    pub(crate) bold: Vec<f64>,
    /// Unlabelled light grid lines.
    pub(crate) light: Vec<f64>,
    /// How the tick labels are written.
    format: LabelFormat,
}

impl Axis {
    /// An axis over `(lo, hi)` with about `target` labelled ticks.
    pub(crate) fn new((lo, hi): (f64, f64), log: bool, target: usize) -> Self {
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

    /// The axis over `(lo, hi)` with the most labelled ticks, at most `max_ticks`, whose labels
    /// fit side by side in `room_px`: the widths that `label_width_px` measures, plus `gap_px`
    /// between neighbours. Falls back to about two ticks when even those crowd.
    pub(crate) fn fitting(
        range: (f64, f64),
        log: bool,
        max_ticks: usize,
        room_px: f64,
        gap_px: f64,
        label_width_px: impl Fn(&str) -> f64,
    ) -> Self {
        (2..=max_ticks.max(2))
            .rev()
            .map(|target| Axis::new(range, log, target))
            .find(|axis| {
                let labels: f64 = axis.bold.iter().map(|v| label_width_px(&axis.label(*v))).sum();
                labels + gap_px * axis.bold.len() as f64 <= room_px
            })
            .unwrap_or_else(|| Axis::new(range, log, 2))
    }

    /// The tick label of a value on this axis.
    pub(crate) fn label(&self, v: f64) -> String {
        match self.format {
            LabelFormat::PerValue => format_tick(v),
            LabelFormat::Uniform { sci, digits, zero } => {
                format_number(if v.abs() < zero { 0.0 } else { v }, sci, digits)
            }
        }
    }

    /// The linear coordinate of this axis, with its ticks.
    pub(crate) fn linear(&self) -> Ticked<RangedCoordf64> {
        self.ticked((self.lo..self.hi).into())
    }

    /// The logarithmic coordinate of this axis, with its ticks.
    pub(crate) fn logarithmic(&self) -> Ticked<LogCoord<f64>> {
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
pub(crate) struct Ticked<R> {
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

#[cfg(test)]
mod tests {
    use super::*;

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

    #[test]
    fn crowded_x_labels_get_fewer_ticks() {
        // 10 px a character: "0", "2000", ... at most 12 ticks.
        let width = |label: &str| 10.0 * label.chars().count() as f64;
        let roomy = Axis::fitting((0.0, 10_000.0), false, 12, 2000.0, 20.0, width);
        let tight = Axis::fitting((0.0, 10_000.0), false, 12, 200.0, 20.0, width);
        assert!(roomy.bold.len() >= 8, "{:?}", roomy.bold);
        assert!(tight.bold.len() < roomy.bold.len(), "{:?}", tight.bold);
        let used: f64 = tight.bold.iter().map(|v| width(&tight.label(*v)) + 20.0).sum();
        assert!(used <= 200.0, "{used}: {:?}", tight.bold);
        // Nothing fits: still two or three ticks, not none.
        let none = Axis::fitting((0.0, 10_000.0), false, 12, 1.0, 20.0, width);
        assert!((2..=3).contains(&none.bold.len()), "{:?}", none.bold);
    }
}
