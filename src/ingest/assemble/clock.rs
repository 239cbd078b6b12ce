//! The clock check: per stream, duplicates dropped and discontinuities (reboot, time going
//! backwards) turned into a flush and a restart.

use tracing::warn;

use super::{Action, Assembler, STREAMS};
use crate::ingest::reason::{RestartReason, SkipReason};

impl Assembler {
    /// The clock check of one event of `stream` at `raw_us` (see the module documentation):
    /// false for a duplicate, which is counted and dropped; a discontinuity flushes and restarts
    /// before the event goes on. Only `checked` streams (those in use) are checked and followed.
    pub(super) fn clock_check(&mut self, stream: usize, raw_us: u64, checked: bool, out: &mut Vec<Action>) -> bool {
        if let Some(newest) = self.newest_by_stream[stream].filter(|_| checked) {
            if raw_us == newest {
                self.count_skipped(SkipReason::Duplicate, 1);
                return false;
            }
            if raw_us.saturating_add(self.reorder_us) < newest {
                let reason = if raw_us < self.reboot_us {
                    RestartReason::Reboot
                } else {
                    RestartReason::TimeBackwards
                };
                self.discontinuity(reason, newest, raw_us, out);
            }
        }
        if checked {
            let newest = self.newest_by_stream[stream].map_or(raw_us, |n| n.max(raw_us));
            self.newest_by_stream[stream] = Some(newest);
        }
        true
    }

    pub(super) fn discontinuity(&mut self, reason: RestartReason, from_us: u64, to_us: u64, out: &mut Vec<Action>) {
        warn!(reason = reason.as_str(), from_us, to_us, "clock discontinuity");
        if self.selecting {
            self.select_sources();
        }
        while let Some(e) = self.queue.pop_front() {
            self.process(e, out);
        }
        self.count_skipped(SkipReason::Broken(reason), self.waiting.len() as u64);
        self.break_chain(reason, to_us, out);
        self.newest_by_stream = [None; STREAMS];
        self.last_released_by_stream = [None; STREAMS];
        self.newest_us = 0;
        self.released_until_us = None;
        self.attitude.clear();
        if let Some(log) = self.accel_log.as_mut() {
            log.clear();
        }
        self.prev_imu = None;
        self.imu_time_us = None;
        self.waiting.clear();
        self.feedback_gap.forget_last();
    }

    /// True (and counted) when the stream already released an event at this time.
    pub(super) fn released_duplicate(&mut self, stream: usize, t: u64) -> bool {
        if self.last_released_by_stream[stream] == Some(t) {
            self.count_skipped(SkipReason::Duplicate, 1);
            return true;
        }
        self.last_released_by_stream[stream] = Some(t);
        false
    }
}
