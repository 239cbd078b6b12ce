//! `vrwcal run`: the live calibrator. Parses and validates the arguments (before any I/O), opens
//! the link, hands it to [`crate::link::driver::run`] and prints what the run did.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use serde::Serialize;

use crate::cli::{Exit, MethodArg};
use crate::estimators::Method;
use crate::link::connection::{Address, Link, LinkOptions, Signing, SigningKey};
use crate::link::driver::{self, Asker, PipelineChoice, RunError, RunOptions, RunReport};
use crate::link::run_figure::draw_run_figure;
use crate::link::session::{SessionConfig, WriteMode};
use crate::link::state_file;
use crate::pipeline::PipelineConfig;

/// Exit codes of `run`, `revert` and `demo` (also in `--help`).
pub const EXIT_CODES_HELP: &str = "\
Exit codes:
  0  the run ended normally (also when a write was refused or not confirmed: see the summary)
  1  another error (event log or figure could not be written, ...)
  2  bad arguments or configuration
  3  the link could not be opened (port in use, no such device, connection refused)
  4  no vehicle within --connect-timeout (no traffic, or no autopilot HEARTBEAT)
  5  frames arrived but were refused by signing (wrong --signing-key, or unsigned without --allow-unsigned)
  6  revert: a restore was not confirmed";

/// Exit code: bad arguments or configuration.
pub const EXIT_BAD_ARGS: u8 = 2;
/// Exit code: the link could not be opened.
pub const EXIT_LINK_OPEN: u8 = 3;
/// Exit code: no vehicle within the connect timeout.
pub const EXIT_NO_VEHICLE: u8 = 4;
/// Exit code: traffic refused by signing.
pub const EXIT_SIGNING_REFUSED: u8 = 5;
/// Exit code: a revert restore not confirmed.
pub const EXIT_NOT_RESTORED: u8 = 6;

/// Whether the recommended value is written to the vehicle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum WriteArg {
    /// Only report what would be written.
    Off,
    /// Ask on the terminal before each write (refused when stdin is not a terminal).
    Ask,
    /// Write by itself when every guard allows it.
    Auto,
}

impl From<WriteArg> for WriteMode {
    fn from(w: WriteArg) -> Self {
        match w {
            WriteArg::Off => WriteMode::Off,
            WriteArg::Ask => WriteMode::Ask,
            WriteArg::Auto => WriteMode::Auto,
        }
    }
}

/// The link options every live subcommand shares.
#[derive(Debug, Clone, clap::Args)]
pub struct LinkArgs {
    /// Link address: udpin:IP:PORT (listen; SITL and MAVProxy --out send here), udpout:HOST:PORT,
    /// tcpin:IP:PORT, tcpout:HOST:PORT (SITL's 5760), serial:DEVICE:BAUD (DEVICE may contain ':').
    #[arg(long, value_name = "ADDR")]
    pub connect: String,
    /// Give up when no autopilot HEARTBEAT arrives within this many seconds.
    #[arg(long, value_name = "S", default_value_t = 30.0)]
    pub connect_timeout: f64,
    /// Only this system id is the vehicle (with --target-component); default: the first
    /// autopilot HEARTBEAT.
    #[arg(long, value_name = "N", requires = "target_component")]
    pub target_system: Option<u8>,
    /// Only this component id is the vehicle (with --target-system).
    #[arg(long, value_name = "N", requires = "target_system")]
    pub target_component: Option<u8>,
    /// Our own MAVLink system id (1-255).
    #[arg(long, value_name = "N", default_value_t = crate::link::connection::DEFAULT_SYSTEM_ID)]
    pub system_id: u8,
    /// Our own MAVLink component id (1-255).
    #[arg(long, value_name = "N", default_value_t = crate::link::connection::DEFAULT_COMPONENT_ID)]
    pub component_id: u8,
    /// MAVLink 2 signing key file (64 hex digits or 32 raw bytes): outgoing frames are signed,
    /// unsigned or badly signed incoming frames refused.
    #[arg(long, value_name = "FILE")]
    pub signing_key: Option<PathBuf>,
    /// With --signing-key, accept unsigned incoming frames too (badly signed ones stay refused).
    #[arg(long, requires = "signing_key")]
    pub allow_unsigned: bool,
    /// State file holding the original parameter values (default: in the user's data directory).
    #[arg(long, value_name = "FILE")]
    pub state: Option<PathBuf>,
}

