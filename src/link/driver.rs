//! The tokio driver of a live run: it owns the clock and the socket, and only feeds the sans-IO
//! [`Session`] and the library [`Pipeline`].
//!
//! ```text
//!            ┌──────────── one task ────────────┐
//! Link::recv ─▶ Pipeline::push_message           │      mpsc      ┌ writer task ┐
//!  (cancel-  │  Session::on_message ─▶ actions ──┼──── Send ─────▶│ Link::send  │
//!   safe)    │  every tick: Session::on_tick     │                └─────────────┘
//!            └───────────────────────────────────┘
//! ```
//!
//! One task owns `recv`, which is cancel-safe, so it can sit in `select!` beside the tick, the
//! shutdown signal and the end of `--duration`; every wait therefore ends within a tick. Sends are
//! never raced (the crate writes with `write_all`): they go through a channel to a single writer
//! task, and each send there has its own timeout. The only blocking work, asking the user, runs in
//! `spawn_blocking` and answers through a channel, so the link keeps being served meanwhile.
//!
//! IMU samples reach the pipeline only once the vehicle answered the IMU stream request
//! ([`Session::imu_stream_in_force`]): before that they come at the vehicle's default rate, and a
//! rate change inside the data misleads the diagnostics that measure the IMU's rate.
//!
//! Liveness is the session's business (no HEARTBEAT for its timeout = [`SessionAction::LinkQuiet`]);
//! the driver adds what only it can see: frames arriving but refused by signing
//! ([`LinkCounts::frames_refused`]), so a wrong key never looks like a dead link.

use std::future::Future;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use mavlink::dialects::ardupilotmega::MavMessage;
use serde::Serialize;
use tokio::sync::mpsc;
use tracing::{debug, info, warn};

use crate::at_rest::{AtRest, LiveAtRest, StopRule};
use crate::estimators::Method;
use crate::ingest::assemble::NoiseOverride;
use crate::link::connection::{Link, LinkCounts, LinkError};
use crate::link::event_log::{EventLog, EventLogError, finite_or_null, unix_now_us};
pub use crate::link::recommendation_history::RecommendationHistory;
use crate::link::recorder::InputRecorder;
use crate::link::session::{LinkPhase, Session, SessionAction, SessionConfig, SessionEvent, SessionReport};
use crate::link::state_file::{self, RevertConfig, RevertReport, RevertSession, SavedParams, VehicleKey};
use crate::link::status_line::{FlightStatus, StatusLine, compose_flight};
use crate::link::timesync;
use crate::link::write_guard::Recommendation;
use crate::pipeline::{Pipeline, PipelineConfig};

/// Period of `Session::on_tick` and of the liveness checks.
pub const TICK: Duration = Duration::from_millis(100);
/// Longest wait for one send to leave (a stuck serial port must not stall the writer forever).
pub const SEND_TIMEOUT: Duration = Duration::from_secs(2);
/// After a shutdown request, how long a write in flight may take to be confirmed before it is
/// abandoned (reported unconfirmed). Three tries about a second apart fit.
pub const SHUTDOWN_GRACE: Duration = Duration::from_secs(4);
/// Estimate history kept for the figure: one point per this interval.
pub const HISTORY_INTERVAL: Duration = Duration::from_secs(1);
/// At most this many history points (a day at one per second); older ones are thinned.
pub const MAX_HISTORY: usize = 86_400;

/// What the last estimate line of the event log said: Ŝ_v and σ per axis, and the
/// recommended parameter's relative σ (a line is written when either changes).
type LoggedEstimate = ([(f64, f64); 3], Option<f64>);

/// Which scenario the pipeline runs.
#[derive(Debug, Clone)]
pub enum PipelineChoice {
    /// The embedded configuration of the autopilot the vehicle's HEARTBEAT names (made when the
    /// session learns it).
    Embedded {
        /// Estimator.
        method: Method,
        /// Feedback noise overrides (`--pos-std`, `--vel-std`).
        noise: NoiseOverride,
        /// `--latency`, when given (else the configuration's).
        latency: Option<crate::ingest::latency_options::LatencyMode>,
    },
    /// A configuration given by the user (`--config`), used from the first message.
    Given(Box<PipelineConfig>),
    /// At-rest calibration of a vehicle on the bench (`--at-rest`): no in-flight pipeline, no
    /// recommendation and so no write; the whole run goes to a [`LiveAtRest`], which may end it
    /// by its [`StopRule`].
    AtRest(StopRule),
}

/// Answers "write `name` = `new` (now `old`)?"; runs on a blocking thread.
pub type Asker = Arc<dyn Fn(&str, f64, f64) -> bool + Send + Sync>;

