//! The whole calibrator session as one sans-IO state machine: messages, ticks and the user's
//! answers in, [`SessionAction`]s out.
//!
//! What it does (issue 8, items 2, 4, 6, 7):
//! - sends its own HEARTBEAT (MAV_TYPE_GCS by default) at 1 Hz from `own_system_id` /
//!   `own_component_id`;
//! - takes as target the first HEARTBEAT whose `autopilot` is ArduPilotMega or PX4 (or only the
//!   configured one) and learns the autopilot from it ([`SessionAction::Autopilot`]); armed is
//!   base_mode's MAV_MODE_FLAG_SAFETY_ARMED;
//! - reads the parameters it needs ([`param_read`]), then asks for the
//!   streams ([`streams`](super::streams));
//! - link lost when no HEARTBEAT from the target for `link_timeout_us`: [`SessionAction::LinkQuiet`]
//!   once (the driver flushes the pipeline), no write starts; it comes back by itself with the
//!   next HEARTBEAT and keeps everything learned. A write already in flight keeps its tries and
//!   ends with an outcome like any other; unanswered parameter reads and stream requests wait
//!   for the link instead of timing out;
//! - a reboot (the vehicle's boot time going back by more than [`REBOOT_BACKSTEP_MS`] in
//!   SYSTEM_TIME / ATTITUDE / ATTITUDE_QUATERNION) is reported and the streams asked for again;
//! - write-back: [`write_guard::decide`] on every tick; in `Auto` mode a proposal becomes
//!   [`SessionAction::SaveOriginal`] (before the first write of a parameter for this vehicle; the
//!   driver answers with [`Session::on_save_result`]) and then a confirmed PARAM_SET
//!   ([`param_write`](super::param_write)); in `Ask` mode a [`SessionAction::Ask`] first;
//! - a PARAM_VALUE showing a value nobody here wrote stops writing that parameter for the run.

use std::collections::BTreeMap;

use mavlink::MavHeader;
use mavlink::dialects::ardupilotmega::{HEARTBEAT_DATA, MavAutopilot, MavMessage, MavModeFlag, MavState, MavType};
use serde::{Deserialize, Serialize};

use crate::link::capacity::{self, LinkCapacity, LinkMeter, Window};
use crate::link::param_read::accel_cutoff_param;
use crate::link::param_read::{self, ParamReader, ReadConfig, vehicle_prediction_dt_s, writing_blocker};
use crate::link::param_write::{ParamWrite, WriteConfig, WriteFailure, WriteOutcome};
use crate::link::state_file::{SavedParams, VehicleKey};
use crate::link::streams::{StreamRates, StreamStatus, Streams, vehicle_time_us};
use crate::link::write_guard::{self, BlockReason, GuardConfig, GuardInput, Proposal, Recommendation, WaitReason};
use crate::link::{param_name, same_f32};
use crate::params::Autopilot;

/// A boot time going back by more than this (ms) is a reboot, not reordering.
pub const REBOOT_BACKSTEP_MS: u64 = 2_000;
/// After a write ends, PARAM_VALUEs with its old or new value are late echoes, not someone else's
/// change, for this long (µs).
pub const SETTLE_US: u64 = 3_000_000;
/// Own HEARTBEAT period (µs).
pub const HEARTBEAT_PERIOD_US: u64 = 1_000_000;
/// Parameter reads and stream commands count their timeouts only while the target's last
/// HEARTBEAT is younger than this (µs): a vehicle that went silent has not refused anything, and
/// the link timeout (seconds) would come too late to tell.
pub const FRESH_HEARTBEAT_US: u64 = 1_500_000;

/// Whether and how recommendations are written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WriteMode {
    /// Only report (default).
    #[default]
    Off,
    /// Ask before each write ([`SessionAction::Ask`], answered by [`Session::on_user_answer`]).
    Ask,
    /// Write by itself.
    Auto,
}

/// Everything a session needs, decided before the link opens.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionConfig {
    /// Our system id (default 255). ≤ 255 by type: the crate sets a non-standard flag above.
    /// The driver sends with [`Session::own_header`].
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

/// What the driver must do.
#[derive(Debug, Clone, PartialEq)]
pub enum SessionAction {
    /// Send this message (in order, never raced against another send).
    Send(MavMessage),
    /// Report this event (one JSONL line each with `--log`).
    Event(SessionEvent),
    /// Ask the user whether to write `name` = `new` (now `old`); answer with
    /// [`Session::on_user_answer`].
    Ask {
        /// Parameter.
        name: String,
        /// Current value.
        old: f64,
        /// Value to write.
        new: f64,
    },
    /// Save `name` = `value` as the vehicle's original in the state file, atomically, then call
    /// [`Session::on_save_result`]; nothing is written before that.
    SaveOriginal {
        /// Parameter.
        name: String,
        /// The vehicle's value before vrwcal's first write.
        value: f64,
    },
    /// The link went quiet: the driver calls `pipeline.flush()`.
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

/// The target vehicle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct VehicleInfo {
    /// System id.
    pub system_id: u8,
    /// Component id.
    pub component_id: u8,
    /// Autopilot.
    pub autopilot: Autopilot,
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

/// A parameter that is not written again in this run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Refusal {
    /// Parameter.
    pub name: String,
    /// Why.
    #[serde(flatten)]
    pub why: BlockReason,
}

/// What the session learned and did (serde, for the final summary).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SessionReport {
    /// The target, once found.
    pub vehicle: Option<VehicleInfo>,
    /// Link phase and why the next write waits.
    pub link: LinkState,
    /// Armed at the last HEARTBEAT.
    pub armed: Option<bool>,
    /// The streams: requested and measured rates.
    pub rates: Vec<StreamStatus>,
    /// Vehicle parameters read (latest values).
    pub vehicle_params: BTreeMap<String, f64>,
    /// Parameters that got no answer.
    pub missing_params: Vec<String>,
    /// Why writing is off for the run, if it is.
    pub writing_disabled: Option<String>,
    /// Every write.
    pub writes: Vec<WriteRecord>,
    /// Parameters not written again in this run, and why.
    pub refusals: Vec<Refusal>,
    /// Link losses.
    pub link_losses: u32,
    /// Reboots seen.
    pub reboots: u32,
    /// Events emitted.
    pub events: u64,
    /// Ticks on which the guard let a write through, or would have but for `--write off`/`ask`
    /// or the vehicle being armed: how long a value stood ready to be written.
    pub write_ready_ticks: u64,
    /// What the link carries and what follows from it.
    pub link_capacity: LinkCapacity,
}

#[derive(Debug, Clone)]
struct InFlight {
    write: ParamWrite,
}

/// The calibrator session (see the module doc).
#[derive(Debug, Clone)]
pub struct Session {
    config: SessionConfig,
    vehicle: Option<VehicleInfo>,
    phase: LinkPhase,
    last_heartbeat_us: u64,
    armed: Option<bool>,
    last_own_heartbeat_us: Option<u64>,
    boot_ms: Option<u64>,
    reader: Option<ParamReader>,
    params_done: bool,
    params: BTreeMap<String, f64>,
    missing: Vec<String>,
    writing_disabled: Option<String>,
    streams: Option<Streams>,
    in_flight: Option<InFlight>,
    pending_save: Option<Proposal>,
    pending_ask: Option<Proposal>,
    blocked: BTreeMap<String, BlockReason>,
    last_write_us: Option<u64>,
    settling: BTreeMap<String, (f64, f64, u64)>,
    writes: Vec<WriteRecord>,
    waiting: Option<WaitReason>,
    shutting_down: bool,
    finished: bool,
    link_losses: u32,
    reboots: u32,
    events: u64,
    write_ready_ticks: u64,
    /// Bytes and sequence gaps of the vehicle's frames per window of vehicle time.
    meter: LinkMeter,
    /// What the link was found to carry and the rates fitted to it.
    capacity: LinkCapacity,
    /// Consecutive windows in which the link did not carry the streams.
    short_windows: u32,
}

fn autopilot_of(a: MavAutopilot) -> Option<Autopilot> {
    match a {
        MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA => Some(Autopilot::Ardupilot),
        MavAutopilot::MAV_AUTOPILOT_PX4 => Some(Autopilot::Px4),
        _ => None,
    }
}

