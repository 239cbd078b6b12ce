//! The diagnostics and the verdict on simulated flights: a flight that follows the model is
//! rarely refused, and each real effect left unmodelled is caught.
//!
//! The flights come from an exact generator written here (independent of `vrwcal::sim`): three
//! axes, GPS-grade feedback at 10 Hz (σ 0.05 m / 0.03 m/s), S_v = 6e-4 m²/s³, manoeuvres of
//! 1–2 m/s², 5 minutes (3000 epochs); the truth is integrated on a 100 Hz grid so that feedback
//! latency can be simulated. Effects (issue 10): latency 0.12 s, a Gauss–Markov velocity error
//! (0.08 m/s, τ 1 s), accuracy claims of half the real noise.
//!
//! Sizing: the family-wise level is 0.5 % per flight (the aim is at most 1 %). The count of
//! refusals allowed among n good 5-minute flights is the 99.9 % quantile of Binomial(n, 0.01), so
//! a diagnostics whose false-refusal rate is within the aim fails the test at most once in a
//! thousand seedings. That alone says nothing about the aim when n is small: at n = 12 it allows
//! 2 refusals (17 %) and a diagnostics refusing 10 % of good flights passes 89 % of the time. So
//! n is sized as well ([`good_flight_count`]): the fewest flights at which a diagnostics refusing
//! 5× the aim (5 %) fails with probability ≥ 90 % (282 flights, allowance 9, about 30 s; the
//! diagnostics refused 1 of them when this was written).
//! `VRWCAL_DIAG_RUNS` (default 12) can raise that count and sets the other tests' counts. Short
//! flights (60, 150, 600 epochs) are judged too, since the burn-in ends by the estimator's own
//! convergence rather than after a count. The measured rates over many runs are in docs/real-data-and-verdict.md.

mod common;
use nalgebra::SVector;
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, StandardNormal};
use vrwcal::diagnostics::verdict::{CheckName, CheckState, JudgeInput, StreamChecks, Verdict, judge};
use vrwcal::diagnostics::{DiagnosticsConfig, Monitor};
use vrwcal::estimators::{Method, Setup, build};
use vrwcal::model::{BIAS, BiasModel, Interval, Observation, POS, STATES_PER_AXIS, VEL};

const N: usize = 9;
const A: usize = 3;
const DT_S: f64 = 0.1;
const SUBSTEPS: usize = 10;
const S_V: f64 = 6e-4;
const POS_STD_M: f64 = 0.05;
const VEL_STD_MPS: f64 = 0.03;

/// Effects added to the ideal flight, and its feedback interval and noise level.
#[derive(Debug, Clone, Copy, Default)]
struct Effects {
    /// Feedback interval (s); 0: [`DT_S`].
    dt_s: f64,
    /// S_v (m²/s³); 0: [`S_V`].
    s_v: f64,
    latency_s: f64,
    gm_vel_sigma_mps: f64,
    gm_vel_tau_s: f64,
    /// Claimed noise std / real noise std.
    claim_factor: Option<f64>,
}

fn normal(rng: &mut StdRng) -> f64 {
    StandardNormal.sample(rng)
}

