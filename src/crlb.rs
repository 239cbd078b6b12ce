//! The Cramér–Rao bound on S_v: the Fisher information of θ = ln S_v for a given model and
//! feedback geometry, from the Kalman filter's sensitivity equations at the true parameter.
//!
//! For Gaussian innovations `e ~ N(0, s)` the Fisher information of the record is
//! (Åström 1980; Gupta & Mehra 1974)
//!
//! ```text
//! I_ab = Σ_k Σ_rows [ ½ s'_a s'_b / s² + E(e'_a e'_b) / s ],   E(e'_a e'_b) = h Σ_ab hᵀ
//! ```
//!
//! with `'_a = ∂/∂θ_a`, `s'_a = h P'_a hᵀ` from the covariance sensitivities (deterministic), and
//! `Σ_ab = E[x̂'_a x̂'_bᵀ]` the second moment of the state sensitivities. At the true θ the
//! innovations are white with variance `s` and independent of the past, and `x̂'` is driven by
//! them alone (`x̂' = 0` at the start of a stack), so `Σ` follows exactly:
//!
//! ```text
//! update:  Σ_ab ← (I − K hᵀ) Σ_ab (I − K hᵀ)ᵀ + s K'_a K'_bᵀ,   K'_a = (P'_a h − K s'_a)/s
//!          P'_a ← (I − K hᵀ) P'_a (I − K hᵀ)ᵀ,   P ← (I − K hᵀ) P (I − K hᵀ)ᵀ + r K Kᵀ
//! predict: Σ_ab ← F Σ_ab Fᵀ,   P'_a ← F P'_a Fᵀ + S_a ∂Q/∂S_a,   P ← F P Fᵀ + Q
//! ```
//!
//! The known input and the measured values do not enter. The relative standard deviation of an
//! unbiased Ŝ_v,a is bounded below by `√(I⁻¹)_aa` (θ = ln S, so `std(Ŝ)/S = std(θ̂)`); the bound
//! on S itself is `diag(S) I⁻¹ diag(S)`.
//!
//! **Extrapolation.** Long records of a constant model are cheap: once the per-epoch increment
//! of `I` has stopped changing (relative change below 1e−12 for 16 consecutive epochs), the
//! remaining epochs each add that increment, `I_K = I_k + (K − k) ΔI_k`.
//! [`fisher_information_constant`] does this as soon as the increment has converged (it knows the
//! model stays the same; unobserved states whose variance keeps growing do not matter);
//! [`fisher_information`] also requires `P`, `P'` and `Σ` themselves to have converged and the
//! models of consecutive epochs to be equal, and resumes exact propagation whenever the model
//! changes. A mode that contracts by ρ per epoch and moves by less than 1e−12 per epoch has at
//! most 1e−12/(1 − ρ) left to move, so for ρ ≤ 1 − 1e−4 the extrapolated increments are within
//! 1e−8 of the exact ones.
//!
//! The closed form it is tested against (a random walk with per-step variance q seen in white
//! noise of variance r): `var(q̂) ≥ 2 [q (q + 4r)]^{3/2} / [N (q + 2r)]`.
//!
//! References: K. J. Åström, "Maximum likelihood and prediction error methods", Automatica 16,
//! 1980; N. K. Gupta and R. K. Mehra, "Computational aspects of maximum likelihood estimation and
//! reduction in sensitivity function calculations", IEEE Trans. Automatic Control 19(6), 1974.
//!
//! Symbol map: `p` = P, `dp[a]` = P'_a, `sigma[a][b]` = Σ_ab, `increment` = ΔI of one epoch.
#![allow(non_snake_case)]

use nalgebra::{SMatrix, SVector};

use crate::kalman::{FilterError, KalmanState};
use crate::model::{Interval, Observation, ScalarObs};
use crate::sensitivity::{CovarianceSensitivity, symmetric};

/// Relative change of the per-epoch information below which it counts as converged.
const CONVERGED_RTOL: f64 = 1e-12;
/// Consecutive converged epochs needed before extrapolating.
const CONVERGED_EPOCHS: usize = 16;

/// Why a bound could not be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BoundError {
    /// The filter at the true parameter refused the model (non-positive innovation variance).
    #[error(transparent)]
    Filter(#[from] FilterError),
    /// The information matrix is singular: the feedback does not determine every axis's S_v.
    #[error("the Fisher information is not positive definite: the feedback does not determine S_v on every axis")]
    NotPositiveDefinite,
}

/// Covariance, covariance sensitivities and sensitivity second moments at the true θ.
#[derive(Debug, Clone, PartialEq)]
struct BoundState<const N: usize, const A: usize> {
    /// The filter at the true θ; only its covariance matters here.
    kf: KalmanState<N>,
    cov: CovarianceSensitivity<N, A>,
    sigma: [[SMatrix<f64, N, N>; A]; A],
}

