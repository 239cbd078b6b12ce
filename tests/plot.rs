//! Tests of `vrwcal::plot`: the PNG it writes (signature, IHDR size, not blank) for the
//! published figures, where its lines, dashes, bands and markers land (the PNG decoded by the
//! `png` crate), and its errors.

use std::path::Path;

use vrwcal::plot::{Band, LineStyle, PALETTE, Panel, PlotError, Series, VerticalMarker, draw_png};

/// A small deterministic generator of standard normal samples (xorshift + Box–Muller).
struct Noise(u64);

impl Noise {
    fn uniform(&mut self) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        ((self.0 >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }

    fn normal(&mut self) -> f64 {
        let (u, v) = (self.uniform(), self.uniform());
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }
}

/// The three published figures as panels: x position error with ±3σ, the S_v estimation error
/// of 20 Monte Carlo runs of 50 000 steps, and the accuracy of each method on log–log axes.
fn published_figures() -> Vec<Panel> {
    let mut noise = Noise(0x9e37_79b9_7f4a_7c15);
    let steps = 50_000;
    let dt = 0.01;
    let sigma = |t: f64| 0.05 + 0.25 * (1.0 - (-t / 120.0).exp());
    let error: Vec<(f64, f64)> = (0..steps)
        .map(|k| {
            let t = k as f64 * dt;
            (t, sigma(t) * noise.normal())
        })
        .collect();
    let bound = |sign: f64| -> Vec<(f64, f64)> {
        (0..steps)
            .step_by(50)
            .map(|k| {
                let t = k as f64 * dt;
                (t, sign * 3.0 * sigma(t))
            })
            .collect()
    };
    let position = Panel {
        title: "x position error".into(),
        x_label: "time [s]".into(),
        y_label: "error [m]".into(),
        series: vec![
            Series {
                label: "x error".into(),
                points: error,
                style: LineStyle::Solid(0),
            },
            Series {
                label: "±3σ".into(),
                points: bound(1.0),
                style: LineStyle::Dashed(3),
            },
            Series {
                label: "±3σ".into(),
                points: bound(-1.0),
                style: LineStyle::Dashed(3),
            },
        ],
        legend: true,
        ..Panel::default()
    };

    let s_true = 2.5e-6;
    let mut runs: Vec<Series> = (0..20)
        .map(|run| {
            let mut estimate = s_true * (0.2 + 0.1 * run as f64);
            let points = (0..steps)
                .map(|k| {
                    let t = (k + 1) as f64 * dt;
                    let gain = 1.0 / (1.0 + t);
                    estimate +=
                        gain * (s_true - estimate) * dt * 5.0 + s_true * 0.02 * noise.normal() / (1.0 + t).sqrt();
                    (t, estimate - s_true)
                })
                .collect();
            Series {
                label: "Monte Carlo runs".into(),
                points,
                style: LineStyle::Thin(0),
            }
        })
        .collect();
    runs.push(Series {
        label: "zero".into(),
        points: vec![(dt, 0.0), (steps as f64 * dt, 0.0)],
        style: LineStyle::Solid(7),
    });
    let s_v = Panel {
        title: "S_v estimation error of 20 Monte Carlo runs".into(),
        x_label: "time [s]".into(),
        y_label: "S_v error [m²/s³]".into(),
        series: runs,
        legend: true,
        ..Panel::default()
    };

    let n: Vec<f64> = (0..=8).map(|i| 10f64 * 10f64.powf(i as f64 * 0.5)).collect();
    let method = |label: &str, c: f64, style| Series {
        label: label.into(),
        points: n.iter().map(|&n| (n, c / n.sqrt())).collect(),
        style,
    };
    let accuracy = Panel {
        title: "accuracy of the S_v estimate".into(),
        x_label: "number of steps".into(),
        y_label: "std of relative error".into(),
        log_x: true,
        log_y: true,
        series: vec![
            method("covariance matching", 3.1, LineStyle::Solid(0)),
            method("maximum likelihood", 1.9, LineStyle::Solid(1)),
            method("bound", 2f64.sqrt(), LineStyle::Dashed(7)),
        ],
        legend: true,
        ..Panel::default()
    };
    vec![position, s_v, accuracy]
}

/// The (width, height) in the IHDR chunk of a PNG file, after checking the PNG signature.
fn png_size(bytes: &[u8]) -> (u32, u32) {
    assert!(bytes.len() > 24, "file too short for a PNG: {} bytes", bytes.len());
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "not a PNG signature");
    assert_eq!(&bytes[8..12], &[0, 0, 0, 13], "IHDR length");
    assert_eq!(&bytes[12..16], b"IHDR", "first chunk is not IHDR");
    let be = |b: &[u8]| u32::from_be_bytes([b[0], b[1], b[2], b[3]]);
    (be(&bytes[16..20]), be(&bytes[20..24]))
}

