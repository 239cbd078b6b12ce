//! Runs the Python vehicles' own test suite (`sitl/tests/`, pytest): the shared physics against
//! closed forms, `make_tlog.py` read back with pymavlink, `mock_vehicle.py` driven over loopback,
//! MAVProxy and MAVSDK in the loop. Needs `sitl/requirements.txt` and `sitl/requirements-e2e.txt`
//! installed (`.ci/run` does); fails, never skips, when they are missing.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Wall-clock bound on the whole suite (it takes a few minutes on a loaded 2-core machine).
const SUITE_TIMEOUT: Duration = Duration::from_secs(20 * 60);

#[test]
fn sitl_pytest_suite_passes() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("pytest.log");
    let mut child = Command::new("python3")
        .args(["-m", "pytest", "-q", "-p", "no:cacheprovider", "sitl/tests"])
        .current_dir(root)
        .stdout(std::fs::File::create(&log).unwrap())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("python3 runs (pip install -r sitl/requirements.txt)");
    let started = Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break Some(status);
        }
        if started.elapsed() > SUITE_TIMEOUT {
            child.kill().ok();
            child.wait().ok();
            break None;
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    let output = std::fs::read_to_string(&log).unwrap_or_default();
    match status {
        Some(s) if s.success() => eprintln!("{}", output.lines().last().unwrap_or("")),
        Some(s) => panic!(
            "sitl pytest suite failed ({s}); install with `pip install -r sitl/requirements.txt` and \
             `pip install --no-deps -r sitl/requirements-e2e.txt`:\n{output}"
        ),
        None => panic!("sitl pytest suite did not finish within {SUITE_TIMEOUT:?}:\n{output}"),
    }
}
