//! The pure write decision: may the recommended value be written now, and if not, why not.
//!
//! The pipeline's recommendation already requires a converged estimate whose value needed no
//! clamping (`crate::report::Summary::recommendation`). On top of it a write needs (issue 8,
//! item 6): the parameter on the allow-list; not blocked for this run (a failed write, a change
//! by someone else); the vehicle's current value known and usable; the prediction interval the
//! recommendation was computed for equal to the vehicle's; a relative change above
//! [`GuardConfig::min_rel_change`]; the vehicle disarmed unless `allow_armed`; the last write at
//! least [`GuardConfig::min_interval_us`] ago. One write moves the value by at most
//! [`GuardConfig::max_factor`]: `new = clamp(target, old / f, old · f)`.
//!
//! Every refusal is a typed [`WaitReason`] (serde `snake_case`, tagged `reason`) that the status
//! line shows through its `Display` ("waiting: armed").

use std::fmt;

use serde::{Deserialize, Serialize};

use crate::link::param_write::WriteFailure;

use crate::params::uncertainty::MAX_TRUSTED_PARAM_REL_STD;
/// The value the pipeline would write (the summary's `recommendation`).
pub use crate::report::Recommendation;

/// The write guard's default convergence bound: the relative standard error of the parameter
/// √(S/dt) itself, 5 % at 1σ (the same ±5 % as the earlier 10 % on S_v of the axis that sets it,
/// now without waiting for axes that cannot set it).
pub const DEFAULT_MAX_REL_STD: f64 = 0.05;

/// Thresholds of the write guard.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GuardConfig {
    /// A write needs the parameter known: its relative standard error
    /// ([`Recommendation::rel_std`]) at most this (default [`DEFAULT_MAX_REL_STD`], 0.05; at
    /// most the pipeline's readiness rule [`MAX_TRUSTED_PARAM_REL_STD`], 0.125).
    pub max_rel_std: f64,
    /// A write needs |target − current| / current above this (default 0.10).
    pub min_rel_change: f64,
    /// Minimum time between two writes (µs, default 30 s).
    pub min_interval_us: u64,
    /// One write changes the value by at most this factor (default 2: within [old/2, 2·old]).
    pub max_factor: f64,
    /// Largest relative difference between the recommendation's dt and the vehicle's prediction
    /// interval (default 0.01): a value computed for another dt would not mean the same S_v.
    pub max_dt_mismatch: f64,
}

impl Default for GuardConfig {
    fn default() -> Self {
        Self {
            max_rel_std: DEFAULT_MAX_REL_STD,
            min_rel_change: 0.10,
            min_interval_us: 30_000_000,
            max_factor: 2.0,
            max_dt_mismatch: 0.01,
        }
    }
}

impl GuardConfig {
    /// Checks the thresholds; the message names the field and what is expected.
    pub fn check(&self) -> Result<(), String> {
        if !(self.max_rel_std.is_finite() && self.max_rel_std > 0.0 && self.max_rel_std <= MAX_TRUSTED_PARAM_REL_STD) {
            return Err(format!(
                "max_rel_std is {}; give the parameter's relative σ as a fraction in (0, {MAX_TRUSTED_PARAM_REL_STD}] \
                 such as 0.05",
                self.max_rel_std
            ));
        }
        if !(self.min_rel_change.is_finite() && self.min_rel_change >= 0.0) {
            return Err(format!(
                "min_rel_change is {}; give a fraction ≥ 0 such as 0.1",
                self.min_rel_change
            ));
        }
        if !(self.max_factor.is_finite() && self.max_factor > 1.0) {
            return Err(format!(
                "max_factor is {}; give a factor > 1 such as 2",
                self.max_factor
            ));
        }
        if !(self.max_dt_mismatch.is_finite() && self.max_dt_mismatch >= 0.0) {
            return Err(format!(
                "max_dt_mismatch is {}; give a fraction ≥ 0",
                self.max_dt_mismatch
            ));
        }
        Ok(())
    }
}

/// Why a parameter will not be written again in this run.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "why", rename_all = "snake_case")]
pub enum BlockReason {
    /// A write of it was refused or not confirmed.
    WriteFailed {
        /// What happened.
        failure: WriteFailure,
    },
    /// A PARAM_VALUE showed someone else changed it.
    ChangedElsewhere {
        /// The value vrwcal knew (m/s² for the noise parameters).
        expected: f64,
        /// The value the vehicle reported.
        seen: f64,
    },
}