/// Everything a run needs, validated by the caller before any I/O.
#[derive(Clone)]
pub struct RunOptions {
    /// What the link is (its address), as the summary names the input.
    pub input: String,
    /// The session's configuration (ids, target, write mode, guard, streams, saved originals).
    pub session: SessionConfig,
    /// The pipeline's scenario.
    pub pipeline: PipelineChoice,
    /// End after this much wall-clock time.
    pub duration: Option<Duration>,
    /// Give up when no vehicle HEARTBEAT arrived within this time.
    pub connect_timeout: Duration,
    /// The state file that keeps the originals (required before any write).
    pub state_file: Option<PathBuf>,
    /// One JSON line per estimate update and per event.
    pub log: Option<PathBuf>,
    /// The pipeline's input recorded as a .tlog (`--tlog`; see [`InputRecorder`]).
    pub tlog: Option<PathBuf>,
    /// Draw a status line on stderr (the caller checks that it is a terminal).
    pub status_line: bool,
    /// Who answers `--write ask` questions; `None` answers no.
    pub asker: Option<Asker>,
}

impl std::fmt::Debug for RunOptions {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RunOptions")
            .field("input", &self.input)
            .field("session", &self.session)
            .field("pipeline", &self.pipeline)
            .field("duration", &self.duration)
            .field("connect_timeout", &self.connect_timeout)
            .field("state_file", &self.state_file)
            .field("log", &self.log)
            .field("tlog", &self.tlog)
            .field("status_line", &self.status_line)
            .field("asker", &self.asker.is_some())
            .finish()
    }
}

/// Why a run failed (a refused or unconfirmed write is not a failure: see [`RunReport`]).
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// Nothing at all arrived within the connect timeout.
    #[error(
        "no MAVLink traffic within {waited_s:.0} s; check the address (udpin listens, udpout sends \
         first), that the vehicle or SITL is running, and the serial baud rate"
    )]
    NoTraffic {
        /// Seconds waited.
        waited_s: f64,
    },
    /// Frames arrived but every one was refused by signing.
    #[error(
        "frames arriving but refused by signing: {bad_signature} with a signature that does not \
         verify (wrong --signing-key?), {unsigned} unsigned (give --allow-unsigned to accept them), \
         {accepted} accepted, within {waited_s:.0} s"
    )]
    RefusedBySigning {
        /// Seconds waited.
        waited_s: f64,
        /// Frames whose signature did not verify.
        bad_signature: u64,
        /// Unsigned frames refused.
        unsigned: u64,
        /// Frames accepted (none from an autopilot).
        accepted: u64,
    },
    /// Frames arrived, but none was an autopilot HEARTBEAT (of the requested target).
    #[error(
        "{accepted} MAVLink frames but no autopilot HEARTBEAT{target} within {waited_s:.0} s; \
         check --target-system/--target-component"
    )]
    NoVehicle {
        /// Seconds waited.
        waited_s: f64,
        /// Frames accepted.
        accepted: u64,
        /// " from system S component C" when a target was given.
        target: String,
    },
    /// The event log could not be created or written.
    #[error(transparent)]
    Log(#[from] EventLogError),
    /// The pipeline-input recording (`--tlog`) could not be created or written.
    #[error("tlog {}: {source}", path.display())]
    Tlog {
        /// The recording.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// The state file could not be written.
    #[error("state file {}: {why}", path.display())]
    StateFile {
        /// The state file.
        path: PathBuf,
        /// The error.
        why: String,
    },
    /// The link failed in a way that ends the run (TCP closed before any vehicle, …).
    #[error(transparent)]
    Link(#[from] LinkError),
}

/// How a run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RunEnd {
    /// `--duration` passed.
    Duration,
    /// The caller's shutdown (Ctrl-C).
    Shutdown,
    /// The stream transport closed (TCP peer gone, serial device removed).
    LinkClosed,
    /// `--at-rest`: the estimate reached its stop rule (relative σ and duration).
    AtRestDone,
}

/// One point of the estimate history (for the figure).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EstimatePoint {
    /// Wall-clock time since the run started, s.
    pub t_s: f64,
    /// Ŝ_v per body axis, m²/s³.
    pub s_v: [f64; 3],
    /// Standard error per body axis, m²/s³.
    pub s_v_std: [f64; 3],
}

/// A write as drawn on the figure.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct WriteMark {
    /// Wall-clock time since the run started, s.
    pub t_s: f64,
    /// Parameter.
    pub name: String,
    /// Value sent.
    pub value: f64,
    /// Confirmed by the vehicle.
    pub confirmed: bool,
}

