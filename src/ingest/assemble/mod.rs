//! The ingestion state machine: time-ordered events in, estimator epochs and restarts out.
//!
//! Pure and sans-IO: [`Assembler::push`] takes one [`Event`] (in the order it was received) and
//! appends [`Action`]s to a caller-owned vector; the caller feeds [`Action::Epoch`] to
//! [`crate::estimators::VrwEstimator::step`] and [`Action::Restart`] to `restart`. Nothing here
//! reads a clock: all timing comes from the messages' own timestamps (µs since boot).
//!
//! # Pipeline
//!
//! ```text
//! event ─▶ clock check ─▶ source filter ─▶ reorder queue ─▶ IMU pieces ─▶ interval ─▶ epoch
//!             │ (per stream)   │ (selection)   (time order)     │ strapdown      ▲
//!             ▼                ▼                                  ▼                │
//!       reboot / backwards   attitude ─────────────────────▶ attitude track ─────┘ feedback
//! ```
//!
//! 1. **Clock check, per stream in use** (the IMU messages, attitude, the feedback source once
//!    chosen; streams not in use are only counted, since their clocks may be on another time
//!    base, as a companion computer's often are): an event
//!    whose time equals the newest of its stream is a duplicate and is dropped. One that lies more
//!    than `reorder_window_s` behind the newest of its stream is a clock discontinuity: a
//!    **reboot** when its time is below `reboot_max_boot_time_s` (boot time reset to near zero),
//!    otherwise **time going backwards**. Either flushes the queue, restarts the stack and forgets
//!    all timing state (attitude, last IMU sample, per-stream clocks).
//! 2. **Source selection.** When the configuration names the IMU and feedback sources they are
//!    used. Otherwise the first `selection_window_s` of stream time is buffered (bounded by
//!    [`MAX_QUEUED_EVENTS`]) and the best source seen in it is chosen: IMU in the order
//!    HIGHRES_IMU, RAW_IMU (the decoder emits it only when its scale is known), SCALED_IMU,
//!    SCALED_IMU2, SCALED_IMU3; feedback raw sensors first (GPS_RAW_INT, ATT_POS_MOCAP, ODOMETRY,
//!    VISION_POSITION_ESTIMATE: ODOMETRY before VISION because it carries velocity), then the
//!    autopilot's own filter output (LOCAL_POSITION_NED, GLOBAL_POSITION_INT), which is already
//!    fused with the IMU being calibrated; choosing it is allowed and warned about once. The IMU
//!    source never changes afterwards. The feedback source is upgraded, once per better source,
//!    when a better-ranked one appears later (typically GPS getting its 3-D fix after the
//!    autopilot's output already streams): a marker in the queue switches at that event's time,
//!    with a `source_switch` restart. It is never downgraded; when the chosen source stops, the
//!    result is a feedback gap.
//! 3. **Reorder queue.** IMU and feedback events are kept sorted by their effective time
//!    (feedback: message time minus `feedback_delay_s`) and released once the newest time seen is
//!    `reorder_window_s + feedback_delay_s` past them; an event arriving after its time was
//!    released is dropped as `late`. Attitude samples bypass the queue into a bounded
//!    [`AttitudeTrack`], so the track always reaches past the IMU samples being integrated and
//!    the attitude can be interpolated on both sides.
//! 4. **Intervals.** Each released IMU sample is a point sample of the specific force at its own
//!    time and is rotated with the attitude slerped to that same time (f and R then describe one
//!    instant; rotating a held sample with the attitude of another instant would turn gravity
//!    with it, g·ω·Δt: 2.7 mm/s² of spurious horizontal acceleration for a 10°, 20 s roll at
//!    100 Hz). Its hold is centred: from half way after the previous sample to half way before
//!    the next (the midpoint rule, second-order accurate for a smooth acceleration), so an epoch
//!    can only be closed once the IMU sample after it has been released; released epochs wait
//!    for it (at most [`MAX_WAITING_EPOCHS`]). Holds are cut at epochs ([`IntervalAccumulator`](crate::ingest::strapdown::IntervalAccumulator)).
//!    A feedback sample closes the interval started by the previous one. A spacing of k + 1
//!    nominal periods (k samples lost, under the gap limit) is bridged by the two neighbours'
//!    holds, whose noise shape is scaled so that the span carries the variance held samples
//!    really have there ([`bridge`]; counted in [`IngestStats::imu_missing_samples`]).
//!
//! # Files
//!
//! One job each, all `impl Assembler` blocks over the state in this file: `clock.rs` (
//! step 1), `select.rs` (step 2), `reorder.rs` (step 3), `interval.rs` (step 4, epochs and broken
//! chains), [`gap`] (when a feedback interval is a gap), `observe.rs` (a feedback sample's rows
//! and their noise) and [`bridge`] (the noise weight of the holds that bridge lost IMU samples,
//! from the samples' own correlation).
//!
//! # Restarts and skips
//!
//! An interval is unusable, and the chain of epochs is broken, when:
//! - `feedback_gap`: T > `feedback_gap_intervals` × the feedback stream's nominal spacing (the
//!   upper quartile of its last 16 spacings) and T > 1 s, or T > `max_gap_s`, the ceiling that
//!   keeps the pre-integration valid ([`gap`]);
//! - `imu_gap`: two consecutive IMU samples are further apart than `imu_gap_periods` nominal
//!   periods (median of the last 16 sample spacings; `max_gap_s` until 3 are known), or no sample
//!   covers part of the interval (its start lies before the first sample);
//! - `stale_attitude`: a sample used in the interval is further than `attitude_max_age_s` from
//!   every attitude sample;
//! - `reboot`, `time_backwards`: see the clock check;
//! - `source_switch`: the feedback source changed;
//! - `estimator_error`: the estimator refused an epoch ([`Assembler::estimator_failed`]).
//!
//! A broken chain emits one [`Action::Restart`] if epochs of it reached the estimator (the
//! estimator then keeps what it learned of S_v and re-initialises its state at the next epoch);
//! the feedback sample that ends a broken interval becomes the first epoch of the next chain, and
//! is only emitted (with `interval: None`) together with the next good interval, so an outage of
//! many intervals costs one restart. `restarts` counts the Restart actions by reason; `skipped`
//! counts the messages not used, by reason: the IMU samples (and a waiting first epoch) of a
//! discarded interval under the reason that discarded it, plus `duplicate`, `late`,
//! `invalid_attitude`, `bad_position`, `no_feedback_rows`, and whatever the caller adds with
//! [`Assembler::count_skipped`] (the decoder's rejections, the tlog reader's corrupt frames).
//!
//! # Extension points
//!
//! - **Feedback latency** is applied here (`feedback_delay_s`), before ordering: the estimator
//!   only sees effective times. [`crate::pipeline::latency::LatencyTracker`] estimates it by
//!   running assemblers at several constant delays and comparing their likelihoods.
//! - **Correlated feedback error and estimated R** are modelled by the estimator
//!   ([`crate::estimators::mlx`]: Gauss–Markov states appended to the state, R = κ · the
//!   variance given here), so epochs keep their shape: every row's variance comes from
//!   `Assembler::row_std` (the source's accuracy fields, else the configured defaults) and is
//!   the starting point and scale of R, not its level.
//!
//! Memory is bounded: the queue by [`MAX_QUEUED_EVENTS`], the attitude track by its capacity,
//! the interval by running sums; counters are fixed-size except `skipped`, keyed by reason.

