//! Replaying onboard logs (and fleets of logs) through the [`Pipeline`].
//!
//! One file: [`replay_file`] tells a .tlog, DataFlash .bin or ULog .ulg apart by content. Every
//! kind is read twice when it has an at-rest segment: the first pass feeds the in-flight
//! pipeline and finds the segments ([`RestDetector`]); the second feeds the longest segment to
//! the zero-velocity calibration ([`AtRestCalibrator`]). A tlog's messages become events by
//! [`MessageEvents`], an onboard log's records by its reader. Many files: [`replay_files`] runs one
//! file per core; a file that fails is its own error, the others are unaffected.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use crate::at_rest::{AtRest, AtRestCalibrator, RestCriteria, RestDetector, Segment, at_rest_config};
use crate::estimators::Method;
use crate::ingest::assemble::NoiseOverride;
use crate::ingest::event::{Event, LandedState};
use crate::ingest::messages::{MessageEvents, MessageItem};
use crate::ingest::reason::SkipReason;
use crate::logs::onboard_ekf::{OnboardEkfSummary, OnboardInnovations};
use crate::logs::{
    BatchInstance, ImuInstance, LogError, LogItem, LogKind, LogOptions, LogStats, detect_file, read_log,
};
use crate::params::Autopilot;
use crate::pipeline::{Pipeline, PipelineConfig};
use crate::plot::allan::AllanAxis;
use crate::replay::{ReplayError, ReplayOptions, read_tlog, tlog_config};
use crate::report::Summary;
use crate::tlog::{TlogItem, TlogRecord};

/// How to replay a file.
#[derive(Debug, Clone)]
pub struct FileOptions {
    /// An explicit configuration; `None` picks the embedded one of the log's autopilot.
    pub config: Option<PipelineConfig>,
    /// Estimation method (without `config`).
    pub method: Method,
    /// Noise overrides (without `config`).
    pub noise: NoiseOverride,
    /// `--latency` (without `config`).
    pub latency: Option<crate::ingest::latency_options::LatencyMode>,
    /// Which IMU instance of an onboard log (`--imu N`).
    pub imu_instance: u8,
    /// Take the whole recording as at rest (`--at-rest`, a bench recording).
    pub force_at_rest: bool,
    /// Which data count (in-air only, time window, attitude limits).
    pub selection: crate::diagnostics::selection::SelectionConfig,
}

/// An IMU instance of a log, for the summary.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ImuReport {
    /// Instance number (`--imu N`).
    pub instance: u8,
    /// Samples logged.
    pub samples: u64,
    /// Mean logged rate (Hz).
    pub rate_hz: Option<f64>,
}

impl ImuReport {
    fn new(instance: u8, i: &ImuInstance) -> Self {
        ImuReport {
            instance,
            samples: i.samples,
            rate_hz: i.rate_hz(),
        }
    }
}

/// One file's result: the pipeline's summary and what the log itself says.
#[derive(Debug, Clone, serde::Serialize)]
pub struct FileSummary {
    /// The in-flight summary, as for a .tlog.
    #[serde(flatten)]
    pub summary: Summary,
    /// What to log or fly next time, when there is no recommendation for want of data.
    pub next_flight: Vec<String>,
    /// What the file is.
    pub log_kind: LogKind,
    /// The vehicle's firmware description, when the log has one.
    pub vehicle: Option<String>,
    /// Every IMU instance present (onboard logs).
    pub imu_instances: Vec<ImuReport>,
    /// The instance used.
    pub imu_used: Option<u8>,
    /// Time between take-off and landing (or armed time, when the log has no landed state), s.
    pub time_in_air_s: Option<f64>,
    /// The at-rest calibration, or `null` with `at_rest_reason`.
    pub at_rest: Option<AtRest>,
    /// Why there is no at-rest figure.
    pub at_rest_reason: Option<String>,
    /// What the vehicle's own EKF saw with its parameters: its innovations (RMS, mean NIS).
    pub onboard_ekf_innovations: Option<OnboardInnovations>,
    /// Why there is no `onboard_ekf_innovations`.
    pub onboard_ekf_reason: Option<String>,
    /// The IMU batch sampler's accelerometer batches (the sensor at its full rate), by instance.
    pub accel_batches: BTreeMap<u8, BatchInstance>,
    /// Its gyro batches (counted).
    pub gyro_batches: u64,
    /// Every GPS receiver of a ULog with its fixes, the one used as feedback marked.
    pub gps_receivers: Vec<crate::logs::px4_gps::GpsReceiverReport>,
    /// The vibration levels and clipping the log recorded, when it has vibration records.
    pub vibration: Option<crate::logs::vibration::VibrationReport>,
    /// Beside an in-flight noise beyond the parameter's maximum: the vibration evidence and
    /// what people do about it ([`crate::logs::vibration::out_of_range_evidence`]).
    pub out_of_range_evidence: Vec<String>,
}