/// What a run did.
#[derive(Debug, Clone, Serialize)]
pub struct RunReport {
    /// How it ended.
    pub ended: RunEnd,
    /// Wall-clock duration, s.
    pub elapsed_s: f64,
    /// The session: vehicle, link, rates, parameters, writes.
    pub session: SessionReport,
    /// The pipeline's summary (as `replay` prints it), once a pipeline ran.
    pub estimate: Option<serde_json::Value>,
    /// The recommendation at the end, if any.
    pub recommendation: Option<Recommendation>,
    /// How the recommendation stood during the run.
    pub recommendation_history: RecommendationHistory,
    /// Ŝ_v and its standard error per body axis at the end (m²/s³), once estimated.
    pub final_s_v: Option<[(f64, f64); 3]>,
    /// Frame counts of the link.
    pub link: LinkCounts,
    /// Ŝ_v ± σ over time.
    pub history: Vec<EstimatePoint>,
    /// Writes over time.
    pub write_marks: Vec<WriteMark>,
    /// `--at-rest`: the at-rest figures (the same as `replay`'s).
    pub at_rest: Option<AtRest>,
    /// `--at-rest`: why there are none.
    pub at_rest_reason: Option<String>,
    /// `--at-rest`: doubts about the run (the vehicle did not look still).
    pub at_rest_warnings: Vec<String>,
}

/// The driver's state between wake-ups.
struct Driver {
    options: RunOptions,
    session: Session,
    pipeline: Option<Pipeline>,
    started: Instant,
    tx: mpsc::UnboundedSender<MavMessage>,
    log: Option<EventLog>,
    /// `--tlog`: the pipeline's input as it is given.
    recorder: Option<InputRecorder>,
    history: Vec<EstimatePoint>,
    last_history: Option<Instant>,
    last_logged: Option<LoggedEstimate>,
    write_marks: Vec<WriteMark>,
    answers_tx: mpsc::UnboundedSender<bool>,
    refused_at_loss: Option<u64>,
    status: StatusLine,
    recommendation_history: RecommendationHistory,
    /// The IMU stream's request has been answered: IMU samples go to the pipeline.
    imu_in_force: bool,
    /// `--at-rest`: the calibration, once the autopilot is known.
    at_rest: Option<LiveAtRest>,
    /// When the at-rest progress was last logged.
    at_rest_logged: Option<Instant>,
}

impl Driver {
    fn now_us(&self) -> u64 {
        self.started.elapsed().as_micros() as u64
    }

    fn t_s(&self) -> f64 {
        self.started.elapsed().as_secs_f64()
    }

    fn on_message(&mut self, header: &mavlink::MavHeader, msg: &MavMessage) -> Result<(), RunError> {
        if !self.imu_in_force && self.session.imu_stream_in_force() {
            self.imu_in_force = true;
            info!(t_s = self.t_s(), "IMU stream at the rate asked for; estimation starts");
        }
        // Until the vehicle streams the IMU at the rate asked for, its samples come at its own
        // default rate: a rate change inside the data misleads the diagnostics that measure the
        // IMU's rate (the clock and noise-floor checks refused whole runs for it), and that
        // stretch is seconds long. Everything else (HEARTBEAT, parameters, landed state) goes in.
        let held_back = !self.imu_in_force && crate::link::streams::is_imu_message(msg);
        let rx_unix_us = unix_now_us();
        let had_pipeline = self.pipeline.is_some();
        if !held_back {
            self.push_to_pipeline(rx_unix_us, header, msg)?;
        }
        if let Some(a) = self.at_rest.as_mut().filter(|_| !held_back) {
            a.push_message(rx_unix_us, header, msg);
        }
        let mut actions = Vec::new();
        self.session.on_message(self.now_us(), header, msg, &mut actions);
        self.act(actions)?;
        // The HEARTBEAT that named the autopilot made the pipeline: it is the pipeline's first
        // message, as it is a replay's (the recorded input then starts with it).
        if !had_pipeline && !held_back {
            self.push_to_pipeline(rx_unix_us, header, msg)?;
        }
        // Every message received before this one is in the pipeline now: a TIMESYNC answer says
        // so to a vehicle that paces itself by them (see [`timesync`]).
        if let Some(answer) = timesync::answer(header, msg, (rx_unix_us as i64).saturating_mul(1000)) {
            let _ = self.tx.send(answer);
        }
        Ok(())
    }

    /// Gives the pipeline (once there is one) `msg` as received at `rx_unix_us`, and records it
    /// with that stamp (`--tlog`), so that a replay of the recording sees exactly this input.
    fn push_to_pipeline(
        &mut self,
        rx_unix_us: u64,
        header: &mavlink::MavHeader,
        msg: &MavMessage,
    ) -> Result<(), RunError> {
        let Some(p) = self.pipeline.as_mut() else { return Ok(()) };
        p.push_message(rx_unix_us, header, msg);
        if let Some(r) = &mut self.recorder {
            r.record(rx_unix_us, header, msg).map_err(|source| RunError::Tlog {
                path: r.path().to_path_buf(),
                source,
            })?;
        }
        Ok(())
    }

