//! `vrwcal replay`: S_v per body axis from a recorded telemetry log (.tlog), and the EKF
//! parameter it implies.
//!
//! The file streams through the whole ingestion path in bounded memory:
//!
//! ```text
//! TlogReader ─▶ decode ─▶ Assembler ─▶ VrwEstimator (3 body axes) ─▶ summary (+ EKF parameter)
//!  (frames)    (events)    (epochs, restarts)
//! ```
//!
//! Messages are taken from one vehicle: the system id of the first IMU or attitude message.
//! IMU, attitude and the autopilot's own position messages from other system ids are skipped
//! (`other_system`); external-pose feedback (ATT_POS_MOCAP, VISION_POSITION_ESTIMATE, ODOMETRY)
//! is accepted from any system id, since a ground station or companion computer sends it.
//! RAW_IMU is taken as milli-g (ArduPilot) unless `[ekf] autopilot = "px4"`, whose RAW_IMU holds
//! raw sensor counts and is refused.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};

use anyhow::Context;
use mavlink::Message;
use serde::Serialize;
use tracing::debug;

use crate::config::{Checked, Scenario};
use crate::estimators::{Method, VrwEstimator, build};
use crate::ingest::assemble::{Action, Assembler, IngestStats, NoiseOverride, feedback_source_name, imu_source_name};
use crate::ingest::decode::{DecodeOptions, Decoded, decode};
use crate::ingest::event::{Event, FeedbackSource};
use crate::ingest::strapdown::{AXES, STATES};
use crate::params::{Autopilot, EkfParam, ekf_param};
use crate::tlog::{TlogItem, TlogReader, TlogSkip};

/// Arguments of `vrwcal replay`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Telemetry log (.tlog) to replay.
    pub file: PathBuf,
    /// Scenario file (TOML) with three body axes, `[ingest]` and `[ekf]` (see config/ardupilot.toml).
    #[arg(long)]
    pub config: PathBuf,
    /// Estimation method; ml is near the Cramér–Rao bound, cm is the published covariance matching.
    #[arg(long, value_enum, default_value_t = Method::Ml)]
    pub method: Method,
    /// Position noise standard deviation (m) for every axis, overriding the source's own accuracy
    /// and the config.
    #[arg(long, value_name = "M")]
    pub pos_std: Option<f64>,
    /// Velocity noise standard deviation (m/s) for every axis, overriding the source's own
    /// accuracy and the config.
    #[arg(long, value_name = "M/S")]
    pub vel_std: Option<f64>,
    /// Print one JSON object on stdout instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// Why a replay could not produce an estimate.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// A command-line value is out of range.
    #[error("--{flag} is {value}; {problem}")]
    BadArgument {
        /// The flag, without dashes.
        flag: &'static str,
        /// The value given.
        value: f64,
        /// What is wrong.
        problem: &'static str,
    },
    /// The log holds no IMU message that decoded.
    #[error(
        "{file}: no usable IMU data (HIGHRES_IMU, RAW_IMU with known scale, SCALED_IMU/2/3); \
         messages seen: {seen}; skipped: {skipped}"
    )]
    NoImu {
        /// The log.
        file: PathBuf,
        /// Message counts by type.
        seen: String,
        /// Skips by reason.
        skipped: String,
    },
    /// The log holds no feedback message that decoded.
    #[error(
        "{file}: no usable feedback (GPS_RAW_INT with 3-D fix, ATT_POS_MOCAP, ODOMETRY, \
         VISION_POSITION_ESTIMATE, LOCAL_POSITION_NED, GLOBAL_POSITION_INT); messages seen: {seen}; \
         skipped: {skipped}"
    )]
    NoFeedback {
        /// The log.
        file: PathBuf,
        /// Message counts by type.
        seen: String,
        /// Skips by reason.
        skipped: String,
    },
    /// IMU and feedback were present but no interval was usable.
    #[error(
        "{file}: IMU ({imu}) and feedback ({feedback}) found, but no feedback interval was usable \
         ({attitude} attitude samples); skipped: {skipped}; messages seen: {seen}"
    )]
    NoEpochs {
        /// The log.
        file: PathBuf,
        /// IMU source.
        imu: &'static str,
        /// Feedback source.
        feedback: &'static str,
        /// Attitude samples stored.
        attitude: u64,
        /// Skips by reason.
        skipped: String,
        /// Message counts by type.
        seen: String,
    },
}

/// The IMU and feedback sources used.
#[derive(Debug, Serialize)]
struct Sources {
    imu: Option<&'static str>,
    feedback: Option<&'static str>,
    /// True when (some of) the feedback was the autopilot's own filter output.
    feedback_is_autopilot_output: bool,
}

