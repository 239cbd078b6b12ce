//! The one path from MAVLink messages to an estimate, shared by `replay`, `run`, the tests and
//! the benches.
//!
//! ```text
//! (rx time, header, message) ─▶ vehicle filter ─▶ decode ─▶ selection ─▶ LatencyTracker ─▶ Summary
//!          │                     (system id)      (SI)     (in air,     (per latency tried:  (+ verdict,
//!          │                                               window,       Assembler ─▶         EKF
//!          │                                               tilt)         estimator ─▶ fit     parameter)
//!          │                                                             diagnostics)
//!          ├─▶ PARAM_VALUE ─▶ vehicle parameters
//!          └─▶ HEARTBEAT / EXTENDED_SYS_STATE ─▶ autopilot, flight state
//! ```
//!
//! The [`LatencyTracker`] holds one assembler + estimator chain for a fixed latency, or the
//! chains of the latency search ([`crate::pipeline::latency`]); the summary reports the chain at
//! the estimated latency, with its diagnostics.
//!
//! [`Pipeline`] is sans-IO: it takes one message at a time in the order received, holds bounded
//! state (the assembler's queues, a fixed estimator, counters keyed by message type and reason,
//! and the parameters seen), and can be read at any moment ([`Pipeline::estimate`],
//! [`Pipeline::summary`]). It never looks at the wall clock: a live link that goes quiet leaves
//! its events in the reorder queue until the next messages release them, exactly as a replay of
//! the recorded messages does; a file calls [`Pipeline::finish`] at its end.
//!
//! # Which vehicle
//!
//! Messages become events in [`MessageEvents`] (the one place; the at-rest calibration uses it
//! too). They are taken from one vehicle: the system id of the first autopilot HEARTBEAT, or else
//! of the first IMU or attitude message.
//! IMU, attitude and the autopilot's own position messages from other system ids are skipped
//! (`other_system`); external-pose feedback (ATT_POS_MOCAP, VISION_POSITION_ESTIMATE, ODOMETRY)
//! is accepted from any system id, since a ground station or companion computer sends it.
//! RAW_IMU is taken as milli-g (ArduPilot) unless the scenario's `[ekf] autopilot = "px4"`,
//! whose RAW_IMU holds raw sensor counts and is refused.
//!
//! # When a value is recommended
//!
//! [`Summary::recommendation`] is `None` unless the verdict is ok: every check of
//! [`crate::diagnostics::verdict::CheckName::ALL`] passed or was not applicable, among them the
//! parameter's own relative standard error at most
//! [`crate::diagnostics::DiagnosticsConfig::max_param_rel_std`] (the axes that cannot set it do
//! not block), feedback that is not the autopilot's own filter output (already fused with this
//! IMU, so S_v comes out low), and √(S_v/dt) inside the parameter's range without clamping; each
//! refusing check gives one reason.

pub mod latency;

use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};

use mavlink::MavHeader;
use mavlink::Message;
use mavlink::dialects::ardupilotmega::MavMessage;

use crate::config::{Checked, ConfigError, Scenario};
use crate::diagnostics::selection::{DataSelector, SelectionConfig};
use crate::diagnostics::verdict::{Check, CheckName, JudgeInput, StreamChecks, judge};
use crate::diagnostics::{DiagnosticsConfig, FitMonitor, StreamMonitor, diagnostics};
use crate::estimators::{Method, SvEstimate};
use crate::ingest::assemble::{IngestStats, NoiseOverride};
use crate::ingest::event::{Event, FeedbackSource, FlightState};
use crate::ingest::latency_options::{LatencyEstimate, LatencyMode, LatencyOptions};
use crate::ingest::messages::{MessageEvents, MessageItem};
use crate::ingest::reason::{RestartReason, SkipReason};
use crate::ingest::sequence::SequenceReport;
use crate::ingest::strapdown::AXES;
use crate::params::{Autopilot, AxisRule, EkfConfig, ekf_param};
pub use crate::pipeline::latency::EpochObserver;
use crate::pipeline::latency::LatencyTracker;
use crate::report::{Recommendation, Sources, Summary};

/// Largest number of notes kept between two [`Pipeline::drain_notes`] calls; older ones are
/// dropped (they are also in the summary's counters).
pub const MAX_NOTES: usize = 256;
/// Largest number of distinct vehicle parameters kept.
pub const MAX_VEHICLE_PARAMS: usize = 4096;
/// Largest number of epochs [`Pipeline::decision`] lets pass before it judges again (1 s of a
/// 10 Hz GPS).
pub const DECISION_EVERY_EPOCHS: u64 = 10;

/// Where the scenario came from.
#[derive(Debug, Clone, PartialEq)]
pub enum ConfigOrigin {
    /// The configuration compiled in for this autopilot (`config/ardupilot.toml`, `config/px4.toml`).
    Embedded(Autopilot),
    /// A file given with `--config`.
    File(PathBuf),
}

