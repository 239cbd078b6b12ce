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
//!    for it (at most [`MAX_WAITING_EPOCHS`]). Holds are cut at epochs ([`IntervalAccumulator`]).
//!    A feedback sample closes the interval started by the previous one.
//!
//! # Restarts and skips
//!
//! An interval is unusable, and the chain of epochs is broken, when:
//! - `feedback_gap`: T > `max_gap_s`;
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
//!   only sees effective times. A latency estimated online would replace the constant in
//!   [`Assembler::push`].
//! - **Correlated feedback error** (GPS velocity error is Gauss–Markov with τ ≈ 1 s): either
//!   measurement differencing (z'_k = z_k − φ z_{k−1}, h' = h F − φ h) in
//!   `Assembler::observation`, which keeps the state size, or shaping-filter states appended by
//!   [`IntervalAccumulator::finish`] with matching rows here.
//! - **Estimated R**: every row's variance comes from `Assembler::row_std`; an online estimate of R
//!   would replace it without changing the epochs' shape.
//!
//! Memory is bounded: the queue by [`MAX_QUEUED_EVENTS`], the attitude track by its capacity,
//! the interval by running sums; counters are fixed-size except `skipped`, keyed by reason.

use std::collections::{BTreeMap, VecDeque};

use nalgebra::{Matrix3, Vector3};
use tracing::{debug, info, warn};

use crate::config::IngestConfig;
use crate::ingest::event::{Event, FeedbackSample, FeedbackSource, ImuSample, ImuSource, Position};
use crate::ingest::geodetic::LocalTangentPlane;
pub use crate::ingest::reason::RestartReason;
use crate::ingest::reason::SkipReason;
use crate::ingest::strapdown::{AttitudeInsert, AttitudeTrack, Interval3, IntervalAccumulator, STATES};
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

/// Measurement-noise standard deviations that override every other source (command-line flags).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct NoiseOverride {
    /// Position noise standard deviation for every axis (m).
    pub pos_std_m: Option<f64>,
    /// Velocity noise standard deviation for every axis (m/s).
    pub vel_std_mps: Option<f64>,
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

/// What waits in the reorder queue.
#[derive(Debug, Clone, PartialEq)]
enum Queued {
    Imu(ImuSample),
    /// Feedback with its time already shifted by the delay.
    Feedback(FeedbackSample),
    /// Switch the feedback source at this time.
    Switch(FeedbackSource),
}

#[derive(Debug, Clone, PartialEq)]
struct Entry {
    time_us: u64,
    item: Queued,
}

/// Where the chain of epochs stands.
#[derive(Debug, Clone, PartialEq)]
enum Chain {
    /// No epoch yet since the last break.
    Idle,
    /// The first epoch of a new chain, held back until the interval after it proves usable.
    Pending { obs: Observation<STATES>, time_us: u64 },
    /// Epochs of this chain have reached the estimator.
    Running,
}

/// What an IMU sample's hold applies: its specific force and the attitude at its time (`None`
/// when the attitude was stale).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Held {
    force_body_mps2: Vector3<f64>,
    rot: Option<Matrix3<f64>>,
}

/// The interval being integrated since the last feedback epoch.
#[derive(Debug, Clone)]
struct OpenInterval {
    start_us: u64,
    covered_us: u64,
    acc: IntervalAccumulator,
    fault: Option<RestartReason>,
    imu_samples: u64,
}

