//! The live calibrator against the in-process fake ArduCopter on loopback UDP (port 0): discovery,
//! guarded and confirmed writes, faults, signing, revert. Every wait has a timeout; the vehicle's
//! noise is seeded; statistical tolerances come from the σ the estimator reports.
//!
//! Topology: the vehicle listens (`udpin` on 127.0.0.1:0) and answers the last sender, as a
//! MAVProxy `--out` or SITL serial port does; each calibrator sends to it (`udpout`), so a second
//! calibrator (revert) reaches the same vehicle.

use std::future::Future;
use std::net::{SocketAddr, UdpSocket};
use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use vrwcal::estimators::Method;
use vrwcal::ingest::assemble::NoiseOverride;
use vrwcal::link::connection::{Link, Signing, SigningKey};
use vrwcal::link::driver::{self, PipelineChoice, RevertOptions, RunError, RunOptions, RunReport};
use vrwcal::link::fake_vehicle::{
    FakeVehicle, FakeVehicleConfig, Pace, VEHICLE_COMPONENT_ID, VEHICLE_SYSTEM_ID, loopback_ground_station,
};
use vrwcal::link::session::{SessionConfig, WriteMode};
use vrwcal::link::state_file::{self, RevertConfig};

/// The tests that need a converged estimate run the vehicle in lockstep with the calibrator
/// ([`Pace::LOCKSTEP`]: as fast as it takes the data in, whatever the machine's load; the write
/// bound, ±10 % in S_v, takes about 1000 s simulated on the fake vehicle); this is its pace, in
/// simulated seconds per wall second, while it sends nothing (a link cut).
const FAST: f64 = 40.0;
/// Upper bound on any one test's run (CI must never hang).
const RUN_LIMIT: Duration = Duration::from_secs(150);

async fn vehicle(config: FakeVehicleConfig, signing: Option<Signing>) -> (FakeVehicle, SocketAddr) {
    FakeVehicle::on_loopback(config, signing).await.unwrap()
}

async fn calibrator(vehicle: SocketAddr, signing: Option<Signing>) -> Arc<Link> {
    Arc::new(loopback_ground_station(vehicle, signing).await.unwrap())
}

fn options(write_mode: WriteMode, duration_s: f64, state: &Path) -> RunOptions {
    RunOptions {
        input: "loopback".to_string(),
        session: SessionConfig {
            write_mode,
            ..SessionConfig::default()
        },
        pipeline: PipelineChoice::Embedded {
            method: Method::Ml,
            noise: NoiseOverride::default(),
            latency: None,
        },
        duration: Some(Duration::from_secs_f64(duration_s)),
        connect_timeout: Duration::from_secs(5),
        state_file: Some(state.to_path_buf()),
        log: None,
        tlog: None,
        status_line: false,
        asker: None,
    }
}

async fn run_until(
    link: Arc<Link>,
    stop: impl Future<Output = ()>,
    options: RunOptions,
) -> Result<RunReport, RunError> {
    tokio::time::timeout(RUN_LIMIT, driver::run(link, stop, options))
        .await
        .expect("run ended within its limit")
}

/// Resolves once the vehicle took a PARAM_SET, plus `settle` for the echo to be confirmed.
fn after_applied_write(v: &FakeVehicle, settle: Duration) -> impl Future<Output = ()> + use<> {
    let log = v.log_handle();
    async move {
        loop {
            tokio::time::sleep(Duration::from_millis(100)).await;
            if log.lock().unwrap().param_sets.iter().any(|s| s.applied) {
                tokio::time::sleep(settle).await;
                return;
            }
        }
    }
}

/// Resolves once the vehicle received any PARAM_SET, plus `settle`.
fn after_any_set(v: &FakeVehicle, settle: Duration) -> impl Future<Output = ()> + use<> {
    let log = v.log_handle();
    async move {
        loop {
            tokio::time::sleep(Duration::from_millis(100)).await;
            if !log.lock().unwrap().param_sets.is_empty() {
                tokio::time::sleep(settle).await;
                return;
            }
        }
    }
}

