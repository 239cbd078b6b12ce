//! `vrwcal replay` end to end on tlogs from the independent Python vehicle `sitl/make_tlog.py`
//! (pymavlink + numpy), whose truth is known: per-axis recovery within the estimator's own
//! reported uncertainty, robustness to corruption and outages, the EKF parameter, and errors.
//!
//! The data are GPS-grade (S_v ≈ 1.5e-3 m²/s³, σ_pos 0.5 m, σ_vel 0.1 m/s at 5 Hz), where only the
//! maximum-likelihood method is near the Cramér–Rao bound, so the accuracy checks use `ml`
//! (the default method when it is built in). Durations are 10 min so that the file runs in about
//! a minute in a debug build; the tolerances come from the reported σ, so they scale with it.

mod common;
use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;
use vrwcal::config::{Checked, Scenario};
use vrwcal::estimators::Method;
use vrwcal::ingest::strapdown::{Interval3, STATES};
use vrwcal::model::Observation;
use vrwcal::pipeline::{Pipeline, PipelineConfig};
use vrwcal::tlog::{TlogItem, TlogReader};

/// True S_v per body axis (m²/s³) of every simulated log here.
const TRUTH: [f64; 3] = [1.5e-3, 1.5e-3, 3.0e-3];
const AXES: [&str; 3] = ["x", "y", "z"];

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// Writes a simulated tlog with `extra` arguments into `dir`; returns its path.
fn simulate(dir: &Path, name: &str, extra: &[&str]) -> PathBuf {
    let s_v: Vec<String> = TRUTH.iter().map(|s| s.to_string()).collect();
    let mut args = vec!["--duration-s", "600", "--imu-rate-hz", "100", "--s-v"];
    args.extend(s_v.iter().map(String::as_str));
    args.extend_from_slice(extra);
    common::simulate_log("sitl/make_tlog.py", dir, name, "tlog", &args).0
}

/// Runs `vrwcal replay FILE --config CONFIG --json ARGS`; returns the exit status, stdout, stderr.
fn run_replay(file: &Path, config: &Path, args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_vrwcal"))
        .arg("replay")
        .arg(file)
        .arg("--config")
        .arg(config)
        .arg("--json")
        .args(args)
        .output()
        .expect("vrwcal runs");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn replay_json(file: &Path, args: &[&str]) -> Value {
    let (ok, stdout, stderr) = run_replay(file, &root().join("config/ardupilot.toml"), args);
    assert!(ok, "replay failed:\n{stderr}");
    serde_json::from_str(&stdout).unwrap_or_else(|e| panic!("not JSON ({e}):\n{stdout}"))
}

fn method_args() -> Vec<&'static str> {
    vec!["--method", "ml"]
}

/// Every axis's estimate lies within 3 reported σ of the truth, and σ is positive and finite.
///
/// The ML method estimates θ = ln S_v and reports σ(Ŝ) = Ŝ·σ(θ̂) (delta method), so the check is
/// made in θ: |ln(Ŝ/S)| ≤ 3 σ(Ŝ)/Ŝ. (In S itself a low estimate comes with a proportionally
/// small σ, which makes the plain check lopsided.)
fn assert_recovers_truth(summary: &Value, what: &str) {
    for (j, axis) in AXES.iter().enumerate() {
        let s = summary["s_v"][axis].as_f64().unwrap_or(f64::NAN);
        let sd = summary["s_v_std"][axis].as_f64().unwrap_or(f64::NAN);
        let (dev, rel_sd) = ((s / TRUTH[j]).ln(), sd / s);
        eprintln!(
            "{what}: axis {axis}: truth {:.3e}, estimate {s:.3e} ± {sd:.2e} ({:+.2} σ in ln S)",
            TRUTH[j],
            dev / rel_sd
        );
        assert!(sd.is_finite() && sd > 0.0, "{what}: axis {axis}: σ = {sd}");
        assert!(
            dev.abs() <= 3.0 * rel_sd,
            "{what}: axis {axis}: {s:.3e} ± {sd:.2e} vs truth {:.3e}",
            TRUTH[j]
        );
    }
}

