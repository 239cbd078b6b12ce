//! The live MAVLink link to a vehicle, sans-IO: state machines that take received messages, a
//! monotonic time `now_us` (µs, handed in by the caller) and the pipeline's recommendation, and
//! return the messages to send and the events to report. No tokio, no clock, no socket here: the
//! async driver owns those and only feeds these machines (rust-mavlink's sans-IO `FrameDecoder`,
//! mini-redis's `Frame::parse` kept apart from I/O).
//!
//! # Layout
//! - [`session`]: the whole calibrator session (discovery, own HEARTBEAT, link liveness, reboot
//!   detection, write-back) composed of the machines below; [`Session`] is what a driver runs.
//! - [`param_read`]: reading named parameters with PARAM_REQUEST_READ, retried, and what a missing
//!   one means for writing.
//! - [`capacity`]: the link's received byte rate and RADIO_STATUS, and the stream rates that fit it.
//! - [`streams`]: asking for the messages the estimator needs at set rates
//!   (MAV_CMD_SET_MESSAGE_INTERVAL, REQUEST_DATA_STREAM fallback) and checking the rates received.
//! - [`write_guard`]: the pure decision whether a recommended value may be written now, and why not.
//! - [`param_write`]: one confirmed PARAM_SET (matched echo, 3 tries, refusals).
//! - [`state_file`]: the original values saved before the first write (atomic JSON file) and
//!   [`RevertSession`], which restores them.
//!
//! - [`timesync`]: answering TIMESYNC requests (what paces a lockstep simulated vehicle).
//! - [`recorder`]: `run --tlog`, the pipeline's input recorded for an identical replay.
//!
//! - [`connection`]: opening a link (address forms, our ids, signing checked and counted).
//! - [`driver`]: the tokio driver of `run` and `revert` (the only async code).
//! - [`fake_vehicle`]: a simulated ArduCopter for tests and `vrwcal demo`.
//!
//! MAVLink types come from `mavlink::dialects::ardupilotmega` (it includes `common.xml`).
//!
//! # Driving a session
//! One task owns `recv`; for every message: `pipeline.push_message(..)` and
//! [`Session::on_message`]. Every ~100 ms (and when the estimate changes):
//! [`Session::on_tick`] with `pipeline.summary().recommendation`. Then carry out the actions in
//! order: `Send` with [`Session::own_header`] (one sender, never raced), `Event` to the log,
//! `SaveOriginal` → [`state_file::save_atomic`] → [`Session::on_save_result`], `Ask` → the
//! terminal → [`Session::on_user_answer`], `LinkQuiet` → nothing for the pipeline (its input's own times tell the gap), `Autopilot` → the
//! embedded configuration. At the end: [`Session::on_shutdown`], keep feeding until
//! [`Session::is_finished`] (at most the write's remaining tries, ~3 s) or call it again to
//! abandon; then [`Session::report`].

pub mod capacity;
pub mod connection;
pub mod driver;
pub mod event_log;
pub mod events;
pub mod fake_vehicle;
pub mod param_read;
pub mod param_write;
pub mod recommendation_history;
pub mod recorder;
pub mod run_figure;
pub mod session;
pub mod state_file;
pub mod status_line;
pub mod streams;
pub mod timesync;
pub mod vehicle;
pub mod write_guard;

pub use session::{
    LinkConfigError, LinkPhase, LinkState, Session, SessionAction, SessionConfig, SessionEvent, SessionReport,
    WriteMode,
};
pub use state_file::{RevertSession, SavedParams};
pub use streams::StreamRates;
pub use write_guard::{GuardConfig, Recommendation, WaitReason};

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::types::CharArray;

/// A MAVLink parameter id (16 bytes, NUL-padded, not NUL-terminated when exactly 16 long) from a
/// parameter name. Names longer than 16 bytes are cut, as every ground station does.
pub fn param_id(name: &str) -> CharArray<16> {
    CharArray::from(name)
}

/// The parameter name in a MAVLink parameter id: the bytes before the first NUL (all 16 when there
/// is none); bytes that are not UTF-8 are replaced, so such a name never matches ours.
pub fn param_name(id: &CharArray<16>) -> String {
    let bytes: &[u8; 16] = id;
    let len = bytes.iter().position(|&b| b == 0).unwrap_or(16);
    String::from_utf8_lossy(&bytes[..len]).into_owned()
}

/// True when `echoed` is the value `sent` after a float32 round trip: both are rounded to f32 and
/// compared within two units in the last place (0.12 goes out as 0.119999997 and may come back
/// re-rounded by the autopilot's own arithmetic).
pub fn same_f32(sent: f64, echoed: f64) -> bool {
    let (a, b) = (sent as f32, echoed as f32);
    if a == b {
        return true;
    }
    let scale = a.abs().max(b.abs()).max(f32::MIN_POSITIVE);
    ((a - b).abs() / scale) <= 2.0 * f32::EPSILON
}

/// The MAVLink message id of a message, for tables keyed by id.
pub fn message_id(msg: &MavMessage) -> u32 {
    mavlink::Message::message_id(msg)
}

#[cfg(test)]
pub(crate) mod test_support {
    //! Scripted vehicle messages for the machines' unit tests.
    use mavlink::MavHeader;
    use mavlink::dialects::ardupilotmega::*;

    /// A header from system `sys`, component `comp`.
    pub fn hdr(sys: u32, comp: u8) -> MavHeader {
        MavHeader {
            system_id: sys,
            component_id: comp,
            sequence: 0,
        }
    }

    /// A PARAM_VALUE as ArduPilot sends it after a PARAM_SET (param_index 65535).
    pub fn param_value(name: &str, value: f32) -> MavMessage {
        MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
            param_value: value,
            param_count: 1200,
            param_index: 65535,
            param_id: super::param_id(name),
            param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
        })
    }

    /// An autopilot HEARTBEAT, armed or not.
    pub fn heartbeat(autopilot: MavAutopilot, armed: bool) -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot,
            base_mode: if armed {
                MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED | MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            } else {
                MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            },
            system_status: MavState::MAV_STATE_STANDBY,
            mavlink_version: 3,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sixteen_char_names_round_trip_without_nul() {
        let id = param_id("EKF2_GPS_V_NOISE");
        assert_eq!(id.len(), 16);
        assert!(id.iter().all(|&b| b != 0));
        assert_eq!(param_name(&id), "EKF2_GPS_V_NOISE");
        let short = param_id("EK3_ACC_P_NSE");
        assert_eq!(&short[13..], &[0, 0, 0]);
        assert_eq!(param_name(&short), "EK3_ACC_P_NSE");
    }

    #[test]
    fn float32_echo_of_0_12_matches_but_0_13_does_not() {
        let echoed = f64::from(0.12_f32); // 0.11999999731779099
        assert!(echoed != 0.12 && same_f32(0.12, echoed));
        assert!(!same_f32(0.12, 0.13));
        assert!(!same_f32(0.35, 0.3501));
        assert!(same_f32(0.35, f64::from(0.35_f32)));
    }
}
