//! At-rest calibration: the accelerometer's own white noise from minutes on the ground.
//!
//! A vehicle standing still has zero velocity and a fixed position, known exactly. Fed to the
//! estimator as feedback (every [`ZERO_VELOCITY_PERIOD_US`], with a σ far below what the
//! accelerometer noise does to the velocity over that time), this removes every feedback error
//! that inflates in-flight estimates (GPS noise, latency, vibration), leaving the sensor's
//! intrinsic S_v within minutes. The same samples give the field's standard cross-check, the
//! overlapping Allan deviation read at τ = 1 s ([`crate::allan`]).
//!
//! Two steps, so a log is read twice:
//! 1. [`RestDetector`] finds the at-rest segments: one-second windows in which the vehicle is
//!    landed (when the log says), the mean specific force has the length of gravity and does not
//!    move between windows beyond its noise, its spread stays below vibration levels, the attitude turns by less than
//!    [`RestCriteria::max_turn_deg`] (the attitude stands in for the gyro, which ingestion
//!    events do not carry), and the feedback speed, if any, is near zero. Consecutive steady
//!    windows make a segment, trimmed at both ends; a bench recording can force the whole log.
//! 2. [`AtRestCalibrator`] feeds the longest segment's IMU and attitude to a fresh
//!    [`Pipeline`] with zero-velocity feedback and keeps the samples for the Allan deviation.
//!
//! Both take the events of any input: an onboard log's reader, or a tlog's or a live link's
//! MAVLink messages through [`MessageEvents`] ([`crate::logs::replay`] runs the two passes for
//! every kind of log). Of several IMU streams (RAW_IMU and SCALED_IMU2), the best-ranked one is
//! used alone. A live bench run ([`LiveAtRest`], `vrwcal run --at-rest`) has one pass: the
//! whole run is the segment, a detector beside it only checks that the vehicle stood still, and
//! a [`StopRule`] may end it. Nothing here decides a parameter write: the EKF parameter the
//! intrinsic noise implies is reported as information ([`IMPLIED_PARAM_NOTE`]).
//!
//! **Why `ml` was 18 % low at rest (measured).** On the simulated standing vehicle of the tests
//! below (240 s at 400 Hz, S_v 1-2.5e-6 m²/s³, 10 Hz zero-velocity feedback, seeds 42/7/3), `ml`
//! gave 0.81-0.84 × the truth with a position hold of σ 1e-5 m, while covariance matching gave
//! 0.95-1.03×. Velocity-only feedback took `ml` to 0.93-0.98×, so the position rows were the
//! cause: given both velocities, the position between two feedback samples varies by only
//! S_v T³/12 = 8e-11 m², below the 1e-10 m² the hold claimed. The data have no such noise, and
//! the likelihood explains the small position innovations by a smaller S_v. With σ 1e-7 m
//! (now [`POSITION_HOLD_STD_M`]) `ml` gives 0.93-0.99× (mean 0.96, relative σ 2.2 % per axis)
//! and `cm` 0.95-1.03× (mean 0.98, relative σ 3.5 %); a σ of 1e-4 m/s on the velocity rows
//! lowers both the same way (0.64-0.86×). The remaining ≈ 4 % of `ml` was, at least in part,
//! the feedback times (those figures were measured with them on IMU samples, see below).
//!
//! **Feedback between samples (measured).** The strapdown holds each sample over a centred
//! span, so a zero-velocity time on a sample splits that sample's noise between two intervals:
//! each interval's Δv variance is (n − ½)/n of S_v·T for n samples per interval, and neighbours
//! correlate. At 100 Hz (n = 10) `cm` came out 0.91-0.93× on a `make_tlog.py --stationary` tlog
//! (−2.4 to −3.3 σ); with the feedback half way between two samples, 1.00-1.02×, and over six
//! seeds the errors were −1.9 to +2.4 reported σ (relative σ 3.2 %, 296 s).

use crate::allan::{AllanPoint, WhiteNoiseFit};
use crate::estimators::SvEstimate;
use crate::imu_noise::{self, Bias, FilterCheck, FilterModel, GyroAtRest, ImpliedNoiseParam, KalibrImu};
use crate::ingest::event::{Event, FeedbackSample, FeedbackSource, ImuSource, LandedState, Position};
use crate::ingest::messages::{MessageEvents, MessageItem};
use crate::params::{Autopilot, EkfConfig, EkfParam, ekf_param};
use crate::pipeline::{Pipeline, PipelineConfig};
use crate::plot::PlotError;
use crate::plot::allan::{AllanAxis, AllanLine, draw_allan_png};

/// Zero-velocity feedback period (µs): 10 Hz.
pub const ZERO_VELOCITY_PERIOD_US: u64 = 100_000;
/// σ of the zero-velocity feedback (m/s). At rest it is exact; a small σ keeps the filter well
/// posed and is far below the velocity noise √(S_v·0.1 s) of any real accelerometer (6.6e-5 m/s
/// for a 30 µg/√Hz part). At 1e-4 m/s the estimates already lose precision (feedback noise
/// comparable to the signal, see domain.md on r/q).
pub const ZERO_VELOCITY_STD_MPS: f64 = 1e-5;
/// σ of the position hold (m). It must be far below the position noise the accelerometer makes
/// between two feedback samples given both velocities, √(S_v T³/12) (9e-6 m for S_v = 1e-6 m²/s³
/// at T = 0.1 s): the vehicle really is still, so an assumed position noise the data do not have
/// is explained by the likelihood as less accelerometer noise. At 1e-5 m (r/q ≈ 1 on those rows)
/// `ml` came out 16-19 % low; see the module doc.
pub const POSITION_HOLD_STD_M: f64 = 1e-7;
/// Most samples per axis kept for the Allan deviation (2²⁰: 44 min at 400 Hz); the estimator
/// sees the whole segment.
pub const MAX_ALLAN_SAMPLES: usize = 1 << 20;

/// When a window counts as at rest.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RestCriteria {
    /// Window length (µs).
    pub window_us: u64,
    /// Largest | |mean f| − g | (m/s²).
    pub gravity_tolerance_mps2: f64,
    /// Largest change of the window mean between consecutive windows beyond 6 of its standard
    /// errors (m/s², per axis).
    pub max_mean_step_mps2: f64,
    /// Largest standard deviation of the specific force within a window (m/s², per axis): far
    /// above sensor noise at rest (√(S_v·rate) ≈ 0.03 m/s² for a 200 µg/√Hz part at 400 Hz),
    /// far below running motors' vibration.
    pub max_std_mps2: f64,
    /// Largest attitude change within a window (degrees).
    pub max_turn_deg: f64,
    /// Largest RMS feedback speed over a window (m/s): a GPS at rest reports a noisy speed
    /// (σ 0.05-0.1 m/s per axis), whose single samples can exceed this while their RMS stays
    /// well below it.
    pub max_speed_mps: f64,
    /// Trimmed from each end of a segment (µs): take-off and landing transients.
    pub trim_us: u64,
    /// Shortest segment kept, after trimming (µs).
    pub min_duration_us: u64,
}

impl Default for RestCriteria {
    fn default() -> Self {
        RestCriteria {
            window_us: 1_000_000,
            gravity_tolerance_mps2: 0.5,
            max_mean_step_mps2: 0.05,
            max_std_mps2: 1.0,
            max_turn_deg: 0.5,
            max_speed_mps: 0.3,
            trim_us: 2_000_000,
            min_duration_us: 30_000_000,
        }
    }
}

/// A time span of the log (µs since boot, end exclusive).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct Segment {
    /// Start (µs since boot).
    pub start_us: u64,
    /// End (µs since boot).
    pub end_us: u64,
}

impl Segment {
    /// Length (s).
    pub fn duration_s(&self) -> f64 {
        self.end_us.saturating_sub(self.start_us) as f64 * 1e-6
    }
    fn contains(&self, t: u64) -> bool {
        (self.start_us..self.end_us).contains(&t)
    }
}

/// Which IMU stream the at-rest figures come from: a tlog or a link can carry several (RAW_IMU
/// and SCALED_IMU2, say), and mixing two sensors' samples in one series would add their bias
/// difference to the noise. The best-ranked source seen ([`ImuSource::rank`], as the
/// assembler chooses) is kept; a better one appearing later replaces it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
struct ImuLock {
    source: Option<ImuSource>,
    /// Given by the caller: never replaced.
    fixed: bool,
}

