//! MAVLink messages of one vehicle → ingestion events, with the state that needs (which system
//! is the vehicle, its autopilot, its armed and landed state, the Unix time of its boot).
//!
//! This is the front half of [`crate::pipeline::Pipeline::push_message`] (the pipeline
//! holds one), and it serves consumers that need the events themselves rather than an estimate:
//! the at-rest calibration of a tlog or of a live link ([`crate::at_rest`]) finds still segments
//! in them and feeds its own zero-velocity pipeline. Every message is turned into an event by the
//! one pure [`decode`] function; the rules around it (see the pipeline's module doc, "Which
//! vehicle"):
//! - the vehicle is the system id of the first autopilot HEARTBEAT, or else of the first IMU or
//!   attitude message; IMU, attitude and the autopilot's own position from other systems are
//!   skipped, external-pose feedback (motion capture, vision, odometry) is taken from any;
//! - HEARTBEAT gives the autopilot and the armed flag, EXTENDED_SYS_STATE the landed state, each
//!   as an [`Event::Flight`] when it changes, stamped with the latest vehicle time seen;
//! - PARAM_VALUE gives the vehicle's parameters (PX4 integers decoded bytewise);
//! - a `time_usec` in Unix time is put on boot time with the Unix time at boot estimated from
//!   the receive times of boot-stamped IMU and attitude messages.

use mavlink::dialects::ardupilotmega::{MavLandedState, MavMessage, MavModeFlag};
use mavlink::{MavHeader, Message};

use crate::ingest::decode::autopilot_of;
use crate::ingest::decode::{DecodeOptions, Decoded, Reject, decode};
use crate::ingest::event::{Event, FlightState, LandedState};
use crate::ingest::sequence::{SequenceMonitor, SequenceReport};
use crate::params::Autopilot;

/// What one message gave.
#[derive(Debug, Clone, PartialEq)]
pub enum MessageItem {
    /// An ingestion event of the vehicle.
    Event(Event),
    /// A vehicle parameter (PARAM_VALUE).
    Param {
        /// Its name.
        name: String,
        /// Its value.
        value: f64,
    },
    /// A message ingestion uses whose content cannot be trusted.
    Rejected(Reject),
    /// A vehicle-only message from another system id.
    OtherSystem,
    /// Nothing ingestion uses.
    Ignored,
}

/// Turns the messages of a stream (a tlog, a live link) into the vehicle's events.
#[derive(Debug, Clone)]
pub struct MessageEvents {
    decode: DecodeOptions,
    /// The autopilot given (a configuration).
    given: Option<Autopilot>,
    /// The autopilot the vehicle's HEARTBEAT names.
    seen: Option<Autopilot>,
    vehicle_system_id: Option<u32>,
    flight: FlightState,
    /// Sequence gaps of every sender, attributed to the timed streams.
    sequence: SequenceMonitor,
}

impl MessageEvents {
    /// A decoder for a vehicle whose autopilot is `autopilot` when known: RAW_IMU is read as
    /// milli-g unless it is PX4 (whose RAW_IMU holds raw counts and is refused), as the pipeline
    /// does for a configuration of that autopilot.
    pub fn new(autopilot: Option<Autopilot>) -> Self {
        MessageEvents {
            decode: DecodeOptions {
                raw_imu_is_milli_g: autopilot != Some(Autopilot::Px4),
                ..DecodeOptions::default()
            },
            given: autopilot,
            seen: None,
            vehicle_system_id: None,
            flight: FlightState {
                time_us: 0,
                armed: None,
                landed: None,
            },
            sequence: SequenceMonitor::default(),
        }
    }

    /// The link's sequence gaps so far, per sender and per timed stream.
    pub fn sequence_report(&self) -> SequenceReport {
        self.sequence.report()
    }

    /// The vehicle's autopilot: the one its HEARTBEAT names, else the one given.
    pub fn autopilot(&self) -> Option<Autopilot> {
        self.seen.or(self.given)
    }

    /// The autopilot the vehicle's HEARTBEAT named, once seen.
    pub fn seen_autopilot(&self) -> Option<Autopilot> {
        self.seen
    }

