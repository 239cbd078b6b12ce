//! The recursive maximum-likelihood estimator (`--method ml`) and the Cramér–Rao bound, checked
//! against a closed form, finite differences and seeded Monte Carlo runs of an exact simulator.
//!
//! Statistical tolerances come from the number of runs: means within 4 standard errors, spreads
//! inside the chi-square interval of the sample standard deviation at the 0.9995 level.

use nalgebra::{SMatrix, SVector};
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, StandardNormal};
use vrwcal::crlb;
use vrwcal::estimators::ml::{self, MaximumLikelihood, MlOptions};
use vrwcal::estimators::{Method, Setup, VrwEstimator, build};
use vrwcal::model::{
    BIAS, BiasModel, Interval, Observation, POS, STATES_PER_AXIS, ScalarObs, VEL, axis_accel_noise_shape,
    axis_input_gain, axis_transition,
};

/// Standard normal quantile at 0.9995 (two-sided 0.999).
const Z999: f64 = 3.29;

/// A simulated scenario: the truth and the feedback.
#[derive(Debug, Clone)]
struct Scenario<const A: usize> {
    dt_s: f64,
    s_v_true: [f64; A],
    bias: [BiasModel; A],
    pos_var_m2: Option<[f64; A]>,
    vel_var_m2s2: Option<[f64; A]>,
    /// Relative amplitude of a deterministic irregularity of the feedback period (0: regular).
    dt_jitter: f64,
    /// Yaw rate of the body frame (rad/s): the accelerometer axes rotate in the navigation frame,
    /// so each axis's noise reaches both navigation axes (only with 2 axes).
    yaw_rate_rad_s: f64,
}

/// The published scenario per axis (Moghe, Zanetti, Akella 2018).
fn published<const A: usize>() -> Scenario<A> {
    Scenario {
        dt_s: 0.1,
        s_v_true: [1e-6; A],
        bias: [BiasModel::from_step_variance(3600.0, 5.55e-11, 0.1); A],
        pos_var_m2: Some([1e-8; A]),
        vel_var_m2s2: Some([1e-6; A]),
        dt_jitter: 0.0,
        yaw_rate_rad_s: 0.0,
    }
}

/// A GPS-grade scenario: 5 Hz feedback, 0.5 m and 0.1 m/s noise, an MEMS accelerometer.
fn gps<const A: usize>() -> Scenario<A> {
    Scenario {
        dt_s: 0.2,
        s_v_true: [1.5e-3; A],
        bias: [BiasModel {
            tau_s: 3600.0,
            sigma_ss_mps2: 0.01,
        }; A],
        pos_var_m2: Some([0.25; A]),
        vel_var_m2s2: Some([0.01; A]),
        dt_jitter: 0.0,
        yaw_rate_rad_s: 0.0,
    }
}

impl<const A: usize> Scenario<A> {
    fn prior_std<const N: usize>(&self) -> SVector<f64, N> {
        let mut p = SVector::<f64, N>::zeros();
        for j in 0..A {
            let o = STATES_PER_AXIS * j;
            p[o + POS] = 100.0;
            p[o + VEL] = 10.0;
            p[o + BIAS] = self.bias[j].sigma_ss_mps2;
        }
        p
    }

    fn setup<const N: usize>(&self, initial_factor: f64) -> Setup<N, A> {
        Setup {
            initial_s_v_m2s3: self.s_v_true.map(|s| s * initial_factor),
            prior_std: self.prior_std(),
        }
    }

    fn observation<const N: usize>(&self) -> Observation<N> {
        let pos = [(); A].map(|_| None::<(f64, f64)>);
        let mut pos = pos;
        let mut vel = pos;
        for j in 0..A {
            pos[j] = self.pos_var_m2.map(|r| (0.0, r[j]));
            vel[j] = self.vel_var_m2s2.map(|r| (0.0, r[j]));
        }
        Observation::pos_vel(&pos, &vel)
    }

    /// The CRLB on the relative std of Ŝ_v after `epochs` feedback epochs (regular model).
    fn bound<const N: usize>(&self, epochs: usize) -> [f64; A] {
        let iv = Interval::<N, A>::published(self.dt_s, &[0.0; A], &self.bias);
        let info =
            crlb::fisher_information_constant(&iv, &self.observation(), epochs, &self.s_v_true, &self.prior_std())
                .unwrap();
        crlb::relative_std_bound(&info).unwrap()
    }
}

