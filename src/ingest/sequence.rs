//! Frames lost on the link: MAVLink sequence gaps per sender, attributed to the streams whose own
//! timestamps show samples missing at the same place.
//!
//! MAVLink's `seq` byte is per *sending component* (system id, component id), shared by all its
//! messages and incremented once per frame sent (MAVLink 2 serialisation spec, "seq: used to
//! detect packet loss"). A jump of k + 1 between two consecutive frames of one sender means k of
//! its frames were lost, but not which: the message ids of lost frames are unknown. A periodic
//! stream (IMU, attitude, GPS) does know when its next sample was due: when its own time jumps by
//! m + 1 nominal periods *and* the sender lost frames in between, min(m, those losses) of its
//! samples were lost on the link. A time jump without a sequence gap is the vehicle not sending
//! (a busy scheduler, a rate change), reported apart; losses no stream claims (frames without a
//! timestamp: HEARTBEAT, PARAM_VALUE, …, or streams not yet periodic) stay with the sender.
//!
//! Limits: the sequence is mod 256, so a gap of 128 frames or more cannot be told from
//! reordering or a restarted sender; it is counted as a `resync`, not as a loss (outages that
//! long show in the IMU and feedback gaps instead). Memory is bounded ([`MAX_SENDERS`],
//! [`MAX_STREAMS`]). Pure: no I/O, no clock.

use std::collections::BTreeMap;

use serde::Serialize;

use crate::ingest::assemble::bridge::missing_samples;

/// Senders tracked; frames of further senders are not counted.
pub const MAX_SENDERS: usize = 16;
/// Streams (sender, message id) tracked; frames of further streams count for their sender only.
pub const MAX_STREAMS: usize = 64;
/// Spacings a stream's nominal period is the median of.
const PERIOD_HISTORY: usize = 8;
/// A forward jump of the sequence this large or larger is taken as reordering or a reset.
const MAX_GAP: u8 = 128;

/// A sending component: (system id, component id).
type SenderKey = (u32, u8);
/// A stream: a sender's message id.
type StreamKey = (u32, u8, u32);

#[derive(Debug, Clone, Default)]
struct SenderState {
    last_seq: Option<u8>,
    frames: u64,
    lost: u64,
    claimed: u64,
    duplicates: u64,
    resyncs: u64,
}

#[derive(Debug, Clone)]
struct StreamState {
    name: &'static str,
    frames: u64,
    last_time_us: Option<u64>,
    /// The sender's `lost` when this stream's previous frame arrived.
    sender_lost_at_last: u64,
    spacings_us: [u64; PERIOD_HISTORY],
    spacing_count: usize,
    lost: u64,
    not_sent: u64,
}

impl StreamState {
    fn period_us(&self) -> u64 {
        let n = self.spacing_count.min(PERIOD_HISTORY);
        if n < 3 {
            return 0;
        }
        let mut v = self.spacings_us;
        let v = &mut v[..n];
        v.sort_unstable();
        v[n / 2]
    }
}

/// Counts sequence gaps per sender and attributes them to streams; see the module documentation.
#[derive(Debug, Clone, Default)]
pub struct SequenceMonitor {
    senders: BTreeMap<SenderKey, SenderState>,
    streams: BTreeMap<StreamKey, StreamState>,
}

/// One sender's frames and losses.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SenderLoss {
    /// MAVLink system id.
    pub system_id: u32,
    /// MAVLink component id.
    pub component_id: u8,
    /// Frames received.
    pub frames: u64,
    /// Frames lost: the sum of the sequence gaps.
    pub lost_frames: u64,
    /// lost / (received + lost).
    pub lost_fraction: f64,
    /// Lost frames no timed stream claimed (messages without a timestamp, or streams not yet
    /// periodic).
    pub unattributed_lost_frames: u64,
    /// Frames with the previous frame's sequence number (a duplicate on the link).
    pub duplicates: u64,
    /// Backward or ≥ 128-frame jumps of the sequence: reordering, a restarted sender, or an
    /// outage too long to count.
    pub resyncs: u64,
}

/// One stream's frames and losses.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StreamLoss {
    /// MAVLink system id of the sender.
    pub system_id: u32,
    /// MAVLink component id of the sender.
    pub component_id: u8,
    /// Message name.
    pub message: &'static str,
    /// Frames received.
    pub frames: u64,
    /// Samples lost on the link: missing on the stream's own time grid where the sender's
    /// sequence has a gap.
    pub lost_frames: u64,
    /// Samples missing on the stream's time grid with no sequence gap: the vehicle did not send
    /// them.
    pub not_sent: u64,
}