impl std::fmt::Display for ConfigOrigin {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ConfigOrigin::Embedded(Autopilot::Ardupilot) => f.write_str("embedded ardupilot (config/ardupilot.toml)"),
            ConfigOrigin::Embedded(Autopilot::Px4) => f.write_str("embedded px4 (config/px4.toml)"),
            ConfigOrigin::File(p) => write!(f, "{}", p.display()),
        }
    }
}

/// Everything a pipeline needs, validated: build it with [`PipelineConfig::embedded`],
/// [`PipelineConfig::from_file`] or [`PipelineConfig::new`].
#[derive(Debug, Clone)]
pub struct PipelineConfig {
    scenario: Scenario,
    checked: Checked<AXES>,
    origin: ConfigOrigin,
    method: Method,
    noise: NoiseOverride,
    selection: SelectionConfig,
    diagnostics: DiagnosticsConfig,
    latency: LatencyOptions,
    /// Why the latency options differ from the scenario's, when they do.
    latency_note: Option<String>,
}

impl PipelineConfig {
    /// Checks `scenario` (every section, three body axes).
    pub fn new(scenario: Scenario, origin: ConfigOrigin, method: Method) -> Result<Self, ConfigError> {
        let path = match &origin {
            ConfigOrigin::File(p) => p.clone(),
            ConfigOrigin::Embedded(_) => PathBuf::from("(embedded)"),
        };
        let checked = scenario.check::<AXES>(&path)?;
        // The accelerometer filter when the vehicle does not report it: ArduCopter's
        // INS_ACCEL_FILTER default 20 Hz, PX4's IMU_ACCEL_CUTOFF default 30 Hz.
        let accel_filter_hz = match scenario.ekf.as_ref().map(|e| e.autopilot) {
            Some(Autopilot::Px4) => 30.0,
            _ => 20.0,
        };
        let mut config = Self {
            latency: scenario.ingest.latency_options(),
            latency_note: None,
            scenario,
            checked,
            origin,
            method,
            noise: NoiseOverride::default(),
            selection: SelectionConfig::default(),
            diagnostics: DiagnosticsConfig {
                accel_filter_hz,
                ..DiagnosticsConfig::default()
            },
        };
        config.fit_latency_to_method();
        Ok(config)
    }

    /// Covariance matching has no likelihood to profile: its latency stays fixed at the
    /// configured `feedback_delay_s`, and the summary says so.
    fn fit_latency_to_method(&mut self) {
        if self.method == Method::Cm && self.latency.mode == LatencyMode::Estimate {
            let d = self.scenario.ingest.feedback_delay_s;
            self.latency.mode = LatencyMode::Fixed(d);
            self.latency_note = Some(format!(
                "method cm has no likelihood, so the feedback latency is not estimated: fixed at {d} s \
                 (ingest.feedback_delay_s); use ml or mlx to estimate it"
            ));
        }
    }

    /// The configuration compiled in for `autopilot`.
    pub fn embedded(autopilot: Autopilot, method: Method) -> Self {
        Self::new(Scenario::embedded(autopilot), ConfigOrigin::Embedded(autopilot), method)
            .expect("the embedded configurations are valid (tested)")
    }

    /// Reads and checks the scenario file at `path`.
    pub fn from_file(path: &Path, method: Method) -> Result<Self, ConfigError> {
        Self::new(Scenario::load(path)?, ConfigOrigin::File(path.into()), method)
    }

    /// Sets the command-line noise overrides.
    pub fn with_noise(mut self, noise: NoiseOverride) -> Self {
        self.noise = noise;
        self
    }

    /// Sets which data count (`--from/--to`, attitude limit).
    pub fn with_selection(mut self, selection: SelectionConfig) -> Self {
        self.selection = selection;
        self
    }

    /// Sets how the feedback latency is found (overriding the scenario's `[ingest]` keys).
    pub fn with_latency(mut self, latency: LatencyOptions) -> Self {
        self.latency = latency;
        self.latency_note = None;
        self.fit_latency_to_method();
        self
    }

    /// Sets only whether the latency is estimated or fixed (`--latency`), keeping the search
    /// range; `None` leaves it as it is.
    pub fn with_latency_mode(self, mode: Option<LatencyMode>) -> Self {
        match mode {
            Some(mode) => {
                let latency = LatencyOptions { mode, ..self.latency };
                self.with_latency(latency)
            }
            None => self,
        }
    }

    /// How the feedback latency is found.
    pub fn latency(&self) -> &LatencyOptions {
        &self.latency
    }

    /// Sets the diagnostics' levels and limits.
    pub fn with_diagnostics(mut self, diagnostics: DiagnosticsConfig) -> Self {
        self.diagnostics = diagnostics;
        self
    }

    /// The scenario.
    pub fn scenario(&self) -> &Scenario {
        &self.scenario
    }

    /// Where the scenario came from.
    pub fn origin(&self) -> &ConfigOrigin {
        &self.origin
    }