/// ArduPilot's IMU messages and records, which carry the low-passed sensor (INS_ACCEL_FILTER,
/// INS_GYRO_FILTER); PX4's HIGHRES_IMU and `sensor_combined` are integral averages.
fn filtered_by_default(source: ImuSource) -> bool {
    !matches!(source, ImuSource::HighresImu | ImuSource::UlogSensorCombined)
}

/// What [`ImuLock::admit`] says about a sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Admit {
    /// The locked source.
    Yes,
    /// A better source: the lock moved to it, what was gathered from the old one must go.
    Switched,
    /// Another source.
    No,
}

impl ImuLock {
    fn fixed(source: ImuSource) -> Self {
        ImuLock {
            source: Some(source),
            fixed: true,
        }
    }

    fn admit(&mut self, source: ImuSource) -> Admit {
        match self.source {
            Some(s) if s == source => Admit::Yes,
            None => {
                self.source = Some(source);
                Admit::Yes
            }
            Some(s) if !self.fixed && source.rank() < s.rank() => {
                self.source = Some(source);
                Admit::Switched
            }
            Some(_) => Admit::No,
        }
    }
}

/// Finds at-rest segments in a time-ordered event stream (bounded memory: one window).
#[derive(Debug, Clone)]
pub struct RestDetector {
    criteria: RestCriteria,
    window_start: Option<u64>,
    n: u64,
    sum: [f64; 3],
    sum_sq: [f64; 3],
    prev_mean: Option<([f64; 3], [f64; 3])>,
    turn_start: Option<[f64; 4]>,
    max_turn_deg: f64,
    landed_known: bool,
    landed: bool,
    speed_sum_sq: f64,
    speed_n: u64,
    run_start: Option<u64>,
    last_window_end: u64,
    segments: Vec<Segment>,
    first_imu_us: Option<u64>,
    last_imu_us: u64,
    imu: ImuLock,
}

impl RestDetector {
    /// A detector with these criteria.
    pub fn new(criteria: RestCriteria) -> Self {
        RestDetector {
            criteria,
            window_start: None,
            n: 0,
            sum: [0.0; 3],
            sum_sq: [0.0; 3],
            prev_mean: None,
            turn_start: None,
            max_turn_deg: 0.0,
            landed_known: false,
            landed: false,
            speed_sum_sq: 0.0,
            speed_n: 0,
            run_start: None,
            last_window_end: 0,
            segments: Vec::new(),
            first_imu_us: None,
            last_imu_us: 0,
            imu: ImuLock::default(),
        }
    }

    /// One event (IMU samples, attitude, feedback, flight state). Of several IMU streams, the
    /// best-ranked one is used; one appearing later starts the search afresh.
    pub fn push(&mut self, event: &Event) {
        match event {
            Event::Imu(s) => {
                match self.imu.admit(s.source) {
                    Admit::Yes => {}
                    Admit::No => return,
                    Admit::Switched => {
                        *self = RestDetector {
                            imu: self.imu,
                            landed_known: self.landed_known,
                            landed: self.landed,
                            ..RestDetector::new(self.criteria)
                        };
                    }
                }
                let t = s.time_us;
                self.first_imu_us.get_or_insert(t);
                self.last_imu_us = self.last_imu_us.max(t);
                let start = *self.window_start.get_or_insert(t);
                if t >= start + self.criteria.window_us || t < start {
                    self.close_window(start + self.criteria.window_us.min(t.saturating_sub(start)));
                    self.window_start = Some(t);
                }
                self.n += 1;
                for (j, f) in s.specific_force_body_mps2.iter().enumerate() {
                    self.sum[j] += f;
                    self.sum_sq[j] += f * f;
                }
            }
            Event::Attitude(a) => {
                let q = a.q_body_to_ned;
                match self.turn_start {
                    None => self.turn_start = Some(q),
                    Some(q0) => {
                        let dot = (q0[0] * q[0] + q0[1] * q[1] + q0[2] * q[2] + q0[3] * q[3])
                            .abs()
                            .min(1.0);
                        self.max_turn_deg = self.max_turn_deg.max(2.0 * dot.acos().to_degrees());
                    }
                }
            }
            Event::Feedback(f) => {
                self.speed_sum_sq += f.vel_ned_mps.iter().flatten().map(|v| v * v).sum::<f64>();
                self.speed_n += 1;
            }
            Event::Flight(fl) => {
                if let Some(l) = fl.landed {
                    self.landed_known = true;
                    self.landed = l == LandedState::OnGround;
                }
            }
        }
    }

    /// Ends the current window at `end_us` and extends or closes the run of steady windows.
    fn close_window(&mut self, end_us: u64) {
        let Some(start) = self.window_start else { return };
        let steady = self.window_is_steady();
        if steady {
            self.run_start.get_or_insert(start);
        } else {
            self.close_run();
        }
        self.last_window_end = end_us.max(start);
        self.n = 0;
        self.sum = [0.0; 3];
        self.sum_sq = [0.0; 3];
        self.turn_start = None;
        self.max_turn_deg = 0.0;
        self.speed_sum_sq = 0.0;
        self.speed_n = 0;
    }

    fn window_is_steady(&mut self) -> bool {
        if self.n < 10 {
            self.prev_mean = None;
            return false;
        }
        let n = self.n as f64;
        let mean = self.sum.map(|s| s / n);
        let var: [f64; 3] = std::array::from_fn(|j| (self.sum_sq[j] / n - mean[j] * mean[j]).max(0.0));
        let sem = var.map(|v| (v / n).sqrt());
        let quiet = var.iter().all(|v| v.sqrt() <= self.criteria.max_std_mps2);
        let norm = mean.iter().map(|m| m * m).sum::<f64>().sqrt();
        let gravity_ok = (norm - crate::units::STANDARD_GRAVITY_MPS2).abs() <= self.criteria.gravity_tolerance_mps2;
        let still = match self.prev_mean {
            Some((pm, psem)) => (0..3).all(|j| {
                let allow = self.criteria.max_mean_step_mps2 + 6.0 * (sem[j] * sem[j] + psem[j] * psem[j]).sqrt();
                (mean[j] - pm[j]).abs() <= allow
            }),
            None => true,
        };
        self.prev_mean = Some((mean, sem));
        let landed_ok = !self.landed_known || self.landed;
        let speed_ok =
            self.speed_n == 0 || (self.speed_sum_sq / self.speed_n as f64).sqrt() <= self.criteria.max_speed_mps;
        gravity_ok && still && quiet && landed_ok && speed_ok && self.max_turn_deg <= self.criteria.max_turn_deg
    }

    fn close_run(&mut self) {
        if let Some(start) = self.run_start.take() {
            let seg = Segment {
                start_us: start + self.criteria.trim_us,
                end_us: self.last_window_end.saturating_sub(self.criteria.trim_us),
            };
            if seg.end_us > seg.start_us && seg.end_us - seg.start_us >= self.criteria.min_duration_us {
                self.segments.push(seg);
            }
        }
    }

    /// The at-rest segments found, in time order.
    pub fn finish(mut self) -> Vec<Segment> {
        if let Some(start) = self.window_start {
            let end = self.last_imu_us.max(start);
            self.close_window(end);
        }
        self.close_run();
        self.segments
    }

    /// The IMU stream the segments were found in, once one was seen.
    pub fn imu_source(&self) -> Option<ImuSource> {
        self.imu.source
    }

    /// The whole span of IMU data seen (for a forced at-rest recording).
    pub fn imu_span(&self) -> Option<Segment> {
        self.first_imu_us.map(|s| Segment {
            start_us: s,
            end_us: self.last_imu_us + 1,
        })
    }
}

