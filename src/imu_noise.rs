//! The rest of the IMU noise model at rest, beside the accelerometer's white noise
//! ([`crate::at_rest`]): the low-pass a telemetry stream is behind and its correction, the
//! gyro's white noise (angle random walk), both sensors' bias instability and rate random walk,
//! the EKF noise parameters they imply, and Kalibr's `imu.yaml`.
//!
//! **Filtered streams.** ArduPilot's RAW_IMU / SCALED_IMU and its DataFlash IMU records carry
//! the accelerometer behind INS_ACCEL_FILTER and the gyro behind INS_GYRO_FILTER (2nd-order
//! low-passes, 20 Hz by default on copters), point-sampled. A sum of n such samples has the
//! variance c(n)·S·n·dt, c from the filter's autocovariance ([`crate::ingest::imu_filter`]):
//! 0.95 at 10 samples of 100 Hz behind 20 Hz, which is why the zero-velocity estimate of a
//! 0.1 s interval read 0.89-0.96× the truth. The correction divides the filtered part by c
//! (the messages' rounding is added after the filter and is white: it is not divided), and
//! each Allan point by g(m) the same way. PX4's HIGHRES_IMU and `sensor_combined` are integral
//! averages over each sample's own interval (no low-pass: their sums are the sensor's), so
//! IMU_ACCEL_CUTOFF / IMU_GYRO_CUTOFF are not applied to them by default.
//!
//! A parameter can disagree with the stream (a simulator that advertises INS_ACCEL_FILTER = 20
//! and sends white samples): the samples' own lag-1 autocorrelation (0 for white samples, 0.58
//! for 100 Hz behind 20 Hz) decides whether the filter is there ([`check_filter`]), and the
//! summary says which.
//!
//! **Bias terms** (IEEE Std 952-1997 annex C; Kalibr's and allan_variance_ros's conventions):
//! bias instability B = σ_min / 0.664 at the τ of the Allan minimum, only when the minimum is
//! inside the curve and significantly above the white-noise line; rate random walk K = σ(τ)·√(3/τ)
//! on the +1/2 slope (σ at τ = 3 s on that line), only when the longest τ show it. Otherwise a
//! reason says how long a record would be needed. Uncertainties from the number of independent
//! clusters T/τ at the τ read ([`bias_terms`]).

use crate::allan::{self, AllanPoint, WhiteNoiseFit};
use crate::ingest::imu_filter;

/// The Allan minimum / B ratio of flicker noise (IEEE Std 952-1997, C.1.3: σ_min = 0.664 B).
pub const FLICKER_FLOOR_FACTOR: f64 = 0.664;
/// Standard errors by which an Allan minimum must exceed the white-noise line to count as a
/// bias-instability floor rather than the scatter of a white curve's longest τ.
pub const FLOOR_SIGMAS: f64 = 3.0;
/// Range of local slopes taken as the rate-random-walk +1/2 line.
pub const RANDOM_WALK_SLOPE: (f64, f64) = (0.3, 0.8);

/// A low-pass a stream is said to be behind, and where that came from.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct FilterModel {
    /// Cutoff (Hz); ≤ 0: off.
    pub cutoff_hz: f64,
    /// Order (2 for ArduPilot's and PX4's LowPassFilter2p).
    pub order: u32,
    /// The parameter it came from (INS_ACCEL_FILTER ...), or "default" / "config".
    pub origin: String,
}

/// What the stream's own samples say about the filter, and the correction applied.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct FilterCheck {
    /// The model checked.
    pub model: FilterModel,
    /// Lag-1 autocorrelation of the samples the model predicts (0 for white samples).
    pub lag1_expected: f64,
    /// Lag-1 autocorrelation measured per axis (1 s blocks, each demeaned).
    pub lag1_measured: [f64; 3],
    /// The correction was applied (the samples show the filter).
    pub applied: bool,
    /// c(n) of the estimator's interval (1 when not applied).
    pub interval_factor: f64,
    /// One line for the summary.
    pub note: String,
}

/// Lag-1 autocorrelation of `y`, each block of `block` samples demeaned on its own (a drifting
/// bias or gravity's projection must not pass for correlation). White samples give −1/block.
pub fn measured_lag1(y: &[f64], block: usize) -> f64 {
    let block = block.max(4);
    let (mut num, mut den) = (0.0, 0.0);
    for chunk in y.chunks_exact(block) {
        let mean = chunk.iter().sum::<f64>() / block as f64;
        for w in chunk.windows(2) {
            num += (w[0] - mean) * (w[1] - mean);
        }
        den += chunk.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>();
    }
    if den > 0.0 { num / den } else { 0.0 }
}