/// Panels with a single point each: valid but nearly empty charts.
fn minimal_panels(count: usize) -> Vec<Panel> {
    (0..count)
        .map(|i| Panel {
            title: format!("minimal {i}"),
            series: vec![Series {
                label: String::new(),
                points: vec![(1.0, 1.0)],
                style: LineStyle::Solid(0),
            }],
            ..Panel::default()
        })
        .collect()
}

#[test]
fn three_panel_figure_is_a_png_of_the_requested_size_and_not_blank() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("figures.png");
    let panels = published_figures();
    draw_png(&path, &panels, 1200, 400).expect("the figures draw");
    let bytes = std::fs::read(&path).expect("the PNG exists");
    assert_eq!(png_size(&bytes), (1200, 1200));

    let minimal = dir.path().join("minimal.png");
    draw_png(&minimal, &minimal_panels(3), 1200, 400).expect("minimal panels draw");
    let minimal_bytes = std::fs::read(&minimal).expect("the minimal PNG exists");
    assert_eq!(png_size(&minimal_bytes), (1200, 1200));
    assert!(
        bytes.len() > 50_000 && bytes.len() > 2 * minimal_bytes.len(),
        "figure {} bytes, minimal {} bytes: the figure looks blank",
        bytes.len(),
        minimal_bytes.len()
    );
    // No temporary file is left beside the figures.
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .expect("read dir")
        .map(|e| e.expect("entry").file_name())
        .collect();
    assert_eq!(names.len(), 2, "{names:?}");

    // Keep a copy to look at: target/tmp/plot_sample.png.
    let sample = Path::new(env!("CARGO_TARGET_TMPDIR")).join("plot_sample.png");
    std::fs::copy(&path, &sample).expect("copy the sample");
}

#[test]
fn panels_without_drawable_points_are_errors_and_write_nothing() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("bad.png");
    let nan_only = Panel {
        title: "nothing finite".into(),
        series: vec![Series {
            label: "nan".into(),
            points: vec![(f64::NAN, 1.0), (1.0, f64::INFINITY), (2.0, f64::NAN)],
            style: LineStyle::Solid(0),
        }],
        ..Panel::default()
    };
    let err = draw_png(&path, &[nan_only], 400, 300).expect_err("no finite point");
    assert!(
        matches!(&err, PlotError::EmptyPanel { title } if title == "nothing finite"),
        "{err:?}"
    );
    let no_series = Panel {
        title: "no series".into(),
        ..Panel::default()
    };
    let err = draw_png(&path, &[no_series], 400, 300).expect_err("no series");
    assert!(matches!(err, PlotError::EmptyPanel { .. }), "{err:?}");

    let non_positive = Panel {
        title: "log of negatives".into(),
        log_y: true,
        series: vec![Series {
            label: String::new(),
            points: vec![(1.0, -1.0), (2.0, 0.0), (3.0, f64::NAN)],
            style: LineStyle::Solid(0),
        }],
        ..Panel::default()
    };
    // A good panel first: the bad one still stops the whole figure.
    let panels = [minimal_panels(1).remove(0), non_positive];
    let err = draw_png(&path, &panels, 400, 300).expect_err("nothing positive");
    assert!(
        matches!(&err, PlotError::NonPositiveOnLogAxis { title } if title == "log of negatives"),
        "{err:?}"
    );
    assert!(err.to_string().contains("log of negatives"), "{err}");
    assert!(!path.exists(), "a failed figure left a file");
}