use std::collections::{BTreeMap, VecDeque};

pub mod bridge;
mod clock;
pub mod gap;
mod interval;
mod observe;
mod reorder;
mod select;

use bridge::SecondDifferences;
use gap::FeedbackGapRule;
use interval::{Chain, Held, OpenInterval};
use reorder::{Entry, Queued};

use tracing::info;

use crate::ingest::accel_log::AccelerationLog;
use crate::ingest::config::IngestConfig;
use crate::ingest::event::{Event, FeedbackSource, ImuSource};
use crate::ingest::geodetic::LocalTangentPlane;
pub use crate::ingest::reason::RestartReason;
use crate::ingest::reason::SkipReason;
use crate::ingest::strapdown::{AttitudeInsert, AttitudeTrack, Interval3, STATES};
use crate::model::{BiasModel, Observation};

/// Largest number of events the reorder queue (and the selection look-ahead) holds; beyond it the
/// oldest are processed early.
pub const MAX_QUEUED_EVENTS: usize = 65_536;
/// Largest number of attitude samples kept.
pub const ATTITUDE_CAPACITY: usize = 4096;
/// Largest number of released feedback epochs waiting for the IMU to reach them.
pub const MAX_WAITING_EPOCHS: usize = 64;
/// Number of recent IMU sample spacings the nominal period is the median of.
const PERIOD_HISTORY: usize = 16;

