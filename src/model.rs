//! Linear model of accelerometer-driven kinematics, as in Moghe, Zanetti and Akella (2018).
//!
//! Per axis j the state is `[r, v, b]` (position m, velocity m/s, accelerometer bias m/s²) and the
//! accelerometer delta-velocity `Δṽ_k` accumulated over one feedback interval `T` drives it:
//!
//! ```text
//! x_{k+1} = F x_k + G Δṽ_k − ν_k + Λ w_k
//! F = [[1, T, −T²/2], [0, 1, −T], [0, 0, e^(−T/τ)]],  G = [T/2, 1, 0]ᵀ,  Λ = [0, 0, 1]ᵀ
//! Cov(ν_k) = Q_a = S_v · [[T³/3, T²/2, 0], [T²/2, T, 0], [0, 0, 0]]
//! Cov(w_k) = Q_b = (1 − e^(−2T/τ)) σ_ss²
//! ```
//!
//! `S_v` (m²/s³) is the unknown two-sided power spectral density of the accelerometer white noise.
//! The estimators never see the axes separately: an [`Interval`] holds the whole `N = 3·A` state
//! model of one feedback interval, with the noise covariance written as
//! `Q = Σ_j S_v,j · q_a_shape[j] + q_b`, linear in the unknowns. The published case builds it with
//! [`Interval::published`]; real-vehicle ingestion builds intervals whose shapes follow the real
//! IMU sample times and attitude, and nothing downstream changes.
//!
//! Symbol map: `f` = F, `u` = G Δṽ (the known input's effect), `q_a_shape[j]` = ∂Q_a/∂S_v,j,
//! `q_b` = Λ Q_b Λᵀ, `h` = one row of H, `r` = one diagonal entry of R.
#![allow(non_snake_case)]

use nalgebra::{Matrix3, SMatrix, SVector, Vector3};

/// Number of states per axis: position, velocity, accelerometer bias.
pub const STATES_PER_AXIS: usize = 3;
/// Offset of the position state within an axis block.
pub const POS: usize = 0;
/// Offset of the velocity state within an axis block.
pub const VEL: usize = 1;
/// Offset of the bias state within an axis block.
pub const BIAS: usize = 2;

/// Per-axis transition matrix F_j for a step of `dt_s` seconds and bias time constant `tau_s`.
pub fn axis_transition(dt_s: f64, tau_s: f64) -> Matrix3<f64> {
    let T = dt_s;
    Matrix3::new(
        1.0,
        T,
        -T * T / 2.0, //
        0.0,
        1.0,
        -T, //
        0.0,
        0.0,
        (-T / tau_s).exp(),
    )
}

/// Per-axis input matrix G_j: the effect of one unit of accelerometer delta-v (m/s) over `dt_s`.
pub fn axis_input_gain(dt_s: f64) -> Vector3<f64> {
    Vector3::new(dt_s / 2.0, 1.0, 0.0)
}

/// Per-axis shape of the accelerometer-noise covariance, Q_a / S_v (units s³, s², s).
pub fn axis_accel_noise_shape(dt_s: f64) -> Matrix3<f64> {
    let T = dt_s;
    Matrix3::new(
        T * T * T / 3.0,
        T * T / 2.0,
        0.0, //
        T * T / 2.0,
        T,
        0.0, //
        0.0,
        0.0,
        0.0,
    )
}

/// First-order Gauss–Markov model of one axis's accelerometer bias.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BiasModel {
    /// Correlation time τ (s).
    pub tau_s: f64,
    /// Steady-state standard deviation σ_ss (m/s²).
    pub sigma_ss_mps2: f64,
}

impl BiasModel {
    /// The bias model whose driving-noise variance over `dt_s` is `q_b_m2s4`, the form the paper
    /// states its parameters in: σ_ss² = Q_b / (1 − e^(−2T/τ)).
    pub fn from_step_variance(tau_s: f64, q_b_m2s4: f64, dt_s: f64) -> Self {
        let sigma_ss2 = q_b_m2s4 / (-(-2.0 * dt_s / tau_s).exp_m1());
        Self {
            tau_s,
            sigma_ss_mps2: sigma_ss2.sqrt(),
        }
    }

    /// Variance of the bias driving noise over `dt_s`: Q_b = (1 − e^(−2T/τ)) σ_ss² (m²/s⁴).
    pub fn step_variance_m2s4(&self, dt_s: f64) -> f64 {
        -(-2.0 * dt_s / self.tau_s).exp_m1() * self.sigma_ss_mps2 * self.sigma_ss_mps2
    }
}

