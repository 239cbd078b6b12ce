//! Online maximum-likelihood estimation of S_v: a recursive prediction-error (Gauss–Newton)
//! method on θ_a = ln S_v,a driven by the Kalman filter's sensitivity equations.
//!
//! The filter ([`crate::kalman`]) runs with the current Ŝ_v. Its innovations `e` and their
//! predicted variances `s` give the Gaussian log-likelihood `ℓ(θ) = −½ Σ [ln 2πs + e²/s]`, and the
//! derivatives of the filter with respect to θ (Gupta & Mehra 1974) give its gradient. Per scalar
//! measurement row, sequentially, with `'_a` meaning ∂/∂θ_a:
//!
//! ```text
//! e = z − h x̂⁻,  s = h P⁻ hᵀ + r,  e'_a = −h x̂'_a,  s'_a = h P'_a hᵀ
//! g_a  += −½ [s'_a/s + 2 e'_a e/s − e² s'_a/s²]                     (score)
//! I_ab += ½ s'_a s'_b/s² + e'_a e'_b/s                                (Gauss–Newton information)
//! K = P⁻h/s,  K'_a = (P'_a h − K s'_a)/s
//! x̂'_a ← (I − K hᵀ) x̂'_a + K'_a e,  P'_a ← (I − K hᵀ) P'_a (I − K hᵀ)ᵀ
//! ```
//!
//! and over each interval `x̂'_a ← F x̂'_a`, `P'_a ← F P'_a Fᵀ + S_v,a ∂Q/∂S_v,a` (because
//! `∂Q/∂θ_a = S_v,a · q_a_shape[a]`). After every epoch the parameter takes one Gauss–Newton
//! step with the information accumulated so far (the recursive prediction-error method of Ljung
//! & Söderström 1983, with their forgetting profile):
//!
//! ```text
//! R_k = λ_k (R_{k−1} − R₀) + R₀ + I_k,   1 − λ_k = 0.1 · 0.99^(k−1)
//! Δ_k = R_k⁻¹ g_k,   Ŝ_v,a ← Ŝ_v,a (1 + Δ_k,a)      (|Δ ln Ŝ_v,a| ≤ 0.5, Ŝ_v ∈ [1e−14, 1e3])
//! ```
//!
//! `R₀` is a weak prior information (σ(ln S_v) = 2, worth a few epochs of data) so the first
//! steps are tame; the clamps keep a wild start from blowing up; a step whose `R_k` is not
//! positive definite is skipped. To first order `R_k (θ_k − θ*)` is the discounted sum of the
//! scores at the truth, as for the batch maximum-likelihood estimate (Åström 1980), so the
//! recursion is asymptotically efficient, and the standard error it reports is the delta-method
//! `Ŝ_v,a · √(R_k⁻¹)_aa`.
//!
//! **Bias: where the step is applied.** Since `∂/∂θ = S ∂/∂S`, `Δ` is also the relative
//! Gauss–Newton step in S. Applying it in ln S (`θ ← θ + Δ`) adds the convexity of `e^Δ` to every
//! step; seeded runs measured a bias of ≈ +3 σ² in relative terms (+1.5 % after 9 000 epochs of
//! the GPS-grade case, σ = 7 %), shrinking as 1/N. Applied in S as above the bias was not
//! measurable. (Keeping R in S units, `Σ I_θ / Ŝ²`, was far worse: it over-weights epochs when Ŝ
//! was low, and Ŝ ended 40–70 % low.)
//!
//! **Bias: the early transient.** While Ŝ is far too large the model believes every innovation
//! is process noise and each row carries ≈ ½ of information in θ: the approach from a start 100×
//! too large piled up information worth hundreds of true epochs, computed at the wrong θ, and
//! left +3–4 % after 9 000 GPS-grade epochs. The forgetting profile above discounts the first
//! ≈ 300 epochs' information (by e^−10 in total), which removed that bias at a cost of ≈ 1–2 % of
//! the information of a 10⁴-epoch record. `R₀` is kept as a floor: forgetting it too let R shrink
//! to a few epochs' worth, the steps became large random multiplicative steps, and ln Ŝ drifted
//! into the region where the likelihood is flat in ln S (Ŝ → 0) and stayed there. Residual
//! limit: from 10⁴× too small (GPS grade) the flat region takes ≈ 1000 epochs to leave and
//! +2 % remains after 9 000 epochs.
//!
//! **Time-varying models.** Every epoch uses its own `F`, input and noise shapes, so irregular
//! intervals and axis-coupling shapes (rotating frames) are exact. A `None` interval (first epoch
//! of a stack) or [`VrwEstimator::restart`] re-initialises the filter and its sensitivities
//! (`x̂' = 0`, `P' = 0`: the prior does not depend on θ) and keeps θ and `R`.
//!
//! **What is approximated.** The sensitivities are propagated along the trajectory of changing
//! θ_k rather than recomputed at the final θ (the usual recursive approximation, which fades as
//! the filter forgets); the information uses the observed `e'_a e'_b` in place of its
//! expectation; the first epoch of each stack only initialises the state and adds no likelihood.
//!
//! References: L. Ljung and T. Söderström, *Theory and Practice of Recursive Identification*,
//! MIT Press, 1983; N. K. Gupta and R. K. Mehra, "Computational aspects of maximum likelihood
//! estimation and reduction in sensitivity function calculations", IEEE Trans. Automatic Control
//! 19(6), 1974; K. J. Åström, "Maximum likelihood and prediction error methods", Automatica 16,
//! 1980.
//!
//! Symbol map: `dx[a]` = x̂'_a, `dp[a]` = P'_a, `theta` = θ = ln Ŝ_v, `info` = R_k, `prior_info` = R₀,
//! `forgetting` = 1 − λ_k.

