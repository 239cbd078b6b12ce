//! What to log or fly next time, when a log gave no recommendation for want of data: the cause
//! in the log's own terms and the autopilot setting that removes it.
//!
//! The settings, from the autopilots' sources: PX4's logger logs `vehicle_gps_position` at
//! ≤ 10 Hz and `sensor_gps` at 1 Hz by default, and both `vehicle_gps_position` and
//! `sensor_combined` at full rate with the estimator-replay profile (`SDLOG_PROFILE` bit 1, +2;
//! `src/modules/logger/logged_topics.cpp`, `add_estimator_replay_topics`). ArduCopter logs the IMU
//! at the loop rate with `LOG_BITMASK` bit 18 (IMU_FAST, +262144), the EKF's own inputs with
//! `LOG_REPLAY = 1`, and the accelerometer at its sensor rate with the batch sampler
//! (`INS_LOG_BAT_MASK`).

use crate::diagnostics::verdict::{CheckName, CheckState};
use crate::ingest::reason::RestartReason;
use crate::logs::LogKind;
use crate::report::Summary;

/// Feedback slower than this (Hz) is worth logging faster: each epoch then spans more IMU noise
/// and the latency and the GPS noise are less well separated.
pub const SLOW_FEEDBACK_HZ: f64 = 5.0;

/// The advice for a log of `kind` whose summary is `summary` (empty when a value is
/// recommended, or when nothing the log could hold would have helped).
pub fn next_flight(kind: LogKind, summary: &Summary) -> Vec<String> {
    if summary.recommendation.is_some() {
        return Vec::new();
    }
    let mut advice = Vec::new();
    // The rate the feedback was logged at, from its own samples (epochs per second of the
    // epochs' span read slow wherever the log had gaps).
    let feedback_hz = summary.feedback_rate_hz;
    if let Some(hz) = feedback_hz.filter(|hz| *hz < SLOW_FEEDBACK_HZ) {
        advice.push(match kind {
            LogKind::Ulog => format!(
                "the log holds the GPS at {hz:.1} Hz in the air: add the estimator-replay profile to \
                 SDLOG_PROFILE (bit 1, +2), which logs vehicle_gps_position and sensor_combined at full rate"
            ),
            LogKind::Dataflash => format!(
                "the log holds the GPS at {hz:.1} Hz in the air: check GPS_RATE_MS (200 ms or less) and that \
                 LOG_BITMASK has GPS (bit 2)"
            ),
            LogKind::Tlog => format!(
                "the link carried the GPS at {hz:.1} Hz: ask for GPS_RAW_INT at 5-10 Hz (SRx_POSITION / \
                 `run --gps-rate`)"
            ),
        });
    }
    let imu_gaps = summary.restarts.get(&RestartReason::ImuGap).copied().unwrap_or(0);
    if imu_gaps > 0 && kind != LogKind::Tlog {
        advice.push(format!(
            "the log lost IMU samples in {imu_gaps} gaps too long to bridge: the logger could not keep up; \
             use a faster SD card and log fewer other topics{}",
            match kind {
                LogKind::Ulog => " (SDLOG_PROFILE: estimator replay only)",
                _ => " (LOG_BITMASK: drop what is not needed)",
            }
        ));
    }
    if summary.verdict.check(CheckName::ImuSampling).state == CheckState::Failed {
        advice.push(match kind {
            LogKind::Dataflash => "the log's IMU is too slow for its low-pass filter: set LOG_BITMASK bit 18 \
                                   (IMU_FAST, +262144) to log the IMU at the loop rate, or LOG_REPLAY = 1 for \
                                   the EKF's own delta velocities, or INS_LOG_BAT_MASK for the batch sampler"
                .to_string(),
            LogKind::Ulog => "the log's IMU is too slow for its low-pass filter: log sensor_combined at full rate \
                              (SDLOG_PROFILE estimator replay, +2)"
                .to_string(),
            LogKind::Tlog => "the link's IMU is too slow for its low-pass filter: ask for RAW_IMU at ≥ 4× the \
                              accelerometer cutoff (`run --imu-rate`)"
                .to_string(),
        });
    }
    advice
}
