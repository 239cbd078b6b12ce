//! Statistical behaviour of the covariance-matching filter on seeded simulations of the model it
//! assumes. Tolerances come from the sample size: a mean is checked against four standard
//! errors, a spread against the 99.9 % chi-square interval for that many runs, and a ±3σ
//! fraction against four binomial standard errors of the effective number of independent steps.

use std::path::Path;

use vrwcal::config::{Checked, Scenario};
use vrwcal::estimators::VrwEstimator;
use vrwcal::estimators::cm::CovarianceMatching;
use vrwcal::model::{BIAS, STATES_PER_AXIS};
use vrwcal::sim::{SimSpec, run_seed, simulate};

fn scenario(edit: impl Fn(String) -> String) -> Checked<2> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/seed.toml");
    let text = edit(std::fs::read_to_string(&path).unwrap());
    Scenario::parse(&text, &path).unwrap().check::<2>(&path).unwrap()
}

/// Final relative errors and reported relative standard errors of `runs` seeded runs whose
/// feedback intervals are 0.1 s · (1 + U(−jitter, jitter)).
fn monte_carlo(
    cfg: &Checked<2>,
    truth: [f64; 2],
    steps: usize,
    runs: usize,
    seed: u64,
    dt_jitter: f64,
) -> Vec<([f64; 2], [f64; 2])> {
    (0..runs)
        .map(|run| {
            let spec = SimSpec {
                dt_s: 0.1,
                steps,
                s_v_m2s3: truth,
                seed: run_seed(seed, run),
                dt_jitter,
            };
            let sim = simulate::<6, 2>(cfg, &spec);
            if dt_jitter > 0.0 {
                let spacing: Vec<f64> = sim.data.t_s.windows(2).map(|w| w[1] - w[0]).collect();
                assert!(spacing.iter().any(|d| *d < 0.1 * (1.0 - dt_jitter * 2.0 / 3.0)));
                assert!(spacing.iter().any(|d| *d > 0.1 * (1.0 + dt_jitter * 2.0 / 3.0)));
            }
            let mut cm = CovarianceMatching::<6, 2>::new(&cfg.setup());
            sim.data.feed(cfg, &mut cm, |_, _| {}).unwrap();
            let raw = cm.raw_estimate().unwrap();
            let s = cm.s_v();
            (
                std::array::from_fn(|j| raw[j] / truth[j] - 1.0),
                std::array::from_fn(|j| s[j].std_m2s3 / truth[j]),
            )
        })
        .collect()
}

/// Per axis: the mean relative error is within four standard errors of zero, and the spread
/// over runs is inside the 99.9 % chi-square interval of the mean reported standard error.
fn assert_unbiased_and_honest(results: &[([f64; 2], [f64; 2])]) {
    let runs = results.len();
    let (lo, hi) = std_ratio_interval(runs);
    for j in 0..2 {
        let rel: Vec<f64> = results.iter().map(|r| r.0[j]).collect();
        let mean = rel.iter().sum::<f64>() / runs as f64;
        let std = (rel.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / (runs - 1) as f64).sqrt();
        let reported = results.iter().map(|r| r.1[j]).sum::<f64>() / runs as f64;
        assert!(
            mean.abs() < 4.0 * reported / (runs as f64).sqrt(),
            "axis {j}: mean rel error {mean}, reported {reported}"
        );
        let ratio = std / reported;
        assert!(
            (lo..hi).contains(&ratio),
            "axis {j}: spread {std} vs reported {reported} (ratio {ratio}, allowed {lo}..{hi})"
        );
    }
}

/// 99.9 % interval of sample std / true std for n samples, from the chi-square distribution
/// with n − 1 degrees of freedom (Wilson–Hilferty approximation).
fn std_ratio_interval(n: usize) -> (f64, f64) {
    let k = (n - 1) as f64;
    let z = 3.29;
    let q = |z: f64| k * (1.0 - 2.0 / (9.0 * k) + z * (2.0 / (9.0 * k)).sqrt()).powi(3);
    ((q(-z) / k).sqrt(), (q(z) / k).sqrt())
}

#[test]
fn recovers_s_v_and_reports_its_own_spread() {
    // A truth well above the measurement noise, where covariance matching is precise enough for a
    // short test: per-step velocity noise S_v·T = 5e-6 m²/s² against R = 1e-6 m²/s².
    let truth = [5e-5, 2e-5];
    let cfg = scenario(|t| t);
    assert_unbiased_and_honest(&monte_carlo(&cfg, truth, 6000, 24, 99, 0.0));
}