use nalgebra::{SMatrix, SVector};

use super::{EstimateError, Method, RowInnovation, Setup, SvEstimate, VrwEstimator};
use crate::kalman::{FilterError, KalmanState};
use crate::model::{Interval, Observation, ScalarObs};
use crate::sensitivity::CovarianceSensitivity;

/// Smallest Ŝ_v the estimator will report (m²/s³).
pub const MIN_S_V_M2S3: f64 = 1e-14;
/// Largest Ŝ_v the estimator will report (m²/s³).
pub const MAX_S_V_M2S3: f64 = 1e3;

/// Tuning of the recursion; the defaults are what `--method ml` uses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MlOptions {
    /// Prior standard deviation of ln S_v: the weak prior information R₀ = 1/σ² per axis.
    pub prior_std_ln_s: f64,
    /// Largest change of ln S_v,a in one epoch.
    pub max_step_ln_s: f64,
    /// Forgetting 1 − λ₁ of the accumulated information at the first epoch.
    pub forgetting_initial: f64,
    /// Decay λ₀ of the forgetting per epoch: 1 − λ_k = (1 − λ₁) λ₀^(k−1).
    pub forgetting_decay: f64,
    /// Keep θ fixed at the initial Ŝ_v: the filter, likelihood, score and information still run.
    pub frozen: bool,
}

impl Default for MlOptions {
    fn default() -> Self {
        Self {
            prior_std_ln_s: 2.0,
            max_step_ln_s: 0.5,
            forgetting_initial: 0.1,
            forgetting_decay: 0.99,
            frozen: false,
        }
    }
}

/// The log-likelihood of a record at fixed S_v, with its gradient and information in θ = ln S_v.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LikelihoodAndScore<const A: usize> {
    /// ℓ = −½ Σ [ln 2πs + e²/s] over every scalar row after the first epoch of each stack.
    pub log_likelihood: f64,
    /// ∂ℓ/∂θ_a.
    pub score: SVector<f64, A>,
    /// Σ [½ s'_a s'_b/s² + e'_a e'_b/s], the Gauss–Newton information in θ.
    pub information: SMatrix<f64, A, A>,
}

impl<const A: usize> LikelihoodAndScore<A> {
    fn zero() -> Self {
        Self {
            log_likelihood: 0.0,
            score: SVector::zeros(),
            information: SMatrix::zeros(),
        }
    }