/// Resolves once the vehicle's simulated time reached `t_s` (a deadline in simulated seconds).
fn after_sim_time(v: &FakeVehicle, t_s: f64) -> impl Future<Output = ()> + use<> {
    let log = v.log_handle();
    async move {
        while log.lock().unwrap().sim_time_s < t_s {
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
}

fn fast(config: FakeVehicleConfig) -> FakeVehicleConfig {
    FakeVehicleConfig {
        speed: FAST,
        pace: Pace::LOCKSTEP,
        seed: 7,
        ..config
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn discovers_the_vehicle_and_reads_its_parameters() {
    let dir = tempfile::tempdir().unwrap();
    let (v, addr) = vehicle(FakeVehicleConfig::default(), None).await;
    let link = calibrator(addr, None).await;
    let report = run_until(
        link,
        std::future::pending(),
        options(WriteMode::Off, 6.0, &dir.path().join("s.json")),
    )
    .await
    .unwrap();
    let found = report.session.vehicle.expect("vehicle found");
    assert_eq!(
        (found.system_id, found.component_id),
        (VEHICLE_SYSTEM_ID, VEHICLE_COMPONENT_ID)
    );
    assert_eq!(found.autopilot, vrwcal::params::Autopilot::Ardupilot);
    let p = &report.session.vehicle_params;
    assert_eq!(p.get("SCHED_LOOP_RATE"), Some(&400.0));
    assert!((p["EK3_ACC_P_NSE"] - 0.35).abs() < 1e-6, "{p:?}");
    assert_eq!(report.link.frames_refused(), 0);
    // The IMU stream was asked for and arrives at (about) the rate asked for.
    let imu = report
        .session
        .rates
        .iter()
        .find(|r| r.message == "RAW_IMU")
        .expect("RAW_IMU requested");
    assert!(imu.requested_hz >= 80.0, "{imu:?}");
    assert!(v.stop().await.unwrap().param_sets.is_empty());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn auto_write_is_confirmed_within_the_reported_accuracy_and_revert_restores_it() {
    let dir = tempfile::tempdir().unwrap();
    let state = dir.path().join("state.json");
    let (v, addr) = vehicle(fast(FakeVehicleConfig::default()), None).await;
    let truth = v.truth().clone();
    let link = calibrator(addr, None).await;
    let stop = after_applied_write(&v, Duration::from_secs(2));
    let report = run_until(link, stop, options(WriteMode::Auto, 140.0, &state))
        .await
        .unwrap();
    note(
        "auto_write_is_confirmed_within_the_reported_accuracy_and_revert_restores_it",
        &report,
    );

    let log = v.log();
    assert_eq!(log.param_sets.len(), 1, "one PARAM_SET: {:?}", log.param_sets);
    assert_eq!(report.session.writes.len(), 1, "{:?}", report.session.writes);
    let w = &report.session.writes[0];
    assert!(w.confirmed, "{w:?}");
    assert_eq!(w.name, "EK3_ACC_P_NSE");
    assert_eq!(
        log.params["EK3_ACC_P_NSE"], w.new as f32,
        "the vehicle holds what was confirmed"
    );
    // Accuracy: param = √(S_max/dt), so σ_param = param·σ_S/(2·S) for the axis that sets it, from
    // the estimate the write was computed from (the last history point before the write).
    let mark = &report.write_marks[0];
    let at = report
        .history
        .iter()
        .rev()
        .find(|p| p.t_s <= mark.t_s)
        .expect("an estimate before the write");
    let axis = (0..3).max_by(|&a, &b| at.s_v[a].total_cmp(&at.s_v[b])).unwrap();
    let sigma_param = w.new * at.s_v_std[axis] / (2.0 * at.s_v[axis]);
    assert!(
        (w.new - truth.param).abs() <= 4.0 * sigma_param,
        "written {} vs truth {} (4σ = {})",
        w.new,
        truth.param,
        4.0 * sigma_param
    );
    // The original was saved before the write.
    let saved = state_file::load(&state).unwrap();
    assert_eq!(
        saved.vehicles.values().next().and_then(|m| m.get("EK3_ACC_P_NSE")),
        Some(&f64::from(0.35f32))
    );

    // Revert from a second calibrator.
    let link = calibrator(addr, None).await;
    let revert = RevertOptions {
        config: RevertConfig::default(),
        saved,
        state_file: state.clone(),
        connect_timeout: Duration::from_secs(5),
    };
    let r = tokio::time::timeout(
        Duration::from_secs(30),
        driver::revert(link, std::future::pending(), revert),
    )
    .await
    .expect("revert ends")
    .unwrap();
    assert!(r.all_confirmed, "{r:?}");
    let log = v.stop().await.unwrap();
    assert_eq!(log.params["EK3_ACC_P_NSE"], 0.35f32);
    assert!(
        state_file::load(&state)
            .unwrap()
            .vehicles
            .values()
            .all(|m| m.is_empty())
    );
}

/// One line on stderr per converging run (wall time, frames lost, how the recommendation stood),
/// so a slow or lossy CI run says so.
fn note(name: &str, report: &RunReport) {
    eprintln!(
        "{name}: {:.1} s wall, {} frames lost, {} ticks ready to write, {:?}",
        report.elapsed_s, report.link.frames_lost, report.session.write_ready_ticks, report.recommendation_history
    );
}

/// The pipeline summary's verdict reasons and warnings, and how the recommendation stood, for
/// failure messages.
fn why_no_recommendation(report: &RunReport) -> String {
    let e = report.estimate.as_ref();
    format!(
        "verdict reasons: {}; warnings: {}; history: {:?}; link: {:?}; final S_v ± σ: {:?}",
        e.map_or(serde_json::Value::Null, |e| e["verdict"]["reasons"].clone()),
        e.map_or(serde_json::Value::Null, |e| e["warnings"].clone()),
        report.recommendation_history,
        report.link,
        report.final_s_v,
    )
}

/// Guard ticks (100 ms) a value must have stood ready to be written, in a run that must not write,
/// for "nothing was written" to mean something: 5 s of wall time (the guard ticks on the wall
/// clock), 50 chances for a wrong guard to write.
const MIN_READY_TICKS: u64 = 50;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn write_off_and_armed_never_write_even_with_a_recommendation() {
    // Regression: this asserted a recommendation at the very end of the run, which the verdict
    // (re-judged on all data at every tick, 1 % family-wise false refusals by design, 2.5 %
    // measured on the fake vehicle's data) can withdraw at that moment; CI failed so. What it
    // proves is that a value stood ready to be written for many ticks and nothing was written.
    let dir = tempfile::tempdir().unwrap();
    // Both cases side by side; each runs long enough for the estimate to pass the write bound
    // (±10 %, about 1000 s simulated) and then for many write-guard ticks: 1600 s simulated.
    let case = |armed: bool, mode: WriteMode, state: std::path::PathBuf| async move {
        let (v, addr) = vehicle(
            fast(FakeVehicleConfig {
                armed,
                ..FakeVehicleConfig::default()
            }),
            None,
        )
        .await;
        let link = calibrator(addr, None).await;
        // The write guard's chances are its wall-clock ticks, so after the simulated flight has
        // passed the write bound the run goes on for as many ticks as the check needs (the
        // vehicle keeps flying in lockstep). Regression: ending at 1600 s simulated left only 28
        // ready ticks once the lockstep vehicle and the pipeline got faster (fresh-clone run,
        // 2026-12-21): a faster machine must not make the test weaker.
        let stop = {
            let flown = after_sim_time(&v, 1600.0);
            async move {
                flown.await;
                tokio::time::sleep(Duration::from_millis(100 * (MIN_READY_TICKS + 20))).await;
            }
        };
        let report = run_until(link, stop, options(mode, 140.0, &state)).await.unwrap();
        (report, v.stop().await.unwrap(), state)
    };
    let (off, armed) = tokio::join!(
        case(false, WriteMode::Off, dir.path().join("off.json")),
        case(true, WriteMode::Auto, dir.path().join("armed.json"))
    );
    for (name, (report, log, state)) in [("write off", off), ("armed", armed)] {
        let ready = report.session.write_ready_ticks;
        eprintln!(
            "{name}: {ready} ticks ready to write, {:?}, {} frames lost",
            report.recommendation_history, report.link.frames_lost
        );
        assert!(
            ready >= MIN_READY_TICKS,
            "{name}: a value stood ready to be written for only {ready} ticks; {}",
            why_no_recommendation(&report)
        );
        assert!(report.recommendation_history.first_s.is_some());
        assert!(log.param_sets.is_empty(), "{name}: {:?}", log.param_sets);
        assert!(report.session.writes.is_empty(), "{name}");
        assert!(!state.exists(), "{name}: nothing saved when nothing is written");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_vehicle_that_never_echoes_gets_at_most_three_tries() {
    let dir = tempfile::tempdir().unwrap();
    let (v, addr) = vehicle(
        fast(FakeVehicleConfig {
            ignore_param_set: true,
            ..FakeVehicleConfig::default()
        }),
        None,
    )
    .await;
    let link = calibrator(addr, None).await;
    let stop = after_any_set(&v, Duration::from_secs(8));
    let report = run_until(link, stop, options(WriteMode::Auto, 140.0, &dir.path().join("s.json")))
        .await
        .unwrap();
    note("a_vehicle_that_never_echoes_gets_at_most_three_tries", &report);
    let log = v.stop().await.unwrap();
    assert!(
        !log.param_sets.is_empty() && log.param_sets.len() <= 3,
        "{:?}",
        log.param_sets
    );
    assert_eq!(report.session.writes.len(), 1);
    let w = &report.session.writes[0];
    assert!(!w.confirmed && w.tries <= 3, "{w:?}");
    assert!(report.session.refusals.iter().any(|r| r.name == "EK3_ACC_P_NSE"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rejected_value_is_not_retried() {
    let dir = tempfile::tempdir().unwrap();
    let config = FakeVehicleConfig {
        reject_param: Some("EK3_ACC_P_NSE".into()),
        ..FakeVehicleConfig::default()
    };
    let (v, addr) = vehicle(fast(config), None).await;
    let link = calibrator(addr, None).await;
    let stop = after_any_set(&v, Duration::from_secs(8));
    let report = run_until(link, stop, options(WriteMode::Auto, 140.0, &dir.path().join("s.json")))
        .await
        .unwrap();
    note("a_rejected_value_is_not_retried", &report);
    let log = v.stop().await.unwrap();
    assert!(log.param_sets.len() <= 3, "{:?}", log.param_sets);
    assert_eq!(log.params["EK3_ACC_P_NSE"], 0.35f32);
    assert_eq!(
        report.session.writes.len(),
        1,
        "not written again: {:?}",
        report.session.writes
    );
    assert!(!report.session.writes[0].confirmed);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_link_cut_pauses_writing_and_the_write_comes_after() {
    let dir = tempfile::tempdir().unwrap();
    // A 2-minute cut (simulated) starting 20 s in, before the estimate converges. At 30× it
    // lasts 4 s of wall time: twice the 2 s link timeout set here, so "lost" does not hinge on
    // scheduling (at 40× and the default 3 s it lasted exactly the timeout and CI missed it).
    let config = FakeVehicleConfig {
        link_cut_s: Some((20.0, 140.0)),
        speed: 30.0,
        ..fast(FakeVehicleConfig::default())
    };
    let (v, addr) = vehicle(config, None).await;
    let link = calibrator(addr, None).await;
    let stop = after_applied_write(&v, Duration::from_secs(2));
    let mut run_options = options(WriteMode::Auto, 140.0, &dir.path().join("s.json"));
    run_options.session.link_timeout_us = 2_000_000;
    let report = run_until(link, stop, run_options).await.unwrap();
    note("a_link_cut_pauses_writing_and_the_write_comes_after", &report);
    let log = v.stop().await.unwrap();
    assert!(report.session.link_losses >= 1, "the cut was seen as a lost link");
    assert!(
        log.param_sets.iter().all(|s| !(20.0..140.0).contains(&s.sim_time_s)),
        "{:?}",
        log.param_sets
    );
    assert!(
        log.param_sets.iter().any(|s| s.applied && s.sim_time_s >= 140.0),
        "{:?}",
        log.param_sets
    );
    assert!(report.session.writes.iter().any(|w| w.confirmed));
}

fn key(byte: u8) -> Signing {
    Signing {
        key: SigningKey([byte; 32]),
        link_id: 1,
        allow_unsigned: false,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn signing_with_the_right_key_is_accepted() {
    let dir = tempfile::tempdir().unwrap();
    let (v, addr) = vehicle(FakeVehicleConfig::default(), Some(key(7))).await;
    let link = calibrator(addr, Some(key(7))).await;
    let report = run_until(
        link,
        std::future::pending(),
        options(WriteMode::Off, 4.0, &dir.path().join("s.json")),
    )
    .await
    .unwrap();
    assert!(report.session.vehicle.is_some());
    assert_eq!(report.link.frames_refused(), 0);
    assert!(
        report.session.vehicle_params.contains_key("EK3_ACC_P_NSE"),
        "the vehicle verified our frames too"
    );
    v.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_wrong_signing_key_says_frames_are_refused_not_that_the_link_is_dead() {
    let dir = tempfile::tempdir().unwrap();
    // The vehicle signs with key 7 and accepts unsigned frames (so it talks to us at all).
    let (v, addr) = vehicle(
        FakeVehicleConfig::default(),
        Some(Signing {
            allow_unsigned: true,
            ..key(7)
        }),
    )
    .await;
    let link = calibrator(addr, Some(key(9))).await;
    let mut opts = options(WriteMode::Off, 30.0, &dir.path().join("s.json"));
    opts.connect_timeout = Duration::from_secs(3);
    let err = run_until(link, std::future::pending(), opts).await.unwrap_err();
    assert!(
        matches!(err, RunError::RefusedBySigning { bad_signature, .. } if bad_signature > 0),
        "{err:?}"
    );
    assert!(err.to_string().contains("refused by signing"), "{err}");
    // And an unsigned vehicle against a key: refused as unsigned.
    v.stop().await.unwrap();
    let (v, addr) = vehicle(FakeVehicleConfig::default(), None).await;
    let link = calibrator(addr, Some(key(9))).await;
    let mut opts = options(WriteMode::Off, 30.0, &dir.path().join("s.json"));
    opts.connect_timeout = Duration::from_secs(3);
    let err = run_until(link, std::future::pending(), opts).await.unwrap_err();
    assert!(
        matches!(err, RunError::RefusedBySigning { unsigned, .. } if unsigned > 0),
        "{err:?}"
    );
    v.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn no_vehicle_is_a_clear_error_within_the_connect_timeout() {
    let dir = tempfile::tempdir().unwrap();
    // Nobody listens on this port.
    let silent = UdpSocket::bind("127.0.0.1:0").unwrap();
    let link = calibrator(silent.local_addr().unwrap(), None).await;
    let mut opts = options(WriteMode::Off, 30.0, &dir.path().join("s.json"));
    opts.connect_timeout = Duration::from_secs(2);
    let err = run_until(link, std::future::pending(), opts).await.unwrap_err();
    assert!(matches!(err, RunError::NoTraffic { .. }), "{err:?}");
}