/// The at-rest figures of one segment, per body axis (x, y, z).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct AtRest {
    /// Segment length (s).
    pub duration_s: f64,
    /// The segment (µs since boot).
    pub segment: Segment,
    /// True when `--at-rest` forced the whole recording.
    pub forced: bool,
    /// IMU samples in the segment.
    pub imu_samples: u64,
    /// Their mean rate (Hz).
    pub imu_rate_hz: f64,
    /// The IMU stream they came from.
    pub imu_source: Option<ImuSource>,
    /// For IMU messages in whole milli-g (RAW_IMU, SCALED_IMU*): the white noise the rounding
    /// adds, LSB²/(12·rate) (m²/s³; Widrow's model, valid while the noise spans several LSB).
    /// It is in `s_v` and the Allan figure alike: a good accelerometer read over MAVLink at
    /// 100 Hz can be half quantisation.
    pub quantisation_s_v: Option<f64>,
    /// Which estimator gave `s_v`.
    pub estimator: AtRestEstimator,
    /// With [`AtRestEstimator::IntervalSums`]: the covariance-matching figure of the same data,
    /// as measured through the filter (uncorrected, m²/s³).
    pub s_v_cm: Option<[f64; 3]>,
    /// S_v from the zero-velocity estimator (m²/s³).
    pub s_v: [f64; 3],
    /// Its standard error (m²/s³).
    pub s_v_std: [f64; 3],
    /// The velocity random walk it implies (m/s/√h).
    pub vrw_mps_per_rth: [f64; 3],
    /// The one-sided density a datasheet would quote (µg/√Hz).
    pub density_ug_per_rthz: [f64; 3],
    /// VRW from the Allan deviation's −1/2 line at τ = 1 s (m/s/√h); `None` where no white-noise
    /// region was found.
    pub allan_vrw: [Option<f64>; 3],
    /// The S_v of that line, N² (m²/s³).
    pub allan_s_v: [Option<f64>; 3],
    /// Allan deviation / estimator S_v ratio, per axis, as √(S_v,Allan / S_v).
    pub allan_to_estimate_ratio: [Option<f64>; 3],
    /// For information only: the EKF parameter √(S_v/dt) this intrinsic noise would give
    /// (with the vehicle's loop rate / prediction interval when it was seen). It is **not** the
    /// value to give the EKF: in flight, vibration makes the effective S_v 10-100× larger;
    /// at-rest calibration never writes it.
    pub implied_ekf_param: Option<EkfParam>,
    /// The accelerometer low-pass the stream was checked for and, when its samples show it,
    /// corrected for (`s_v`, `allan_*` are the sensor's own; [`crate::imu_noise`]).
    pub accel_filter: Option<FilterCheck>,
    /// The gyro's white noise (same shape, rad), or `null` with `gyro_reason`.
    pub gyro: Option<GyroAtRest>,
    /// Why there is no `gyro`.
    pub gyro_reason: Option<String>,
    /// Bias instability and rate random walk of both sensors, each with a value or a reason.
    pub bias: Bias,
    /// For information only: the EKF's gyro noise and bias process noises these figures imply
    /// (sensor floors: flight vibration raises them; never written).
    pub implied_noise_params: Vec<ImpliedNoiseParam>,
    /// The Allan curves (for `allan.png`).
    #[serde(skip)]
    pub allan_curves: [Vec<AllanPoint>; 3],
    /// The white-noise lines fitted to them (for `allan.png`).
    #[serde(skip)]
    pub allan_fits: [Option<WhiteNoiseFit>; 3],
}

impl AtRest {
    /// The data of `allan.png`: the Allan curves per body axis with their fitted white-noise
    /// lines, the at-rest S_v and, when given, the in-flight S_v per axis, then the gyro's
    /// panels when the stream carries a gyro; `None` when there
    /// were too few samples for any curve.
    pub fn allan_figure(&self, in_flight_s_v: [Option<f64>; 3]) -> Option<(Vec<AllanAxis>, String)> {
        if self.allan_curves.iter().all(Vec::is_empty) {
            return None;
        }
        let axes = ["x", "y", "z"]
            .iter()
            .enumerate()
            .map(|(j, name)| AllanAxis {
                name: (*name).into(),
                gyro: false,
                points: self.allan_curves[j].iter().map(|p| (p.tau_s, p.adev)).collect(),
                fit: self.allan_fits[j].map(|f| AllanLine {
                    n_mps_per_rts: f.n_mps_per_rts,
                    tau_range_s: f.tau_range_s,
                }),
                at_rest_s_v_m2s3: Some(self.s_v[j]),
                in_flight_s_v_m2s3: in_flight_s_v[j],
            })
            .collect::<Vec<_>>();
        // The gyro's panels below the accelerometer's.
        let mut axes = axes;
        if let Some(g) = &self.gyro {
            axes.extend(["x", "y", "z"].iter().enumerate().map(|(j, name)| AllanAxis {
                name: (*name).into(),
                gyro: true,
                points: g.allan_curves[j].iter().map(|p| (p.tau_s, p.adev)).collect(),
                fit: g.allan_fits[j].map(|f| AllanLine {
                    n_mps_per_rts: f.n_mps_per_rts,
                    tau_range_s: f.tau_range_s,
                }),
                at_rest_s_v_m2s3: Some(g.s_g[j]),
                in_flight_s_v_m2s3: None,
            }));
        }
        let note = format!(
            " ({:.0} s at rest{}, {:.0} Hz)",
            self.duration_s,
            if self.forced { ", forced" } else { "" },
            self.imu_rate_hz
        );
        Some((axes, note))
    }

    /// Draws `allan.png` at `path`; `Ok(false)`, nothing drawn, when there is no curve.
    pub fn draw_allan(&self, path: &std::path::Path, in_flight_s_v: [Option<f64>; 3]) -> Result<bool, PlotError> {
        match self.allan_figure(in_flight_s_v) {
            Some((axes, note)) => draw_allan_png(path, &axes, &note).map(|()| true),
            None => Ok(false),
        }
    }
}

/// The zero-velocity estimator behind an at-rest S_v.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum AtRestEstimator {
    /// The pipeline's covariance matching with zero-velocity, position-hold feedback (an
    /// unfiltered stream).
    CovarianceMatching,
    /// The variance of 0.1 s velocity increments about their 10 s block means, divided by the
    /// low-pass's c(n) ([`crate::imu_noise`]): a stream whose samples show the filter.
    IntervalSums,
}

/// What the at-rest EKF parameter means, said wherever it is printed.
pub const IMPLIED_PARAM_NOTE: &str = "information only: the sensor's own noise at rest, not the in-flight value \
     (vibration makes that 10-100x larger); at-rest calibration never writes it";