/// The summary `replay` prints (as JSON with `--json`).
#[derive(Debug, Serialize)]
struct Summary {
    file: String,
    /// Records read from the log (CRC-valid frames).
    messages: u64,
    /// Messages by type.
    message_counts: BTreeMap<&'static str, u64>,
    imu_samples: u64,
    feedback_samples: u64,
    attitude_samples: u64,
    epochs: u64,
    /// Span of the epochs used (s).
    duration_s: f64,
    skipped: BTreeMap<String, u64>,
    method: Method,
    sources: Sources,
    restarts: BTreeMap<String, u64>,
    /// S_v per body axis (m²/s³).
    s_v: BTreeMap<String, f64>,
    /// Standard error of S_v per body axis (m²/s³); null while unknown.
    s_v_std: BTreeMap<String, f64>,
    /// Velocity random walk per body axis (m/s/√h): √S_v · 60.
    vrw: BTreeMap<String, f64>,
    /// The EKF parameter this estimate implies; null without an `[ekf]` section.
    params: Option<EkfParam>,
    warnings: Vec<String>,
}

fn check_std(flag: &'static str, v: Option<f64>) -> Result<(), ReplayError> {
    match v {
        Some(x) if !(x.is_finite() && x > 0.0) => Err(ReplayError::BadArgument {
            flag,
            value: x,
            problem: "a standard deviation must be positive",
        }),
        _ => Ok(()),
    }
}

fn join_counts<K: std::fmt::Display>(m: &BTreeMap<K, u64>) -> String {
    if m.is_empty() {
        return "none".into();
    }
    m.iter().map(|(k, v)| format!("{k} {v}")).collect::<Vec<_>>().join(", ")
}

/// Name under which a tlog skip is counted.
fn tlog_skip_name(k: TlogSkip) -> String {
    let name = serde_json::to_value(k).ok().and_then(|v| v.as_str().map(str::to_owned));
    format!("corrupt_{}", name.unwrap_or_else(|| format!("{k:?}")))
}

/// Name under which a decoder rejection is counted.
fn reject_name(r: crate::ingest::decode::Reject) -> String {
    let name = serde_json::to_value(r).ok().and_then(|v| v.as_str().map(str::to_owned));
    format!("rejected_{}", name.unwrap_or_else(|| format!("{r:?}")))
}

/// Runs `vrwcal replay`.
pub fn run(args: Args) -> anyhow::Result<()> {
    // Stage 1: arguments and config, no other I/O.
    check_std("pos-std", args.pos_std)?;
    check_std("vel-std", args.vel_std)?;
    let scenario = Scenario::load(&args.config)?;
    let cfg: Checked<AXES> = scenario.check(&args.config)?;
    scenario.ingest.check(&args.config)?;
    if let Some(ekf) = &scenario.ekf {
        ekf.check()
            .with_context(|| format!("config {}", args.config.display()))?;
    }
    let method = args.method;
    // Stage 2: the log.
    let summary = replay(&args, &scenario, &cfg, method)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        print_table(&summary);
    }
    Ok(())
}

/// Updates the estimate of the Unix time (µs) at which the vehicle's boot clock read zero, from a
/// boot-stamped message logged at `logged_unix_us`: the smallest difference is the least delayed
/// one, and a difference more than 5 s above the estimate means the vehicle rebooted. Messages
/// whose `time_usec` is Unix time (MAVLink allows it, e.g. GPS_RAW_INT) are put on boot time
/// with it.
fn unix_time_at_boot(estimate: Option<u64>, logged_unix_us: u64, boot_us: u64) -> Option<u64> {
    const REBOOT_JUMP_US: u64 = 5_000_000;
    let Some(candidate) = logged_unix_us.checked_sub(boot_us) else {
        return estimate;
    };
    match estimate {
        Some(e) if candidate >= e && candidate - e < REBOOT_JUMP_US => Some(e),
        _ => Some(candidate),
    }
}

/// Who sent a message, for the one-vehicle filter.
fn is_vehicle_only(event: &Event) -> bool {
    match event {
        Event::Imu(_) | Event::Attitude(_) => true,
        Event::Feedback(f) => !matches!(
            f.source,
            FeedbackSource::AttPosMocap | FeedbackSource::VisionPositionEstimate | FeedbackSource::Odometry
        ),
    }
}

