//! Clock-rate check: the IMU's sample count measured on the feedback clock against the IMU's own
//! timestamps.
//!
//! Between two feedback samples t_a < t_b the IMU delivered n samples; its rate on the feedback
//! clock is n / (t_b − t_a), on its own clock n / (τ_b − τ_a), with τ the newest IMU timestamp at
//! each feedback sample. The two agree to ~1/n when both streams run on one clock; they differ
//! when the feedback's times are on another time base that drifts (GPS time aligned through the
//! receive clock, a companion computer's clock) or when IMU timestamps do not advance with the
//! samples (a driver that stamps on read). A relative difference beyond
//! [`MAX_RELATIVE_DRIFT`] is a reason to refuse: intervals measured on one clock and integrated
//! on the other mis-scale S_v by the same fraction and correlate the innovations.
//!
//! Runs are cut where either clock goes backwards (reboot) or the feedback pauses, and summed. A
//! run starts at a feedback sample only once an IMU sample has arrived since the cut: the newest
//! IMU time before a pause is stale (measured on a real ArduCopter 3.6 log whose in-air data
//! began with a GPS sample after 10 minutes excluded on the ground: that stale mark made the IMU's
//! own-clock rate 2.1 Hz against 25 Hz, a refusal).

use serde::Serialize;

/// Largest accepted |rate on feedback clock / rate on own clock − 1|.
pub const MAX_RELATIVE_DRIFT: f64 = 0.005;
/// Shortest feedback span the check is made on (s).
pub const MIN_SPAN_S: f64 = 10.0;
/// A feedback gap longer than this (s) ends a run: the data between were not delivered (or were
/// excluded), so neither clock's span may include it.
pub const MAX_MARK_GAP_S: f64 = 1.0;

#[derive(Debug, Clone, Copy, PartialEq)]
struct Mark {
    feedback_us: u64,
    imu_count: u64,
    imu_us: u64,
}

/// Running counts of the clock check.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ClockCheck {
    imu_count: u64,
    last_imu_us: Option<u64>,
    /// An IMU sample arrived since the last cut, so `last_imu_us` belongs to the current run.
    imu_since_cut: bool,
    first: Option<Mark>,
    last: Option<Mark>,
    /// Closed runs: (IMU samples, feedback span s, IMU span s).
    closed: (u64, f64, f64),
}

/// The result of the clock check.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ClockResult {
    /// IMU samples counted between feedback samples.
    pub imu_samples: u64,
    /// Feedback time spanned (s).
    pub feedback_span_s: f64,
    /// IMU rate on the feedback clock (Hz).
    pub imu_rate_on_feedback_clock_hz: f64,
    /// IMU rate on its own timestamps (Hz).
    pub imu_rate_own_clock_hz: f64,
    /// Rate on feedback clock / rate on own clock − 1.
    pub relative_drift: f64,
    /// The limit on |relative_drift|.
    pub max_relative_drift: f64,
    /// True when within the limit.
    pub pass: bool,
}

impl ClockCheck {
    /// One IMU sample at its own time.
    pub fn imu(&mut self, time_us: u64) {
        if self.last_imu_us.is_some_and(|t| time_us < t) {
            self.close_run();
        }
        self.imu_count += 1;
        self.last_imu_us = Some(time_us);
        self.imu_since_cut = true;
    }

    /// One feedback sample at its own time.
    pub fn feedback(&mut self, time_us: u64) {
        if self.last.is_some_and(|m| time_us < m.feedback_us) {
            self.close_run();
            return;
        }
        if self
            .last
            .is_some_and(|m| (time_us - m.feedback_us) as f64 * 1e-6 > MAX_MARK_GAP_S)
        {
            self.close_run();
        }
        let Some(imu_us) = self.last_imu_us.filter(|_| self.imu_since_cut) else {
            return;
        };
        let mark = Mark {
            feedback_us: time_us,
            imu_count: self.imu_count,
            imu_us,
        };
        if self.first.is_none() {
            self.first = Some(mark);
        }
        self.last = Some(mark);
    }

    fn close_run(&mut self) {
        if let (Some(a), Some(b)) = (self.first, self.last) {
            self.closed.0 += b.imu_count - a.imu_count;
            self.closed.1 += (b.feedback_us - a.feedback_us) as f64 * 1e-6;
            self.closed.2 += b.imu_us.saturating_sub(a.imu_us) as f64 * 1e-6;
        }
        self.first = None;
        self.last = None;
        self.imu_since_cut = false;
    }

