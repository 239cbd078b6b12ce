//! One panel drawn with plotters: the chart and its caption, the mesh (grid, axes, tick marks,
//! tick labels and axis descriptions), bands, markers, series and the legend.
//!
//! Ticks and their labels come from [`axes`](super::axes) through [`Ticked`](super::axes::Ticked)
//! coordinates; plotters places and draws them. Text is measured and drawn by the figure
//! backend (see [`backend`](super::backend)), which is why the label areas can be sized here
//! from the real widths of the labels.

use std::collections::HashSet;

use plotters::coord::Shift;
use plotters::coord::ranged1d::ValueFormatter;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::backend::FigureBackend;
use super::data::{Prepared, Sizes};
use super::text::typeface;
use super::{FONT_FAMILY, LineStyle, Panel, palette};

/// Opacity of [`LineStyle::Thin`] lines.
const THIN_ALPHA: f64 = 0.35;
/// Opacity of the tint of a [`Band`](super::Band).
const BAND_ALPHA: f64 = 0.2;
/// Colour of the frame, axes and tick marks.
const AXIS_COLOR: RGBColor = RGBColor(90, 90, 90);
/// Colour of the grid lines at labelled ticks.
const BOLD_GRID: RGBColor = RGBColor(215, 215, 215);
/// Colour of the grid lines between labelled ticks.
const LIGHT_GRID: RGBColor = RGBColor(240, 240, 240);
/// Colour of all text.
const TEXT_COLOR: RGBColor = RGBColor(20, 20, 20);
/// Colour of the legend's border.
const LEGEND_BORDER: RGBColor = RGBColor(175, 175, 175);

/// The error of a drawing operation on a panel.
pub(crate) type DrawError = DrawingAreaErrorKind<<FigureBackend<'static> as DrawingBackend>::ErrorType>;

/// A panel's drawing area.
pub(crate) type Area<'a> = DrawingArea<FigureBackend<'a>, Shift>;

/// Draws one panel into its area, with linear or logarithmic coordinates as it asks.
pub(crate) fn panel(area: &Area<'_>, panel: &Panel, prep: &Prepared, sizes: &Sizes) -> Result<(), DrawError> {
    let (x, y) = (&prep.x, &prep.y);
    match (x.log, y.log) {
        (false, false) => chart(area, panel, prep, sizes, x.linear(), y.linear()),
        (false, true) => chart(area, panel, prep, sizes, x.linear(), y.logarithmic()),
        (true, false) => chart(area, panel, prep, sizes, x.logarithmic(), y.linear()),
        (true, true) => chart(area, panel, prep, sizes, x.logarithmic(), y.logarithmic()),
    }
}

/// A font of the embedded family at a size, in the text colour.
fn font(size: f64) -> TextStyle<'static> {
    (FONT_FAMILY, size).into_font().color(&TEXT_COLOR)
}

/// Width and height of a text's layout box at a size (0 × 0 for an empty text).
fn text_box(text: &str, size: f64) -> (i32, i32) {
    match typeface() {
        Some(face) if !text.is_empty() => {
            let (w, h) = face.box_size(text, size);
            (w as i32, h as i32)
        }
        _ => (0, 0),
    }
}

