//! End to end (issue 9, item 4): `vrwcal run`, `revert` and `replay`, the release binary, against
//! the simulated vehicles of `sitl/` (Python + pymavlink, an outside oracle with known truth),
//! MAVProxy (a real ground station) in the loop, and MAVSDK's own parameter server as the vehicle.
//!
//! Each scenario starts its vehicle on a free loopback UDP port (`--listen udp:127.0.0.1:0`; the
//! vehicle prints the port), lets it end by its own `--duration` (simulated seconds), then ends
//! `vrwcal run` with Ctrl-C (SIGINT, a clean end with the summary). The pymavlink vehicles run
//! `--pace lockstep`: simulated time moves only as fast as vrwcal answers their TIMESYNC requests
//! (it answers once it has taken in everything sent before), so every deadline is in simulated
//! seconds and a loaded machine makes a scenario slower, not different; independent scenarios
//! therefore run side by side on threads. Every child is held by a guard that kills it on drop,
//! and every wait is bounded by [`WALL_CEILING`], a hang guard only.
//!
//! Outcomes are read from the vehicle's truth record (`params_final`: what it holds at the end;
//! `param_sets`: every PARAM_SET that reached it, with simulated time and outcome), from `vrwcal`'s
//! JSON summary and from its `--log` JSONL (the estimate and its σ when a write was attempted).
//!
//! Needs `bash sitl/install.sh` (pymavlink, numpy, MAVProxy, MAVSDK); fails, never skips, without.

mod sitl_support;

use std::path::Path;
use std::time::{Duration, Instant};

use serde_json::Value;
use sitl_support::{
    Finished, LOCKSTEP, Proc, Vehicle, Vrwcal, WALL_CEILING, assert_param_within_sigma, estimate_at_write, events,
    free_udp_port, num, param_sets, read_log, strings, vrwcal,
};

/// The lockstep vehicles' pace while they send nothing (link cut, reboot silence: there is no
/// answer to pace by), simulated seconds per wall second. At 20 a 120 s cut is 6 s of silence,
/// longer than vrwcal's 3 s link timeout.
const SPEED: &str = "20";
/// Standard errors allowed between the written parameter and the truth. With a fixed seed the
/// outcome is nearly deterministic; 3σ keeps a correct estimator's false-failure rate at 0.3 %.
const K_SIGMA: f64 = 3.0;
/// GPS noise of the scenarios that check the written value against the truth at the default
/// write bound (±10 % in S_v): with the mock's default receiver (0.5 m, 0.1 m/s) the bound takes
/// about 1500 s simulated, with this one about 650 s (measured at seeds 11 and 12).
const GOOD_GPS: [&str; 4] = ["--pos-std", "0.1", "--vel-std", "0.03"];
/// The write bound of the scenarios about something else than accuracy (arming, retries,
/// faults, routing): the loosest allowed, reached in about 250 s simulated, so each stays short.
const LOOSE_BOUND: [&str; 2] = ["--max-rel-std", "0.125"];
/// One `ml` chain at latency 0 for the scenarios about the write protocol (arming, retries):
/// the mock has no latency, and the default `mlx` with the latency estimated reached the loose
/// bound only at about 730 s of an 800 s flight on the mock's default GPS (a whiteness
/// withdrawal on the way): a question of simulated data, not of wall time, so it stays pinned
/// under lockstep pacing. The accuracy scenarios and the replay identity run the default.
const ONE_ML_CHAIN: [&str; 4] = ["--method", "ml", "--latency", "0"];
/// Guard ticks (100 ms) a value must stand ready to be written in a run that must not write it.
const MIN_READY_TICKS: f64 = 50.0;

/// `vehicle_args` with `extra` appended.
fn with(vehicle_args: &[&'static str], extra: &[&'static str]) -> Vec<&'static str> {
    vehicle_args.iter().chain(extra).copied().collect()
}

/// One live run: the vehicle started with `vehicle_args`, `vrwcal run` against it with
/// `run_args`, both stopped; returns the truth, the summary and the event log.
struct Outcome {
    truth: Value,
    summary: Value,
    log: Vec<Value>,
    finished: Finished,
}