impl Session {
    /// A session that has seen nothing yet.
    pub fn new(config: SessionConfig) -> Self {
        Self {
            config,
            vehicle: None,
            phase: LinkPhase::Searching,
            last_heartbeat_us: 0,
            armed: None,
            last_own_heartbeat_us: None,
            boot_ms: None,
            reader: None,
            params_done: false,
            params: BTreeMap::new(),
            missing: Vec::new(),
            writing_disabled: None,
            streams: None,
            in_flight: None,
            pending_save: None,
            pending_ask: None,
            blocked: BTreeMap::new(),
            last_write_us: None,
            settling: BTreeMap::new(),
            writes: Vec::new(),
            waiting: Some(WaitReason::NoVehicle),
            shutting_down: false,
            finished: false,
            link_losses: 0,
            reboots: 0,
            events: 0,
            write_ready_ticks: 0,
            meter: LinkMeter::default(),
            capacity: LinkCapacity::default(),
            short_windows: 0,
        }
    }

    /// A closed window of the link meter: records what arrived, and when the link cannot carry
    /// the streams asked for, asks for rates that fit it ([`capacity`]). Rates are only lowered:
    /// a link that carried less once is not trusted with more in the same run.
    fn on_link_window(&mut self, window: Window, out: &mut Vec<SessionAction>) {
        let Some(streams) = &mut self.streams else { return };
        // Sizes as received; a stream that did not arrive at all is budgeted at its full frame.
        let frame = |id: u32| -> f64 {
            window
                .frame_bytes
                .get(&id)
                .copied()
                .unwrap_or_else(|| capacity::full_frame_bytes(id))
        };
        let requested = streams.requested();
        let requested_ids: Vec<u32> = requested.iter().map(|(id, _)| *id).collect();
        let other_bps: f64 = window
            .by_message_bps
            .iter()
            .filter(|(id, _)| !requested_ids.contains(id))
            .map(|(_, bps)| bps)
            .sum();
        let needed_bps = other_bps + requested.iter().map(|(id, hz)| hz * frame(*id)).sum::<f64>();
        self.capacity.received_bytes_per_s = Some(window.received_bps);
        self.capacity.needed_bytes_per_s = Some(needed_bps);
        self.capacity.lost_fraction = Some(window.lost_fraction());
        self.capacity.radio = self.meter.radio();
        let Some(cap_bps) = capacity::saturated_capacity(&window, needed_bps, self.meter.radio()) else {
            self.short_windows = 0;
            return;
        };
        // A burst of loss (a receiver descheduled for a moment) spoils one window; a slow link
        // spoils every one.
        self.short_windows += 1;
        if self.short_windows < capacity::SATURATED_WINDOWS {
            return;
        }
        let wanted = streams.estimator_rates();
        let imu_id = requested_ids
            .iter()
            .copied()
            .find(|id| matches!(id, 27 | 105))
            .unwrap_or(27);
        let bytes = [frame(imu_id), frame(31).max(frame(30)), frame(24)];
        let budget_bps = capacity::MARGIN * cap_bps - other_bps;
        let fitted = capacity::fit_rates(wanted, bytes, budget_bps);
        if fitted == wanted {
            return;
        }
        let autopilot = self.vehicle.map_or(Autopilot::Ardupilot, |v| v.autopilot);
        let cutoff_hz = self
            .params
            .get(accel_cutoff_param(autopilot))
            .copied()
            .filter(|c| c.is_finite() && *c > 0.0)
            .unwrap_or(20.0);
        let original = *self.capacity.wanted.get_or_insert(wanted);
        let (factor, notes) = capacity::consequences(cap_bps, original, fitted, cutoff_hz);
        streams.refit(fitted);
        // The new rates get their own windows before any further fit.
        self.short_windows = 0;
        self.capacity.saturated = true;
        self.capacity.capacity_bytes_per_s = Some(cap_bps);
        self.capacity.fitted = Some(fitted);
        self.capacity.imu_variance_factor = Some(factor);
        self.capacity.notes = notes;
        self.emit(
            out,
            SessionEvent::LinkLimited {
                capacity_bytes_per_s: cap_bps,
                imu_hz: fitted.imu_hz,
                attitude_hz: fitted.attitude_hz,
                gps_hz: fitted.gps_hz,
            },
        );
    }

    fn emit(&mut self, out: &mut Vec<SessionAction>, event: SessionEvent) {
        self.events += 1;
        out.push(SessionAction::Event(event));
    }

    fn emit_all(&mut self, out: &mut Vec<SessionAction>, events: Vec<SessionEvent>) {
        for e in events {
            self.emit(out, e);
        }
    }

    fn send_all(out: &mut Vec<SessionAction>, msgs: Vec<MavMessage>) {
        out.extend(msgs.into_iter().map(SessionAction::Send));
    }

    fn target(&self) -> Option<(u8, u8)> {
        self.vehicle.map(|v| (v.system_id, v.component_id))
    }

    fn is_from_target(&self, header: &MavHeader) -> bool {
        self.vehicle
            .is_some_and(|v| header.system_id == u32::from(v.system_id) && header.component_id == v.component_id)
    }

    /// One received message (any system; the session picks its target's).
    pub fn on_message(&mut self, now_us: u64, header: &MavHeader, msg: &MavMessage, out: &mut Vec<SessionAction>) {
        if header.system_id > 255 {
            return;
        }
        if let MavMessage::HEARTBEAT(hb) = msg {
            self.on_heartbeat(now_us, header, hb, out);
        }
        let Some(vehicle) = self.vehicle else { return };
        if header.system_id != u32::from(vehicle.system_id) {
            return;
        }
        if self.addressed_elsewhere(msg) {
            return;
        }
        self.check_reboot(msg, out);
        if self.is_from_target(header)
            && let Some(window) = self.meter.on_frame(header.sequence, msg, vehicle_time_us(msg))
        {
            self.on_link_window(window, out);
        }
        if let Some(streams) = &mut self.streams {
            let (mut msgs, mut events) = (Vec::new(), Vec::new());
            streams.on_message(now_us, header, msg, &mut msgs, &mut events);
            Self::send_all(out, msgs);
            self.emit_all(out, events);
        }
        if !self.is_from_target(header) {
            return;
        }
        if let Some(fl) = &mut self.in_flight {
            let is_ours = matches!(msg, MavMessage::PARAM_VALUE(v) if param_name(&v.param_id) == fl.write.name());
            if let Some(outcome) = fl.write.on_message(header, msg) {
                self.finish_write(now_us, outcome, out);
                return;
            }
            if is_ours {
                return;
            }
        }
        if let MavMessage::PARAM_VALUE(v) = msg {
            if let Some(reader) = &mut self.reader
                && let Some((name, value)) = reader.on_message(header, msg)
            {
                self.params.insert(name.clone(), value);
                self.emit(out, SessionEvent::ParamRead { name, value });
                return;
            }
            let name = param_name(&v.param_id);
            let value = param_read::decode_value(vehicle.autopilot, v);
            self.on_param_value_elsewhere(now_us, name, value, out);
        }
    }

    /// A COMMAND_ACK or PARAM_ERROR addressed to another ground station (routers such as MAVProxy
    /// forward them to every output): not an answer to us. Target 0 counts as ours (broadcast, and
    /// what senders without the extension fields leave).
    fn addressed_elsewhere(&self, msg: &MavMessage) -> bool {
        let (sys, comp) = match msg {
            MavMessage::COMMAND_ACK(a) => (a.target_system, a.target_component),
            MavMessage::PARAM_ERROR(e) => (e.target_system, e.target_component),
            _ => return false,
        };
        (sys != 0 && sys != self.config.own_system_id) || (comp != 0 && comp != self.config.own_component_id)
    }