/// Checks `model` against the samples (`samples[j]` per axis at `rate_hz`) and gives the
/// interval-sum factor for `interval_samples` samples per estimator interval. The filter counts
/// as present when the mean measured lag-1 autocorrelation is nearer the model's than 0.
pub fn check_filter(
    model: &FilterModel,
    samples: &[Vec<f64>; 3],
    rate_hz: f64,
    interval_samples: usize,
) -> FilterCheck {
    let block = rate_hz.round().max(4.0) as usize;
    let lag1_measured: [f64; 3] = std::array::from_fn(|j| measured_lag1(&samples[j], block));
    let expected = imu_filter::lag1_correlation(rate_hz, model.cutoff_hz, model.order);
    let mean = lag1_measured.iter().sum::<f64>() / 3.0;
    let (applied, lag1_expected) = match expected {
        Some(e) if !imu_filter::is_off(model.cutoff_hz) => (mean > 0.5 * e, e),
        Some(e) => (false, e),
        None => (false, f64::NAN),
    };
    let interval_factor = if applied {
        imu_filter::interval_sum_factor(interval_samples, rate_hz, model.cutoff_hz, model.order).unwrap_or(1.0)
    } else {
        1.0
    };
    let what = format!("{} {} Hz (order {})", model.origin, model.cutoff_hz, model.order);
    let note = if expected.is_none() {
        format!("{what}: no autocovariance model for this order, not corrected")
    } else if imu_filter::is_off(model.cutoff_hz) {
        format!("{what}: filter off, nothing to correct")
    } else if applied {
        format!(
            "{what}: the samples agree (lag-1 autocorrelation {mean:.2}, model {lag1_expected:.2}); corrected \
             (a {interval_samples}-sample sum carries {interval_factor:.3} of the unfiltered variance)"
        )
    } else {
        format!(
            "{what}: the samples do not show it (lag-1 autocorrelation {mean:.2}, the filter would give \
             {lag1_expected:.2}): taken as unfiltered, not corrected"
        )
    };
    FilterCheck {
        model: model.clone(),
        lag1_expected,
        lag1_measured,
        applied,
        interval_factor,
        note,
    }
}

/// The sensor's white-noise PSD from one measured through the filter: the filtered part
/// (`measured − quantisation`) divided by `factor`, the white rounding term added back; its
/// standard error scaled alike.
pub fn correct_white(measured: f64, std: f64, quantisation: f64, factor: f64) -> (f64, f64) {
    let f = if factor > 0.0 && factor.is_finite() {
        factor
    } else {
        1.0
    };
    ((measured - quantisation) / f + quantisation, std / f)
}

/// The Allan points with the filter's g(m) taken out of the filtered part of each variance (the
/// white rounding term, `quantisation`·1/τ, is kept); unchanged when the filter is not applied.
pub fn correct_allan(
    points: &[AllanPoint],
    rate_hz: f64,
    check: Option<&FilterCheck>,
    quantisation: f64,
) -> Vec<AllanPoint> {
    let Some(check) = check.filter(|c| c.applied) else {
        return points.to_vec();
    };
    points
        .iter()
        .map(|p| {
            let g = imu_filter::allan_variance_factor(p.m, rate_hz, check.model.cutoff_hz, check.model.order)
                .unwrap_or(1.0);
            let q = quantisation / p.tau_s;
            let avar = ((p.adev * p.adev - q) / g + q).max(0.0);
            AllanPoint {
                adev: avar.sqrt(),
                ..*p
            }
        })
        .collect()
}

