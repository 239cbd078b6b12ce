//! At-rest calibration of telemetry logs: `vrwcal replay` of a .tlog from the independent
//! Python vehicle `sitl/make_tlog.py --stationary` (pymavlink + numpy), standing still on the
//! bench with known accelerometer noise.
//!
//! The truth an at-rest calibration of RAW_IMU should find per axis is the sensor's S_v plus the
//! white noise of the 1 mg rounding, LSB²/(12·rate) (the generator's `at_rest_s_v_m2ps3`). Checks
//! (the issue's): the estimate within 3 of its own reported σ of the truth, relative σ ≤ 5 %, and
//! the Allan VRW within 10 % of the truth's. 300 s at 100 Hz give 2 960 zero-velocity intervals,
//! a relative σ near √(2/2960)·1.2 ≈ 3.2 %; the Allan variance at τ = 1 s alone has a relative
//! σ of √(2/edf) ≈ 7 % (edf ≈ 1.5·N/m = 440), and the fitted line over τ = 0.01-30 s is far
//! tighter (measured over six seeds: within 3.3 %).

mod common;
use common::{replay_json, require_python, run_python, simulate_log};
use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;

/// Writes a tlog with `args` into `dir`; returns its path and truth JSON.
fn make_tlog(dir: &Path, name: &str, args: &[&str]) -> (PathBuf, Value) {
    simulate_log("sitl/make_tlog.py", dir, name, "tlog", args)
}

/// `vrwcal replay FILE --json ARGS`: the parsed summary (the run must succeed).
fn replay(file: &Path, args: &[&std::ffi::OsStr]) -> Value {
    replay_json(file, args)
}

/// The at-rest figure of `s` against the per-axis truth, with the tolerances.
fn assert_at_rest_recovers(s: &Value, truth: &[f64]) {
    let r = &s["at_rest"];
    assert!(r.is_object(), "no at-rest figure: {}", s["at_rest_reason"]);
    for (j, t) in truth.iter().enumerate() {
        let (est, std) = (r["s_v"][j].as_f64().unwrap(), r["s_v_std"][j].as_f64().unwrap());
        assert!(
            (est - t).abs() < 3.0 * std,
            "axis {j}: {est:.4e} ± {std:.2e} vs truth {t:.4e} ({:.1} σ)",
            (est - t) / std
        );
        assert!(std / est <= 0.05, "axis {j}: relative σ {:.3}", std / est);
        let allan_vrw = r["allan_vrw"][j].as_f64().expect("an Allan white-noise line");
        let truth_vrw = 60.0 * t.sqrt();
        assert!(
            (allan_vrw / truth_vrw - 1.0).abs() < 0.10,
            "axis {j}: Allan VRW {allan_vrw:.4} vs truth {truth_vrw:.4} m/s/√h"
        );
    }
}

fn truth_of(truth: &Value) -> Vec<f64> {
    truth["at_rest_s_v_m2ps3"]
        .as_array()
        .expect("a stationary truth")
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect()
}

