//! The Allan-deviation figure (`allan.png`): one log–log panel per body axis and sensor
//! (accelerometer, then the gyro when the stream carries one) with the overlapping Allan
//! deviation of the at-rest samples, the fitted white-noise line
//! (slope −1/2) and its read-off at τ = 1 s, and the lines σ(τ) = √(S_v/τ) that the
//! zero-velocity (at-rest) and the in-flight S_v estimates stand for.
//!
//! A white accelerometer noise of two-sided PSD S_v has the Allan deviation σ(τ) = √(S_v/τ)
//! (IEEE Std 952-1997, annex C), so every S_v is a line of slope −1/2 on these axes, and its
//! value at τ = 1 s is N = √S_v, the velocity random walk in m/s/√s. Drawing the estimates as
//! such lines puts them on the same scale as the curve: at rest the estimate should lie on the
//! curve's −1/2 region; in flight vibration and feedback errors lift it far above.
//!
//! Plain numbers in, a PNG out: the caller (the replay of an onboard log) turns its figures
//! into [`AllanAxis`] values.

use std::path::Path;

use super::{LineStyle, Panel, PlotError, Series, VerticalMarker, draw_png};

/// Width of `allan.png` (px).
pub const ALLAN_WIDTH_PX: u32 = 1000;
/// Height of one axis panel of `allan.png` (px).
pub const ALLAN_PANEL_HEIGHT_PX: u32 = 400;
/// Half-width of the read-off cross at τ = 1 s, as a factor on τ and σ (10 %).
const CROSS_FACTOR: f64 = 1.25;

/// The white-noise line fitted to an Allan curve.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AllanLine {
    /// N = σ(1 s) on the line (m/s/√s); S_v = N².
    pub n_mps_per_rts: f64,
    /// Smallest and largest τ the fit used (s).
    pub tau_range_s: (f64, f64),
}

/// One body axis of the figure.
#[derive(Debug, Clone, PartialEq)]
pub struct AllanAxis {
    /// Axis name (`x`, `y`, `z`).
    pub name: String,
    /// A gyro panel: rad/s, S_g in rad²/s, the read-off as ARW in °/√h (the fields named for
    /// the accelerometer hold the gyro's quantities).
    pub gyro: bool,
    /// The curve: `(τ (s), overlapping Allan deviation (m/s²))`.
    pub points: Vec<(f64, f64)>,
    /// The fitted −1/2 line, when a white-noise region was found.
    pub fit: Option<AllanLine>,
    /// The zero-velocity estimate of S_v at rest (m²/s³).
    pub at_rest_s_v_m2s3: Option<f64>,
    /// The in-flight estimate of S_v (m²/s³).
    pub in_flight_s_v_m2s3: Option<f64>,
}

/// σ(τ) = √(S_v/τ) over `[tau_lo, tau_hi]`, at both ends (a straight line on log–log axes).
fn white_line(s_v_m2s3: f64, (tau_lo, tau_hi): (f64, f64)) -> Vec<(f64, f64)> {
    [tau_lo, tau_hi].iter().map(|&t| (t, (s_v_m2s3 / t).sqrt())).collect()
}

/// The panel of one axis; `title_note` is appended to its title (segment length, rate).
pub fn allan_panel(axis: &AllanAxis, title_note: &str) -> Panel {
    let taus = axis.points.iter().map(|p| p.0).filter(|t| t.is_finite() && *t > 0.0);
    let lo = taus.clone().fold(f64::INFINITY, f64::min);
    let hi = taus.fold(0.0, f64::max);
    // The lines span the curve's τ range and at least τ = 1 s, where they are read.
    let span = (lo.min(1.0), hi.max(1.0));
    // Drawn in this order, later on top: the estimates' lines, the fit, the curve, the read-off.
    // Units and names of the sensor.
    let (s, s_unit, n_unit, y_unit, sensor) = if axis.gyro {
        ("S_g", "rad²/s", "rad/√s", "rad/s", "gyro")
    } else {
        ("S_v", "m²/s³", "m/s/√s", "m/s²", "accelerometer")
    };
    let mut series = Vec::new();
    if let Some(s_v) = axis.in_flight_s_v_m2s3.filter(|s| s.is_finite() && *s > 0.0) {
        series.push(Series {
            label: format!("in flight estimate: S_v = {s_v:.2e} m²/s³ (as √(S_v/τ))"),
            points: white_line(s_v, span),
            style: LineStyle::Dashed(1),
        });
    }
    if let Some(s_v) = axis.at_rest_s_v_m2s3.filter(|s| s.is_finite() && *s > 0.0) {
        series.push(Series {
            label: format!(
                "at rest, {} estimate: {s} = {s_v:.2e} {s_unit}",
                if axis.gyro { "zero-rate" } else { "zero-velocity" }
            ),
            points: white_line(s_v, span),
            style: LineStyle::Dashed(2),
        });
    }
    let curve = Series {
        label: "overlapping Allan deviation (at rest)".into(),
        points: axis.points.clone(),
        style: LineStyle::Solid(0),
    };
    let mut markers = Vec::new();
    if let Some(fit) = axis.fit {
        let n = fit.n_mps_per_rts;
        series.push(Series {
            label: format!(
                "−1/2 fit on τ {}–{} s: N = {n:.2e} {n_unit} ({s} = {:.2e} {s_unit})",
                short(fit.tau_range_s.0),
                short(fit.tau_range_s.1),
                n * n
            ),
            points: white_line(n * n, span),
            style: LineStyle::Dashed(3),
        });
        series.push(curve);
        // The read-off: a cross at (1 s, N).
        series.push(Series {
            label: String::new(),
            points: vec![(1.0 / CROSS_FACTOR, n), (CROSS_FACTOR, n)],
            style: LineStyle::Solid(3),
        });
        series.push(Series {
            label: String::new(),
            points: vec![(1.0, n / CROSS_FACTOR), (1.0, n * CROSS_FACTOR)],
            style: LineStyle::Solid(3),
        });
        markers.push(VerticalMarker {
            label: if axis.gyro {
                format!("read at τ = 1 s: ARW {:.3} °/√h", 60.0 * n.to_degrees())
            } else {
                format!("read at τ = 1 s: VRW {:.3} m/s/√h", 60.0 * n)
            },
            x: 1.0,
            style: LineStyle::Dashed(7),
        });
    } else {
        series.push(curve);
    }
    Panel {
        title: format!("{} axis: Allan deviation of the {sensor}{title_note}", axis.name),
        x_label: "averaging time τ (s)".into(),
        y_label: format!("σ(τ) ({y_unit})"),
        log_x: true,
        log_y: true,
        series,
        legend: true,
        bands: Vec::new(),
        markers,
    }
}