/// An exact simulator of the model: x_k = F x_{k−1} + G Δṽ − ν + Λ w, z = H x + η, with ν drawn
/// per accelerometer axis from the integrated-white-noise covariance and w, η independent.
struct Sim<const N: usize, const A: usize> {
    sc: Scenario<A>,
    rng: StdRng,
    x: SVector<f64, N>,
    k: usize,
    time_s: f64,
}

impl<const N: usize, const A: usize> Sim<N, A> {
    fn new(sc: &Scenario<A>, seed: u64) -> Self {
        let mut rng = StdRng::seed_from_u64(seed);
        let mut x = SVector::<f64, N>::zeros();
        for j in 0..A {
            let n: f64 = StandardNormal.sample(&mut rng);
            x[STATES_PER_AXIS * j + BIAS] = sc.bias[j].sigma_ss_mps2 * n;
        }
        Self {
            sc: sc.clone(),
            rng,
            x,
            k: 0,
            time_s: 0.0,
        }
    }

    fn normal(&mut self) -> f64 {
        StandardNormal.sample(&mut self.rng)
    }

    /// Direction in the navigation frame of each accelerometer axis at `time_s`.
    fn axis_directions(&self, time_s: f64) -> [[f64; A]; A] {
        let mut c = [[0.0; A]; A];
        let psi = self.sc.yaw_rate_rad_s * time_s;
        for (a, ca) in c.iter_mut().enumerate() {
            ca[a] = 1.0;
        }
        if A == 2 && psi != 0.0 {
            c[0][0] = psi.cos();
            c[0][1] = psi.sin();
            c[1][0] = -psi.sin();
            c[1][1] = psi.cos();
        }
        c
    }

    /// The model of an interval of `dt_s` ending at `time_s`, for delta-v `dv`.
    fn interval(&self, dt_s: f64, time_s: f64, dv: &[f64; A]) -> Interval<N, A> {
        if self.sc.yaw_rate_rad_s == 0.0 {
            return Interval::published(dt_s, dv, &self.sc.bias);
        }
        let c = self.axis_directions(time_s - dt_s / 2.0);
        let mut f = SMatrix::<f64, N, N>::zeros();
        let mut u = SVector::<f64, N>::zeros();
        let mut q_b = SMatrix::<f64, N, N>::zeros();
        let mut q_a_shape = [SMatrix::<f64, N, N>::zeros(); A];
        let shape = axis_accel_noise_shape(dt_s);
        for j in 0..A {
            let o = STATES_PER_AXIS * j;
            f.fixed_view_mut::<3, 3>(o, o)
                .copy_from(&axis_transition(dt_s, self.sc.bias[j].tau_s));
            u.fixed_rows_mut::<3>(o).copy_from(&(axis_input_gain(dt_s) * dv[j]));
            q_b[(o + BIAS, o + BIAS)] = self.sc.bias[j].step_variance_m2s4(dt_s);
            // Axis a's noise reaches navigation axes i and j with weight c_a[i] c_a[j].
            for (a, qa) in q_a_shape.iter_mut().enumerate() {
                for i in 0..A {
                    let oi = STATES_PER_AXIS * i;
                    let block = shape * (c[a][i] * c[a][j]);
                    let mut view = qa.fixed_view_mut::<3, 3>(oi, o);
                    view += block;
                }
            }
        }
        Interval {
            dt_s,
            f,
            u,
            q_a_shape,
            q_b,
        }
    }