    /// The estimation method.
    pub fn method(&self) -> Method {
        self.method
    }
}

/// Something that happened in the stream, for a live log.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
#[serde(tag = "note", rename_all = "snake_case")]
pub enum Note {
    /// The chain of epochs broke (the estimator keeps what it learned).
    Restart {
        /// Why.
        reason: RestartReason,
        /// Stream time of the break (µs since boot).
        time_us: u64,
    },
    /// A vehicle parameter was seen (first time, or with a new value).
    VehicleParam {
        /// Parameter name.
        name: String,
        /// Its value.
        value: f64,
    },
    /// The vehicle's HEARTBEAT named its autopilot.
    Autopilot {
        /// Which.
        autopilot: Autopilot,
    },
}

/// Why a stream gave no estimate at all.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IngestError {
    /// No IMU message decoded.
    #[error(
        "no usable IMU data (HIGHRES_IMU, RAW_IMU with known scale, SCALED_IMU/2/3); messages seen: {seen}; \
         skipped: {skipped}"
    )]
    NoImu {
        /// Message counts by type.
        seen: String,
        /// Skips by reason.
        skipped: String,
    },
    /// No feedback message decoded.
    #[error(
        "no usable feedback (GPS_RAW_INT with 3-D fix, ATT_POS_MOCAP, ODOMETRY, VISION_POSITION_ESTIMATE, \
         LOCAL_POSITION_NED, GLOBAL_POSITION_INT); messages seen: {seen}; skipped: {skipped}"
    )]
    NoFeedback {
        /// Message counts by type.
        seen: String,
        /// Skips by reason.
        skipped: String,
    },
    /// IMU and feedback were present but no interval was usable.
    #[error(
        "IMU ({imu}) and feedback ({feedback}) found, but no feedback interval was usable ({attitude} attitude \
         samples); skipped: {skipped}; messages seen: {seen}"
    )]
    NoEpochs {
        /// IMU source.
        imu: &'static str,
        /// Feedback source.
        feedback: &'static str,
        /// Attitude samples stored.
        attitude: u64,
        /// Skips by reason.
        skipped: String,
        /// Message counts by type.
        seen: String,
    },
}

/// What the pipeline decides at a moment ([`Pipeline::decision`]).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Decision {
    /// The value to write, when the verdict is ok.
    pub recommendation: Option<Recommendation>,
    /// Why there is none: the verdict's reasons, then the summary's warnings (empty while a
    /// value is recommended).
    pub reasons: Vec<String>,
    /// Whether there is an estimate at all (before the first epoch there is nothing to refuse).
    pub has_estimate: bool,
}

/// The estimate and what was judged on it, before it is laid out as a [`Summary`].
struct Judged {
    stats: IngestStats,
    estimate: Option<[SvEstimate; AXES]>,
    ekf: Option<(EkfConfig, String)>,
    params: Option<crate::params::EkfParam>,
    latency: LatencyEstimate,
    feedback_model: Option<crate::estimators::mlx::FeedbackModelEstimate>,
    warnings: Vec<String>,
    verdict: crate::diagnostics::verdict::Verdict,
    recommendation: Option<Recommendation>,
}

/// The ingestion pipeline: see the module documentation.
pub struct Pipeline {
    config: PipelineConfig,
    input: String,
    /// Messages → events: which system is the vehicle, its flight state, Unix time at boot.
    decoder: MessageEvents,
    /// The assemblers and estimators, one per latency tried (one for a fixed latency).
    tracker: LatencyTracker,
    autopilot: Option<Autopilot>,
    messages: u64,
    message_counts: BTreeMap<&'static str, u64>,
    other_system: u64,
    vehicle_params: BTreeMap<String, f64>,
    flight: FlightState,
    notes: VecDeque<Note>,
    selector: DataSelector,
    streams: StreamMonitor,
    /// Bumped whenever a vehicle parameter changes (they can change the EKF's dt and range).
    params_version: u64,
    /// The decision as last brought up to date, and the (epochs, params_version) it was made at.
    decision: Decision,
    decided_at: Option<(u64, u64)>,
    /// Set by [`Pipeline::finish`] and [`Pipeline::refresh_decision`]: the next
    /// [`Pipeline::decision`] is judged on everything, however few epochs came since the last.
    decision_due: bool,
}

impl std::fmt::Debug for Pipeline {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Pipeline")
            .field("input", &self.input)
            .field("messages", &self.messages)
            .field("epochs", &self.tracker.stats().epochs)
            .finish_non_exhaustive()
    }
}

