//! Intervals: released IMU samples integrated between feedback epochs (centred holds, attitude
//! at each sample's own time), epochs closed, and the chain of epochs broken when an interval is
//! unusable.

use nalgebra::{Matrix3, Vector3};
use tracing::{debug, info};

use super::bridge::{GRID_TOLERANCE, missing_samples};
use super::{Action, Assembler, Epoch, MAX_WAITING_EPOCHS, PERIOD_HISTORY};
use crate::ingest::event::{FeedbackSample, ImuSample};
use crate::ingest::reason::{RestartReason, SkipReason};
use crate::ingest::strapdown::{IntervalAccumulator, STATES};
use crate::model::Observation;

/// Where the chain of epochs stands.
#[derive(Debug, Clone, PartialEq)]
pub(super) enum Chain {
    /// No epoch yet since the last break.
    Idle,
    /// The first epoch of a new chain, held back until the interval after it proves usable.
    Pending { obs: Observation<STATES>, time_us: u64 },
    /// Epochs of this chain have reached the estimator.
    Running,
}

/// What an IMU sample's hold applies: its specific force, the attitude at its time (`None`
/// when the attitude was stale) and the factor on the noise shape of the span it is held over
/// (1, or the bridge weight of a span over lost samples: see [`super::bridge`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Held {
    pub(super) force_body_mps2: Vector3<f64>,
    pub(super) rot: Option<Matrix3<f64>>,
    pub(super) noise_weight: f64,
}

/// The interval being integrated since the last feedback epoch.
#[derive(Debug, Clone)]
pub(super) struct OpenInterval {
    pub(super) start_us: u64,
    pub(super) covered_us: u64,
    pub(super) acc: IntervalAccumulator,
    pub(super) fault: Option<RestartReason>,
    pub(super) imu_samples: u64,
}

impl Assembler {
    pub(super) fn on_imu(&mut self, s: ImuSample, out: &mut Vec<Action>) {
        self.stats.imu_samples += 1;
        // The attitude of a sample is taken at the sample's own time: f and R then describe the
        // same instant (see the module documentation).
        let rot = self.attitude.rotation_at(s.time_us, self.attitude_max_age_us).ok();
        let current = Held {
            force_body_mps2: Vector3::from(s.specific_force_body_mps2),
            rot,
            noise_weight: 1.0,
        };
        match self.prev_imu.take() {
            Some((t_prev, prev)) => {
                let dt = s.time_us.saturating_sub(t_prev);
                if dt > self.gap_limit_us {
                    self.advance(s.time_us, None, out);
                } else {
                    // Centred holds: the boundary between two samples is half way between them.
                    // Over lost samples both halves carry the bridge's noise weight.
                    let missing = missing_samples(dt, self.nominal_period_us);
                    let noise_weight = match missing {
                        0 => 1.0,
                        k => self.second_differences.correlation().bridge_weight(k),
                    };
                    self.stats.imu_missing_samples += missing as u64;
                    self.advance(t_prev + dt / 2, Some(Held { noise_weight, ..prev }), out);
                    self.advance(
                        s.time_us,
                        Some(Held {
                            noise_weight,
                            ..current
                        }),
                        out,
                    );
                }
                self.note_spacing(dt);
                let regular = self.nominal_period_us > 0
                    && dt.abs_diff(self.nominal_period_us) as f64 <= GRID_TOLERANCE * self.nominal_period_us as f64;
                self.second_differences.push(s.specific_force_body_mps2, regular);
            }
            None => {
                self.advance(s.time_us, None, out);
                self.second_differences.push(s.specific_force_body_mps2, false);
            }
        }
        if let Some(open) = self.open.as_mut() {
            open.imu_samples += 1;
        }
        self.attitude.prune_before(s.time_us);
        self.prev_imu = Some((s.time_us, current));
    }