/// A link configuration checked before any I/O.
#[derive(Debug, Clone)]
pub struct CheckedLink {
    /// The address.
    pub address: Address,
    /// Our ids and signing.
    pub options: LinkOptions,
    /// Connect timeout.
    pub connect_timeout: Duration,
    /// The target, if given.
    pub target: Option<(u8, u8)>,
}

/// A bad-arguments error (exit code 2).
pub fn bad_args(e: anyhow::Error) -> anyhow::Error {
    Exit::new(EXIT_BAD_ARGS, e).into()
}

impl LinkArgs {
    /// Validates addresses, ids, the timeout and reads the signing key (no network I/O).
    pub fn check(&self) -> anyhow::Result<CheckedLink> {
        let address: Address = self.connect.parse().map_err(|e| bad_args(anyhow::Error::new(e)))?;
        if !(self.connect_timeout.is_finite() && self.connect_timeout > 0.0) {
            return Err(bad_args(anyhow::anyhow!(
                "--connect-timeout is {}; give a positive number of seconds",
                self.connect_timeout
            )));
        }
        if self.system_id == 0 || self.component_id == 0 {
            return Err(bad_args(anyhow::anyhow!(
                "--system-id and --component-id must be 1-255 (0 is the broadcast id)"
            )));
        }
        let signing = match &self.signing_key {
            Some(path) => Some(Signing {
                key: SigningKey::from_file(path).map_err(|e| bad_args(anyhow::Error::new(e)))?,
                link_id: 0,
                allow_unsigned: self.allow_unsigned,
            }),
            None => None,
        };
        Ok(CheckedLink {
            address,
            options: LinkOptions {
                system_id: self.system_id,
                component_id: self.component_id,
                signing,
            },
            connect_timeout: Duration::from_secs_f64(self.connect_timeout),
            target: self.target_system.zip(self.target_component),
        })
    }

    /// The state file: the one given, else the default path.
    pub fn state_path(&self) -> anyhow::Result<PathBuf> {
        match &self.state {
            Some(p) => Ok(p.clone()),
            None => state_file::default_path()
                .context("no default state file location; give --state FILE")
                .map_err(bad_args),
        }
    }
}