/// The ingestion state machine; see the module documentation.
#[derive(Debug, Clone)]
pub struct Assembler {
    config: IngestConfig,
    bias: [BiasModel; 3],
    noise: NoiseOverride,
    reorder_us: u64,
    delay_us: u64,
    max_gap_us: u64,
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
    ltp: Option<LocalTangentPlane>,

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
            max_gap_us: us(config.max_gap_s),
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
            ltp: None,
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
        if let Some(newest) = self.newest_by_stream[stream].filter(|_| checked) {
            if raw_us == newest {
                self.count_skipped(SkipReason::Duplicate, 1);
                return;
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

    /// The input went quiet (a live link lost): processes everything queued and breaks the chain
    /// with [`RestartReason::LinkQuiet`], since the next data cannot continue this interval. The
    /// stream clocks are kept, so a reboot during the silence is still recognised.
    pub fn flush(&mut self, out: &mut Vec<Action>) {
        if self.selecting {
            self.select_sources();
        }
        while let Some(e) = self.queue.pop_front() {
            self.process(e, out);
        }
        let t = self.released_until_us.unwrap_or(self.newest_us);
        self.count_skipped(SkipReason::Broken(RestartReason::LinkQuiet), self.waiting.len() as u64);
        self.waiting.clear();
        self.break_chain(RestartReason::LinkQuiet, t, out);
        self.prev_imu = None;
        self.imu_time_us = None;
    }

    fn note_selection_time(&mut self, t: u64) {
        if !self.selecting {
            return;
        }
        let start = *self.selection_start_us.get_or_insert(t);
        if t >= start.saturating_add((self.config.selection_window_s * 1e6) as u64) {
            self.select_sources();
        }
    }

    fn advance_horizon(&mut self, raw_us: u64) {
        self.newest_us = self.newest_us.max(raw_us);
    }

    fn enqueue(&mut self, time_us: u64, item: Queued) {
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

    fn release(&mut self, out: &mut Vec<Action>) {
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

    fn choose_imu(&mut self, s: ImuSource) {
        self.active_imu = Some(s);
        self.stats.imu_source = Some(s);
        info!(imu = ImuSource::name(s), "IMU source chosen");
    }

    fn note_feedback_choice(&mut self) {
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

    fn select_sources(&mut self) {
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

    fn discontinuity(&mut self, reason: RestartReason, from_us: u64, to_us: u64, out: &mut Vec<Action>) {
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
        self.prev_imu = None;
        self.imu_time_us = None;
        self.waiting.clear();
    }

    fn process(&mut self, e: Entry, out: &mut Vec<Action>) {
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

    /// True (and counted) when the stream already released an event at this time.
    fn released_duplicate(&mut self, stream: usize, t: u64) -> bool {
        if self.last_released_by_stream[stream] == Some(t) {
            self.count_skipped(SkipReason::Duplicate, 1);
            return true;
        }
        self.last_released_by_stream[stream] = Some(t);
        false
    }

    fn on_imu(&mut self, s: ImuSample, out: &mut Vec<Action>) {
        self.stats.imu_samples += 1;
        // The attitude of a sample is taken at the sample's own time: f and R then describe the
        // same instant (see the module documentation).
        let rot = self.attitude.rotation_at(s.time_us, self.attitude_max_age_us).ok();
        let current = Held {
            force_body_mps2: Vector3::from(s.specific_force_body_mps2),
            rot,
        };
        match self.prev_imu.take() {
            Some((t_prev, prev)) => {
                let dt = s.time_us.saturating_sub(t_prev);
                if dt > self.gap_limit_us {
                    self.advance(s.time_us, None, out);
                } else {
                    // Centred holds: the boundary between two samples is half way between them.
                    self.advance(t_prev + dt / 2, Some(prev), out);
                    self.advance(s.time_us, Some(current), out);
                }
                self.note_spacing(dt);
            }
            None => self.advance(s.time_us, None, out),
        }
        if let Some(open) = self.open.as_mut() {
            open.imu_samples += 1;
        }
        self.attitude.prune_before(s.time_us);
        self.prev_imu = Some((s.time_us, current));
    }

    fn note_spacing(&mut self, dt_us: u64) {
        self.spacings_us[self.spacing_count % PERIOD_HISTORY] = dt_us;
        self.spacing_count += 1;
        let n = self.spacing_count.min(PERIOD_HISTORY);
        // The median is refreshed every few samples: the limit only needs to follow slow changes.
        if n >= 3 && (self.spacing_count.is_multiple_of(4) || n < PERIOD_HISTORY) {
            let mut v = self.spacings_us;
            let v = &mut v[..n];
            v.sort_unstable();
            let median = v[n / 2] as f64;
            self.gap_limit_us = ((median * self.config.imu_gap_periods) as u64).max(1);
        }
    }

    /// Consumes IMU time up to `to_us` with `held` (`None`: no IMU data there), closing every
    /// waiting epoch on the way.
    fn advance(&mut self, to_us: u64, held: Option<Held>, out: &mut Vec<Action>) {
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

    /// Marks the open interval as lacking IMU data up to `t` (used before the first sample).
    fn integrate_piece(&mut self, t: u64, held: Option<&Held>) {
        if let Some(open) = self.open.as_ref() {
            let from = open.start_us;
            self.integrate_piece_from(from, t, held);
        }
    }

    /// Adds the piece [`from`, `to`) of the held sample to the open interval.
    fn integrate_piece_from(&mut self, from: u64, to: u64, held: Option<&Held>) {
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
            }) => {
                let start_s = (from - open.start_us) as f64 * 1e-6;
                open.acc
                    .add_piece(start_s, (to - from) as f64 * 1e-6, force_body_mps2, r);
                open.covered_us += to - from;
            }
        }
    }

    fn on_feedback(&mut self, f: FeedbackSample, out: &mut Vec<Action>) {
        self.stats.feedback_samples += 1;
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
    fn close_epoch(&mut self, t: u64, obs: Observation<STATES>, out: &mut Vec<Action>) {
        let Some(open) = self.open.as_ref() else {
            self.start_chain(t, obs);
            return;
        };
        if t <= open.start_us {
            self.count_skipped(SkipReason::Duplicate, 1);
            return;
        }
        let t_us = t - open.start_us;
        let fault = if t_us > self.max_gap_us {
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

    fn emit(&mut self, epoch: Epoch, out: &mut Vec<Action>) {
        self.stats.epochs += 1;
        let t = epoch.time_us;
        self.stats.epoch_time_range_us = Some(self.stats.epoch_time_range_us.map_or((t, t), |(a, _)| (a, t)));
        out.push(Action::Epoch(epoch));
    }

    fn open_interval(&mut self, t: u64) {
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

    fn start_chain(&mut self, t: u64, obs: Observation<STATES>) {
        self.chain = Chain::Pending { obs, time_us: t };
        self.open_interval(t);
    }

    /// Breaks the chain: counts what is lost, emits a restart if the estimator saw this chain.
    fn break_chain(&mut self, reason: RestartReason, t: u64, out: &mut Vec<Action>) {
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

    /// Standard deviations (m, m/s) of the rows of a feedback sample, north, east, down.
    fn row_std(&self, f: &FeedbackSample) -> ([f64; 3], [f64; 3]) {
        let good = |v: &[f64; 3]| v.iter().all(|x| x.is_finite() && *x > 0.0);
        let pos = match self.noise.pos_std_m {
            Some(s) => [s; 3],
            None => f.pos_std_m.filter(good).unwrap_or(self.config.default_pos_std_m),
        };
        let vel = match self.noise.vel_std_mps {
            Some(s) => [s; 3],
            None => f
                .vel_std_mps
                .map(|s| [s; 3])
                .filter(good)
                .unwrap_or(self.config.default_vel_std_mps),
        };
        (pos, vel)
    }

    /// The observation rows of a feedback sample: NED position and the velocity components it
    /// has; `None` (and counted) when it has none usable.
    fn observation(&mut self, f: &FeedbackSample) -> Option<Observation<STATES>> {
        let pos = match f.position {
            None => None,
            Some(Position::Ned(p)) => Some(p),
            Some(Position::Geodetic {
                lat_deg,
                lon_deg,
                alt_m,
            }) => {
                let ltp = match self.ltp {
                    Some(l) => Ok(l),
                    None => LocalTangentPlane::new(lat_deg, lon_deg, alt_m).inspect(|l| self.ltp = Some(*l)),
                };
                match ltp.and_then(|l| l.to_ned_m(lat_deg, lon_deg, alt_m)) {
                    Ok(p) => Some(p),
                    Err(e) => {
                        debug!(error = %e, "feedback position dropped");
                        self.count_skipped(SkipReason::BadPosition, 1);
                        return None;
                    }
                }
            }
        };
        let (pos_std, vel_std) = self.row_std(f);
        let pos_rows: [Option<(f64, f64)>; 3] = std::array::from_fn(|j| {
            pos.map(|p| (p[j], pos_std[j] * pos_std[j]))
                .filter(|(z, _)| z.is_finite())
        });
        let vel_rows: [Option<(f64, f64)>; 3] = std::array::from_fn(|j| {
            f.vel_ned_mps[j]
                .filter(|v| v.is_finite())
                .map(|v| (v, vel_std[j] * vel_std[j]))
        });
        let obs = Observation::pos_vel(&pos_rows, &vel_rows);
        if obs.rows.is_empty() {
            self.count_skipped(SkipReason::NoFeedbackRows, 1);
            return None;
        }
        Some(obs)
    }
}
