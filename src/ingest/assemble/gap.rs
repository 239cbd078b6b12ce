//! The feedback-gap rule: an interval is a gap when it is several times the feedback stream's
//! own spacing, or longer than the ceiling that keeps the pre-integration valid.
//!
//! A fixed limit cannot serve every stream: MAVLink's GPS_RAW_INT comes at 5–10 Hz, while PX4's
//! logger stores the GPS at 0.5–2 Hz and ArduPilot's at 5–10 Hz. A 1 s limit broke every interval
//! of a 1 Hz stream (the spacing jitters around 1 s), and most of a 0.5 Hz one. The limit is therefore `feedback_gap_intervals` × the stream's nominal spacing,
//! capped at `max_gap_s`, and never below [`ALWAYS_USABLE_S`]: an interval of 1 s (the old fixed
//! limit) is valid whatever the stream, and a 5–10 Hz stream that loses a few messages in a row
//! (10 % dropped over a radio) need not restart for it. Streams of 3 Hz and more (MAVLink,
//! DataFlash) keep the old 1 s rule exactly; the relative rule matters for PX4's logged GPS.
//!
//! **The nominal spacing is the upper quartile of the last [`SPACING_HISTORY`] spacings**, not
//! their median: one receiver's fixes merged from two logged topics are irregular by
//! construction. On the PX4 1.14 fixtures (a 5 Hz receiver, `vehicle_gps_position` logged at
//! 2 Hz, `sensor_gps` at 1 Hz, disjoint fixes) the spacings repeat 0.2, 0.2, 0.6 s: the median is
//! 0.2 s, and three times it puts every third interval (0.6 s plus jitter) at the limit, which
//! only the 1 s floor saves there; a slower logger's pattern (0.5, 0.5, 1.5 s) is past it. The
//! upper quartile (0.6 s there, the plain spacing of a regular stream) still ignores up to a
//! quarter of the spacings being gaps. Until three spacings are known the limit is the ceiling.

/// Number of recent feedback spacings the nominal spacing is taken from.
pub const SPACING_HISTORY: usize = 16;
/// A feedback interval this long (s) or shorter is never a gap (unless `max_gap_s` is shorter).
pub const ALWAYS_USABLE_S: f64 = 1.0;

/// The running rule; see the module documentation.
#[derive(Debug, Clone)]
pub struct FeedbackGapRule {
    spacings_us: [u64; SPACING_HISTORY],
    count: usize,
    last_us: Option<u64>,
    /// `feedback_gap_intervals`.
    intervals: f64,
    /// `max_gap_s` in µs: the limit whatever the stream.
    ceiling_us: u64,
    limit_us: u64,
}

impl FeedbackGapRule {
    /// A rule for `intervals` nominal spacings, capped at `ceiling_us`.
    pub fn new(intervals: f64, ceiling_us: u64) -> Self {
        Self {
            spacings_us: [0; SPACING_HISTORY],
            count: 0,
            last_us: None,
            intervals,
            ceiling_us,
            limit_us: ceiling_us,
        }
    }

    /// Notes a feedback sample of the stream in use at `time_us` (in time order).
    pub fn note(&mut self, time_us: u64) {
        if let Some(last) = self.last_us.replace(time_us) {
            let dt = time_us.saturating_sub(last);
            if dt == 0 {
                return;
            }
            self.spacings_us[self.count % SPACING_HISTORY] = dt;
            self.count += 1;
            let n = self.count.min(SPACING_HISTORY);
            if n >= 3 {
                let mut v = self.spacings_us;
                let v = &mut v[..n];
                v.sort_unstable();
                let nominal = v[(3 * n) / 4] as f64;
                let floor_us = (ALWAYS_USABLE_S * 1e6) as u64;
                self.limit_us = ((nominal * self.intervals) as u64).max(floor_us).min(self.ceiling_us);
            }
        }
    }

    /// Forgets the last sample time (the clock jumped): the next spacing is not measured.
    pub fn forget_last(&mut self) {
        self.last_us = None;
    }

    /// The longest usable feedback interval now (µs).
    pub fn limit_us(&self) -> u64 {
        self.limit_us
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rule_after(spacings_ms: &[u64]) -> FeedbackGapRule {
        let mut r = FeedbackGapRule::new(3.0, 3_000_000);
        let mut t = 1_000_000;
        r.note(t);
        for s in spacings_ms {
            t += s * 1000;
            r.note(t);
        }
        r
    }

    #[test]
    fn the_ceiling_holds_until_three_spacings_are_known() {
        assert_eq!(rule_after(&[500, 500]).limit_us(), 3_000_000);
        assert_eq!(rule_after(&[500, 500, 500]).limit_us(), 1_500_000);
    }

    #[test]
    fn a_regular_stream_gets_three_of_its_spacings_between_the_floor_and_the_ceiling() {
        // 5 and 10 Hz: the old fixed 1 s limit.
        assert_eq!(rule_after(&[100; 20]).limit_us(), 1_000_000);
        assert_eq!(rule_after(&[200; 20]).limit_us(), 1_000_000);
        assert_eq!(rule_after(&[500; 20]).limit_us(), 1_500_000);
        assert_eq!(rule_after(&[1000; 20]).limit_us(), 3_000_000);
        assert_eq!(rule_after(&[2000; 20]).limit_us(), 3_000_000);
    }

    #[test]
    fn two_merged_topics_are_judged_by_their_long_spacing_and_gaps_do_not_move_it() {
        let merged: Vec<u64> = [200, 200, 600].iter().cycle().take(16).copied().collect();
        assert_eq!(rule_after(&merged).limit_us(), 1_800_000);
        // Three gaps among sixteen spacings of a 2 Hz stream leave its limit where it was.
        let mut gappy = vec![500; 13];
        gappy.extend([2000, 2000, 2000]);
        assert_eq!(rule_after(&gappy).limit_us(), 1_500_000);
    }

    #[test]
    fn a_ceiling_below_the_floor_wins() {
        let mut r = FeedbackGapRule::new(3.0, 500_000);
        for k in 0..10 {
            r.note(k * 100_000);
        }
        assert_eq!(r.limit_us(), 500_000);
    }

    #[test]
    fn forgetting_the_last_time_skips_the_spacing_across_a_clock_jump() {
        let mut r = rule_after(&[500; 16]);
        r.forget_last();
        r.note(5_000);
        r.note(505_000);
        assert_eq!(r.limit_us(), 1_500_000);
    }
}