/// One feedback epoch ready for [`crate::estimators::VrwEstimator::step`].
#[derive(Debug, Clone, PartialEq)]
pub struct Epoch {
    /// The model from the previous epoch to this one; `None` for the first epoch of a chain.
    pub interval: Option<Interval3>,
    /// The feedback at this epoch.
    pub obs: Observation<STATES>,
    /// Effective time of the epoch (µs since boot, feedback delay removed).
    pub time_us: u64,
}

/// What the caller should do next.
// An epoch carries its interval by value (≈ 3 KB): epochs come at the feedback rate, so moving
// them costs nothing next to the estimator step, and callers need no boxes.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, PartialEq)]
pub enum Action {
    /// Feed this epoch to the estimator.
    Epoch(Epoch),
    /// Break the estimator's chain of epochs (keep what it learned).
    Restart {
        /// Why.
        reason: RestartReason,
        /// Time of the break (µs since boot, the stream time at which it was detected).
        time_us: u64,
    },
}

/// Measurement-noise standard deviations that override every other source (command-line flags),
/// horizontal (north, east) and vertical (down) apart: a GPS's vertical error is 1.5–2× its
/// horizontal one, and one number for both makes the vertical S_v absorb the difference.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct NoiseOverride {
    /// Horizontal position noise standard deviation (m).
    pub pos_h_std_m: Option<f64>,
    /// Vertical position noise standard deviation (m).
    pub pos_v_std_m: Option<f64>,
    /// Horizontal velocity noise standard deviation (m/s).
    pub vel_h_std_mps: Option<f64>,
    /// Vertical velocity noise standard deviation (m/s).
    pub vel_v_std_mps: Option<f64>,
}

impl NoiseOverride {
    /// The same position and velocity noise on every axis.
    pub fn every_axis(pos_std_m: Option<f64>, vel_std_mps: Option<f64>) -> Self {
        Self {
            pos_h_std_m: pos_std_m,
            pos_v_std_m: pos_std_m,
            vel_h_std_mps: vel_std_mps,
            vel_v_std_mps: vel_std_mps,
        }
    }

    /// Position σ north, east, down where overridden.
    pub fn pos_ned_m(&self) -> [Option<f64>; 3] {
        [self.pos_h_std_m, self.pos_h_std_m, self.pos_v_std_m]
    }

    /// Velocity σ north, east, down where overridden.
    pub fn vel_ned_mps(&self) -> [Option<f64>; 3] {
        [self.vel_h_std_mps, self.vel_h_std_mps, self.vel_v_std_mps]
    }
}

/// Counts of what the assembler saw, used, skipped and restarted.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct IngestStats {
    /// IMU samples of the chosen source that reached integration.
    pub imu_samples: u64,
    /// Feedback samples of the chosen source that reached the interval logic.
    pub feedback_samples: u64,
    /// Attitude samples stored.
    pub attitude_samples: u64,
    /// Epochs emitted.
    pub epochs: u64,
    /// Messages not used, by reason.
    pub skipped: BTreeMap<SkipReason, u64>,
    /// Restart actions emitted, by reason.
    pub restarts: BTreeMap<RestartReason, u64>,
    /// IMU events seen, by source (chosen or not).
    pub seen_imu: BTreeMap<&'static str, u64>,
    /// Feedback events seen, by source (chosen or not).
    pub seen_feedback: BTreeMap<&'static str, u64>,
    /// The IMU source in use, once chosen.
    pub imu_source: Option<ImuSource>,
    /// The feedback source in use (the last one, after any upgrade), once chosen.
    pub feedback_source: Option<FeedbackSource>,
    /// True when the autopilot's own filter output was used as feedback at some point.
    pub used_autopilot_output: bool,
    /// Effective time of the first and last epoch emitted (µs since boot).
    pub epoch_time_range_us: Option<(u64, u64)>,
    /// Time of the first and last feedback sample of the chosen source (µs since boot).
    pub feedback_time_range_us: Option<(u64, u64)>,
    /// IMU samples missing on the stream's own grid (spacings of a whole number of nominal
    /// periods, under the gap limit) and bridged by holds with their noise weight.
    pub imu_missing_samples: u64,
}

