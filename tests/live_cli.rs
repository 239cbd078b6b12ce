//! `vrwcal run`, `revert`, `ports` and `demo` as a user meets them: arguments checked before any
//! I/O, the documented exit codes, and the demo's end-to-end promise (a confirmed write within
//! 15 % of its truth in under 3 minutes). Every child process has a deadline.

use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

fn vrwcal(args: &[&str], limit: Duration) -> Output {
    let mut child = Command::new(env!("CARGO_BIN_EXE_vrwcal"))
        .args(args)
        .stdin(Stdio::piped()) // not a terminal
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("vrwcal starts");
    let started = Instant::now();
    loop {
        if child.try_wait().expect("wait").is_some() {
            return child.wait_with_output().expect("output");
        }
        if started.elapsed() > limit {
            child.kill().ok();
            panic!("vrwcal {args:?} did not end within {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn a_bad_address_is_a_bad_argument() {
    let o = vrwcal(&["run", "--connect", "udp:1.2.3.4:5"], Duration::from_secs(20));
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("bad link address"), "{}", stderr(&o));
}

#[test]
fn a_serial_device_with_colons_is_opened_by_its_whole_name() {
    // The crate's own parser would split at the first colon and try "/dev/serial/by-path/pci-0000".
    let dev = "/dev/serial/by-path/pci-0000:00:14.0-usb-0:1:1.0";
    let addr = format!("serial:{dev}:57600");
    let o = vrwcal(
        &["run", "--connect", &addr, "--connect-timeout", "2"],
        Duration::from_secs(20),
    );
    assert_eq!(o.status.code(), Some(3), "link cannot be opened: {}", stderr(&o));
    assert!(stderr(&o).contains(dev), "{}", stderr(&o));
}

#[test]
fn write_ask_without_a_terminal_is_refused_before_any_io() {
    let o = vrwcal(
        &["run", "--connect", "udpin:127.0.0.1:0", "--write", "ask"],
        Duration::from_secs(20),
    );
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("terminal"), "{}", stderr(&o));
}

#[test]
fn no_vehicle_within_the_connect_timeout_has_its_own_exit_code() {
    let silent = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let addr = format!("udpout:{}", silent.local_addr().unwrap());
    let o = vrwcal(
        &["run", "--connect", &addr, "--connect-timeout", "1"],
        Duration::from_secs(20),
    );
    assert_eq!(o.status.code(), Some(4), "{}", stderr(&o));
    assert!(stderr(&o).contains("no MAVLink traffic"), "{}", stderr(&o));
}

#[test]
fn ports_lists_without_failing() {
    let o = vrwcal(&["ports", "--json"], Duration::from_secs(20));
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).expect("JSON array");
    assert!(v.is_array());
}

#[test]
fn demo_writes_a_confirmed_value_within_15_percent_of_its_truth_in_under_3_minutes() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    let o = vrwcal(
        &["demo", "--json", "--out", out.to_str().unwrap()],
        Duration::from_secs(180),
    );
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).expect("demo JSON");
    let truth = v["truth"]["param"].as_f64().unwrap();
    let s_v = v["truth"]["s_v"].as_array().unwrap();
    assert_eq!(s_v.len(), 3);
    // The truth's parameter is √(max S_v / dt) with ArduPilot's dt at 400 Hz (12.5 ms).
    let s_max = s_v.iter().map(|x| x.as_f64().unwrap()).fold(0.0, f64::max);
    assert!((truth - (s_max / 0.0125).sqrt()).abs() < 1e-9);
    let w = &v["written"];
    assert_eq!(w["name"], "EK3_ACC_P_NSE");
    assert_eq!(w["confirmed"], true);
    let value = w["value"].as_f64().unwrap();
    assert!(
        (value - truth).abs() <= 0.15 * truth,
        "written {value} vs truth {truth}"
    );
    let held = w["vehicle_value"]
        .as_f64()
        .expect("the simulated vehicle holds a value");
    assert!(
        (held - value).abs() <= 1e-6 * value,
        "vehicle holds {held}, written {value} (float32)"
    );
    assert!(out.join("demo.png").exists());
}

#[test]
fn a_value_without_a_recommendation_is_labelled_implied_not_recommended() {
    // Regression: with no recommendation the table still printed `EK3_ACC_P_NSE = …` beside
    // "recommendation: none", which reads like a value to write. Ten seconds of a real log on
    // its side (tests/fixtures/tlog/): an estimate, far too uncertain to recommend.
    let log = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/tlog/rust-mavlink-log.tlog");
    let o = vrwcal(&["replay", log, "--all-data"], Duration::from_secs(30));
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("recommendation: none"), "{stdout}");
    let line = stdout
        .lines()
        .find(|l| l.contains("EK3_ACC_P_NSE = "))
        .unwrap_or_else(|| panic!("the implied value is still shown: {stdout}"));
    assert!(
        line.starts_with("implied (not recommended): EK3_ACC_P_NSE = "),
        "{line}"
    );
}
