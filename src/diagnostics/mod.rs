//! Diagnostics of every fit: do the data follow the model the estimate assumes? Online, bounded
//! memory, pure (no I/O).
//!
//! A [`StreamMonitor`] watches the streams (the IMU samples, the feedback times), a
//! [`FitMonitor`] what one estimator is fed and does (each epoch with its innovations);
//! [`diagnostics`] of the two are the tests a [`verdict::Verdict`] is built from, and a
//! recommendation is made only when all of them pass. [`Monitor`] holds one of each.
//!
//! - [`nis`]: normalised innovation squared per feedback component (position/velocity × N/E/D)
//!   against its chi-square interval.
//! - [`whiteness`]: autocorrelation of the normalised innovations over lags 1–10 and the
//!   Ljung–Box test.
//! - [`held_out`]: S_v frozen at a split, NIS on the rest.
//! - [`noise_floor`]: the accelerometer's high-band PSD from the IMU alone, as a white-equivalent
//!   S_v beside the estimate.
//! - [`clock`]: the IMU's sample count on the feedback clock against its own timestamps.
//! - [`imu_sampling`]: the IMU rate against the accelerometer's low-pass cutoff (aliasing).
//! - [`selection`]: which data count (in air, `--from/--to`, attitude limits).
//! - [`balance`]: measured feedback noise beside the EKF's configured measurement noise.
//! - [`effects`]: which real-feedback effects the data show (likelihood ratio, Wald).
//! - [`verdict`]: the verdict, its reasons and the per-axis report.
//! - [`stats`]: the chi-square distribution and Šidák's correction.
//!
//! **Sizing.** The statistical tests share one family-wise false-refusal probability
//! ([`DiagnosticsConfig::family_alpha`], 0.5 % per flight) by Šidák's correction over the number
//! of tests actually run. The level is half the 1 % aim because the tests' distributions
//! are asymptotic: at a nominal 1 % the exact generator of `tests/diagnostics.rs` refused 8 of 600
//! good flights (1.3 %), at 0.5 % it refused 3 of 600.
//!
//! **Burn-in by information, not by count.** The epochs before the estimator has converged by
//! its own measure are not tested: its innovations there follow the moving estimate, not the
//! data. Testing starts at the first epoch (after at least
//! [`DiagnosticsConfig::min_burn_in_epochs`]) at which the axis with the largest Ŝ_v (the one
//! that sets the EKF parameter) has a relative standard error at most
//! [`DiagnosticsConfig::burn_in_rel_std`] (50 %): 30 s of 10 Hz GPS and 2 minutes of 2 Hz GPS
//! are then both tested on what they hold, where a fixed count of 300 epochs refused every
//! flight with fewer.

pub mod balance;
pub mod clock;
pub mod effects;
pub mod gps_delay;
pub mod held_out;
pub mod imu_sampling;
pub mod nis;
pub mod noise_floor;
pub mod selection;
pub mod stats;
pub mod verdict;
pub mod whiteness;

use std::collections::BTreeMap;

use nalgebra::SVector;
use serde::Serialize;

use crate::estimators::VrwEstimator;
use crate::ingest::event::{FeedbackSource, ImuSample, ImuSource};
use crate::model::{Interval, Observation, POS, STATES_PER_AXIS, VEL};
use balance::{BalanceRow, NoiseSums};
use clock::{ClockCheck, ClockResult};
use held_out::{HeldOut, HeldOutResult};
use imu_sampling::{CutoffOrigin, ImuSamplingCheck};
use nis::{NisAccumulator, NisResult};
use noise_floor::{NoiseFloor, NoiseFloorResult};
use selection::SelectionReport;
use whiteness::{Autocorrelation, MAX_LAG, WhitenessResult};

/// One feedback component: what a measurement row measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Component {
    /// Position north.
    PosN,
    /// Position east.
    PosE,
    /// Position down.
    PosD,
    /// Velocity north.
    VelN,
    /// Velocity east.
    VelE,
    /// Velocity down.
    VelD,
}

impl Component {
    /// Number of components.
    pub const COUNT: usize = 6;
    /// Every component, in report order.
    pub const ALL: [Component; 6] = [
        Component::PosN,
        Component::PosE,
        Component::PosD,
        Component::VelN,
        Component::VelE,
        Component::VelD,
    ];

    /// The component a row measuring state `index` of the kinematic model belongs to.
    pub fn of_state(index: usize) -> Option<Self> {
        let axis = index / STATES_PER_AXIS;
        let pos = match index % STATES_PER_AXIS {
            POS => true,
            VEL => false,
            _ => return None,
        };
        let all = if pos { &Self::ALL[..3] } else { &Self::ALL[3..] };
        all.get(axis).copied()
    }