/// Arguments of `vrwcal run`.
#[derive(Debug, clap::Args)]
#[command(after_help = EXIT_CODES_HELP)]
pub struct Args {
    /// The link.
    #[command(flatten)]
    pub link: LinkArgs,
    /// Scenario file (TOML, as config/ardupilot.toml); default: the embedded configuration of the
    /// autopilot the vehicle's HEARTBEAT names.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Estimation method: mlx (default, as `replay`) models what real feedback does (latency,
    /// its noise level, correlated GPS error, attitude error); ml is the white model, a little
    /// faster to converge on ideal feedback and refused by the diagnostics when the feedback
    /// is not white; cm is the published covariance matching.
    #[arg(long, value_enum, default_value_t = MethodArg::Mlx)]
    pub method: MethodArg,
    /// Write the recommended EKF parameter back: off (report only), ask, auto.
    #[arg(long, value_enum, default_value_t = WriteArg::Off)]
    pub write: WriteArg,
    /// End after this many seconds of wall-clock time (default: until Ctrl-C).
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
    /// Write the vehicle even while it is armed.
    #[arg(long)]
    pub allow_armed: bool,
    /// Write only once the parameter is known: its own relative standard error (the
    /// recommendation's `rel_std`, from every axis that could set it) at most this fraction
    /// (0.05: ±5 % at 1σ; at most 0.125, which is reached about four times sooner). Axes that
    /// cannot set the parameter do not hold the write back.
    #[arg(long, value_name = "FRACTION", default_value_t = crate::link::write_guard::DEFAULT_MAX_REL_STD)]
    pub max_rel_std: f64,
    /// A write needs the new value to differ from the vehicle's by more than this fraction.
    #[arg(long, value_name = "FRACTION", default_value_t = 0.10)]
    pub min_change: f64,
    /// Seconds of wall-clock time between two writes of a parameter.
    #[arg(long, value_name = "S", default_value_t = 30.0)]
    pub write_interval: f64,
    /// One write changes the value by at most this factor (new within [old/F, old·F]); a larger
    /// change goes in steps, --write-interval apart.
    #[arg(long, value_name = "F", default_value_t = 2.0)]
    pub max_step: f64,
    /// IMU rate to ask for (RAW_IMU / HIGHRES_IMU, Hz); raised to 4 × the vehicle's accelerometer
    /// filter cutoff, capped at 0.8 × SCHED_LOOP_RATE on ArduPilot. 0: do not ask.
    #[arg(long, value_name = "HZ", default_value_t = 100.0)]
    pub imu_rate: f64,
    /// ATTITUDE_QUATERNION rate to ask for (Hz; 0: do not ask).
    #[arg(long, value_name = "HZ", default_value_t = 50.0)]
    pub attitude_rate: f64,
    /// GPS_RAW_INT rate to ask for (Hz; 0: do not ask).
    #[arg(long, value_name = "HZ", default_value_t = 10.0)]
    pub gps_rate: f64,
    /// Also ask for ArduPilot's second IMU (SCALED_IMU2) at the IMU rate.
    #[arg(long)]
    pub secondary_imu: bool,
    /// The link is lost when no vehicle HEARTBEAT came for this many seconds (at least 2):
    /// estimation pauses and nothing is written until it is back.
    #[arg(long, value_name = "S", default_value_t = 3.0)]
    pub link_timeout: f64,
    /// Event log: one JSON line per estimate update and per event.
    #[arg(long, value_name = "FILE.jsonl")]
    pub log: Option<PathBuf>,
    /// Record what the estimator was given as a .tlog (each message with its receive time), so
    /// that `vrwcal replay FILE` reproduces this run's estimate, verdict and recommendation.
    #[arg(long, value_name = "FILE.tlog")]
    pub tlog: Option<PathBuf>,
    /// Directory for the figure of Ŝ_v ± σ against time with the writes marked (run.png); with
    /// --at-rest also the Allan deviation (allan.png).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Print the final summary as one JSON object on stdout instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Noise and latency (as `replay`).
    #[command(flatten)]
    pub ingest: super::ingest_args::IngestArgs,
    /// Bench calibration of a vehicle standing still: the whole run is taken as at rest and
    /// calibrated with zero-velocity feedback (S_v, VRW, µg/√Hz and the Allan deviation, as
    /// `replay` gives for an at-rest segment). Never writes the EKF parameter (the sensor's own
    /// noise is not what the EKF needs in flight); runs until --duration, Ctrl-C, or
    /// --at-rest-rel-std is met.
    #[arg(long, conflicts_with = "config")]
    pub at_rest: bool,
    /// With --at-rest: stop by itself once every axis has a relative σ of S_v at most this and
    /// at least 120 s of IMU data are in (0: only --duration or Ctrl-C stop it).
    #[arg(long, value_name = "FRACTION", default_value_t = crate::at_rest::DEFAULT_LIVE_REL_STD, requires = "at_rest")]
    pub at_rest_rel_std: f64,
    /// With --at-rest: write Kalibr's imu.yaml (noise densities, random walks, update rate, and
    /// a comment block saying how each was measured) to this file at the end.
    #[arg(long, value_name = "FILE", requires = "at_rest")]
    pub imu_yaml: Option<PathBuf>,
}

/// Everything `run` needs, validated.
#[derive(Debug)]
pub struct Checked {
    /// The link.
    pub link: CheckedLink,
    /// The driver's options.
    pub options: RunOptions,
    /// Figure directory.
    pub out: Option<PathBuf>,
    /// JSON output.
    pub json: bool,
    /// Kalibr imu.yaml to write (--at-rest).
    pub imu_yaml: Option<PathBuf>,
}

/// A stream rate flag: 0 (not asked for) to [`MAX_STREAM_RATE_HZ`].
fn stream_rate(flag: &str, hz: f64) -> anyhow::Result<f64> {
    if hz.is_finite() && (0.0..=MAX_STREAM_RATE_HZ).contains(&hz) {
        Ok(hz)
    } else {
        Err(bad_args(anyhow::anyhow!(
            "--{flag} is {hz}; give a rate in Hz from 0 (do not ask for it) to {MAX_STREAM_RATE_HZ}"
        )))
    }
}