    pub(super) fn note_spacing(&mut self, dt_us: u64) {
        self.spacings_us[self.spacing_count % PERIOD_HISTORY] = dt_us;
        self.spacing_count += 1;
        let n = self.spacing_count.min(PERIOD_HISTORY);
        // The median is refreshed every few samples: the limit only needs to follow slow changes.
        if n >= 3 && (self.spacing_count.is_multiple_of(4) || n < PERIOD_HISTORY) {
            let mut v = self.spacings_us;
            let v = &mut v[..n];
            v.sort_unstable();
            let median = v[n / 2] as f64;
            self.nominal_period_us = v[n / 2];
            self.gap_limit_us = ((median * self.config.imu_gap_periods) as u64).max(1);
        }
    }

    /// Consumes IMU time up to `to_us` with `held` (`None`: no IMU data there), closing every
    /// waiting epoch on the way.
    pub(super) fn advance(&mut self, to_us: u64, held: Option<Held>, out: &mut Vec<Action>) {
        let Some(mut from) = self.imu_time_us else {
            // Nothing consumed yet: time starts at the first sample; epochs waiting before it
            // have no IMU data behind them.
            self.imu_time_us = Some(to_us);
            while self.waiting.front().is_some_and(|(t, _)| *t <= to_us) {
                let (t, obs) = self.waiting.pop_front().expect("front exists");
                self.integrate_piece(t, None);
                self.close_epoch(t, obs, out);
            }
            return;
        };
        loop {
            let cut = self.waiting.front().map(|(t, _)| *t).filter(|t| *t <= to_us);
            let end = cut.unwrap_or(to_us).max(from);
            self.log_piece(from, end, held.as_ref());
            self.integrate_piece_from(from, end, held.as_ref());
            from = end;
            self.imu_time_us = Some(end);
            if cut.is_none() {
                break;
            }
            let (t, obs) = self.waiting.pop_front().expect("front exists");
            self.close_epoch(t, obs, out);
        }
    }

    /// Logs the piece [`from`, `to`) of the held sample, when the accelerations are logged.
    fn log_piece(&mut self, from: u64, to: u64, held: Option<&Held>) {
        let gravity = Vector3::new(0.0, 0.0, self.config.gravity_mps2);
        if let Some(log) = self.accel_log.as_mut() {
            let accel = held.and_then(|h| h.rot.map(|r| r * h.force_body_mps2 + gravity));
            log.push(from, to, accel);
        }
    }

    /// Marks the open interval as lacking IMU data up to `t` (used before the first sample).
    pub(super) fn integrate_piece(&mut self, t: u64, held: Option<&Held>) {
        if let Some(open) = self.open.as_ref() {
            let from = open.start_us;
            self.integrate_piece_from(from, t, held);
        }
    }

    /// Adds the piece [`from`, `to`) of the held sample to the open interval.
    pub(super) fn integrate_piece_from(&mut self, from: u64, to: u64, held: Option<&Held>) {
        let Some(open) = self.open.as_mut() else {
            return;
        };
        let from = from.max(open.start_us);
        if to <= from || open.fault.is_some() {
            return;
        }
        match held {
            None => open.fault = Some(RestartReason::ImuGap),
            Some(Held { rot: None, .. }) => open.fault = Some(RestartReason::StaleAttitude),
            Some(Held {
                force_body_mps2,
                rot: Some(r),
                noise_weight,
            }) => {
                let start_s = (from - open.start_us) as f64 * 1e-6;
                open.acc
                    .add_weighted_piece(start_s, (to - from) as f64 * 1e-6, force_body_mps2, r, *noise_weight);
                open.covered_us += to - from;
            }
        }
    }