impl std::fmt::Display for AtRest {
    /// The summary table's at-rest lines (`replay` and `run --at-rest` print the same).
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "at rest: {:.0} s ({} IMU samples at {:.0} Hz{}{})",
            self.duration_s,
            self.imu_samples,
            self.imu_rate_hz,
            self.imu_source.map_or(String::new(), |s| format!(" from {}", s.name())),
            if self.forced { ", forced" } else { "" }
        )?;
        for (j, axis) in ["x", "y", "z"].iter().enumerate() {
            let allan = self.allan_vrw[j].map_or("-".into(), |v| format!("{v:.4}"));
            let ratio = self.allan_to_estimate_ratio[j].map_or(String::new(), |r| format!(" (Allan/estimate {r:.2})"));
            writeln!(
                f,
                "  {axis}: S_v {:.3e} ± {:.1e} m²/s³, VRW {:.4} m/s/√h, {:.0} µg/√Hz; Allan VRW {allan} m/s/√h{ratio}",
                self.s_v[j], self.s_v_std[j], self.vrw_mps_per_rth[j], self.density_ug_per_rthz[j]
            )?;
        }
        if let Some(q) = self.quantisation_s_v {
            let share = 100.0 * q / self.s_v.iter().copied().fold(f64::INFINITY, f64::min);
            writeln!(
                f,
                "  the IMU messages' 1 mg steps add {q:.1e} m²/s³ per axis (up to {share:.0} % of the figures above, included in them)"
            )?;
        }
        if let Some(c) = &self.accel_filter {
            writeln!(f, "  accelerometer filter: {}", c.note)?;
        }
        if let Some(cm) = &self.s_v_cm {
            writeln!(
                f,
                "  (S_v from 0.1 s velocity increments corrected for the filter; covariance matching through the filter read {:.3e} / {:.3e} / {:.3e})",
                cm[0], cm[1], cm[2]
            )?;
        }
        if let Some(p) = &self.implied_ekf_param {
            writeln!(
                f,
                "  implies {} = {:.4} (dt {:.4} s): {IMPLIED_PARAM_NOTE}",
                p.name, p.unclamped, p.dt_s
            )?;
        }
        match (&self.gyro, &self.gyro_reason) {
            (Some(g), _) => {
                for (j, axis) in ["x", "y", "z"].iter().enumerate() {
                    let allan = g.allan_arw_deg_per_rth[j].map_or("-".into(), |v| format!("{v:.4}"));
                    let ratio =
                        g.allan_to_estimate_ratio[j].map_or(String::new(), |r| format!(" (Allan/estimate {r:.2})"));
                    writeln!(
                        f,
                        "  gyro {axis}: S_g {:.3e} ± {:.1e} rad²/s, ARW {:.3e} rad/√s = {:.4} °/√h, {:.2} mdps/√Hz; Allan ARW {allan} °/√h{ratio}",
                        g.s_g[j], g.s_g_std[j], g.arw_rad_per_rts[j], g.arw_deg_per_rth[j], g.density_mdps_per_rthz[j]
                    )?;
                }
                if let Some(c) = &g.filter {
                    writeln!(f, "  gyro filter: {}", c.note)?;
                }
                if let (Some(q), Some(lsb)) = (g.quantisation_s_g, g.sample_std_lsb) {
                    let lo = lsb.iter().copied().fold(f64::INFINITY, f64::min);
                    writeln!(
                        f,
                        "  the gyro messages' 1 mrad/s steps add {q:.1e} rad²/s per axis (included){}",
                        if lo < 1.0 {
                            format!(
                                "; the noise spans only {lo:.2} steps per sample, so the figures describe the \
                                 rounding as much as the sensor (use HIGHRES_IMU or an onboard log)"
                            )
                        } else {
                            String::new()
                        }
                    )?;
                }
            }
            (None, Some(why)) => writeln!(f, "  gyro: none ({why})")?,
            (None, None) => {}
        }
        let sensors = [
            ("accelerometer", Some(&self.bias.accel), "m/s²", "m/s³/√Hz"),
            ("gyro", self.bias.gyro.as_ref(), "rad/s", "rad/s²/√Hz"),
        ];
        for (name, terms, b_unit, k_unit) in sensors {
            let Some(t) = terms else { continue };
            for (what, list, unit) in [
                ("bias instability", &t.instability, b_unit),
                ("rate random walk", &t.random_walk, k_unit),
            ] {
                if list.iter().all(|x| x.value.is_none()) {
                    let why = list.iter().find_map(|x| x.reason.clone()).unwrap_or_default();
                    writeln!(f, "  {name} {what}: none ({why})")?;
                    continue;
                }
                let cells: Vec<String> = list
                    .iter()
                    .map(|x| match (x.value, x.std, x.tau_s) {
                        (Some(v), Some(s), Some(tau)) => format!("{v:.2e} ± {s:.1e} (τ {tau:.0} s)"),
                        _ => "-".into(),
                    })
                    .collect();
                writeln!(f, "  {name} {what} x / y / z: {} {unit}", cells.join(" / "))?;
            }
        }
        for p in &self.implied_noise_params {
            match p.value {
                Some(v) => writeln!(
                    f,
                    "  implies {} = {v:.3e} {} (dt {:.4} s): a sensor floor, flight vibration raises it; never written",
                    p.name, p.unit, p.dt_s
                )?,
                None => writeln!(f, "  {}: none ({})", p.name, p.reason.as_deref().unwrap_or("-"))?,
            }
        }
        Ok(())
    }
}

impl AtRest {
    /// Kalibr's `imu.yaml` of these figures ([`KalibrImu::to_yaml`] writes it): the worst axis
    /// of each term, with how it was measured and over how many seconds.
    pub fn kalibr(&self) -> KalibrImu {
        let d = self.duration_s;
        let worst = |v: &[f64; 3]| v.iter().copied().fold(0.0, f64::max);
        let accel_n = worst(&self.s_v).sqrt();
        let rw = |t: &imu_noise::BiasTerms, what: &str| {
            imu_noise::worst_term(&t.random_walk).map(|(k, tau)| {
                (
                    k,
                    format!("{what} Allan deviation's +1/2 line from τ {tau:.0} s, read at τ = 3 s, over {d:.0} s"),
                )
            })
        };
        let mut notes = vec![format!(
            "{:.0} s at rest, {} IMU samples at {:.1} Hz{}{}",
            d,
            self.imu_samples,
            self.imu_rate_hz,
            self.imu_source.map_or(String::new(), |s| format!(" from {}", s.name())),
            if self.forced {
                " (whole recording taken as at rest)"
            } else {
                ""
            }
        )];
        if let Some(c) = &self.accel_filter {
            notes.push(format!("accelerometer filter: {}", c.note));
        }
        if let Some(c) = self.gyro.as_ref().and_then(|g| g.filter.as_ref()) {
            notes.push(format!("gyro filter: {}", c.note));
        }
        notes.push("sensor floors: in flight, vibration makes the effective noise 10-100x larger".into());
        KalibrImu {
            accel_noise_density: (
                accel_n,
                format!(
                    "√S_v, zero-velocity estimator ({}) over {d:.0} s; Allan line at τ = 1 s / estimate {}",
                    match self.estimator {
                        AtRestEstimator::CovarianceMatching => "covariance matching, 10 Hz feedback",
                        AtRestEstimator::IntervalSums => "0.1 s velocity increments, corrected for the low-pass",
                    },
                    self.allan_to_estimate_ratio
                        .iter()
                        .flatten()
                        .map(|r| format!("{r:.3}"))
                        .collect::<Vec<_>>()
                        .join(" / ")
                ),
            ),
            accel_random_walk: rw(&self.bias.accel, "accelerometer"),
            gyro_noise_density: match (&self.gyro, &self.gyro_reason) {
                (Some(g), _) => Ok((
                    worst(&g.s_g).sqrt(),
                    format!("√S_g, zero-rate model (0.1 s angle increments, 10 s blocks) over {d:.0} s"),
                )),
                (None, why) => Err(why.clone().unwrap_or_else(|| "no gyro samples".into())),
            },
            gyro_random_walk: match &self.bias.gyro {
                Some(t) => rw(t, "gyro"),
                None => Err(self.gyro_reason.clone().unwrap_or_else(|| "no gyro samples".into())),
            },
            update_rate_hz: self.imu_rate_hz,
            notes,
        }
    }
}

/// Why no at-rest figure was made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AtRestError {
    /// No segment met the criteria.
    #[error(
        "no at-rest segment of at least {min_s} s (landed, gravity-only specific force, attitude and feedback \
         steady); use --at-rest for a bench recording"
    )]
    NoSegment {
        /// Shortest segment looked for (s).
        min_s: f64,
    },
    /// The segment gave the estimator nothing.
    #[error("the at-rest segment gave no estimate: {0}")]
    NoEstimate(String),
}

/// The pipeline configuration for at-rest calibration: the embedded one of `autopilot` with the
/// published covariance matching (see the module doc for `ml` at rest), every sample counted
/// (on the ground, disarmed, at any tilt: a bench IMU may lie on its side).
pub fn at_rest_config(autopilot: Autopilot) -> PipelineConfig {
    // Zero-velocity feedback is synthesised at the IMU's own time: it has no latency.
    PipelineConfig::embedded(autopilot, crate::estimators::Method::Cm)
        .with_latency(crate::ingest::latency_options::LatencyOptions {
            mode: crate::ingest::latency_options::LatencyMode::Fixed(0.0),
            ..Default::default()
        })
        .with_selection(crate::diagnostics::selection::SelectionConfig {
            max_tilt_deg: 180.0,
            in_air_only: false,
            ..Default::default()
        })
}