/// The white-noise PSD of a rate series at rest (the gyro: rad/s samples) under a zero-rate
/// model: the true rate is constant (Earth's rotation and the bias) over each block of
/// `block_intervals` intervals of `interval_samples` samples, the noise white. The interval sums
/// (angle increments) have their block mean removed; S = Σ residual² / (T·dof). Returns
/// (S, its standard error √(2/dof)·S) in (unit²·s), or `None` with too little data.
///
/// Neighbouring intervals of a filtered stream correlate slightly (2-3 % at 10 samples behind
/// 20 Hz), which changes the standard error by the square of that: left out.
pub fn zero_rate_white_noise(
    samples: &[f64],
    rate_hz: f64,
    interval_samples: usize,
    block_intervals: usize,
) -> Option<(f64, f64)> {
    let n = interval_samples.max(1);
    let dt = 1.0 / rate_hz;
    let t = n as f64 * dt;
    let sums: Vec<f64> = samples.chunks_exact(n).map(|c| c.iter().sum::<f64>() * dt).collect();
    let b = block_intervals.max(2);
    let (mut ss, mut dof) = (0.0, 0usize);
    for block in sums.chunks(b).filter(|c| c.len() >= 2) {
        let mean = block.iter().sum::<f64>() / block.len() as f64;
        ss += block.iter().map(|d| (d - mean) * (d - mean)).sum::<f64>();
        dof += block.len() - 1;
    }
    (dof >= 10 && ss.is_finite()).then(|| {
        let s = ss / (t * dof as f64);
        (s, s * (2.0 / dof as f64).sqrt())
    })
}

/// One bias term of one axis: a value with its standard error and τ, or why there is none.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct BiasTerm {
    /// Bias instability B (m/s² or rad/s) or rate random walk K (m/s³/√Hz or rad/s²/√Hz).
    pub value: Option<f64>,
    /// Its standard error (same unit), from the degrees of freedom of the Allan points used.
    pub std: Option<f64>,
    /// τ of the Allan minimum (bias instability) or the first τ of the +1/2 line (s).
    pub tau_s: Option<f64>,
    /// Why there is no value: what the record shows and how long one would have to be.
    pub reason: Option<String>,
}

impl BiasTerm {
    fn missing(reason: String) -> Self {
        BiasTerm {
            value: None,
            std: None,
            tau_s: None,
            reason: Some(reason),
        }
    }
}

/// The two bias terms of one sensor, per body axis.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct BiasTerms {
    /// Bias instability per axis (the Allan minimum / 0.664).
    pub instability: [BiasTerm; 3],
    /// Rate random walk per axis (Kalibr's `*_random_walk`).
    pub random_walk: [BiasTerm; 3],
}

/// Both sensors' bias terms.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Bias {
    /// Accelerometer: B in m/s², K in m/s³/√Hz.
    pub accel: BiasTerms,
    /// Gyro: B in rad/s, K in rad/s²/√Hz; `None` without gyro samples.
    pub gyro: Option<BiasTerms>,
}

