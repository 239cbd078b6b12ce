//! Whole-program behaviour of `vrwcal simulate` and `vrwcal estimate`.

#[path = "common/figure.rs"]
mod figure;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn vrwcal(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_vrwcal"))
        .args(args)
        .output()
        .expect("the binary runs")
}

fn seed_config() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("config/seed.toml")
}

fn json(out: &Output) -> serde_json::Value {
    assert!(out.status.success(), "failed: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("stdout is one JSON object")
}

#[test]
fn simulate_writes_figures_and_a_deterministic_summary() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("sim");
    let csv = dir.path().join("run0.csv");
    let config = seed_config();
    let args = [
        "simulate",
        "--config",
        config.to_str().unwrap(),
        "--runs",
        "3",
        "--steps",
        "400",
        "--seed",
        "4",
        "--json",
        "--out",
        out.to_str().unwrap(),
        "--export-csv",
        csv.to_str().unwrap(),
    ];
    let first = json(&vrwcal(&args));
    let second = json(&vrwcal(&args));
    assert_eq!(first["final"], second["final"], "same seed, same result");
    assert_eq!(first["method"], "cm");
    assert_eq!(first["runs"], 3);
    assert_eq!(first["final"].as_array().unwrap().len(), 3);
    assert_eq!(first["truth"]["x"], 1e-6);
    for key in ["rel_error_mean", "rel_error_std", "inside_3sigma_by_axis"] {
        assert!(first[key]["x"].is_f64() && first[key]["y"].is_f64(), "{key}");
    }
    // The pooled fraction lies between the strictest reading (every state at once) and the
    // per-state ones it averages.
    let pooled = first["inside_3sigma"].as_f64().unwrap();
    let all = first["inside_3sigma_all_states"].as_f64().unwrap();
    let by_state: Vec<f64> = first["inside_3sigma_by_state"]
        .as_object()
        .unwrap()
        .values()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert_eq!(by_state.len(), 6);
    assert!((pooled - by_state.iter().sum::<f64>() / 6.0).abs() < 1e-12);
    assert!(all <= by_state.iter().copied().fold(1.0, f64::min) && all > 0.0);
    // Each figure is two panels (one per axis) with the runs' curves drawn: decoded and looked
    // at, not sized (thresholds in tests/common/figure.rs).
    for file in [
        "position_error.png",
        "velocity_error.png",
        "bias_error.png",
        "s_v_error.png",
    ] {
        figure::assert_drawn(&out.join(file), 2, 0.02);
    }
    let trajectories = std::fs::read_to_string(out.join("s_v_runs.csv")).unwrap();
    assert!(trajectories.starts_with("run,step,s_v_x_m2s3,s_v_y_m2s3,s_v_std_x_m2s3,s_v_std_y_m2s3\n"));
    assert_eq!(trajectories.lines().count(), 1 + 3 * 400);

    // The exported run, estimated from its CSV, gives the first run's final estimate.
    let est = json(&vrwcal(&[
        "estimate",
        "--input",
        csv.to_str().unwrap(),
        "--config",
        seed_config().to_str().unwrap(),
        "--json",
    ]));
    assert_eq!(est["samples"], 400);
    for axis in ["x", "y"] {
        let a = est["s_v"][axis].as_f64().unwrap();
        let b = first["final"][0][axis].as_f64().unwrap();
        assert!((a / b - 1.0).abs() < 1e-9, "{axis}: {a} vs {b}");
        assert!(est["s_v_std"][axis].as_f64().unwrap() > 0.0);
    }
}