#[test]
fn non_finite_and_non_positive_points_are_skipped() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("skips.png");
    let panel = Panel {
        title: "skips".into(),
        log_x: true,
        series: vec![Series {
            label: "some bad points".into(),
            points: vec![
                (0.0, 1.0),
                (1.0, 2.0),
                (f64::NAN, 3.0),
                (10.0, f64::NEG_INFINITY),
                (100.0, 4.0),
            ],
            style: LineStyle::Thin(2),
        }],
        legend: true,
        ..Panel::default()
    };
    draw_png(&path, &[panel], 640, 360).expect("the finite positive points draw");
    let bytes = std::fs::read(&path).expect("the PNG exists");
    assert_eq!(png_size(&bytes), (640, 360));
}

#[test]
fn io_and_draw_errors_name_the_path() {
    let dir = tempfile::tempdir().expect("tempdir");
    let missing = dir.path().join("no such folder").join("fig.png");
    let err = draw_png(&missing, &minimal_panels(1), 400, 300).expect_err("missing folder");
    assert!(matches!(err, PlotError::Io { .. }), "{err:?}");
    assert!(err.to_string().contains("no such folder"), "{err}");

    let path = dir.path().join("fig.png");
    let err = draw_png(&path, &[], 400, 300).expect_err("no panel");
    assert!(matches!(err, PlotError::Draw { .. }), "{err:?}");
    assert!(err.to_string().contains("fig.png"), "{err}");
    let err = draw_png(&path, &minimal_panels(1), 0, 300).expect_err("zero width");
    assert!(matches!(err, PlotError::Draw { .. }), "{err:?}");
    let err = draw_png(&path, &minimal_panels(2), 100_000, 100_000).expect_err("huge");
    assert!(matches!(err, PlotError::Draw { .. }), "{err:?}");
    assert!(!path.exists());
}

#[test]
fn any_file_name_works_and_an_existing_file_is_replaced() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("figure.out");
    std::fs::write(&path, b"old contents").expect("write");
    draw_png(&path, &minimal_panels(2), 300, 200).expect("draws");
    let bytes = std::fs::read(&path).expect("the PNG exists");
    assert_eq!(png_size(&bytes), (300, 400));
}

#[test]
fn tiny_and_huge_ranges_draw() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("ranges.png");
    let panel = |title: &str, points: Vec<(f64, f64)>, log_y| Panel {
        title: title.into(),
        log_y,
        series: vec![Series {
            label: title.into(),
            points,
            style: LineStyle::Dashed(4),
        }],
        legend: true,
        ..Panel::default()
    };
    let panels = [
        panel("tiny", vec![(0.0, 1e-9), (1.0, -3e-9), (2.0, 2e-9)], false),
        panel("huge", vec![(0.0, 1e9), (1.0, 3e9)], false),
        panel("constant", vec![(0.0, 7.0), (1.0, 7.0)], false),
        panel("narrow log", vec![(0.0, 3.1), (1.0, 3.9)], true),
        panel("wide log", vec![(0.0, 1e-12), (1.0, 1e12)], true),
        panel("one point", vec![(5.0, 5.0)], true),
    ];
    draw_png(&path, &panels, 500, 200).expect("all ranges draw");
    // Very small images draw too (text may overlap, but nothing fails).
    draw_png(&path, &panels[..2], 60, 40).expect("a tiny image draws");
    assert_eq!(png_size(&std::fs::read(&path).expect("PNG")), (60, 80));
}

