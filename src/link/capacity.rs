//! What the link carries, and the stream rates that fit it (issue 16, item 6). Sans-IO: frames
//! and ticks in, a measurement and fitted rates out.
//!
//! A 57 600-baud telemetry radio carries about 5.7 kB/s (10 bits per byte on the serial line);
//! 100 Hz RAW_IMU, 50 Hz ATTITUDE_QUATERNION and 10 Hz GPS_RAW_INT need about 7 kB/s as MAVLink 2
//! frames, before the vehicle's other streams. Asking for more than the link carries loses frames
//! at random (the radio's buffer overflows) or, where the autopilot throttles on the radio's
//! RADIO_STATUS, slows every stream; either way the rates the estimator needs are not the rates
//! that arrive.
//!
//! - [`LinkMeter`] counts the bytes of every frame from the vehicle per window of *vehicle* time
//!   (the IMU's and attitude's own stamps, as the stream rates are measured: receive bursts do not
//!   distort it), per message id, with the window's MAVLink sequence gaps and the last
//!   RADIO_STATUS (common.xml: `txbuf` is the radio's free transmit buffer in %, `rssi`/`remrssi`
//!   the local and remote signal strength, `rxerrors`, `fixed` the frames repaired by FEC).
//! - The link is **saturated** when the requested streams would need more bytes than arrived
//!   (below [`SATURATED_FRACTION`] of the need) and the link, not the vehicle, is the reason:
//!   sequence gaps above [`LOSS_EVIDENCE_FRACTION`] of the frames whose bytes make up at least
//!   [`LOSS_SHARE_OF_SHORTFALL`] of the shortfall, or the radio's buffer below
//!   [`TXBUF_LOW_PERCENT`] free, in [`SATURATED_WINDOWS`] consecutive windows. The capacity is
//!   then the received byte rate.
//! - [`fit_rates`] chooses rates that fit [`MARGIN`] × the capacity, less the vehicle's other
//!   traffic: attitude is lowered first (down to [`MIN_ATTITUDE_HZ`]; the attitude is smooth and is
//!   slerped to each IMU sample), then GPS (to [`MIN_GPS_HZ`]), then the IMU, which sets what the
//!   estimate is worth (the IMU-sampling check refuses rates too low for the accelerometer's
//!   low-pass filter, see [`crate::diagnostics::imu_sampling`]).
//! - [`LinkCapacity`] says what the link allows and what follows from it, for the summary and the
//!   status line.

use std::collections::BTreeMap;

use mavlink::dialects::ardupilotmega::{MavMessage, RADIO_STATUS_DATA};
use mavlink::{MavlinkVersion, Message};
use serde::Serialize;

use crate::diagnostics::imu_sampling::{MAX_VARIANCE_FACTOR, delta_v_variance_factor};

/// MAVLink 2 frame bytes besides the payload: 10 header bytes and 2 CRC bytes (unsigned).
pub const V2_OVERHEAD_BYTES: usize = 12;
/// Fraction of the measured capacity the fitted streams may use.
pub const MARGIN: f64 = 0.8;
/// Received bytes below this fraction of what the requests need count as not carried.
pub const SATURATED_FRACTION: f64 = 0.9;
/// Sequence gaps above this fraction of the frames show that the link drops frames.
pub const LOSS_EVIDENCE_FRACTION: f64 = 0.01;
/// Lost bytes must make up at least this share of the shortfall for the losses to be the
/// reason.
pub const LOSS_SHARE_OF_SHORTFALL: f64 = 0.5;
/// A radio reporting less free transmit buffer than this (%) is congested (SiK firmware; ArduPilot
/// slows its streams below 50 %).
pub const TXBUF_LOW_PERCENT: u8 = 50;
/// Consecutive saturated windows before the rates are fitted (a burst of loss spoils one).
pub const SATURATED_WINDOWS: u32 = 2;
/// Lowest attitude rate fitted (Hz).
pub const MIN_ATTITUDE_HZ: f64 = 10.0;
/// Lowest GPS rate fitted (Hz).
pub const MIN_GPS_HZ: f64 = 5.0;
/// Lowest IMU rate fitted (Hz): below it nothing useful is left.
pub const MIN_IMU_HZ: f64 = 10.0;
/// Vehicle time one measurement window spans (µs).
pub const WINDOW_US: u64 = 5_000_000;