    pub(super) fn on_feedback(&mut self, f: FeedbackSample, out: &mut Vec<Action>) {
        self.stats.feedback_samples += 1;
        let range = self.stats.feedback_time_range_us.get_or_insert((f.time_us, f.time_us));
        range.1 = range.1.max(f.time_us);
        self.feedback_gap.note(f.time_us);
        let Some(obs) = self.observation(&f) else {
            return;
        };
        let t = f.time_us;
        if self.imu_time_us.is_some_and(|i| t <= i) {
            // IMU time already reaches the epoch (a sample at the same time came first).
            self.close_epoch(t, obs, out);
            return;
        }
        if self.waiting.len() >= MAX_WAITING_EPOCHS {
            // No IMU sample for that many epochs: the oldest can never get an interval.
            let (t_old, obs_old) = self.waiting.pop_front().expect("front exists");
            self.integrate_piece(t_old, None);
            self.close_epoch(t_old, obs_old, out);
        }
        self.waiting.push_back((t, obs));
    }

    /// Ends the open interval at the feedback epoch `t` (or starts a chain there).
    pub(super) fn close_epoch(&mut self, t: u64, obs: Observation<STATES>, out: &mut Vec<Action>) {
        let Some(open) = self.open.as_ref() else {
            self.start_chain(t, obs);
            return;
        };
        if t <= open.start_us {
            self.count_skipped(SkipReason::Duplicate, 1);
            return;
        }
        let t_us = t - open.start_us;
        let fault = if t_us > self.feedback_gap.limit_us() {
            Some(RestartReason::FeedbackGap)
        } else if open.fault.is_some() {
            open.fault
        } else if open.covered_us != t_us {
            Some(RestartReason::ImuGap)
        } else {
            None
        };
        if let Some(reason) = fault {
            self.break_chain(reason, t, out);
            self.start_chain(t, obs);
            return;
        }
        let interval = open.acc.finish(t_us as f64 * 1e-6, &self.bias);
        if let Chain::Pending { obs: first, time_us } = std::mem::replace(&mut self.chain, Chain::Running) {
            self.emit(
                Epoch {
                    interval: None,
                    obs: first,
                    time_us,
                },
                out,
            );
        }
        self.emit(
            Epoch {
                interval: Some(interval),
                obs,
                time_us: t,
            },
            out,
        );
        self.open_interval(t);
    }

    pub(super) fn emit(&mut self, epoch: Epoch, out: &mut Vec<Action>) {
        self.stats.epochs += 1;
        let t = epoch.time_us;
        self.stats.epoch_time_range_us = Some(self.stats.epoch_time_range_us.map_or((t, t), |(a, _)| (a, t)));
        out.push(Action::Epoch(epoch));
    }

    pub(super) fn open_interval(&mut self, t: u64) {
        let gravity = self.config.gravity_mps2;
        match self.open.as_mut() {
            Some(open) => {
                open.start_us = t;
                open.covered_us = 0;
                open.acc.reset();
                open.fault = None;
                open.imu_samples = 0;
            }
            None => {
                self.open = Some(OpenInterval {
                    start_us: t,
                    covered_us: 0,
                    acc: IntervalAccumulator::new(gravity),
                    fault: None,
                    imu_samples: 0,
                })
            }
        }
    }

    pub(super) fn start_chain(&mut self, t: u64, obs: Observation<STATES>) {
        self.chain = Chain::Pending { obs, time_us: t };
        self.open_interval(t);
    }

    /// Breaks the chain: counts what is lost, emits a restart if the estimator saw this chain.
    pub(super) fn break_chain(&mut self, reason: RestartReason, t: u64, out: &mut Vec<Action>) {
        let lost =
            self.open.as_ref().map_or(0, |o| o.imu_samples) + u64::from(matches!(self.chain, Chain::Pending { .. }));
        self.count_skipped(SkipReason::Broken(reason), lost);
        if self.chain == Chain::Running {
            *self.stats.restarts.entry(reason).or_default() += 1;
            info!(
                reason = reason.as_str(),
                time_us = t,
                lost_messages = lost,
                "measurement stack restarted"
            );
            out.push(Action::Restart { reason, time_us: t });
        } else {
            debug!(
                reason = reason.as_str(),
                time_us = t,
                lost_messages = lost,
                "interval dropped"
            );
        }
        self.chain = Chain::Idle;
        self.open = None;
    }
}