impl FileSummary {
    /// The data of `allan.png` ([`AtRest::allan_figure`] with the in-flight S_v); `None`
    /// without an at-rest figure.
    pub fn allan_figure(&self) -> Option<(Vec<AllanAxis>, String)> {
        self.at_rest.as_ref()?.allan_figure(self.in_flight_s_v())
    }

    fn in_flight_s_v(&self) -> [Option<f64>; 3] {
        ["x", "y", "z"].map(|a| self.summary.s_v.get(a).copied())
    }

    /// Draws the Allan figure at `path`; `Ok(Some(reason))`, nothing drawn, without an at-rest
    /// figure.
    pub fn draw_allan(&self, path: &Path) -> Result<Option<String>, crate::plot::PlotError> {
        let drawn = match &self.at_rest {
            Some(a) => a.draw_allan(path, self.in_flight_s_v())?,
            None => false,
        };
        Ok((!drawn).then(|| {
            self.at_rest_reason
                .clone()
                .unwrap_or_else(|| "the at-rest segment had too few samples for an Allan deviation".into())
        }))
    }
}

/// Why one file gave nothing.
#[derive(Debug, thiserror::Error)]
pub enum FileError {
    /// The onboard log could not be read.
    #[error(transparent)]
    Log(#[from] LogError),
    /// The tlog replay failed.
    #[error(transparent)]
    Tlog(#[from] ReplayError),
    /// Neither an in-flight nor an at-rest estimate.
    #[error("{path}: {flight}; and {at_rest}")]
    NoEstimate {
        /// The file.
        path: PathBuf,
        /// Why in flight.
        flight: String,
        /// Why at rest.
        at_rest: String,
    },
}

/// Time in the air from flight-state events.
#[derive(Debug, Default)]
struct AirTime {
    since_us: Option<u64>,
    total_us: u64,
    landed_known: bool,
    armed_since_us: Option<u64>,
    armed_total_us: u64,
    armed_known: bool,
    last_us: u64,
}

impl AirTime {
    fn push(&mut self, e: &Event) {
        self.last_us = self.last_us.max(e.time_us());
        let Event::Flight(f) = e else { return };
        if let Some(l) = f.landed {
            self.landed_known = true;
            match l {
                LandedState::InAir | LandedState::Takeoff | LandedState::Landing => {
                    self.since_us.get_or_insert(f.time_us);
                }
                LandedState::OnGround => {
                    if let Some(s) = self.since_us.take() {
                        self.total_us += f.time_us.saturating_sub(s);
                    }
                }
            }
        }
        if let Some(a) = f.armed {
            self.armed_known = true;
            if a {
                self.armed_since_us.get_or_insert(f.time_us);
            } else if let Some(s) = self.armed_since_us.take() {
                self.armed_total_us += f.time_us.saturating_sub(s);
            }
        }
    }

    fn seconds(&self) -> Option<f64> {
        let end = self.last_us;
        if self.landed_known {
            let open = self.since_us.map_or(0, |s| end.saturating_sub(s));
            Some((self.total_us + open) as f64 * 1e-6)
        } else if self.armed_known {
            let open = self.armed_since_us.map_or(0, |s| end.saturating_sub(s));
            Some((self.armed_total_us + open) as f64 * 1e-6)
        } else {
            None
        }
    }
}

/// One record of a log as both passes see it.
enum Record<'a> {
    /// A tlog's MAVLink message (the in-flight pipeline takes it whole) and what the vehicle's
    /// [`MessageEvents`] made of it.
    Message(&'a TlogRecord, &'a MessageItem),
    /// An onboard log's item, or a tlog's damaged frame.
    Item(LogItem),
}

/// How a log is read, pass by pass.
enum Reader<'a> {
    /// A .tlog: its messages decoded by [`MessageEvents`] for the vehicle's `autopilot`.
    Tlog { autopilot: Option<Autopilot> },
    /// A DataFlash .bin or ULog .ulg, with its instance choice.
    Onboard(&'a LogOptions),
}

impl Reader<'_> {
    /// One pass over `path` up to the vehicle time `stop_after_us`: every record to `sink`,
    /// `progress(bytes_done)`. An onboard log's statistics come back.
    fn pass(
        &self,
        path: &Path,
        stop_after_us: Option<u64>,
        sink: &mut dyn FnMut(Record<'_>),
        progress: &mut dyn FnMut(u64),
    ) -> Result<Option<LogStats>, FileError> {
        match self {
            Reader::Tlog { autopilot } => {
                let mut events = MessageEvents::new(*autopilot);
                // Streams interleave out of time order by a little: stop a second past the end.
                let stop_us = stop_after_us.map(|s| s.saturating_add(1_000_000));
                read_tlog(
                    path,
                    &mut |item| match item {
                        TlogItem::Record(r) => {
                            let decoded = events.push(r.unix_us, &r.header, &r.message);
                            if let (Some(stop), MessageItem::Event(Event::Imu(i))) = (stop_us, &decoded)
                                && i.time_us > stop
                            {
                                return false;
                            }
                            sink(Record::Message(r, &decoded));
                            true
                        }
                        TlogItem::Skipped(k) => {
                            sink(Record::Item(LogItem::Skipped(SkipReason::Corrupt(*k))));
                            true
                        }
                    },
                    &mut |done, _| progress(done),
                )?;
                Ok(None)
            }
            Reader::Onboard(options) => {
                let options = LogOptions {
                    stop_after_us,
                    ..**options
                };
                let (_, stats) = read_log(path, &options, &mut |item| sink(Record::Item(item)), progress)?;
                Ok(Some(stats))
            }
        }
    }
}

/// Replays one file of any kind; `progress(bytes_done, bytes_total)` now and then.
///
/// Every kind goes the same way: the first pass feeds the in-flight pipeline (a tlog's
/// messages whole, an onboard log's events) and watches the vehicle's events for at-rest
/// segments ([`RestDetector`]); the second feeds the longest segment (or, with
/// [`FileOptions::force_at_rest`], the whole recording) to the zero-velocity calibration
/// ([`AtRestCalibrator`]).
pub fn replay_file(path: &Path, options: &FileOptions, progress: &dyn Fn(u64, u64)) -> Result<FileSummary, FileError> {
    let kind = detect_file(path).map_err(LogError::from)?;
    let total = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
    let log_options = LogOptions {
        imu_instance: options.imu_instance,
        stop_after_us: None,
    };
    let mut warnings = Vec::new();
    let (config, reader) = if kind == LogKind::Tlog {
        let (config, warning) = tlog_config(
            path,
            &ReplayOptions {
                config: options.config.clone(),
                method: options.method,
                noise: options.noise,
                selection: options.selection,
                latency: options.latency,
            },
        )?;
        warnings.extend(warning);
        let autopilot = config.scenario().ekf.as_ref().map(|e| e.autopilot);
        (config, Reader::Tlog { autopilot })
    } else {
        let autopilot = if kind == LogKind::Ulog {
            Autopilot::Px4
        } else {
            Autopilot::Ardupilot
        };
        let config = options
            .config
            .clone()
            .unwrap_or_else(|| {
                PipelineConfig::embedded(autopilot, options.method)
                    .with_noise(options.noise)
                    .with_latency_mode(options.latency)
            })
            .with_selection(options.selection);
        (config, Reader::Onboard(&log_options))
    };
    let passes = 2;
    // Pass 1: in flight, and where the vehicle was at rest.
    let mut pipeline = Pipeline::new(config, path.display().to_string());
    let mut detector = RestDetector::new(RestCriteria::default());
    let mut air = AirTime::default();
    let mut onboard = OnboardEkfSummary::default();
    let stats = reader.pass(
        path,
        None,
        &mut |record| {
            let event = match record {
                Record::Message(r, decoded) => {
                    pipeline.push_message(r.unix_us, &r.header, &r.message);
                    match decoded {
                        MessageItem::Event(e) => Some(*e),
                        _ => None,
                    }
                }
                Record::Item(item) => match item {
                    LogItem::Ekf(_) => {
                        onboard.push(&item);
                        None
                    }
                    // Counted in the log's stats; bursts with gaps are not a stream for the pipeline.
                    LogItem::BatchAccel(_) => None,
                    LogItem::Event(e) => {
                        onboard.push(&LogItem::Event(e));
                        pipeline.push_event(e);
                        Some(e)
                    }
                    LogItem::Param { name, value } => {
                        onboard.push_param(&name, value);
                        pipeline.push_param(&name, value);
                        None
                    }
                    LogItem::Skipped(reason) => {
                        pipeline.count_skipped(reason, 1);
                        None
                    }
                },
            };
            if let Some(e) = event {
                detector.push(&e);
                air.push(&e);
            }
        },
        &mut |done| progress(done, total * passes),
    )?;
    pipeline.finish();
    let flight = pipeline.check_usable();
    // The embedded configuration of the log's autopilot (a tlog's, once its HEARTBEAT was seen).
    let autopilot = match &reader {
        Reader::Tlog { autopilot } => autopilot.or(pipeline.autopilot()).unwrap_or(Autopilot::Ardupilot),
        Reader::Onboard(_) if kind == LogKind::Ulog => Autopilot::Px4,
        Reader::Onboard(_) => Autopilot::Ardupilot,
    };
    let imu_source = detector.imu_source();
    let span = detector.imu_span();
    let segment: Result<Segment, String> = if options.force_at_rest {
        span.ok_or_else(|| "no IMU data of the chosen instance".to_string())
    } else {
        detector
            .finish()
            .into_iter()
            .max_by_key(|s| s.end_us - s.start_us)
            .ok_or_else(|| {
                crate::at_rest::AtRestError::NoSegment {
                    min_s: RestCriteria::default().min_duration_us as f64 * 1e-6,
                }
                .to_string()
            })
    };
    // Pass 2: the longest at-rest segment with zero-velocity feedback.
    let at_rest: Result<AtRest, String> = match segment {
        Ok(seg) => {
            let mut cal = AtRestCalibrator::new(
                at_rest_config(autopilot),
                seg,
                options.force_at_rest,
                path.display().to_string(),
            )
            .with_imu_source(imu_source);
            reader.pass(
                path,
                Some(seg.end_us),
                &mut |record| match record {
                    Record::Message(_, MessageItem::Event(e)) => cal.push(e),
                    Record::Message(_, MessageItem::Param { name, value }) => cal.push_param(name, *value),
                    Record::Item(LogItem::Event(e)) => cal.push(&e),
                    Record::Item(LogItem::Param { name, value }) => cal.push_param(&name, value),
                    _ => {}
                },
                &mut |done| progress(total + done, total * passes),
            )?;
            cal.finish().map_err(|e| e.to_string())
        }
        Err(e) => Err(e),
    };
    progress(total * passes, total * passes);
    let mut summary = pipeline.summary();
    if matches!(reader, Reader::Onboard(_)) {
        summary.autopilot = Some(autopilot);
    }
    if let Err(e) = &flight {
        if let Err(r) = &at_rest {
            return Err(FileError::NoEstimate {
                path: path.into(),
                flight: e.to_string(),
                at_rest: r.clone(),
            });
        }
        summary.warnings.push(format!("no in-flight estimate: {e}"));
    }
    summary.warnings.extend(warnings);
    let stats = stats.unwrap_or_default();
    if let Some(note) = &stats.end_note {
        summary.warnings.push(note.clone());
    }
    if kind != LogKind::Tlog && !stats.imu.contains_key(&options.imu_instance) && !stats.imu.is_empty() {
        summary.warnings.push(format!(
            "IMU instance {} is not in the log (instances: {:?}); use --imu",
            options.imu_instance,
            stats.imu.keys().collect::<Vec<_>>()
        ));
    }
    let (at_rest, at_rest_reason) = match at_rest {
        Ok(a) => (Some(a), None),
        Err(r) => (None, Some(r)),
    };
    let (onboard_ekf_innovations, onboard_ekf_reason) = if kind == LogKind::Tlog {
        (
            None,
            Some("the onboard EKF's innovations are in onboard logs (.bin, .ulg) only".to_string()),
        )
    } else {
        match onboard.finish() {
            Ok(o) => (Some(o), None),
            Err(r) => (None, Some(r)),
        }
    };
    let vibration = stats.vibration.report();
    Ok(FileSummary {
        next_flight: crate::logs::advice::next_flight(kind, &summary),
        out_of_range_evidence: crate::logs::vibration::out_of_range_evidence(&summary, vibration.as_ref()),
        vibration,
        summary,
        log_kind: kind,
        vehicle: stats.vehicle.clone(),
        imu_instances: stats.imu.iter().map(|(k, v)| ImuReport::new(*k, v)).collect(),
        imu_used: stats
            .imu
            .contains_key(&options.imu_instance)
            .then_some(options.imu_instance),
        time_in_air_s: air.seconds(),
        at_rest,
        at_rest_reason,
        onboard_ekf_innovations,
        onboard_ekf_reason,
        accel_batches: stats.accel_batches.clone(),
        gyro_batches: stats.gyro_batches,
        gps_receivers: stats.gps_receivers.clone(),
    })
}

/// The logs under `paths`: files as given, folders searched recursively for files whose
/// content is a log (by content, not extension), sorted.
pub fn collect_logs(paths: &[PathBuf]) -> std::io::Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for p in paths {
        if p.is_dir() {
            walk(p, &mut out)?;
        } else {
            out.push(p.clone());
        }
    }
    Ok(out)
}