/// The epochs `replay` feeds the estimator, observed on the library pipeline itself.
fn epochs_of(tlog: &Path) -> Vec<(Option<Interval3>, Observation<STATES>)> {
    let config = PipelineConfig::from_file(&root().join("config/ardupilot.toml"), Method::Ml).unwrap();
    let mut pipeline = Pipeline::new(config, "epochs");
    let seen = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let sink = seen.clone();
    pipeline.observe_epochs(Box::new(move |ep| {
        sink.lock().unwrap().push((ep.interval.clone(), ep.obs.clone()));
    }));
    for item in TlogReader::new(std::fs::File::open(tlog).unwrap()) {
        if let Ok(TlogItem::Record(r)) = item {
            pipeline.push_message(r.unix_us, &r.header, &r.message);
        }
    }
    pipeline.finish();
    std::mem::take(&mut *seen.lock().unwrap())
}

/// The reported σ is sane: no wider than twice the Cramér–Rao bound of these very epochs, at the
/// truth (and not absurdly narrower than it either).
fn assert_sigma_near_the_bound(summary: &Value, tlog: &Path, what: &str) {
    let cfg_path = root().join("config/ardupilot.toml");
    let scenario = Scenario::load(&cfg_path).unwrap();
    let cfg: Checked<3> = scenario.check(&cfg_path).unwrap();
    let epochs = epochs_of(tlog);
    let info = vrwcal::crlb::fisher_information(
        epochs.iter().map(|(iv, obs)| (iv.as_ref(), obs)),
        &TRUTH,
        &cfg.setup::<STATES>().prior_std,
    )
    .unwrap();
    let bound = vrwcal::crlb::relative_std_bound(&info).unwrap();
    for (j, axis) in AXES.iter().enumerate() {
        let s = summary["s_v"][axis].as_f64().unwrap();
        let rel_sd = summary["s_v_std"][axis].as_f64().unwrap() / s;
        eprintln!(
            "{what}: axis {axis}: reported σ/Ŝ {rel_sd:.3}, Cramér–Rao bound σ/S {:.3}",
            bound[j]
        );
        assert!(
            rel_sd <= 2.0 * bound[j],
            "{what}: axis {axis}: σ/Ŝ {rel_sd:.3} > 2 × bound {:.3}",
            bound[j]
        );
        assert!(
            rel_sd >= 0.5 * bound[j],
            "{what}: axis {axis}: σ/Ŝ {rel_sd:.3} < bound {:.3} / 2",
            bound[j]
        );
    }
}

/// `params` is √(max S_v / dt) at ArduPilot EKF3's dt, clamped to [0.01, 1]: 5 IMU frames at the
/// default 400 Hz loop = 12.5 ms (not EKF_TARGET_DT's 12 ms).
fn assert_params_follow(summary: &Value) {
    let s_max = AXES
        .iter()
        .map(|a| summary["s_v"][a].as_f64().unwrap())
        .fold(0.0, f64::max);
    let p = &summary["params"];
    let unclamped = (s_max / 0.0125).sqrt();
    assert_eq!(p["name"], "EK3_ACC_P_NSE");
    assert!(
        (p["unclamped"].as_f64().unwrap() - unclamped).abs() < 1e-12 * unclamped.max(1.0),
        "{p}"
    );
    assert!(
        (p["value"].as_f64().unwrap() - unclamped.clamp(0.01, 1.0)).abs() < 1e-12,
        "{p}"
    );
    assert_eq!(p["clamped"].as_bool().unwrap(), !(0.01..=1.0).contains(&unclamped));
}

#[test]
fn level_fixed_heading_recovers_per_axis_truth() {
    let dir = tempfile::tempdir().unwrap();
    let tlog = simulate(
        dir.path(),
        "level",
        &[
            "--mavlink2",
            "--seed",
            "11",
            "--tilt-deg",
            "0",
            "--heading-rate-dps",
            "0",
        ],
    );
    let s = replay_json(&tlog, &method_args());
    assert_eq!(s["sources"]["imu"], "RAW_IMU");
    assert_eq!(s["sources"]["feedback"], "GPS_RAW_INT");
    assert_eq!(s["imu_samples"], 60_000);
    assert_eq!(s["feedback_samples"], 3000);
    assert!(s["restarts"].as_object().unwrap().is_empty(), "{}", s["restarts"]);
    assert!(s["skipped"].as_object().unwrap().is_empty(), "{}", s["skipped"]);
    assert_recovers_truth(&s, "level");
    assert!(s["warnings"].as_array().unwrap().is_empty(), "{}", s["warnings"]);
    assert_sigma_near_the_bound(&s, &tlog, "level");
    assert_params_follow(&s);
    for a in AXES {
        let vrw = s["vrw"][a].as_f64().unwrap();
        assert!((vrw - s["s_v"][a].as_f64().unwrap().sqrt() * 60.0).abs() < 1e-12);
    }
}