    fn on_tick(&mut self, link: &Link) -> Result<(), RunError> {
        let t_s = self.t_s();
        let decision = self.pipeline.as_mut().map(|p| p.decision().clone());
        let recommendation = decision.as_ref().and_then(|d| d.recommendation.clone());
        if let Some(d) = decision.filter(|d| d.has_estimate) {
            self.recommendation_history
                .observe(t_s, d.recommendation.is_some(), || d.reasons);
        }
        // The estimate line first: a write this tick lets through is logged after the estimate
        // (and the parameter's σ) it was decided on.
        self.record_estimate(recommendation.as_ref())?;
        let mut actions = Vec::new();
        self.session
            .on_tick(self.now_us(), recommendation.as_ref(), &mut actions);
        self.act(actions)?;
        self.drain_notes()?;
        self.watch_signing(link)?;
        self.at_rest_progress()?;
        if self.options.status_line
            && let Some(a) = &self.at_rest
        {
            self.status.draw_at_rest(&a.progress());
        } else if self.options.status_line {
            let state = self.session.state();
            let report = self.session.report();
            let text = compose_flight(&FlightStatus {
                phase: state.phase,
                link: report.link_capacity.status(),
                frames_refused: link.counts().frames_refused(),
                recommendation: recommendation.as_ref(),
                waiting: state.waiting.as_ref(),
                s_v: self
                    .pipeline
                    .as_ref()
                    .and_then(Pipeline::estimate)
                    .map(|e| e.map(|e| (e.s_v_m2s3, e.std_m2s3))),
                rates: &report.rates,
            });
            self.status.draw(&text);
        }
        Ok(())
    }

    fn recommendation(&mut self) -> Option<Recommendation> {
        self.pipeline.as_mut()?.decision().recommendation.clone()
    }

    fn act(&mut self, actions: Vec<SessionAction>) -> Result<(), RunError> {
        for action in actions {
            match action {
                SessionAction::Send(msg) => {
                    // The writer task only ends when this sender is dropped.
                    let _ = self.tx.send(msg);
                }
                SessionAction::Event(event) => self.on_event(&event)?,
                SessionAction::Ask { name, old, new } => self.ask(name, old, new),
                SessionAction::SaveOriginal { name, value } => {
                    let result = self.save_original(&name, value);
                    if let Err(e) = &result {
                        warn!(param = %name, error = %e, "state file not written; writing off");
                    }
                    let mut more = Vec::new();
                    self.session.on_save_result(self.now_us(), result, &mut more);
                    self.act(more)?;
                }
                // The pipeline is not flushed here: when the link went quiet is wall-clock timing,
                // and the estimate must depend on the messages alone (their own times tell a gap,
                // and the assembler restarts its chain on it), so a replay gives the same.
                SessionAction::LinkQuiet => info!("link quiet; the pipeline waits for the next messages"),
                SessionAction::Autopilot(autopilot) => {
                    if let PipelineChoice::AtRest(stop) = &self.options.pipeline
                        && self.at_rest.is_none()
                    {
                        info!(autopilot = ?autopilot, "at-rest calibration starts");
                        self.at_rest = Some(LiveAtRest::new(autopilot, self.options.input.clone(), *stop));
                    }
                    if self.pipeline.is_none()
                        && let PipelineChoice::Embedded { method, noise, latency } = &self.options.pipeline
                    {
                        let config = PipelineConfig::embedded(autopilot, *method)
                            .with_noise(*noise)
                            .with_latency_mode(*latency);
                        info!(autopilot = ?autopilot, "embedded configuration chosen");
                        self.pipeline = Some(Pipeline::new(config, self.options.input.clone()));
                    }
                }
            }
        }
        Ok(())
    }

    /// Writes the state file with `name` = `value` added for the target, atomically, before the
    /// write may proceed.
    fn save_original(&self, name: &str, value: f64) -> Result<(), String> {
        let path = self
            .options
            .state_file
            .as_ref()
            .ok_or("no state file given (--state)")?;
        let vehicle = self.session.vehicle().ok_or("no vehicle")?;
        let mut saved = self.session.saved().clone();
        saved.insert(
            &VehicleKey {
                system_id: vehicle.system_id,
                autopilot: vehicle.autopilot,
            },
            name,
            value,
        );
        state_file::save_atomic(path, &saved).map_err(|e| e.to_string())?;
        info!(param = %name, value, path = %path.display(), "original saved");
        Ok(())
    }

