//! A [`Panel`]'s data made ready to draw: checked, its axes chosen, long series decimated.

use super::axes::{Axis, RangeIssue, axis_range, log_plottable, plottable};
use super::text::Typeface;
use super::{Panel, PlotError};

/// At most this many points of one series (or band) are drawn; longer ones are decimated.
const MAX_POINTS_PER_SERIES: usize = 4000;

/// Text sizes, line widths and margins for one panel size.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Sizes {
    /// Text size of the panel title, in pixels.
    pub(crate) title: f64,
    /// Text size of the axis descriptions.
    pub(crate) desc: f64,
    /// Text size of the tick labels.
    pub(crate) tick: f64,
    /// Text size of the legend.
    pub(crate) legend: f64,
    /// Margin around a chart.
    pub(crate) margin: u32,
    /// Tick mark length.
    pub(crate) tick_len: u32,
    /// Width of solid and dashed lines.
    pub(crate) line: u32,
    /// Dash length of dashed lines.
    pub(crate) dash: u32,
    /// Gap between the dashes of dashed lines.
    pub(crate) gap: u32,
    /// At most this many labelled ticks on the x axis (fewer if their labels crowd).
    pub(crate) x_ticks: usize,
    /// About this many labelled ticks on the y axis.
    pub(crate) y_ticks: usize,
    /// Image width, for spacing the x tick labels.
    pub(crate) width: u32,
}

impl Sizes {
    /// Sizes scaled from the reference panel of 1200 × 400 px.
    pub(crate) fn new(width_px: u32, panel_height_px: u32) -> Self {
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

/// What [`draw::panel`](super::draw::panel) draws of a panel: its axes and the usable,
/// decimated points of each series, band and marker (same order as in the panel).
pub(crate) struct Prepared {
    /// The horizontal axis.
    pub(crate) x: Axis,
    /// The vertical axis.
    pub(crate) y: Axis,
    /// The points of each series.
    pub(crate) series: Vec<Vec<(f64, f64)>>,
    /// The points `(x, lower, upper)` of each band, lower edges clamped to a log y axis.
    pub(crate) bands: Vec<Vec<(f64, f64, f64)>>,
    /// The x of each marker, `None` if it cannot be drawn.
    pub(crate) markers: Vec<Option<f64>>,
}

/// Checks a panel, computes its axes and decimates its series and bands.
pub(crate) fn prepare(panel: &Panel, sizes: &Sizes, face: &Typeface) -> Result<Prepared, PlotError> {
    let x_ok = |x: f64| plottable(x) && (!panel.log_x || log_plottable(x));
    let y_ok = |y: f64| plottable(y) && (!panel.log_y || log_plottable(y));
    let series: Vec<Vec<(f64, f64)>> = panel
        .series
        .iter()
        .map(|s| s.points.iter().copied().filter(|&(x, y)| x_ok(x) && y_ok(y)).collect())
        .collect();
    // A band point needs a usable x and upper edge; its lower edge may be non-positive on a
    // log axis (clamped to the axis below).
    let bands: Vec<Vec<(f64, f64, f64)>> = panel
        .bands
        .iter()
        .map(|b| {
            b.points
                .iter()
                .copied()
                .filter(|&(x, lo, hi)| x_ok(x) && y_ok(hi) && plottable(lo))
                .collect()
        })
        .collect();
    let markers: Vec<Option<f64>> = panel.markers.iter().map(|m| Some(m.x).filter(|&x| x_ok(x))).collect();

    // Markers alone give no y range: a panel needs a finite series or band point.
    let any_finite = panel
        .series
        .iter()
        .flat_map(|s| &s.points)
        .any(|p| plottable(p.0) && plottable(p.1))
        || panel
            .bands
            .iter()
            .flat_map(|b| &b.points)
            .any(|p| plottable(p.0) && plottable(p.2));
    if !any_finite {
        return Err(PlotError::EmptyPanel {
            title: panel.title.clone(),
        });
    }
    let xs = series.iter().flatten().map(|p| p.0);
    let xs = xs
        .chain(bands.iter().flatten().map(|p| p.0))
        .chain(markers.iter().flatten().copied());
    let ys = series.iter().flatten().map(|p| p.1);
    let ys = ys.chain(bands.iter().flatten().flat_map(|p| [p.1, p.2]));
    // The points were filtered for their log axes: finite points exist, so an empty range
    // means none of them is positive where it must be.
    let range_error = |_: RangeIssue| PlotError::NonPositiveOnLogAxis {
        title: panel.title.clone(),
    };
    let x_range = axis_range(xs, panel.log_x).map_err(range_error)?;
    let y_range = axis_range(ys, panel.log_y).map_err(range_error)?;
    // Fewer x ticks if their labels would crowd 80 % of the image width (2 em between labels).
    let label_width = |label: &str| f64::from(face.box_size(label, sizes.tick).0);
    let room = f64::from(sizes.width) * 0.8;
    let x = Axis::fitting(x_range, panel.log_x, sizes.x_ticks, room, 2.0 * sizes.tick, label_width);
    let y = Axis::new(y_range, panel.log_y, sizes.y_ticks);
    let series = series
        .iter()
        .map(|points| decimate(points, MAX_POINTS_PER_SERIES, panel.log_x))
        .collect();
    let bands = bands
        .iter()
        .map(|points| {
            let clamped: Vec<_> = points.iter().map(|&(x, lo, hi)| (x, lo.max(y.lo), hi)).collect();
            envelope(&clamped, MAX_POINTS_PER_SERIES / 2)
        })
        .collect();
    Ok(Prepared {
        x,
        y,
        series,
        bands,
        markers,
    })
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

/// Reduces a band to at most `max_points` points without narrowing it: each run of equal
/// length becomes one point at its middle x with the run's lowest lower and highest upper edge.
fn envelope(points: &[(f64, f64, f64)], max_points: usize) -> Vec<(f64, f64, f64)> {
    let max_points = max_points.max(2);
    if points.len() <= max_points {
        return points.to_vec();
    }
    let run = points.len().div_ceil(max_points);
    points
        .chunks(run)
        .map(|chunk| {
            let x = chunk[chunk.len() / 2].0;
            let lo = chunk.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
            let hi = chunk.iter().map(|p| p.2).fold(f64::NEG_INFINITY, f64::max);
            (x, lo, hi)
        })
        .collect()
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
    fn band_envelope_never_narrows() {
        let points: Vec<(f64, f64, f64)> = (0..10_000)
            .map(|i| {
                let x = f64::from(i);
                (x, -1.0 - (x * 0.01).sin().abs(), 1.0 + (x * 0.013).cos().abs())
            })
            .collect();
        let out = envelope(&points, 500);
        assert!(out.len() <= 500 && out.len() >= 400, "{}", out.len());
        let lowest = points.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
        let highest = points.iter().map(|p| p.2).fold(f64::NEG_INFINITY, f64::max);
        assert_eq!(out.iter().map(|p| p.1).fold(f64::INFINITY, f64::min), lowest);
        assert_eq!(out.iter().map(|p| p.2).fold(f64::NEG_INFINITY, f64::max), highest);
        assert!(out.windows(2).all(|w| w[0].0 < w[1].0));
        // Every original point lies inside the envelope of its run.
        let run = points.len().div_ceil(500);
        for (i, p) in points.iter().enumerate() {
            let e = out[i / run];
            assert!(e.1 <= p.1 && p.2 <= e.2, "{i}");
        }
        assert_eq!(envelope(&points[..3], 500), points[..3].to_vec());
    }
}