/// The linear model of one feedback interval (epoch k−1 to epoch k) for `A` axes, `N = 3·A` states.
#[derive(Debug, Clone, PartialEq)]
pub struct Interval<const N: usize, const A: usize> {
    /// Length of the interval (s).
    pub dt_s: f64,
    /// State transition F.
    pub f: SMatrix<f64, N, N>,
    /// Known effect of the accelerometer input, G Δṽ (m, m/s, m/s² per state).
    pub u: SVector<f64, N>,
    /// ∂Q/∂S_v,j for each axis j: the covariance the accelerometer noise adds per unit of S_v.
    pub q_a_shape: [SMatrix<f64, N, N>; A],
    /// Covariance of the bias driving noise in state space, Λ Q_b Λᵀ.
    pub q_b: SMatrix<f64, N, N>,
}

impl<const N: usize, const A: usize> Interval<N, A> {
    /// True when `self` and `other` have the same covariance model (F and noise shapes), whatever
    /// their inputs: the filter's covariance then evolves identically over both.
    pub fn same_model(&self, other: &Self) -> bool {
        std::ptr::eq(self, other) || (self.f == other.f && self.q_a_shape == other.q_a_shape && self.q_b == other.q_b)
    }

    /// The published model for a step of `dt_s` with per-axis delta-v `dv_mps` (navigation frame).
    pub fn published(dt_s: f64, dv_mps: &[f64; A], bias: &[BiasModel; A]) -> Self {
        assert_eq!(N, STATES_PER_AXIS * A, "state dimension must be 3 per axis");
        let mut f = SMatrix::<f64, N, N>::zeros();
        let mut u = SVector::<f64, N>::zeros();
        let mut q_b = SMatrix::<f64, N, N>::zeros();
        let mut q_a_shape = [SMatrix::<f64, N, N>::zeros(); A];
        let G = axis_input_gain(dt_s);
        let shape = axis_accel_noise_shape(dt_s);
        for j in 0..A {
            let o = STATES_PER_AXIS * j;
            f.fixed_view_mut::<3, 3>(o, o)
                .copy_from(&axis_transition(dt_s, bias[j].tau_s));
            u.fixed_rows_mut::<3>(o).copy_from(&(G * dv_mps[j]));
            q_a_shape[j].fixed_view_mut::<3, 3>(o, o).copy_from(&shape);
            q_b[(o + BIAS, o + BIAS)] = bias[j].step_variance_m2s4(dt_s);
        }
        Self {
            dt_s,
            f,
            u,
            q_a_shape,
            q_b,
        }
    }

    /// The process-noise covariance for the PSDs `s_v_m2s3`: Q = Σ_j S_v,j · ∂Q/∂S_v,j + Λ Q_b Λᵀ.
    pub fn process_noise(&self, s_v_m2s3: &[f64; A]) -> SMatrix<f64, N, N> {
        let mut q = self.q_b;
        for (shape, s) in self.q_a_shape.iter().zip(s_v_m2s3) {
            q += shape * *s;
        }
        q
    }

    /// The same model with the known input removed; what the covariance computations depend on.
    pub fn without_input(&self) -> Self {
        Self {
            u: SVector::zeros(),
            ..self.clone()
        }
    }
}

/// One scalar measurement `z = h·x + η`, `η ~ N(0, r)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScalarObs<const N: usize> {
    /// The measurement row h (stored as a column vector).
    pub h: SVector<f64, N>,
    /// The measured value (m or m/s).
    pub z: f64,
    /// The measurement-noise variance r (m² or m²/s²).
    pub r: f64,
}

impl<const N: usize> ScalarObs<N> {
    /// A direct measurement of state `index` with value `z` and noise variance `r`.
    pub fn of_state(index: usize, z: f64, r: f64) -> Self {
        let mut h = SVector::<f64, N>::zeros();
        h[index] = 1.0;
        Self { h, z, r }
    }
}

/// All feedback taken at one epoch: scalar rows with mutually independent noise.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Observation<const N: usize> {
    /// The rows of H with their values and noise variances.
    pub rows: Vec<ScalarObs<N>>,
}