#[test]
fn position_only_feedback_stacks_three_epochs_and_still_recovers() {
    let truth = [5e-5, 5e-5];
    let cfg = scenario(|t| t.replace("vel_var_m2s2 = [1e-6, 1e-6]", ""));
    assert!(cfg.vel_var_m2s2.is_none());
    let spec = SimSpec {
        dt_s: 0.1,
        steps: 8000,
        s_v_m2s3: truth,
        seed: 5,
        dt_jitter: 0.0,
    };
    let sim = simulate::<6, 2>(&cfg, &spec);
    let mut cm = CovarianceMatching::<6, 2>::new(&cfg.setup());
    sim.data.feed(&cfg, &mut cm, |_, _| {}).unwrap();
    assert_eq!(cm.stack_depth(), Some(3));
    let raw = cm.raw_estimate().unwrap();
    for (j, e) in cm.s_v().iter().enumerate() {
        assert!(e.std_m2s3.is_finite() && e.std_m2s3 > 0.0);
        assert!(
            (raw[j] - truth[j]).abs() < 4.0 * e.std_m2s3,
            "axis {j}: {} vs {} ± {}",
            raw[j],
            truth[j],
            e.std_m2s3
        );
    }
}

/// P(|u| ≤ 3) for a standard normal u: erf(3/√2).
const GAUSS_3SIGMA: f64 = 0.997_300_203_936_739_8;

/// How many standard errors below [`GAUSS_3SIGMA`] a fraction may fall. One-sided; 4 rather than
/// 3 because the count of outside steps is skewed (rare, clustered events), so its upper tail is
/// heavier than the normal approximation's.
const FRACTION_SE: f64 = 4.0;

/// The binomial standard error of a fraction means something only when the expected number of
/// independent outside events, n_eff·(1 − 0.9973), is large enough for the normal approximation
/// (the usual rule: at least 5).
const MIN_OUTSIDE_EVENTS: f64 = 5.0;

/// Integrated autocorrelation time of `1{|u_k| ≤ 3}` for a stationary Gaussian sequence `u` of
/// unit variance, bounded from the correlation ρ_h of `u` itself.
///
/// The indicator is an even function of a Gaussian, so its Hermite expansion has only even terms
/// and (Mehler's formula) its correlation at lag h is at most ρ_h² in magnitude. The time is
/// `1 + 2 Σ_h ρ_h²`, summed over the lags before the sample ρ_h first drops to zero (Geyer's
/// initial positive sequence, which stops before the estimate is noise).
fn indicator_correlation_time(u: &[f64]) -> f64 {
    let lag0: f64 = u.iter().map(|x| x * x).sum();
    let mut tau = 1.0;
    for h in 1..u.len() / 2 {
        let rho = u.iter().zip(&u[h..]).map(|(a, b)| a * b).sum::<f64>() / lag0;
        if rho <= 0.0 {
            break;
        }
        tau += 2.0 * rho * rho;
    }
    tau
}

/// 99.9 % interval of a chi-square variable with `dof` degrees of freedom divided by `dof`
/// (Wilson–Hilferty).
fn chi2_mean_interval(dof: usize) -> (f64, f64) {
    let k = dof as f64;
    let z = 3.29;
    let q = |z: f64| (1.0 - 2.0 / (9.0 * k) + z * (2.0 / (9.0 * k)).sqrt()).powi(3);
    (q(-z), q(z))
}