/// Highest stream rate accepted on the command line (Hz; the session refuses more).
pub const MAX_STREAM_RATE_HZ: f64 = 2000.0;

fn positive(flag: &str, v: Option<f64>) -> anyhow::Result<Option<f64>> {
    match v {
        Some(x) if !(x.is_finite() && x > 0.0) => {
            Err(bad_args(anyhow::anyhow!("--{flag} is {x}; give a positive number")))
        }
        other => Ok(other),
    }
}

impl Args {
    /// Validates every argument and reads the files they name (config, key, state), before any
    /// network I/O.
    pub fn check(&self) -> anyhow::Result<Checked> {
        let link = self.link.check()?;
        let duration = positive("duration", self.duration)?.map(Duration::from_secs_f64);
        let noise = self.ingest.noise().map_err(bad_args)?;
        let latency = self.ingest.latency_mode();
        let method = Method::from(self.method);
        let pipeline = match &self.config {
            Some(path) => {
                let config = PipelineConfig::from_file(path, method)
                    .with_context(|| format!("config {}", path.display()))
                    .map_err(bad_args)?
                    .with_noise(noise)
                    .with_latency_mode(latency);
                PipelineChoice::Given(Box::new(config))
            }
            None => PipelineChoice::Embedded { method, noise, latency },
        };
        let pipeline = if self.at_rest {
            if self.write != WriteArg::Off {
                return Err(bad_args(anyhow::anyhow!(
                    "--at-rest never writes the EKF parameter (the sensor's own noise at rest is not what the EKF \
                     needs in flight); drop --write"
                )));
            }
            if !(self.at_rest_rel_std.is_finite() && (0.0..1.0).contains(&self.at_rest_rel_std)) {
                return Err(bad_args(anyhow::anyhow!(
                    "--at-rest-rel-std is {}; give a fraction from 0 (never stop by itself) to below 1",
                    self.at_rest_rel_std
                )));
            }
            PipelineChoice::AtRest(crate::at_rest::StopRule {
                max_rel_std: (self.at_rest_rel_std > 0.0).then_some(self.at_rest_rel_std),
                min_duration_s: crate::at_rest::MIN_LIVE_DURATION_S,
            })
        } else {
            pipeline
        };
        let write_mode = WriteMode::from(self.write);
        let stdin_terminal = std::io::IsTerminal::is_terminal(&std::io::stdin());
        if self.write == WriteArg::Ask && !stdin_terminal {
            return Err(bad_args(anyhow::anyhow!(
                "--write ask needs a terminal on stdin to ask on; use --write auto or off"
            )));
        }
        let (state_path, saved) = if write_mode == WriteMode::Off && self.link.state.is_none() {
            (None, state_file::SavedParams::default())
        } else {
            let path = self.link.state_path()?;
            let saved = if path.exists() {
                state_file::load(&path)
                    .with_context(|| format!("state file {}", path.display()))
                    .map_err(bad_args)?
            } else {
                state_file::SavedParams::default()
            };
            (Some(path), saved)
        };
        let guard = crate::link::write_guard::GuardConfig {
            max_rel_std: self.max_rel_std,
            min_rel_change: self.min_change,
            min_interval_us: self.write_interval_us()?,
            max_factor: self.max_step,
            ..Default::default()
        };
        guard
            .check()
            .map_err(|why| bad_args(anyhow::anyhow!("{}", guard_flag_message(&why))))?;
        let stream_rates_hz = crate::link::streams::StreamRates {
            imu_hz: stream_rate("imu-rate", self.imu_rate)?,
            attitude_hz: stream_rate("attitude-rate", self.attitude_rate)?,
            gps_hz: stream_rate("gps-rate", self.gps_rate)?,
            secondary_imu: self.secondary_imu,
            ..Default::default()
        };
        let min_timeout_s = 2.0 * crate::link::session::HEARTBEAT_PERIOD_US as f64 * 1e-6;
        if !(self.link_timeout.is_finite() && self.link_timeout >= min_timeout_s && self.link_timeout <= 3600.0) {
            return Err(bad_args(anyhow::anyhow!(
                "--link-timeout is {}; give seconds from {min_timeout_s} (HEARTBEATs come once a second) to 3600",
                self.link_timeout
            )));
        }
        if let Some(dir) = &self.out {
            std::fs::create_dir_all(dir).with_context(|| format!("cannot create --out {}", dir.display()))?;
        }
        let session = SessionConfig {
            own_system_id: link.options.system_id,
            own_component_id: link.options.component_id,
            target: link.target,
            write_mode,
            allow_armed: self.allow_armed,
            saved,
            guard,
            stream_rates_hz,
            link_timeout_us: (self.link_timeout * 1e6).round() as u64,
            ..SessionConfig::default()
        };
        // Everything above was checked flag by flag; this is the session's own check of the whole.
        session.check().map_err(|e| bad_args(anyhow::Error::new(e)))?;
        let asker: Option<Asker> = (write_mode == WriteMode::Ask).then(|| Arc::new(ask_on_terminal) as Asker);
        let options = RunOptions {
            input: link.address.to_string(),
            session,
            pipeline,
            duration,
            connect_timeout: link.connect_timeout,
            state_file: state_path,
            log: self.log.clone(),
            tlog: self.tlog.clone(),
            status_line: crate::cli::stderr_is_terminal(),
            asker,
        };
        Ok(Checked {
            link,
            options,
            out: self.out.clone(),
            json: self.json,
            imu_yaml: self.imu_yaml.clone(),
        })
    }
}

