//! The `[ingest]` section of a scenario file: how recorded or live MAVLink data become epochs.
//!
//! Every key has a default, so the section may be left out. Unknown keys are refused.
//!
//! ```toml
//! [ingest]
//! imu_source = "HIGHRES_IMU"        # optional; otherwise chosen from the stream
//! feedback_source = "GPS_RAW_INT"   # optional; otherwise chosen from the stream
//! selection_window_s = 2.0          # look-ahead before choosing sources
//! reorder_window_s = 0.5            # events are put in time order within this window
//! feedback_gap_intervals = 3.0      # a feedback interval over this many of the stream's spacings (and 1 s) is a gap
//! max_gap_s = 3.0                   # and any longer than this (s), whatever the stream's rate
//! imu_gap_periods = 3.0             # an IMU gap longer than this many periods breaks an interval
//! attitude_max_age_s = 0.2          # attitude further away than this is stale
//! reboot_max_boot_time_s = 60.0     # a clock jumping back to below this is a reboot
//! latency = "estimate"              # feedback latency: "estimate" (default) or "fixed"
//! feedback_delay_s = 0.0            # the fixed latency: feedback at message time t describes the state at t − delay
//! latency_range_s = [0.0, 0.3]      # where an estimated latency is searched
//! latency_chains = 5                # coarse grid of the search (each an estimator)
//! gravity_mps2 = 9.80665
//! default_pos_std_m = [2.0, 2.0, 4.0]   # N, E, D; when the source reports no accuracy
//! default_vel_std_mps = [0.3, 0.3, 0.5] # N, E, D; when the source reports no accuracy
//! ```

use serde::Deserialize;

use crate::ingest::event::{FeedbackSource, ImuSource};

/// The largest `max_gap_s` accepted (s).
pub const MAX_GAP_CEILING_S: f64 = 10.0;

/// Whether the feedback latency is estimated or taken as `feedback_delay_s`.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum LatencySetting {
    /// Estimated from the likelihood profile ([`crate::pipeline::latency`]).
    Estimate,
    /// Fixed at `feedback_delay_s`.
    Fixed,
}

/// How events are turned into epochs: source choice, timing limits, latency, fallback noise.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct IngestConfig {
    /// The IMU message to use; `None` chooses the best one present (HIGHRES_IMU, RAW_IMU,
    /// SCALED_IMU, SCALED_IMU2, SCALED_IMU3).
    pub imu_source: Option<ImuSource>,
    /// The feedback message to use; `None` chooses the best one present (raw sensors before the
    /// autopilot's own filter output).
    pub feedback_source: Option<FeedbackSource>,
    /// Stream time (s) of events buffered before the sources are chosen.
    pub selection_window_s: f64,
    /// Events are put back in time order within this window (s); an event older than that when it
    /// arrives is dropped as late.
    pub reorder_window_s: f64,
    /// A feedback interval longer than this many nominal spacings of its stream (the upper
    /// quartile of the last 16), and than 1 s, is a gap and restarts the measurement stack
    /// ([`crate::ingest::assemble::gap`]).
    pub feedback_gap_intervals: f64,
    /// The ceiling on a usable feedback interval (s), whatever the stream's rate.
    ///
    /// 3 s by default: PX4 logs the GPS at 0.5–2 Hz, so 2 s intervals (with their jitter) must
    /// pass, and an interval of 3 s is still one the model describes: every IMU sample is rotated
    /// with the logged attitude of its own time (20–250 Hz throughout), the bias (τ = 1 h) is
    /// constant over it, the white-noise covariance (S_v·T on velocity, S_v·T³/3 on position) is
    /// exact for any T, and the attitude error's effect (g·δθ·T) is the extended model's tilt
    /// state; what grows with T is only the span a single bad sample can spoil. Beyond
    /// [`MAX_GAP_CEILING_S`] it is refused.
    pub max_gap_s: f64,
    /// An IMU gap longer than this many nominal sample periods makes the interval unusable.
    pub imu_gap_periods: f64,
    /// Attitude further than this (s) from the time it is needed at is stale.
    pub attitude_max_age_s: f64,
    /// A clock that jumps back to below this boot time (s) means the vehicle rebooted; a jump back
    /// to a later time is "time going backwards".
    pub reboot_max_boot_time_s: f64,
    /// Whether the latency is estimated (default) or fixed at `feedback_delay_s`.
    pub latency: LatencySetting,
    /// Feedback latency (s) when fixed: a measurement stamped t describes the vehicle at t − delay.
    pub feedback_delay_s: f64,
    /// Range (s) an estimated latency is searched in.
    pub latency_range_s: [f64; 2],
    /// Coarse chains spread over that range (at least 3; each runs its own estimator).
    pub latency_chains: usize,
    /// Magnitude of gravity (m/s²), down in NED.
    pub gravity_mps2: f64,
    /// Position noise standard deviation north, east, down (m) for sources that report none.
    pub default_pos_std_m: [f64; 3],
    /// Velocity noise standard deviation north, east, down (m/s) for sources that report none.
    pub default_vel_std_mps: [f64; 3],
}