/// The bytes of `msg` as a MAVLink 2 frame on the wire (trailing zero bytes of the payload are
/// not sent in MAVLink 2; no signature).
pub fn frame_bytes(msg: &MavMessage) -> usize {
    let mut payload = [0u8; 255];
    msg.ser(MavlinkVersion::V2, &mut payload) + V2_OVERHEAD_BYTES
}

/// The full MAVLink 2 frame of the messages the session asks for (no truncation), 64 bytes for
/// others: the budget of a stream that has not arrived yet.
pub fn full_frame_bytes(message_id: u32) -> f64 {
    use mavlink::dialects::ardupilotmega::{
        ATTITUDE_DATA, ATTITUDE_QUATERNION_DATA, EXTENDED_SYS_STATE_DATA, GPS_RAW_INT_DATA, HIGHRES_IMU_DATA,
        RAW_IMU_DATA, SCALED_IMU2_DATA,
    };
    let payload = match message_id {
        27 => RAW_IMU_DATA::ENCODED_LEN,
        105 => HIGHRES_IMU_DATA::ENCODED_LEN,
        116 => SCALED_IMU2_DATA::ENCODED_LEN,
        30 => ATTITUDE_DATA::ENCODED_LEN,
        31 => ATTITUDE_QUATERNION_DATA::ENCODED_LEN,
        24 => GPS_RAW_INT_DATA::ENCODED_LEN,
        245 => EXTENDED_SYS_STATE_DATA::ENCODED_LEN,
        _ => 64 - V2_OVERHEAD_BYTES,
    };
    (payload + V2_OVERHEAD_BYTES) as f64
}

/// The last RADIO_STATUS (common.xml), as the summary shows it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct RadioReport {
    /// Local signal strength (RSSI units of the radio; 255: unknown).
    pub rssi: u8,
    /// Remote signal strength.
    pub remrssi: u8,
    /// Free transmit buffer of the radio (%).
    pub txbuf_percent: u8,
    /// Background noise level.
    pub noise: u8,
    /// Remote background noise level.
    pub remnoise: u8,
    /// Receive errors counted by the radio.
    pub rxerrors: u16,
    /// Frames the radio repaired (FEC).
    pub fixed: u16,
}

impl From<&RADIO_STATUS_DATA> for RadioReport {
    fn from(r: &RADIO_STATUS_DATA) -> Self {
        Self {
            rssi: r.rssi,
            remrssi: r.remrssi,
            txbuf_percent: r.txbuf,
            noise: r.noise,
            remnoise: r.remnoise,
            rxerrors: r.rxerrors,
            fixed: r.fixed,
        }
    }
}

/// One closed measurement window.
#[derive(Debug, Clone, PartialEq)]
pub struct Window {
    /// Bytes per second of vehicle time received, all messages.
    pub received_bps: f64,
    /// Bytes per second by message id.
    pub by_message_bps: BTreeMap<u32, f64>,
    /// Mean frame size by message id (bytes).
    pub frame_bytes: BTreeMap<u32, f64>,
    /// Frames received.
    pub frames: u64,
    /// Frames lost (sequence gaps of the vehicle's sender).
    pub lost_frames: u64,
}

impl Window {
    /// lost / (received + lost).
    pub fn lost_fraction(&self) -> f64 {
        let n = self.frames + self.lost_frames;
        if n == 0 {
            0.0
        } else {
            self.lost_frames as f64 / n as f64
        }
    }
}