/// Bias instability and rate random walk from one (corrected) Allan curve of a `record_s` long
/// record, with the white-noise line `white` that the curve must leave. Their standard errors
/// count independent clusters, 1/√(T/τ) relative at the τ read (the white-noise edf of the
/// points would understate them: measured on white noise plus a bias random walk, 5.6 h, four
/// seeds, K scattered by 26 % against 1/√(T/τ) = 20 %).
pub fn bias_terms(points: &[AllanPoint], white: Option<&WhiteNoiseFit>, record_s: f64) -> (BiasTerm, BiasTerm) {
    let Some(last) = points.last() else {
        let why = "no Allan curve".to_string();
        return (BiasTerm::missing(why.clone()), BiasTerm::missing(why));
    };
    let tau_last = last.tau_s;
    let rel = |p: &AllanPoint| 1.0 / (2.0 * p.edf).sqrt();
    let clusters_rel = |tau: f64| 1.0 / (record_s / tau).max(1.0).sqrt();
    let (i_min, p_min) = points
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.adev.total_cmp(&b.1.adev))
        .expect("points is not empty");
    // Something other than white noise must show: a point after the minimum significantly above
    // the white line (a minimum at the long end of a white curve is its scatter).
    let above_white = white.is_none_or(|w| {
        points[i_min..]
            .iter()
            .any(|p| p.adev > w.n_mps_per_rts / p.tau_s.sqrt() * (1.0 + FLOOR_SIGMAS * rel(p)))
    });
    // The floor lies beyond τ_last: to show it inside a curve (octave τ up to a quarter of the
    // record, a later point after it) the record must be 16 × τ_last at least.
    let need_floor_s = 16.0 * tau_last;
    let instability = if i_min + 1 == points.len() {
        BiasTerm::missing(format!(
            "the Allan deviation still falls at its longest τ ({tau_last:.0} s): no bias-instability floor in \
             this record; a record of at least {} is needed to show it",
            length(need_floor_s)
        ))
    } else if !above_white {
        BiasTerm::missing(format!(
            "the Allan curve stays within {FLOOR_SIGMAS} σ of the white-noise line up to its longest τ \
             ({tau_last:.0} s): no bias-instability floor in this record; a record of at least {} \
             is needed",
            length(need_floor_s)
        ))
    } else {
        let b = p_min.adev / FLICKER_FLOOR_FACTOR;
        BiasTerm {
            value: Some(b),
            std: Some(b * clusters_rel(p_min.tau_s)),
            tau_s: Some(p_min.tau_s),
            reason: None,
        }
    };
    // The +1/2 line: the longest run of consecutive local slopes in RANDOM_WALK_SLOPE after
    // the minimum (ties: the later run), whose last point rises significantly above it. The
    // longest τ have few clusters, so a run need not reach the last point.
    let slopes: Vec<f64> = points
        .windows(2)
        .map(|w| (w[1].adev / w[0].adev).ln() / (w[1].tau_s / w[0].tau_s).ln())
        .collect();
    let in_range = |s: f64| (RANDOM_WALK_SLOPE.0..=RANDOM_WALK_SLOPE.1).contains(&s);
    let mut run: Option<(usize, usize)> = None; // points a..=b
    let mut a = i_min;
    while a < slopes.len() {
        if !in_range(slopes[a]) {
            a += 1;
            continue;
        }
        let mut b = a;
        while b < slopes.len() && in_range(slopes[b]) {
            b += 1;
        }
        if run.is_none_or(|(ra, rb)| b - a >= rb - ra) {
            run = Some((a, b));
        }
        a = b;
    }
    let run = run.filter(|&(_, b)| points[b].adev > p_min.adev * (1.0 + FLOOR_SIGMAS * rel(&points[b])));
    // Beyond the floor and then two octaves of +1/2 slope, with τ up to a quarter of the record:
    // at least 32 τ_min, and never less than four times this record when it showed none.
    let need_rw_s = if instability.value.is_some() {
        (32.0 * p_min.tau_s).max(16.0 * tau_last)
    } else {
        64.0 * tau_last
    };
    let random_walk = if let (Some((first, last_used)), Some(_)) = (run, instability.value) {
        let used = &points[first..=last_used];
        let (mut wsum, mut lsum) = (0.0, 0.0);
        for p in used {
            wsum += p.edf;
            lsum += p.edf * (p.adev * (3.0 / p.tau_s).sqrt()).ln();
        }
        let k = (lsum / wsum).exp();
        BiasTerm {
            value: Some(k),
            std: Some(k * clusters_rel(used[0].tau_s)),
            tau_s: Some(used[0].tau_s),
            reason: None,
        }
    } else {
        BiasTerm::missing(format!(
            "no +1/2 slope by the longest τ ({tau_last:.0} s): the rate random walk shows beyond the bias \
             floor; a record of at least {} is needed",
            length(need_rw_s)
        ))
    };
    (instability, random_walk)
}

/// A record length for a reason: seconds, and hours from a tenth of one.
fn length(s: f64) -> String {
    if s >= 360.0 {
        format!("{s:.0} s ({:.1} h)", s / 3600.0)
    } else {
        format!("{s:.0} s")
    }
}

/// Bias terms per axis from three (corrected) curves of a `record_s` long record and their
/// white-noise lines.
pub fn bias_terms_3(curves: &[Vec<AllanPoint>; 3], fits: &[Option<WhiteNoiseFit>; 3], record_s: f64) -> BiasTerms {
    let terms: [(BiasTerm, BiasTerm); 3] = std::array::from_fn(|j| bias_terms(&curves[j], fits[j].as_ref(), record_s));
    let [a, b, c] = terms;
    BiasTerms {
        instability: [a.0, b.0, c.0],
        random_walk: [a.1, b.1, c.1],
    }
}

/// Allan curves and white-noise fits of three axes of samples at `rate_hz`, corrected for the
/// filter and with the rounding term `quantisation` (unit²·s) kept as white. Once a filter
/// model was checked (corrected, or the samples shown white), the line is fitted on the whole
/// −1/2 run, short τ included; otherwise on τ ≥ [`allan::MIN_FIT_TAU_S`] and what agrees.
pub fn allan_3(
    samples: &[Vec<f64>; 3],
    rate_hz: f64,
    check: Option<&FilterCheck>,
    quantisation: f64,
) -> [(Vec<AllanPoint>, Option<WhiteNoiseFit>); 3] {
    std::array::from_fn(|j| {
        let y = &samples[j];
        match allan::overlapping_adev(y, rate_hz, &allan::octave_factors(y.len())) {
            Ok(points) if points.iter().all(|p| p.adev > 0.0) => {
                let points = correct_allan(&points, rate_hz, check, quantisation);
                let min_tau = if check.is_some() { 0.0 } else { allan::MIN_FIT_TAU_S };
                let fit = allan::fit_white_noise_from(&points, min_tau).ok();
                (points, fit)
            }
            _ => (Vec::new(), None),
        }
    })
}