fn walk(dir: &Path, out: &mut Vec<PathBuf>) -> std::io::Result<()> {
    let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)?
        .map(|e| e.map(|e| e.path()))
        .collect::<Result<_, _>>()?;
    entries.sort();
    for p in entries {
        if p.is_dir() {
            walk(&p, out)?;
        } else if detect_file(&p).is_ok() {
            out.push(p);
        }
    }
    Ok(())
}

/// Replays `files` in parallel, `threads` at a time (0: one per core), in the order given;
/// `done(index)` is called as each finishes.
pub fn replay_files(
    files: &[PathBuf],
    options: &FileOptions,
    threads: usize,
    done: &(dyn Fn(usize) + Sync),
) -> Vec<Result<FileSummary, FileError>> {
    let threads = if threads == 0 {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    } else {
        threads
    }
    .min(files.len().max(1));
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<Result<FileSummary, FileError>>>> =
        Mutex::new((0..files.len()).map(|_| None).collect());
    std::thread::scope(|s| {
        for _ in 0..threads {
            s.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    let Some(path) = files.get(i) else { break };
                    let r = replay_file(path, options, &|_, _| {});
                    results.lock().expect("no panic while holding the lock")[i] = Some(r);
                    done(i);
                }
            });
        }
    });
    results
        .into_inner()
        .expect("no panic while holding the lock")
        .into_iter()
        .map(|r| r.expect("every index was taken by a worker"))
        .collect()
}