/// Why the next write waits (or never comes).
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "reason", rename_all = "snake_case")]
pub enum WaitReason {
    /// No autopilot HEARTBEAT seen yet.
    NoVehicle,
    /// The link is lost (no HEARTBEAT within the timeout).
    LinkLost,
    /// The vehicle's parameters are still being read.
    ReadingParams,
    /// Writing is off for this run (a parameter is missing, EKF3 is not active, the state file
    /// could not be written, ...).
    WritingDisabled {
        /// The message, as reported once when it happened.
        why: String,
    },
    /// The pipeline has nothing to recommend yet (not converged, or the value needed clamping).
    NoRecommendation,
    /// The parameter is not yet known to the write bound.
    NotConverged {
        /// The parameter's relative standard error now.
        rel_std: f64,
        /// The bound ([`GuardConfig::max_rel_std`]).
        limit: f64,
    },
    /// The parameter is not on the allow-list.
    NotAllowed {
        /// The parameter.
        name: String,
    },
    /// The parameter is not written again in this run.
    Blocked {
        /// The parameter.
        name: String,
        /// Why.
        #[serde(flatten)]
        why: BlockReason,
    },
    /// The vehicle's current value of the parameter is not known.
    CurrentUnknown {
        /// The parameter.
        name: String,
    },
    /// The current value is not positive and finite, so a bounded step cannot be formed.
    CurrentUnusable {
        /// The parameter.
        name: String,
        /// Its value.
        value: f64,
    },
    /// The recommendation was computed for another EKF prediction interval than the vehicle's.
    DtMismatch {
        /// The recommendation's dt (s).
        recommendation_dt_s: f64,
        /// The vehicle's prediction interval from its parameters (s).
        vehicle_dt_s: f64,
    },
    /// The change is below the configured fraction.
    ChangeTooSmall {
        /// |target − current| / current.
        rel_change: f64,
        /// The configured minimum.
        min_rel_change: f64,
    },
    /// The vehicle is armed and `allow_armed` is off.
    Armed,
    /// The arming state is not known yet (no HEARTBEAT base_mode seen).
    ArmStateUnknown,
    /// The last write is too recent.
    TooSoon {
        /// Seconds until the interval has passed.
        wait_s: f64,
    },
    /// A write is being confirmed.
    WriteInProgress,
    /// The original value is being saved to the state file.
    SavingOriginal,
    /// The user was asked and has not answered.
    AwaitingAnswer,
    /// `--write off`: the value is only reported.
    WriteOff,
    /// The session is shutting down.
    ShuttingDown,
}

/// "waiting for: …" where the write comes once something happens, "not writing: …" where it
/// does not come in this run (or is not meant to).
impl fmt::Display for WaitReason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        const WAIT: &str = "waiting for: ";
        const NOT: &str = "not writing: ";
        match self {
            Self::NoVehicle => write!(f, "{WAIT}a vehicle"),
            Self::LinkLost => write!(f, "{WAIT}the link (lost)"),
            Self::ReadingParams => write!(f, "{WAIT}the vehicle's parameters"),
            Self::WritingDisabled { why } => write!(f, "{NOT}disabled ({why})"),
            Self::NoRecommendation => write!(f, "{WAIT}a recommendation"),
            Self::NotConverged { rel_std, limit } => write!(
                f,
                "{WAIT}convergence (±{:.1} % of ±{:.1} %)",
                rel_std * 100.0,
                limit * 100.0
            ),
            Self::NotAllowed { name } => write!(f, "{NOT}{name} not on the allow-list"),
            Self::Blocked { name, why } => match why {
                BlockReason::WriteFailed { failure } => write!(f, "{NOT}{name} not again ({failure})"),
                BlockReason::ChangedElsewhere { seen, .. } => {
                    write!(f, "{NOT}{name} not again (changed elsewhere to {seen})")
                }
            },
            Self::CurrentUnknown { name } => write!(f, "{WAIT}the current {name}"),
            Self::CurrentUnusable { name, value } => write!(f, "{NOT}current {name} = {value} unusable"),
            Self::DtMismatch {
                recommendation_dt_s,
                vehicle_dt_s,
            } => write!(
                f,
                "{NOT}dt mismatch ({:.2} ms computed, vehicle {:.2} ms)",
                recommendation_dt_s * 1e3,
                vehicle_dt_s * 1e3
            ),
            Self::ChangeTooSmall {
                rel_change,
                min_rel_change,
            } => write!(
                f,
                "{NOT}change {:.1} % below {:.1} %",
                rel_change * 100.0,
                min_rel_change * 100.0
            ),
            Self::Armed => write!(f, "{WAIT}disarm"),
            Self::ArmStateUnknown => write!(f, "{WAIT}the arming state"),
            Self::TooSoon { wait_s } => write!(f, "{WAIT}the write interval ({wait_s:.0} s)"),
            Self::WriteInProgress => write!(f, "{WAIT}the write's confirmation"),
            Self::SavingOriginal => write!(f, "{WAIT}the original value to be saved"),
            Self::AwaitingAnswer => write!(f, "{WAIT}your answer"),
            Self::WriteOff => write!(f, "{NOT}--write off"),
            Self::ShuttingDown => write!(f, "{NOT}shutting down"),
        }
    }
}

