//! One confirmed parameter write: PARAM_SET, retried, until the vehicle's PARAM_VALUE echo shows
//! the value, or an outcome says why not.
//!
//! The protocol as MAVProxy and QGroundControl run it (domain notes, "Parameter protocol in
//! practice"):
//! - PARAM_SET with `param_type` REAL32 always: PX4 refuses a float set with another type
//!   (`[pm] param types mismatch`); ArduPilot ignores the field.
//! - The vehicle answers with PARAM_VALUE carrying the value now in force (ArduPilot with
//!   `param_index` 65535), so the echo is matched by name and value, float32-rounded
//!   ([`same_f32`]), and only from the target system and component.
//! - A PARAM_VALUE with another value may already be queued (a ground station's earlier read), so
//!   the first non-matching echo is not a refusal; a second one is (the vehicle keeps the old value).
//! - Up to [`WriteConfig::tries`] PARAM_SETs, [`WriteConfig::retry_interval_us`] apart; after the
//!   last one has waited its interval, silence or a non-matching echo ends the write.
//! - PARAM_ERROR (common.xml) or a STATUSTEXT refusal at warning severity or worse that names the
//!   parameter or comes from PX4's parameter manager (`[pm] ...`) ends it at once, without retry.
//!
//! Whatever the outcome, the session does not write that parameter again in this run.

use std::fmt;

use mavlink::MavHeader;
use mavlink::dialects::ardupilotmega::{MavMessage, MavParamError, MavParamType, MavSeverity, PARAM_SET_DATA};
use serde::{Deserialize, Serialize};

use crate::link::{param_id, param_name, same_f32};

/// Retry policy of a write.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WriteConfig {
    /// PARAM_SETs sent at most (default 3).
    pub tries: u32,
    /// Time between two PARAM_SETs, and after the last before giving up (µs, default 1 s).
    pub retry_interval_us: u64,
}

impl Default for WriteConfig {
    fn default() -> Self {
        Self {
            tries: 3,
            retry_interval_us: 1_000_000,
        }
    }
}

/// Why a write was not confirmed.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum WriteFailure {
    /// The vehicle answered PARAM_ERROR.
    ParamError {
        /// The MAV_PARAM_ERROR code, snake_case without prefix (`value_out_of_range`, ...).
        error: String,
    },
    /// The vehicle refused in a STATUSTEXT.
    StatusText {
        /// The text.
        text: String,
    },
    /// The vehicle kept echoing the old value.
    EchoedOld {
        /// The value echoed last.
        echoed: f64,
    },
    /// The vehicle echoed a value that is neither the old nor the new one.
    EchoedOther {
        /// The value echoed last.
        echoed: f64,
    },
    /// No echo at all after every try.
    NoEcho,
    /// The session ended before the write was confirmed.
    Unconfirmed {
        /// The value the vehicle echoed last, if any.
        last_echo: Option<f64>,
    },
}

impl fmt::Display for WriteFailure {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::ParamError { error } => write!(f, "PARAM_ERROR {error}"),
            Self::StatusText { text } => write!(f, "refused: {text}"),
            Self::EchoedOld { echoed } => write!(f, "vehicle kept {echoed}"),
            Self::EchoedOther { echoed } => write!(f, "vehicle echoed {echoed}"),
            Self::NoEcho => write!(f, "no echo"),
            Self::Unconfirmed { last_echo: Some(v) } => write!(f, "unconfirmed at shutdown (last echo {v})"),
            Self::Unconfirmed { last_echo: None } => write!(f, "unconfirmed at shutdown (no echo)"),
        }
    }
}

/// How a write ended.
#[derive(Debug, Clone, PartialEq)]
pub enum WriteOutcome {
    /// The vehicle echoed the value.
    Confirmed {
        /// The echoed value (the sent value after the float32 round trip).
        echoed: f64,
    },
    /// It did not; the parameter is not written again in this run.
    Failed(WriteFailure),
}