/// Bytes received per window of vehicle time; see the module documentation.
#[derive(Debug, Clone, Default)]
pub struct LinkMeter {
    start_vehicle_us: Option<u64>,
    last_vehicle_us: Option<u64>,
    bytes: BTreeMap<u32, (u64, u64)>,
    last_seq: Option<u8>,
    frames: u64,
    lost: u64,
    radio: Option<RadioReport>,
    last: Option<Window>,
}

impl LinkMeter {
    /// One frame from the vehicle; `vehicle_time_us` is its own stamp when it carries one (IMU,
    /// attitude). Returns the window it closed, if any.
    pub fn on_frame(&mut self, sequence: u8, msg: &MavMessage, vehicle_time_us: Option<u64>) -> Option<Window> {
        if let MavMessage::RADIO_STATUS(r) = msg {
            self.radio = Some(RadioReport::from(r));
        }
        if let Some(last) = self.last_seq {
            let gap = sequence.wrapping_sub(last).wrapping_sub(1);
            if gap < 128 {
                self.lost += u64::from(gap);
            }
        }
        self.last_seq = Some(sequence);
        self.frames += 1;
        let e = self.bytes.entry(msg.message_id()).or_default();
        e.0 += frame_bytes(msg) as u64;
        e.1 += 1;
        let t = vehicle_time_us?;
        if self.last_vehicle_us.is_some_and(|l| t + WINDOW_US < l) {
            // The vehicle rebooted: start again.
            *self = Self {
                radio: self.radio,
                last: self.last.take(),
                ..Self::default()
            };
            return None;
        }
        self.last_vehicle_us = Some(self.last_vehicle_us.map_or(t, |l| l.max(t)));
        let start = *self.start_vehicle_us.get_or_insert(t);
        let span_us = self.last_vehicle_us.unwrap_or(t).saturating_sub(start);
        if span_us < WINDOW_US {
            return None;
        }
        let span_s = span_us as f64 * 1e-6;
        let by_message_bps = self
            .bytes
            .iter()
            .map(|(id, (b, _))| (*id, *b as f64 / span_s))
            .collect();
        let frame_bytes = self
            .bytes
            .iter()
            .map(|(id, (b, n))| (*id, *b as f64 / (*n).max(1) as f64))
            .collect();
        let window = Window {
            received_bps: self.bytes.values().map(|(b, _)| *b).sum::<u64>() as f64 / span_s,
            by_message_bps,
            frame_bytes,
            frames: self.frames,
            lost_frames: self.lost,
        };
        self.start_vehicle_us = Some(t);
        self.bytes.clear();
        self.frames = 0;
        self.lost = 0;
        self.last = Some(window.clone());
        Some(window)
    }

    /// The last closed window.
    pub fn last_window(&self) -> Option<&Window> {
        self.last.as_ref()
    }

    /// The last RADIO_STATUS.
    pub fn radio(&self) -> Option<RadioReport> {
        self.radio
    }
}

/// A stream the session asks for: its message id, the rate asked and the frame size to budget.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StreamNeed {
    /// Message id.
    pub message_id: u32,
    /// Rate (Hz).
    pub rate_hz: f64,
    /// Bytes per frame.
    pub frame_bytes: f64,
}

/// The rates of the three streams the estimator needs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FittedRates {
    /// IMU rate (Hz).
    pub imu_hz: f64,
    /// Attitude rate (Hz).
    pub attitude_hz: f64,
    /// GPS rate (Hz).
    pub gps_hz: f64,
}