/// Starts `script` (`mock_vehicle.py` …) with `vehicle_args` (plus [`LOCKSTEP`] for the mock),
/// then `vrwcal run --connect … --json --log … --state …` plus `run_args`; waits for the vehicle's
/// own `--duration` to end, then Ctrl-C's `vrwcal`. Both within [`WALL_CEILING`].
fn live_run(dir: &Path, tag: &str, script: &str, vehicle_args: &[&str], run_args: &[&str]) -> Outcome {
    let started = Instant::now();
    let mut args = strings(vehicle_args);
    if script == "mock_vehicle.py" {
        args.extend(strings(&LOCKSTEP));
    }
    let mut vehicle = Vehicle::start(script, &args, dir, tag);
    let log_path = dir.join(format!("{tag}.jsonl"));
    let mut args = strings(&[
        "run",
        "--connect",
        &vehicle.address(),
        "--json",
        "--connect-timeout",
        "300",
    ]);
    args.extend(strings(&["--log", log_path.to_str().unwrap()]));
    args.extend(strings(&[
        "--state",
        dir.join(format!("{tag}.state.json")).to_str().unwrap(),
    ]));
    // A backstop only: the run is ended below, when the vehicle's simulated flight is over.
    args.extend(strings(&["--duration", &WALL_CEILING.as_secs().to_string()]));
    args.extend(strings(run_args));
    let run = Vrwcal::start(&args, dir, &format!("{tag}.vrwcal"));
    let left = WALL_CEILING.saturating_sub(started.elapsed());
    assert!(
        vehicle.wait_for_end(left),
        "{tag}: the vehicle's flight did not end within {WALL_CEILING:?} (reached {} s simulated)",
        vehicle.sim_time_s()
    );
    let finished = run.interrupt();
    let truth = vehicle.finish();
    assert_eq!(
        finished.code,
        Some(0),
        "{tag}: vrwcal run exit code; stderr:\n{}",
        finished.stderr
    );
    Outcome {
        summary: finished.json(),
        log: read_log(&log_path),
        truth,
        finished,
    }
}

