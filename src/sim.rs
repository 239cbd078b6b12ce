//! Exact simulation of the published model, for Monte Carlo studies and test data.
//!
//! Each run samples the truth from the model the estimators assume, per axis:
//! `x_{k+1} = F x_k + G Δṽ_k − ν_k + Λ w_k`, `ν_k ~ N(0, S_v·[[T³/3, T²/2], [T²/2, T]])` on
//! (r, v), `w_k ~ N(0, Q_b)`, `z_k = H x_k + η_k`. The input `Δṽ_k = (a(t_k) + b_k)·T` is what an
//! accelerometer would report for the manoeuvre `a(t)` (a sum of sinusoids) and the true bias.
//! The initial truth is drawn around zero with the feedback noise (or the prior where a state is
//! not fed back) and the bias's steady-state spread.

use nalgebra::{Matrix2, SVector, Vector2};
use rand::{RngExt, SeedableRng, rngs::StdRng};
use rand_distr::{Distribution, StandardNormal};

use crate::config::Checked;
use crate::model::{
    BIAS, Interval, Observation, POS, STATES_PER_AXIS, VEL, axis_accel_noise_shape, axis_input_gain, axis_transition,
};

/// Raw data of one run in the form the CSV file holds: per epoch k the time, the accelerometer
/// delta-v accumulated over `[t_k, t_{k+1})`, and the feedback taken at `t_k`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Dataset<const A: usize> {
    /// Epoch times t_k (s).
    pub t_s: Vec<f64>,
    /// Delta-v over `[t_k, t_{k+1})` per axis (m/s); the last epoch's is unused.
    pub dv_mps: Vec<[f64; A]>,
    /// Measured position per axis at t_k (m).
    pub pos_m: Vec<[f64; A]>,
    /// Measured velocity per axis at t_k (m/s).
    pub vel_mps: Vec<[f64; A]>,
}

impl<const A: usize> Dataset<A> {
    /// Number of epochs.
    pub fn len(&self) -> usize {
        self.t_s.len()
    }

    /// True when there are no epochs.
    pub fn is_empty(&self) -> bool {
        self.t_s.is_empty()
    }

    /// The estimator input of every epoch: the interval from the previous epoch (the published
    /// model with the actual spacing of the times) and the feedback the scenario declares.
    ///
    /// A spacing within one part in 10⁶ of the scenario's `dt_s` is taken as exactly `dt_s`, so
    /// times written as decimal text still give one constant model (and the estimators' cached
    /// work stays valid).
    pub fn epochs<'a, const N: usize>(
        &'a self,
        cfg: &'a Checked<A>,
    ) -> impl Iterator<Item = (Option<Interval<N, A>>, Observation<N>)> + 'a {
        (0..self.len()).map(move |k| {
            let interval = (k > 0).then(|| {
                let spacing_s = self.t_s[k] - self.t_s[k - 1];
                let dt_s = match cfg.dt_s {
                    Some(nominal) if (spacing_s - nominal).abs() <= 1e-6 * nominal => nominal,
                    _ => spacing_s,
                };
                Interval::<N, A>::published(dt_s, &self.dv_mps[k - 1], &cfg.bias)
            });
            let pos: [Option<(f64, f64)>; A] =
                std::array::from_fn(|j| cfg.pos_var_m2.map(|r| (self.pos_m[k][j], r[j])));
            let vel: [Option<(f64, f64)>; A] =
                std::array::from_fn(|j| cfg.vel_var_m2s2.map(|r| (self.vel_mps[k][j], r[j])));
            (interval, Observation::pos_vel(&pos, &vel))
        })
    }
}

/// One simulated run: the data the estimator sees and the truth behind it.
#[derive(Debug, Clone, PartialEq)]
pub struct Run<const N: usize, const A: usize> {
    /// What the sensors reported.
    pub data: Dataset<A>,
    /// The true state at every epoch.
    pub truth: Vec<SVector<f64, N>>,
}

/// What a simulation needs beyond the scenario file.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimSpec<const A: usize> {
    /// Feedback period T (s).
    pub dt_s: f64,
    /// Number of epochs.
    pub steps: usize,
    /// True S_v per axis (m²/s³).
    pub s_v_m2s3: [f64; A],
    /// Seed of the run's random numbers.
    pub seed: u64,
    /// Relative jitter of the feedback intervals: each is `dt_s · (1 + U(−j, j))`; 0 for the
    /// published fixed period.
    pub dt_jitter: f64,
}

fn normal(rng: &mut StdRng) -> f64 {
    StandardNormal.sample(rng)
}