/// The gyro's white noise at rest, per body axis: the shape of the accelerometer's fields in
/// [`crate::at_rest::AtRest`], in rad.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct GyroAtRest {
    /// Samples used.
    pub samples: u64,
    /// For gyro messages in whole mrad/s (RAW_IMU, SCALED_IMU*): the rounding's white noise,
    /// LSB²/(12·rate) (rad²/s), included in the figures.
    pub quantisation_s_g: Option<f64>,
    /// Per-sample noise in LSB of the rounding (below ~1 the rounding is not white noise and the
    /// figures describe the messages, not the sensor).
    pub sample_std_lsb: Option<[f64; 3]>,
    /// White-noise PSD S_g from the zero-rate model (rad²/s, two-sided): the angle's variance
    /// grows as S_g·t.
    pub s_g: [f64; 3],
    /// Its standard error (rad²/s).
    pub s_g_std: [f64; 3],
    /// Angle random walk √S_g (rad/s/√Hz = rad/√s: Kalibr's `gyroscope_noise_density`).
    pub arw_rad_per_rts: [f64; 3],
    /// Angle random walk in °/√h (60·√S_g in degrees).
    pub arw_deg_per_rth: [f64; 3],
    /// The one-sided density a datasheet would quote, √(2 S_g) (mdps/√Hz, i.e. m°/s/√Hz).
    pub density_mdps_per_rthz: [f64; 3],
    /// ARW from the Allan deviation's −1/2 line at τ = 1 s (°/√h).
    pub allan_arw_deg_per_rth: [Option<f64>; 3],
    /// The S_g of that line (rad²/s).
    pub allan_s_g: [Option<f64>; 3],
    /// √(S_g,Allan / S_g) per axis.
    pub allan_to_estimate_ratio: [Option<f64>; 3],
    /// The gyro filter's check and correction.
    pub filter: Option<FilterCheck>,
    /// Allan curves (for `allan.png`).
    #[serde(skip)]
    pub allan_curves: [Vec<AllanPoint>; 3],
    /// White-noise lines fitted to them.
    #[serde(skip)]
    pub allan_fits: [Option<WhiteNoiseFit>; 3],
}

/// rad/√s → °/√h.
pub fn arw_deg_per_rth(rad_per_rts: f64) -> f64 {
    rad_per_rts.to_degrees() * 60.0
}

/// What [`gyro_at_rest`] needs besides the samples.
#[derive(Debug, Clone, PartialEq)]
pub struct GyroInput<'a> {
    /// Samples per axis (rad/s).
    pub samples: &'a [Vec<f64>; 3],
    /// Their rate (Hz).
    pub rate_hz: f64,
    /// The LSB of the messages' rounding (rad/s), when they are whole mrad/s.
    pub lsb_radps: Option<f64>,
    /// The gyro low-pass the stream may be behind.
    pub filter: Option<FilterModel>,
    /// Samples per interval of the zero-rate model (the accelerometer's 0.1 s).
    pub interval_samples: usize,
}

