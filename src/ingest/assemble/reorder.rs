//! The reorder queue: events kept in time order within the window, released past the horizon,
//! late ones dropped.

use super::{Action, Assembler, IMU_STREAMS, MAX_QUEUED_EVENTS};
use crate::ingest::event::{FeedbackSample, FeedbackSource, ImuSample, ImuSource};
use crate::ingest::reason::{RestartReason, SkipReason};

/// What waits in the reorder queue.
#[derive(Debug, Clone, PartialEq)]
pub(super) enum Queued {
    Imu(ImuSample),
    /// Feedback with its time already shifted by the delay.
    Feedback(FeedbackSample),
    /// Switch the feedback source at this time.
    Switch(FeedbackSource),
}

#[derive(Debug, Clone, PartialEq)]
pub(super) struct Entry {
    pub(super) time_us: u64,
    pub(super) item: Queued,
}

impl Assembler {
    pub(super) fn advance_horizon(&mut self, raw_us: u64) {
        self.newest_us = self.newest_us.max(raw_us);
    }

    pub(super) fn enqueue(&mut self, time_us: u64, item: Queued) {
        if self.released_until_us.is_some_and(|r| time_us < r) {
            self.count_skipped(SkipReason::Late, 1);
            return;
        }
        // Insert after every entry at or before `time_us` (stable for ties); data arrive nearly in
        // order, so the scan from the back is short.
        let mut at = self.queue.len();
        while at > 0 && self.queue[at - 1].time_us > time_us {
            at -= 1;
        }
        self.queue.insert(at, Entry { time_us, item });
    }

    pub(super) fn release(&mut self, out: &mut Vec<Action>) {
        if self.selecting {
            return;
        }
        let horizon = self.newest_us.saturating_sub(self.reorder_us + self.delay_us);
        while let Some(front) = self.queue.front() {
            if front.time_us > horizon && self.queue.len() <= MAX_QUEUED_EVENTS {
                break;
            }
            let e = self.queue.pop_front().expect("front exists");
            self.process(e, out);
        }
    }

    pub(super) fn process(&mut self, e: Entry, out: &mut Vec<Action>) {
        self.released_until_us = Some(self.released_until_us.map_or(e.time_us, |r| r.max(e.time_us)));
        match e.item {
            Queued::Imu(s) => {
                if Some(s.source) != self.active_imu || self.released_duplicate(ImuSource::rank(s.source), e.time_us) {
                    return;
                }
                self.on_imu(s, out);
            }
            Queued::Feedback(f) => {
                if Some(f.source) != self.active_feedback
                    || self.released_duplicate(IMU_STREAMS + FeedbackSource::rank(f.source), e.time_us)
                {
                    return;
                }
                self.on_feedback(f, out);
            }
            Queued::Switch(src) => {
                self.active_feedback = Some(src);
                self.stats.feedback_source = Some(src);
                self.note_feedback_choice();
                self.break_chain(RestartReason::SourceSwitch, e.time_us, out);
            }
        }
    }
}
