//! One GPS receiver, one feedback stream, from PX4's two GPS topics.
//!
//! PX4 publishes every receiver's fixes on `sensor_gps` (one instance per receiver) and its
//! selected (or blended) solution on `vehicle_gps_position`. The logger subsamples each topic on
//! its own schedule (the default profile: 2 Hz and 1 Hz), so the fixes of one receiver are spread
//! over the two topics: disjoint subsets of a 5 Hz receiver on the PX4 1.14 fixtures of
//! `tests/fixtures/ulog_real`, the same fix in both now and then on other logs. Given to the
//! assembler as two sources they would alternate, each switch a restart; read here, they are one
//! stream, [`FeedbackSource::UlogGps`](crate::ingest::event::FeedbackSource::UlogGps):
//!
//! - **A receiver** ([`Receiver`]) is its `device_id` when the log has one (non-zero), else its
//!   `sensor_gps` instance; a `vehicle_gps_position` without a device id is taken as instance 0,
//!   PX4's primary receiver.
//! - **Which receiver** ([`GpsCensus`], a first pass over the log): the one with the most distinct
//!   3-D fixes (a tie: the lower [`Receiver`]); the others are reported ([`GpsReceiverReport`]),
//!   never mixed in: two receivers' positions differ by their antennas' offset and their own
//!   errors, which would read as accelerations.
//! - **One fix once** ([`RecentFixes`]): a fix of the chosen receiver already given from the
//!   other topic is dropped as a duplicate. Two copies are the same fix when their sample times
//!   are equal: `timestamp_sample` where PX4 fills it, else the receiver's `time_utc_usec` (PX4
//!   1.14 logs `timestamp_sample` = 0 for the GPS); with neither, when their positions are equal
//!   and their log times within [`SAME_FIX_WINDOW_US`]. The copy first in the file is kept: the
//!   copies carry the same values, and their log times differ only by PX4's publishing delay.

use std::collections::BTreeMap;

/// Log times of two copies of a fix without a sample time are at most this far apart (µs): a
/// republication delay is well under it, and a receiver's next fix (at 20 Hz at most) well over.
pub const SAME_FIX_WINDOW_US: u64 = 20_000;
/// Fixes remembered for the duplicate test: the two topics are written within a fraction of a
/// second of each other, a few fixes at the receiver's rate.
const RECENT_FIXES: usize = 16;

/// One GPS receiver of a log.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Receiver {
    /// The receiver's `device_id` (PX4's bus, address and driver), when logged and non-zero.
    Device(u32),
    /// The `sensor_gps` instance (multi id), for logs without device ids.
    Instance(u8),
}

/// The topic a fix was logged in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GpsTopic {
    /// `vehicle_gps_position`: PX4's selected or blended receiver solution.
    VehicleGpsPosition,
    /// `sensor_gps`: one receiver's own solution.
    SensorGps,
}

/// The time a receiver gave a fix, on one of the clocks PX4 logs it with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SampleTime {
    /// `timestamp_sample` (µs since boot).
    Boot(u64),
    /// `time_utc_usec`, the receiver's own time of the fix (µs since the Unix epoch).
    Utc(u64),
}

/// What the merge needs to know of one logged GPS message.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GpsHeader {
    /// Its topic.
    pub topic: GpsTopic,
    /// The receiver it came from.
    pub receiver: Receiver,
    /// The fix's own time, when logged.
    pub sample_time: Option<SampleTime>,
    /// The message's `timestamp` (µs since boot).
    pub log_time_us: u64,
    /// Latitude, longitude and altitude as logged, to tell copies of one fix apart without a
    /// sample time.
    pub position: [f64; 3],
    /// True with a 3-D fix (`fix_type` ≥ 3): only those become feedback.
    pub has_3d_fix: bool,
}

impl GpsHeader {
    /// True when `other` is a copy of the same fix.
    fn same_fix(&self, other: &GpsHeader) -> bool {
        if self.receiver != other.receiver {
            return false;
        }
        match (self.sample_time, other.sample_time) {
            (Some(a), Some(b)) => a == b,
            _ => self.position == other.position && self.log_time_us.abs_diff(other.log_time_us) <= SAME_FIX_WINDOW_US,
        }
    }
}

/// The last fixes given, for the duplicate test.
#[derive(Debug, Clone, Default)]
pub struct RecentFixes {
    ring: Vec<GpsHeader>,
    next: usize,
}

impl RecentFixes {
    /// True when `h` copies a fix already given; otherwise remembers it and returns false.
    pub fn is_duplicate(&mut self, h: &GpsHeader) -> bool {
        if self.ring.iter().any(|r| r.same_fix(h)) {
            return true;
        }
        if self.ring.len() < RECENT_FIXES {
            self.ring.push(*h);
        } else {
            self.ring[self.next] = *h;
            self.next = (self.next + 1) % RECENT_FIXES;
        }
        false
    }
}

/// One receiver's 3-D fixes in a log.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct GpsReceiverReport {
    /// Its `device_id`, when logged.
    pub device_id: Option<u32>,
    /// Its `sensor_gps` instance, for logs without device ids.
    pub instance: Option<u8>,
    /// 3-D fixes logged in `vehicle_gps_position`.
    pub vehicle_gps_position_fixes: u64,
    /// 3-D fixes logged in `sensor_gps`.
    pub sensor_gps_fixes: u64,
    /// Distinct fixes (a fix logged in both topics once).
    pub distinct_fixes: u64,
    /// True for the receiver used as feedback.
    pub used: bool,
}

