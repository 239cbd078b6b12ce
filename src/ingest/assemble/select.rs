//! Source selection: the look-ahead window, the best IMU and feedback sources seen, and the
//! one-way upgrade to a better feedback source.

use tracing::{info, warn};

use super::reorder::Queued;
use super::{ATTITUDE_STREAM, Assembler, IMU_STREAMS};
use crate::ingest::event::{FeedbackSource, ImuSource};

impl Assembler {
    pub(super) fn note_selection_time(&mut self, t: u64) {
        if !self.selecting {
            return;
        }
        let start = *self.selection_start_us.get_or_insert(t);
        if t >= start.saturating_add((self.config.selection_window_s * 1e6) as u64) {
            self.select_sources();
        }
    }

    pub(super) fn choose_imu(&mut self, s: ImuSource) {
        self.active_imu = Some(s);
        self.stats.imu_source = Some(s);
        info!(imu = ImuSource::name(s), "IMU source chosen");
    }

    pub(super) fn note_feedback_choice(&mut self) {
        if let Some(f) = self.push_feedback
            && f.is_autopilot_filter_output()
        {
            self.stats.used_autopilot_output = true;
            if !self.warned_autopilot_output {
                self.warned_autopilot_output = true;
                warn!(
                    feedback = FeedbackSource::name(f),
                    "feedback is the autopilot's own filter output, already fused with this IMU: \
                     S_v will be biased low"
                );
            }
        }
    }

    pub(super) fn select_sources(&mut self) {
        self.selecting = false;
        if self.active_imu.is_none()
            && let Some(s) = ImuSource::ALL.iter().find(|s| self.seen_imu[ImuSource::rank(**s)] > 0)
        {
            self.choose_imu(*s);
        }
        if self.push_feedback.is_none() {
            self.push_feedback = FeedbackSource::ALL
                .iter()
                .copied()
                .find(|s| self.seen_feedback[FeedbackSource::rank(*s)] > 0);
            self.active_feedback = self.push_feedback;
        }
        self.stats.feedback_source = self.active_feedback;
        if let Some(f) = self.active_feedback {
            info!(feedback = FeedbackSource::name(f), "feedback source chosen");
        }
        self.note_feedback_choice();
        let (imu, fb) = (self.active_imu, self.active_feedback);
        self.queue.retain(|e| match &e.item {
            Queued::Imu(s) => Some(s.source) == imu,
            Queued::Feedback(f) => Some(f.source) == fb,
            Queued::Switch(_) => true,
        });
        // The horizon only follows streams in use, so a source on another time base cannot
        // release everything at once.
        self.newest_us = 0;
        for (i, n) in self.newest_by_stream.iter().enumerate() {
            let used = i == ATTITUDE_STREAM
                || imu.is_some_and(|s| ImuSource::rank(s) == i)
                || fb.is_some_and(|s| IMU_STREAMS + FeedbackSource::rank(s) == i);
            if used {
                self.newest_us = self.newest_us.max(n.unwrap_or(0));
            }
        }
    }
}