fn estimate_error(csv_text: &str) -> String {
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("bad.csv");
    std::fs::write(&csv, csv_text).unwrap();
    let out = vrwcal(&[
        "estimate",
        "--input",
        csv.to_str().unwrap(),
        "--config",
        seed_config().to_str().unwrap(),
    ]);
    assert!(!out.status.success(), "a bad file must fail");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

const HEADER: &str = "t,dv_x,dv_y,z_px,z_vx,z_py,z_vy\n";
const ROW0: &str = "0,0,0,0,0,0,0\n";

#[test]
fn bad_csv_rows_are_errors_naming_the_line() {
    let msg = estimate_error(&format!("{HEADER}{ROW0}0.1,0,0,0,0,0\n"));
    assert!(
        msg.contains("bad.csv:3") && msg.contains("6 columns, expected 7"),
        "{msg}"
    );
    let msg = estimate_error(&format!("{HEADER}{ROW0}0.1,0,zero,0,0,0,0\n"));
    assert!(msg.contains("bad.csv:3") && msg.contains("not a number"), "{msg}");
    let msg = estimate_error(&format!("{HEADER}{ROW0}0.1,0,0,NaN,0,0,0\n"));
    assert!(msg.contains("bad.csv:3") && msg.contains("finite"), "{msg}");
    let msg = estimate_error(&format!("{HEADER}{ROW0}0.1,0,0,0,0,0,0\n0.1,0,0,0,0,0,0\n"));
    assert!(msg.contains("bad.csv:4") && msg.contains("does not increase"), "{msg}");
    let msg = estimate_error("t,dv_x,z_px\n0,0,0\n");
    assert!(
        msg.contains("bad.csv:1") && msg.contains("expected `t,dv_x,dv_y"),
        "{msg}"
    );
    let msg = estimate_error(&format!("{HEADER}{ROW0}"));
    assert!(msg.contains("at least 4"), "{msg}");
}

#[test]
fn config_errors_name_the_file_and_the_key() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("typo.toml");
    let text = std::fs::read_to_string(seed_config())
        .unwrap()
        .replace("[truth]", "[truth]\ns_v = 1");
    std::fs::write(&cfg, text).unwrap();
    let out = vrwcal(&[
        "simulate",
        "--config",
        cfg.to_str().unwrap(),
        "--steps",
        "100",
        "--runs",
        "1",
    ]);
    assert!(!out.status.success());
    let msg = String::from_utf8_lossy(&out.stderr);
    assert!(msg.contains("typo.toml") && msg.contains("s_v"), "{msg}");

    let out = vrwcal(&["simulate", "--config", "/nonexistent/seed.toml"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/seed.toml"));
}

#[test]
fn accuracy_compares_every_method_with_the_bound() {
    let dir = tempfile::tempdir().unwrap();
    let config = seed_config();
    let out = json(&vrwcal(&[
        "accuracy",
        "--config",
        config.to_str().unwrap(),
        "--steps",
        "800",
        "--runs",
        &RUNS.to_string(),
        "--json",
        "--out",
        dir.path().to_str().unwrap(),
    ]));
    assert_eq!(out["runs"], RUNS);
    for axis in ["x", "y"] {
        let bound = out["crlb_rel_std"][axis].as_f64().unwrap();
        assert!(bound > 0.0 && bound < 1.0, "{axis}: bound {bound}");
        for method in ["cm", "ml"] {
            let m = &out["methods"][method];
            for key in ["rel_error_mean", "rel_error_std", "reported_rel_std"] {
                assert!(m[key][axis].as_f64().unwrap().is_finite(), "{method}.{key}.{axis}");
            }
        }
        // ml's spread s over the runs against the bound, both ways. For normal errors
        // (n−1)·s²/σ² is χ²(n−1), so at 99.9 % each way s/σ lies in [√(q₀.₀₀₁/(n−1)),
        // √(q₀.₉₉₉/(n−1))] = [0.665, 1.359] for n = 40 (`CHI2_39`). Below: no unbiased
        // estimator has σ under the bound, so s ≥ 0.665·bound. Above: ml is efficient up to the
        // short record's excess, σ ≤ `ML_EFFICIENCY`·bound, so s ≤ 1.3·1.359 = 1.77·bound; an
        // estimator 2× the bound fails, 10× far outside. (6 runs, as before, would allow
        // 1.3·2.03 = 2.6× the bound.) Its mean error is inside 3.29 standard errors of zero.
        let ml = out["methods"]["ml"]["rel_error_std"][axis].as_f64().unwrap();
        let ml_mean = out["methods"]["ml"]["rel_error_mean"][axis].as_f64().unwrap();
        let cm = out["methods"]["cm"]["rel_error_std"][axis].as_f64().unwrap();
        let dof = (RUNS - 1) as f64;
        let (lower, upper) = ((CHI2_39.0 / dof).sqrt(), ML_EFFICIENCY * (CHI2_39.1 / dof).sqrt());
        assert!(
            ml >= lower * bound && ml <= upper * bound,
            "{axis}: ml's spread {ml:.4} is {:.2}× the bound {bound:.4}, outside [{lower:.2}, {upper:.2}]× \
             for {RUNS} runs",
            ml / bound
        );
        let se = ML_EFFICIENCY * bound / (RUNS as f64).sqrt();
        assert!(
            ml_mean.abs() <= 3.29 * se,
            "{axis}: ml's mean relative error {ml_mean:+.4}, standard error {se:.4}"
        );
        assert!(cm > 3.0 * bound, "{axis}: cm {cm} vs bound {bound}");
    }
    // Two panels (x, y), each with the methods' and the bound's curves.
    figure::assert_drawn(&dir.path().join("accuracy.png"), 2, 0.02);
}

/// Monte Carlo runs of the accuracy test: 40 make the χ² interval of a spread [0.665, 1.359]×σ
/// (6 made it [0.205, 2.03]×σ) for about 0.6 s of simulation.
const RUNS: u64 = 40;
/// χ²(39) quantiles at 0.001 and 0.999 (scipy.stats.chi2.ppf(0.001, 39), .ppf(0.999, 39)).
const CHI2_39: (f64, f64) = (17.2616, 72.0547);
/// ml's σ over the bound allowed at 800 epochs. The bound is asymptotic and ml's measured excess
/// at this record length is 1.14–1.20× (300 runs, seeds 1000–1299, x and y; 1.04–1.08× at 1600
/// epochs and more); 1.3 leaves room for that measurement's own ±4 % and no more.
const ML_EFFICIENCY: f64 = 1.3;