impl Args {
    fn write_interval_us(&self) -> anyhow::Result<u64> {
        if self.write_interval.is_finite() && (0.0..=86_400.0).contains(&self.write_interval) {
            Ok((self.write_interval * 1e6).round() as u64)
        } else {
            Err(bad_args(anyhow::anyhow!(
                "--write-interval is {}; give seconds from 0 to 86400",
                self.write_interval
            )))
        }
    }
}

/// The guard's message with its field names as the flags that set them.
fn guard_flag_message(why: &str) -> String {
    why.replace("max_rel_std", "--max-rel-std")
        .replace("min_rel_change", "--min-change")
        .replace("max_factor", "--max-step")
}

/// Asks on the terminal (stderr prompt, stdin answer); anything but y/yes is a no.
fn ask_on_terminal(name: &str, old: f64, new: f64) -> bool {
    eprint!("\nwrite {name} = {new:.4} (now {old:.4})? [y/N] ");
    let mut line = String::new();
    if std::io::stdin().read_line(&mut line).is_err() {
        return false;
    }
    matches!(line.trim().to_ascii_lowercase().as_str(), "y" | "yes")
}

/// The tokio runtime `run`, `revert` and `demo` drive their link on: two workers (the link's
/// reader and the driver), timers and sockets.
pub fn link_runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("cannot start the tokio runtime")
}

/// Opens the link within the connect timeout (a `tcpin` waits for its client).
pub async fn open_link(link: &CheckedLink) -> anyhow::Result<Link> {
    match tokio::time::timeout(link.connect_timeout, Link::open(&link.address, link.options.clone())).await {
        Ok(Ok(l)) => Ok(l),
        Ok(Err(e)) => Err(Exit::new(EXIT_LINK_OPEN, anyhow::Error::new(e)).into()),
        Err(_) => Err(Exit::new(
            EXIT_NO_VEHICLE,
            anyhow::anyhow!(
                "{}: nobody connected within {:.0} s",
                link.address,
                link.connect_timeout.as_secs_f64()
            ),
        )
        .into()),
    }
}

/// Maps a driver error to its exit code.
pub fn run_error(e: RunError) -> anyhow::Error {
    let code = match &e {
        RunError::NoTraffic { .. } | RunError::NoVehicle { .. } => EXIT_NO_VEHICLE,
        RunError::RefusedBySigning { .. } => EXIT_SIGNING_REFUSED,
        RunError::Log(_) | RunError::Tlog { .. } | RunError::StateFile { .. } | RunError::Link(_) => 1,
    };
    Exit::new(code, anyhow::Error::new(e)).into()
}

