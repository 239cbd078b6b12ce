//! Lost IMU samples: the noise weight of the holds that bridge them.
//!
//! When k samples of a regular stream are missing (lost on the link, or never sent), the centred
//! holds of the two received neighbours A and B meet half way: each is held k·p/2 longer than a
//! nominal period p. The hold is the right *estimate* of the missing samples' Δv (midpoint rule;
//! the true acceleration is smooth), but its error is not that of k + 1 independent samples: the
//! neighbours' noise is counted over a longer span, and the missing samples' own noise is not
//! there to average it out.
//!
//! # Variance of a bridged span
//!
//! Let z_i be the sample errors on the nominal grid, with the normalised autocovariance
//! g(m) = p·Cov(z_i, z_{i+m}) / S (white sampled noise of PSD S: g = δ; behind a low-pass filter
//! H: g(m) = p ∫ |H(f)|² cos(2π f m p) df). Integrating held samples over T = N·p then has
//! variance S·T·α with α = Σ_{m∈ℤ} g(m) (the IMU-sampling factor, Poisson summation), and a white
//! model estimates Ŝ = S·α. With samples 1 … k missing between A (index 0) and B (index k + 1),
//! the hold durations change by d = p·(k/2, −1, …, −1, k/2); as Σ d = 0, the cross terms with the
//! rest of the interval vanish (Σ_j g(i − j) = α for every i), and
//!
//! ```text
//! Var(Δv_lossy) − Var(Δv) = S·p·E_k,   E_k = Σ_{i,j=0}^{k+1} (d_i/p)(d_j/p) g(|i − j|)
//! ```
//!
//! (white: E_k = k²/2 + k, so 1.5·S·p for one lost sample). The continuous-white model gives the
//! span of length (k + 1)·p the variance Ŝ·(k + 1)·p; the weight that makes it exact is therefore
//!
//! ```text
//! w_k = 1 + E_k / (α·(k + 1))          (white: w_1 = 1.75; 2nd-order 20 Hz at 100 Hz: w_1 ≈ 1.09)
//! ```
//!
//! applied to both half-holds of the bridged span ([`crate::ingest::strapdown::IntervalAccumulator`]
//! scales the span's noise shape by it). The estimate's white-model S_v is unchanged by the loss.
//! (The model treats the two halves as independent pieces; they share one sample's error, as every
//! sample cut by an epoch does: the same O(1/n²) approximation as the continuous noise shape.)
//!
//! # Which autocovariance
//!
//! The vehicle's filter parameter does not say what the samples' errors are (vibration, rounding
//! and the simulators' unfiltered IMUs differ from the configured filter), so g is read from the
//! data: [`SecondDifferences`] keeps the lag-1 autocorrelation r of the second differences
//! e_k = z_k − (z_{k−1} + z_{k+1})/2 of regularly spaced samples (which removes the vehicle's
//! smooth motion: (2π f p)² ≈ 10⁻³ of a 0.5 Hz manoeuvre at 100 Hz), and the 2nd-order
//! Butterworth g whose r matches is used (white samples: r = −2/3; 20 Hz at 100 Hz: −0.31). r is
//! scale-free, so the noise level (the unknown S_v) is not needed.
//!
//! A spacing counts as k lost samples only when it is within [`GRID_TOLERANCE`] of (k + 1)
//! nominal periods: a late sample (spacing 1.3·p) is a late sample, whose hold is already right
//! for noise averaged over its own span.

/// Largest relative distance of a spacing from a whole number of nominal periods for it to count
/// as samples missing on the grid.
pub const GRID_TOLERANCE: f64 = 0.25;
/// Lags of the normalised autocovariance kept; beyond them g is taken as 0.
pub const MAX_LAG: usize = 16;

/// The normalised autocovariance g(m) = p·Cov(z_i, z_{i+m}) / S of the IMU's sample errors on
/// its nominal grid (dimensionless), m = 0 … [`MAX_LAG`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SampleCorrelation {
    g: [f64; MAX_LAG + 1],
}

impl SampleCorrelation {
    /// White sampled noise: independent samples of variance S/p (the model's own assumption, and
    /// what an unfiltered or integral-averaged IMU gives).
    pub fn white() -> Self {
        let mut g = [0.0; MAX_LAG + 1];
        g[0] = 1.0;
        Self { g }
    }