/// A named scenario, run on its own thread.
type Scenario = (&'static str, Box<dyn FnOnce() + Send>);

/// Runs scenarios side by side on threads; a panic in one is re-raised with its name.
fn in_parallel(scenarios: Vec<Scenario>) {
    let handles: Vec<_> = scenarios
        .into_iter()
        .map(|(name, f)| (name, std::thread::spawn(f)))
        .collect();
    let mut failed = Vec::new();
    for (name, h) in handles {
        if let Err(e) = h.join() {
            let msg = e
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| e.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_default();
            failed.push(format!("{name}: {msg}"));
        }
    }
    assert!(failed.is_empty(), "scenarios failed:\n{}", failed.join("\n\n"));
}

/// The truth's parameter name and value √(max S_v / dt).
fn truth_param(truth: &Value) -> (String, f64) {
    (
        truth["param"]["name"].as_str().unwrap().to_string(),
        num(&truth["param"]["value"], "param.value"),
    )
}

/// The confirmed writes of the summary.
fn confirmed_writes(summary: &Value) -> Vec<&Value> {
    summary["writes"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|w| w["confirmed"] == true)
        .collect()
}

/// The vehicle holds the last confirmed write, only the accelerometer-noise parameter was ever
/// set, and that value is √(S_v/dt) of the truth within [`K_SIGMA`] of the σ the run reported
/// at the write.
fn assert_written_value_matches_truth(tag: &str, o: &Outcome) {
    let (name, truth) = truth_param(&o.truth);
    let writes = confirmed_writes(&o.summary);
    let last = writes
        .last()
        .unwrap_or_else(|| panic!("{tag}: no confirmed write; summary:\n{:#}", o.summary));
    assert_eq!(last["name"], name.as_str(), "{tag}");
    let written = num(&last["new"], "new");
    let held = num(&o.truth["params_final"][&name], "params_final");
    assert!(
        (held - written).abs() <= 1e-6 * written,
        "{tag}: vehicle holds {held}, confirmed {written}"
    );
    for set in param_sets(&o.truth) {
        assert_eq!(set["name"], name.as_str(), "{tag}: only {name} may be written: {set}");
    }
    let at_write = estimate_at_write(&o.log, written);
    let rel = at_write.param_rel_std.expect("a recommendation stood at the write");
    assert_param_within_sigma(tag, held, truth, rel, K_SIGMA);
}

#[test]
fn ardupilot_and_px4_write_auto_the_truth_and_the_tlog_replays_to_the_same_estimate() {
    let dir = tempfile::tempdir().unwrap();
    let d1 = dir.path().to_path_buf();
    let d2 = dir.path().to_path_buf();
    in_parallel(vec![
        (
            "ardupilot",
            Box::new(move || {
                let tlog = d1.join("ardupilot.tlog");
                let o = live_run(
                    &d1,
                    "ardupilot",
                    "mock_vehicle.py",
                    &with(
                        &["--autopilot", "ardupilot", "--duration", "1000", "--seed", "11"],
                        &GOOD_GPS,
                    ),
                    // The default estimator (mlx, latency estimated); vrwcal records its
                    // pipeline's input for `assert_replay_matches_live`.
                    &["--write", "auto", "--tlog", tlog.to_str().unwrap()],
                );
                assert_eq!(o.truth["param"]["dt_s"], 0.0125, "ArduPilot at SCHED_LOOP_RATE 400");
                assert_written_value_matches_truth("ardupilot", &o);
                assert_replay_matches_live(&d1, &tlog, &o);
            }),
        ),
        (
            "px4",
            Box::new(move || {
                let o = live_run(
                    &d2,
                    "px4",
                    "mock_vehicle.py",
                    &with(&["--autopilot", "px4", "--duration", "1000", "--seed", "12"], &GOOD_GPS),
                    &["--write", "auto"],
                );
                assert_eq!(o.truth["param"]["name"], "EKF2_ACC_NOISE");
                assert_eq!(o.truth["param"]["dt_s"], 0.01, "EKF2_PREDICT_US 10000");
                assert_written_value_matches_truth("px4", &o);
                for set in param_sets(&o.truth) {
                    assert_eq!(set["param_type"], 9, "PX4 needs MAV_PARAM_TYPE_REAL32: {set}");
                }
            }),
        ),
    ]);
}

/// `vrwcal replay` of what the live run's pipeline was given (`vrwcal run --tlog`) gives the live
/// run's estimate, verdict and recommendation exactly, with the default estimator (mlx, the
/// latency estimated).
///
/// The pipeline's output is a function of its input messages and their stamps only: no wall
/// clock reaches it (the link going quiet no longer flushes it; the receive stamps it was given
/// are the recording's). Any difference here is a dependence on something else: arrival
/// timing, scheduling, a clock.
fn assert_replay_matches_live(dir: &Path, tlog: &Path, live: &Outcome) {
    let f = vrwcal(
        &strings(&["replay", tlog.to_str().unwrap(), "--json"]),
        dir,
        "ardupilot.replay",
        Duration::from_secs(120),
    );
    assert_eq!(f.code, Some(0), "replay: {}", f.stderr);
    let replay = f.json();
    let estimate = &live.summary["estimate"];
    let mut compared = 0;
    for (key, value) in estimate.as_object().expect("the live summary's estimate") {
        if key == "file" {
            continue; // the input's name: the link's address live, the file in the replay
        }
        assert_eq!(&replay[key], value, "replay's {key} differs from the live run's");
        compared += 1;
    }
    for key in ["s_v", "s_v_std", "verdict", "recommendation", "latency", "messages"] {
        assert!(estimate.get(key).is_some(), "the live estimate has {key}");
    }
    eprintln!("replay: {compared} summary fields identical to the live run's");
}

#[test]
fn an_armed_vehicle_is_never_written() {
    let dir = tempfile::tempdir().unwrap();
    let (d1, d2) = (dir.path().to_path_buf(), dir.path().to_path_buf());
    in_parallel(vec![
        (
            "armed from the start",
            Box::new(move || {
                let o = live_run(
                    &d1,
                    "armed",
                    "mock_vehicle.py",
                    &["--speed", SPEED, "--duration", "600", "--seed", "21", "--armed"],
                    &with(&with(&["--write", "auto"], &LOOSE_BOUND), &ONE_ML_CHAIN),
                );
                // Regression: this asserted a recommendation at the last tick, which the verdict
                // (re-judged at every tick) may withdraw right then. What proves something is a
                // value ready to be written, and held back only by the arming, for many ticks.
                let ready = num(&o.summary["write_ready_ticks"], "write_ready_ticks");
                assert!(
                    ready >= MIN_READY_TICKS,
                    "a value stood ready to be written for {ready} ticks only (else the test proves nothing): {:#}",
                    o.summary
                );
                assert!(
                    param_sets(&o.truth).is_empty(),
                    "PARAM_SET to an armed vehicle: {:#}",
                    o.truth["param_sets"]
                );
                assert!(o.summary["writes"].as_array().unwrap().is_empty());
                assert_eq!(o.truth["params_final"], o.truth["params_initial"]);
            }),
        ),
        (
            "armed during the run",
            Box::new(move || {
                let arm_at_s = 350.0;
                let o = live_run(
                    &d2,
                    "arm_at",
                    "mock_vehicle.py",
                    &[
                        "--speed",
                        SPEED,
                        "--duration",
                        "1100",
                        "--seed",
                        "22",
                        "--arm-at",
                        "350",
                    ],
                    &with(&with(&["--write", "auto"], &LOOSE_BOUND), &ONE_ML_CHAIN),
                );
                assert_eq!(o.truth["armed"]["at_end"], true);
                let stood = num(&o.summary["recommendation_history"]["ticks"], "ticks");
                assert!(
                    stood >= MIN_READY_TICKS,
                    "a recommendation stood {stood} ticks: {:#}",
                    o.summary
                );
                for set in param_sets(&o.truth) {
                    assert!(
                        num(&set["t_sim_s"], "t_sim_s") < arm_at_s,
                        "PARAM_SET after arming at {arm_at_s} s: {set}"
                    );
                }
                assert!(
                    events(&o.log, "armed").any(|e| e["armed"] == true),
                    "vrwcal saw the arming"
                );
            }),
        ),
    ]);
}

#[test]
fn an_ignored_write_is_tried_three_times_and_a_rejected_one_once() {
    let dir = tempfile::tempdir().unwrap();
    let (d1, d2) = (dir.path().to_path_buf(), dir.path().to_path_buf());
    in_parallel(vec![
        (
            "ignored",
            Box::new(move || {
                let o = live_run(
                    &d1,
                    "ignored",
                    "mock_vehicle.py",
                    &[
                        "--speed",
                        SPEED,
                        "--duration",
                        "800",
                        "--seed",
                        "31",
                        "--ignore-param-set",
                    ],
                    &with(&with(&["--write", "auto"], &LOOSE_BOUND), &ONE_ML_CHAIN),
                );
                let sets = param_sets(&o.truth);
                assert!(
                    (1..=3).contains(&sets.len()),
                    "1-3 PARAM_SETs, got {:#}",
                    o.truth["param_sets"]
                );
                assert!(sets.iter().all(|s| s["outcome"] == "ignored"));
                let writes = o.summary["writes"].as_array().unwrap();
                assert_eq!(writes.len(), 1, "one write, reported: {:#}", o.summary["writes"]);
                assert_eq!(writes[0]["confirmed"], false);
                assert_eq!(writes[0]["why_not"]["kind"], "no_echo", "{:#}", writes[0]);
                assert_eq!(num(&writes[0]["tries"], "tries") as usize, sets.len());
                let refusals = o.summary["refusals"].as_array().unwrap();
                assert!(refusals.iter().any(|r| r["name"] == "EK3_ACC_P_NSE"), "{:#}", o.summary);
                assert_eq!(o.truth["params_final"], o.truth["params_initial"]);
            }),
        ),
        (
            "rejected",
            Box::new(move || {
                // Long enough after the first write for a second one (30 s wall, 600 s simulated).
                let o = live_run(
                    &d2,
                    "rejected",
                    "mock_vehicle.py",
                    &[
                        "--speed",
                        SPEED,
                        "--duration",
                        "1300",
                        "--seed",
                        "32",
                        "--reject-param",
                        "EK3_ACC_P_NSE",
                    ],
                    &with(&with(&["--write", "auto"], &LOOSE_BOUND), &ONE_ML_CHAIN),
                );
                let sets = param_sets(&o.truth);
                assert_eq!(sets.len(), 1, "rejected once, not retried: {:#}", o.truth["param_sets"]);
                assert_eq!(sets[0]["outcome"], "rejected");
                let writes = o.summary["writes"].as_array().unwrap();
                assert_eq!(writes.len(), 1, "{:#}", o.summary["writes"]);
                assert_eq!(writes[0]["confirmed"], false);
                let kind = writes[0]["why_not"]["kind"].as_str().unwrap();
                assert!(
                    kind == "echoed_old" || kind == "status_text",
                    "why_not: {:#}",
                    writes[0]
                );
                assert_eq!(events(&o.log, "write_refused").count(), 1, "reported once");
                assert_eq!(o.truth["params_final"], o.truth["params_initial"]);
            }),
        ),
    ]);
}

#[test]
fn faults_in_one_run_converge_write_once_outside_the_cut_and_revert_restores() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (cut0, cut1) = (100.0, 220.0);
    let started = Instant::now();
    let mut vehicle = Vehicle::start(
        "mock_vehicle.py",
        &strings(&[
            LOCKSTEP[0],
            LOCKSTEP[1],
            "--speed",
            SPEED,
            "--duration",
            "2400",
            "--seed",
            "41",
            "--drop",
            "0.05",
            "--corrupt",
            "0.01",
            "--gps-outage",
            "400:460",
            "--link-cut",
            "100:220",
            "--reboot-at",
            "520",
            GOOD_GPS[0],
            GOOD_GPS[1],
            GOOD_GPS[2],
            GOOD_GPS[3],
        ]),
        d,
        "faults",
    );
    let state = d.join("faults.state.json");
    let log_path = d.join("faults.jsonl");
    // The run is stopped at 1200 s simulated: past the cut, the outage and the reboot and the
    // default write bound (±10 %, about 900 s simulated with these faults). The vehicle flies on
    // (blocked in lockstep until someone answers it) for the revert below. The guard's time
    // between writes is wall-clock, which lockstep pacing does not relate to simulated time, so
    // it is set beyond the run: one write is all a correct run makes. (At the loosest bound, 25 %,
    // a write 40 % off the truth was seen here: frame loss and the gaps skew an early estimate
    // more than its σ says.)
    let stop_at_s = 1200.0;
    let run = Vrwcal::start(
        &strings(&[
            "run",
            "--connect",
            &vehicle.address(),
            "--write",
            "auto",
            "--json",
            "--duration",
            &WALL_CEILING.as_secs().to_string(),
            "--write-interval",
            "86400",
            "--state",
            state.to_str().unwrap(),
            "--log",
            log_path.to_str().unwrap(),
        ]),
        d,
        "faults.vrwcal",
    );
    assert!(
        vehicle.wait_for_sim_time(stop_at_s, WALL_CEILING.saturating_sub(started.elapsed())),
        "the vehicle did not reach {stop_at_s} s simulated within {WALL_CEILING:?} (at {} s)",
        vehicle.sim_time_s()
    );
    let run = run.interrupt();
    assert_eq!(run.code, Some(0), "{}", run.stderr);
    let summary = run.json();
    let log = read_log(&log_path);
    let writes = confirmed_writes(&summary);
    assert_eq!(
        summary["writes"].as_array().unwrap().len(),
        1,
        "one write: {:#}",
        summary["writes"]
    );
    assert_eq!(writes.len(), 1, "confirmed: {:#}", summary["writes"]);
    assert!(
        num(&summary["link_losses"], "link_losses") >= 1.0,
        "the cut was seen: {summary:#}"
    );
    assert!(
        num(&summary["reboots"], "reboots") >= 1.0,
        "the reboot was seen: {summary:#}"
    );
    let written = num(&writes[0]["new"], "new");
    let original = num(&writes[0]["old"], "old");

    let revert = vrwcal(
        &strings(&[
            "revert",
            "--connect",
            &vehicle.address(),
            "--json",
            "--state",
            state.to_str().unwrap(),
        ]),
        d,
        "faults.revert",
        Duration::from_secs(40),
    );
    assert_eq!(
        revert.code,
        Some(0),
        "revert confirmed: {}\n{}",
        revert.stdout,
        revert.stderr
    );
    assert!(started.elapsed() < WALL_CEILING);
    let truth = vehicle.finish();
    let name = truth["param"]["name"].as_str().unwrap();

    let sets = param_sets(&truth);
    let write_sets: Vec<&Value> = sets
        .iter()
        .filter(|s| (num(&s["value"], "value") - written).abs() <= 1e-6 * written)
        .collect();
    assert!(
        !write_sets.is_empty() && write_sets.len() <= 3,
        "{:#}",
        truth["param_sets"]
    );
    assert!(
        write_sets.iter().any(|s| s["outcome"] == "applied"),
        "{:#}",
        truth["param_sets"]
    );
    for s in sets {
        let t = num(&s["t_sim_s"], "t_sim_s");
        assert!(!(cut0..=cut1).contains(&t), "PARAM_SET during the link cut: {s}");
    }
    // The restore: the original value, applied, after the write; the vehicle ends with it.
    let restore_sets: Vec<&Value> = sets
        .iter()
        .filter(|s| (num(&s["value"], "value") - original).abs() <= 1e-6 * original)
        .collect();
    assert!(
        restore_sets.iter().any(|s| s["outcome"] == "applied"),
        "{:#}",
        truth["param_sets"]
    );
    let (held, had) = (
        num(&truth["params_final"][name], "params_final"),
        num(&truth["params_initial"][name], "params_initial"),
    );
    // The vehicle stores a float32: 0.35 comes back as 0.3499999940395355.
    assert!(
        (held - had).abs() <= 1e-6 * had,
        "revert restored what the vehicle had: holds {held}, had {had}"
    );
    let at_write = estimate_at_write(&log, written);
    let rel = at_write.param_rel_std.expect("a recommendation stood at the write");
    let (_, truth_value) = truth_param(&truth);
    assert_param_within_sigma("faults", written, truth_value, rel, K_SIGMA);
}