/// Draws a panel with the given axis coordinates.
fn chart<X, Y>(area: &Area<'_>, panel: &Panel, prep: &Prepared, sizes: &Sizes, x: X, y: Y) -> Result<(), DrawError>
where
    X: Ranged<ValueType = f64> + ValueFormatter<f64>,
    Y: Ranged<ValueType = f64> + ValueFormatter<f64>,
{
    let m = sizes.margin as i32;
    let tick_len = sizes.tick_len as i32;
    let gap = (sizes.tick * 0.4).round() as i32;
    // Plotters puts the tick labels twice the tick length off the axis and the axis
    // description at the far edge of the label area; room for descenders below it.
    let label_dist = 2 * tick_len;
    let widest_y = prep
        .y
        .bold
        .iter()
        .map(|v| text_box(&prep.y.label(*v), sizes.tick).0)
        .max();
    let desc_room = |label: &str| {
        if label.is_empty() {
            0
        } else {
            gap + text_box(label, sizes.desc).1 + (sizes.desc * 0.15).round() as i32
        }
    };
    let x_area = label_dist + text_box("0", sizes.tick).1 + desc_room(&panel.x_label);
    let y_area = label_dist + widest_y.unwrap_or(0) + gap + desc_room(&panel.y_label);

    // Room for the title, drawn once the plot is placed: centred on the plot, where plotters'
    // caption would centre it on the panel.
    let title_h = if panel.title.is_empty() {
        0
    } else {
        (sizes.title * 1.25).round() as i32
    };
    let mut chart = ChartBuilder::on(area)
        .margin(m as u32)
        .margin_top((m + title_h) as u32)
        .margin_right((2 * m) as u32)
        .x_label_area_size(x_area as u32)
        .y_label_area_size(y_area as u32)
        .build_cartesian_2d(x, y)?;

    let x_label = |v: &f64| prep.x.label(*v);
    let y_label = |v: &f64| prep.y.label(*v);
    let mut mesh = chart.configure_mesh();
    mesh.bold_line_style(BOLD_GRID.stroke_width(1))
        .light_line_style(LIGHT_GRID.stroke_width(1))
        .axis_style(AXIS_COLOR.stroke_width(1))
        .set_all_tick_mark_size(tick_len)
        .x_label_formatter(&x_label)
        .y_label_formatter(&y_label)
        .label_style(font(sizes.tick))
        .axis_desc_style(font(sizes.desc));
    if !panel.x_label.is_empty() {
        mesh.x_desc(&panel.x_label);
    }
    if !panel.y_label.is_empty() {
        mesh.y_desc(&panel.y_label);
    }
    mesh.draw()?;

    let (y_lo, y_hi) = (prep.y.lo, prep.y.hi);
    for (band, points) in panel.bands.iter().zip(&prep.bands) {
        let outline: Vec<(f64, f64)> = points
            .iter()
            .map(|p| (p.0, p.2))
            .chain(points.iter().rev().map(|p| (p.0, p.1)))
            .collect();
        if points.len() >= 2 {
            let tint = palette(band.color).mix(BAND_ALPHA).filled();
            chart.draw_series(std::iter::once(Polygon::new(outline, tint)))?;
        }
    }
    for (marker, x) in panel.markers.iter().zip(&prep.markers) {
        if let Some(x) = *x {
            draw_line(&mut chart, &[(x, y_lo), (x, y_hi)], marker.style, sizes)?;
        }
    }
    for (series, points) in panel.series.iter().zip(&prep.series) {
        draw_line(&mut chart, points, series.style, sizes)?;
    }

    // The mesh draws the left axis on the plot's first column and the bottom axis just below
    // its last row; close the frame above and to the right.
    let plot = chart.plotting_area().strip_coord_spec();
    let (w, h) = plot.dim_in_pixel();
    plot.draw(&Rectangle::new(
        [(0, -1), (w as i32, h as i32)],
        AXIS_COLOR.stroke_width(1),
    ))?;
    if !panel.title.is_empty() {
        let centre = plot.get_base_pixel().0 - area.get_base_pixel().0 + w as i32 / 2;
        let style = font(sizes.title).pos(Pos::new(HPos::Center, VPos::Center));
        area.draw(&Text::new(panel.title.as_str(), (centre, m + title_h / 2), style))?;
    }

    if panel.legend {
        legend(&mut chart, panel, sizes)?;
    }
    Ok(())
}

/// Draws a line in data coordinates in a style: a dot if it has a single point.
fn draw_line<X, Y>(
    chart: &mut ChartContext<'_, FigureBackend<'_>, Cartesian2d<X, Y>>,
    points: &[(f64, f64)],
    style: LineStyle,
    sizes: &Sizes,
) -> Result<(), DrawError>
where
    X: Ranged<ValueType = f64>,
    Y: Ranged<ValueType = f64>,
{
    let color = style.color();
    let points_iter = points.iter().copied();
    match (style, points) {
        (_, []) => {}
        (_, [point]) => {
            chart.draw_series(std::iter::once(Circle::new(*point, sizes.line.max(2), color.filled())))?;
        }
        (LineStyle::Solid(_), _) => {
            chart.draw_series(LineSeries::new(points_iter, color.stroke_width(sizes.line)))?;
        }
        (LineStyle::Thin(_), _) => {
            chart.draw_series(LineSeries::new(points_iter, color.mix(THIN_ALPHA).stroke_width(1)))?;
        }
        (LineStyle::Dashed(_), _) => {
            let dashed = DashedLineSeries::new(points_iter, sizes.dash, sizes.gap, color.stroke_width(sizes.line));
            chart.draw_series(dashed)?;
        }
    }
    Ok(())
}

/// What the legend shows next to a label.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
enum Mark {
    /// A short line in a style.
    Line(LineStyle),
    /// A tinted box of a palette colour.
    Band(usize),
}

/// The legend entries of a panel, in order: series, bands, markers; one per label and mark.
fn legend_entries(panel: &Panel) -> Vec<(&str, Mark)> {
    let series = panel.series.iter().map(|s| (s.label.as_str(), Mark::Line(s.style)));
    let bands = panel
        .bands
        .iter()
        .map(|b| (b.label.as_str(), Mark::Band(b.color % super::PALETTE.len())));
    let markers = panel.markers.iter().map(|m| (m.label.as_str(), Mark::Line(m.style)));
    let mut seen = HashSet::new();
    series
        .chain(bands)
        .chain(markers)
        .filter(|entry| !entry.0.is_empty() && seen.insert(*entry))
        .collect()
}

/// Draws the legend with plotters' series labels, in the top-right corner of the plot.
///
/// Entries are attached to empty series so that their order and de-duplication are the
/// panel's, not the drawing order's.
fn legend<'a, X, Y>(
    chart: &mut ChartContext<'a, FigureBackend<'a>, Cartesian2d<X, Y>>,
    panel: &Panel,
    sizes: &Sizes,
) -> Result<(), DrawError>
where
    X: Ranged<ValueType = f64>,
    Y: Ranged<ValueType = f64>,
{
    let entries = legend_entries(panel);
    if entries.is_empty() {
        return Ok(());
    }
    let fs = sizes.legend;
    let pad = (fs * 0.6).round() as i32;
    let sample = (fs * 2.0).round() as i32;
    let line = sizes.line;
    let (dash, gap) = (
        sizes.dash.min(sample as u32 / 3).max(1),
        sizes.gap.min(sample as u32 / 4).max(1),
    );
    let box_half = (fs * 0.3).round() as i32;
    let mut widest = 0;
    for &(label, mark) in &entries {
        widest = widest.max(text_box(label, fs).0);
        let anno = chart.draw_series(std::iter::empty::<Circle<(f64, f64), u32>>())?;
        anno.label(label).legend(move |(x, y)| {
            let (x0, x1) = (x, x + sample);
            match mark {
                // A thin line at its real opacity is hard to see in a legend.
                Mark::Line(LineStyle::Thin(i)) => PathElement::new(vec![(x0, y), (x1, y)], palette(i)).into_dyn(),
                Mark::Line(style @ LineStyle::Solid(_)) => {
                    PathElement::new(vec![(x0, y), (x1, y)], style.color().stroke_width(line)).into_dyn()
                }
                Mark::Line(style @ LineStyle::Dashed(_)) => {
                    DashedPathElement::new(vec![(x0, y), (x1, y)], dash, gap, style.color().stroke_width(line))
                        .into_dyn()
                }
                Mark::Band(i) => Rectangle::new(
                    [(x0, y - box_half), (x1, y + box_half)],
                    palette(i).mix(BAND_ALPHA * 2.0).filled(),
                )
                .into_dyn(),
            }
        });
    }
    let inset = sizes.margin as i32;
    let plot_width = chart.plotting_area().dim_in_pixel().0 as i32;
    let width = widest + sample + 3 * pad;
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::Coordinate(plot_width - inset - width, inset))
        .margin(pad as u32)
        .legend_area_size((sample + pad) as u32)
        .label_font(font(fs))
        .background_style(WHITE.mix(0.9))
        .border_style(LEGEND_BORDER)
        .draw()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plot::{Band, Series, VerticalMarker};

    #[test]
    fn legend_has_one_entry_per_label_and_mark_in_panel_order() {
        let series = |label: &str, style| Series {
            label: label.into(),
            points: vec![],
            style,
        };
        let panel = Panel {
            series: vec![
                series("run", LineStyle::Thin(0)),
                series("run", LineStyle::Thin(0)),
                series("", LineStyle::Solid(1)),
                series("±3σ", LineStyle::Dashed(3)),
                series("±3σ", LineStyle::Dashed(3)),
            ],
            bands: vec![Band {
                label: "±σ".into(),
                points: vec![],
                color: 8, // the same colour as 0
            }],
            markers: vec![
                VerticalMarker {
                    label: "write".into(),
                    x: 1.0,
                    style: LineStyle::Dashed(7),
                },
                VerticalMarker {
                    label: "write".into(),
                    x: 2.0,
                    style: LineStyle::Dashed(7),
                },
            ],
            ..Panel::default()
        };
        let entries = legend_entries(&panel);
        assert_eq!(
            entries,
            vec![
                ("run", Mark::Line(LineStyle::Thin(0))),
                ("±3σ", Mark::Line(LineStyle::Dashed(3))),
                ("±σ", Mark::Band(0)),
                ("write", Mark::Line(LineStyle::Dashed(7))),
            ]
        );
    }
}