/// Number of IMU sources.
const IMU_STREAMS: usize = ImuSource::ALL.len();
/// Number of feedback sources.
const FEEDBACK_STREAMS: usize = FeedbackSource::ALL.len();
/// Streams with their own clock check: every IMU source, every feedback source, attitude.
const STREAMS: usize = IMU_STREAMS + FEEDBACK_STREAMS + 1;
const ATTITUDE_STREAM: usize = STREAMS - 1;

/// The clock-check stream of an event; `None` for events the assembler does not use.
fn stream_of(event: &Event) -> Option<usize> {
    match event {
        Event::Imu(s) => Some(s.source.rank()),
        Event::Feedback(s) => Some(IMU_STREAMS + s.source.rank()),
        Event::Attitude(_) => Some(ATTITUDE_STREAM),
        Event::Flight(_) => None,
    }
}

/// The ingestion state machine; see the module documentation.
#[derive(Debug, Clone)]
pub struct Assembler {
    config: IngestConfig,
    bias: [BiasModel; 3],
    noise: NoiseOverride,
    reorder_us: u64,
    delay_us: u64,
    /// When a feedback interval is too long to use ([`gap`]).
    feedback_gap: FeedbackGapRule,
    attitude_max_age_us: u64,
    reboot_us: u64,

    selecting: bool,
    selection_start_us: Option<u64>,
    active_imu: Option<ImuSource>,
    /// Feedback source in force for events entering the queue.
    push_feedback: Option<FeedbackSource>,
    /// Feedback source in force for events leaving the queue.
    active_feedback: Option<FeedbackSource>,
    warned_autopilot_output: bool,

    newest_by_stream: [Option<u64>; STREAMS],
    last_released_by_stream: [Option<u64>; STREAMS],
    newest_us: u64,
    released_until_us: Option<u64>,
    queue: VecDeque<Entry>,

    attitude: AttitudeTrack,
    /// The last IMU sample: its time and what its hold applies.
    prev_imu: Option<(u64, Held)>,
    /// IMU time consumed so far: pieces up to here are integrated.
    imu_time_us: Option<u64>,
    /// Feedback epochs released but waiting for IMU time to reach them.
    waiting: VecDeque<(u64, Observation<STATES>)>,
    spacings_us: [u64; PERIOD_HISTORY],
    spacing_count: usize,
    gap_limit_us: u64,
    /// Median of the recent IMU spacings (µs); 0 until 3 are known.
    nominal_period_us: u64,
    /// The IMU samples' second differences, from which the noise weight of holds over lost
    /// samples is read.
    second_differences: SecondDifferences,
    ltp: Option<LocalTangentPlane>,
    /// The IMU pieces' accelerations, when logged for other chains.
    accel_log: Option<AccelerationLog>,

    chain: Chain,
    open: Option<OpenInterval>,

    seen_imu: [u64; IMU_STREAMS],
    seen_feedback: [u64; FEEDBACK_STREAMS],
    stats: IngestStats,
}

