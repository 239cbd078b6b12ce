//! Soak (issue 9, item 5): a long simulated flight at high speed-up with faults (frame loss and
//! corruption, a GPS outage, a link cut, a reboot) against `vrwcal run --write auto`, checking
//! that its memory stays flat (RSS sampled from /proc), that its estimate stays inside its own
//! error bars throughout (from `--log`), and that nothing is written in any gap.
//!
//! By default the flight is 20 simulated minutes (one to two minutes of wall time); `VRWCAL_SOAK=1`
//! makes it the full hour (`VRWCAL_SOAK=1 cargo test --release --test sitl_soak`, a few minutes).
//! The vehicle runs `--pace lockstep` (paced by vrwcal's TIMESYNC answers; its silent stretches,
//! the link cut and the reboot, at 40× real time), so every bound is in simulated seconds and
//! the wall clock is only a hang guard. Every child is killed on drop, every wait bounded.
//!
//! Regression (issue 17): this failed about one run in three with the same seed ("the estimate
//! converged" on `None`). The flights differed: the vehicle drew its frame drops for telemetry,
//! replies and incoming frames from one random stream, and the incoming frames (vrwcal's
//! HEARTBEAT at 1 Hz of wall time) and the stream-request times depend on timing, so each run
//! dropped other telemetry frames. The estimate then differed more than data noise explains: the
//! latency profile moved its fine chains on a curvature σ that understates the scatter (the mock
//! has no latency, the edge of the range), 5 times in one run against 2 in another, and the full
//! estimator moved with them learned at a wrong latency what it took the rest of the flight to
//! unlearn (first write at 865 s simulated instead of 280 s, final S_v 0.7 of the truth). Fixed
//! in both places: separate fault streams in `sitl/mock_vehicle.py`, and moves only on a σ with
//! the batch-means check (`src/ingest/latency.rs`). Even so, in lockstep, 2 of 13 runs wrote first
//! at 758 and 995 s simulated: the rate requests still landed at different simulated times
//! (1.3-13 s into the flight), which moved the IMU's sample grid and so the noise drawn: each run
//! was another flight, and the time to the write bound has a long tail (one kept run: a single
//! placement at 0.01 s, x and y S_v at 0.55 of the truth early with a σ of 30-50 %). The vehicle
//! now starts at the rates vrwcal asks for, so one seed is one flight.

mod sitl_support;

use std::time::{Duration, Instant};

use sitl_support::{LOCKSTEP, Vehicle, Vrwcal, WALL_CEILING, estimates, num, param_sets, read_log, strings};

/// Standard errors an estimate may stray from the truth at any logged moment after it first
/// converged. The log has thousands of strongly correlated lines: 4σ rather than 3σ for a
/// maximum over a path.
const K_SIGMA_PATH: f64 = 4.0;
/// Relative σ of S_v on every axis from which an estimate counts as converged (the pipeline's own
/// bound for recommending the parameter, `params::uncertainty::MAX_TRUSTED_PARAM_REL_STD`, is half
/// this, as the parameter √(S/dt) has half the relative σ of S).
const CONVERGED_REL_STD: f64 = 0.25;
/// The write bound this soak runs with (`--max-rel-std`, the parameter's relative σ; the
/// loosest, ±25 % in S_v of the axis that sets it).
const WRITE_BOUND: &str = "0.125";
/// The first write must reach the vehicle before this fraction of the flight, simulated time.
/// Derived from the flight: the mock's receiver takes about 1500 s of data for ±10 % in S_v
/// (`sitl_e2e.rs`, `GOOD_GPS`), so ±25 % takes (0.10/0.25)² of that, 240 s; 0.30 of the
/// 20-minute flight is 360 s (1.5× that), where the link cut starts.
const FIRST_WRITE_BY_FRACTION: f64 = 0.30;