#[test]
fn a_standing_tlog_gives_the_at_rest_s_v_and_allan_figure_of_its_truth() {
    let dir = tempfile::tempdir().unwrap();
    // 250-350 µg/√Hz parts; at 100 Hz their per-sample σ is 1.7-2.5 mg, several 1 mg steps.
    let (tlog, truth) = make_tlog(
        dir.path(),
        "bench",
        &[
            "--stationary",
            "--duration-s",
            "300",
            "--imu-rate-hz",
            "100",
            "--s-v",
            "3e-6",
            "4e-6",
            "6e-6",
            "--seed",
            "3",
        ],
    );
    let figures = dir.path().join("figures");
    let s = replay(&tlog, &["--out".as_ref(), figures.as_os_str()]);
    assert_eq!(s["log_kind"], "tlog");
    assert_at_rest_recovers(&s, &truth_of(&truth));
    let r = &s["at_rest"];
    assert_eq!(r["forced"], false);
    assert_eq!(r["imu_source"], "RAW_IMU");
    // Found by the detector: the whole 300 s less the 2 s trims at each end, within a window.
    let dur = r["duration_s"].as_f64().unwrap();
    assert!((294.0..=297.0).contains(&dur), "at-rest duration {dur}");
    // The rounding term the summary states is the generator's.
    let q = r["quantisation_s_v"].as_f64().unwrap();
    let want = truth["accel_quantisation_psd_m2ps3"].as_f64().unwrap();
    assert!((q / want - 1.0).abs() < 1e-3, "{q} vs {want}");
    // The EKF parameter it implies is information, √(S_v,max / 12.5 ms), never a recommendation.
    let p = &r["implied_ekf_param"];
    assert_eq!(p["name"], "EK3_ACC_P_NSE");
    let s_max = (0..3).map(|j| r["s_v"][j].as_f64().unwrap()).fold(0.0, f64::max);
    assert!((p["unclamped"].as_f64().unwrap() - (s_max / 0.0125).sqrt()).abs() < 1e-9);
    assert!(s["recommendation"].is_null());
    // allan.png: one 1000 × 400 panel per body axis (the IHDR chunk's size).
    let png = std::fs::read(figures.join("allan.png")).expect("allan.png is written");
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    let size = |at: usize| u32::from_be_bytes(png[at..at + 4].try_into().unwrap());
    assert_eq!((size(16), size(20)), (1000, 3 * 400));

    // --at-rest takes the whole recording, untrimmed.
    let forced = replay(&tlog, &["--at-rest".as_ref()]);
    assert_at_rest_recovers(&forced, &truth_of(&truth));
    assert_eq!(forced["at_rest"]["forced"], true);
    let dur = forced["at_rest"]["duration_s"].as_f64().unwrap();
    assert!((dur - 300.0).abs() < 0.05, "forced duration {dur}");

    // The table says the same, with the at-rest lines of onboard logs.
    let out = Command::new(env!("CARGO_BIN_EXE_vrwcal"))
        .arg("replay")
        .arg(&tlog)
        .output()
        .expect("vrwcal runs");
    let table = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{table}");
    assert!(table.contains("at rest: 29"), "{table}");
    assert!(table.contains("from RAW_IMU"), "{table}");
    assert!(table.contains("information only"), "{table}");
}