impl Assembler {
    /// A state machine for `config` (checked by the caller with [`IngestConfig::check`]) with the
    /// per-body-axis bias models and the command-line noise overrides.
    pub fn new(config: &IngestConfig, bias: [BiasModel; 3], noise: NoiseOverride) -> Self {
        let us = |s: f64| (s * 1e6).round().max(0.0) as u64;
        let selecting = config.imu_source.is_none() || config.feedback_source.is_none();
        let mut a = Self {
            config: config.clone(),
            bias,
            noise,
            reorder_us: us(config.reorder_window_s),
            delay_us: config.feedback_delay_us(),
            feedback_gap: FeedbackGapRule::new(config.feedback_gap_intervals, us(config.max_gap_s)),
            attitude_max_age_us: us(config.attitude_max_age_s),
            reboot_us: us(config.reboot_max_boot_time_s),
            selecting,
            selection_start_us: None,
            active_imu: config.imu_source,
            push_feedback: config.feedback_source,
            active_feedback: config.feedback_source,
            warned_autopilot_output: false,
            newest_by_stream: [None; STREAMS],
            last_released_by_stream: [None; STREAMS],
            newest_us: 0,
            released_until_us: None,
            queue: VecDeque::new(),
            attitude: AttitudeTrack::new(ATTITUDE_CAPACITY),
            prev_imu: None,
            imu_time_us: None,
            waiting: VecDeque::new(),
            spacings_us: [0; PERIOD_HISTORY],
            spacing_count: 0,
            gap_limit_us: us(config.max_gap_s),
            nominal_period_us: 0,
            second_differences: SecondDifferences::default(),
            ltp: None,
            accel_log: None,
            chain: Chain::Idle,
            open: None,
            seen_imu: [0; IMU_STREAMS],
            seen_feedback: [0; FEEDBACK_STREAMS],
            stats: IngestStats::default(),
        };
        if !selecting {
            a.note_feedback_choice();
        }
        a.stats.imu_source = a.active_imu;
        a.stats.feedback_source = a.active_feedback;
        a
    }

    /// What was seen, used, skipped and restarted so far.
    pub fn stats(&self) -> IngestStats {
        let mut s = self.stats.clone();
        s.seen_imu = ImuSource::ALL
            .iter()
            .filter(|src| self.seen_imu[ImuSource::rank(**src)] > 0)
            .map(|src| (ImuSource::name(*src), self.seen_imu[ImuSource::rank(*src)]))
            .collect();
        s.seen_feedback = FeedbackSource::ALL
            .iter()
            .filter(|src| self.seen_feedback[FeedbackSource::rank(**src)] > 0)
            .map(|src| {
                (
                    FeedbackSource::name(*src),
                    self.seen_feedback[FeedbackSource::rank(*src)],
                )
            })
            .collect();
        s
    }

    /// The nominal IMU sample period (µs): the median of the recent spacings; `None` until three
    /// are known.
    pub fn nominal_imu_period_us(&self) -> Option<u64> {
        (self.nominal_period_us > 0).then_some(self.nominal_period_us)
    }

    /// The local tangent plane feedback positions are expressed on (set by the first geodetic
    /// fix), if any yet.
    pub fn tangent_plane(&self) -> Option<LocalTangentPlane> {
        self.ltp
    }

    /// Expresses feedback positions on `ltp` from now on, instead of a plane at this assembler's
    /// own first fix (chains compared on the same samples then see the same coordinates).
    pub fn share_tangent_plane(&mut self, ltp: Option<LocalTangentPlane>) {
        if ltp.is_some() {
            self.ltp = ltp;
        }
    }

    /// Logs the acceleration of every IMU piece from now on, keeping the last `keep_s` seconds
    /// (for chains at other delays that integrate no IMU themselves).
    pub fn log_accelerations(&mut self, keep_s: f64) {
        if self.accel_log.is_none() {
            self.accel_log = Some(AccelerationLog::new(keep_s));
        }
    }

    /// Lends the acceleration log out (pieces are not logged meanwhile); give it back with
    /// [`Self::put_acceleration_log`].
    pub fn take_acceleration_log(&mut self) -> Option<AccelerationLog> {
        self.accel_log.take()
    }

    /// Takes the lent acceleration log back.
    pub fn put_acceleration_log(&mut self, log: Option<AccelerationLog>) {
        if log.is_some() {
            self.accel_log = log;
        }
    }

    /// Number of events waiting in the reorder queue (bounded by [`MAX_QUEUED_EVENTS`]).
    pub fn queued_events(&self) -> usize {
        self.queue.len()
    }

    /// Number of attitude samples held (bounded by [`ATTITUDE_CAPACITY`]).
    pub fn attitude_samples_held(&self) -> usize {
        self.attitude.len()
    }

