//! `vrwcal run --at-rest`, live bench calibration, against the in-process fake ArduCopter standing
//! still (`FakeVehicleConfig::stationary`) on loopback UDP (port 0): the driver itself, and the
//! binary as a user runs it. Every wait has a timeout; the vehicle's noise is seeded.
//!
//! Truth: the fake vehicle's RAW_IMU carries white noise of PSD S_v per body axis, rounded to
//! whole milli-g, which adds white noise of LSB²/(12·rate) (LSB = 9.80665e-3 m/s²; Widrow's
//! model, valid here as the per-sample σ is 1.7-2.4 LSB at 100 Hz). Checks (the issue's): every
//! axis within 3 of its own reported σ of S_v + LSB²/(12·rate), relative σ ≤ 5 % (the run
//! stops by itself at 4 %), the Allan VRW within 10 % of the truth's (the Allan variance at
//! τ = 1 s alone has a relative σ of √(2/edf) ≈ 9 % for 190 s at 100 Hz, edf ≈ 1.5·N/m; the
//! fitted line over τ = 0.01-20 s is far tighter), and no PARAM_SET ever sent.

use std::net::SocketAddr;
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use vrwcal::at_rest::StopRule;
use vrwcal::link::driver::{self, PipelineChoice, RunEnd, RunOptions};
use vrwcal::link::fake_vehicle::{FakeVehicle, FakeVehicleConfig, Pace, loopback_ground_station};
use vrwcal::link::session::{SessionConfig, WriteMode};

/// Simulated seconds per wall second while the vehicle sends nothing (it runs in lockstep with
/// the calibrator otherwise). Regression: at `speed` × the wall clock, these two tests side by
/// side on a 2-core machine lost datagrams (a dropped IMU sample held over two periods reads as
/// extra noise: axis y came out +16 %, 3.6 σ, in one CI run) and had to run one at a time; in
/// lockstep at most a window of data is in flight, so nothing is lost and they run side by side.
const FAST: f64 = 40.0;
/// Upper bound on any one run (CI must never hang).
const RUN_LIMIT: Duration = Duration::from_secs(150);
/// True accelerometer PSD per body axis (m²/s³): 250-350 µg/√Hz parts.
const S_V: [f64; 3] = [3e-6, 4e-6, 6e-6];
/// The IMU rate the run asks for (the session's default), Hz.
const IMU_RATE_HZ: f64 = 100.0;
/// One milli-g (ArduPilot's RAW_IMU unit), m/s².
const LSB_MPS2: f64 = 9.80665e-3;

/// What an at-rest calibration of the RAW_IMU stream should find per axis.
fn truth() -> [f64; 3] {
    S_V.map(|s| s + LSB_MPS2 * LSB_MPS2 / (12.0 * IMU_RATE_HZ))
}

fn standing_vehicle(seed: u64) -> FakeVehicleConfig {
    FakeVehicleConfig {
        stationary: true,
        speed: FAST,
        pace: Pace::LOCKSTEP,
        seed,
        s_v_m2s3: S_V,
        ..FakeVehicleConfig::default()
    }
}

async fn vehicle(config: FakeVehicleConfig) -> (FakeVehicle, SocketAddr) {
    FakeVehicle::on_loopback(config, None).await.unwrap()
}

/// The checks of one axis.
fn assert_recovers(axis: usize, s_v: f64, std: f64, allan_vrw: Option<f64>) {
    let t = truth()[axis];
    assert!(
        (s_v - t).abs() < 3.0 * std,
        "axis {axis}: {s_v:.4e} ± {std:.2e} vs truth {t:.4e} ({:.1} σ)",
        (s_v - t) / std
    );
    assert!(std / s_v <= 0.05, "axis {axis}: relative σ {:.3}", std / s_v);
    let allan = allan_vrw.expect("an Allan white-noise line");
    let truth_vrw = 60.0 * t.sqrt();
    assert!(
        (allan / truth_vrw - 1.0).abs() < 0.10,
        "axis {axis}: Allan VRW {allan:.4} vs truth {truth_vrw:.4} m/s/√h"
    );
}