impl Pipeline {
    /// A pipeline for `config`; `input` names the stream in the summary (a file, a link address).
    pub fn new(config: PipelineConfig, input: impl Into<String>) -> Self {
        let setup = config.checked.setup();
        let tracker = LatencyTracker::new(
            &config.scenario.ingest,
            config.checked.bias,
            config.noise,
            config.method,
            &setup,
            config.latency,
        )
        .expect("PipelineConfig checks the latency search against the method")
        .with_diagnostics(config.diagnostics, setup.prior_std);
        let selector = DataSelector::new(config.selection);
        let decoder = MessageEvents::new(config.scenario.ekf.as_ref().map(|e| e.autopilot));
        Self {
            config,
            input: input.into(),
            decoder,
            tracker,
            autopilot: None,
            messages: 0,
            message_counts: BTreeMap::new(),
            other_system: 0,
            vehicle_params: BTreeMap::new(),
            flight: FlightState {
                time_us: 0,
                armed: None,
                landed: None,
            },
            notes: VecDeque::new(),
            selector,
            streams: StreamMonitor::default(),
            params_version: 0,
            decision: Decision::default(),
            decided_at: None,
            decision_due: false,
        }
    }

    /// Calls `observer` with every epoch before the estimator sees it; with the latency
    /// estimated, those of the chain at the lower end of the search range.
    pub fn observe_epochs(&mut self, observer: EpochObserver) {
        self.tracker.observe_epochs(observer);
    }

    /// One MAVLink message as received. `rx_unix_us` is the receive time in Unix µs (the tlog's
    /// stamp, or the wall clock of a live link); it is only used to put GPS times stamped in
    /// Unix time onto the vehicle's boot clock.
    pub fn push_message(&mut self, rx_unix_us: u64, header: &MavHeader, msg: &MavMessage) {
        self.messages += 1;
        *self.message_counts.entry(msg.message_name()).or_default() += 1;
        let item = self.decoder.push(rx_unix_us, header, msg);
        if self.autopilot.is_none()
            && let Some(ap) = self.decoder.seen_autopilot()
        {
            self.autopilot = Some(ap);
            self.note(Note::Autopilot { autopilot: ap });
        }
        match item {
            MessageItem::Event(event) => self.push_event(event),
            MessageItem::Param { name, value } => self.push_param(&name, value),
            MessageItem::Rejected(r) => self.count_skipped(SkipReason::Rejected(r), 1),
            MessageItem::OtherSystem => self.other_system += 1,
            MessageItem::Ignored => {}
        }
    }

    /// One already-decoded event from a non-MAVLink source (onboard logs), taken as the
    /// vehicle's own.
    pub fn push_event(&mut self, event: Event) {
        if let Event::Flight(f) = event {
            self.flight = f;
        } else {
            self.flight.time_us = self.flight.time_us.max(event.time_us());
        }
        // What data count (in air, window, attitude): excluded events are counted there.
        if !self.selector.admit(&event) {
            return;
        }
        match &event {
            Event::Imu(s) => self.streams.imu(s),
            Event::Feedback(f) => self.streams.feedback(f.source, f.time_us),
            _ => {}
        }
        self.tracker.push(event);
        self.take_restarts();
    }

    /// A vehicle parameter learned from the stream (PARAM_VALUE) or elsewhere (a log's PARM).
    pub fn push_param(&mut self, name: &str, value: f64) {
        if self.vehicle_params.get(name) == Some(&value) {
            return;
        }
        if self.vehicle_params.len() >= MAX_VEHICLE_PARAMS && !self.vehicle_params.contains_key(name) {
            return;
        }
        self.vehicle_params.insert(name.to_string(), value);
        self.params_version += 1;
        self.note(Note::VehicleParam {
            name: name.to_string(),
            value,
        });
    }

    /// Counts `n` frames or messages not used for `reason` (a log reader's corrupt frames).
    pub fn count_skipped(&mut self, reason: SkipReason, n: u64) {
        self.tracker.count_skipped(reason, n);
    }

    /// End of input: processes everything queued.
    pub fn finish(&mut self) {
        self.decision_due = true;
        self.tracker.finish();
        self.take_restarts();
    }

    /// Turns the chains' restarts into notes.
    fn take_restarts(&mut self) {
        let restarts: Vec<_> = self.tracker.drain_restarts().collect();
        for (reason, time_us) in restarts {
            self.note(Note::Restart { reason, time_us });
        }
    }

    fn note(&mut self, note: Note) {
        if self.notes.len() >= MAX_NOTES {
            self.notes.pop_front();
        }
        self.notes.push_back(note);
    }

