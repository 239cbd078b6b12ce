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
//! - write-back: [`crate::link::write_guard::decide`] on every tick; in `Auto` mode a proposal becomes
//!   [`SessionAction::SaveOriginal`] (before the first write of a parameter for this vehicle; the
//!   driver answers with [`Session::on_save_result`]) and then a confirmed PARAM_SET
//!   ([`param_write`](super::param_write)); in `Ask` mode a [`SessionAction::Ask`] first;
//! - a PARAM_VALUE showing a value nobody here wrote stops writing that parameter for the run.

use std::collections::BTreeMap;

use mavlink::MavHeader;
use mavlink::dialects::ardupilotmega::{HEARTBEAT_DATA, MavAutopilot, MavMessage, MavModeFlag, MavState};

use crate::link::capacity::{self, LinkCapacity, LinkMeter, Window};
use crate::link::param_name;
use crate::link::param_read::accel_cutoff_param;
use crate::link::param_read::{self, ParamReader, writing_blocker};
use crate::link::param_write::ParamWrite;
use crate::link::state_file::SavedParams;
use crate::link::streams::{Streams, vehicle_time_us};
use crate::link::write_guard::{BlockReason, Proposal, Recommendation, WaitReason};
use crate::params::Autopilot;

mod config;
mod report;
mod writes;

pub use crate::link::events::{LinkPhase, LinkState, SessionAction, SessionEvent, WriteRecord};
pub use crate::link::vehicle::{FRESH_HEARTBEAT_US, HEARTBEAT_PERIOD_US, VehicleInfo};
pub use config::{LinkConfigError, SessionConfig, WriteMode};
pub use report::{Refusal, SessionReport};

/// A boot time going back by more than this (ms) is a reboot, not reordering.
pub const REBOOT_BACKSTEP_MS: u64 = 2_000;
/// After a write ends, PARAM_VALUEs with its old or new value are late echoes, not someone else's
/// change, for this long (µs).
pub const SETTLE_US: u64 = 3_000_000;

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
                // The last answer starts the streams now, not at the next tick: what the vehicle
                // sends next must follow from the messages, not from the wall clock (a lockstep
                // vehicle then switches its rates at the same simulated time in every run).
                if self.reader.as_ref().is_some_and(ParamReader::is_done) {
                    self.finish_reading(now_us, out);
                }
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
            let Some(v) = VehicleInfo::from_heartbeat(header, hb, self.config.target) else {
                return;
            };
            let autopilot = v.autopilot;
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
        if done {
            self.finish_reading(now_us, out);
        }
    }

    /// Every parameter answered or given up: writing checked against them, streams asked for.
    fn finish_reading(&mut self, now_us: u64, out: &mut Vec<SessionAction>) {
        let Some(vehicle) = self.vehicle else { return };
        if self.params_done {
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
mod tests;