#[test]
fn filter_errors_stay_inside_three_sigma() {
    // With a well-estimated S_v the filter is consistent: after the first 10 % of the run each
    // state's error divided by its reported σ is a standard normal, inside ±3 with probability
    // 0.9973. The normalised errors are correlated from step to step, so the binomial standard
    // error of the fraction uses the effective number of independent steps, n / τ, with τ
    // measured on each run.
    //
    // Position and velocity errors are nearly white (n_eff ≈ 30 000 of 43 200 steps), so their
    // fractions are tested to ±0.001. The bias error is correlated over most of a run
    // (n_eff ≈ 30, 0.08 expected outside events): its fraction says nothing at this length,
    // and an early transient is real (the first raw Ŝ_v can be 300 times low, the filter then
    // puts velocity noise into the bias and stays overconfident for minutes). The bias is
    // checked instead by the normalised error at the end of each run, independent across runs
    // and axes: the mean of u² against the chi-square interval for that many samples.
    let truth = [5e-5, 5e-5];
    let cfg = scenario(|t| t);
    let steps = 8000;
    let runs = 6;
    let mut inside = [0usize; 6];
    let mut counted = 0;
    let mut n_eff = [0.0f64; 6];
    let mut final_bias_u2 = Vec::new();
    for run in 0..runs {
        let spec = SimSpec {
            dt_s: 0.1,
            steps,
            s_v_m2s3: truth,
            seed: run_seed(7, run),
            dt_jitter: 0.0,
        };
        let sim = simulate::<6, 2>(&cfg, &spec);
        let mut cm = CovarianceMatching::<6, 2>::new(&cfg.setup());
        let mut normalised: [Vec<f64>; 6] = Default::default();
        sim.data
            .feed(&cfg, &mut cm, |k, e| {
                if k >= steps / 10 {
                    let st = e.state();
                    let err = sim.truth[k] - st.x;
                    for (i, u) in normalised.iter_mut().enumerate() {
                        u.push(err[i] / st.std(i));
                    }
                }
            })
            .unwrap();
        counted += normalised[0].len();
        for (i, u) in normalised.iter().enumerate() {
            inside[i] += u.iter().filter(|x| x.abs() <= 3.0).count();
            n_eff[i] += u.len() as f64 / indicator_correlation_time(u);
        }
        final_bias_u2.extend([BIAS, STATES_PER_AXIS + BIAS].map(|i| normalised[i].last().unwrap().powi(2)));
    }
    for i in 0..6 {
        let testable = n_eff[i] * (1.0 - GAUSS_3SIGMA) >= MIN_OUTSIDE_EVENTS;
        assert_eq!(
            testable,
            i % STATES_PER_AXIS != BIAS,
            "state {i}: {} effective steps; position and velocity must be testable, the bias not",
            n_eff[i]
        );
        if !testable {
            continue;
        }
        let frac = inside[i] as f64 / counted as f64;
        let se = (GAUSS_3SIGMA * (1.0 - GAUSS_3SIGMA) / n_eff[i]).sqrt();
        let bound = GAUSS_3SIGMA - FRACTION_SE * se;
        assert!(
            frac >= bound,
            "state {i}: {frac} of {counted} steps inside ±3σ, below {bound} \
             ({FRACTION_SE} standard errors of {se} with {} effective steps)",
            n_eff[i]
        );
    }
    let mean_u2 = final_bias_u2.iter().sum::<f64>() / final_bias_u2.len() as f64;
    let (lo, hi) = chi2_mean_interval(final_bias_u2.len());
    assert!(
        (lo..hi).contains(&mean_u2),
        "bias: mean normalised squared error {mean_u2} over the last steps of {} (run, axis) pairs, allowed {lo}..{hi}",
        final_bias_u2.len()
    );
}

#[test]
fn restart_keeps_what_was_learned() {
    let truth = [5e-5, 5e-5];
    let cfg = scenario(|t| t);
    let spec = SimSpec {
        dt_s: 0.1,
        steps: 3000,
        s_v_m2s3: truth,
        seed: 3,
        dt_jitter: 0.0,
    };
    let sim = simulate::<6, 2>(&cfg, &spec);
    let mut cm = CovarianceMatching::<6, 2>::new(&cfg.setup());
    let epochs: Vec<_> = sim.data.epochs::<6>(&cfg).collect();
    for (iv, obs) in &epochs[..1500] {
        cm.step(iv.as_ref(), obs).unwrap();
    }
    let (_, before) = cm.sample_covariance();
    let learned = cm.s_v();
    cm.restart();
    assert_eq!(cm.s_v()[0].s_v_m2s3, learned[0].s_v_m2s3);
    // The first epoch after the restart starts a new stack: the first 𝒵 needs p + 1 = 3 epochs.
    cm.step(None, &epochs[1500].1).unwrap();
    cm.step(epochs[1501].0.as_ref(), &epochs[1501].1).unwrap();
    assert_eq!(cm.sample_covariance().1, before);
    for (iv, obs) in &epochs[1502..] {
        cm.step(iv.as_ref(), obs).unwrap();
    }
    assert_eq!(cm.sample_covariance().1, before + (3000 - 1502) as u64);
}

#[test]
fn irregular_feedback_intervals_use_their_own_models() {
    // Each interval is 0.1 s ± 30 %: every 𝒵 has its own M_o, A_j and Cov(ℰ), and the normal
    // equations weigh each epoch by its own model. The estimate must stay unbiased and its
    // reported spread honest.
    let truth = [5e-5, 2e-5];
    let cfg = scenario(|t| t);
    assert_unbiased_and_honest(&monte_carlo(&cfg, truth, 5000, 16, 41, 0.3));
}