/// A PARAM_SET of `name` = `value` (sent as float32, type REAL32) to the target.
pub fn param_set(target_system: u8, target_component: u8, name: &str, value: f32) -> MavMessage {
    MavMessage::PARAM_SET(PARAM_SET_DATA {
        param_value: value,
        target_system,
        target_component,
        param_id: param_id(name),
        param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
    })
}

/// The MAV_PARAM_ERROR code as a snake_case word (`MAV_PARAM_ERROR_READ_ONLY` → `read_only`).
fn param_error_name(error: MavParamError) -> String {
    let debug = format!("{error:?}");
    debug.trim_start_matches("MAV_PARAM_ERROR_").to_ascii_lowercase()
}

/// One write in progress (see the module doc for the protocol).
#[derive(Debug, Clone)]
pub struct ParamWrite {
    target_system: u8,
    target_component: u8,
    name: String,
    old: f64,
    sent: f32,
    config: WriteConfig,
    tries: u32,
    last_sent_us: u64,
    mismatched_echoes: u32,
    last_echo: Option<f64>,
}

impl ParamWrite {
    /// Starts writing `name` = `new` (currently `old`) on the target; the first PARAM_SET goes to
    /// `out`. `target_component` 0 accepts echoes from any component of the target system.
    pub fn start(
        now_us: u64,
        target: (u8, u8),
        name: &str,
        old: f64,
        new: f64,
        config: WriteConfig,
        out: &mut Vec<MavMessage>,
    ) -> Self {
        let mut write = Self {
            target_system: target.0,
            target_component: target.1,
            name: name.to_string(),
            old,
            sent: new as f32,
            config,
            tries: 0,
            last_sent_us: now_us,
            mismatched_echoes: 0,
            last_echo: None,
        };
        write.send(now_us, out);
        write
    }

    fn send(&mut self, now_us: u64, out: &mut Vec<MavMessage>) {
        out.push(param_set(
            self.target_system,
            self.target_component,
            &self.name,
            self.sent,
        ));
        self.tries += 1;
        self.last_sent_us = now_us;
    }

    /// The parameter being written.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The value before the write.
    pub fn old(&self) -> f64 {
        self.old
    }

    /// The value sent, as the float32 the PARAM_SET carries.
    pub fn new_value(&self) -> f64 {
        f64::from(self.sent)
    }

    /// PARAM_SETs sent so far.
    pub fn tries(&self) -> u32 {
        self.tries
    }

    /// The value the vehicle echoed last, if any.
    pub fn last_echo(&self) -> Option<f64> {
        self.last_echo
    }

    fn is_from_target(&self, header: &MavHeader) -> bool {
        header.system_id == u32::from(self.target_system)
            && (self.target_component == 0 || header.component_id == self.target_component)
    }

    fn refused_by_echo(&self, echoed: f64) -> WriteFailure {
        if same_f32(self.old, echoed) {
            WriteFailure::EchoedOld { echoed }
        } else {
            WriteFailure::EchoedOther { echoed }
        }
    }

    /// A received message; `Some` when it ends the write.
    pub fn on_message(&mut self, header: &MavHeader, msg: &MavMessage) -> Option<WriteOutcome> {
        if !self.is_from_target(header) {
            return None;
        }
        match msg {
            MavMessage::PARAM_VALUE(v) if param_name(&v.param_id) == self.name => {
                let echoed = f64::from(v.param_value);
                if same_f32(f64::from(self.sent), echoed) {
                    return Some(WriteOutcome::Confirmed { echoed });
                }
                self.last_echo = Some(echoed);
                self.mismatched_echoes += 1;
                // The first may have been queued before our PARAM_SET arrived; a second is the answer.
                (self.mismatched_echoes >= 2).then(|| WriteOutcome::Failed(self.refused_by_echo(echoed)))
            }
            MavMessage::PARAM_ERROR(e) if param_name(&e.param_id) == self.name => {
                Some(WriteOutcome::Failed(WriteFailure::ParamError {
                    error: param_error_name(e.error),
                }))
            }
            MavMessage::STATUSTEXT(s) if s.severity as u32 <= MavSeverity::MAV_SEVERITY_WARNING as u32 => {
                let bytes: &[u8; 50] = &s.text;
                let len = bytes.iter().position(|&b| b == 0).unwrap_or(50);
                let text = String::from_utf8_lossy(&bytes[..len]).into_owned();
                let refusal = text.contains("[pm]") || text.contains(&self.name);
                refusal.then_some(WriteOutcome::Failed(WriteFailure::StatusText { text }))
            }
            _ => None,
        }
    }

