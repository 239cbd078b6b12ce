//! Reading the vehicle parameters the calibrator needs, by name, and what their values mean for
//! writing.
//!
//! PARAM_REQUEST_READ with `param_index` −1 and the 16-byte NUL-padded name; the answer is a
//! PARAM_VALUE from the target system whose `param_id` (16 bytes, NUL-terminated only when
//! shorter) equals the name. Every request is retried after [`ReadConfig::timeout_us`], up to
//! [`ReadConfig::tries`] times; then the parameter is missing (ArduPilot does not answer an unknown
//! name at all, PX4 answers with a STATUSTEXT; both end as "no answer" here).
//!
//! Integer parameters: ArduPilot sends their value converted to float; PX4 copies the integer's
//! bytes into the float field ("bytewise" encoding, MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE),
//! so EKF2_PREDICT_US = 10000 arrives as the float with bit pattern 10000. [`decode_value`] undoes
//! that.
//!
//! Which parameters ([`needed_params`]):
//! - ArduPilot: AHRS_EKF_TYPE and EK3_ENABLE (is EKF3 the running EKF?), SCHED_LOOP_RATE (its
//!   prediction interval), INS_ACCEL_FILTER (the IMU request rate), EK3_ACC_P_NSE (the value
//!   written); EK3_VELNE_M_NSE and EK3_POSNE_M_NSE only for the report.
//! - PX4: EKF2_PREDICT_US, IMU_ACCEL_CUTOFF, EKF2_ACC_NOISE; EKF2_GPS_V_NOISE, EKF2_GPS_P_NOISE for
//!   the report.
//!
//! A missing needed parameter, or EKF3 not running (AHRS_EKF_TYPE ≠ 3 or EK3_ENABLE = 0), turns
//! writing off for the run ([`writing_blocker`]); the run goes on.

use std::collections::BTreeMap;

use mavlink::MavHeader;
use mavlink::dialects::ardupilotmega::{MavMessage, PARAM_REQUEST_READ_DATA};
use serde::{Deserialize, Serialize};

use crate::link::{param_id, param_name};
use crate::params::{Autopilot, ardupilot_prediction_dt_s, px4_prediction_dt_s};

/// Retry policy of the reads.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReadConfig {
    /// PARAM_REQUEST_READs per parameter at most (default 3).
    pub tries: u32,
    /// Time to wait for an answer before asking again (µs, default 1 s).
    pub timeout_us: u64,
}

impl Default for ReadConfig {
    fn default() -> Self {
        Self {
            tries: 3,
            timeout_us: 1_000_000,
        }
    }
}

/// One parameter the calibrator reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NeededParam {
    /// Its name.
    pub name: &'static str,
    /// Without it, writing is off for the run; otherwise it is only reported.
    pub required: bool,
}

const ARDUPILOT_PARAMS: &[NeededParam] = &[
    NeededParam {
        name: "AHRS_EKF_TYPE",
        required: true,
    },
    NeededParam {
        name: "EK3_ENABLE",
        required: true,
    },
    NeededParam {
        name: "SCHED_LOOP_RATE",
        required: true,
    },
    NeededParam {
        name: "INS_ACCEL_FILTER",
        required: true,
    },
    NeededParam {
        name: "EK3_ACC_P_NSE",
        required: true,
    },
    NeededParam {
        name: "EK3_VELNE_M_NSE",
        required: false,
    },
    NeededParam {
        name: "EK3_POSNE_M_NSE",
        required: false,
    },
];

const PX4_PARAMS: &[NeededParam] = &[
    NeededParam {
        name: "EKF2_PREDICT_US",
        required: true,
    },
    NeededParam {
        name: "IMU_ACCEL_CUTOFF",
        required: true,
    },
    NeededParam {
        name: "EKF2_ACC_NOISE",
        required: true,
    },
    NeededParam {
        name: "EKF2_GPS_V_NOISE",
        required: false,
    },
    NeededParam {
        name: "EKF2_GPS_P_NOISE",
        required: false,
    },
];

