//! Two real PX4 1.14 flights (tests/fixtures/ulog_real): the GPS of their one receiver, logged
//! in two topics, read as one stream, and `vrwcal replay` on each from file to verdict.
//!
//! The reference is pyulog (sitl/parity/ulog_gps.py): the receiver's distinct 3-D fixes, and
//! those logged in the air. The reader's own parity with pyulog on these files is in
//! tests/logs.rs (`ulog_reader_matches_pyulog_on_its_sample_log_and_two_real_flights`).

mod common;
use common::require_python_modules as require_python;
use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;
use vrwcal::ingest::event::{Event, FeedbackSource};
use vrwcal::logs::{LogItem, LogOptions, read_log};

/// The two flights, as named in tests/fixtures/ulog_real/README.md.
const FLIGHTS: [&str; 2] = ["log_61_2024-2-6-16-27-02.ulg", "log_123_2024-3-1-14-47-02.ulg"];
/// Their one GPS receiver's device id.
const DEVICE_ID: u64 = 8_748_291;
/// Share of the in-air fixes that must become epochs: on these flights every one but the fix at
/// the take-off instant does (223 of 224, 156 of 156), so a lost interval is a regression.
const MIN_EPOCH_SHARE: f64 = 0.95;

fn flight(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/ulog_real")
        .join(name)
}

/// pyulog's account of each file's GPS (sitl/parity/ulog_gps.py).
fn pyulog_gps(paths: &[PathBuf]) -> Vec<Value> {
    let out = Command::new("python3")
        .arg(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("sitl/parity/ulog_gps.py"))
        .args(paths)
        .output()
        .expect("python3 runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: Value = serde_json::from_slice(&out.stdout).expect("JSON");
    v.as_array().unwrap().clone()
}

/// `vrwcal replay FILE --json`: exit status and the summary.
fn replay_json(path: &Path) -> (bool, Value, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_vrwcal"))
        .args(["replay".as_ref(), path.as_os_str(), "--json".as_ref()])
        .output()
        .expect("vrwcal runs");
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    let summary = serde_json::from_slice(&out.stdout).unwrap_or(Value::Null);
    (out.status.success(), summary, stderr)
}

#[test]
fn one_receiver_in_two_topics_is_one_feedback_stream_of_its_distinct_fixes() {
    require_python("numpy, pyulog");
    let paths: Vec<PathBuf> = FLIGHTS.iter().map(|f| flight(f)).collect();
    for (path, py) in paths.iter().zip(pyulog_gps(&paths)) {
        let py = &py["receivers"][format!("device {DEVICE_ID}")];
        let mut feedback = Vec::new();
        let (_, stats) = read_log(
            path,
            &LogOptions::default(),
            &mut |i| {
                if let LogItem::Event(Event::Feedback(f)) = i {
                    feedback.push(f);
                }
            },
            &mut |_| {},
        )
        .unwrap();
        let name = path.file_name().unwrap().to_string_lossy();
        assert!(
            feedback.iter().all(|f| f.source == FeedbackSource::UlogGps),
            "{name}: one source"
        );
        assert_eq!(
            feedback.len() as u64,
            py["distinct"].as_u64().unwrap(),
            "{name}: every distinct fix once"
        );
        // In time order: the assembler need not reorder them, and no two are one fix.
        assert!(feedback.windows(2).all(|w| w[0].time_us < w[1].time_us), "{name}");
        let [r] = stats.gps_receivers.as_slice() else {
            panic!("{name}: one receiver, got {:?}", stats.gps_receivers)
        };
        assert!(r.used);
        assert_eq!(r.device_id.map(u64::from), Some(DEVICE_ID));
        assert_eq!(
            r.vehicle_gps_position_fixes,
            py["vehicle_gps_position"].as_u64().unwrap()
        );
        assert_eq!(r.sensor_gps_fixes, py["sensor_gps"].as_u64().unwrap());
        assert_eq!(r.distinct_fixes, feedback.len() as u64);
    }
}

#[test]
fn replay_of_each_real_flight_uses_its_in_air_fixes_and_ends_in_a_verdict() {
    require_python("numpy, pyulog");
    let paths: Vec<PathBuf> = FLIGHTS.iter().map(|f| flight(f)).collect();
    for (path, py) in paths.iter().zip(pyulog_gps(&paths)) {
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        let (ok, s, stderr) = replay_json(path);
        assert!(ok, "{name}: no error exit: {stderr}");
        assert_eq!(s["log_kind"], "ulog");
        assert_eq!(s["sources"]["feedback"], "ULOG_GPS", "{name}");
        let in_air = py["receivers"][format!("device {DEVICE_ID}")]["distinct_in_air"]
            .as_u64()
            .unwrap();
        let epochs = s["epochs"].as_u64().unwrap();
        assert!(
            epochs as f64 >= MIN_EPOCH_SHARE * in_air as f64,
            "{name}: {epochs} epochs of {in_air} in-air fixes"
        );
        let restarts = s["restarts"].as_object().unwrap();
        let skipped = s["skipped"].as_object().unwrap();
        for reason in ["source_switch", "feedback_gap"] {
            assert!(
                restarts.get(reason).is_none(),
                "{name}: {reason} restarts: {restarts:?}"
            );
            assert!(skipped.get(reason).is_none(), "{name}: {reason} skips: {skipped:?}");
        }
        // A recommendation, or the reasons there is none.
        let verdict = &s["verdict"];
        if verdict["ok"] == true {
            assert!(s["recommendation"].is_object(), "{name}");
        } else {
            assert!(!verdict["reasons"].as_array().unwrap().is_empty(), "{name}: {verdict}");
            assert!(s["recommendation"].is_null(), "{name}");
            // Logged at 3 Hz (2 + 1 Hz of one 5 Hz receiver): the refusal says which logger
            // setting logs the GPS at full rate.
            let advice = s["next_flight"].as_array().unwrap();
            assert!(
                advice.iter().any(|a| a.as_str().unwrap().contains("SDLOG_PROFILE")),
                "{name}: {advice:?}"
            );
        }
        // Both flights need more than EKF2_ACC_NOISE's maximum: said first, as a finding.
        let first = verdict["reasons"][0].as_str().unwrap_or("");
        if s["params"]["clamped"] == true {
            assert!(
                first.starts_with("effective in-flight accelerometer noise") && first.contains("EKF2_ACC_NOISE"),
                "{name}: {first}"
            );
        }
        // The latency found beside the vehicle's EKF2_GPS_DELAY, once it has a finite σ (a
        // profile not yet concave has none, and nothing is compared).
        if s["latency"]["std_s"].as_f64().is_some_and(f64::is_finite) {
            assert_eq!(s["gps_delay"]["param"], "EKF2_GPS_DELAY", "{name}: {}", s["gps_delay"]);
        } else {
            // Not compared, and the summary says why instead of leaving the line out.
            assert!(s["gps_delay"].is_null(), "{name}: {}", s["gps_delay"]);
            let why = s["gps_delay_not_compared"].as_str().unwrap_or("");
            assert!(why.contains("standard error"), "{name}: {why:?}");
        }
    }
}