/// Feeds one segment to a zero-velocity pipeline and keeps its samples for the Allan deviation.
pub struct AtRestCalibrator {
    segment: Segment,
    forced: bool,
    config: PipelineConfig,
    input: String,
    pipeline: Pipeline,
    imu: ImuLock,
    samples: [Vec<f64>; 3],
    imu_samples: u64,
    first_imu_us: Option<u64>,
    last_imu_us: u64,
    next_feedback_us: Option<u64>,
    loop_rate_hz: Option<f64>,
    ekf2_predict_us: Option<u32>,
    /// Gyro samples per axis (rad/s), kept while every sample of the stream carries one.
    gyro: [Vec<f64>; 3],
    /// Low-pass cutoffs seen in the vehicle's parameters: (accelerometer, gyro), with the name.
    filter_params: [Option<(f64, &'static str)>; 2],
}

impl AtRestCalibrator {
    /// A calibrator for `segment` with the pipeline configuration `config`; of several IMU
    /// streams the best-ranked one is used (see [`AtRestCalibrator::with_imu_source`]).
    pub fn new(config: PipelineConfig, segment: Segment, forced: bool, input: impl Into<String>) -> Self {
        let input = input.into();
        AtRestCalibrator {
            segment,
            forced,
            pipeline: Pipeline::new(config.clone(), input.clone()),
            config,
            input,
            imu: ImuLock::default(),
            samples: [Vec::new(), Vec::new(), Vec::new()],
            imu_samples: 0,
            first_imu_us: None,
            last_imu_us: 0,
            next_feedback_us: None,
            loop_rate_hz: None,
            ekf2_predict_us: None,
            gyro: [Vec::new(), Vec::new(), Vec::new()],
            filter_params: [None, None],
        }
    }

    /// Uses only `source` (the one [`RestDetector::imu_source`] found the segment in).
    pub fn with_imu_source(mut self, source: Option<ImuSource>) -> Self {
        if let Some(s) = source {
            self.imu = ImuLock::fixed(s);
        }
        self
    }

    /// One event of the log, in file order; everything outside the segment, other IMU streams
    /// and all real feedback are ignored.
    pub fn push(&mut self, event: &Event) {
        match event {
            Event::Imu(s) if self.segment.contains(s.time_us) => {
                match self.imu.admit(s.source) {
                    Admit::Yes => {}
                    Admit::No => return,
                    // A better stream appeared (a live link's second IMU answering first):
                    // start again on it.
                    Admit::Switched => self.restart(),
                }
                let t = s.time_us;
                // The first feedback goes between the first two samples.
                let mut next = *self.next_feedback_us.get_or_insert(t + 1);
                if let Some(prev) = self.first_imu_us.map(|_| self.last_imu_us)
                    && next <= t
                {
                    // Half way between two samples, where one sample's span ends and the next
                    // one's begins (the strapdown holds each sample over a centred span): a
                    // feedback time on a sample would split that sample's noise between two
                    // intervals, which shrinks each interval's Δv variance to (n − ½)/n of
                    // S_v·T and correlates neighbours (measured: 7 % low at 10 samples per
                    // interval).
                    self.pipeline
                        .push_event(Event::Feedback(zero_velocity(prev + (t - prev) / 2)));
                    while next <= t {
                        next += ZERO_VELOCITY_PERIOD_US;
                    }
                    self.next_feedback_us = Some(next);
                }
                self.pipeline.push_event(*event);
                if self.samples[0].len() < MAX_ALLAN_SAMPLES {
                    // The gyro series stays aligned with the accelerometer's: one sample
                    // without a rate ends it.
                    match s.angular_rate_body_radps {
                        Some(w) if self.gyro[0].len() == self.samples[0].len() => {
                            for (j, v) in w.iter().enumerate() {
                                self.gyro[j].push(*v);
                            }
                        }
                        _ => {}
                    }
                    for (j, f) in s.specific_force_body_mps2.iter().enumerate() {
                        self.samples[j].push(*f);
                    }
                }
                self.imu_samples += 1;
                self.first_imu_us.get_or_insert(t);
                self.last_imu_us = t;
            }
            Event::Attitude(a) if self.segment.contains(a.time_us) => self.pipeline.push_event(*event),
            _ => {}
        }
    }

    /// A vehicle parameter: the loop rate (SCHED_LOOP_RATE) or prediction interval
    /// (EKF2_PREDICT_US) that the implied EKF parameter is computed with.
    pub fn push_param(&mut self, name: &str, value: f64) {
        match name {
            "SCHED_LOOP_RATE" if value.is_finite() && value > 0.0 => self.loop_rate_hz = Some(value),
            "EKF2_PREDICT_US" if value.is_finite() && value >= 1.0 => self.ekf2_predict_us = Some(value as u32),
            // The IMU low-passes (0 = off, as the autopilots read them).
            "INS_ACCEL_FILTER" | "IMU_ACCEL_CUTOFF" if value.is_finite() => {
                self.filter_params[0] = Some((
                    value,
                    if name == "INS_ACCEL_FILTER" {
                        "INS_ACCEL_FILTER"
                    } else {
                        "IMU_ACCEL_CUTOFF"
                    },
                ))
            }
            "INS_GYRO_FILTER" | "IMU_GYRO_CUTOFF" if value.is_finite() => {
                self.filter_params[1] = Some((
                    value,
                    if name == "INS_GYRO_FILTER" {
                        "INS_GYRO_FILTER"
                    } else {
                        "IMU_GYRO_CUTOFF"
                    },
                ))
            }
            _ => {}
        }
    }

    fn restart(&mut self) {
        self.pipeline = Pipeline::new(self.config.clone(), self.input.clone());
        self.samples = [Vec::new(), Vec::new(), Vec::new()];
        self.gyro = [Vec::new(), Vec::new(), Vec::new()];
        self.imu_samples = 0;
        self.first_imu_us = None;
        self.next_feedback_us = None;
    }

    /// The estimate so far (S_v and its standard error per body axis), before [`Self::finish`].
    pub fn estimate(&self) -> Option<[SvEstimate; 3]> {
        self.pipeline.estimate()
    }

    /// IMU time calibrated so far (s).
    pub fn duration_s(&self) -> f64 {
        self.first_imu_us
            .map_or(0.0, |f| self.last_imu_us.saturating_sub(f) as f64 * 1e-6)
    }

    /// The figures, or why there are none: everything pushed is taken in (the pipeline's
    /// reorder window flushed).
    pub fn finish(mut self) -> Result<AtRest, AtRestError> {
        self.pipeline.finish();
        self.figures()
    }

    /// The figures of the estimate as it stands ([`Self::estimate`]), the reorder window left
    /// unread: what a stop rule met on that estimate stopped at.
    pub fn finish_as_estimated(self) -> Result<AtRest, AtRestError> {
        self.figures()
    }

    fn figures(self) -> Result<AtRest, AtRestError> {
        let est = self
            .pipeline
            .estimate()
            .ok_or_else(|| AtRestError::NoEstimate("no zero-velocity interval reached the estimator".into()))?;
        let span_s = self.duration_s();
        let imu_rate_hz = if span_s > 0.0 {
            (self.imu_samples - 1) as f64 / span_s
        } else {
            0.0
        };
        let autopilot = self.config.scenario().ekf.as_ref().map(|e| e.autopilot);
        let milli_g = matches!(
            self.imu.source,
            Some(ImuSource::RawImu | ImuSource::ScaledImu | ImuSource::ScaledImu2 | ImuSource::ScaledImu3)
        ) && autopilot != Some(Autopilot::Px4);
        let lsb_mps2 = crate::ingest::decode::MILLI_G_MPS2;
        let quantisation_s_v = (milli_g && imu_rate_hz > 0.0).then(|| lsb_mps2 * lsb_mps2 / (12.0 * imu_rate_hz));
        // The low-pass of each sensor: the vehicle's parameter, else ArduPilot's default for the
        // streams it filters; checked against the samples themselves (crate::imu_noise).
        let interval_samples = ((imu_rate_hz * ZERO_VELOCITY_PERIOD_US as f64 * 1e-6).round() as usize).max(1);
        let filter_model = |k: usize| -> Option<FilterModel> {
            let (cutoff_hz, origin) = match self.filter_params[k] {
                Some((v, name)) => (v, name.to_string()),
                None if self.imu.source.is_some_and(filtered_by_default) && autopilot != Some(Autopilot::Px4) => (
                    20.0,
                    format!(
                        "{} not seen, ArduCopter's default",
                        ["INS_ACCEL_FILTER", "INS_GYRO_FILTER"][k]
                    ),
                ),
                None => return None,
            };
            Some(FilterModel {
                cutoff_hz,
                order: 2,
                origin,
            })
        };
        let accel_filter = filter_model(0)
            .filter(|_| imu_rate_hz > 0.0)
            .map(|m| imu_noise::check_filter(&m, &self.samples, imu_rate_hz, interval_samples));
        let c = accel_filter.as_ref().map_or(1.0, |c| c.interval_factor);
        let q_v = quantisation_s_v.unwrap_or(0.0);
        // A filtered stream: the interval-sum estimator, whose response to the filter is c(n)
        // exactly. Covariance matching is not corrected by c alone: its 𝒵_k mixes the noise of
        // neighbouring intervals (p = 2 stacks), and the filter's positive correlation between
        // neighbours lowers it further (measured on 20 Hz-filtered 100 Hz, 600 s, six axes: cm
        // ÷ c gave 0.93-0.98× the truth, −3.2 to −0.9 σ; the sums ÷ c 0.98-1.03×).
        let block = ((10.0 * imu_rate_hz) as usize / interval_samples).max(2);
        let sums: Option<[SvEstimate; 3]> = accel_filter.as_ref().filter(|f| f.applied).and_then(|_| {
            let per_axis: Vec<SvEstimate> = (0..3)
                .filter_map(|j| {
                    imu_noise::zero_rate_white_noise(&self.samples[j], imu_rate_hz, interval_samples, block).map(
                        |(s, sd)| {
                            let (s_v_m2s3, std_m2s3) = imu_noise::correct_white(s, sd, q_v, c);
                            SvEstimate { s_v_m2s3, std_m2s3 }
                        },
                    )
                })
                .collect();
            per_axis.try_into().ok()
        });
        let (estimator, s_v_cm) = match sums {
            Some(_) => (AtRestEstimator::IntervalSums, Some(est.map(|e| e.s_v_m2s3))),
            None => (AtRestEstimator::CovarianceMatching, None),
        };
        let est = sums.unwrap_or(est);
        let s_v = est.map(|e| e.s_v_m2s3);
        let fits = imu_noise::allan_3(&self.samples, imu_rate_hz, accel_filter.as_ref(), q_v);
        let allan_s_v = std::array::from_fn(|j| fits[j].1.map(|f| f.s_v_m2s3));
        let gyro_lsb = crate::ingest::decode::MILLI_RAD_PER_S;
        let gyro = if self.gyro[0].len() == self.samples[0].len() && !self.gyro[0].is_empty() {
            imu_noise::gyro_at_rest(&imu_noise::GyroInput {
                samples: &self.gyro,
                rate_hz: imu_rate_hz,
                lsb_radps: milli_g.then_some(gyro_lsb),
                filter: filter_model(1),
                interval_samples,
            })
        } else {
            Err("the IMU stream carries no gyro".to_string())
        };
        // The Allan curves see at most MAX_ALLAN_SAMPLES.
        let allan_record_s = self.samples[0].len() as f64 / imu_rate_hz.max(f64::MIN_POSITIVE);
        let bias = Bias {
            accel: imu_noise::bias_terms_3(
                &fits.each_ref().map(|f| f.0.clone()),
                &fits.each_ref().map(|f| f.1),
                allan_record_s,
            ),
            gyro: gyro
                .as_ref()
                .ok()
                .map(|g| imu_noise::bias_terms_3(&g.allan_curves, &g.allan_fits, allan_record_s)),
        };
        let implied_ekf_param = autopilot.and_then(|autopilot| {
            let ekf = EkfConfig {
                sched_loop_rate_hz: self.loop_rate_hz.filter(|_| autopilot == Autopilot::Ardupilot),
                ekf2_predict_us: self.ekf2_predict_us.filter(|_| autopilot == Autopilot::Px4),
                ..EkfConfig::defaults_for(autopilot)
            };
            ekf_param(&ekf, &s_v).ok()
        });
        let implied_noise_params = implied_ekf_param.as_ref().map_or_else(Vec::new, |p| {
            let worst = |t: &imu_noise::BiasTerms| imu_noise::worst_term(&t.random_walk).ok().map(|(k, _)| k);
            imu_noise::implied_noise_params(
                autopilot == Some(Autopilot::Px4),
                p.dt_s,
                gyro.as_ref().ok().map(|g| g.s_g.iter().copied().fold(0.0, f64::max)),
                worst(&bias.accel),
                bias.gyro.as_ref().and_then(worst),
            )
        });
        let (gyro, gyro_reason) = match gyro {
            Ok(g) => (Some(g), None),
            Err(e) => (None, Some(e)),
        };
        Ok(AtRest {
            duration_s: span_s,
            // A forced segment (a live run's is unbounded) is the data's own span.
            segment: if self.forced {
                Segment {
                    start_us: self.first_imu_us.unwrap_or(0),
                    end_us: self.last_imu_us + 1,
                }
            } else {
                self.segment
            },
            forced: self.forced,
            imu_samples: self.imu_samples,
            imu_rate_hz,
            imu_source: self.imu.source,
            quantisation_s_v,
            estimator,
            s_v_cm,
            s_v,
            s_v_std: est.map(|e| e.std_m2s3),
            vrw_mps_per_rth: s_v.map(crate::units::vrw_mps_per_rthour),
            density_ug_per_rthz: s_v.map(crate::units::density_ug_per_rthz),
            allan_vrw: std::array::from_fn(|j| fits[j].1.map(|f| f.vrw_mps_per_rth)),
            allan_s_v,
            allan_to_estimate_ratio: std::array::from_fn(|j| allan_s_v[j].map(|a: f64| (a / s_v[j]).sqrt())),
            implied_ekf_param,
            accel_filter,
            gyro,
            gyro_reason,
            bias,
            implied_noise_params,
            allan_fits: std::array::from_fn(|j| fits[j].1),
            allan_curves: fits.map(|(p, _)| p),
        })
    }
}

/// Shortest live at-rest run that stops by itself (s of IMU data): the Allan white-noise line
/// is read at τ = 1 s and fitted up to an eighth of the record, so 120 s give it τ up to ~15 s
/// and about 180 degrees of freedom at τ = 1 s.
pub const MIN_LIVE_DURATION_S: f64 = 120.0;
/// Default relative σ of S_v (every axis) at which a live at-rest run stops by itself: at
/// 10 Hz zero-velocity feedback about 5 minutes of data.
pub const DEFAULT_LIVE_REL_STD: f64 = 0.03;

/// When a live at-rest run may stop by itself.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StopRule {
    /// Stop once every axis has a relative σ of S_v at most this; `None`: run until told to stop.
    pub max_rel_std: Option<f64>,
    /// ... and at least this much IMU data (s).
    pub min_duration_s: f64,
}

impl Default for StopRule {
    fn default() -> Self {
        StopRule {
            max_rel_std: Some(DEFAULT_LIVE_REL_STD),
            min_duration_s: MIN_LIVE_DURATION_S,
        }
    }
}

/// Where a live at-rest run stands.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct AtRestProgress {
    /// IMU data calibrated so far (s).
    pub duration_s: f64,
    /// S_v per body axis so far (m²/s³).
    pub s_v: Option<[f64; 3]>,
    /// Its standard error (m²/s³).
    pub s_v_std: Option<[f64; 3]>,
    /// The largest relative σ over the axes.
    pub rel_std_max: Option<f64>,
    /// The stop rule is met.
    pub done: bool,
}

