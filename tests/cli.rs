//! Whole-program behaviour of `vrwcal simulate` and `vrwcal estimate`.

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
    for file in [
        "position_error.png",
        "velocity_error.png",
        "bias_error.png",
        "s_v_error.png",
        "s_v_runs.csv",
    ] {
        let meta = std::fs::metadata(out.join(file)).unwrap_or_else(|_| panic!("{file} written"));
        assert!(meta.len() > 1000, "{file} is not empty");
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
        "6",
        "--json",
        "--out",
        dir.path().to_str().unwrap(),
    ]));
    assert_eq!(out["runs"], 6);
    for axis in ["x", "y"] {
        let bound = out["crlb_rel_std"][axis].as_f64().unwrap();
        assert!(bound > 0.0 && bound < 1.0, "{axis}: bound {bound}");
        for method in ["cm", "ml"] {
            let m = &out["methods"][method];
            for key in ["rel_error_mean", "rel_error_std", "reported_rel_std"] {
                assert!(m[key][axis].as_f64().unwrap().is_finite(), "{method}.{key}.{axis}");
            }
        }
        // No unbiased estimator beats the bound by more than the spread of a 6-run estimate of
        // a standard deviation allows: (n−1)·s²/σ² is χ²(5), whose 0.1 % quantile is 0.2102
        // (scipy.stats.chi2.ppf(0.001, 5)), so s/σ ≥ √(0.2102/5) = 0.205 at 99.9 % for an
        // estimator on the bound. The published method is far above it.
        const CHI2_5_Q001: f64 = 0.2102;
        let lower = (CHI2_5_Q001 / 5.0_f64).sqrt();
        let ml = out["methods"]["ml"]["rel_error_std"][axis].as_f64().unwrap();
        let cm = out["methods"]["cm"]["rel_error_std"][axis].as_f64().unwrap();
        assert!(ml > lower * bound, "{axis}: ml {ml} vs bound {bound}");
        assert!(cm > 3.0 * bound, "{axis}: cm {cm} vs bound {bound}");
    }
    assert!(std::fs::metadata(dir.path().join("accuracy.png")).unwrap().len() > 1000);
}