impl<const N: usize, const A: usize> BoundState<N, A> {
    fn first(obs: &Observation<N>, prior_std: &SVector<f64, N>) -> Self {
        Self {
            kf: KalmanState::from_first_observation(obs, prior_std),
            cov: CovarianceSensitivity::zero(),
            sigma: [[SMatrix::zeros(); A]; A],
        }
    }

    fn predict(&mut self, iv: &Interval<N, A>, s_v: &[f64; A]) {
        let F = &iv.f;
        let Ft = F.transpose();
        self.kf.predict_interval(iv, s_v);
        self.cov.predict(iv, s_v);
        // Σ_ab for b ≥ a; the others are their transposes.
        for (a, row) in self.sigma.iter_mut().enumerate() {
            for m in row.iter_mut().skip(a) {
                *m = F * *m * Ft;
            }
        }
        self.mirror();
    }

    /// One scalar row; returns its expected information.
    fn update(&mut self, obs: &ScalarObs<N>, row: usize) -> Result<SMatrix<f64, A, A>, FilterError> {
        let h = &obs.h;
        let sens = self.cov.at_row(h);
        let ph = self.kf.p * h;
        // The shared filter checks s and updates P (Joseph form); the values it sees do not matter.
        let s = self.kf.update_scalar(obs, row)?.s;
        let K = ph / s;
        let ds = sens.ds;
        let dK: [SVector<f64, N>; A] = std::array::from_fn(|a| sens.gain_derivative(a, &K, s));
        // ½ s'_a s'_b / s² + h Σ_ab hᵀ / s.
        let increment =
            SMatrix::<f64, A, A>::from_fn(|a, b| 0.5 * ds[a] * ds[b] / (s * s) + h.dot(&(self.sigma[a][b] * h)) / s);
        self.cov.update(&K, &sens);
        let KKt = K * K.transpose();
        for a in 0..A {
            for b in a..A {
                // Σ_ab ← (I − K hᵀ) Σ_ab (I − K hᵀ)ᵀ + s K'_a K'_bᵀ.
                let m = &self.sigma[a][b];
                let (u, v) = (m * h, m.transpose() * h);
                let hmh = h.dot(&u);
                self.sigma[a][b] =
                    m - K * v.transpose() - u * K.transpose() + KKt * hmh + dK[a] * dK[b].transpose() * s;
            }
        }
        self.mirror();
        Ok(increment)
    }

    fn epoch(
        &mut self,
        iv: &Interval<N, A>,
        obs: &Observation<N>,
        s_v: &[f64; A],
    ) -> Result<SMatrix<f64, A, A>, FilterError> {
        self.predict(iv, s_v);
        let mut increment = SMatrix::zeros();
        for (i, row) in obs.rows.iter().enumerate() {
            increment += self.update(row, i)?;
        }
        Ok(increment)
    }

    /// Σ_ba = Σ_abᵀ; the diagonal blocks are symmetric.
    fn mirror(&mut self) {
        for a in 0..A {
            self.sigma[a][a] = symmetric(self.sigma[a][a]);
            for b in a + 1..A {
                self.sigma[b][a] = self.sigma[a][b].transpose();
            }
        }
    }

    /// True when no matrix changed by more than the tolerance relative to its own size.
    fn same_as(&self, other: &Self) -> bool {
        let close =
            |x: &SMatrix<f64, N, N>, y: &SMatrix<f64, N, N>| (x - y).amax() <= CONVERGED_RTOL * x.amax().max(y.amax());
        close(&self.kf.p, &other.kf.p)
            && (0..A).all(|a| close(&self.cov.dp[a], &other.cov.dp[a]))
            && (0..A).all(|a| (0..A).all(|b| close(&self.sigma[a][b], &other.sigma[a][b])))
    }
}

fn increments_close<const A: usize>(x: &SMatrix<f64, A, A>, y: &SMatrix<f64, A, A>) -> bool {
    (x - y).amax() <= CONVERGED_RTOL * x.amax().max(y.amax())
}

