//! The IMU's anti-aliasing low-pass as a model: its power gain, the extra delta-velocity
//! variance its held samples carry at a sample rate, and (for tests) its digital coefficients.
//! The bridge of lost samples and the IMU-sampling check both read it.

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