#[test]
fn heading_changes_and_tilt_still_recover_per_axis_truth() {
    let dir = tempfile::tempdir().unwrap();
    let tlog = simulate(
        dir.path(),
        "turning",
        &[
            "--mavlink2",
            "--seed",
            "12",
            "--tilt-deg",
            "10",
            "--heading-rate-dps",
            "3",
        ],
    );
    let s = replay_json(&tlog, &method_args());
    assert_recovers_truth(&s, "turning");
    assert_sigma_near_the_bound(&s, &tlog, "turning");
    assert_params_follow(&s);
}

#[test]
fn a_short_real_log_warns_that_the_estimate_is_not_fit_for_tuning() {
    // Ten seconds of a real ArduPilot log (tests/fixtures/tlog/): the estimate exists but its
    // standard error is far too wide to write to an EKF, and the summary must say so.
    // The log is of a disarmed vehicle lying on its side (tilt 90°): only in-air data within the
    // tilt limit count unless --all-data.
    let s = replay_json(
        &root().join("tests/fixtures/tlog/rust-mavlink-log.tlog"),
        &["--method", "ml", "--all-data"],
    );
    // Both are the verdict's reasons (each check that refuses says why once).
    let reasons: Vec<&str> = s["verdict"]["reasons"]
        .as_array()
        .unwrap()
        .iter()
        .map(|w| w.as_str().unwrap())
        .collect();
    assert!(
        reasons
            .iter()
            .any(|w| w.contains("too uncertain") || w.contains("no estimate") || w.contains("too little data")),
        "{reasons:?}"
    );
    assert!(
        reasons.iter().any(|w| w.contains("autopilot's own filter output")),
        "{reasons:?}"
    );
    assert!(s["recommendation"].is_null());
}

#[test]
fn gps_stamped_in_unix_time_is_aligned_with_boot_time() {
    // MAVLink lets GPS_RAW_INT.time_usec be Unix time; the log's own timestamps of the
    // boot-stamped IMU and attitude messages tell when boot time was zero.
    let dir = tempfile::tempdir().unwrap();
    let tlog = simulate(dir.path(), "unix", &["--mavlink2", "--seed", "13", "--gps-unix-time"]);
    let s = replay_json(&tlog, &method_args());
    assert_eq!(s["sources"]["feedback"], "GPS_RAW_INT");
    assert_eq!(s["feedback_samples"], 3000);
    assert!(s["skipped"].as_object().unwrap().is_empty(), "{}", s["skipped"]);
    assert_recovers_truth(&s, "unix-time GPS");
}

#[test]
fn corruption_and_outage_are_survived_counted_and_still_accurate() {
    // 5 % of frames damaged and a 20 s feedback outage, MAVLink 1 (no accuracy fields: the
    // noise comes from the flags, which override everything).
    let dir = tempfile::tempdir().unwrap();
    let tlog = simulate(
        dir.path(),
        "damaged",
        &["--seed", "13", "--corrupt-fraction", "0.05", "--outage", "200", "20"],
    );
    let mut args = method_args();
    args.extend(["--pos-std", "0.5", "--vel-std", "0.1"]);
    let s = replay_json(&tlog, &args);
    let skipped = s["skipped"].as_object().unwrap();
    let corrupt: u64 = skipped
        .iter()
        .filter(|(k, _)| k.starts_with("corrupt_"))
        .map(|(_, v)| v.as_u64().unwrap())
        .sum();
    assert!(corrupt > 1000, "corrupt frames counted: {skipped:?}");
    assert!(
        skipped
            .get("feedback_gap")
            .and_then(Value::as_u64)
            .is_some_and(|n| n > 1000),
        "{skipped:?}"
    );
    let restarts = s["restarts"].as_object().unwrap();
    assert!(
        restarts
            .get("feedback_gap")
            .and_then(Value::as_u64)
            .is_some_and(|n| n >= 1),
        "{restarts:?}"
    );
    // Lost IMU samples break intervals too; each is counted as a restart or a skip.
    assert!(s["imu_samples"].as_u64().unwrap() < 60_000);
    assert_recovers_truth(&s, "damaged");
    assert_params_follow(&s);
}

