//! `vrwcal run --write ask` on a terminal (issue 16, item 5): the question is shown, "y" writes
//! the value asked about and "n" writes nothing; the status line never outgrows the terminal.
//!
//! The terminal is a real pseudo-terminal (`sitl/pty_run.py`, standard library only), 100
//! columns wide; the vehicle is `sitl/mock_vehicle.py` in lockstep (pymavlink, with its truth
//! record as the outside oracle). `run` ends with Ctrl-C when the vehicle's simulated flight is over.
//!
//! Needs `bash sitl/install.sh` (pymavlink, numpy); fails, never skips, without.

mod sitl_support;

use std::process::{Command, Stdio};
use std::time::Duration;

use sitl_support::{LOCKSTEP, Proc, Vehicle, num, param_sets, repo, strings};

/// The pseudo-terminal's width.
const COLUMNS: usize = 100;
/// Hang guard (wall clock) for one scenario, not a deadline: the flight is in lockstep and
/// takes what the machine gives it (both scenarios ran 700 s simulated in about 250 s of wall
/// time beside three compilers on the 2 cores, where 300 s had been the limit).
const LIMIT: Duration = Duration::from_secs(900);

/// The question `run --write ask` prints (src/cli/run.rs, `ask_on_terminal`).
const QUESTION: &str = r"write EK3_ACC_P_NSE = [0-9.]+ \(now [0-9.]+\)\? \[y/N\]";

/// What one scenario left: the vehicle's truth and the terminal's transcript.
struct Asked {
    truth: serde_json::Value,
    transcript: String,
    code: Option<i32>,
}

/// The mock vehicle, then `vrwcal run --write ask` on a pseudo-terminal answering `answer`.
fn ask(tag: &str, answer: &str) -> Asked {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let vehicle = Vehicle::start(
        "mock_vehicle.py",
        // Lockstep: simulated time moves as fast as `run` answers TIMESYNC, so a busy machine
        // slows the flight down instead of changing it.
        &strings(&[LOCKSTEP[0], LOCKSTEP[1], "--duration", "700", "--seed", "31"]),
        d,
        tag,
    );
    let transcript = d.join(format!("{tag}.transcript"));
    let mut cmd = Command::new("python3");
    cmd.arg(repo().join("sitl/pty_run.py"))
        .args([
            "--expect",
            QUESTION,
            "--answer",
            answer,
            "--columns",
            &COLUMNS.to_string(),
        ])
        .arg("--stop-when-exists")
        .arg(&vehicle.truth_path)
        .arg("--transcript")
        .arg(&transcript)
        .args(["--timeout", &LIMIT.as_secs().to_string(), "--"])
        .arg(env!("CARGO_BIN_EXE_vrwcal"))
        .args([
            "run",
            "--connect",
            &vehicle.address(),
            "--write",
            "ask",
            "--connect-timeout",
            "300",
        ])
        // The write protocol is under test, not the estimator: one `ml` chain converges soonest.
        .args(["--method", "ml", "--latency", "0", "--max-rel-std", "0.125"])
        .arg("--state")
        .arg(d.join(format!("{tag}.state.json")))
        .current_dir(d)
        .stdout(Stdio::null());
    let mut driver = Proc::spawn(cmd, &format!("pty_run ({tag})"), d, &format!("{tag}.pty"));
    let status = driver
        .wait_for(LIMIT + Duration::from_secs(30))
        .unwrap_or_else(|| panic!("{tag}: the terminal driver did not end; {}", driver.stderr()));
    let transcript = String::from_utf8_lossy(&std::fs::read(&transcript).unwrap_or_default()).into_owned();
    // vrwcal's failure first: stopping the vehicle after it would report only the vehicle.
    assert!(
        status.success(),
        "{tag}: run --write ask ended with {status}; transcript:\n{transcript}\nterminal driver:\n{}",
        driver.stderr()
    );
    Asked {
        truth: vehicle.finish(),
        transcript,
        code: status.code(),
    }
}

/// Every row the terminal showed, split at newlines and carriage returns (a redraw in place
/// starts with `\r`), escape sequences removed.
fn rows(transcript: &str) -> Vec<String> {
    let plain = {
        let mut out = String::new();
        let mut chars = transcript.chars().peekable();
        while let Some(c) = chars.next() {
            if c == '\x1b' {
                // CSI: ESC [ parameters final-byte.
                if chars.peek() == Some(&'[') {
                    chars.next();
                    for c in chars.by_ref() {
                        if ('@'..='~').contains(&c) {
                            break;
                        }
                    }
                }
                continue;
            }
            out.push(c);
        }
        out
    };
    plain.split(['\n', '\r']).map(str::to_string).collect()
}

/// The status line's rows (they start with the link phase) never reach the terminal's width,
/// so a redraw in place never wraps.
fn assert_status_fits(tag: &str, transcript: &str) {
    let status: Vec<String> = rows(transcript)
        .into_iter()
        .filter(|r| r.starts_with("connected") || r.starts_with("searching") || r.starts_with("lost"))
        .collect();
    assert!(!status.is_empty(), "{tag}: no status line drawn:\n{transcript}");
    for r in &status {
        assert!(
            r.chars().count() < COLUMNS,
            "{tag}: a status row of {} columns on a {COLUMNS}-column terminal: {r}",
            r.chars().count()
        );
    }
}

#[test]
fn yes_writes_the_value_asked_about_and_no_writes_nothing() {
    let (yes, no) = std::thread::scope(|s| {
        let yes = s.spawn(|| ask("yes", "y"));
        let no = s.spawn(|| ask("no", "n"));
        (yes.join().unwrap(), no.join().unwrap())
    });
    for (tag, a) in [("yes", &yes), ("no", &no)] {
        assert_eq!(a.code, Some(0), "{tag}: exit code; transcript:\n{}", a.transcript);
        let asked = asked_value(&a.transcript);
        assert!(
            asked.is_some(),
            "{tag}: the question was never shown:\n{}",
            a.transcript
        );
        assert_status_fits(tag, &a.transcript);
    }
    // "y": exactly the value asked about reached the vehicle, and it holds it.
    let asked = asked_value(&yes.transcript).unwrap();
    let sets = param_sets(&yes.truth);
    assert!(!sets.is_empty(), "yes: no PARAM_SET:\n{}", yes.transcript);
    let first = num(&sets[0]["value"], "value");
    assert!((first - asked).abs() <= 1e-4, "yes: asked about {asked}, wrote {first}");
    let held = num(&yes.truth["params_final"]["EK3_ACC_P_NSE"], "params_final");
    assert!((held - first).abs() <= 1e-6 * first, "yes: holds {held}, wrote {first}");
    // "n": nothing reached the vehicle.
    assert!(
        param_sets(&no.truth).is_empty(),
        "no: PARAM_SET after a no: {:#}",
        no.truth["param_sets"]
    );
    assert_eq!(no.truth["params_final"], no.truth["params_initial"]);
}

/// The value of the first question in the transcript (`write EK3_ACC_P_NSE = 0.4812 (now …)`).
fn asked_value(transcript: &str) -> Option<f64> {
    let at = transcript.find("write EK3_ACC_P_NSE = ")? + "write EK3_ACC_P_NSE = ".len();
    let rest = &transcript[at..];
    let end = rest.find(' ')?;
    rest[..end].parse().ok()
}