/// Sequence gaps of a stream of MAVLink frames, per sender and per stream.
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
pub struct SequenceReport {
    /// Every sender seen (at most [`MAX_SENDERS`]).
    pub senders: Vec<SenderLoss>,
    /// Every timed stream (IMU, attitude, feedback), and untimed ones with losses.
    pub streams: Vec<StreamLoss>,
    /// IMU samples of the stream in use missing on its time grid and bridged by holds with the
    /// noise weight of the span (the assembler's count; 0 where the report has no assembler).
    pub imu_bridged_samples: u64,
}

impl SequenceReport {
    /// True when any sender lost, duplicated or reordered frames, or IMU samples were bridged.
    pub fn any_loss(&self) -> bool {
        self.imu_bridged_samples > 0
            || self
                .senders
                .iter()
                .any(|s| s.lost_frames + s.duplicates + s.resyncs > 0)
    }
}

/// The table line: "link: sender 1/1 lost 951 of 59 049 frames (1.6 %), RAW_IMU 612, …".
impl std::fmt::Display for SequenceReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "link loss:")?;
        for s in &self.senders {
            write!(
                f,
                " sender {}/{} lost {} of {} frames ({:.1} %)",
                s.system_id,
                s.component_id,
                s.lost_frames,
                s.frames + s.lost_frames,
                100.0 * s.lost_fraction
            )?;
            let streams: Vec<String> = self
                .streams
                .iter()
                .filter(|t| (t.system_id, t.component_id) == (s.system_id, s.component_id))
                .filter(|t| t.lost_frames + t.not_sent > 0)
                .map(|t| match t.not_sent {
                    0 => format!("{} {}", t.message, t.lost_frames),
                    n => format!("{} {} (+{n} not sent)", t.message, t.lost_frames),
                })
                .collect();
            if !streams.is_empty() {
                write!(f, ": {}", streams.join(", "))?;
            }
            if s.duplicates + s.resyncs > 0 {
                write!(f, "; {} duplicates, {} resyncs", s.duplicates, s.resyncs)?;
            }
            write!(f, ";")?;
        }
        write!(f, " {} IMU samples bridged", self.imu_bridged_samples)
    }
}

impl SequenceMonitor {
    /// One received frame: its sender, sequence number, message id and name, and the message's
    /// own time (µs, any clock that is steady per stream) when it carries one.
    pub fn push(
        &mut self,
        system_id: u32,
        component_id: u8,
        sequence: u8,
        message_id: u32,
        message: &'static str,
        time_us: Option<u64>,
    ) {
        let key = (system_id, component_id);
        if !self.senders.contains_key(&key) && self.senders.len() >= MAX_SENDERS {
            return;
        }
        let sender = self.senders.entry(key).or_default();
        sender.frames += 1;
        if let Some(last) = sender.last_seq {
            let gap = sequence.wrapping_sub(last).wrapping_sub(1);
            if sequence == last {
                sender.duplicates += 1;
            } else if gap >= MAX_GAP {
                sender.resyncs += 1;
            } else {
                sender.lost += u64::from(gap);
            }
        }
        sender.last_seq = Some(sequence);

        let skey = (system_id, component_id, message_id);
        if !self.streams.contains_key(&skey) && self.streams.len() >= MAX_STREAMS {
            return;
        }
        let stream = self.streams.entry(skey).or_insert_with(|| StreamState {
            name: message,
            frames: 0,
            last_time_us: None,
            sender_lost_at_last: sender.lost,
            spacings_us: [0; PERIOD_HISTORY],
            spacing_count: 0,
            lost: 0,
            not_sent: 0,
        });
        stream.frames += 1;
        if let Some(t) = time_us {
            if let Some(last) = stream.last_time_us.filter(|last| t > *last) {
                let dt = t - last;
                let missing = missing_samples(dt, stream.period_us()) as u64;
                let lost_since = sender.lost - stream.sender_lost_at_last;
                let claim = missing.min(lost_since).min(sender.lost - sender.claimed);
                stream.lost += claim;
                sender.claimed += claim;
                stream.not_sent += missing - claim;
                if missing == 0 {
                    stream.spacings_us[stream.spacing_count % PERIOD_HISTORY] = dt;
                    stream.spacing_count += 1;
                }
            }
            if stream.last_time_us.is_none_or(|last| t > last) {
                stream.last_time_us = Some(t);
            }
        }
        stream.sender_lost_at_last = sender.lost;
    }