/// Issue 20's measured defect: ArduPilot's RAW_IMU is behind INS_ACCEL_FILTER (20 Hz), and at
/// rest its 100 Hz samples read 0.89-0.93× the truth. With the filter's autocovariance the
/// figure is the sensor's (plus the white 1 mg rounding, which comes after the filter); the
/// Kalibr file says the same numbers and parses as YAML.
#[test]
fn a_filtered_standing_tlog_gives_the_sensors_s_v_and_a_kalibr_file_with_it() {
    common::require_python_modules("pymavlink, numpy, yaml");
    let dir = tempfile::tempdir().unwrap();
    let s_v = [3e-6, 4e-6, 6e-6];
    let (tlog, truth) = make_tlog(
        dir.path(),
        "filtered",
        &[
            "--stationary",
            "--duration-s",
            "600",
            "--imu-rate-hz",
            "100",
            "--imu-filter-hz",
            "20",
            "--s-v",
            "3e-6",
            "4e-6",
            "6e-6",
            "--seed",
            "5",
        ],
    );
    let q = truth["accel_quantisation_psd_m2ps3"].as_f64().unwrap();
    let want: Vec<f64> = s_v.iter().map(|s| s + q).collect();
    let yaml = dir.path().join("imu.yaml");
    let s = replay(&tlog, &["--at-rest".as_ref(), "--imu-yaml".as_ref(), yaml.as_os_str()]);
    let r = &s["at_rest"];
    assert_eq!(r["accel_filter"]["applied"], true, "{}", r["accel_filter"]);
    assert_eq!(r["estimator"], "interval_sums");
    for (j, t) in want.iter().enumerate() {
        let (est, std) = (r["s_v"][j].as_f64().unwrap(), r["s_v_std"][j].as_f64().unwrap());
        let cm = r["s_v_cm"][j].as_f64().unwrap();
        eprintln!(
            "axis {j}: S_v {:.4}× truth ({:+.2} σ, rel σ {:.3}); Allan {:.4}×; covariance matching through the filter {:.4}×",
            est / t,
            (est - t) / std,
            std / est,
            r["allan_s_v"][j].as_f64().unwrap() / t,
            cm / t
        );
    }
    assert_at_rest_recovers(&s, &want);
    // make_tlog's gyro is the noise-free truth: 0 mrad/s at rest, nothing to measure.
    assert!(r["gyro"].is_null() && r["gyro_reason"].is_string(), "{}", r["gyro"]);
    // The file: Kalibr's keys, the worst axis's √S_v, the terms 600 s cannot show as null.
    let out = std::process::Command::new("python3")
        .args([
            "-c",
            "import json, sys, yaml; print(json.dumps(yaml.safe_load(open(sys.argv[1]))))",
        ])
        .arg(&yaml)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let k: Value = serde_json::from_slice(&out.stdout).unwrap();
    let worst = (0..3).map(|j| r["s_v"][j].as_f64().unwrap()).fold(0.0, f64::max).sqrt();
    let density = k["accelerometer_noise_density"].as_f64().unwrap();
    assert!((density / worst - 1.0).abs() < 1e-5, "{density} vs {worst}");
    assert!(k["accelerometer_random_walk"].is_null(), "{k}");
    assert!(
        k["gyroscope_noise_density"].is_null() && k["gyroscope_random_walk"].is_null(),
        "{k}"
    );
    assert!((k["update_rate"].as_f64().unwrap() - 100.0).abs() < 0.5, "{k}");
    let text = std::fs::read_to_string(&yaml).unwrap();
    assert!(text.contains("600 s") && text.contains("INS_ACCEL_FILTER"), "{text}");
}

#[test]
fn a_flying_tlog_has_no_at_rest_figure_and_says_why() {
    let dir = tempfile::tempdir().unwrap();
    let (tlog, _) = make_tlog(dir.path(), "flight", &["--duration-s", "120", "--seed", "4"]);
    let s = replay(&tlog, &[]);
    assert!(s["at_rest"].is_null());
    assert!(
        s["at_rest_reason"].as_str().unwrap().contains("no at-rest segment"),
        "{}",
        s["at_rest_reason"]
    );
    // The in-flight estimate is unaffected by the at-rest pass.
    assert!(s["s_v"]["x"].as_f64().is_some(), "{s}");
}

/// `MessageEvents` is the pipeline's front half: a flight's messages decoded by it and pushed as
/// events give the pipeline exactly the estimate `push_message` gives (the at-rest pass of a
/// tlog and a live link see the events the in-flight pipeline sees).
#[test]
fn message_events_are_the_events_the_pipeline_makes_of_the_same_messages() {
    use vrwcal::estimators::Method;
    use vrwcal::ingest::messages::{MessageEvents, MessageItem};
    use vrwcal::params::Autopilot;
    use vrwcal::pipeline::{Pipeline, PipelineConfig};
    use vrwcal::tlog::{TlogItem, TlogReader};

    let dir = tempfile::tempdir().unwrap();
    // Take-off and landing (landed state, armed flag), GPS in Unix time (put on boot time).
    let (tlog, _) = make_tlog(
        dir.path(),
        "flight",
        &[
            "--duration-s",
            "150",
            "--ground-s",
            "20",
            "--gps-unix-time",
            "--seed",
            "9",
        ],
    );
    let config = PipelineConfig::embedded(Autopilot::Ardupilot, Method::Ml)
        .with_latency_mode(Some(vrwcal::ingest::latency_options::LatencyMode::Fixed(0.0)));
    let mut whole = Pipeline::new(config.clone(), "messages");
    let mut by_events = Pipeline::new(config, "events");
    let mut events = MessageEvents::new(Some(Autopilot::Ardupilot));
    let mut n_events = 0u64;
    for item in TlogReader::new(std::fs::File::open(&tlog).unwrap()) {
        let TlogItem::Record(r) = item.unwrap() else {
            continue;
        };
        whole.push_message(r.unix_us, &r.header, &r.message);
        match events.push(r.unix_us, &r.header, &r.message) {
            MessageItem::Event(e) => {
                n_events += 1;
                by_events.push_event(e);
            }
            MessageItem::Param { name, value } => by_events.push_param(&name, value),
            _ => {}
        }
    }
    whole.finish();
    by_events.finish();
    assert!(n_events > 10_000, "{n_events}");
    let (a, b) = (whole.summary(), by_events.summary());
    assert_eq!(a.imu_samples, b.imu_samples);
    assert_eq!(a.epochs, b.epochs);
    assert!(!a.s_v.is_empty());
    assert_eq!(a.s_v, b.s_v);
    assert_eq!(a.s_v_std, b.s_v_std);
    assert_eq!(whole.vehicle_params(), by_events.vehicle_params());
}