    /// Notes of what happened since the last call, oldest first.
    pub fn drain_notes(&mut self) -> impl Iterator<Item = Note> + '_ {
        self.notes.drain(..)
    }

    /// The current estimate per body axis; `None` before the first epoch reached the estimator.
    pub fn estimate(&self) -> Option<[SvEstimate; AXES]> {
        self.tracker.estimate()
    }

    /// Vehicle parameters seen, by name.
    pub fn vehicle_params(&self) -> &BTreeMap<String, f64> {
        &self.vehicle_params
    }

    /// The autopilot named by the vehicle's HEARTBEAT, once seen.
    pub fn autopilot(&self) -> Option<Autopilot> {
        self.autopilot
    }

    /// The latest armed / landed state.
    pub fn flight_state(&self) -> FlightState {
        self.flight
    }

    /// Events waiting in the assembler's reorder queue and attitude samples held: both bounded
    /// (for memory checks).
    pub fn buffered(&self) -> (usize, usize) {
        self.tracker.buffered()
    }

    /// The configuration in use.
    pub fn config(&self) -> &PipelineConfig {
        &self.config
    }

    /// The assembler's counters, with the pipeline's own skips added.
    pub fn ingest_stats(&self) -> IngestStats {
        let mut stats = self.tracker.stats();
        if self.other_system > 0 {
            *stats.skipped.entry(SkipReason::OtherSystem).or_default() += self.other_system;
        }
        stats
    }

    /// Err when the stream so far gave no estimate at all, saying what was missing.
    pub fn check_usable(&self) -> Result<(), IngestError> {
        let stats = self.ingest_stats();
        let seen = crate::report::join_counts(&self.message_counts);
        let skipped = crate::report::join_counts(&stats.skipped);
        let (Some(imu), Some(feedback)) = (stats.imu_source, stats.feedback_source) else {
            return Err(if stats.imu_source.is_none() {
                IngestError::NoImu { seen, skipped }
            } else {
                IngestError::NoFeedback { seen, skipped }
            });
        };
        if stats.epochs < 2 {
            return Err(IngestError::NoEpochs {
                imu: imu.name(),
                feedback: feedback.name(),
                attitude: stats.attitude_samples,
                skipped,
                seen,
            });
        }
        Ok(())
    }

    /// The EKF configuration with the vehicle's own prediction-interval parameter when the
    /// stream carried it, and a line saying where dt came from.
    fn ekf_config(&self) -> Option<(EkfConfig, String)> {
        let mut ekf = self.config.scenario.ekf.clone()?;
        let source = match ekf.autopilot {
            Autopilot::Ardupilot => match self.vehicle_params.get("SCHED_LOOP_RATE") {
                Some(&rate) if rate.is_finite() && rate > 0.0 => {
                    ekf.sched_loop_rate_hz = Some(rate);
                    format!("vehicle SCHED_LOOP_RATE = {rate}")
                }
                _ => format!(
                    "config sched_loop_rate_hz = {}",
                    ekf.sched_loop_rate_hz.unwrap_or(400.0)
                ),
            },
            Autopilot::Px4 => match self.vehicle_params.get("EKF2_PREDICT_US") {
                Some(&us) if us.is_finite() && us >= 1.0 && us <= f64::from(u32::MAX) => {
                    ekf.ekf2_predict_us = Some(us.round() as u32);
                    format!("vehicle EKF2_PREDICT_US = {us}")
                }
                _ => format!("config ekf2_predict_us = {}", ekf.ekf2_predict_us.unwrap_or(10_000)),
            },
        };
        Some((ekf, source))
    }

    /// The estimate judged: the EKF parameter, the verdict on every check, the recommendation
    /// when the verdict is ok. One path for [`Pipeline::summary`] and [`Pipeline::decision`].
    fn judged(&self) -> Judged {
        let stats = self.ingest_stats();
        let axes = &self.config.checked.axes;
        let estimate = self.estimate();
        let mut warnings = Vec::new();
        let ekf = self.ekf_config();
        let params = match (&ekf, &estimate) {
            (Some((ekf, _)), Some(e)) => {
                let s_v: Vec<f64> = e.iter().map(|e| e.s_v_m2s3).collect();
                match ekf_param(ekf, &s_v) {
                    Ok(p) => Some(p),
                    Err(e) => {
                        warnings.push(format!("no EKF parameter: {e}"));
                        None
                    }
                }
            }
            _ => None,
        };
        let empty_fit;
        let fit = match self.tracker.fit() {
            Some(fit) => fit,
            None => {
                empty_fit = FitMonitor::new(self.config.diagnostics, self.config.checked.setup().prior_std);
                &empty_fit
            }
        };
        let mut diagnostics = diagnostics(
            fit,
            &self.streams,
            &self.vehicle_params,
            estimate.map(|e| e.map(|e| e.s_v_m2s3)),
            stats.imu_source,
        );
        diagnostics.selection = Some(self.selector.report());
        let latency = self.tracker.latency();
        let feedback_model = estimate.and(self.tracker.estimator().feedback_model());
        let stream = StreamChecks {
            independent_feedback: independent_feedback_check(stats.used_autopilot_output, stats.feedback_source),
            latency_range: latency_range_check(&latency, &self.config.latency),
            latency_settled: latency_settled_check(&latency, &diagnostics),
            noise_factors: noise_factors_check(feedback_model.as_ref(), self.config.method),
        };
        let axis_rule = ekf.as_ref().map_or(AxisRule::Max, |(e, _)| e.axis_rule);
        let verdict = judge(
            JudgeInput {
                estimates: estimate.as_ref(),
                initial_s_v_m2s3: &self.config.checked.initial_s_v_m2s3,
                param: params.as_ref(),
                axis_rule,
                diagnostics,
                imu_stream_given: stats.imu_source.is_some(),
                stream,
            },
            &self.config.diagnostics,
        );
        if let Some(note) = &self.config.latency_note {
            warnings.push(note.clone());
        }
        let recommendation = match (&params, &verdict.combined) {
            (Some(p), Some(c)) if verdict.ok => Some(Recommendation {
                name: p.name,
                value: p.value,
                dt_s: p.dt_s,
                s_v_m2s3: p.s_v_m2s3,
                rel_std: c.param_rel_std(),
                interval_68: c.param_interval_68_mps2(p.dt_s),
                p_sets: axes.iter().cloned().zip(c.p_sets.iter().copied()).collect(),
                s_v_rel_std_max: estimate
                    .iter()
                    .flatten()
                    .map(|e| e.std_m2s3 / e.s_v_m2s3)
                    .fold(0.0, f64::max),
            }),
            _ => None,
        };
        Judged {
            stats,
            estimate,
            ekf,
            params,
            latency,
            feedback_model,
            warnings,
            verdict,
            recommendation,
        }
    }

    /// The recommendation in force and, when there is none, why (what the live driver reads at
    /// every tick; the whole [`Summary`] is built only when asked for).
    ///
    /// Judging costs ≈ 3 ms (every check of the verdict, on every diagnostic; `benches/replay.rs`,
    /// `pipeline/judge`), against ≈ 40 µs for the epoch itself: judged at every new epoch it was
    /// most of a live run's CPU (10 Hz GPS, a 100 ms tick). It is brought up to date when a
    /// vehicle parameter changed (the EKF's dt and range), at the first epoch, once
    /// [`DECISION_EVERY_EPOCHS`] epochs came since it was last judged, after
    /// [`Pipeline::finish`] and when asked for ([`Pipeline::refresh_decision`]); else it stands
    /// as it was. One epoch moves the estimate by a small part of its σ, so a decision at most
    /// that many epochs old is the one a fresh judgement would give but for a verdict on the
    /// edge, which the write guard's interval and step limits hold anyway.
    pub fn decision(&mut self) -> &Decision {
        let epochs = self.tracker.stats().epochs;
        let due = match self.decided_at {
            None => true,
            Some((at, version)) => {
                version != self.params_version
                    || (at == 0 && epochs > 0)
                    || epochs >= at + DECISION_EVERY_EPOCHS
                    || (self.decision_due && at != epochs)
            }
        };
        if due {
            let j = self.judged();
            self.decision = Decision {
                has_estimate: j.estimate.is_some(),
                reasons: if j.recommendation.is_some() {
                    Vec::new()
                } else {
                    j.verdict.reasons.iter().chain(&j.warnings).cloned().collect()
                },
                recommendation: j.recommendation,
            };
            self.decided_at = Some((epochs, self.params_version));
            self.decision_due = false;
        }
        &self.decision
    }

    /// Makes the next [`Pipeline::decision`] judge everything seen so far, however few epochs
    /// came since it was last judged.
    pub fn refresh_decision(&mut self) {
        self.decision_due = true;
    }

    /// Everything known now, judged (see the module doc): what `replay` prints and `run` reports.
    pub fn summary(&self) -> Summary {
        let Judged {
            stats,
            estimate,
            ekf,
            params,
            latency,
            feedback_model,
            warnings,
            verdict,
            recommendation,
        } = self.judged();
        let gps_delay = crate::diagnostics::gps_delay::compare(&self.vehicle_params, &latency);
        let axes = &self.config.checked.axes;
        let per_axis = |f: &dyn Fn(&SvEstimate) -> f64| -> BTreeMap<String, f64> {
            match &estimate {
                Some(e) => axes.iter().zip(e).map(|(a, e)| (a.clone(), f(e))).collect(),
                None => BTreeMap::new(),
            }
        };
        let s_v_interval = axes
            .iter()
            .zip(&verdict.axes)
            .filter_map(|(name, a)| a.s_v_interval.map(|i| (name.clone(), i)))
            .collect();
        Summary {
            file: self.input.clone(),
            config: self.config.origin.to_string(),
            autopilot: self.autopilot,
            messages: self.messages,
            message_counts: self.message_counts.clone(),
            imu_samples: stats.imu_samples,
            feedback_samples: stats.feedback_samples,
            feedback_rate_hz: stats
                .feedback_time_range_us
                .filter(|(a, b)| b > a && stats.feedback_samples >= 2)
                .map(|(a, b)| (stats.feedback_samples - 1) as f64 / ((b - a) as f64 * 1e-6)),
            attitude_samples: stats.attitude_samples,
            epochs: stats.epochs,
            duration_s: stats.epoch_time_range_us.map_or(0.0, |(a, b)| (b - a) as f64 * 1e-6),
            skipped: stats.skipped.clone(),
            method: self.config.method,
            sources: Sources {
                imu: stats.imu_source.map(|s| s.name()),
                feedback: stats.feedback_source.map(|s| s.name()),
                feedback_is_autopilot_output: stats.used_autopilot_output,
            },
            restarts: stats.restarts.clone(),
            sequence_gaps: SequenceReport {
                imu_bridged_samples: stats.imu_missing_samples,
                ..self.decoder.sequence_report()
            },
            effects: crate::diagnostics::effects::effects(&latency, feedback_model.as_ref()),
            feedback_model,
            gps_delay: gps_delay.as_ref().ok().cloned(),
            gps_delay_not_compared: gps_delay.err(),
            latency,
            s_v: per_axis(&|e| e.s_v_m2s3),
            s_v_std: per_axis(&|e| e.std_m2s3),
            vrw: per_axis(&|e| crate::units::vrw_mps_per_rthour(e.s_v_m2s3)),
            params,
            dt_source: ekf.map(|(_, s)| s),
            recommendation,
            vehicle_params: self.vehicle_params.clone(),
            warnings,
            s_v_interval,
            verdict,
        }
    }
}