/// One row of the fleet table: a file's figures, or its error.
#[derive(Debug, Clone, PartialEq)]
pub struct FleetRow {
    /// The file.
    pub file: String,
    /// Vehicle firmware, or `-`.
    pub vehicle: String,
    /// `ardupilot` / `px4` / `-`.
    pub autopilot: String,
    /// Time in air (s), when known.
    pub time_in_air_s: Option<f64>,
    /// S_v ± σ per body axis (m²/s³).
    pub s_v: [Option<(f64, f64)>; 3],
    /// The at-rest density per axis (µg/√Hz).
    pub at_rest_density_ug_per_rthz: Option<[f64; 3]>,
    /// `usable`, `not usable` (the first warning says why) or `error`.
    pub verdict: String,
    /// `NAME=VALUE`, or `-`.
    pub recommendation: String,
    /// The error or the first warning.
    pub note: String,
}

impl FleetRow {
    /// The row of one file's result.
    pub fn new(path: &Path, r: &Result<FileSummary, FileError>) -> Self {
        let file = path.display().to_string();
        match r {
            Err(e) => FleetRow {
                file,
                vehicle: "-".into(),
                autopilot: "-".into(),
                time_in_air_s: None,
                s_v: [None; 3],
                at_rest_density_ug_per_rthz: None,
                verdict: "error".into(),
                recommendation: "-".into(),
                note: e.to_string(),
            },
            Ok(s) => {
                let axis = |a: &str| {
                    let v = *s.summary.s_v.get(a)?;
                    Some((v, s.summary.s_v_std.get(a).copied().unwrap_or(f64::INFINITY)))
                };
                FleetRow {
                    file,
                    vehicle: s.vehicle.clone().unwrap_or_else(|| "-".into()),
                    autopilot: s
                        .summary
                        .autopilot
                        .map_or("-".into(), |a| format!("{a:?}").to_lowercase()),
                    time_in_air_s: s.time_in_air_s,
                    s_v: [axis("x"), axis("y"), axis("z")],
                    at_rest_density_ug_per_rthz: s.at_rest.as_ref().map(|a| a.density_ug_per_rthz),
                    verdict: if s.summary.recommendation.is_some() {
                        "usable".into()
                    } else {
                        "not usable".into()
                    },
                    recommendation: s
                        .summary
                        .recommendation
                        .as_ref()
                        .map_or("-".into(), |r| format!("{}={:.3}", r.name, r.value)),
                    note: s.summary.warnings.first().cloned().unwrap_or_default(),
                }
            }
        }
    }