/// A future that resolves on Ctrl-C (never, if the signal handler cannot be installed).
pub async fn ctrl_c() {
    if tokio::signal::ctrl_c().await.is_err() {
        std::future::pending::<()>().await;
    }
}

/// Runs `vrwcal run`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let checked = args.check()?;
    let runtime = link_runtime()?;
    let report = runtime.block_on(async {
        let link = Arc::new(open_link(&checked.link).await?);
        driver::run(link, ctrl_c(), checked.options).await.map_err(run_error)
    })?;
    if let Some(dir) = &checked.out {
        let path = dir.join("run.png");
        draw_run_figure(&path, &report, None)?;
        if let Some(a) = &report.at_rest {
            let png = dir.join("allan.png");
            if a.draw_allan(&png, [None; 3])
                .with_context(|| format!("cannot draw {}", png.display()))?
            {
                eprintln!("wrote {}", png.display());
            }
        }
    }
    if let Some(path) = &checked.imu_yaml {
        super::logs::write_imu_yaml(path, report.at_rest.as_ref(), report.at_rest_reason.as_deref())?;
    }
    print_summary(&report, checked.json)
}

/// The final summary as `--json` prints it.
#[derive(Debug, Serialize)]
pub struct RunSummary<'a> {
    /// The vehicle (system, component, autopilot), once found.
    pub vehicle: Option<crate::link::session::VehicleInfo>,
    /// How the run ended.
    pub ended: driver::RunEnd,
    /// Wall-clock seconds.
    pub elapsed_s: f64,
    /// Requested and measured stream rates.
    pub rates: &'a [crate::link::streams::StreamStatus],
    /// What the link carries (bytes/s, RADIO_STATUS), the rates fitted to it and what follows.
    pub link_capacity: &'a crate::link::capacity::LinkCapacity,
    /// Ŝ_v per body axis (m²/s³), once estimated.
    pub s_v: Option<[f64; 3]>,
    /// Standard errors (m²/s³).
    pub s_v_std: Option<[Option<f64>; 3]>,
    /// What would be written (as `replay` gives it).
    pub recommendation: &'a Option<crate::link::write_guard::Recommendation>,
    /// How the recommendation stood during the run (ticks, since when, withdrawals and why).
    pub recommendation_history: &'a driver::RecommendationHistory,
    /// Ticks (100 ms) on which a write was let through, or would have been but for `--write` or
    /// the vehicle being armed.
    pub write_ready_ticks: u64,
    /// Every write: name, old, new, tries, confirmed or why not.
    pub writes: &'a [crate::link::session::WriteRecord],
    /// Parameters not written again in this run, and why.
    pub refusals: &'a [crate::link::session::Refusal],
    /// Why writing is off, if it is.
    pub writing_disabled: &'a Option<String>,
    /// Parameters the vehicle did not answer for.
    pub missing_params: &'a [String],
    /// Vehicle parameters read.
    pub vehicle_params: &'a std::collections::BTreeMap<String, f64>,
    /// Link losses and reboots.
    pub link_losses: u32,
    /// Reboots seen.
    pub reboots: u32,
    /// Link frame counts (accepted, refused by signing, …).
    pub link: crate::link::connection::LinkCounts,
    /// The pipeline's own summary.
    pub estimate: &'a Option<serde_json::Value>,
    /// `--at-rest`: the at-rest figures (as `replay`'s `at_rest`), or `null` with the reason.
    pub at_rest: &'a Option<crate::at_rest::AtRest>,
    /// `--at-rest`: why there is no `at_rest`.
    pub at_rest_reason: &'a Option<String>,
    /// `--at-rest`: doubts about the run (the vehicle did not look still).
    pub at_rest_warnings: &'a [String],
}

