//! The overlapping Allan deviation against the `allantools` package (an independent
//! implementation), on the committed series that sitl/parity/allan_oracle.py wrote with it.

use vrwcal::allan::{fit_white_noise, overlapping_adev};

#[test]
fn overlapping_adev_matches_allantools_on_the_committed_series() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/allan");
    let series: Vec<f64> = std::fs::read_to_string(dir.join("series.txt"))
        .unwrap()
        .lines()
        .map(|l| l.parse().unwrap())
        .collect();
    let oracle: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("allantools_oadev.json")).unwrap()).unwrap();
    let rate = oracle["rate_hz"].as_f64().unwrap();
    let m: Vec<usize> = oracle["m"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as usize)
        .collect();
    let ours = overlapping_adev(&series, rate, &m).unwrap();
    let theirs = oracle["adev"].as_array().unwrap();
    assert_eq!(ours.len(), theirs.len());
    for (p, a) in ours.iter().zip(theirs) {
        let a = a.as_f64().unwrap();
        assert!(
            (p.adev / a - 1.0).abs() < 1e-9,
            "m {}: {} vs allantools {a}",
            p.m,
            p.adev
        );
    }
    // And the white-noise line read at 1 s lands on the simulated S_v within its error.
    let fit = fit_white_noise(&ours).unwrap();
    let s_v = oracle["s_v"].as_f64().unwrap();
    assert!(
        (fit.s_v_m2s3 / s_v - 1.0).abs() < 2.0 * 3.0 * fit.n_rel_std,
        "{fit:?} vs {s_v}"
    );
}