/// The gyro's white noise at rest, or why there is none.
pub fn gyro_at_rest(input: &GyroInput<'_>) -> Result<GyroAtRest, String> {
    let rate = input.rate_hz;
    let n_samples = input.samples[0].len();
    if !(rate.is_finite() && rate > 0.0) || n_samples < 100 {
        return Err(format!("{n_samples} gyro samples are too few"));
    }
    let check = input
        .filter
        .as_ref()
        .map(|m| check_filter(m, input.samples, rate, input.interval_samples));
    let c = check.as_ref().map_or(1.0, |c| c.interval_factor);
    let q = input.lsb_radps.map_or(0.0, |l| l * l / (12.0 * rate));
    // Ten-second blocks: long enough for 100 intervals, short enough that a drifting bias moves
    // by far less than the noise within one.
    let block = ((10.0 * rate) as usize / input.interval_samples.max(1)).max(2);
    let mut s_g = [0.0; 3];
    let mut s_g_std = [0.0; 3];
    for j in 0..3 {
        let (s, sd) = zero_rate_white_noise(&input.samples[j], rate, input.interval_samples, block)
            .ok_or_else(|| format!("{n_samples} gyro samples are too few for the zero-rate model"))?;
        if s <= 0.0 {
            return Err(format!(
                "the gyro's axis {} does not change at all (quantised to a constant: no noise to measure)",
                ["x", "y", "z"][j]
            ));
        }
        (s_g[j], s_g_std[j]) = correct_white(s, sd, q, c);
    }
    let fits = allan_3(input.samples, rate, check.as_ref(), q);
    let allan_s_g: [Option<f64>; 3] = std::array::from_fn(|j| fits[j].1.map(|f| f.s_v_m2s3));
    let sample_std_lsb = input.lsb_radps.map(|l| {
        std::array::from_fn(|j| {
            let y = &input.samples[j];
            let mean = y.iter().sum::<f64>() / y.len() as f64;
            (y.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / y.len() as f64).sqrt() / l
        })
    });
    Ok(GyroAtRest {
        samples: n_samples as u64,
        quantisation_s_g: input.lsb_radps.map(|_| q),
        sample_std_lsb,
        s_g,
        s_g_std,
        arw_rad_per_rts: s_g.map(f64::sqrt),
        arw_deg_per_rth: s_g.map(|s| arw_deg_per_rth(s.sqrt())),
        density_mdps_per_rthz: s_g.map(|s| (2.0 * s).sqrt().to_degrees() * 1e3),
        allan_arw_deg_per_rth: allan_s_g.map(|a| a.map(|s| arw_deg_per_rth(s.sqrt()))),
        allan_s_g,
        allan_to_estimate_ratio: std::array::from_fn(|j| allan_s_g[j].map(|a| (a / s_g[j]).sqrt())),
        filter: check,
        allan_fits: std::array::from_fn(|j| fits[j].1),
        allan_curves: fits.map(|(p, _)| p),
    })
}

/// An EKF noise parameter the at-rest figures imply: a sensor floor, never written.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ImpliedNoiseParam {
    /// Parameter name (EK3_GYRO_P_NSE ...).
    pub name: &'static str,
    /// Its value from the worst axis, or `None` (see `reason`).
    pub value: Option<f64>,
    /// Unit.
    pub unit: &'static str,
    /// The EKF's prediction interval it was computed with (s).
    pub dt_s: f64,
    /// Why there is no value.
    pub reason: Option<String>,
}

/// The EKF's gyro noise and both bias process noises these figures imply at prediction interval
/// `dt_s`. Both EKFs take a white-noise parameter as σ per √dt of rate (EKF3
/// `dAngVar = sq(dt·EK3_GYRO_P_NSE)`, EKF2 `sq(dt·EKF2_GYR_NOISE)`): √(S/dt); and a bias
/// process noise as the bias random walk per step (EKF3 `dAngBiasVar = sq(sq(dt)·EK3_GBIAS_P_NSE)`
/// on the delta-angle bias, EKF2 `sq(dt·EKF2_GYR_B_NOISE)` on the bias): K/√dt for a random-walk
/// density K. Flight vibration raises all of them; the autopilots' defaults are tuned for that.
pub fn implied_noise_params(
    px4: bool,
    dt_s: f64,
    gyro_s_g_max: Option<f64>,
    accel_rw_max: Option<f64>,
    gyro_rw_max: Option<f64>,
) -> Vec<ImpliedNoiseParam> {
    let names = if px4 {
        ["EKF2_GYR_NOISE", "EKF2_ACC_B_NOISE", "EKF2_GYR_B_NOISE"]
    } else {
        ["EK3_GYRO_P_NSE", "EK3_ABIAS_P_NSE", "EK3_GBIAS_P_NSE"]
    };
    let p = |name, value: Option<f64>, unit, why: &str| ImpliedNoiseParam {
        name,
        value,
        unit,
        dt_s,
        reason: value.is_none().then(|| why.to_string()),
    };
    vec![
        p(
            names[0],
            gyro_s_g_max.map(|s| (s / dt_s).sqrt()),
            "rad/s",
            "no gyro white noise",
        ),
        p(
            names[1],
            accel_rw_max.map(|k| k / dt_s.sqrt()),
            "m/s³",
            "no accelerometer rate random walk (record too short)",
        ),
        p(
            names[2],
            gyro_rw_max.map(|k| k / dt_s.sqrt()),
            "rad/s²",
            "no gyro rate random walk (record too short)",
        ),
    ]
}