/// [`CheckName::IndependentFeedback`]: the autopilot's own filter output as feedback is already
/// fused with this IMU, so S_v comes out low.
fn independent_feedback_check(used_autopilot_output: bool, source: Option<FeedbackSource>) -> Check {
    let name = CheckName::IndependentFeedback;
    let source = source.map_or("none", |s| s.name());
    if used_autopilot_output {
        Check::failed(
            name,
            format!("feedback {source}: fused with this IMU by the autopilot"),
            "feedback includes the autopilot's own filter output, already fused with this IMU: S_v is biased \
             low, so no value is recommended; stream GPS_RAW_INT (or an external pose) instead",
        )
    } else {
        Check::passed(
            name,
            format!("feedback {source}: the receiver's or an external sensor's own"),
        )
    }
}

/// [`CheckName::LatencyRange`]: see [`latency_at_range_end`].
fn latency_range_check(latency: &LatencyEstimate, options: &LatencyOptions) -> Check {
    let name = CheckName::LatencyRange;
    if !latency.estimated {
        return Check::not_applicable(
            name,
            format!("latency fixed at {:.3} s, not estimated", latency.delay_s),
        );
    }
    let detail = format!(
        "latency {:.3} s in [{}, {}] s",
        latency.delay_s, options.range_s.0, options.range_s.1
    );
    match latency_at_range_end(latency, options) {
        Some(reason) => Check::failed(name, detail, reason),
        None => Check::passed(name, detail),
    }
}

