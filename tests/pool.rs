//! `vrwcal replay --pool`: flights of one simulated vehicle (make_tlog.py, an independent
//! simulator with known truth) pooled into one estimate, and a vehicle whose noise stepped up
//! between flights refused as heterogeneous.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;

/// True S_v per body axis (m²/s³) of the simulated vehicle.
const TRUTH: [f64; 3] = [2.0e-3, 2.0e-3, 4.0e-3];

fn flight(dir: &Path, name: &str, seed: u64, duration_s: u32, s_v: [f64; 3]) -> PathBuf {
    let s_v: Vec<String> = s_v.iter().map(|s| s.to_string()).collect();
    let (seed, duration) = (seed.to_string(), duration_s.to_string());
    let mut args = vec!["--seed", &seed, "--duration-s", &duration, "--s-v"];
    args.extend(s_v.iter().map(String::as_str));
    common::simulate_log("sitl/make_tlog.py", dir, name, "tlog", &args).0
}

fn pooled(files: &[&Path]) -> Value {
    let out = Command::new(env!("CARGO_BIN_EXE_vrwcal"))
        .arg("replay")
        .arg("--pool")
        .arg("--json")
        .args(files)
        .output()
        .expect("vrwcal runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "replay --pool failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_str(&stdout).unwrap_or_else(|e| panic!("not JSON ({e}):\n{stdout}"))
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

/// Three flights of 300, 600 and 900 s: the pooled S_v lies within 3.29 of its σ of the truth
/// on every axis (in log space, where it is combined), its σ is below the best flight's, the
/// flights agree (Q), and the recommendation is the truth's parameter within 3.29 of its σ.
#[test]
fn three_flights_of_one_vehicle_pool_into_one_narrower_estimate() {
    let dir = tempfile::tempdir().unwrap();
    let files: Vec<PathBuf> = [(1, 300), (2, 600), (3, 900)]
        .iter()
        .map(|&(seed, d)| flight(dir.path(), &format!("f{seed}"), seed, d, TRUTH))
        .collect();
    let p = pooled(&files.iter().map(PathBuf::as_path).collect::<Vec<_>>());
    assert_eq!(p["heterogeneous"], false, "{p:#}");
    let flights = p["flights"].as_array().unwrap();
    assert!(flights.iter().all(|r| r["pooled"] == true), "{p:#}");
    for (a, axis) in p["axes"].as_array().unwrap().iter().enumerate() {
        let (s, sd) = (f(&axis["s_v_m2s3"]), f(&axis["std_m2s3"]));
        let z = (s / TRUTH[a]).ln() / (sd / s);
        assert!(
            z.abs() < 3.29,
            "axis {a}: pooled {s:.3e} ± {sd:.1e} is {z:.2}σ off the truth {:.1e}",
            TRUTH[a]
        );
        let best = flights
            .iter()
            .map(|r| f(&r["flight"]["std_m2s3"][a]) / f(&r["flight"]["s_v_m2s3"][a]))
            .fold(f64::INFINITY, f64::min);
        assert!(
            sd / s < best,
            "axis {a}: pooled ±{:.3} is not below the best flight's ±{best:.3}",
            sd / s
        );
    }
    let r = &p["recommendation"];
    assert!(r.is_object(), "no pooled recommendation: {:#}", p["reasons"]);
    let truth_param = (TRUTH[2] / f(&r["dt_s"])).sqrt();
    let err = f(&r["value"]) / truth_param - 1.0;
    assert!(
        err.abs() < 3.29 * f(&r["rel_std"]),
        "pooled {} = {:.4} is {:+.1} % off the truth's {truth_param:.4} (σ {:.1} %)",
        r["name"],
        f(&r["value"]),
        100.0 * err,
        100.0 * f(&r["rel_std"])
    );
}

/// The same vehicle after its x axis got 4× noisier (a loose mount): no pooled value, the
/// reason names the axis, and both flights' figures are in the table.
#[test]
fn a_vehicle_whose_noise_stepped_up_is_not_pooled() {
    let dir = tempfile::tempdir().unwrap();
    let before = flight(dir.path(), "before", 2, 600, TRUTH);
    let after = flight(dir.path(), "after", 9, 600, [4.0 * TRUTH[0], TRUTH[1], TRUTH[2]]);
    let p = pooled(&[&before, &after]);
    assert_eq!(p["heterogeneous"], true, "{p:#}");
    assert!(p["recommendation"].is_null());
    let reason = p["reasons"][0].as_str().unwrap();
    assert!(reason.contains("axis x") && reason.contains("disagree"), "{reason}");
    assert_eq!(p["flights"].as_array().unwrap().len(), 2);
}