/// What the guard sees of the vehicle and of past writes.
#[derive(Debug, Clone, Copy)]
pub struct GuardInput<'a> {
    /// The pipeline's recommendation, if any.
    pub recommendation: Option<&'a Recommendation>,
    /// The vehicle's current value of the recommended parameter, if read.
    pub current: Option<f64>,
    /// The vehicle's EKF prediction interval from its parameters (s), if known.
    pub vehicle_dt_s: Option<f64>,
    /// Armed according to the last HEARTBEAT (None before the first).
    pub armed: Option<bool>,
    /// Writing while armed is allowed.
    pub allow_armed: bool,
    /// Parameters that may be written.
    pub allow_list: &'a [String],
    /// Why the recommended parameter is blocked, if it is.
    pub blocked: Option<&'a BlockReason>,
    /// When the last write started (µs, the caller's clock).
    pub last_write_us: Option<u64>,
    /// Now (µs, the caller's clock).
    pub now_us: u64,
}

/// A write the guard lets through.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Proposal {
    /// Parameter name.
    pub name: String,
    /// The vehicle's current value.
    pub old: f64,
    /// The value to write: the target, or one bounded step toward it.
    pub new: f64,
    /// The recommended value.
    pub target: f64,
}

/// One step from `old` toward `target`, changing the value by at most `max_factor`:
/// `clamp(target, old / max_factor, old · max_factor)` (`old` positive).
pub fn bounded_step(old: f64, target: f64, max_factor: f64) -> f64 {
    target.clamp(old / max_factor, old * max_factor)
}