    fn on_heartbeat(&mut self, now_us: u64, header: &MavHeader, hb: &HEARTBEAT_DATA, out: &mut Vec<SessionAction>) {
        let sys = header.system_id as u8;
        let comp = header.component_id;
        if self.vehicle.is_none() {
            let Some(autopilot) = autopilot_of(hb.autopilot) else {
                return;
            };
            if hb.mavtype == MavType::MAV_TYPE_GCS {
                return;
            }
            // A configured component 0 means any component of that system.
            if let Some((t_sys, t_comp)) = self.config.target
                && (t_sys != sys || (t_comp != 0 && t_comp != comp))
            {
                return;
            }
            let v = VehicleInfo {
                system_id: sys,
                component_id: comp,
                autopilot,
            };
            self.vehicle = Some(v);
            self.phase = LinkPhase::Connected;
            self.last_heartbeat_us = now_us;
            out.push(SessionAction::Autopilot(autopilot));
            self.emit(
                out,
                SessionEvent::VehicleFound {
                    system_id: sys,
                    component_id: comp,
                    autopilot,
                },
            );
            let mut msgs = Vec::new();
            let names = param_read::needed_params(autopilot).iter().map(|p| p.name);
            self.reader = Some(ParamReader::start(
                now_us,
                (sys, comp),
                autopilot,
                names,
                self.config.read_retry,
                &mut msgs,
            ));
            Self::send_all(out, msgs);
        }
        if !self.is_from_target(header) {
            return;
        }
        if self.phase == LinkPhase::Lost {
            let lost_s = now_us.saturating_sub(self.last_heartbeat_us) as f64 * 1e-6;
            self.phase = LinkPhase::Connected;
            self.emit(out, SessionEvent::LinkBack { lost_s });
        }
        self.last_heartbeat_us = now_us;
        let armed = hb.base_mode.contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
        if self.armed != Some(armed) {
            self.armed = Some(armed);
            self.emit(out, SessionEvent::Armed { armed });
        }
    }

    fn check_reboot(&mut self, msg: &MavMessage, out: &mut Vec<SessionAction>) {
        let boot_ms = match msg {
            MavMessage::SYSTEM_TIME(m) => m.time_boot_ms,
            MavMessage::ATTITUDE(m) => m.time_boot_ms,
            MavMessage::ATTITUDE_QUATERNION(m) => m.time_boot_ms,
            _ => return,
        };
        let boot_ms = u64::from(boot_ms);
        if let Some(before) = self.boot_ms
            && boot_ms + REBOOT_BACKSTEP_MS < before
        {
            self.reboots += 1;
            self.emit(
                out,
                SessionEvent::Reboot {
                    boot_ms_before: before,
                    boot_ms_after: boot_ms,
                },
            );
            if let Some(s) = &mut self.streams {
                s.request_all();
            }
            self.boot_ms = Some(boot_ms);
            return;
        }
        self.boot_ms = Some(self.boot_ms.map_or(boot_ms, |b| b.max(boot_ms)));
    }

    fn on_param_value_elsewhere(&mut self, now_us: u64, name: String, value: f64, out: &mut Vec<SessionAction>) {
        let Some(&known) = self.params.get(&name) else { return };
        if same_f32(known, value) {
            return;
        }
        if let Some(&(old, new, until_us)) = self.settling.get(&name)
            && now_us <= until_us
            && (same_f32(old, value) || same_f32(new, value))
        {
            return;
        }
        self.params.insert(name.clone(), value);
        self.emit(
            out,
            SessionEvent::ParamChangedElsewhere {
                name: name.clone(),
                expected: known,
                seen: value,
            },
        );
        if self.config.allow_list.contains(&name) {
            self.blocked.insert(
                name,
                BlockReason::ChangedElsewhere {
                    expected: known,
                    seen: value,
                },
            );
        }
    }

    fn finish_write(&mut self, now_us: u64, outcome: WriteOutcome, out: &mut Vec<SessionAction>) {
        let Some(InFlight { write, .. }) = self.in_flight.take() else {
            return;
        };
        let (name, old, new, tries) = (write.name().to_string(), write.old(), write.new_value(), write.tries());
        self.settling.insert(name.clone(), (old, new, now_us + SETTLE_US));
        match outcome {
            WriteOutcome::Confirmed { echoed } => {
                self.params.insert(name.clone(), echoed);
                self.writes.push(WriteRecord {
                    name: name.clone(),
                    old,
                    new,
                    tries,
                    confirmed: true,
                    why_not: None,
                });
                self.emit(out, SessionEvent::WriteConfirmed { name, old, new, tries });
            }
            WriteOutcome::Failed(failure) => {
                if let Some(v) = write.last_echo() {
                    self.params.insert(name.clone(), v);
                }
                self.writes.push(WriteRecord {
                    name: name.clone(),
                    old,
                    new,
                    tries,
                    confirmed: false,
                    why_not: Some(failure.clone()),
                });
                self.blocked.insert(
                    name.clone(),
                    BlockReason::WriteFailed {
                        failure: failure.clone(),
                    },
                );
                self.emit(
                    out,
                    SessionEvent::WriteRefused {
                        name,
                        old,
                        new,
                        tries,
                        why: failure,
                    },
                );
            }
        }
        if self.shutting_down {
            self.finished = true;
        }
    }

    /// Time passing (every ~100 ms, and whenever the estimate changes): own HEARTBEAT, link
    /// liveness, retries, rate checks, and the write decision for `recommendation` (the pipeline
    /// summary's; `None` = nothing to write).
    pub fn on_tick(&mut self, now_us: u64, recommendation: Option<&Recommendation>, out: &mut Vec<SessionAction>) {
        if self
            .last_own_heartbeat_us
            .is_none_or(|t| now_us.saturating_sub(t) >= HEARTBEAT_PERIOD_US)
        {
            self.last_own_heartbeat_us = Some(now_us);
            out.push(SessionAction::Send(self.own_heartbeat()));
        }
        if self.vehicle.is_none() {
            self.waiting = Some(WaitReason::NoVehicle);
            return;
        }
        if self.phase == LinkPhase::Connected
            && now_us.saturating_sub(self.last_heartbeat_us) > self.config.link_timeout_us
        {
            self.phase = LinkPhase::Lost;
            self.link_losses += 1;
            let silent_s = now_us.saturating_sub(self.last_heartbeat_us) as f64 * 1e-6;
            out.push(SessionAction::LinkQuiet);
            self.emit(out, SessionEvent::LinkLost { silent_s });
        }
        // While the vehicle is silent, unanswered reads and commands are not counted as refused:
        // they resume when it is back.
        let fresh =
            self.phase == LinkPhase::Connected && now_us.saturating_sub(self.last_heartbeat_us) < FRESH_HEARTBEAT_US;
        if fresh {
            self.tick_reader(now_us, out);
        }
        if let Some(streams) = &mut self.streams {
            let (mut msgs, mut events) = (Vec::new(), Vec::new());
            streams.on_tick(now_us, fresh, &mut msgs, &mut events);
            Self::send_all(out, msgs);
            self.emit_all(out, events);
        }
        if let Some(fl) = &mut self.in_flight {
            let mut msgs = Vec::new();
            let before = fl.write.tries();
            let outcome = fl.write.on_tick(now_us, &mut msgs);
            let (name, old, new, attempt) = (
                fl.write.name().to_string(),
                fl.write.old(),
                fl.write.new_value(),
                fl.write.tries(),
            );
            Self::send_all(out, msgs);
            if attempt > before {
                self.emit(
                    out,
                    SessionEvent::WriteAttempted {
                        name,
                        old,
                        new,
                        attempt,
                    },
                );
            }
            if let Some(o) = outcome {
                self.finish_write(now_us, o, out);
            }
        }
        let decision = self.decide(now_us, recommendation, self.config.allow_armed);
        let ready = match &decision {
            Ok(_) => true,
            Err(WaitReason::Armed) => self.decide(now_us, recommendation, true).is_ok(),
            Err(_) => false,
        };
        if ready {
            self.write_ready_ticks += 1;
        }
        match decision {
            Ok(p) => {
                self.waiting = None;
                match self.config.write_mode {
                    WriteMode::Auto => self.begin_write(now_us, p, out),
                    WriteMode::Ask => {
                        self.emit(
                            out,
                            SessionEvent::WriteAsked {
                                name: p.name.clone(),
                                old: p.old,
                                new: p.new,
                            },
                        );
                        out.push(SessionAction::Ask {
                            name: p.name.clone(),
                            old: p.old,
                            new: p.new,
                        });
                        self.pending_ask = Some(p);
                        self.waiting = Some(WaitReason::AwaitingAnswer);
                    }
                    WriteMode::Off => self.waiting = Some(WaitReason::WriteOff),
                }
            }
            Err(w) => self.waiting = Some(w),
        }
    }

