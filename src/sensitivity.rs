//! The covariance sensitivities `P'_a = ∂P/∂θ_a` (θ_a = ln S_v,a) of the Kalman filter, shared by
//! the maximum-likelihood estimator ([`crate::estimators::ml`]) and the Cramér–Rao bound
//! ([`crate::crlb`]); Gupta & Mehra, "Computational aspects of maximum likelihood estimation and
//! reduction in sensitivity function calculations", IEEE TAC 19(6), 1974.
//!
//! ```text
//! predict:  P'_a ← F P'_a Fᵀ + S_v,a ∂Q/∂S_v,a          (∂Q/∂θ_a = S_v,a q_a_shape[a])
//! row h:    w_a = P'_a h,  s'_a = hᵀ w_a  (= ∂s/∂θ_a),  K'_a = (w_a − K s'_a)/s
//! update:   P'_a ← (I − K hᵀ) P'_a (I − K hᵀ)ᵀ = P'_a − K w_aᵀ − w_a Kᵀ + s'_a K Kᵀ
//! ```
//!
//! The gain's own derivative drops out of the update because the Joseph form is stationary in K
//! at the optimal gain.
#![allow(non_snake_case)]

use nalgebra::{SMatrix, SVector};

use crate::model::Interval;

/// `P'_a` for every axis a.
#[derive(Debug, Clone, PartialEq)]
pub struct CovarianceSensitivity<const N: usize, const A: usize> {
    /// ∂P/∂θ_a.
    pub dp: [SMatrix<f64, N, N>; A],
}

/// What one scalar measurement row sees of the sensitivities.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RowSensitivity<const N: usize, const A: usize> {
    /// w_a = P'_a h.
    pub w: [SVector<f64, N>; A],
    /// s'_a = hᵀ P'_a h, the derivative of the innovation variance.
    pub ds: SVector<f64, A>,
}

impl<const N: usize, const A: usize> RowSensitivity<N, A> {
    /// K'_a = (P'_a h − K s'_a)/s: the derivative of the gain `k` for innovation variance `s`.
    pub fn gain_derivative(&self, a: usize, k: &SVector<f64, N>, s: f64) -> SVector<f64, N> {
        (self.w[a] - k * self.ds[a]) / s
    }
}

impl<const N: usize, const A: usize> CovarianceSensitivity<N, A> {
    /// The sensitivities at the start of a stack: the prior does not depend on θ.
    pub fn zero() -> Self {
        Self {
            dp: [SMatrix::zeros(); A],
        }
    }

    /// Prediction over `iv` at the PSDs `s_v_m2s3`.
    pub fn predict(&mut self, iv: &Interval<N, A>, s_v_m2s3: &[f64; A]) {
        let Ft = iv.f.transpose();
        for ((dp, shape), s) in self.dp.iter_mut().zip(&iv.q_a_shape).zip(s_v_m2s3) {
            *dp = symmetric(iv.f * *dp * Ft + shape * *s);
        }
    }

    /// What the row `h` sees, before the update.
    pub fn at_row(&self, h: &SVector<f64, N>) -> RowSensitivity<N, A> {
        let w: [SVector<f64, N>; A] = std::array::from_fn(|a| self.dp[a] * h);
        RowSensitivity {
            w,
            ds: SVector::from_fn(|a, _| h.dot(&w[a])),
        }
    }

    /// The update with gain `k` of the row that gave `row`.
    pub fn update(&mut self, k: &SVector<f64, N>, row: &RowSensitivity<N, A>) {
        let kkt = k * k.transpose();
        for (a, dp) in self.dp.iter_mut().enumerate() {
            *dp = symmetric(*dp - k * row.w[a].transpose() - row.w[a] * k.transpose() + kkt * row.ds[a]);
        }
    }
}

/// The symmetric part of `m`, against round-off.
pub fn symmetric<const N: usize>(m: SMatrix<f64, N, N>) -> SMatrix<f64, N, N> {
    (m + m.transpose()) * 0.5
}