/// A decoded RGB image.
struct Image {
    width: usize,
    height: usize,
    rgb: Vec<u8>,
}

impl Image {
    /// Decodes an 8-bit RGB PNG file.
    fn read(path: &Path) -> Image {
        let file = std::fs::File::open(path).expect("the PNG exists");
        let mut reader = png::Decoder::new(file).read_info().expect("a PNG header");
        let mut rgb = vec![0; reader.output_buffer_size()];
        let info = reader.next_frame(&mut rgb).expect("a PNG frame");
        assert_eq!(
            (info.color_type, info.bit_depth),
            (png::ColorType::Rgb, png::BitDepth::Eight)
        );
        rgb.truncate(info.buffer_size());
        Image {
            width: info.width as usize,
            height: info.height as usize,
            rgb,
        }
    }

    fn pixel(&self, x: usize, y: usize) -> (u8, u8, u8) {
        let i = 3 * (y * self.width + x);
        (self.rgb[i], self.rgb[i + 1], self.rgb[i + 2])
    }

    /// Whether a pixel has (about) a colour.
    fn is(&self, x: usize, y: usize, (r, g, b): (u8, u8, u8)) -> bool {
        let (pr, pg, pb) = self.pixel(x, y);
        pr.abs_diff(r) <= 12 && pg.abs_diff(g) <= 12 && pb.abs_diff(b) <= 12
    }

    /// The plot area inside the frame: (left, top, right, bottom), inclusive, found as the
    /// longest horizontal and vertical runs of the frame colour.
    fn plot_area(&self, rows: std::ops::Range<usize>) -> (usize, usize, usize, usize) {
        const FRAME: (u8, u8, u8) = (90, 90, 90);
        let longest_run = |cells: &mut dyn Iterator<Item = bool>| -> (usize, usize) {
            let (mut best, mut start, mut run) = ((0, 0), 0, 0);
            for (i, on) in cells.enumerate() {
                if on {
                    if run == 0 {
                        start = i;
                    }
                    run += 1;
                    if run > best.1 - best.0 {
                        best = (start, start + run);
                    }
                } else {
                    run = 0;
                }
            }
            best
        };
        let mid_y = (rows.start + rows.end) / 2;
        let (mut top, mut bottom) = (usize::MAX, 0);
        let (left, right) = (0..self.width)
            .filter(|&x| {
                let (a, b) = longest_run(&mut rows.clone().map(|y| self.is(x, y, FRAME)));
                if b - a > (rows.end - rows.start) / 2 {
                    (top, bottom) = (rows.start + a, rows.start + b - 1);
                    true
                } else {
                    false
                }
            })
            .fold((usize::MAX, 0), |(l, r), x| (l.min(x), r.max(x)));
        assert!(
            left < right && top < bottom && self.is(left, mid_y, FRAME),
            "no frame found"
        );
        (left + 1, top + 1, right - 1, bottom - 1)
    }
}

/// The palette colour of an index.
fn palette(i: usize) -> (u8, u8, u8) {
    PALETTE[i % PALETTE.len()]
}

