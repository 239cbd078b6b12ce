//! Asking the vehicle for the messages the estimator needs, at set rates, and checking the rates
//! that really arrive.
//!
//! - Requests: MAV_CMD_SET_MESSAGE_INTERVAL in a COMMAND_LONG (param1 = message id, param2 =
//!   interval µs), one command in flight at a time because COMMAND_ACK does not say which message
//!   it acknowledges. No ACK within [`StreamRates::ack_timeout_us`] → the same command again with
//!   `confirmation` incremented, up to [`StreamRates::command_tries`] sends. MAV_RESULT_UNSUPPORTED
//!   (ArduPilot before 4.0) → REQUEST_DATA_STREAM for the message's stream group instead, with a
//!   warning event, for every message still to request.
//! - Messages: ArduPilot RAW_IMU (+ SCALED_IMU2 when asked for), PX4 HIGHRES_IMU;
//!   ATTITUDE_QUATERNION; GPS_RAW_INT; EXTENDED_SYS_STATE.
//! - The IMU is asked for at ≥ 4 × the accelerometer filter cutoff (INS_ACCEL_FILTER /
//!   IMU_ACCEL_CUTOFF): below that, integrating the sampled, filtered IMU no longer gives the
//!   delta-velocity the EKF sees (domain notes, "Sampled, filtered IMUs"). ArduPilot caps a
//!   stream at 0.8 · SCHED_LOOP_RATE, so the request is capped there too, with a warning when the
//!   cap is below 4 × cutoff ([`imu_request_hz`]).
//! - Measured rates: every [`StreamRates::measure_window_us`], from the messages' own timestamps
//!   (vehicle time, so link buffering does not distort them): (count − 1) / (last − first).
//!   Another ground station can reset the rates (Mission Planner's REQUEST_DATA_STREAM resets whole
//!   groups, and MAVProxy asks for its own rates): a measured rate below
//!   [`StreamRates::low_fraction`] × the request is asked for again, and again for as long as it
//!   stays low, with the interval between re-requests doubling from one measurement window up to
//!   [`StreamRates::max_rerequest_interval_us`]. An event says so when the interval changes
//!   ([`SessionEvent::RateRerequest`]) and when the rate is back ([`SessionEvent::RateRestored`]),
//!   not at every re-request.

// REQUEST_DATA_STREAM is deprecated in common.xml; it is used here on purpose, only as the fallback
// for autopilots that answer SET_MESSAGE_INTERVAL with UNSUPPORTED.
#![allow(deprecated)]

use std::collections::{BTreeMap, VecDeque};

use mavlink::MavHeader;
use mavlink::dialects::ardupilotmega::{
    COMMAND_LONG_DATA, MavCmd, MavDataStream, MavMessage, MavResult, REQUEST_DATA_STREAM_DATA,
};
use serde::{Deserialize, Serialize};

use crate::link::capacity::FittedRates;
use crate::link::events::SessionEvent;
use crate::link::message_id;
use crate::link::param_read::accel_cutoff_param;
use crate::params::Autopilot;

/// The rates asked for and the timing of the requests.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StreamRates {
    /// IMU (RAW_IMU / HIGHRES_IMU) rate (Hz, default 100); raised to 4 × the accelerometer filter
    /// cutoff when that is higher, capped as the autopilot caps.
    pub imu_hz: f64,
    /// Also ask for SCALED_IMU2 (ArduPilot's second IMU) at the IMU rate (default false: it doubles
    /// the IMU bandwidth on a telemetry radio).
    pub secondary_imu: bool,
    /// ATTITUDE_QUATERNION rate (Hz, default 50).
    pub attitude_hz: f64,
    /// GPS_RAW_INT rate (Hz, default 10).
    pub gps_hz: f64,
    /// EXTENDED_SYS_STATE rate (Hz, default 2).
    pub ext_sys_state_hz: f64,
    /// Wait for a COMMAND_ACK this long before resending (µs, default 1 s).
    pub ack_timeout_us: u64,
    /// SET_MESSAGE_INTERVAL sends per message at most (default 3).
    pub command_tries: u32,
    /// Rates are measured over windows this long (µs, default 5 s).
    pub measure_window_us: u64,
    /// A measured rate below this fraction of the request is asked for again (default 0.8).
    pub low_fraction: f64,
    /// Longest interval between two re-requests of a stream whose rate stays low (µs, default
    /// 30 s); the first comes after one measurement window and each next one doubles it.
    pub max_rerequest_interval_us: u64,
}

impl Default for StreamRates {
    fn default() -> Self {
        Self {
            imu_hz: 100.0,
            secondary_imu: false,
            attitude_hz: 50.0,
            gps_hz: 10.0,
            ext_sys_state_hz: 2.0,
            ack_timeout_us: 1_000_000,
            command_tries: 3,
            measure_window_us: 5_000_000,
            low_fraction: 0.8,
            max_rerequest_interval_us: 30_000_000,
        }
    }
}

/// How a stream was asked for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RequestMethod {
    /// MAV_CMD_SET_MESSAGE_INTERVAL.
    SetMessageInterval,
    /// REQUEST_DATA_STREAM of the message's group (old ArduPilot).
    RequestDataStream,
}

