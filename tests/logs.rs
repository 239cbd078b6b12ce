//! Onboard logs: the DataFlash and ULog readers against the reference readers (pymavlink's
//! DFReader and pyulog) on the same files, and the conversion to ingestion events.

mod common;
use common::{Lcg, mutate, require_python_modules as require_python};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;
use vrwcal::ingest::decode::Reject;
use vrwcal::ingest::event::{Event, FeedbackSource, FlightState, ImuSource, LandedState};
use vrwcal::ingest::reason::SkipReason;
use vrwcal::logs::dataflash::{DataflashReader, Item, Value as DfValue};
use vrwcal::logs::detect::DetectError;
use vrwcal::logs::ulog::{self, UlogMsg};
use vrwcal::logs::{LogError, LogItem, LogKind, LogOptions, LogStats, read_log};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Runs a Python script of sitl/parity and parses its JSON output.
fn python_json(script: &str, args: &[&Path]) -> Value {
    let out = Command::new("python3")
        .arg(repo().join("sitl/parity").join(script))
        .args(args)
        .output()
        .expect("python3 runs");
    assert!(
        out.status.success(),
        "{script} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("the script prints JSON")
}

/// Writes a simulated .bin with sitl/parity/make_bin.py; returns it and its truth JSON.
fn make_bin(dir: &Path, name: &str, args: &[&str]) -> (PathBuf, Value) {
    common::simulate_log("sitl/parity/make_bin.py", dir, name, "bin", args)
}

/// Per-field running sum, first and last (numbers) or first string.
#[derive(Default)]
struct FieldSummary {
    sum: f64,
    first: Option<f64>,
    last: f64,
    first_str: Option<String>,
}

/// What the Rust DataFlash reader reads: counts per type and per-field summaries, as the
/// DFReader script computes them.
fn rust_df_summary(path: &Path) -> (BTreeMap<String, u64>, BTreeMap<(String, String), FieldSummary>) {
    let mut r = DataflashReader::new(std::fs::File::open(path).unwrap());
    let mut counts = BTreeMap::new();
    let mut fields: BTreeMap<(String, String), FieldSummary> = BTreeMap::new();
    while let Some(item) = r.next_item().unwrap() {
        let Item::Record(rec) = item else { continue };
        *counts.entry(rec.format.name.clone()).or_insert(0) += 1;
        for (i, f) in rec.format.fields.iter().enumerate() {
            let e = fields.entry((rec.format.name.clone(), f.label.clone())).or_default();
            match rec.value(i).unwrap() {
                DfValue::Str(s) => {
                    if e.first_str.is_none() {
                        e.first_str = Some(String::from_utf8_lossy(s).into_owned());
                    }
                }
                DfValue::Array(_) => {}
                v => {
                    let x = v.as_f64().unwrap();
                    e.sum += x;
                    e.first.get_or_insert(x);
                    e.last = x;
                }
            }
        }
    }
    assert_eq!(r.bytes_consumed(), std::fs::metadata(path).unwrap().len());
    (counts, fields)
}

/// Relative-or-absolute closeness for sums of many scaled values.
fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-9 * a.abs().max(b.abs()).max(1.0)
}

fn assert_df_parity(path: &Path, py: &Value) {
    let (counts, fields) = rust_df_summary(path);
    let py_counts: BTreeMap<String, u64> = py["counts"]
        .as_object()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.as_u64().unwrap()))
        .collect();
    assert_eq!(counts, py_counts, "{}: record counts per type", path.display());
    let mut compared = 0;
    for (ty, per) in py["fields"].as_object().unwrap() {
        for (label, s) in per.as_object().unwrap() {
            let ours = fields
                .get(&(ty.clone(), label.clone()))
                .unwrap_or_else(|| panic!("{ty}.{label} missing"));
            if let Some(first) = s.get("first_str") {
                // DFReader decodes strings as UTF-8 with replacement, as we do.
                assert_eq!(ours.first_str.as_deref(), first.as_str(), "{ty}.{label}");
                continue;
            }
            let (sum, first, last) = (
                s["sum"].as_f64().unwrap(),
                s["first"].as_f64().unwrap(),
                s["last"].as_f64().unwrap(),
            );
            assert!(close(ours.sum, sum), "{ty}.{label}: sum {} vs DFReader {sum}", ours.sum);
            assert!(
                close(ours.first.unwrap(), first),
                "{ty}.{label}: first {:?} vs {first}",
                ours.first
            );
            assert!(close(ours.last, last), "{ty}.{label}: last {} vs {last}", ours.last);
            compared += 1;
        }
    }
    assert!(compared > 20, "only {compared} fields compared");
}