    fn add(&mut self, other: &Self) {
        self.log_likelihood += other.log_likelihood;
        self.score += other.score;
        self.information += other.information;
    }
}

/// The Kalman filter together with its derivatives with respect to θ.
#[derive(Debug, Clone)]
struct SensitivityFilter<const N: usize, const A: usize> {
    kf: KalmanState<N>,
    /// x̂'_a = ∂x̂/∂θ_a.
    dx: [SVector<f64, N>; A],
    /// P'_a = ∂P/∂θ_a.
    cov: CovarianceSensitivity<N, A>,
}

#[allow(non_snake_case)]
impl<const N: usize, const A: usize> SensitivityFilter<N, A> {
    fn first(obs: &Observation<N>, prior_std: &SVector<f64, N>) -> Self {
        Self {
            kf: KalmanState::from_first_observation(obs, prior_std),
            dx: [SVector::zeros(); A],
            cov: CovarianceSensitivity::zero(),
        }
    }

    /// x̂⁻ = F x̂ + u, P⁻ = F P Fᵀ + Q; x̂'_a ← F x̂'_a, P'_a ← F P'_a Fᵀ + S_a ∂Q/∂S_a.
    fn predict(&mut self, iv: &Interval<N, A>, s_v: &[f64; A]) {
        self.kf.predict_interval(iv, s_v);
        for dx in &mut self.dx {
            *dx = iv.f * *dx;
        }
        self.cov.predict(iv, s_v);
    }

    /// One scalar row: the likelihood terms it adds, then the filter and sensitivity updates.
    fn update(
        &mut self,
        obs: &ScalarObs<N>,
        row: usize,
        innovations: &mut Vec<RowInnovation>,
    ) -> Result<LikelihoodAndScore<A>, FilterError> {
        let h = &obs.h;
        let ph = self.kf.p * h;
        let s = h.dot(&ph) + obs.r;
        let e = obs.z - h.dot(&self.kf.x);
        let K = ph / s;
        let sens = self.cov.at_row(h);
        let ds = sens.ds;
        let de = SVector::<f64, A>::from_fn(|a, _| -h.dot(&self.dx[a]));
        // Innovation-form likelihood and its θ-derivatives (Gupta & Mehra 1974).
        let mut terms = LikelihoodAndScore::zero();
        terms.log_likelihood = -0.5 * ((2.0 * std::f64::consts::PI * s).ln() + e * e / s);
        terms.score = -0.5 * (ds / s + de * (2.0 * e / s) - ds * (e * e / (s * s)));
        terms.information = ds * ds.transpose() * (0.5 / (s * s)) + de * de.transpose() / s;

        // The shared filter checks s and e and does the Joseph update of x̂ and P.
        innovations.push(RowInnovation::of(obs, self.kf.update_scalar(obs, row)?));
        for (a, dx) in self.dx.iter_mut().enumerate() {
            // x̂'_a ← (I − K hᵀ) x̂'_a + K'_a e.
            *dx += K * de[a] + sens.gain_derivative(a, &K, s) * e;
        }
        self.cov.update(&K, &sens);
        if !(terms.log_likelihood.is_finite()
            && terms.score.iter().all(|v| v.is_finite())
            && terms.information.iter().all(|v| v.is_finite()))
        {
            return Err(FilterError::NonFinite {
                what: "likelihood sensitivity",
            });
        }
        Ok(terms)
    }

    /// One whole epoch after the first of a stack.
    fn epoch(
        &mut self,
        iv: &Interval<N, A>,
        obs: &Observation<N>,
        s_v: &[f64; A],
        innovations: &mut Vec<RowInnovation>,
    ) -> Result<LikelihoodAndScore<A>, FilterError> {
        self.predict(iv, s_v);
        let mut terms = LikelihoodAndScore::zero();
        innovations.clear();
        for (i, row) in obs.rows.iter().enumerate() {
            terms.add(&self.update(row, i, innovations)?);
        }
        Ok(terms)
    }
}