/// Builds the JSON summary of a report.
pub fn summary_of(report: &RunReport) -> RunSummary<'_> {
    let last = report.history.last();
    RunSummary {
        vehicle: report.session.vehicle,
        ended: report.ended,
        elapsed_s: report.elapsed_s,
        rates: &report.session.rates,
        link_capacity: &report.session.link_capacity,
        s_v: report.final_s_v.map(|e| e.map(|a| a.0)),
        s_v_std: report.final_s_v.map(|e| e.map(|a| a.1.is_finite().then_some(a.1))),
        recommendation: &report.recommendation,
        recommendation_history: &report.recommendation_history,
        write_ready_ticks: report.session.write_ready_ticks,
        writes: &report.session.writes,
        refusals: &report.session.refusals,
        writing_disabled: &report.session.writing_disabled,
        missing_params: &report.session.missing_params,
        vehicle_params: &report.session.vehicle_params,
        link_losses: report.session.link_losses,
        reboots: report.session.reboots,
        link: report.link,
        estimate: if last.is_some() { &report.estimate } else { &None },
        at_rest: &report.at_rest,
        at_rest_reason: &report.at_rest_reason,
        at_rest_warnings: &report.at_rest_warnings,
    }
}

fn print_summary(report: &RunReport, json: bool) -> anyhow::Result<()> {
    let s = summary_of(report);
    if json {
        println!("{}", serde_json::to_string_pretty(&s)?);
        return Ok(());
    }
    match &s.vehicle {
        Some(v) => println!(
            "vehicle      system {} component {} ({:?})",
            v.system_id, v.component_id, v.autopilot
        ),
        None => println!("vehicle      none found"),
    }
    println!("ended        {:?} after {:.1} s", s.ended, s.elapsed_s);
    for r in s.rates {
        let measured = r.measured_hz.map_or("-".to_string(), |hz| format!("{hz:.1}"));
        println!(
            "rate         {:<22} requested {:>6.1} Hz  measured {measured} Hz",
            r.measured_message, r.requested_hz
        );
    }
    print!("{}", s.link_capacity);
    match (s.s_v, s.s_v_std) {
        (Some(v), Some(sd)) => {
            for (axis, (value, std)) in ["x", "y", "z"].iter().zip(v.iter().zip(sd.iter())) {
                let std = std.map_or("-".to_string(), |x| format!("{x:.2e}"));
                println!("s_v {axis}        {value:.3e} ± {std} m²/s³");
            }
        }
        _ => println!("s_v          no estimate (no usable IMU + feedback interval yet)"),
    }
    if let Some(a) = s.at_rest {
        print!("{a}");
    } else if let Some(why) = s.at_rest_reason {
        println!("at rest: none ({why})");
    }
    for w in s.at_rest_warnings {
        println!("warning: {w}");
    }
    match s.recommendation {
        None if s.at_rest.is_some() || s.at_rest_reason.is_some() => {
            println!("recommend    nothing: at-rest calibration never writes the EKF parameter")
        }
        Some(r) => println!("recommend    {} = {:.4} (dt {:.4} s)", r.name, r.value, r.dt_s),
        None => println!("recommend    nothing yet (estimate not converged, or the value would need clamping)"),
    }
    let h = s.recommendation_history;
    match (h.recommended_since_s, h.first_s) {
        (Some(since), _) => println!(
            "recommended  since {since:.1} s ({} ticks in all, {} withdrawn; {} ticks ready to write)",
            h.ticks, h.withdrawals, s.write_ready_ticks
        ),
        (None, Some(first)) => println!(
            "recommended  first at {first:.1} s, {} ticks in all, withdrawn {} times; last because: {}",
            h.ticks,
            h.withdrawals,
            h.last_withdrawal_reasons.join("; ")
        ),
        (None, None) => {}
    }
    if let Some(why) = s.writing_disabled {
        println!("writing      off: {why}");
    }
    for m in s.missing_params {
        println!("missing      {m}");
    }
    for w in s.writes {
        let outcome = if w.confirmed {
            "confirmed".to_string()
        } else {
            format!("not confirmed: {:?}", w.why_not)
        };
        println!(
            "write        {} {:.4} → {:.4}, {} tries, {outcome}",
            w.name, w.old, w.new, w.tries
        );
    }
    if s.writes.is_empty() {
        println!("write        none");
    }
    let c = s.link;
    println!(
        "link         {} frames accepted, {} refused by signing, {} sent, {} losses, {} reboots",
        c.frames_accepted,
        c.frames_refused(),
        c.frames_sent,
        s.link_losses,
        s.reboots
    );
    Ok(())
}