    /// The next epoch: the interval that led to it (none at the first) and its feedback.
    fn next(&mut self) -> (Option<Interval<N, A>>, Observation<N>) {
        let mut iv = None;
        if self.k > 0 {
            // A deterministic irregular schedule, the same for every seed.
            let t = self.sc.dt_s * (1.0 + self.sc.dt_jitter * (2.3 * self.k as f64).sin());
            self.time_s += t;
            let mut dv = [0.0; A];
            for (j, d) in dv.iter_mut().enumerate() {
                *d = 0.2 * (2.0 * std::f64::consts::PI * self.time_s / 60.0 + j as f64).sin() * t;
            }
            let model = self.interval(t, self.time_s, &dv);
            // ν: each accelerometer axis's integrated white noise, Cholesky of S [[T³/3, T²/2], [T²/2, T]].
            let c = self.axis_directions(self.time_s - t / 2.0);
            let mut nu = SVector::<f64, N>::zeros();
            let s_true = self.sc.s_v_true;
            for (ca, s) in c.iter().zip(s_true) {
                let l11 = (s * t * t * t / 3.0).sqrt();
                let l21 = s * t * t / 2.0 / l11;
                let l22 = (s * t / 4.0).sqrt();
                let (n1, n2) = (self.normal(), self.normal());
                for (i, cai) in ca.iter().enumerate() {
                    nu[STATES_PER_AXIS * i + POS] += cai * l11 * n1;
                    nu[STATES_PER_AXIS * i + VEL] += cai * (l21 * n1 + l22 * n2);
                }
            }
            let mut w = SVector::<f64, N>::zeros();
            for j in 0..A {
                w[STATES_PER_AXIS * j + BIAS] = self.sc.bias[j].step_variance_m2s4(t).sqrt() * self.normal();
            }
            self.x = model.f * self.x + model.u - nu + w;
            iv = Some(model);
        }
        self.k += 1;
        let mut rows = Vec::new();
        for j in 0..A {
            let o = STATES_PER_AXIS * j;
            if let Some(r) = self.sc.pos_var_m2 {
                rows.push(ScalarObs::of_state(
                    o + POS,
                    self.x[o + POS] + r[j].sqrt() * self.normal(),
                    r[j],
                ));
            }
            if let Some(r) = self.sc.vel_var_m2s2 {
                rows.push(ScalarObs::of_state(
                    o + VEL,
                    self.x[o + VEL] + r[j].sqrt() * self.normal(),
                    r[j],
                ));
            }
        }
        (iv, Observation { rows })
    }

    fn record(sc: &Scenario<A>, seed: u64, epochs: usize) -> Vec<(Option<Interval<N, A>>, Observation<N>)> {
        let mut sim = Self::new(sc, seed);
        (0..epochs).map(|_| sim.next()).collect()
    }
}

/// Per axis: relative error of the final Ŝ_v and the relative std the estimator reported.
fn run_ml<const N: usize, const A: usize>(
    sc: &Scenario<A>,
    seed: u64,
    epochs: usize,
    initial_factor: f64,
) -> Vec<(f64, f64)> {
    let mut sim = Sim::<N, A>::new(sc, seed);
    let mut est = MaximumLikelihood::new(&sc.setup(initial_factor));
    for _ in 0..epochs {
        let (iv, obs) = sim.next();
        est.step(iv.as_ref(), &obs).unwrap();
        for e in est.s_v() {
            assert!(
                e.s_v_m2s3.is_finite() && e.s_v_m2s3 > 0.0,
                "estimate left (0, ∞): {e:?}"
            );
        }
    }
    est.s_v()
        .iter()
        .zip(&sc.s_v_true)
        .map(|(e, s)| (e.s_v_m2s3 / s - 1.0, e.std_m2s3 / s))
        .collect()
}

