//! What `replay` and `run` report: the summary of one stream of vehicle data, its JSON form, and
//! the table a person reads.
//!
//! The summary is built by [`crate::pipeline::Pipeline::summary`]; the CLI only prints
//! it (`--json`: [`serde_json`]; otherwise [`Summary`]'s `Display`, the table).

use std::collections::BTreeMap;
use std::fmt;

use serde::Serialize;

use crate::diagnostics::effects::Effect;
use crate::diagnostics::verdict::Verdict;
use crate::estimators::Method;
use crate::estimators::mlx::FeedbackModelEstimate;
use crate::ingest::latency_options::LatencyEstimate;
use crate::ingest::reason::{RestartReason, SkipReason};
use crate::ingest::sequence::SequenceReport;
use crate::params::{Autopilot, EkfParam};

/// The IMU and feedback sources used.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Sources {
    /// The IMU message in use.
    pub imu: Option<&'static str>,
    /// The feedback message in use (the last one, after any upgrade).
    pub feedback: Option<&'static str>,
    /// True when (some of) the feedback was the autopilot's own filter output.
    pub feedback_is_autopilot_output: bool,
}

/// The EKF parameter the data support, and what it stands for. Only present when the estimate
/// is usable: see [`crate::pipeline::Pipeline::summary`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Recommendation {
    /// Parameter name (EK3_ACC_P_NSE or EKF2_ACC_NOISE).
    pub name: &'static str,
    /// The value to write (m/s²): √(S_v / dt), inside the autopilot's range without clamping.
    pub value: f64,
    /// The EKF prediction interval the value is for (s).
    pub dt_s: f64,
    /// The S_v it comes from (m²/s³), after the axis rule.
    pub s_v_m2s3: f64,
    /// The parameter's own relative standard error ([`crate::params::uncertainty`]): what the
    /// recommendation and a live write decide on.
    pub rel_std: f64,
    /// The parameter's 68 % interval (m/s²).
    pub interval_68: [f64; 2],
    /// Per body axis, the probability that it is the one that sets the parameter.
    pub p_sets: BTreeMap<String, f64>,
    /// The largest relative standard error of S_v over all axes, for information (an axis that
    /// cannot set the parameter does not block it).
    pub s_v_rel_std_max: f64,
}

#[cfg(test)]
impl Recommendation {
    /// An ArduPilot recommendation of `value` at 400 Hz known to ±2.5 % (unit tests of the
    /// write path).
    pub(crate) fn test_value(value: f64) -> Self {
        Recommendation {
            name: "EK3_ACC_P_NSE",
            value,
            dt_s: 0.0125,
            s_v_m2s3: value * value * 0.0125,
            rel_std: 0.025,
            interval_68: [value * 0.975, value * 1.025],
            p_sets: BTreeMap::new(),
            s_v_rel_std_max: 0.05,
        }
    }
}

/// The summary of one stream (a log file or a live run).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
    /// The input: a file path, or the link address.
    pub file: String,
    /// Which scenario was used: a file path, or `embedded ardupilot` / `embedded px4`.
    pub config: String,
    /// The autopilot the vehicle's HEARTBEAT names, when one was seen.
    pub autopilot: Option<Autopilot>,
    /// Records read (CRC-valid frames).
    pub messages: u64,
    /// Messages by type.
    pub message_counts: BTreeMap<&'static str, u64>,
    /// IMU samples of the chosen source that reached integration.
    pub imu_samples: u64,
    /// Feedback samples of the chosen source that reached the interval logic.
    pub feedback_samples: u64,
    /// Their mean rate over their own time span (Hz): the rate the log or link carried the
    /// feedback at, gaps included; `None` below two samples.
    pub feedback_rate_hz: Option<f64>,
    /// Attitude samples stored.
    pub attitude_samples: u64,
    /// Epochs the estimator received.
    pub epochs: u64,
    /// Span of the epochs used (s).
    pub duration_s: f64,
    /// Messages not used, by reason.
    pub skipped: BTreeMap<SkipReason, u64>,
    /// The estimation method.
    pub method: Method,
    /// The sources used.
    pub sources: Sources,
    /// Breaks of the chain of epochs, by reason.
    pub restarts: BTreeMap<RestartReason, u64>,
    /// Frames lost on the link (MAVLink sequence gaps) per sender and stream, and the IMU samples
    /// bridged.
    pub sequence_gaps: SequenceReport,
    /// The feedback latency: estimated with its profile, or the fixed value (σ 0).
    pub latency: LatencyEstimate,
    /// The latency beside the GPS delay the vehicle's EKF is configured with, when both are known.
    pub gps_delay: Option<crate::diagnostics::gps_delay::GpsDelayComparison>,
    /// Why the latency was not compared with the vehicle's GPS delay, when it was not.
    pub gps_delay_not_compared: Option<String>,
    /// What `mlx` estimated of the feedback besides S_v (noise factors, Gauss–Markov errors,
    /// attitude-error leak); null for other methods.
    pub feedback_model: Option<FeedbackModelEstimate>,
    /// Which real-feedback effects the data show, with their evidence.
    pub effects: Vec<Effect>,
    /// S_v per body axis (m²/s³); empty before the first epoch.
    pub s_v: BTreeMap<String, f64>,
    /// Standard error of S_v per body axis (m²/s³); infinite (null in JSON) while unknown.
    pub s_v_std: BTreeMap<String, f64>,
    /// Velocity random walk per body axis (m/s/√h): 60·√S_v.
    pub vrw: BTreeMap<String, f64>,
    /// The EKF parameter this estimate implies, clamped or not; null without an `[ekf]` section.
    pub params: Option<EkfParam>,
    /// Where the EKF prediction interval came from (the vehicle's parameter, or the config).
    pub dt_source: Option<String>,
    /// The parameter to write, or null when the data do not support one (`warnings` say why).
    pub recommendation: Option<Recommendation>,
    /// Vehicle parameters seen in the stream (PARAM_VALUE), by name.
    pub vehicle_params: BTreeMap<String, f64>,
    /// Everything a reader should know about the result, each said once.
    pub warnings: Vec<String>,
    /// The multiplicative 68 % interval of S_v (m²/s³) per body axis whose relative standard
    /// error is above 30 %: [Ŝ e^(−σ/Ŝ), Ŝ e^(σ/Ŝ)], read it instead of ± std.
    pub s_v_interval: BTreeMap<String, [f64; 2]>,
    /// Every diagnostic of the fit and the verdict on it: `recommendation` is null unless `ok`.
    pub verdict: Verdict,
}