/// The recursive maximum-likelihood estimator of S_v for `A` axes with `N = 3·A` states.
#[derive(Debug, Clone)]
pub struct MaximumLikelihood<const N: usize, const A: usize> {
    options: MlOptions,
    prior_std: SVector<f64, N>,
    filter: Option<SensitivityFilter<N, A>>,
    /// θ = ln Ŝ_v.
    theta: SVector<f64, A>,
    /// R₀, the prior information in θ.
    prior_info: SMatrix<f64, A, A>,
    /// R_k = R₀ + Σ_j w_j I_j, the discounted information in θ.
    info: SMatrix<f64, A, A>,
    /// 1 − λ for the next epoch.
    forgetting: f64,
    /// Likelihood, score and information summed over every epoch so far.
    totals: LikelihoodAndScore<A>,
    /// Scalar rows that have contributed to the likelihood.
    rows_used: u64,
    /// The last epoch's innovations, for the diagnostics.
    innovations: Vec<RowInnovation>,
}

impl<const N: usize, const A: usize> MaximumLikelihood<N, A> {
    /// An estimator that starts from `setup`'s initial Ŝ_v and prior, with default options.
    pub fn new(setup: &Setup<N, A>) -> Self {
        Self::with_options(setup, MlOptions::default())
    }

    /// An estimator with explicit tuning (for example `frozen`, to evaluate the likelihood at a
    /// fixed Ŝ_v).
    pub fn with_options(setup: &Setup<N, A>, options: MlOptions) -> Self {
        let theta = SVector::<f64, A>::from_fn(|a, _| clamp_theta(setup.initial_s_v_m2s3[a].ln()));
        let prior_info = SMatrix::<f64, A, A>::identity() / (options.prior_std_ln_s * options.prior_std_ln_s);
        Self {
            options,
            prior_std: setup.prior_std,
            filter: None,
            theta,
            prior_info,
            info: prior_info,
            forgetting: options.forgetting_initial,
            totals: LikelihoodAndScore::zero(),
            rows_used: 0,
            innovations: Vec::new(),
        }
    }

    /// Ŝ_v per axis (m²/s³) that the filter uses now: exp θ.
    pub fn s_v_m2s3(&self) -> [f64; A] {
        std::array::from_fn(|a| self.theta[a].exp())
    }

    /// θ = ln Ŝ_v (ln of m²/s³).
    pub fn theta(&self) -> SVector<f64, A> {
        self.theta
    }

    /// The accumulated (discounted) information in θ, R_k; its inverse is the covariance of θ̂.
    pub fn information(&self) -> SMatrix<f64, A, A> {
        self.info
    }

    /// Log-likelihood, score and information summed over every epoch so far, each evaluated at
    /// the θ in use at its epoch (with `frozen` options: the exact values at the initial Ŝ_v).
    pub fn totals(&self) -> LikelihoodAndScore<A> {
        self.totals
    }

    /// Forgets the information accumulated so far (R_k ← R₀, forgetting profile from its start)
    /// and keeps Ŝ_v: the estimator then learns again as if starting from Ŝ_v, for example after
    /// the data it will see changed (a new feedback latency).
    pub fn forget_information(&mut self) {
        self.info = self.prior_info;
        self.forgetting = self.options.forgetting_initial;
        self.rows_used = 0;
    }

    /// R_k = λ_k (R_{k−1} − R₀) + R₀ + I_k: the data part is discounted, the prior is kept as a floor.
    fn accumulate(&mut self, information: &SMatrix<f64, A, A>) {
        let lambda = 1.0 - self.forgetting;
        self.forgetting *= self.options.forgetting_decay;
        self.info = (self.info - self.prior_info) * lambda + self.prior_info + information;
    }

