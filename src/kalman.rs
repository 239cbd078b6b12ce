//! The linear Kalman filter shared by every estimator: prediction with a given process noise and
//! sequential scalar updates in Joseph form.
//!
//! Measurement rows are processed one at a time (their noises are independent), so the innovation
//! covariance is a scalar and "Cholesky" reduces to checking that it is positive and finite; a
//! failure is an [`FilterError`], never a panic. The update is the paper's
//! `P⁺ = (I − K H) P⁻ (I − K H)ᵀ + K R Kᵀ`, which keeps P symmetric and positive semi-definite
//! under round-off.
#![allow(non_snake_case)]

use nalgebra::{SMatrix, SVector};

use crate::model::{Interval, Observation, ScalarObs};

/// Why the filter refused a step.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FilterError {
    /// The innovation variance h P hᵀ + r was not positive: the model or the data are broken.
    #[error("innovation variance {value:e} is not positive (measurement row {row})")]
    NotPositiveDefinite {
        /// Index of the measurement row within its epoch.
        row: usize,
        /// The offending variance.
        value: f64,
    },
    /// A value that must be finite was not (NaN or infinite input, or overflow).
    #[error("non-finite {what} in the filter")]
    NonFinite {
        /// Which quantity was not finite.
        what: &'static str,
    },
}

/// The filter's belief: state mean and covariance.
#[derive(Debug, Clone, PartialEq)]
pub struct KalmanState<const N: usize> {
    /// State estimate x̂.
    pub x: SVector<f64, N>,
    /// Estimation-error covariance P.
    pub p: SMatrix<f64, N, N>,
}

/// What one scalar update saw: the innovation and its predicted variance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Innovation {
    /// e = z − h x̂⁻.
    pub e: f64,
    /// s = h P⁻ hᵀ + r.
    pub s: f64,
}

impl<const N: usize> KalmanState<N> {
    /// Prediction: x̂⁻ = F x̂ + G Δṽ, P⁻ = F P Fᵀ + Q.
    pub fn predict(&mut self, interval_f: &SMatrix<f64, N, N>, u: &SVector<f64, N>, q: &SMatrix<f64, N, N>) {
        self.x = interval_f * self.x + u;
        self.p = interval_f * self.p * interval_f.transpose() + q;
        self.symmetrize();
    }

    /// Prediction over `interval` with the accelerometer PSDs `s_v_m2s3`.
    pub fn predict_interval<const A: usize>(&mut self, interval: &Interval<N, A>, s_v_m2s3: &[f64; A]) {
        let q = interval.process_noise(s_v_m2s3);
        self.predict(&interval.f, &interval.u, &q);
    }

    /// One scalar update in Joseph form; returns the innovation it used. The state is unchanged
    /// on error.
    pub fn update_scalar(&mut self, obs: &ScalarObs<N>, row: usize) -> Result<Innovation, FilterError> {
        let ph = self.p * obs.h;
        let s = obs.h.dot(&ph) + obs.r;
        let e = obs.z - obs.h.dot(&self.x);
        if !s.is_finite() || !e.is_finite() {
            return Err(FilterError::NonFinite { what: "innovation" });
        }
        if s <= 0.0 {
            return Err(FilterError::NotPositiveDefinite { row, value: s });
        }
        let k = ph / s;
        self.x += k * e;
        // Joseph form for a scalar row, (I − k hᵀ) P (I − k hᵀ)ᵀ + r k kᵀ, expanded to
        // P − k (P h)ᵀ − (P h) kᵀ + s k kᵀ: the same matrix for any gain k, in O(N²).
        let kph = k * ph.transpose();
        self.p += k * k.transpose() * s - kph - kph.transpose();
        self.symmetrize();
        Ok(Innovation { e, s })
    }

    /// The belief at the first epoch of a stack: states measured directly by a unit row of `obs`
    /// take the measured value and its variance; the others take zero mean and `prior_std`.
    pub fn from_first_observation(obs: &Observation<N>, prior_std: &SVector<f64, N>) -> Self {
        let mut x = SVector::<f64, N>::zeros();
        let mut p = SMatrix::<f64, N, N>::from_diagonal(&prior_std.component_mul(prior_std));
        for row in &obs.rows {
            let unit = row.h.iter().filter(|v| **v != 0.0).count() == 1;
            if let (true, Some(i)) = (unit, row.h.iter().position(|v| *v == 1.0)) {
                x[i] = row.z;
                p[(i, i)] = row.r;
            }
        }
        Self { x, p }
    }

    /// Standard deviation of state `i` (square root of P's diagonal).
    pub fn std(&self, i: usize) -> f64 {
        self.p[(i, i)].max(0.0).sqrt()
    }

    fn symmetrize(&mut self) {
        debug_assert!(
            (self.p - self.p.transpose()).abs().max() <= 1e-9 * self.p.abs().max().max(f64::MIN_POSITIVE),
            "covariance lost symmetry"
        );
        self.p = (self.p + self.p.transpose()) * 0.5;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix2, Vector2};

    #[test]
    fn scalar_updates_match_the_batch_update() {
        // Two independent rows processed one at a time equal the textbook batch update.
        let mut st = KalmanState::<2> {
            x: Vector2::new(1.0, -1.0),
            p: Matrix2::new(2.0, 0.5, 0.5, 1.0),
        };
        let (z, r) = (Vector2::new(1.5, -0.2), Vector2::new(0.3, 0.1));
        let H = Matrix2::identity();
        let S = H * st.p * H.transpose() + Matrix2::from_diagonal(&r);
        let K = st.p * H.transpose() * S.try_inverse().unwrap();
        let x_batch = st.x + K * (z - H * st.x);
        let p_batch = (Matrix2::identity() - K * H) * st.p;
        for i in 0..2 {
            st.update_scalar(&ScalarObs::of_state(i, z[i], r[i]), i).unwrap();
        }
        assert!((st.x - x_batch).norm() < 1e-12);
        assert!((st.p - p_batch).norm() < 1e-12);
    }

    #[test]
    fn nonpositive_innovation_is_an_error_and_changes_nothing() {
        let mut st = KalmanState::<2> {
            x: Vector2::zeros(),
            p: Matrix2::zeros(),
        };
        let before = st.clone();
        let err = st.update_scalar(&ScalarObs::of_state(0, 1.0, 0.0), 3).unwrap_err();
        assert!(matches!(err, FilterError::NotPositiveDefinite { row: 3, .. }));
        assert_eq!(st, before);
        let err = st.update_scalar(&ScalarObs::of_state(0, f64::NAN, 1.0), 0).unwrap_err();
        assert!(matches!(err, FilterError::NonFinite { .. }));
    }
}