    fn tick_reader(&mut self, now_us: u64, out: &mut Vec<SessionAction>) {
        let Some(vehicle) = self.vehicle else { return };
        let Some(reader) = &mut self.reader else { return };
        if self.params_done {
            return;
        }
        let mut msgs = Vec::new();
        let missing = reader.on_tick(now_us, &mut msgs);
        let done = reader.is_done();
        Self::send_all(out, msgs);
        for name in missing {
            let required = param_read::needed_params(vehicle.autopilot)
                .iter()
                .any(|p| p.required && p.name == name);
            self.missing.push(name.clone());
            self.emit(out, SessionEvent::ParamMissing { name, required });
        }
        if !done {
            return;
        }
        self.params_done = true;
        if let Some(why) = writing_blocker(vehicle.autopilot, &self.params, &self.missing) {
            self.disable_writing(why, out);
        }
        let mut events = Vec::new();
        let mut streams = Streams::new(
            (vehicle.system_id, vehicle.component_id),
            vehicle.autopilot,
            &self.config.stream_rates_hz,
            &self.params,
            &mut events,
        );
        self.emit_all(out, events);
        let (mut msgs, mut events) = (Vec::new(), Vec::new());
        streams.on_tick(now_us, self.phase == LinkPhase::Connected, &mut msgs, &mut events);
        Self::send_all(out, msgs);
        self.emit_all(out, events);
        self.streams = Some(streams);
    }

    fn disable_writing(&mut self, why: String, out: &mut Vec<SessionAction>) {
        if self.writing_disabled.is_none() {
            self.writing_disabled = Some(why.clone());
            self.emit(out, SessionEvent::WritingDisabled { why });
        }
    }