/// One at-rest path for every format: the ground segment of a simulated DataFlash log
/// (`sitl/parity/make_bin.py`, 90 s on the ground) and of the tlog a ground station would have
/// recorded of it (`sitl/bin_to_tlog.py`, pymavlink's DFReader and encoder) give the same
/// at-rest S_v. They are the same samples but for a window at the segment's ends and the tlog's
/// 1 mg rounding (4e-8 m²/s³ at 200 Hz, 0.004 % here), so they agree far inside one σ
/// (measured: 0.1-0.2 σ); the truth is 1e-3 / 1e-3 / 2e-3 m²/s³, within 3 σ of both.
#[test]
fn the_ground_segment_of_a_bin_and_of_its_tlog_give_the_same_at_rest_s_v() {
    require_python();
    let dir = tempfile::tempdir().unwrap();
    let (bin, tlog) = (dir.path().join("g.bin"), dir.path().join("g.tlog"));
    let truth = [1e-3, 1e-3, 2e-3];
    for (script, args) in [
        (
            "sitl/parity/make_bin.py",
            vec![
                "--out".into(),
                bin.clone().into_os_string(),
                "--truth-out".into(),
                dir.path().join("g.json").into_os_string(),
            ]
            .into_iter()
            .chain(
                [
                    "--duration-s",
                    "240",
                    "--still-s",
                    "90",
                    "--imu-rate-hz",
                    "200",
                    "--seed",
                    "5",
                ]
                .map(Into::into),
            )
            .chain(["--s-v", "1e-3", "1e-3", "2e-3"].map(Into::into))
            .collect::<Vec<std::ffi::OsString>>(),
        ),
        (
            "sitl/bin_to_tlog.py",
            vec![bin.clone().into_os_string(), tlog.clone().into_os_string()],
        ),
    ] {
        run_python(script, &args);
    }
    let (b, t) = (replay(&bin, &[]), replay(&tlog, &[]));
    let (rb, rt) = (&b["at_rest"], &t["at_rest"]);
    assert!(rb.is_object(), "{}", b["at_rest_reason"]);
    assert!(rt.is_object(), "{}", t["at_rest_reason"]);
    assert_eq!(rt["imu_source"], "RAW_IMU");
    let dur = |r: &Value| r["duration_s"].as_f64().unwrap();
    assert!((dur(rb) - dur(rt)).abs() <= 2.0, "{} vs {}", dur(rb), dur(rt));
    for (j, truth) in truth.iter().enumerate() {
        let (sb, eb) = (rb["s_v"][j].as_f64().unwrap(), rb["s_v_std"][j].as_f64().unwrap());
        let (st, et) = (rt["s_v"][j].as_f64().unwrap(), rt["s_v_std"][j].as_f64().unwrap());
        assert!(
            (sb - st).abs() < eb.min(et),
            "axis {j}: .bin {sb:.4e} ± {eb:.1e}, .tlog {st:.4e} ± {et:.1e}"
        );
        assert!(
            (st - truth).abs() < 3.0 * et,
            "axis {j}: .tlog {st:.4e} ± {et:.1e} vs {truth}"
        );
    }
}