    fn ask(&mut self, name: String, old: f64, new: f64) {
        let answers = self.answers_tx.clone();
        match self.options.asker.clone() {
            Some(asker) => {
                self.status.clear();
                tokio::task::spawn_blocking(move || {
                    let _ = answers.send(asker(&name, old, new));
                });
            }
            None => {
                warn!(param = %name, old, new, "asked to confirm a write but nobody can answer; not written");
                let _ = answers.send(false);
            }
        }
    }

    fn on_answer(&mut self, approved: bool) -> Result<(), RunError> {
        let mut actions = Vec::new();
        self.session.on_user_answer(self.now_us(), approved, &mut actions);
        self.act(actions)
    }

    fn on_event(&mut self, event: &SessionEvent) -> Result<(), RunError> {
        let t_s = self.t_s();
        match event {
            SessionEvent::WriteConfirmed { name, new, .. } => {
                info!(param = %name, value = new, "write confirmed");
                self.write_marks.push(WriteMark {
                    t_s,
                    name: name.clone(),
                    value: *new,
                    confirmed: true,
                });
            }
            SessionEvent::WriteRefused { name, new, why, .. } => {
                warn!(param = %name, value = new, why = ?why, "write refused or unconfirmed");
                self.write_marks.push(WriteMark {
                    t_s,
                    name: name.clone(),
                    value: *new,
                    confirmed: false,
                });
            }
            SessionEvent::LinkLost { silent_s } => warn!(silent_s, "link lost"),
            SessionEvent::RateRerequest {
                message,
                requested_hz,
                measured_hz,
                next_in_s,
            } => warn!(
                message,
                requested_hz, measured_hz, next_in_s, "stream below its rate; asked for again"
            ),
            SessionEvent::RateRestored {
                message,
                measured_hz,
                rerequests,
            } => info!(message, measured_hz, rerequests, "stream rate restored"),
            SessionEvent::LinkBack { lost_s } => info!(lost_s, "link back"),
            SessionEvent::LinkLimited {
                capacity_bytes_per_s,
                imu_hz,
                attitude_hz,
                gps_hz,
            } => warn!(
                capacity_bytes_per_s,
                imu_hz, attitude_hz, gps_hz, "the link cannot carry the streams; asked for rates that fit"
            ),
            other => debug!(event = ?other, "session event"),
        }
        if self.options.status_line {
            self.status.clear();
            eprintln!("{}", serde_json::to_string(event).unwrap_or_default());
        }
        if let Some(log) = &mut self.log {
            log.line(t_s, "event", serde_json::to_value(event).unwrap_or_default())?;
        }
        Ok(())
    }

    fn drain_notes(&mut self) -> Result<(), RunError> {
        let Some(p) = &mut self.pipeline else { return Ok(()) };
        let notes: Vec<serde_json::Value> = p.drain_notes().map(|n| serde_json::json!(format!("{n:?}"))).collect();
        let t_s = self.started.elapsed().as_secs_f64();
        for note in notes {
            debug!(note = %note, "pipeline note");
            if let Some(log) = &mut self.log {
                log.line(t_s, "note", serde_json::json!({ "note": note }))?;
            }
        }
        Ok(())
    }

    /// `--at-rest`: the progress (duration, S_v ± σ) on the debug log every 10 s.
    fn at_rest_progress(&mut self) -> Result<(), RunError> {
        let Some(a) = &self.at_rest else { return Ok(()) };
        if self
            .at_rest_logged
            .is_some_and(|t| t.elapsed() < Duration::from_secs(10))
        {
            return Ok(());
        }
        self.at_rest_logged = Some(Instant::now());
        let p = a.progress();
        info!(
            duration_s = p.duration_s,
            s_v = ?p.s_v,
            s_v_std = ?p.s_v_std,
            rel_std_max = ?p.rel_std_max,
            "at rest"
        );
        if let Some(log) = &mut self.log {
            log.line(
                self.started.elapsed().as_secs_f64(),
                "at_rest",
                serde_json::to_value(p).unwrap_or_default(),
            )?;
        }
        Ok(())
    }