/// The first pass: every receiver's fixes counted, the one to use chosen.
#[derive(Debug, Clone, Default)]
pub struct GpsCensus {
    receivers: BTreeMap<Receiver, (GpsReceiverReport, RecentFixes)>,
}

impl GpsCensus {
    /// Counts one logged GPS message.
    pub fn count(&mut self, h: &GpsHeader) {
        if !h.has_3d_fix {
            return;
        }
        let (report, recent) = self.receivers.entry(h.receiver).or_insert_with(|| {
            let report = match h.receiver {
                Receiver::Device(id) => GpsReceiverReport {
                    device_id: Some(id),
                    ..Default::default()
                },
                Receiver::Instance(i) => GpsReceiverReport {
                    instance: Some(i),
                    ..Default::default()
                },
            };
            (report, RecentFixes::default())
        });
        match h.topic {
            GpsTopic::VehicleGpsPosition => report.vehicle_gps_position_fixes += 1,
            GpsTopic::SensorGps => report.sensor_gps_fixes += 1,
        }
        if !recent.is_duplicate(h) {
            report.distinct_fixes += 1;
        }
    }

    /// The receiver to use: the most distinct 3-D fixes; `None` without any.
    pub fn chosen(&self) -> Option<Receiver> {
        // `max_by_key` keeps the last maximum; iterating in reverse keeps the lowest receiver.
        self.receivers
            .iter()
            .rev()
            .max_by_key(|(_, (r, _))| r.distinct_fixes)
            .map(|(k, _)| *k)
    }

    /// Every receiver with its counts, the chosen one marked.
    pub fn reports(&self) -> Vec<GpsReceiverReport> {
        let chosen = self.chosen();
        self.receivers
            .iter()
            .map(|(k, (r, _))| GpsReceiverReport {
                used: Some(*k) == chosen,
                ..*r
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fix(topic: GpsTopic, receiver: Receiver, utc_ms: Option<u64>, log_ms: u64) -> GpsHeader {
        GpsHeader {
            topic,
            receiver,
            sample_time: utc_ms.map(|t| SampleTime::Utc(t * 1000)),
            log_time_us: log_ms * 1000,
            position: [log_ms as f64, 0.0, 0.0],
            has_3d_fix: true,
        }
    }

    #[test]
    fn a_fix_in_both_topics_counts_once_and_disjoint_fixes_all_count() {
        let mut c = GpsCensus::default();
        let r = Receiver::Device(8_748_291);
        // A 5 Hz receiver: vehicle_gps_position holds the fixes at .2 and .6 s, sensor_gps the
        // one at .4 s, and both the one at 1.2 s.
        for (topic, utc, log) in [
            (GpsTopic::VehicleGpsPosition, 200, 1200),
            (GpsTopic::SensorGps, 400, 1400),
            (GpsTopic::VehicleGpsPosition, 600, 1600),
            (GpsTopic::VehicleGpsPosition, 1200, 2200),
            (GpsTopic::SensorGps, 1200, 2201),
        ] {
            c.count(&fix(topic, r, Some(utc), log));
        }
        let reports = c.reports();
        assert_eq!(reports.len(), 1);
        assert_eq!(reports[0].vehicle_gps_position_fixes, 3);
        assert_eq!(reports[0].sensor_gps_fixes, 2);
        assert_eq!(reports[0].distinct_fixes, 4);
        assert!(reports[0].used);
    }

    #[test]
    fn without_a_sample_time_copies_are_told_by_position_and_log_time() {
        let mut recent = RecentFixes::default();
        let r = Receiver::Instance(0);
        let a = fix(GpsTopic::VehicleGpsPosition, r, None, 1000);
        let copy = GpsHeader {
            topic: GpsTopic::SensorGps,
            log_time_us: a.log_time_us + 1_000,
            ..a
        };
        let later_same_place = GpsHeader {
            log_time_us: a.log_time_us + 200_000,
            ..a
        };
        assert!(!recent.is_duplicate(&a));
        assert!(recent.is_duplicate(&copy));
        assert!(
            !recent.is_duplicate(&later_same_place),
            "a vehicle at rest gives equal fixes"
        );
    }

    #[test]
    fn the_receiver_with_more_fixes_is_chosen_and_both_are_reported() {
        let mut c = GpsCensus::default();
        let (a, b) = (Receiver::Device(1), Receiver::Device(2));
        for k in 0..10 {
            c.count(&fix(GpsTopic::SensorGps, a, Some(k * 200), k * 200));
        }
        for k in 0..20 {
            c.count(&fix(GpsTopic::SensorGps, b, Some(k * 100), k * 100));
        }
        assert_eq!(c.chosen(), Some(b));
        let reports = c.reports();
        assert_eq!(reports.iter().filter(|r| r.used).count(), 1);
        assert_eq!(reports.iter().find(|r| r.used).unwrap().device_id, Some(2));
    }

    #[test]
    fn a_tie_keeps_the_lower_receiver() {
        let mut c = GpsCensus::default();
        for r in [Receiver::Instance(1), Receiver::Instance(0)] {
            c.count(&fix(GpsTopic::SensorGps, r, Some(0), 0));
        }
        assert_eq!(c.chosen(), Some(Receiver::Instance(0)));
    }
}
