//! The IMU's anti-aliasing low-pass as a model: its power gain, the extra delta-velocity
//! variance its held samples carry at a sample rate, the autocovariance of its sampled output
//! (what a filtered stream does to interval sums and to the Allan variance at rest), and (for
//! tests) its digital coefficients. The bridge of lost samples, the IMU-sampling check and the
//! at-rest calibration read it.
//!
//! **Autocovariance of the sampled output.** White noise of two-sided PSD S through an analog
//! Butterworth low-pass of cutoff f_c (ω = 2π f_c) has the autocovariance (a textbook result for
//! H(s) = ω²/(s² + 2ζωs + ω²) with ζ = 1/√2; order 1: H = ω/(s + ω))
//!
//! ```text
//! order 1: R(τ) = S·ω/2 · e^{−ω|τ|}
//! order 2: R(τ) = S·ω/(2√2) · e^{−a|τ|} (cos a|τ| + sin a|τ|),   a = ω/√2
//! ```
//!
//! A stream that point-samples the output every dt has lag-l autocovariance R(l·dt); in units
//! of the unfiltered white model's per-sample variance S/dt it is ρ_l = R(l·dt)·dt. The sum of n
//! consecutive samples then has the variance S·n·dt·c(n) with
//! c(n) = Σ_{|l|<n} (n − |l|) ρ_l / n ([`interval_sum_factor`]), and the overlapping Allan
//! variance at τ = m·dt is (S/τ)·g(m) with g(m) = Σ_{|l|≤2m} k_m(l) ρ_l / (2m), k_m the
//! autocorrelation of the second-difference kernel (2m − 3|l| for |l| ≤ m, |l| − 2m for
//! m < |l| ≤ 2m; [`allan_variance_factor`]). Both are exact for the analog filter; ArduPilot's
//! and PX4's digital biquads run at ≥ 1 kHz, where the bilinear transform's warping at 20-40 Hz
//! changes them by less than 0.1 % (the unit test compares with the digital filter's impulse
//! response at 2 kHz).

/// |H(f)|² of an `order`-th order Butterworth low-pass with cutoff `cutoff_hz`.
pub fn butterworth_power_gain(f_hz: f64, cutoff_hz: f64, order: u32) -> f64 {
    1.0 / (1.0 + (f_hz / cutoff_hz).abs().powi(2 * order as i32))
}

/// 1 + 2 Σ_{m≥1} |H(m f_s)|²: how much more delta-velocity variance the held samples carry than
/// the full-rate signal.
pub fn delta_v_variance_factor(rate_hz: f64, cutoff_hz: f64, order: u32) -> f64 {
    // Direct sum to M, then the integral of the tail ∫_{M+½}^∞ (f_c/(x f_s))^{2n} dx, which is
    // below 1e-12 of the sum's terms for n ≥ 1 at M = 10⁴.
    const M: u32 = 10_000;
    let sum: f64 = (1..=M)
        .map(|m| butterworth_power_gain(m as f64 * rate_hz, cutoff_hz, order))
        .sum();
    let two_n = 2.0 * order as f64;
    let tail = (cutoff_hz / rate_hz).powf(two_n) * (M as f64 + 0.5).powf(1.0 - two_n) / (two_n - 1.0);
    1.0 + 2.0 * (sum + tail)
}

/// The cutoff of an IMU low-pass: 0 (or below) means the filter is off, as the autopilots read
/// their parameters (ArduPilot's LowPassFilter2p, PX4's LowPassFilter2p: a cutoff ≤ 0 passes the
/// signal through).
pub fn is_off(cutoff_hz: f64) -> bool {
    !(cutoff_hz.is_finite() && cutoff_hz > 0.0)
}

/// R(τ)/S: the autocovariance at lag `tau_s` of white noise of unit two-sided PSD through the
/// analog Butterworth low-pass of `order` 1 or 2 (see the module doc); `None` for other orders.
pub fn butterworth_autocovariance(tau_s: f64, cutoff_hz: f64, order: u32) -> Option<f64> {
    let w = 2.0 * std::f64::consts::PI * cutoff_hz;
    let t = tau_s.abs();
    match order {
        1 => Some(0.5 * w * (-w * t).exp()),
        2 => {
            let a = w / std::f64::consts::SQRT_2;
            Some(w / (2.0 * std::f64::consts::SQRT_2) * (-a * t).exp() * ((a * t).cos() + (a * t).sin()))
        }
        _ => None,
    }
}