/// The write decision for one recommendation. Checks run from the most fundamental to the most
/// transient, so the reason shown is the one to fix first.
pub fn decide(config: &GuardConfig, input: &GuardInput<'_>) -> Result<Proposal, WaitReason> {
    let rec = input.recommendation.ok_or(WaitReason::NoRecommendation)?;
    // A NaN σ is not converged either.
    let converged =
        rec.rel_std.partial_cmp(&config.max_rel_std) != Some(std::cmp::Ordering::Greater) && !rec.rel_std.is_nan();
    if !converged {
        return Err(WaitReason::NotConverged {
            rel_std: rec.rel_std,
            limit: config.max_rel_std,
        });
    }
    let name = rec.name.to_string();
    if !input.allow_list.iter().any(|n| n == rec.name) {
        return Err(WaitReason::NotAllowed { name });
    }
    if let Some(why) = input.blocked {
        return Err(WaitReason::Blocked { name, why: why.clone() });
    }
    let old = input
        .current
        .ok_or_else(|| WaitReason::CurrentUnknown { name: name.clone() })?;
    if !(old.is_finite() && old > 0.0) {
        return Err(WaitReason::CurrentUnusable { name, value: old });
    }
    if let Some(vehicle_dt_s) = input.vehicle_dt_s
        && let mismatch_s = (rec.dt_s - vehicle_dt_s).abs()
        && (mismatch_s.is_nan() || mismatch_s > config.max_dt_mismatch * vehicle_dt_s)
    {
        return Err(WaitReason::DtMismatch {
            recommendation_dt_s: rec.dt_s,
            vehicle_dt_s,
        });
    }
    let rel_change = (rec.value - old).abs() / old;
    if rel_change.is_nan() || rel_change <= config.min_rel_change {
        return Err(WaitReason::ChangeTooSmall {
            rel_change,
            min_rel_change: config.min_rel_change,
        });
    }
    match (input.armed, input.allow_armed) {
        (_, true) | (Some(false), false) => {}
        (Some(true), false) => return Err(WaitReason::Armed),
        (None, false) => return Err(WaitReason::ArmStateUnknown),
    }
    if let Some(last) = input.last_write_us {
        let since = input.now_us.saturating_sub(last);
        if since < config.min_interval_us {
            return Err(WaitReason::TooSoon {
                wait_s: (config.min_interval_us - since) as f64 * 1e-6,
            });
        }
    }
    Ok(Proposal {
        name,
        old,
        new: bounded_step(old, rec.value, config.max_factor),
        target: rec.value,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rec(value: f64) -> Recommendation {
        Recommendation::test_value(value)
    }

    /// A state in which every guard passes: disarmed, current 0.35, no earlier write.
    fn open<'a>(r: &'a Recommendation, allow: &'a [String]) -> GuardInput<'a> {
        GuardInput {
            recommendation: Some(r),
            current: Some(0.35),
            vehicle_dt_s: Some(0.0125),
            armed: Some(false),
            allow_armed: false,
            allow_list: allow,
            blocked: None,
            last_write_us: None,
            now_us: 100_000_000,
        }
    }

    fn allow() -> Vec<String> {
        vec!["EK3_ACC_P_NSE".to_string()]
    }

    #[test]
    fn all_guards_open_writes_the_target() {
        let (r, a) = (rec(0.5), allow());
        let p = decide(&GuardConfig::default(), &open(&r, &a)).unwrap();
        assert_eq!((p.old, p.new, p.target), (0.35, 0.5, 0.5));
    }

    #[test]
    fn no_recommendation_waits() {
        let (r, a) = (rec(0.5), allow());
        let input = GuardInput {
            recommendation: None,
            ..open(&r, &a)
        };
        assert_eq!(
            decide(&GuardConfig::default(), &input),
            Err(WaitReason::NoRecommendation)
        );
    }

    #[test]
    fn a_parameter_short_of_the_convergence_bound_is_not_written() {
        // The bound is on the parameter's own σ (5 % by default), not on every axis' S_v: an
        // axis that cannot set the parameter may be as uncertain as it likes.
        let a = allow();
        let strict = GuardConfig::default();
        assert_eq!(strict.max_rel_std, 0.05);
        for rel_std in [0.051, 0.125, f64::NAN] {
            let r = Recommendation {
                rel_std,
                s_v_rel_std_max: 0.01,
                ..rec(0.5)
            };
            assert!(
                matches!(decide(&strict, &open(&r, &a)), Err(WaitReason::NotConverged { .. })),
                "{rel_std}"
            );
        }
        let r = Recommendation {
            rel_std: 0.049,
            s_v_rel_std_max: 0.46,
            ..rec(0.5)
        };
        assert!(decide(&strict, &open(&r, &a)).is_ok());
        // A looser bound (up to the readiness rule) writes sooner.
        let loose = GuardConfig {
            max_rel_std: 0.125,
            ..GuardConfig::default()
        };
        let r = Recommendation {
            rel_std: 0.1,
            ..rec(0.5)
        };
        assert!(decide(&loose, &open(&r, &a)).is_ok());
        assert!(matches!(
            decide(&strict, &open(&r, &a)),
            Err(WaitReason::NotConverged { .. })
        ));
        assert!(
            GuardConfig {
                max_rel_std: 0.2,
                ..GuardConfig::default()
            }
            .check()
            .is_err()
        );
        assert_eq!(
            WaitReason::NotConverged {
                rel_std: 0.06,
                limit: 0.05
            }
            .to_string(),
            "waiting for: convergence (±6.0 % of ±5.0 %)"
        );
    }

    #[test]
    fn parameter_off_the_allow_list_is_never_written() {
        let r = Recommendation {
            name: "EK3_GYRO_P_NSE",
            ..rec(0.5)
        };
        let a = allow();
        assert!(matches!(
            decide(&GuardConfig::default(), &open(&r, &a)),
            Err(WaitReason::NotAllowed { name }) if name == "EK3_GYRO_P_NSE"
        ));
        let empty: Vec<String> = Vec::new();
        assert!(matches!(
            decide(&GuardConfig::default(), &open(&rec(0.5), &empty)),
            Err(WaitReason::NotAllowed { .. })
        ));
    }

    #[test]
    fn blocked_parameter_is_not_written() {
        let (r, a) = (rec(0.5), allow());
        let why = BlockReason::ChangedElsewhere {
            expected: 0.35,
            seen: 0.2,
        };
        let input = GuardInput {
            blocked: Some(&why),
            ..open(&r, &a)
        };
        assert!(matches!(
            decide(&GuardConfig::default(), &input),
            Err(WaitReason::Blocked {
                why: BlockReason::ChangedElsewhere { .. },
                ..
            })
        ));
    }

    #[test]
    fn unknown_or_unusable_current_value_waits() {
        let (r, a) = (rec(0.5), allow());
        let unknown = GuardInput {
            current: None,
            ..open(&r, &a)
        };
        assert!(matches!(
            decide(&GuardConfig::default(), &unknown),
            Err(WaitReason::CurrentUnknown { .. })
        ));
        for bad in [0.0, -0.1, f64::NAN] {
            let input = GuardInput {
                current: Some(bad),
                ..open(&r, &a)
            };
            assert!(matches!(
                decide(&GuardConfig::default(), &input),
                Err(WaitReason::CurrentUnusable { .. })
            ));
        }
    }

    #[test]
    fn recommendation_for_another_dt_is_not_written() {
        // computed for 12 ms while the vehicle predicts every 12.5 ms (400 Hz)
        let r = Recommendation {
            dt_s: 0.012,
            ..rec(0.5)
        };
        let a = allow();
        assert!(matches!(
            decide(&GuardConfig::default(), &open(&r, &a)),
            Err(WaitReason::DtMismatch { .. })
        ));
    }

    #[test]
    fn small_change_is_not_written() {
        let a = allow();
        // 0.37 vs 0.35: 5.7 % < 10 %
        let r = rec(0.37);
        assert!(matches!(
            decide(&GuardConfig::default(), &open(&r, &a)),
            Err(WaitReason::ChangeTooSmall { rel_change, .. }) if (rel_change - 0.02 / 0.35).abs() < 1e-12
        ));
        // 0.40 vs 0.35: 14 % > 10 %
        assert!(decide(&GuardConfig::default(), &open(&rec(0.40), &a)).is_ok());
    }

    #[test]
    fn armed_vehicle_is_not_written_unless_allowed() {
        let (r, a) = (rec(0.5), allow());
        let armed = GuardInput {
            armed: Some(true),
            ..open(&r, &a)
        };
        assert_eq!(decide(&GuardConfig::default(), &armed), Err(WaitReason::Armed));
        let unknown = GuardInput { armed: None, ..armed };
        assert_eq!(
            decide(&GuardConfig::default(), &unknown),
            Err(WaitReason::ArmStateUnknown)
        );
        let allowed = GuardInput {
            allow_armed: true,
            ..armed
        };
        assert!(decide(&GuardConfig::default(), &allowed).is_ok());
    }

    #[test]
    fn writes_closer_than_the_interval_wait() {
        let (r, a) = (rec(0.5), allow());
        let cfg = GuardConfig::default();
        let recent = GuardInput {
            last_write_us: Some(100_000_000 - 10_000_000),
            ..open(&r, &a)
        };
        assert!(matches!(
            decide(&cfg, &recent),
            Err(WaitReason::TooSoon { wait_s }) if (wait_s - 20.0).abs() < 1e-9
        ));
        let old_enough = GuardInput {
            last_write_us: Some(100_000_000 - 30_000_000),
            ..recent
        };
        assert!(decide(&cfg, &old_enough).is_ok());
    }

    #[test]
    fn one_write_changes_the_value_by_at_most_the_factor() {
        let a = allow();
        let cfg = GuardConfig::default();
        // up: 0.35 → target 0.9 is stepped to 0.7
        let up = decide(&cfg, &open(&rec(0.9), &a)).unwrap();
        assert!((up.new - 0.7).abs() < 1e-12 && up.target == 0.9);
        // down: 0.35 → target 0.1 is stepped to 0.175
        let down = decide(&cfg, &open(&rec(0.1), &a)).unwrap();
        assert!((down.new - 0.175).abs() < 1e-12);
        // a factor of 1.5 steps to 0.525
        let cfg15 = GuardConfig { max_factor: 1.5, ..cfg };
        assert!((decide(&cfg15, &open(&rec(0.9), &a)).unwrap().new - 0.525).abs() < 1e-12);
    }

    #[test]
    fn reasons_serialize_snake_case_and_read_on_the_status_line() {
        let json = serde_json::to_string(&WaitReason::TooSoon { wait_s: 3.0 }).unwrap();
        assert_eq!(json, r#"{"reason":"too_soon","wait_s":3.0}"#);
        assert_eq!(WaitReason::Armed.to_string(), "waiting for: disarm");
        let blocked = WaitReason::Blocked {
            name: "EK3_ACC_P_NSE".into(),
            why: BlockReason::ChangedElsewhere {
                expected: 0.35,
                seen: 0.2,
            },
        };
        assert_eq!(
            blocked.to_string(),
            "not writing: EK3_ACC_P_NSE not again (changed elsewhere to 0.2)"
        );
        let v: serde_json::Value = serde_json::to_value(&blocked).unwrap();
        assert_eq!(v["reason"], "blocked");
        assert_eq!(v["why"], "changed_elsewhere");
    }

    #[test]
    fn bad_thresholds_are_refused() {
        let cfg = GuardConfig {
            max_factor: 1.0,
            ..GuardConfig::default()
        };
        assert!(cfg.check().unwrap_err().contains("max_factor"));
        assert!(GuardConfig::default().check().is_ok());
    }
}