    fn record_estimate(&mut self, recommendation: Option<&Recommendation>) -> Result<(), RunError> {
        let Some(estimate) = self
            .pipeline
            .as_ref()
            .and_then(Pipeline::estimate)
            .or_else(|| self.at_rest.as_ref().and_then(|a| a.estimate()))
        else {
            return Ok(());
        };
        let values = estimate.map(|e| (e.s_v_m2s3, e.std_m2s3));
        let t_s = self.t_s();
        let logged = (values, recommendation.map(|r| r.rel_std));
        if self.last_logged != Some(logged) {
            self.last_logged = Some(logged);
            if let Some(log) = &mut self.log {
                // The parameter and its own σ, when a recommendation stands: what a write decides on.
                log.line(
                    t_s,
                    "estimate",
                    serde_json::json!({
                        "s_v": values.map(|v| v.0),
                        "s_v_std": values.map(|v| finite_or_null(v.1)),
                        "param": recommendation.map(|r| r.value),
                        "param_rel_std": recommendation.map(|r| r.rel_std),
                    }),
                )?;
            }
        }
        let due = self.last_history.is_none_or(|t| t.elapsed() >= HISTORY_INTERVAL);
        if due {
            self.last_history = Some(Instant::now());
            if self.history.len() >= MAX_HISTORY {
                // Keep every other point: bounded memory, the whole run still drawn.
                let mut keep = false;
                self.history.retain(|_| {
                    keep = !keep;
                    keep
                });
            }
            self.history.push(EstimatePoint {
                t_s,
                s_v: values.map(|v| v.0),
                s_v_std: values.map(|v| v.1),
            });
        }
        Ok(())
    }

    /// While the link is lost, frames refused by signing mean "wrong key", not "dead link": say
    /// so once per loss.
    fn watch_signing(&mut self, link: &Link) -> Result<(), RunError> {
        let refused = link.counts().frames_refused();
        if self.session.state().phase != LinkPhase::Lost {
            self.refused_at_loss = None;
            return Ok(());
        }
        match self.refused_at_loss {
            None => self.refused_at_loss = Some(refused),
            Some(at) if at != u64::MAX && refused > at => {
                warn!(
                    refused = refused - at,
                    "frames arriving but refused by signing while the link is lost"
                );
                if let Some(log) = &mut self.log {
                    log.line(
                        self.started.elapsed().as_secs_f64(),
                        "event",
                        serde_json::json!({ "event": "frames_refused_by_signing", "refused": refused - at }),
                    )?;
                }
                self.refused_at_loss = Some(u64::MAX); // said once for this loss
            }
            Some(_) => {}
        }
        Ok(())
    }

    fn connect_failure(&self, link: &Link) -> RunError {
        let waited_s = self.t_s();
        let c = link.counts();
        if c.frames_refused() > 0 {
            RunError::RefusedBySigning {
                waited_s,
                bad_signature: c.frames_refused_bad_signature,
                unsigned: c.frames_refused_unsigned,
                accepted: c.frames_accepted,
            }
        } else if c.frames_accepted > 0 {
            let target = self
                .options
                .session
                .target
                .map(|(s, c)| format!(" from system {s} component {c}"))
                .unwrap_or_default();
            RunError::NoVehicle {
                waited_s,
                accepted: c.frames_accepted,
                target,
            }
        } else {
            RunError::NoTraffic { waited_s }
        }
    }
}