#[test]
fn dataflash_reader_matches_pymavlink_dfreader_on_current_and_2014_logs() {
    require_python("numpy, pymavlink");
    let dir = tempfile::tempdir().unwrap();
    let (current, _) = make_bin(
        dir.path(),
        "current",
        &[
            "--duration-s",
            "6",
            "--still-s",
            "3",
            "--imus",
            "3",
            "--imu-rate-hz",
            "200",
            // Batch-sampler records (with `a` arrays) and EKF3 records too.
            "--batch-rate-hz",
            "1000",
            "--batch-samples",
            "100",
            "--batch-every-s",
            "1",
            "--ekf-rate-hz",
            "10",
        ],
    );
    let (old, _) = make_bin(
        dir.path(),
        "old",
        &[
            "--style",
            "2014",
            "--duration-s",
            "10",
            "--still-s",
            "4",
            "--imu-rate-hz",
            "50",
        ],
    );
    let mut files = vec![current, old];
    // Real logs for measurement (never committed): VRWCAL_PARITY_LOGS=a.bin:b.bin.
    if let Some(extra) = std::env::var_os("VRWCAL_PARITY_LOGS") {
        files.extend(std::env::split_paths(&extra).filter(|p| p.extension().is_some_and(|e| e == "bin")));
    }
    let refs: Vec<&Path> = files.iter().map(PathBuf::as_path).collect();
    let py = python_json("df_parity.py", &refs);
    for (path, summary) in files.iter().zip(py.as_array().unwrap()) {
        assert_df_parity(path, summary);
    }
}

/// Per topic/multi-id: sample count and per field (sum, first, last).
type TopicSummary = BTreeMap<String, (u64, BTreeMap<String, (f64, f64, f64)>)>;

/// Per topic/multi-id counts and per-field sums from the Rust ULog visitor.
fn rust_ulog_summary(path: &Path) -> (TopicSummary, u64, f64) {
    const FIELDS: [&str; 28] = [
        "timestamp",
        "timestamp_sample",
        "accelerometer_timestamp_relative",
        "accelerometer_m_s2[0]",
        "accelerometer_m_s2[1]",
        "accelerometer_m_s2[2]",
        "accelerometer_integral_dt",
        "q[0]",
        "q[1]",
        "q[2]",
        "q[3]",
        "lat",
        "lon",
        "alt",
        "latitude_deg",
        "longitude_deg",
        "altitude_msl_m",
        "vel_n_m_s",
        "vel_e_m_s",
        "vel_d_m_s",
        "eph",
        "epv",
        "s_variance_m_s",
        "fix_type",
        "device_id",
        "time_utc_usec",
        "landed",
        "arming_state",
    ];
    let topics = [
        "sensor_combined",
        "vehicle_attitude",
        "vehicle_gps_position",
        "sensor_gps",
        "vehicle_land_detected",
        "vehicle_status",
    ];
    let mut out: TopicSummary = BTreeMap::new();
    let mut params: BTreeMap<String, f64> = BTreeMap::new();
    let end = ulog::visit(std::fs::File::open(path).unwrap(), &mut |m| match m {
        UlogMsg::Data(d) => {
            let name = d.flattened_format.message_name();
            if !topics.contains(&name) {
                return;
            }
            let e = out.entry(format!("{name}/{}", d.multi_id.value())).or_default();
            e.0 += 1;
            for f in FIELDS {
                if let Some(v) = ulog::field_f64(d, f) {
                    let s = e.1.entry(f.to_string()).or_insert((0.0, v, v));
                    s.0 += v;
                    s.2 = v;
                }
            }
        }
        UlogMsg::Param { name, value } => {
            // pyulog's initial_parameters: the first value of each name.
            params.entry(name.to_string()).or_insert(value);
        }
        _ => {}
    })
    .unwrap();
    assert_eq!(end, ulog::UlogEnd::Complete);
    let n = params.len() as u64;
    (out, n, params.values().sum())
}

#[test]
fn ulog_reader_matches_pyulog_on_its_sample_log_and_two_real_flights() {
    require_python("numpy, pyulog");
    let mut files = vec![
        repo().join("tests/fixtures/logs/px4-sample-log-small.ulg"),
        repo().join("tests/fixtures/ulog_real/log_61_2024-2-6-16-27-02.ulg"),
        repo().join("tests/fixtures/ulog_real/log_123_2024-3-1-14-47-02.ulg"),
    ];
    if let Some(extra) = std::env::var_os("VRWCAL_PARITY_LOGS") {
        files.extend(std::env::split_paths(&extra).filter(|p| p.extension().is_some_and(|e| e == "ulg")));
    }
    let refs: Vec<&Path> = files.iter().map(PathBuf::as_path).collect();
    let py = python_json("ulog_parity.py", &refs);
    for (path, py) in files.iter().zip(py.as_array().unwrap()) {
        let (topics, n_params, param_sum) = rust_ulog_summary(path);
        let py_topics = py["topics"].as_object().unwrap();
        assert_eq!(
            topics.keys().collect::<Vec<_>>(),
            py_topics.keys().collect::<Vec<_>>(),
            "{}: topics",
            path.display()
        );
        let mut compared = 0;
        for (k, (count, fields)) in &topics {
            assert_eq!(*count, py_topics[k]["count"].as_u64().unwrap(), "{k}: sample count");
            let py_fields = py_topics[k]["fields"].as_object().unwrap();
            assert_eq!(fields.len(), py_fields.len(), "{k}: fields found");
            for (f, (sum, first, last)) in fields {
                let p = &py_fields[f];
                assert!(
                    close(*sum, p["sum"].as_f64().unwrap()),
                    "{k}.{f}: sum {sum} vs {}",
                    p["sum"]
                );
                assert!(close(*first, p["first"].as_f64().unwrap()), "{k}.{f}: first");
                assert!(close(*last, p["last"].as_f64().unwrap()), "{k}.{f}: last");
                compared += 1;
            }
        }
        assert!(compared > 10, "only {compared} fields compared");
        assert_eq!(n_params, py["n_params"].as_u64().unwrap(), "parameter count");
        assert!(close(param_sum, py["param_sum"].as_f64().unwrap()), "parameter values");
    }
}

