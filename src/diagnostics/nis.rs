//! Normalised innovation squared (NIS) of one feedback component, with the chi-square acceptance
//! interval of its mean.
//!
//! Under the model the normalised innovations z = e/√s are standard normal, so ν²/s = z² has mean
//! 1 and the mean of n of them is χ²(n)/n when they are independent (Bar-Shalom, Li, Kirubarajan,
//! *Estimation with Applications to Tracking and Navigation*, 2001, §5.4.2). When the z are
//! correlated with autocorrelation ρ_k, Cov(z_i², z_j²) = 2ρ²_{|i−j|}, so
//!
//! ```text
//! Var(mean z²) = (2/n) [1 + 2 Σ_k ρ_k²]  ⇒  n_eff = n / (1 + 2 Σ_{k=1}^{L} ρ_k²)
//! ```
//!
//! and the interval is [χ²_{α/2}(n_eff), χ²_{1−α/2}(n_eff)] / n_eff. The ρ_k come from
//! [`super::whiteness::Autocorrelation`] of the same component.

use serde::Serialize;

use super::stats::chi2_quantile;

/// Running sum of ν²/s for one component; bounded memory.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct NisAccumulator {
    samples: u64,
    sum: f64,
}

/// The NIS of one component tested against its acceptance interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct NisResult {
    /// Innovations seen.
    pub samples: u64,
    /// n_eff: the sample count the interval is computed for, given the autocorrelation.
    pub effective_samples: f64,
    /// Mean of ν²/s (1 under the model).
    pub mean: f64,
    /// Lower end of the acceptance interval of the mean.
    pub lower: f64,
    /// Upper end of the acceptance interval of the mean.
    pub upper: f64,
    /// Two-sided false-alarm probability the interval is sized for.
    pub alpha: f64,
    /// True when the mean lies inside the interval.
    pub pass: bool,
}

impl NisAccumulator {
    /// Adds one innovation `e` with predicted variance `s` (> 0).
    pub fn push(&mut self, e: f64, s: f64) {
        self.samples += 1;
        self.sum += e * e / s;
    }

    /// Adds everything `other` holds.
    pub fn merge(&mut self, other: &Self) {
        self.samples += other.samples;
        self.sum += other.sum;
    }

    /// Innovations seen.
    pub fn samples(&self) -> u64 {
        self.samples
    }

    /// Mean of ν²/s; NaN before any innovation.
    pub fn mean(&self) -> f64 {
        self.sum / self.samples as f64
    }

    /// The test at two-sided level `alpha`, with `sum_rho2` = Σ_{k=1}^{L} ρ_k² of the same
    /// component's normalised innovations (0 for independent ones). `None` before any sample.
    pub fn result(&self, sum_rho2: f64, alpha: f64) -> Option<NisResult> {
        self.result_with_extra_variance(sum_rho2, 0.0, alpha)
    }

    /// The test with `extra_var` added to the variance of the mean (the spread a frozen,
    /// estimated S_v adds: see [`super::held_out`]); n_eff = 2 / Var(mean).
    pub fn result_with_extra_variance(&self, sum_rho2: f64, extra_var: f64, alpha: f64) -> Option<NisResult> {
        if self.samples == 0 {
            return None;
        }
        let n = self.samples as f64;
        let var_mean = 2.0 * (1.0 + 2.0 * sum_rho2.max(0.0)) / n + extra_var.max(0.0);
        let n_eff = (2.0 / var_mean).max(1.0);
        let lower = chi2_quantile(alpha / 2.0, n_eff) / n_eff;
        let upper = chi2_quantile(1.0 - alpha / 2.0, n_eff) / n_eff;
        let mean = self.mean();
        Some(NisResult {
            samples: self.samples,
            effective_samples: n_eff,
            mean,
            lower,
            upper,
            alpha,
            pass: mean >= lower && mean <= upper,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};

    #[test]
    fn interval_is_the_chi_square_interval_for_independent_samples() {
        // Closed form for 2 degrees of freedom: χ²_p(2) = −2 ln(1 − p); with n = 1 the interval of
        // the mean is that of one χ²(1) sample, whose quantiles are squared normal quantiles.
        let mut acc = NisAccumulator::default();
        acc.push(1.0, 1.0);
        let r = acc.result(0.0, 0.05).unwrap();
        // χ²(1) quantiles at 0.025 and 0.975 are (Φ⁻¹(0.5125))² and (Φ⁻¹(0.9875))².
        assert!(
            (r.upper - 2.241_402_727_604_947_f64.powi(2)).abs() < 1e-6,
            "{}",
            r.upper
        );
        assert!(
            (r.lower - 0.031_337_982_021_426_f64.powi(2)).abs() < 1e-8,
            "{}",
            r.lower
        );
        let mut two = NisAccumulator::default();
        two.push(1.0, 1.0);
        two.push(1.0, 1.0);
        let r2 = two.result(0.0, 0.1).unwrap();
        assert!((r2.upper - (-2.0 * 0.05_f64.ln()) / 2.0).abs() < 1e-9);
        assert!((r2.lower - (-2.0 * 0.95_f64.ln()) / 2.0).abs() < 1e-9);
    }

    #[test]
    fn correlation_widens_the_interval_by_the_effective_count() {
        let mut acc = NisAccumulator::default();
        for _ in 0..1000 {
            acc.push(1.0, 1.0);
        }
        let white = acc.result(0.0, 0.01).unwrap();
        let corr = acc.result(0.5, 0.01).unwrap();
        assert!((corr.effective_samples - 500.0).abs() < 1e-9);
        assert!(corr.upper - corr.lower > 1.3 * (white.upper - white.lower));
    }

    #[test]
    fn white_unit_innovations_fail_at_the_stated_rate() {
        // 2000 seeded runs of 500 standard-normal innovations with s = 1 at α = 0.05: the
        // refusals are Binomial(2000, 0.05), 100 ± 9.7; accept 100 ± 4σ.
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let mut fails = 0;
        for _ in 0..2000 {
            let mut acc = NisAccumulator::default();
            for _ in 0..500 {
                let z: f64 = StandardNormal.sample(&mut rng);
                acc.push(2.0 * z, 4.0);
            }
            if !acc.result(0.0, 0.05).unwrap().pass {
                fails += 1;
            }
        }
        assert!((fails as f64 - 100.0).abs() < 4.0 * 9.75, "{fails} refusals of 2000");
    }

    #[test]
    fn a_variance_too_small_by_a_fifth_is_caught() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(8);
        let mut acc = NisAccumulator::default();
        for _ in 0..3000 {
            let z: f64 = StandardNormal.sample(&mut rng);
            acc.push(z, 0.8);
        }
        let r = acc.result(0.0, 0.001).unwrap();
        assert!(!r.pass && r.mean > r.upper, "{r:?}");
        assert!(acc.result(0.0, 0.001).is_some() && NisAccumulator::default().result(0.0, 0.1).is_none());
    }
}