impl Default for IngestConfig {
    fn default() -> Self {
        Self {
            imu_source: None,
            feedback_source: None,
            selection_window_s: 2.0,
            reorder_window_s: 0.5,
            feedback_gap_intervals: 3.0,
            max_gap_s: 3.0,
            imu_gap_periods: 3.0,
            attitude_max_age_s: 0.2,
            reboot_max_boot_time_s: 60.0,
            latency: LatencySetting::Estimate,
            feedback_delay_s: 0.0,
            latency_range_s: [0.0, 0.3],
            latency_chains: 5,
            gravity_mps2: crate::units::STANDARD_GRAVITY_MPS2,
            default_pos_std_m: [2.0, 2.0, 4.0],
            default_vel_std_mps: [0.3, 0.3, 0.5],
        }
    }
}

/// A key of `[ingest]` holding a value it cannot take (the configuration adds the file).
#[derive(Debug, Clone, PartialEq)]
pub struct InvalidKey {
    /// The key, prefixed `ingest.`.
    pub key: String,
    /// What is wrong with it and what to do.
    pub problem: String,
}

impl IngestConfig {
    /// Checks every value; the error names the key (prefixed `ingest.`) and what to do.
    pub fn check(&self) -> Result<(), InvalidKey> {
        let invalid = |key: &str, problem: String| InvalidKey {
            key: format!("ingest.{key}"),
            problem,
        };
        let positive = [
            ("selection_window_s", self.selection_window_s),
            ("reorder_window_s", self.reorder_window_s),
            ("feedback_gap_intervals", self.feedback_gap_intervals),
            ("max_gap_s", self.max_gap_s),
            ("imu_gap_periods", self.imu_gap_periods),
            ("attitude_max_age_s", self.attitude_max_age_s),
            ("reboot_max_boot_time_s", self.reboot_max_boot_time_s),
            ("gravity_mps2", self.gravity_mps2),
        ];
        for (key, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(invalid(key, format!("is {v}; it must be positive and finite")));
            }
        }
        if !(self.feedback_delay_s.is_finite() && (0.0..=5.0).contains(&self.feedback_delay_s)) {
            return Err(invalid(
                "feedback_delay_s",
                format!("is {}; give a latency between 0 and 5 s", self.feedback_delay_s),
            ));
        }
        let [lo, hi] = self.latency_range_s;
        if !(lo.is_finite() && hi.is_finite() && 0.0 <= lo && lo + 0.03 <= hi && hi <= 5.0) {
            return Err(invalid(
                "latency_range_s",
                format!("is [{lo}, {hi}]; give [low, high] within 0–5 s, at least 0.03 s wide"),
            ));
        }
        if !(3..=16).contains(&self.latency_chains) {
            return Err(invalid(
                "latency_chains",
                format!(
                    "is {}; give 3 to 16 (each chain is an estimator run on every epoch)",
                    self.latency_chains
                ),
            ));
        }
        if self.max_gap_s > MAX_GAP_CEILING_S {
            return Err(invalid(
                "max_gap_s",
                format!(
                    "is {} s; give at most {MAX_GAP_CEILING_S} s: over longer intervals the attitude and bias \
                     errors of the pre-integrated IMU are no longer small next to its noise",
                    self.max_gap_s
                ),
            ));
        }
        if self.feedback_gap_intervals < 1.5 {
            return Err(invalid(
                "feedback_gap_intervals",
                format!(
                    "is {}; below 1.5 spacings ordinary timing jitter counts as a gap",
                    self.feedback_gap_intervals
                ),
            ));
        }
        if self.imu_gap_periods < 1.5 {
            return Err(invalid(
                "imu_gap_periods",
                format!(
                    "is {}; below 1.5 periods ordinary timing jitter counts as a gap",
                    self.imu_gap_periods
                ),
            ));
        }
        for (key, v) in [
            ("default_pos_std_m", self.default_pos_std_m),
            ("default_vel_std_mps", self.default_vel_std_mps),
        ] {
            if let Some(bad) = v.iter().find(|x| !(x.is_finite() && **x > 0.0)) {
                return Err(invalid(
                    key,
                    format!("holds {bad}; every standard deviation must be positive"),
                ));
            }
        }
        Ok(())
    }

    /// The latency search these keys describe.
    pub fn latency_options(&self) -> crate::ingest::latency_options::LatencyOptions {
        use crate::ingest::latency_options::{LatencyMode, LatencyOptions};
        LatencyOptions {
            mode: match self.latency {
                LatencySetting::Estimate => LatencyMode::Estimate,
                LatencySetting::Fixed => LatencyMode::Fixed(self.feedback_delay_s),
            },
            range_s: (self.latency_range_s[0], self.latency_range_s[1]),
            chains: self.latency_chains,
            ..LatencyOptions::default()
        }
    }

    /// The delay applied to feedback timestamps (µs).
    pub fn feedback_delay_us(&self) -> u64 {
        (self.feedback_delay_s * 1e6).round() as u64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Deserialize)]
    struct Wrap {
        ingest: IngestConfig,
    }

    #[test]
    fn defaults_fill_missing_keys_and_sources_parse_by_message_name() {
        let w: Wrap =
            toml::from_str("[ingest]\nimu_source = \"SCALED_IMU2\"\nfeedback_source = \"GPS_RAW_INT\"").unwrap();
        assert_eq!(w.ingest.imu_source, Some(ImuSource::ScaledImu2));
        assert_eq!(w.ingest.feedback_source, Some(FeedbackSource::GpsRawInt));
        assert_eq!(w.ingest.max_gap_s, 3.0);
        assert_eq!(w.ingest.feedback_gap_intervals, 3.0);
        assert!(w.ingest.check().is_ok());
    }

    #[test]
    fn unknown_key_is_refused() {
        assert!(toml::from_str::<Wrap>("[ingest]\nmax_gap = 2.0").is_err());
    }

    #[test]
    fn gap_keys_are_bounded() {
        for (c, key) in [
            (
                IngestConfig {
                    max_gap_s: 30.0,
                    ..Default::default()
                },
                "ingest.max_gap_s",
            ),
            (
                IngestConfig {
                    feedback_gap_intervals: 1.0,
                    ..Default::default()
                },
                "ingest.feedback_gap_intervals",
            ),
        ] {
            assert_eq!(c.check().unwrap_err().key, key);
        }
    }

    #[test]
    fn bad_value_names_the_key() {
        let c = IngestConfig {
            feedback_delay_s: -0.1,
            ..Default::default()
        };
        let err = c.check().unwrap_err();
        assert_eq!(err.key, "ingest.feedback_delay_s", "{err:?}");
    }
}
