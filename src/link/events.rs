//! What the sans-IO link state machines ([`crate::link::session::Session`],
//! [`crate::link::state_file::RevertSession`]) ask the driver to do, and the events they report.

use mavlink::dialects::ardupilotmega::MavMessage;
use serde::Serialize;

use crate::link::param_write::WriteFailure;
use crate::link::write_guard::WaitReason;
use crate::params::Autopilot;

/// What the driver must do.
#[derive(Debug, Clone, PartialEq)]
pub enum SessionAction {
    /// Send this message (in order, never raced against another send).
    Send(MavMessage),
    /// Report this event (one JSONL line each with `--log`).
    Event(SessionEvent),
    /// Ask the user whether to write `name` = `new` (now `old`); answer with
    /// [`crate::link::session::Session::on_user_answer`].
    Ask {
        /// Parameter.
        name: String,
        /// Current value.
        old: f64,
        /// Value to write.
        new: f64,
    },
    /// Save `name` = `value` as the vehicle's original in the state file, atomically, then call
    /// [`crate::link::session::Session::on_save_result`]; nothing is written before that.
    SaveOriginal {
        /// Parameter.
        name: String,
        /// The vehicle's value before vrwcal's first write.
        value: f64,
    },
    /// The link went quiet (no HEARTBEAT for the link timeout): the driver logs it; the pipeline
    /// waits for the next messages (it never looks at the wall clock).
    LinkQuiet,
    /// The vehicle's autopilot, learned from its HEARTBEAT: the driver picks the embedded config.
    Autopilot(Autopilot),
}