/// Runs the calibrator on `link` until `shutdown` resolves, `--duration` passes or a stream
/// transport closes; see the module doc. Errors are for a run that never found its vehicle or
/// could not log; refused writes are outcomes in the report.
pub async fn run(
    link: Arc<Link>,
    shutdown: impl Future<Output = ()>,
    options: RunOptions,
) -> Result<RunReport, RunError> {
    let log = options.log.clone().map(EventLog::create).transpose()?;
    let recorder = options
        .tlog
        .as_deref()
        .map(|path| {
            InputRecorder::create(path).map_err(|source| RunError::Tlog {
                path: path.to_path_buf(),
                source,
            })
        })
        .transpose()?;
    let pipeline = match &options.pipeline {
        PipelineChoice::Given(config) => Some(Pipeline::new((**config).clone(), options.input.clone())),
        PipelineChoice::Embedded { .. } | PipelineChoice::AtRest(_) => None,
    };
    let (tx, mut rx) = mpsc::unbounded_channel::<MavMessage>();
    let writer_link = link.clone();
    let writer = tokio::spawn(async move {
        while let Some(msg) = rx.recv().await {
            match tokio::time::timeout(SEND_TIMEOUT, writer_link.send(&msg)).await {
                Ok(Ok(())) => {}
                Ok(Err(e)) => warn!(error = %e, "send failed"),
                Err(_) => warn!(timeout_s = SEND_TIMEOUT.as_secs_f64(), "send timed out"),
            }
        }
    });
    let (answers_tx, mut answers_rx) = mpsc::unbounded_channel::<bool>();
    let mut d = Driver {
        session: Session::new(options.session.clone()),
        pipeline,
        started: Instant::now(),
        tx,
        log,
        recorder,
        history: Vec::new(),
        last_history: None,
        last_logged: None,
        write_marks: Vec::new(),
        answers_tx,
        refused_at_loss: None,
        status: StatusLine::default(),
        recommendation_history: RecommendationHistory::default(),
        imu_in_force: false,
        at_rest: None,
        at_rest_logged: None,
        options,
    };
    let mut ticker = tokio::time::interval(TICK);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let deadline = d.options.duration.map(|dur| tokio::time::Instant::now() + dur);
    let end_of_duration = async move {
        match deadline {
            Some(at) => tokio::time::sleep_until(at).await,
            None => std::future::pending().await,
        }
    };
    tokio::pin!(shutdown, end_of_duration);
    let mut ended: Option<(RunEnd, Instant)> = None;
    let mut abandoned = false;
    let result = loop {
        if let Some((_, at)) = ended {
            if d.session.is_finished() {
                break Ok(());
            }
            if !abandoned && at.elapsed() >= SHUTDOWN_GRACE {
                // A second shutdown abandons the write in flight (reported unconfirmed).
                abandoned = true;
                let mut actions = Vec::new();
                d.session.on_shutdown(d.now_us(), &mut actions);
                if let Err(e) = d.act(actions) {
                    break Err(e);
                }
                if d.session.is_finished() {
                    break Ok(());
                }
            }
            if at.elapsed() >= 2 * SHUTDOWN_GRACE {
                break Ok(());
            }
        }
        let step = tokio::select! {
            received = link.recv() => match received {
                Ok((header, msg)) => d.on_message(&header, &msg),
                Err(e) => {
                    warn!(error = %e, "link closed");
                    if d.session.vehicle().is_none() {
                        break Err(RunError::Link(e));
                    }
                    if ended.is_none() {
                        ended = Some((RunEnd::LinkClosed, Instant::now()));
                    }
                    // Nothing more can arrive: finish now.
                    let mut actions = Vec::new();
                    d.session.on_shutdown(d.now_us(), &mut actions);
                    d.session.on_shutdown(d.now_us(), &mut actions);
                    let r = d.act(actions);
                    if let Err(e) = r {
                        break Err(e);
                    }
                    break Ok(());
                }
            },
            _ = ticker.tick() => {
                let r = d.on_tick(&link);
                if r.is_ok() && ended.is_none() && d.session.vehicle().is_none() && d.started.elapsed() >= d.options.connect_timeout {
                    break Err(d.connect_failure(&link));
                }
                if r.is_ok() && ended.is_none() && d.at_rest.as_ref().is_some_and(|a| a.progress().done) {
                    info!("at-rest estimate reached its stop rule");
                    ended = Some((RunEnd::AtRestDone, Instant::now()));
                    let mut actions = Vec::new();
                    d.session.on_shutdown(d.now_us(), &mut actions);
                    d.act(actions)
                } else {
                    r
                }
            }
            Some(approved) = answers_rx.recv() => d.on_answer(approved),
            () = &mut shutdown, if ended.is_none() => {
                info!("shutdown requested");
                ended = Some((RunEnd::Shutdown, Instant::now()));
                let mut actions = Vec::new();
                d.session.on_shutdown(d.now_us(), &mut actions);
                d.act(actions)
            }
            () = &mut end_of_duration, if ended.is_none() => {
                info!("duration reached");
                ended = Some((RunEnd::Duration, Instant::now()));
                let mut actions = Vec::new();
                d.session.on_shutdown(d.now_us(), &mut actions);
                d.act(actions)
            }
        };
        if let Err(e) = step {
            break Err(e);
        }
    };
    d.status.clear();
    let flushed = match d.recorder.as_mut() {
        Some(r) => r.flush().map_err(|source| RunError::Tlog {
            path: r.path().to_path_buf(),
            source,
        }),
        None => Ok(()),
    };
    let result = result.and(flushed);
    let report = result.map(|()| {
        if let Some(p) = &mut d.pipeline {
            p.finish();
        }
        let estimate = d
            .pipeline
            .as_ref()
            .map(|p| serde_json::to_value(p.summary()).unwrap_or_default());
        let recommendation = d.recommendation();
        let (at_rest, at_rest_warnings) = match d.at_rest.take() {
            Some(a) => {
                let (r, w) = a.finish();
                (Some(r.map_err(|e| e.to_string())), w)
            }
            None => (None, Vec::new()),
        };
        let final_s_v = d
            .pipeline
            .as_ref()
            .and_then(Pipeline::estimate)
            .map(|e| e.map(|a| (a.s_v_m2s3, a.std_m2s3)))
            .or_else(|| {
                let a = at_rest.as_ref()?.as_ref().ok()?;
                Some(std::array::from_fn(|j| (a.s_v[j], a.s_v_std[j])))
            });
        let at_rest_reason = match (&d.options.pipeline, &at_rest) {
            (_, Some(Err(e))) => Some(e.clone()),
            (PipelineChoice::AtRest(_), None) => Some("no autopilot HEARTBEAT named the vehicle's autopilot".into()),
            _ => None,
        };
        RunReport {
            ended: ended.map_or(RunEnd::LinkClosed, |(e, _)| e),
            elapsed_s: d.t_s(),
            session: d.session.report(),
            estimate,
            recommendation,
            recommendation_history: std::mem::take(&mut d.recommendation_history),
            final_s_v,
            link: link.counts(),
            history: std::mem::take(&mut d.history),
            write_marks: std::mem::take(&mut d.write_marks),
            at_rest: at_rest.and_then(Result::ok),
            at_rest_reason,
            at_rest_warnings,
        }
    });
    // Dropping the driver drops the writer's sender: the writer sends what is queued (the last
    // PARAM_SET, …) and ends.
    drop(d);
    if tokio::time::timeout(SEND_TIMEOUT, writer).await.is_err() {
        warn!("writer did not finish within the send timeout");
    }
    report
}