/// The numbers of Kalibr's `imu.yaml` and how each was measured.
#[derive(Debug, Clone, PartialEq)]
pub struct KalibrImu {
    /// `accelerometer_noise_density` (m/s²/√Hz) and how it was measured.
    pub accel_noise_density: (f64, String),
    /// `accelerometer_random_walk` (m/s³/√Hz), or why there is none.
    pub accel_random_walk: Result<(f64, String), String>,
    /// `gyroscope_noise_density` (rad/s/√Hz), or why there is none.
    pub gyro_noise_density: Result<(f64, String), String>,
    /// `gyroscope_random_walk` (rad/s²/√Hz), or why there is none.
    pub gyro_random_walk: Result<(f64, String), String>,
    /// `update_rate` (Hz).
    pub update_rate_hz: f64,
    /// Lines for the comment block (source, duration, filter).
    pub notes: Vec<String>,
}

impl KalibrImu {
    /// The file's text. Written by hand rather than through a YAML crate: it is five flat keys
    /// and a comment block, which a serializer would not write (serde_yaml drops comments and is
    /// unmaintained). A term that could not be measured is `null` with the reason beside it, so
    /// Kalibr refuses the file loudly instead of using a made-up number.
    pub fn to_yaml(&self) -> String {
        let mut out = String::from("# IMU noise model for Kalibr, measured at rest by vrwcal.\n");
        for n in &self.notes {
            out.push_str(&format!("# {n}\n"));
        }
        out.push_str(
            "# Each value is the worst (largest) body axis; continuous-time densities (Kalibr's convention).\n",
        );
        let line = |key: &str, v: &Result<(f64, String), String>| match v {
            Ok((x, how)) => format!("# {key}: {how}\n{key}: {x:.6e}\n"),
            Err(why) => format!("# {key}: not measured: {why}\n{key}: null\n"),
        };
        out.push_str(&line(
            "accelerometer_noise_density",
            &Ok(self.accel_noise_density.clone()),
        ));
        out.push_str(&line("accelerometer_random_walk", &self.accel_random_walk));
        out.push_str(&line("gyroscope_noise_density", &self.gyro_noise_density));
        out.push_str(&line("gyroscope_random_walk", &self.gyro_random_walk));
        out.push_str(&format!("update_rate: {:.1}\n", self.update_rate_hz));
        out.push_str("rostopic: /imu0  # set to the topic of your bag\n");
        out
    }
}