/// Where a stream's request stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RequestState {
    /// Waiting to be sent.
    Queued,
    /// Sent, waiting for COMMAND_ACK.
    AwaitingAck,
    /// Accepted (or sent as REQUEST_DATA_STREAM, which has no ACK).
    Accepted,
    /// Refused, unanswered, or without a fallback.
    Refused,
}

/// One stream as the report shows it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StreamStatus {
    /// The message asked for.
    pub message: &'static str,
    /// The message measured (ATTITUDE for ATTITUDE_QUATERNION in the REQUEST_DATA_STREAM fallback).
    pub measured_message: &'static str,
    /// Rate asked for (Hz).
    pub requested_hz: f64,
    /// Rate measured in the last complete window (Hz), if any.
    pub measured_hz: Option<f64>,
    /// The clock `measured_hz` is on.
    pub clock: RateClock,
    /// How it was asked for.
    pub method: RequestMethod,
    /// Where the request stands.
    pub state: RequestState,
    /// The last COMMAND_ACK result other than ACCEPTED, if any.
    pub result: Option<String>,
    /// Re-requests after a rate drop.
    pub rerequests: u32,
    /// While the rate is low: seconds between re-requests now (doubling up to the configured
    /// maximum).
    pub rerequest_interval_s: Option<f64>,
}

/// The IMU rate to ask for (Hz) and, when the autopilot's cap is below 4 × the accelerometer
/// cutoff, that cap. `params` are the vehicle's parameters as read.
pub fn imu_request_hz(autopilot: Autopilot, configured_hz: f64, params: &BTreeMap<String, f64>) -> (f64, Option<f64>) {
    let cutoff_hz = params
        .get(accel_cutoff_param(autopilot))
        .copied()
        .filter(|c| c.is_finite() && *c > 0.0);
    let wanted_hz = cutoff_hz.map_or(configured_hz, |c| configured_hz.max(4.0 * c));
    let cap_hz = match autopilot {
        // GCS_MAVLINK::set_message_interval: never faster than 0.8 × the main loop.
        Autopilot::Ardupilot => params
            .get("SCHED_LOOP_RATE")
            .copied()
            .filter(|r| r.is_finite() && *r > 0.0)
            .map(|r| 0.8 * r),
        Autopilot::Px4 => None,
    };
    match cap_hz {
        Some(cap) if wanted_hz > cap => {
            let limited = cutoff_hz.is_some_and(|c| 4.0 * c > cap);
            (cap, limited.then_some(cap))
        }
        _ => (wanted_hz, None),
    }
}

/// RAW_IMU, SCALED_IMU2, SCALED_IMU3, HIGHRES_IMU.
fn is_imu_id(id: u32) -> bool {
    matches!(id, 27 | 116 | 129 | 105)
}

/// Whether `msg` is an IMU sample (the streams [`Streams::imu_in_force`] is about).
pub fn is_imu_message(msg: &MavMessage) -> bool {
    is_imu_id(message_id(msg))
}

/// The vehicle-time stamp of a message (µs), for rate measurement.
pub(crate) fn vehicle_time_us(msg: &MavMessage) -> Option<u64> {
    Some(match msg {
        MavMessage::RAW_IMU(m) => m.time_usec,
        MavMessage::HIGHRES_IMU(m) => m.time_usec,
        MavMessage::SCALED_IMU2(m) => u64::from(m.time_boot_ms) * 1000,
        MavMessage::ATTITUDE_QUATERNION(m) => u64::from(m.time_boot_ms) * 1000,
        MavMessage::ATTITUDE(m) => u64::from(m.time_boot_ms) * 1000,
        MavMessage::GPS_RAW_INT(m) => m.time_usec,
        _ => return None,
    })
}

/// Which clock a stream's rate was measured on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RateClock {
    /// The vehicle's own time: the message's stamp, or (for a message without one, such as
    /// EXTENDED_SYS_STATE) the newest stamp the vehicle sent before it. A simulated vehicle
    /// running faster than real time then reads its own rate, like every other stream.
    #[default]
    Vehicle,
    /// The receive time: nothing from the vehicle carried a stamp yet.
    Wall,
}

/// Message counts of one measurement window.
#[derive(Debug, Clone, Copy, Default)]
struct Meter {
    count: u64,
    first_t_us: Option<u64>,
    last_t_us: Option<u64>,
    /// Some message of the window was counted at receive time.
    wall: bool,
}

impl Meter {
    fn add(&mut self, t_us: u64, clock: RateClock) {
        self.wall |= clock == RateClock::Wall;
        if let Some(last) = self.last_t_us
            && t_us < last
        {
            // The vehicle clock went back (reboot): start the window again.
            *self = Self::default();
        }
        self.count += 1;
        self.first_t_us.get_or_insert(t_us);
        self.last_t_us = Some(t_us);
    }

    /// The rate (Hz): (count − 1) / (last − first) in vehicle time; with fewer than two stamps,
    /// count / the window's receive-time length.
    fn rate_hz(&self, window_us: u64) -> f64 {
        match (self.first_t_us, self.last_t_us) {
            (Some(a), Some(b)) if self.count >= 2 && b > a => (self.count - 1) as f64 / ((b - a) as f64 * 1e-6),
            _ => self.count as f64 / (window_us as f64 * 1e-6),
        }
    }
}