    /// "position north", ...
    pub fn describe(self) -> &'static str {
        match self {
            Component::PosN => "position north",
            Component::PosE => "position east",
            Component::PosD => "position down",
            Component::VelN => "velocity north",
            Component::VelE => "velocity east",
            Component::VelD => "velocity down",
        }
    }
}

/// What the diagnostics test and how strictly.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DiagnosticsConfig {
    /// Probability that a flight following the model is refused by the statistical tests
    /// together (Šidák over the tests run).
    pub family_alpha: f64,
    /// Testing starts once the largest axis' relative standard error of Ŝ_v is at most this
    /// (the estimator has converged by its own measure).
    pub burn_in_rel_std: f64,
    /// ... and not before this many epochs (a first estimate's σ can be small by chance).
    pub min_burn_in_epochs: u64,
    /// Lags of the whiteness test (≤ [`MAX_LAG`]).
    pub lags: usize,
    /// Largest Ŝ_v / noise floor accepted.
    pub max_floor_ratio: f64,
    /// Largest relative standard error of the EKF parameter √(S/dt) accepted for a
    /// recommendation ([`crate::params::uncertainty`]): by default
    /// [`crate::params::uncertainty::MAX_TRUSTED_PARAM_REL_STD`].
    pub max_param_rel_std: f64,
    /// Above this relative standard error an axis is reported with a multiplicative interval.
    pub log_interval_above: f64,
    /// Accelerometer low-pass cutoff when the vehicle does not report it (Hz).
    pub accel_filter_hz: f64,
    /// Its order.
    pub accel_filter_order: u32,
}

impl Default for DiagnosticsConfig {
    fn default() -> Self {
        Self {
            family_alpha: 0.005,
            burn_in_rel_std: 0.5,
            min_burn_in_epochs: 10,
            lags: MAX_LAG,
            max_floor_ratio: 30.0,
            max_param_rel_std: crate::params::uncertainty::MAX_TRUSTED_PARAM_REL_STD,
            log_interval_above: 0.30,
            // ArduCopter's INS_ACCEL_FILTER default (2nd order).
            accel_filter_hz: 20.0,
            accel_filter_order: 2,
        }
    }
}

/// Vehicle parameters that name the accelerometer filter cutoff (Hz): ArduPilot, PX4.
pub const ACCEL_FILTER_PARAMS: [&str; 2] = ["INS_ACCEL_FILTER", "IMU_ACCEL_CUTOFF"];

/// Everything the diagnostics measured, as the summary prints it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Diagnostics {
    /// Epochs the estimator processed.
    pub epochs: u64,
    /// The epoch from which the fit is tested (the estimator converged there); `None` while it
    /// has not converged.
    pub burn_in_epochs: Option<u64>,
    /// The relative standard error of the largest axis that ends the burn-in.
    pub burn_in_rel_std: f64,
    /// Before the burn-in ended: the largest axis' relative standard error at the last epoch.
    pub converging_rel_std: Option<f64>,
    /// The family-wise false-refusal probability of the statistical tests.
    pub family_alpha: f64,
    /// Statistical tests run.
    pub tests: usize,
    /// Level of each (Šidák).
    pub per_test_alpha: f64,
    /// NIS per component.
    pub nis: BTreeMap<Component, NisResult>,
    /// Whiteness per component.
    pub whiteness: BTreeMap<Component, WhitenessResult>,
    /// The held-out check.
    pub held_out: Option<HeldOutResult>,
    /// The high-band noise floor.
    pub noise_floor: Option<NoiseFloorResult>,
    /// Ŝ_v / floor per body axis.
    pub floor_ratio: Option<[f64; 3]>,
    /// The IMU-sampling check.
    pub imu_sampling: Option<ImuSamplingCheck>,
    /// The clock-rate check.
    pub clock: Option<ClockResult>,
    /// Measured feedback noise against the EKF's settings.
    pub ekf_balance: Vec<BalanceRow>,
    /// Which data counted (filled in by the caller that ran the selector).
    pub selection: Option<SelectionReport>,
}