/// Every item of an onboard log, with its kind and stats.
fn read_items(path: &Path, imu_instance: u8) -> (Vec<LogItem>, LogKind, LogStats) {
    let mut items = Vec::new();
    let (kind, stats) = read_log(
        path,
        &LogOptions {
            imu_instance,
            stop_after_us: None,
        },
        &mut |i| items.push(i),
        &mut |_| {},
    )
    .unwrap();
    (items, kind, stats)
}

fn count(items: &[LogItem], f: impl Fn(&Event) -> bool) -> u64 {
    items.iter().filter(|i| matches!(i, LogItem::Event(e) if f(e))).count() as u64
}

#[test]
fn dataflash_events_carry_every_simulated_sample_of_the_chosen_imu() {
    require_python("numpy, pymavlink");
    let dir = tempfile::tempdir().unwrap();
    for style in ["current", "2014"] {
        let (bin, truth) = make_bin(
            dir.path(),
            style,
            &[
                "--style",
                style,
                "--duration-s",
                "8",
                "--still-s",
                "3",
                "--imu-rate-hz",
                "100",
                "--imus",
                "2",
            ],
        );
        for instance in [0u8, 1] {
            let (items, kind, stats) = read_items(&bin, instance);
            assert_eq!(kind, LogKind::Dataflash);
            let n_imu = truth["n_imu"].as_u64().unwrap();
            let want = if instance == 0 {
                ImuSource::DataflashImu0
            } else {
                ImuSource::DataflashImu1
            };
            assert_eq!(
                count(&items, |e| matches!(e, Event::Imu(s) if s.source == want)),
                n_imu,
                "{style}"
            );
            assert_eq!(
                count(&items, |e| matches!(e, Event::Imu(_))),
                n_imu,
                "only the chosen instance"
            );
            // Both instances are reported, at their logged rate.
            assert_eq!(stats.imu.len(), 2);
            for inst in stats.imu.values() {
                assert_eq!(inst.samples, n_imu);
                assert!((inst.rate_hz().unwrap() - 100.0).abs() < 0.5, "{style}: {inst:?}");
            }
            assert_eq!(
                count(&items, |e| matches!(e, Event::Attitude(_))),
                truth["n_att"].as_u64().unwrap()
            );
            let gps: Vec<_> = items
                .iter()
                .filter_map(|i| match i {
                    LogItem::Event(Event::Feedback(f)) => Some(*f),
                    _ => None,
                })
                .collect();
            assert_eq!(gps.len() as u64, truth["n_gps"].as_u64().unwrap(), "{style}");
            assert!(gps.iter().all(|f| f.source == FeedbackSource::DataflashGps0));
            assert!(
                gps.windows(2).all(|w| w[1].time_us > w[0].time_us),
                "boot-time stamps, increasing"
            );
            if style == "current" {
                // GPA's HAcc/VAcc/SAcc became the receiver's σ.
                let pos_std = truth["pos_std"].as_f64().unwrap();
                assert!(
                    gps.iter()
                        .all(|f| f.pos_std_m.is_some_and(|p| (p[0] - pos_std).abs() < 0.006))
                );
                assert!(gps.iter().all(|f| f.vel_std_mps.is_some()));
            }
            // Landed at the start, then armed and in the air.
            let flights: Vec<FlightState> = items
                .iter()
                .filter_map(|i| match i {
                    LogItem::Event(Event::Flight(f)) => Some(*f),
                    _ => None,
                })
                .collect();
            assert_eq!(
                flights.first().and_then(|f| f.landed),
                Some(LandedState::OnGround),
                "{style}"
            );
            assert!(flights.iter().any(|f| f.armed == Some(true)));
            // Regression: 2014 logs (ArduCopter 3.1.3) log EV 16 TAKEOFF after 28 NOT_LANDED;
            // read as "taking off" it kept whole real flights out of the in-air selection.
            assert_eq!(flights.last().and_then(|f| f.landed), Some(LandedState::InAir));
            let params: BTreeMap<String, f64> = items
                .iter()
                .filter_map(|i| match i {
                    LogItem::Param { name, value } => Some((name.clone(), *value)),
                    _ => None,
                })
                .collect();
            assert_eq!(params.get("SCHED_LOOP_RATE"), Some(&400.0));
            assert_eq!(params.len(), truth["params"].as_object().unwrap().len());
            assert!(stats.vehicle.as_deref().unwrap().starts_with("ArduCopter"));
        }
    }
}