/// Rates for IMU, attitude and GPS (frame sizes `bytes` = [imu, attitude, gps]) that fit
/// `budget_bps`, lowering attitude, then GPS, then the IMU from `wanted` (see the module doc).
/// The IMU never goes below [`MIN_IMU_HZ`]: the result may then still not fit.
pub fn fit_rates(wanted: FittedRates, bytes: [f64; 3], budget_bps: f64) -> FittedRates {
    let need = |r: &FittedRates| r.imu_hz * bytes[0] + r.attitude_hz * bytes[1] + r.gps_hz * bytes[2];
    let mut r = wanted;
    if need(&r) <= budget_bps {
        return r;
    }
    // Attitude first: solve for the rate that fits, not below its minimum.
    let rest = r.imu_hz * bytes[0] + r.gps_hz * bytes[2];
    r.attitude_hz = ((budget_bps - rest) / bytes[1]).clamp(MIN_ATTITUDE_HZ.min(wanted.attitude_hz), wanted.attitude_hz);
    if need(&r) <= budget_bps {
        return round_rates(r);
    }
    let rest = r.imu_hz * bytes[0] + r.attitude_hz * bytes[1];
    r.gps_hz = ((budget_bps - rest) / bytes[2]).clamp(MIN_GPS_HZ.min(wanted.gps_hz), wanted.gps_hz);
    if need(&r) <= budget_bps {
        return round_rates(r);
    }
    let rest = r.attitude_hz * bytes[1] + r.gps_hz * bytes[2];
    r.imu_hz = ((budget_bps - rest) / bytes[0]).clamp(MIN_IMU_HZ.min(wanted.imu_hz), wanted.imu_hz);
    round_rates(r)
}

/// Whole hertz, rounded down (ArduPilot takes whole-ms intervals anyway).
fn round_rates(r: FittedRates) -> FittedRates {
    // A stream not asked for (0 Hz) stays off.
    let whole = |hz: f64| if hz > 0.0 { hz.floor().max(1.0) } else { 0.0 };
    FittedRates {
        imu_hz: whole(r.imu_hz),
        attitude_hz: whole(r.attitude_hz),
        gps_hz: whole(r.gps_hz),
    }
}

/// What the link allows and what follows from it (the summary's `link_capacity`).
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
pub struct LinkCapacity {
    /// Bytes per second received in the last window (vehicle time), all messages.
    pub received_bytes_per_s: Option<f64>,
    /// Bytes per second the requested streams need at their measured frame sizes, plus the
    /// vehicle's other traffic, in the last window.
    pub needed_bytes_per_s: Option<f64>,
    /// Frames lost in the last window (sequence gaps) over frames sent.
    pub lost_fraction: Option<f64>,
    /// The last RADIO_STATUS, where a radio sends it.
    pub radio: Option<RadioReport>,
    /// True when the link was found unable to carry the requested streams.
    pub saturated: bool,
    /// The measured capacity (bytes/s) the rates were fitted to, once saturated.
    pub capacity_bytes_per_s: Option<f64>,
    /// The rates asked for before the link was found short.
    pub wanted: Option<FittedRates>,
    /// The rates asked for to fit the capacity (after the first saturation).
    pub fitted: Option<FittedRates>,
    /// The IMU-sampling factor at the fitted IMU rate (1 + 2 Σ |H(m f_s)|²; the check refuses
    /// above [`MAX_VARIANCE_FACTOR`]).
    pub imu_variance_factor: Option<f64>,
    /// What follows, in sentences (for the table and the status line).
    pub notes: Vec<String>,
}

impl LinkCapacity {
    /// The status-line fragment: `link ≤ 4100 B/s` once saturated, else nothing.
    pub fn status(&self) -> Option<String> {
        let cap = self.capacity_bytes_per_s?;
        let f = self.fitted?;
        Some(format!(
            "link ≤ {cap:.0} B/s: IMU {:.0} Hz, att {:.0} Hz, GPS {:.0} Hz",
            f.imu_hz, f.attitude_hz, f.gps_hz
        ))
    }
}

/// The table lines: `link         4100 of 7700 B/s needed, 3.1 % lost; …` and one per note.
impl std::fmt::Display for LinkCapacity {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let (Some(received), Some(needed)) = (self.received_bytes_per_s, self.needed_bytes_per_s) else {
            return Ok(());
        };
        write!(
            f,
            "link         {received:.0} B/s received, {needed:.0} B/s needed, {:.1} % lost",
            100.0 * self.lost_fraction.unwrap_or(0.0)
        )?;
        if let Some(r) = &self.radio {
            write!(
                f,
                "; radio rssi {}/{} txbuf {} % free, {} rx errors",
                r.rssi, r.remrssi, r.txbuf_percent, r.rxerrors
            )?;
        }
        if let Some(cap) = self.capacity_bytes_per_s {
            write!(f, "; too slow for the streams: capacity {cap:.0} B/s")?;
        }
        writeln!(f)?;
        for n in &self.notes {
            writeln!(f, "link         {n}")?;
        }
        Ok(())
    }
}

