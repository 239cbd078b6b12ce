//! The figure of a run (`run --out`, `demo`): Ŝ_v ± σ per body axis against time, the writes
//! marked.

use std::path::Path;

use crate::link::driver::RunReport;
use crate::plot::{LineStyle, Panel, PlotError, Series};

/// Draws Ŝ_v ± σ against time per body axis, the writes as vertical lines (solid: confirmed,
/// dashed: not), and the truth when known (`vrwcal demo`).
pub fn draw_run_figure(path: &Path, report: &RunReport, truth: Option<[f64; 3]>) -> Result<(), PlotError> {
    if report.history.is_empty() {
        tracing::warn!(path = %path.display(), "no estimate to draw");
        return Ok(());
    }
    let axes = ["x (forward)", "y (right)", "z (down)"];
    let mut panels = Vec::new();
    for (i, axis) in axes.iter().enumerate() {
        let est: Vec<(f64, f64)> = report.history.iter().map(|p| (p.t_s, p.s_v[i])).collect();
        let hi: Vec<(f64, f64)> = report
            .history
            .iter()
            .map(|p| (p.t_s, p.s_v[i] + p.s_v_std[i]))
            .collect();
        let lo: Vec<(f64, f64)> = report
            .history
            .iter()
            .map(|p| (p.t_s, p.s_v[i] - p.s_v_std[i]))
            .collect();
        let finite = |v: &[(f64, f64)]| {
            v.iter()
                .map(|p| p.1)
                .filter(|y| y.is_finite() && *y > 0.0)
                .collect::<Vec<_>>()
        };
        let mut ys = finite(&est);
        ys.extend(finite(&hi));
        let y_min = ys.iter().copied().fold(f64::INFINITY, f64::min);
        let y_max = ys.iter().copied().fold(0.0, f64::max);
        let mut series = vec![
            Series {
                label: "Ŝ_v".into(),
                points: est,
                style: LineStyle::Solid(0),
            },
            Series {
                label: "± σ".into(),
                points: hi,
                style: LineStyle::Dashed(0),
            },
            Series {
                label: "± σ".into(),
                points: lo,
                style: LineStyle::Dashed(0),
            },
        ];
        if let Some(t) = truth {
            let (t0, t1) = (report.history[0].t_s, report.history[report.history.len() - 1].t_s);
            series.push(Series {
                label: "truth".into(),
                points: vec![(t0, t[i]), (t1, t[i])],
                style: LineStyle::Solid(2),
            });
        }
        if y_min.is_finite() && y_max > 0.0 {
            for w in &report.write_marks {
                let style = if w.confirmed {
                    LineStyle::Solid(3)
                } else {
                    LineStyle::Dashed(3)
                };
                let label = if w.confirmed {
                    "write (confirmed)"
                } else {
                    "write (not confirmed)"
                };
                series.push(Series {
                    label: label.into(),
                    points: vec![(w.t_s, y_min), (w.t_s, y_max)],
                    style,
                });
            }
        }
        panels.push(Panel {
            title: format!("Ŝ_v, body axis {axis}"),
            x_label: "time since start (s)".into(),
            y_label: "S_v (m²/s³)".into(),
            log_y: true,
            series,
            legend: i == 0,
            ..Panel::default()
        });
    }
    crate::plot::draw_png(path, &panels, 1000, 320)
}