    /// Point samples every `period_s` of white noise behind a 2nd-order Butterworth low-pass of
    /// cutoff `cutoff_hz` (ArduPilot's INS_ACCEL_FILTER; its digital biquad runs at ≥ 1 kHz and is
    /// close to the analog filter at these frequencies). The analog filter's output
    /// autocovariance for input PSD S, with ω₀ = 2π f_c and ζ = 1/√2 (x = ω₀|τ|/√2):
    /// R(τ) = S·ω₀/(2√2)·e^(−x)·(cos x + sin x) (e.g. Papoulis, *Probability, Random Variables and
    /// Stochastic Processes*, the second-order system's response to white noise).
    pub fn butterworth2(cutoff_hz: f64, period_s: f64) -> Self {
        let w0 = 2.0 * std::f64::consts::PI * cutoff_hz;
        let g = std::array::from_fn(|m| {
            let x = w0 * m as f64 * period_s / std::f64::consts::SQRT_2;
            period_s * w0 / (2.0 * std::f64::consts::SQRT_2) * (-x).exp() * (x.cos() + x.sin())
        });
        Self { g }
    }

    /// g(m); 0 beyond [`MAX_LAG`].
    pub fn at(&self, lag: usize) -> f64 {
        self.g.get(lag).copied().unwrap_or(0.0)
    }

    /// α = Σ_{m∈ℤ} g(m): the held samples' Δv variance over S·T (1 for white samples).
    pub fn alpha(&self) -> f64 {
        self.g[0] + 2.0 * self.g[1..].iter().sum::<f64>()
    }

    /// E_k: the extra Δv variance, in units of S·p, of k missing samples bridged by holds.
    pub fn excess(&self, missing: usize) -> f64 {
        let k = missing as f64;
        let d = |i: usize| if i == 0 || i == missing + 1 { k / 2.0 } else { -1.0 };
        let n = missing + 2;
        (0..n)
            .flat_map(|i| (0..n).map(move |j| (i, j)))
            .map(|(i, j)| d(i) * d(j) * self.at(i.abs_diff(j)))
            .sum()
    }

    /// w_k: the factor on the continuous-white noise shape of a span bridging k missing samples.
    pub fn bridge_weight(&self, missing: usize) -> f64 {
        if missing == 0 {
            return 1.0;
        }
        1.0 + self.excess(missing) / (self.alpha() * (missing as f64 + 1.0))
    }
}

/// Largest cutoff × period searched; above it (cutoff near Nyquist) the samples are as good as
/// white for the bridge (w₁ within 3 % of 1.75).
const MAX_CUTOFF_TIMES_PERIOD: f64 = 0.5;
/// Smallest cutoff × period searched.
const MIN_CUTOFF_TIMES_PERIOD: f64 = 0.01;
/// Second differences needed before the data's correlation replaces the white default.
pub const MIN_SECOND_DIFFERENCES: u64 = 200;

/// The lag-1 autocorrelation of the second differences of samples with correlation `g`.
fn second_difference_correlation(c: &SampleCorrelation) -> f64 {
    let w = [-0.5, 1.0, -0.5];
    let cov = |shift: i64| -> f64 {
        let mut sum = 0.0;
        for (i, wi) in w.iter().enumerate() {
            for (j, wj) in w.iter().enumerate() {
                sum += wi * wj * c.at((i as i64 + shift - j as i64).unsigned_abs() as usize);
            }
        }
        sum
    };
    cov(1) / cov(0)
}

/// Running sums of the IMU samples' second differences, per body axis, from which the samples'
/// correlation is read (see the module documentation).
#[derive(Debug, Clone, Default)]
pub struct SecondDifferences {
    /// The last two samples (body specific force, m/s²), when regularly spaced.
    last: Vec<[f64; 3]>,
    /// The previous second difference, when its samples and this one's are consecutive.
    prev_e: Option<[f64; 3]>,
    sum_e2: f64,
    sum_e_e1: f64,
    count: u64,
}

