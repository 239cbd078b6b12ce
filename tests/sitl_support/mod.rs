//! Shared by the end-to-end tests (`sitl_e2e.rs`, `sitl_soak.rs`): child processes that are
//! always stopped (a guard kills them in `Drop`, so a failed assertion never leaves a vehicle
//! running), every wait bounded, the simulated vehicles of `sitl/` on free loopback ports, and the
//! readers of what they and `vrwcal` leave behind (truth JSON, summary JSON, `--log` JSONL).
//!
//! Signals go through the `kill` utility: `std` can only send SIGKILL, and both the Python
//! vehicles (truth record at SIGTERM) and `vrwcal run` (final summary at Ctrl-C) need the polite
//! ones.

#![allow(dead_code)] // each test binary uses its own part of this module

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, mpsc};
use std::time::{Duration, Instant};

use serde_json::Value;

/// How long a Python vehicle (or MAVProxy) may take to print its bound address.
pub const STARTUP_TIMEOUT: Duration = Duration::from_secs(30);
/// Wall-clock ceiling of any one scenario: a hang guard only. Outcomes are decided in simulated
/// time (the vehicles run `--pace lockstep`, paced by vrwcal's TIMESYNC answers), so a busy
/// machine makes a scenario slower, never different.
pub const WALL_CEILING: Duration = Duration::from_secs(900);
/// The vehicle option that paces simulated time by the ground station (see `sitl/README.md`).
pub const LOCKSTEP: [&str; 2] = ["--pace", "lockstep"];
/// How long a child may take to exit after SIGTERM / SIGINT before it is killed.
pub const STOP_TIMEOUT: Duration = Duration::from_secs(20);

/// The repository root (the vehicles live in `sitl/`).
pub fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// A child process that is killed when the guard is dropped, if it is still running.
pub struct Proc {
    child: Child,
    /// What it is, for messages.
    pub what: String,
    /// Where its stderr goes (shown when something goes wrong).
    pub stderr_path: PathBuf,
}

impl Proc {
    /// Starts `cmd` with stderr into `dir/<tag>.stderr`; stdout as the caller set it.
    pub fn spawn(mut cmd: Command, what: &str, dir: &Path, tag: &str) -> Proc {
        let stderr_path = dir.join(format!("{tag}.stderr"));
        let stderr = std::fs::File::create(&stderr_path).expect("stderr file");
        let child = cmd
            .stdin(Stdio::null())
            .stderr(stderr)
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {what}: {e} (see sitl/README.md, Install)"));
        Proc {
            child,
            what: what.to_string(),
            stderr_path,
        }
    }

    /// The child's process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Sends `signal` ("TERM", "INT") to the child.
    pub fn signal(&self, signal: &str) {
        let _ = Command::new("kill")
            .args([&format!("-{signal}"), &self.pid().to_string()])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status();
    }