/// The diagnostics of one estimator's fit: what it was fed epoch by epoch and the innovations it
/// produced (NIS, whiteness, measured noise, held-out check). One per estimator chain: with the
/// latency estimated ([`crate::pipeline::latency`]) every chain that may be reported has its own.
#[derive(Debug)]
pub struct FitMonitor<const N: usize, const A: usize> {
    config: DiagnosticsConfig,
    epochs: u64,
    /// The epoch at which the burn-in ended.
    burned_in_at: Option<u64>,
    /// The largest axis' relative σ at the last epoch of the burn-in.
    converging_rel_std: Option<f64>,
    nis: [NisAccumulator; Component::COUNT],
    white: [Autocorrelation; Component::COUNT],
    noise: [NoiseSums; Component::COUNT],
    held_out: HeldOut<N, A>,
    /// Σ (s − r)/s per component over the tested epochs: the share of the innovation variance
    /// that the state's uncertainty (driven by S_v) makes up.
    state_share: [f64; Component::COUNT],
    /// Σ σ_ln² and the count of the largest axis' relative σ, sampled every
    /// [`SIGMA_SAMPLE_EPOCHS`] tested epochs.
    sigma_ln2: (f64, u64),
}

/// Tested epochs between two samples of the estimate's relative σ for the NIS interval.
const SIGMA_SAMPLE_EPOCHS: u64 = 10;

impl<const N: usize, const A: usize> FitMonitor<N, A> {
    /// Diagnostics for an estimator started with `prior_std` (the held-out filter uses it).
    pub fn new(config: DiagnosticsConfig, prior_std: SVector<f64, N>) -> Self {
        Self {
            config,
            epochs: 0,
            burned_in_at: None,
            converging_rel_std: None,
            nis: Default::default(),
            white: Default::default(),
            noise: Default::default(),
            held_out: HeldOut::new(prior_std),
            state_share: [0.0; Component::COUNT],
            sigma_ln2: (0.0, 0),
        }
    }

    /// The epoch from which the fit is tested, once the estimator has converged.
    pub fn burned_in_at(&self) -> Option<u64> {
        self.burned_in_at
    }

    /// Ends the burn-in at this epoch when the estimator has converged by its own measure: the
    /// axis with the largest Ŝ_v at most [`DiagnosticsConfig::burn_in_rel_std`] (a NaN or
    /// infinite σ has not).
    fn check_burn_in(&mut self, estimator: &dyn VrwEstimator<N, A>) {
        let s_v = estimator.s_v();
        let Some(largest) = s_v.iter().max_by(|a, b| a.s_v_m2s3.total_cmp(&b.s_v_m2s3)) else {
            return;
        };
        let rel = largest.std_m2s3 / largest.s_v_m2s3;
        self.converging_rel_std = Some(rel);
        if self.epochs >= self.config.min_burn_in_epochs && rel <= self.config.burn_in_rel_std {
            self.burned_in_at = Some(self.epochs);
            self.sigma_ln2 = (rel * rel, 1);
            // The held-out split comes after twice the burn-in, as the fit needs data too.
            self.held_out.start(2 * self.epochs);
        }
    }

    /// Epochs seen.
    pub fn epochs(&self) -> u64 {
        self.epochs
    }

    /// One epoch `estimator` accepted: the interval and feedback it got; its innovations and
    /// (at the held-out checkpoints) its estimate and a frozen copy are read from it.
    pub fn epoch(
        &mut self,
        interval: Option<&Interval<N, A>>,
        obs: &Observation<N>,
        estimator: &dyn VrwEstimator<N, A>,
    ) {
        self.epochs += 1;
        self.held_out
            .step_with_model(interval, obs, || estimator.s_v(), || estimator.frozen_copy());
        if self.burned_in_at.is_none() {
            self.check_burn_in(estimator);
            return;
        }
        if let Some(b) = self.burned_in_at
            && (self.epochs - b).is_multiple_of(SIGMA_SAMPLE_EPOCHS)
            && let Some(e) = estimator.s_v().iter().max_by(|a, b| a.s_v_m2s3.total_cmp(&b.s_v_m2s3))
            && let rel = e.std_m2s3 / e.s_v_m2s3
            && rel.is_finite()
        {
            self.sigma_ln2.0 += rel * rel;
            self.sigma_ln2.1 += 1;
        }
        let innovations = estimator.innovations();
        for row in innovations {
            let Some(c) = row.state.and_then(Component::of_state) else {
                continue;
            };
            let (e, s) = (row.innovation.e, row.innovation.s);
            self.nis[c as usize].push(e, s);
            self.white[c as usize].push(e / s.sqrt());
            self.noise[c as usize].push(e, s, row.r);
            self.state_share[c as usize] += (s - row.r) / s;
        }
    }

