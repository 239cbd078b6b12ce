//! The slow parameters' sensitivities refreshed every k-th epoch
//! ([`MlxOptions::slow_sensitivity_every`]) against the full recursion, on seeded simulated
//! flights with every effect `mlx` models, and the refresh's bookkeeping.

use nalgebra::SVector;
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, StandardNormal};

use super::*;
use crate::model::{BIAS, BiasModel, ScalarObs};

const AXES: usize = 3;
const N: usize = STATES_PER_AXIS * AXES;

/// A first-order Gauss–Markov process sampled every `dt_s`, started in its stationary law.
struct GaussMarkov {
    phi: f64,
    drive_std: f64,
    value: f64,
}

impl GaussMarkov {
    fn new((sigma, tau_s): (f64, f64), dt_s: f64, rng: &mut StdRng) -> Self {
        let phi = (-dt_s / tau_s).exp();
        let n: f64 = StandardNormal.sample(rng);
        Self {
            phi,
            drive_std: sigma * (1.0 - phi * phi).sqrt(),
            value: sigma * n,
        }
    }

    fn step(&mut self, rng: &mut StdRng) -> f64 {
        let n: f64 = StandardNormal.sample(rng);
        self.value = self.phi * self.value + self.drive_std * n;
        self.value
    }
}

fn bias() -> [BiasModel; AXES] {
    [BiasModel {
        tau_s: 3600.0,
        sigma_ss_mps2: 1e-3,
    }; AXES]
}

fn setup(initial_s_v: f64) -> Setup<N, AXES> {
    let mut prior_std = SVector::<f64, N>::zeros();
    for j in 0..AXES {
        let o = STATES_PER_AXIS * j;
        prior_std[o + POS] = 100.0;
        prior_std[o + VEL] = 10.0;
        prior_std[o + BIAS] = 1e-3;
    }
    Setup {
        initial_s_v_m2s3: [initial_s_v; AXES],
        prior_std,
    }
}

/// `epochs` epochs at 10 Hz of three axes under 1.5 m/s² manoeuvres with every effect of the
/// model: the receiver claiming half its error, a Gauss–Markov velocity error (0.08 m/s, 1 s), a
/// slow position error (0.3 m, 60 s) and a tilt leak (0.05 m/s², 30 s) on the horizontal axes
/// (the generator of `tests/mlx.rs`, `all_effects_combined`, with the vertical axis added).
fn flight(s_v: f64, seed: u64, epochs: usize) -> Vec<(Option<Interval<N, AXES>>, Observation<N>)> {
    let mut rng = StdRng::seed_from_u64(seed);
    let t = 0.1;
    let (pos_std, vel_std, claim) = (0.05, 0.03, 0.5);
    let normal = |rng: &mut StdRng| -> f64 { StandardNormal.sample(rng) };
    let (mut r, mut v) = ([0.0; AXES], [0.0; AXES]);
    let mut gv: Vec<_> = (0..AXES).map(|_| GaussMarkov::new((0.08, 1.0), t, &mut rng)).collect();
    let mut gp: Vec<_> = (0..AXES).map(|_| GaussMarkov::new((0.3, 60.0), t, &mut rng)).collect();
    let mut tilt: Vec<_> = (0..AXES).map(|_| GaussMarkov::new((0.05, 30.0), t, &mut rng)).collect();
    let l11 = (s_v * t * t * t / 3.0).sqrt();
    let l21 = s_v * t * t / 2.0 / l11;
    let l22 = (s_v * t / 4.0).sqrt();
    (0..epochs)
        .map(|k| {
            let iv = (k > 0).then(|| {
                let time_s = k as f64 * t;
                let dv: [f64; AXES] = std::array::from_fn(|j| {
                    let a = 1.5 * (2.0 * std::f64::consts::PI * time_s / (20.0 + 10.0 * j as f64)).sin();
                    let leak = if j < TILT_AXES { tilt[j].step(&mut rng) } else { 0.0 };
                    let (n1, n2) = (normal(&mut rng), normal(&mut rng));
                    r[j] += v[j] * t + a * t * t / 2.0 - l11 * n1;
                    v[j] += a * t - (l21 * n1 + l22 * n2);
                    (a + leak) * t
                });
                Interval::published(t, &dv, &bias())
            });
            let mut rows = Vec::with_capacity(2 * AXES);
            for j in 0..AXES {
                let o = STATES_PER_AXIS * j;
                let (ep, ev) = (gp[j].step(&mut rng), gv[j].step(&mut rng));
                let pz = r[j] + ep + pos_std * normal(&mut rng);
                let vz = v[j] + ev + vel_std * normal(&mut rng);
                rows.push(ScalarObs::of_state(o + POS, pz, (pos_std * claim).powi(2)));
                rows.push(ScalarObs::of_state(o + VEL, vz, (vel_std * claim).powi(2)));
            }
            (iv, Observation { rows })
        })
        .collect()
}

fn run(every: u32, record: &[(Option<Interval<N, AXES>>, Observation<N>)], s_v0: f64) -> ExtendedMl<N, AXES> {
    run_with(every, SLOW_SENSITIVITY_AFTER, record, s_v0)
}

fn run_with(
    every: u32,
    after: u64,
    record: &[(Option<Interval<N, AXES>>, Observation<N>)],
    s_v0: f64,
) -> ExtendedMl<N, AXES> {
    let options = MlxOptions {
        slow_sensitivity_every: every,
        slow_sensitivity_after: after,
        ..MlxOptions::default()
    };
    let mut est = ExtendedMl::with_options(&setup(s_v0), options);
    for (iv, obs) in record {
        est.step(iv.as_ref(), obs).expect("epoch accepted");
    }
    est
}