/// "k1 v1, k2 v2" or "none".
pub fn join_counts<K: fmt::Display>(m: &BTreeMap<K, u64>) -> String {
    if m.is_empty() {
        return "none".into();
    }
    m.iter().map(|(k, v)| format!("{k} {v}")).collect::<Vec<_>>().join(", ")
}

/// The table a person reads.
impl fmt::Display for Summary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "{}: {} messages, {} IMU samples ({}), {} feedback samples ({}), {} epochs over {:.0} s, method {}",
            self.file,
            self.messages,
            self.imu_samples,
            self.sources.imu.unwrap_or("-"),
            self.feedback_samples,
            self.sources.feedback.unwrap_or("-"),
            self.epochs,
            self.duration_s,
            self.method
        )?;
        writeln!(f, "config: {}", self.config)?;
        writeln!(f, "skipped: {}", join_counts(&self.skipped))?;
        writeln!(f, "restarts: {}", join_counts(&self.restarts))?;
        if self.sequence_gaps.any_loss() {
            writeln!(f, "{}", self.sequence_gaps)?;
        }
        writeln!(f, "{}", self.latency)?;
        match (&self.gps_delay, &self.gps_delay_not_compared) {
            (Some(d), _) => writeln!(f, "{d}")?,
            (None, Some(why)) => writeln!(f, "GPS delay: not compared: {why}")?,
            (None, None) => {}
        }
        for e in self.effects.iter().filter(|e| e.significant) {
            match (e.statistic, e.p_value) {
                (Some(statistic), Some(p)) => writeln!(
                    f,
                    "effect: {} = {:.3} ± {:.3} ({} {statistic:.1}, p = {p:.1e})",
                    e.effect, e.value, e.std, e.test
                )?,
                _ => writeln!(
                    f,
                    "effect: {} = {:.3} (at the limit of its range: no test)",
                    e.effect, e.value
                )?,
            }
        }
        writeln!(
            f,
            "{:<6} {:>14} {:>14} {:>16}",
            "axis", "S_v (m²/s³)", "std (m²/s³)", "VRW (m/s/√h)"
        )?;
        for (axis, v) in &self.s_v {
            writeln!(
                f,
                "{:<6} {:>14.4e} {:>14.4e} {:>16.4}",
                axis, v, self.s_v_std[axis], self.vrw[axis]
            )?;
        }
        if let Some(p) = &self.params {
            let note = if p.clamped {
                format!(" (clamped from {:.4})", p.unclamped)
            } else {
                String::new()
            };
            // Without a recommendation this is only what the estimate converts to: say so, so
            // nobody reads it as a value to write.
            let implied = if self.recommendation.is_none() {
                "implied (not recommended): "
            } else {
                ""
            };
            writeln!(
                f,
                "{implied}{} = {:.4}{note}  (S_v {:.4e} m²/s³, dt {} s)",
                p.name, p.value, p.s_v_m2s3, p.dt_s
            )?;
        }
        for (axis, [lo, hi]) in &self.s_v_interval {
            writeln!(
                f,
                "S_v,{axis}: too uncertain for ± std; 68 % interval {lo:.2e} … {hi:.2e} m²/s³"
            )?;
        }
        for a in self.verdict.axes.iter().filter(|a| !a.estimated) {
            writeln!(f, "S_v,{}: no estimate ({})", a.axis, a.note.as_deref().unwrap_or("-"))?;
        }
        write!(f, "{}", self.verdict)?;
        match &self.recommendation {
            Some(r) => writeln!(
                f,
                "recommendation: {} = {:.4} ± {:.1} % (68 % interval {:.4}–{:.4})",
                r.name,
                r.value,
                100.0 * r.rel_std,
                r.interval_68[0],
                r.interval_68[1]
            )?,
            None => writeln!(f, "recommendation: none (see the verdict and the warnings)")?,
        }
        for w in &self.warnings {
            writeln!(f, "warning: {w}")?;
        }
        Ok(())
    }
}