/// ρ_l for l = 0..=max_lag: the sampled filter output's autocovariance in units of the white
/// model's per-sample variance S/dt, cut where the filter has forgotten (e^{−a τ} < 1e-15).
fn sampled_autocovariance(rate_hz: f64, cutoff_hz: f64, order: u32, max_lag: usize) -> Option<Vec<f64>> {
    let dt = 1.0 / rate_hz;
    let w = 2.0 * std::f64::consts::PI * cutoff_hz;
    // Slowest decay rate of the two orders: a = ω/√2 (order 2), ω (order 1).
    let memory_lags = (35.0 * std::f64::consts::SQRT_2 / (w * dt)).ceil() as usize + 1;
    (0..=max_lag.min(memory_lags))
        .map(|l| butterworth_autocovariance(l as f64 * dt, cutoff_hz, order).map(|r| r * dt))
        .collect()
}

/// c(n): the variance of the sum of `n` consecutive samples of a stream at `rate_hz` behind the
/// low-pass (`cutoff_hz`, `order` 1 or 2), relative to the unfiltered white model's n·S·dt
/// (module doc). 1 for a filter that is off; `None` for an order without a closed form.
pub fn interval_sum_factor(n: usize, rate_hz: f64, cutoff_hz: f64, order: u32) -> Option<f64> {
    if is_off(cutoff_hz) || n == 0 {
        return Some(1.0);
    }
    let rho = sampled_autocovariance(rate_hz, cutoff_hz, order, n - 1)?;
    let nf = n as f64;
    let sum = rho[0] * nf
        + 2.0
            * rho
                .iter()
                .enumerate()
                .skip(1)
                .map(|(l, r)| (nf - l as f64) * r)
                .sum::<f64>();
    Some(sum / nf)
}

/// g(m): the expected overlapping Allan variance at τ = m/`rate_hz` of white noise behind the
/// low-pass, relative to the white model's S/τ (module doc). 1 for a filter that is off.
pub fn allan_variance_factor(m: usize, rate_hz: f64, cutoff_hz: f64, order: u32) -> Option<f64> {
    if is_off(cutoff_hz) || m == 0 {
        return Some(1.0);
    }
    let rho = sampled_autocovariance(rate_hz, cutoff_hz, order, 2 * m)?;
    let mf = m as f64;
    let kernel = |l: usize| {
        let l = l as f64;
        if l <= mf { 2.0 * mf - 3.0 * l } else { l - 2.0 * mf }
    };
    let sum = kernel(0) * rho[0] + 2.0 * rho.iter().enumerate().skip(1).map(|(l, r)| kernel(l) * r).sum::<f64>();
    Some(sum / (2.0 * mf))
}

/// The lag-1 autocorrelation ρ₁/ρ₀ of the sampled filter output (0 for white samples): what
/// a stream's own samples must show if the filter is really there.
pub fn lag1_correlation(rate_hz: f64, cutoff_hz: f64, order: u32) -> Option<f64> {
    if is_off(cutoff_hz) {
        return Some(0.0);
    }
    let rho = sampled_autocovariance(rate_hz, cutoff_hz, order, 1)?;
    Some(rho.get(1).copied().unwrap_or(0.0) / rho[0])
}