#[test]
fn a_log_without_feedback_says_so_and_lists_what_it_saw() {
    let dir = tempfile::tempdir().unwrap();
    let tlog = simulate(dir.path(), "nofb", &["--duration-s", "5", "--outage", "-1", "100"]);
    let (ok, _, stderr) = run_replay(&tlog, &root().join("config/ardupilot.toml"), &[]);
    assert!(!ok);
    assert!(stderr.contains("no usable feedback"), "{stderr}");
    assert!(
        stderr.contains("RAW_IMU 500") && stderr.contains("HEARTBEAT"),
        "{stderr}"
    );
    assert!(stderr.contains(&tlog.display().to_string()), "{stderr}");
}

#[test]
fn a_log_without_imu_says_so() {
    // A tlog of heartbeats only, written by hand: (timestamp, MAVLink 1 HEARTBEAT frame).
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("hb.tlog");
    let mut w = vrwcal::tlog::TlogWriter::new(Vec::new());
    for i in 0..10u8 {
        let header = mavlink::MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: i,
        };
        let msg = mavlink::dialects::ardupilotmega::MavMessage::HEARTBEAT(Default::default());
        w.write(
            1_700_000_000_000_000 + u64::from(i) * 1_000_000,
            &header,
            &msg,
            mavlink::MavlinkVersion::V1,
        )
        .unwrap();
    }
    std::fs::write(&path, w.into_inner()).unwrap();
    let (ok, _, stderr) = run_replay(&path, &root().join("config/ardupilot.toml"), &[]);
    assert!(!ok);
    assert!(
        stderr.contains("no usable IMU") && stderr.contains("HEARTBEAT 10"),
        "{stderr}"
    );
}

#[test]
fn bad_arguments_are_refused_before_reading_the_log() {
    // The log does not exist: the argument error must come first.
    let missing = Path::new("/nonexistent/never.tlog");
    let (ok, _, stderr) = run_replay(missing, &root().join("config/ardupilot.toml"), &["--pos-std=-1"]);
    assert!(!ok && stderr.contains("--pos-std"), "{stderr}");
    let (ok, _, stderr) = run_replay(missing, &root().join("config/seed.toml"), &[]);
    assert!(!ok && stderr.contains("model.axes"), "{stderr}");
    let (ok, _, stderr) = run_replay(missing, &root().join("config/ardupilot.toml"), &[]);
    assert!(!ok && stderr.contains("never.tlog"), "{stderr}");
}

#[test]
fn without_config_the_logs_autopilot_picks_the_embedded_configuration() {
    let dir = tempfile::tempdir().unwrap();
    let tlog = simulate(
        dir.path(),
        "noconfig",
        &["--mavlink2", "--seed", "14", "--duration-s", "120"],
    );
    let out = Command::new(env!("CARGO_BIN_EXE_vrwcal"))
        .arg("replay")
        .arg(&tlog)
        .arg("--json")
        .output()
        .expect("vrwcal runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let s: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(s["autopilot"], "ardupilot");
    assert!(
        s["config"].as_str().unwrap().starts_with("embedded ardupilot"),
        "{}",
        s["config"]
    );
    // The same log with the same configuration given explicitly: the same estimate.
    let explicit = replay_json(&tlog, &[]);
    assert_eq!(s["s_v"], explicit["s_v"]);
}

#[test]
fn warnings_are_said_once_in_the_summary_and_the_diagnostic_log_stays_quiet() {
    // Regression: the autopilot-output warning used to appear in the summary and twice more on
    // stderr (tracing), the last copy glued to the table's final line.
    let out = Command::new(env!("CARGO_BIN_EXE_vrwcal"))
        .arg("replay")
        .arg(root().join("tests/fixtures/tlog/rust-mavlink-log.tlog"))
        .arg("--all-data") // a disarmed vehicle on its side
        .env_remove("RUST_LOG")
        .output()
        .expect("vrwcal runs");
    assert!(out.status.success());
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.trim().is_empty(), "stderr: {stderr}");
    assert_eq!(stdout.matches("autopilot's own filter output").count(), 1, "{stdout}");
    assert!(stdout.contains("recommendation: none"), "{stdout}");
}