/// The parameters read from an autopilot.
pub fn needed_params(autopilot: Autopilot) -> &'static [NeededParam] {
    match autopilot {
        Autopilot::Ardupilot => ARDUPILOT_PARAMS,
        Autopilot::Px4 => PX4_PARAMS,
    }
}

/// The name of the autopilot's accelerometer-filter cutoff parameter (Hz).
pub fn accel_cutoff_param(autopilot: Autopilot) -> &'static str {
    match autopilot {
        Autopilot::Ardupilot => "INS_ACCEL_FILTER",
        Autopilot::Px4 => "IMU_ACCEL_CUTOFF",
    }
}

pub use crate::ingest::decode::param_value as decode_value;

/// The EKF prediction interval (s) the vehicle's parameters give, if they are known:
/// ArduPilot from SCHED_LOOP_RATE ([`ardupilot_prediction_dt_s`]), PX4 EKF2_PREDICT_US · 10⁻⁶.
pub fn vehicle_prediction_dt_s(autopilot: Autopilot, values: &BTreeMap<String, f64>) -> Option<f64> {
    match autopilot {
        Autopilot::Ardupilot => values
            .get("SCHED_LOOP_RATE")
            .filter(|r| r.is_finite() && **r > 0.0)
            .map(|&r| ardupilot_prediction_dt_s(r)),
        Autopilot::Px4 => values
            .get("EKF2_PREDICT_US")
            .filter(|us| us.is_finite() && **us >= 1.0 && **us <= f64::from(u32::MAX))
            .map(|&us| px4_prediction_dt_s(us as u32)),
    }
}

/// Why writing is off for the run given what was read, or `None` when it may go on. `missing`
/// holds the parameters that got no answer.
pub fn writing_blocker(autopilot: Autopilot, values: &BTreeMap<String, f64>, missing: &[String]) -> Option<String> {
    let required_missing: Vec<&str> = needed_params(autopilot)
        .iter()
        .filter(|p| p.required && missing.iter().any(|m| m == p.name))
        .map(|p| p.name)
        .collect();
    if autopilot == Autopilot::Ardupilot {
        if let Some(&t) = values.get("AHRS_EKF_TYPE")
            && t != 3.0
        {
            return Some(format!(
                "AHRS_EKF_TYPE is {t}, so EKF3 is not the EKF in use and EK3_ACC_P_NSE would change nothing; \
                 set AHRS_EKF_TYPE = 3 to calibrate EKF3"
            ));
        }
        if values.get("EK3_ENABLE") == Some(&0.0) {
            return Some("EK3_ENABLE is 0 (EKF3 disabled); enable EKF3 to calibrate it".to_string());
        }
    }
    if !required_missing.is_empty() {
        return Some(format!(
            "the vehicle did not answer for {} (older firmware, or another EKF); the run only reports",
            required_missing.join(", ")
        ));
    }
    None
}

#[derive(Debug, Clone, Copy)]
struct Pending {
    tries: u32,
    last_sent_us: u64,
}

/// Reads a set of parameters by name (see the module doc).
#[derive(Debug, Clone)]
pub struct ParamReader {
    target_system: u8,
    target_component: u8,
    autopilot: Autopilot,
    config: ReadConfig,
    pending: BTreeMap<String, Pending>,
    values: BTreeMap<String, f64>,
    missing: Vec<String>,
}