    /// The variance the estimate's own uncertainty adds to component `c`'s mean NIS: a relative
    /// error ε of Ŝ_v moves it by ≈ −c·ε, c the mean state share of the innovation variance, and
    /// ε changes slowly, so (c·σ_ln)² with σ_ln the RMS relative σ over the tested epochs (as
    /// the held-out check does for its frozen value). Without it short flights, whose estimate
    /// is still ±15–25 %, were refused by the NIS 4 % of the time at a 0.5 % level.
    fn estimate_variance_term(&self, c: Component) -> f64 {
        let n = self.nis[c as usize].samples();
        let (sum, count) = self.sigma_ln2;
        if n == 0 || count == 0 {
            return 0.0;
        }
        let share = self.state_share[c as usize] / n as f64;
        share * share * sum / count as f64
    }

    /// The chain of epochs broke (the estimator restarts its state).
    pub fn restart(&mut self) {
        self.held_out.restart();
        for w in &mut self.white {
            w.break_sequence();
        }
    }
}

/// The diagnostics of the streams themselves, whatever the estimator does: the IMU samples of
/// each source (noise floor, clock) and the feedback times.
#[derive(Debug, Default)]
pub struct StreamMonitor {
    /// Noise floor and clock check per IMU source (indexed as [`ImuSource::ALL`]): the
    /// assembler picks the source, the report uses its stream.
    imu: [Option<Box<ImuStream>>; ImuSource::ALL.len()],
    /// Rank of the best feedback source seen; only it drives the clock check.
    feedback_rank: Option<usize>,
}

#[derive(Debug, Default)]
struct ImuStream {
    floor: NoiseFloor,
    clock: ClockCheck,
}

impl StreamMonitor {
    /// One IMU sample (any source; each is kept apart).
    pub fn imu(&mut self, sample: &ImuSample) {
        let Some(i) = ImuSource::ALL.iter().position(|s| *s == sample.source) else {
            return;
        };
        let stream = self.imu[i].get_or_insert_with(Default::default);
        stream.floor.push(sample.time_us, sample.specific_force_body_mps2);
        stream.clock.imu(sample.time_us);
    }

    /// One feedback sample at its own time. Only the best-ranked source seen drives the clock
    /// check; a better one starts it again.
    pub fn feedback(&mut self, source: FeedbackSource, time_us: u64) {
        let rank = source.rank();
        match self.feedback_rank {
            Some(best) if rank > best => return,
            Some(best) if rank < best => {
                for stream in self.imu.iter_mut().flatten() {
                    stream.clock = ClockCheck::default();
                }
            }
            _ => {}
        }
        self.feedback_rank = Some(rank);
        for stream in self.imu.iter_mut().flatten() {
            stream.clock.feedback(time_us);
        }
    }
}

/// The diagnostics now, of the fit `fit` on the streams `streams`, with the vehicle's
/// parameters, the estimate per body axis and the IMU source the estimator used.
pub fn diagnostics<const N: usize, const A: usize>(
    fit: &FitMonitor<N, A>,
    streams: &StreamMonitor,
    params: &BTreeMap<String, f64>,
    s_v_m2s3: Option<[f64; 3]>,
    imu_source: Option<ImuSource>,
) -> Diagnostics {
    let config = &fit.config;
    let stream = imu_source
        .and_then(|src| ImuSource::ALL.iter().position(|s| *s == src))
        .and_then(|i| streams.imu[i].as_deref());
    // The whiteness test is sized for the record: at most one lag per 5 innovations (the
    // Ljung–Box statistic's χ² approximation needs n ≫ h), so a short flight is tested on the
    // lags it can support instead of not at all.
    let max_lags = config.lags.clamp(1, MAX_LAG);
    let lags_of = |c: Component| -> usize {
        let n = fit.white[c as usize].samples() as usize;
        (n / whiteness::SAMPLES_PER_LAG).clamp(1, max_lags)
    };
    let sum_r2 = |c: Component| fit.white[c as usize].sum_r2(lags_of(c));
    // Count the tests first: Šidák needs their number.
    let nis_comps: Vec<Component> = Component::ALL
        .into_iter()
        .filter(|c| fit.nis[*c as usize].samples() > 0)
        .collect();
    let white_comps: Vec<Component> = Component::ALL
        .into_iter()
        .filter(|c| fit.white[*c as usize].result(lags_of(*c), 0.5).is_some())
        .collect();
    let held_out_tests = fit.held_out.result(0.5, sum_r2).map_or(0, |h| h.nis.len());
    let tests = nis_comps.len() + white_comps.len() + held_out_tests;
    let alpha = stats::sidak_alpha(config.family_alpha, tests);

    let (cutoff_hz, origin) = ACCEL_FILTER_PARAMS
        .iter()
        .find_map(|name| {
            params
                .get(*name)
                .map(|v| (*v, CutoffOrigin::VehicleParam(name.to_string())))
        })
        .unwrap_or((config.accel_filter_hz, CutoffOrigin::Configured));
    // ArduPilot: INS_ACCEL_FILTER = 0 disables the filter.
    let cutoff_hz = if cutoff_hz > 0.0 { cutoff_hz } else { f64::INFINITY };
    let order = config.accel_filter_order;
    let noise_floor = stream.and_then(|s| s.floor.result(cutoff_hz, order));
    let floor_ratio = match (&noise_floor, s_v_m2s3) {
        (Some(f), Some(s)) => Some(std::array::from_fn(|a| s[a] / f.s_v_floor_m2s3[a])),
        _ => None,
    };
    // From the measured rate and the cutoff alone: a stream too slow for the spectrum's band is
    // exactly the one this check must not lose.
    let imu_sampling = stream
        .and_then(|s| s.floor.sample_rate_hz())
        .map(|rate_hz| ImuSamplingCheck::new(rate_hz, cutoff_hz, order, origin));
    Diagnostics {
        epochs: fit.epochs,
        burn_in_epochs: fit.burned_in_at,
        burn_in_rel_std: config.burn_in_rel_std,
        converging_rel_std: fit.burned_in_at.is_none().then_some(fit.converging_rel_std).flatten(),
        family_alpha: config.family_alpha,
        tests,
        per_test_alpha: alpha,
        nis: nis_comps
            .iter()
            .filter_map(|&c| {
                fit.nis[c as usize]
                    .result_with_extra_variance(sum_r2(c), fit.estimate_variance_term(c), alpha)
                    .map(|r| (c, r))
            })
            .collect(),
        whiteness: white_comps
            .iter()
            .filter_map(|&c| fit.white[c as usize].result(lags_of(c), alpha).map(|r| (c, r)))
            .collect(),
        held_out: fit.held_out.result(alpha, sum_r2),
        noise_floor,
        floor_ratio,
        imu_sampling,
        clock: stream.and_then(|s| s.clock.result()),
        ekf_balance: balance::balance(&fit.noise, params),
        selection: None,
    }
}