    /// The check; `None` until [`MIN_SPAN_S`] of feedback with IMU samples was seen.
    pub fn result(&self) -> Option<ClockResult> {
        let mut totals = self.closed;
        if let (Some(a), Some(b)) = (self.first, self.last) {
            totals.0 += b.imu_count - a.imu_count;
            totals.1 += (b.feedback_us - a.feedback_us) as f64 * 1e-6;
            totals.2 += b.imu_us.saturating_sub(a.imu_us) as f64 * 1e-6;
        }
        let (n, fb_s, imu_s) = totals;
        if fb_s < MIN_SPAN_S || imu_s <= 0.0 || n == 0 {
            return None;
        }
        let on_feedback = n as f64 / fb_s;
        let own = n as f64 / imu_s;
        let drift = on_feedback / own - 1.0;
        Some(ClockResult {
            imu_samples: n,
            feedback_span_s: fb_s,
            imu_rate_on_feedback_clock_hz: on_feedback,
            imu_rate_own_clock_hz: own,
            relative_drift: drift,
            max_relative_drift: MAX_RELATIVE_DRIFT,
            pass: drift.abs() <= MAX_RELATIVE_DRIFT,
        })
    }

    /// The sentence a refusal gives.
    pub fn reason(r: &ClockResult) -> String {
        format!(
            "the IMU delivers {:.2} samples per second of feedback time but its own timestamps say \
             {:.2} Hz ({:+.2} %, limit ±{:.1} %): the feedback and IMU clocks disagree; check the \
             GPS time base (Unix vs boot time) and the IMU driver's timestamps",
            r.imu_rate_on_feedback_clock_hz,
            r.imu_rate_own_clock_hz,
            100.0 * r.relative_drift,
            100.0 * r.max_relative_drift
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 100 Hz IMU and 10 Hz feedback for 60 s; the feedback clock runs `scale` times the IMU's.
    fn run(scale: f64) -> ClockResult {
        let mut c = ClockCheck::default();
        for i in 0..6000u64 {
            let t = 1_000_000 + i * 10_000;
            c.imu(t);
            if i % 10 == 5 {
                c.feedback((t as f64 * scale).round() as u64);
            }
        }
        c.result().unwrap()
    }

    #[test]
    fn one_clock_passes_and_a_one_percent_drift_is_caught() {
        let same = run(1.0);
        assert!(same.pass && same.relative_drift.abs() < 1e-12, "{same:?}");
        assert!((same.imu_rate_own_clock_hz - 100.0).abs() < 1e-9);
        let fast = run(1.01);
        // Feedback clock 1 % fast: 1/1.01 − 1 = −0.99 %.
        assert!(
            !fast.pass && (fast.relative_drift - (1.0 / 1.01 - 1.0)).abs() < 1e-9,
            "{fast:?}"
        );
        assert!(ClockCheck::reason(&fast).contains("-0.99 %"));
    }

    #[test]
    fn a_gap_in_the_data_is_not_counted_on_either_clock() {
        // 100 Hz for 20 s, 30 s excluded (nothing delivered), 100 Hz for 20 s.
        let mut c = ClockCheck::default();
        for (start, n) in [(0u64, 2000u64), (50_000_000, 2000)] {
            for i in 0..n {
                let t = start + i * 10_000;
                c.imu(t);
                if i % 10 == 0 {
                    c.feedback(t);
                }
            }
        }
        let r = c.result().unwrap();
        // 19.9 s of marks, then 19.8 s: after the pause the first mark waits for an IMU sample
        // newer than the cut, which here is the one of the next feedback tick.
        assert!(
            (r.imu_rate_own_clock_hz - 100.0).abs() < 1e-9 && (r.feedback_span_s - 39.7).abs() < 1e-9,
            "{r:?}"
        );
    }

    #[test]
    fn a_run_after_a_pause_starts_at_a_fresh_imu_sample() {
        // 25 Hz IMU and 5 Hz feedback for 20 s, then 600 s with nothing (excluded on the
        // ground), then both again, each feedback sample ahead of the IMU sample of its tick.
        let mut c = ClockCheck::default();
        for start in [0u64, 620_000_000] {
            for i in 0..500u64 {
                let t = start + i * 40_000;
                if i % 5 == 0 {
                    c.feedback(t);
                }
                c.imu(t);
            }
        }
        let r = c.result().unwrap();
        assert!(r.pass, "{r:?}");
        assert!((r.imu_rate_own_clock_hz - 25.0).abs() < 0.1, "{r:?}");
    }

    #[test]
    fn a_reboot_closes_the_run_and_sums_both() {
        let mut c = ClockCheck::default();
        for _ in 0..2 {
            for i in 0..1500u64 {
                let t = 500_000 + i * 10_000;
                c.imu(t);
                if i % 10 == 0 {
                    c.feedback(t);
                }
            }
        }
        let r = c.result().unwrap();
        assert_eq!(r.imu_samples, 2 * 1490);
        assert!(r.pass && (r.feedback_span_s - 29.8).abs() < 1e-9);
    }
}