/// At-rest calibration of a live link: the vehicle's messages, decoded by [`MessageEvents`],
/// all taken as at rest (the user says the vehicle stands on the bench), fed to an
/// [`AtRestCalibrator`]; a [`RestDetector`] beside it only checks that claim. It never decides
/// a parameter write: the intrinsic noise is not what the EKF should be given in flight.
pub struct LiveAtRest {
    events: MessageEvents,
    calibrator: AtRestCalibrator,
    detector: RestDetector,
    stop: StopRule,
    /// The stop rule was met: later messages are not taken in, so the figure is the one that
    /// met it, whenever the driver gets round to ending the run.
    stopped: bool,
}

impl LiveAtRest {
    /// A calibration of the vehicle of `autopilot` on the link named `input`.
    pub fn new(autopilot: Autopilot, input: impl Into<String>, stop: StopRule) -> Self {
        let whole = Segment {
            start_us: 0,
            end_us: u64::MAX,
        };
        LiveAtRest {
            events: MessageEvents::new(Some(autopilot)),
            calibrator: AtRestCalibrator::new(at_rest_config(autopilot), whole, true, input),
            detector: RestDetector::new(RestCriteria::default()),
            stop,
            stopped: false,
        }
    }

    /// One message as received at `rx_unix_us` (wall clock).
    pub fn push_message(
        &mut self,
        rx_unix_us: u64,
        header: &mavlink::MavHeader,
        msg: &mavlink::dialects::ardupilotmega::MavMessage,
    ) {
        if self.stopped {
            return;
        }
        match self.events.push(rx_unix_us, header, msg) {
            MessageItem::Event(e) => {
                self.detector.push(&e);
                self.calibrator.push(&e);
                // Checked at every IMU sample, so where the run stops is a function of the
                // messages alone (a check on the driver's wall-clock tick let a few more seconds
                // in, by chance, and the figure moved after the rule was met).
                if matches!(e, Event::Imu(_)) && self.progress().done {
                    self.stopped = true;
                }
            }
            MessageItem::Param { name, value } => self.calibrator.push_param(&name, value),
            _ => {}
        }
    }