impl ParamReader {
    /// Starts reading `names` from the target; the first requests go to `out`.
    pub fn start<'a>(
        now_us: u64,
        target: (u8, u8),
        autopilot: Autopilot,
        names: impl IntoIterator<Item = &'a str>,
        config: ReadConfig,
        out: &mut Vec<MavMessage>,
    ) -> Self {
        let mut reader = Self {
            target_system: target.0,
            target_component: target.1,
            autopilot,
            config,
            pending: BTreeMap::new(),
            values: BTreeMap::new(),
            missing: Vec::new(),
        };
        for name in names {
            reader.pending.insert(
                name.to_string(),
                Pending {
                    tries: 1,
                    last_sent_us: now_us,
                },
            );
            out.push(reader.request(name));
        }
        reader
    }

    /// A PARAM_REQUEST_READ of `name` (by name: index −1).
    fn request(&self, name: &str) -> MavMessage {
        MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
            param_index: -1,
            target_system: self.target_system,
            target_component: self.target_component,
            param_id: param_id(name),
        })
    }

    /// A received message; returns the (name, value) it answered, if any. A PARAM_VALUE of a
    /// parameter already read updates its value too.
    pub fn on_message(&mut self, header: &MavHeader, msg: &MavMessage) -> Option<(String, f64)> {
        let MavMessage::PARAM_VALUE(v) = msg else {
            return None;
        };
        if header.system_id != u32::from(self.target_system)
            || (self.target_component != 0 && header.component_id != self.target_component)
        {
            return None;
        }
        let name = param_name(&v.param_id);
        self.pending.remove(&name)?;
        let value = decode_value(self.autopilot, v);
        self.values.insert(name.clone(), value);
        Some((name, value))
    }

    /// Time passing: asks again where the answer is late; returns the parameters that are now
    /// missing (their last try timed out).
    pub fn on_tick(&mut self, now_us: u64, out: &mut Vec<MavMessage>) -> Vec<String> {
        let mut newly_missing = Vec::new();
        let mut resend = Vec::new();
        for (name, p) in &mut self.pending {
            if now_us.saturating_sub(p.last_sent_us) < self.config.timeout_us {
                continue;
            }
            if p.tries < self.config.tries {
                p.tries += 1;
                p.last_sent_us = now_us;
                resend.push(name.clone());
            } else {
                newly_missing.push(name.clone());
            }
        }
        for name in &resend {
            out.push(self.request(name));
        }
        for name in &newly_missing {
            self.pending.remove(name);
            self.missing.push(name.clone());
        }
        newly_missing
    }

    /// Every parameter answered or given up.
    pub fn is_done(&self) -> bool {
        self.pending.is_empty()
    }

    /// The values read so far.
    pub fn values(&self) -> &BTreeMap<String, f64> {
        &self.values
    }

    /// The parameters that got no answer.
    pub fn missing(&self) -> &[String] {
        &self.missing
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::test_support::{hdr, param_value};
    use mavlink::dialects::ardupilotmega::{MavParamType, PARAM_VALUE_DATA};

    const S: u64 = 1_000_000;

    fn names(a: Autopilot) -> Vec<&'static str> {
        needed_params(a).iter().map(|p| p.name).collect()
    }

    #[test]
    fn requests_by_name_with_index_minus_one() {
        let mut out = Vec::new();
        ParamReader::start(
            0,
            (1, 1),
            Autopilot::Ardupilot,
            names(Autopilot::Ardupilot),
            ReadConfig::default(),
            &mut out,
        );
        assert_eq!(out.len(), 7);
        let MavMessage::PARAM_REQUEST_READ(r) = &out[0] else {
            panic!()
        };
        assert_eq!(r.param_index, -1);
        assert_eq!((r.target_system, r.target_component), (1, 1));
        let requested: Vec<String> = out
            .iter()
            .map(|m| match m {
                MavMessage::PARAM_REQUEST_READ(r) => param_name(&r.param_id),
                _ => panic!(),
            })
            .collect();
        assert!(requested.contains(&"EK3_ACC_P_NSE".to_string()));
    }

    #[test]
    fn answers_match_by_name_from_the_target_only() {
        let mut out = Vec::new();
        let mut r = ParamReader::start(
            0,
            (1, 1),
            Autopilot::Ardupilot,
            ["EK3_ACC_P_NSE"],
            ReadConfig::default(),
            &mut out,
        );
        assert_eq!(r.on_message(&hdr(2, 1), &param_value("EK3_ACC_P_NSE", 0.5)), None);
        assert_eq!(r.on_message(&hdr(1, 1), &param_value("EK3_GYRO_P_NSE", 0.5)), None);
        let got = r.on_message(&hdr(1, 1), &param_value("EK3_ACC_P_NSE", 0.35));
        assert!(matches!(got, Some((n, v)) if n == "EK3_ACC_P_NSE" && (v - 0.35).abs() < 1e-7));
        assert!(r.is_done());
    }

    #[test]
    fn unanswered_parameter_is_asked_three_times_then_missing() {
        let mut out = Vec::new();
        let mut r = ParamReader::start(
            0,
            (1, 1),
            Autopilot::Px4,
            ["EKF2_ACC_NOISE"],
            ReadConfig::default(),
            &mut out,
        );
        let mut missing_at = None;
        for k in 1..=50 {
            let m = r.on_tick(k * S / 10, &mut out);
            if !m.is_empty() {
                assert_eq!(m, vec!["EKF2_ACC_NOISE".to_string()]);
                missing_at = Some(k);
                break;
            }
        }
        assert_eq!(out.len(), 3);
        assert_eq!(missing_at, Some(30));
        assert!(r.is_done() && r.missing() == ["EKF2_ACC_NOISE".to_string()]);
    }

    #[test]
    fn px4_integer_parameters_are_bytewise() {
        let v = PARAM_VALUE_DATA {
            param_value: f32::from_bits(10_000),
            param_count: 900,
            param_index: 3,
            param_id: param_id("EKF2_PREDICT_US"),
            param_type: MavParamType::MAV_PARAM_TYPE_INT32,
        };
        assert_eq!(decode_value(Autopilot::Px4, &v), 10_000.0);
        let neg = PARAM_VALUE_DATA {
            param_value: f32::from_bits((-5_i32) as u32),
            ..v
        };
        assert_eq!(decode_value(Autopilot::Px4, &neg), -5.0);
        // ArduPilot sends integers as floats
        let ap = PARAM_VALUE_DATA {
            param_value: 400.0,
            param_type: MavParamType::MAV_PARAM_TYPE_INT16,
            ..v
        };
        assert_eq!(decode_value(Autopilot::Ardupilot, &ap), 400.0);
    }

    #[test]
    fn ekf3_not_running_or_missing_parameter_disables_writing() {
        let vals = |pairs: &[(&str, f64)]| {
            pairs
                .iter()
                .map(|(n, v)| (n.to_string(), *v))
                .collect::<BTreeMap<_, _>>()
        };
        let good = vals(&[("AHRS_EKF_TYPE", 3.0), ("EK3_ENABLE", 1.0)]);
        assert_eq!(writing_blocker(Autopilot::Ardupilot, &good, &[]), None);
        let ekf2 = vals(&[("AHRS_EKF_TYPE", 2.0), ("EK3_ENABLE", 1.0)]);
        assert!(
            writing_blocker(Autopilot::Ardupilot, &ekf2, &[])
                .unwrap()
                .contains("AHRS_EKF_TYPE is 2")
        );
        let off = vals(&[("AHRS_EKF_TYPE", 3.0), ("EK3_ENABLE", 0.0)]);
        assert!(
            writing_blocker(Autopilot::Ardupilot, &off, &[])
                .unwrap()
                .contains("EK3_ENABLE")
        );
        let missing = writing_blocker(Autopilot::Ardupilot, &good, &["EK3_ACC_P_NSE".into()]).unwrap();
        assert!(missing.contains("EK3_ACC_P_NSE"));
        // a report-only parameter missing does not matter
        assert_eq!(
            writing_blocker(Autopilot::Ardupilot, &good, &["EK3_VELNE_M_NSE".into()]),
            None
        );
    }

    #[test]
    fn vehicle_dt_follows_the_loop_rate_or_predict_us() {
        let ap: BTreeMap<String, f64> = [("SCHED_LOOP_RATE".to_string(), 300.0)].into();
        assert!((vehicle_prediction_dt_s(Autopilot::Ardupilot, &ap).unwrap() - 4.0 / 300.0).abs() < 1e-15);
        let px4: BTreeMap<String, f64> = [("EKF2_PREDICT_US".to_string(), 10_000.0)].into();
        assert!((vehicle_prediction_dt_s(Autopilot::Px4, &px4).unwrap() - 0.01).abs() < 1e-15);
        assert_eq!(vehicle_prediction_dt_s(Autopilot::Px4, &BTreeMap::new()), None);
    }
}