#[test]
fn ulog_events_carry_every_sensor_sample_of_the_px4_sample_log() {
    require_python("numpy, pyulog");
    let path = repo().join("tests/fixtures/logs/px4-sample-log-small.ulg");
    let py = python_json("ulog_parity.py", &[&path]);
    let topics = &py[0]["topics"];
    let (items, kind, stats) = read_items(&path, 0);
    assert_eq!(kind, LogKind::Ulog);
    let n = |t: &str| topics[t]["count"].as_u64().unwrap();
    assert_eq!(count(&items, |e| matches!(e, Event::Imu(_))), n("sensor_combined/0"));
    assert_eq!(
        count(&items, |e| matches!(e, Event::Attitude(_))),
        n("vehicle_attitude/0")
    );
    // GPS samples with a 3-D fix become feedback; the others are counted as `no_fix`.
    let no_fix = items
        .iter()
        .filter(|i| matches!(i, LogItem::Skipped(SkipReason::Rejected(Reject::NoFix))))
        .count() as u64;
    assert_eq!(
        count(&items, |e| matches!(e, Event::Feedback(_))) + no_fix,
        n("vehicle_gps_position/0")
    );
    assert_eq!(
        count(&items, |e| matches!(e, Event::Flight(f) if f.landed.is_some())),
        n("vehicle_land_detected/0")
    );
    assert_eq!(stats.imu[&0].samples, n("sensor_combined/0"));
    assert!(stats.vehicle.is_some());
    assert!(items.iter().any(|i| matches!(i, LogItem::Param { .. })));
}

#[test]
fn empty_and_foreign_files_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let empty = dir.path().join("empty.bin");
    std::fs::write(&empty, b"").unwrap();
    let err = read_log(&empty, &LogOptions::default(), &mut |_| {}, &mut |_| {}).unwrap_err();
    assert!(matches!(err, LogError::Detect(DetectError::Empty { .. })), "{err}");
    let text = dir.path().join("notes.ulg");
    std::fs::write(&text, b"this is not a flight log at all").unwrap();
    let err = read_log(&text, &LogOptions::default(), &mut |_| {}, &mut |_| {}).unwrap_err();
    assert!(matches!(err, LogError::Detect(DetectError::Unknown { .. })), "{err}");
    assert!(err.to_string().contains("by content"), "{err}");
}