/// Everything `vrwcal revert` needs.
#[derive(Debug, Clone)]
pub struct RevertOptions {
    /// Target, heartbeat type, write retries.
    pub config: RevertConfig,
    /// The saved originals (the state file's content).
    pub saved: SavedParams,
    /// The state file; restored values are removed from it, atomically.
    pub state_file: PathBuf,
    /// Give up when no vehicle HEARTBEAT arrived within this time.
    pub connect_timeout: Duration,
}

/// Restores every saved original on `link` (the pure [`RevertSession`] does the protocol), then
/// rewrites the state file without the values restored and confirmed.
pub async fn revert(
    link: Arc<Link>,
    shutdown: impl Future<Output = ()>,
    options: RevertOptions,
) -> Result<RevertReport, RunError> {
    let (tx, mut rx) = mpsc::unbounded_channel::<MavMessage>();
    let writer_link = link.clone();
    let writer = tokio::spawn(async move {
        while let Some(msg) = rx.recv().await {
            if let Ok(Err(e)) = tokio::time::timeout(SEND_TIMEOUT, writer_link.send(&msg)).await {
                warn!(error = %e, "send failed");
            }
        }
    });
    let started = Instant::now();
    let now_us = || started.elapsed().as_micros() as u64;
    let mut session = RevertSession::new(options.config.clone(), options.saved.clone());
    let mut ticker = tokio::time::interval(TICK);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    tokio::pin!(shutdown);
    let mut actions = Vec::new();
    let mut found = false;
    let result = loop {
        for action in actions.drain(..) {
            match action {
                SessionAction::Send(msg) => {
                    let _ = tx.send(msg);
                }
                SessionAction::Event(event) => {
                    if matches!(event, SessionEvent::VehicleFound { .. }) {
                        found = true;
                    }
                    info!(event = ?event, "revert");
                }
                _ => {}
            }
        }
        if session.is_done() {
            break Ok(());
        }
        tokio::select! {
            received = link.recv() => match received {
                Ok((header, msg)) => {
                    session.on_message(now_us(), &header, &msg, &mut actions);
                    if let Some(answer) = timesync::answer(&header, &msg, (unix_now_us() as i64).saturating_mul(1000)) {
                        let _ = tx.send(answer);
                    }
                }
                Err(e) => {
                    session.on_shutdown(&mut actions);
                    if !found {
                        break Err(RunError::Link(e));
                    }
                }
            },
            _ = ticker.tick() => {
                session.on_tick(now_us(), &mut actions);
                if !found && started.elapsed() >= options.connect_timeout {
                    let c = link.counts();
                    let waited_s = started.elapsed().as_secs_f64();
                    break Err(if c.frames_refused() > 0 {
                        RunError::RefusedBySigning { waited_s, bad_signature: c.frames_refused_bad_signature, unsigned: c.frames_refused_unsigned, accepted: c.frames_accepted }
                    } else if c.frames_accepted > 0 {
                        RunError::NoVehicle { waited_s, accepted: c.frames_accepted, target: String::new() }
                    } else {
                        RunError::NoTraffic { waited_s }
                    });
                }
            }
            () = &mut shutdown => session.on_shutdown(&mut actions),
        }
    };
    drop(tx);
    if tokio::time::timeout(SEND_TIMEOUT, writer).await.is_err() {
        warn!("writer did not finish within the send timeout");
    }
    result?;
    if session.remaining() != &options.saved {
        state_file::save_atomic(&options.state_file, session.remaining()).map_err(|e| RunError::StateFile {
            path: options.state_file.clone(),
            why: e.to_string(),
        })?;
    }
    Ok(session.report())
}