    /// Time passing: resends when an interval has passed without confirmation, and ends the write
    /// after the last try's interval. `Some` when it ends the write.
    pub fn on_tick(&mut self, now_us: u64, out: &mut Vec<MavMessage>) -> Option<WriteOutcome> {
        if now_us.saturating_sub(self.last_sent_us) < self.config.retry_interval_us {
            return None;
        }
        if self.tries < self.config.tries {
            self.send(now_us, out);
            return None;
        }
        Some(WriteOutcome::Failed(match self.last_echo {
            Some(echoed) => self.refused_by_echo(echoed),
            None => WriteFailure::NoEcho,
        }))
    }

    /// Ends the write without confirmation (shutdown): reports what the vehicle echoed last.
    pub fn abandon(&self) -> WriteOutcome {
        WriteOutcome::Failed(WriteFailure::Unconfirmed {
            last_echo: self.last_echo,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::test_support::{hdr, param_value};
    use mavlink::dialects::ardupilotmega::{PARAM_ERROR_DATA, STATUSTEXT_DATA};

    const S: u64 = 1_000_000;

    fn start(out: &mut Vec<MavMessage>) -> ParamWrite {
        ParamWrite::start(0, (1, 1), "EK3_ACC_P_NSE", 0.35, 0.12, WriteConfig::default(), out)
    }

    #[test]
    fn param_set_is_real32_to_the_target_with_the_float32_value() {
        let mut out = Vec::new();
        let w = start(&mut out);
        let [MavMessage::PARAM_SET(p)] = out.as_slice() else {
            panic!("{out:?}")
        };
        assert_eq!(p.param_type, MavParamType::MAV_PARAM_TYPE_REAL32);
        assert_eq!((p.target_system, p.target_component), (1, 1));
        assert_eq!(param_name(&p.param_id), "EK3_ACC_P_NSE");
        assert_eq!(p.param_value, 0.12_f32);
        assert_eq!(w.tries(), 1);
    }

    #[test]
    fn echo_of_0_12_as_0_1199999973_with_index_65535_confirms() {
        let mut out = Vec::new();
        let mut w = start(&mut out);
        let outcome = w.on_message(&hdr(1, 1), &param_value("EK3_ACC_P_NSE", 0.12));
        assert!(matches!(outcome, Some(WriteOutcome::Confirmed { echoed }) if (echoed - 0.1199999973).abs() < 1e-9));
    }

    #[test]
    fn stale_value_queued_before_the_echo_is_not_a_refusal() {
        let mut out = Vec::new();
        let mut w = start(&mut out);
        assert_eq!(w.on_message(&hdr(1, 1), &param_value("EK3_ACC_P_NSE", 0.35)), None);
        assert!(matches!(
            w.on_message(&hdr(1, 1), &param_value("EK3_ACC_P_NSE", 0.12)),
            Some(WriteOutcome::Confirmed { .. })
        ));
        assert_eq!(w.tries(), 1);
    }

    #[test]
    fn echoes_from_another_system_or_component_or_name_are_ignored() {
        let mut out = Vec::new();
        let mut w = start(&mut out);
        for (h, m) in [
            (hdr(2, 1), param_value("EK3_ACC_P_NSE", 0.12)),
            (hdr(1, 154), param_value("EK3_ACC_P_NSE", 0.12)),
            (hdr(1, 1), param_value("EK3_GYRO_P_NSE", 0.12)),
            (hdr(2, 1), param_value("EK3_ACC_P_NSE", 0.35)),
            (hdr(2, 1), param_value("EK3_ACC_P_NSE", 0.35)),
        ] {
            assert_eq!(w.on_message(&h, &m), None);
        }
        assert_eq!(w.last_echo(), None);
    }

    #[test]
    fn no_echo_gives_exactly_three_tries_then_no_echo() {
        let mut out = Vec::new();
        let mut w = start(&mut out);
        let mut outcome = None;
        // 10 Hz ticks for 10 s; the outcome must come after the third try's interval.
        for k in 1..=100 {
            if let Some(o) = w.on_tick(k * S / 10, &mut out) {
                outcome = Some((k, o));
                break;
            }
        }
        assert_eq!(out.len(), 3);
        assert!(out.iter().all(|m| matches!(m, MavMessage::PARAM_SET(_))));
        assert_eq!(w.tries(), 3);
        assert_eq!(outcome, Some((30, WriteOutcome::Failed(WriteFailure::NoEcho))));
    }

    #[test]
    fn vehicle_keeping_the_old_value_is_refused_on_the_second_echo_without_retry() {
        let mut out = Vec::new();
        let mut w = start(&mut out);
        assert_eq!(w.on_message(&hdr(1, 1), &param_value("EK3_ACC_P_NSE", 0.35)), None);
        let o = w.on_message(&hdr(1, 1), &param_value("EK3_ACC_P_NSE", 0.35));
        assert!(matches!(o, Some(WriteOutcome::Failed(WriteFailure::EchoedOld { .. }))));
        assert_eq!(out.len(), 1);
    }

    #[test]
    fn one_old_echo_then_silence_ends_as_echoed_old_after_three_tries() {
        let mut out = Vec::new();
        let mut w = start(&mut out);
        w.on_message(&hdr(1, 1), &param_value("EK3_ACC_P_NSE", 0.35));
        let outcome = (1..=40).find_map(|k| w.on_tick(k * S / 10, &mut out));
        assert_eq!(w.tries(), 3);
        assert!(
            matches!(outcome, Some(WriteOutcome::Failed(WriteFailure::EchoedOld { echoed })) if (echoed - 0.35).abs() < 1e-7)
        );
    }

    #[test]
    fn param_error_ends_at_once() {
        let mut out = Vec::new();
        let mut w = start(&mut out);
        let err = MavMessage::PARAM_ERROR(PARAM_ERROR_DATA {
            param_index: -1,
            target_system: 255,
            target_component: 191,
            param_id: param_id("EK3_ACC_P_NSE"),
            error: MavParamError::MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE,
        });
        assert_eq!(
            w.on_message(&hdr(1, 1), &err),
            Some(WriteOutcome::Failed(WriteFailure::ParamError {
                error: "value_out_of_range".into()
            }))
        );
    }

    #[test]
    fn px4_pm_statustext_refusal_ends_at_once_but_info_text_does_not() {
        let mut out = Vec::new();
        let mut w = ParamWrite::start(0, (1, 1), "EKF2_ACC_NOISE", 0.35, 0.2, WriteConfig::default(), &mut out);
        let text = |severity, s: &str| {
            MavMessage::STATUSTEXT(STATUSTEXT_DATA {
                severity,
                text: s.into(),
                id: 0,
                chunk_seq: 0,
            })
        };
        assert_eq!(
            w.on_message(&hdr(1, 1), &text(MavSeverity::MAV_SEVERITY_INFO, "[pm] saved")),
            None
        );
        assert!(matches!(
            w.on_message(&hdr(1, 1), &text(MavSeverity::MAV_SEVERITY_ERROR, "[pm] param types mismatch")),
            Some(WriteOutcome::Failed(WriteFailure::StatusText { text })) if text == "[pm] param types mismatch"
        ));
    }

    #[test]
    fn abandon_reports_the_last_echo() {
        let mut out = Vec::new();
        let mut w = start(&mut out);
        w.on_message(&hdr(1, 1), &param_value("EK3_ACC_P_NSE", 0.35));
        assert!(matches!(
            w.abandon(),
            WriteOutcome::Failed(WriteFailure::Unconfirmed { last_echo: Some(v) }) if (v - 0.35).abs() < 1e-7
        ));
    }
}