/// One flight: (interval, observation) per epoch.
fn flight(seed: u64, epochs: usize, fx: Effects) -> Vec<(Option<Interval<N, A>>, Observation<N>)> {
    let mut rng = StdRng::seed_from_u64(seed);
    let dt_s = if fx.dt_s > 0.0 { fx.dt_s } else { DT_S };
    let s_v = if fx.s_v > 0.0 { fx.s_v } else { S_V };
    let h = dt_s / SUBSTEPS as f64;
    let periods = [11.0, 23.0, 61.0];
    let phases: [[f64; 3]; 3] = std::array::from_fn(|_| std::array::from_fn(|_| rng.gen_range_tau()));
    let accel = |t: f64, j: usize| -> f64 {
        (0..3)
            .map(|i| (std::f64::consts::TAU * t / periods[i] + phases[i][j]).sin())
            .sum::<f64>()
            * 0.8
    };
    let bias = [BiasModel {
        tau_s: 3600.0,
        sigma_ss_mps2: 0.01,
    }; A];
    let claim = fx.claim_factor.unwrap_or(1.0);
    let (r_pos, r_vel) = ((claim * POS_STD_M).powi(2), (claim * VEL_STD_MPS).powi(2));
    let lag = (fx.latency_s / h).round() as usize;
    // Truth history on the fine grid, newest last: (pos, vel) per axis.
    let mut history: std::collections::VecDeque<([f64; 3], [f64; 3])> = std::collections::VecDeque::new();
    let (mut p, mut v) = ([0.0; 3], [0.0; 3]);
    let mut gm = [0.0; 3];
    let phi = if fx.gm_vel_tau_s > 0.0 {
        (-dt_s / fx.gm_vel_tau_s).exp()
    } else {
        0.0
    };
    let mut t = 0.0;
    let mut out = Vec::with_capacity(epochs);
    for _ in 0..=lag {
        history.push_back((p, v));
    }
    for k in 0..epochs {
        let mut dv = [0.0; 3];
        if k > 0 {
            for _ in 0..SUBSTEPS {
                for j in 0..3 {
                    let a = accel(t + h / 2.0, j);
                    let n = normal(&mut rng) * (s_v * h).sqrt();
                    p[j] += v[j] * h + a * h * h / 2.0;
                    v[j] += a * h;
                    dv[j] += a * h + n;
                }
                t += h;
                history.push_back((p, v));
                if history.len() > lag + 1 {
                    history.pop_front();
                }
            }
        }
        let (pm, vm) = history[0];
        for g in &mut gm {
            *g = phi * *g + (1.0 - phi * phi).sqrt() * fx.gm_vel_sigma_mps * normal(&mut rng);
        }
        let pos: Vec<Option<(f64, f64)>> = (0..3)
            .map(|j| Some((pm[j] + POS_STD_M * normal(&mut rng), r_pos)))
            .collect();
        let vel: Vec<Option<(f64, f64)>> = (0..3)
            .map(|j| Some((vm[j] + gm[j] + VEL_STD_MPS * normal(&mut rng), r_vel)))
            .collect();
        let obs = Observation::pos_vel(&pos, &vel);
        // The accelerometer's noise drives the truth through −ν: here the truth follows the
        // true acceleration and the measured delta-v carries the noise, the same model.
        let iv = (k > 0).then(|| Interval::published(dt_s, &dv, &bias));
        out.push((iv, obs));
    }
    out
}

trait TauRange {
    fn gen_range_tau(&mut self) -> f64;
}
impl TauRange for StdRng {
    fn gen_range_tau(&mut self) -> f64 {
        use rand::RngExt;
        self.random_range(0.0..std::f64::consts::TAU)
    }
}

fn judge_flight(seed: u64, fx: Effects) -> Verdict {
    judge_flight_of(seed, 3000, fx)
}

/// One flight of `epochs` epochs from the exact generator, judged with one `ml` estimator.
fn judge_flight_of(seed: u64, epochs: usize, fx: Effects) -> Verdict {
    let mut prior_std = SVector::<f64, N>::zeros();
    for j in 0..A {
        prior_std[STATES_PER_AXIS * j + POS] = 10.0;
        prior_std[STATES_PER_AXIS * j + VEL] = 1.0;
        prior_std[STATES_PER_AXIS * j + BIAS] = 0.01;
    }
    let initial = [1.5e-3; 3];
    let setup = Setup::<N, A> {
        initial_s_v_m2s3: initial,
        prior_std,
    };
    let mut est = build::<N, A>(Method::Ml, &setup);
    let config = DiagnosticsConfig::default();
    let mut monitor = Monitor::<N, A>::new(config, prior_std);
    for (iv, obs) in flight(seed, epochs, fx) {
        est.step(iv.as_ref(), &obs)
            .expect("the flight follows the model's shapes");
        monitor.epoch(iv.as_ref(), &obs, &*est);
    }
    let s = est.s_v();
    let d = monitor.diagnostics(&Default::default(), Some(std::array::from_fn(|a| s[a].s_v_m2s3)), None);
    judge(
        JudgeInput {
            estimates: Some(&s),
            initial_s_v_m2s3: &initial,
            param: None,
            axis_rule: Default::default(),
            diagnostics: d,
            imu_stream_given: false,
            stream: StreamChecks::without_pipeline(),
        },
        &config,
    )
}

/// P(X ≤ k) for X ~ Binomial(n, p).
fn binomial_cdf(n: u64, p: f64, k: u64) -> f64 {
    let mut cdf = 0.0;
    let mut pmf = (1.0 - p).powi(n as i32);
    for i in 0..=k.min(n) {
        cdf += pmf;
        pmf *= (n - i) as f64 / (i + 1) as f64 * p / (1.0 - p);
    }
    cdf.min(1.0)
}

/// The 99.9 % quantile of Binomial(n, p): the most refusals a rate p allows in n flights, but
/// for one run in a thousand.
fn binomial_allowance(n: u64, p: f64) -> u64 {
    (0..=n).find(|&k| binomial_cdf(n, p, k) >= 0.999).unwrap_or(n)
}