/// Simulates one run of the scenario `cfg`. Feedback the scenario does not declare is recorded
/// without noise (the estimators ignore it).
#[allow(non_snake_case)]
pub fn simulate<const N: usize, const A: usize>(cfg: &Checked<A>, spec: &SimSpec<A>) -> Run<N, A> {
    assert_eq!(N, STATES_PER_AXIS * A, "state dimension must be 3 per axis");
    let mut rng = StdRng::seed_from_u64(spec.seed);
    // Cholesky factors of each axis's (r, v) accelerometer-noise covariance over `T`.
    let noise_chol = |T: f64| -> [Matrix2<f64>; A] {
        let shape = axis_accel_noise_shape(T).fixed_view::<2, 2>(0, 0).into_owned();
        std::array::from_fn(|j| {
            (shape * spec.s_v_m2s3[j])
                .cholesky()
                .expect("noise shape is positive definite")
                .l()
        })
    };
    let regular_chol = noise_chol(spec.dt_s);
    // The interval lengths have their own stream, so a jittered run keeps the noise of a regular one.
    let mut jitter_rng = StdRng::seed_from_u64(spec.seed ^ 0x5EED_0FD7);
    let phases: Vec<[f64; A]> = cfg
        .trajectory
        .periods_s
        .iter()
        .map(|_| std::array::from_fn(|_| rng.random_range(0.0..std::f64::consts::TAU)))
        .collect();
    let accel = |t: f64, j: usize| -> f64 {
        let n = cfg.trajectory.periods_s.len().max(1) as f64;
        cfg.trajectory
            .periods_s
            .iter()
            .zip(&phases)
            .map(|(p, ph)| (std::f64::consts::TAU * t / p + ph[j]).sin())
            .sum::<f64>()
            * cfg.trajectory.accel_amplitude_mps2
            / n
    };
    let pos_std: [f64; A] = std::array::from_fn(|j| cfg.pos_var_m2.map_or(cfg.prior_pos_std_m, |r| r[j].sqrt()));
    let vel_std: [f64; A] = std::array::from_fn(|j| cfg.vel_var_m2s2.map_or(cfg.prior_vel_std_mps, |r| r[j].sqrt()));

    let mut x = SVector::<f64, N>::zeros();
    for j in 0..A {
        let o = STATES_PER_AXIS * j;
        x[o + POS] = pos_std[j] * normal(&mut rng);
        x[o + VEL] = vel_std[j] * normal(&mut rng);
        x[o + BIAS] = cfg.bias[j].sigma_ss_mps2 * normal(&mut rng);
    }
    let mut data = Dataset::<A>::default();
    let mut truth = Vec::with_capacity(spec.steps);
    let mut t = 0.0;
    for k in 0..spec.steps {
        let T = if spec.dt_jitter > 0.0 {
            spec.dt_s * (1.0 + spec.dt_jitter * jitter_rng.random_range(-1.0..1.0))
        } else {
            spec.dt_s
        };
        let chol = if spec.dt_jitter > 0.0 {
            noise_chol(T)
        } else {
            regular_chol
        };
        let meas = |sd: Option<[f64; A]>, j: usize, rng: &mut StdRng, value: f64| {
            sd.map_or(value, |r| value + r[j].sqrt() * normal(rng))
        };
        let pos = std::array::from_fn(|j| meas(cfg.pos_var_m2, j, &mut rng, x[STATES_PER_AXIS * j + POS]));
        let vel = std::array::from_fn(|j| meas(cfg.vel_var_m2s2, j, &mut rng, x[STATES_PER_AXIS * j + VEL]));
        let dv: [f64; A] = std::array::from_fn(|j| (accel(t, j) + x[STATES_PER_AXIS * j + BIAS]) * T);
        data.t_s.push(t);
        data.dv_mps.push(dv);
        data.pos_m.push(pos);
        data.vel_mps.push(vel);
        truth.push(x);
        // Propagate the truth: x ← F x + G Δṽ − ν + Λ w.
        for j in 0..A {
            let o = STATES_PER_AXIS * j;
            let xj = axis_transition(T, cfg.bias[j].tau_s) * x.fixed_rows::<3>(o) + axis_input_gain(T) * dv[j];
            let nu = chol[j] * Vector2::new(normal(&mut rng), normal(&mut rng));
            let w = cfg.bias[j].step_variance_m2s4(T).sqrt() * normal(&mut rng);
            x[o + POS] = xj[0] - nu[0];
            x[o + VEL] = xj[1] - nu[1];
            x[o + BIAS] = xj[2] + w;
        }
        t = if spec.dt_jitter > 0.0 {
            t + T
        } else {
            (k + 1) as f64 * spec.dt_s
        };
    }
    Run { data, truth }
}

impl<const A: usize> Dataset<A> {
    /// Feeds every epoch to `estimator`, calling `on_epoch(k, estimator)` after each one.
    pub fn feed<const N: usize>(
        &self,
        cfg: &Checked<A>,
        estimator: &mut dyn crate::estimators::VrwEstimator<N, A>,
        mut on_epoch: impl FnMut(usize, &dyn crate::estimators::VrwEstimator<N, A>),
    ) -> Result<(), crate::estimators::EstimateError> {
        for (k, (interval, obs)) in self.epochs::<N>(cfg).enumerate() {
            estimator.step(interval.as_ref(), &obs)?;
            on_epoch(k, &*estimator);
        }
        Ok(())
    }
}

/// The seed of run `run` of a Monte Carlo started with `seed`: distinct, reproducible streams.
pub fn run_seed(seed: u64, run: usize) -> u64 {
    seed.wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(run as u64 + 1)
}