fn replay(args: &Args, scenario: &Scenario, cfg: &Checked<AXES>, method: Method) -> anyhow::Result<Summary> {
    let path = &args.file;
    let file = File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let len = file.metadata().map(|m| m.len()).unwrap_or(0);
    let mut reader = TlogReader::new(file);

    let noise = NoiseOverride {
        pos_std_m: args.pos_std,
        vel_std_mps: args.vel_std,
    };
    let mut asm = Assembler::new(&scenario.ingest, cfg.bias, noise);
    let mut est = build::<STATES, AXES>(method, &cfg.setup());
    let mut opts = DecodeOptions {
        raw_imu_is_milli_g: scenario
            .ekf
            .as_ref()
            .is_none_or(|e| e.autopilot == Autopilot::Ardupilot),
        ..DecodeOptions::default()
    };

    let bar = super::progress_bar(len, "bytes");
    let mut messages = 0u64;
    let mut counts: BTreeMap<&'static str, u64> = BTreeMap::new();
    let mut vehicle: Option<u32> = None;
    let mut actions = Vec::new();
    let mut other_system = 0u64;
    while let Some(item) = reader.next() {
        let item = item.with_context(|| format!("reading {} failed", path.display()))?;
        let rec = match item {
            TlogItem::Record(r) => r,
            TlogItem::Skipped(k) => {
                asm.count_skipped(&tlog_skip_name(k), 1);
                continue;
            }
        };
        messages += 1;
        *counts.entry(rec.message.message_name()).or_default() += 1;
        if messages.is_multiple_of(16_384) {
            bar.set_position(reader.bytes_read());
        }
        let event = match decode(&rec.message, &opts) {
            Decoded::Event(e) => e,
            Decoded::Ignored => continue,
            Decoded::Rejected(r) => {
                asm.count_skipped(&reject_name(r), 1);
                continue;
            }
        };
        if matches!(event, Event::Imu(_) | Event::Attitude(_)) {
            opts.unix_time_at_boot_us = unix_time_at_boot(opts.unix_time_at_boot_us, rec.unix_us, event.time_us());
        }
        if is_vehicle_only(&event) {
            let sysid = rec.header.system_id;
            if matches!(event, Event::Imu(_) | Event::Attitude(_)) && vehicle.is_none() {
                vehicle = Some(sysid);
            }
            if vehicle.is_some_and(|v| v != sysid) {
                other_system += 1;
                continue;
            }
        }
        asm.push(event, &mut actions);
        apply(&mut actions, est.as_mut(), &mut asm);
    }
    asm.finish(&mut actions);
    apply(&mut actions, est.as_mut(), &mut asm);
    asm.count_skipped("other_system", other_system);
    bar.finish_and_clear();

    let stats = asm.stats();
    let seen = join_counts(&counts);
    let skipped = join_counts(&stats.skipped);
    let (Some(imu), Some(feedback)) = (stats.imu_source, stats.feedback_source) else {
        return Err(if stats.imu_source.is_none() {
            ReplayError::NoImu {
                file: path.clone(),
                seen,
                skipped,
            }
        } else {
            ReplayError::NoFeedback {
                file: path.clone(),
                seen,
                skipped,
            }
        }
        .into());
    };
    if stats.epochs < 2 {
        return Err(ReplayError::NoEpochs {
            file: path.clone(),
            imu: imu_source_name(imu),
            feedback: feedback_source_name(feedback),
            attitude: stats.attitude_samples,
            skipped,
            seen,
        }
        .into());
    }
    Ok(summarize(path, messages, counts, &stats, est.as_ref(), cfg, scenario))
}

/// Relative standard error of S_v above which the summary warns that the estimate is not yet
/// fit to tune an EKF with (a factor of ±1.5 in S_v at 2σ, ±25 % in the parameter √(S_v/dt)).
const MAX_TRUSTED_REL_STD: f64 = 0.25;

/// Feeds the actions to the estimator; an epoch the estimator refuses restarts it.
fn apply(actions: &mut Vec<Action>, est: &mut (dyn VrwEstimator<STATES, AXES> + Send), asm: &mut Assembler) {
    for action in actions.drain(..) {
        match action {
            Action::Epoch(ep) => {
                if let Err(e) = est.step(ep.interval.as_ref(), &ep.obs) {
                    debug!(error = %e, time_us = ep.time_us, "estimator refused an epoch; restarting it");
                    est.restart();
                    asm.estimator_failed();
                }
            }
            Action::Restart { .. } => est.restart(),
        }
    }
}