    /// The counts so far; streams listed are those with a timestamp (`timed`) or with losses.
    pub fn report(&self) -> SequenceReport {
        let senders = self
            .senders
            .iter()
            .map(|(&(system_id, component_id), s)| SenderLoss {
                system_id,
                component_id,
                frames: s.frames,
                lost_frames: s.lost,
                lost_fraction: if s.frames + s.lost > 0 {
                    s.lost as f64 / (s.frames + s.lost) as f64
                } else {
                    0.0
                },
                unattributed_lost_frames: s.lost - s.claimed,
                duplicates: s.duplicates,
                resyncs: s.resyncs,
            })
            .collect();
        let streams = self
            .streams
            .iter()
            .filter(|(_, s)| s.last_time_us.is_some() || s.lost + s.not_sent > 0)
            .map(|(&(system_id, component_id, _), s)| StreamLoss {
                system_id,
                component_id,
                message: s.name,
                frames: s.frames,
                lost_frames: s.lost,
                not_sent: s.not_sent,
            })
            .collect();
        SequenceReport {
            senders,
            streams,
            imu_bridged_samples: 0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A sender interleaving a 100 Hz IMU (id 27) and a 1 Hz untimed heartbeat (id 0); frames
    /// for which `lose(i)` holds never arrive, but their sequence number was used.
    fn run(n: usize, lose: impl Fn(usize) -> bool) -> SequenceReport {
        let mut m = SequenceMonitor::default();
        let mut imu_index = 0u64;
        for i in 0..n {
            let heartbeat = i % 100 == 50;
            // The IMU's own clock: one period per IMU frame sent, lost or not.
            let (id, name, t) = if heartbeat {
                (0, "HEARTBEAT", None)
            } else {
                imu_index += 1;
                (27, "RAW_IMU", Some(imu_index * 10_000))
            };
            if !lose(i) {
                m.push(1, 1, (i % 256) as u8, id, name, t);
            }
        }
        m.report()
    }

    #[test]
    fn gaps_are_counted_across_the_wrap_and_claimed_by_the_stream_that_misses_a_sample() {
        // Frames 300 and 511 (IMU) and 650 (a heartbeat) lost; 511 → 512 crosses the wrap.
        let r = run(1000, |i| [300, 511, 650].contains(&i));
        let s = &r.senders[0];
        assert_eq!((s.frames, s.lost_frames, s.unattributed_lost_frames), (997, 3, 1));
        assert_eq!((s.duplicates, s.resyncs), (0, 0));
        let imu = r.streams.iter().find(|s| s.message == "RAW_IMU").unwrap();
        assert_eq!((imu.lost_frames, imu.not_sent), (2, 0));
        // The heartbeat has no time: it is not a timed stream and claimed nothing.
        assert!(r.streams.iter().all(|s| s.message != "HEARTBEAT"));
        assert!(r.any_loss());
    }

    #[test]
    fn a_time_jump_without_a_sequence_gap_is_not_sent_and_a_duplicate_is_no_loss() {
        let mut m = SequenceMonitor::default();
        let mut seq = 0u8;
        for i in 0..50u64 {
            // The vehicle skips sample 20 (no frame, no sequence number used).
            if i == 20 {
                continue;
            }
            m.push(1, 1, seq, 27, "RAW_IMU", Some(i * 10_000));
            if i == 30 {
                m.push(1, 1, seq, 27, "RAW_IMU", Some(i * 10_000));
            }
            seq = seq.wrapping_add(1);
        }
        let r = m.report();
        assert_eq!((r.senders[0].lost_frames, r.senders[0].duplicates), (0, 1));
        assert_eq!((r.streams[0].lost_frames, r.streams[0].not_sent), (0, 1));
    }

    #[test]
    fn a_backward_sequence_is_a_resync_not_255_lost_frames() {
        let mut m = SequenceMonitor::default();
        for (seq, t) in [(10u8, 0u64), (11, 10_000), (9, 20_000), (10, 30_000)] {
            m.push(3, 1, seq, 30, "ATTITUDE", Some(t));
        }
        let s = &m.report().senders[0];
        assert_eq!((s.lost_frames, s.resyncs), (0, 1));
    }
}