/// [`CheckName::LatencySettled`]: the fine chains moved more than once, and the fit that is
/// reported has not had twice its burn-in since.
fn latency_settled_check(latency: &LatencyEstimate, d: &crate::diagnostics::Diagnostics) -> Check {
    let name = CheckName::LatencySettled;
    if !latency.estimated {
        return Check::not_applicable(name, "latency fixed, not estimated");
    }
    let detail = format!("fine chains placed {} times", latency.placements);
    match d.burn_in_epochs {
        Some(b) if latency.placements > 1 && d.epochs <= 2 * b => Check::failed(
            name,
            detail,
            format!(
                "the latency estimate kept moving: the fine chains were placed {} times, the last only {} epochs \
                 before the end; the feedback timing may be irregular",
                latency.placements, d.epochs
            ),
        ),
        _ => Check::passed(name, detail),
    }
}

/// [`CheckName::NoiseFactors`]: see [`noise_factors_at_limit`].
fn noise_factors_check(model: Option<&crate::estimators::mlx::FeedbackModelEstimate>, method: Method) -> Check {
    let name = CheckName::NoiseFactors;
    let Some(m) = model else {
        return Check::not_applicable(name, format!("method {method} has no feedback noise model"));
    };
    let detail = format!(
        "noise factors: position {:.2} / {:.2}, velocity {:.2} / {:.2} (horizontal / vertical)",
        m.pos_std_factor_h.value, m.pos_std_factor_v.value, m.vel_std_factor_h.value, m.vel_std_factor_v.value
    );
    let reasons = noise_factors_at_limit(m);
    if reasons.is_empty() {
        Check::passed(name, detail)
    } else {
        Check::failed(name, detail, reasons.join("; "))
    }
}

/// Reasons for `mlx` noise factors stuck at the end of their range: the feedback noise the
/// data show is more than 100× from the reported (or configured) σ, beyond what the model
/// scales, so the other parameters absorb the rest.
fn noise_factors_at_limit(m: &crate::estimators::mlx::FeedbackModelEstimate) -> Vec<String> {
    [
        ("position", "horizontal", m.pos_std_factor_h.value, "--pos-std-h"),
        ("position", "vertical", m.pos_std_factor_v.value, "--pos-std-v"),
        ("velocity", "horizontal", m.vel_std_factor_h.value, "--vel-std-h"),
        ("velocity", "vertical", m.vel_std_factor_v.value, "--vel-std-v"),
    ]
    .into_iter()
    .filter(|(_, _, f, _)| crate::diagnostics::effects::factor_at_limit(*f))
    .map(|(what, dir, f, flag)| {
        format!(
            "the {dir} {what} noise came out at the limit of its range, {f:.3}× the reported or configured σ: \
             the real noise is further from it than the model scales, and the rest is absorbed elsewhere; give \
             {flag} near the receiver's real noise (or the config's default_*_std)"
        )
    })
    .collect()
}