    const HEADER: [&'static str; 11] = [
        "file",
        "vehicle",
        "autopilot",
        "air_s",
        "s_v_x",
        "s_v_y",
        "s_v_z",
        "at_rest_ug_rthz",
        "verdict",
        "recommendation",
        "note",
    ];

    fn cells(&self) -> [String; 11] {
        let sv = |a: Option<(f64, f64)>| a.map_or("-".into(), |(v, s)| format!("{v:.3e}±{s:.1e}"));
        [
            self.file.clone(),
            self.vehicle.clone(),
            self.autopilot.clone(),
            self.time_in_air_s.map_or("-".into(), |t| format!("{t:.0}")),
            sv(self.s_v[0]),
            sv(self.s_v[1]),
            sv(self.s_v[2]),
            self.at_rest_density_ug_per_rthz
                .map_or("-".into(), |d| format!("{:.0}/{:.0}/{:.0}", d[0], d[1], d[2])),
            self.verdict.clone(),
            self.recommendation.clone(),
            self.note.clone(),
        ]
    }
}

/// The fleet as an aligned text table.
pub fn fleet_table(rows: &[FleetRow]) -> String {
    let cells: Vec<[String; 11]> = rows.iter().map(FleetRow::cells).collect();
    let mut width: [usize; 11] = FleetRow::HEADER.map(str::len);
    for c in &cells {
        for (w, s) in width.iter_mut().zip(c) {
            *w = (*w).max(s.chars().count());
        }
    }
    let line = |c: &[String]| {
        let mut s = String::new();
        for (i, (cell, w)) in c.iter().zip(width).enumerate() {
            if i + 1 == c.len() {
                s.push_str(cell);
            } else {
                s.push_str(&format!("{cell:<w$}  "));
            }
        }
        s.trim_end().to_string() + "\n"
    };
    let mut out = line(&FleetRow::HEADER.map(String::from));
    for c in &cells {
        out.push_str(&line(c));
    }
    out
}