/// Test helper: the 2nd-order Butterworth low-pass (bilinear transform, cutoff prewarped) at
/// cutoff `fc` for sample rate `fs`, as difference-equation coefficients `([b0, b1, b2], [a1, a2])`
/// of `y = b0 x + b1 x₁ + b2 x₂ − a1 y₁ − a2 y₂`: the simulated accelerometer filter of the
/// sampling and noise-floor tests.
#[cfg(test)]
pub fn butterworth2_bilinear(fs: f64, fc: f64) -> ([f64; 3], [f64; 2]) {
    let k = (std::f64::consts::PI * fc / fs).tan();
    let norm = 1.0 / (1.0 + std::f64::consts::SQRT_2 * k + k * k);
    (
        [k * k * norm, 2.0 * k * k * norm, k * k * norm],
        [
            2.0 * (k * k - 1.0) * norm,
            (1.0 - std::f64::consts::SQRT_2 * k + k * k) * norm,
        ],
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The digital filter's own autocovariance, from its impulse response at `fs`, sampled every
    /// `fs / rate` steps, in units of S/dt: an oracle independent of the closed form.
    fn digital_rho(fs: f64, fc: f64, rate: f64, lags: usize) -> Vec<f64> {
        let (b, a) = butterworth2_bilinear(fs, fc);
        let len = 20_000;
        let mut h = vec![0.0; len];
        let (mut x1, mut x2, mut y1, mut y2) = (0.0, 0.0, 0.0, 0.0);
        for (k, hk) in h.iter_mut().enumerate() {
            let x0 = if k == 0 { 1.0 } else { 0.0 };
            let y0 = b[0] * x0 + b[1] * x1 + b[2] * x2 - a[0] * y1 - a[1] * y2;
            (x2, x1, y2, y1) = (x1, x0, y1, y0);
            *hk = y0;
        }
        let d = (fs / rate).round() as usize;
        // White input of PSD S at fs has per-step variance S·fs; the output's lag-j covariance is
        // S·fs·Σ h_k h_{k+j}; in units of S/dt = S·rate.
        (0..=lags)
            .map(|l| h.iter().zip(&h[l * d..]).map(|(p, q)| p * q).sum::<f64>() * fs / rate)
            .collect()
    }

    #[test]
    fn the_closed_form_autocovariance_matches_the_digital_filter_at_2_khz() {
        let (fs, fc, rate) = (2000.0, 20.0, 100.0);
        let rho = digital_rho(fs, fc, rate, 5);
        for (l, r) in rho.iter().enumerate() {
            let closed = butterworth_autocovariance(l as f64 / rate, fc, 2).unwrap() / rate;
            assert!((closed - r).abs() < 2e-3 * rho[0], "lag {l}: {closed} vs {r}");
        }
        // The sums built on it, against the same sums of the digital ρ.
        let n = 10;
        let digital_c = (rho[0] * n as f64
            + 2.0
                * (1..n)
                    .map(|l| (n - l) as f64 * digital_rho(fs, fc, rate, n)[l])
                    .sum::<f64>())
            / n as f64;
        let c = interval_sum_factor(n, rate, fc, 2).unwrap();
        assert!((c - digital_c).abs() < 1e-3, "{c} vs {digital_c}");
        // The docs' numpy measurement: 0.95 of S·T at 0.1 s, 0.91 at 0.05 s, 0.98 at 0.2 s.
        assert!((c - 0.95).abs() < 0.01, "{c}");
        assert!((interval_sum_factor(5, rate, fc, 2).unwrap() - 0.91).abs() < 0.01);
        assert!((interval_sum_factor(20, rate, fc, 2).unwrap() - 0.98).abs() < 0.01);
    }

    #[test]
    fn long_sums_tend_to_the_aliased_dc_gain_and_the_allan_factor_to_one() {
        // Σ_l ρ_l (all lags) is the aliased spectrum at 0, 1 + 2 Σ |H(m·rate)|² (Poisson).
        let (rate, fc) = (100.0, 20.0);
        let c = interval_sum_factor(100_000, rate, fc, 2).unwrap();
        let dc = delta_v_variance_factor(rate, fc, 2);
        assert!((c - dc).abs() < 1e-4, "{c} vs {dc}");
        let g = allan_variance_factor(1 << 12, rate, fc, 2).unwrap();
        assert!((g - dc).abs() < 1e-3, "{g}");
        // The bend measured on filtered white noise (allan.rs): 0.82 at 0.04 s, 0.96 at 0.16 s.
        assert!((allan_variance_factor(4, rate, fc, 2).unwrap() - 0.82).abs() < 0.02);
        assert!((allan_variance_factor(16, rate, fc, 2).unwrap() - 0.96).abs() < 0.02);
        // Off: no change, white samples.
        assert_eq!(interval_sum_factor(10, rate, 0.0, 2), Some(1.0));
        assert_eq!(lag1_correlation(rate, 0.0, 2), Some(0.0));
        assert!(lag1_correlation(rate, fc, 2).unwrap() > 0.5);
        assert_eq!(interval_sum_factor(10, rate, fc, 4), None);
    }
}