impl<const N: usize> Observation<N> {
    /// Position and velocity of every axis, as in the published case; `None` leaves a row out.
    pub fn pos_vel(pos: &[Option<(f64, f64)>], vel: &[Option<(f64, f64)>]) -> Self {
        let mut rows = Vec::with_capacity(pos.len() + vel.len());
        for (j, (p, v)) in pos.iter().zip(vel).enumerate() {
            let o = STATES_PER_AXIS * j;
            if let Some((z, r)) = *p {
                rows.push(ScalarObs::of_state(o + POS, z, r));
            }
            if let Some((z, r)) = *v {
                rows.push(ScalarObs::of_state(o + VEL, z, r));
            }
        }
        Self { rows }
    }

    /// True when two observations have the same rows and noise, whatever their values.
    pub fn same_geometry(&self, other: &Self) -> bool {
        self.rows.len() == other.rows.len() && self.rows.iter().zip(&other.rows).all(|(a, b)| a.h == b.h && a.r == b.r)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn transition_integrates_constant_bias_and_velocity() {
        // Closed form: with no input, position gains vT − bT²/2, velocity loses bT.
        let (T, tau) = (0.1, 3600.0);
        let x = Vector3::new(2.0, 3.0, 0.5);
        let y = axis_transition(T, tau) * x;
        assert!((y[0] - (2.0 + 3.0 * T - 0.5 * T * T / 2.0)).abs() < 1e-15);
        assert!((y[1] - (3.0 - 0.5 * T)).abs() < 1e-15);
        assert!((y[2] - 0.5 * (-T / tau).exp()).abs() < 1e-15);
    }

    #[test]
    fn input_gain_is_constant_acceleration_kinematics() {
        // A delta-v of aT over T moves position by aT²/2 and velocity by aT.
        let (T, a) = (0.2, 1.5);
        let g = axis_input_gain(T) * (a * T);
        assert!((g[0] - a * T * T / 2.0).abs() < 1e-15);
        assert!((g[1] - a * T).abs() < 1e-15);
        assert_eq!(g[2], 0.0);
    }

    #[test]
    fn noise_shape_is_integrated_white_noise() {
        // ∫₀ᵀ [(T−s), 1]ᵀ[(T−s), 1] ds = [[T³/3, T²/2], [T²/2, T]].
        let T = 0.1;
        let q = axis_accel_noise_shape(T);
        let n = 100_000;
        let ds = T / n as f64;
        let (mut qpp, mut qpv) = (0.0, 0.0);
        for i in 0..n {
            let s = (i as f64 + 0.5) * ds;
            qpp += (T - s) * (T - s) * ds;
            qpv += (T - s) * ds;
        }
        // The midpoint rule is exact to O(1/n²) relative.
        assert!((q[(0, 0)] - qpp).abs() < 1e-9 * T.powi(3));
        assert!((q[(0, 1)] - qpv).abs() < 1e-12);
        assert_eq!(q[(1, 1)], T);
        assert_eq!(q.column(2).norm() + q.row(2).norm(), 0.0);
    }

    #[test]
    fn bias_step_variance_round_trips_the_published_value() {
        // The paper's Q_b = 5.55e-11 at T = 0.1 s, τ = 3600 s means σ_ss ≈ 1e-3 m/s².
        let b = BiasModel::from_step_variance(3600.0, 5.55e-11, 0.1);
        assert!((b.sigma_ss_mps2 - 1e-3).abs() < 1e-5);
        assert!((b.step_variance_m2s4(0.1) - 5.55e-11).abs() < 1e-22);
    }

    #[test]
    fn published_interval_is_block_diagonal() {
        let bias = [BiasModel {
            tau_s: 3600.0,
            sigma_ss_mps2: 1e-3,
        }; 2];
        let iv = Interval::<6, 2>::published(0.1, &[0.3, -0.2], &bias);
        assert_eq!(iv.f.fixed_view::<3, 3>(0, 3).norm(), 0.0);
        assert_eq!(iv.f.fixed_view::<3, 3>(3, 0).norm(), 0.0);
        assert!((iv.u[3] - 0.05 * -0.2).abs() < 1e-15 && (iv.u[4] + 0.2).abs() < 1e-15);
        let q = iv.process_noise(&[1e-6, 4e-6]);
        assert!((q[(1, 1)] - 1e-7).abs() < 1e-20 && (q[(4, 4)] - 4e-7).abs() < 1e-20);
        assert_eq!(q[(1, 4)], 0.0);
    }
}
