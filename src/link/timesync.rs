//! Answering MAVLink TIMESYNC requests, as ground stations do (QGroundControl, MAVSDK).
//!
//! A TIMESYNC with `tc1 = 0` is a request: the peer stamped `ts1` with its own clock and waits
//! for the same message back with `tc1` = the answerer's clock (ns) and `ts1` echoed
//! (common.xml, TIMESYNC). The driver answers a request only after it has pushed every message
//! received before it into the pipeline, so an answer also says "everything you sent before this
//! has been taken in". The simulated vehicles of `sitl/` and [`super::fake_vehicle`] pace their
//! simulated time by these answers (`--pace lockstep`): they never run more than a small window
//! of simulated time ahead of the newest echoed `ts1`, so a test's outcome does not depend on how
//! busy the machine is, and the data in flight (and so loopback datagram loss) stays bounded.
//!
//! MAVProxy (1.8.75, `modules/mavproxy_link.py`) does not answer TIMESYNC itself: it forwards
//! requests and answers both ways like any other message and only matches answers to its own
//! `ping` command, so behind MAVProxy the echo still comes from vrwcal.

use mavlink::MavHeader;
use mavlink::dialects::ardupilotmega::{MavMessage, TIMESYNC_DATA};

/// The answer to `msg` when it is a TIMESYNC request (`tc1 == 0`) from `header`'s sender:
/// `tc1` = `own_clock_ns` (never 0, which would read as another request), `ts1` echoed, addressed
/// to the sender. `None` for anything else (answers, other messages).
pub fn answer(header: &MavHeader, msg: &MavMessage, own_clock_ns: i64) -> Option<MavMessage> {
    let MavMessage::TIMESYNC(t) = msg else { return None };
    if t.tc1 != 0 {
        return None;
    }
    Some(MavMessage::TIMESYNC(TIMESYNC_DATA {
        tc1: own_clock_ns.max(1),
        ts1: t.ts1,
        target_system: u8::try_from(header.system_id).unwrap_or(0),
        target_component: header.component_id,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(system_id: u32, component_id: u8) -> MavHeader {
        MavHeader {
            system_id,
            component_id,
            sequence: 0,
        }
    }

    fn timesync(tc1: i64, ts1: i64) -> MavMessage {
        MavMessage::TIMESYNC(TIMESYNC_DATA {
            tc1,
            ts1,
            ..TIMESYNC_DATA::DEFAULT
        })
    }

    #[test]
    fn a_request_is_answered_with_our_clock_and_its_stamp_addressed_to_the_sender() {
        let Some(MavMessage::TIMESYNC(a)) = answer(&header(1, 1), &timesync(0, 123_456_789), 42) else {
            panic!("a request is answered")
        };
        assert_eq!(
            (a.tc1, a.ts1, a.target_system, a.target_component),
            (42, 123_456_789, 1, 1)
        );
    }

    #[test]
    fn answers_and_other_messages_are_not_answered() {
        assert!(answer(&header(1, 1), &timesync(7, 123), 42).is_none(), "an answer");
        let hb = MavMessage::HEARTBEAT(mavlink::dialects::ardupilotmega::HEARTBEAT_DATA::DEFAULT);
        assert!(answer(&header(1, 1), &hb, 42).is_none());
    }

    #[test]
    fn our_clock_at_zero_still_reads_as_an_answer() {
        let Some(MavMessage::TIMESYNC(a)) = answer(&header(1, 1), &timesync(0, 5), 0) else {
            panic!()
        };
        assert_ne!(a.tc1, 0);
    }
}