/// Judges a closed window: the capacity to fit to when the link is saturated.
pub fn saturated_capacity(window: &Window, needed_bps: f64, radio: Option<RadioReport>) -> Option<f64> {
    let short = window.received_bps < SATURATED_FRACTION * needed_bps;
    // The frames lost must account for a good part of the shortfall: a vehicle that sends less
    // than asked (an autopilot's rate cap) over a link that also loses a few frames is not a
    // slow link, and fitting to what it sends would lower the rates for nothing.
    let lost_bps = window.received_bps * window.lost_frames as f64 / window.frames.max(1) as f64;
    let losses_explain = window.lost_fraction() > LOSS_EVIDENCE_FRACTION
        && lost_bps >= LOSS_SHARE_OF_SHORTFALL * (needed_bps - window.received_bps);
    let link_is_why = losses_explain || radio.is_some_and(|r| r.txbuf_percent < TXBUF_LOW_PERCENT);
    (short && link_is_why).then_some(window.received_bps)
}

/// The sentences of a saturated link: what it allows, what that does to the IMU-sampling check
/// (cutoff `cutoff_hz`, 2nd order) and to the time needed, and what to do instead.
pub fn consequences(capacity_bps: f64, wanted: FittedRates, fitted: FittedRates, cutoff_hz: f64) -> (f64, Vec<String>) {
    let factor = delta_v_variance_factor(fitted.imu_hz, cutoff_hz, 2);
    let mut notes = vec![format!(
        "the link carries about {:.0} B/s: asking for IMU {:.0} Hz, attitude {:.0} Hz, GPS {:.0} Hz (wanted {:.0}/{:.0}/{:.0})",
        capacity_bps,
        fitted.imu_hz,
        fitted.attitude_hz,
        fitted.gps_hz,
        wanted.imu_hz,
        wanted.attitude_hz,
        wanted.gps_hz
    )];
    if factor > MAX_VARIANCE_FACTOR {
        notes.push(format!(
            "at {:.0} Hz the IMU is sampled too slowly for its {cutoff_hz:.0} Hz filter: the white model reads S_v \
             {:.2}× high and the verdict refuses; use a faster link or the onboard log",
            fitted.imu_hz, factor
        ));
    } else if fitted.imu_hz < wanted.imu_hz {
        notes.push(format!(
            "at {:.0} Hz the IMU still passes the sampling check ({:.3}× ≤ {MAX_VARIANCE_FACTOR})",
            fitted.imu_hz, factor
        ));
    }
    if fitted.gps_hz < wanted.gps_hz {
        // The estimate's variance goes with the number of feedback epochs.
        notes.push(format!(
            "with GPS at {:.0} Hz instead of {:.0} Hz a result of the same accuracy takes about {:.1}× as long; \
             a faster link or the onboard log avoids that",
            fitted.gps_hz,
            wanted.gps_hz,
            wanted.gps_hz / fitted.gps_hz
        ));
    }
    (factor, notes)
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::ardupilotmega::RAW_IMU_DATA;

    /// The arithmetic: 100 Hz RAW_IMU, 50 Hz ATTITUDE_QUATERNION, 10 Hz GPS_RAW_INT need
    /// about 7 kB/s as full MAVLink 2 frames, more than a 57 600-baud radio's 5.7 kB/s.
    #[test]
    fn the_default_streams_do_not_fit_a_57600_baud_radio() {
        let (imu, att, gps) = (full_frame_bytes(27), full_frame_bytes(31), full_frame_bytes(24));
        let need = 100.0 * imu + 50.0 * att + 10.0 * gps;
        assert!((6_500.0..8_000.0).contains(&need), "{need}");
        let radio_bps = 57_600.0 / 10.0;
        let wanted = FittedRates {
            imu_hz: 100.0,
            attitude_hz: 50.0,
            gps_hz: 10.0,
        };
        let fitted = fit_rates(wanted, [imu, att, gps], MARGIN * radio_bps);
        // Attitude gives way first; the IMU keeps its rate if it can.
        assert!(
            fitted.attitude_hz < 50.0 && fitted.attitude_hz >= MIN_ATTITUDE_HZ,
            "{fitted:?}"
        );
        let used = fitted.imu_hz * imu + fitted.attitude_hz * att + fitted.gps_hz * gps;
        assert!(used <= MARGIN * radio_bps, "{used}");
        // A 9600-baud link: everything at its minimum and the IMU lowered too.
        let slow = fit_rates(wanted, [imu, att, gps], MARGIN * 960.0);
        assert_eq!((slow.attitude_hz, slow.gps_hz), (MIN_ATTITUDE_HZ, MIN_GPS_HZ));
        assert!(slow.imu_hz < 20.0, "{slow:?}");
        let (factor, notes) = consequences(960.0, wanted, slow, 20.0);
        assert!(factor > MAX_VARIANCE_FACTOR);
        assert!(notes.iter().any(|n| n.contains("onboard log")), "{notes:?}");
    }

    #[test]
    fn a_short_window_is_saturated_only_with_evidence_from_the_link() {
        let w = Window {
            received_bps: 4_000.0,
            by_message_bps: BTreeMap::new(),
            frame_bytes: BTreeMap::new(),
            frames: 900,
            lost_frames: 100,
        };
        // 100 of 1000 frames lost: 444 B/s, most of an 800 B/s shortfall.
        assert_eq!(saturated_capacity(&w, 4_800.0, None), Some(4_000.0));
        // The same losses against a 3000 B/s shortfall: the vehicle sends less than asked (a
        // rate cap) and the link loses a little besides; not a slow link.
        assert_eq!(saturated_capacity(&w, 7_000.0, None), None);
        // The vehicle sends less than asked, and nothing is lost: not the link.
        let quiet = Window {
            lost_frames: 0,
            ..w.clone()
        };
        assert_eq!(saturated_capacity(&quiet, 4_800.0, None), None);
        // ... unless the radio says its buffer is full.
        let radio = RadioReport {
            rssi: 200,
            remrssi: 190,
            txbuf_percent: 20,
            noise: 50,
            remnoise: 50,
            rxerrors: 0,
            fixed: 0,
        };
        assert_eq!(saturated_capacity(&quiet, 7_000.0, Some(radio)), Some(4_000.0));
        // Everything asked for arrives.
        assert_eq!(saturated_capacity(&w, 4_200.0, None), None);
    }

    #[test]
    fn the_meter_measures_bytes_per_vehicle_second_and_sequence_gaps() {
        let mut m = LinkMeter::default();
        let imu = MavMessage::RAW_IMU(RAW_IMU_DATA {
            xacc: 1,
            ..RAW_IMU_DATA::DEFAULT
        });
        let bytes = frame_bytes(&imu) as f64;
        let mut closed = None;
        let mut seq = 0u8;
        for i in 0..=500u64 {
            // Every tenth frame lost on the link.
            if i % 10 != 9 {
                closed = closed.or(m.on_frame(seq, &imu, Some(i * 10_000)));
            }
            seq = seq.wrapping_add(1);
        }
        let w = closed.expect("a window of 5 s closed");
        // 450 frames over 5 s of vehicle time.
        assert!((w.received_bps - 90.0 * bytes).abs() < 0.03 * 90.0 * bytes, "{w:?}");
        assert!((w.lost_fraction() - 0.1).abs() < 0.01, "{w:?}");
    }
}