/// One live at-rest run of the driver against the standing vehicle of `seed`.
async fn run_at_rest(seed: u64) -> (driver::RunReport, vrwcal::link::fake_vehicle::VehicleLog) {
    let (v, addr) = vehicle(standing_vehicle(seed)).await;
    let link = Arc::new(loopback_ground_station(addr, None).await.unwrap());
    let options = RunOptions {
        input: "loopback".to_string(),
        session: SessionConfig {
            write_mode: WriteMode::Off,
            ..SessionConfig::default()
        },
        pipeline: PipelineChoice::AtRest(StopRule {
            max_rel_std: Some(0.04),
            min_duration_s: vrwcal::at_rest::MIN_LIVE_DURATION_S,
        }),
        // A bound only: the stop rule ends the run after about 190 s simulated, 5 s of wall time.
        duration: Some(Duration::from_secs(60)),
        connect_timeout: Duration::from_secs(5),
        state_file: None,
        log: None,
        tlog: None,
        status_line: false,
        asker: None,
    };
    let report = tokio::time::timeout(RUN_LIMIT, driver::run(link, std::future::pending(), options))
        .await
        .expect("run ended within its limit")
        .unwrap();
    (report, v.stop().await.unwrap())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_standing_vehicle_is_calibrated_live_until_the_stop_rule_and_never_written() {
    let (report, log) = run_at_rest(11).await;
    assert_eq!(report.ended, RunEnd::AtRestDone, "{:?}", report.at_rest_reason);
    let a = report.at_rest.as_ref().expect("an at-rest figure");
    eprintln!("{a}");
    assert!(a.forced);
    assert!(a.duration_s >= vrwcal::at_rest::MIN_LIVE_DURATION_S, "{}", a.duration_s);
    assert!((a.imu_rate_hz / IMU_RATE_HZ - 1.0).abs() < 0.02, "{}", a.imu_rate_hz);
    for j in 0..3 {
        assert_recovers(j, a.s_v[j], a.s_v_std[j], a.allan_vrw[j]);
        assert!(a.s_v_std[j] / a.s_v[j] <= 0.04 + 1e-12);
    }
    // The vehicle stood still all along: no doubt raised.
    assert!(report.at_rest_warnings.is_empty(), "{:?}", report.at_rest_warnings);
    // The parameter it implies is stated, never written.
    assert!(a.implied_ekf_param.is_some());
    assert!(report.recommendation.is_none());
    assert!(report.session.writes.is_empty(), "{:?}", report.session.writes);
    assert!(log.param_sets.is_empty(), "PARAM_SET sent: {:?}", log.param_sets);
    // The progress history (for run.png) is the at-rest estimate.
    assert!(!report.history.is_empty());
}

/// Runs the `vrwcal` binary with `args` (stdin not a terminal), killed at `limit`; returns
/// (exit code, stdout, stderr).
fn vrwcal(args: &[&std::ffi::OsStr], limit: Duration) -> (Option<i32>, String, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_vrwcal"))
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("vrwcal starts");
    let started = Instant::now();
    loop {
        if child.try_wait().expect("wait").is_some() {
            let out = child.wait_with_output().expect("output");
            return (
                out.status.code(),
                String::from_utf8_lossy(&out.stdout).into_owned(),
                String::from_utf8_lossy(&out.stderr).into_owned(),
            );
        }
        if started.elapsed() > limit {
            child.kill().ok();
            panic!("vrwcal {args:?} did not end within {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn run_at_rest_prints_the_at_rest_figure_draws_allan_png_and_never_writes() {
    let (v, addr) = vehicle(standing_vehicle(12)).await;
    let dir = tempfile::tempdir().unwrap();
    let out_dir = dir.path().join("figures");
    let connect = format!("udpout:{addr}");
    let args: Vec<std::ffi::OsString> = [
        "run",
        "--connect",
        &connect,
        "--at-rest",
        "--at-rest-rel-std",
        "0.04",
        "--duration",
        "60",
        "--json",
        "--out",
    ]
    .iter()
    .map(Into::into)
    .chain([out_dir.clone().into_os_string()])
    .collect();
    let (code, stdout, stderr) = tokio::task::spawn_blocking(move || {
        let refs: Vec<&std::ffi::OsStr> = args.iter().map(|a| a.as_os_str()).collect();
        vrwcal(&refs, RUN_LIMIT)
    })
    .await
    .unwrap();
    let log = v.stop().await.unwrap();
    assert_eq!(code, Some(0), "{stderr}");
    let s: serde_json::Value = serde_json::from_str(&stdout).expect("one JSON object");
    assert_eq!(s["ended"], "at_rest_done", "{stdout}");
    let a = &s["at_rest"];
    assert!(a.is_object(), "{}", s["at_rest_reason"]);
    for j in 0..3 {
        assert_recovers(
            j,
            a["s_v"][j].as_f64().unwrap(),
            a["s_v_std"][j].as_f64().unwrap(),
            a["allan_vrw"][j].as_f64(),
        );
        assert!(a["density_ug_per_rthz"][j].as_f64().unwrap() > 0.0);
    }
    assert!(a["duration_s"].as_f64().unwrap() >= 120.0);
    assert!(s["recommendation"].is_null());
    assert!(log.param_sets.is_empty(), "PARAM_SET sent: {:?}", log.param_sets);
    let png = std::fs::read(out_dir.join("allan.png")).expect("allan.png is written");
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
}

#[test]
fn at_rest_with_a_write_mode_is_a_bad_argument_before_any_io() {
    let args = ["run", "--connect", "udpin:127.0.0.1:0", "--at-rest", "--write", "auto"].map(std::ffi::OsStr::new);
    let (code, _, stderr) = vrwcal(&args, Duration::from_secs(20));
    assert_eq!(code, Some(2), "{stderr}");
    assert!(stderr.contains("never writes"), "{stderr}");
}

/// Regression (2026-12-21): the same seed gave a different figure about one run in ten, and
/// failed at 3 σ, because where the vehicle switched its IMU rate and where the run stopped
/// followed the wall clock (the driver's 100 ms tick), not the messages. Now the rate requests
/// go out on the messages that answer the last one, the lockstep vehicle acts on them at the
/// end of the interval they answered, and the stop rule is checked at every sample: two runs of
/// one seed are the same calibration, bit for bit, however busy the machine is.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_same_standing_vehicle_twice_gives_the_identical_figure() {
    let (first, first_log) = run_at_rest(13).await;
    let (second, second_log) = run_at_rest(13).await;
    assert_eq!(
        first_log.requests, second_log.requests,
        "the vehicle was asked different things at different times"
    );
    let (a, b) = (first.at_rest.expect("a figure"), second.at_rest.expect("a figure"));
    assert_eq!(
        a.duration_s.to_bits(),
        b.duration_s.to_bits(),
        "{} vs {} s",
        a.duration_s,
        b.duration_s
    );
    for j in 0..3 {
        assert_eq!(
            a.s_v[j].to_bits(),
            b.s_v[j].to_bits(),
            "axis {j}: {:e} vs {:e}",
            a.s_v[j],
            b.s_v[j]
        );
        assert_eq!(a.s_v_std[j].to_bits(), b.s_v_std[j].to_bits(), "axis {j}");
    }
}
