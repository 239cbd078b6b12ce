//! Why data did not reach the estimator: typed reasons, counted by the assembler and the
//! pipeline and serialised under the names the summaries use (`duplicate`, `corrupt_bad_crc`,
//! `rejected_no_fix`, `feedback_gap`, …).

use std::fmt;

use serde::{Serialize, Serializer};

use crate::ingest::decode::Reject;
use crate::tlog::TlogSkip;

/// Why the chain of epochs was broken.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RestartReason {
    /// The feedback interval was longer than `max_gap_s`.
    FeedbackGap,
    /// A stream's clock jumped back by more than the reorder window, to a time past boot.
    TimeBackwards,
    /// A stream's clock jumped back to near zero: the vehicle rebooted.
    Reboot,
    /// IMU samples were missing for part of an interval.
    ImuGap,
    /// No attitude close enough in time for part of an interval.
    StaleAttitude,
    /// The feedback source changed to a better one.
    SourceSwitch,
    /// The estimator refused an epoch.
    EstimatorError,
}

impl RestartReason {
    /// The name used in summaries and logs.
    pub fn as_str(self) -> &'static str {
        match self {
            RestartReason::FeedbackGap => "feedback_gap",
            RestartReason::TimeBackwards => "time_backwards",
            RestartReason::Reboot => "reboot",
            RestartReason::ImuGap => "imu_gap",
            RestartReason::StaleAttitude => "stale_attitude",
            RestartReason::SourceSwitch => "source_switch",
            RestartReason::EstimatorError => "estimator_error",
        }
    }
}

impl fmt::Display for RestartReason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Why a message (or a frame of a log) was not used.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum SkipReason {
    /// The same time as the newest event of its stream.
    Duplicate,
    /// Arrived after its time had already been released from the reorder queue.
    Late,
    /// An attitude sample the track refused (not a unit quaternion).
    InvalidAttitude,
    /// A feedback position that could not be put on the local tangent plane.
    BadPosition,
    /// A feedback sample with no usable row.
    NoFeedbackRows,
    /// Part of an interval discarded when the chain broke, counted under the break's reason.
    Broken(RestartReason),
    /// Bytes of a log that did not make a record.
    Corrupt(TlogSkip),
    /// A message the decoder refused.
    Rejected(Reject),
    /// Vehicle data from a system id other than the vehicle's.
    OtherSystem,
}

impl SkipReason {
    /// The name used in summaries (`corrupt_bad_crc`, `rejected_no_fix`, `imu_gap`, …).
    pub fn name(self) -> String {
        match self {
            SkipReason::Duplicate => "duplicate".into(),
            SkipReason::Late => "late".into(),
            SkipReason::InvalidAttitude => "invalid_attitude".into(),
            SkipReason::BadPosition => "bad_position".into(),
            SkipReason::NoFeedbackRows => "no_feedback_rows".into(),
            SkipReason::Broken(r) => r.as_str().into(),
            SkipReason::Corrupt(k) => format!("corrupt_{}", k.as_str()),
            SkipReason::Rejected(r) => format!("rejected_{}", r.as_str()),
            SkipReason::OtherSystem => "other_system".into(),
        }
    }
}

impl fmt::Display for SkipReason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.name())
    }
}

/// Serialised as its [`SkipReason::name`], so it can key a JSON object.
impl Serialize for SkipReason {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_match_the_serde_names_of_the_inner_enums() {
        // The summaries' keys were built from the inner enums' serde names; the typed names must
        // give the same strings.
        for k in [TlogSkip::BadCrc, TlogSkip::InvalidPayload, TlogSkip::UnknownMessage] {
            let serde_name = serde_json::to_value(k).unwrap();
            assert_eq!(
                SkipReason::Corrupt(k).name(),
                format!("corrupt_{}", serde_name.as_str().unwrap())
            );
        }
        for r in [Reject::NoFix, Reject::UnixTime, Reject::NonFinite] {
            let serde_name = serde_json::to_value(r).unwrap();
            assert_eq!(
                SkipReason::Rejected(r).name(),
                format!("rejected_{}", serde_name.as_str().unwrap())
            );
        }
        for r in [RestartReason::FeedbackGap, RestartReason::Reboot] {
            assert_eq!(serde_json::to_value(r).unwrap(), r.as_str());
        }
        let m: std::collections::BTreeMap<SkipReason, u64> = [(SkipReason::Broken(RestartReason::ImuGap), 3)].into();
        assert_eq!(serde_json::to_string(&m).unwrap(), r#"{"imu_gap":3}"#);
    }
}