#[derive(Debug, Clone)]
struct Stream {
    message: &'static str,
    message_id: u32,
    measured_message: &'static str,
    measured_id: u32,
    rate_hz: f64,
    method: RequestMethod,
    state: RequestState,
    confirmation: u8,
    sends: u32,
    sent_us: u64,
    result: Option<String>,
    meter: Meter,
    measured_hz: Option<f64>,
    clock: RateClock,
    rerequests: u32,
    /// Interval between re-requests while the rate is low (µs; 0: the rate is fine).
    backoff_us: u64,
    /// No re-request before this (µs).
    next_rerequest_us: u64,
    last_request_us: Option<u64>,
}

/// The stream requests and rate checks of one vehicle (see the module doc).
#[derive(Debug, Clone)]
pub struct Streams {
    target_system: u8,
    target_component: u8,
    autopilot: Autopilot,
    config: StreamRates,
    streams: Vec<Stream>,
    queue: VecDeque<usize>,
    in_flight: Option<usize>,
    fallback: bool,
    window_start_us: Option<u64>,
    /// The newest vehicle time stamp seen (µs), for messages that carry none.
    vehicle_time_us: Option<u64>,
}

/// The REQUEST_DATA_STREAM group ArduPilot sends a message in, and the message it really sends.
fn ardupilot_group(message_id: u32) -> Option<(MavDataStream, &'static str, u32)> {
    match message_id {
        27 => Some((MavDataStream::MAV_DATA_STREAM_RAW_SENSORS, "RAW_IMU", 27)),
        116 => Some((MavDataStream::MAV_DATA_STREAM_RAW_SENSORS, "SCALED_IMU2", 116)),
        24 => Some((MavDataStream::MAV_DATA_STREAM_EXTENDED_STATUS, "GPS_RAW_INT", 24)),
        // EXTRA1 carries ATTITUDE, not ATTITUDE_QUATERNION; the pipeline takes either.
        31 => Some((MavDataStream::MAV_DATA_STREAM_EXTRA1, "ATTITUDE", 30)),
        _ => None,
    }
}