/// The fleet as CSV (RFC 4180 quoting), S_v and σ in separate columns.
pub fn fleet_csv(rows: &[FleetRow]) -> String {
    let q = |s: &str| {
        if s.contains([',', '"', '\n']) {
            format!("\"{}\"", s.replace('"', "\"\""))
        } else {
            s.to_string()
        }
    };
    let num = |v: Option<f64>| v.map_or(String::new(), |v| format!("{v:e}"));
    let mut out = String::from(
        "file,vehicle,autopilot,time_in_air_s,s_v_x,s_v_x_std,s_v_y,s_v_y_std,s_v_z,s_v_z_std,\
         at_rest_density_x_ug_rthz,at_rest_density_y_ug_rthz,at_rest_density_z_ug_rthz,verdict,recommendation,note\n",
    );
    for r in rows {
        let mut f = vec![q(&r.file), q(&r.vehicle), q(&r.autopilot), num(r.time_in_air_s)];
        for a in r.s_v {
            f.push(num(a.map(|x| x.0)));
            f.push(num(a.map(|x| x.1).filter(|s| s.is_finite())));
        }
        for j in 0..3 {
            f.push(num(r.at_rest_density_ug_per_rthz.map(|d| d[j])));
        }
        f.push(q(&r.verdict));
        f.push(q(&r.recommendation));
        f.push(q(&r.note));
        out.push_str(&f.join(","));
        out.push('\n');
    }
    out
}

/// One file's JSON for `--json`: its summary, or `{"file", "error"}`.
pub fn file_json(path: &Path, r: &Result<FileSummary, FileError>) -> serde_json::Value {
    match r {
        Ok(s) => serde_json::to_value(s)
            .unwrap_or_else(|e| serde_json::json!({"file": path.display().to_string(), "error": e.to_string()})),
        Err(e) => serde_json::json!({"file": path.display().to_string(), "error": e.to_string()}),
    }
}