/// Something worth a log line (serde: `{"event": "link_lost", ...}`).
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum SessionEvent {
    /// The target's first HEARTBEAT.
    VehicleFound {
        /// System id.
        system_id: u8,
        /// Component id.
        component_id: u8,
        /// Autopilot.
        autopilot: Autopilot,
    },
    /// No HEARTBEAT for the link timeout.
    LinkLost {
        /// Time since the last HEARTBEAT (s).
        silent_s: f64,
    },
    /// HEARTBEATs are back.
    LinkBack {
        /// How long the link was lost (s).
        lost_s: f64,
    },
    /// The vehicle's boot time went back.
    Reboot {
        /// Boot time before (ms).
        boot_ms_before: u64,
        /// Boot time after (ms).
        boot_ms_after: u64,
    },
    /// The arming state changed (or was first seen).
    Armed {
        /// Armed now.
        armed: bool,
    },
    /// A parameter was read.
    ParamRead {
        /// Name.
        name: String,
        /// Value.
        value: f64,
    },
    /// A parameter got no answer.
    ParamMissing {
        /// Name.
        name: String,
        /// Without it writing is off.
        required: bool,
    },
    /// Writing is off for the rest of the run.
    WritingDisabled {
        /// Why, and what to do.
        why: String,
    },
    /// SET_MESSAGE_INTERVAL accepted.
    StreamAccepted {
        /// Message.
        message: &'static str,
        /// Rate (Hz).
        rate_hz: f64,
    },
    /// A stream request refused or unanswered.
    StreamRefused {
        /// Message.
        message: &'static str,
        /// COMMAND_ACK result, `no_ack`, or why no fallback exists.
        result: String,
    },
    /// Warning: SET_MESSAGE_INTERVAL unsupported, asked with REQUEST_DATA_STREAM instead.
    StreamFallback {
        /// Message.
        message: &'static str,
        /// The stream group asked for.
        stream: String,
        /// Rate (Hz).
        rate_hz: f64,
    },
    /// The autopilot's stream cap is below 4 × the accelerometer filter cutoff.
    ImuRateLimited {
        /// 4 × cutoff (Hz).
        wanted_hz: f64,
        /// The cap (Hz).
        cap_hz: f64,
    },
    /// A measured rate changed by more than 20 % (or was measured first).
    RateChange {
        /// Message measured.
        message: &'static str,
        /// Previous measurement (Hz).
        from_hz: Option<f64>,
        /// This measurement (Hz).
        to_hz: f64,
    },
    /// The link cannot carry the streams asked for: they are asked for again at rates that fit.
    LinkLimited {
        /// The bytes per second the link was measured to carry.
        capacity_bytes_per_s: f64,
        /// IMU rate asked for now (Hz).
        imu_hz: f64,
        /// Attitude rate asked for now (Hz).
        attitude_hz: f64,
        /// GPS rate asked for now (Hz).
        gps_hz: f64,
    },
    /// A rate fell (or stays) below the request and was asked for again; sent when the interval
    /// between re-requests changes (it doubles while the rate stays low), not at every one.
    RateRerequest {
        /// Message.
        message: &'static str,
        /// Requested (Hz).
        requested_hz: f64,
        /// Measured (Hz).
        measured_hz: f64,
        /// Seconds until the next re-request if the rate stays low.
        next_in_s: f64,
    },
    /// A rate that was below the request is back.
    RateRestored {
        /// Message.
        message: &'static str,
        /// Measured (Hz).
        measured_hz: f64,
        /// Re-requests it took (in this run).
        rerequests: u32,
    },
    /// The user was asked.
    WriteAsked {
        /// Parameter.
        name: String,
        /// Current value.
        old: f64,
        /// Proposed value.
        new: f64,
    },
    /// The user said no.
    WriteDeclined {
        /// Parameter.
        name: String,
        /// Proposed value.
        new: f64,
    },
    /// A PARAM_SET was sent.
    WriteAttempted {
        /// Parameter.
        name: String,
        /// Value before.
        old: f64,
        /// Value sent.
        new: f64,
        /// Try number (1-based).
        attempt: u32,
    },
    /// The vehicle echoed the value.
    WriteConfirmed {
        /// Parameter.
        name: String,
        /// Value before.
        old: f64,
        /// Value now.
        new: f64,
        /// PARAM_SETs sent.
        tries: u32,
    },
    /// The write was refused or not confirmed; the parameter is not written again in this run.
    WriteRefused {
        /// Parameter.
        name: String,
        /// Value before.
        old: f64,
        /// Value sent.
        new: f64,
        /// PARAM_SETs sent.
        tries: u32,
        /// What happened.
        why: WriteFailure,
    },
    /// The parameter was changed by someone else; it is not written again in this run.
    ParamChangedElsewhere {
        /// Parameter.
        name: String,
        /// The value known here.
        expected: f64,
        /// The value the vehicle reported.
        seen: f64,
    },
}

/// The link's phase.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum LinkPhase {
    /// No target HEARTBEAT yet.
    Searching,
    /// HEARTBEATs arrive.
    Connected,
    /// No HEARTBEAT for the link timeout.
    Lost,
}

/// The link state for the status line: phase, and why the next write waits (`None`: nothing
/// stops it, it happens at the next tick).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LinkState {
    /// Searching, connected or lost.
    pub phase: LinkPhase,
    /// Why the next write waits.
    pub waiting: Option<WaitReason>,
}

impl std::fmt::Display for LinkState {
    /// `connected, waiting for: disarm` / `lost` / `searching` / `connected, ready to write`.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let phase = match self.phase {
            LinkPhase::Searching => "searching",
            LinkPhase::Connected => "connected",
            LinkPhase::Lost => "lost",
        };
        match (&self.waiting, self.phase) {
            (_, LinkPhase::Searching | LinkPhase::Lost) => write!(f, "{phase}"),
            (Some(w), _) => write!(f, "{phase}, {w}"),
            (None, _) => write!(f, "{phase}, ready to write"),
        }
    }
}

/// One write, as the summary lists it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct WriteRecord {
    /// Parameter.
    pub name: String,
    /// Value before.
    pub old: f64,
    /// Value sent.
    pub new: f64,
    /// PARAM_SETs sent.
    pub tries: u32,
    /// The vehicle echoed it.
    pub confirmed: bool,
    /// Why not, when not.
    pub why_not: Option<WriteFailure>,
}
