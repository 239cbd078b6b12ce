//! Overlapping Allan deviation of a rate series (accelerometer samples at rest) and the
//! velocity random walk read from it, the field's standard cross-check of an S_v estimate.
//!
//! For samples y_k (m/s²) taken every τ₀ seconds, the velocity x_j = τ₀ Σ_{k<j} y_k
//! (j = 0..N) and, for an averaging factor m (τ = m τ₀), the overlapping Allan variance is
//! (IEEE Std 952-1997, annex C; Riley, NIST SP 1065, eq. 11)
//!
//! ```text
//! σ²(τ) = 1 / (2 τ² (N − 2m + 1)) · Σ_{j=0}^{N−2m} (x_{j+2m} − 2 x_{j+m} + x_j)²
//! ```
//!
//! White accelerometer noise of two-sided PSD S_v (m²/s³), sampled so that each sample has
//! variance S_v/τ₀, gives σ²(τ) = S_v/τ: a line of slope −1/2 on a log-log plot whose value at
//! τ = 1 s is N = √S_v (m/s/√s, Kalibr's "noise density"). With one-sided h₀ = 2 S_v this is
//! the textbook σ² = h₀/(2τ). The conversions to the units people quote:
//! VRW (m/s/√h) = 60 √S_v, and a datasheet's one-sided density (µg/√Hz) = √(2 S_v) / 9.80665e-6
//! ([`crate::units`] holds the conversions).

/// Errors of the Allan analysis.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AllanError {
    /// Too few samples for even one τ.
    #[error("{samples} samples are too few for an Allan deviation (at least 8 are needed)")]
    TooFewSamples {
        /// Samples given.
        samples: usize,
    },
    /// The sample rate is not a positive finite number.
    #[error("sample rate {rate_hz} Hz is not a positive finite number")]
    BadRate {
        /// The rate.
        rate_hz: f64,
    },
    /// A sample is NaN or infinite.
    #[error("sample {index} is not finite")]
    NotFinite {
        /// Its index.
        index: usize,
    },
    /// No run of τ has the −1/2 slope of white noise.
    #[error("no range of τ has the −1/2 slope of white noise (slopes {slopes:?})")]
    NoWhiteNoiseRegion {
        /// The local slopes between consecutive τ.
        slopes: Vec<f64>,
    },
}

/// One point of an Allan deviation curve.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct AllanPoint {
    /// Averaging time τ (s).
    pub tau_s: f64,
    /// Averaging factor m (τ = m τ₀).
    pub m: usize,
    /// Overlapping Allan deviation (m/s² for accelerometer samples).
    pub adev: f64,
    /// Equivalent degrees of freedom for white noise (Howe, Allan, Barnes 1981), giving the
    /// deviation's relative standard error ≈ 1/√(2·edf).
    pub edf: f64,
}

/// Octave-spaced averaging factors 1, 2, 4, … with at least 4 independent differences each
/// (2m ≤ N/2).
pub fn octave_factors(samples: usize) -> Vec<usize> {
    std::iter::successors(Some(1usize), |m| m.checked_mul(2))
        .take_while(|&m| 4 * m <= samples)
        .collect()
}

/// The overlapping Allan deviation of `samples` (a rate, e.g. m/s²) taken at `rate_hz`, at the
/// averaging factors `factors` (those with 2m > N are left out).
pub fn overlapping_adev(samples: &[f64], rate_hz: f64, factors: &[usize]) -> Result<Vec<AllanPoint>, AllanError> {
    if !(rate_hz.is_finite() && rate_hz > 0.0) {
        return Err(AllanError::BadRate { rate_hz });
    }
    let n = samples.len();
    if n < 8 {
        return Err(AllanError::TooFewSamples { samples: n });
    }
    if let Some(index) = samples.iter().position(|y| !y.is_finite()) {
        return Err(AllanError::NotFinite { index });
    }
    let tau0 = 1.0 / rate_hz;
    // A constant offset (gravity, bias) cancels in the second difference; removing the mean
    // first keeps the running sum small, so its rounding stays far below the noise.
    let mean = samples.iter().sum::<f64>() / n as f64;
    let mut x = Vec::with_capacity(n + 1);
    x.push(0.0);
    let mut acc = 0.0;
    for &y in samples {
        acc += (y - mean) * tau0;
        x.push(acc);
    }
    let mut out = Vec::with_capacity(factors.len());
    for &m in factors {
        if m == 0 || 2 * m > n {
            continue;
        }
        let terms = n - 2 * m + 1;
        let mut sum = 0.0;
        for j in 0..terms {
            let d = x[j + 2 * m] - 2.0 * x[j + m] + x[j];
            sum += d * d;
        }
        let tau = m as f64 * tau0;
        let avar = sum / (2.0 * tau * tau * terms as f64);
        out.push(AllanPoint {
            tau_s: tau,
            m,
            adev: avar.sqrt(),
            edf: edf_white(n, m),
        });
    }
    Ok(out)
}