    /// The estimate so far (S_v and its standard error per body axis).
    pub fn estimate(&self) -> Option<[SvEstimate; 3]> {
        self.calibrator.estimate()
    }

    /// The estimate so far and whether the stop rule is met (it stays met: see `stopped`).
    pub fn progress(&self) -> AtRestProgress {
        let est = self.calibrator.estimate();
        let duration_s = self.calibrator.duration_s();
        let rel_std_max = est.map(|e| {
            e.iter()
                .map(|a| a.std_m2s3 / a.s_v_m2s3)
                .fold(0.0, |m, r| if r.is_nan() { f64::INFINITY } else { m.max(r) })
        });
        let done = self.stopped
            || match (self.stop.max_rel_std, rel_std_max) {
                (Some(target), Some(rel)) => rel <= target && duration_s >= self.stop.min_duration_s,
                _ => false,
            };
        AtRestProgress {
            duration_s,
            s_v: est.map(|e| e.map(|a| a.s_v_m2s3)),
            s_v_std: est.map(|e| e.map(|a| a.std_m2s3)),
            rel_std_max,
            done,
        }
    }

    /// The figures (or why there are none) and warnings: where the vehicle did not look still.
    pub fn finish(self) -> (Result<AtRest, AtRestError>, Vec<String>) {
        let duration_s = self.calibrator.duration_s();
        let min_s = self.detector.criteria.min_duration_us as f64 * 1e-6;
        let trims_s = 2.0 * self.detector.criteria.trim_us as f64 * 1e-6;
        let still_s = self
            .detector
            .finish()
            .iter()
            .map(Segment::duration_s)
            .fold(0.0, |a, d| a + d);
        let mut warnings = Vec::new();
        // A run shorter than a segment plus its trims cannot be checked.
        if duration_s >= min_s + trims_s + 10.0 && still_s + trims_s < 0.8 * duration_s {
            warnings.push(format!(
                "the vehicle looked still for only {still_s:.0} s of {duration_s:.0} s (moved, motors running, \
                 vibration, or not reported on the ground): the at-rest figure includes that time"
            ));
        }
        let figures = if self.stopped {
            self.calibrator.finish_as_estimated()
        } else {
            self.calibrator.finish()
        };
        (figures, warnings)
    }
}