impl Streams {
    /// The streams for `autopilot` with the IMU rate from the vehicle's `params`; every request
    /// queued. Events (IMU rate limited by the autopilot's cap) go to `events`.
    pub fn new(
        target: (u8, u8),
        autopilot: Autopilot,
        config: &StreamRates,
        params: &BTreeMap<String, f64>,
        events: &mut Vec<SessionEvent>,
    ) -> Self {
        let (imu_hz, cap) = imu_request_hz(autopilot, config.imu_hz, params);
        if let Some(cap_hz) = cap {
            events.push(SessionEvent::ImuRateLimited {
                wanted_hz: 4.0 * params.get(accel_cutoff_param(autopilot)).copied().unwrap_or(0.0),
                cap_hz,
            });
        }
        let mut list: Vec<(&'static str, u32, f64)> = Vec::new();
        match autopilot {
            Autopilot::Ardupilot => {
                list.push(("RAW_IMU", 27, imu_hz));
                if config.secondary_imu {
                    list.push(("SCALED_IMU2", 116, imu_hz));
                }
            }
            Autopilot::Px4 => list.push(("HIGHRES_IMU", 105, imu_hz)),
        }
        list.push(("ATTITUDE_QUATERNION", 31, config.attitude_hz));
        list.push(("GPS_RAW_INT", 24, config.gps_hz));
        list.push(("EXTENDED_SYS_STATE", 245, config.ext_sys_state_hz));
        let streams = list
            .into_iter()
            .filter(|(_, _, hz)| hz.is_finite() && *hz > 0.0)
            .map(|(message, id, rate_hz)| Stream {
                message,
                message_id: id,
                measured_message: message,
                measured_id: id,
                rate_hz,
                method: RequestMethod::SetMessageInterval,
                state: RequestState::Queued,
                confirmation: 0,
                sends: 0,
                sent_us: 0,
                result: None,
                meter: Meter::default(),
                clock: RateClock::Vehicle,
                measured_hz: None,
                rerequests: 0,
                backoff_us: 0,
                next_rerequest_us: 0,
                last_request_us: None,
            })
            .collect::<Vec<_>>();
        let queue = (0..streams.len()).collect();
        Self {
            target_system: target.0,
            target_component: target.1,
            autopilot,
            config: config.clone(),
            streams,
            queue,
            in_flight: None,
            fallback: false,
            window_start_us: None,
            vehicle_time_us: None,
        }
    }

    /// Queues every request again (after a reboot the vehicle has forgotten them).
    pub fn request_all(&mut self) {
        self.in_flight = None;
        self.queue = (0..self.streams.len()).collect();
        for s in &mut self.streams {
            s.state = RequestState::Queued;
            s.rerequests = 0;
            s.backoff_us = 0;
            s.next_rerequest_us = 0;
        }
    }

    /// True once every IMU stream's request has been answered (accepted, or refused for good):
    /// from then on the IMU arrives at the rate it will keep (see [`is_imu_message`]).
    pub fn imu_in_force(&self) -> bool {
        self.streams
            .iter()
            .filter(|s| is_imu_id(s.message_id))
            .all(|s| matches!(s.state, RequestState::Accepted | RequestState::Refused))
    }

    /// The IMU, attitude and GPS rates asked for now (Hz; 0 for a stream not asked for).
    pub fn estimator_rates(&self) -> FittedRates {
        let rate = |ids: &[u32]| {
            self.streams
                .iter()
                .filter(|s| ids.contains(&s.message_id))
                .map(|s| s.rate_hz)
                .fold(0.0, f64::max)
        };
        FittedRates {
            imu_hz: rate(&[27, 105]),
            attitude_hz: rate(&[31]),
            gps_hz: rate(&[24]),
        }
    }

    /// Every stream asked for as (message id measured, rate Hz), for the link's byte budget.
    pub fn requested(&self) -> Vec<(u32, f64)> {
        self.streams.iter().map(|s| (s.measured_id, s.rate_hz)).collect()
    }

    /// Asks for the IMU, attitude and GPS at `rates` instead (a link that cannot carry the
    /// configured ones): every stream whose rate changes is requested again.
    pub fn refit(&mut self, rates: FittedRates) {
        for i in 0..self.streams.len() {
            let s = &mut self.streams[i];
            let new_hz = match s.message_id {
                27 | 116 | 105 => rates.imu_hz,
                31 => rates.attitude_hz,
                24 => rates.gps_hz,
                _ => continue,
            };
            if (new_hz - s.rate_hz).abs() < 0.5 || new_hz <= 0.0 {
                continue;
            }
            s.rate_hz = new_hz;
            s.state = RequestState::Queued;
            s.backoff_us = 0;
            s.next_rerequest_us = 0;
            if self.in_flight != Some(i) && !self.queue.contains(&i) {
                self.queue.push_back(i);
            }
        }
    }

    /// The streams, for the report.
    pub fn status(&self) -> Vec<StreamStatus> {
        self.streams
            .iter()
            .map(|s| StreamStatus {
                message: s.message,
                measured_message: s.measured_message,
                requested_hz: s.rate_hz,
                measured_hz: s.measured_hz,
                clock: s.clock,
                method: s.method,
                state: s.state,
                result: s.result.clone(),
                rerequests: s.rerequests,
                rerequest_interval_s: (s.backoff_us > 0).then_some(s.backoff_us as f64 * 1e-6),
            })
            .collect()
    }

    fn command(&self, s: &Stream) -> MavMessage {
        MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: s.message_id as f32,
            param2: (1e6 / s.rate_hz).round() as f32,
            param3: 0.0,
            param4: 0.0,
            param5: 0.0,
            param6: 0.0,
            // response target 0: the flight stack's default (the link the request came from)
            param7: 0.0,
            command: MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
            target_system: self.target_system,
            target_component: self.target_component,
            confirmation: s.confirmation,
        })
    }

    fn data_stream(&self, group: MavDataStream, rate_hz: f64) -> MavMessage {
        MavMessage::REQUEST_DATA_STREAM(REQUEST_DATA_STREAM_DATA {
            req_message_rate: rate_hz.round().clamp(1.0, f64::from(u16::MAX)) as u16,
            target_system: self.target_system,
            target_component: self.target_component,
            req_stream_id: group,
            start_stop: 1,
        })
    }

    /// Sends the REQUEST_DATA_STREAM fallback for stream `i` (or marks it refused when the
    /// message has no group).
    fn send_fallback(&mut self, i: usize, now_us: u64, out: &mut Vec<MavMessage>, events: &mut Vec<SessionEvent>) {
        let group = match self.autopilot {
            Autopilot::Ardupilot => ardupilot_group(self.streams[i].message_id),
            Autopilot::Px4 => None,
        };
        let s = &mut self.streams[i];
        s.method = RequestMethod::RequestDataStream;
        s.last_request_us = Some(now_us);
        match group {
            Some((group, measured, measured_id)) => {
                s.state = RequestState::Accepted;
                s.measured_message = measured;
                s.measured_id = measured_id;
                let rate_hz = s.rate_hz;
                events.push(SessionEvent::StreamFallback {
                    message: s.message,
                    stream: format!("{group:?}"),
                    rate_hz,
                });
                out.push(self.data_stream(group, rate_hz));
            }
            None => {
                s.state = RequestState::Refused;
                events.push(SessionEvent::StreamRefused {
                    message: s.message,
                    result: "no REQUEST_DATA_STREAM group".into(),
                });
            }
        }
    }

    /// A received message from the target system: COMMAND_ACKs and rate counting.
    pub fn on_message(
        &mut self,
        now_us: u64,
        header: &MavHeader,
        msg: &MavMessage,
        out: &mut Vec<MavMessage>,
        events: &mut Vec<SessionEvent>,
    ) {
        if header.system_id != u32::from(self.target_system) {
            return;
        }
        if let MavMessage::COMMAND_ACK(ack) = msg {
            if ack.command == MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL
                && let Some(i) = self.in_flight
            {
                self.on_ack(i, ack.result, now_us, out, events);
                // The next request goes out on the answer, not at the next tick, so the
                // vehicle's rates change at points fixed by the messages alone.
                self.send_queued(now_us, out, events);
            }
            return;
        }
        let id = message_id(msg);
        // One clock for every stream: the vehicle's (a stamp-less message at the newest stamp
        // before it); the receive time only before any stamp arrived.
        // (GPS_RAW_INT's stamp may be Unix time, not boot time: it measures its own stream only.)
        if let Some(t) = vehicle_time_us(msg).filter(|_| !matches!(msg, MavMessage::GPS_RAW_INT(_))) {
            self.vehicle_time_us = Some(t);
        }
        let own_stamp = vehicle_time_us(msg).filter(|_| matches!(msg, MavMessage::GPS_RAW_INT(_)));
        let (t_us, clock) = match own_stamp.or(self.vehicle_time_us) {
            Some(t) => (t, RateClock::Vehicle),
            None => (now_us, RateClock::Wall),
        };
        for s in self.streams.iter_mut().filter(|s| s.measured_id == id) {
            s.meter.add(t_us, clock);
        }
    }

    fn on_ack(
        &mut self,
        i: usize,
        result: MavResult,
        now_us: u64,
        out: &mut Vec<MavMessage>,
        events: &mut Vec<SessionEvent>,
    ) {
        match result {
            MavResult::MAV_RESULT_ACCEPTED => {
                let s = &mut self.streams[i];
                s.state = RequestState::Accepted;
                events.push(SessionEvent::StreamAccepted {
                    message: s.message,
                    rate_hz: s.rate_hz,
                });
                self.in_flight = None;
            }
            MavResult::MAV_RESULT_IN_PROGRESS => {}
            MavResult::MAV_RESULT_TEMPORARILY_REJECTED => {
                // resent by on_tick after the timeout, counting as a try
                self.streams[i].result = Some("temporarily_rejected".into());
            }
            MavResult::MAV_RESULT_UNSUPPORTED if self.autopilot == Autopilot::Ardupilot => {
                self.in_flight = None;
                self.fallback = true;
                self.streams[i].result = Some("unsupported".into());
                self.send_fallback(i, now_us, out, events);
            }
            other => {
                let s = &mut self.streams[i];
                let result = format!("{other:?}")
                    .trim_start_matches("MAV_RESULT_")
                    .to_ascii_lowercase();
                s.state = RequestState::Refused;
                s.result = Some(result.clone());
                events.push(SessionEvent::StreamRefused {
                    message: s.message,
                    result,
                });
                self.in_flight = None;
            }
        }
    }

    /// Time passing: sends the next request, resends an unacknowledged one, and at the end of
    /// every measurement window checks the rates. Nothing happens while not `link_ok`: during a
    /// link loss every rate is zero and every command unanswered.
    pub fn on_tick(&mut self, now_us: u64, link_ok: bool, out: &mut Vec<MavMessage>, events: &mut Vec<SessionEvent>) {
        if !link_ok {
            // Commands sent into a lost link would only use up their tries.
            self.check_rates(now_us, false, events);
            return;
        }
        if let Some(i) = self.in_flight
            && now_us.saturating_sub(self.streams[i].sent_us) >= self.config.ack_timeout_us
        {
            if self.streams[i].sends < self.config.command_tries {
                self.send_command(i, now_us, Send::Again, out);
            } else {
                let s = &mut self.streams[i];
                s.state = RequestState::Refused;
                let result = s.result.get_or_insert_with(|| "no_ack".into()).clone();
                events.push(SessionEvent::StreamRefused {
                    message: s.message,
                    result,
                });
                self.in_flight = None;
            }
        }
        self.send_queued(now_us, out, events);
        self.check_rates(now_us, link_ok, events);
    }

    /// Sends the next queued request while none is in flight (all of them in fallback mode,
    /// where nothing is acknowledged).
    fn send_queued(&mut self, now_us: u64, out: &mut Vec<MavMessage>, events: &mut Vec<SessionEvent>) {
        while self.in_flight.is_none() {
            let Some(i) = self.queue.pop_front() else { break };
            if self.fallback {
                self.send_fallback(i, now_us, out, events);
                continue;
            }
            self.send_command(i, now_us, Send::First, out);
            self.in_flight = Some(i);
        }
    }

    /// Sends stream `i`'s SET_MESSAGE_INTERVAL: a new request (confirmation 0, one send), or the
    /// same again after an ACK timeout (confirmation and sends counted up).
    fn send_command(&mut self, i: usize, now_us: u64, send: Send, out: &mut Vec<MavMessage>) {
        let s = &mut self.streams[i];
        match send {
            Send::First => {
                s.state = RequestState::AwaitingAck;
                s.confirmation = 0;
                s.sends = 1;
                s.last_request_us = Some(now_us);
                s.method = RequestMethod::SetMessageInterval;
            }
            Send::Again => {
                s.confirmation = s.confirmation.wrapping_add(1);
                s.sends += 1;
            }
        }
        s.sent_us = now_us;
        out.push(self.command(&self.streams[i]));
    }

    /// A stream whose measured rate is below the request: re-requested now if its backoff has
    /// passed, and the next re-request put one (doubled) interval later. Says so when the
    /// interval changes.
    fn rerequest_low(&mut self, i: usize, now_us: u64, measured_hz: f64, events: &mut Vec<SessionEvent>) {
        let (window_us, max_us) = (
            self.config.measure_window_us,
            self.config.max_rerequest_interval_us.max(self.config.measure_window_us),
        );
        let s = &mut self.streams[i];
        if now_us < s.next_rerequest_us {
            return;
        }
        let interval_us = if s.backoff_us == 0 {
            window_us
        } else {
            s.backoff_us.saturating_mul(2).min(max_us)
        };
        if interval_us != s.backoff_us {
            events.push(SessionEvent::RateRerequest {
                message: s.message,
                requested_hz: s.rate_hz,
                measured_hz,
                next_in_s: interval_us as f64 * 1e-6,
            });
        }
        s.backoff_us = interval_us;
        s.next_rerequest_us = now_us.saturating_add(interval_us);
        s.rerequests += 1;
        s.state = RequestState::Queued;
        self.queue.push_back(i);
    }

    fn check_rates(&mut self, now_us: u64, link_ok: bool, events: &mut Vec<SessionEvent>) {
        let window_us = self.config.measure_window_us;
        let start = *self.window_start_us.get_or_insert(now_us);
        if !link_ok {
            self.window_start_us = Some(now_us);
            for s in &mut self.streams {
                s.meter = Meter::default();
            }
            return;
        }
        if now_us.saturating_sub(start) < window_us {
            return;
        }
        let elapsed_us = now_us - start;
        self.window_start_us = Some(now_us);
        for i in 0..self.streams.len() {
            let s = &mut self.streams[i];
            let rate_hz = s.meter.rate_hz(elapsed_us);
            s.clock = if s.meter.wall {
                RateClock::Wall
            } else {
                RateClock::Vehicle
            };
            s.meter = Meter::default();
            let changed = s
                .measured_hz
                .is_none_or(|m| (rate_hz - m).abs() > 0.2 * m.max(rate_hz).max(1e-9));
            if changed {
                events.push(SessionEvent::RateChange {
                    message: s.measured_message,
                    from_hz: s.measured_hz,
                    to_hz: rate_hz,
                });
            }
            s.measured_hz = Some(rate_hz);
            // A request younger than a window has not had its effect yet.
            let settled = s.last_request_us.is_some_and(|t| now_us.saturating_sub(t) >= window_us);
            if s.state != RequestState::Accepted || !settled {
                continue;
            }
            if rate_hz >= self.config.low_fraction * s.rate_hz {
                if s.backoff_us > 0 {
                    events.push(SessionEvent::RateRestored {
                        message: s.message,
                        measured_hz: rate_hz,
                        rerequests: s.rerequests,
                    });
                }
                s.backoff_us = 0;
                s.next_rerequest_us = 0;
                continue;
            }
            self.rerequest_low(i, now_us, rate_hz, events);
        }
    }
}