/// Runs `vrwcal` with `args`; returns (exit success, stdout, stderr).
fn vrwcal(args: &[&std::ffi::OsStr]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_vrwcal"))
        .args(args)
        .output()
        .expect("vrwcal runs");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn replay_of_a_simulated_bin_finds_its_s_v_in_flight_and_at_rest() {
    require_python("numpy, pymavlink");
    let dir = tempfile::tempdir().unwrap();
    let (bin, truth) = make_bin(
        dir.path(),
        "flight",
        &[
            "--duration-s",
            "240",
            "--still-s",
            "90",
            "--imu-rate-hz",
            "200",
            "--imus",
            "2",
            "--seed",
            "5",
            "--s-v",
            "1e-3",
            "1e-3",
            "2e-3",
            "--ekf-rate-hz",
            "10",
        ],
    );
    // --all-data: this test is about the reader seeing every sample; the in-air selection that
    // would drop the 90 s on the ground is tested in tests/diagnostics.rs.
    let figures = dir.path().join("figures");
    let (ok, stdout, stderr) = vrwcal(&[
        "replay".as_ref(),
        bin.as_os_str(),
        "--json".as_ref(),
        "--all-data".as_ref(),
        "--out".as_ref(),
        figures.as_os_str(),
    ]);
    assert!(ok, "{stderr}");
    let s: Value = serde_json::from_str(&stdout).unwrap();
    // allan.png: a PNG with one 1000 x 400 panel per body axis (the IHDR chunk's size), and
    // three more for the gyro when the IMU records' GyrX/Y/Z gave an at-rest gyro figure.
    let png = std::fs::read(figures.join("allan.png")).expect("allan.png is written");
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    let size = |at: usize| u32::from_be_bytes(png[at..at + 4].try_into().unwrap());
    let panels = if s["at_rest"]["gyro"].is_null() { 3 } else { 6 };
    // make_bin.py's gyro is white, 2e-3 rad/s per sample: S_g = (2e-3)²/rate, which the
    // zero-rate model finds within 3 of its σ (its samples are white: no filter correction).
    let g = &s["at_rest"]["gyro"];
    if !g.is_null() {
        let rate = s["at_rest"]["imu_rate_hz"].as_f64().unwrap();
        let truth = 4e-6 / rate;
        assert_eq!(g["filter"]["applied"], false, "{}", g["filter"]);
        for j in 0..3 {
            let (est, std) = (g["s_g"][j].as_f64().unwrap(), g["s_g_std"][j].as_f64().unwrap());
            assert!(
                (est - truth).abs() < 3.0 * std,
                "gyro {j}: {est:.3e} ± {std:.1e} vs {truth:.3e}"
            );
        }
    }
    assert_eq!((size(16), size(20)), (1000, panels * 400));
    assert!(
        png.len() > 20_000,
        "a drawn figure, not an empty image: {} bytes",
        png.len()
    );
    assert_eq!(s["log_kind"], "dataflash");
    assert_eq!(s["autopilot"], "ardupilot");
    assert_eq!(s["sources"]["imu"], "DATAFLASH_IMU0");
    assert_eq!(s["imu_instances"].as_array().unwrap().len(), 2);
    let n_imu = truth["n_imu"].as_f64().unwrap();
    assert!(
        s["imu_samples"].as_f64().unwrap() >= 0.95 * n_imu,
        "{}",
        s["imu_samples"]
    );
    let truth_s_v: Vec<f64> = truth["s_v"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    for (j, axis) in ["x", "y", "z"].iter().enumerate() {
        let (est, std) = (s["s_v"][axis].as_f64().unwrap(), s["s_v_std"][axis].as_f64().unwrap());
        assert!(
            (est - truth_s_v[j]).abs() < 4.0 * std,
            "in flight {axis}: {est} ± {std} vs {}",
            truth_s_v[j]
        );
    }
    // The onboard EKF3's XKF3/XKF4 records, in the air: exactly what make_bin.py wrote.
    let o = &s["onboard_ekf_innovations"];
    assert_eq!(o["filter"], "ardupilot_ekf3", "{}", s["onboard_ekf_reason"]);
    assert_eq!(o["scope"], "in_air");
    let core = &o["cores"][0];
    let want = &truth["onboard_ekf"];
    assert_eq!(core["records"], want["records_in_air"]);
    for (stat, tol) in [("rms", 1e-9), ("mean_nis", 1e-9)] {
        for (k, v) in want[stat].as_object().unwrap() {
            let (ours, theirs) = (core[stat][k].as_f64().unwrap(), v.as_f64().unwrap());
            assert!((ours / theirs - 1.0).abs() < tol, "{stat} {k}: {ours} vs {theirs}");
        }
    }
    // And the NIS is the simulated σ²/S within its sampling error (χ² with 3 / 2 / 1 degrees
    // of freedom per record, N records: relative σ √(2/(k N))), plus the 0.01 quantisation.
    let n = want["records_in_air"].as_f64().unwrap();
    for (k, dof) in [("vel", 3.0), ("pos_ne", 2.0), ("hgt", 1.0)] {
        let (ours, expect) = (
            core["mean_nis"][k].as_f64().unwrap(),
            want["expected_nis"][k].as_f64().unwrap(),
        );
        let tol = 4.0 * (2.0 / (dof * n)).sqrt() + 0.02;
        assert!(
            (ours / expect - 1.0).abs() < tol,
            "NIS {k}: {ours} vs {expect} (tol {tol})"
        );
    }
    // 150 s flown after 90 s on the ground.
    let air = s["time_in_air_s"].as_f64().unwrap();
    assert!((air - 150.0).abs() < 1.0, "time in air {air}");
    // The ground segment: 90 s less the trims, with zero-velocity feedback.
    let r = &s["at_rest"];
    assert!(r.is_object(), "{}", s["at_rest_reason"]);
    let dur = r["duration_s"].as_f64().unwrap();
    assert!((80.0..=90.0).contains(&dur), "at-rest duration {dur}");
    for j in 0..3 {
        let (est, std) = (r["s_v"][j].as_f64().unwrap(), r["s_v_std"][j].as_f64().unwrap());
        assert!(
            (est - truth_s_v[j]).abs() < 3.0 * std,
            "at rest axis {j}: {est} ± {std} vs {}",
            truth_s_v[j]
        );
        let allan_vrw = r["allan_vrw"][j].as_f64().unwrap();
        let truth_vrw = 60.0 * truth_s_v[j].sqrt();
        assert!(
            (allan_vrw / truth_vrw - 1.0).abs() < 0.1,
            "Allan VRW axis {j}: {allan_vrw} vs {truth_vrw}"
        );
    }
    // The other IMU instance is an independent sensor with the same noise.
    let (ok, stdout1, stderr) = vrwcal(&[
        "replay".as_ref(),
        bin.as_os_str(),
        "--json".as_ref(),
        "--imu".as_ref(),
        "1".as_ref(),
    ]);
    assert!(ok, "{stderr}");
    let s1: Value = serde_json::from_str(&stdout1).unwrap();
    assert_eq!(s1["sources"]["imu"], "DATAFLASH_IMU1");
    assert_ne!(s1["s_v"]["x"], s["s_v"]["x"]);
}

#[test]
fn a_folder_of_logs_replays_in_parallel_one_row_per_file_equal_to_its_single_replay() {
    require_python("numpy, pymavlink");
    let dir = tempfile::tempdir().unwrap();
    let fleet = dir.path().join("fleet");
    std::fs::create_dir_all(fleet.join("nested")).unwrap();
    let (a, _) = make_bin(
        &fleet,
        "a",
        &[
            "--duration-s",
            "60",
            "--still-s",
            "5",
            "--imu-rate-hz",
            "100",
            "--seed",
            "1",
        ],
    );
    let (b, _) = make_bin(
        &fleet.join("nested"),
        "b",
        &[
            "--style",
            "2014",
            "--duration-s",
            "60",
            "--still-s",
            "5",
            "--imu-rate-hz",
            "50",
            "--seed",
            "2",
        ],
    );
    // Not logs: ignored inside a folder (content, not extension, decides).
    std::fs::write(fleet.join("notes.bin"), b"flight notes").unwrap();
    std::fs::remove_file(fleet.join("a.json")).unwrap();
    std::fs::remove_file(fleet.join("nested/b.json")).unwrap();
    // Given explicitly, a log with no IMU data is its own row with its error.
    let broken = dir.path().join("broken.bin");
    std::fs::write(&broken, &std::fs::read(&a).unwrap()[..2000]).unwrap();

    let (ok, stdout, stderr) = vrwcal(&[
        "replay".as_ref(),
        fleet.as_os_str(),
        broken.as_os_str(),
        "--json".as_ref(),
    ]);
    assert!(!ok, "one file failed, so the exit status says so");
    assert!(stderr.contains("1 of 3 files"), "{stderr}");
    let rows: Vec<Value> = serde_json::from_str(&stdout).unwrap();
    let files: Vec<&str> = rows.iter().map(|r| r["file"].as_str().unwrap()).collect();
    assert_eq!(
        files,
        [a.to_str().unwrap(), b.to_str().unwrap(), broken.to_str().unwrap()]
    );
    assert!(rows[2]["error"].as_str().unwrap().contains("IMU"), "{}", rows[2]);
    // Regression: the 2014 log's flight (55 s at 50 Hz after its TAKEOFF event) is in the air
    // for the in-air selection, not held back as "taking off".
    let b_imu = rows[1]["imu_samples"].as_f64().unwrap();
    assert!(
        b_imu >= 0.9 * 55.0 * 50.0,
        "2014 log: {b_imu} IMU samples used in the air"
    );
    for (row, path) in rows[..2].iter().zip([&a, &b]) {
        let (ok, single, stderr) = vrwcal(&["replay".as_ref(), path.as_os_str(), "--json".as_ref()]);
        assert!(ok, "{stderr}");
        let single: Value = serde_json::from_str(&single).unwrap();
        assert_eq!(row, &single, "{}", path.display());
    }
    // The table and the CSV have one line per file and a header.
    let (_, table, _) = vrwcal(&["replay".as_ref(), fleet.as_os_str(), broken.as_os_str()]);
    assert_eq!(table.lines().count(), 4, "{table}");
    assert!(table.lines().nth(3).unwrap().contains("error"), "{table}");
    let (_, csv, _) = vrwcal(&["replay".as_ref(), fleet.as_os_str(), "--csv".as_ref()]);
    assert_eq!(csv.lines().count(), 3, "{csv}");
    assert!(csv.starts_with("file,vehicle,autopilot,time_in_air_s,s_v_x,s_v_x_std"));
}

#[test]
fn replay_of_the_px4_sample_ulog_reads_it_as_px4() {
    let path = repo().join("tests/fixtures/logs/px4-sample-log-small.ulg");
    let (_, stdout, stderr) = vrwcal(&["replay".as_ref(), path.as_os_str(), "--json".as_ref()]);
    // A 13-second log may be too short for an estimate; either way it is read as PX4's.
    match serde_json::from_str::<Value>(&stdout) {
        Ok(s) => {
            assert_eq!(s["log_kind"], "ulog");
            assert_eq!(s["autopilot"], "px4");
            assert_eq!(s["sources"]["imu"], "ULOG_SENSOR_COMBINED");
        }
        Err(_) => assert!(stderr.contains("feedback") || stderr.contains("interval"), "{stderr}"),
    }
}

// The fuzz target's body, shared so CI exercises it on stable without cargo-fuzz.
include!("../fuzz/fuzz_body.rs");

#[test]
fn log_readers_never_panic_on_random_truncated_or_mutated_input() {
    require_python("numpy, pymavlink");
    let mut rng = Lcg(2026);
    // Noise, and noise made of DataFlash / ULog header bytes.
    for _ in 0..800 {
        let len = rng.below(600) as usize;
        let small = rng.below(2) == 0;
        let data: Vec<u8> = (0..len)
            .map(|_| {
                let b = rng.next_u32() as u8;
                if small {
                    [0xA3, 0x95, 0x80, 0x00, 0x59, b][rng.below(6) as usize]
                } else {
                    b
                }
            })
            .collect();
        logs_fuzz_body(&data);
    }
    // Valid logs of both eras, every truncation length of the head, and mutations.
    let dir = tempfile::tempdir().unwrap();
    let (cur, _) = make_bin(
        dir.path(),
        "cur",
        &[
            "--duration-s",
            "1",
            "--imu-rate-hz",
            "50",
            "--imus",
            "3",
            // ISBH/ISBD and XKF3/XKF4 records too.
            "--batch-rate-hz",
            "400",
            "--batch-samples",
            "40",
            "--batch-every-s",
            "0.5",
            "--ekf-rate-hz",
            "10",
        ],
    );
    let (old, _) = make_bin(
        dir.path(),
        "old",
        &["--style", "2014", "--duration-s", "1", "--imu-rate-hz", "50"],
    );
    let ulg = std::fs::read(repo().join("tests/fixtures/logs/px4-sample-log-small.ulg")).unwrap();
    let valids = [
        std::fs::read(cur).unwrap(),
        std::fs::read(old).unwrap(),
        ulg[..24_000].to_vec(),
    ];
    for valid in &valids {
        logs_fuzz_body(valid);
        for cut in (0..valid.len().min(3000)).step_by(7) {
            logs_fuzz_body(&valid[..cut]);
        }
        for _ in 0..400 {
            logs_fuzz_body(&mutate(valid, &mut rng));
        }
    }
}

#[test]
fn px4_onboard_innovations_match_pyulog_on_the_sample_log() {
    use vrwcal::logs::onboard_ekf::{OnboardEkfSummary, OnboardFilter};
    require_python("numpy, pyulog");
    let path = repo().join("tests/fixtures/logs/px4-sample-log-small.ulg");
    // Only the EKF records, so the scope is the whole log as the oracle takes it.
    let mut onboard = OnboardEkfSummary::default();
    read_log(
        &path,
        &LogOptions::default(),
        &mut |item| {
            if matches!(item, LogItem::Ekf(_)) {
                onboard.push(&item);
            }
        },
        &mut |_| {},
    )
    .unwrap();
    let ours = onboard.finish().unwrap();
    assert_eq!(ours.filter, OnboardFilter::Px4Ekf2);
    assert_eq!(ours.scope, "whole_log");
    let py = python_json("px4_innovations.py", &[&path]);
    let core = &ours.cores[0];
    assert_eq!(core.records, py["records"].as_u64().unwrap());
    for stat in ["rms", "mean_nis"] {
        let theirs = py[stat].as_object().unwrap();
        let mine = if stat == "rms" { &core.rms } else { &core.mean_nis };
        assert_eq!(
            mine.keys().collect::<Vec<_>>(),
            theirs.keys().collect::<Vec<_>>(),
            "{stat} components"
        );
        for (k, v) in theirs {
            let v = v.as_f64().unwrap();
            assert!(
                (mine[k] / v - 1.0).abs() < 1e-9,
                "{stat} {k}: {} vs pyulog {v}",
                mine[k]
            );
        }
    }
}

#[test]
fn batch_sampler_accelerometer_batches_are_read_at_their_rate_and_multiplier() {
    require_python("numpy, pymavlink");
    let dir = tempfile::tempdir().unwrap();
    let (bin, truth) = make_bin(
        dir.path(),
        "batches",
        &[
            "--duration-s",
            "10",
            "--imu-rate-hz",
            "100",
            "--batch-rate-hz",
            "1000",
            "--batch-samples",
            "1000",
        ],
    );
    let want = &truth["accel_batches"];
    let (items, _, stats) = read_items(&bin, 0);
    let samples: Vec<_> = items
        .iter()
        .filter_map(|i| match i {
            LogItem::BatchAccel(b) => Some(*b),
            _ => None,
        })
        .collect();
    assert_eq!(samples.len() as u64, want["samples"].as_u64().unwrap());
    // Every value is raw / mul as written (the 1000-sample batch spans 32 ISBD records, the
    // last one partly filled).
    for j in 0..3 {
        let sum: f64 = samples.iter().map(|s| s.specific_force_body_mps2[j]).sum();
        let theirs = want["sum"][j].as_f64().unwrap();
        assert!(
            (sum - theirs).abs() < 1e-6 * theirs.abs().max(1.0),
            "axis {j}: {sum} vs {theirs}"
        );
    }
    // Samples within a batch are 1 ms apart, at the sensor's rate.
    assert_eq!(samples[1].time_us - samples[0].time_us, 1000);
    assert_eq!(samples[999].time_us - samples[0].time_us, 999_000);
    let b = &stats.accel_batches[&0];
    assert_eq!(b.batches, want["batches"].as_u64().unwrap());
    assert_eq!(b.samples, samples.len() as u64);
    assert_eq!(b.rate_hz, 1000.0);
    assert_eq!(b.multiplier, want["multiplier"].as_f64().unwrap());
    assert_eq!(stats.gyro_batches, 0);
    // The IMU records are unaffected.
    assert_eq!(stats.imu[&0].samples, truth["n_imu"].as_u64().unwrap());
}

#[test]
fn ekf2_test_ratios_logged_as_centi_fields_give_the_same_nis() {
    use vrwcal::logs::onboard_ekf::{OnboardEkfSummary, OnboardFilter};
    require_python("numpy, pymavlink");
    let dir = tempfile::tempdir().unwrap();
    let (bin, truth) = make_bin(
        dir.path(),
        "ekf2",
        &[
            "--duration-s",
            "60",
            "--still-s",
            "10",
            "--imu-rate-hz",
            "50",
            "--ekf-rate-hz",
            "10",
            "--ekf-filter",
            "2",
        ],
    );
    let mut onboard = OnboardEkfSummary::default();
    read_log(
        &bin,
        &LogOptions::default(),
        &mut |item| onboard.push(&item),
        &mut |_| {},
    )
    .unwrap();
    let o = onboard.finish().unwrap();
    assert_eq!(o.filter, OnboardFilter::ArdupilotEkf2);
    assert_eq!(o.scope, "in_air");
    let want = &truth["onboard_ekf"];
    assert_eq!(o.cores[0].records, want["records_in_air"].as_u64().unwrap());
    for (k, v) in want["mean_nis"].as_object().unwrap() {
        let (ours, theirs) = (o.cores[0].mean_nis[k], v.as_f64().unwrap());
        assert!((ours / theirs - 1.0).abs() < 1e-9, "NIS {k}: {ours} vs {theirs}");
    }
}

/// Issue 19, item 5: an in-flight noise beyond EK3_ACC_P_NSE's maximum is said first, as a
/// finding, with the log's vibration evidence (VIBE levels and clipping, exactly as make_bin.py
/// wrote them) and what people do about it; the value is never recommended.
#[test]
fn an_out_of_range_flight_gets_the_vibration_evidence_of_its_vibe_records() {
    require_python("numpy, pymavlink");
    let dir = tempfile::tempdir().unwrap();
    let (bin, truth) = make_bin(
        dir.path(),
        "shaky",
        &[
            "--duration-s",
            "200",
            "--still-s",
            "20",
            "--imu-rate-hz",
            "200",
            "--imus",
            "2",
            "--seed",
            "8",
            // √(S_v / dt) ≈ 2.2 m/s² at dt = 0.0125 s: beyond EK3_ACC_P_NSE's maximum of 1.
            "--s-v",
            "0.06",
            "0.06",
            "0.06",
            "--vibe",
            "45",
            "38",
            "72",
            "--vibe-clips",
            "12",
        ],
    );
    let (ok, stdout, stderr) = vrwcal(&["replay".as_ref(), bin.as_os_str(), "--json".as_ref()]);
    assert!(ok, "{stderr}");
    let s: Value = serde_json::from_str(&stdout).unwrap();
    let v = &s["vibration"];
    assert_eq!(v["source"], "ardupilot_vibe", "{v}");
    // One record per IMU at 10 Hz; the levels of the IMU in use (0) only.
    assert_eq!(v["samples"], truth["vibe"]["records_per_imu"], "{v}");
    for (j, level) in [45.0, 38.0, 72.0].iter().enumerate() {
        for stat in ["median_mps2", "p95_mps2", "max_mps2"] {
            assert_eq!(v[stat][j].as_f64(), Some(*level), "{stat}[{j}]: {v}");
        }
    }
    assert_eq!(v["clipping_per_imu"]["0"], truth["vibe"]["clips_imu0"], "{v}");
    assert_eq!(v["clipping_per_imu"]["1"], 0, "{v}");
    assert!(s["recommendation"].is_null());
    assert_eq!(s["params"]["clamped"], true, "{}", s["params"]);
    let first = s["verdict"]["reasons"][0].as_str().unwrap_or("");
    assert!(first.starts_with("effective in-flight accelerometer noise"), "{first}");
    let evidence: Vec<&str> = s["out_of_range_evidence"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e.as_str().unwrap())
        .collect();
    assert!(
        evidence[0].contains("severe (above 60 m/s²)") && evidence[0].contains("consistent with the noise found"),
        "{evidence:?}"
    );
    assert!(evidence[0].contains("accelerometer clipping"), "{evidence:?}");
    assert!(
        evidence[1].contains("EK3_ACC_P_NSE would need") && evidence[1].contains("notch filters"),
        "{evidence:?}"
    );
}