    fn own_heartbeat(&self) -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: self.config.heartbeat_type,
            autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
            base_mode: MavModeFlag::empty(),
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        })
    }

    /// Session-level reasons first, then the pure guard (with `allow_armed` as given: the
    /// configured one, or `true` to ask whether only the arming state holds a write back).
    fn decide(
        &self,
        now_us: u64,
        recommendation: Option<&Recommendation>,
        allow_armed: bool,
    ) -> Result<Proposal, WaitReason> {
        let vehicle = self.vehicle.ok_or(WaitReason::NoVehicle)?;
        if self.shutting_down {
            return Err(WaitReason::ShuttingDown);
        }
        if self.phase == LinkPhase::Lost {
            return Err(WaitReason::LinkLost);
        }
        if !self.params_done {
            return Err(WaitReason::ReadingParams);
        }
        if let Some(why) = &self.writing_disabled {
            return Err(WaitReason::WritingDisabled { why: why.clone() });
        }
        if self.in_flight.is_some() {
            return Err(WaitReason::WriteInProgress);
        }
        if self.pending_save.is_some() {
            return Err(WaitReason::SavingOriginal);
        }
        if self.pending_ask.is_some() {
            return Err(WaitReason::AwaitingAnswer);
        }
        let name = recommendation.map(|r| r.name).unwrap_or_default();
        write_guard::decide(
            &self.config.guard,
            &GuardInput {
                recommendation,
                current: self.params.get(name).copied(),
                vehicle_dt_s: vehicle_prediction_dt_s(vehicle.autopilot, &self.params),
                armed: self.armed,
                allow_armed,
                allow_list: &self.config.allow_list,
                blocked: self.blocked.get(name),
                last_write_us: self.last_write_us,
                now_us,
            },
        )
    }

    fn vehicle_key(&self) -> Option<VehicleKey> {
        self.vehicle.map(|v| VehicleKey {
            system_id: v.system_id,
            autopilot: v.autopilot,
        })
    }

    /// Saves the original first (unless an earlier run saved it), then writes.
    fn begin_write(&mut self, now_us: u64, p: Proposal, out: &mut Vec<SessionAction>) {
        let Some(key) = self.vehicle_key() else { return };
        if self.config.saved.original(&key, &p.name).is_some() {
            self.start_write(now_us, p, out);
        } else {
            out.push(SessionAction::SaveOriginal {
                name: p.name.clone(),
                value: p.old,
            });
            self.pending_save = Some(p);
            self.waiting = Some(WaitReason::SavingOriginal);
        }
    }

    fn start_write(&mut self, now_us: u64, p: Proposal, out: &mut Vec<SessionAction>) {
        let Some(target) = self.target() else { return };
        let mut msgs = Vec::new();
        let write = ParamWrite::start(
            now_us,
            target,
            &p.name,
            p.old,
            p.new,
            self.config.write_retry,
            &mut msgs,
        );
        self.last_write_us = Some(now_us);
        Self::send_all(out, msgs);
        self.emit(
            out,
            SessionEvent::WriteAttempted {
                name: p.name.clone(),
                old: p.old,
                new: write.new_value(),
                attempt: 1,
            },
        );
        self.in_flight = Some(InFlight { write });
        self.waiting = Some(WaitReason::WriteInProgress);
    }

    /// The driver's answer to [`SessionAction::SaveOriginal`]: `Ok` once the state file holds
    /// the value (the write then starts), `Err(message)` when it could not be written (writing is
    /// then off for the run: nothing is written without a saved original).
    pub fn on_save_result(&mut self, now_us: u64, result: Result<(), String>, out: &mut Vec<SessionAction>) {
        let Some(p) = self.pending_save.take() else { return };
        match result {
            Ok(()) => {
                if let Some(key) = self.vehicle_key() {
                    self.config.saved.insert(&key, &p.name, p.old);
                }
                if self.shutting_down || self.phase != LinkPhase::Connected {
                    return;
                }
                self.start_write(now_us, p, out);
            }
            Err(e) => self.disable_writing(
                format!("the state file could not be written ({e}); nothing is written without the original saved"),
                out,
            ),
        }
    }

    /// The user's answer to [`SessionAction::Ask`]. A yes starts the write if nothing changed
    /// meanwhile (link, arming, blocks); a no waits for the write interval before asking again.
    pub fn on_user_answer(&mut self, now_us: u64, approved: bool, out: &mut Vec<SessionAction>) {
        let Some(p) = self.pending_ask.take() else { return };
        if !approved {
            self.last_write_us = Some(now_us);
            self.emit(
                out,
                SessionEvent::WriteDeclined {
                    name: p.name,
                    new: p.new,
                },
            );
            return;
        }
        let still_ok = !self.shutting_down
            && self.phase == LinkPhase::Connected
            && self.writing_disabled.is_none()
            && self.in_flight.is_none()
            && !self.blocked.contains_key(&p.name)
            && (self.config.allow_armed || self.armed == Some(false))
            && self.params.get(&p.name).is_some_and(|&v| same_f32(v, p.old));
        if still_ok {
            self.begin_write(now_us, p, out);
        }
    }

    /// Ctrl-C or the end of `--duration`. The first call stops new writes and drops a pending
    /// question or save; a write in flight is left to finish (keep feeding messages and ticks until
    /// [`Session::is_finished`]). A second call abandons it: it is reported as unconfirmed with
    /// what the vehicle echoed last.
    pub fn on_shutdown(&mut self, now_us: u64, out: &mut Vec<SessionAction>) {
        let second = self.shutting_down;
        self.shutting_down = true;
        self.pending_ask = None;
        self.pending_save = None;
        self.waiting = Some(WaitReason::ShuttingDown);
        match &self.in_flight {
            None => self.finished = true,
            Some(fl) if second => {
                let outcome = fl.write.abandon();
                self.finish_write(now_us, outcome, out);
            }
            Some(_) => {}
        }
    }

    /// True once [`Session::on_shutdown`] was called and no write is in flight.
    pub fn is_finished(&self) -> bool {
        self.finished
    }

    /// True once the IMU arrives at the rate asked for (its stream request answered; see
    /// [`Streams::imu_in_force`]); false before the vehicle's parameters are read.
    pub fn imu_stream_in_force(&self) -> bool {
        self.streams.as_ref().is_some_and(Streams::imu_in_force)
    }

    /// Link phase and why the next write waits.
    pub fn state(&self) -> LinkState {
        LinkState {
            phase: self.phase,
            waiting: self.waiting.clone(),
        }
    }

    /// The header the driver sends every message of this session with (own system and component
    /// ids; the connection fills in the sequence number).
    pub fn own_header(&self) -> MavHeader {
        MavHeader {
            system_id: u32::from(self.config.own_system_id),
            component_id: self.config.own_component_id,
            sequence: 0,
        }
    }

    /// The target vehicle, once found.
    pub fn vehicle(&self) -> Option<VehicleInfo> {
        self.vehicle
    }

    /// The original values known (the state file's content plus what this run saved).
    pub fn saved(&self) -> &SavedParams {
        &self.config.saved
    }

    /// What the session learned and did.
    pub fn report(&self) -> SessionReport {
        SessionReport {
            vehicle: self.vehicle,
            link: self.state(),
            armed: self.armed,
            rates: self.streams.as_ref().map(Streams::status).unwrap_or_default(),
            vehicle_params: self.params.clone(),
            missing_params: self.missing.clone(),
            writing_disabled: self.writing_disabled.clone(),
            writes: self.writes.clone(),
            refusals: self
                .blocked
                .iter()
                .map(|(name, why)| Refusal {
                    name: name.clone(),
                    why: why.clone(),
                })
                .collect(),
            link_losses: self.link_losses,
            reboots: self.reboots,
            events: self.events,
            write_ready_ticks: self.write_ready_ticks,
            link_capacity: self.capacity.clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::test_support::{hdr, heartbeat, param_value};
    use mavlink::dialects::ardupilotmega::{ATTITUDE_DATA, PARAM_SET_DATA};

    const S: u64 = 1_000_000;
    const TICK: u64 = 100_000;

    fn ardupilot_params() -> Vec<(&'static str, f32)> {
        vec![
            ("AHRS_EKF_TYPE", 3.0),
            ("EK3_ENABLE", 1.0),
            ("SCHED_LOOP_RATE", 400.0),
            ("INS_ACCEL_FILTER", 20.0),
            ("EK3_ACC_P_NSE", 0.35),
            ("EK3_VELNE_M_NSE", 0.5),
            ("EK3_POSNE_M_NSE", 0.5),
        ]
    }

    fn rec(value: f64) -> Recommendation {
        Recommendation::test_value(value)
    }

    /// A scripted ArduPilot vehicle (system 1, component 1) and a session, advanced in 100 ms ticks.
    struct Rig {
        s: Session,
        t: u64,
        out: Vec<SessionAction>,
        armed: bool,
        params: Vec<(&'static str, f32)>,
        heartbeats: bool,
    }

    impl Rig {
        fn new(config: SessionConfig) -> Self {
            Self {
                s: Session::new(config),
                t: 0,
                out: Vec::new(),
                armed: false,
                params: ardupilot_params(),
                heartbeats: true,
            }
        }

        fn msg(&mut self, sys: u32, comp: u8, m: MavMessage) {
            let mut out = Vec::new();
            self.s.on_message(self.t, &hdr(sys, comp), &m, &mut out);
            self.react(out);
        }

        /// The driver's part: a SaveOriginal is saved at once.
        fn react(&mut self, out: Vec<SessionAction>) {
            let save = out.iter().any(|a| matches!(a, SessionAction::SaveOriginal { .. }));
            self.out.extend(out);
            if save {
                let mut more = Vec::new();
                self.s.on_save_result(self.t, Ok(()), &mut more);
                self.out.extend(more);
            }
        }

        /// The vehicle answers every PARAM_REQUEST_READ in `out[from..]` (unless it is silent).
        fn answer_reads(&mut self, from: usize) {
            if !self.heartbeats {
                return;
            }
            let reads: Vec<String> = self.out[from..]
                .iter()
                .filter_map(|a| match a {
                    SessionAction::Send(MavMessage::PARAM_REQUEST_READ(r)) => Some(param_name(&r.param_id)),
                    _ => None,
                })
                .collect();
            for name in reads {
                if let Some(&(n, v)) = self.params.iter().find(|(n, _)| *n == name) {
                    self.msg(1, 1, param_value(n, v));
                }
            }
        }

        /// `n` ticks of 100 ms with `rec`, a vehicle HEARTBEAT every second (when on).
        fn run(&mut self, n: u64, rec: Option<&Recommendation>) {
            for _ in 0..n {
                self.t += TICK;
                if self.heartbeats && self.t.is_multiple_of(S) {
                    let armed = self.armed;
                    self.msg(1, 1, heartbeat(MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA, armed));
                }
                let from = self.out.len();
                let mut out = Vec::new();
                self.s.on_tick(self.t, rec, &mut out);
                self.react(out);
                self.answer_reads(from);
            }
        }

        /// Found, parameters read, streams asked for.
        fn connected(config: SessionConfig) -> Self {
            let mut rig = Self::new(config);
            rig.connect();
            rig
        }

        fn connect(&mut self) {
            let from = self.out.len();
            let armed = self.armed;
            self.msg(1, 1, heartbeat(MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA, armed));
            self.answer_reads(from);
            self.run(1, None);
        }

        fn param_sets(&self) -> Vec<PARAM_SET_DATA> {
            self.out
                .iter()
                .filter_map(|a| match a {
                    SessionAction::Send(MavMessage::PARAM_SET(p)) => Some(p.clone()),
                    _ => None,
                })
                .collect()
        }

        fn events(&self) -> Vec<&SessionEvent> {
            self.out
                .iter()
                .filter_map(|a| match a {
                    SessionAction::Event(e) => Some(e),
                    _ => None,
                })
                .collect()
        }

        /// The vehicle echoes every PARAM_SET sent since `from` with `value`.
        fn echo_sets_since(&mut self, from: usize, value: impl Fn(f32) -> f32) {
            let sets: Vec<(String, f32)> = self.out[from..]
                .iter()
                .filter_map(|a| match a {
                    SessionAction::Send(MavMessage::PARAM_SET(p)) => Some((param_name(&p.param_id), p.param_value)),
                    _ => None,
                })
                .collect();
            for (n, v) in sets {
                self.msg(1, 1, param_value(&n, value(v)));
            }
        }
    }

    fn auto_config() -> SessionConfig {
        SessionConfig {
            write_mode: WriteMode::Auto,
            ..SessionConfig::default()
        }
    }

    #[test]
    fn own_heartbeat_at_1_hz_from_gcs() {
        let mut rig = Rig::new(SessionConfig::default());
        rig.heartbeats = false;
        rig.run(50, None);
        let hbs: Vec<&HEARTBEAT_DATA> = rig
            .out
            .iter()
            .filter_map(|a| match a {
                SessionAction::Send(MavMessage::HEARTBEAT(h)) => Some(h),
                _ => None,
            })
            .collect();
        assert_eq!(hbs.len(), 5);
        assert_eq!(hbs[0].mavtype, MavType::MAV_TYPE_GCS);
        assert_eq!(hbs[0].autopilot, MavAutopilot::MAV_AUTOPILOT_INVALID);
        assert_eq!(rig.s.state().phase, LinkPhase::Searching);
    }

    #[test]
    fn target_is_the_first_autopilot_heartbeat_and_names_the_autopilot() {
        let mut rig = Rig::new(SessionConfig::default());
        // a ground station and a camera (autopilot INVALID) first
        let mut gcs = heartbeat(MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA, false);
        if let MavMessage::HEARTBEAT(h) = &mut gcs {
            h.mavtype = MavType::MAV_TYPE_GCS;
        }
        rig.msg(200, 190, gcs);
        rig.msg(1, 100, heartbeat(MavAutopilot::MAV_AUTOPILOT_INVALID, false));
        assert!(rig.s.vehicle().is_none());
        rig.msg(1, 1, heartbeat(MavAutopilot::MAV_AUTOPILOT_PX4, false));
        assert_eq!(
            rig.s.vehicle(),
            Some(VehicleInfo {
                system_id: 1,
                component_id: 1,
                autopilot: Autopilot::Px4
            })
        );
        assert!(rig.out.contains(&SessionAction::Autopilot(Autopilot::Px4)));
        // PX4's parameters are read
        let reads = rig
            .out
            .iter()
            .filter(|a| matches!(a, SessionAction::Send(MavMessage::PARAM_REQUEST_READ(_))))
            .count();
        assert_eq!(reads, 5);
        // a second autopilot does not take over
        rig.msg(2, 1, heartbeat(MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA, false));
        assert_eq!(rig.s.vehicle().unwrap().system_id, 1);
    }

    #[test]
    fn configured_target_is_the_only_one_taken() {
        let mut rig = Rig::new(SessionConfig {
            target: Some((7, 1)),
            ..SessionConfig::default()
        });
        rig.msg(1, 1, heartbeat(MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA, false));
        assert!(rig.s.vehicle().is_none());
        rig.msg(7, 1, heartbeat(MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA, false));
        assert_eq!(rig.s.vehicle().unwrap().system_id, 7);
    }

    #[test]
    fn configured_component_zero_takes_the_systems_autopilot() {
        let mut rig = Rig::new(SessionConfig {
            target: Some((7, 0)),
            ..SessionConfig::default()
        });
        rig.msg(1, 1, heartbeat(MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA, false));
        rig.msg(7, 1, heartbeat(MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA, false));
        assert_eq!(rig.s.vehicle().map(|v| (v.system_id, v.component_id)), Some((7, 1)));
    }

    #[test]
    fn imu_is_asked_for_at_four_times_the_filter_cutoff() {
        let mut rig = Rig::new(SessionConfig::default());
        rig.params[3].1 = 30.0; // INS_ACCEL_FILTER = 30 Hz
        rig.connect();
        let first = rig.out.iter().find_map(|a| match a {
            SessionAction::Send(MavMessage::COMMAND_LONG(c)) => Some(c.clone()),
            _ => None,
        });
        let c = first.unwrap();
        // RAW_IMU at 120 Hz: 8333 µs
        assert_eq!((c.param1, c.param2), (27.0, 8333.0));
        assert_eq!((c.target_system, c.target_component), (1, 1));
    }

    #[test]
    fn px4_is_written_as_real32_with_its_bytewise_predict_interval() {
        let mut rig = Rig::new(auto_config());
        rig.heartbeats = false;
        rig.msg(1, 1, heartbeat(MavAutopilot::MAV_AUTOPILOT_PX4, false));
        let int32 = |name: &str, v: i32| {
            MavMessage::PARAM_VALUE(mavlink::dialects::ardupilotmega::PARAM_VALUE_DATA {
                param_value: f32::from_bits(v as u32),
                param_count: 900,
                param_index: 10,
                param_id: crate::link::param_id(name),
                param_type: mavlink::dialects::ardupilotmega::MavParamType::MAV_PARAM_TYPE_INT32,
            })
        };
        rig.msg(1, 1, int32("EKF2_PREDICT_US", 10_000));
        for (n, v) in [
            ("IMU_ACCEL_CUTOFF", 30.0),
            ("EKF2_ACC_NOISE", 0.35),
            ("EKF2_GPS_V_NOISE", 0.3),
            ("EKF2_GPS_P_NOISE", 0.5),
        ] {
            rig.msg(1, 1, param_value(n, v));
        }
        assert_eq!(rig.s.report().vehicle_params["EKF2_PREDICT_US"], 10_000.0);
        rig.heartbeats = true;
        let r = Recommendation {
            name: "EKF2_ACC_NOISE",
            dt_s: 0.01,
            s_v_m2s3: 0.2 * 0.2 * 0.01,
            ..Recommendation::test_value(0.2)
        };
        rig.run(10, Some(&r));
        let sets = rig.param_sets();
        assert!(!sets.is_empty(), "{:?}", rig.s.state());
        assert_eq!(param_name(&sets[0].param_id), "EKF2_ACC_NOISE");
        assert_eq!(
            sets[0].param_type,
            mavlink::dialects::ardupilotmega::MavParamType::MAV_PARAM_TYPE_REAL32
        );
        assert_eq!(sets[0].param_value, 0.2);
    }

    #[test]
    fn converged_recommendation_is_saved_then_written_and_confirmed() {
        let mut rig = Rig::connected(auto_config());
        let r = rec(0.5);
        let from = rig.out.len();
        rig.run(1, Some(&r));
        // SaveOriginal comes before the PARAM_SET
        let save = rig.out[from..]
            .iter()
            .position(|a| matches!(a, SessionAction::SaveOriginal { name, value } if name == "EK3_ACC_P_NSE" && (*value - 0.35).abs() < 1e-6));
        let set = rig.out[from..]
            .iter()
            .position(|a| matches!(a, SessionAction::Send(MavMessage::PARAM_SET(_))));
        assert!(save.unwrap() < set.unwrap());
        rig.echo_sets_since(from, |v| v);
        rig.run(5, Some(&r));
        let rep = rig.s.report();
        assert_eq!(rep.writes.len(), 1);
        let w = &rep.writes[0];
        assert!(w.confirmed && w.tries == 1 && (w.new - 0.5).abs() < 1e-6 && (w.old - 0.35).abs() < 1e-6);
        assert_eq!(rig.param_sets().len(), 1);
        assert!(rig.s.saved().vehicles["ardupilot-sys1"].contains_key("EK3_ACC_P_NSE"));
        // the value is where the recommendation is: no second write
        rig.run(400, Some(&r));
        assert_eq!(rig.param_sets().len(), 1);
        assert!(matches!(rig.s.state().waiting, Some(WaitReason::ChangeTooSmall { .. })));
    }

    #[test]
    fn write_mode_off_only_reports() {
        let mut rig = Rig::connected(SessionConfig::default());
        rig.run(10, Some(&rec(0.5)));
        assert!(rig.param_sets().is_empty());
        assert_eq!(rig.s.state().waiting, Some(WaitReason::WriteOff));
        // Every one of those ticks would have written in auto mode.
        assert_eq!(rig.s.report().write_ready_ticks, 10);
        // Without a recommendation nothing is ready.
        rig.run(5, None);
        assert_eq!(rig.s.report().write_ready_ticks, 10);
    }

    #[test]
    fn armed_vehicle_gets_no_write() {
        let mut rig = Rig::new(auto_config());
        rig.armed = true;
        rig.connect();
        rig.run(100, Some(&rec(0.5)));
        assert!(rig.param_sets().is_empty());
        assert_eq!(rig.s.state().waiting, Some(WaitReason::Armed));
        // only the arming state held the write back, at every tick once connected
        assert_eq!(rig.s.report().write_ready_ticks, 100);
        // a change too small is not "ready" even though armed would also refuse it
        rig.run(10, Some(&rec(0.36)));
        assert_eq!(rig.s.report().write_ready_ticks, 100);
        // disarming lets it through
        rig.armed = false;
        rig.run(20, Some(&rec(0.5)));
        assert!(!rig.param_sets().is_empty());
        assert_eq!(rig.param_sets()[0].param_value, 0.5);
    }

    #[test]
    fn big_change_goes_in_bounded_steps_an_interval_apart() {
        let mut rig = Rig::connected(auto_config());
        let r = rec(0.9);
        let mut confirmed_at = Vec::new();
        for _ in 0..1000 {
            let from = rig.out.len();
            rig.run(1, Some(&r));
            rig.echo_sets_since(from, |v| v);
            if rig.out[from..]
                .iter()
                .any(|a| matches!(a, SessionAction::Event(SessionEvent::WriteConfirmed { .. })))
            {
                confirmed_at.push(rig.t);
            }
        }
        let values: Vec<f32> = rig.param_sets().iter().map(|p| p.param_value).collect();
        // 0.35 → 0.7 (2×), then 0.9
        assert_eq!(values, [0.7_f32, 0.9_f32]);
        assert!(confirmed_at[1] - confirmed_at[0] >= 30 * S);
    }

    #[test]
    fn vehicle_that_never_echoes_gets_three_tries_and_no_more() {
        let mut rig = Rig::connected(auto_config());
        rig.run(600, Some(&rec(0.5)));
        assert_eq!(rig.param_sets().len(), 3);
        let rep = rig.s.report();
        assert_eq!(rep.writes.len(), 1);
        assert_eq!(rep.writes[0].why_not, Some(WriteFailure::NoEcho));
        assert_eq!(rep.writes[0].tries, 3);
        assert!(matches!(rig.s.state().waiting, Some(WaitReason::Blocked { .. })));
        assert_eq!(rep.refusals.len(), 1);
    }

    #[test]
    fn vehicle_that_rejects_is_not_retried() {
        let mut rig = Rig::connected(auto_config());
        for _ in 0..600 {
            let from = rig.out.len();
            rig.run(1, Some(&rec(0.5)));
            // the vehicle keeps its old value
            rig.echo_sets_since(from, |_| 0.35);
        }
        // The first echo of the old value may be a stale one queued before the PARAM_SET, so one
        // more try goes out; its echo with the old value again is the refusal. Never a third.
        assert_eq!(rig.param_sets().len(), 2);
        let rep = rig.s.report();
        assert_eq!(rep.writes.len(), 1);
        assert!(matches!(rep.writes[0].why_not, Some(WriteFailure::EchoedOld { .. })));
    }

    #[test]
    fn echoes_from_another_system_do_not_confirm() {
        let mut rig = Rig::connected(auto_config());
        let from = rig.out.len();
        rig.run(1, Some(&rec(0.5)));
        rig.msg(2, 1, param_value("EK3_ACC_P_NSE", 0.5));
        rig.run(1, Some(&rec(0.5)));
        assert!(rig.s.report().writes.is_empty());
        rig.echo_sets_since(from, |v| v);
        assert!(rig.s.report().writes[0].confirmed);
    }

    #[test]
    fn param_error_for_another_ground_station_is_not_ours() {
        let mut rig = Rig::connected(auto_config());
        rig.run(1, Some(&rec(0.5)));
        let err = |target_system| {
            MavMessage::PARAM_ERROR(mavlink::dialects::ardupilotmega::PARAM_ERROR_DATA {
                param_index: -1,
                target_system,
                target_component: 0,
                param_id: crate::link::param_id("EK3_ACC_P_NSE"),
                error: mavlink::dialects::ardupilotmega::MavParamError::MAV_PARAM_ERROR_READ_ONLY,
            })
        };
        rig.msg(1, 1, err(254));
        assert!(rig.s.report().writes.is_empty());
        rig.msg(1, 1, err(255));
        let w = &rig.s.report().writes[0];
        assert_eq!(
            w.why_not,
            Some(WriteFailure::ParamError {
                error: "read_only".into()
            })
        );
        assert_eq!(w.tries, 1);
    }

    #[test]
    fn parameter_changed_elsewhere_stops_writing_it() {
        let mut rig = Rig::connected(auto_config());
        // another ground station sets 0.2 before vrwcal writes
        rig.msg(1, 1, param_value("EK3_ACC_P_NSE", 0.2));
        rig.run(600, Some(&rec(0.5)));
        assert!(rig.param_sets().is_empty());
        assert!(
            rig.events()
                .iter()
                .any(|e| matches!(e, SessionEvent::ParamChangedElsewhere { name, .. } if name == "EK3_ACC_P_NSE"))
        );
        assert!(matches!(
            rig.s.state().waiting,
            Some(WaitReason::Blocked {
                why: BlockReason::ChangedElsewhere { .. },
                ..
            })
        ));
    }

    #[test]
    fn changed_elsewhere_after_our_write_stops_writing_but_late_echoes_do_not() {
        let mut rig = Rig::connected(auto_config());
        let from = rig.out.len();
        rig.run(1, Some(&rec(0.5)));
        rig.echo_sets_since(from, |v| v);
        // a late duplicate echo of the old value inside the settle time is not someone else
        rig.msg(1, 1, param_value("EK3_ACC_P_NSE", 0.35));
        assert!(rig.s.report().refusals.is_empty());
        rig.run(100, Some(&rec(0.5)));
        rig.msg(1, 1, param_value("EK3_ACC_P_NSE", 0.3));
        rig.run(400, Some(&rec(0.8)));
        assert_eq!(rig.param_sets().len(), 1);
        assert_eq!(rig.s.report().refusals.len(), 1);
    }

    #[test]
    fn link_lost_means_no_write_until_heartbeats_are_back() {
        let mut rig = Rig::connected(auto_config());
        rig.heartbeats = false;
        rig.run(1200, None);
        let quiet = rig.out.iter().filter(|a| matches!(a, SessionAction::LinkQuiet)).count();
        assert_eq!(quiet, 1);
        assert_eq!(rig.s.state().phase, LinkPhase::Lost);
        // converged during the cut: still nothing written
        rig.run(300, Some(&rec(0.5)));
        assert!(rig.param_sets().is_empty());
        assert_eq!(rig.s.state().waiting, Some(WaitReason::LinkLost));
        rig.heartbeats = true;
        let from = rig.out.len();
        rig.run(20, Some(&rec(0.5)));
        let back = rig.out[from..]
            .iter()
            .position(|a| matches!(a, SessionAction::Event(SessionEvent::LinkBack { .. })));
        let set = rig.out[from..]
            .iter()
            .position(|a| matches!(a, SessionAction::Send(MavMessage::PARAM_SET(_))));
        assert!(back.unwrap() < set.unwrap());
        // what was learned is kept: no second parameter read
        let reads = rig
            .out
            .iter()
            .filter(|a| matches!(a, SessionAction::Send(MavMessage::PARAM_REQUEST_READ(_))))
            .count();
        assert_eq!(reads, 7);
        assert_eq!(rig.s.report().link_losses, 1);
    }

    #[test]
    fn link_lost_during_the_parameter_read_does_not_make_them_missing() {
        let mut rig = Rig::new(auto_config());
        rig.heartbeats = false;
        // found, but the vehicle goes silent before any parameter answer
        rig.msg(1, 1, heartbeat(MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA, false));
        rig.run(1200, None);
        // the first read and at most one retry inside the fresh-heartbeat time, then none
        let reads = rig
            .out
            .iter()
            .filter(|a| matches!(a, SessionAction::Send(MavMessage::PARAM_REQUEST_READ(r)) if param_name(&r.param_id) == "EK3_ACC_P_NSE"))
            .count();
        assert_eq!(reads, 2);
        assert_eq!(rig.s.state().phase, LinkPhase::Lost);
        assert!(rig.s.report().missing_params.is_empty());
        rig.heartbeats = true;
        rig.run(30, Some(&rec(0.5)));
        assert!(
            rig.s.report().missing_params.is_empty(),
            "{:?}",
            rig.s.report().missing_params
        );
        assert_eq!(rig.s.report().vehicle_params.len(), 7);
        assert!(!rig.param_sets().is_empty());
    }

    #[test]
    fn ekf3_disabled_turns_writing_off_but_the_run_goes_on() {
        let mut rig = Rig::new(auto_config());
        rig.params[0].1 = 2.0; // AHRS_EKF_TYPE = 2
        rig.connect();
        rig.run(100, Some(&rec(0.5)));
        assert!(rig.param_sets().is_empty());
        assert!(
            matches!(rig.s.state().waiting, Some(WaitReason::WritingDisabled { why }) if why.contains("AHRS_EKF_TYPE"))
        );
        // streams are still asked for
        assert!(
            rig.out
                .iter()
                .any(|a| matches!(a, SessionAction::Send(MavMessage::COMMAND_LONG(_))))
        );
    }

    #[test]
    fn unanswered_parameter_is_missing_and_disables_writing() {
        let mut rig = Rig::new(auto_config());
        rig.params.retain(|(n, _)| *n != "EK3_ACC_P_NSE");
        rig.connect();
        rig.run(60, Some(&rec(0.5)));
        assert!(
            rig.events()
                .iter()
                .any(|e| matches!(e, SessionEvent::ParamMissing { name, required: true } if name == "EK3_ACC_P_NSE"))
        );
        let reads = rig
            .out
            .iter()
            .filter(|a| matches!(a, SessionAction::Send(MavMessage::PARAM_REQUEST_READ(r)) if param_name(&r.param_id) == "EK3_ACC_P_NSE"))
            .count();
        assert_eq!(reads, 3);
        assert!(rig.param_sets().is_empty());
        assert_eq!(rig.s.report().missing_params, ["EK3_ACC_P_NSE".to_string()]);
    }

    #[test]
    fn reboot_is_reported_and_streams_asked_for_again() {
        let mut rig = Rig::connected(SessionConfig::default());
        let att = |ms| {
            MavMessage::ATTITUDE(ATTITUDE_DATA {
                time_boot_ms: ms,
                ..ATTITUDE_DATA::default()
            })
        };
        rig.msg(1, 1, att(600_000));
        rig.msg(1, 1, att(600_020));
        rig.msg(1, 1, att(599_990)); // reordering, not a reboot
        assert_eq!(rig.s.report().reboots, 0);
        let from = rig.out.len();
        rig.msg(1, 1, att(1_500));
        rig.run(1, None);
        assert_eq!(rig.s.report().reboots, 1);
        assert!(rig.out[from..].iter().any(|a| matches!(
            a,
            SessionAction::Event(SessionEvent::Reboot {
                boot_ms_before: 600_020,
                boot_ms_after: 1_500
            })
        )));
        assert!(
            rig.out[from..]
                .iter()
                .any(|a| matches!(a, SessionAction::Send(MavMessage::COMMAND_LONG(_))))
        );
    }

    #[test]
    fn ask_mode_writes_only_after_yes() {
        let mut rig = Rig::connected(SessionConfig {
            write_mode: WriteMode::Ask,
            ..SessionConfig::default()
        });
        rig.run(5, Some(&rec(0.5)));
        let asks = rig
            .out
            .iter()
            .filter(|a| matches!(a, SessionAction::Ask { .. }))
            .count();
        assert_eq!(asks, 1);
        assert!(rig.param_sets().is_empty());
        let mut out = Vec::new();
        rig.s.on_user_answer(rig.t, false, &mut out);
        rig.out.extend(out);
        rig.run(100, Some(&rec(0.5)));
        assert!(rig.param_sets().is_empty());
        // asked again after the interval; yes this time
        rig.run(250, Some(&rec(0.5)));
        assert_eq!(
            rig.out
                .iter()
                .filter(|a| matches!(a, SessionAction::Ask { .. }))
                .count(),
            2
        );
        let mut out = Vec::new();
        rig.s.on_user_answer(rig.t, true, &mut out);
        rig.react(out);
        assert_eq!(rig.param_sets().len(), 1);
    }

    #[test]
    fn failed_state_file_write_means_no_write() {
        let mut rig = Rig::connected(auto_config());
        let mut out = Vec::new();
        rig.t += TICK;
        rig.s.on_tick(rig.t, Some(&rec(0.5)), &mut out);
        assert!(out.iter().any(|a| matches!(a, SessionAction::SaveOriginal { .. })));
        rig.s.on_save_result(rig.t, Err("disk full".into()), &mut out);
        rig.out.extend(out);
        rig.run(100, Some(&rec(0.5)));
        assert!(rig.param_sets().is_empty());
        assert!(
            matches!(rig.s.state().waiting, Some(WaitReason::WritingDisabled { why }) if why.contains("disk full"))
        );
    }

    #[test]
    fn original_saved_by_an_earlier_run_is_not_saved_again() {
        let mut saved = SavedParams::default();
        let key = VehicleKey {
            system_id: 1,
            autopilot: Autopilot::Ardupilot,
        };
        saved.insert(&key, "EK3_ACC_P_NSE", 0.3);
        let mut rig = Rig::connected(SessionConfig { saved, ..auto_config() });
        rig.run(1, Some(&rec(0.5)));
        assert!(!rig.out.iter().any(|a| matches!(a, SessionAction::SaveOriginal { .. })));
        assert_eq!(rig.param_sets().len(), 1);
        assert_eq!(rig.s.saved().original(&key, "EK3_ACC_P_NSE"), Some(0.3));
    }

    #[test]
    fn shutdown_lets_a_write_finish_or_reports_it_unconfirmed() {
        // finishes: the echo comes after the shutdown request
        let mut rig = Rig::connected(auto_config());
        let from = rig.out.len();
        rig.run(1, Some(&rec(0.5)));
        let mut out = Vec::new();
        rig.s.on_shutdown(rig.t, &mut out);
        assert!(!rig.s.is_finished());
        rig.echo_sets_since(from, |v| v);
        assert!(rig.s.is_finished());
        assert!(rig.s.report().writes[0].confirmed);

        // abandoned: a second shutdown call with the write still unconfirmed
        let mut rig = Rig::connected(auto_config());
        rig.run(1, Some(&rec(0.5)));
        rig.msg(1, 1, param_value("EK3_ACC_P_NSE", 0.35));
        let mut out = Vec::new();
        rig.s.on_shutdown(rig.t, &mut out);
        rig.s.on_shutdown(rig.t, &mut out);
        assert!(rig.s.is_finished());
        let w = &rig.s.report().writes[0];
        assert!(!w.confirmed);
        assert!(matches!(w.why_not, Some(WriteFailure::Unconfirmed { last_echo: Some(v) }) if (v - 0.35).abs() < 1e-6));
        // nothing new after shutdown
        rig.run(100, Some(&rec(0.5)));
        assert_eq!(rig.param_sets().len(), 1);
    }

    #[test]
    fn bad_settings_are_refused_before_the_link_opens() {
        assert_eq!(SessionConfig::default().check(), Ok(()));
        let short = SessionConfig {
            link_timeout_us: 500_000,
            ..SessionConfig::default()
        };
        assert!(matches!(
            short.check(),
            Err(LinkConfigError::Bad {
                field: "link_timeout",
                ..
            })
        ));
        let broadcast = SessionConfig {
            target: Some((0, 1)),
            ..SessionConfig::default()
        };
        assert!(matches!(
            broadcast.check(),
            Err(LinkConfigError::Bad { field: "target", .. })
        ));
        let mut rates = SessionConfig::default();
        rates.stream_rates_hz.imu_hz = f64::NAN;
        assert!(matches!(
            rates.check(),
            Err(LinkConfigError::Bad {
                field: "stream_rates.imu_hz",
                ..
            })
        ));
    }

    #[test]
    fn report_and_events_serialize() {
        let mut rig = Rig::connected(auto_config());
        rig.run(1, Some(&rec(0.5)));
        let v = serde_json::to_value(rig.s.report()).unwrap();
        assert_eq!(v["vehicle"]["autopilot"], "ardupilot");
        assert_eq!(v["link"]["phase"], "connected");
        assert!(v["vehicle_params"]["SCHED_LOOP_RATE"].as_f64() == Some(400.0));
        let e = serde_json::to_value(SessionEvent::LinkLost { silent_s: 3.1 }).unwrap();
        assert_eq!(e["event"], "link_lost");
        let st = LinkState {
            phase: LinkPhase::Connected,
            waiting: Some(WaitReason::Armed),
        };
        assert_eq!(st.to_string(), "connected, waiting for: disarm");
    }

    /// Issue 16, item 6, sans-IO: a link that passes 3 of every 5 frames for want of bytes.
    /// The window shows the shortfall with sequence gaps as the evidence; the session asks for
    /// rates that fit, and says that the IMU rate left is too low for its filter.
    #[test]
    fn a_link_that_loses_frames_for_want_of_bytes_gets_rates_that_fit() {
        use mavlink::dialects::ardupilotmega::{ATTITUDE_QUATERNION_DATA, GPS_RAW_INT_DATA, RAW_IMU_DATA};
        let mut rig = Rig::connected(SessionConfig::default());
        let (mut seq, mut sent) = (0u8, 0u64);
        // Two windows of 5 s: one short window alone could be a burst of loss.
        for i in 0..1_200u64 {
            rig.t += 10_000;
            let t_us = 10_000_000 + i * 10_000;
            // The vehicle sends what was asked for: IMU 100 Hz, attitude 50 Hz, GPS 10 Hz.
            let mut frames = vec![MavMessage::RAW_IMU(RAW_IMU_DATA {
                time_usec: t_us,
                xacc: 12,
                yacc: -7,
                zacc: -1000,
                ..RAW_IMU_DATA::DEFAULT
            })];
            if i % 2 == 0 {
                frames.push(MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
                    time_boot_ms: (t_us / 1000) as u32,
                    q1: 1.0,
                    q4: 0.01,
                    ..ATTITUDE_QUATERNION_DATA::DEFAULT
                }));
            }
            if i % 10 == 0 {
                frames.push(MavMessage::GPS_RAW_INT(GPS_RAW_INT_DATA {
                    time_usec: t_us,
                    lat: 302_672_000,
                    lon: -977_431_000,
                    alt: 150_000,
                    vel: 120,
                    ..GPS_RAW_INT_DATA::DEFAULT
                }));
            }
            for m in frames {
                // The link passes 3 of every 5 frames.
                if sent % 5 < 3 {
                    let header = MavHeader {
                        system_id: 1,
                        component_id: 1,
                        sequence: seq,
                    };
                    let mut out = Vec::new();
                    rig.s.on_message(rig.t, &header, &m, &mut out);
                    rig.react(out);
                }
                seq = seq.wrapping_add(1);
                sent += 1;
            }
        }
        assert!(
            rig.events()
                .iter()
                .any(|e| matches!(e, SessionEvent::LinkLimited { .. })),
            "{:?}",
            rig.events()
        );
        let c = rig.s.report().link_capacity;
        assert!(c.saturated);
        assert!((c.lost_fraction.unwrap() - 0.4).abs() < 0.02, "{c:?}");
        let f = c.fitted.unwrap();
        // Attitude gave way first, then GPS; the IMU keeps most of its rate, enough for its
        // 20 Hz filter; fewer GPS epochs make a result take longer.
        assert_eq!(f.attitude_hz, capacity::MIN_ATTITUDE_HZ, "{f:?}");
        assert!(f.gps_hz < 10.0 && f.imu_hz >= 50.0, "{f:?}");
        assert!(c.imu_variance_factor.unwrap() < crate::diagnostics::imu_sampling::MAX_VARIANCE_FACTOR);
        assert!(c.notes.iter().any(|n| n.contains("as long")), "{:?}", c.notes);
        assert!(c.status().unwrap().starts_with("link ≤ "));
        let imu = rig
            .s
            .report()
            .rates
            .into_iter()
            .find(|r| r.message == "RAW_IMU")
            .unwrap();
        assert_eq!(imu.requested_hz, f.imu_hz);
    }
}
