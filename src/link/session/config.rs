//! What a session is told: write mode, target, ids, timeouts, and the checks on them before a link opens.

use mavlink::dialects::ardupilotmega::MavType;
use serde::{Deserialize, Serialize};

use crate::link::param_read::ReadConfig;
use crate::link::param_write::WriteConfig;
use crate::link::state_file::SavedParams;
use crate::link::streams::StreamRates;
use crate::link::vehicle::HEARTBEAT_PERIOD_US;
use crate::link::write_guard::GuardConfig;

/// Whether and how recommendations are written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WriteMode {
    /// Only report (default).
    #[default]
    Off,
    /// Ask before each write ([`crate::link::events::SessionAction::Ask`], answered by [`crate::link::session::Session::on_user_answer`]).
    Ask,
    /// Write by itself.
    Auto,
}

/// Everything a session needs, decided before the link opens.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionConfig {
    /// Our system id (default 255). ≤ 255 by type: the crate sets a non-standard flag above.
    /// The driver sends with [`crate::link::session::Session::own_header`].
    pub own_system_id: u8,
    /// Our component id (default 191, MAV_COMP_ID_ONBOARD_COMPUTER).
    pub own_component_id: u8,
    /// Our HEARTBEAT's type (default MAV_TYPE_GCS; MAV_TYPE_ONBOARD_CONTROLLER on a companion).
    pub heartbeat_type: MavType,
    /// Only this (system, component) is the vehicle (component 0: the system's first autopilot
    /// HEARTBEAT); `None`: the first autopilot HEARTBEAT.
    pub target: Option<(u8, u8)>,
    /// Off (default), Ask or Auto.
    pub write_mode: WriteMode,
    /// The write guard's thresholds.
    pub guard: GuardConfig,
    /// Write while armed.
    pub allow_armed: bool,
    /// Parameters that may be written (default: the accelerometer-noise parameter of either
    /// autopilot; only the one the vehicle's autopilot has is ever read, so only it can be written).
    pub allow_list: Vec<String>,
    /// Stream rates and their checks.
    pub stream_rates_hz: StreamRates,
    /// No HEARTBEAT from the target for this long = link lost (µs, default 3 s).
    pub link_timeout_us: u64,
    /// Parameter reads' retries.
    pub read_retry: ReadConfig,
    /// Parameter writes' retries.
    pub write_retry: WriteConfig,
    /// The original values saved by earlier runs (the state file).
    pub saved: SavedParams,
}

impl Default for SessionConfig {
    fn default() -> Self {
        Self {
            own_system_id: 255,
            own_component_id: 191,
            heartbeat_type: MavType::MAV_TYPE_GCS,
            target: None,
            write_mode: WriteMode::Off,
            guard: GuardConfig::default(),
            allow_armed: false,
            allow_list: vec!["EK3_ACC_P_NSE".to_string(), "EKF2_ACC_NOISE".to_string()],
            stream_rates_hz: StreamRates::default(),
            link_timeout_us: 3_000_000,
            read_retry: ReadConfig::default(),
            write_retry: WriteConfig::default(),
            saved: SavedParams::default(),
        }
    }
}

/// A session setting that cannot work, found before the link opens.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LinkConfigError {
    /// A setting is out of range.
    #[error("{field} {problem}")]
    Bad {
        /// The setting.
        field: &'static str,
        /// What is wrong and what to give instead.
        problem: String,
    },
}

impl SessionConfig {
    /// Checks every setting; the error names it and says what to give.
    pub fn check(&self) -> Result<(), LinkConfigError> {
        let bad = |field, problem: String| Err(LinkConfigError::Bad { field, problem });
        if let Err(problem) = self.guard.check() {
            return bad("guard", problem);
        }
        if self.link_timeout_us < 2 * HEARTBEAT_PERIOD_US {
            return bad(
                "link_timeout",
                format!(
                    "is {} s; give at least 2 s (HEARTBEATs come once a second)",
                    self.link_timeout_us as f64 * 1e-6
                ),
            );
        }
        let r = &self.stream_rates_hz;
        for (field, hz) in [
            ("stream_rates.imu_hz", r.imu_hz),
            ("stream_rates.attitude_hz", r.attitude_hz),
            ("stream_rates.gps_hz", r.gps_hz),
            ("stream_rates.ext_sys_state_hz", r.ext_sys_state_hz),
        ] {
            if !(hz.is_finite() && (0.0..=2000.0).contains(&hz)) {
                return bad(
                    field,
                    format!("is {hz}; give a rate in Hz between 0 (not asked for) and 2000"),
                );
            }
        }
        if !(r.low_fraction > 0.0 && r.low_fraction <= 1.0) {
            return bad(
                "stream_rates.low_fraction",
                format!("is {}; give a fraction in (0, 1]", r.low_fraction),
            );
        }
        if self.write_retry.tries == 0 || self.read_retry.tries == 0 || r.command_tries == 0 {
            return bad("tries", "must be at least 1".to_string());
        }
        if self.own_system_id == 0 {
            return bad(
                "own_system_id",
                "is 0, the broadcast address; give 1-255 (default 255)".to_string(),
            );
        }
        if self.config_target_is_broadcast() {
            return bad(
                "target",
                "system id 0 is the broadcast address; give the vehicle's id".to_string(),
            );
        }
        Ok(())
    }

    fn config_target_is_broadcast(&self) -> bool {
        self.target.is_some_and(|(sys, _)| sys == 0)
    }
}
