//! The covariance-matching estimate and its standard error agree with an independent numpy
//! implementation (tests/fixtures/cm_oracle/cm_oracle.py, run on data its own simulator
//! produced): position-and-velocity feedback (stack p = 2), position only (p = 3), fixed and
//! jittered feedback intervals. The commands that made the fixtures are in the oracle's README.

use std::path::{Path, PathBuf};

use vrwcal::config::Scenario;
use vrwcal::estimators::VrwEstimator;
use vrwcal::estimators::cm::CovarianceMatching;

/// Agreement required with the oracle. The README measured how much the oracle's own result
/// moves when its linear algebra is done differently (SVD pinv, normal equations, exact
/// rationals, `fsum`): at most 2.5e-13 relative, so 1e-9 leaves four orders of margin while still
/// failing on any difference of model or formula.
const RTOL: f64 = 1e-9;

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/cm_oracle")
        .join(name)
}

fn expected(name: &str) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(fixture(name)).unwrap()).unwrap()
}

fn assert_close(what: &str, rust: f64, numpy: f64) {
    let rel = (rust / numpy - 1.0).abs();
    assert!(rel < RTOL, "{what}: rust {rust:e} vs numpy {numpy:e} (rel {rel:e})");
}

/// Feeds `csv` under `scenario` and compares the raw estimate, its standard error, the stack
/// depth and the number of 𝒵 with the oracle's `json`.
fn check(scenario: &str, csv: &str, json: &str) {
    let path = fixture(scenario);
    let cfg = Scenario::load(&path).unwrap().check::<2>(&path).unwrap();
    let data = vrwcal::csvio::read::<2>(&fixture(csv), &cfg.axes).unwrap();
    let mut cm = CovarianceMatching::<6, 2>::new(&cfg.setup());
    data.feed(&cfg, &mut cm, |_, _| {}).unwrap();
    let exp = expected(json);
    assert_eq!(exp["samples"].as_u64().unwrap() as usize, data.len());
    assert_eq!(cm.stack_depth(), Some(exp["stack_depth"].as_u64().unwrap() as usize));
    let (_, z_count) = cm.sample_covariance();
    assert_eq!(z_count, exp["z_count"].as_u64().unwrap());
    let raw = cm.raw_estimate().unwrap();
    let reported = cm.s_v();
    for (j, axis) in ["x", "y"].iter().enumerate() {
        assert_close(
            &format!("{csv} axis {axis} S_v"),
            raw[j],
            exp["s_v_raw"][axis].as_f64().unwrap(),
        );
        assert_close(
            &format!("{csv} axis {axis} standard error"),
            reported[j].std_m2s3,
            exp["s_v_std"][axis].as_f64().unwrap(),
        );
        // Positive raw estimates are what the filter uses and what `estimate` reports.
        assert!(
            raw[j] > 0.0,
            "{csv} axis {axis}: the fixtures were chosen with positive estimates"
        );
        assert_eq!(reported[j].s_v_m2s3, raw[j]);
    }
}

#[test]
fn agrees_with_numpy_on_published_truth() {
    check("scenario.toml", "run_a.csv", "run_a_expected.json");
}

#[test]
fn agrees_with_numpy_on_unequal_axes() {
    check("scenario.toml", "run_b.csv", "run_b_expected.json");
}

#[test]
fn agrees_with_numpy_on_position_only_feedback() {
    check("scenario_pos.toml", "run_c.csv", "run_c_expected.json");
}

#[test]
fn agrees_with_numpy_on_jittered_intervals() {
    check("scenario.toml", "run_d.csv", "run_d_expected.json");
}

#[test]
fn agrees_with_numpy_on_jittered_position_only_feedback() {
    check("scenario_pos.toml", "run_e.csv", "run_e_expected.json");
}