fn summarize(
    path: &Path,
    messages: u64,
    counts: BTreeMap<&'static str, u64>,
    stats: &IngestStats,
    est: &(dyn VrwEstimator<STATES, AXES> + Send),
    cfg: &Checked<AXES>,
    scenario: &Scenario,
) -> Summary {
    let s = est.s_v();
    let per_axis = |f: &dyn Fn(usize) -> f64| -> BTreeMap<String, f64> {
        cfg.axes.iter().enumerate().map(|(i, a)| (a.clone(), f(i))).collect()
    };
    let mut warnings = Vec::new();
    if stats.used_autopilot_output {
        warnings.push(
            "feedback includes the autopilot's own filter output, already fused with this IMU: S_v is biased low"
                .to_string(),
        );
    }
    for (axis, e) in cfg.axes.iter().zip(&s) {
        let rel = e.std_m2s3 / e.s_v_m2s3;
        // A NaN or infinite σ (no information yet) counts as uncertain too.
        if rel.is_nan() || rel > MAX_TRUSTED_REL_STD {
            warnings.push(format!(
                "S_v,{axis} is uncertain (±{:.0} % at 1σ): record longer, or with more feedback, before tuning the EKF",
                rel * 100.0
            ));
        }
    }
    let s_v: Vec<f64> = s.iter().map(|e| e.s_v_m2s3).collect();
    let params = scenario.ekf.as_ref().and_then(|ekf| match ekf_param(ekf, &s_v) {
        Ok(p) => {
            if p.clamped {
                warnings.push(format!(
                    "{} = {:.4} is outside the autopilot's range and was clamped to {}",
                    p.name, p.unclamped, p.value
                ));
            }
            Some(p)
        }
        Err(e) => {
            warnings.push(format!("no EKF parameter: {e}"));
            None
        }
    });
    Summary {
        file: path.display().to_string(),
        messages,
        message_counts: counts,
        imu_samples: stats.imu_samples,
        feedback_samples: stats.feedback_samples,
        attitude_samples: stats.attitude_samples,
        epochs: stats.epochs,
        duration_s: stats.epoch_time_range_us.map_or(0.0, |(a, b)| (b - a) as f64 * 1e-6),
        skipped: stats.skipped.clone(),
        method: est.method(),
        sources: Sources {
            imu: stats.imu_source.map(imu_source_name),
            feedback: stats.feedback_source.map(feedback_source_name),
            feedback_is_autopilot_output: stats.used_autopilot_output,
        },
        restarts: stats.restarts.clone(),
        s_v: per_axis(&|i| s[i].s_v_m2s3),
        s_v_std: per_axis(&|i| s[i].std_m2s3),
        vrw: per_axis(&|i| s[i].s_v_m2s3.max(0.0).sqrt() * 60.0),
        params,
        warnings,
    }
}

fn print_table(s: &Summary) {
    println!(
        "{}: {} messages, {} IMU samples ({}), {} feedback samples ({}), {} epochs over {:.0} s, method {}",
        s.file,
        s.messages,
        s.imu_samples,
        s.sources.imu.unwrap_or("-"),
        s.feedback_samples,
        s.sources.feedback.unwrap_or("-"),
        s.epochs,
        s.duration_s,
        s.method
    );
    println!("skipped: {}", join_counts(&s.skipped));
    println!("restarts: {}", join_counts(&s.restarts));
    println!(
        "{:<6} {:>14} {:>14} {:>16}",
        "axis", "S_v (m²/s³)", "std (m²/s³)", "VRW (m/s/√h)"
    );
    for (axis, v) in &s.s_v {
        println!(
            "{:<6} {:>14.4e} {:>14.4e} {:>16.4}",
            axis, v, s.s_v_std[axis], s.vrw[axis]
        );
    }
    if let Some(p) = &s.params {
        let note = if p.clamped {
            format!(" (clamped from {:.4})", p.unclamped)
        } else {
            String::new()
        };
        println!(
            "{} = {:.4}{note}  (S_v {:.4e} m²/s³, dt {} s)",
            p.name, p.value, p.s_v_m2s3, p.dt_s
        );
    }
    for w in &s.warnings {
        println!("warning: {w}");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unix_time_at_boot_keeps_the_least_delayed_and_follows_a_reboot() {
        let boot0 = 1_700_000_000_000_000;
        let e = unix_time_at_boot(None, boot0 + 5_000, 1_000).unwrap();
        assert_eq!(e, boot0 + 4_000);
        // A message that waited longer in the link does not move the estimate.
        assert_eq!(unix_time_at_boot(Some(e), boot0 + 12_000, 2_000), Some(e));
        // A less delayed one does.
        assert_eq!(unix_time_at_boot(Some(e), boot0 + 3_500, 1_000), Some(boot0 + 2_500));
        // After a reboot the boot clock starts again from zero: the Unix time at boot jumps.
        let later = boot0 + 600_000_000;
        assert_eq!(unix_time_at_boot(Some(e), later + 100, 100), Some(later));
    }
}