/// A reason when the estimated latency sits at the upper end of its search range: the profile
/// then only says "at least this", and S_v from the chain there is still inflated by the rest.
///
/// Not when the profile cannot tell the end from no latency at all (its likelihood ratio against
/// zero latency, [`crate::diagnostics::effects`], below the significance level), nor when it does
/// not locate the latency within the range (σ_d above half the range's width): a flat profile's
/// vertex wanders, to the end as anywhere, and where the data cannot see the latency it does not
/// move S_v either. Measured on the fake vehicle (no latency, 1500 s, mlx): 2 of 60 good flights
/// were refused for a vertex at 0.300 s before the first condition; with the shadow profile, a
/// nearly flat coarse profile (σ_d 0.4–1.9 s) that rose by ≈ 25 in one step between 0.075 and
/// 0.15 s made Λ ≈ 50 and withdrew the recommendation of 1 flight in 5 for minutes before the
/// second: a step is not the curvature a located latency has.
fn latency_at_range_end(latency: &LatencyEstimate, options: &LatencyOptions) -> Option<String> {
    let (lo, hi) = options.range_s;
    let indistinguishable_from_zero = crate::diagnostics::effects::effects(latency, None)
        .first()
        .is_some_and(|e| !e.significant);
    (latency.estimated
        && latency.std_s < 0.5 * (hi - lo)
        && latency.delay_s >= hi - options.fine_spacing_s
        && !indistinguishable_from_zero)
        .then(|| {
            format!(
                "the feedback latency estimate {:.3} s sits at the upper end of its search range ({hi} s): the \
                 true latency may be larger, and what is left of it is read as accelerometer noise; widen \
                 ingest.latency_range_s",
                latency.delay_s
            )
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn latency_at_end(coarse_ll: [f64; 4]) -> LatencyEstimate {
        LatencyEstimate {
            estimated: true,
            delay_s: 0.3,
            std_s: 0.02,
            compensated_s: 0.3,
            placements: 1,
            coarse: [0.0, 0.1, 0.2, 0.3]
                .iter()
                .zip(coarse_ll)
                .map(
                    |(&delay_s, log_likelihood)| crate::ingest::latency_options::ProfilePoint {
                        delay_s,
                        log_likelihood,
                    },
                )
                .collect(),
            fine: Vec::new(),
        }
    }

    #[test]
    fn a_latency_at_the_range_end_refuses_only_when_the_profile_tells_it_from_zero() {
        let options = LatencyOptions::default();
        // Λ = 2 (ℓ(0.3) − ℓ(0)) = 40: the data see a latency of at least the range end.
        let peaked = latency_at_end([-120.0, -110.0, -104.0, -100.0]);
        assert!(latency_at_range_end(&peaked, &options).is_some_and(|r| r.contains("0.300 s")));
        // Λ = 2: a flat profile whose vertex wandered to the end.
        let flat = latency_at_end([-101.0, -100.6, -100.2, -100.0]);
        assert_eq!(latency_at_range_end(&flat, &options), None);
        // Λ = 40 from a step, with a curvature that does not locate the latency in the range.
        let stepped = LatencyEstimate {
            std_s: 0.4,
            ..latency_at_end([-120.0, -119.0, -100.5, -100.0])
        };
        assert_eq!(latency_at_range_end(&stepped, &options), None);
        assert!(latency_at_range_end(&LatencyEstimate { std_s: 0.1, ..stepped }, &options).is_some());
    }

    #[test]
    fn no_estimate_before_the_first_epoch_and_no_recommendation_then() {
        let p = Pipeline::new(PipelineConfig::embedded(Autopilot::Ardupilot, Method::Ml), "empty");
        assert!(p.estimate().is_none());
        let s = p.summary();
        assert!(s.s_v.is_empty() && s.recommendation.is_none() && s.params.is_none());
        assert!(matches!(p.check_usable(), Err(IngestError::NoImu { .. })));
    }

    #[test]
    fn the_vehicles_loop_rate_sets_the_ekf_interval() {
        let mut p = Pipeline::new(PipelineConfig::embedded(Autopilot::Ardupilot, Method::Ml), "x");
        p.push_param("SCHED_LOOP_RATE", 50.0);
        let (ekf, source) = p.ekf_config().unwrap();
        assert_eq!(ekf.sched_loop_rate_hz, Some(50.0));
        assert!(source.contains("vehicle SCHED_LOOP_RATE"), "{source}");
        assert_eq!(p.drain_notes().count(), 1);
    }
}
