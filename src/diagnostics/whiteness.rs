//! Whiteness of one component's normalised innovations: sample autocorrelation over lags
//! 1…[`MAX_LAG`] and the Ljung–Box portmanteau test, online with bounded memory.
//!
//! Under the model z_t = e_t/√s_t is white with zero mean and unit variance, so the sample
//! autocorrelation is taken about zero (the known mean; a bias in the innovations then shows up
//! as correlation at every lag, which is what it is):
//!
//! ```text
//! r_k = Σ_{t>k} z_t z_{t−k} / Σ_t z_t²,    Q(h) = n (n + 2) Σ_{k=1}^{h} r_k² / (n − k)  ~  χ²(h)
//! ```
//!
//! (G. M. Ljung and G. E. P. Box, "On a measure of lack of fit in time series models",
//! Biometrika 65(2), 1978.) The memory is the last [`MAX_LAG`] values and one running sum per lag.
//! White innovations have r_k ≈ ±1/√n; GPS velocity errors with τ ≈ 1 s gave r_1 = 0.54–0.74 on
//! real flights.

use serde::Serialize;

use super::stats::chi2_sf;

/// Innovations needed per lag of the Ljung–Box test.
pub const SAMPLES_PER_LAG: usize = 5;
/// Largest lag tested (epochs).
pub const MAX_LAG: usize = 10;

/// Running lag products of one component's normalised innovations.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Autocorrelation {
    /// The last values, newest at `head − 1` (ring buffer).
    recent: [f64; MAX_LAG],
    head: usize,
    held: usize,
    samples: u64,
    sum_sq: f64,
    /// Σ z_t z_{t−k} for k = 1…MAX_LAG (index k − 1).
    sum_lag: [f64; MAX_LAG],
}

/// The whiteness test of one component.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct WhitenessResult {
    /// Normalised innovations seen.
    pub samples: u64,
    /// r_k for k = 1… (as many lags as were tested).
    pub autocorrelation: Vec<f64>,
    /// The Ljung–Box statistic over those lags.
    pub ljung_box_q: f64,
    /// Its p-value, P(χ²(h) > Q).
    pub p_value: f64,
    /// The level the test was run at.
    pub alpha: f64,
    /// True unless p < alpha.
    pub pass: bool,
}

impl Autocorrelation {
    /// Adds the next normalised innovation.
    pub fn push(&mut self, z: f64) {
        for k in 1..=self.held {
            let idx = (self.head + MAX_LAG - k) % MAX_LAG;
            self.sum_lag[k - 1] += z * self.recent[idx];
        }
        self.recent[self.head] = z;
        self.head = (self.head + 1) % MAX_LAG;
        self.held = (self.held + 1).min(MAX_LAG);
        self.samples += 1;
        self.sum_sq += z * z;
    }

    /// Forgets the lag history (not the sums): the next value has no predecessor. For a break in
    /// the sequence that must not be read as a lag.
    pub fn break_sequence(&mut self) {
        self.held = 0;
    }

    /// Values seen.
    pub fn samples(&self) -> u64 {
        self.samples
    }

    /// r_k, k = 1…MAX_LAG; NaN before any value.
    pub fn r(&self, k: usize) -> f64 {
        self.sum_lag[k - 1] / self.sum_sq
    }

    /// Σ_{k=1}^{h} r_k², what [`super::nis::NisAccumulator::result`] needs for its effective
    /// sample size; 0 before there are values.
    pub fn sum_r2(&self, lags: usize) -> f64 {
        if self.sum_sq <= 0.0 {
            return 0.0;
        }
        (1..=lags.min(MAX_LAG)).map(|k| self.r(k).powi(2)).sum()
    }

    /// The Ljung–Box statistic Q(h).
    pub fn ljung_box_q(&self, lags: usize) -> f64 {
        let n = self.samples as f64;
        n * (n + 2.0) * (1..=lags).map(|k| self.r(k).powi(2) / (n - k as f64)).sum::<f64>()
    }

    /// The test over lags 1…`lags` at level `alpha`; `None` while there are fewer than
    /// 5·`lags` values (the χ² approximation needs n ≫ h).
    pub fn result(&self, lags: usize, alpha: f64) -> Option<WhitenessResult> {
        let lags = lags.clamp(1, MAX_LAG);
        if self.samples < (SAMPLES_PER_LAG * lags) as u64 || self.sum_sq <= 0.0 {
            return None;
        }
        let q = self.ljung_box_q(lags);
        let p = chi2_sf(q, lags as f64);
        Some(WhitenessResult {
            samples: self.samples,
            autocorrelation: (1..=lags).map(|k| self.r(k)).collect(),
            ljung_box_q: q,
            p_value: p,
            alpha,
            pass: p >= alpha,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};

    #[derive(serde::Deserialize)]
    struct Oracle {
        z: Vec<f64>,
        r: Vec<f64>,
        q: Vec<f64>,
        p_even: std::collections::BTreeMap<String, f64>,
    }

    #[test]
    fn matches_the_numpy_oracle() {
        // tests/fixtures/diagnostics/ljung_box.py wrote this: an AR(1) series, its r_k, Q(h), p.
        let o: Oracle = serde_json::from_str(include_str!("../../tests/fixtures/diagnostics/ljung_box.json")).unwrap();
        let mut acc = Autocorrelation::default();
        for z in &o.z {
            acc.push(*z);
        }
        for k in 1..=MAX_LAG {
            assert!((acc.r(k) - o.r[k - 1]).abs() < 1e-12, "r_{k}");
            assert!((acc.ljung_box_q(k) - o.q[k - 1]).abs() < 1e-9 * o.q[k - 1], "Q({k})");
        }
        for (h, p) in &o.p_even {
            let h: usize = h.parse().unwrap();
            let got = acc.result(h, 0.01).unwrap();
            assert!((got.p_value - p).abs() < 1e-9 * p, "p({h}) {} vs {p}", got.p_value);
            assert!(!got.pass, "an AR(1) with φ = 0.3 over 600 samples is not white");
        }
    }

    #[test]
    fn white_noise_is_refused_at_the_stated_rate() {
        // 1000 seeded white series of 400 values at α = 0.05: refusals ~ Binomial(1000, 0.05),
        // 50 ± 6.9; accept ±4σ (the χ² approximation is asymptotic, good at n/h = 40).
        let mut rng = rand::rngs::StdRng::seed_from_u64(11);
        let mut fails = 0;
        for _ in 0..1000 {
            let mut acc = Autocorrelation::default();
            for _ in 0..400 {
                acc.push(StandardNormal.sample(&mut rng));
            }
            if !acc.result(MAX_LAG, 0.05).unwrap().pass {
                fails += 1;
            }
        }
        assert!((fails as f64 - 50.0).abs() < 4.0 * 6.9, "{fails} refusals of 1000");
    }

    #[test]
    fn a_break_does_not_pair_values_across_it() {
        let mut acc = Autocorrelation::default();
        acc.push(1.0);
        acc.break_sequence();
        acc.push(1.0);
        assert_eq!(acc.r(1), 0.0);
        acc.push(1.0);
        assert_eq!(acc.r(1), 1.0 / 3.0);
        assert!(acc.result(2, 0.05).is_none(), "too few values for a test");
    }
}