/// A τ for a label: `0.005`, `0.32`, `41`.
fn short(tau_s: f64) -> String {
    if tau_s >= 10.0 {
        format!("{tau_s:.0}")
    } else if tau_s >= 0.1 {
        format!("{tau_s:.2}")
    } else {
        format!("{tau_s:.1e}")
    }
}

/// Draws `allan.png` at `path`: one panel per axis (those with no curve are left out).
pub fn draw_allan_png(path: &Path, axes: &[AllanAxis], title_note: &str) -> Result<(), PlotError> {
    let panels: Vec<Panel> = axes
        .iter()
        .filter(|a| !a.points.is_empty())
        .map(|a| allan_panel(a, title_note))
        .collect();
    draw_png(path, &panels, ALLAN_WIDTH_PX, ALLAN_PANEL_HEIGHT_PX)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn axis() -> AllanAxis {
        let s_v = 1e-3;
        AllanAxis {
            name: "x".into(),
            gyro: false,
            points: (0..12)
                .map(|k| {
                    let tau = 0.0025 * f64::from(1u32 << k);
                    (tau, (s_v / tau).sqrt())
                })
                .collect(),
            fit: Some(AllanLine {
                n_mps_per_rts: s_v.sqrt(),
                tau_range_s: (0.0025, 5.12),
            }),
            at_rest_s_v_m2s3: Some(1.1e-3),
            in_flight_s_v_m2s3: Some(3e-2),
        }
    }

    #[test]
    fn every_estimate_is_a_minus_half_line_through_its_s_v_at_one_second() {
        let p = allan_panel(&axis(), "");
        assert!(p.log_x && p.log_y);
        // in flight, at rest, fit, curve, 2 cross strokes
        assert_eq!(p.series.len(), 6);
        assert_eq!(p.series[3].points, axis().points);
        for (s, s_v) in [(&p.series[2], 1e-3), (&p.series[1], 1.1e-3), (&p.series[0], 3e-2)] {
            let (a, b) = (s.points[0], s.points[1]);
            let slope = (b.1 / a.1).ln() / (b.0 / a.0).ln();
            assert!((slope + 0.5).abs() < 1e-12, "{}: slope {slope}", s.label);
            // σ(τ)·√τ is √S_v everywhere on the line.
            assert!((a.1 * a.0.sqrt() - f64::sqrt(s_v)).abs() < 1e-12, "{}", s.label);
        }
        assert_eq!(p.markers.len(), 1);
        assert_eq!(p.markers[0].x, 1.0);
    }

    #[test]
    fn an_axis_without_a_fit_or_estimates_is_the_curve_alone() {
        let a = AllanAxis {
            fit: None,
            at_rest_s_v_m2s3: None,
            in_flight_s_v_m2s3: Some(f64::NAN),
            ..axis()
        };
        let p = allan_panel(&a, "");
        assert_eq!(p.series.len(), 1);
        assert!(p.markers.is_empty());
    }

    #[test]
    fn a_gyro_panel_speaks_in_radians_and_reads_arw_in_degrees_per_root_hour() {
        let g = AllanAxis {
            gyro: true,
            in_flight_s_v_m2s3: None,
            ..axis()
        };
        let p = allan_panel(&g, "");
        assert!(p.title.contains("gyro") && p.y_label.contains("rad/s"), "{}", p.title);
        assert!(
            p.series
                .iter()
                .any(|s| s.label.contains("S_g") && s.label.contains("rad²/s"))
        );
        // N = √1e-3 rad/√s = 108.7 °/√h.
        assert!(p.markers[0].label.contains("ARW 108.7"), "{}", p.markers[0].label);
    }
}