/// The refresh every k-th epoch moves Ŝ_v by a small part of its own σ and leaves σ nearly as
/// it is. Tolerances from the σ the full recursion reports: the estimates differ by at most
/// 0.1 σ (an added error of that size adds 0.5 % to the total in quadrature) and the σ by at
/// most 5 %; the slow parameters themselves (σ and τ of each Gauss–Markov error) by at most half
/// their own σ. Measured on these seeds at the defaults: see the printed table, and
/// [`slow_refresh_study`] for other k and warm-ups.
#[test]
fn slow_refresh_moves_the_estimate_by_a_small_part_of_its_sigma() {
    let s_v = 6e-4;
    for seed in [16, 19] {
        // 20 minutes at 10 Hz.
        let record = flight(s_v, seed, 12_000);
        let full = run(1, &record, 3.0 * s_v);
        let approx = run(SLOW_SENSITIVITY_EVERY, &record, 3.0 * s_v);
        for (a, (f, x)) in full.s_v().iter().zip(approx.s_v()).enumerate() {
            let dz = (x.s_v_m2s3 - f.s_v_m2s3) / f.std_m2s3;
            let ratio = x.std_m2s3 / f.std_m2s3;
            println!(
                "seed {seed} axis {a}: full {:.4e} ± {:.2e}, every {SLOW_SENSITIVITY_EVERY} {:.4e} ± {:.2e}: \
                 Δ = {dz:+.3} σ, σ ratio {ratio:.4}",
                f.s_v_m2s3, f.std_m2s3, x.s_v_m2s3, x.std_m2s3
            );
            assert!(dz.abs() <= 0.1, "seed {seed} axis {a}: Δ = {dz:.3} σ");
            assert!((ratio - 1.0).abs() <= 0.05, "seed {seed} axis {a}: σ ratio {ratio:.4}");
        }
        let (fm, xm) = (full.feedback_model(), approx.feedback_model());
        let pairs = [
            (fm.vel_gm, xm.vel_gm),
            (fm.vel_gm_v, xm.vel_gm_v),
            (fm.pos_gm, xm.pos_gm),
            (fm.tilt, xm.tilt),
        ];
        for (i, (f, x)) in pairs.into_iter().enumerate() {
            let (f, x) = (f.expect("modelled"), x.expect("modelled"));
            for (what, fv, xv) in [("σ", f.sigma, x.sigma), ("τ", f.tau_s, x.tau_s)] {
                let dz = (xv.value - fv.value) / fv.std;
                println!(
                    "seed {seed} error {i} {what}: full {:.4} ± {:.4}, every {SLOW_SENSITIVITY_EVERY} {:.4}: Δ = {dz:+.3} σ",
                    fv.value, fv.std, xv.value
                );
                assert!(dz.abs() <= 0.5, "seed {seed} error {i} {what}: Δ = {dz:.3} σ");
            }
        }
    }
}

#[test]
fn every_epoch_is_the_full_recursion_and_rows_that_change_refresh() {
    let record = flight(6e-4, 3, 300);
    // k = 1 is the full recursion: nothing is kept between epochs.
    let full = run(1, &record, 1.8e-3);
    assert!(full.kept_rows.iter().all(Vec::is_empty));
    // An epoch whose rows differ from the last refresh's (a velocity row missing) refreshes
    // every slow parameter, which then keeps the new rows.
    let mut est = run_with(SLOW_SENSITIVITY_EVERY, 0, &record, 1.8e-3);
    let (iv, obs) = &record[1];
    let fewer = Observation {
        rows: obs.rows[..obs.rows.len() - 1].to_vec(),
    };
    est.step(iv.as_ref(), &fewer).expect("epoch accepted");
    for a in FIRST_SLOW..PARAMS {
        assert_eq!(est.kept_rows[a].len(), fewer.rows.len(), "parameter {a}");
    }
}

/// A study, not a check: Ŝ_v and σ against the full recursion for the refresh intervals and
/// warm-ups in `VRWCAL_SLOW_STUDY` ("k:after,k:after", seeds 16–19).
#[test]
#[ignore = "a study: VRWCAL_SLOW_STUDY=4:0,4:3000 cargo test --release --lib slow_refresh_study -- --ignored --nocapture"]
fn slow_refresh_study() {
    let combos: Vec<(u32, u64)> = std::env::var("VRWCAL_SLOW_STUDY")
        .unwrap_or_else(|_| "4:3000".into())
        .split(',')
        .filter_map(|c| {
            let (k, w) = c.split_once(':')?;
            Some((k.parse().ok()?, w.parse().ok()?))
        })
        .collect();
    let s_v = 6e-4;
    for seed in [16, 17, 18, 19] {
        let record = flight(s_v, seed, 12_000);
        let full = run(1, &record, 3.0 * s_v);
        let f = full.s_v();
        for &(k, after) in &combos {
            let x = run_with(k, after, &record, 3.0 * s_v).s_v();
            let dz: Vec<String> = (0..AXES)
                .map(|a| format!("{:+.3}", (x[a].s_v_m2s3 - f[a].s_v_m2s3) / f[a].std_m2s3))
                .collect();
            let ratio: Vec<String> = (0..AXES)
                .map(|a| format!("{:.3}", x[a].std_m2s3 / f[a].std_m2s3))
                .collect();
            println!("seed {seed} k {k} after {after}: Δ/σ {dz:?} σ ratio {ratio:?}");
        }
    }
}

#[test]
fn s_v_variance_is_the_inverse_informations_diagonal() {
    let record = flight(6e-4, 5, 600);
    let est = run(1, &record, 1.8e-3);
    let full = est.theta_variance();
    for (a, v) in est.s_v_variance().iter().enumerate() {
        assert!((v / full[a] - 1.0).abs() < 1e-10, "axis {a}: {v:e} vs {:e}", full[a]);
    }
}
