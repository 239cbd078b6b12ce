//! Is the IMU sampled fast enough for its low-pass filter? The delta-velocity variance factor of a
//! held, sampled, filtered accelerometer, and the check that refuses an estimate where the white
//! model no longer holds.
//!
//! Autopilots low-pass the accelerometer (ArduPilot `INS_ACCEL_FILTER`, a 2nd-order filter, copter
//! default 20 Hz; PX4 `IMU_ACCEL_CUTOFF`) before RAW_IMU / HIGHRES_IMU sample it. Integrating the
//! held samples z_k = (h ∗ n)(k·dt) of white noise n of PSD S over T gives, by Poisson summation
//! (the sampled sequence's spectrum at f = 0 is Σ_m S |H(m f_s)|²),
//!
//! ```text
//! Var(Δv) = S · T · [1 + 2 Σ_{m≥1} |H(m f_s)|²],    |H(f)|² = 1 / (1 + (f/f_c)^(2n))  (Butterworth)
//! ```
//!
//! so a white-model estimate from such samples is high by that factor: +0.3 % at 100 Hz, 1.65×
//! at 25 Hz, 4.4× at 10 Hz for 20 Hz and n = 2 (domain notes; measured on a simulated vehicle:
//! 4.2× at 10 Hz). The EKF itself integrates the full-rate delta velocity and sees S. ArduPilot's
//! filter is a digital biquad at the sensor's own rate (≥ 1 kHz), close to the analog Butterworth
//! at these frequencies.

use serde::Serialize;

/// Largest factor accepted: above it the estimate would be more than 10 % high (5 % in the EKF
/// parameter, √S). For a 2nd-order 20 Hz filter that is f_s ≥ 42 Hz.
pub const MAX_VARIANCE_FACTOR: f64 = 1.10;

pub use crate::ingest::imu_filter::{butterworth_power_gain, delta_v_variance_factor};

/// Where the filter cutoff came from.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum CutoffOrigin {
    /// A vehicle parameter (its name).
    VehicleParam(String),
    /// The configuration (or the autopilot's default when not configured).
    Configured,
}

/// The IMU-sampling check.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ImuSamplingCheck {
    /// Measured IMU sample rate (Hz).
    pub rate_hz: f64,
    /// Accelerometer low-pass cutoff (Hz).
    pub cutoff_hz: f64,
    /// Filter order.
    pub order: u32,
    /// Where `cutoff_hz` came from.
    pub cutoff_origin: CutoffOrigin,
    /// The delta-velocity variance factor at this rate.
    pub variance_factor: f64,
    /// The largest factor accepted.
    pub max_variance_factor: f64,
    /// True when the factor is within the limit.
    pub pass: bool,
}

impl ImuSamplingCheck {
    /// The check for a measured `rate_hz` behind a filter of `cutoff_hz` and `order`.
    pub fn new(rate_hz: f64, cutoff_hz: f64, order: u32, cutoff_origin: CutoffOrigin) -> Self {
        let factor = delta_v_variance_factor(rate_hz, cutoff_hz, order);
        Self {
            rate_hz,
            cutoff_hz,
            order,
            cutoff_origin,
            variance_factor: factor,
            max_variance_factor: MAX_VARIANCE_FACTOR,
            pass: factor.is_finite() && factor <= MAX_VARIANCE_FACTOR,
        }
    }

    /// The sentence a refusal gives.
    pub fn reason(&self) -> String {
        let origin = match &self.cutoff_origin {
            CutoffOrigin::VehicleParam(name) => name.to_string(),
            CutoffOrigin::Configured => "configured".to_string(),
        };
        format!(
            "the IMU is sampled at {:.1} Hz behind a {:.0} Hz low-pass filter ({origin}): aliasing \
             makes its delta-velocity variance {:.2}× the sensor's (limit {:.2}×), so the white-noise \
             model overestimates S_v; stream the IMU at ≥ {:.0} Hz or lower the filter cutoff",
            self.rate_hz,
            self.cutoff_hz,
            self.variance_factor,
            self.max_variance_factor,
            self.min_rate_hz()
        )
    }