/// The largest value of the three axes' terms, with the τ where it was read, or the first reason.
pub fn worst_term(terms: &[BiasTerm; 3]) -> Result<(f64, f64), String> {
    let mut best: Option<(f64, f64)> = None;
    for t in terms {
        match (t.value, &t.reason) {
            (Some(v), _) => {
                if best.is_none_or(|(b, _)| v > b) {
                    best = Some((v, t.tau_s.unwrap_or(f64::NAN)));
                }
            }
            (None, Some(r)) => return Err(r.clone()),
            (None, None) => return Err("not measured".into()),
        }
    }
    best.ok_or_else(|| "no axis".into())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    fn white(n: usize, s: f64, rate: f64, seed: u64) -> Vec<f64> {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let d = Normal::new(0.0, (s * rate).sqrt()).unwrap();
        (0..n).map(|_| d.sample(&mut rng)).collect()
    }

    /// 2nd-order bilinear Butterworth at `fs`, point-sampled every `fs/rate` steps.
    fn filtered(n_out: usize, s: f64, fs: f64, fc: f64, rate: f64, seed: u64) -> Vec<f64> {
        let (b, a) = crate::ingest::imu_filter::butterworth2_bilinear(fs, fc);
        let d = (fs / rate).round() as usize;
        let x = white(n_out * d + 2000, s, fs, seed);
        let (mut x1, mut x2, mut y1, mut y2) = (0.0, 0.0, 0.0, 0.0);
        let mut out = Vec::with_capacity(n_out);
        for (i, &x0) in x.iter().enumerate() {
            let y0 = b[0] * x0 + b[1] * x1 + b[2] * x2 - a[0] * y1 - a[1] * y2;
            (x2, x1, y2, y1) = (x1, x0, y1, y0);
            if i >= 2000 && (i - 2000) % d == d - 1 {
                out.push(y0);
            }
        }
        out
    }

    #[test]
    fn the_zero_rate_model_on_a_filtered_gyro_is_within_three_sigma_once_corrected_and_biased_without() {
        // 600 s at 100 Hz behind 20 Hz (INS_GYRO_FILTER's default), S_g 4e-8 rad²/s (0.69 °/√h),
        // a constant Earth rate + bias of 0.01 rad/s. Uncorrected the estimate is c = 0.95 of
        // the truth: with a relative σ of √(2/5940) = 1.8 % that is −2.7 σ on average, so an
        // estimator that forgot the filter fails the 3 σ test on some of these seeds, and fails
        // the mean over them (checked below).
        let (s, rate) = (4e-8, 100.0);
        let mut z_raw = Vec::new();
        for seed in 0..4u64 {
            let axes: [Vec<f64>; 3] = std::array::from_fn(|j| {
                filtered(60_000, s, 2000.0, 20.0, rate, 10 * seed + j as u64)
                    .iter()
                    .map(|v| v + 0.01)
                    .collect()
            });
            let model = FilterModel {
                cutoff_hz: 20.0,
                order: 2,
                origin: "INS_GYRO_FILTER".into(),
            };
            let g = gyro_at_rest(&GyroInput {
                samples: &axes,
                rate_hz: rate,
                lsb_radps: None,
                filter: Some(model),
                interval_samples: 10,
            })
            .unwrap();
            assert!(g.filter.as_ref().unwrap().applied, "{:?}", g.filter);
            for j in 0..3 {
                let z = (g.s_g[j] - s) / g.s_g_std[j];
                assert!(
                    z.abs() < 3.0,
                    "seed {seed} axis {j}: {} ± {} ({z:.1} σ)",
                    g.s_g[j],
                    g.s_g_std[j]
                );
                assert!(g.s_g_std[j] / g.s_g[j] < 0.05);
                let a = g.allan_s_g[j].unwrap();
                assert!((a / s - 1.0).abs() < 0.10, "Allan {a} vs {s}");
                let c = g.filter.as_ref().unwrap().interval_factor;
                z_raw.push((g.s_g[j] * c - s) / (g.s_g_std[j] * c));
            }
        }
        let mean_raw = z_raw.iter().sum::<f64>() / z_raw.len() as f64;
        assert!(
            mean_raw < -2.0,
            "the uncorrected estimator would pass: mean z {mean_raw}"
        );
    }

    #[test]
    fn white_samples_behind_a_claimed_filter_are_taken_as_unfiltered() {
        let axes: [Vec<f64>; 3] = std::array::from_fn(|j| white(30_000, 4e-6, 100.0, j as u64));
        let model = FilterModel {
            cutoff_hz: 20.0,
            order: 2,
            origin: "INS_ACCEL_FILTER".into(),
        };
        let c = check_filter(&model, &axes, 100.0, 10);
        assert!(!c.applied, "{c:?}");
        assert_eq!(c.interval_factor, 1.0);
        assert!(c.note.contains("not corrected"), "{}", c.note);
    }

    #[test]
    fn bias_terms_need_a_record_that_shows_them() {
        // White noise only, 300 s: no floor, reasons with the length needed.
        let y = white(30_000, 4e-6, 100.0, 3);
        let pts = allan::overlapping_adev(&y, 100.0, &allan::octave_factors(y.len())).unwrap();
        let fit = allan::fit_white_noise(&pts).unwrap();
        let (b, k) = bias_terms(&pts, Some(&fit), 300.0);
        assert!(b.value.is_none() && k.value.is_none(), "{b:?} {k:?}");
        assert!(b.reason.unwrap().contains("is needed"));
        assert!(k.reason.unwrap().contains("needed"));
    }

    #[test]
    fn kalibr_yaml_has_the_keys_and_null_with_a_reason() {
        let k = KalibrImu {
            accel_noise_density: (2e-3, "zero-velocity, 600 s".into()),
            accel_random_walk: Err("record too short".into()),
            gyro_noise_density: Ok((1.7e-4, "zero-rate, 600 s".into())),
            gyro_random_walk: Err("record too short".into()),
            update_rate_hz: 100.0,
            notes: vec!["RAW_IMU, 600 s".into()],
        };
        let y = k.to_yaml();
        for key in [
            "accelerometer_noise_density: 2.000000e-3",
            "accelerometer_random_walk: null",
            "gyroscope_noise_density: 1.700000e-4",
            "gyroscope_random_walk: null",
            "update_rate: 100.0",
        ] {
            assert!(y.contains(key), "{key} missing in\n{y}");
        }
    }
}