    /// One message as received at `rx_unix_us` (the tlog's stamp, or the wall clock live).
    pub fn push(&mut self, rx_unix_us: u64, header: &MavHeader, msg: &MavMessage) -> MessageItem {
        let item = self.item(rx_unix_us, header, msg);
        // The message's own time, for the streams that have one: the sequence monitor needs it
        // to tell which stream lost the frames of a sequence gap.
        let time_us = match &item {
            MessageItem::Event(e) if !matches!(e, Event::Flight(_)) => Some(e.time_us()),
            _ => None,
        };
        self.sequence.push(
            header.system_id,
            header.component_id,
            header.sequence,
            msg.message_id(),
            msg.message_name(),
            time_us,
        );
        item
    }

    fn item(&mut self, rx_unix_us: u64, header: &MavHeader, msg: &MavMessage) -> MessageItem {
        let from_vehicle = self.vehicle_system_id.is_none_or(|v| v == header.system_id);
        match msg {
            MavMessage::PARAM_VALUE(p) if from_vehicle => {
                let Ok(name) = p.param_id.to_str() else {
                    return MessageItem::Ignored;
                };
                // PX4 sends integer parameters as the bytes of the integer in the float field.
                let value = crate::ingest::decode::param_value(self.autopilot().unwrap_or(Autopilot::Ardupilot), p);
                return MessageItem::Param {
                    name: name.trim_end_matches('\0').to_string(),
                    value,
                };
            }
            MavMessage::HEARTBEAT(h) if from_vehicle => {
                let Some(ap) = autopilot_of(msg) else {
                    return MessageItem::Ignored; // a ground station, a gimbal, a companion computer
                };
                self.seen.get_or_insert(ap);
                self.vehicle_system_id.get_or_insert(header.system_id);
                let armed = h.base_mode.contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
                if self.flight.armed == Some(armed) {
                    return MessageItem::Ignored;
                }
                self.flight.armed = Some(armed);
                return MessageItem::Event(Event::Flight(self.flight));
            }
            MavMessage::EXTENDED_SYS_STATE(s) if from_vehicle => {
                self.flight.landed = match s.landed_state {
                    MavLandedState::MAV_LANDED_STATE_ON_GROUND => Some(LandedState::OnGround),
                    MavLandedState::MAV_LANDED_STATE_TAKEOFF => Some(LandedState::Takeoff),
                    MavLandedState::MAV_LANDED_STATE_IN_AIR => Some(LandedState::InAir),
                    MavLandedState::MAV_LANDED_STATE_LANDING => Some(LandedState::Landing),
                    _ => None,
                };
                return MessageItem::Event(Event::Flight(self.flight));
            }
            _ => {}
        }
        let event = match decode(msg, &self.decode) {
            Decoded::Event(e) => e,
            Decoded::Ignored => return MessageItem::Ignored,
            Decoded::Rejected(r) => return MessageItem::Rejected(r),
        };
        let vehicle_only = match &event {
            Event::Feedback(f) => !f.source.is_external_pose(),
            _ => true,
        };
        if vehicle_only {
            if matches!(event, Event::Imu(_) | Event::Attitude(_)) {
                self.vehicle_system_id.get_or_insert(header.system_id);
            }
            if self.vehicle_system_id.is_some_and(|v| v != header.system_id) {
                return MessageItem::OtherSystem;
            }
        }
        if matches!(event, Event::Imu(_) | Event::Attitude(_)) {
            self.decode.unix_time_at_boot_us =
                unix_time_at_boot(self.decode.unix_time_at_boot_us, rx_unix_us, event.time_us());
        }
        self.flight.time_us = self.flight.time_us.max(event.time_us());
        MessageItem::Event(event)
    }
}