/// Equivalent degrees of freedom of the overlapping Allan variance for white (rate) noise,
/// N samples, factor m (Howe, Allan and Barnes 1981, as in NIST SP 1065 table 5).
fn edf_white(n: usize, m: usize) -> f64 {
    let (n, m) = (n as f64 + 1.0, m as f64); // N phase points
    let edf = (3.0 * (n - 1.0) / (2.0 * m) - 2.0 * (n - 2.0) / n) * 4.0 * m * m / (4.0 * m * m + 5.0);
    edf.max(1.0)
}

/// The white-noise (slope −1/2) line fitted to an Allan curve, read at τ = 1 s.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct WhiteNoiseFit {
    /// N = σ(1 s) on the fitted line (m/s/√s); S_v = N².
    pub n_mps_per_rts: f64,
    /// The white-noise PSD implied, S_v = N² (m²/s³, two-sided).
    pub s_v_m2s3: f64,
    /// Velocity random walk, 60 N (m/s/√h).
    pub vrw_mps_per_rth: f64,
    /// Smallest and largest τ used (s).
    pub tau_range_s: (f64, f64),
    /// Relative standard error of N from the best-determined point used, 1/√(2·edf).
    pub n_rel_std: f64,
}

/// Largest departure of a local log-log slope from −1/2 still taken as white noise. A 20 Hz
/// low-pass bends the curve below ~0.05 s and bias instability flattens it at long τ.
const SLOPE_TOLERANCE: f64 = 0.15;

/// τ from which the white-noise line is always fitted (s); shorter τ join only while they agree
/// with it. An autopilot's accelerometer low-pass (ArduPilot's INS_ACCEL_FILTER, 20 Hz on
/// copters) pulls the Allan variance below S_v/τ at short τ, and the local slope there passes
/// for −1/2 within ±0.15: measured on 20 Hz-filtered white noise sampled at
/// 100 Hz, σ²(τ)·τ/S_v is 0.82 at 0.04 s, 0.91 at 0.08 s, 0.96 at 0.16 s, 0.97 at 0.32 s and 1.00
/// from 0.64 s. Fitted on every τ of the run from 0.01 s, the weight of the short τ (edf ∝ 1/τ)
/// put the line 11-14 % low in S_v on `make_tlog.py --stationary --imu-filter-hz 20`; on
/// τ ≥ 0.5 s alone it is unbiased but loses the short τ's precision (0.89-1.06 over nine axes
/// of 300 s, against 0.987-1.016 from 0.01 s on unfiltered data).
pub const MIN_FIT_TAU_S: f64 = 0.5;
/// Fewest points at τ ≥ [`MIN_FIT_TAU_S`] for that rule (a short record is fitted on its whole
/// run of −1/2 slopes).
pub const MIN_FIT_POINTS: usize = 3;
/// A shorter τ joins the line when its ln σ(τ)·√τ is within this many standard errors of the
/// line through the τ ≥ [`MIN_FIT_TAU_S`] (variance of ln σ: 1/(2·edf)).
const AGREEMENT_SIGMAS: f64 = 2.0;

/// Fits the slope −1/2 line and reads it at τ = 1 s (IEEE Std 952-1997, annex C: the VRW
/// coefficient). The line lies on the longest run of consecutive τ whose local slopes stay within
/// ±0.15 of −1/2 (preferring the run nearest τ = 1 s); of that run, the points at
/// τ ≥ [`MIN_FIT_TAU_S`] are used, and the shorter ones from the longest down while each agrees
/// with the line so far (a low-pass filter's bend stops them); each point is weighted by its
/// degrees of freedom.
pub fn fit_white_noise(points: &[AllanPoint]) -> Result<WhiteNoiseFit, AllanError> {
    fit_white_noise_from(points, MIN_FIT_TAU_S)
}