/// The Fisher information of θ = ln S_v (per axis) carried by a record of epochs, at the true
/// PSDs `s_v_true_m2s3`.
///
/// `epochs` are (interval from the previous epoch, feedback) pairs as the estimators receive them;
/// a `None` interval starts a stack, whose first epoch initialises P from `prior_std` (and from
/// the variances of the states it measures directly) and carries no information. Only the
/// models and the noise variances matter, not the measured values.
pub fn fisher_information<'a, const N: usize, const A: usize>(
    epochs: impl IntoIterator<Item = (Option<&'a Interval<N, A>>, &'a Observation<N>)>,
    s_v_true_m2s3: &[f64; A],
    prior_std: &SVector<f64, N>,
) -> Result<SMatrix<f64, A, A>, BoundError> {
    let mut info = SMatrix::<f64, A, A>::zeros();
    let mut state: Option<BoundState<N, A>> = None;
    // The last epoch's model, state and increment, and how many epochs in a row changed nothing.
    let mut last: Option<(&'a Interval<N, A>, &'a Observation<N>, SMatrix<f64, A, A>)> = None;
    let mut steady = 0usize;
    for (interval, obs) in epochs {
        let (Some(st), Some(iv)) = (state.as_mut(), interval) else {
            state = Some(BoundState::first(obs, prior_std));
            last = None;
            steady = 0;
            continue;
        };
        let same = last
            .as_ref()
            .is_some_and(|(liv, lobs, _)| liv.same_model(iv) && lobs.same_geometry(obs));
        if let (true, true, Some((_, _, increment))) = (same, steady >= CONVERGED_EPOCHS, last.as_ref()) {
            // Converged on a constant model: this epoch adds the same information again.
            info += increment;
            continue;
        }
        let before = st.clone();
        let increment = st.epoch(iv, obs, s_v_true_m2s3)?;
        info += increment;
        let converged =
            same && last.as_ref().is_some_and(|l| increments_close(&l.2, &increment)) && st.same_as(&before);
        steady = if converged { steady + 1 } else { 0 };
        last = Some((iv, obs, increment));
    }
    Ok(info)
}

/// The Fisher information of θ = ln S_v for `epochs` feedback epochs of one constant model
/// (the first epoch initialises the state, the other `epochs − 1` follow `interval`), at the true
/// PSDs `s_v_true_m2s3`. Cheap for long records: see the module doc on extrapolation.
pub fn fisher_information_constant<const N: usize, const A: usize>(
    interval: &Interval<N, A>,
    obs: &Observation<N>,
    epochs: usize,
    s_v_true_m2s3: &[f64; A],
    prior_std: &SVector<f64, N>,
) -> Result<SMatrix<f64, A, A>, BoundError> {
    let mut info = SMatrix::<f64, A, A>::zeros();
    if epochs == 0 {
        return Ok(info);
    }
    let mut state = BoundState::first(obs, prior_std);
    let mut last: Option<SMatrix<f64, A, A>> = None;
    let mut steady = 0usize;
    for k in 1..epochs {
        let increment = state.epoch(interval, obs, s_v_true_m2s3)?;
        info += increment;
        steady = if last.is_some_and(|l| increments_close(&l, &increment)) {
            steady + 1
        } else {
            0
        };
        last = Some(increment);
        if steady >= CONVERGED_EPOCHS {
            // I_K = I_k + (K − k) ΔI_k: epochs k + 1 … K − 1 each add the converged increment.
            info += increment * (epochs - 1 - k) as f64;
            break;
        }
    }
    Ok(info)
}

/// The Cramér–Rao lower bound on the relative standard deviation std(Ŝ_v,a)/S_v,a of any unbiased
/// estimator, from the information in θ = ln S_v: √(I⁻¹)_aa.
pub fn relative_std_bound<const A: usize>(information: &SMatrix<f64, A, A>) -> Result<[f64; A], BoundError> {
    let chol = information.cholesky().ok_or(BoundError::NotPositiveDefinite)?;
    let inv = chol.inverse();
    Ok(std::array::from_fn(|a| inv[(a, a)].max(0.0).sqrt()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::BiasModel;

    #[test]
    fn extrapolation_matches_full_propagation() {
        // The general loop (which skips only once P, P', Σ have converged) and the constant
        // shortcut (which skips once the increment has) must agree on a constant record.
        let bias = [BiasModel {
            tau_s: 100.0,
            sigma_ss_mps2: 1e-3,
        }];
        let iv = Interval::<3, 1>::published(0.1, &[0.0], &bias);
        let obs = Observation::<3>::pos_vel(&[Some((0.0, 1e-4))], &[Some((0.0, 1e-4))]);
        let prior = SVector::<f64, 3>::new(1.0, 1.0, 1e-3);
        let n = 3000;
        let epochs: Vec<_> = (0..n).map(|k| ((k > 0).then_some(&iv), &obs)).collect();
        let full = fisher_information(epochs.iter().copied(), &[1e-4], &prior).unwrap();
        let fast = fisher_information_constant(&iv, &obs, n, &[1e-4], &prior).unwrap();
        assert!(((full - fast)[(0, 0)] / full[(0, 0)]).abs() < 1e-9, "{full} vs {fast}");
    }

    #[test]
    fn singular_information_is_an_error() {
        let err = relative_std_bound(&SMatrix::<f64, 2, 2>::new(1.0, 1.0, 1.0, 1.0)).unwrap_err();
        assert!(matches!(err, BoundError::NotPositiveDefinite));
    }
}