fn mean_std(x: &[f64]) -> (f64, f64) {
    let n = x.len() as f64;
    let mean = x.iter().sum::<f64>() / n;
    (
        mean,
        (x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt(),
    )
}

/// The 0.9995 and 0.0005 bounds of sample std / true std for `n` samples (Wilson–Hilferty).
fn chi_std_interval(n: usize) -> (f64, f64) {
    let k = (n - 1) as f64;
    let q = |z: f64| (1.0 - 2.0 / (9.0 * k) + z * (2.0 / (9.0 * k)).sqrt()).powi(3);
    (q(-Z999).sqrt(), q(Z999).sqrt())
}

#[test]
fn bound_matches_the_closed_form_for_a_random_walk_in_white_noise() {
    // One axis, velocity feedback only, no bias noise and a known (zero) bias: velocity is a
    // random walk with per-step variance q = S_v T seen through white noise r. Closed form:
    // var(q̂) ≥ 2 [q (q + 4r)]^{3/2} / [N (q + 2r)], and std(Ŝ)/S = std(q̂)/q.
    let (t, s) = (0.1, 1e-3);
    let q = s * t;
    let iv = Interval::<3, 1>::published(
        t,
        &[0.0],
        &[BiasModel {
            tau_s: 3600.0,
            sigma_ss_mps2: 0.0,
        }],
    );
    let prior = SVector::<f64, 3>::new(1.0, 1.0, 0.0);
    // The finite-N transient is ≈ √(r/q)/N relative; 10⁶ epochs make it < 1e−5 even at r/q = 100.
    let n = 1_000_000;
    for ratio in [0.01, 1.0, 100.0] {
        let r = ratio * q;
        let obs = Observation {
            rows: vec![ScalarObs::of_state(VEL, 0.0, r)],
        };
        let info = crlb::fisher_information_constant(&iv, &obs, n + 1, &[s], &prior).unwrap();
        let bound = crlb::relative_std_bound(&info).unwrap()[0];
        let closed = (2.0 * (q * (q + 4.0 * r)).powf(1.5) / (n as f64 * (q + 2.0 * r))).sqrt() / q;
        assert!(
            (bound / closed - 1.0).abs() < 1e-3,
            "r/q = {ratio}: bound {bound:e}, closed form {closed:e}"
        );
    }
}

#[test]
fn bound_of_the_published_and_gps_scenarios() {
    // Published: 20 000 epochs give ≈ 2.5 % per axis; GPS grade: 30 minutes at 5 Hz give ≈ 7 %.
    let published = published::<2>().bound::<6>(20_000);
    assert!(
        (published[0] - 0.025).abs() < 0.001 && published[0] == published[1],
        "{published:?}"
    );
    let gps = gps::<1>().bound::<3>(9000);
    assert!((gps[0] - 0.0706).abs() < 0.002, "{gps:?}");
}

#[test]
fn bound_follows_a_record_whose_model_changes() {
    // Irregular intervals and a rotating frame: the general bound equals the expectation of the
    // Gauss–Newton information the estimator observes at the true θ (E[e'e'ᵀ] is what the bound
    // propagates), and the covariance of the score at the true θ (the Fisher information).
    let sc = Scenario {
        dt_jitter: 0.3,
        yaw_rate_rad_s: 0.05,
        ..gps::<2>()
    };
    let (runs, epochs) = (32, 400);
    let records: Vec<_> = (0..runs).map(|r| Sim::<6, 2>::record(&sc, 1000 + r, epochs)).collect();
    let bound = crlb::fisher_information(
        records[0].iter().map(|(i, o)| (i.as_ref(), o)),
        &sc.s_v_true,
        &sc.prior_std(),
    )
    .unwrap();
    let mut observed = Vec::new();
    let mut scores = Vec::new();
    for rec in &records {
        // The schedule of intervals is the same for every seed; only the noise differs.
        assert_eq!(rec[5].0, records[0][5].0);
        let totals =
            ml::log_likelihood_and_score(rec.iter().map(|(i, o)| (i.as_ref(), o)), &sc.s_v_true, &sc.prior_std())
                .unwrap();
        observed.push(totals.information);
        scores.push(totals.score);
    }
    for a in 0..2 {
        let obs_aa: Vec<f64> = observed.iter().map(|m| m[(a, a)]).collect();
        let (mean, sd) = mean_std(&obs_aa);
        let tol = Z999 * sd / (runs as f64).sqrt() + 1e-3 * bound[(a, a)];
        assert!(
            (mean - bound[(a, a)]).abs() < tol,
            "axis {a}: observed {mean:.3} ± {sd:.3}, bound {:.3}",
            bound[(a, a)]
        );
        // var(score) estimates I_aa with relative sampling std √(2/runs).
        let var = scores.iter().map(|g| g[a] * g[a]).sum::<f64>() / runs as f64;
        let tol = Z999 * (2.0 / runs as f64).sqrt();
        assert!(
            (var / bound[(a, a)] - 1.0).abs() < tol,
            "axis {a}: var(score) {var:.3}, bound {:.3}",
            bound[(a, a)]
        );
    }
    // The coupling is real: the information has an off-diagonal term.
    assert!(bound[(0, 1)].abs() > 1e-3 * bound[(0, 0)], "{bound}");
}

#[test]
fn score_matches_finite_differences_of_the_likelihood() {
    // A record with irregular intervals and a rotating frame (axis noises coupled), evaluated at
    // a θ away from the truth: the analytic score equals the central difference of the plain
    // filter's log-likelihood.
    let sc = Scenario {
        dt_jitter: 0.3,
        yaw_rate_rad_s: 0.05,
        s_v_true: [1e-6, 3e-6],
        ..published::<2>()
    };
    let record = Sim::<6, 2>::record(&sc, 11, 400);
    let epochs = || record.iter().map(|(i, o)| (i.as_ref(), o));
    let theta = SVector::<f64, 2>::new((2e-6f64).ln(), (1e-6f64).ln());
    let s_at = |th: SVector<f64, 2>| [th[0].exp(), th[1].exp()];
    let at = ml::log_likelihood_and_score(epochs(), &s_at(theta), &sc.prior_std()).unwrap();
    let delta = 1e-4;
    for a in 0..2 {
        let mut up = theta;
        up[a] += delta;
        let mut down = theta;
        down[a] -= delta;
        let l_up = plain_filter_log_likelihood(&record, &s_at(up), &sc.prior_std());
        let l_down = plain_filter_log_likelihood(&record, &s_at(down), &sc.prior_std());
        let fd = (l_up - l_down) / (2.0 * delta);
        assert!(
            (at.score[a] - fd).abs() < 1e-4 * fd.abs().max(1.0),
            "axis {a}: score {} vs {fd}",
            at.score[a]
        );
    }
    // The frozen estimator runs the same recursion.
    let mut frozen = MaximumLikelihood::with_options(
        &Setup {
            initial_s_v_m2s3: s_at(theta),
            prior_std: sc.prior_std(),
        },
        MlOptions {
            frozen: true,
            ..MlOptions::default()
        },
    );
    for (iv, obs) in &record {
        frozen.step(iv.as_ref(), obs).unwrap();
    }
    assert_eq!(frozen.theta(), theta);
    assert!((frozen.totals().log_likelihood - at.log_likelihood).abs() < 1e-9 * at.log_likelihood.abs());
    assert!((frozen.totals().score - at.score).norm() < 1e-9 * at.score.norm());
}

/// ℓ(θ) from the shared Kalman filter, independent of the sensitivity code.
fn plain_filter_log_likelihood<const N: usize, const A: usize>(
    record: &[(Option<Interval<N, A>>, Observation<N>)],
    s_v: &[f64; A],
    prior_std: &SVector<f64, N>,
) -> f64 {
    let mut kf: Option<vrwcal::kalman::KalmanState<N>> = None;
    let mut ll = 0.0;
    for (iv, obs) in record {
        match (kf.as_mut(), iv) {
            (Some(f), Some(iv)) => {
                f.predict_interval(iv, s_v);
                for (i, row) in obs.rows.iter().enumerate() {
                    let inn = f.update_scalar(row, i).unwrap();
                    ll -= 0.5 * ((2.0 * std::f64::consts::PI * inn.s).ln() + inn.e * inn.e / inn.s);
                }
            }
            _ => kf = Some(vrwcal::kalman::KalmanState::from_first_observation(obs, prior_std)),
        }
    }
    ll
}

#[test]
fn ml_is_unbiased_efficient_and_honest_on_the_published_scenario() {
    // Seeded runs of one axis of the published scenario (the axes are independent), started
    // at twice the truth as published.
    let sc = published::<1>();
    let (runs, epochs) = (40, 2500);
    let results: Vec<(f64, f64)> = (0..runs)
        .flat_map(|r| run_ml::<3, 1>(&sc, 100 + r, epochs, 2.0))
        .collect();
    let errors: Vec<f64> = results.iter().map(|r| r.0).collect();
    let (mean, sd) = mean_std(&errors);
    let reported = results.iter().map(|r| r.1).sum::<f64>() / results.len() as f64;
    let bound = sc.bound::<3>(epochs)[0];
    let n = errors.len();
    let (lo, hi) = chi_std_interval(n);
    // Unbiased: within 4 standard errors (of an efficient estimator) of zero.
    assert!(
        mean.abs() < 4.0 * bound / (n as f64).sqrt(),
        "mean relative error {mean:.4}, bound {bound:.4}"
    );
    // Efficient: the spread is within the sampling interval of 1.0–1.3 × the bound.
    assert!(
        sd > lo * bound && sd < 1.3 * hi * bound,
        "std {sd:.4} vs bound {bound:.4} (interval {lo:.2}–{hi:.2})"
    );
    // Honest: the reported std is the real spread, within 25 % plus the sampling error of sd.
    let tol = 0.25 + Z999 / (2.0 * (n - 1) as f64).sqrt();
    assert!(
        (reported / sd - 1.0).abs() < tol,
        "reported {reported:.4} vs actual {sd:.4}"
    );
}

#[test]
fn ml_handles_two_coupled_axes_with_irregular_timing() {
    // Two axes whose accelerometer frame rotates (each axis's noise reaches both navigation
    // axes) with jittered feedback: both estimates land within the bound's sampling spread.
    let sc = Scenario {
        dt_jitter: 0.2,
        yaw_rate_rad_s: 0.05,
        s_v_true: [1e-6, 4e-6],
        ..published::<2>()
    };
    let (runs, epochs) = (4, 2500);
    let results: Vec<Vec<(f64, f64)>> = (0..runs).map(|r| run_ml::<6, 2>(&sc, 300 + r, epochs, 2.0)).collect();
    for a in 0..2 {
        let errors: Vec<f64> = results.iter().map(|r| r[a].0).collect();
        let reported = results.iter().map(|r| r[a].1).sum::<f64>() / runs as f64;
        let (mean, _) = mean_std(&errors);
        assert!(
            mean.abs() < 4.0 * reported / (runs as f64).sqrt(),
            "axis {a}: mean {mean:.4}, reported {reported:.4}"
        );
        assert!(reported < 0.1, "axis {a}: reported relative std {reported:.4}");
    }
}

#[test]
fn extreme_starts_stay_positive_and_recover() {
    // 100× too big and 100× too small: every estimate stays positive and finite (checked in
    // run_ml at every epoch) and each final estimate is within 4 bounds of the truth.
    let sc = published::<1>();
    let epochs = 3000;
    let bound = sc.bound::<3>(epochs)[0];
    for factor in [100.0, 0.01] {
        for seed in [1, 2] {
            let (err, _) = run_ml::<3, 1>(&sc, seed, epochs, factor)[0];
            assert!(
                err.abs() < 4.0 * bound,
                "start ×{factor}, seed {seed}: relative error {err:.3}"
            );
        }
    }
}

#[test]
fn restart_keeps_what_was_learned() {
    let sc = published::<2>();
    let mut sim = Sim::<6, 2>::new(&sc, 5);
    let mut est = MaximumLikelihood::new(&sc.setup(2.0));
    for _ in 0..500 {
        let (iv, obs) = sim.next();
        est.step(iv.as_ref(), &obs).unwrap();
    }
    let (theta, info) = (est.theta(), est.information());
    est.restart();
    let (iv, obs) = sim.next();
    est.step(iv.as_ref(), &obs).unwrap();
    // The first epoch of the new stack re-initialises the state from the feedback only.
    assert_eq!(est.theta(), theta);
    assert_eq!(est.information(), info);
    assert_eq!(est.state().x[POS], obs.rows[0].z);
    assert_eq!(est.state().p[(VEL, VEL)], obs.rows[1].r);
    // A `None` interval mid-stream is the same as a restart.
    let (_, obs) = sim.next();
    est.step(None, &obs).unwrap();
    assert_eq!(est.theta(), theta);
    assert_eq!(est.state().x[VEL], obs.rows[1].z);
    for _ in 0..500 {
        let (iv, obs) = sim.next();
        est.step(iv.as_ref(), &obs).unwrap();
    }
    assert!(
        est.information()[(0, 0)] > info[(0, 0)],
        "learning continues after the restart"
    );
}

#[test]
fn method_ml_is_built_and_named() {
    assert_eq!(Method::Ml.name(), "ml");
    assert!(Method::ALL.contains(&Method::Ml));
    let sc = published::<2>();
    let est = build::<6, 2>(Method::Ml, &sc.setup(2.0));
    assert_eq!(est.method(), Method::Ml);
    // Before any likelihood there is no standard error.
    assert!(
        est.s_v()
            .iter()
            .all(|e| e.std_m2s3.is_infinite() && (e.s_v_m2s3 / 2e-6 - 1.0).abs() < 1e-12)
    );
}

#[test]
fn refused_epoch_leaves_the_estimator_unchanged() {
    let sc = published::<1>();
    let mut sim = Sim::<3, 1>::new(&sc, 9);
    let mut est = MaximumLikelihood::new(&sc.setup(2.0));
    for _ in 0..50 {
        let (iv, obs) = sim.next();
        est.step(iv.as_ref(), &obs).unwrap();
    }
    let before = (est.theta(), est.information(), est.state().clone());
    let (iv, mut obs) = sim.next();
    obs.rows[0].z = f64::NAN;
    assert!(est.step(iv.as_ref(), &obs).is_err());
    assert_eq!((est.theta(), est.information(), est.state().clone()), before);
}