/// A [`FitMonitor`] and a [`StreamMonitor`] together: the diagnostics of one estimator run on
/// its own streams (tests, and any caller with a single estimator).
#[derive(Debug)]
pub struct Monitor<const N: usize, const A: usize> {
    /// The fit.
    pub fit: FitMonitor<N, A>,
    /// The streams.
    pub streams: StreamMonitor,
}

impl<const N: usize, const A: usize> Monitor<N, A> {
    /// Diagnostics for an estimator started with `prior_std` (the held-out filter uses it).
    pub fn new(config: DiagnosticsConfig, prior_std: SVector<f64, N>) -> Self {
        Self {
            fit: FitMonitor::new(config, prior_std),
            streams: StreamMonitor::default(),
        }
    }

    /// One IMU sample (see [`StreamMonitor::imu`]).
    pub fn imu(&mut self, sample: &ImuSample) {
        self.streams.imu(sample);
    }

    /// One feedback sample (see [`StreamMonitor::feedback`]).
    pub fn feedback(&mut self, source: FeedbackSource, time_us: u64) {
        self.streams.feedback(source, time_us);
    }

    /// One epoch (see [`FitMonitor::epoch`]).
    pub fn epoch(
        &mut self,
        interval: Option<&Interval<N, A>>,
        obs: &Observation<N>,
        estimator: &dyn VrwEstimator<N, A>,
    ) {
        self.fit.epoch(interval, obs, estimator);
    }

    /// The chain of epochs broke (see [`FitMonitor::restart`]).
    pub fn restart(&mut self) {
        self.fit.restart();
    }

    /// The diagnostics now (see [`diagnostics`]).
    pub fn diagnostics(
        &self,
        params: &BTreeMap<String, f64>,
        s_v_m2s3: Option<[f64; 3]>,
        imu_source: Option<ImuSource>,
    ) -> Diagnostics {
        diagnostics(&self.fit, &self.streams, params, s_v_m2s3, imu_source)
    }
}

#[cfg(test)]
pub(crate) use crate::ingest::imu_filter::butterworth2_bilinear;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn components_follow_the_state_layout() {
        assert_eq!(Component::of_state(POS), Some(Component::PosN));
        assert_eq!(Component::of_state(STATES_PER_AXIS + VEL), Some(Component::VelE));
        assert_eq!(Component::of_state(2 * STATES_PER_AXIS + POS), Some(Component::PosD));
        assert_eq!(Component::of_state(crate::model::BIAS), None);
        assert_eq!(Component::of_state(3 * STATES_PER_AXIS), None);
        assert_eq!(serde_json::to_string(&Component::VelD).unwrap(), "\"vel_d\"");
    }
}