    /// Waits for the exit at most `limit`; `None` if it is still running.
    pub fn wait_for(&mut self, limit: Duration) -> Option<ExitStatus> {
        let started = Instant::now();
        loop {
            if let Some(status) = self.child.try_wait().expect("try_wait") {
                return Some(status);
            }
            if started.elapsed() >= limit {
                return None;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Sends `signal`, waits [`STOP_TIMEOUT`], kills it if it has not gone; panics then.
    pub fn stop_with(&mut self, signal: &str) -> ExitStatus {
        if let Some(status) = self.child.try_wait().expect("try_wait") {
            return status;
        }
        self.signal(signal);
        match self.wait_for(STOP_TIMEOUT) {
            Some(status) => status,
            None => {
                let _ = self.child.kill();
                let _ = self.child.wait();
                panic!(
                    "{} did not exit within {STOP_TIMEOUT:?} of SIG{signal}; stderr:\n{}",
                    self.what,
                    self.stderr()
                );
            }
        }
    }

    /// Its stderr so far (the tail, for messages).
    pub fn stderr(&self) -> String {
        tail(&std::fs::read_to_string(&self.stderr_path).unwrap_or_default(), 4000)
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// The last `n` bytes of `s` (on a char boundary).
pub fn tail(s: &str, n: usize) -> String {
    let mut start = s.len().saturating_sub(n);
    while !s.is_char_boundary(start) {
        start += 1;
    }
    s[start..].to_string()
}

/// Reads the child's stdout lines on a thread (so a full pipe never blocks it) and returns the
/// first line starting with `prefix`, within `limit`; every later `SIM_TIME_S T` line the vehicle
/// prints stores T (in ms) into `sim_time_ms`.
fn first_line_with(child: &mut Child, prefix: &str, limit: Duration, sim_time_ms: Arc<AtomicU64>) -> Option<String> {
    let stdout = child.stdout.take().expect("piped stdout");
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines() {
            let Ok(line) = line else { break };
            if let Some(t) = line
                .strip_prefix("SIM_TIME_S ")
                .and_then(|t| t.trim().parse::<f64>().ok())
            {
                sim_time_ms.store((t * 1e3) as u64, Ordering::Relaxed);
                continue;
            }
            if tx.send(line).is_err() {
                // Nobody listens any more: keep draining so the child never blocks on stdout.
                continue;
            }
        }
    });
    let deadline = Instant::now() + limit;
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match rx.recv_timeout(left) {
            Ok(line) if line.starts_with(prefix) => return Some(line),
            Ok(_) => continue,
            Err(_) => return None,
        }
    }
}

/// A simulated vehicle (`sitl/mock_vehicle.py` or `sitl/mavsdk_vehicle.py`) on a loopback port
/// of its own choosing, and the truth record it writes at exit.
pub struct Vehicle {
    /// The process.
    pub proc: Proc,
    /// The UDP port it listens on (`--listen udp:127.0.0.1:0`).
    pub port: u16,
    /// Its truth record (`--truth-out`).
    pub truth_path: PathBuf,
    /// The newest simulated time it reported (`SIM_TIME_S`, every 10 simulated s), ms.
    sim_time_ms: Arc<AtomicU64>,
}

impl Vehicle {
    /// Starts `sitl/<script>` listening on a free loopback UDP port with `args` (plus
    /// `--listen` and `--truth-out`), and waits for its `LISTENING udp 127.0.0.1:PORT` line.
    pub fn start(script: &str, args: &[String], dir: &Path, tag: &str) -> Vehicle {
        let truth_path = dir.join(format!("{tag}.truth.json"));
        let mut cmd = Command::new("python3");
        cmd.arg(repo().join("sitl").join(script))
            .args(["--listen", "udp:127.0.0.1:0", "--truth-out"])
            .arg(&truth_path)
            .args(args)
            .current_dir(dir)
            .stdout(Stdio::piped());
        let mut proc = Proc::spawn(cmd, &format!("{script} ({tag})"), dir, tag);
        let sim_time_ms = Arc::new(AtomicU64::new(0));
        let line = first_line_with(&mut proc.child, "LISTENING udp ", STARTUP_TIMEOUT, sim_time_ms.clone())
            .unwrap_or_else(|| {
                panic!(
                    "{} printed no LISTENING line within {STARTUP_TIMEOUT:?} (pip install -r sitl/requirements.txt?); \
                 stderr:\n{}",
                    proc.what,
                    proc.stderr()
                )
            });
        let port = line
            .rsplit(':')
            .next()
            .and_then(|p| p.trim().parse().ok())
            .unwrap_or_else(|| panic!("no port in {line:?}"));
        Vehicle {
            proc,
            port,
            truth_path,
            sim_time_ms,
        }
    }

    /// The newest simulated time the vehicle reported, s (a multiple of 10 s; 0 before the
    /// first report).
    pub fn sim_time_s(&self) -> f64 {
        self.sim_time_ms.load(Ordering::Relaxed) as f64 * 1e-3
    }

    /// Waits until the vehicle reports simulated time `t_s` or later, at most `limit` of wall
    /// time; false if it did not get there (or ended first).
    pub fn wait_for_sim_time(&mut self, t_s: f64, limit: Duration) -> bool {
        let started = Instant::now();
        while self.sim_time_s() < t_s {
            if started.elapsed() >= limit || self.proc.wait_for(Duration::ZERO).is_some() {
                return false;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        true
    }

    /// `udpout:127.0.0.1:PORT`, the address `vrwcal` connects to (its first HEARTBEAT tells the
    /// vehicle where to reply).
    pub fn address(&self) -> String {
        format!("udpout:127.0.0.1:{}", self.port)
    }

    /// Waits until the vehicle ends by itself (`--duration`), at most `limit`.
    pub fn wait_for_end(&mut self, limit: Duration) -> bool {
        self.proc.wait_for(limit).is_some()
    }

    /// Stops the vehicle (SIGTERM unless it already ended) and reads its truth record.
    pub fn finish(mut self) -> Value {
        let status = self.proc.stop_with("TERM");
        assert!(
            status.success(),
            "{} exited with {status}; stderr:\n{}",
            self.proc.what,
            self.proc.stderr()
        );
        read_json(&self.truth_path)
    }
}

/// Parses a JSON file, naming it in the panic.
pub fn read_json(path: &Path) -> Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// `vrwcal` as a child: stdout and stderr into files (a pipe nobody reads could fill and block
/// it), stdin not a terminal.
pub struct Vrwcal {
    /// The process.
    pub proc: Proc,
    stdout_path: PathBuf,
}

/// What a finished `vrwcal` left.
#[derive(Debug)]
pub struct Finished {
    /// Exit code (`None`: killed by a signal).
    pub code: Option<i32>,
    /// Its stdout.
    pub stdout: String,
    /// Its stderr (tail).
    pub stderr: String,
}

impl Finished {
    /// Stdout as JSON (`--json`), panicking with stderr when it is not.
    pub fn json(&self) -> Value {
        serde_json::from_str(&self.stdout)
            .unwrap_or_else(|e| panic!("stdout is not JSON ({e}):\n{}\nstderr:\n{}", self.stdout, self.stderr))
    }
}

impl Vrwcal {
    /// Starts the release binary with `args`.
    pub fn start(args: &[String], dir: &Path, tag: &str) -> Vrwcal {
        let stdout_path = dir.join(format!("{tag}.stdout"));
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_vrwcal"));
        cmd.args(args)
            .current_dir(dir)
            .stdout(std::fs::File::create(&stdout_path).expect("stdout file"));
        Vrwcal {
            proc: Proc::spawn(cmd, &format!("vrwcal {tag}"), dir, tag),
            stdout_path,
        }
    }

    /// Waits for it to end by itself within `limit` (else SIGINT, as Ctrl-C, then a panic if it
    /// does not go).
    pub fn wait(mut self, limit: Duration) -> Finished {
        if self.proc.wait_for(limit).is_none() {
            self.proc.stop_with("INT");
            panic!(
                "{} did not end within {limit:?}; stderr:\n{}",
                self.proc.what,
                self.proc.stderr()
            );
        }
        self.collect()
    }

    /// Ends it with SIGINT (Ctrl-C: a clean end with the final summary).
    pub fn interrupt(mut self) -> Finished {
        self.proc.stop_with("INT");
        self.collect()
    }

    fn collect(mut self) -> Finished {
        let status = self.proc.wait_for(Duration::ZERO).expect("ended");
        Finished {
            code: status.code(),
            stdout: std::fs::read_to_string(&self.stdout_path).unwrap_or_default(),
            stderr: self.proc.stderr(),
        }
    }
}

/// Runs `vrwcal args` to its end within `limit`.
pub fn vrwcal(args: &[String], dir: &Path, tag: &str, limit: Duration) -> Finished {
    Vrwcal::start(args, dir, tag).wait(limit)
}

/// `&["a", "b"]` as owned strings.
pub fn strings(args: &[&str]) -> Vec<String> {
    args.iter().map(|s| s.to_string()).collect()
}

/// The lines of a `--log FILE.jsonl`.
pub fn read_log(path: &Path) -> Vec<Value> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    text.lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{}: bad line {l:?}: {e}", path.display())))
        .collect()
}

/// The log's events named `event` (`write_attempted`, `link_lost`, …).
pub fn events<'a>(log: &'a [Value], event: &'a str) -> impl Iterator<Item = &'a Value> + 'a {
    log.iter().filter(move |l| l["kind"] == "event" && l["event"] == event)
}

/// One estimate line of the log: Ŝ_v and σ per body axis (m²/s³), at `t_s` (wall s since start).
#[derive(Debug, Clone, Copy)]
pub struct LoggedEstimate {
    /// Wall-clock seconds since the run started.
    pub t_s: f64,
    /// Ŝ_v per axis.
    pub s_v: [f64; 3],
    /// Standard error per axis (infinite while unknown).
    pub s_v_std: [f64; 3],
    /// The recommended parameter's own relative standard error, when a recommendation stood.
    pub param_rel_std: Option<f64>,
}

/// Every estimate line of the log, in order.
pub fn estimates(log: &[Value]) -> Vec<LoggedEstimate> {
    let axis = |v: &Value, i: usize| v[i].as_f64().unwrap_or(f64::INFINITY);
    log.iter()
        .filter(|l| l["kind"] == "estimate")
        .map(|l| LoggedEstimate {
            t_s: l["t_s"].as_f64().unwrap(),
            s_v: [0, 1, 2].map(|i| axis(&l["s_v"], i)),
            s_v_std: [0, 1, 2].map(|i| axis(&l["s_v_std"], i)),
            param_rel_std: l["param_rel_std"].as_f64(),
        })
        .collect()
}

/// The estimate in force when the write of `value` was first attempted: the last estimate line
/// logged before that `write_attempted` event.
pub fn estimate_at_write(log: &[Value], value: f64) -> LoggedEstimate {
    let mut last = None;
    for l in log {
        if l["kind"] == "estimate" {
            last = estimates(std::slice::from_ref(l)).pop();
        }
        if l["kind"] == "event"
            && l["event"] == "write_attempted"
            && (l["new"].as_f64().unwrap() - value).abs() <= 1e-6 * value.abs()
        {
            return last.expect("an estimate before the write");
        }
    }
    panic!("no write_attempted event with new = {value} in the log");
}

/// Asserts that the parameter a vehicle holds, `held`, is √(S_v/dt) of its truth, `truth`,
/// within `k` standard errors of the parameter as the run itself reported it at the write
/// (`rel_std_param`, the recommendation's `rel_std`).
pub fn assert_param_within_sigma(what: &str, held: f64, truth: f64, rel_std_param: f64, k: f64) {
    assert!(
        rel_std_param.is_finite() && rel_std_param > 0.0,
        "{what}: no usable σ ({rel_std_param})"
    );
    let tol = k * rel_std_param * truth;
    eprintln!(
        "{what}: holds {held:.4}, truth {truth:.4} ({:+.1} %, σ of the parameter {:.1} %)",
        100.0 * (held - truth) / truth,
        100.0 * rel_std_param
    );
    assert!(
        (held - truth).abs() <= tol,
        "{what}: the vehicle holds {held:.4}, truth √(S_v/dt) = {truth:.4}: off by {:.1} %, more than {k} σ = {:.1} % \
         (σ of the parameter {:.1} % at the write)",
        100.0 * (held - truth) / truth,
        100.0 * k * rel_std_param,
        100.0 * rel_std_param
    );
}

/// A loopback UDP port that was free a moment ago (for MAVProxy's `--out`, which cannot pick
/// one itself and say which).
pub fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .and_then(|s| s.local_addr())
        .expect("bind a loopback UDP socket")
        .port()
}

/// The truth record's PARAM_SETs (`param_sets`), in order.
pub fn param_sets(truth: &Value) -> &Vec<Value> {
    truth["param_sets"].as_array().expect("param_sets")
}

/// A number from a JSON value, naming the path in the panic.
pub fn num(v: &Value, what: &str) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("{what} is not a number: {v}"))
}
