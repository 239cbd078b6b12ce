//! Helpers several test binaries share: a seeded generator and byte mutations for the fuzz-style
//! tests, and the check that the simulated vehicles' Python dependencies are installed. Each
//! binary uses a subset, hence `allow(dead_code)`.
#![allow(dead_code)]

/// A small seeded generator (PCG-style LCG) for reproducible mutations without a dependency.
pub struct Lcg(pub u64);

impl Lcg {
    /// The next 32 random bits.
    pub fn next_u32(&mut self) -> u32 {
        self.0 = self
            .0
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        (self.0 >> 33) as u32
    }

    /// Uniform in 0..n (modulo bias is irrelevant here).
    pub fn below(&mut self, n: u32) -> u32 {
        self.next_u32() % n
    }
}

/// `valid` with 1-5 random mutations: bit flips, byte writes, deletions, insertions, truncation.
pub fn mutate(valid: &[u8], rng: &mut Lcg) -> Vec<u8> {
    let mut data = valid.to_vec();
    for _ in 0..1 + rng.below(5) {
        if data.is_empty() {
            break;
        }
        let at = rng.below(data.len() as u32) as usize;
        match rng.below(5) {
            0 => data[at] ^= 1 << rng.below(8),
            1 => data[at] = rng.next_u32() as u8,
            2 => {
                let n = (1 + rng.below(40) as usize).min(data.len() - at);
                data.drain(at..at + n);
            }
            3 => {
                let junk: Vec<u8> = (0..1 + rng.below(30)).map(|_| rng.next_u32() as u8).collect();
                data.splice(at..at, junk);
            }
            _ => data.truncate(at),
        }
    }
    data
}

/// Fails (never skips) when the simulator's Python dependencies are missing.
pub fn require_python() {
    require_python_modules("pymavlink, numpy");
}

/// Fails (never skips) with the install line when python3 cannot import `modules` (a
/// comma-separated list, e.g. "numpy, pyulog").
pub fn require_python_modules(modules: &str) {
    let ok = std::process::Command::new("python3")
        .args(["-c", &format!("import {modules}")])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    assert!(
        ok,
        "python3 with {modules} is required by these tests: run `bash sitl/install.sh` \
         (or `pip install -r sitl/requirements.txt`)"
    );
}

/// The repository root (where `sitl/` is).
pub fn repo() -> &'static std::path::Path {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// Runs `python3 SCRIPT ARGS` (`script` relative to the repository root) and fails with its
/// stderr unless it succeeds; returns its stdout.
pub fn run_python<S: AsRef<std::ffi::OsStr>>(script: &str, args: &[S]) -> Vec<u8> {
    require_python();
    let out = std::process::Command::new("python3")
        .arg(repo().join(script))
        .args(args)
        .output()
        .expect("python3 runs");
    assert!(
        out.status.success(),
        "{script} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out.stdout
}

/// Runs a simulator (`sitl/make_tlog.py`, `sitl/parity/make_bin.py`) writing `dir/NAME.EXT` and its
/// truth JSON `dir/NAME.json` with `args`; returns the log's path and the truth.
pub fn simulate_log(
    script: &str,
    dir: &std::path::Path,
    name: &str,
    ext: &str,
    args: &[&str],
) -> (std::path::PathBuf, serde_json::Value) {
    let log = dir.join(format!("{name}.{ext}"));
    let truth = dir.join(format!("{name}.json"));
    let mut all: Vec<std::ffi::OsString> = vec![
        "--out".into(),
        log.clone().into(),
        "--truth-out".into(),
        truth.clone().into(),
    ];
    all.extend(args.iter().map(Into::into));
    run_python(script, &all);
    let truth = serde_json::from_str(&std::fs::read_to_string(&truth).unwrap()).unwrap();
    (log, truth)
}

/// `vrwcal replay FILE --json ARGS` with the built binary: the parsed summary (the run must
/// succeed).
pub fn replay_json<S: AsRef<std::ffi::OsStr>>(file: &std::path::Path, args: &[S]) -> serde_json::Value {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_vrwcal"))
        .arg("replay")
        .arg(file)
        .arg("--json")
        .args(args)
        .output()
        .expect("vrwcal runs");
    assert!(
        out.status.success(),
        "replay {} failed: {}",
        file.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("replay prints JSON")
}