#[test]
fn dashed_lines_leave_gaps_and_solid_lines_do_not() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("dashes.png");
    let flat = |style| Panel {
        title: "flat".into(),
        series: vec![Series {
            label: String::new(),
            points: vec![(0.0, 0.0), (1.0, 0.0)],
            style,
        }],
        ..Panel::default()
    };
    // 1000 x 400 per panel is the reference size: dashes 9 px, gaps 6 px, lines 2 px.
    draw_png(
        &path,
        &[flat(LineStyle::Dashed(3)), flat(LineStyle::Solid(2))],
        1000,
        400,
    )
    .expect("draws");
    let image = Image::read(&path);
    assert_eq!((image.width, image.height), (1000, 800));
    for (panel, colour, dashed) in [(0, palette(3), true), (1, palette(2), false)] {
        let rows = panel * 400..(panel + 1) * 400;
        let (left, top, right, bottom) = image.plot_area(rows.clone());
        let covered: Vec<bool> = (left..=right)
            .map(|x| (top..=bottom).any(|y| image.is(x, y, colour)))
            .collect();
        let first = covered.iter().position(|&c| c).expect("the line is drawn");
        let last = covered.iter().rposition(|&c| c).expect("the line is drawn");
        let span = &covered[first..=last];
        let on = span.iter().filter(|&&c| c).count() as f64 / span.len() as f64;
        let gaps = span.windows(2).filter(|w| w[0] && !w[1]).count();
        // The line spans the data range: all but the 3 % margins on each side of the plot.
        let width = (right - left + 1) as f64;
        assert!(
            (span.len() as f64 / width - 1.0 / 1.06).abs() < 0.01,
            "span {} of {width}",
            span.len()
        );
        if dashed {
            // 9 px on, 6 px off, a gap every 15 px; a dash of length 9 inks 10 columns (both
            // ends) and the 2 px brush one more: 11 of 15 columns inked.
            assert!((on - 11.0 / 15.0).abs() < 0.03, "dashed line inked {on}");
            let expected_gaps = span.len() as f64 / 15.0;
            assert!(
                (gaps as f64 - expected_gaps).abs() <= 2.0,
                "{gaps} gaps, {expected_gaps} expected"
            );
        } else {
            assert_eq!((on, gaps), (1.0, 0), "a solid line has no gap");
        }
        // The line is at y = 0, the middle of the widened range -1..1, and 2 px thick.
        let rows_inked: Vec<usize> = (top..=bottom)
            .filter(|&y| {
                image.is(left + first + span.len() / 2 + 1, y, colour) || image.is(left + first + 2, y, colour)
            })
            .collect();
        let middle = (top + bottom) as f64 / 2.0;
        assert!(!rows_inked.is_empty() && rows_inked.len() <= 3, "{rows_inked:?}");
        assert!(
            rows_inked.iter().all(|&y| (y as f64 - middle).abs() <= 2.0),
            "{rows_inked:?} vs {middle}"
        );
    }
}

#[test]
fn bands_and_markers_land_where_their_data_is() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("band.png");
    // x from 0 to 10, y from 0 to 10: the range is 10.6 wide with its 3 % margins.
    let panel = Panel {
        title: "mean ± σ with a write".into(),
        x_label: "time (s)".into(),
        y_label: "Ŝ_v".into(),
        series: vec![Series {
            label: "mean".into(),
            points: vec![(0.0, 5.0), (10.0, 5.0)],
            style: LineStyle::Solid(0),
        }],
        bands: vec![Band {
            label: "±σ".into(),
            points: vec![(0.0, 0.0, 10.0), (5.0, 4.0, 6.0), (10.0, 0.0, 10.0)],
            color: 0,
        }],
        markers: vec![VerticalMarker {
            label: "written".into(),
            x: 2.5,
            style: LineStyle::Solid(3),
        }],
        legend: false,
        ..Panel::default()
    };
    draw_png(&path, &[panel], 1000, 400).expect("draws");
    // Keep a copy to look at: target/tmp/plot_band_sample.png.
    let sample = Path::new(env!("CARGO_TARGET_TMPDIR")).join("plot_band_sample.png");
    std::fs::copy(&path, &sample).expect("copy the sample");
    let image = Image::read(&path);
    let (left, top, right, bottom) = image.plot_area(0..400);
    let to_px = |x: f64, y: f64| {
        let fx = (x + 0.3) / 10.6;
        let fy = (y + 0.3) / 10.6;
        (
            (left as f64 + fx * (right - left) as f64).round() as usize,
            (bottom as f64 - fy * (bottom - top) as f64).round() as usize,
        )
    };
    // The marker: a red vertical line at x = 2.5 over the whole height.
    let (mx, _) = to_px(2.5, 0.0);
    let red_rows = (top..=bottom)
        .filter(|&y| (mx - 2..=mx + 2).any(|x| image.is(x, y, palette(3))))
        .count();
    assert!(
        red_rows as f64 > 0.95 * (bottom - top + 1) as f64,
        "{red_rows} red rows at x {mx}"
    );
    // The band: tinted (neither white nor grid grey nor the line's colour) inside, white
    // outside. At x = 5 it spans 4..6, at x = 1 it spans 0.8..9.2.
    let tinted = |x: usize, y: usize| {
        let (r, g, b) = image.pixel(x, y);
        b > r && b > g && r > 150 && r < 250
    };
    for (x, y, inside) in [
        (5.0, 5.5, true),
        (5.0, 4.5, true),
        (5.0, 7.0, false),
        (5.0, 3.0, false),
        (1.0, 9.0, true),
        (1.0, 1.0, true),
    ] {
        let (px, py) = to_px(x, y);
        assert_eq!(
            tinted(px, py),
            inside,
            "({x}, {y}) at pixel ({px}, {py}): {:?}",
            image.pixel(px, py)
        );
    }
    // The mean line on top of the band, at y = 5.
    let (px, py) = to_px(7.5, 5.0);
    assert!(
        (py - 2..=py + 2).any(|y| image.is(px, y, palette(0))),
        "no mean line at ({px}, {py})"
    );
}