/// [`fit_white_noise`] with the τ from which the line is always fitted given: 0 fits the whole
/// run of −1/2 slopes, right for a curve whose low-pass bend was taken out or whose samples were
/// checked to be white ([`crate::imu_noise`]); the long-τ rule alone leaves the line ±10 % at
/// 5 minutes (measured on the standing fake vehicle's gyro, 24 axes: 0.91-1.16× from τ ≥ 0.5 s).
pub fn fit_white_noise_from(points: &[AllanPoint], min_fit_tau_s: f64) -> Result<WhiteNoiseFit, AllanError> {
    let slopes: Vec<f64> = points
        .windows(2)
        .map(|w| (w[1].adev / w[0].adev).ln() / (w[1].tau_s / w[0].tau_s).ln())
        .collect();
    // Runs of consecutive good slopes: slope i joins points i and i+1.
    let mut best: Option<(usize, usize)> = None; // point index range [a, b]
    let mut i = 0;
    while i < slopes.len() {
        if (slopes[i] + 0.5).abs() > SLOPE_TOLERANCE || !slopes[i].is_finite() {
            i += 1;
            continue;
        }
        let start = i;
        while i < slopes.len() && (slopes[i] + 0.5).abs() <= SLOPE_TOLERANCE {
            i += 1;
        }
        let run = (start, i); // points start..=i
        let score = |(a, b): (usize, usize)| {
            let dist = (points[a].tau_s.ln().max(0.0)) + (-(points[b].tau_s.ln())).max(0.0);
            (b - a, -dist)
        };
        best = match best {
            None => Some(run),
            Some(prev) => {
                let (lp, dp) = score(prev);
                let (lr, dr) = score(run);
                if (lr, dr).partial_cmp(&(lp, dp)) == Some(std::cmp::Ordering::Greater) {
                    Some(run)
                } else {
                    Some(prev)
                }
            }
        };
    }
    let Some((a, b)) = best else {
        return Err(AllanError::NoWhiteNoiseRegion { slopes });
    };
    let run = &points[a..=b];
    // ln N = ln σ(τ) + ½ ln τ on the line; weighted mean with weights edf (1/variance of ln σ,
    // up to the factor 2).
    let ln_n = |p: &AllanPoint| p.adev.ln() + 0.5 * p.tau_s.ln();
    let long_from = run.iter().position(|p| p.tau_s >= min_fit_tau_s * (1.0 - 1e-9));
    let first = match long_from {
        Some(i) if run.len() - i >= MIN_FIT_POINTS => {
            let (mut wsum, mut lsum) = (0.0, 0.0);
            for p in &run[i..] {
                wsum += p.edf;
                lsum += p.edf * ln_n(p);
            }
            // Against the line of the long τ alone, so that accepted points cannot drag it
            // down step by step along a filter's bend.
            let (reference, reference_var) = (lsum / wsum, 1.0 / (2.0 * wsum));
            let mut first = i;
            while first > 0 {
                let p = &run[first - 1];
                let var = 1.0 / (2.0 * p.edf) + reference_var;
                if (ln_n(p) - reference).abs() > AGREEMENT_SIGMAS * var.sqrt() {
                    break;
                }
                first -= 1;
            }
            first
        }
        _ => 0,
    };
    let used = &run[first..];
    let (mut wsum, mut lsum) = (0.0, 0.0);
    for p in used {
        wsum += p.edf;
        lsum += p.edf * ln_n(p);
    }
    let n = (lsum / wsum).exp();
    let best_edf = used.iter().map(|p| p.edf).fold(0.0, f64::max);
    Ok(WhiteNoiseFit {
        n_mps_per_rts: n,
        s_v_m2s3: n * n,
        vrw_mps_per_rth: crate::units::vrw_mps_per_rthour(n * n),
        tau_range_s: (used[0].tau_s, used[used.len() - 1].tau_s),
        n_rel_std: 1.0 / (2.0 * best_edf).sqrt(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    fn white(n: usize, s_v: f64, rate_hz: f64, seed: u64) -> Vec<f64> {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let d = Normal::new(9.80665, (s_v * rate_hz).sqrt()).unwrap();
        (0..n).map(|_| d.sample(&mut rng)).collect()
    }

    #[test]
    fn white_noise_follows_sqrt_s_v_over_tau_within_its_degrees_of_freedom() {
        let (s_v, rate) = (2e-3, 400.0);
        let y = white(400 * 600, s_v, rate, 7);
        let pts = overlapping_adev(&y, rate, &octave_factors(y.len())).unwrap();
        for p in &pts {
            let expect = (s_v / p.tau_s).sqrt();
            let rel_std = 1.0 / (2.0 * p.edf).sqrt();
            assert!(
                (p.adev / expect - 1.0).abs() < 4.0 * rel_std,
                "τ {} s: {} vs {expect} (rel σ {rel_std})",
                p.tau_s,
                p.adev
            );
        }
        let fit = fit_white_noise(&pts).unwrap();
        assert!((fit.s_v_m2s3 / s_v - 1.0).abs() < 6.0 * fit.n_rel_std, "{fit:?}");
        // White noise agrees with its line at every τ: the fit reaches down to the first.
        assert!(fit.tau_range_s.0 <= 0.01 && fit.tau_range_s.1 >= 10.0, "{fit:?}");
    }

    #[test]
    fn a_random_walk_term_is_excluded_from_the_white_noise_fit() {
        // White noise plus a rate random walk strong enough to dominate beyond ~10 s.
        let (s_v, rate) = (1e-3, 200.0);
        let mut y = white(200 * 900, s_v, rate, 3);
        let mut rng = rand::rngs::StdRng::seed_from_u64(4);
        let step = Normal::new(0.0, 2e-4).unwrap();
        let mut b = 0.0;
        for v in &mut y {
            b += step.sample(&mut rng);
            *v += b;
        }
        let pts = overlapping_adev(&y, rate, &octave_factors(y.len())).unwrap();
        let fit = fit_white_noise(&pts).unwrap();
        assert!(fit.tau_range_s.1 < 100.0, "{fit:?}");
        assert!((fit.s_v_m2s3 / s_v - 1.0).abs() < 0.1, "{fit:?}");
    }

    #[test]
    fn a_low_pass_bend_at_short_tau_is_left_out_of_the_white_noise_line() {
        // White noise of PSD S_v at 2 kHz through a 2nd-order Butterworth low-pass at 20 Hz
        // (bilinear, pre-warped: ArduPilot's INS_ACCEL_FILTER), sampled at 100 Hz for 300 s.
        // Below ~0.3 s the curve lies under √(S_v/τ) (0.82× in variance at 0.04 s) with local
        // slopes that pass for −1/2; fitted from 0.01 s the line came out 11-14 % low.
        let (s_v, fs, fc, rate) = (4e-6, 2000.0f64, 20.0f64, 100.0);
        let (b, a) = crate::ingest::imu_filter::butterworth2_bilinear(fs, fc);
        let x = white(2000 * 300, s_v, fs, 21);
        let (mut x1, mut x2, mut y1, mut y2) = (x[0], x[0], x[0], x[0]);
        let mut y = Vec::new();
        for (i, &x0) in x.iter().enumerate() {
            let y0 = b[0] * x0 + b[1] * x1 + b[2] * x2 - a[0] * y1 - a[1] * y2;
            (x2, x1, y2, y1) = (x1, x0, y1, y0);
            if i % 20 == 19 {
                y.push(y0);
            }
        }
        let pts = overlapping_adev(&y, rate, &octave_factors(y.len())).unwrap();
        let fit = fit_white_noise(&pts).unwrap();
        assert!(fit.tau_range_s.0 >= 0.08, "the bend was fitted: {fit:?}");
        // Nine axes measured so: 0.88-0.98 (the τ ≥ 0.5 s line's own spread is ±5 %).
        assert!((fit.s_v_m2s3 / s_v - 1.0).abs() < 0.10, "{} vs {s_v}", fit.s_v_m2s3);
    }

    #[test]
    fn unit_conversions_follow_domain_definitions() {
        // 1 m/s/√s is 60 m/s/√h.
        assert_eq!(crate::units::vrw_mps_per_rthour(1.0), 60.0);
        // A 100 µg/√Hz part: N₁ = 9.80665e-4 m/s²/√Hz, S_v = N₁²/2.
        let s_v = crate::units::s_v_from_density_ug_per_rthz(100.0);
        assert!((s_v - 9.80665e-4f64.powi(2) / 2.0).abs() < 1e-18);
        assert!((crate::units::density_ug_per_rthz(s_v) - 100.0).abs() < 1e-9);
    }

    #[test]
    fn bad_input_is_an_error_not_a_panic() {
        assert!(matches!(
            overlapping_adev(&[1.0; 4], 100.0, &[1]),
            Err(AllanError::TooFewSamples { .. })
        ));
        assert!(matches!(
            overlapping_adev(&[1.0; 16], 0.0, &[1]),
            Err(AllanError::BadRate { .. })
        ));
        let mut y = vec![1.0; 16];
        y[3] = f64::NAN;
        assert!(matches!(
            overlapping_adev(&y, 10.0, &[1]),
            Err(AllanError::NotFinite { index: 3 })
        ));
        assert!(matches!(
            fit_white_noise(&[]),
            Err(AllanError::NoWhiteNoiseRegion { .. })
        ));
    }
}