/// The refusal rate the diagnostics aims at, per good flight.
const AIM: f64 = 0.01;

/// The fewest good flights at which the allowance at [`AIM`] also tests the aim: a diagnostics
/// refusing 5× as often exceeds the allowance with probability ≥ 90 %. The search starts at 12,
/// the count this test ran before it was sized (n = 282, allowance 9; checked against
/// scipy.stats.binom).
fn good_flight_count() -> u64 {
    (12..)
        .find(|&n| 1.0 - binomial_cdf(n, 5.0 * AIM, binomial_allowance(n, AIM)) >= 0.9)
        .expect("some n has the power")
}

/// True when a statistical test of the fit refused (not a data-limited refusal).
fn refused_by_a_test(v: &Verdict) -> bool {
    [CheckName::Nis, CheckName::Whiteness, CheckName::HeldOut]
        .iter()
        .any(|&n| v.check(n).state == CheckState::Failed)
}

fn runs() -> u64 {
    std::env::var("VRWCAL_DIAG_RUNS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(12)
}

#[test]
fn good_flights_are_rarely_refused() {
    let n = runs().max(good_flight_count());
    assert_eq!(
        (good_flight_count(), binomial_allowance(good_flight_count(), AIM)),
        (282, 9),
        "the sizing the module's comment states"
    );
    let mut refused = Vec::new();
    for seed in 0..n {
        let v = judge_flight(1000 + seed, Effects::default());
        if !v.ok {
            refused.push((seed, v.reasons));
        }
    }
    eprintln!("good flights refused: {} of {n}: {refused:#?}", refused.len());
    let allowed = binomial_allowance(n, AIM);
    assert!(
        refused.len() as u64 <= allowed,
        "{} of {n} good flights refused (allowed {allowed}: the 99.9 % quantile of \
         Binomial({n}, {AIM}))",
        refused.len()
    );
}

/// Issue 16: the burn-in ends by information, so short flights are tested on what they hold,
/// with the tests sized for that length: an onboard log's 2 Hz GPS and the in-flight noise the
/// real ArduCopter flights showed (S_v 3e-2, domain notes), 60, 150 and 600 epochs (30 s, 75 s,
/// 5 minutes). A flight too short to converge is refused by the convergence check alone, saying
/// so; from 150 epochs every flight is tested; a statistical test refuses at most at the
/// binomial allowance of the 1 % aim.
#[test]
fn short_good_flights_are_tested_on_what_they_hold_and_rarely_refused_by_a_test() {
    let n = 4 * runs();
    for epochs in [60usize, 150, 600] {
        let (mut tested, mut by_test, mut converged) = (0u64, Vec::new(), Vec::new());
        for seed in 0..n {
            let fx = Effects {
                dt_s: 0.5,
                s_v: 3e-2,
                ..Default::default()
            };
            let v = judge_flight_of(5000 + seed, epochs, fx);
            if let Some(b) = v.diagnostics.burn_in_epochs {
                converged.push(b);
            }
            let convergence = v.check(CheckName::Convergence);
            if convergence.state != CheckState::Passed {
                assert!(
                    convergence
                        .reason
                        .as_ref()
                        .is_some_and(|r| r.contains("too little data")),
                    "{convergence:?}"
                );
            } else {
                tested += 1;
                if refused_by_a_test(&v) {
                    by_test.push((seed, v.reasons.clone()));
                }
            }
        }
        eprintln!(
            "{epochs} epochs: {} of {n} converged (at epochs {converged:?}), {tested} tested, {} refused by a test: \
             {by_test:#?}",
            converged.len(),
            by_test.len()
        );
        if epochs >= 150 {
            assert_eq!(tested, n, "{epochs} epochs: every good flight is long enough to test");
        }
        let allowed = binomial_allowance(tested, AIM);
        assert!(
            by_test.len() as u64 <= allowed,
            "{epochs} epochs: {} of {tested} tested good flights refused by a test (allowed {allowed})",
            by_test.len()
        );
    }
}

fn caught(name: &str, fx: Effects) {
    let n = runs().min(6);
    let mut missed = Vec::new();
    for seed in 0..n {
        let v = judge_flight(2000 + seed, fx);
        eprintln!("{name} seed {seed}: ok {} reasons {:#?}", v.ok, v.reasons);
        if v.ok {
            missed.push(seed);
        }
    }
    assert!(missed.is_empty(), "{name}: not caught on seeds {missed:?}");
}

#[test]
fn latency_is_caught() {
    caught(
        "latency 0.12 s",
        Effects {
            latency_s: 0.12,
            ..Default::default()
        },
    );
}

#[test]
fn correlated_velocity_error_is_caught() {
    caught(
        "GM velocity error 0.08 m/s, 1 s",
        Effects {
            gm_vel_sigma_mps: 0.08,
            gm_vel_tau_s: 1.0,
            ..Default::default()
        },
    );
}

#[test]
fn optimistic_accuracy_claims_are_caught() {
    caught(
        "claims half the real noise",
        Effects {
            claim_factor: Some(0.5),
            ..Default::default()
        },
    );
}

/// A tlog from the independent vehicle `sitl/make_tlog.py` (GPS 10 Hz, σ 0.05 m / 0.03 m/s,
/// S_v 6e-4, manoeuvres with thrust attitude, ground segments), replayed through the pipeline.
fn replay_sim(name: &str, extra: &[&str]) -> vrwcal::report::Summary {
    replay_sim_with(name, Method::Ml, extra)
}

/// A 5-minute `sitl/make_tlog.py` flight (GPS 10 Hz, σ 0.05 m / 0.03 m/s, S_v 6e-4, 15 s on the
/// ground at each end; `extra` overrides), replayed with `method` and the embedded config.
fn replay_sim_with(name: &str, method: Method, extra: &[&str]) -> vrwcal::report::Summary {
    let dir = tempfile::tempdir().unwrap();
    let mut args = vec![
        "--duration-s",
        "300",
        "--feedback-rate-hz",
        "10",
        "--pos-std",
        "0.05",
        "--vel-std",
        "0.03",
        "--s-v",
        "6e-4",
        "6e-4",
        "6e-4",
        "--mavlink2",
        "--manoeuvre",
        "sines",
        "--accel-amp-mps2",
        "1.5",
        "--attitude-model",
        "thrust",
        "--ground-s",
        "15",
        "--seed",
        "7",
    ];
    args.extend_from_slice(extra);
    let (tlog, _) = common::simulate_log("sitl/make_tlog.py", dir.path(), name, "tlog", &args);
    let options = vrwcal::replay::ReplayOptions {
        config: None,
        method,
        noise: Default::default(),
        selection: Default::default(),
        latency: None,
    };
    vrwcal::replay::replay_tlog(&tlog, options, &|_, _| {}).expect("the log replays")
}

#[test]
fn a_good_simulated_flight_is_recommended_and_its_ground_time_excluded() {
    let s = replay_sim("good", &["--imu-rate-hz", "100"]);
    assert!(s.verdict.ok, "{:?}", s.verdict.reasons);
    assert!(s.recommendation.is_some());
    let sel = s.verdict.diagnostics.selection.as_ref().unwrap();
    use vrwcal::diagnostics::selection::Exclusion;
    assert!(
        sel.excluded_feedback.get(&Exclusion::OnGround).copied().unwrap_or(0) > 100,
        "{sel:?}"
    );
}

#[test]
fn a_filtered_imu_streamed_below_its_cutoff_is_refused_with_its_rate_named() {
    // 20 Hz 2nd-order low-pass sampled at 25 Hz: delta-v variance 1.65× (issue 10); at 10 Hz,
    // 4.4×, where the noise floor has no spectrum segment to work on. Regression (issue 16): the
    // IMU-sampling check was built from the floor's spectrum, so at 10 Hz it vanished, the
    // verdict was ok and a value with S_v 4.1–4.5× the truth was recommended. It is computed
    // from the measured rate and the cutoff alone now, and is always listed.
    for (rate, name) in [("25", "lp25"), ("10", "lp10")] {
        let s = replay_sim(name, &["--imu-rate-hz", rate, "--imu-filter-hz", "20"]);
        assert!(s.recommendation.is_none() && !s.verdict.ok, "{rate} Hz");
        let check = s.verdict.check(CheckName::ImuSampling);
        assert_eq!(check.state, CheckState::Failed, "{rate} Hz: {check:?}");
        assert!(
            s.verdict
                .reasons
                .iter()
                .any(|r| r.contains(&format!("{rate}.0 Hz")) && r.contains("20 Hz")),
            "{:?}",
            s.verdict.reasons
        );
    }
}

/// Issue 10's acceptance through the whole chain (an independent vehicle, `replay`'s
/// configuration with the latency estimated): every real-feedback effect at once for 20
/// minutes. The white model refuses it; `mlx` models it: x and y within 3 reported σ (in
/// ln S_v), relative σ ≤ 25 %, the recommended EK3_ACC_P_NSE within 15 % of the truth's.
#[test]
fn every_effect_at_once_is_refused_by_the_white_model_and_modelled_by_mlx() {
    let effects = [
        "--duration-s",
        "1200",
        "--ground-s",
        "0",
        "--seed",
        "16",
        "--gps-latency-s",
        "0.12",
        "--gps-vel-gm-sigma",
        "0.08",
        "--gps-vel-gm-tau",
        "1.0",
        "--acc-claim-factor",
        "0.5",
        "--attitude-error-deg",
        "0.3",
        "--attitude-error-tau-s",
        "30",
    ];
    let white = replay_sim_with("combined-ml", Method::Ml, &effects);
    assert!(white.recommendation.is_none() && !white.verdict.ok);
    let s = replay_sim_with("combined-mlx", Method::Mlx, &effects);
    assert!(s.verdict.ok, "{:?}", s.verdict.reasons);
    let truth = 6e-4;
    for axis in ["x", "y"] {
        let (v, sd) = (s.s_v[axis], s.s_v_std[axis]);
        let rel = sd / v;
        assert!(rel <= 0.25, "{axis}: relative σ {rel:.2}");
        assert!(
            (v / truth).ln().abs() <= 3.0 * rel,
            "{axis}: {v:.2e} ± {sd:.1e} vs {truth:.1e}"
        );
    }
    let rec = s.recommendation.expect("a recommendation");
    let truth_param = (truth / rec.dt_s).sqrt();
    assert!(
        (rec.value / truth_param - 1.0).abs() <= 0.15,
        "{} = {:.3} vs the truth's {truth_param:.3}",
        rec.name,
        rec.value
    );
    // The latency (0.12 s) is found: within 3σ, or 10 ms when its σ is smaller.
    assert!(s.latency.estimated);
    assert!(
        (s.latency.delay_s - 0.12).abs() <= (3.0 * s.latency.std_s).max(0.01),
        "{:?}",
        s.latency
    );
}

/// Issue 16: a quiet vertical axis (a third of x and y, as two real ArduCopter flights had it
/// 7–17× below) does not hold the recommendation back: only the largest axis sets the parameter,
/// so the decision is on the parameter's own σ. The default `mlx` on 10 minutes of the
/// independent vehicle: recommended, z the least certain axis yet (almost) never the one that
/// sets the parameter, x and y inside 3σ of the truth and the parameter inside 3 of its own σ.
#[test]
fn a_quiet_vertical_axis_does_not_hold_the_recommendation_back() {
    let truth = [6e-4, 6e-4, 2e-4];
    let s = replay_sim_with(
        "quiet_z",
        Method::Mlx,
        &[
            "--imu-rate-hz",
            "100",
            "--duration-s",
            "600",
            "--s-v",
            "6e-4",
            "6e-4",
            "2e-4",
        ],
    );
    let rec = s
        .recommendation
        .as_ref()
        .unwrap_or_else(|| panic!("no recommendation: {:#?}", s.verdict.reasons));
    let rel = |a: &str| s.s_v_std[a] / s.s_v[a];
    eprintln!(
        "rel σ x {:.3} y {:.3} z {:.3}; parameter {:.4} ± {:.1} %, p_sets {:?}",
        rel("x"),
        rel("y"),
        rel("z"),
        rec.value,
        100.0 * rec.rel_std,
        rec.p_sets
    );
    assert!(
        rel("z") > rel("x") && rel("z") > rel("y"),
        "{:?} {:?}",
        s.s_v,
        s.s_v_std
    );
    // The write gate that asked every axis for ≤ 10 % would still wait on z here (seed 7: 14 %);
    // the parameter is known to the default write bound, ±5 %.
    assert!(
        rel("z") > 0.10 && rec.rel_std <= 0.05,
        "z ±{:.3}, parameter ±{:.3}",
        rel("z"),
        rec.rel_std
    );
    assert!(rec.p_sets["z"] < 0.05, "{:?}", rec.p_sets);
    for (a, t) in ["x", "y"].iter().zip(truth) {
        let z = (s.s_v[*a] - t) / s.s_v_std[*a];
        assert!(
            z.abs() < 3.0,
            "axis {a}: {:.3e} ± {:.1e}, truth {t:.1e}",
            s.s_v[*a],
            s.s_v_std[*a]
        );
    }
    // The truth's parameter √(max S_v / dt) at ArduCopter's 12.5 ms.
    let truth_param = (6e-4f64 / 0.0125).sqrt();
    assert!(
        (rec.value - truth_param).abs() <= 3.0 * rec.rel_std * truth_param,
        "{} ± {:.1} % against {truth_param:.4}",
        rec.value,
        100.0 * rec.rel_std
    );
}