/// A scratch directory that is kept (and named on stderr) when the test fails: the vehicle's
/// truth, vrwcal's summary, event log and `--tlog` (its pipeline's input, which `vrwcal replay`
/// reproduces exactly) are the evidence of a failed soak.
struct KeptOnFailure(Option<tempfile::TempDir>);

impl KeptOnFailure {
    fn path(&self) -> &std::path::Path {
        self.0.as_ref().expect("the directory").path()
    }
}

impl Drop for KeptOnFailure {
    fn drop(&mut self) {
        if std::thread::panicking()
            && let Some(dir) = self.0.take()
        {
            eprintln!("soak: failed run kept in {}", dir.keep().display());
        }
    }
}

/// vrwcal's resident set size (kB), from /proc/PID/status.
fn rss_kb(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = status.lines().find(|l| l.starts_with("VmRSS:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

#[test]
fn soak_memory_flat_estimate_inside_its_error_bars_no_write_in_a_gap() {
    let hour = std::env::var("VRWCAL_SOAK").is_ok_and(|v| v == "1");
    // (flight s, speed of the silent stretches, wall-clock hang guard).
    let (flight_s, speed, limit) = if hour {
        (3600.0, 40.0, 3 * WALL_CEILING)
    } else {
        (1200.0, 40.0, WALL_CEILING)
    };
    let f = |x: f64| format!("{}", (x * flight_s).round());
    let gaps = [
        ("link cut", 0.30 * flight_s, 0.30 * flight_s + 300.0),
        ("gps outage", 0.50 * flight_s, 0.50 * flight_s + 90.0),
        ("reboot", 0.70 * flight_s, 0.70 * flight_s + 2.0),
    ];
    let dir = KeptOnFailure(Some(tempfile::tempdir().unwrap()));
    let d = dir.path();
    let started = Instant::now();
    let mut vehicle = Vehicle::start(
        "mock_vehicle.py",
        &strings(&[
            LOCKSTEP[0],
            LOCKSTEP[1],
            "--speed",
            &speed.to_string(),
            "--duration",
            &flight_s.to_string(),
            "--seed",
            "71",
            "--drop",
            "0.02",
            "--corrupt",
            "0.005",
            "--link-cut",
            &format!("{}:{}", f(0.30), (0.30 * flight_s + 300.0).round()),
            "--gps-outage",
            &format!("{}:{}", f(0.50), (0.50 * flight_s + 90.0).round()),
            "--reboot-at",
            &f(0.70),
            // The rates vrwcal asks for, from the start: its requests then change nothing, so
            // when they arrive (wall timing) does not change the flight (see the module doc).
            "--imu-rate-hz",
            "100",
            "--attitude-rate-hz",
            "50",
            "--gps-rate-hz",
            "10",
        ]),
        d,
        "soak",
    );
    let log_path = d.join("soak.jsonl");
    let mut run = Vrwcal::start(
        &strings(&[
            "run",
            "--connect",
            &vehicle.address(),
            "--write",
            "auto",
            "--json",
            "--duration",
            &limit.as_secs().to_string(),
            "--state",
            d.join("soak.state.json").to_str().unwrap(),
            "--log",
            log_path.to_str().unwrap(),
            "--tlog",
            d.join("soak.tlog").to_str().unwrap(),
            // The guard's time between writes is wall-clock, which lockstep pacing does not tie
            // to simulated time: one run made its second write 30 s of wall time after the first,
            // at 660 s simulated, inside the GPS outage. One write per run keeps the flight's
            // outcome independent of the machine's speed.
            "--write-interval",
            "86400",
            // The write bound at its loosest (25 %): at the default 10 % the mock's receiver
            // needs about 1500 s simulated, more than the 20-minute flight with its 5-minute cut.
            "--max-rel-std",
            WRITE_BOUND,
        ]),
        d,
        "soak.vrwcal",
    );
    let pid = run.proc.pid();
    let mut rss: Vec<(f64, u64)> = Vec::new();
    while started.elapsed() < limit {
        if vehicle.wait_for_end(Duration::from_secs(1)) {
            break;
        }
        if let Some(kb) = rss_kb(pid) {
            rss.push((started.elapsed().as_secs_f64(), kb));
        }
        assert!(
            run.proc.wait_for(Duration::ZERO).is_none(),
            "vrwcal ended early: {}",
            run.proc.stderr()
        );
    }
    assert!(
        vehicle.wait_for_end(Duration::ZERO),
        "the {flight_s} s flight did not end within {limit:?} (at {} s simulated)",
        vehicle.sim_time_s()
    );
    let finished = run.interrupt();
    let truth = vehicle.finish();
    assert_eq!(finished.code, Some(0), "{}", finished.stderr);
    let summary = finished.json();
    let log = read_log(&log_path);

    // Memory: after the first quarter (buffers, the pipeline's state, the history vector's first
    // allocations), the RSS may not grow by more than 2 MB plus 10 %.
    assert!(rss.len() >= 10, "too few RSS samples: {rss:?}");
    let quarter = rss[rss.len() / 4].1;
    let peak_late = rss[rss.len() / 4..].iter().map(|s| s.1).max().unwrap();
    eprintln!(
        "soak: {flight_s} s simulated in {:.0} s, RSS {} kB at a quarter, peak after {peak_late} kB, end {} kB",
        started.elapsed().as_secs_f64(),
        quarter,
        rss.last().unwrap().1
    );
    assert!(
        peak_late <= quarter + 2048 + quarter / 10,
        "RSS grew from {quarter} kB to {peak_late} kB: {rss:?}"
    );

    // The estimate inside its error bars from the moment every axis converged.
    let s_true = [0, 1, 2].map(|i| num(&truth["s_v_body_m2ps3"][i], "s_v"));
    let path = estimates(&log);
    let first = path
        .iter()
        .position(|e| (0..3).all(|i| e.s_v_std[i] / e.s_v[i] <= CONVERGED_REL_STD))
        .unwrap_or_else(|| panic!("the estimate never converged; last: {:?}", path.last()));
    for e in &path[first..] {
        for (i, truth_i) in s_true.iter().enumerate() {
            assert!(
                (e.s_v[i] - truth_i).abs() <= K_SIGMA_PATH * e.s_v_std[i],
                "at {:.1} s axis {i}: Ŝ_v {:.3e} ± {:.1e}, truth {truth_i:.3e}",
                e.t_s,
                e.s_v[i],
                e.s_v_std[i]
            );
        }
    }

    // The first recommendation, in simulated time: the first PARAM_SET the vehicle received (a
    // recommendation within the write bound is written at the next guard tick; the vehicle is
    // disarmed and the value moves by more than --min-change).
    let first_write_s = param_sets(&truth)
        .first()
        .map(|s| num(&s["t_sim_s"], "t_sim_s"))
        .unwrap_or(f64::INFINITY);
    eprintln!("soak: first write at {first_write_s:.1} s simulated");
    assert!(
        first_write_s <= FIRST_WRITE_BY_FRACTION * flight_s,
        "first write at {first_write_s} s simulated, later than {} s: {:#}",
        FIRST_WRITE_BY_FRACTION * flight_s,
        truth["param_sets"]
    );

    // Writes: at least one confirmed, none in a gap.
    assert!(
        summary["writes"]
            .as_array()
            .unwrap()
            .iter()
            .any(|w| w["confirmed"] == true),
        "{summary:#}"
    );
    for s in param_sets(&truth) {
        let t = num(&s["t_sim_s"], "t_sim_s");
        for (gap, t0, t1) in gaps {
            assert!(!(t0..=t1).contains(&t), "PARAM_SET during the {gap} ({t0}-{t1} s): {s}");
        }
    }
    assert!(num(&summary["link_losses"], "link_losses") >= 1.0);
    assert!(num(&summary["reboots"], "reboots") >= 1.0);
}
