//! The covariance-matching estimate agrees with an independent numpy implementation
//! (tests/fixtures/cm_oracle/cm_oracle.py, run on data its own simulator produced).

use std::path::{Path, PathBuf};

use vrwcal::config::Scenario;
use vrwcal::estimators::VrwEstimator;
use vrwcal::estimators::cm::CovarianceMatching;

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/cm_oracle")
        .join(name)
}

fn expected(name: &str) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(fixture(name)).unwrap()).unwrap()
}

fn check(csv: &str, json: &str) {
    let path = fixture("scenario.toml");
    let cfg = Scenario::load(&path).unwrap().check::<2>(&path).unwrap();
    let data = vrwcal::csvio::read::<2>(&fixture(csv), &cfg.axes).unwrap();
    let mut cm = CovarianceMatching::<6, 2>::new(&cfg.setup());
    data.feed(&cfg, &mut cm, |_, _| {}).unwrap();
    let exp = expected(json);
    assert_eq!(exp["samples"].as_u64().unwrap() as usize, data.len());
    let (_, z_count) = cm.sample_covariance();
    assert_eq!(z_count, exp["z_count"].as_u64().unwrap());
    let raw = cm.raw_estimate().unwrap();
    for (j, axis) in ["x", "y"].iter().enumerate() {
        let want = exp["s_v_raw"][axis].as_f64().unwrap();
        let rel = (raw[j] / want - 1.0).abs();
        assert!(
            rel < 1e-6,
            "{csv} axis {axis}: rust {:e} vs numpy {want:e} (rel {rel:e})",
            raw[j]
        );
        // Positive raw estimates are what the filter uses and what `estimate` reports.
        assert_eq!(cm.s_v()[j].s_v_m2s3, raw[j]);
    }
}

#[test]
fn agrees_with_numpy_on_published_truth() {
    check("run_a.csv", "run_a_expected.json");
}

#[test]
fn agrees_with_numpy_on_unequal_axes() {
    check("run_b.csv", "run_b_expected.json");
}