impl SecondDifferences {
    /// One sample; `regular` is false when it does not follow the previous one by one nominal
    /// period (a gap, a lost sample, the first sample): the differences start again.
    pub fn push(&mut self, f_body_mps2: [f64; 3], regular: bool) {
        if !regular {
            self.last.clear();
            self.prev_e = None;
        }
        if self.last.len() == 2 {
            let e: [f64; 3] = std::array::from_fn(|a| self.last[1][a] - 0.5 * (self.last[0][a] + f_body_mps2[a]));
            if let Some(p) = self.prev_e {
                // Both members of the pair in the variance: normalising by every difference
                // instead biases r towards 0 by (L − 3)/(L − 2) in runs of L samples between
                // losses (−0.58 instead of −2/3 for white samples at 10 % loss, measured).
                self.sum_e_e1 += (0..3).map(|a| e[a] * p[a]).sum::<f64>();
                self.sum_e2 += 0.5 * (0..3).map(|a| e[a] * e[a] + p[a] * p[a]).sum::<f64>();
                self.count += 1;
            }
            self.prev_e = Some(e);
            self.last.remove(0);
        }
        self.last.push(f_body_mps2);
    }

    /// The lag-1 autocorrelation of the second differences so far; `None` before
    /// [`MIN_SECOND_DIFFERENCES`] pairs or without any variation.
    pub fn lag1_correlation(&self) -> Option<f64> {
        (self.count >= MIN_SECOND_DIFFERENCES && self.sum_e2 > 0.0).then(|| self.sum_e_e1 / self.sum_e2)
    }

    /// The samples' correlation on the grid: the 2nd-order Butterworth whose second differences
    /// correlate as the data's do, white until enough data or when r is at the white value.
    pub fn correlation(&self) -> SampleCorrelation {
        match self.lag1_correlation() {
            Some(r) => SampleCorrelation::matching_second_difference_correlation(r),
            None => SampleCorrelation::white(),
        }
    }
}