    /// The lowest rate the limit accepts for this filter (Hz), by bisection on the monotone factor.
    pub fn min_rate_hz(&self) -> f64 {
        let (mut lo, mut hi) = (self.cutoff_hz * 0.1, self.cutoff_hz * 100.0);
        for _ in 0..60 {
            let mid = 0.5 * (lo + hi);
            if delta_v_variance_factor(mid, self.cutoff_hz, self.order) > self.max_variance_factor {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        hi
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(serde::Deserialize)]
    struct Row {
        rate_hz: f64,
        cutoff_hz: f64,
        order: u32,
        factor: f64,
    }

    #[test]
    fn factor_matches_the_numpy_oracle() {
        // tests/fixtures/diagnostics/imu_sampling.py: direct numpy sums over 2·10⁶ aliases.
        let rows: Vec<Row> =
            serde_json::from_str(include_str!("../../tests/fixtures/diagnostics/imu_sampling.json")).unwrap();
        assert!(rows.len() >= 20);
        for r in rows {
            let got = delta_v_variance_factor(r.rate_hz, r.cutoff_hz, r.order);
            assert!(
                (got - r.factor).abs() < 1e-12,
                "{} Hz / {} Hz n {}: {got} vs {}",
                r.rate_hz,
                r.cutoff_hz,
                r.order,
                r.factor
            );
        }
    }

    #[test]
    fn held_samples_of_filtered_white_noise_have_the_factor() {
        // Monte Carlo: white noise at 2 kHz through a 2nd-order Butterworth (bilinear, prewarped)
        // at 20 Hz, sampled every 80 samples (25 Hz) and held: the variance of 1 s delta-v sums
        // over the full-rate sums is the factor 1.647. 4000 windows: relative std of a variance
        // ratio ≈ √(2/4000)·√2 = 3.2 %; accept 4σ.
        use rand::SeedableRng;
        use rand_distr::{Distribution, StandardNormal};
        let (fs, fc, decim) = (2000.0_f64, 20.0_f64, 80usize);
        let ([b0, b1, b2], [a1, a2]) = crate::diagnostics::butterworth2_bilinear(fs, fc);
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let (mut x1, mut x2, mut y1, mut y2) = (0.0, 0.0, 0.0, 0.0);
        let window = 2000usize;
        let (mut var_full, mut var_held) = (0.0, 0.0);
        let windows = 4000;
        for w in 0..windows + 1 {
            let (mut full, mut held, mut hold) = (0.0, 0.0, 0.0);
            for i in 0..window {
                let x: f64 = StandardNormal.sample(&mut rng);
                let y = b0 * x + b1 * x1 + b2 * x2 - a1 * y1 - a2 * y2;
                (x2, x1, y2, y1) = (x1, x, y1, y);
                if i % decim == 0 {
                    hold = y;
                }
                full += x / fs;
                held += hold / fs;
            }
            if w > 0 {
                var_full += full * full;
                var_held += held * held;
            }
        }
        let ratio = var_held / var_full;
        let factor = delta_v_variance_factor(fs / decim as f64, fc, 2);
        assert!(
            (ratio / factor - 1.0).abs() < 4.0 * 0.032,
            "measured {ratio}, factor {factor}"
        );
    }

    #[test]
    fn check_refuses_25_hz_behind_20_hz_and_names_both() {
        let c = ImuSamplingCheck::new(25.0, 20.0, 2, CutoffOrigin::VehicleParam("INS_ACCEL_FILTER".into()));
        assert!(!c.pass);
        let why = c.reason();
        assert!(
            why.contains("25.0 Hz") && why.contains("20 Hz") && why.contains("INS_ACCEL_FILTER"),
            "{why}"
        );
        assert!(ImuSamplingCheck::new(100.0, 20.0, 2, CutoffOrigin::Configured).pass);
        let min = c.min_rate_hz();
        assert!((delta_v_variance_factor(min, 20.0, 2) - MAX_VARIANCE_FACTOR).abs() < 1e-9 && min > 40.0 && min < 45.0);
    }
}