/// A zero-velocity, position-hold feedback sample at `time_us`.
fn zero_velocity(time_us: u64) -> FeedbackSample {
    FeedbackSample {
        time_us,
        source: FeedbackSource::ZeroVelocity,
        position: Some(Position::Ned([0.0; 3])),
        vel_ned_mps: [Some(0.0); 3],
        pos_std_m: Some([POSITION_HOLD_STD_M; 3]),
        vel_std_mps: Some(ZERO_VELOCITY_STD_MPS),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ingest::event::{AttitudeSample, FlightState, ImuSample, ImuSource};
    use crate::params::Autopilot;
    use nalgebra::{UnitQuaternion, Vector3};
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    /// A vehicle standing still, tilted, for `duration_s` at 400 Hz: white accelerometer noise of
    /// PSD `s_v` per body axis plus a constant bias; attitude at 50 Hz; landed throughout, then
    /// `moving_s` of large motion at the end.
    fn standing_vehicle(duration_s: f64, moving_s: f64, s_v: [f64; 3], seed: u64) -> Vec<Event> {
        let rate = 400.0;
        let q = UnitQuaternion::from_euler_angles(0.02, -0.035, 1.1);
        let f_rest = q.inverse() * Vector3::new(0.0, 0.0, -crate::units::STANDARD_GRAVITY_MPS2);
        let bias = [0.03, -0.02, 0.05];
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let noise: Vec<Normal<f64>> = s_v
            .iter()
            .map(|s| Normal::new(0.0, (s * rate).sqrt()).unwrap())
            .collect();
        let mut events = vec![Event::Flight(FlightState {
            time_us: 5_000_000,
            armed: Some(false),
            landed: Some(LandedState::OnGround),
        })];
        let n = ((duration_s + moving_s) * rate) as u64;
        for k in 0..n {
            let t_us = 5_000_000 + k * 2500;
            let moving = k as f64 / rate >= duration_s;
            // Motors running: 3 m/s² of vibration and a slow manoeuvre.
            let shake = if moving {
                3.0 * ((k as f64) * 0.9).sin() + (k as f64 / rate * 1.3).sin()
            } else {
                0.0
            };
            let f: [f64; 3] = std::array::from_fn(|j| f_rest[j] + bias[j] + shake + noise[j].sample(&mut rng));
            events.push(Event::Imu(ImuSample {
                time_us: t_us,
                source: ImuSource::DataflashImu0,
                specific_force_body_mps2: f,
                angular_rate_body_radps: None,
            }));
            if k % 8 == 0 {
                events.push(Event::Attitude(AttitudeSample {
                    time_us: t_us,
                    q_body_to_ned: [q.w, q.i, q.j, q.k],
                }));
            }
        }
        events
    }

    #[test]
    #[allow(clippy::needless_range_loop)] // j indexes four per-axis arrays at once
    fn a_standing_vehicle_gives_its_s_v_within_three_sigma_and_the_allan_figure_agrees() {
        // 144, 176 and 228 µg/√Hz parts (S_v = N₁²/2).
        let s_v = [1e-6, 1.5e-6, 2.5e-6];
        let events = standing_vehicle(240.0, 20.0, s_v, 42);
        let mut det = RestDetector::new(RestCriteria::default());
        for e in &events {
            det.push(e);
        }
        let segments = det.finish();
        assert_eq!(segments.len(), 1, "{segments:?}");
        let seg = segments[0];
        // The still part is 5.0-245.0 s; trimmed by 2 s at each end, give or take a window.
        assert!((seg.start_us as f64 * 1e-6 - 7.0).abs() <= 1.01, "{seg:?}");
        assert!((seg.end_us as f64 * 1e-6 - 243.0).abs() <= 1.01, "{seg:?}");

        let config = at_rest_config(Autopilot::Ardupilot);
        let mut cal = AtRestCalibrator::new(config, seg, false, "simulated");
        for e in &events {
            cal.push(e);
        }
        let r = cal.finish().unwrap();
        assert!((r.imu_rate_hz - 400.0).abs() < 0.1);
        for j in 0..3 {
            let z = (r.s_v[j] - s_v[j]) / r.s_v_std[j];
            assert!(
                z.abs() < 3.0,
                "axis {j}: {} ± {} vs {} ({z:.1} σ)",
                r.s_v[j],
                r.s_v_std[j],
                s_v[j]
            );
            assert!(
                r.s_v_std[j] / r.s_v[j] <= 0.05,
                "axis {j}: relative σ {}",
                r.s_v_std[j] / r.s_v[j]
            );
            let allan = r.allan_s_v[j].unwrap();
            assert!(
                (allan / s_v[j] - 1.0).abs() < 0.10,
                "axis {j}: Allan {allan} vs {}",
                s_v[j]
            );
            assert!((r.density_ug_per_rthz[j] - crate::units::density_ug_per_rthz(r.s_v[j])).abs() < 1e-9);
        }
    }

    #[test]
    fn of_two_imu_streams_the_better_ranked_one_is_calibrated_alone() {
        // A second sensor (DATAFLASH_IMU1, ranked after IMU0) with 4× the noise and another
        // bias, each of its samples arriving just before IMU0's: mixing them would add the
        // bias difference to the noise.
        let s_v = [1e-6, 1.5e-6, 2.5e-6];
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let extra = Normal::new(0.0, (3.0 * 2.5e-6 * 400.0f64).sqrt()).unwrap();
        let mut events = Vec::new();
        for e in standing_vehicle(150.0, 0.0, s_v, 9) {
            if let Event::Imu(s) = e {
                let mut other = s;
                other.source = ImuSource::DataflashImu1;
                other.time_us = s.time_us - 1;
                for f in &mut other.specific_force_body_mps2 {
                    *f += 0.2 + extra.sample(&mut rng);
                }
                events.push(Event::Imu(other));
            }
            events.push(e);
        }
        let mut det = RestDetector::new(RestCriteria::default());
        for e in &events {
            det.push(e);
        }
        assert_eq!(det.imu_source(), Some(ImuSource::DataflashImu0));
        let source = det.imu_source();
        let segments = det.finish();
        assert_eq!(segments.len(), 1, "{segments:?}");
        // Locked by the detector, and on its own (the first sample seen is IMU1's).
        for cal in [
            AtRestCalibrator::new(at_rest_config(Autopilot::Ardupilot), segments[0], false, "two")
                .with_imu_source(source),
            AtRestCalibrator::new(at_rest_config(Autopilot::Ardupilot), segments[0], false, "two"),
        ] {
            let mut cal = cal;
            for e in &events {
                cal.push(e);
            }
            let r = cal.finish().unwrap();
            assert_eq!(r.imu_source, Some(ImuSource::DataflashImu0));
            assert!((r.imu_rate_hz - 400.0).abs() < 0.1, "{}", r.imu_rate_hz);
            for (j, truth) in s_v.iter().enumerate() {
                let z = (r.s_v[j] - truth) / r.s_v_std[j];
                assert!(z.abs() < 3.0, "axis {j}: {} ± {} vs {truth}", r.s_v[j], r.s_v_std[j]);
            }
        }
    }

    /// A vehicle standing still, tilted, for `duration_s`: accelerometer (PSD `s_v`) and gyro
    /// (PSD `s_g`, plus Earth rate and a bias) white noise generated at 2 kHz, through
    /// ArduPilot's 2nd-order 20 Hz low-pass (bilinear, as INS_ACCEL_FILTER / INS_GYRO_FILTER),
    /// point-sampled at 100 Hz as RAW_IMU and DataFlash IMU records are; attitude at 50 Hz.
    fn filtered_standing_vehicle(duration_s: f64, s_v: [f64; 3], s_g: [f64; 3], seed: u64) -> Vec<Event> {
        let (fs, fc, rate) = (2000.0, 20.0, 100.0);
        let decim = (fs / rate) as usize;
        let (b, a) = crate::ingest::imu_filter::butterworth2_bilinear(fs, fc);
        let q = UnitQuaternion::from_euler_angles(0.02, -0.035, 1.1);
        let f_rest = q.inverse() * Vector3::new(0.0, 0.0, -crate::units::STANDARD_GRAVITY_MPS2);
        let w_rest = [4.1e-5, -2.0e-3, 3.3e-3]; // Earth rate plus a bias (rad/s)
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let noise: Vec<Normal<f64>> = s_v
            .iter()
            .chain(&s_g)
            .map(|s| Normal::new(0.0, (s * fs).sqrt()).unwrap())
            .collect();
        let mut state = [[0.0f64; 4]; 6]; // x1, x2, y1, y2 per channel
        let mut events = Vec::new();
        let n = (duration_s * fs) as u64 + 200;
        for k in 0..n {
            let mut y = [0.0; 6];
            for c in 0..6 {
                let x0 = noise[c].sample(&mut rng);
                let [x1, x2, y1, y2] = state[c];
                let y0 = b[0] * x0 + b[1] * x1 + b[2] * x2 - a[0] * y1 - a[1] * y2;
                state[c] = [x0, x1, y0, y1];
                y[c] = y0;
            }
            // 200 steps of warm-up, then every 20th step.
            if k < 200 || (k - 200) % decim as u64 != 0 {
                continue;
            }
            let i = (k - 200) / decim as u64;
            let t_us = 5_000_000 + i * 10_000;
            events.push(Event::Imu(ImuSample {
                time_us: t_us,
                source: ImuSource::DataflashImu0,
                specific_force_body_mps2: std::array::from_fn(|j| f_rest[j] + y[j]),
                angular_rate_body_radps: Some(std::array::from_fn(|j| w_rest[j] + y[3 + j])),
            }));
            if i.is_multiple_of(2) {
                events.push(Event::Attitude(AttitudeSample {
                    time_us: t_us,
                    q_body_to_ned: [q.w, q.i, q.j, q.k],
                }));
            }
        }
        events
    }

    #[test]
    #[allow(clippy::needless_range_loop)] // j indexes several per-axis arrays at once
    fn a_20_hz_filtered_100_hz_stream_gives_both_sensors_white_noise_within_three_sigma_once_corrected() {
        // Issue 20's measured defect: 20 Hz-filtered 100 Hz at rest read 0.89-0.93× the truth.
        // 600 s; S_v of 144-228 µg/√Hz parts, S_g 4e-8 rad²/s (0.69 °/√h).
        let s_v = [1e-6, 1.5e-6, 2.5e-6];
        let s_g = [4e-8, 6e-8, 3e-8];
        let mut z_raw = Vec::new();
        for seed in [11u64, 12] {
            let events = filtered_standing_vehicle(600.0, s_v, s_g, seed);
            let whole = Segment {
                start_us: 0,
                end_us: u64::MAX,
            };
            let mut cal = AtRestCalibrator::new(at_rest_config(Autopilot::Ardupilot), whole, true, "filtered");
            cal.push_param("INS_ACCEL_FILTER", 20.0);
            cal.push_param("INS_GYRO_FILTER", 20.0);
            for e in &events {
                cal.push(e);
            }
            let r = cal.finish().unwrap();
            let check = r.accel_filter.as_ref().unwrap();
            assert!(check.applied, "{check:?}");
            let c = check.interval_factor;
            let g = r.gyro.as_ref().unwrap();
            for j in 0..3 {
                let z = (r.s_v[j] - s_v[j]) / r.s_v_std[j];
                eprintln!(
                    "seed {seed} axis {j}: S_v {:.4}× truth ({z:+.2} σ, rel σ {:.3}), Allan {:.4}×; gyro {:.4}× ({:+.2} σ), Allan {:.4}×",
                    r.s_v[j] / s_v[j],
                    r.s_v_std[j] / r.s_v[j],
                    r.allan_s_v[j].unwrap() / s_v[j],
                    g.s_g[j] / s_g[j],
                    (g.s_g[j] - s_g[j]) / g.s_g_std[j],
                    g.allan_s_g[j].unwrap() / s_g[j],
                );
                assert!(
                    z.abs() < 3.0,
                    "seed {seed} axis {j}: {} ± {} vs {} ({z:.1} σ)",
                    r.s_v[j],
                    r.s_v_std[j],
                    s_v[j]
                );
                assert!(r.s_v_std[j] / r.s_v[j] <= 0.05);
                let allan = r.allan_s_v[j].unwrap();
                assert!(
                    (allan / s_v[j] - 1.0).abs() < 0.10,
                    "axis {j}: Allan {allan} vs {}",
                    s_v[j]
                );
                let zg = (g.s_g[j] - s_g[j]) / g.s_g_std[j];
                assert!(
                    zg.abs() < 3.0,
                    "seed {seed} gyro {j}: {} ± {} ({zg:.1} σ)",
                    g.s_g[j],
                    g.s_g_std[j]
                );
                assert!((g.allan_s_g[j].unwrap() / s_g[j] - 1.0).abs() < 0.10);
                // The uncorrected estimate, for the check that the test can fail.
                z_raw.push((r.s_v[j] * c - s_v[j]) / (r.s_v_std[j] * c));
            }
            // 600 s show no bias floor: reasons, not numbers.
            assert!(
                r.bias
                    .accel
                    .random_walk
                    .iter()
                    .all(|t| t.value.is_none() && t.reason.is_some())
            );
            let (axes, _) = r.allan_figure([None; 3]).unwrap();
            assert_eq!(axes.iter().filter(|a| a.gyro).count(), 3);
            let k = r.kalibr().to_yaml();
            assert!(
                k.contains("accelerometer_noise_density: ") && k.contains("gyroscope_noise_density: "),
                "{k}"
            );
        }
        let mean = z_raw.iter().sum::<f64>() / z_raw.len() as f64;
        eprintln!("uncorrected: mean z {mean:.2}, {z_raw:?}");
        assert!(
            mean < -1.5,
            "an estimator that ignored the filter would pass this test: mean z {mean}"
        );
    }

    #[test]
    fn a_moving_vehicle_has_no_at_rest_segment() {
        let mut det = RestDetector::new(RestCriteria::default());
        // 20 s still (too short after trimming for the 30 s minimum), then moving.
        for e in &standing_vehicle(20.0, 60.0, [1e-6; 3], 1) {
            det.push(e);
        }
        assert!(det.finish().is_empty());
    }
}
