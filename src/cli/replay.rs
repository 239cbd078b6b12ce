//! `vrwcal replay`: S_v per body axis from recorded logs (.tlog, .bin, .ulg), the EKF parameter
//! it implies and the at-rest figure. Parses and prints only: the path from a log to the summary
//! is [`crate::logs::replay`].

use std::path::PathBuf;

use crate::diagnostics::selection::SelectionConfig;
use crate::estimators::Method;
use crate::pipeline::PipelineConfig;

/// Arguments of `vrwcal replay`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Logs to replay: .tlog, ArduPilot DataFlash .bin or PX4 ULog .ulg (told apart by content),
    /// or folders searched recursively. Several are replayed in parallel, one per core, into one
    /// table.
    #[arg(required = true, value_name = "FILE_OR_FOLDER")]
    pub files: Vec<PathBuf>,
    /// Which IMU instance of an onboard log to use (0, 1, 2); every instance is reported.
    #[arg(long, value_name = "N", default_value_t = 0)]
    pub imu: u8,
    /// Take the whole recording as at rest (a bench recording): calibrate with zero-velocity
    /// feedback.
    #[arg(long)]
    pub at_rest: bool,
    /// Print CSV on stdout instead of a table (several files).
    #[arg(long, conflicts_with = "json")]
    pub csv: bool,
    /// Scenario file (TOML) with three body axes, `[ingest]` and `[ekf]` (see config/ardupilot.toml).
    /// Default: the configuration compiled in for the autopilot the log's HEARTBEAT names.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Estimation method: mlx models real feedback (estimated GPS noise, Gauss–Markov GPS
    /// errors, attitude-error leak); ml is the white model on the Cramér–Rao bound (4× faster);
    /// cm is the published covariance matching.
    #[arg(long, value_enum, default_value_t = super::MethodArg::Mlx)]
    pub method: super::MethodArg,
    /// Noise and latency.
    #[command(flatten)]
    pub ingest: super::ingest_args::IngestArgs,
    /// Print JSON on stdout instead of a table: one object, or an array for several files.
    #[arg(long)]
    pub json: bool,
    /// Use data from this many seconds after the log's first message (vehicle time).
    #[arg(long, value_name = "S")]
    pub from: Option<f64>,
    /// Use data up to this many seconds after the log's first message (vehicle time).
    #[arg(long, value_name = "S")]
    pub to: Option<f64>,
    /// Exclude data while the vehicle is tilted beyond this (deg): a crash.
    #[arg(long, value_name = "DEG", default_value_t = 60.0)]
    pub max_tilt_deg: f64,
    /// Write figures into this folder (created if missing): `allan.png` for a log with an at-rest
    /// segment (or --at-rest); with several files `<file name>.allan.png` each.
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// The files are flights of one vehicle: one estimate from all of them (each flight with its
    /// own latency and feedback noise), unless they disagree beyond their errors; the table
    /// lists every flight and the pooled result.
    #[arg(long, conflicts_with_all = ["csv", "at_rest"])]
    pub pool: bool,
    /// Use every sample, on the ground, disarmed and at any tilt too (a bench log); by default
    /// only in-air data within --max-tilt-deg count. --from/--to still apply.
    #[arg(long)]
    pub all_data: bool,
    /// Write Kalibr's imu.yaml of the at-rest figures (one file; with --at-rest or an at-rest
    /// segment found): noise densities, random walks, update rate, and a comment block saying
    /// how each was measured.
    #[arg(long, value_name = "FILE", conflicts_with_all = ["pool", "csv"])]
    pub imu_yaml: Option<PathBuf>,
}

/// Runs `vrwcal replay`.
pub fn run(args: Args) -> anyhow::Result<()> {
    // Stage 1: arguments and config, no other I/O.
    let method = Method::from(args.method);
    let noise = args.ingest.noise()?;
    let latency = args.ingest.latency_mode();
    if let (Some(from), Some(to)) = (args.from, args.to)
        && from.partial_cmp(&to) != Some(std::cmp::Ordering::Less)
    {
        anyhow::bail!("--from {from} must be before --to {to}");
    }
    if !(args.max_tilt_deg > 0.0 && args.max_tilt_deg <= 180.0) {
        anyhow::bail!("--max-tilt-deg is {}; it must be in (0, 180]", args.max_tilt_deg);
    }
    let selection = SelectionConfig {
        from_s: args.from,
        to_s: args.to,
        max_tilt_deg: if args.all_data { 180.0 } else { args.max_tilt_deg },
        in_air_only: !args.all_data,
        ..SelectionConfig::default()
    };
    let config = args
        .config
        .as_deref()
        .map(|p| PipelineConfig::from_file(p, method).map(|c| c.with_noise(noise).with_latency_mode(latency)))
        .transpose()?;
    let options = crate::logs::replay::FileOptions {
        config,
        method,
        noise,
        latency,
        imu_instance: args.imu,
        force_at_rest: args.at_rest,
        selection,
    };
    if args.pool {
        return super::logs::run_pooled(&args.files, &options, args.json);
    }
    super::logs::run(
        &args.files,
        &options,
        &super::logs::Outputs {
            json: args.json,
            csv: args.csv,
            out: args.out.as_deref(),
            imu_yaml: args.imu_yaml.as_deref(),
        },
    )
}