impl SampleCorrelation {
    /// The 2nd-order Butterworth correlation (cutoff × period in 0.01–0.5) whose second
    /// differences have lag-1 autocorrelation `r`; white below the range's end (r of
    /// cutoffs near Nyquist). r decreases with the cutoff on that range (bisection).
    pub fn matching_second_difference_correlation(r: f64) -> Self {
        let at = |x: f64| second_difference_correlation(&Self::butterworth2(x, 1.0));
        if !r.is_finite() || r <= at(MAX_CUTOFF_TIMES_PERIOD) {
            return Self::white();
        }
        let (mut lo, mut hi) = (MIN_CUTOFF_TIMES_PERIOD, MAX_CUTOFF_TIMES_PERIOD);
        if r >= at(lo) {
            return Self::butterworth2(lo, 1.0);
        }
        for _ in 0..40 {
            let mid = 0.5 * (lo + hi);
            if at(mid) > r {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        Self::butterworth2(0.5 * (lo + hi), 1.0)
    }
}

impl Default for SampleCorrelation {
    fn default() -> Self {
        Self::white()
    }
}

/// Number of samples missing in a spacing of `dt_us` on a grid of nominal period `period_us`:
/// k when the spacing is within [`GRID_TOLERANCE`] of (k + 1) periods, else 0.
pub fn missing_samples(dt_us: u64, period_us: u64) -> usize {
    if period_us == 0 {
        return 0;
    }
    let periods = dt_us as f64 / period_us as f64;
    let whole = periods.round();
    if whole < 2.0 || (periods - whole).abs() > GRID_TOLERANCE {
        return 0;
    }
    whole as usize - 1
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn white_samples_excess_is_k_squared_over_two_plus_k() {
        let w = SampleCorrelation::white();
        assert_eq!(w.alpha(), 1.0);
        for k in 1..6 {
            let kf = k as f64;
            assert!((w.excess(k) - (kf * kf / 2.0 + kf)).abs() < 1e-12);
        }
        // One lost sample: the neighbours' 1.5 p holds carry 2·1.5² = 4.5 S p where the model
        // had 3 S p for the three periods; over the bridged 2 p that is w = (2 + 1.5)/2.
        assert!((w.bridge_weight(1) - 1.75).abs() < 1e-12);
        assert_eq!(w.bridge_weight(0), 1.0);
    }

    /// Oracle: the closed form against a direct sum over a long grid of the variance of held
    /// samples, lossless and with one sample missing (Σ h_i h_j Cov(z_i, z_j)).
    #[test]
    fn butterworth_excess_matches_the_variance_of_the_holds() {
        let (fc, p) = (20.0, 0.01);
        let c = SampleCorrelation::butterworth2(fc, p);
        // The IMU-sampling factor of the same filter (Poisson summation, computed in the
        // frequency domain there): the time-domain α agrees.
        let factor = crate::ingest::imu_filter::delta_v_variance_factor(1.0 / p, fc, 2);
        assert!((c.alpha() - factor).abs() < 1e-3, "{} vs {factor}", c.alpha());
        let n = 41;
        let k = 20;
        let var = |h: &[f64]| -> f64 {
            (0..n)
                .flat_map(|i| (0..n).map(move |j| (i, j)))
                .map(|(i, j)| h[i] * h[j] * c.at(i.abs_diff(j)))
                .sum::<f64>()
        };
        let lossless = vec![1.0; n];
        let mut lossy = lossless.clone();
        lossy[k] = 0.0;
        lossy[k - 1] = 1.5;
        lossy[k + 1] = 1.5;
        let direct = var(&lossy) - var(&lossless);
        assert!((direct - c.excess(1)).abs() < 1e-9, "{direct} vs {}", c.excess(1));
        // 1.5 − 2ρ₁ + 0.5ρ₂ times g(0) ≈ 0.444 (numerical integration of |H|²: 0.181).
        assert!((c.excess(1) - 0.181).abs() < 2e-3, "{}", c.excess(1));
    }

    /// Oracle: second differences of simulated samples (an independent AR filter: the
    /// bilinear 2nd-order Butterworth of `diagnostics::butterworth_coefficients`' form, written
    /// out here) give back the bridge weight of the filter that made them.
    #[test]
    fn the_data_s_second_differences_give_the_bridge_weight_of_their_filter() {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(11);
        // White samples: r = −2/3, w₁ = 1.75.
        let mut d = SecondDifferences::default();
        assert_eq!(d.correlation(), SampleCorrelation::white());
        for _ in 0..20_000 {
            let z: [f64; 3] = std::array::from_fn(|_| rng.random::<f64>() - 0.5);
            d.push(z, true);
        }
        let r = d.lag1_correlation().unwrap();
        assert!((r + 2.0 / 3.0).abs() < 0.02, "{r}");
        // Regression: the same white samples in short runs between losses (every 8th lost)
        // read −0.58 when the variance counted differences without a pair.
        let mut runs = SecondDifferences::default();
        for i in 0..40_000 {
            let z: [f64; 3] = std::array::from_fn(|_| rng.random::<f64>() - 0.5);
            runs.push(z, i % 8 != 0);
        }
        let r_runs = runs.lag1_correlation().unwrap();
        assert!((r_runs + 2.0 / 3.0).abs() < 0.02, "{r_runs}");
        assert!((d.correlation().bridge_weight(1) - 1.75).abs() < 0.05);
        // 20 Hz low-pass at a 1 kHz internal rate, sampled at 100 Hz.
        let (fs, fc) = (1000.0_f64, 20.0_f64);
        let (b, a) = crate::ingest::imu_filter::butterworth2_bilinear(fs, fc);
        let mut d = SecondDifferences::default();
        let (mut x, mut y) = ([[0.0; 3]; 2], [[0.0; 3]; 2]);
        for i in 0..400_000 {
            let u: [f64; 3] = std::array::from_fn(|_| rng.random::<f64>() - 0.5);
            let out: [f64; 3] = std::array::from_fn(|j| {
                b[0] * u[j] + b[1] * x[0][j] + b[2] * x[1][j] - a[0] * y[0][j] - a[1] * y[1][j]
            });
            x = [u, x[0]];
            y = [out, y[0]];
            if i % 10 == 0 && i > 1000 {
                d.push(out, true);
            }
        }
        let want = SampleCorrelation::butterworth2(fc, 0.01).bridge_weight(1);
        let got = d.correlation().bridge_weight(1);
        assert!((got - want).abs() < 0.03, "{got} vs {want}");
    }

    #[test]
    fn only_whole_periods_count_as_missing_samples() {
        assert_eq!(missing_samples(10_000, 10_000), 0);
        assert_eq!(missing_samples(13_000, 10_000), 0);
        assert_eq!(missing_samples(20_000, 10_000), 1);
        assert_eq!(missing_samples(21_000, 10_000), 1);
        assert_eq!(missing_samples(30_500, 10_000), 2);
        assert_eq!(missing_samples(25_000, 10_000), 0);
        assert_eq!(missing_samples(20_000, 0), 0);
    }
}