#[test]
fn mavproxy_in_the_loop_routes_calibration_and_the_confirmed_write() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let started = Instant::now();
    // MAVProxy forwards about a thousand frames a second here (Python), and the vehicle sends
    // ~170 per simulated second: in lockstep it runs as fast as MAVProxy and vrwcal take them
    // (vrwcal's TIMESYNC answers travel back through MAVProxy, which forwards TIMESYNC and does
    // not answer it itself). Mocap-grade feedback converges in 330 simulated s (no real-world
    // effects: the model holds).
    let mut vehicle = Vehicle::start(
        "mock_vehicle.py",
        &strings(&[
            LOCKSTEP[0],
            LOCKSTEP[1],
            "--speed",
            "5",
            "--duration",
            "330",
            "--seed",
            "51",
            "--pos-std",
            "0.1",
            "--vel-std",
            "0.03",
        ]),
        d,
        "mavproxy",
    );
    let out_port = free_udp_port();
    let mut mavproxy_cmd = std::process::Command::new("mavproxy.py");
    std::fs::create_dir_all(d.join("mavproxy-state")).unwrap();
    mavproxy_cmd
        .arg(format!("--master=udpout:127.0.0.1:{}", vehicle.port))
        .arg(format!("--out=udpout:127.0.0.1:{out_port}"))
        .args(["--daemon", "--non-interactive"])
        .arg(format!("--state-basedir={}", d.join("mavproxy-state").display()))
        .current_dir(d)
        .stdout(std::process::Stdio::null());
    let mut mavproxy = Proc::spawn(mavproxy_cmd, "mavproxy.py", d, "mavproxy.proxy");
    let log_path = d.join("mavproxy.jsonl");
    let run = Vrwcal::start(
        &strings(&[
            "run",
            "--connect",
            &format!("udpin:127.0.0.1:{out_port}"),
            "--write",
            "auto",
            "--json",
            "--duration",
            &WALL_CEILING.as_secs().to_string(),
            "--connect-timeout",
            "300",
            LOOSE_BOUND[0],
            LOOSE_BOUND[1],
            "--state",
            d.join("mavproxy.state.json").to_str().unwrap(),
            "--log",
            log_path.to_str().unwrap(),
        ]),
        d,
        "mavproxy.vrwcal",
    );
    let left = WALL_CEILING.saturating_sub(started.elapsed());
    assert!(
        vehicle.wait_for_end(left),
        "the vehicle's flight did not end within {WALL_CEILING:?} (at {} s simulated)",
        vehicle.sim_time_s()
    );
    let finished = run.interrupt();
    mavproxy.stop_with("TERM");
    let truth = vehicle.finish();
    assert_eq!(finished.code, Some(0), "{}", finished.stderr);
    let o = Outcome {
        summary: finished.json(),
        log: read_log(&log_path),
        truth,
        finished,
    };
    assert_written_value_matches_truth("mavproxy", &o);
    // MAVProxy asked for its own rates (REQUEST_DATA_STREAM, 4 Hz) and vrwcal asked again.
    let mavproxy_requests = o.truth["events"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|e| e["event"] == "request_data_stream")
        .count();
    assert!(
        mavproxy_requests >= 1,
        "MAVProxy requested its rates: {:#}",
        o.truth["events"]
    );
    assert!(
        events(&o.log, "rate_rerequest").next().is_some(),
        "vrwcal re-requested the rates MAVProxy lowered; stderr:\n{}",
        o.finished.stderr
    );
}