#[test]
fn allan_style_log_log_panel_with_band_and_markers_draws() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("allan.png");
    let tau: Vec<f64> = (0..40).map(|i| 0.01 * 10f64.powf(f64::from(i) * 0.1)).collect();
    let adev = |t: f64| 1e-3 / t.sqrt();
    let panel = Panel {
        title: "Allan deviation".into(),
        x_label: "τ (s)".into(),
        y_label: "σ(τ) (m/s²)".into(),
        log_x: true,
        log_y: true,
        series: vec![Series {
            label: "σ(τ)".into(),
            points: tau.iter().map(|&t| (t, adev(t))).collect(),
            style: LineStyle::Solid(0),
        }],
        // The lower edge goes below zero at long τ: drawn at the bottom of the log axis.
        bands: vec![Band {
            label: "±1σ".into(),
            points: tau
                .iter()
                .map(|&t| (t, adev(t) * (1.0 - 0.1 * t), adev(t) * 1.5))
                .collect(),
            color: 0,
        }],
        markers: vec![VerticalMarker {
            label: "τ = 1 s".into(),
            x: 1.0,
            style: LineStyle::Dashed(7),
        }],
        legend: true,
    };
    draw_png(&path, &[panel], 800, 500).expect("the log-log panel draws");
    // Keep a copy to look at: target/tmp/plot_allan_sample.png.
    let sample = Path::new(env!("CARGO_TARGET_TMPDIR")).join("plot_allan_sample.png");
    std::fs::copy(&path, &sample).expect("copy the sample");
    let image = Image::read(&path);
    assert_eq!((image.width, image.height), (800, 500));
    // The dashed grey marker at τ = 1 s: 2 of the 3.9 decades (plus 3 % margins) of τ in from
    // the left; dashed, so inked over part of the plot height only.
    let (left, top, right, bottom) = image.plot_area(0..500);
    let decades = |v: f64| v.log10();
    let (lo, hi) = (tau[0], tau[39]);
    let margin = (decades(hi) - decades(lo)) * 0.03;
    let f = (decades(1.0) - (decades(lo) - margin)) / (decades(hi) - decades(lo) + 2.0 * margin);
    let mx = (left as f64 + f * (right - left) as f64).round() as usize;
    let grey_rows = (top..=bottom)
        .filter(|&y| (mx - 2..=mx + 2).any(|x| image.is(x, y, palette(7))))
        .count();
    let height = (bottom - top + 1) as f64;
    assert!(
        grey_rows as f64 > 0.4 * height && (grey_rows as f64) < 0.8 * height,
        "{grey_rows} of {height}: dashed"
    );
}