    /// One Gauss–Newton step Δ = R_k⁻¹ g_k, applied to S (Ŝ ← Ŝ (1 + Δ)) with |Δ ln Ŝ| clamped;
    /// skipped when R_k is not positive definite.
    fn update_theta(&mut self, score: &SVector<f64, A>) {
        let Some(chol) = self.info.cholesky() else {
            return;
        };
        let step = chol.solve(score);
        let max = self.options.max_step_ln_s;
        for a in 0..A {
            if step[a].is_nan() {
                continue;
            }
            // ∂/∂θ = S ∂/∂S, so Δ is the relative Gauss–Newton step in S; a step past zero is a
            // full clamped step down.
            let ratio = 1.0 + step[a];
            let d_theta = if ratio > 0.0 { ratio.ln().clamp(-max, max) } else { -max };
            self.theta[a] = clamp_theta(self.theta[a] + d_theta);
        }
    }
}

fn clamp_theta(theta: f64) -> f64 {
    if theta.is_nan() {
        return MIN_S_V_M2S3.ln();
    }
    theta.clamp(MIN_S_V_M2S3.ln(), MAX_S_V_M2S3.ln())
}

impl<const N: usize, const A: usize> VrwEstimator<N, A> for MaximumLikelihood<N, A> {
    fn step(&mut self, interval: Option<&Interval<N, A>>, obs: &Observation<N>) -> Result<(), EstimateError> {
        let (Some(filter), Some(iv)) = (self.filter.as_ref(), interval) else {
            self.filter = Some(SensitivityFilter::first(obs, &self.prior_std));
            self.innovations.clear();
            return Ok(());
        };
        // Work on a copy so a refused epoch leaves the estimator as it was.
        let mut next = filter.clone();
        let terms = next.epoch(iv, obs, &self.s_v_m2s3(), &mut self.innovations)?;
        self.filter = Some(next);
        self.totals.add(&terms);
        self.accumulate(&terms.information);
        self.rows_used += obs.rows.len() as u64;
        if !self.options.frozen {
            self.update_theta(&terms.score);
        }
        Ok(())
    }

    fn restart(&mut self) {
        self.filter = None;
    }

    fn s_v(&self) -> [SvEstimate; A] {
        let s_v = self.s_v_m2s3();
        let var_theta = match (self.rows_used, self.info.cholesky()) {
            (1.., Some(chol)) => chol.inverse().diagonal(),
            _ => SVector::repeat(f64::INFINITY),
        };
        // Delta method: std(Ŝ) = Ŝ · std(θ̂).
        std::array::from_fn(|a| SvEstimate {
            s_v_m2s3: s_v[a],
            std_m2s3: s_v[a] * var_theta[a].max(0.0).sqrt(),
        })
    }

    fn state(&self) -> &KalmanState<N> {
        &self.filter.as_ref().expect("state() is called after the first step").kf
    }

    fn method(&self) -> Method {
        Method::Ml
    }

    fn log_likelihood(&self) -> Option<f64> {
        Some(self.totals.log_likelihood)
    }

    fn frozen_copy(&self) -> Option<Box<dyn VrwEstimator<N, A> + Send>> {
        let mut copy = self.clone();
        copy.options.frozen = true;
        Some(Box::new(copy))
    }

    fn innovations(&self) -> &[RowInnovation] {
        &self.innovations
    }
}

/// The exact log-likelihood of a record at fixed `s_v_m2s3`, with its score and information in
/// θ = ln S_v: the filter and its sensitivities run without any parameter update.
///
/// `epochs` are (interval from the previous epoch, feedback) pairs; a `None` interval starts a
/// stack, whose first epoch only initialises the state from `prior_std` and adds no likelihood.
pub fn log_likelihood_and_score<'a, const N: usize, const A: usize>(
    epochs: impl IntoIterator<Item = (Option<&'a Interval<N, A>>, &'a Observation<N>)>,
    s_v_m2s3: &[f64; A],
    prior_std: &SVector<f64, N>,
) -> Result<LikelihoodAndScore<A>, EstimateError> {
    let mut filter: Option<SensitivityFilter<N, A>> = None;
    let mut totals = LikelihoodAndScore::zero();
    for (interval, obs) in epochs {
        match (filter.as_mut(), interval) {
            (Some(f), Some(iv)) => totals.add(&f.epoch(iv, obs, s_v_m2s3, &mut Vec::new())?),
            _ => filter = Some(SensitivityFilter::first(obs, prior_std)),
        }
    }
    Ok(totals)
}
