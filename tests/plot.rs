//! Tests of `vrwcal::plot`: the PNG it writes (signature, IHDR size, not blank) for the
//! published figures, and its errors.

use std::path::Path;

use vrwcal::plot::{LineStyle, Panel, PlotError, Series, draw_png};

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