/// The one scenario still paced by the wall clock (`--speed 10`): `sitl/mavsdk_vehicle.py` has no
/// lockstep pacing yet (its GPS and attitude go out through MAVSDK's own threads, so a TIMESYNC
/// answer would not mean they had arrived). 600 s simulated is 60 s of wall time.
#[test]
fn mavsdk_parameter_server_confirms_the_write() {
    let dir = tempfile::tempdir().unwrap();
    let o = live_run(
        dir.path(),
        "mavsdk",
        "mavsdk_vehicle.py",
        &[
            "--speed",
            "10",
            "--duration",
            "600",
            "--seed",
            "61",
            "--pos-std",
            "0.1",
            "--vel-std",
            "0.03",
        ],
        &with(&["--write", "auto"], &LOOSE_BOUND),
    );
    let (name, _) = truth_param(&o.truth);
    assert_eq!(name, "EKF2_ACC_NOISE");
    let read = &o.summary["vehicle_params"];
    for p in ["EKF2_ACC_NOISE", "EKF2_PREDICT_US", "IMU_ACCEL_CUTOFF"] {
        assert!(
            read[p].is_number(),
            "{p} read from MAVSDK's ParamServer: {:#}",
            o.summary
        );
    }
    assert_written_value_matches_truth("mavsdk", &o);
    let written = num(&confirmed_writes(&o.summary).last().unwrap()["new"], "new");
    let changes = o.truth["param_changes"].as_array().expect("param_changes");
    assert!(
        changes
            .iter()
            .any(|c| c["name"] == name.as_str() && (num(&c["value"], "value") - written).abs() <= 1e-6 * written),
        "MAVSDK's changed-parameter callback saw {written}: {:#}",
        o.truth["param_changes"]
    );
}