/// Updates the estimate of the Unix time (µs) at which the vehicle's boot clock read zero from a
/// boot-stamped message received at `rx_unix_us`: the smallest difference is the least delayed
/// one, and one more than 5 s above the estimate means the vehicle rebooted. Messages whose
/// `time_usec` is Unix time (MAVLink allows it, e.g. GPS_RAW_INT) are put on boot time with it.
fn unix_time_at_boot(estimate: Option<u64>, rx_unix_us: u64, boot_us: u64) -> Option<u64> {
    const REBOOT_JUMP_US: u64 = 5_000_000;
    let Some(candidate) = rx_unix_us.checked_sub(boot_us) else {
        return estimate;
    };
    match estimate {
        Some(e) if candidate >= e && candidate - e < REBOOT_JUMP_US => Some(e),
        _ => Some(candidate),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ingest::event::ImuSource;
    use mavlink::dialects::ardupilotmega::{
        EXTENDED_SYS_STATE_DATA, HEARTBEAT_DATA, MavAutopilot, MavType, MavVtolState, RAW_IMU_DATA,
    };

    fn header(system_id: u32) -> MavHeader {
        MavHeader {
            system_id,
            component_id: 1,
            sequence: 0,
        }
    }

    fn raw_imu(time_usec: u64, zacc: i16) -> MavMessage {
        MavMessage::RAW_IMU(RAW_IMU_DATA {
            time_usec,
            zacc,
            ..RAW_IMU_DATA::DEFAULT
        })
    }

    fn heartbeat(armed: bool) -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            base_mode: if armed {
                MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED
            } else {
                MavModeFlag::empty()
            },
            ..HEARTBEAT_DATA::DEFAULT
        })
    }

    #[test]
    fn raw_imu_of_the_vehicle_becomes_milli_g_and_other_systems_are_skipped() {
        let mut m = MessageEvents::new(None);
        assert_eq!(m.push(0, &header(1), &heartbeat(false)), {
            MessageItem::Event(Event::Flight(FlightState {
                time_us: 0,
                armed: Some(false),
                landed: None,
            }))
        });
        assert_eq!(m.autopilot(), Some(Autopilot::Ardupilot));
        // −1000 mG is −9.80665 m/s² (ArduPilot's RAW_IMU: accel·1000/GRAVITY_MSS).
        let MessageItem::Event(Event::Imu(s)) = m.push(0, &header(1), &raw_imu(5_000_000, -1000)) else {
            panic!("an IMU event")
        };
        assert_eq!(s.source, ImuSource::RawImu);
        assert!((s.specific_force_body_mps2[2] + 9.80665).abs() < 1e-9);
        assert_eq!(m.push(0, &header(2), &raw_imu(5_010_000, 0)), MessageItem::OtherSystem);
        // The same HEARTBEAT again changes nothing; armed is a new flight state, stamped with
        // the last vehicle time seen.
        assert_eq!(m.push(0, &header(1), &heartbeat(false)), MessageItem::Ignored);
        let landed = MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
            vtol_state: MavVtolState::MAV_VTOL_STATE_UNDEFINED,
            landed_state: MavLandedState::MAV_LANDED_STATE_ON_GROUND,
        });
        assert_eq!(
            m.push(0, &header(1), &landed),
            MessageItem::Event(Event::Flight(FlightState {
                time_us: 5_000_000,
                armed: Some(false),
                landed: Some(LandedState::OnGround),
            }))
        );
    }

    #[test]
    fn unix_time_at_boot_keeps_the_least_delayed_and_follows_a_reboot() {
        let boot0 = 1_700_000_000_000_000;
        let e = unix_time_at_boot(None, boot0 + 5_000, 1_000).unwrap();
        assert_eq!(e, boot0 + 4_000);
        // A message that waited longer in the link does not move the estimate.
        assert_eq!(unix_time_at_boot(Some(e), boot0 + 12_000, 2_000), Some(e));
        // A less delayed one does.
        assert_eq!(unix_time_at_boot(Some(e), boot0 + 3_500, 1_000), Some(boot0 + 2_500));
        // After a reboot the boot clock starts again from zero: the Unix time at boot jumps.
        let later = boot0 + 600_000_000;
        assert_eq!(unix_time_at_boot(Some(e), later + 100, 100), Some(later));
    }

    #[test]
    fn px4_raw_imu_is_refused_as_raw_counts() {
        let mut m = MessageEvents::new(Some(Autopilot::Px4));
        assert!(matches!(
            m.push(0, &header(1), &raw_imu(5_000_000, -1000)),
            MessageItem::Rejected(Reject::UnknownScale)
        ));
    }
}