    /// Counts `n` messages skipped for `reason` outside the assembler (decoder rejections,
    /// corrupt tlog frames), so one summary holds every skip.
    pub fn count_skipped(&mut self, reason: SkipReason, n: u64) {
        if n > 0 {
            *self.stats.skipped.entry(reason).or_default() += n;
        }
    }

    /// Tells the assembler that the estimator refused the last epoch and was restarted by the
    /// caller: the chain starts again at the next feedback sample.
    pub fn estimator_failed(&mut self) {
        *self.stats.restarts.entry(RestartReason::EstimatorError).or_default() += 1;
        self.chain = Chain::Idle;
        self.open = None;
    }

    /// Takes one event, in the order received, and appends the resulting actions to `out`.
    pub fn push(&mut self, event: Event, out: &mut Vec<Action>) {
        let raw_us = event.time_us();
        let Some(stream) = stream_of(&event) else {
            return;
        };
        // Streams not in use (nor candidates for an upgrade) are only counted: their clocks may
        // be on another time base and their duplicates do not matter.
        let relevant = match &event {
            Event::Attitude(_) => true,
            Event::Flight(_) => false,
            Event::Imu(s) => {
                self.seen_imu[ImuSource::rank(s.source)] += 1;
                self.selecting || self.active_imu.is_none_or(|a| a == s.source)
            }
            Event::Feedback(f) => {
                self.seen_feedback[FeedbackSource::rank(f.source)] += 1;
                self.selecting
                    || self.push_feedback == Some(f.source)
                    || (self.config.feedback_source.is_none()
                        && self
                            .push_feedback
                            .is_none_or(|cur| FeedbackSource::rank(f.source) < FeedbackSource::rank(cur)))
            }
        };
        if !relevant {
            return;
        }
        // The clock check runs on the streams in use only (feedback: once chosen), so a
        // candidate on another time base cannot restart anything.
        let checked = match &event {
            Event::Feedback(f) => !self.selecting && self.push_feedback == Some(f.source),
            _ => true,
        };
        if !self.clock_check(stream, raw_us, checked, out) {
            return;
        }

        match event {
            Event::Attitude(a) => {
                match self.attitude.insert(a.time_us, a.q_body_to_ned) {
                    AttitudeInsert::Stored => self.stats.attitude_samples += 1,
                    AttitudeInsert::Duplicate => self.count_skipped(SkipReason::Duplicate, 1),
                    AttitudeInsert::Invalid => self.count_skipped(SkipReason::InvalidAttitude, 1),
                }
                self.note_selection_time(raw_us);
                self.advance_horizon(raw_us);
            }
            Event::Imu(s) => {
                self.note_selection_time(raw_us);
                if !self.selecting {
                    if self.active_imu.is_none() {
                        self.choose_imu(s.source);
                    }
                    if self.active_imu != Some(s.source) {
                        return;
                    }
                }
                self.advance_horizon(raw_us);
                self.enqueue(raw_us, Queued::Imu(s));
            }
            Event::Feedback(mut f) => {
                let t = raw_us.saturating_sub(self.delay_us);
                f.time_us = t;
                if !self.selecting && self.push_feedback != Some(f.source) {
                    // Not the source in use, yet relevant: a better one, to upgrade to.
                    if self.released_until_us.is_some_and(|r| t < r) {
                        // Too late to switch at its own time; the next sample of the source will.
                        self.count_skipped(SkipReason::Late, 1);
                        return;
                    }
                    info!(from = ?self.push_feedback, to = ?f.source, time_us = t, "feedback source upgraded");
                    self.push_feedback = Some(f.source);
                    self.enqueue(t, Queued::Switch(f.source));
                }
                self.advance_horizon(raw_us);
                self.enqueue(t, Queued::Feedback(f));
            }
            Event::Flight(_) => unreachable!("flight events have no stream and returned above"),
        }
        if self.selecting && self.queue.len() >= MAX_QUEUED_EVENTS {
            self.select_sources();
        }
        self.release(out);
    }

    /// Ends the stream: chooses sources if still undecided and processes everything queued. The
    /// interval after the last epoch is incomplete and dropped.
    pub fn finish(&mut self, out: &mut Vec<Action>) {
        if self.selecting {
            self.select_sources();
        }
        while let Some(e) = self.queue.pop_front() {
            self.process(e, out);
        }
    }
}