/// Which send of a SET_MESSAGE_INTERVAL: the first of a request, or a resend after a timeout.
#[derive(Debug, Clone, Copy)]
enum Send {
    First,
    Again,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::test_support::hdr;
    use mavlink::dialects::ardupilotmega::{COMMAND_ACK_DATA, RAW_IMU_DATA};

    const S: u64 = 1_000_000;

    fn ack(result: MavResult) -> MavMessage {
        MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
            command: MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
            result,
            progress: 0,
            result_param2: 0,
            target_system: 255,
            target_component: 191,
        })
    }

    fn raw_imu(t_us: u64) -> MavMessage {
        MavMessage::RAW_IMU(RAW_IMU_DATA {
            time_usec: t_us,
            ..RAW_IMU_DATA::default()
        })
    }

    fn params(pairs: &[(&str, f64)]) -> BTreeMap<String, f64> {
        pairs.iter().map(|(n, v)| (n.to_string(), *v)).collect()
    }

    fn commands(out: &[MavMessage]) -> Vec<&COMMAND_LONG_DATA> {
        out.iter()
            .filter_map(|m| match m {
                MavMessage::COMMAND_LONG(c) => Some(c),
                _ => None,
            })
            .collect()
    }

    fn ardupilot() -> (Streams, Vec<MavMessage>, Vec<SessionEvent>) {
        let mut ev = Vec::new();
        let p = params(&[("INS_ACCEL_FILTER", 20.0), ("SCHED_LOOP_RATE", 400.0)]);
        let s = Streams::new((1, 1), Autopilot::Ardupilot, &StreamRates::default(), &p, &mut ev);
        (s, Vec::new(), ev)
    }

    /// Five ticks, each request answered ACCEPTED.
    fn accept_every_request(s: &mut Streams, out: &mut Vec<MavMessage>, ev: &mut Vec<SessionEvent>) {
        for k in 0..5 {
            s.on_tick(k * 1000, true, out, ev);
            s.on_message(
                k * 1000 + 500,
                &hdr(1, 1),
                &ack(MavResult::MAV_RESULT_ACCEPTED),
                out,
                ev,
            );
        }
    }

    #[test]
    fn imu_rate_is_four_times_the_cutoff_capped_at_0_8_loop_rate() {
        let p = params(&[("INS_ACCEL_FILTER", 20.0), ("SCHED_LOOP_RATE", 400.0)]);
        assert_eq!(imu_request_hz(Autopilot::Ardupilot, 50.0, &p), (80.0, None));
        assert_eq!(imu_request_hz(Autopilot::Ardupilot, 100.0, &p), (100.0, None));
        // 50 Hz loop: cap 40 Hz, below 4 × 20 Hz
        let slow = params(&[("INS_ACCEL_FILTER", 20.0), ("SCHED_LOOP_RATE", 50.0)]);
        assert_eq!(imu_request_hz(Autopilot::Ardupilot, 100.0, &slow), (40.0, Some(40.0)));
        let px4 = params(&[("IMU_ACCEL_CUTOFF", 30.0)]);
        assert_eq!(imu_request_hz(Autopilot::Px4, 100.0, &px4), (120.0, None));
        assert_eq!(imu_request_hz(Autopilot::Px4, 100.0, &BTreeMap::new()), (100.0, None));
    }

    #[test]
    fn set_message_interval_goes_one_at_a_time_with_interval_in_us() {
        let (mut s, mut out, mut ev) = ardupilot();
        s.on_tick(0, true, &mut out, &mut ev);
        let c = commands(&out);
        assert_eq!(c.len(), 1);
        assert_eq!(c[0].command, MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL);
        assert_eq!((c[0].param1, c[0].param2, c[0].confirmation), (27.0, 10_000.0, 0));
        s.on_message(
            1000,
            &hdr(1, 1),
            &ack(MavResult::MAV_RESULT_ACCEPTED),
            &mut out,
            &mut ev,
        );
        s.on_tick(2000, true, &mut out, &mut ev);
        let c = commands(&out);
        assert_eq!(c.len(), 2);
        assert_eq!((c[1].param1, c[1].param2), (31.0, 20_000.0));
    }

    #[test]
    fn the_imu_is_in_force_once_its_request_is_answered() {
        let (mut s, mut out, mut ev) = ardupilot();
        assert!(!s.imu_in_force(), "queued");
        s.on_tick(0, true, &mut out, &mut ev);
        assert!(!s.imu_in_force(), "awaiting its ACK");
        s.on_message(
            1000,
            &hdr(1, 1),
            &ack(MavResult::MAV_RESULT_ACCEPTED),
            &mut out,
            &mut ev,
        );
        assert!(s.imu_in_force(), "RAW_IMU accepted (the other streams do not matter)");
        assert!(is_imu_message(&raw_imu(0)));
        assert!(!is_imu_message(&ack(MavResult::MAV_RESULT_ACCEPTED)));
    }

    #[test]
    fn ack_timeout_resends_with_confirmation_incremented_then_gives_up() {
        let (mut s, mut out, mut ev) = ardupilot();
        for k in 0..=30 {
            s.on_tick(k * S / 10, true, &mut out, &mut ev);
        }
        let c = commands(&out);
        // three sends of the first request (0, 1, 2), then the next message at 3 s
        assert_eq!(
            c.iter().map(|c| (c.param1, c.confirmation)).collect::<Vec<_>>()[..4],
            [(27.0, 0), (27.0, 1), (27.0, 2), (31.0, 0)]
        );
        assert!(
            ev.iter()
                .any(|e| matches!(e, SessionEvent::StreamRefused { message: "RAW_IMU", result } if result == "no_ack"))
        );
    }

    #[test]
    fn unsupported_falls_back_to_request_data_stream_with_a_warning() {
        let (mut s, mut out, mut ev) = ardupilot();
        s.on_tick(0, true, &mut out, &mut ev);
        s.on_message(
            1000,
            &hdr(1, 1),
            &ack(MavResult::MAV_RESULT_UNSUPPORTED),
            &mut out,
            &mut ev,
        );
        s.on_tick(2000, true, &mut out, &mut ev);
        let groups: Vec<(MavDataStream, u16)> = out
            .iter()
            .filter_map(|m| match m {
                MavMessage::REQUEST_DATA_STREAM(r) => Some((r.req_stream_id, r.req_message_rate)),
                _ => None,
            })
            .collect();
        assert_eq!(
            groups,
            [
                (MavDataStream::MAV_DATA_STREAM_RAW_SENSORS, 100),
                (MavDataStream::MAV_DATA_STREAM_EXTRA1, 50),
                (MavDataStream::MAV_DATA_STREAM_EXTENDED_STATUS, 10),
            ]
        );
        // only one SET_MESSAGE_INTERVAL was tried
        assert_eq!(commands(&out).len(), 1);
        assert!(
            ev.iter()
                .any(|e| matches!(e, SessionEvent::StreamFallback { message: "RAW_IMU", .. }))
        );
        let st = s.status();
        assert_eq!(st[1].measured_message, "ATTITUDE");
        assert_eq!(st[3].state, RequestState::Refused); // EXTENDED_SYS_STATE has no group
    }

    #[test]
    fn measured_rate_drop_is_asked_for_again_with_an_event() {
        let (mut s, mut out, mut ev) = ardupilot();
        // accept every request
        accept_every_request(&mut s, &mut out, &mut ev);
        assert_eq!(commands(&out).len(), 4);
        // 10 s of RAW_IMU at 100 Hz, then 10 s at 20 Hz (another GCS reset it); ticks every 100 ms
        let mut t = 10_000u64;
        for step in 0..200u64 {
            let hz = if step < 100 { 100 } else { 20 };
            for j in 0..(hz / 10) {
                let vt = step * 100_000 + j * (1_000_000 / hz);
                s.on_message(t, &hdr(1, 1), &raw_imu(vt), &mut out, &mut ev);
            }
            t += 100_000;
            s.on_tick(t, true, &mut out, &mut ev);
        }
        // the IMU's re-requests, each with the rate measured (the other streams, silent here, are
        // asked for again too)
        let imu: Vec<f64> = ev
            .iter()
            .filter_map(|e| match e {
                SessionEvent::RateRerequest {
                    message: "RAW_IMU",
                    requested_hz,
                    measured_hz,
                    ..
                } => {
                    assert_eq!(*requested_hz, 100.0);
                    Some(*measured_hz)
                }
                _ => None,
            })
            .collect();
        assert!(!imu.is_empty(), "{ev:?}");
        // the 100 Hz windows measured ≈ 100 Hz and raised none; the first is at the drop to 20 Hz
        assert!(imu.iter().all(|hz| (hz - 20.0).abs() < 0.5), "{imu:?}");
        // a new request (confirmation 0) per re-request; unacknowledged ones are resent
        let imu_requests = commands(&out)
            .iter()
            .filter(|c| c.param1 == 27.0 && c.confirmation == 0)
            .count();
        assert_eq!(imu_requests, 1 + imu.len());
        assert!(s.status()[0].rerequests >= 1);
    }

    /// Accepts every queued request at `t` and feeds `hz` of RAW_IMU for one 100 ms tick.
    fn tick_with_imu(s: &mut Streams, t: u64, hz: u64, out: &mut Vec<MavMessage>, ev: &mut Vec<SessionEvent>) {
        for j in 0..(hz / 10) {
            s.on_message(t, &hdr(1, 1), &raw_imu(t + j * (1_000_000 / hz)), out, ev);
        }
        s.on_tick(t, true, out, ev);
        s.on_message(t, &hdr(1, 1), &ack(MavResult::MAV_RESULT_ACCEPTED), out, ev);
    }

    #[test]
    fn a_rate_that_stays_low_is_asked_for_again_and_again_with_doubling_intervals() {
        // Regression: after three re-requests the stream was given up, so behind MAVProxy (which
        // keeps asking for its own lower rates) the IMU stayed low for the rest of the run.
        let (mut s, mut out, mut ev) = ardupilot();
        // 10 s at 100 Hz, then 150 s at 20 Hz, then 20 s at 100 Hz again.
        let mut t = 0u64;
        while t < 180 * S {
            let hz = if (10 * S..160 * S).contains(&t) { 20 } else { 100 };
            tick_with_imu(&mut s, t, hz, &mut out, &mut ev);
            t += S / 10;
        }
        let imu_requests = commands(&out)
            .iter()
            .filter(|c| c.param1 == 27.0 && c.confirmation == 0)
            .count();
        let intervals: Vec<f64> = ev
            .iter()
            .filter_map(|e| match e {
                SessionEvent::RateRerequest {
                    message: "RAW_IMU",
                    next_in_s,
                    ..
                } => Some(*next_in_s),
                _ => None,
            })
            .collect();
        // One event per change of the interval: 5, 10, 20, then 30 s (the cap) from then on.
        assert_eq!(intervals, [5.0, 10.0, 20.0, 30.0], "{ev:?}");
        // Re-requests went on at the cap: 150 s low = 5 + 10 + 20 + 30 + 30 + 30 + … , more than
        // the three of the old rule.
        let rerequests = imu_requests - 1;
        assert!((6..=9).contains(&rerequests), "{rerequests} re-requests");
        assert_eq!(s.status()[0].rerequests as usize, rerequests);
        // The recovery is said once, and the backoff is over.
        let restored: Vec<_> = ev
            .iter()
            .filter(|e| matches!(e, SessionEvent::RateRestored { message: "RAW_IMU", .. }))
            .collect();
        assert_eq!(restored.len(), 1, "{ev:?}");
        assert_eq!(s.status()[0].rerequest_interval_s, None);
    }

    #[test]
    fn no_rate_check_while_the_link_is_down() {
        let (mut s, mut out, mut ev) = ardupilot();
        accept_every_request(&mut s, &mut out, &mut ev);
        for k in 1..200 {
            s.on_tick(k * S / 10, false, &mut out, &mut ev);
        }
        assert!(!ev.iter().any(|e| matches!(e, SessionEvent::RateRerequest { .. })));
        assert_eq!(commands(&out).len(), 4);
    }
}
